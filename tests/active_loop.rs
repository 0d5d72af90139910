//! End to end with the real binaries on 127.0.0.1: the server (tiny preset, retraining every
//! 50 labelled interactions) and two sim workers doing 100 interactions each, while a
//! checker keeps calling `POST /segment`.
//!
//! Midway the server is SIGKILLed and restarted on the same data directory and port; later
//! one worker is SIGKILLed and restarted on its spool. At the end:
//! - every interaction was stored exactly once: per worker run (the `robot-run-seq` keys),
//!   the stored sequence numbers are 0..n with no gap (nothing spooled was lost) and the
//!   runs that finished stored exactly their `--interactions`; keys are unique;
//! - at least 3 model versions exist (the scheduler trained and swapped while robots worked);
//! - `POST /segment` never answered a 5xx (connection errors while the server was down are
//!   expected and counted separately).

mod common;

use common::{all_keys, get_json, port_request as request, start_worker, stored, wait_until};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

/// Starts the server on `port` (0: a port the kernel picks, reported by the server) and
/// returns it with the port it listens on.
fn start_server(data: &Path, model: &Path, port: u16) -> (Child, u16) {
    common::spawn_training_server(data, model, port, 50, &[])
}

#[test]
fn two_sim_workers_retrain_and_survive_sigkill_of_server_and_worker() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let model = common::untrained_tiny_model(dir.path());
    // The first start takes any free port; the restart after SIGKILL asks for the same one.
    let (mut server, port) = start_server(&data, &model, 0);
    let spools = [dir.path().join("spool-1"), dir.path().join("spool-2")];
    let mut w1 = start_worker(port, 1, 100, &spools[0]);
    let mut w2 = start_worker(port, 2, 100, &spools[1]);

    // The checker: POST /segment all along; no answer may be a 5xx.
    let stop = Arc::new(AtomicBool::new(false));
    let (ok, down) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let png = common::test_scene_png();
    let checker = {
        let (stop, ok, down) = (stop.clone(), ok.clone(), down.clone());
        std::thread::spawn(move || {
            let mut versions = std::collections::BTreeSet::new();
            while !stop.load(Ordering::SeqCst) {
                match request(port, "POST", "/segment?max=5", Some("image/png"), &png) {
                    Ok((st, body)) => {
                        assert!(
                            st < 500,
                            "POST /segment answered {st}: {}",
                            String::from_utf8_lossy(&body)
                        );
                        if st == 200 {
                            let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
                            versions.insert(v["model_version"].as_str().unwrap().to_string());
                            ok.fetch_add(1, Ordering::SeqCst);
                        }
                    }
                    Err(_) => {
                        down.fetch_add(1, Ordering::SeqCst);
                    }
                }
                std::thread::sleep(Duration::from_millis(150));
            }
            versions
        })
    };

    let limit = Duration::from_secs(600);
    wait_until("40 stored interactions", limit, || stored(port) >= 40);
    server.kill().unwrap();
    server.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let (mut server, _) = start_server(&data, &model, port);
    wait_until("100 stored interactions", limit, || stored(port) >= 100);
    w1.kill().unwrap();
    w1.wait().unwrap();
    // The restarted worker drains its spool first, then does 10 more.
    let mut w1b = start_worker(port, 1, 10, &spools[0]);
    for (name, w) in [("worker 2", &mut w2), ("restarted worker 1", &mut w1b)] {
        let st = w.wait().unwrap();
        assert!(st.success(), "{name} exited with {st}");
    }
    // Let the scheduler finish what is due, then check.
    wait_until("the scheduler to settle", limit, || {
        let t = get_json(port, "/training?limit=1");
        let running = t["runs"][0]["state"] == "running";
        !running && t["pending"].as_i64().unwrap() < 50
    });
    stop.store(true, Ordering::SeqCst);
    let versions_seen = checker.join().expect("the checker saw a 5xx");

    let keys = all_keys(port);
    let unique: std::collections::BTreeSet<_> = keys.iter().collect();
    assert_eq!(unique.len(), keys.len(), "a key stored twice");
    // robot-run -> sequence numbers stored.
    let mut runs: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for k in &keys {
        let (run, seq) = k.rsplit_once('-').unwrap();
        runs.entry(run.to_string())
            .or_default()
            .push(seq.parse().unwrap());
    }
    assert_eq!(
        runs.len(),
        3,
        "two worker runs and one restart: {:?}",
        runs.keys()
    );
    for (run, seqs) in &mut runs {
        seqs.sort();
        let want: Vec<u64> = (0..seqs.len() as u64).collect();
        assert_eq!(seqs, &want, "run {run}: a spooled interaction was lost");
    }
    let by_robot = |r: &str| -> Vec<usize> {
        runs.iter()
            .filter(|(k, _)| k.starts_with(&format!("{r}-")))
            .map(|(_, v)| v.len())
            .collect()
    };
    assert_eq!(by_robot("sim-2"), vec![100], "worker 2 ran to the end");
    let mut w1_runs = by_robot("sim-1");
    w1_runs.sort();
    assert_eq!(w1_runs.len(), 2);
    assert!(
        w1_runs.contains(&10),
        "the restarted worker did its 10: {w1_runs:?}"
    );
    for s in &spools {
        let left = commonfate_worker::spool::Spool::open(s)
            .unwrap()
            .len()
            .unwrap();
        assert_eq!(left, 0, "spool {} not drained", s.display());
    }

    let models = get_json(port, "/models");
    let n_models = models["models"].as_array().unwrap().len();
    assert!(n_models >= 3, "only {n_models} model versions: {models}");
    assert!(ok.load(Ordering::SeqCst) > 0);
    assert!(
        versions_seen.len() >= 2,
        "the checker saw only {versions_seen:?}"
    );
    server.kill().unwrap();
    let _ = server.wait();
    eprintln!(
        "{} interactions, {n_models} versions, segment ok {} / down {}",
        keys.len(),
        ok.load(Ordering::SeqCst),
        down.load(Ordering::SeqCst)
    );
}
