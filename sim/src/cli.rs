//! `commonfate sim …`: write COCO benchmark sets, draw the preview contact sheet,
//! measure the pick error-mode mix and the rendering speed.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use super::bench::{pick_bench, render_bench};
use super::corrupt::CorruptConfig;
use super::dataset::{DatasetSpec, Preset, write_dataset};
use super::preview::contact_sheet;
use super::world::WorldConfig;
use super::{NUM_CAMERAS, Split};

/// The simulated tabletop world.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: SimCommand,
}

/// Simulator subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Write a COCO instance-segmentation set of simulated images.
    Dataset(DatasetArgs),
    /// Draw a contact sheet of scenes with ground truth and one pick-and-place.
    Preview(PreviewArgs),
    /// Run random pick-and-places and compare the error-mode mix with the configured rates.
    Picks(PicksArgs),
    /// Time rendering (ms per camera frame) and PNG encoding.
    Bench(BenchArgs),
    /// Record passive pretraining data: objects moved by someone else, labelled by frame
    /// difference over the whole frame (connected components), as a COCO set for
    /// `commonfate train --coco`.
    Passive(PassiveArgs),
}

/// `sim passive`.
#[derive(Debug, Args)]
pub struct PassiveArgs {
    /// Before/after pairs to record (one image each).
    #[arg(long, default_value_t = 300)]
    pub count: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output COCO directory (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Cameras used in turn.
    #[arg(long, default_value_t = NUM_CAMERAS)]
    pub cameras: usize,
    /// A pixel moved when a channel changed by more than this (0..255).
    #[arg(long, default_value_t = 40)]
    pub threshold: u8,
    /// Smallest motion component kept, pixels.
    #[arg(long, default_value_t = 150)]
    pub min_area: u64,
    /// Every this many pairs the mover swaps the arena's objects for a new draw of 4–8
    /// training objects, so the pairs cover most of the 36 training identities (0 = never:
    /// only the world's first draw is ever moved).
    #[arg(long, default_value_t = 0)]
    pub object_interval: u32,
}

/// `sim dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// Paper preset: val (30 images, validation objects and backgrounds), test (200,
    /// test objects and backgrounds), human (1470, training objects and backgrounds).
    #[arg(long, value_enum, conflicts_with_all = ["objects", "backgrounds"])]
    pub split: Option<Preset>,
    /// Object identities (without --split).
    #[arg(long, value_enum)]
    pub objects: Option<Split>,
    /// Backgrounds (without --split).
    #[arg(long, value_enum)]
    pub backgrounds: Option<Split>,
    /// Number of images (required without --split; overrides the preset's count).
    #[arg(long)]
    pub count: Option<usize>,
    /// Seed; the same seed gives byte-identical output.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (must not exist unless --overwrite; its parent must exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing output directory.
    #[arg(long)]
    pub overwrite: bool,
    /// Use one camera for every image (default: cameras 0..3 in turn).
    #[arg(long)]
    pub camera: Option<usize>,
    /// Fewest objects per scene.
    #[arg(long, default_value_t = 4)]
    pub min_objects: usize,
    /// Most objects per scene.
    #[arg(long, default_value_t = 8)]
    pub max_objects: usize,
    /// Sensor-noise sigma in 0..255 units.
    #[arg(long, default_value_t = 2.5)]
    pub noise_sigma: f64,
    /// Rendering threads (default: available cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Corrupt the masks the way interaction labels are corrupted (partial masks,
    /// merged neighbours, spurious blobs, dropped objects); images stay identical to the
    /// clean set of the same seed and every change is listed in corruption.json.
    #[arg(long)]
    pub corrupt: bool,
    /// With --corrupt: probability that a mask loses 25-60 % of itself.
    #[arg(long, default_value_t = 0.2, requires = "corrupt")]
    pub corrupt_partial: f64,
    /// With --corrupt: probability that a mask is merged with a neighbour within --corrupt-merge-distance.
    #[arg(long, default_value_t = 0.15, requires = "corrupt")]
    pub corrupt_merge: f64,
    /// With --corrupt: largest gap in px between merged masks.
    #[arg(long, default_value_t = 12.0, requires = "corrupt")]
    pub corrupt_merge_distance: f64,
    /// With --corrupt: probability per image of a spurious blob annotation.
    #[arg(long, default_value_t = 0.2, requires = "corrupt")]
    pub corrupt_spurious: f64,
    /// With --corrupt: probability that a mask is dropped (a missed grasp).
    #[arg(long, default_value_t = 0.0, requires = "corrupt")]
    pub corrupt_drop: f64,
}

/// `sim preview`.
#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output PNG file.
    #[arg(long)]
    pub out: PathBuf,
    /// Down-scaling of each tile (1 = full 430x350 tiles).
    #[arg(long, default_value_t = 2)]
    pub scale: u32,
}

