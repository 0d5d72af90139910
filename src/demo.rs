//! `commonfate demo`: the whole idea on one machine. A server (embedded SQLite in
//! `OUT/data`) and K simulated robots; passive pretraining first; then the active loop —
//! the robots act on the model's hypotheses, the server labels what moved and retrains every
//! `--update-interval` interactions — while each new model version is evaluated on the sim
//! validation and test splits (objects and backgrounds never seen in training). Writes
//! `OUT/report.json` and `OUT/report.html` with plots.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use commonfate_model::eval::EvalReport;
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::RuntimeOptions;
use commonfate_proto::coco::{CocoDataset, CocoResult};
use commonfate_proto::wire::SegmentQuery;
use commonfate_server::config::ServerConfig;
use commonfate_server::scheduler::RunLength;
use commonfate_server::startup::InProcessServer;

use crate::harness::{self, SimWorker};
use commonfate_sim::WorldConfig;
use commonfate_sim::dataset::{DatasetSpec, Preset, write_dataset};
use commonfate_sim::passive::{PassiveSpec, record_passive};
use commonfate_worker::cli_work::GraspKind;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::report;

/// Run the whole loop on the simulated robot and write a report.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Interactions in all, shared by the workers.
    #[arg(long, default_value_t = 2400)]
    pub interactions: u64,
    /// Simulated robots working at once.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Output directory (server data, evaluation sets, models, report).
    #[arg(long, default_value = "commonfate-demo")]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
    /// Passive pretraining pairs before the robots start (0 = start from an untrained model).
    #[arg(long, default_value_t = 200)]
    pub passive: usize,
    /// Training steps of passive pretraining.
    #[arg(long, default_value_t = 300)]
    pub passive_steps: usize,
    /// Every this many passive pairs the mover swaps the arena's objects for a new draw of
    /// 4–8 training objects, so pretraining sees most of the 36 training identities (0 =
    /// never: the pairs only ever move the 4–8 objects of one world). Off by default: at 10,
    /// over three seeds, it did not raise the last version's test AP (docs/results.md).
    #[arg(long, default_value_t = 0)]
    pub passive_object_interval: u32,
    /// Retrain every this many new interactions.
    #[arg(long, default_value_t = 400)]
    pub update_interval: u64,
    /// Training steps of each retraining (each continues from the active version, so the
    /// steps grow with the data).
    #[arg(long, default_value_t = 400)]
    pub train_steps: usize,
    /// A retraining trains at least this many steps per interaction that arrived since the
    /// last one (0 = always --train-steps): when the robots get ahead of the training, the
    /// next run is longer, and every interaction is trained on about this many steps. Off by
    /// default: 1.5 trains 2.25 times the steps, and in the two measured runs it raised
    /// validation AP but not test AP (docs/results.md).
    #[arg(long, default_value_t = 0.0, value_parser = commonfate_server::config::non_negative_rate)]
    pub train_steps_per_interaction: f64,
    /// Training steps of the last retraining, once the robots are done: it has the cores to
    /// itself, and the steps beside the robots are what the demo is short of (retraining the
    /// same version 1600 steps instead of 400 raised test AP@0.3 by about 0.1, see
    /// docs/results.md). Fewer when --minutes runs out first (see there).
    #[arg(long, default_value_t = 1600)]
    pub last_steps: usize,
    /// The demo's time budget in minutes, from its start: the last retraining stops before
    /// --last-steps when the budget, less a minute for the evaluation, is spent; when not
    /// even --train-steps would fit at the pace of the run before it, it trains exactly
    /// those (0 = no budget). A slow machine may still take longer: only the last
    /// retraining is cut.
    #[arg(long, default_value_t = 15.0, value_parser = commonfate_server::config::non_negative_rate)]
    pub minutes: f64,
    /// Share of each retraining's positives drawn from the passive pretraining pairs (the
    /// server's --replay-coco / --replay-share; 0 = none, the robots' labels only). Needs
    /// --passive > 0.
    #[arg(long, default_value_t = 0.0, value_parser = commonfate_server::config::share)]
    pub replay_share: f64,
    /// Mask loss of the retraining on interaction labels: rsl (robust set loss) or ce.
    #[arg(long, default_value = "rsl")]
    pub loss: String,
    /// Mask loss of passive pretraining. CE by default: measured on noisy sim labels, the
    /// robust set loss from scratch falls far behind CE, while fine-tuning a CE model with
    /// it is on par (README, "The learner").
    #[arg(long, default_value = "ce")]
    pub passive_loss: String,
    /// Network preset (fast, paper, tiny).
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Test-split images each model version is evaluated on (test objects, test backgrounds).
    #[arg(long, default_value_t = 40)]
    pub test_images: usize,
    /// Validation-split images each model version is evaluated on.
    #[arg(long, default_value_t = 30)]
    pub val_images: usize,
    /// Seed of the world, the robots and training.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Pause the robots after every --update-interval interactions until the server has
    /// retrained and the new version is evaluated (the paper's Algorithm 1, strictly in
    /// rounds). By default they keep working while the server retrains, as on a real
    /// deployment.
    #[arg(long)]
    pub pause: bool,
    /// Scales the robots' `POST /segment` scans (comma separated; `--policy-scales` alone:
    /// the model's own). One scale near the typical object size leaves more of the CPU to
    /// training; the evaluation always scans the model's scales.
    #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "1.19")]
    pub policy_scales: Vec<f64>,
    /// Windows the robots' `POST /segment` sends to the mask head (the policy chooses among
    /// 10 hypotheses, not the 150 of an evaluation).
    #[arg(long, default_value_t = 40)]
    pub policy_windows: u32,
    /// Each robot's arena changes its background every this many interactions (0 = never).
    #[arg(long, default_value_t = WorldConfig::default().background_interval)]
    pub background_interval: u32,
    /// Every this many interactions a person swaps the objects on each robot's arena for a
    /// new draw of 4–8 training objects, so the robots handle all 36 training identities
    /// in a run (0 = never: each robot keeps the 4–8 objects its world was made with).
    #[arg(long, default_value_t = 100)]
    pub object_interval: u32,
    /// Where the robots' jaws go on a chosen hypothesis: `planned` (near the centroid,
    /// where the jaws meet the fewest hypothesis masks; the worker's `--grasp planned`) or
    /// `centroid` (the paper's grasp, the worker's default).
    #[arg(long, value_enum, default_value_t = GraspKind::Planned)]
    pub grasp: GraspKind,
    /// The default since `--pause` exists; accepted for old scripts.
    #[arg(long, hide = true, conflicts_with = "pause")]
    pub no_pause: bool,
}

