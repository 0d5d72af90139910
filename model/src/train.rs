//! Training: the loop (alternating score and mask batches from the background [`Loader`]),
//! the optimizer and learning-rate schedule, and the model directory it writes.
//!
//! A model directory holds:
//! - `config.json`: the [`NetConfig`] (the geometry the runtime needs);
//! - `weights.bpk`: the burn weights (burnpack record), loadable with [`load_net`];
//! - `train.json`: the [`TrainConfig`] used;
//! - `train_log.jsonl`: one [`LogEntry`] per logged step;
//! - `data.json`: a [`DataManifest`] (the data sources and how much was drawn from them);
//! - `trunk.onnx`, `mask.onnx`: the exported graphs of the model contract.
//!
//! [`train`] writes everything into a temporary sibling directory and renames it into place
//! at the end, so a failed run leaves no half-written model directory behind.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::config::NetConfig;
use crate::data::{BatchKind, DataInfo, Dataset, Loader, Sampler, SamplingConfig};
use crate::error::ModelError;
use crate::export::export_onnx;
use crate::loss::{MaskLoss, bce_with_logits, latent_targets};
use crate::net::Net;

/// File names inside a model directory.
pub mod files {
    /// Network configuration.
    pub const CONFIG: &str = "config.json";
    /// burn weights (burnpack).
    pub const WEIGHTS: &str = "weights.bpk";
    /// Training configuration.
    pub const TRAIN: &str = "train.json";
    /// Training log, one JSON object per line.
    pub const LOG: &str = "train_log.jsonl";
    /// Data manifest.
    pub const DATA: &str = "data.json";
}

/// The optimizer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// SGD with momentum (paper) and L2 weight decay.
    Sgd,
    /// AdamW with decoupled weight decay.
    Adamw,
}

/// Hyper-parameters of a training run (`train.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Optimizer steps (each one batch; score and mask batches alternate).
    pub steps: usize,
    /// Batch size (paper 32).
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps to the peak learning rate.
    pub warmup: usize,
    /// Fractions of `steps` at which the learning rate is multiplied by `lr_gamma`.
    pub lr_milestones: Vec<f64>,
    /// Step factor of the learning rate schedule.
    pub lr_gamma: f64,
    /// Optimizer.
    pub optimizer: OptimizerKind,
    /// SGD momentum (paper 0.9).
    pub momentum: f64,
    /// Weight decay (ref 5e-4).
    pub weight_decay: f64,
    /// Mask loss.
    pub loss: MaskLoss,
    /// Window sampling and augmentation.
    pub sampling: SamplingConfig,
    /// Seed of sampling and initialisation.
    pub seed: u64,
    /// Prepared batches the loader may hold.
    pub queue: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch: 32,
            // AdamW: measured with 600 steps of strong supervision (fast preset, first 40 sim
            // test images) AP@0.5 0.260 against SGD's 0.097 (lr 0.02, momentum 0.9): under
            // SGD the mask head's per-pixel mean loss gave it gradients too small to learn
            // shapes (its loss stalled at ≈ 0.27; AdamW's reaches 0.19).
            lr: 1e-3,
            warmup: 50,
            lr_milestones: vec![0.6, 0.85],
            lr_gamma: 0.1,
            optimizer: OptimizerKind::Adamw,
            momentum: 0.9,
            weight_decay: 5e-4,
            loss: MaskLoss::Ce,
            sampling: SamplingConfig::default(),
            seed: 0,
            queue: 4,
        }
    }
}

impl TrainConfig {
    /// Learning rate at `step` (0-based): warm-up, then stepped down at the milestones.
    pub fn lr_at(&self, step: usize) -> f64 {
        let warm = if self.warmup > 0 && step < self.warmup {
            (step + 1) as f64 / self.warmup as f64
        } else {
            1.0
        };
        let passed = self
            .lr_milestones
            .iter()
            .filter(|&&m| step as f64 >= m * self.steps as f64)
            .count();
        self.lr * warm * self.lr_gamma.powi(passed as i32)
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.batch == 0 {
            return Err(ModelError::Config("batch must be positive".into()));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(ModelError::Config(format!(
                "lr must be positive, got {}",
                self.lr
            )));
        }
        if let MaskLoss::Rsl(p) = &self.loss {
            p.validate()?;
        }
        Ok(())
    }
}

