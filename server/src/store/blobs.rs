//! Content-addressed blobs, named by the sha256 of their bytes, in a local directory (the
//! default) or an S3-compatible bucket (`--blobs s3://bucket/prefix`).
//!
//! In a directory, `DIR/ab/abcdef…`: a blob is written to `DIR/tmp/<random>`, fsynced,
//! renamed to its final name and the shard directory fsynced, so a blob visible under its
//! final name is always complete (rename is atomic) and survives a crash once `put_many`
//! returns. In a bucket, `PREFIX/ab/abcdef…`: an object PUT is atomic and durable once
//! acknowledged. Either way `put_many` returns only when every blob is durable, so the row
//! that names them is committed after them, and writing a blob that already exists is a
//! no-op: identical content has an identical name.
//!
//! The methods block: call them from blocking threads (`spawn_blocking`), never on an async
//! worker. A bucket's requests run on the tokio runtime the store was opened on.

use std::collections::BTreeSet;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use object_store::{ObjectStore, ObjectStoreExt};

use sha2::{Digest, Sha256};

/// Errors of the blob store.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// Filesystem failure.
    #[error("blob store i/o at {path}: {source}")]
    Io {
        /// Where.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A name that is not 64 lowercase hex digits.
    #[error("invalid blob name {0:?}")]
    InvalidName(String),
    /// Object store (bucket) failure.
    #[error("blob store {url}: {source}")]
    Remote {
        /// The bucket and prefix.
        url: String,
        /// Why.
        source: object_store::Error,
    },
    /// A `--blobs` location this build cannot use.
    #[error("blob store {0}")]
    Config(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BlobError + '_ {
    move |source| BlobError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in d {
        use std::fmt::Write as _;
        let _ = write!(s, "{b:02x}");
    }
    s
}

fn valid_name(name: &str) -> bool {
    name.len() == 64
        && name
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// A temp file older than this in `DIR/tmp` is a leftover of a crash, not an upload in
/// progress (by this or another server sharing the directory), and is removed at open.
pub const TEMP_FILE_MAX_AGE: Duration = Duration::from_secs(600);

/// The blob store. Cheap to clone.
#[derive(Debug, Clone)]
pub struct BlobStore {
    inner: Inner,
}

#[derive(Debug, Clone)]
enum Inner {
    Dir {
        root: PathBuf,
    },
    Bucket {
        store: Arc<dyn ObjectStore>,
        /// `s3://bucket/prefix`, for messages.
        url: String,
        /// Object name prefix, without a trailing `/` (may be empty).
        prefix: String,
        runtime: tokio::runtime::Handle,
    },
}

impl BlobStore {
    /// Opens (creating) the blob directory at `root`, and removes temp files left by a crash.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, BlobError> {
        let root = root.into();
        let tmp = root.join("tmp");
        fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let now = SystemTime::now();
        for entry in fs::read_dir(&tmp).map_err(io(&tmp))? {
            let entry = entry.map_err(io(&tmp))?;
            // Half-written files of an interrupted upload: never referenced by any row. A
            // recent one may be another server's upload in progress.
            let old = entry
                .metadata()
                .and_then(|m| m.modified())
                .map(|t| now.duration_since(t).unwrap_or_default() > TEMP_FILE_MAX_AGE)
                .unwrap_or(true);
            if old {
                let _ = fs::remove_file(entry.path());
            }
        }
        Ok(BlobStore {
            inner: Inner::Dir { root },
        })
    }

    /// Opens the bucket of `url` (`s3://bucket` or `s3://bucket/prefix`). Endpoint, region
    /// and credentials come from the environment (`AWS_ENDPOINT`, `AWS_DEFAULT_REGION`,
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_ALLOW_HTTP=true` for a plain-HTTP
    /// endpoint). Must be called on a tokio runtime; its requests run there.
    pub fn open_url(url: &str) -> Result<Self, BlobError> {
        let Some(rest) = url.strip_prefix("s3://") else {
            return Err(BlobError::Config(format!(
                "{url}: --blobs takes s3://bucket/prefix (without it the blobs are in DATA/blobs)"
            )));
        };
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(BlobError::Config(format!("{url}: no bucket name")));
        }
        let runtime = tokio::runtime::Handle::try_current()
            .map_err(|_| BlobError::Config(format!("{url}: a bucket needs a tokio runtime")))?;
        let store = object_store::aws::AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .build()
            .map_err(|source| BlobError::Remote {
                url: url.to_string(),
                source,
            })?;
        Ok(BlobStore {
            inner: Inner::Bucket {
                store: Arc::new(store),
                url: url.trim_end_matches('/').to_string(),
                prefix: prefix.trim_matches('/').to_string(),
                runtime,
            },
        })
    }

    /// Checks that the store answers: a bucket that does not exist or refuses the
    /// credentials fails here, at start-up, instead of at the first upload.
    pub fn check(&self) -> Result<(), BlobError> {
        match &self.inner {
            Inner::Dir { .. } => Ok(()),
            Inner::Bucket { .. } => {
                let probe = sha256_hex(b"commonfate blob store probe");
                self.put_many(&[(probe.as_str(), b"commonfate blob store probe")])?;
                match self.get(&probe)? {
                    Some(_) => Ok(()),
                    None => Err(BlobError::Config(format!(
                        "{}: a blob just written cannot be read back",
                        self.describe()
                    ))),
                }
            }
        }
    }

    /// The directory, for a local store.
    pub fn root(&self) -> Option<&Path> {
        match &self.inner {
            Inner::Dir { root } => Some(root),
            Inner::Bucket { .. } => None,
        }
    }

    /// Whether the blobs are in a bucket (shared by every server on it) rather than a
    /// directory.
    pub fn is_bucket(&self) -> bool {
        matches!(self.inner, Inner::Bucket { .. })
    }

    /// Where the blobs are: the directory or `s3://bucket/prefix`.
    pub fn describe(&self) -> String {
        match &self.inner {
            Inner::Dir { root } => root.display().to_string(),
            Inner::Bucket { url, .. } => url.clone(),
        }
    }

    /// Path of the blob `name` in a local store (which may not exist).
    pub fn path(&self, name: &str) -> Result<PathBuf, BlobError> {
        if !valid_name(name) {
            return Err(BlobError::InvalidName(name.to_string()));
        }
        match &self.inner {
            Inner::Dir { root } => Ok(root.join(&name[..2]).join(name)),
            Inner::Bucket { url, .. } => Err(BlobError::Config(format!(
                "{url}: blobs in a bucket have no local path"
            ))),
        }
    }

    fn object(prefix: &str, name: &str) -> Result<object_store::path::Path, BlobError> {
        if !valid_name(name) {
            return Err(BlobError::InvalidName(name.to_string()));
        }
        let key = if prefix.is_empty() {
            format!("{}/{name}", &name[..2])
        } else {
            format!("{prefix}/{}/{name}", &name[..2])
        };
        Ok(object_store::path::Path::from(key))
    }

    /// Whether the blob exists.
    pub fn contains(&self, name: &str) -> bool {
        match &self.inner {
            Inner::Dir { .. } => self.path(name).map(|p| p.is_file()).unwrap_or(false),
            Inner::Bucket {
                store,
                prefix,
                runtime,
                ..
            } => Self::object(prefix, name)
                .map(|loc| runtime.block_on(store.head(&loc)).is_ok())
                .unwrap_or(false),
        }
    }

    /// Reads a blob; `Ok(None)` if absent.
    pub fn get(&self, name: &str) -> Result<Option<Vec<u8>>, BlobError> {
        match &self.inner {
            Inner::Dir { .. } => {
                let path = self.path(name)?;
                match fs::read(&path) {
                    Ok(b) => Ok(Some(b)),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(io(&path)(e)),
                }
            }
            Inner::Bucket {
                store,
                url,
                prefix,
                runtime,
            } => {
                let loc = Self::object(prefix, name)?;
                let got = runtime.block_on(async {
                    match store.get(&loc).await {
                        Ok(r) => r.bytes().await.map(Some),
                        Err(object_store::Error::NotFound { .. }) => Ok(None),
                        Err(e) => Err(e),
                    }
                });
                got.map(|b| b.map(|b| b.to_vec())).map_err(remote(url))
            }
        }
    }

    /// Durably stores one blob and returns its name.
    pub fn put(&self, bytes: &[u8]) -> Result<String, BlobError> {
        let name = sha256_hex(bytes);
        self.put_many(&[(name.as_str(), bytes)])?;
        Ok(name)
    }

    /// Durably stores blobs whose names the caller computed with [`sha256_hex`]. In a
    /// directory, all data is fsynced before any rename, then each touched shard directory
    /// is fsynced once: one fsync per new blob plus one per shard. In a bucket, the PUTs run
    /// at once and all are acknowledged before it returns.
    pub fn put_many(&self, blobs: &[(&str, &[u8])]) -> Result<(), BlobError> {
        match &self.inner {
            Inner::Dir { root } => put_many_dir(self, root, blobs),
            Inner::Bucket {
                store,
                url,
                prefix,
                runtime,
            } => {
                let mut seen = BTreeSet::new();
                let mut puts = Vec::new();
                for (name, bytes) in blobs {
                    let loc = Self::object(prefix, name)?;
                    if seen.insert(name.to_string()) {
                        puts.push((loc, bytes.to_vec()));
                    }
                }
                runtime
                    .block_on(async {
                        let mut set = tokio::task::JoinSet::new();
                        for (loc, bytes) in puts {
                            let store = store.clone();
                            set.spawn(async move {
                                store.put(&loc, object_store::PutPayload::from(bytes)).await
                            });
                        }
                        let mut first_error = None;
                        while let Some(done) = set.join_next().await {
                            match done {
                                Ok(Ok(_)) => {}
                                Ok(Err(e)) => {
                                    first_error.get_or_insert(e);
                                }
                                Err(join) => {
                                    first_error.get_or_insert(object_store::Error::Generic {
                                        store: "S3",
                                        source: Box::new(join),
                                    });
                                }
                            }
                        }
                        first_error.map_or(Ok(()), Err)
                    })
                    .map_err(remote(url))
            }
        }
    }
}

fn remote(url: &str) -> impl FnOnce(object_store::Error) -> BlobError + '_ {
    move |source| BlobError::Remote {
        url: url.to_string(),
        source,
    }
}