/// One evaluated model version.
#[derive(Debug, Clone, Serialize)]
pub struct VersionPoint {
    /// `v<N>`.
    pub version: String,
    /// Interactions stored when it was registered (0 for the pretrained model).
    pub interactions: u64,
    /// Seconds since the demo started.
    pub at_s: f64,
    /// Test split: AP@0.3, AP@0.5, recall at precision ≥ 0.5 (IoU 0.5).
    pub test: SplitScore,
    /// Validation split.
    pub val: SplitScore,
}

/// Scores on one split.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SplitScore {
    /// AP@0.3 (COCO 101-point).
    pub ap30: f64,
    /// AP@0.5.
    pub ap50: f64,
    /// Recall of ground-truth objects at precision ≥ 0.5 (IoU 0.5).
    pub recall_at_p50: f64,
    /// Share of the objects found (IoU ≥ 0.3) by one of the first [`RANKED_FIRST`]
    /// proposals of their image ([`commonfate_model::eval::ranking`]).
    pub first_recall: f64,
    /// Share of those first proposals on background (under 0.2 of their pixels on objects).
    pub first_background: f64,
    /// Images.
    pub images: usize,
}

/// The bottom-up baseline's scores.
#[derive(Debug, Clone, Serialize)]
pub struct BottomUpScore {
    /// Test split.
    pub test: SplitScore,
    /// Validation split.
    pub val: SplitScore,
}

/// Pick success of the interactions acted on one version.
#[derive(Debug, Clone, Serialize)]
pub struct PickRate {
    /// Version acted on (`None`: random exploration).
    pub version: Option<String>,
    /// Interactions.
    pub interactions: u64,
    /// With a positive pick label on camera 0.
    pub positive: u64,
}

/// `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// The arguments.
    pub args: serde_json::Value,
    /// Seconds the demo took.
    pub seconds: f64,
    /// Interactions stored.
    pub interactions: u64,
    /// Labels by outcome (all cameras).
    pub positive_labels: u64,
    /// Negative labels.
    pub negative_labels: u64,
    /// Every evaluated version, in order.
    pub versions: Vec<VersionPoint>,
    /// The bottom-up baseline (SNIC superpixels merged, no learning) on the same test and
    /// validation images.
    pub bottom_up: BottomUpScore,
    /// Pick success per version acted on.
    pub pick_rates: Vec<PickRate>,
    /// Training runs as `GET /training` lists them.
    pub training: serde_json::Value,
    /// Machine description.
    pub machine: String,
    /// The backend training ran on (pretraining and every retraining), e.g. "flex (…)".
    #[serde(default)]
    pub training_backend: String,
}

/// The sim test and validation splits a run evaluates every model on.
pub(crate) struct Evaluator {
    pub(crate) test_dir: PathBuf,
    pub(crate) test: CocoDataset,
    pub(crate) val_dir: PathBuf,
    pub(crate) val: CocoDataset,
}

/// What evaluating one model gives: scores and the test detections and report (for plots).
pub struct Evaluated {
    /// Test scores.
    pub test: SplitScore,
    /// Validation scores.
    pub val: SplitScore,
    /// Full test report.
    pub test_report: EvalReport,
    /// Test detections.
    pub test_detections: Vec<CocoResult>,
}

/// Proposals per image counted as its first in [`SplitScore::first_recall`] and
/// [`SplitScore::first_background`]: as many as a robot's policy looks at.
pub const RANKED_FIRST: usize = 5;

/// The scores of one evaluation: `r` is the report of `dets` against `gt`.
pub fn score(gt: &CocoDataset, r: &EvalReport, dets: &[CocoResult]) -> anyhow::Result<SplitScore> {
    let rank = commonfate_model::eval::ranking(gt, dets, RANKED_FIRST)
        .context("ranking the detections")?;
    let recall = r
        .thresholds
        .iter()
        .find(|t| (t.iou_thr - 0.5).abs() < 1e-9)
        .map(|t| t.pr.recall_at_precision(0.5))
        .unwrap_or(0.0);
    Ok(SplitScore {
        ap30: r.ap30,
        ap50: r.ap50,
        recall_at_p50: recall,
        first_recall: rank.recall_first,
        first_background: rank.background_first,
        images: r.images,
    })
}

impl Evaluator {
    /// Renders `count` test-split and validation-split images of `seed` into
    /// `sets/test` and `sets/val`.
    pub(crate) fn prepare(
        sets: &Path,
        test_images: usize,
        val_images: usize,
        seed: u64,
    ) -> anyhow::Result<Evaluator> {
        let test_dir = sets.join("test");
        let val_dir = sets.join("val");
        for (preset, count, dir) in [
            (Preset::Test, test_images, &test_dir),
            (Preset::Val, val_images, &val_dir),
        ] {
            let spec = DatasetSpec {
                count,
                ..DatasetSpec::preset(preset, seed)
            };
            write_dataset(&spec, dir, false, 2, &|| {})?;
        }
        Ok(Evaluator {
            test: CocoDataset::load(&test_dir)?,
            test_dir,
            val: CocoDataset::load(&val_dir)?,
            val_dir,
        })
    }

    /// Scores `model_dir` on both splits.
    pub(crate) fn evaluate(&self, model_dir: &Path) -> anyhow::Result<Evaluated> {
        self.evaluate_until(model_dir, &ProgressBar::hidden(), &|| false)
            .map(|done| done.expect("an evaluation that is never stopped finishes"))
    }

