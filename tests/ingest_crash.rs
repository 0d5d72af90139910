//! Crash test of the ingest path: SIGKILL the real server binary during a stream of
//! concurrent uploads, restart it on the same data directory, and check that
//! - every stored row's images and masks are served (its blobs exist),
//! - every blob under its final name is complete (its bytes hash to its name),
//! - re-sending every upload (acknowledged or not) completes the set with no duplicates.
//!
//! Once on the embedded SQLite store with one server, and once with two replicas on one
//! PostgreSQL database (when `COMMONFATE_TEST_POSTGRES_URL` names a server: `.ci/run`
//! starts one): uploads go to both, one replica is killed, and in the re-send every
//! upload goes to both replicas at the same moment, so each key arrives twice at once.
//!
//! Talks plain HTTP/1.0 over std sockets (no client dependency).

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

use common::{all_interactions, request, spawn_server};
use commonfate_server::store::sha256_hex;
use commonfate_server::synth::{SynthInteraction, multipart_body};

/// Where a server keeps its rows and blobs (`None`: SQLite and the blob directory).
#[derive(Clone, Copy)]
struct Stores<'a> {
    database: Option<&'a str>,
    blobs: Option<&'a str>,
}

fn start(data: &Path, stores: Stores) -> (Child, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_commonfate"));
    cmd.args(["serve", "--data"])
        .arg(data)
        .args(["--addr", "127.0.0.1:0"]);
    if let Some(url) = stores.database {
        cmd.args(["--database-url", url]);
    }
    if let Some(url) = stores.blobs {
        cmd.args(["--blobs", url]);
    }
    spawn_server(&mut cmd)
}

fn upload(addr: &str, s: &SynthInteraction) -> std::io::Result<u16> {
    let boundary = "crashtestboundary";
    let body = multipart_body(&s.parts(), boundary);
    Ok(request(
        addr,
        "POST",
        "/interactions",
        Some(&format!("multipart/form-data; boundary={boundary}")),
        &body,
    )?
    .0)
}

#[test]
fn sigkill_during_uploads_loses_nothing_and_duplicates_nothing() {
    crash_and_resend(
        Stores {
            database: None,
            blobs: None,
        },
        1,
    );
}

#[test]
fn two_replicas_on_postgres_lose_nothing_when_one_is_killed_and_store_each_key_once() {
    let Some(server) = commonfate_server::store::testing::postgres_server() else {
        eprintln!(
            "COMMONFATE_TEST_POSTGRES_URL is not set: the PostgreSQL replica test is skipped"
        );
        return;
    };
    let url = tokio::runtime::Runtime::new().unwrap().block_on(
        commonfate_server::store::testing::fresh_postgres_database(&server),
    );
    let blobs = common::replicas_bucket();
    crash_and_resend(
        Stores {
            database: Some(&url),
            blobs: blobs.as_deref(),
        },
        2,
    );
}

