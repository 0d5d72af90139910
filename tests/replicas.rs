//! Two server replicas on one PostgreSQL database, end to end with the real binaries. With
//! a blob bucket (when `COMMONFATE_TEST_S3_URL` names one) each replica has a data
//! directory of its own, as on two machines, and fetches the model versions the other
//! trained from the bucket; without one they share a data directory (blobs and model
//! files). Each replica takes the uploads of one sim worker and `POST /segment` calls, and both may train (`--update-interval`), but only the holder of the training
//! lease does. Midway the leader is SIGKILLed; the other replica takes the lease over and
//! goes on training, then the killed one is restarted on its port and its worker drains its
//! spool into it. At the end:
//! - every interaction was stored exactly once (per worker run, sequence numbers 0..n);
//! - at least 3 model versions exist, one of them trained after the kill by the replica
//!   that took over;
//! - `POST /segment` never answered a 5xx on either replica, and both serve the version
//!   the database marks active.
//!
//! Runs when `COMMONFATE_TEST_POSTGRES_URL` names a PostgreSQL server (`.ci/run` starts
//! one with scripts/start_postgres.sh); skipped otherwise.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use common::{all_keys, get_json, port_request, start_worker, stored, wait_until};

fn start_replica(
    data: &Path,
    model: &Path,
    db: &str,
    blobs: Option<&str>,
    port: u16,
) -> (Child, u16) {
    let mut extra = vec!["--database-url", db];
    if let Some(b) = blobs {
        extra.extend(["--blobs", b]);
    }
    common::spawn_training_server(data, model, port, 40, &extra)
}

fn role(port: u16) -> Option<String> {
    port_request(port, "GET", "/healthz", None, b"")
        .ok()
        .and_then(|(_, b)| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["training"].as_str().map(str::to_string))
}

fn served_version(port: u16, png: &[u8]) -> Option<String> {
    let (st, body) = port_request(port, "POST", "/segment?max=1", Some("image/png"), png).ok()?;
    (st == 200).then(|| {
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        v["model_version"].as_str().unwrap().to_string()
    })
}

