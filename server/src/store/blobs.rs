//! Content-addressed blob directory: `DIR/ab/abcdef…` named by the sha256 of the bytes.
//!
//! A blob is written to `DIR/tmp/<random>`, fsynced, renamed to its final name and the
//! shard directory fsynced, so a blob visible under its final name is always complete
//! (rename is atomic) and survives a crash once `put_many` returns. Writing a blob that
//! already exists is a no-op: identical content has an identical name.

use std::collections::BTreeSet;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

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

/// The blob directory.
#[derive(Debug, Clone)]
pub struct BlobStore {
    root: PathBuf,
}

impl BlobStore {
    /// Opens (creating) the blob directory at `root`, and removes temp files left by a crash.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, BlobError> {
        let root = root.into();
        let tmp = root.join("tmp");
        fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        for entry in fs::read_dir(&tmp).map_err(io(&tmp))? {
            let entry = entry.map_err(io(&tmp))?;
            // Half-written files of an interrupted upload: never referenced by any row.
            let _ = fs::remove_file(entry.path());
        }
        Ok(BlobStore { root })
    }

    /// The root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Path of the blob `name` (which may not exist).
    pub fn path(&self, name: &str) -> Result<PathBuf, BlobError> {
        if !valid_name(name) {
            return Err(BlobError::InvalidName(name.to_string()));
        }
        Ok(self.root.join(&name[..2]).join(name))
    }

    /// Whether the blob exists.
    pub fn contains(&self, name: &str) -> bool {
        self.path(name).map(|p| p.is_file()).unwrap_or(false)
    }

    /// Reads a blob; `Ok(None)` if absent.
    pub fn get(&self, name: &str) -> Result<Option<Vec<u8>>, BlobError> {
        let path = self.path(name)?;
        match fs::read(&path) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&path)(e)),
        }
    }

    /// Durably stores one blob and returns its name.
    pub fn put(&self, bytes: &[u8]) -> Result<String, BlobError> {
        let name = sha256_hex(bytes);
        self.put_many(&[(name.as_str(), bytes)])?;
        Ok(name)
    }

    /// Durably stores blobs whose names the caller computed with [`sha256_hex`]. All data is
    /// fsynced before any rename, then each touched shard directory is fsynced once, so the
    /// cost is one fsync per new blob plus one per shard.
    pub fn put_many(&self, blobs: &[(&str, &[u8])]) -> Result<(), BlobError> {
        let mut pending: Vec<(PathBuf, PathBuf)> = Vec::new();
        let mut seen = BTreeSet::new();
        let result = (|| {
            for (name, bytes) in blobs {
                let final_path = self.path(name)?;
                if !seen.insert(name.to_string()) || final_path.is_file() {
                    continue;
                }
                let tmp = self.root.join("tmp").join(format!(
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
                    shards.insert(self.root.clone());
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn open_sweeps_leftover_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        fs::create_dir_all(dir.path().join("tmp")).unwrap();
        fs::write(dir.path().join("tmp/half-written"), b"xx").unwrap();
        BlobStore::open(dir.path()).unwrap();
        assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
    }
}