/// `sim picks`.
#[derive(Debug, Args)]
pub struct PicksArgs {
    /// Number of pick-and-places.
    #[arg(long, default_value_t = 1000)]
    pub count: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// World configuration as JSON (a file path); defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `sim bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Frames per camera.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs a `sim` subcommand.
pub fn run(args: SimArgs) -> Result<()> {
    match args.command {
        SimCommand::Dataset(a) => dataset(a),
        SimCommand::Preview(a) => {
            let sheet = contact_sheet(a.seed, a.scale)?;
            sheet
                .save(&a.out)
                .with_context(|| format!("writing {}", a.out.display()))?;
            eprintln!(
                "wrote {} ({}x{})",
                a.out.display(),
                sheet.width(),
                sheet.height()
            );
            Ok(())
        }
        SimCommand::Picks(a) => picks(a),
        SimCommand::Passive(a) => {
            let spec = super::passive::PassiveSpec {
                count: a.count,
                seed: a.seed,
                cameras: a.cameras,
                threshold: a.threshold,
                min_area: a.min_area,
                object_interval: a.object_interval,
                ..super::passive::PassiveSpec::default()
            };
            let bar = ProgressBar::new(a.count as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} passive pairs [{elapsed_precise}]",
                )
                .context("progress bar template")?,
            );
            let s = super::passive::record_passive(&spec, &a.out, &|n| bar.set_position(n as u64))?;
            bar.finish();
            eprintln!(
                "wrote {}: {} images, {} motion components, {} pairs with nothing moved, {} object identities moved",
                a.out.display(),
                s.images,
                s.annotations,
                s.empty,
                s.identities
            );
            Ok(())
        }
        SimCommand::Bench(a) => {
            let b = render_bench(a.frames, a.seed);
            println!("camera  ms/frame (capture: render + light + noise)");
            for (c, ms) in b.capture_ms.iter().enumerate() {
                println!("{c:>6}  {ms:8.2}");
            }
            println!(
                "ground truth masks (one camera): {:.2} ms",
                b.ground_truth_ms
            );
            println!("PNG encode (one frame):          {:.2} ms", b.png_ms);
            Ok(())
        }
    }
}

fn dataset(a: DatasetArgs) -> Result<()> {
    let mut spec = match (a.split, a.objects, a.backgrounds) {
        (Some(p), _, _) => DatasetSpec::preset(p, a.seed),
        (None, Some(o), Some(b)) => {
            let Some(count) = a.count else {
                bail!("--count is required with --objects/--backgrounds")
            };
            DatasetSpec::new(o, b, count, a.seed)
        }
        _ => {
            bail!("give either --split {{val|test|human}} or --objects, --backgrounds and --count")
        }
    };
    if let Some(c) = a.count {
        spec.count = c;
    }
    if let Some(c) = a.camera
        && c >= NUM_CAMERAS
    {
        bail!(
            "--camera {c} does not exist (cameras are 0..{})",
            NUM_CAMERAS - 1
        );
    }
    spec.camera = a.camera;
    spec.min_objects = a.min_objects;
    spec.max_objects = a.max_objects;
    spec.noise_sigma = a.noise_sigma;
    if a.corrupt {
        spec.corrupt = Some(CorruptConfig {
            partial_rate: a.corrupt_partial,
            merge_rate: a.corrupt_merge,
            merge_distance: a.corrupt_merge_distance,
            spurious_rate: a.corrupt_spurious,
            drop_rate: a.corrupt_drop,
        });
    }
    spec.validate().context("invalid dataset request")?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let bar = ProgressBar::new(spec.count as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:40}] {pos}/{len} images ({elapsed}, eta {eta})",
        )
        .expect("static progress template is valid; this is a bug")
        .progress_chars("=> "),
    );
    bar.set_message(format!(
        "{} objects on {} backgrounds",
        spec.objects, spec.backgrounds
    ));
    let summary = write_dataset(&spec, &a.out, a.overwrite, threads, &|| bar.inc(1));
    bar.finish_and_clear();
    let summary = summary.with_context(|| format!("writing dataset to {}", a.out.display()))?;
    eprintln!(
        "wrote {} images, {} annotations{} to {} in {:.1} s",
        summary.images,
        summary.annotations,
        if spec.corrupt.is_some() {
            format!(", {} corruptions", summary.corruptions)
        } else {
            String::new()
        },
        a.out.display(),
        summary.seconds
    );
    Ok(())
}

fn picks(a: PicksArgs) -> Result<()> {
    if a.count == 0 {
        bail!("--count must be at least 1");
    }
    let config: WorldConfig = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => WorldConfig::default(),
    };
    config.validate().context("invalid world configuration")?;
    let b = pick_bench(&config, a.count, a.seed);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&b)?);
        return Ok(());
    }
    println!(
        "{} pick-and-places, seed {} ({:.0} per second, physics only)\n",
        a.count, a.seed, b.per_second
    );
    println!("{:<22} {:>6} {:>7}", "outcome", "count", "share");
    for (name, n) in &b.mix {
        println!(
            "{name:<22} {n:>6} {:>6.1}%",
            100.0 * *n as f64 / a.count as f64
        );
    }
    println!(
        "\n{:<56} {:>9} {:>7} {:>10} {:>15}  ok",
        "conditional rate", "hits/n", "rate", "configured", "99.9% interval"
    );
    for r in &b.rates {
        if r.trials == 0 && r.configured.is_none() {
            println!("{}", r.name);
            continue;
        }
        println!(
            "{:<56} {:>9} {:>7.3} {:>10} {:>15}  {}",
            r.name,
            format!("{}/{}", r.hits, r.trials),
            r.rate(),
            r.configured.map_or("-".into(), |c| format!("{c:.3}")),
            format!("[{:.3}, {:.3}]", r.interval[0], r.interval[1]),
            if r.configured.is_none() {
                ""
            } else if r.consistent() {
                "yes"
            } else {
                "NO"
            }
        );
    }
    if b.rates.iter().any(|r| !r.consistent()) {
        bail!("a measured rate is outside its 99.9% interval around the configured rate");
    }
    Ok(())
}