/// Uploads to `replicas` servers on one data directory and `stores`, SIGKILLs the first
/// a third of the way, restarts it, and checks and completes the set.
fn crash_and_resend(stores: Stores, replicas: usize) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    const N: usize = 36;
    let uploads: Arc<Vec<SynthInteraction>> = Arc::new(
        (0..N as u64)
            .map(|i| SynthInteraction::generate(1000 + i, 2, 200, 150))
            .collect(),
    );

    let mut servers: Vec<(Child, String)> = (0..replicas).map(|_| start(&data, stores)).collect();
    let addrs: Vec<String> = servers.iter().map(|(_, a)| a.clone()).collect();
    let acked = Arc::new(Mutex::new(BTreeSet::new()));
    let next = Arc::new(AtomicUsize::new(0));
    let threads: Vec<_> = (0..3)
        .map(|_| {
            let (uploads, acked, next, addrs) =
                (uploads.clone(), acked.clone(), next.clone(), addrs.clone());
            std::thread::spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= N {
                        return;
                    }
                    match upload(&addrs[i % addrs.len()], &uploads[i]) {
                        Ok(201) => {
                            acked.lock().unwrap().insert(i);
                        }
                        Ok(other) => panic!("upload {i}: status {other}"),
                        Err(_) => {} // the server died under us: unacknowledged
                    }
                }
            })
        })
        .collect();
    // Kill once a third is acknowledged, while the other uploads are in flight.
    let deadline = Instant::now() + Duration::from_secs(120);
    while acked.lock().unwrap().len() < N / 3 {
        assert!(Instant::now() < deadline, "uploads too slow");
        std::thread::sleep(Duration::from_millis(5));
    }
    servers[0].0.kill().unwrap(); // SIGKILL
    servers[0].0.wait().unwrap();
    for t in threads {
        t.join().unwrap();
    }
    let acked_before = acked.lock().unwrap().clone();
    assert!(acked_before.len() < N, "the kill must interrupt the stream");

    servers[0] = start(&data, stores);
    let addrs: Vec<String> = servers.iter().map(|(_, a)| a.clone()).collect();
    let addr = addrs[0].clone();
    // Every stored row is complete: its images and masks are served.
    let stored = all_interactions(&addr);
    assert!(
        stored.len() >= acked_before.len(),
        "an acknowledged upload was lost"
    );
    for rec in &stored {
        let id = rec["id"].as_u64().unwrap();
        for cam in 0..2 {
            for name in ["before", "lifted", "after", "pick_mask", "place_mask"] {
                let (st, body) = request(
                    &addr,
                    "GET",
                    &format!("/interactions/{id}/cameras/{cam}/{name}"),
                    None,
                    b"",
                )
                .unwrap();
                assert_eq!(st, 200, "interaction {id} camera {cam} {name}");
                assert!(!body.is_empty());
            }
        }
    }
    // No blob under its final name is half-written (in a bucket a PUT is atomic; the
    // images and masks of every row were served above).
    let blobs = data.join("blobs");
    let mut n_blobs = usize::from(stores.blobs.is_some());
    for shard in std::fs::read_dir(&blobs).into_iter().flatten() {
        let shard = shard.unwrap();
        if shard.file_name() == "tmp" {
            continue;
        }
        for f in std::fs::read_dir(shard.path()).unwrap() {
            let f = f.unwrap();
            let bytes = std::fs::read(f.path()).unwrap();
            assert_eq!(
                sha256_hex(&bytes),
                f.file_name().to_string_lossy(),
                "blob content does not match its name"
            );
            n_blobs += 1;
        }
    }
    assert!(n_blobs > 0);

    // Re-send everything, each upload to every replica at the same moment: acknowledged
    // ones answer 200 everywhere; of the rest, at most one replica creates (201).
    for (i, u) in uploads.iter().enumerate() {
        let statuses: Vec<u16> = std::thread::scope(|sc| {
            let sends: Vec<_> = addrs
                .iter()
                .map(|a| sc.spawn(move || upload(a, u).unwrap()))
                .collect();
            sends.into_iter().map(|h| h.join().unwrap()).collect()
        });
        if acked_before.contains(&i) {
            assert!(
                statuses.iter().all(|&st| st == 200),
                "acknowledged upload {i} re-sent: {statuses:?}"
            );
        } else {
            assert!(
                statuses.iter().all(|&st| st == 200 || st == 201),
                "upload {i}: {statuses:?}"
            );
            assert!(
                statuses.iter().filter(|&&st| st == 201).count() <= 1,
                "upload {i} created twice: {statuses:?}"
            );
        }
    }
    let stored = all_interactions(&addr);
    assert_eq!(stored.len(), N, "exactly one row per upload");
    let keys: BTreeSet<String> = stored
        .iter()
        .map(|r| r["meta"]["idempotency_key"].as_str().unwrap().to_string())
        .collect();
    let want: BTreeSet<String> = uploads
        .iter()
        .map(|u| u.meta.idempotency_key.clone())
        .collect();
    assert_eq!(keys, want);
    for other in &addrs[1..] {
        assert_eq!(
            all_interactions(other).len(),
            N,
            "replica {other} sees every row"
        );
    }
    for (mut child, _) in servers {
        child.kill().unwrap();
        child.wait().unwrap();
    }
}
