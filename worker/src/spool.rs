//! The on-disk spool: every interaction is made durable here before it is uploaded, and
//! removed only after the server acknowledged it, so neither the server going away nor a
//! crash of the worker loses one.
//!
//! Layout of the spool directory:
//! - `<created_ms>-<key>.spool`: one pending upload each. A header line of JSON
//!   (`{"version":1,"key","content_type","created_ms"}`) followed by the exact multipart
//!   body, so a re-send is byte-identical (the server answers 200 for the same key and
//!   content, 409 for the same key with different content).
//! - `.tmp-*`: a write in progress. Written, fsynced, then renamed into place (and the
//!   directory fsynced), so a crash leaves either the whole entry or a temp file, which
//!   [`Spool::open`] deletes.
//! - `rejected/`: entries the server refused for good (4xx other than 429 and the
//!   configuration errors 401/403/404), each with a `<name>.reason.txt` beside it.
//!
//! Names sort by creation time, so draining is first-in first-out.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

const SUFFIX: &str = ".spool";
const TMP_PREFIX: &str = ".tmp-";
/// Subdirectory of refused entries.
pub const REJECTED_DIR: &str = "rejected";

/// Errors of the spool.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A file system operation failed.
    #[error("spool {op} {path}: {source}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An entry that is not in the spool format (it is moved to `rejected/`).
    #[error("spool entry {path} is corrupt: {message}")]
    Corrupt {
        /// The entry.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A key that cannot be part of a file name.
    #[error("idempotency key {0:?} must be 1..=128 of [A-Za-z0-9._-]")]
    BadKey(String),
}

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> SpoolError + 'a {
    move |source| SpoolError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// One spooled upload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpoolEntry {
    /// Its idempotency key.
    pub key: String,
    /// `Content-Type` of the body (multipart with its boundary).
    pub content_type: String,
    /// When it was spooled, unix ms.
    pub created_ms: u64,
    /// The exact request body.
    pub body: Vec<u8>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Header {
    version: u32,
    key: String,
    content_type: String,
    created_ms: u64,
}

/// A pending entry on disk.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Pending {
    /// Its file.
    pub path: PathBuf,
}

impl Pending {
    /// The file name (for messages).
    pub fn name(&self) -> String {
        self.path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }
}

/// The spool directory.
#[derive(Debug, Clone)]
pub struct Spool {
    dir: PathBuf,
}

fn valid_key(k: &str) -> bool {
    !k.is_empty()
        && k.len() <= 128
        && k.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

fn fsync_dir(dir: &Path) -> Result<(), SpoolError> {
    // Makes a rename or unlink durable; directories open read-only on Unix.
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("fsync", dir))
}

impl Spool {
    /// Opens (creating) the spool at `dir` and its `rejected/` subdirectory, and deletes
    /// temp files left by a crash mid-write (their interaction was never acknowledged to
    /// anyone: the write had not finished).
    pub fn open(dir: impl Into<PathBuf>) -> Result<Spool, SpoolError> {
        let dir = dir.into();
        fs::create_dir_all(dir.join(REJECTED_DIR)).map_err(io("create", &dir))?;
        for e in fs::read_dir(&dir).map_err(io("list", &dir))? {
            let e = e.map_err(io("list", &dir))?;
            if e.file_name().to_string_lossy().starts_with(TMP_PREFIX) {
                let p = e.path();
                tracing::warn!(path = %p.display(), "removing a spool write interrupted by a crash");
                fs::remove_file(&p).map_err(io("remove", &p))?;
            }
        }
        Ok(Spool { dir })
    }

    /// The spool directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `entry` atomically and durably; returns its pending handle.
    pub fn put(&self, entry: &SpoolEntry) -> Result<Pending, SpoolError> {
        if !valid_key(&entry.key) {
            return Err(SpoolError::BadKey(entry.key.clone()));
        }
        let name = format!("{:013}-{}{SUFFIX}", entry.created_ms, entry.key);
        let path = self.dir.join(&name);
        let tmp = self.dir.join(format!("{TMP_PREFIX}{name}"));
        let header = serde_json::to_string(&Header {
            version: 1,
            key: entry.key.clone(),
            content_type: entry.content_type.clone(),
            created_ms: entry.created_ms,
        })
        .expect("plain struct serializes");
        let write = || -> std::io::Result<()> {
            let mut f = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
            f.write_all(header.as_bytes())?;
            f.write_all(b"\n")?;
            f.write_all(&entry.body)?;
            f.sync_all()
        };
        if let Err(e) = write() {
            let _ = fs::remove_file(&tmp);
            return Err(SpoolError::Io {
                op: "write",
                path: tmp,
                source: e,
            });
        }
        fs::rename(&tmp, &path).map_err(io("rename", &path))?;
        fsync_dir(&self.dir)?;
        Ok(Pending { path })
    }

    /// Pending entries, oldest first.
    pub fn pending(&self) -> Result<Vec<Pending>, SpoolError> {
        let mut out = Vec::new();
        for e in fs::read_dir(&self.dir).map_err(io("list", &self.dir))? {
            let e = e.map_err(io("list", &self.dir))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.ends_with(SUFFIX) && !name.starts_with('.') {
                out.push(Pending { path: e.path() });
            }
        }
        out.sort();
        Ok(out)
    }