    /// [`Evaluator::evaluate`] that advances `bar` by one per image and asks `stop` before
    /// every image: `None` once it says true.
    pub(crate) fn evaluate_until(
        &self,
        model_dir: &Path,
        bar: &ProgressBar,
        stop: &dyn Fn() -> bool,
    ) -> anyhow::Result<Option<Evaluated>> {
        let engine = ProposalEngine::load(model_dir, &RuntimeOptions { threads: 2 })
            .with_context(|| format!("loading {}", model_dir.display()))?;
        let opts = ProposalOptions::default();
        let run = |dir: &Path, gt: &CocoDataset| {
            commonfate_model::eval_cli::evaluate_dir_until(&engine, dir, gt, &opts, bar, stop)
        };
        let Some(t) = run(&self.test_dir, &self.test)? else {
            return Ok(None);
        };
        let Some(v) = run(&self.val_dir, &self.val)? else {
            return Ok(None);
        };
        Ok(Some(Evaluated {
            test: score(&self.test, &t.report, &t.detections)?,
            val: score(&self.val, &v.report, &v.detections)?,
            test_report: t.report,
            test_detections: t.detections,
        }))
    }
}

fn style(template: &str) -> anyhow::Result<ProgressStyle> {
    ProgressStyle::with_template(template).context("progress bar template")
}

/// What the demo's training (pretraining and the scheduler's runs) computes on: the
/// default backend of this build.
fn training_backend() -> String {
    let cfg = commonfate_model::train::TrainConfig::default();
    cfg.backend.describe(cfg.threads)
}

