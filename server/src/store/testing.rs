//! Stores for tests on every backend this machine offers: always SQLite with a blob
//! directory; PostgreSQL when `COMMONFATE_TEST_POSTGRES_URL` names a server the tests may
//! create databases on; and blobs in a bucket when `COMMONFATE_TEST_S3_URL` names one
//! (`s3://bucket`, with the `AWS_*` variables of its endpoint). `.ci/run` starts both
//! servers (scripts/start_postgres.sh, scripts/start_s3.sh). Each call gets fresh, migrated
//! databases and a fresh prefix in the bucket.

use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};

use std::collections::BTreeMap;

use commonfate_proto::mask::Rle;
use commonfate_proto::wire::InteractionMeta;
use sqlx::Connection;

use super::{NewInteraction, NewLabel, NewView, Store, redact_url, sha256_hex};
use crate::label::{ExampleKind, Outcome};

/// The variable naming the PostgreSQL server of the tests (`postgres://user:pw@host/db`;
/// the database in it is only used to create the tests' own).
pub const TEST_POSTGRES_ENV: &str = "COMMONFATE_TEST_POSTGRES_URL";

/// The variable naming the bucket of the tests (`s3://bucket`).
pub const TEST_S3_ENV: &str = "COMMONFATE_TEST_S3_URL";

/// A fresh `s3://bucket/prefix` in the tests' bucket, if one is configured.
pub fn fresh_s3_prefix() -> Option<String> {
    let bucket = std::env::var(TEST_S3_ENV).ok().filter(|s| !s.is_empty())?;
    Some(format!(
        "{}/t-{}",
        bucket.trim_end_matches('/'),
        unique_suffix('-')
    ))
}

/// `pid<sep>micros<sep>seq`: unique to this call among all test processes.
fn unique_suffix(sep: char) -> String {
    static SEQ: AtomicU32 = AtomicU32::new(0);
    let micros = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros())
        .unwrap_or(0);
    let seq = SEQ.fetch_add(1, Ordering::Relaxed);
    format!("{}{sep}{micros}{sep}{seq}", std::process::id())
}

/// The PostgreSQL server of the tests, if one is configured.
pub fn postgres_server() -> Option<String> {
    std::env::var(TEST_POSTGRES_ENV)
        .ok()
        .filter(|s| !s.is_empty())
}

/// A new empty database on the tests' PostgreSQL server; returns its URL.
///
/// # Panics
/// When the server named by [`TEST_POSTGRES_ENV`] cannot be reached: a configured backend
/// that does not answer fails the test instead of being skipped.
pub async fn fresh_postgres_database(server: &str) -> String {
    let name = format!("cf_test_{}", unique_suffix('_'));
    let mut admin = sqlx::PgConnection::connect(server)
        .await
        .unwrap_or_else(|e| {
            panic!(
                "{TEST_POSTGRES_ENV}={}: cannot connect: {e}",
                redact_url(server)
            )
        });
    sqlx::query(&format!("CREATE DATABASE {name}"))
        .execute(&mut admin)
        .await
        .unwrap_or_else(|e| panic!("CREATE DATABASE {name}: {e}"));
    admin.close().await.ok();
    let base = server.split(['?', '#']).next().unwrap_or(server);
    let (head, query) = (base, &server[base.len()..]);
    let authority_end = head.find("://").map(|i| i + 3).unwrap_or(0);
    let root = match head[authority_end..].find('/') {
        Some(i) => &head[..authority_end + i],
        None => head,
    };
    format!("{root}/{name}{query}")
}

/// One store per backend, each on fresh databases, with its blobs under `dir/<backend>`.
pub async fn stores(dir: &Path) -> Vec<Store> {
    let mut out = vec![
        Store::open(&dir.join("sqlite"))
            .await
            .expect("SQLite store in a temporary directory"),
    ];
    match postgres_server() {
        Some(server) => {
            let url = fresh_postgres_database(&server).await;
            out.push(
                Store::connect(Some(&url), &dir.join("postgres"))
                    .await
                    .unwrap_or_else(|e| panic!("{}: {e}", redact_url(&url))),
            );
        }
        None => eprintln!("{TEST_POSTGRES_ENV} is not set: the store tests ran on SQLite only"),
    }
    if let Some(blobs) = fresh_s3_prefix() {
        // The rows on PostgreSQL when there is one, the blobs in the bucket.
        let url = match postgres_server() {
            Some(server) => Some(fresh_postgres_database(&server).await),
            None => None,
        };
        out.push(
            Store::connect_with_blobs(url.as_deref(), Some(&blobs), &dir.join("bucket"))
                .await
                .unwrap_or_else(|e| panic!("{blobs}: {e}")),
        );
    }
    out
}

/// Per backend, two stores on one database, as two servers would open it.
pub async fn store_pairs(dir: &Path) -> Vec<(Store, Store)> {
    let sqlite = dir.join("sqlite");
    let mut out = vec![(
        Store::open(&sqlite).await.expect("SQLite store"),
        Store::open(&sqlite).await.expect("a second SQLite store"),
    )];
    if let Some(server) = postgres_server() {
        let url = fresh_postgres_database(&server).await;
        let blobs = dir.join("postgres");
        let a = Store::connect(Some(&url), &blobs).await;
        let b = Store::connect(Some(&url), &blobs).await;
        out.push((
            a.unwrap_or_else(|e| panic!("{}: {e}", redact_url(&url))),
            b.unwrap_or_else(|e| panic!("{}: {e}", redact_url(&url))),
        ));
    }
    out
}

fn meta(key: &str, robot: &str, bg: &str, t: u64) -> InteractionMeta {
    InteractionMeta {
        idempotency_key: key.into(),
        robot_id: robot.into(),
        model_version: Some("m1".into()),
        hypothesis: None,
        cameras: vec![commonfate_proto::wire::CameraMeta {
            camera: 0,
            pick_px: [10.0, 10.0],
            place_px: [20.0, 20.0],
        }],
        gripper_angle_rad: 0.0,
        started_at_ms: t,
        finished_at_ms: t + 5,
        tags: BTreeMap::from([("background".to_string(), bg.to_string())]),
    }
}

/// A one-camera interaction under idempotency key `key` whose pick and place labels are
/// both positive or both negative (content hash `c-<key>`), for store tests.
pub fn interaction(key: &str, robot: &str, bg: &str, t: u64, positive: bool) -> NewInteraction {
    let outcome = if positive {
        Outcome::Positive
    } else {
        Outcome::Negative
    };
    let label = |kind| NewLabel {
        kind,
        outcome,
        reason: "moved".into(),
        area: 1200,
        bbox: Some([1.0, 2.0, 30.0, 40.0]),
        rle: Some(Rle::empty(4, 4)),
        mask_sha256: Some(sha256_hex(format!("mask-{key}").as_bytes())),
        threshold: 12.0,
        noise_sigma: 1.5,
        labeler: "test".into(),
    };
    NewInteraction {
        meta: meta(key, robot, bg, t),
        content_sha256: format!("c-{key}"),
        received_at_ms: t + 10,
        views: vec![NewView {
            camera: 0,
            width: 4,
            height: 4,
            before_sha256: sha256_hex(b"b"),
            lifted_sha256: sha256_hex(b"l"),
            after_sha256: sha256_hex(b"a"),
            media_type: "image/png".into(),
            pick: [10.0, 10.0],
            place: [20.0, 20.0],
            labels: vec![label(ExampleKind::Pick), label(ExampleKind::Place)],
        }],
    }
}
