//! The worker loop with the sim robot against a fake server on 127.0.0.1:0: uploads and
//! their retry / reject / fatal handling, the spool across a restart, hypotheses, resets,
//! and stopping.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{FakeServer, Request, Response};
use commonfate_proto::wire::{Hypothesis, InteractionMeta, SegmentResponse};
use commonfate_sim::WorldConfig;
use commonfate_worker::client::{Client, ClientConfig};
use commonfate_worker::daemon::{Daemon, DaemonConfig, StepOutcome, WorkerError};
use commonfate_worker::multipart;
use commonfate_worker::robot::SimRobot;
use commonfate_worker::spool::Spool;

const TOKEN: &str = "wtok";
const LATER: Duration = Duration::from_secs(3600);

fn daemon(url: &str, spool: &std::path::Path, cfg: DaemonConfig) -> Daemon<SimRobot> {
    let cams = cfg.cameras.unwrap_or(4);
    let robot = SimRobot::new("sim-7", WorldConfig::default(), 7, cams).unwrap();
    let client = Client::new(ClientConfig::new(url, Some(TOKEN.into())));
    Daemon::new(robot, client, Spool::open(spool).unwrap(), cfg).unwrap()
}

fn one_camera(n: u64) -> DaemonConfig {
    DaemonConfig {
        interactions: Some(n),
        cameras: Some(1),
        ..DaemonConfig::default()
    }
}

/// The parts of a recorded upload and its parsed metadata.
fn upload_parts(r: &Request) -> (InteractionMeta, Vec<multipart::FormPart>) {
    let ct = r.header("content-type").unwrap();
    let boundary = ct
        .strip_prefix("multipart/form-data; boundary=")
        .expect("multipart content type");
    let parts = multipart::parse(&r.body, boundary).expect("well-formed multipart");
    let meta = parts.iter().find(|p| p.name == "meta").unwrap();
    assert_eq!(meta.content_type, "application/json");
    (serde_json::from_slice(&meta.body).unwrap(), parts)
}

fn uploads(s: &FakeServer) -> Vec<Request> {
    s.requests()
        .into_iter()
        .filter(|r| r.method == "POST" && r.path == "/interactions")
        .collect()
}

/// A server whose `/segment` answers 503 (no model) and whose `/interactions` answers the
/// statuses in `script` in turn, then 201 forever.
fn scripted(script: Vec<Response>) -> FakeServer {
    let script = Mutex::new(script.into_iter());
    let n = AtomicUsize::new(0);
    FakeServer::start(move |r| {
        if r.path.starts_with("/segment") {
            return Response::json(
                503,
                serde_json::json!({"error":{"code":"not_ready","message":"no model"}}),
            );
        }
        if let Some(resp) = script.lock().unwrap().next() {
            return resp;
        }
        let id = n.fetch_add(1, Ordering::SeqCst) as u64 + 1;
        Response::json(201, serde_json::json!({"id": id}))
    })
}