/// `N cores, M GiB, arch` of this machine, for reports.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            m.lines()
                .find(|l| l.starts_with("MemTotal:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map(|kb| format!(", {:.0} GiB", kb / 1024.0 / 1024.0))
        .unwrap_or_default();
    format!("{cores} cores{mem}, {}", std::env::consts::ARCH)
}

/// Passive pretraining: records `pairs.0` before/after pairs of objects moved by someone
/// else (labelled by frame difference, no human label) into `passive_dir` and trains a model
/// from scratch on them for `pairs.1` steps into `model_dir`. Returns (images, masks).
#[allow(clippy::too_many_arguments)]
pub fn pretrain_passive(
    passive_dir: &Path,
    model_dir: &Path,
    net_cfg: &commonfate_model::config::NetConfig,
    pairs: (usize, usize),
    object_interval: u32,
    loss: commonfate_model::loss::MaskLoss,
    seed: u64,
    on_record: &dyn Fn(usize),
    on_step: &mut dyn FnMut(usize, f64),
) -> anyhow::Result<(usize, usize)> {
    let (count, steps) = pairs;
    let s = record_passive(
        &PassiveSpec {
            count,
            seed,
            object_interval,
            ..PassiveSpec::default()
        },
        passive_dir,
        on_record,
    )?;
    let set = commonfate_model::data::DataSource::Coco {
        dir: passive_dir.to_path_buf(),
    }
    .load()?;
    let cfg = commonfate_model::train::TrainConfig {
        steps,
        loss,
        seed,
        ..commonfate_model::train::TrainConfig::default()
    };
    commonfate_model::train::train(
        net_cfg,
        &cfg,
        Arc::new(set),
        model_dir,
        &commonfate_model::train::RunOptions::default(),
        &mut |e| on_step(e.step, e.loss),
    )?;
    Ok((s.images, s.annotations))
}

/// Creates the output directory `out` of a long job; an existing one is an error unless
/// `force`, which replaces it.
pub fn prepare_out(out: &Path, force: bool) -> anyhow::Result<()> {
    if out.exists() {
        if !force {
            anyhow::bail!(
                "{} exists: pass --force to replace it, or choose another --out",
                out.display()
            );
        }
        std::fs::remove_dir_all(out).with_context(|| format!("removing {}", out.display()))?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    check_args(&args)?;
    prepare_out(&args.out, args.force)?;
    let ui = Ui::new()?;
    crate::progress::println(&ui.status, format!("training on {}", training_backend()));
    let (evaluator, bottom_up) = render_sets(&args, &ui)?;
    let model0 = pretrain(&args, &ui)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let server = serve(&rt, &args, &model0)?;
    let robots = Robots::start(&args, &server.url)?;
    let (versions, evaluated) = rounds(
        &rt, &args, &ui, &server, &robots, &evaluator, &bottom_up, started,
    )?;
    let report = finish(&rt, &args, server, robots, versions, bottom_up, started)?;
    crate::progress::say(&ui.status, "writing the report");
    report::write(
        &args.out,
        &report,
        &evaluated,
        &evaluator.test_dir,
        &evaluator.test,
    )?;
    ui.status.finish_and_clear();
    print_summary(&args, &report);
    Ok(())
}

/// Refuses settings the run cannot start with, before anything is written.
fn check_args(args: &DemoArgs) -> anyhow::Result<()> {
    if args.workers == 0 || args.interactions == 0 {
        anyhow::bail!("--workers and --interactions must be positive");
    }
    commonfate_model::loss::MaskLoss::from_name(&args.loss).context("--loss")?;
    commonfate_model::loss::MaskLoss::from_name(&args.passive_loss).context("--passive-loss")?;
    if args.replay_share > 0.0 && args.passive == 0 {
        anyhow::bail!("--replay-share replays the passive pairs: it needs --passive > 0");
    }
    policy_query(args)?;
    Ok(())
}

/// The progress display: a status line above the stage bars.
struct Ui {
    multi: MultiProgress,
    status: ProgressBar,
}

impl Ui {
    fn new() -> anyhow::Result<Ui> {
        let multi = MultiProgress::new();
        let status = multi.add(ProgressBar::new_spinner());
        status.set_style(style("{spinner} [{elapsed_precise}] {msg}")?);
        status.enable_steady_tick(Duration::from_millis(200));
        Ok(Ui { multi, status })
    }
}

/// Stage 1: the evaluation sets (objects and backgrounds never seen in training) and the
/// bottom-up baseline on them.
fn render_sets(args: &DemoArgs, ui: &Ui) -> anyhow::Result<(Evaluator, BottomUpScore)> {
    let sets = args.out.join("sets");
    std::fs::create_dir_all(&sets).with_context(|| format!("creating {}", sets.display()))?;
    crate::progress::say(&ui.status, "rendering the sim validation and test splits");
    let evaluator = Evaluator::prepare(&sets, args.test_images, args.val_images, args.seed)?;
    crate::progress::say(
        &ui.status,
        "bottom-up proposals on the test and validation images",
    );
    let (bu_test, bu_test_dets) =
        crate::experiments::evaluate_bottom_up(&evaluator.test_dir, &evaluator.test)?;
    let (bu_val, bu_val_dets) =
        crate::experiments::evaluate_bottom_up(&evaluator.val_dir, &evaluator.val)?;
    let bottom_up = BottomUpScore {
        test: score(&evaluator.test, &bu_test, &bu_test_dets)?,
        val: score(&evaluator.val, &bu_val, &bu_val_dets)?,
    };
    Ok((evaluator, bottom_up))
}

/// Where the demo records its passive pretraining pairs (a COCO directory).
fn passive_dir(args: &DemoArgs) -> PathBuf {
    args.out.join("sets").join("passive")
}

/// Stage 2: passive pretraining (or an untrained start); the first model's directory.
fn pretrain(args: &DemoArgs, ui: &Ui) -> anyhow::Result<PathBuf> {
    let model0 = args.out.join("models").join("pretrained");
    std::fs::create_dir_all(args.out.join("models"))?;
    let net_cfg = commonfate_model::config::NetConfig::preset(&args.preset)?;
    if args.passive == 0 {
        commonfate_model::train::write_untrained(&model0, &net_cfg, args.seed)?;
        return Ok(model0);
    }
    let bar = ui.multi.add(ProgressBar::new(args.passive_steps as u64));
    bar.set_style(style(
        "passive pretraining {bar:30} {pos}/{len} [{elapsed_precise} ETA {eta}] {msg}",
    )?);
    let loss = commonfate_model::loss::MaskLoss::from_name(&args.passive_loss)?;
    pretrain_passive(
        &passive_dir(args),
        &model0,
        &net_cfg,
        (args.passive, args.passive_steps),
        args.passive_object_interval,
        loss,
        args.seed,
        &|n| {
            crate::progress::say(
                &ui.status,
                format!("recording passive pairs {n}/{}", args.passive),
            )
        },
        &mut |step, loss| {
            bar.set_position(step as u64);
            bar.set_message(format!("loss {loss:.3}"));
        },
    )?;
    bar.finish_and_clear();
    Ok(model0)
}

/// Stage 3: the server with the training scheduler, serving the first model.
fn serve(
    rt: &tokio::runtime::Runtime,
    args: &DemoArgs,
    model0: &Path,
) -> anyhow::Result<InProcessServer> {
    let mut cfg = ServerConfig::defaults(args.out.join("data"));
    cfg.model = Some(model0.to_path_buf());
    cfg.update_interval = args.update_interval;
    cfg.train_steps = args.train_steps;
    cfg.train_steps_per_interaction = args.train_steps_per_interaction;
    if args.replay_share > 0.0 {
        cfg.replay_coco = vec![passive_dir(args)];
        cfg.replay_share = args.replay_share;
    }
    cfg.train_loss = args.loss.clone();
    cfg.train_preset = args.preset.clone();
    cfg.request_timeout_secs = 600;
    rt.block_on(InProcessServer::start(cfg))
}

/// What the robots ask `POST /segment` for (`--policy-scales`, `--policy-windows`).
fn policy_query(args: &DemoArgs) -> anyhow::Result<SegmentQuery> {
    let query = SegmentQuery {
        windows: Some(args.policy_windows),
        scales: (!args.policy_scales.is_empty()).then(|| {
            args.policy_scales
                .iter()
                .map(f64::to_string)
                .collect::<Vec<_>>()
                .join(",")
        }),
        ..SegmentQuery::default()
    };
    query
        .validate()
        .map_err(|e| anyhow::anyhow!("--policy-scales/--policy-windows: {e}"))?;
    Ok(query)
}

/// Stage 4: the sim robots, one thread each. Each waits for a quota (its running total of
/// interactions), works until it is reached and uploaded, reports, and waits for the next.
struct Robots {
    quotas: Vec<std::sync::mpsc::Sender<u64>>,
    done: std::sync::mpsc::Receiver<anyhow::Result<()>>,
    threads: Vec<std::thread::JoinHandle<anyhow::Result<()>>>,
}

impl Robots {
    fn start(args: &DemoArgs, url: &str) -> anyhow::Result<Robots> {
        let segment = policy_query(args)?;
        let world = WorldConfig {
            background_interval: args.background_interval,
            object_interval: args.object_interval,
            ..WorldConfig::default()
        };
        let (done_tx, done) = std::sync::mpsc::channel::<anyhow::Result<()>>();
        let mut quotas = Vec::new();
        let mut threads = Vec::new();
        for k in 0..args.workers {
            let (quota_tx, quota_rx) = std::sync::mpsc::channel::<u64>();
            quotas.push(quota_tx);
            let robot = SimWorker {
                world: world.clone(),
                segment: segment.clone(),
                interactions: Some(0),
                grasp: harness::grasp_mode(args.grasp, &world),
                ..SimWorker::numbered(k, args.seed, args.out.join(format!("spool-{k}")))
            };
            let (url, done) = (url.to_string(), done_tx.clone());
            threads.push(std::thread::spawn(move || -> anyhow::Result<()> {
                let mut d = robot.daemon(&url)?;
                for total in quota_rx {
                    d.set_quota(Some(total));
                    let r = harness::run_to_quota(&mut d);
                    let failed = r.is_err();
                    let _ = done.send(r);
                    if failed {
                        break;
                    }
                }
                Ok(())
            }));
        }
        Ok(Robots {
            quotas,
            done,
            threads,
        })
    }

    /// Raises the robots' totals to `target` interactions in all and returns when each has
    /// reached and uploaded its share; `tick` runs about twice a second meanwhile.
    fn work_until(
        &self,
        target: u64,
        mut tick: impl FnMut() -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        let n = self.quotas.len();
        for (k, q) in self.quotas.iter().enumerate() {
            q.send(harness::share(target, k, n))
                .map_err(|_| anyhow::anyhow!("robot {k} stopped"))?;
        }
        let mut finished = 0;
        while finished < n {
            match self.done.recv_timeout(Duration::from_millis(500)) {
                Ok(r) => {
                    r.context("a simulated robot failed")?;
                    finished += 1;
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    anyhow::bail!("the simulated robots stopped")
                }
            }
            tick()?;
        }
        Ok(())
    }

    /// Ends every robot thread (their spools are drained: each quota was uploaded).
    fn stop(self) -> anyhow::Result<()> {
        drop(self.quotas);
        for t in self.threads {
            t.join()
                .map_err(|_| anyhow::anyhow!("a robot thread panicked"))??;
        }
        Ok(())
    }
}

/// Every evaluated version's name and its evaluation, in order.
type EvaluatedVersions = Vec<(String, Evaluated)>;

/// Stage 5: the rounds. Each round is `--update-interval` interactions when `--pause` is
/// given (the robots wait while the server retrains on them and the new version is
/// evaluated: the paper's Algorithm 1), else one round of all of them while the server
/// retrains beside the robots. Without `--pause` a thread of its own evaluates every new
/// version on the test and validation sets as it appears, at idle priority, and prints its
/// scores beside bottom-up's; whatever it has not done when the robots are done is
/// evaluated here, at normal priority.
#[allow(clippy::too_many_arguments)]
fn rounds(
    rt: &tokio::runtime::Runtime,
    args: &DemoArgs,
    ui: &Ui,
    server: &InProcessServer,
    robots: &Robots,
    evaluator: &Evaluator,
    bottom_up: &BottomUpScore,
    started: Instant,
) -> anyhow::Result<(Vec<VersionPoint>, EvaluatedVersions)> {
    let ctx = EvalContext {
        rt,
        server,
        evaluator,
        ui,
        bottom_up,
        started,
    };
    let evals = Evaluations::new();
    std::thread::scope(|s| -> anyhow::Result<()> {
        let live = (!args.pause).then(|| s.spawn(|| evaluate_as_they_appear(&ctx, &evals)));
        // Whatever ends the rounds (an error, a panic), the evaluating thread stops too.
        let _stop = StopEvaluating(&evals.phase);
        let stopped = || live.as_ref().is_some_and(|h| h.is_finished());
        let rest = || catch_up(&ctx, &evals);
        let mut driven = drive_robots(&ctx, args, robots, &evals, &stopped, &rest);
        if driven.is_ok() {
            evals.phase.store(FINISH, Ordering::SeqCst);
            driven = rest();
        }
        evals.phase.store(ABORT, Ordering::SeqCst);
        if let Some(h) = live {
            h.join()
                .map_err(|_| anyhow::anyhow!("the thread evaluating the model versions panicked"))?
                // The evaluation's own error first: the rounds stop because of it.
                .context("evaluating a model version")?;
        }
        driven
    })?;
    let listed = rt.block_on(server.state.store.list_model_versions())?.len();
    let mut done = evals
        .state
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .done;
    done.sort_by_key(|d| d.id);
    anyhow::ensure!(
        done.len() == listed,
        "{} of the {listed} model versions were evaluated",
        done.len()
    );
    Ok(done
        .into_iter()
        .map(|d| {
            let version = d.point.version.clone();
            (d.point, (version, d.evaluated))
        })
        .unzip())
}

/// [`Evaluations::phase`]: evaluate versions as they appear.
const RUN: u8 = 0;
/// [`Evaluations::phase`]: the robots are done; finish the version at hand, start no other.
const FINISH: u8 = 1;
/// [`Evaluations::phase`]: drop the version at hand before its next image and stop.
const ABORT: u8 = 2;

/// How long the rounds wait for the evaluating thread's version while it completes no
/// image (other processes hold the CPU it runs on) before evaluating it themselves.
const STALLED: Duration = Duration::from_secs(10);

/// What evaluating a version needs.
struct EvalContext<'a> {
    rt: &'a tokio::runtime::Runtime,
    server: &'a InProcessServer,
    evaluator: &'a Evaluator,
    ui: &'a Ui,
    bottom_up: &'a BottomUpScore,
    started: Instant,
}

/// One evaluated version.
struct Done {
    id: i64,
    point: VersionPoint,
    evaluated: Evaluated,
}

#[derive(Default)]
struct EvalState {
    done: Vec<Done>,
    /// The version the evaluating thread is at.
    busy: Option<i64>,
}

/// The versions evaluated so far, shared by the evaluating thread and the rounds.
struct Evaluations {
    state: std::sync::Mutex<EvalState>,
    phase: std::sync::atomic::AtomicU8,
    /// The evaluating thread's images, one per image done.
    images: ProgressBar,
}

impl Evaluations {
    fn new() -> Self {
        Self {
            state: Default::default(),
            phase: Default::default(),
            images: ProgressBar::hidden(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, EvalState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn phase(&self) -> u8 {
        self.phase.load(Ordering::SeqCst)
    }

    /// Keeps `d` unless its version is already evaluated.
    fn add(&self, d: Done) {
        let mut st = self.lock();
        if !st.done.iter().any(|x| x.id == d.id) {
            st.done.push(d);
        }
    }

    /// The last evaluated version's test scores, for the progress lines.
    fn latest(&self) -> String {
        self.lock()
            .done
            .iter()
            .max_by_key(|d| d.id)
            .map(|d| {
                format!(
                    "{} test AP@0.5 {:.3} AP@0.3 {:.3}",
                    d.point.version, d.point.test.ap50, d.point.test.ap30
                )
            })
            .unwrap_or_else(|| "-".into())
    }
}

/// Sets [`ABORT`] when dropped.
struct StopEvaluating<'a>(&'a std::sync::atomic::AtomicU8);

impl Drop for StopEvaluating<'_> {
    fn drop(&mut self) {
        self.0.store(ABORT, Ordering::SeqCst);
    }
}

impl EvalContext<'_> {
    /// The versions the store lists that `evals` lacks, oldest first.
    fn unevaluated(
        &self,
        evals: &Evaluations,
    ) -> anyhow::Result<Vec<commonfate_server::store::ModelVersion>> {
        let listed = on_workers(self.rt, {
            let store = self.server.state.store.clone();
            async move { store.list_model_versions().await }
        })??;
        let st = evals.lock();
        let mut fresh: Vec<_> = listed
            .into_iter()
            .filter(|v| !st.done.iter().any(|d| d.id == v.id))
            .collect();
        fresh.sort_by_key(|v| v.id);
        Ok(fresh)
    }

    /// Evaluates `v`, stores its scores with the version and prints its line; `None` when
    /// `stop` said so first.
    fn evaluate(
        &self,
        v: &commonfate_server::store::ModelVersion,
        bar: &ProgressBar,
        stop: &dyn Fn() -> bool,
    ) -> anyhow::Result<Option<Done>> {
        crate::progress::say(
            &self.ui.status,
            format!("evaluating {} on the val and test splits", v.version),
        );
        let dir = self.server.state.registry.version_dir(v);
        let Some(ev) = self.evaluator.evaluate_until(&dir, bar, stop)? else {
            return Ok(None);
        };
        let seen = match v.source {
            commonfate_server::store::ModelSource::Cli => 0,
            _ => v.interactions_seen.unwrap_or(0) as u64,
        };
        let scores = serde_json::json!({"test": ev.test, "val": ev.val});
        let id = v.id;
        on_workers(self.rt, {
            let store = self.server.state.store.clone();
            async move { store.merge_model_metrics(id, &scores).await }
        })??;
        let b = &self.bottom_up.test;
        crate::progress::println(
            &self.ui.status,
            format!(
                "{} ({seen} interactions): test AP@0.3 {:.3} AP@0.5 {:.3}, first {RANKED_FIRST} proposals find {:.0} % of the objects; bottom-up {:.3} / {:.3}, {:.0} %",
                v.version,
                ev.test.ap30,
                ev.test.ap50,
                100.0 * ev.test.first_recall,
                b.ap30,
                b.ap50,
                100.0 * b.first_recall
            ),
        );
        Ok(Some(Done {
            id,
            point: VersionPoint {
                version: v.version.clone(),
                interactions: seen,
                at_s: self.started.elapsed().as_secs_f64(),
                test: ev.test.clone(),
                val: ev.val.clone(),
            },
            evaluated: ev,
        }))
    }
}

/// The evaluating thread, at idle priority: every version the store lists and `evals`
/// lacks, oldest first, while the phase is [`RUN`]; the version at hand is finished under
/// [`FINISH`] and dropped under [`ABORT`].
fn evaluate_as_they_appear(ctx: &EvalContext<'_>, evals: &Evaluations) -> anyhow::Result<()> {
    // On the CPU time the robots and the training leave: evaluating beside them at the same
    // priority slowed the retrainings (the flex backend's shards wait for each other when
    // one is preempted). When nothing else runs it gets both cores.
    to_idle_priority();
    let stop = || evals.phase() == ABORT;
    while evals.phase() == RUN {
        let Some(v) = ctx.unevaluated(evals)?.into_iter().next() else {
            std::thread::sleep(Duration::from_millis(300));
            continue;
        };
        evals.lock().busy = Some(v.id);
        let done = ctx.evaluate(&v, &evals.images, &stop);
        evals.lock().busy = None;
        match done? {
            Some(d) => evals.add(d),
            None => break,
        }
    }
    Ok(())
}

/// Evaluates, on the calling thread, every listed version not yet evaluated. The one the
/// evaluating thread is at is left to it while it advances; when it completes no image for
/// [`STALLED`], it is told to drop it and the version is evaluated here.
fn catch_up(ctx: &EvalContext<'_>, evals: &Evaluations) -> anyhow::Result<()> {
    let mut leave_busy = true;
    loop {
        let todo = ctx.unevaluated(evals)?;
        let busy = evals.lock().busy.filter(|_| leave_busy);
        if let Some(v) = todo.iter().find(|v| Some(v.id) != busy) {
            if let Some(d) = ctx.evaluate(v, &ProgressBar::hidden(), &|| false)? {
                evals.add(d);
            }
            continue;
        }
        let Some(b) = busy else {
            return Ok(());
        };
        let (mut seen, mut since) = (evals.images.position(), Instant::now());
        while evals.lock().busy == Some(b) {
            std::thread::sleep(Duration::from_millis(300));
            let now = evals.images.position();
            if now != seen {
                (seen, since) = (now, Instant::now());
            } else if since.elapsed() > STALLED {
                evals.phase.store(ABORT, Ordering::SeqCst);
                leave_busy = false;
                break;
            }
        }
    }
}

/// Runs `call` (a store call) on the runtime's worker threads and waits for it: the idle
/// thread that waits never holds one of the pool's database connections, which the robots'
/// uploads and the scheduler need while it waits for the CPU.
fn on_workers<T: Send + 'static>(
    rt: &tokio::runtime::Runtime,
    call: impl std::future::Future<Output = T> + Send + 'static,
) -> anyhow::Result<T> {
    rt.block_on(rt.spawn(call))
        .context("a store call of the evaluation")
}

