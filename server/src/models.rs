//! The model registry: registers model directories as versions (copied into
//! `DATA/models/`, loaded and probed first), activates versions (load, validate, then swap
//! atomically) and restores the active version at start-up.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use commonfate_model::proposals::ProposalOptions;
use commonfate_model::runtime::RuntimeOptions;
use sha2::{Digest, Sha256};

use crate::engine::{Engine, LoadedModel};
use crate::store::{ModelSource, ModelVersion, NewModelVersion, Store, StoreError, version_name};

/// Files a model directory must hold to be served.
pub const REQUIRED_FILES: [&str; 3] = ["config.json", "trunk.onnx", "mask.onnx"];
/// Files copied when present (weights let the scheduler fine-tune from the version).
pub const OPTIONAL_FILES: [&str; 4] = ["weights.bpk", "train.json", "data.json", "train_log.jsonl"];

/// Why a registration or activation failed.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    /// The model is missing files, does not load, or fails the probe (422).
    #[error("invalid model: {0}")]
    Invalid(String),
    /// No such version (404).
    #[error("no model version {0}")]
    NotFound(String),
    /// Store or file-system failure (500).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// File-system failure (500).
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Runs file-system work on tokio's blocking pool.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, RegistryError> + Send + 'static,
) -> Result<T, RegistryError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| RegistryError::Io {
            context: "file work on the blocking pool".into(),
            source: std::io::Error::other(e.to_string()),
        })?
}

fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> RegistryError {
    let context = context.into();
    move |source| RegistryError::Io { context, source }
}

/// Metadata of a registration.
#[derive(Debug, Clone)]
pub struct Registration {
    /// Where it came from.
    pub source: ModelSource,
    /// The version it was trained from.
    pub parent_id: Option<i64>,
    /// Labelled interactions its data held.
    pub interactions_seen: Option<i64>,
    /// Counts of its data.
    pub data: Option<serde_json::Value>,
    /// Metrics known now.
    pub metrics: serde_json::Value,
}

/// Registry over the store and the engine. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Registry {
    store: Store,
    engine: Engine,
    models_dir: PathBuf,
    runtime: RuntimeOptions,
    options: ProposalOptions,
    // Held while a version is swapped in and recorded, so a follower never swaps back to
    // the version the store still marks active in between.
    activation: Arc<tokio::sync::Mutex<()>>,
}

/// sha256 over `trunk.onnx` then `mask.onnx` of `dir`.
pub fn onnx_sha256(dir: &Path) -> Result<String, RegistryError> {
    let mut h = Sha256::new();
    for f in ["trunk.onnx", "mask.onnx"] {
        let p = dir.join(f);
        let bytes = std::fs::read(&p).map_err(io(format!("reading {}", p.display())))?;
        h.update(&bytes);
    }
    Ok(format!("{:x}", h.finalize()))
}

/// Whether `name` is one of the files a model directory holds.
fn is_model_file(name: &str) -> bool {
    REQUIRED_FILES.contains(&name) || OPTIONAL_FILES.contains(&name)
}

/// The model files of `dir` with their sha256 and bytes.
type ModelFiles = std::collections::BTreeMap<String, (String, Vec<u8>)>;

fn read_files(dir: &Path) -> Result<ModelFiles, RegistryError> {
    let mut files = ModelFiles::new();
    for f in REQUIRED_FILES.iter().chain(OPTIONAL_FILES.iter()) {
        let p = dir.join(f);
        if !p.is_file() {
            continue;
        }
        let bytes = std::fs::read(&p).map_err(io(format!("reading {}", p.display())))?;
        files.insert(f.to_string(), (crate::store::sha256_hex(&bytes), bytes));
    }
    Ok(files)
}

