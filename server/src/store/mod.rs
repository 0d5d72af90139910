//! The store layer: every SQL statement of the server lives under this module, and the blob
//! directory beside it. Handlers, the exporter and (later) the training scheduler call the
//! typed functions here.
//!
//! Layout of the data directory: `DATA/commonfate.sqlite` (+ `-wal`, `-shm`) and
//! `DATA/blobs/`. SQLite runs in WAL mode with `synchronous=FULL` so an acknowledged upload
//! survives power loss, not just a process crash. Migrations from `migrations/` are
//! embedded in the binary and applied by [`Store::open`].

pub mod blobs;
pub mod interactions;
pub mod models;

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

pub use blobs::{BlobError, BlobStore, sha256_hex};
pub use interactions::*;
pub use models::*;

/// The migrations of `migrations/`, embedded at compile time.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Errors of the store layer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite failure.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// Migration failure at start-up.
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// Blob directory failure.
    #[error(transparent)]
    Blob(#[from] BlobError),
    /// A stored row that does not parse (a bug or a hand-edited database).
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

/// Database pool + blob directory. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    blobs: BlobStore,
    // SQLite has one writer; taking the write path one at a time in-process avoids
    // SQLITE_BUSY on lock upgrades and keeps the idempotency check + insert atomic.
    write_lock: Arc<tokio::sync::Mutex<()>>,
}

impl Store {
    /// Opens (creating) the store in `data_dir` and applies pending migrations.
    #[tracing::instrument(skip_all, fields(data = %data_dir.display()))]
    pub async fn open(data_dir: &Path) -> Result<Store, StoreError> {
        std::fs::create_dir_all(data_dir).map_err(|source| BlobError::Io {
            path: data_dir.to_path_buf(),
            source,
        })?;
        let db = data_dir.join("commonfate.sqlite");
        let opts = SqliteConnectOptions::from_str("sqlite:")?
            .filename(&db)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(opts)
            .await?;
        MIGRATOR.run(&pool).await?;
        let blobs = BlobStore::open(data_dir.join("blobs"))?;
        Ok(Store::from_parts(pool, blobs))
    }

    /// Wraps an already migrated pool (tests: `#[sqlx::test]`) and a blob store.
    pub fn from_parts(pool: SqlitePool, blobs: BlobStore) -> Store {
        Store {
            pool,
            blobs,
            write_lock: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// The connection pool.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The blob directory.
    pub fn blobs(&self) -> &BlobStore {
        &self.blobs
    }

    /// Cheap liveness check of the database.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Closes the pool (checkpointing the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}