/// Puts the calling thread, and the threads it starts from then on (they inherit its
/// policy), at idle priority: `SCHED_IDLE` on Linux, which runs only when no other thread
/// wants the CPU; the lowest thread priority elsewhere. Best effort: a refusal is logged.
fn to_idle_priority() {
    #[cfg(any(target_os = "linux", target_os = "android"))]
    let set = {
        use thread_priority::unix::{
            NormalThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy,
            thread_native_id,
        };
        set_thread_priority_and_policy(
            thread_native_id(),
            thread_priority::ThreadPriority::Min,
            ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle),
        )
    };
    #[cfg(not(any(target_os = "linux", target_os = "android")))]
    let set = thread_priority::set_current_thread_priority(thread_priority::ThreadPriority::Min);
    if let Err(e) = set {
        tracing::warn!(error = ?e, "the demo's evaluation thread keeps its normal priority");
    }
}

/// The robots' rounds, the waits for the training to settle and the last retraining.
/// `stopped` tells whether the evaluating thread ended early (it failed); with `--pause`,
/// `catch_up` evaluates what is new before every round.
fn drive_robots(
    ctx: &EvalContext<'_>,
    args: &DemoArgs,
    robots: &Robots,
    evals: &Evaluations,
    stopped: &dyn Fn() -> bool,
    catch_up: &dyn Fn() -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let (rt, ui, server) = (ctx.rt, ctx.ui, ctx.server);
    let round = if !args.pause || args.update_interval == 0 {
        args.interactions
    } else {
        args.update_interval
    };
    let check = || -> anyhow::Result<()> {
        anyhow::ensure!(!stopped(), "the evaluation of the model versions stopped");
        Ok(())
    };
    let bar = ui.multi.add(ProgressBar::new(args.interactions));
    bar.set_style(style(
        "interactions {bar:30} {pos}/{len} [{elapsed_precise}] {msg}",
    )?);
    let store = &server.state.store;
    let mut target = 0u64;
    while target < args.interactions {
        if args.pause {
            // Strict rounds: the robots act on a version only once it is evaluated.
            catch_up()?;
        }
        target = (target + round).min(args.interactions);
        crate::progress::say(
            &ui.status,
            format!("robots working; latest {}", evals.latest()),
        );
        robots.work_until(target, || {
            check()?;
            let n = rt.block_on(store.count_interactions())?;
            let (pos, neg) = rt.block_on(store.label_outcomes(Some(0)))?;
            bar.set_position(n);
            let serving = server
                .state
                .engine
                .active_version()
                .unwrap_or_else(|| "-".into());
            let share = 100.0 * pos as f64 / (pos + neg).max(1) as f64;
            let msg = format!("serving {serving} · positive labels (camera 0) {share:.0}%");
            if bar.is_hidden() {
                // No terminal: the interaction count goes into the log line.
                crate::progress::say(&bar, format!("robots: {n} interactions, {msg}"));
            } else {
                bar.set_message(msg);
            }
            Ok(())
        })?;
        // Let the scheduler train on the round (it is woken by every upload).
        crate::progress::say(
            &ui.status,
            format!(
                "retraining on {target} interactions; latest {}",
                evals.latest()
            ),
        );
        let t = Instant::now();
        while !(t.elapsed() > Duration::from_secs(1)
            && training_settled(rt, store, args.update_interval)?)
        {
            check()?;
            std::thread::sleep(Duration::from_millis(300));
        }
        if target >= args.interactions && args.update_interval > 0 {
            // The robots are done: one last, longer run on everything, the interactions that
            // came after the last run (fewer than --update-interval) among them, so the last
            // version has seen them all.
            let upto = rt.block_on(store.last_trained_upto())?;
            let (pending, _) = rt.block_on(store.labelled_interactions_after(upto))?;
            let regular = commonfate_server::scheduler::run_steps(
                args.train_steps,
                args.train_steps_per_interaction,
                pending,
            );
            let pace = rt.block_on(last_pace(store))?;
            let length = last_run_length(
                args.last_steps,
                regular,
                args.minutes,
                ctx.started.elapsed().as_secs_f64(),
                pace,
            );
            if pending > 0 || length.steps > regular {
                let within = match length.max_seconds {
                    Some(t) => format!(" within {t:.0} s (--minutes {})", args.minutes),
                    None => String::new(),
                };
                crate::progress::say(
                    &ui.status,
                    format!(
                        "last retraining, {} steps{within} on all interactions ({pending} since the last run); latest {}",
                        length.steps,
                        evals.latest()
                    ),
                );
                let outcome = rt.block_on(server.scheduler.flush_with(length))?;
                if let commonfate_server::scheduler::StepOutcome::Ran { state, .. } = outcome
                    && state == commonfate_server::store::RunState::Failed
                {
                    crate::progress::println(
                        &ui.status,
                        "the last retraining failed (GET /training has why)",
                    );
                }
            }
        }
    }
    bar.finish();
    Ok(())
}

