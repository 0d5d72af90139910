//! `commonfate bench train`: measures what training costs on this machine and prints a table:
//! the robust set loss search for a batch of 32 56×56 masks, the loader alone (samples/s,
//! single thread), seconds per training step for score and mask batches (ce and rsl), and the
//! process's peak resident memory. Benchmarks print numbers; nothing here asserts a time.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::backend::TrainBackend;
use crate::config::NetConfig;
use crate::data::{
    BatchKind, DataSource, Dataset, Sampler, SamplingConfig, TrainImage, TrainSet, synthetic,
};
use crate::loss::{MaskLoss, RslParams, latent_targets};
use crate::net::Net;
use crate::train::{TrainConfig, Trainer};

/// Benchmark the training pipeline.
#[derive(Debug, Clone, Args)]
pub struct TrainBenchArgs {
    /// Network preset to time (fast, paper, tiny).
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// COCO directory to sample from (default: a synthetic set of 430×350 images).
    #[arg(long)]
    pub coco: Option<PathBuf>,
    /// Batch size.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Timed steps per batch kind and loss (after --warmup untimed ones).
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Untimed steps before each timing (allocator and kernel caches warm up; PyTorch's
    /// first steps are several times slower than later ones).
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Skip the training-step timing (search and loader only).
    #[arg(long)]
    pub no_steps: bool,
    /// Threads each step's batch is split over.
    #[arg(long, default_value_t = TrainConfig::default().threads)]
    pub threads: usize,
    /// The backend the steps run on (flex, or tch in a build with the `tch` feature).
    #[arg(long, value_enum, default_value_t = TrainConfig::default().backend)]
    pub backend: TrainBackend,
    /// Also time the same network in a reference framework, after commonfate's steps, and
    /// print both side by side with their ratio. `torch` runs model/bench/torch_bench.py
    /// (embedded in the binary) with `python3` (or $COMMONFATE_PYTHON); it needs
    /// `pip install torch` and is skipped with a message when PyTorch is missing.
    #[arg(long, value_enum)]
    pub reference: Option<Reference>,
    /// The reference's variants to time (comma-separated): eager, channels_last, compile
    /// (channels_last with torch.compile). The ratio is against the first.
    #[arg(long, default_value = "eager")]
    pub reference_variants: String,
}

/// A reference implementation of the network to time beside commonfate's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Reference {
    /// PyTorch on the CPU (model/bench/torch_bench.py).
    Torch,
}

/// The PyTorch twin of the network, shipped inside the binary so `bench train --reference
/// torch` works from any directory.
const TORCH_BENCH: &str = include_str!("../bench/torch_bench.py");

/// Mean seconds per step of each step kind, for one reference variant.
#[derive(Debug, Clone, serde::Deserialize)]
struct ReferenceTimes {
    score_s: f64,
    mask_s: f64,
}

impl ReferenceTimes {
    fn of(&self, kind: BatchKind) -> f64 {
        match kind {
            BatchKind::Score => self.score_s,
            BatchKind::Mask => self.mask_s,
        }
    }
}

/// What `torch_bench.py` prints.
#[derive(Debug, Clone, serde::Deserialize)]
struct ReferenceRun {
    torch: String,
    threads: usize,
    parameters: usize,
    variants: std::collections::BTreeMap<String, ReferenceTimes>,
}