fn put_files(blobs: &crate::store::BlobStore, files: &ModelFiles) -> Result<(), RegistryError> {
    let refs: Vec<(&str, &[u8])> = files
        .values()
        .map(|(sha, bytes)| (sha.as_str(), bytes.as_slice()))
        .collect();
    blobs.put_many(&refs).map_err(StoreError::from)?;
    Ok(())
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), RegistryError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(io(format!("creating {}", path.display())))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(io(format!("writing {}", path.display())))
}

fn fsync_dir(dir: &Path) -> Result<(), RegistryError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io(format!("syncing {}", dir.display())))
}

impl Registry {
    /// A registry keeping model files in `data_dir/models/`.
    pub fn new(
        store: Store,
        engine: Engine,
        data_dir: &Path,
        runtime: RuntimeOptions,
        options: ProposalOptions,
    ) -> Registry {
        Registry {
            store,
            engine,
            models_dir: data_dir.join("models"),
            runtime,
            options,
            activation: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// The engine it swaps models into.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Directory of a stored version on this server (it may not be here yet: see
    /// [`Registry::local_dir`]).
    pub fn version_dir(&self, v: &ModelVersion) -> PathBuf {
        self.models_dir.join(&v.dir)
    }

    /// Whether this server has, or can fetch, the files of `v`.
    pub fn available(&self, v: &ModelVersion) -> bool {
        self.version_dir(v).is_dir() || (self.store.blobs().is_bucket() && v.files.is_some())
    }

    /// The directory of `v` on this server. A version registered by another server with
    /// the blobs in a bucket is fetched from there first: each file is checked against its
    /// recorded sha256, written into a staging directory and renamed into place, so a
    /// directory under its final name is always complete.
    pub async fn local_dir(&self, v: &ModelVersion) -> Result<PathBuf, RegistryError> {
        let dest = self.version_dir(v);
        if dest.is_dir() {
            return Ok(dest);
        }
        let blobs = self.store.blobs().clone();
        let (Some(files), true) = (v.files.clone(), blobs.is_bucket()) else {
            return Err(RegistryError::Invalid(format!(
                "{} has no directory {} on this server{}",
                v.version,
                dest.display(),
                if blobs.is_bucket() {
                    " and its files were not recorded in the bucket (it was registered by an older server)"
                } else {
                    ""
                }
            )));
        };
        let (models_dir, version) = (self.models_dir.clone(), v.version.clone());
        blocking(move || {
            let started = std::time::Instant::now();
            std::fs::create_dir_all(&models_dir)
                .map_err(io(format!("creating {}", models_dir.display())))?;
            let tmp = models_dir.join(format!(
                ".fetch-{}-{}",
                std::process::id(),
                rand::random::<u64>()
            ));
            let fetched = (|| -> Result<u64, RegistryError> {
                std::fs::create_dir_all(&tmp).map_err(io(format!("creating {}", tmp.display())))?;
                let mut bytes_total = 0;
                for (file, sha) in &files {
                    if !is_model_file(file) {
                        return Err(RegistryError::Invalid(format!(
                            "{version}: recorded file {file:?} is not a model file"
                        )));
                    }
                    let bytes = blobs.get(sha).map_err(StoreError::from)?.ok_or_else(|| {
                        RegistryError::Invalid(format!(
                            "{version}: {file} (blob {sha}) is missing from {}",
                            blobs.describe()
                        ))
                    })?;
                    if crate::store::sha256_hex(&bytes) != *sha {
                        return Err(RegistryError::Invalid(format!(
                            "{version}: {file} from {} does not match its sha256 {sha}",
                            blobs.describe()
                        )));
                    }
                    let to = tmp.join(file);
                    write_synced(&to, &bytes)?;
                    bytes_total += bytes.len() as u64;
                }
                fsync_dir(&tmp)?;
                Ok(bytes_total)
            })();
            let bytes_total = match fetched {
                Ok(n) => n,
                Err(e) => {
                    let _ = std::fs::remove_dir_all(&tmp);
                    return Err(e);
                }
            };
            if let Err(e) = std::fs::rename(&tmp, &dest) {
                let _ = std::fs::remove_dir_all(&tmp);
                // Another fetch of the same version got there first.
                if !dest.is_dir() {
                    return Err(io(format!("renaming into {}", dest.display()))(e));
                }
            }
            fsync_dir(&models_dir)?;
            tracing::info!(%version, bytes = bytes_total, ms = started.elapsed().as_millis() as u64,
                "fetched a model version's files from the bucket");
            Ok(dest)
        })
        .await
    }

    /// With blobs in a bucket: puts the files of every version whose directory is on this
    /// server into the bucket when they are not there yet (versions registered while the
    /// blobs were in a directory, or before files were recorded), so that replicas on other
    /// machines can fetch them. Returns how many versions were published. Without a bucket
    /// it does nothing.
    pub async fn publish_local_versions(&self) -> Result<usize, RegistryError> {
        if !self.store.blobs().is_bucket() {
            return Ok(0);
        }
        let mut published = 0;
        for v in self.store.list_model_versions().await? {
            let dir = self.version_dir(&v);
            if !dir.is_dir() {
                continue;
            }
            let (blobs, recorded) = (self.store.blobs().clone(), v.files.clone());
            let files = blocking(move || {
                // Recorded and all in the bucket: nothing to read or put.
                if let Some(r) = &recorded
                    && r.values().all(|sha| blobs.contains(sha))
                {
                    return Ok(None);
                }
                let files = read_files(&dir)?;
                let missing = files.values().any(|(sha, _)| !blobs.contains(sha));
                if missing {
                    put_files(&blobs, &files)?;
                }
                let files: std::collections::BTreeMap<String, String> =
                    files.into_iter().map(|(f, (sha, _))| (f, sha)).collect();
                Ok((missing || recorded.is_none()).then_some(files))
            })
            .await?;
            if let Some(files) = files {
                if v.files.as_ref().is_none_or(|r| *r == files) {
                    self.store.set_model_files(v.id, &files).await?;
                    published += 1;
                } else {
                    tracing::warn!(version = %v.version, "the version's directory differs from its recorded files; left as recorded");
                }
            }
        }
        if published > 0 {
            tracing::info!(
                versions = published,
                "put the files of this server's model versions into the bucket"
            );
        }
        Ok(published)
    }

    async fn load(&self, dir: PathBuf, version: String) -> Result<LoadedModel, RegistryError> {
        let (runtime, options) = (self.runtime.clone(), self.options.clone());
        tokio::task::spawn_blocking(move || LoadedModel::load(&dir, version, &runtime, &options))
            .await
            .map_err(|e| RegistryError::Invalid(format!("loading panicked: {e}")))?
            .map_err(RegistryError::Invalid)
    }

    /// Removes the staging directories (`.incoming-*`, `.upload-*`, `.fetch-*`) a killed process left in
    /// the models directory: no version points at them. Returns how many were removed.
    pub fn sweep_leftovers(&self) -> usize {
        let Ok(entries) = std::fs::read_dir(&self.models_dir) else {
            return 0;
        };
        let mut removed = 0;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if (name.starts_with(".incoming-")
                || name.starts_with(".upload-")
                || name.starts_with(".fetch-"))
                && std::fs::remove_dir_all(e.path()).is_ok()
            {
                tracing::info!(dir = %name, "removed a model staging directory left by an earlier process");
                removed += 1;
            }
        }
        removed
    }

    /// Copies the model files of `src` into the store, loads and probes them, and registers
    /// a version. Returns the version and the loaded model (ready to swap in). Nothing is
    /// registered, and no file is left, when any step fails.
    pub async fn register_dir(
        &self,
        src: &Path,
        reg: Registration,
    ) -> Result<(ModelVersion, LoadedModel), RegistryError> {
        // File work (hashing, copying, fsync) runs on the blocking pool, not on a tokio worker.
        let (src, models_dir) = (src.to_path_buf(), self.models_dir.clone());
        let blobs = self.store.blobs().clone();
        let (config, sha, name, tmp, files) = blocking(move || {
            for f in REQUIRED_FILES {
                if !src.join(f).is_file() {
                    return Err(RegistryError::Invalid(format!(
                        "{} has no {f} (a model directory holds {})",
                        src.display(),
                        REQUIRED_FILES.join(", ")
                    )));
                }
            }
            let config = read_config(&src)?;
            let sha = onnx_sha256(&src)?;
            std::fs::create_dir_all(&models_dir)
                .map_err(io(format!("creating {}", models_dir.display())))?;
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis())
                .unwrap_or(0);
            let name = format!("{stamp}-{}", &sha[..12]);
            let tmp = models_dir.join(format!(".incoming-{name}"));
            let copied = (|| -> Result<(), RegistryError> {
                std::fs::create_dir_all(&tmp).map_err(io(format!("creating {}", tmp.display())))?;
                for f in REQUIRED_FILES.iter().chain(OPTIONAL_FILES.iter()) {
                    let from = src.join(f);
                    if !from.is_file() {
                        continue;
                    }
                    let to = tmp.join(f);
                    std::fs::copy(&from, &to).map_err(io(format!("copying {}", from.display())))?;
                    std::fs::File::open(&to)
                        .and_then(|f| f.sync_all())
                        .map_err(io(format!("syncing {}", to.display())))?;
                }
                fsync_dir(&tmp)
            })();
            // With blobs in a bucket, the files go there too before any row names them:
            // another server without this directory fetches them (Registry::local_dir).
            let published = copied.and_then(|()| {
                let files = read_files(&tmp)?;
                if blobs.is_bucket() {
                    put_files(&blobs, &files)?;
                }
                Ok(files.into_iter().map(|(f, (sha, _))| (f, sha)).collect())
            });
            match published {
                Ok(files) => Ok((config, sha, name, tmp, files)),
                Err(e) => {
                    let _ = std::fs::remove_dir_all(&tmp);
                    Err(e)
                }
            }
        })
        .await?;
        let dest = self.models_dir.join(&name);
        // Validate from the copy: what is registered is exactly what was probed.
        let loaded = match self.load(tmp.clone(), String::new()).await {
            Ok(l) => l,
            Err(e) => {
                let _ = blocking(move || Ok(std::fs::remove_dir_all(&tmp))).await;
                return Err(e);
            }
        };
        let (models_dir, into) = (self.models_dir.clone(), dest.clone());
        let renamed = blocking(move || {
            if let Err(e) = std::fs::rename(&tmp, &into) {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(io(format!("renaming into {}", into.display()))(e));
            }
            Ok(())
        })
        .await;
        renamed?;
        let mut metrics = reg.metrics.clone();
        if let Some(m) = metrics.as_object_mut() {
            m.insert("probe_ms".into(), serde_json::json!(loaded.probe_ms));
        }
        // No row points at the directory until the insert: if syncing or the insert fails,
        // the directory goes (a later start would not sweep it: its name has no dot).
        let registered = async {
            blocking(move || fsync_dir(&models_dir)).await?;
            Ok::<_, RegistryError>(
                self.store
                    .insert_model_version(&NewModelVersion {
                        source: reg.source,
                        parent_id: reg.parent_id,
                        dir: name,
                        config,
                        interactions_seen: reg.interactions_seen,
                        data: reg.data,
                        metrics,
                        onnx_sha256: sha,
                        files,
                    })
                    .await?,
            )
        }
        .await;
        let id = match registered {
            Ok(id) => id,
            Err(e) => {
                let gone = dest.clone();
                let _ = blocking(move || Ok(std::fs::remove_dir_all(gone))).await;
                return Err(e);
            }
        };
        let version = self
            .store
            .get_model_version(id)
            .await?
            .ok_or_else(|| RegistryError::NotFound(version_name(id)))?;
        let loaded = LoadedModel {
            version: version.version.clone(),
            dir: dest,
            ..loaded
        };
        tracing::info!(version = %version.version, source = ?reg.source, "model version registered");
        Ok((version, loaded))
    }

