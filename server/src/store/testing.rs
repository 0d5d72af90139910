//! Stores for tests on every backend this machine offers: always SQLite in a directory,
//! and PostgreSQL when `COMMONFATE_TEST_POSTGRES_URL` names a server the tests may create
//! databases on (`.ci/run` starts one). Each call gets fresh, migrated databases.

use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};

use sqlx::Connection;

use super::{Store, redact_url};

/// The variable naming the PostgreSQL server of the tests (`postgres://user:pw@host/db`;
/// the database in it is only used to create the tests' own).
pub const TEST_POSTGRES_ENV: &str = "COMMONFATE_TEST_POSTGRES_URL";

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
    static SEQ: AtomicU32 = AtomicU32::new(0);
    let name = format!(
        "cf_test_{}_{}_{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros())
            .unwrap_or(0),
        SEQ.fetch_add(1, Ordering::Relaxed)
    );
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
