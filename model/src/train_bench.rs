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
    /// Timed steps per batch kind and loss (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Skip the training-step timing (search and loader only).
    #[arg(long)]
    pub no_steps: bool,
    /// Threads each step's batch is split over.
    #[arg(long, default_value_t = TrainConfig::default().threads)]
    pub threads: usize,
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
    if !args.no_steps {
        let net = Net::new(&cfg, &burn::tensor::Device::flex())?;
        println!("| parameters ({}) | {} |", cfg.preset, net.parameters());
        for loss in [MaskLoss::Ce, MaskLoss::Rsl(RslParams::default())] {
            let train = TrainConfig {
                batch: args.batch,
                loss,
                warmup: 0,
                threads: args.threads,
                ..TrainConfig::default()
            };
            let mut trainer = Trainer::new(net.clone(), &train)?;
            for kind in [BatchKind::Score, BatchKind::Mask] {
                if kind == BatchKind::Score && matches!(loss, MaskLoss::Rsl(_)) {
                    continue; // score steps do not depend on the mask loss
                }
                let batch = sampler.batch(kind, args.batch);
                trainer.step(&batch)?;
                let start = Instant::now();
                for _ in 0..args.steps {
                    trainer.step(&batch)?;
                }
                let per = start.elapsed().as_secs_f64() / args.steps as f64;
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
    Ok(())
}
