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

    /// Directory of a stored version.
    pub fn version_dir(&self, v: &ModelVersion) -> PathBuf {
        self.models_dir.join(&v.dir)
    }

    async fn load(&self, dir: PathBuf, version: String) -> Result<LoadedModel, RegistryError> {
        let (runtime, options) = (self.runtime.clone(), self.options.clone());
        tokio::task::spawn_blocking(move || LoadedModel::load(&dir, version, &runtime, &options))
            .await
            .map_err(|e| RegistryError::Invalid(format!("loading panicked: {e}")))?
            .map_err(RegistryError::Invalid)
    }

    /// Removes the staging directories (`.incoming-*`, `.upload-*`) a killed process left in
    /// the models directory: no version points at them. Returns how many were removed.
    pub fn sweep_leftovers(&self) -> usize {
        let Ok(entries) = std::fs::read_dir(&self.models_dir) else {
            return 0;
        };
        let mut removed = 0;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if (name.starts_with(".incoming-") || name.starts_with(".upload-"))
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
        let (config, sha, name, tmp) = blocking(move || {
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
            if let Err(e) = copied {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(e);
            }
            Ok((config, sha, name, tmp))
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
        let loaded = self.load(self.version_dir(&v), v.version.clone()).await?;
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
        let loaded = self.load(self.version_dir(&v), v.version.clone()).await?;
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
                .find(|v| {
                    v.onnx_sha256 == sha && v.config == config && self.version_dir(v).is_dir()
                });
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