/// Stage 6: stops the robots and the server and gathers the report's numbers.
fn finish(
    rt: &tokio::runtime::Runtime,
    args: &DemoArgs,
    server: InProcessServer,
    robots: Robots,
    versions: Vec<VersionPoint>,
    bottom_up: BottomUpScore,
    started: Instant,
) -> anyhow::Result<DemoReport> {
    robots.stop()?;
    let store = server.state.store.clone();
    let n = rt.block_on(store.count_interactions())?;
    let (pos, neg) = rt.block_on(store.label_outcomes(None))?;
    let pick_rates = rt
        .block_on(store.pick_success_by_version(0))?
        .into_iter()
        .map(|(version, interactions, positive)| PickRate {
            version,
            interactions,
            positive,
        })
        .collect();
    let training = serde_json::to_value(rt.block_on(store.list_training_runs(1000))?)?;
    rt.block_on(server.stop())?;
    Ok(DemoReport {
        args: serde_json::json!({
            "interactions": args.interactions, "workers": args.workers,
            "passive": args.passive, "passive_steps": args.passive_steps,
            "policy_scales": args.policy_scales, "policy_windows": args.policy_windows,
            "background_interval": args.background_interval,
            "object_interval": args.object_interval,
            "grasp": args.grasp.name(),
            "passive_object_interval": args.passive_object_interval,
            "update_interval": args.update_interval, "train_steps": args.train_steps,
            "last_steps": args.last_steps, "minutes": args.minutes,
            "train_steps_per_interaction": args.train_steps_per_interaction,
            "replay_share": args.replay_share,
            "loss": args.loss, "passive_loss": args.passive_loss, "preset": args.preset, "test_images": args.test_images,
            "val_images": args.val_images, "seed": args.seed, "pause": args.pause,
        }),
        seconds: started.elapsed().as_secs_f64(),
        interactions: n,
        positive_labels: pos,
        negative_labels: neg,
        versions,
        bottom_up,
        pick_rates,
        training,
        machine: machine(),
        training_backend: training_backend(),
    })
}

