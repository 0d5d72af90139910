//! The store layer: every SQL statement of the server lives under this module, and the blob
//! directory beside it. Handlers, the exporter and the training scheduler call the typed
//! functions here.
//!
//! The rows live in SQLite (the default: `DATA/commonfate.sqlite` + `-wal`, `-shm`, in WAL
//! mode with `synchronous=FULL` so an acknowledged upload survives power loss) or in
//! PostgreSQL (`--database-url postgres://…`), both through sqlx's `Any` driver, so every
//! statement is written once in the SQL both understand, with `$N` placeholders.
//! Each backend has its own migrations (`migrations/sqlite/`, `migrations/postgres/`),
//! embedded in the binary and applied by [`Store::open`] / [`Store::connect`]. The blobs live
//! in `DATA/blobs/`.

pub mod blobs;
pub mod copy;
pub mod interactions;
pub mod leases;
pub mod models;
pub mod testing;

use std::path::Path;
use std::sync::Arc;

use sqlx::AnyPool;
use sqlx::Executor;
use sqlx::any::AnyPoolOptions;

pub use blobs::{BlobError, BlobStore, sha256_hex};
pub use interactions::*;
pub use leases::Lease;
pub use models::*;

/// The SQLite migrations (`migrations/sqlite/`), embedded at compile time.
pub static SQLITE_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");
/// The PostgreSQL migrations (`migrations/postgres/`), embedded at compile time.
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// Which database engine holds the rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// An embedded SQLite file (the default).
    Sqlite,
    /// A PostgreSQL server.
    Postgres,
}

impl Backend {
    /// The backend a database URL names: `sqlite:` or `postgres:` / `postgresql:`.
    pub fn of_url(url: &str) -> Result<Backend, StoreError> {
        let scheme = url.split(':').next().unwrap_or("");
        match scheme {
            "sqlite" => Ok(Backend::Sqlite),
            "postgres" | "postgresql" => Ok(Backend::Postgres),
            _ => Err(StoreError::Url(format!(
                "{}: the database URL must start with sqlite: or postgres://",
                redact_url(url)
            ))),
        }
    }

    /// `sqlite` or `postgres`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }

    /// An aggregate joining the `expr` of a group's rows with commas.
    pub(crate) fn group_concat(self, expr: &str) -> String {
        match self {
            Backend::Sqlite => format!("group_concat({expr}, ',')"),
            Backend::Postgres => format!("string_agg({expr}, ',')"),
        }
    }

    fn migrator(self) -> &'static sqlx::migrate::Migrator {
        match self {
            Backend::Sqlite => &SQLITE_MIGRATOR,
            Backend::Postgres => &POSTGRES_MIGRATOR,
        }
    }
}

/// `url` with its password replaced by `***` (for logs and errors).
pub fn redact_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((userinfo, host)) => {
            let user = userinfo.split(':').next().unwrap_or("");
            let masked = if userinfo.contains(':') {
                format!("{user}:***")
            } else {
                user.to_string()
            };
            format!("{scheme}://{masked}@{host}{path}")
        }
        None => url.to_string(),
    }
}

/// Errors of the store layer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Database failure.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// A database URL this build cannot use.
    #[error("database URL {0}")]
    Url(String),
    /// A copy into a store that already holds rows.
    #[error("the destination store is not empty ({0}); copy into a new, empty database")]
    NotEmpty(String),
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
    pool: AnyPool,
    backend: Backend,
    blobs: BlobStore,
    // SQLite has one writer; taking the write path one at a time in-process avoids
    // SQLITE_BUSY on lock upgrades. Idempotency itself rests on the unique constraint
    // (`INSERT … ON CONFLICT DO NOTHING`), which also holds across processes and on
    // PostgreSQL, where writers do not queue here.
    write_lock: Option<Arc<tokio::sync::Mutex<()>>>,
}

impl Store {
    /// Opens (creating) the embedded SQLite store in `data_dir` and applies pending
    /// migrations.
    pub async fn open(data_dir: &Path) -> Result<Store, StoreError> {
        Store::connect(None, data_dir).await
    }