    /// Number of pending entries.
    pub fn len(&self) -> Result<usize, SpoolError> {
        Ok(self.pending()?.len())
    }

    /// Whether nothing is pending.
    pub fn is_empty(&self) -> Result<bool, SpoolError> {
        Ok(self.pending()?.is_empty())
    }

    /// Reads a pending entry.
    pub fn load(&self, p: &Pending) -> Result<SpoolEntry, SpoolError> {
        let mut bytes = Vec::new();
        File::open(&p.path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(io("read", &p.path))?;
        let corrupt = |m: String| SpoolError::Corrupt {
            path: p.path.clone(),
            message: m,
        };
        let nl = bytes
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| corrupt("no header line".into()))?;
        let h: Header =
            serde_json::from_slice(&bytes[..nl]).map_err(|e| corrupt(format!("header: {e}")))?;
        if h.version != 1 {
            return Err(corrupt(format!("unknown version {}", h.version)));
        }
        Ok(SpoolEntry {
            key: h.key,
            content_type: h.content_type,
            created_ms: h.created_ms,
            body: bytes[nl + 1..].to_vec(),
        })
    }

    /// Removes an entry the server acknowledged (durably).
    pub fn ack(&self, p: &Pending) -> Result<(), SpoolError> {
        fs::remove_file(&p.path).map_err(io("remove", &p.path))?;
        fsync_dir(&self.dir)
    }

    /// Moves an entry the server refused for good into `rejected/`, with `reason` beside
    /// it, and returns its new path.
    pub fn reject(&self, p: &Pending, reason: &str) -> Result<PathBuf, SpoolError> {
        let rej = self.dir.join(REJECTED_DIR);
        let name = p.name();
        let note = rej.join(format!("{name}.reason.txt"));
        fs::write(&note, format!("{reason}\n")).map_err(io("write", &note))?;
        let dest = rej.join(&name);
        fs::rename(&p.path, &dest).map_err(io("rename", &dest))?;
        fsync_dir(&rej)?;
        fsync_dir(&self.dir)?;
        Ok(dest)
    }

    /// Entries in `rejected/` (file names, sorted).
    pub fn rejected(&self) -> Result<Vec<String>, SpoolError> {
        let rej = self.dir.join(REJECTED_DIR);
        let mut out: Vec<String> = fs::read_dir(&rej)
            .map_err(io("list", &rej))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(SUFFIX))
            .collect();
        out.sort();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(key: &str, ms: u64) -> SpoolEntry {
        SpoolEntry {
            key: key.into(),
            content_type: "multipart/form-data; boundary=x".into(),
            created_ms: ms,
            body: format!("body of {key}\n\0\u{1}").into_bytes(),
        }
    }

    #[test]
    fn put_load_ack_in_fifo_order() {
        let dir = tempfile::tempdir().unwrap();
        let s = Spool::open(dir.path()).unwrap();
        assert!(s.is_empty().unwrap());
        s.put(&entry("b-2", 20)).unwrap();
        s.put(&entry("a-1", 10)).unwrap();
        let p = s.pending().unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(s.load(&p[0]).unwrap(), entry("a-1", 10), "oldest first");
        s.ack(&p[0]).unwrap();
        assert_eq!(s.len().unwrap(), 1);
        assert_eq!(s.load(&s.pending().unwrap()[0]).unwrap().key, "b-2");
        // No temp files are left behind by a successful write.
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(
            names.iter().all(|n| !n.starts_with(TMP_PREFIX)),
            "{names:?}"
        );
    }

    #[test]
    fn survives_a_restart_and_drops_interrupted_writes() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = Spool::open(dir.path()).unwrap();
            s.put(&entry("k-1", 1)).unwrap();
        }
        // A crash in the middle of a write leaves a temp file.
        fs::write(dir.path().join(".tmp-0000000000002-k-2.spool"), b"half").unwrap();
        let s = Spool::open(dir.path()).unwrap();
        let p = s.pending().unwrap();
        assert_eq!(p.len(), 1);
        assert_eq!(s.load(&p[0]).unwrap(), entry("k-1", 1));
        assert!(!dir.path().join(".tmp-0000000000002-k-2.spool").exists());
    }

    #[test]
    fn reject_moves_with_reason_and_corrupt_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let s = Spool::open(dir.path()).unwrap();
        let p = s.put(&entry("k-1", 1)).unwrap();
        let dest = s.reject(&p, "HTTP 422: bad").unwrap();
        assert!(dest.starts_with(dir.path().join(REJECTED_DIR)));
        assert!(s.is_empty().unwrap());
        assert_eq!(s.rejected().unwrap(), vec![p.name()]);
        let note = fs::read_to_string(
            dir.path()
                .join(REJECTED_DIR)
                .join(format!("{}.reason.txt", p.name())),
        )
        .unwrap();
        assert!(note.contains("422"));
        fs::write(dir.path().join("0000000000009-x.spool"), b"no header").unwrap();
        let p = s.pending().unwrap();
        assert!(matches!(s.load(&p[0]), Err(SpoolError::Corrupt { .. })));
        assert!(matches!(
            s.put(&entry("bad/key", 1)),
            Err(SpoolError::BadKey(_))
        ));
        assert!(matches!(s.put(&entry("", 1)), Err(SpoolError::BadKey(_))));
    }
}