/// The run's outcome on stderr: time, versions, first and last test AP beside bottom-up.
fn print_summary(args: &DemoArgs, report: &DemoReport) {
    eprintln!(
        "demo finished in {:.0} s: {} interactions, {} model versions",
        report.seconds,
        report.interactions,
        report.versions.len()
    );
    if let (Some(a), Some(b)) = (report.versions.first(), report.versions.last()) {
        eprintln!(
            "test split (unseen objects and backgrounds): AP@0.5 {:.3} ({}) -> {:.3} ({}), AP@0.3 {:.3} -> {:.3}; bottom-up {:.3} / {:.3}",
            a.test.ap50,
            a.version,
            b.test.ap50,
            b.version,
            a.test.ap30,
            b.test.ap30,
            report.bottom_up.test.ap50,
            report.bottom_up.test.ap30
        );
        eprintln!(
            "the first {RANKED_FIRST} proposals per test image: {:.0} % -> {:.0} % of the objects found, {:.0} % -> {:.0} % on background; bottom-up {:.0} % / {:.0} %",
            100.0 * a.test.first_recall,
            100.0 * b.test.first_recall,
            100.0 * a.test.first_background,
            100.0 * b.test.first_background,
            100.0 * report.bottom_up.test.first_recall,
            100.0 * report.bottom_up.test.first_background
        );
    }
    eprintln!("report: {}", args.out.join("report.html").display());
}