/// One line of `train_log.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogEntry {
    /// Step (1-based).
    pub step: usize,
    /// Loss of this step's batch.
    pub loss: f64,
    /// Most recent score-batch loss (none before the first score batch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_loss: Option<f64>,
    /// Most recent mask-batch loss (none before the first mask batch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_loss: Option<f64>,
    /// Which batch this step trained.
    pub kind: BatchKind,
    /// Training throughput over the last step (samples per second, including waiting for data).
    pub samples_per_s: f64,
    /// Learning rate used.
    pub lr: f64,
    /// For robust set loss mask steps: fraction of elements whose IoU constraint was met.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rsl_satisfied: Option<f64>,
    /// Seconds since training started.
    pub elapsed_s: f64,
}

/// `data.json`: what the model was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataManifest {
    /// The data set.
    pub data: DataInfo,
    /// Model directory this run fine-tuned, if any.
    pub init: Option<PathBuf>,
    /// Steps trained.
    pub steps: usize,
    /// Samples drawn (steps × batch).
    pub samples: usize,
}

/// The result of a finished run.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// The model directory written.
    pub dir: PathBuf,
    /// The log.
    pub log: Vec<LogEntry>,
    /// Wall time of the training loop in seconds.
    pub seconds: f64,
    /// Number of network parameters.
    pub parameters: usize,
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| ModelError::Json {
        path: path.into(),
        source: e,
    })?;
    std::fs::write(path, text + "\n").map_err(|e| ModelError::io(path, e))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| ModelError::Json {
        path: path.into(),
        source: e,
    })
}

/// Reads `config.json` of a model directory.
pub fn load_config(dir: &Path) -> Result<NetConfig, ModelError> {
    let cfg: NetConfig = read_json(&dir.join(files::CONFIG))?;
    cfg.validate()?;
    Ok(cfg)
}

/// Loads the burn network of a model directory onto `device` (use `Device::flex()` for
/// inference, `Device::flex().autodiff()` to train further).
pub fn load_net(dir: &Path, device: &Device) -> Result<Net, ModelError> {
    let cfg = load_config(dir)?;
    let path = dir.join(files::WEIGHTS);
    Net::new(&cfg, device)?
        .try_load_file(&path)
        .map_err(|e| ModelError::Record {
            path,
            message: e.to_string(),
        })
}

/// Writes the model directory files (weights, configs, manifest, ONNX) of `net` into `dir`.
pub fn save_model_dir(
    dir: &Path,
    net: &Net,
    train: &TrainConfig,
    manifest: &DataManifest,
    log: &[LogEntry],
) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    write_json(&dir.join(files::CONFIG), net.config())?;
    write_json(&dir.join(files::TRAIN), train)?;
    write_json(&dir.join(files::DATA), manifest)?;
    let log_path = dir.join(files::LOG);
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(&log_path).map_err(|e| ModelError::io(&log_path, e))?,
    );
    for entry in log {
        let line = serde_json::to_string(entry).map_err(|e| ModelError::Json {
            path: log_path.clone(),
            source: e,
        })?;
        writeln!(f, "{line}").map_err(|e| ModelError::io(&log_path, e))?;
    }
    f.flush().map_err(|e| ModelError::io(&log_path, e))?;
    let weights = dir.join(files::WEIGHTS);
    net.valid()
        .save_file(&weights)
        .map_err(|e| ModelError::Record {
            path: weights,
            message: e.to_string(),
        })?;
    export_onnx(&net.valid(), dir)
}

