//! The HTTP robot bridge backend against a fake bridge on 127.0.0.1:0: the documented
//! requests, calibration checks at connection, and the daemon parking the arm on a robot
//! error.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use common::{FakeServer, Request, Response};
use commonfate_worker::client::{Client, ClientConfig};
use commonfate_worker::daemon::{Daemon, DaemonConfig, StepOutcome, WorkerError};
use commonfate_worker::robot::{BridgeConfig, HttpRobot, Robot, RobotError};
use commonfate_worker::spool::Spool;

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 99]));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn info(homography: [f64; 9]) -> serde_json::Value {
    serde_json::json!({
        "protocol": 1,
        "robot_id": "arm-1",
        "arena_width": 64.0,
        "arena_height": 48.0,
        "cameras": [
            {"width": 64, "height": 48, "arena_to_image": homography},
            {"width": 64, "height": 48, "arena_to_image": [1.0, 0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0]}
        ],
        "tags": {"background": "lab-table"}
    })
}

const ID: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// A fake bridge; `fail_pick` makes `/v1/pick` answer a 500.
fn bridge(info: serde_json::Value, fail_pick: Arc<AtomicBool>) -> FakeServer {
    FakeServer::start(
        move |r: &Request| match (r.method.as_str(), r.path.as_str()) {
            ("GET", "/v1/info") => Response::json(200, info.clone()),
            ("GET", p) if p.starts_with("/v1/cameras/") => {
                let mut resp = Response::new(200, png(64, 48));
                resp.headers
                    .push(("Content-Type".into(), "image/png".into()));
                resp
            }
            ("POST", "/v1/pick") if fail_pick.load(Ordering::SeqCst) => Response::json(
                500,
                serde_json::json!({"error":{"code":"fault","message":"joint 3 over torque"}}),
            ),
            ("POST", "/v1/pick") => Response::json(200, serde_json::json!({"holding": true})),
            ("POST", "/v1/place" | "/v1/reset" | "/v1/park") => {
                Response::json(200, serde_json::json!({}))
            }
            _ => Response::json(
                404,
                serde_json::json!({"error":{"code":"not_found","message":"?"}}),
            ),
        },
    )
}

fn body_json(r: &Request) -> serde_json::Value {
    serde_json::from_slice(&r.body).unwrap()
}

#[test]
fn connect_capture_pick_place_reset_park() {
    let b = bridge(info(ID), Arc::new(AtomicBool::new(false)));
    let mut robot = HttpRobot::connect(BridgeConfig::new(format!("{}/", b.url))).unwrap();
    assert_eq!(robot.id(), "arm-1");
    assert_eq!(robot.calibration().num_cameras(), 2);
    assert_eq!(
        robot.calibration().arena_to_pixel(1, [10.0, 10.0]).unwrap(),
        [12.0, 11.0]
    );
    let f = robot.capture(1).unwrap();
    assert_eq!((f.width, f.height), (64, 48));
    assert!(matches!(
        robot.capture(2),
        Err(RobotError::NoSuchCamera { .. })
    ));
    let fb = robot.pick([10.0, 20.0], 0.5).unwrap();
    assert_eq!(fb.holding, Some(true));
    robot.place([30.0, 40.0]).unwrap();
    robot.reset().unwrap();
    robot.park().unwrap();
    assert_eq!(robot.prepare().unwrap()["background"], "lab-table");
    // Out-of-arena commands never reach the arm.
    assert!(matches!(
        robot.pick([100.0, 20.0], 0.0),
        Err(RobotError::InvalidCommand(_))
    ));
    assert!(matches!(
        robot.place([-1.0, 20.0]),
        Err(RobotError::InvalidCommand(_))
    ));

    let reqs = b.requests();
    let paths: Vec<_> = reqs
        .iter()
        .map(|r| format!("{} {}", r.method, r.path))
        .collect();
    assert_eq!(
        paths,
        [
            "GET /v1/info",
            "GET /v1/cameras/1/image",
            "POST /v1/pick",
            "POST /v1/place",
            "POST /v1/reset",
            "POST /v1/park"
        ]
    );
    assert_eq!(
        body_json(&reqs[2]),
        serde_json::json!({"x": 10.0, "y": 20.0, "angle_rad": 0.5})
    );
    assert_eq!(
        body_json(&reqs[3]),
        serde_json::json!({"x": 30.0, "y": 40.0})
    );
    assert_eq!(reqs[2].header("content-type"), Some("application/json"));
}