fn put_many_dir(store: &BlobStore, root: &Path, blobs: &[(&str, &[u8])]) -> Result<(), BlobError> {
    let mut pending: Vec<(PathBuf, PathBuf)> = Vec::new();
    let mut seen = BTreeSet::new();
    let result = (|| {
        for (name, bytes) in blobs {
            let final_path = store.path(name)?;
            if !seen.insert(name.to_string()) || final_path.is_file() {
                continue;
            }
            let tmp = root.join("tmp").join(format!(
                "{}-{}-{}",
                &name[..16],
                std::process::id(),
                rand::random::<u64>()
            ));
            let mut f = File::create(&tmp).map_err(io(&tmp))?;
            // Registered before writing so a failed write still removes the temp file.
            pending.push((tmp.clone(), final_path));
            f.write_all(bytes).map_err(io(&tmp))?;
            f.sync_all().map_err(io(&tmp))?;
        }
        let mut shards = BTreeSet::new();
        for (tmp, final_path) in pending.drain(..) {
            let shard = final_path
                .parent()
                .expect("blob path has a shard dir; this is a bug");
            if !shard.is_dir() {
                fs::create_dir_all(shard).map_err(io(shard))?;
                shards.insert(root.to_path_buf());
            }
            fs::rename(&tmp, &final_path).map_err(io(&final_path))?;
            shards.insert(shard.to_path_buf());
        }
        for dir in shards {
            File::open(&dir)
                .and_then(|d| d.sync_all())
                .map_err(io(&dir))?;
        }
        Ok(())
    })();
    for (tmp, _) in pending {
        let _ = fs::remove_file(tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_bucket_stores_reads_and_dedupes_like_the_directory() {
        let Some(url) = crate::store::testing::fresh_s3_prefix() else {
            eprintln!("COMMONFATE_TEST_S3_URL is not set: the bucket test is skipped");
            return;
        };
        let store = BlobStore::open_url(&url).unwrap();
        let described = store.describe();
        tokio::task::spawn_blocking(move || {
            store.check().unwrap();
            let a = store.put(b"hello").unwrap();
            assert_eq!(store.put(b"hello").unwrap(), a);
            assert_eq!(store.get(&a).unwrap().unwrap(), b"hello");
            assert!(store.contains(&a));
            let b = sha256_hex(b"other");
            assert!(!store.contains(&b));
            assert_eq!(store.get(&b).unwrap(), None);
            let many: Vec<(String, Vec<u8>)> = (0..20u8)
                .map(|i| (sha256_hex(&[i; 100]), vec![i; 100]))
                .collect();
            let refs: Vec<(&str, &[u8])> = many
                .iter()
                .map(|(n, b)| (n.as_str(), b.as_slice()))
                .collect();
            store.put_many(&refs).unwrap();
            for (n, b) in &many {
                assert_eq!(store.get(n).unwrap().as_ref(), Some(b));
            }
            assert!(matches!(
                store.get("../etc/passwd"),
                Err(BlobError::InvalidName(_))
            ));
            assert!(store.root().is_none() && store.path(&a).is_err());
        })
        .await
        .unwrap();
        assert!(described.starts_with("s3://"), "{described}");
        assert!(matches!(
            BlobStore::open_url("/some/dir"),
            Err(BlobError::Config(_))
        ));
    }

    #[tokio::test]
    async fn a_bucket_that_does_not_exist_fails_the_check() {
        let Some(url) = crate::store::testing::fresh_s3_prefix() else {
            return;
        };
        let missing = format!("s3://no-such-bucket-{}", std::process::id());
        let _ = url;
        let store = BlobStore::open_url(&missing).unwrap();
        let err = tokio::task::spawn_blocking(move || store.check())
            .await
            .unwrap()
            .unwrap_err();
        assert!(matches!(err, BlobError::Remote { .. }), "{err}");
    }

    #[test]
    fn put_get_dedupe_and_names() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path()).unwrap();
        let a = store.put(b"hello").unwrap();
        assert_eq!(
            a,
            "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
        );
        assert_eq!(store.put(b"hello").unwrap(), a);
        assert_eq!(store.get(&a).unwrap().unwrap(), b"hello");
        assert!(store.contains(&a));
        assert!(store.path(&a).unwrap().ends_with(format!("2c/{a}")));
        let b = sha256_hex(b"other");
        assert_eq!(store.get(&b).unwrap(), None);
        assert!(matches!(
            store.get("../etc/passwd"),
            Err(BlobError::InvalidName(_))
        ));
        // nothing left in tmp/
        assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
    }

    #[test]
    fn open_sweeps_old_temp_files_and_keeps_recent_ones() {
        let dir = tempfile::tempdir().unwrap();
        fs::create_dir_all(dir.path().join("tmp")).unwrap();
        let old = dir.path().join("tmp/half-written");
        fs::write(&old, b"xx").unwrap();
        File::options()
            .write(true)
            .open(&old)
            .unwrap()
            .set_modified(SystemTime::now() - TEMP_FILE_MAX_AGE - Duration::from_secs(1))
            .unwrap();
        // Another server's upload in progress in a shared directory.
        fs::write(dir.path().join("tmp/in-progress"), b"yy").unwrap();
        BlobStore::open(dir.path()).unwrap();
        let left: Vec<_> = fs::read_dir(dir.path().join("tmp"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, vec!["in-progress"]);
    }
}
