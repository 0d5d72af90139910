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
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::Instant;

use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::backend::TrainBackend;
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
    /// Threads one step's gradient is computed on, each over an interleaved share of the
    /// batch (batch norm then normalises each share by its own statistics). burn's ops alone
    /// keep ~1.25 cores busy at batch 32; 2 threads take a fast-preset step from ~0.30 to
    /// ~0.26 s on the 2-core machine it was measured on.
    #[serde(default = "one_thread")]
    pub threads: usize,
    /// Time budget in seconds: training stops when it is spent even if `steps` are not done,
    /// and the learning-rate milestones fall at fractions of the budget (whichever of the
    /// step count and the clock is further along). Runs with a budget depend on the speed
    /// of the machine; `train.json` and `data.json` record the steps actually taken.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_seconds: Option<f64>,
    /// With the robust set loss: the share of the run (0..1, in steps or of the time budget)
    /// whose mask batches train with cross-entropy against the given masks before the robust
    /// set loss takes over. 0 = the robust set loss from the first step.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub rsl_after: f64,
    /// The burn backend the run computes on (see [`TrainBackend`]). A `train.json` without
    /// it was trained on Flex.
    #[serde(default = "TrainBackend::legacy")]
    pub backend: TrainBackend,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn one_thread() -> usize {
    1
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
            threads: 2,
            max_seconds: None,
            rsl_after: 0.0,
            backend: TrainBackend::best(),
        }
    }
}

impl TrainConfig {
    /// Learning rate at `step` (0-based): warm-up, then stepped down at the milestones.
    pub fn lr_at(&self, step: usize) -> f64 {
        self.lr_at_progress(step, self.progress_at(step))
    }

    /// The share of a run without a time budget done at `step`.
    fn progress_at(&self, step: usize) -> f64 {
        step as f64 / self.steps.max(1) as f64
    }