/// Time the demo keeps after its last retraining for evaluating what is not yet evaluated
/// and writing the report (about 12 s for one version alone on the 2-core machine, twice
/// that when the version before it is still waiting).
const AFTER_LAST_RUN: f64 = 60.0;

/// The length of the demo's last retraining: `last` steps (`--last-steps`) within the time
/// left of the `minutes` budget, keeping [`AFTER_LAST_RUN`] and the loading time `pace.0`
/// of the run before it. When not even `regular` steps (what a retraining beside the robots
/// trains, or `last` if fewer) fit at that run's `pace.1` seconds per step, exactly those
/// steps without a budget. `minutes` 0 or no run before it: `last` steps, no budget.
fn last_run_length(
    last: usize,
    regular: usize,
    minutes: f64,
    elapsed: f64,
    pace: Option<(f64, f64)>,
) -> RunLength {
    let Some((load, per_step)) = pace.filter(|_| minutes > 0.0) else {
        return RunLength {
            steps: last,
            max_seconds: None,
        };
    };
    let left = minutes * 60.0 - elapsed - AFTER_LAST_RUN - load;
    let floor = regular.min(last);
    if left <= 0.0 || left < floor as f64 * per_step {
        return RunLength {
            steps: floor,
            max_seconds: None,
        };
    }
    RunLength {
        steps: last,
        max_seconds: Some(left),
    }
}

/// The latest finished training run's load seconds and seconds per step, if any.
async fn last_pace(store: &commonfate_server::store::Store) -> anyhow::Result<Option<(f64, f64)>> {
    let runs = store.list_training_runs(5).await?;
    Ok(runs.iter().find_map(|r| {
        let m = &r.metrics;
        let steps = m.get("steps_trained")?.as_f64()?;
        let train = m.get("train_seconds")?.as_f64()?;
        let load = m
            .get("load_seconds")
            .and_then(|v| v.as_f64())
            .unwrap_or(0.0);
        (steps > 0.0).then(|| (load, train / steps))
    }))
}

/// No training run in progress, and either fewer than `interval` labelled interactions
/// waiting or no positive label at all (the scheduler trains on positives only, so it
/// would never start and the pending count would never fall).
fn training_settled(
    rt: &tokio::runtime::Runtime,
    store: &commonfate_server::store::Store,
    interval: u64,
) -> anyhow::Result<bool> {
    let runs = rt.block_on(store.list_training_runs(1))?;
    let running = runs
        .first()
        .is_some_and(|r| r.state == commonfate_server::store::RunState::Running);
    let upto = rt.block_on(store.last_trained_upto())?;
    let (pending, _) = rt.block_on(store.labelled_interactions_after(upto))?;
    let (positives, _) = rt.block_on(store.label_outcomes(None))?;
    Ok(!running && (interval == 0 || (pending as u64) < interval || positives == 0))
}

#[cfg(test)]
mod tests {
    /// The evaluating thread's tract engine starts its matmul threads after the thread went
    /// idle; they must be idle too, or they would take the CPU from the training.
    #[cfg(target_os = "linux")]
    #[test]
    fn threads_started_by_an_idle_thread_are_idle() {
        use thread_priority::unix::{
            NormalThreadSchedulePolicy, ThreadSchedulePolicy, thread_schedule_policy,
        };
        let idle = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle);
        let (own, child) = std::thread::spawn(|| {
            super::to_idle_priority();
            let child = std::thread::spawn(|| thread_schedule_policy().unwrap())
                .join()
                .unwrap();
            (thread_schedule_policy().unwrap(), child)
        })
        .join()
        .unwrap();
        assert_eq!(own, idle);
        assert_eq!(child, idle);
        assert_ne!(
            thread_schedule_policy().unwrap(),
            idle,
            "the caller keeps its own"
        );
    }

    #[test]
    fn the_last_retraining_fits_the_time_budget() {
        use super::{AFTER_LAST_RUN, RunLength, last_run_length};
        assert_eq!(AFTER_LAST_RUN, 60.0);
        // 10 s of loading and 0.2 s per step in the run before, unless said otherwise.
        let pace = Some((10.0, 0.2));
        // (--last-steps, a regular run's steps, --minutes, seconds gone, pace) → length.
        let cases = [
            // 15 minutes, 500 s gone: 330 s for up to 1600 steps.
            ((1600, 400, 15.0, 500.0, pace), (1600, Some(330.0))),
            // 760 s gone: 70 s, less than the 400 × 0.2 s a regular retraining needs at
            // that pace: exactly its 400 steps, no budget; the same past the budget.
            ((1600, 400, 15.0, 760.0, pace), (400, None)),
            ((1600, 400, 15.0, 1000.0, pace), (400, None)),
            // 750 s gone: 80 s, just enough for 400 steps at 0.2 s: the budget.
            ((1600, 400, 15.0, 750.0, pace), (1600, Some(80.0))),
            // --last-steps below a regular run's is what runs when time is short.
            ((100, 400, 15.0, 1000.0, pace), (100, None)),
            // No budget (--minutes 0) or no run to take the pace from: --last-steps.
            ((1600, 400, 0.0, 1000.0, pace), (1600, None)),
            ((1600, 400, 15.0, 1000.0, None), (1600, None)),
        ];
        for ((last, regular, minutes, elapsed, pace), (steps, max_seconds)) in cases {
            assert_eq!(
                last_run_length(last, regular, minutes, elapsed, pace),
                RunLength { steps, max_seconds },
                "--last-steps {last}, regular {regular}, --minutes {minutes}, {elapsed} s gone, pace {pace:?}"
            );
        }
    }
}
