//! `commonfate bench curve`: the learning curve of the active loop (the paper's Fig. 3a) and
//! its comparisons, at interaction budgets of the paper's order on 2 cores.
//!
//! 1. Render the test split (test objects on test backgrounds) and the validation split;
//!    score the bottom-up baseline on both.
//! 2. Passive pretraining (objects moved by someone else, labelled by frame difference): the
//!    first version.
//! 3. Stages at growing budgets (cumulative interactions, default 250, 1000, 4000, 16000):
//!    the sim robots collect the new interactions on the previous version's hypotheses
//!    through the fast in-process path ([`crate::harness::collect`]), the examples join a pool
//!    (every positive and every failed pick's background window; past `--max-images` a
//!    uniform sample of all of them, [`crate::harness::sample`]), and the next version
//!    trains *from the previous one* for steps in proportion to the new interactions. Every
//!    version is scored on both splits, with the robots' pick success on it and test recall
//!    at precision ≥ 0.5.
//! 4. Beside it: strong supervision on as many sim scenes with every mask (same steps,
//!    same chain), CE vs RSL at the largest budget over `--loss-seeds` (the last stage
//!    retrained from the same parent; the chain's own loss at `--seed` is its last stage),
//!    and passive pairs at `--passive-budget` against the active version of that budget.
//!
//! Writes `OUT/curve.json`, `OUT/curve.md` and `OUT/curve-ap30.png`, `OUT/curve-ap50.png`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use commonfate_model::config::NetConfig;
use commonfate_model::data::{Dataset, Instance, Sampler, SamplingConfig, TrainSet};
use commonfate_model::loss::MaskLoss;
use commonfate_model::train::{RunOptions, TrainConfig};
use commonfate_sim::dataset::{DatasetSpec, write_dataset};
use commonfate_sim::{Split, WorldConfig};
use commonfate_worker::cli_work::GraspKind;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::demo::{Evaluator, SplitScore, score};
use crate::experiments::mean_std;
use crate::harness::collect::{CollectOptions, CollectStats, Pool, PoolSet, Positive, collect};

/// The learning curve and its comparisons (see the module documentation).
#[derive(Debug, Clone, Args)]
pub struct CurveArgs {
    /// Output directory (sets, models, tables, plots).
    #[arg(long, default_value = "commonfate-curve")]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Go on with the run in --out where it stopped, with the same arguments (but
    /// --loss-seeds and --ablate-windows, which may add comparisons to a finished run): what
    /// its curve.json holds is kept, the pool is read back from OUT/checkpoint/pool.cbor, and
    /// only the stages and comparisons still missing run. The result is the one an
    /// uninterrupted run gives.
    #[arg(long)]
    pub resume: bool,
    /// Cumulative interaction budgets, one stage each, comma separated and increasing.
    #[arg(long, value_delimiter = ',', default_value = "250,1000,4000,16000")]
    pub budgets: Vec<u64>,
    /// Seed of the worlds, the policy and training.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Mask loss of the active chain: `rsl` (robust set loss) or `ce`.
    #[arg(long, default_value = "rsl")]
    pub loss: String,
    /// Training steps per new interaction of a stage (training grows with the data).
    #[arg(long, default_value_t = 0.3)]
    pub steps_per_interaction: f64,
    /// Fewest training steps of a stage.
    #[arg(long, default_value_t = 200)]
    pub min_steps: usize,
    /// Positive examples kept in the pool (beyond, a uniform sample of all; ≈ 0.45 MB each).
    #[arg(long, default_value_t = 8000)]
    pub max_images: usize,
    /// Background windows kept in the pool (small crops).
    #[arg(long, default_value_t = 8000)]
    pub max_backgrounds: usize,
    /// Share of the score head's negatives drawn from background windows (0 = none).
    #[arg(long, default_value_t = 0.2)]
    pub background_fraction: f64,
    /// A failed pick on a hypothesis the model scored at least this gives no background
    /// window, on any camera (a failed pick on a confident hypothesis can be a missed grasp
    /// on an object). Unset: every failed pick gives one, as the server labels.
    #[arg(long)]
    pub negative_max_score: Option<f64>,
    /// Collector threads (one sim robot and one single-threaded engine each).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Scales the robots' segmentation scans (comma separated; `--policy-scales` alone: the
    /// model's own).
    #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "1.19")]
    pub policy_scales: Vec<f64>,
    /// Windows the robots' segmentation sends to the mask head (the policy needs 10
    /// hypotheses, not the 150 of an evaluation).
    #[arg(long, default_value_t = 40)]
    pub policy_windows: usize,
    /// Each robot's arena changes its background every this many interactions (0 = never).
    #[arg(long, default_value_t = WorldConfig::default().background_interval)]
    pub background_interval: u32,
    /// Every this many interactions a person swaps the objects on each robot's arena for a
    /// new draw of 4–8 training objects (0 = never: each robot keeps the 4–8 objects its
    /// world was made with, a fraction of the 36).
    #[arg(long, default_value_t = 0)]
    pub object_interval: u32,
    /// Passive pretraining pairs (the first version).
    #[arg(long, default_value_t = 200)]
    pub passive: usize,
    /// Passive pretraining steps.
    #[arg(long, default_value_t = 300)]
    pub passive_steps: usize,
    /// Every this many passive pretraining pairs the mover swaps the arena's objects for a
    /// new draw of 4–8 training objects (0 = never). The passive pairs compared with the
    /// active loop at --passive-budget swap at --object-interval, as the robots do.
    #[arg(long, default_value_t = 0)]
    pub passive_object_interval: u32,
    /// Test images (test objects on test backgrounds).
    #[arg(long, default_value_t = 200)]
    pub test_images: usize,
    /// Validation images.
    #[arg(long, default_value_t = 30)]
    pub val_images: usize,
    /// Skip the strong-supervision chain.
    #[arg(long)]
    pub no_strong: bool,
    /// Where the robots' jaws go on a chosen hypothesis: `centroid` (the paper's) or
    /// `planned` (the grasp near the centroid whose jaws meet the fewest hypothesis masks,
    /// for the sim's gripper).
    #[arg(long, value_enum, default_value_t = GraspKind::Centroid)]
    pub grasp: GraspKind,
    /// Seeds of the CE vs RSL comparison at the largest budget (`--loss-seeds` alone: skip).
    #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "1,2,3")]
    pub loss_seeds: Vec<u64>,
    /// Beside CE and RSL at the largest budget, also RSL without the background windows
    /// (`--background-fraction 0`) for every seed of --loss-seeds: what the failed picks add.
    #[arg(long)]
    pub ablate_windows: bool,
    /// Budget at which passive pairs are compared with the active loop (0 = skip; must be
    /// one of --budgets).
    #[arg(long, default_value_t = 1000)]
    pub passive_budget: u64,
    /// Network preset.
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Labeling parameters as JSON (the server's `--label-config` format; missing fields
    /// take their defaults).
    #[arg(long)]
    pub label_config: Option<PathBuf>,
}

/// One scored model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Point {
    /// Which chain: `active`, `strong`, `passive-pairs`, `bottom-up`, `loss-ce`, `loss-rsl`.
    pub chain: String,
    /// Interactions (or labelled scenes, or passive pairs) it was trained on.
    pub budget: u64,
    /// Training steps of its chain so far.
    pub steps: usize,
    /// Seed.
    pub seed: u64,
    /// Test split.
    pub test: SplitScore,
    /// Validation split.
    pub val: SplitScore,
    /// Seconds its training took.
    pub train_seconds: f64,
}