    /// Learning rate at `step` (0-based) when a share `progress` (0..1) of the run is done:
    /// warm-up over the first `warmup` steps, then ×`lr_gamma` at every milestone passed.
    pub fn lr_at_progress(&self, step: usize, progress: f64) -> f64 {
        let warm = if self.warmup > 0 && step < self.warmup {
            (step + 1) as f64 / self.warmup as f64
        } else {
            1.0
        };
        let passed = self
            .lr_milestones
            .iter()
            .filter(|&&m| progress >= m)
            .count();
        self.lr * warm * self.lr_gamma.powi(passed as i32)
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.batch == 0 {
            return Err(ModelError::Config("batch must be positive".into()));
        }
        if let Some(t) = self.max_seconds
            && !(t.is_finite() && t > 0.0)
        {
            return Err(ModelError::Config(format!(
                "the time budget must be positive, got {t} s"
            )));
        }
        if self.threads == 0 {
            return Err(ModelError::Config("threads must be at least 1".into()));
        }
        self.backend.check()?;
        if !(0.0..=180.0).contains(&self.sampling.rotate) {
            return Err(ModelError::Config(format!(
                "rotate must be 0..=180 degrees, got {}",
                self.sampling.rotate
            )));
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
        if self.rsl_after != 0.0 && self.loss == MaskLoss::Ce {
            return Err(ModelError::Config(
                "rsl_after (--rsl-after) needs the robust set loss (--loss rsl)".into(),
            ));
        }
        if !(0.0..1.0).contains(&self.rsl_after) {
            return Err(ModelError::Config(format!(
                "rsl_after must be in 0..1 (a share of the run), got {}",
                self.rsl_after
            )));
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

/// Which samples of a batch of `b` each of `shards` shards takes: every `shards`-th one, so
/// every shard holds the batch's mix of positives and negatives. (Contiguous halves would put
/// the score batch's positives in one shard and its negatives in the other, and batch norm's
/// per-shard statistics would then tell the score head the label.)
fn shard_indices(b: usize, shards: usize) -> Vec<Vec<usize>> {
    (0..shards)
        .map(|i| (i..b).step_by(shards).collect())
        .collect()
}

/// One shard of a step: the network to differentiate and the crops and targets it covers.
struct ShardJob {
    net: Net,
    kind: BatchKind,
    n: usize,
    crop: usize,
    images: Vec<f32>,
    labels: Vec<f32>,
    masks: Vec<u8>,
    /// The shard's share of the batch.
    weight: f64,
    /// The mask loss of this step.
    loss: MaskLoss,
}

/// What one shard of a step computed.
struct ShardOut {
    /// Its loss, weighted by its share of the batch.
    loss: f64,
    grads: GradientsParams,
    rsl_satisfied: Option<f64>,
    weight: f64,
}

/// Forward and backward over one shard.
fn run_shard(job: ShardJob, device: &Device) -> Result<ShardOut, ModelError> {
    let (n, s) = (job.n, job.crop);
    let x = Tensor::<4>::from_data(TensorData::new(job.images, [n, 3, s, s]), device);
    let net = job.net;
    let mut rsl_satisfied = None;
    let value = match job.kind {
        BatchKind::Score => {
            let logits = net.window_score(x);
            let labels = Tensor::<1>::from_data(TensorData::new(job.labels, [n]), device);
            bce_with_logits(logits, labels)
        }
        BatchKind::Mask => {
            let m2 = net.config().mask_size.pow(2);
            let logits = net.window_mask(x);
            let target = match &job.loss {
                MaskLoss::Ce => job.masks.iter().map(|&v| f32::from(v)).collect(),
                MaskLoss::Rsl(p) => {
                    let q = logits
                        .clone()
                        .detach()
                        .into_data()
                        .try_to_vec::<f32>()
                        .map_err(|e| ModelError::Input(format!("{e:?}")))?;
                    let (t, met) = latent_targets(&q, &job.masks, m2, p)?;
                    rsl_satisfied = Some(met);
                    t
                }
            };
            let target = Tensor::<2>::from_data(TensorData::new(target, [n, m2]), device);
            bce_with_logits(logits, target)
        }
    };
    let value = value.mul_scalar(job.weight);
    let loss_value = f64::from(
        value
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| ModelError::Input(format!("{e:?}")))?[0],
    );
    let grads = GradientsParams::from_grads(value.backward(), &net);
    Ok(ShardOut {
        loss: loss_value,
        grads,
        rsl_satisfied,
        weight: job.weight,
    })
}

/// A long-lived thread running shards for a [`Trainer`].
struct ShardWorker {
    jobs: Option<SyncSender<ShardJob>>,
    results: Receiver<Result<ShardOut, ModelError>>,
    handle: Option<JoinHandle<()>>,
}

impl ShardWorker {
    fn spawn(i: usize, device: Device) -> Result<Self, ModelError> {
        let (jobs, job_rx) = sync_channel::<ShardJob>(1);
        let (result_tx, results) = sync_channel(1);
        let handle = std::thread::Builder::new()
            .name(format!("commonfate-train-{i}"))
            .spawn(move || {
                for job in job_rx {
                    if result_tx.send(run_shard(job, &device)).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| ModelError::Config(format!("cannot start a training thread: {e}")))?;
        Ok(Self {
            jobs: Some(jobs),
            results,
            handle: Some(handle),
        })
    }

    fn send(&self, job: ShardJob) -> Result<(), ModelError> {
        self.jobs
            .as_ref()
            .and_then(|tx| tx.send(job).ok())
            .ok_or_else(|| ModelError::Input("a training thread has stopped".into()))
    }

    fn recv(&self) -> Result<ShardOut, ModelError> {
        self.results
            .recv()
            .map_err(|_| ModelError::Input("a training thread has stopped".into()))?
    }
}

impl Drop for ShardWorker {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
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

pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| ModelError::Json {
        path: path.into(),
        source: e,
    })?;
    std::fs::write(path, text + "\n").map_err(|e| ModelError::io(path, e))
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ModelError> {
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
            negatives: 0,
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
    engine: Engine,
    cfg: TrainConfig,
    /// The network's mask side M.
    mask_size: usize,
    step: usize,
    score_loss: Option<f64>,
    mask_loss: Option<f64>,
    /// Share of the run done, when the caller tracks it (a time budget); else steps / steps.
    progress: Option<f64>,
}

/// What computes the steps of a [`Trainer`].
enum Engine {
    /// burn on Flex, each batch split over shards.
    Flex(Box<FlexTrainer>),
    /// LibTorch through `tch`.
    #[cfg(feature = "tch")]
    Tch(Box<crate::torch_train::TorchTrainer>),
}

/// burn on Flex: the network on the autodiff device, its optimizer and the shard threads.
struct FlexTrainer {
    net: Net,
    optim: ModuleOptimizer,
    device: Device,
    /// Threads for the shards after the first. They live as long as the trainer: burn's
    /// batch-norm running statistics are kept per thread id and merged when the same thread
    /// comes back, so a fresh thread per step would never fold its update in.
    workers: Vec<ShardWorker>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// A trainer for `net` on the backend of `cfg`.
    pub fn new(net: Net, cfg: &TrainConfig) -> Result<Self, ModelError> {
        cfg.validate()?;
        let mask_size = net.config().mask_size;
        let engine = match cfg.backend {
            TrainBackend::Flex => Engine::Flex(Box::new(FlexTrainer::new(net, cfg)?)),
            #[cfg(feature = "tch")]
            TrainBackend::Tch => {
                Engine::Tch(Box::new(crate::torch_train::TorchTrainer::new(net, cfg)?))
            }
            #[cfg(not(feature = "tch"))]
            TrainBackend::Tch => unreachable!("validate refuses a backend the build lacks"),
        };
        Ok(Self {
            engine,
            cfg: cfg.clone(),
            mask_size,
            step: 0,
            score_loss: None,
            mask_loss: None,
            progress: None,
        })
    }

    /// Sets the share of the run done (0..1) that the next steps' learning rate follows,
    /// instead of step / steps (see [`TrainConfig::max_seconds`]).
    pub fn set_progress(&mut self, progress: f64) {
        self.progress = Some(progress);
    }

    /// One optimizer step on `batch` (see [`FlexTrainer::step`] for how Flex splits it; on
    /// LibTorch the whole batch is one graph).
    pub fn step(&mut self, batch: &crate::data::Batch) -> Result<LogEntry, ModelError> {
        let start = Instant::now();
        let (b, s) = (batch.size, batch.crop);
        let px = 3 * s * s;
        if b == 0 || batch.images.len() != b * px {
            return Err(ModelError::Input(format!(
                "batch of {b} crops of {s}² has {} values",
                batch.images.len()
            )));
        }
        let m2 = self.mask_size.pow(2);
        match batch.kind {
            BatchKind::Score if batch.labels.len() != b => {
                return Err(ModelError::Input(format!(
                    "score batch of {b} has {} labels",
                    batch.labels.len()
                )));
            }
            BatchKind::Mask if batch.masks.len() != b * m2 => {
                return Err(ModelError::Input(format!(
                    "mask batch has {} pixels, want {}",
                    batch.masks.len(),
                    b * m2
                )));
            }
            _ => {}
        }
        let progress = self
            .progress
            .unwrap_or_else(|| self.cfg.progress_at(self.step));
        let lr = self.cfg.lr_at_progress(self.step, progress);
        let loss = if progress < self.cfg.rsl_after {
            MaskLoss::Ce
        } else {
            self.cfg.loss
        };
        let (value, satisfied) = match &mut self.engine {
            Engine::Flex(f) => f.step(batch, lr, loss)?,
            #[cfg(feature = "tch")]
            Engine::Tch(t) => t.step(batch, lr, loss)?,
        };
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
            rsl_satisfied: satisfied,
            elapsed_s: 0.0,
        })
    }

    /// The trained network without autodiff (for export and inference), on Flex.
    pub fn finish(self) -> Result<Net, ModelError> {
        match self.engine {
            Engine::Flex(f) => Ok(f.net.valid()),
            #[cfg(feature = "tch")]
            Engine::Tch(t) => t.finish(),
        }
    }
}

impl FlexTrainer {
    fn new(net: Net, cfg: &TrainConfig) -> Result<Self, ModelError> {
        let device = Device::flex().autodiff();
        let net = net.to_device(&device).train();
        let workers = (1..cfg.threads)
            .map(|i| ShardWorker::spawn(i, device.clone()))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            net,
            optim: optimizer(cfg),
            device,
            workers,
        })
    }

    /// One optimizer step at `lr`: the batch is cut into `threads` interleaved shards whose
    /// gradients are computed at once (the first on this thread, the others on the worker
    /// threads), each shard's loss weighted by its share of the batch so the summed gradient
    /// is the gradient of the batch mean, and applied together. Returns the loss and, for
    /// robust set loss steps, the share of IoU constraints met.
    fn step(
        &mut self,
        batch: &crate::data::Batch,
        lr: f64,
        loss: MaskLoss,
    ) -> Result<(f64, Option<f64>), ModelError> {
        let (b, s) = (batch.size, batch.crop);
        let px = 3 * s * s;
        let m2 = self.net.config().mask_size.pow(2);
        let shards = (self.workers.len() + 1).min(b);
        let mut jobs = shard_indices(b, shards).into_iter().map(|idx| {
            // A shard on another thread needs its own autodiff graph (one graph shared
            // between threads deadlocks burn's graph merging): a fork has its own leaves
            // under the same parameter ids, so its gradients add up with the others'.
            let net = if shards > 1 {
                self.net.clone().fork(&self.device)
            } else {
                self.net.clone()
            };
            let mut job = ShardJob {
                net,
                kind: batch.kind,
                n: idx.len(),
                crop: s,
                images: Vec::with_capacity(idx.len() * px),
                labels: Vec::with_capacity(idx.len()),
                masks: Vec::new(),
                weight: idx.len() as f64 / b as f64,
                loss,
            };
            for &j in &idx {
                job.images
                    .extend_from_slice(&batch.images[j * px..(j + 1) * px]);
                match batch.kind {
                    BatchKind::Score => job.labels.push(batch.labels[j]),
                    BatchKind::Mask => job
                        .masks
                        .extend_from_slice(&batch.masks[j * m2..(j + 1) * m2]),
                }
            }
            job
        });
        let own = jobs.next().expect("a batch has at least one shard");
        for (job, worker) in jobs.zip(&self.workers) {
            worker.send(job)?;
        }
        let mut outs = vec![run_shard(own, &self.device)];
        outs.extend(self.workers[..shards - 1].iter().map(ShardWorker::recv));
        let mut value = 0.0;
        let mut satisfied: Option<f64> = None;
        let mut acc = GradientsAccumulator::<Net>::new();
        for out in outs {
            let out = out?;
            value += out.loss;
            if let Some(met) = out.rsl_satisfied {
                *satisfied.get_or_insert(0.0) += met * out.weight;
            }
            acc.accumulate(&self.net, out.grads);
        }
        // The optimizer consumes the module and hands back the updated one.
        let net = self.net.clone();
        self.net = self.optim.step(lr, net, acc.grads());
        Ok((value, satisfied))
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
    // Every backend starts from a burn network: initialised (seeded) or loaded on Flex.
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
    for step in 0..cfg.steps {
        if let Some(budget) = cfg.max_seconds {
            let spent = start.elapsed().as_secs_f64();
            if spent >= budget {
                break;
            }
            trainer.set_progress((spent / budget).max(step as f64 / cfg.steps as f64));
        }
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
    let net = trainer.finish()?;
    let steps = log.len();
    let manifest = DataManifest {
        data: data.info(),
        init: opts.init.clone(),
        steps,
        samples: steps * cfg.batch,
    };
    let cfg = &TrainConfig {
        steps,
        ..cfg.clone()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_share_the_batch_mix_of_labels() {
        // A score batch lists its positives first; every shard must see both kinds in the
        // batch's proportion, or batch norm's per-shard statistics leak the label.
        let labels: Vec<f32> = (0..32).map(|i| if i < 16 { 1.0 } else { 0.0 }).collect();
        for shards in [1, 2, 3, 4] {
            let idx = shard_indices(32, shards);
            assert_eq!(idx.len(), shards);
            let mut all: Vec<usize> = idx.iter().flatten().copied().collect();
            all.sort_unstable();
            assert_eq!(all, (0..32).collect::<Vec<_>>(), "each sample exactly once");
            for shard in &idx {
                let pos = shard.iter().filter(|&&j| labels[j] == 1.0).count() as f64;
                let share = pos / shard.len() as f64;
                assert!((share - 0.5).abs() <= 0.1, "{shards} shards: {shard:?}");
            }
        }
    }
}