/// Runs the PyTorch reference on `cfg`; `Ok(None)` (with the reason printed) when Python or
/// PyTorch is missing.
fn run_torch_reference(
    cfg: &NetConfig,
    args: &TrainBenchArgs,
) -> anyhow::Result<Option<(ReferenceRun, Vec<String>)>> {
    let dir = tempfile::tempdir().context("temporary directory for the reference")?;
    let script = dir.path().join("torch_bench.py");
    std::fs::write(&script, TORCH_BENCH).context("writing torch_bench.py")?;
    let config = dir.path().join("config.json");
    std::fs::write(&config, serde_json::to_string_pretty(cfg)?).context("writing config.json")?;
    let python = std::env::var("COMMONFATE_PYTHON").unwrap_or_else(|_| "python3".into());
    let variants: Vec<String> = args
        .reference_variants
        .split(',')
        .map(|v| v.trim().to_string())
        .filter(|v| !v.is_empty())
        .collect();
    anyhow::ensure!(
        !variants.is_empty(),
        "--reference-variants names no variant (eager, channels_last, compile)"
    );
    let output = match std::process::Command::new(&python)
        .arg(&script)
        .arg("--config")
        .arg(&config)
        .args(["--batch", &args.batch.to_string()])
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", &args.threads.to_string()])
        .args(["--variants", &variants.join(",")])
        .stderr(std::process::Stdio::inherit())
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            println!("\nPyTorch reference skipped: cannot run {python}: {e}");
            return Ok(None);
        }
    };
    if output.status.code() == Some(3) {
        println!(
            "\nPyTorch reference skipped: PyTorch is not installed for {python} (pip install torch)"
        );
        return Ok(None);
    }
    anyhow::ensure!(
        output.status.success(),
        "the PyTorch reference failed ({})",
        output.status
    );
    let text = String::from_utf8_lossy(&output.stdout);
    let line = text.lines().last().unwrap_or_default();
    let run: ReferenceRun = serde_json::from_str(line)
        .with_context(|| format!("reading the PyTorch reference's output {line:?}"))?;
    Ok(Some((run, variants)))
}

/// Prints commonfate's step times beside the reference's, with commonfate / reference.
fn print_side_by_side(
    cfg: &NetConfig,
    args: &TrainBenchArgs,
    parameters: usize,
    ours: &StepTimes,
    reference: &ReferenceRun,
    variants: &[String],
) {
    println!();
    println!(
        "Side by side: {} preset, batch {} at crop {}², forward + backward + AdamW, {} timed \
         steps after {} untimed ones, {} threads",
        cfg.preset,
        args.batch,
        cfg.crop(),
        args.steps,
        args.warmup,
        args.threads
    );
    let same = if reference.parameters == parameters {
        "same"
    } else {
        "DIFFERENT"
    };
    println!(
        "trainable parameters: commonfate {parameters}, PyTorch {} ({same}); PyTorch {} on {} \
         threads",
        reference.parameters, reference.torch, reference.threads
    );
    println!();
    let mut header = format!("| step | commonfate ({}) |", args.backend);
    let mut rule = "|---|---|".to_string();
    for v in variants {
        header += &format!(" PyTorch {v} |");
        rule += "---|";
    }
    header += &format!(" ratio (commonfate / PyTorch {}) |", variants[0]);
    rule += "---|";
    println!("{header}");
    println!("{rule}");
    for (name, kind, mine) in [
        ("score", BatchKind::Score, ours.score),
        ("mask (ce)", BatchKind::Mask, ours.mask_ce),
    ] {
        let mut row = format!("| {name} | {:.1} ms |", mine * 1e3);
        for v in variants {
            match reference.variants.get(v) {
                Some(t) => row += &format!(" {:.1} ms |", t.of(kind) * 1e3),
                None => row += " - |",
            }
        }
        let ratio = reference
            .variants
            .get(&variants[0])
            .map(|t| format!("{:.2}", mine / t.of(kind)))
            .unwrap_or_else(|| "-".into());
        row += &format!(" {ratio} |");
        println!("{row}");
    }
}

/// commonfate's mean seconds per step, by kind.
#[derive(Debug, Clone, Copy, Default)]
struct StepTimes {
    score: f64,
    mask_ce: f64,
}

/// Mean seconds of the latent target search over a batch of `n` M×M masks.
pub fn bench_rsl(n: usize, m: usize, reps: usize) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let m2 = m * m;
    // Noisy masks (a disc plus speckle) and logits that half agree with them.
    let mut masks = vec![0u8; n * m2];
    let mut logits = vec![0f32; n * m2];
    for e in 0..n {
        let r = rng.random_range(0.2..0.45) * m as f64;
        for p in 0..m2 {
            let (y, x) = (
                (p / m) as f64 - m as f64 / 2.0,
                (p % m) as f64 - m as f64 / 2.0,
            );
            let inside = x * x + y * y < r * r;
            masks[e * m2 + p] = u8::from(inside ^ rng.random_bool(0.05));
            logits[e * m2 + p] = if inside { 1.0 } else { -1.0 } * rng.random_range(-1.5..3.0f32);
        }
    }
    let p = RslParams::default();
    let start = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(latent_targets(&logits, &masks, m2, &p).expect("consistent sizes"));
    }
    start.elapsed().as_secs_f64() / reps as f64
}