/// One stage's collection.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage {
    /// Cumulative budget at its end.
    pub budget: u64,
    /// Version acted on.
    pub acted_on: String,
    /// Collection statistics.
    pub stats: CollectStats,
    /// Positives and background windows in the pool after it.
    pub pool_positives: usize,
    /// See `pool_positives`.
    pub pool_backgrounds: usize,
    /// Positives and background windows offered to the pool by all stages so far, of which
    /// it keeps a uniform sample.
    pub offered: (u64, u64),
    /// Share of the sampler's random negatives on the pool that fall on an object no label
    /// names (the sim knows), out of `unlabelled_draws`.
    pub unlabelled_rate: f64,
    /// Random negatives drawn for `unlabelled_rate`.
    pub unlabelled_draws: usize,
    /// Training steps of the stage.
    pub steps: usize,
}

fn one() -> u32 {
    1
}

/// `curve.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurveReport {
    /// The arguments.
    pub args: serde_json::Value,
    /// Machine.
    pub machine: String,
    /// Seconds in all (over every invocation of a resumed run).
    pub seconds: f64,
    /// Invocations that wrote to it (1 for a run that never stopped).
    #[serde(default = "one")]
    pub invocations: u32,
    /// Stages of the active loop.
    pub stages: Vec<Stage>,
    /// Every scored model.
    pub points: Vec<Point>,
}

fn style(t: &str) -> anyhow::Result<ProgressStyle> {
    ProgressStyle::with_template(t).context("progress bar template")
}

/// The share of random negatives drawn from `positives` that are near-positive for an
/// object their label does not name, over `draws` draws.
pub fn unlabelled_rate(
    positives: &[Arc<Positive>],
    net: &NetConfig,
    draws: usize,
    seed: u64,
) -> anyhow::Result<(f64, usize)> {
    if positives.is_empty() || draws == 0 {
        return Ok((0.0, 0));
    }
    let data: Arc<dyn Dataset> = Arc::new(PoolSet::new("pool", positives.to_vec(), Vec::new()));
    let mut sampler = Sampler::new(data, net, &SamplingConfig::default(), seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut hits, mut n) = (0usize, 0usize);
    for _ in 0..draws * 4 {
        if n >= draws {
            break;
        }
        let i = rng.random_range(0..positives.len());
        let Some(w) = sampler.random_negative(i) else {
            continue;
        };
        n += 1;
        if positives[i]
            .unlabelled
            .iter()
            .any(|o: &Instance| sampler.near_positive(o, &w))
        {
            hits += 1;
        }
    }
    Ok((hits as f64 / n.max(1) as f64, n))
}

fn scores(ev: &Evaluator, model: &Path) -> anyhow::Result<(SplitScore, SplitScore)> {
    let e = ev.evaluate(model)?;
    Ok((e.test, e.val))
}

fn stage_steps(args: &CurveArgs, new: u64) -> usize {
    ((new as f64 * args.steps_per_interaction).ceil() as usize).max(args.min_steps)
}

#[allow(clippy::too_many_arguments)]
fn train_from(
    net: &NetConfig,
    init: &Path,
    data: Arc<dyn Dataset>,
    out: &Path,
    steps: usize,
    loss: &str,
    seed: u64,
    background_fraction: f64,
    bar: &ProgressBar,
    what: &str,
) -> anyhow::Result<f64> {
    let cfg = TrainConfig {
        steps,
        loss: MaskLoss::from_name(loss)?,
        seed,
        warmup: 10,
        sampling: SamplingConfig {
            background_fraction,
            ..SamplingConfig::default()
        },
        ..TrainConfig::default()
    };
    let opts = RunOptions {
        init: Some(init.to_path_buf()),
        force: true,
    };
    let r = commonfate_model::train::train(net, &cfg, data, out, &opts, &mut |e| {
        crate::progress::say(
            bar,
            format!("{what}: step {}/{steps} loss {:.3}", e.step, e.loss),
        )
    })?;
    Ok(r.seconds)
}