    /// Swaps an already loaded and registered model in and records it as active.
    pub async fn activate_loaded(&self, id: i64, loaded: LoadedModel) -> Result<(), RegistryError> {
        let _activating = self.activation.lock().await;
        self.engine.swap(Arc::new(loaded));
        self.store.set_active_model(id).await?;
        Ok(())
    }

    /// Serves the version the store marks active when it is not the one being served:
    /// another server on the same database activated it. Versions named in `skip` (ones
    /// that failed to load before) are left alone. Returns the version swapped in.
    pub async fn sync_active(&self, skip: Option<&str>) -> Result<Option<String>, RegistryError> {
        let _activating = self.activation.lock().await;
        let Some(v) = self.store.active_model_version().await? else {
            return Ok(None);
        };
        if self.engine.active_version().as_deref() == Some(v.version.as_str())
            || skip == Some(v.version.as_str())
        {
            return Ok(None);
        }
        let loaded = self
            .load(self.local_dir(&v).await?, v.version.clone())
            .await?;
        self.engine.swap(Arc::new(loaded));
        Ok(Some(v.version))
    }

    /// Runs [`Registry::sync_active`] every `every`: a replica serves what another one
    /// activated within that time (plus the load).
    pub fn spawn_follower(self, every: Duration) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            let mut failed: Option<String> = None;
            loop {
                tokio::time::sleep(every).await;
                match self.sync_active(failed.as_deref()).await {
                    Ok(Some(version)) => {
                        tracing::info!(%version, "serving the version another server activated")
                    }
                    Ok(None) => {}
                    Err(e) => {
                        let version = self
                            .store
                            .active_model_version()
                            .await
                            .ok()
                            .flatten()
                            .map(|v| v.version);
                        tracing::error!(error = %e, ?version, "the active version does not load here; serving the previous one");
                        failed = version;
                    }
                }
            }
        })
    }

    /// Loads version `id` from its files, validates it, and swaps it in. On any failure the
    /// model being served stays.
    pub async fn activate(&self, id: i64) -> Result<ModelVersion, RegistryError> {
        let v = self
            .store
            .get_model_version(id)
            .await?
            .ok_or_else(|| RegistryError::NotFound(version_name(id)))?;
        let loaded = self
            .load(self.local_dir(&v).await?, v.version.clone())
            .await?;
        self.activate_loaded(id, loaded).await?;
        Ok(ModelVersion { active: true, ..v })
    }

    /// At start-up: registers and activates `cli_model` when given (reusing an identical
    /// stored version), else re-activates the version that was active. A stored active
    /// version that no longer loads is logged and left out (the server then answers 503).
    pub async fn restore(&self, cli_model: Option<&Path>) -> Result<(), RegistryError> {
        self.sweep_leftovers();
        if let Some(dir) = cli_model {
            let sha = onnx_sha256(dir)?;
            let config = read_config(dir)?;
            // The same graphs with another config.json are another model.
            let existing = self
                .store
                .list_model_versions()
                .await?
                .into_iter()
                .find(|v| v.onnx_sha256 == sha && v.config == config && self.available(v));
            match existing {
                Some(v) => {
                    self.activate(v.id).await?;
                    tracing::info!(version = %v.version, "--model is already stored: activated");
                }
                None => {
                    let (v, loaded) = self
                        .register_dir(
                            dir,
                            Registration {
                                source: ModelSource::Cli,
                                parent_id: None,
                                interactions_seen: None,
                                data: None,
                                metrics: serde_json::json!({}),
                            },
                        )
                        .await?;
                    self.activate_loaded(v.id, loaded).await?;
                }
            }
            return Ok(());
        }
        if let Some(v) = self.store.active_model_version().await? {
            match self.activate(v.id).await {
                Ok(_) => tracing::info!(version = %v.version, "restored the active model"),
                Err(e) => tracing::error!(version = %v.version, error = %e,
                    "the stored active model does not load; serving no model until one is activated"),
            }
        }
        Ok(())
    }
}

