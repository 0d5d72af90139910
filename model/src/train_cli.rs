//! `commonfate train`: trains the network on a COCO directory and writes a model directory
//! (weights, config, log, data manifest, ONNX), with a progress bar.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use crate::backend::TrainBackend;
use crate::config::NetConfig;
use crate::data::{DataSource, Dataset, SamplingConfig};
use crate::loss::{MaskLoss, RslParams};
use crate::train::{OptimizerKind, RunOptions, TrainConfig, train};

/// Mask loss choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LossArg {
    /// Cross-entropy against the given mask.
    Ce,
    /// Robust set loss.
    Rsl,
}

/// Augmentation choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AugmentArg {
    /// Flips, transposes, rotations up to ±45°, brightness, channel permutations, colour
    /// gains and saturation.
    Full,
    /// Horizontal flips and brightness only (the paper's).
    Basic,
}

/// Optimizer choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OptimizerArg {
    /// SGD with momentum.
    Sgd,
    /// AdamW.
    Adamw,
}

/// Train the segmentation network on a COCO directory.
#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    /// COCO directory (annotations.json + images/); repeat to train on several. Required
    /// unless --from-server gives the data.
    #[arg(long, env = "COMMONFATE_TRAIN_COCO")]
    pub coco: Vec<PathBuf>,
    /// Model directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
    /// Mask loss.
    #[arg(long, value_enum, default_value = "ce")]
    pub loss: LossArg,
    /// Optimizer steps (score and mask batches alternate).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Network preset: fast (2-core default), paper, or tiny (tests).
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Fine-tune from this model directory (its config.json replaces --preset).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Seed of initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Robust set loss: required IoU b with the given mask.
    #[arg(long, default_value_t = 0.75)]
    pub rsl_iou: f64,
    /// Robust set loss: bias step.
    #[arg(long, default_value_t = 0.1)]
    pub rsl_step: f32,
    /// Robust set loss: maximum rounds.
    #[arg(long, default_value_t = 25)]
    pub rsl_rounds: usize,
    /// Robust set loss: train the mask head with cross-entropy for this share of the run
    /// (0..1) first, then with the robust set loss (0 = from the first step).
    #[arg(long, default_value_t = 0.0)]
    pub rsl_after: f64,
    /// Batch size.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Peak learning rate (default: 0.02 for sgd, 0.001 for adamw).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Optimizer: adamw (default: its masks are far better here, see README) or sgd with
    /// momentum 0.9 (the paper's).
    #[arg(long, value_enum, default_value = "adamw")]
    pub optimizer: OptimizerArg,
    /// Linear learning-rate warm-up steps.
    #[arg(long, default_value_t = 50)]
    pub warmup: usize,
    /// Weight decay.
    #[arg(long, default_value_t = 5e-4)]
    pub weight_decay: f64,
    /// Override the network window size (pixels, a multiple of 16).
    #[arg(long)]
    pub window: Option<usize>,
    /// Override the preset's mask-head output side M (M×M logits, upsampled bilinearly to
    /// the window): smaller is smoother and cheaper.
    #[arg(long)]
    pub mask_size: Option<usize>,
    /// Refine the masks with stride-4 trunk features of this many channels (0 = off: the
    /// FC head alone, as in DeepMask). Sets the mask side M to 4·k (24 for the fast preset).
    #[arg(long)]
    pub refine: Option<usize>,
    /// Width of the refinement's hidden 3×3 conv (default 16).
    #[arg(long)]
    pub refine_hidden: Option<usize>,
    /// Crop augmentation: full (default; colour changes and rotations by up to ±45° make
    /// unseen objects and backgrounds far less foreign, see README) or basic (flips and
    /// brightness, as in the paper).
    #[arg(long, value_enum, default_value = "full")]
    pub augment: AugmentArg,
    /// Override the width of the mask head's hidden FC.
    #[arg(long)]
    pub mask_hidden: Option<usize>,
    /// Override the feature cells (16 px) of image context around every training crop.
    #[arg(long)]
    pub context: Option<usize>,
    /// Threads each step's batch is split over (each computes the gradient of its share;
    /// burn's own ops keep barely more than one core busy at batch 32).
    #[arg(long, default_value_t = TrainConfig::default().threads)]
    pub threads: usize,
    /// The backend training computes on: flex (burn's Rust CPU backend) or tch (LibTorch,
    /// in a build with the `tch` feature, whose default it then is; see docs/training.md).
    #[arg(long, value_enum, default_value_t = TrainConfig::default().backend)]
    pub backend: TrainBackend,
    /// Rotate each crop (and its mask) by up to ± this many degrees (default 45 with
    /// --augment full, 0 with basic; 0 = off). Overrides either --augment.
    #[arg(long)]
    pub rotate: Option<f64>,
    /// Share of the score head's negatives drawn from the data's background windows (the
    /// `negative_windows` of failed picks in the COCO images, as `export --background-windows`
    /// writes them), when it has any; 0 ignores them.
    #[arg(long, default_value_t = 0.2, value_parser = parse_fraction)]
    pub background_fraction: f64,
    /// Copy-paste augmentation: share of the crops around a labelled object whose pixels off
    /// its mask get another background (a random window of another image, or a random
    /// texture, see --paste-texture); 0 = off.
    #[arg(long, default_value_t = SamplingConfig::default().paste, value_parser = parse_fraction)]
    pub paste: f64,
    /// Share of the pastes whose background is a random texture (gratings of random period,
    /// sharpness and colours) instead of another image; the same share of random negatives
    /// becomes a pure texture crop.
    #[arg(long, default_value_t = SamplingConfig::default().paste_texture, value_parser = parse_fraction)]
    pub paste_texture: f64,
    /// Time budget in minutes: stop when it is spent even if --steps are not done; the
    /// learning-rate steps then fall at 60 % and 85 % of the budget (or of --steps, whichever
    /// comes first). The steps taken depend on the machine's speed.
    #[arg(long)]
    pub minutes: Option<f64>,
}