#[test]
fn upload_503_is_retried_after_the_backoff_then_acknowledged() {
    let server = scripted(vec![Response::json(
        503,
        serde_json::json!({"error":{"code":"not_ready","message":"busy"}}),
    )]);
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(&server.url, dir.path(), one_camera(1));
    let StepOutcome::Interacted { key, explored, .. } = d.step().unwrap() else {
        panic!("first step interacts");
    };
    assert!(
        explored,
        "503 from /segment means a random exploratory pick"
    );
    // Written to the spool before any upload.
    assert_eq!(d.spool().len().unwrap(), 1);
    let now = Instant::now();
    assert!(matches!(
        d.step_at(now).unwrap(),
        StepOutcome::RetryScheduled { .. }
    ));
    assert_eq!(
        d.spool().len().unwrap(),
        1,
        "not removed before an acknowledgement"
    );
    // The backoff has not expired: nothing to do but wait.
    assert!(matches!(d.step_at(now).unwrap(), StepOutcome::Waiting(w) if w > Duration::ZERO));
    assert_eq!(
        d.step_at(now + LATER).unwrap(),
        StepOutcome::Uploaded {
            key: key.clone(),
            created: true,
            id: Some(1)
        }
    );
    assert!(d.spool().is_empty().unwrap());
    assert_eq!(d.step().unwrap(), StepOutcome::Idle);

    let ups = uploads(&server);
    assert_eq!(ups.len(), 2);
    assert_eq!(ups[0].body, ups[1].body, "a retry re-sends the same bytes");
    for r in &ups {
        assert_eq!(r.header("authorization"), Some("Bearer wtok"));
    }
    let (meta, parts) = upload_parts(&ups[1]);
    assert_eq!(meta.idempotency_key, key);
    assert_eq!(meta.robot_id, "sim-7");
    meta.validate().unwrap();
    assert!(meta.hypothesis.is_none() && meta.model_version.is_none());
    assert_eq!(meta.tags["policy"], "explore");
    let names: Vec<_> = parts.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["meta", "before.0", "lifted.0", "after.0"]);
    for p in &parts[1..] {
        assert_eq!(p.content_type, "image/png");
        let img = image::load_from_memory(&p.body).unwrap();
        assert_eq!((img.width(), img.height()), (430, 350));
    }
    let s = d.stats();
    assert_eq!(
        (s.interactions, s.explored, s.created, s.retries),
        (1, 1, 1, 1)
    );
    // /segment was asked once, with the camera-0 image and the worker token.
    let seg: Vec<_> = server
        .requests()
        .into_iter()
        .filter(|r| r.path.starts_with("/segment"))
        .collect();
    assert_eq!(seg.len(), 1);
    assert_eq!(seg[0].path, "/segment?max=10");
    assert_eq!(seg[0].header("content-type"), Some("image/png"));
    assert_eq!(seg[0].header("authorization"), Some("Bearer wtok"));
}

#[test]
fn retry_after_of_a_429_is_honoured() {
    let server = scripted(vec![
        Response::json(
            429,
            serde_json::json!({"error":{"code":"overloaded","message":"later"}}),
        )
        .with_header("Retry-After", "7"),
    ]);
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(&server.url, dir.path(), one_camera(1));
    d.step().unwrap();
    let now = Instant::now();
    match d.step_at(now).unwrap() {
        StepOutcome::RetryScheduled { wait, error, .. } => {
            assert_eq!(wait, Duration::from_secs(7));
            assert!(error.contains("429"), "{error}");
        }
        o => panic!("{o:?}"),
    }
    assert!(matches!(
        d.step_at(now + Duration::from_secs(6)).unwrap(),
        StepOutcome::Waiting(_)
    ));
    assert!(matches!(
        d.step_at(now + Duration::from_secs(7)).unwrap(),
        StepOutcome::Uploaded { created: true, .. }
    ));
}

#[test]
fn a_400_is_rejected_moved_aside_and_never_retried() {
    let server = scripted(vec![Response::json(
        400,
        serde_json::json!({"error":{"code":"bad_request","message":"broken multipart"}}),
    )]);
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(&server.url, dir.path(), one_camera(1));
    let StepOutcome::Interacted { key, .. } = d.step().unwrap() else {
        panic!()
    };
    match d.step().unwrap() {
        StepOutcome::Rejected { key: k, reason } => {
            assert_eq!(k, key);
            assert!(reason.contains("broken multipart"), "{reason}");
        }
        o => panic!("{o:?}"),
    }
    assert!(d.spool().is_empty().unwrap());
    assert_eq!(d.spool().rejected().unwrap().len(), 1);
    assert_eq!(
        d.step_at(Instant::now() + LATER).unwrap(),
        StepOutcome::Idle
    );
    assert_eq!(uploads(&server).len(), 1);
    assert_eq!(d.stats().rejected, 1);
}

#[test]
fn a_200_duplicate_is_an_acknowledgement() {
    let server = scripted(vec![Response::json(200, serde_json::json!({"id": 42}))]);
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(&server.url, dir.path(), one_camera(1));
    d.step().unwrap();
    assert!(matches!(
        d.step().unwrap(),
        StepOutcome::Uploaded {
            created: false,
            id: Some(42),
            ..
        }
    ));
    assert!(d.spool().is_empty().unwrap());
    assert_eq!(d.stats().duplicates, 1);
}