    /// [`Store::connect`] with the blobs in `blobs_url` (`s3://bucket/prefix`; `None`: the
    /// directory `data_dir/blobs`).
    pub async fn connect_with_blobs(
        database_url: Option<&str>,
        blobs_url: Option<&str>,
        data_dir: &Path,
    ) -> Result<Store, StoreError> {
        let blobs = match blobs_url {
            Some(url) => {
                let b = BlobStore::open_url(url)?;
                let probe = b.clone();
                tokio::task::spawn_blocking(move || probe.check())
                    .await
                    .map_err(|e| BlobError::Config(format!("checking {url}: {e}")))??;
                Some(b)
            }
            None => None,
        };
        Store::connect_inner(database_url, blobs, data_dir).await
    }

    /// Opens the store: rows in `database_url` (`sqlite:…` or `postgres://…`; `None` is the
    /// embedded `DATA/commonfate.sqlite`), blobs in `data_dir/blobs`. Applies pending
    /// migrations; on PostgreSQL several servers starting at once take turns (sqlx holds an
    /// advisory lock while it migrates).
    #[tracing::instrument(skip_all, fields(data = %data_dir.display()))]
    pub async fn connect(database_url: Option<&str>, data_dir: &Path) -> Result<Store, StoreError> {
        Store::connect_inner(database_url, None, data_dir).await
    }

    async fn connect_inner(
        database_url: Option<&str>,
        blobs: Option<BlobStore>,
        data_dir: &Path,
    ) -> Result<Store, StoreError> {
        sqlx::any::install_default_drivers();
        // A URL this build cannot use is refused before anything is created.
        if let Some(u) = database_url {
            Backend::of_url(u)?;
        }
        std::fs::create_dir_all(data_dir).map_err(|source| BlobError::Io {
            path: data_dir.to_path_buf(),
            source,
        })?;
        let url = match database_url {
            Some(u) => u.to_string(),
            None => sqlite_url(&data_dir.join("commonfate.sqlite"))?,
        };
        let backend = Backend::of_url(&url)?;
        // A SQLite file named by URL is created when missing, like the embedded default.
        let url = if backend == Backend::Sqlite && !url.contains("mode=") {
            let sep = if url.contains('?') { '&' } else { '?' };
            format!("{url}{sep}mode=rwc")
        } else {
            url
        };
        let pool = match backend {
            Backend::Sqlite => {
                AnyPoolOptions::new()
                    .max_connections(8)
                    .after_connect(|conn, _meta| {
                        Box::pin(async move {
                            // WAL + FULL: an acknowledged upload survives power loss.
                            conn.execute(
                                "PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL; \
                                 PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000;",
                            )
                            .await?;
                            Ok(())
                        })
                    })
                    .connect(&url)
                    .await?
            }
            Backend::Postgres => {
                AnyPoolOptions::new()
                    .max_connections(16)
                    .connect(&url)
                    .await?
            }
        };
        tracing::info!(database = %redact_url(&url), backend = backend.name(), "store");
        backend.migrator().run(&pool).await?;
        let blobs = match blobs {
            Some(b) => b,
            None => BlobStore::open(data_dir.join("blobs"))?,
        };
        tracing::info!(blobs = %blobs.describe(), "blob store");
        Ok(Store::from_parts(pool, backend, blobs))
    }

    /// Wraps an already migrated pool and a blob store.
    pub fn from_parts(pool: AnyPool, backend: Backend, blobs: BlobStore) -> Store {
        Store {
            pool,
            backend,
            blobs,
            write_lock: (backend == Backend::Sqlite).then(|| Arc::new(tokio::sync::Mutex::new(()))),
        }
    }