fn copy_dir(from: &Path, to: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        if e.file_type()?.is_file() {
            std::fs::copy(e.path(), to.join(e.file_name()))
                .with_context(|| format!("copying {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// The pool as a training set (its examples shared, not copied).
fn pool_set(pool: &Pool) -> Arc<dyn Dataset> {
    Arc::new(PoolSet::new(
        "interactions",
        pool.positives(),
        pool.backgrounds(),
    ))
}

/// Folders under `sets` that the run renders from its seeds and reads back: the evaluation
/// splits, a stage's strongly labelled scenes and the passive pairs.
const SCRATCH: [&str; 5] = [
    "test",
    "val",
    "strong",
    "passive-pretrain",
    "passive-compare",
];

/// Removes what an invocation left of the [`SCRATCH`] folders, rendered or half-rendered (with
/// the hidden `.NAME.partial-PID` folders a render writes into before its rename), so that a
/// resume renders them again.
fn remove_scratch(sets: &Path) -> anyhow::Result<()> {
    let Ok(entries) = std::fs::read_dir(sets) else {
        return Ok(());
    };
    for e in entries {
        let e = e.with_context(|| format!("reading {}", sets.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let base = name
            .strip_prefix('.')
            .and_then(|n| n.split_once(".partial-"))
            .map_or(name.as_str(), |(base, _)| base);
        if SCRATCH.contains(&base) {
            let d = e.path();
            let removed = if d.is_dir() {
                std::fs::remove_dir_all(&d)
            } else {
                std::fs::remove_file(&d)
            };
            removed.with_context(|| format!("removing {}", d.display()))?;
        }
    }
    Ok(())
}

/// What the pool's checkpoint saves beside the examples.
#[derive(Debug, Serialize, Deserialize)]
struct Checkpoint {
    /// Stages whose interactions the pool holds.
    collected: usize,
    /// The last of those stages' collection statistics.
    stats: CollectStats,
}

/// One line on a stage's collection, printed before its training: rate, pick success,
/// what the sim did on the hypotheses, the failed-pick windows kept and how many of them lie
/// on an object, and that share by the hypothesis' score.
fn collection_line(stage: usize, st: &CollectStats) -> String {
    let h = &st.hypothesis_picks;
    let n = h.total().max(1) as f64;
    let all = st.all_cameras();
    let (kept, wrong) = (all.backgrounds, all.backgrounds_on_object);
    let bins: Vec<String> = st
        .failed_by_score
        .iter()
        .map(|b| format!("{}:{}", b.windows, b.on_object))
        .collect();
    let causes: Vec<String> = h.causes.counts().iter().map(u64::to_string).collect();
    format!(
        "stage {stage}: collected {} interactions at {:.1}/s; pick success {:.1} %; on a \
         hypothesis nothing/no hold/slipped/nudged/lifted {:.1}/{:.1}/{:.1}/{:.1}/{:.1} %, \
         misses too wide/jaw on neighbour/jaw beside/too thin/no grip/slipped {}; \
         {kept} failed-pick windows kept, {:.1} % on an object; by score tenth \
         (windows:on object) {}",
        st.interactions,
        st.rate(),
        100.0 * st.pick_success(),
        100.0 * h.nothing as f64 / n,
        100.0 * h.no_hold as f64 / n,
        100.0 * h.slipped as f64 / n,
        100.0 * h.nudged as f64 / n,
        100.0 * h.grasped as f64 / n,
        causes.join("/"),
        100.0 * wrong as f64 / kept.max(1) as f64,
        bins.join(" ")
    )
}

/// Where the pool's checkpoint is.
fn checkpoint_path(out: &Path) -> PathBuf {
    out.join("checkpoint").join("pool.cbor")
}

/// The arguments as `curve.json` records them.
fn args_json(args: &CurveArgs) -> serde_json::Value {
    serde_json::json!({
        "budgets": args.budgets, "seed": args.seed, "loss": args.loss,
        "steps_per_interaction": args.steps_per_interaction, "min_steps": args.min_steps,
        "max_images": args.max_images, "max_backgrounds": args.max_backgrounds,
        "background_fraction": args.background_fraction, "workers": args.workers,
        "policy_scales": args.policy_scales, "policy_windows": args.policy_windows,
        "background_interval": args.background_interval, "object_interval": args.object_interval,
        "passive": args.passive, "passive_object_interval": args.passive_object_interval,
        "passive_steps": args.passive_steps, "test_images": args.test_images,
        "val_images": args.val_images, "strong": !args.no_strong,
        "loss_seeds": args.loss_seeds, "ablate_windows": args.ablate_windows,
        "passive_budget": args.passive_budget, "preset": args.preset,
        "label_config": args.label_config, "negative_max_score": args.negative_max_score,
        // The paper's grasp is recorded as unset, as runs from before the option record it.
        "grasp": (args.grasp == GraspKind::Planned).then_some("planned"),
    })
}

/// Arguments that a resumed run may change: they only add comparisons at the end.
const MAY_CHANGE_ON_RESUME: [&str; 2] = ["loss_seeds", "ablate_windows"];

/// A run to go on with: its report so far and its pool, checked against `args`.
struct Resumed {
    report: CurveReport,
    /// The pool and its checkpoint (`None`: no stage had collected yet).
    pool: Option<(Pool, Checkpoint)>,
}

fn load_resumed(args: &CurveArgs) -> anyhow::Result<Resumed> {
    let path = args.out.join("curve.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "--resume: reading {} (is {} a curve run?)",
            path.display(),
            args.out.display()
        )
    })?;
    let report: CurveReport =
        serde_json::from_str(&text).with_context(|| format!("--resume: {}", path.display()))?;
    let now = args_json(args);
    let differ: Vec<String> = now
        .as_object()
        .expect("args_json is an object")
        .iter()
        .filter(|(k, _)| !MAY_CHANGE_ON_RESUME.contains(&k.as_str()))
        // A key an older run did not record was unset (null) then.
        .map(|(k, v)| {
            (
                k,
                report
                    .args
                    .get(k.as_str())
                    .unwrap_or(&serde_json::Value::Null),
                v,
            )
        })
        .filter(|(_, before, now)| before != now)
        .map(|(k, before, now)| format!("{k}: {before} before, {now} now"))
        .collect();
    if !differ.is_empty() {
        anyhow::bail!(
            "--resume: the run in {} had other arguments ({}); only {} may change",
            args.out.display(),
            differ.join("; "),
            MAY_CHANGE_ON_RESUME
                .map(|k| format!("--{}", k.replace('_', "-")))
                .join(", ")
        );
    }
    let cp = checkpoint_path(&args.out);
    let pool = if cp.exists() {
        let (pool, meta): (Pool, Checkpoint) =
            crate::harness::pool_file::load(&cp, args.max_images, args.max_backgrounds)?;
        let done = report.stages.len();
        if meta.collected != done && meta.collected != done + 1 {
            anyhow::bail!(
                "--resume: {} holds {} stages' interactions but curve.json {done} finished stages",
                cp.display(),
                meta.collected
            );
        }
        Some((pool, meta))
    } else if report.stages.is_empty() {
        None
    } else {
        anyhow::bail!(
            "--resume: {} has {} finished stages but no pool checkpoint {}",
            args.out.display(),
            report.stages.len(),
            cp.display()
        );
    };
    Ok(Resumed { report, pool })
}

fn check_args(args: &CurveArgs) -> anyhow::Result<()> {
    if args.budgets.is_empty()
        || args.budgets.windows(2).any(|w| w[0] >= w[1])
        || args.budgets[0] == 0
    {
        anyhow::bail!("--budgets must be positive and increasing, e.g. 250,1000,4000,16000");
    }
    if args.passive_budget != 0 && !args.budgets.contains(&args.passive_budget) {
        anyhow::bail!(
            "--passive-budget {} is not one of --budgets {:?}",
            args.passive_budget,
            args.budgets
        );
    }
    if !(0.0..=1.0).contains(&args.background_fraction) {
        anyhow::bail!("--background-fraction must be in [0, 1]");
    }
    if args
        .negative_max_score
        .is_some_and(|t| !(0.0..=1.0).contains(&t))
    {
        anyhow::bail!("--negative-max-score must be in [0, 1]");
    }
    if !args.steps_per_interaction.is_finite()
        || args.steps_per_interaction < 0.0
        || args.workers == 0
        || args.max_images == 0
    {
        anyhow::bail!("--steps-per-interaction must be ≥ 0, --workers and --max-images positive");
    }
    MaskLoss::from_name(&args.loss).context("--loss")?;
    Ok(())
}

/// Runs the curve (or, with `--resume`, what is missing of it).
pub fn run(args: CurveArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    check_args(&args)?;
    let label = match &args.label_config {
        Some(p) => {
            commonfate_server::label::LabelConfig::from_file(p).map_err(|e| anyhow::anyhow!(e))?
        }
        None => Default::default(),
    };
    let net = NetConfig::preset(&args.preset)?;
    let resumed = if args.resume {
        Some(load_resumed(&args)?)
    } else {
        crate::demo::prepare_out(&args.out, args.force)?;
        None
    };
    let sets = args.out.join("sets");
    let models = args.out.join("models");
    std::fs::create_dir_all(&sets)?;
    std::fs::create_dir_all(&models)?;

    let last = *args.budgets.last().expect("budgets checked non-empty");
    let strong_stages = if args.no_strong {
        0
    } else {
        args.budgets.len()
    };
    let total = 3
        + 2 * args.budgets.len() as u64
        + strong_stages as u64
        + (2 + u64::from(args.ablate_windows)) * args.loss_seeds.len() as u64
        + u64::from(args.passive_budget != 0);
    let bar = ProgressBar::new(total);
    bar.set_style(style(
        "curve {bar:30} {pos}/{len} [{elapsed_precise} ETA {eta}] {msg}",
    )?);
    bar.enable_steady_tick(Duration::from_millis(500));

    // What an earlier invocation finished (nothing for a new run).
    let (mut points, mut stages, prior, pool, mut pending) = match resumed {
        Some(r) => {
            let (pool, pending) = match r.pool {
                Some((pool, cp)) => {
                    let pending = (cp.collected > r.report.stages.len()).then_some(cp.stats);
                    (pool, pending)
                }
                None => (Pool::new(args.max_images, args.max_backgrounds), None),
            };
            crate::progress::println(
                &bar,
                format!(
                    "resuming {}: {} of {} stages finished{}, {} models scored",
                    args.out.display(),
                    r.report.stages.len(),
                    args.budgets.len(),
                    if pending.is_some() {
                        ", the next one's interactions collected"
                    } else {
                        ""
                    },
                    r.report.points.len()
                ),
            );
            (
                r.report.points,
                r.report.stages,
                (r.report.seconds, r.report.invocations),
                pool,
                pending,
            )
        }
        None => (
            Vec::new(),
            Vec::new(),
            (0.0, 0),
            Pool::new(args.max_images, args.max_backgrounds),
            None,
        ),
    };
    let has = |points: &[Point], chain: &str, budget: u64, seed: u64| {
        points
            .iter()
            .any(|p| p.chain == chain && p.budget == budget && p.seed == seed)
    };
    let write =
        |stages: &[Stage], points: &[Point]| write_outputs(&args, started, prior, stages, points);

    // 1. Evaluation sets (rendered again on a resume: the same seed gives the same images)
    // and the bottom-up baseline.
    crate::progress::say(&bar, "rendering the test and validation splits");
    if args.resume {
        remove_scratch(&sets)?;
    }
    let ev = Evaluator::prepare(&sets, args.test_images, args.val_images, 1)?;
    bar.inc(1);
    if !has(&points, "bottom-up", 0, args.seed) {
        crate::progress::say(&bar, "bottom-up proposals on both splits");
        let (bu_test, bu_test_dets) =
            crate::experiments::evaluate_bottom_up(&ev.test_dir, &ev.test)?;
        let (bu_val, bu_val_dets) = crate::experiments::evaluate_bottom_up(&ev.val_dir, &ev.val)?;
        points.push(Point {
            chain: "bottom-up".into(),
            budget: 0,
            steps: 0,
            seed: args.seed,
            test: score(&ev.test, &bu_test, &bu_test_dets)?,
            val: score(&ev.val, &bu_val, &bu_val_dets)?,
            train_seconds: 0.0,
        });
        write(&stages, &points)?;
    }
    bar.inc(1);

    // 2. Passive pretraining.
    let v0 = models.join("v0-passive");
    if !(has(&points, "active", 0, args.seed) && v0.is_dir()) {
        points.retain(|p| !(p.budget == 0 && (p.chain == "active" || p.chain == "strong")));
        let t = Instant::now();
        crate::demo::pretrain_passive(
            &sets.join("passive-pretrain"),
            &v0,
            &net,
            (args.passive, args.passive_steps),
            args.passive_object_interval,
            MaskLoss::Ce,
            args.seed,
            &|n| crate::progress::say(&bar, format!("recording passive pair {n}")),
            &mut |step, loss| {
                crate::progress::say(
                    &bar,
                    format!(
                        "passive pretraining step {step}/{} loss {loss:.3}",
                        args.passive_steps
                    ),
                )
            },
        )?;
        let (test, val) = scores(&ev, &v0)?;
        points.push(Point {
            chain: "active".into(),
            budget: 0,
            steps: 0,
            seed: args.seed,
            test: test.clone(),
            val: val.clone(),
            train_seconds: t.elapsed().as_secs_f64(),
        });
        if !args.no_strong {
            points.push(Point {
                chain: "strong".into(),
                ..points.last().expect("just pushed").clone()
            });
        }
        write(&stages, &points)?;
    }
    bar.inc(1);

    // 3. The active loop, with the strong chain beside it.
    let world = WorldConfig {
        background_interval: args.background_interval,
        object_interval: args.object_interval,
        ..WorldConfig::default()
    };
    let grasp = crate::harness::grasp_mode(args.grasp, &world);
    let opts = CollectOptions {
        label,
        workers: args.workers,
        windows: args.policy_windows,
        scales: (!args.policy_scales.is_empty()).then(|| args.policy_scales.clone()),
        world,
        negative_max_score: args.negative_max_score,
        grasp,
        ..CollectOptions::default()
    };
    // Every stage's examples are offered to one pool, a uniform sample of all of them that
    // never holds more than its caps (memory stays bounded whatever the budgets). After each
    // stage's collection it is saved with the stage's statistics, so that a stopped run goes
    // on from there.
    let checkpoint = checkpoint_path(&args.out);
    let (mut prev, mut prev_strong) = (v0.clone(), v0.clone());
    let (mut steps_so_far, mut prev_budget) = (0usize, 0u64);
    let mut parent_of_last = v0.clone();
    for (k, &budget) in args.budgets.iter().enumerate() {
        let new = budget - prev_budget;
        let dir = models.join(format!("v{}-{budget}", k + 1));
        if k < stages.len() {
            // Finished by an earlier invocation.
            if !dir.is_dir() {
                anyhow::bail!(
                    "--resume: stage {} is finished in curve.json but its model {} is missing",
                    k + 1,
                    dir.display()
                );
            }
            bar.inc(2);
        } else {
            let acted_on = prev
                .file_name()
                .map_or(String::new(), |f| f.to_string_lossy().into_owned());
            let stats = match pending.take() {
                Some(stats) => stats,
                None => {
                    let stats = collect(
                        Some(&prev),
                        new,
                        args.seed * 100 + k as u64,
                        &opts,
                        &pool,
                        &|n| {
                            if n % 50 == 0 {
                                crate::progress::say(
                                    &bar,
                                    format!(
                                        "stage {}: interaction {}/{budget}",
                                        k + 1,
                                        prev_budget + n
                                    ),
                                )
                            }
                        },
                    )?;
                    crate::progress::say(&bar, format!("stage {}: saving the pool", k + 1));
                    std::fs::create_dir_all(checkpoint.parent().expect("a file in a folder"))?;
                    let cp = Checkpoint {
                        collected: k + 1,
                        stats,
                    };
                    crate::harness::pool_file::save(&pool, &cp, &checkpoint)?;
                    cp.stats
                }
            };
            crate::progress::println(&bar, collection_line(k + 1, &stats));
            bar.inc(1);
            let (rate, draws) = unlabelled_rate(&pool.positives(), &net, 2000, args.seed)?;
            let (pool_positives, pool_backgrounds) = pool.sizes();
            let steps = if pool_positives == 0 {
                // Nothing to train on yet: the version carries over unchanged.
                crate::progress::println(
                    &bar,
                    format!(
                        "stage {}: no positive label in {budget} interactions; the model stays",
                        k + 1
                    ),
                );
                copy_dir(&prev, &dir)?;
                0
            } else {
                stage_steps(&args, new)
            };
            let secs = if steps == 0 {
                0.0
            } else {
                train_from(
                    &net,
                    &prev,
                    pool_set(&pool),
                    &dir,
                    steps,
                    &args.loss,
                    args.seed,
                    args.background_fraction,
                    &bar,
                    &format!("stage {}: training on {budget} interactions", k + 1),
                )?
            };
            crate::progress::say(&bar, format!("stage {}: evaluating", k + 1));
            let (test, val) = scores(&ev, &dir)?;
            points.push(Point {
                chain: "active".into(),
                budget,
                steps: steps_so_far + steps,
                seed: args.seed,
                test,
                val,
                train_seconds: secs,
            });
            stages.push(Stage {
                budget,
                acted_on,
                stats,
                pool_positives,
                pool_backgrounds,
                offered: pool.seen(),
                unlabelled_rate: rate,
                unlabelled_draws: draws,
                steps,
            });
            write(&stages, &points)?;
            bar.inc(1);
        }
        let steps = stages[k].steps;
        steps_so_far += steps;
        let out_s = models.join(format!("strong-{budget}"));
        // The strong chain's stage, unless it is off or an earlier invocation scored it.
        if !args.no_strong {
            if !(has(&points, "strong", budget, args.seed) && out_s.is_dir()) {
                let n = (budget as usize).min(args.max_images);
                crate::progress::say(
                    &bar,
                    format!("stage {}: rendering {n} labelled scenes", k + 1),
                );
                let dir_s = sets.join("strong");
                write_dataset(
                    &DatasetSpec::new(Split::Train, Split::Train, n, args.seed * 100 + k as u64),
                    &dir_s,
                    false,
                    2,
                    &|| {},
                )?;
                let data: Arc<dyn Dataset> = Arc::new(TrainSet::from_coco(&dir_s)?);
                let _ = std::fs::remove_dir_all(&dir_s);
                let secs = train_from(
                    &net,
                    &prev_strong,
                    data,
                    &out_s,
                    steps,
                    "ce",
                    args.seed,
                    args.background_fraction,
                    &bar,
                    &format!("stage {}: strong supervision on {n} scenes", k + 1),
                )?;
                let (test, val) = scores(&ev, &out_s)?;
                points.retain(|p| !(p.chain == "strong" && p.budget == budget));
                points.push(Point {
                    chain: "strong".into(),
                    budget,
                    steps: steps_so_far,
                    seed: args.seed,
                    test,
                    val,
                    train_seconds: secs,
                });
                write(&stages, &points)?;
            }
            bar.inc(1);
            prev_strong = out_s;
        }
        parent_of_last = prev.clone();
        prev = dir;
        prev_budget = budget;
    }

    // 4a. CE vs RSL at the largest budget: the last stage retrained from its parent.
    let last_steps = stages
        .last()
        .map_or(args.min_steps, |s| s.steps.max(args.min_steps));
    let seeds = if pool.sizes().0 == 0 {
        &[][..]
    } else {
        &args.loss_seeds[..]
    };
    let mut variants = vec![
        ("ce", "ce", args.background_fraction),
        ("rsl", "rsl", args.background_fraction),
    ];
    if args.ablate_windows {
        variants.push(("rsl-no-windows", "rsl", 0.0));
    }
    // The chain's own last stage is one of the variants when it trained with the same
    // loss, seed and windows from the same parent for the same steps: the same training,
    // so its scores are taken instead of training it again.
    let chain_last = match stages.last() {
        Some(st) if st.steps == last_steps => points
            .iter()
            .rev()
            .find(|p| p.chain == "active" && p.budget == last)
            .cloned(),
        _ => None,
    };
    for &seed in seeds {
        for &(name, loss, fraction) in &variants {
            let chain = format!("loss-{name}");
            if has(&points, &chain, last, seed) {
                // Scored by an earlier invocation.
                bar.inc(1);
                continue;
            }
            if let Some(p) = chain_last.as_ref().filter(|_| {
                loss == args.loss && seed == args.seed && fraction == args.background_fraction
            }) {
                crate::progress::println(
                    &bar,
                    format!("{name} seed {seed} at {last}: the active chain's last stage"),
                );
                points.push(Point { chain, ..p.clone() });
                bar.inc(1);
                write(&stages, &points)?;
                continue;
            }
            let out = models.join(format!("loss-{name}-seed{seed}"));
            let secs = train_from(
                &net,
                &parent_of_last,
                pool_set(&pool),
                &out,
                last_steps,
                loss,
                seed,
                fraction,
                &bar,
                &format!("{name} seed {seed} at {last}"),
            )?;
            let (test, val) = scores(&ev, &out)?;
            points.push(Point {
                chain,
                budget: last,
                steps: steps_so_far,
                seed,
                test,
                val,
                train_seconds: secs,
            });
            let _ = std::fs::remove_dir_all(&out);
            bar.inc(1);
            write(&stages, &points)?;
        }
    }
    drop(pool);

    // 4b. Passive pairs at an equal budget, from the same start with the same steps.
    if args.passive_budget != 0 && !has(&points, "passive-pairs", args.passive_budget, args.seed) {
        let b = args.passive_budget;
        let steps: usize = stages
            .iter()
            .take_while(|s| s.budget <= b)
            .map(|s| s.steps)
            .sum();
        let pairs = (b as usize).min(args.max_images);
        let dir = sets.join("passive-compare");
        crate::progress::say(&bar, format!("recording {pairs} passive pairs"));
        commonfate_sim::passive::record_passive(
            &commonfate_sim::passive::PassiveSpec {
                count: pairs,
                seed: args.seed + 500,
                object_interval: args.object_interval,
                ..Default::default()
            },
            &dir,
            &|_| {},
        )?;
        let data: Arc<dyn Dataset> = Arc::new(TrainSet::from_coco(&dir)?);
        let _ = std::fs::remove_dir_all(&dir);
        let out = models.join(format!("passive-pairs-{b}"));
        let secs = train_from(
            &net,
            &v0,
            data,
            &out,
            steps,
            &args.loss,
            args.seed,
            args.background_fraction,
            &bar,
            &format!("passive pairs ({pairs})"),
        )?;
        let (test, val) = scores(&ev, &out)?;
        points.push(Point {
            chain: "passive-pairs".into(),
            budget: b,
            steps,
            seed: args.seed,
            test,
            val,
            train_seconds: secs,
        });
    }
    bar.inc(u64::from(args.passive_budget != 0));
    bar.finish_and_clear();
    let report = write(&stages, &points)?;
    eprintln!("{}", markdown(&report));
    eprintln!(
        "curve finished in {:.0} s{}: {}",
        report.seconds,
        if report.invocations > 1 {
            format!(" over {} invocations", report.invocations)
        } else {
            String::new()
        },
        args.out.join("curve.md").display()
    );
    if checkpoint.exists() {
        eprintln!(
            "the pool's checkpoint {} lets --resume add --loss-seeds; delete it when done",
            checkpoint.display()
        );
    }
    Ok(())
}

/// The tables of `curve.md`.
pub fn markdown(r: &CurveReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Learning curve ({:.0} s, {})\n\n| chain | budget | steps | test AP@0.3 | test AP@0.5 | test recall @ P≥0.5 | val AP@0.3 | val AP@0.5 |\n|---|---|---|---|---|---|---|---|",
        r.seconds, r.machine
    );
    for p in r.points.iter().filter(|p| !p.chain.starts_with("loss-")) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            p.chain,
            p.budget,
            p.steps,
            p.test.ap30,
            p.test.ap50,
            p.test.recall_at_p50,
            p.val.ap30,
            p.val.ap50
        );
    }
    let _ = writeln!(
        s,
        "\n## Collection per stage\n\n| budget | acted on | interactions/s | pick success (camera 0 positive) | sim carried | failed picks' windows (all / kept) | of them on an object (all / kept) | dropped as confident (on an object) | random negatives on an unlabelled object | pool positives / backgrounds (of offered) | steps |\n|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for st in &r.stages {
        let t = st.stats.all_cameras();
        let (bg, bad) = (t.backgrounds, t.backgrounds_on_object);
        let (all, all_bad) = (t.candidates, t.candidates_on_object);
        let (dropped, dropped_bad) = (t.confident_dropped, t.confident_dropped_on_object);
        let _ = writeln!(
            s,
            "| {} | {} | {:.1} | {:.1} % | {:.1} % | {all} / {bg} | {:.1} % / {:.1} % | {dropped} ({:.1} %) | {:.1} % ({} draws) | {} / {} (of {} / {}) | {} |",
            st.budget,
            st.acted_on,
            st.stats.rate(),
            100.0 * st.stats.pick_success(),
            100.0 * st.stats.carried as f64 / st.stats.interactions.max(1) as f64,
            100.0 * all_bad as f64 / all.max(1) as f64,
            100.0 * bad as f64 / bg.max(1) as f64,
            100.0 * dropped_bad as f64 / dropped.max(1) as f64,
            100.0 * st.unlabelled_rate,
            st.unlabelled_draws,
            st.pool_positives,
            st.pool_backgrounds,
            st.offered.0,
            st.offered.1,
            st.steps
        );
    }
    let _ = writeln!(
        s,
        "\n## What the sim did in the picks per stage\n\nPicks on a hypothesis, then exploratory ones: the jaws closed on nothing; a miss that moved nothing with a grasp quality of 0: a jaw on material, too thin, or placed where the jaws give no hold (no hold); a miss that moved nothing with a quality above 0 (slipped); a miss that nudged it; an object lifted.\n\n| budget | on a hypothesis: nothing / no hold / slipped / nudged / lifted | exploratory: nothing / no hold / slipped / nudged / lifted |\n|---|---|---|"
    );
    let modes = |m: &crate::harness::collect::PickModes| {
        let n = m.total().max(1) as f64;
        format!(
            "{:.1} / {:.1} / {:.1} / {:.1} / {:.1} % of {}",
            100.0 * m.nothing as f64 / n,
            100.0 * m.no_hold as f64 / n,
            100.0 * m.slipped as f64 / n,
            100.0 * m.nudged as f64 / n,
            100.0 * m.grasped as f64 / n,
            m.total()
        )
    };
    for st in r
        .stages
        .iter()
        .filter(|st| st.stats.hypothesis_picks.total() + st.stats.explore_picks.total() > 0)
    {
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            st.budget,
            modes(&st.stats.hypothesis_picks),
            modes(&st.stats.explore_picks)
        );
    }
    let causes = |m: &crate::harness::collect::PickModes| {
        let c = m.causes.counts();
        let n = m.causes.total().max(1) as f64;
        format!(
            "{} % of {}",
            c.iter()
                .map(|k| format!("{:.1}", 100.0 * *k as f64 / n))
                .collect::<Vec<_>>()
                .join(" / "),
            m.causes.total()
        )
    };
    let with_causes: Vec<_> = r
        .stages
        .iter()
        .filter(|st| {
            st.stats.hypothesis_picks.causes.total() + st.stats.explore_picks.causes.total() > 0
        })
        .collect();
    if !with_causes.is_empty() {
        let _ = writeln!(
            s,
            "\n## Why the missed picks lifted nothing\n\nEvery missed pick (no hold, slipped or nudged) by the sim's cause: a jaw on the object between the jaws, which does not fit the opening there (too wide); a jaw on a neighbour of it; nothing between the jaws and a jaw on an object beside them (jaw beside); material thinner than the closed jaws (too thin); jaws closed where they give no hold, quality 0 (no grip); a grasp with some quality that slipped.\n\n| budget | on a hypothesis: too wide / jaw on neighbour / jaw beside / too thin / no grip / slipped | exploratory: the same |\n|---|---|---|"
        );
        for st in with_causes {
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                st.budget,
                causes(&st.stats.hypothesis_picks),
                causes(&st.stats.explore_picks)
            );
        }
    }
    let bins = crate::harness::collect::SCORE_BINS;
    let _ = writeln!(
        s,
        "\n## Failed-pick windows by the acted-on hypothesis' score\n\nOn the segmented camera, as the labeler gives them (before --negative-max-score drops the confident ones); each cell: windows (share on an object).\n\n| budget |{}\n|---|{}",
        (0..bins)
            .map(|b| format!(
                " {:.1}–{:.1} |",
                b as f64 / bins as f64,
                (b + 1) as f64 / bins as f64
            ))
            .collect::<String>(),
        "---|".repeat(bins)
    );
    for st in &r.stages {
        if st.stats.failed_by_score.is_empty() {
            continue;
        }
        let _ = writeln!(
            s,
            "| {} |{}",
            st.budget,
            st.stats
                .failed_by_score
                .iter()
                .map(|b| if b.windows == 0 {
                    " – |".to_string()
                } else {
                    format!(
                        " {} ({:.0} %) |",
                        b.windows,
                        100.0 * b.on_object as f64 / b.windows as f64
                    )
                })
                .collect::<String>()
        );
    }
    let _ = writeln!(
        s,
        "\n## Labels per camera (all stages)\n\n| camera | pick positives | recall of carried objects | mean pick-mask IoU with the truth | place positives | positive picks of pushes (gripper empty) | their masks' IoU with the pushed object |\n|---|---|---|---|---|---|---|"
    );
    let mut cams: Vec<crate::harness::collect::CameraStats> = Vec::new();
    for st in &r.stages {
        if cams.len() < st.stats.cameras.len() {
            cams.resize(st.stats.cameras.len(), Default::default());
        }
        for (a, b) in cams.iter_mut().zip(&st.stats.cameras) {
            a.add(b);
        }
    }
    for (i, c) in cams.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {i} | {} | {:.1} % | {:.3} | {} | {} | {:.3} |",
            c.pick_positive,
            100.0 * c.pick_positive_carried as f64 / c.carried.max(1) as f64,
            c.pick_iou_sum / c.pick_iou_n.max(1) as f64,
            c.place_positive,
            c.pushed,
            c.pushed_iou_sum / c.pushed_iou_n.max(1) as f64
        );
    }
    let losses: Vec<&Point> = r
        .points
        .iter()
        .filter(|p| p.chain.starts_with("loss-"))
        .collect();
    if !losses.is_empty() {
        let _ = writeln!(
            s,
            "\n## CE vs RSL at the largest budget (the last stage retrained from its parent; mean ± sample std over seeds)\n\n| loss | seeds | test AP@0.3 | test AP@0.5 |\n|---|---|---|---|"
        );
        for chain in ["loss-ce", "loss-rsl", "loss-rsl-no-windows"] {
            let v: Vec<&&Point> = losses.iter().filter(|p| p.chain == chain).collect();
            let a30: Vec<f64> = v.iter().map(|p| p.test.ap30).collect();
            let a50: Vec<f64> = v.iter().map(|p| p.test.ap50).collect();
            if v.is_empty() {
                continue;
            }
            let ((m30, s30), (m50, s50)) = (mean_std(&a30), mean_std(&a50));
            let _ = writeln!(
                s,
                "| {} | {} | {m30:.3} ± {s30:.3} | {m50:.3} ± {s50:.3} |",
                &chain[5..],
                v.len()
            );
        }
    }
    s
}