/// Writes an untrained model directory (seeded random weights, ONNX, config): a starting
/// point to serve before any training, and the fixture of serving tests.
pub fn write_untrained(dir: &Path, net_cfg: &NetConfig, seed: u64) -> Result<(), ModelError> {
    net_cfg.validate()?;
    let device = Device::flex();
    device.seed(seed);
    let net = Net::new(net_cfg, &device)?;
    let cfg = TrainConfig {
        steps: 0,
        seed,
        ..TrainConfig::default()
    };
    let manifest = DataManifest {
        data: DataInfo {
            sources: Vec::new(),
            images: 0,
            objects: 0,
        },
        init: None,
        steps: 0,
        samples: 0,
    };
    save_model_dir(dir, &net, &cfg, &manifest, &[])
}

/// Builds the optimizer of `cfg`.
fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    match cfg.optimizer {
        OptimizerKind::Sgd => SgdConfig::new()
            .with_momentum(Some(MomentumConfig {
                momentum: cfg.momentum,
                dampening: 0.0,
                nesterov: false,
            }))
            .with_weight_decay(Some(WeightDecayConfig {
                penalty: cfg.weight_decay as f32,
            }))
            .init(),
        OptimizerKind::Adamw => AdamWConfig::new()
            .with_weight_decay(cfg.weight_decay as f32)
            .init(),
    }
}

/// The training state: network, optimizer and the running losses. Exposed so tests and the
/// scheduler can drive training one step at a time.
pub struct Trainer {
    net: Net,
    optim: ModuleOptimizer,
    cfg: TrainConfig,
    device: Device,
    step: usize,
    score_loss: Option<f64>,
    mask_loss: Option<f64>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// A trainer for `net` (moved to the autodiff device).
    pub fn new(net: Net, cfg: &TrainConfig) -> Result<Self, ModelError> {
        cfg.validate()?;
        let device = Device::flex().autodiff();
        let net = net.to_device(&device).train();
        Ok(Self {
            net,
            optim: optimizer(cfg),
            cfg: cfg.clone(),
            device,
            step: 0,
            score_loss: None,
            mask_loss: None,
        })
    }

    /// The network as trained so far.
    pub fn net(&self) -> &Net {
        &self.net
    }

    /// One optimizer step on `batch`.
    pub fn step(&mut self, batch: &crate::data::Batch) -> Result<LogEntry, ModelError> {
        let start = Instant::now();
        let (b, s) = (batch.size, batch.crop);
        if batch.images.len() != b * 3 * s * s {
            return Err(ModelError::Input(format!(
                "batch of {b} crops of {s}² has {} values",
                batch.images.len()
            )));
        }
        let x = Tensor::<4>::from_data(
            TensorData::new(batch.images.clone(), [b, 3, s, s]),
            &self.device,
        );
        let lr = self.cfg.lr_at(self.step);
        let mut rsl_satisfied = None;
        let loss = match batch.kind {
            BatchKind::Score => {
                let logits = self.net.window_score(x);
                let labels = Tensor::<1>::from_data(
                    TensorData::new(batch.labels.clone(), [b]),
                    &self.device,
                );
                bce_with_logits(logits, labels)
            }
            BatchKind::Mask => {
                let m2 = self.net.config().mask_size.pow(2);
                if batch.masks.len() != b * m2 {
                    return Err(ModelError::Input(format!(
                        "mask batch has {} pixels, want {}",
                        batch.masks.len(),
                        b * m2
                    )));
                }
                let logits = self.net.window_mask(x);
                let target = match &self.cfg.loss {
                    MaskLoss::Ce => batch.masks.iter().map(|&v| f32::from(v)).collect(),
                    MaskLoss::Rsl(p) => {
                        let q = logits
                            .clone()
                            .detach()
                            .into_data()
                            .try_to_vec::<f32>()
                            .map_err(|e| ModelError::Input(format!("{e:?}")))?;
                        let (t, met) = latent_targets(&q, &batch.masks, m2, p)?;
                        rsl_satisfied = Some(met);
                        t
                    }
                };
                let target = Tensor::<2>::from_data(TensorData::new(target, [b, m2]), &self.device);
                bce_with_logits(logits, target)
            }
        };
        let value = f64::from(
            loss.clone()
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| ModelError::Input(format!("{e:?}")))?[0],
        );
        let grads = GradientsParams::from_grads(loss.backward(), &self.net);
        // The optimizer consumes the module and hands back the updated one.
        let net = self.net.clone();
        self.net = self.optim.step(lr, net, grads);
        match batch.kind {
            BatchKind::Score => self.score_loss = Some(value),
            BatchKind::Mask => self.mask_loss = Some(value),
        }
        self.step += 1;
        Ok(LogEntry {
            step: self.step,
            loss: value,
            score_loss: self.score_loss,
            mask_loss: self.mask_loss,
            kind: batch.kind,
            samples_per_s: b as f64 / start.elapsed().as_secs_f64().max(1e-9),
            lr,
            rsl_satisfied,
            elapsed_s: 0.0,
        })
    }

    /// The trained network without autodiff (for export and inference).
    pub fn finish(self) -> Net {
        self.net.valid()
    }
}