#[test]
fn a_wrong_token_stops_the_worker_and_keeps_the_spool() {
    let server = FakeServer::start(|r| {
        if r.header("authorization") == Some("Bearer wtok") {
            Response::json(503, serde_json::json!({}))
        } else {
            Response::json(
                401,
                serde_json::json!({"error":{"code":"unauthorized","message":"unknown token"}}),
            )
        }
    });
    let dir = tempfile::tempdir().unwrap();
    // The right token passes the start-up check (503 = no model yet is fine).
    let mut ok = daemon(&server.url, dir.path(), one_camera(1));
    ok.preflight(Duration::from_secs(1)).unwrap();
    ok.step().unwrap();
    assert_eq!(ok.spool().len().unwrap(), 1);
    drop(ok);

    let robot = SimRobot::new("sim-7", WorldConfig::default(), 7, 1).unwrap();
    let client = Client::new(ClientConfig::new(&server.url, Some("nope".into())));
    let mut bad = Daemon::new(
        robot,
        client,
        Spool::open(dir.path()).unwrap(),
        one_camera(1),
    )
    .unwrap();
    let e = bad.preflight(Duration::from_secs(1)).unwrap_err();
    assert!(matches!(e, WorkerError::Server { .. }), "{e}");
    assert!(
        e.to_string().contains("401") && e.to_string().contains("unknown token"),
        "{e}"
    );
    // Uploading with it is fatal too, and the interaction stays spooled (not rejected).
    assert!(matches!(bad.step(), Err(WorkerError::Server { .. })));
    assert_eq!(bad.spool().len().unwrap(), 1);
    assert!(bad.spool().rejected().unwrap().is_empty());
}