    /// The database engine.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Serialises in-process writers on SQLite; a no-op on PostgreSQL.
    async fn write_guard(&self) -> Option<tokio::sync::MutexGuard<'_, ()>> {
        match &self.write_lock {
            Some(l) => Some(l.lock().await),
            None => None,
        }
    }

    /// A transaction that will write. On SQLite it takes the write lock at `BEGIN
    /// IMMEDIATE`, waiting up to the busy timeout, so a read-then-write transaction never
    /// fails to upgrade its lock while another process writes.
    pub(crate) async fn begin_write(
        &self,
    ) -> Result<sqlx::Transaction<'static, sqlx::Any>, StoreError> {
        Ok(match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.pool.begin().await?,
        })
    }

    /// The connection pool.
    pub fn pool(&self) -> &AnyPool {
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

    /// Closes the pool (on SQLite, checkpointing the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// The `sqlite:` URL of a database file, created if missing.
fn sqlite_url(path: &Path) -> Result<String, StoreError> {
    let abs = std::path::absolute(path).map_err(|source| BlobError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let text = abs
        .to_str()
        .ok_or_else(|| StoreError::Url(format!("{}: the path is not UTF-8", abs.display())))?;
    // `?` and `#` would start the query or fragment of the URL.
    if text.contains(['?', '#', '%']) {
        return Err(StoreError::Url(format!(
            "{text}: the data directory's path may not contain ?, # or %"
        )));
    }
    Ok(format!("sqlite://{text}?mode=rwc"))
}

/// A SQL statement with `$N` placeholders, built piece by piece (sqlx's `QueryBuilder`
/// writes `?` for the `Any` driver, which PostgreSQL does not accept).
#[derive(Debug, Default)]
pub(crate) struct Sql {
    text: String,
    args: Vec<Arg>,
}

/// One bound value of a [`Sql`].
#[derive(Debug, Clone)]
pub(crate) enum Arg {
    Int(i64),
    Text(String),
}

impl From<i64> for Arg {
    fn from(v: i64) -> Self {
        Arg::Int(v)
    }
}

impl From<&str> for Arg {
    fn from(v: &str) -> Self {
        Arg::Text(v.to_string())
    }
}

impl From<String> for Arg {
    fn from(v: String) -> Self {
        Arg::Text(v)
    }
}

impl Sql {
    pub(crate) fn new(text: impl Into<String>) -> Sql {
        Sql {
            text: text.into(),
            args: Vec::new(),
        }
    }

    /// Appends literal SQL.
    pub(crate) fn push(&mut self, text: &str) -> &mut Sql {
        self.text.push_str(text);
        self
    }

    /// Appends a placeholder bound to `v`.
    pub(crate) fn bind(&mut self, v: impl Into<Arg>) -> &mut Sql {
        self.args.push(v.into());
        self.text.push_str(&format!("${}", self.args.len()));
        self
    }

    /// The statement, ready to run.
    pub(crate) fn query(&self) -> sqlx::query::Query<'_, sqlx::Any, sqlx::any::AnyArguments<'_>> {
        let mut q = sqlx::query(&self.text);
        for a in &self.args {
            q = match a {
                Arg::Int(v) => q.bind(*v),
                Arg::Text(v) => q.bind(v.as_str()),
            };
        }
        q
    }
}

#[cfg(test)]
mod url_tests {
    use super::*;

    #[test]
    fn urls_name_their_backend_and_passwords_stay_out_of_errors() {
        assert_eq!(
            Backend::of_url("sqlite:///x/y.db").unwrap(),
            Backend::Sqlite
        );
        assert_eq!(
            Backend::of_url("postgres://u:p@h/db").unwrap(),
            Backend::Postgres
        );
        assert_eq!(
            Backend::of_url("postgresql://h/db").unwrap(),
            Backend::Postgres
        );
        let err = Backend::of_url("mysql://root:hunter2@h/db")
            .unwrap_err()
            .to_string();
        assert!(err.contains("sqlite: or postgres://"), "{err}");
        assert!(!err.contains("hunter2"), "{err}");
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db?x=1"),
            "postgres://u:***@h:5432/db?x=1"
        );
        assert_eq!(redact_url("postgres://h/db"), "postgres://h/db");
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
    }

    #[test]
    fn sql_numbers_its_placeholders() {
        let mut s = Sql::new("SELECT 1 WHERE a = ");
        s.bind(3i64).push(" AND b = ").bind("x");
        assert_eq!(s.text, "SELECT 1 WHERE a = $1 AND b = $2");
        assert_eq!(s.args.len(), 2);
    }
}