/// A sibling temporary directory for building `out`.
fn temp_sibling(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    out.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Options of [`train`] beyond the configurations.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Fine-tune from this model directory (its `config.json` defines the network).
    pub init: Option<PathBuf>,
    /// Replace `out` if it exists.
    pub force: bool,
}

/// Trains a network on `data` and writes the model directory `out`. `progress` is called
/// after every step. Network config comes from `net_cfg`, or from the `init` model directory.
pub fn train(
    net_cfg: &NetConfig,
    cfg: &TrainConfig,
    data: Arc<dyn Dataset>,
    out: &Path,
    opts: &RunOptions,
    progress: &mut dyn FnMut(&LogEntry),
) -> Result<TrainReport, ModelError> {
    cfg.validate()?;
    if out.exists() && !opts.force {
        return Err(ModelError::Config(format!(
            "{} exists (pass --force to replace it)",
            out.display()
        )));
    }
    let device = Device::flex().autodiff();
    let net = match &opts.init {
        // Loaded on the plain device: `Trainer::new` moves it to autodiff, where loading
        // directly would leave non-leaf (untrackable) parameters.
        Some(dir) => load_net(dir, &Device::flex())?,
        None => {
            // Seeded initialisation: burn draws initial weights from the device's generator.
            device.seed(cfg.seed);
            Net::new(net_cfg, &device)?
        }
    };
    let parameters = net.parameters();
    let net_cfg = net.config().clone();
    let sampler = Sampler::new(data.clone(), &net_cfg, &cfg.sampling, cfg.seed)?;
    let loader = Loader::spawn(sampler, cfg.batch, cfg.queue);
    let mut trainer = Trainer::new(net, cfg)?;
    let mut log = Vec::with_capacity(cfg.steps);
    let start = Instant::now();
    let mut last = Instant::now();
    for _ in 0..cfg.steps {
        let batch = loader.next_batch();
        let mut entry = trainer.step(&batch)?;
        let now = Instant::now();
        entry.samples_per_s = cfg.batch as f64 / (now - last).as_secs_f64().max(1e-9);
        entry.elapsed_s = (now - start).as_secs_f64();
        last = now;
        if !entry.loss.is_finite() {
            return Err(ModelError::Config(format!(
                "loss diverged at step {} (lr {})",
                entry.step, entry.lr
            )));
        }
        progress(&entry);
        log.push(entry);
    }
    drop(loader);
    let seconds = start.elapsed().as_secs_f64();
    let net = trainer.finish();
    let manifest = DataManifest {
        data: data.info(),
        init: opts.init.clone(),
        steps: cfg.steps,
        samples: cfg.steps * cfg.batch,
    };
    let tmp = temp_sibling(out);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
    }
    if let Err(e) = save_model_dir(&tmp, &net, cfg, &manifest, &log) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| ModelError::io(out, e))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| ModelError::io(out, e))?;
    Ok(TrainReport {
        dir: out.to_path_buf(),
        log,
        seconds,
        parameters,
    })
}