#[test]
fn connection_refuses_bad_bridges() {
    // Unreachable.
    // Port 0 is never listening: connecting to it is refused at once, and no port is
    // borrowed that another test could take in the meantime.
    let port = 0;
    let e = HttpRobot::connect(BridgeConfig::new(format!("http://127.0.0.1:{port}"))).unwrap_err();
    assert!(matches!(e, RobotError::Unreachable { .. }), "{e}");
    // A singular homography.
    let b = bridge(info([0.0; 9]), Arc::new(AtomicBool::new(false)));
    let e = HttpRobot::connect(BridgeConfig::new(&b.url)).unwrap_err();
    assert!(matches!(e, RobotError::Calibration(_)), "{e}");
    assert!(e.to_string().contains("camera 0"), "{e}");
    // A protocol this worker does not speak.
    let mut v = info(ID);
    v["protocol"] = 2.into();
    let b = bridge(v, Arc::new(AtomicBool::new(false)));
    let e = HttpRobot::connect(BridgeConfig::new(&b.url)).unwrap_err();
    assert!(matches!(e, RobotError::Protocol { .. }), "{e}");
    // A robot id that cannot be part of a key.
    let mut v = info(ID);
    v["robot_id"] = "arm 1/x".into();
    let b = bridge(v, Arc::new(AtomicBool::new(false)));
    assert!(HttpRobot::connect(BridgeConfig::new(&b.url)).is_err());
    // Images of the wrong size.
    let mut v = info(ID);
    v["cameras"][0]["width"] = 32.into();
    v["cameras"][0]["arena_to_image"] =
        serde_json::json!([0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    let b = bridge(v, Arc::new(AtomicBool::new(false)));
    let mut robot = HttpRobot::connect(BridgeConfig::new(&b.url)).unwrap();
    let e = robot.capture(0).unwrap_err();
    assert!(
        e.to_string().contains("64x48") && e.to_string().contains("32x48"),
        "{e}"
    );
}

#[test]
fn a_robot_error_parks_the_arm_and_says_why() {
    let fail = Arc::new(AtomicBool::new(false));
    let b = bridge(info(ID), fail.clone());
    let server = FakeServer::start(|r| {
        if r.path.starts_with("/segment") {
            Response::json(
                503,
                serde_json::json!({"error":{"code":"not_ready","message":"no model"}}),
            )
        } else {
            Response::json(201, serde_json::json!({"id": 1}))
        }
    });
    let robot = HttpRobot::connect(BridgeConfig::new(&b.url)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = DaemonConfig {
        interactions: Some(2),
        policy: commonfate_worker::policy::PolicyConfig {
            primary_camera: 0,
            margin: 5.0,
            ..Default::default()
        },
        ..DaemonConfig::default()
    };
    let client = Client::new(ClientConfig::new(&server.url, None));
    let mut d = Daemon::new(robot, client, Spool::open(dir.path()).unwrap(), cfg).unwrap();
    // One good interaction through the bridge: 2 cameras x 3 stages, pick inside the margin.
    assert!(matches!(
        d.step().unwrap(),
        StepOutcome::Interacted { explored: true, .. }
    ));
    assert!(matches!(d.step().unwrap(), StepOutcome::Uploaded { .. }));
    let pick = b
        .requests()
        .into_iter()
        .find(|r| r.path == "/v1/pick")
        .unwrap();
    let v = body_json(&pick);
    let (x, y) = (v["x"].as_f64().unwrap(), v["y"].as_f64().unwrap());
    assert!(
        (5.0..=59.0).contains(&x) && (5.0..=43.0).contains(&y),
        "{v}"
    );
    assert_eq!(b.count("GET", "/v1/cameras/"), 6);

    fail.store(true, Ordering::SeqCst);
    let e = d.step().unwrap_err();
    assert!(matches!(e, WorkerError::Robot { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("pick") && msg.contains("joint 3 over torque") && msg.contains("parked"),
        "{msg}"
    );
    let last = b.requests().last().unwrap().clone();
    assert_eq!(
        (last.method.as_str(), last.path.as_str()),
        ("POST", "/v1/park")
    );
    // Nothing half-done was spooled.
    assert!(d.spool().is_empty().unwrap());
}