/// Largest `config.json` accepted (every preset's is under 2 kB).
pub const MAX_CONFIG_BYTES: u64 = 64 * 1024;

/// Reads and checks `dir/config.json` before anything is copied or loaded: its size, that it
/// is a network configuration, and its geometry against the documented bounds and memory
/// estimate (`NetConfig::validate`), so an absurd model is refused without allocating for it.
fn read_config(dir: &Path) -> Result<serde_json::Value, RegistryError> {
    let path = dir.join("config.json");
    let len = std::fs::metadata(&path)
        .map_err(io(format!("reading {}", path.display())))?
        .len();
    if len > MAX_CONFIG_BYTES {
        return Err(RegistryError::Invalid(format!(
            "config.json is {len} bytes, over the limit of {MAX_CONFIG_BYTES}"
        )));
    }
    let text = std::fs::read_to_string(&path).map_err(io(format!("reading {}", path.display())))?;
    let net: commonfate_model::config::NetConfig = serde_json::from_str(&text)
        .map_err(|e| RegistryError::Invalid(format!("config.json: {e}")))?;
    net.validate()
        .map_err(|e| RegistryError::Invalid(format!("config.json: {e}")))?;
    serde_json::from_str(&text).map_err(|e| RegistryError::Invalid(format!("config.json: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testing::{fresh_postgres_database, fresh_s3_prefix, postgres_server};

    fn registry(store: &Store, data: &Path) -> Registry {
        Registry::new(
            store.clone(),
            Engine::start(4, Duration::from_secs(30)),
            data,
            RuntimeOptions { threads: 1 },
            ProposalOptions::default(),
        )
    }

    fn registration() -> Registration {
        Registration {
            source: ModelSource::Upload,
            parent_id: None,
            interactions_seen: None,
            data: None,
            metrics: serde_json::json!({}),
        }
    }

    fn untrained(dir: &Path, seed: u64) {
        let config = commonfate_model::config::NetConfig {
            scales: vec![1.0],
            ..commonfate_model::config::NetConfig::tiny()
        };
        commonfate_model::train::write_untrained(dir, &config, seed).unwrap();
    }

    /// Two servers on one database and one bucket, each with its own data directory, as on
    /// two machines.
    async fn two_machines(dir: &Path) -> Option<(Store, Store)> {
        let blobs = fresh_s3_prefix()?;
        let url = match postgres_server() {
            Some(server) => fresh_postgres_database(&server).await,
            // One SQLite file stands in for the shared database.
            None => format!("sqlite://{}", dir.join("shared.sqlite").display()),
        };
        let a = Store::connect_with_blobs(Some(&url), Some(&blobs), &dir.join("a"))
            .await
            .unwrap();
        let b = Store::connect_with_blobs(Some(&url), Some(&blobs), &dir.join("b"))
            .await
            .unwrap();
        Some((a, b))
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_version_registered_on_one_machine_is_fetched_and_served_on_another() {
        let dir = tempfile::tempdir().unwrap();
        let Some((a, b)) = two_machines(dir.path()).await else {
            eprintln!(
                "COMMONFATE_TEST_S3_URL is not set: the model-files-in-the-bucket test is skipped"
            );
            return;
        };
        let src = dir.path().join("src");
        untrained(&src, 3);
        let (ra, rb) = (
            registry(&a, &dir.path().join("a")),
            registry(&b, &dir.path().join("b")),
        );
        let (v, loaded) = ra.register_dir(&src, registration()).await.unwrap();
        ra.activate_loaded(v.id, loaded).await.unwrap();
        let files = v.files.clone().unwrap();
        assert!(
            files.contains_key("trunk.onnx") && files.contains_key("weights.bpk"),
            "{files:?}"
        );
        assert!(!rb.version_dir(&v).exists());
        assert!(rb.available(&v));
        // The other machine follows the activation: it fetches the files and serves them.
        assert_eq!(rb.sync_active(None).await.unwrap(), Some(v.version.clone()));
        assert_eq!(rb.engine().active_version(), Some(v.version.clone()));
        let fetched = rb.version_dir(&v);
        for (f, sha) in &files {
            let bytes = std::fs::read(fetched.join(f)).unwrap();
            assert_eq!(&crate::store::sha256_hex(&bytes), sha, "{f}");
            assert_eq!(bytes, std::fs::read(src.join(f)).unwrap(), "{f}");
        }
        assert_eq!(onnx_sha256(&fetched).unwrap(), v.onnx_sha256);

        // A file that does not match its sha256 is refused and nothing is left behind.
        let (v2, _) = ra
            .register_dir(
                &{
                    let s = dir.path().join("src2");
                    untrained(&s, 4);
                    s
                },
                registration(),
            )
            .await
            .unwrap();
        let trunk = v2.files.as_ref().unwrap()["trunk.onnx"].clone();
        let blobs = b.blobs().clone();
        let t = trunk.clone();
        tokio::task::spawn_blocking(move || blobs.put_many(&[(t.as_str(), b"not a graph")]))
            .await
            .unwrap()
            .unwrap();
        let err = rb.activate(v2.id).await.unwrap_err();
        assert!(
            err.to_string().contains("does not match its sha256"),
            "{err}"
        );
        assert!(!rb.version_dir(&v2).exists());
        let left: Vec<_> = std::fs::read_dir(dir.path().join("b/models"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 1, "only the fetched v1: {left:?}");
        assert_eq!(rb.engine().active_version(), Some(v.version.clone()));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn versions_registered_with_a_blob_directory_are_put_into_the_bucket_later() {
        let dir = tempfile::tempdir().unwrap();
        let Some(blobs) = fresh_s3_prefix() else {
            return;
        };
        let db = format!("sqlite://{}", dir.path().join("shared.sqlite").display());
        // First the server keeps its blobs in DATA/blobs: the files are recorded, not shared.
        let local = Store::connect(Some(&db), &dir.path().join("a"))
            .await
            .unwrap();
        let src = dir.path().join("src");
        untrained(&src, 5);
        let ra = registry(&local, &dir.path().join("a"));
        let (v, _) = ra.register_dir(&src, registration()).await.unwrap();
        assert!(v.files.is_some());
        assert_eq!(
            ra.publish_local_versions().await.unwrap(),
            0,
            "no bucket, nothing to do"
        );
        let elsewhere = Store::connect_with_blobs(Some(&db), Some(&blobs), &dir.path().join("b"))
            .await
            .unwrap();
        let rb = registry(&elsewhere, &dir.path().join("b"));
        let v = elsewhere.get_model_version(v.id).await.unwrap().unwrap();
        let err = rb.activate(v.id).await.unwrap_err();
        assert!(err.to_string().contains("is missing from"), "{err}");
        // The same server, now with the bucket, publishes what only its directory holds.
        let bucketed = Store::connect_with_blobs(Some(&db), Some(&blobs), &dir.path().join("a"))
            .await
            .unwrap();
        let ra = registry(&bucketed, &dir.path().join("a"));
        assert_eq!(ra.publish_local_versions().await.unwrap(), 1);
        assert_eq!(
            ra.publish_local_versions().await.unwrap(),
            0,
            "already there"
        );
        rb.activate(v.id).await.unwrap();
        assert_eq!(rb.engine().active_version(), Some(v.version.clone()));
    }
}