impl TrainArgs {
    /// The training configuration these arguments describe.
    pub fn train_config(&self) -> TrainConfig {
        let loss = match self.loss {
            LossArg::Ce => MaskLoss::Ce,
            LossArg::Rsl => MaskLoss::Rsl(RslParams {
                iou: self.rsl_iou,
                step: self.rsl_step,
                rounds: self.rsl_rounds,
            }),
        };
        let optimizer = match self.optimizer {
            OptimizerArg::Sgd => OptimizerKind::Sgd,
            OptimizerArg::Adamw => OptimizerKind::Adamw,
        };
        let lr = self.lr.unwrap_or(match optimizer {
            OptimizerKind::Sgd => 0.02,
            OptimizerKind::Adamw => 1e-3,
        });
        let mut sampling = SamplingConfig::default();
        if self.augment == AugmentArg::Basic {
            sampling = SamplingConfig {
                transpose: false,
                channel_shuffle: false,
                colour_gain: 0.0,
                saturation: 0.0,
                rotate: 0.0,
                ..sampling
            };
        }
        if let Some(r) = self.rotate {
            sampling.rotate = r;
        }
        sampling.background_fraction = self.background_fraction;
        sampling.paste = self.paste;
        sampling.paste_texture = self.paste_texture;
        TrainConfig {
            steps: self.steps,
            sampling,
            batch: self.batch,
            lr,
            warmup: self.warmup,
            optimizer,
            weight_decay: self.weight_decay,
            loss,
            seed: self.seed,
            threads: self.threads,
            max_seconds: self.minutes.map(|m| m * 60.0),
            rsl_after: self.rsl_after,
            backend: self.backend,
            ..TrainConfig::default()
        }
    }