fn write_outputs(
    args: &CurveArgs,
    started: Instant,
    (prior_seconds, prior_invocations): (f64, u32),
    stages: &[Stage],
    points: &[Point],
) -> anyhow::Result<CurveReport> {
    let report = CurveReport {
        args: args_json(args),
        machine: crate::demo::machine(),
        seconds: prior_seconds + started.elapsed().as_secs_f64(),
        invocations: prior_invocations + 1,
        stages: stages.to_vec(),
        points: points.to_vec(),
    };
    // Written beside and renamed over, so that a stop while writing leaves the last one.
    let json = args.out.join("curve.json");
    let tmp = json.with_extension("json.partial");
    std::fs::write(&tmp, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &json).with_context(|| format!("renaming to {}", json.display()))?;
    std::fs::write(args.out.join("curve.md"), markdown(&report))?;
    // AP vs log10(interactions); the pretrained start is drawn at log10(budget 1) = 0.
    let x = |b: u64| (b.max(1) as f64).log10();
    let x_max = x(*args.budgets.last().unwrap_or(&1)) + 0.2;
    for (name, pick) in [
        ("ap30", (|s: &SplitScore| s.ap30) as fn(&SplitScore) -> f64),
        ("ap50", |s: &SplitScore| s.ap50),
    ] {
        let series_of = |chain: &str| -> Vec<(f64, f64)> {
            points
                .iter()
                .filter(|p| p.chain == chain)
                .map(|p| (x(p.budget), pick(&p.test)))
                .collect()
        };
        let bottom = points
            .iter()
            .find(|p| p.chain == "bottom-up")
            .map(|p| pick(&p.test))
            .unwrap_or(0.0);
        let series = vec![
            (
                "self-supervised (active)",
                plotters::style::RGBColor(230, 25, 75),
                series_of("active"),
            ),
            (
                "strong supervision",
                plotters::style::RGBColor(0, 130, 200),
                series_of("strong"),
            ),
            (
                "bottom-up",
                plotters::style::RGBColor(60, 60, 60),
                vec![(0.0, bottom), (x_max, bottom)],
            ),
        ];
        crate::report::line_plot(
            &args.out.join(format!("curve-{name}.png")),
            &format!("test {} vs interactions", name.replace("ap", "AP@0.")),
            "log10 interactions",
            name,
            x_max,
            &series,
        )?;
    }
    Ok(report)
}