/// Peak resident set size of this process in MiB (Linux `VmHWM`), if known.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn synthetic_set(n: usize) -> TrainSet {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let images = (0..n)
        .map(|i| {
            let (img, masks) = synthetic::image(430, 350, 6, &mut rng);
            TrainImage::new(format!("synthetic-{i}"), img, &masks)
        })
        .collect();
    TrainSet::from_images("synthetic", images)
}

/// Runs `commonfate bench train`.
pub fn run(args: TrainBenchArgs) -> anyhow::Result<()> {
    let cfg = NetConfig::preset(&args.preset)?;
    let set: Arc<dyn Dataset> = Arc::new(match &args.coco {
        Some(dir) => DataSource::Coco { dir: dir.clone() }
            .load()
            .with_context(|| format!("reading {}", dir.display()))?,
        None => synthetic_set(16),
    });
    println!("| measurement | value |");
    println!("|---|---|");
    let rsl = bench_rsl(32, 56, 50);
    println!(
        "| robust set loss search, batch 32 × 56² | {:.2} ms |",
        rsl * 1e3
    );

    let mut sampler = Sampler::new(set.clone(), &cfg, &SamplingConfig::default(), 2)?;
    for kind in [BatchKind::Score, BatchKind::Mask] {
        let reps = 10;
        let start = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(sampler.batch(kind, args.batch));
        }
        let secs = start.elapsed().as_secs_f64();
        println!(
            "| loader alone, {kind:?} batches (1 thread, crop {}²) | {:.0} samples/s |",
            cfg.crop(),
            (reps * args.batch) as f64 / secs
        );
    }
    anyhow::ensure!(
        args.reference.is_none() || !args.no_steps,
        "--reference compares training steps: it cannot go with --no-steps"
    );
    args.backend.check()?;
    let mut times = StepTimes::default();
    let mut parameters = 0;
    if !args.no_steps {
        let net = Net::new(&cfg, &burn::tensor::Device::flex())?;
        parameters = net.trainable_parameters();
        println!("| backend | {} |", args.backend.describe(args.threads));
        println!(
            "| trainable parameters ({}) | {} |",
            cfg.preset,
            net.trainable_parameters()
        );
        for loss in [MaskLoss::Ce, MaskLoss::Rsl(RslParams::default())] {
            let train = TrainConfig {
                batch: args.batch,
                loss,
                warmup: 0,
                threads: args.threads,
                backend: args.backend,
                ..TrainConfig::default()
            };
            let mut trainer = Trainer::new(net.clone(), &train)?;
            for kind in [BatchKind::Score, BatchKind::Mask] {
                if kind == BatchKind::Score && matches!(loss, MaskLoss::Rsl(_)) {
                    continue; // score steps do not depend on the mask loss
                }
                let batch = sampler.batch(kind, args.batch);
                for _ in 0..args.warmup {
                    trainer.step(&batch)?;
                }
                let start = Instant::now();
                for _ in 0..args.steps {
                    trainer.step(&batch)?;
                }
                let per = start.elapsed().as_secs_f64() / args.steps as f64;
                match (kind, loss) {
                    (BatchKind::Score, _) => times.score = per,
                    (BatchKind::Mask, MaskLoss::Ce) => times.mask_ce = per,
                    _ => {}
                }
                let name = match (kind, loss) {
                    (BatchKind::Score, _) => "score".to_string(),
                    (BatchKind::Mask, MaskLoss::Ce) => "mask, ce".to_string(),
                    (BatchKind::Mask, MaskLoss::Rsl(_)) => "mask, rsl".to_string(),
                };
                println!(
                    "| {} step ({name}), batch {} at crop {}² | {per:.3} s |",
                    cfg.preset,
                    args.batch,
                    cfg.crop()
                );
            }
        }
    }
    if let Some(mib) = peak_rss_mib() {
        println!("| peak RSS | {mib:.0} MiB |");
    }
    if args.reference == Some(Reference::Torch)
        && let Some((run, variants)) = run_torch_reference(&cfg, &args)?
    {
        print_side_by_side(&cfg, &args, parameters, &times, &run, &variants);
    }
    Ok(())
}