fn succeeded_runs(port: u16) -> Vec<serde_json::Value> {
    get_json(port, "/training?limit=100")["runs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["state"] == "succeeded")
        .cloned()
        .collect()
}

#[test]
fn two_replicas_share_the_work_and_training_moves_when_the_leader_is_killed() {
    let Some(server) = commonfate_server::store::testing::postgres_server() else {
        eprintln!("COMMONFATE_TEST_POSTGRES_URL is not set: the replica test is skipped");
        return;
    };
    let db = tokio::runtime::Runtime::new().unwrap().block_on(
        commonfate_server::store::testing::fresh_postgres_database(&server),
    );
    let blobs = common::replicas_bucket();
    let blobs = blobs.as_deref();
    let dir = tempfile::tempdir().unwrap();
    let (data_a, data_b) = match blobs {
        Some(_) => (dir.path().join("data-a"), dir.path().join("data-b")),
        None => (dir.path().join("data"), dir.path().join("data")),
    };
    let model = common::untrained_tiny_model(dir.path());
    // The first replica registers --model; the second finds it stored.
    let (a, port_a) = start_replica(&data_a, &model, &db, blobs, 0);
    let (b, port_b) = start_replica(&data_b, &model, &db, blobs, 0);
    let data_of = BTreeMap::from([(port_a, data_a.clone()), (port_b, data_b.clone())]);
    let mut replicas = BTreeMap::from([(port_a, a), (port_b, b)]);
    let limit = Duration::from_secs(600);
    wait_until("one leader", Duration::from_secs(30), || {
        let roles: Vec<_> = [port_a, port_b].iter().map(|&p| role(p)).collect();
        roles
            .iter()
            .filter(|r| r.as_deref() == Some("leader"))
            .count()
            == 1
            && roles
                .iter()
                .filter(|r| r.as_deref() == Some("standby"))
                .count()
                == 1
    });
    let spools = [dir.path().join("spool-1"), dir.path().join("spool-2")];
    let mut w1 = start_worker(port_a, 1, 80, &spools[0]);
    let mut w2 = start_worker(port_b, 2, 80, &spools[1]);

    // The checker: POST /segment on both replicas all along; no answer may be a 5xx.
    let stop = Arc::new(AtomicBool::new(false));
    let png = Arc::new(common::test_scene_png());
    let checker = {
        let (stop, png) = (stop.clone(), png.clone());
        std::thread::spawn(move || {
            let (mut ok, mut down) = (0usize, 0usize);
            while !stop.load(Ordering::SeqCst) {
                for port in [port_a, port_b] {
                    match port_request(port, "POST", "/segment?max=5", Some("image/png"), &png) {
                        Ok((st, body)) => {
                            assert!(
                                st < 500,
                                "POST /segment on {port} answered {st}: {}",
                                String::from_utf8_lossy(&body)
                            );
                            ok += usize::from(st == 200);
                        }
                        Err(_) => down += 1,
                    }
                }
                std::thread::sleep(Duration::from_millis(150));
            }
            (ok, down)
        })
    };

    wait_until("a first trained version", limit, || {
        !succeeded_runs(port_a).is_empty()
    });
    let leader = *[port_a, port_b]
        .iter()
        .find(|&&p| role(p).as_deref() == Some("leader"))
        .expect("a leader");
    let other = if leader == port_a { port_b } else { port_a };
    let runs_before_kill = succeeded_runs(other).len();
    let mut killed = replicas.remove(&leader).unwrap();
    killed.kill().unwrap(); // SIGKILL: the lease is not given up, it expires
    killed.wait().unwrap();
    wait_until(
        "the other replica to take the lease",
        Duration::from_secs(40),
        || role(other).as_deref() == Some("leader"),
    );
    // Restart the killed one on its port: it stands by, and its worker's spool drains into it.
    let (restarted, _) = start_replica(&data_of[&leader], &model, &db, blobs, leader);
    replicas.insert(leader, restarted);
    assert_eq!(role(leader).as_deref(), Some("standby"));
    for (name, w) in [("worker 1", &mut w1), ("worker 2", &mut w2)] {
        let st = w.wait().unwrap();
        assert!(st.success(), "{name} exited with {st}");
    }
    wait_until("160 stored interactions", limit, || stored(other) >= 160);
    wait_until("a version trained after the kill", limit, || {
        let t = get_json(other, "/training?limit=1");
        t["runs"][0]["state"] != "running" && succeeded_runs(other).len() > runs_before_kill
    });
    let active = get_json(other, "/models")["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["active"] == true)
        .map(|m| m["version"].as_str().unwrap().to_string())
        .expect("an active version");
    wait_until(
        "both replicas to serve the active version",
        Duration::from_secs(20),
        || {
            [port_a, port_b]
                .iter()
                .all(|&p| served_version(p, &png).as_deref() == Some(active.as_str()))
        },
    );
    stop.store(true, Ordering::SeqCst);
    let (ok, down) = checker.join().expect("the checker saw a 5xx");

    let keys = all_keys(other);
    let unique: BTreeSet<_> = keys.iter().collect();
    assert_eq!(unique.len(), keys.len(), "a key stored twice");
    assert_eq!(keys.len(), 160, "every interaction of both workers, once");
    let mut runs: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for k in &keys {
        let (run, seq) = k.rsplit_once('-').unwrap();
        runs.entry(run.to_string())
            .or_default()
            .push(seq.parse().unwrap());
    }
    assert_eq!(runs.len(), 2, "{:?}", runs.keys());
    for (run, seqs) in &mut runs {
        seqs.sort();
        assert_eq!(seqs, &(0..80).collect::<Vec<u64>>(), "run {run}");
    }
    for s in &spools {
        let left = commonfate_worker::spool::Spool::open(s)
            .unwrap()
            .len()
            .unwrap();
        assert_eq!(left, 0, "spool {} not drained", s.display());
    }
    let n_models = get_json(leader, "/models")["models"]
        .as_array()
        .unwrap()
        .len();
    assert!(n_models >= 3, "only {n_models} model versions");
    if blobs.is_some() {
        // Each replica loaded versions the other one trained, from the bucket.
        for d in [&data_a, &data_b] {
            let here = std::fs::read_dir(d.join("models")).unwrap().count();
            assert!(here >= 2, "{} holds {here} versions", d.display());
        }
    }
    assert!(ok > 0);
    for (_, mut r) in replicas {
        r.kill().unwrap();
        let _ = r.wait();
    }
    eprintln!(
        "{} interactions, {n_models} versions, segment ok {ok} / down {down}",
        keys.len()
    );
}