#[test]
fn an_unreachable_server_fails_the_start_up_check_after_the_patience() {
    // Port 0 is never listening: connecting to it is refused at once, and no port is
    // borrowed that another test could take in the meantime.
    let port = 0;
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(
        &format!("http://127.0.0.1:{port}"),
        dir.path(),
        one_camera(1),
    );
    let t = Instant::now();
    let e = d.preflight(Duration::from_millis(300)).unwrap_err();
    assert!(e.to_string().contains("unreachable"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(10));
}

#[test]
fn a_restarted_worker_drains_its_spool_first() {
    // The server is down: the robot keeps working and spools.
    // Port 0 is never listening: connecting to it is refused at once, and no port is
    // borrowed that another test could take in the meantime.
    let port = 0;
    let dir = tempfile::tempdir().unwrap();
    let mut keys = Vec::new();
    {
        let mut a = daemon(
            &format!("http://127.0.0.1:{port}"),
            dir.path(),
            one_camera(2),
        );
        let now = Instant::now();
        let mut steps = 0;
        loop {
            steps += 1;
            assert!(steps < 10);
            match a.step_at(now).unwrap() {
                StepOutcome::Interacted { key, explored, .. } => {
                    assert!(explored);
                    keys.push(key);
                }
                StepOutcome::RetryScheduled { error, .. } => {
                    assert!(error.contains("unreachable"), "{error}")
                }
                StepOutcome::Waiting(_) => break,
                o => panic!("{o:?}"),
            }
        }
        assert_eq!(a.spool().len().unwrap(), 2);
    }
    let server = scripted(Vec::new());
    let mut b = daemon(&server.url, dir.path(), one_camera(1));
    let mut order = Vec::new();
    loop {
        match b.step().unwrap() {
            StepOutcome::Idle => break,
            StepOutcome::Uploaded { key, .. } => order.push(format!("up {key}")),
            StepOutcome::Interacted { key, .. } => order.push(format!("new {key}")),
            o => panic!("{o:?}"),
        }
    }
    assert_eq!(order.len(), 4);
    assert_eq!(order[0], format!("up {}", keys[0]));
    assert_eq!(order[1], format!("up {}", keys[1]));
    assert!(order[2].starts_with("new ") && order[3] == order[2].replace("new", "up"));
    let sent: Vec<String> = uploads(&server)
        .iter()
        .map(|r| upload_parts(r).0.idempotency_key)
        .collect();
    assert_eq!(sent.len(), 3);
    assert_eq!(&sent[..2], &keys[..]);
    assert_ne!(sent[2], keys[0], "a new run never reuses a key");
    assert!(b.spool().is_empty().unwrap());
}

#[test]
fn hypotheses_steer_the_pick_and_resets_run_every_n() {
    // The "model" answers the true mask of one object of the sim's camera 0.
    let answer: Arc<Mutex<Option<SegmentResponse>>> = Arc::new(Mutex::new(None));
    let a2 = answer.clone();
    let server = FakeServer::start(move |r| {
        if r.path.starts_with("/segment") {
            let a = a2.lock().unwrap().clone().unwrap();
            return Response::json(200, serde_json::to_value(a).unwrap());
        }
        Response::json(201, serde_json::json!({"id": 1}))
    });
    let dir = tempfile::tempdir().unwrap();
    let cfg = DaemonConfig {
        interactions: Some(3),
        cameras: None,
        reset_every: 2,
        ..DaemonConfig::default()
    };
    let mut d = daemon(&server.url, dir.path(), cfg);
    let mut interacted = 0;
    let mut resets = Vec::new();
    let mut expected_centroids = Vec::new();
    loop {
        {
            let (id, m) = d
                .robot()
                .world()
                .ground_truth(0)
                .into_iter()
                .next()
                .unwrap();
            let h = Hypothesis {
                id,
                score: 0.9,
                bbox: m.bbox().unwrap(),
                mask: m.to_rle(),
                centroid: m.centroid().unwrap(),
                angle_rad: m.principal_angle().unwrap(),
                area: m.area(),
                embedding: None,
            };
            expected_centroids.push(h.centroid);
            *answer.lock().unwrap() = Some(SegmentResponse {
                model_version: "m-0001".into(),
                width: 430,
                height: 350,
                hypotheses: vec![h],
            });
        }
        match d.step().unwrap() {
            StepOutcome::Interacted {
                explored, reset, ..
            } => {
                assert!(!explored);
                resets.push(reset);
                interacted += 1;
            }
            StepOutcome::Uploaded { .. } => {}
            StepOutcome::Idle => break,
            o => panic!("{o:?}"),
        }
    }
    assert_eq!(interacted, 3);
    assert_eq!(
        resets,
        [false, false, true],
        "reset before the 3rd with reset_every = 2"
    );
    assert_eq!(d.stats().resets, 1);
    let ups = uploads(&server);
    assert_eq!(ups.len(), 3);
    for r in &ups {
        let (meta, parts) = upload_parts(r);
        meta.validate().unwrap();
        assert_eq!(meta.model_version.as_deref(), Some("m-0001"));
        let h = meta.hypothesis.as_ref().expect("the hypothesis acted on");
        // Camera 0's pick pixel is the hypothesis centroid (pixel -> arena -> pixel).
        let c0 = meta.camera(0).unwrap();
        assert!((c0.pick_px[0] - h.centroid[0]).abs() < 1e-6);
        assert!((c0.pick_px[1] - h.centroid[1]).abs() < 1e-6);
        // Perpendicular to the major axis (both within a half turn).
        let d = (meta.gripper_angle_rad - h.angle_rad).rem_euclid(std::f64::consts::PI);
        assert!((d - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{d}");
        assert_eq!(meta.cameras.len(), 4);
        for c in &meta.cameras {
            assert!(c.pick_px[0] >= 0.0 && c.pick_px[0] < 430.0);
            assert!(c.place_px[1] >= 0.0 && c.place_px[1] < 350.0);
        }
        assert_eq!(parts.len(), 1 + 3 * 4);
        assert_eq!(meta.tags["policy"], "hypothesis");
        assert!(meta.tags.contains_key("sim_outcome") && meta.tags.contains_key("background"));
        assert!(meta.finished_at_ms >= meta.started_at_ms);
    }
}

#[test]
fn run_stops_after_the_current_interaction_parks_and_flushes() {
    let server = scripted(Vec::new());
    let dir = tempfile::tempdir().unwrap();
    let mut d = daemon(&server.url, dir.path(), one_camera(100));
    let stop = d.stop_handle();
    let stats = d
        .run(Duration::from_millis(10), Duration::from_secs(5), |o, _| {
            if matches!(o, StepOutcome::Interacted { .. }) {
                // As the signal handler does.
                stop.store(true, Ordering::SeqCst);
            }
        })
        .unwrap();
    assert_eq!(
        stats.interactions, 1,
        "stopped after the interaction in progress"
    );
    assert_eq!(
        stats.created, 1,
        "the spooled interaction was flushed before exit"
    );
    assert!(d.spool().is_empty().unwrap());
    assert_eq!(
        d.robot().world().holding(),
        None,
        "parked with the gripper open"
    );
}