    /// The network configuration these arguments describe.
    pub fn net_config(&self) -> anyhow::Result<NetConfig> {
        let mut cfg = NetConfig::preset(&self.preset)?;
        if let Some(w) = self.window {
            cfg.window = w;
            cfg.object_size = (w as f64 * 2.0 / 3.0).round();
        }
        if let Some(f) = self.refine {
            cfg.refine_channels = f;
            if f > 0 {
                cfg.mask_size = 4 * cfg.cells();
                if cfg.refine_hidden == 0 {
                    cfg.refine_hidden = 16;
                }
            }
        }
        if let Some(h) = self.refine_hidden {
            cfg.refine_hidden = h;
        }
        if let Some(m) = self.mask_size {
            cfg.mask_size = m;
        }
        if let Some(h) = self.mask_hidden {
            cfg.mask_hidden = h;
        }
        if let Some(c) = self.context {
            cfg.context = c;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// A fraction: a number in [0, 1] (a clap value parser).
pub fn parse_fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v} is not in [0, 1]")),
        Err(e) => Err(e.to_string()),
    }
}

/// Runs `commonfate train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let net_cfg = args.net_config()?;
    let cfg = args.train_config();
    // Bad options fail before the (slow) loading of the images.
    cfg.validate()?;
    let mut set = None;
    for dir in &args.coco {
        let s = DataSource::Coco { dir: dir.clone() }
            .load()
            .with_context(|| format!("reading training set {}", dir.display()))?;
        set = Some(match set {
            None => s,
            Some(prev) => crate::data::TrainSet::merge(prev, s),
        });
    }
    let set = set.context("no training data: give --coco DIR (or --from-server URL)")?;
    let info = set.info();
    eprintln!(
        "training {} ({} images, {} objects), preset {}, loss {:?}, {} steps of {}{}, on {}",
        args.out.display(),
        info.images,
        info.objects,
        if args.init.is_some() {
            "from --init"
        } else {
            &net_cfg.preset
        },
        cfg.loss,
        cfg.steps,
        cfg.batch,
        cfg.max_seconds
            .map(|t| format!(" or {:.1} minutes, whichever ends first", t / 60.0))
            .unwrap_or_default(),
        cfg.backend.describe(cfg.threads)
    );
    let bar = ProgressBar::new(cfg.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise} ETA {eta}] {msg}")
            .context("progress bar template")?,
    );
    let mut mean_rate = 0.0;
    let mut progress = |e: &crate::train::LogEntry| {
        mean_rate = if e.step == 1 {
            e.samples_per_s
        } else {
            0.9 * mean_rate + 0.1 * e.samples_per_s
        };
        bar.set_position(e.step as u64);
        let fmt = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4}"));
        bar.set_message(format!(
            "loss {:.4} score {} mask {} {:.1} samples/s lr {:.2e}",
            e.loss,
            fmt(e.score_loss),
            fmt(e.mask_loss),
            mean_rate,
            e.lr
        ));
    };
    let opts = RunOptions {
        init: args.init.clone(),
        force: args.force,
    };
    let data: Arc<dyn Dataset> = Arc::new(set);
    let report = train(&net_cfg, &cfg, data, &args.out, &opts, &mut progress)
        .with_context(|| format!("training {}", args.out.display()))?;
    bar.finish();
    let secs_per_step = report.seconds / report.log.len().max(1) as f64;
    eprintln!(
        "wrote {} ({} parameters) after {} steps in {:.1} s ({:.3} s/step, {:.1} samples/s)",
        report.dir.display(),
        report.parameters,
        report.log.len(),
        report.seconds,
        secs_per_step,
        cfg.batch as f64 / secs_per_step.max(1e-9)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        train: TrainArgs,
    }

    fn sampling(extra: &[&str]) -> SamplingConfig {
        let mut argv = vec!["train", "--coco", "c", "--out", "o"];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv)
            .unwrap()
            .train
            .train_config()
            .sampling
    }

    #[test]
    fn augment_presets_set_the_rotation() {
        let full = sampling(&[]);
        assert_eq!(full.rotate, 45.0);
        assert!(full.channel_shuffle && full.transpose);
        let basic = sampling(&["--augment", "basic"]);
        assert_eq!(basic.rotate, 0.0);
        assert!(!basic.channel_shuffle && !basic.transpose && basic.flip);
        assert_eq!(sampling(&["--rotate", "0"]).rotate, 0.0);
        assert_eq!(
            sampling(&["--augment", "basic", "--rotate", "30"]).rotate,
            30.0
        );
    }
}
