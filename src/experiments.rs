//! `commonfate bench experiments`: the paper's Table 1 and its 2×2 generalisation analysis,
//! re-measured on the sim benchmark.
//!
//! Per seed, at one interaction budget B:
//! 1. passive pretraining (objects moved by someone else, labelled by frame difference;
//!    no human label) gives the common starting point `passive`;
//! 2. B interactions: the sim robots act on `passive`'s hypotheses against an in-process
//!    server (no retraining while collecting), which labels what moved; its positives are
//!    exported as a COCO set;
//! 3. from `passive`, the same number of steps each: *strong* (cross-entropy on B sim
//!    scenes with every ground-truth mask: the human-labelled split), *self-supervised CE*
//!    and *self-supervised RSL* (the B interactions), *self-supervised RSL + human* (the B
//!    interactions and the B labelled scenes);
//! 4. every model, and the bottom-up baseline (SNIC superpixels merged into proposals, no
//!    learning), is evaluated on four sets: train/test objects × train/test backgrounds;
//!    test objects on test backgrounds is Table 1.
//!
//! Writes `OUT/experiments.json` (every number of every seed) and `OUT/experiments.md`
//! (mean ± sample std over seeds).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use commonfate_model::bottom_up::{self, BottomUpOptions};
use commonfate_model::data::{DataSource, Dataset};
use commonfate_model::eval::EvalReport;
use commonfate_model::loss::{MaskLoss, RslParams};
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::RuntimeOptions;
use commonfate_model::train::{RunOptions, TrainConfig};
use commonfate_proto::coco::{CocoDataset, CocoResult, OBJECT_CATEGORY_ID};
use commonfate_server::config::ServerConfig;
use commonfate_server::http::dataset::CocoSelection;
use commonfate_server::startup::InProcessServer;

use crate::harness::{self, SimWorker};
use commonfate_sim::Split;
use commonfate_sim::dataset::{DatasetSpec, write_dataset};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

/// The paper's Table 1 and 2×2 analysis on the sim (see the module documentation).
#[derive(Debug, Clone, Args)]
pub struct ExperimentsArgs {
    /// Output directory (sets, models, server data per seed, the tables).
    #[arg(long, default_value = "commonfate-experiments")]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
    /// Seeds (one full run each), comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    pub seeds: Vec<u64>,
    /// Interaction budget B per seed; the strong baseline gets B fully labelled scenes.
    #[arg(long, default_value_t = 200)]
    pub interactions: u64,
    /// Simulated robots collecting at once.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Passive pretraining pairs.
    #[arg(long, default_value_t = 200)]
    pub passive: usize,
    /// Passive pretraining steps (cross-entropy).
    #[arg(long, default_value_t = 300)]
    pub passive_steps: usize,
    /// Every this many passive pretraining pairs the mover swaps the arena's objects for a
    /// new draw of 4–8 training objects (0 = never).
    #[arg(long, default_value_t = 0)]
    pub passive_object_interval: u32,
    /// Training steps of every method after pretraining.
    #[arg(long, default_value_t = 250)]
    pub steps: usize,
    /// Images in each of the four evaluation sets.
    #[arg(long, default_value_t = 30)]
    pub eval_images: usize,
    /// Network preset.
    #[arg(long, default_value = "fast")]
    pub preset: String,
}

/// A method of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// SNIC superpixels merged into proposals; no learning.
    BottomUp,
    /// Passive pretraining only (the common starting point).
    Passive,
    /// Cross-entropy on B scenes with ground-truth masks.
    Strong,
    /// Cross-entropy on the B interactions' labels.
    SelfCe,
    /// Robust set loss on the B interactions' labels.
    SelfRsl,
    /// Robust set loss on the B interactions and the B labelled scenes.
    SelfRslHuman,
}

impl Method {
    const ALL: [Method; 6] = [
        Method::BottomUp,
        Method::Passive,
        Method::Strong,
        Method::SelfCe,
        Method::SelfRsl,
        Method::SelfRslHuman,
    ];

    fn label(self) -> &'static str {
        match self {
            Method::BottomUp => "bottom-up (SNIC superpixels, merged)",
            Method::Passive => "passive pretraining only",
            Method::Strong => "strong supervision (ground-truth masks)",
            Method::SelfCe => "self-supervised, cross-entropy",
            Method::SelfRsl => "self-supervised, robust set loss",
            Method::SelfRslHuman => "self-supervised + human labels, robust set loss",
        }
    }

    fn key(self) -> &'static str {
        match self {
            Method::BottomUp => "bottom-up",
            Method::Passive => "passive",
            Method::Strong => "strong",
            Method::SelfCe => "self-ce",
            Method::SelfRsl => "self-rsl",
            Method::SelfRslHuman => "self-rsl-human",
        }
    }
}

/// The four evaluation sets, Table 1's first.
const SETS: [(Split, Split, &str); 4] = [
    (Split::Test, Split::Test, "test objects / test backgrounds"),
    (
        Split::Test,
        Split::Train,
        "test objects / train backgrounds",
    ),
    (
        Split::Train,
        Split::Test,
        "train objects / test backgrounds",
    ),
    (
        Split::Train,
        Split::Train,
        "train objects / train backgrounds",
    ),
];

/// AP of one method on one set for one seed.
#[derive(Debug, Clone, Serialize)]
pub struct Score {
    /// Method.
    pub method: Method,
    /// Seed (bottom-up: the same for every seed; it is deterministic).
    pub seed: u64,
    /// Evaluation set name.
    pub set: String,
    /// AP at IoU 0.3.
    pub ap30: f64,
    /// AP at IoU 0.5.
    pub ap50: f64,
}

/// What one seed's collection gave.
#[derive(Debug, Clone, Serialize)]
pub struct Collection {
    /// Seed.
    pub seed: u64,
    /// Interactions stored.
    pub interactions: u64,
    /// Positive labels on camera 0 (picks and places).
    pub positive_camera0: u64,
    /// Negative labels on camera 0.
    pub negative_camera0: u64,
    /// Positive examples over all cameras (the self-supervised training set).
    pub examples: usize,
    /// Seconds collecting.
    pub seconds: f64,
}

/// Everything `experiments.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct ExperimentsReport {
    /// The arguments.
    pub args: serde_json::Value,
    /// Machine.
    pub machine: String,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Per-seed collections.
    pub collections: Vec<Collection>,
    /// Every score.
    pub scores: Vec<Score>,
}

fn style(t: &str) -> anyhow::Result<ProgressStyle> {
    ProgressStyle::with_template(t).context("progress bar template")
}

/// Runs the experiments.
pub fn run(args: ExperimentsArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    if args.seeds.is_empty() || args.interactions == 0 || args.workers == 0 || args.steps == 0 {
        anyhow::bail!("--seeds, --interactions, --workers and --steps must be non-empty/positive");
    }
    if args.eval_images == 0 {
        anyhow::bail!("--eval-images must be positive");
    }
    let net_cfg = commonfate_model::config::NetConfig::preset(&args.preset)?;
    crate::demo::prepare_out(&args.out, args.force)?;
    std::fs::create_dir_all(args.out.join("sets"))?;
    // Stages: sets; per seed: pretrain, collect, 4 trainings, 5 models × 4 sets; bottom-up.
    let per_seed = 2 + 4 + 5 * SETS.len() as u64;
    let bar = ProgressBar::new(1 + SETS.len() as u64 + per_seed * args.seeds.len() as u64);
    bar.set_style(style(
        "experiments {bar:30} {pos}/{len} [{elapsed_precise} ETA {eta}] {msg}",
    )?);
    bar.enable_steady_tick(Duration::from_millis(500));

    // Evaluation sets, fixed across seeds (seed 7001+i: never a training seed's scenes).
    bar.set_message("rendering the four evaluation sets");
    let mut sets = Vec::new();
    for (i, &(objects, backgrounds, name)) in SETS.iter().enumerate() {
        let dir = args.out.join("sets").join(format!("eval-{i}"));
        let spec = DatasetSpec::new(objects, backgrounds, args.eval_images, 7001 + i as u64);
        write_dataset(&spec, &dir, false, 2, &|| {})?;
        let gt = CocoDataset::load(&dir)?;
        sets.push((name.to_string(), dir, gt));
    }
    bar.inc(1);

    let mut scores = Vec::new();
    let mut collections = Vec::new();
    // Bottom-up: deterministic, evaluated once.
    for (name, dir, gt) in &sets {
        bar.set_message(format!("bottom-up on {name}"));
        let (r, _) = evaluate_bottom_up(dir, gt)?;
        for &seed in &args.seeds {
            scores.push(Score {
                method: Method::BottomUp,
                seed,
                set: name.clone(),
                ap30: r.ap30,
                ap50: r.ap50,
            });
        }
        bar.inc(1);
    }

    for &seed in &args.seeds {
        let root = args.out.join(format!("seed-{seed}"));
        let models = root.join("models");
        std::fs::create_dir_all(&models)?;
        std::fs::create_dir_all(root.join("sets"))?;
        // 1. Passive pretraining.
        bar.set_message(format!("seed {seed}: passive pretraining"));
        let passive = models.join("passive");
        crate::demo::pretrain_passive(
            &root.join("sets").join("passive"),
            &passive,
            &net_cfg,
            (args.passive, args.passive_steps),
            args.passive_object_interval,
            MaskLoss::Ce,
            seed,
            &|n| bar.set_message(format!("seed {seed}: recording passive pair {n}")),
            &mut |step, loss| {
                bar.set_message(format!(
                    "seed {seed}: passive pretraining step {step}/{} loss {loss:.3}",
                    args.passive_steps
                ))
            },
        )?;
        bar.inc(1);
        // 2. Interactions.
        let interactions_dir = root.join("sets").join("interactions");
        let c = collect(&args, seed, &passive, &root, &interactions_dir, &bar)?;
        collections.push(c);
        bar.inc(1);
        // 3. Training.
        let human_dir = root.join("sets").join("human");
        bar.set_message(format!(
            "seed {seed}: rendering {} labelled scenes",
            args.interactions
        ));
        write_dataset(
            &DatasetSpec::new(Split::Train, Split::Train, args.interactions as usize, seed),
            &human_dir,
            false,
            2,
            &|| {},
        )?;
        let human = DataSource::Coco { dir: human_dir }.load()?;
        let inter = DataSource::Coco {
            dir: interactions_dir,
        }
        .load()?;
        let plans: [(Method, MaskLoss, Arc<dyn Dataset>); 4] = [
            (Method::Strong, MaskLoss::Ce, Arc::new(human.clone())),
            (Method::SelfCe, MaskLoss::Ce, Arc::new(inter.clone())),
            (
                Method::SelfRsl,
                MaskLoss::Rsl(RslParams::default()),
                Arc::new(inter.clone()),
            ),
            (
                Method::SelfRslHuman,
                MaskLoss::Rsl(RslParams::default()),
                Arc::new(inter.merge(human)),
            ),
        ];
        let mut trained = vec![(Method::Passive, passive.clone())];
        for (method, loss, data) in plans {
            let out = models.join(method.key());
            let cfg = TrainConfig {
                steps: args.steps,
                loss,
                seed,
                warmup: 10,
                ..TrainConfig::default()
            };
            let opts = RunOptions {
                init: Some(passive.clone()),
                force: true,
            };
            commonfate_model::train::train(&net_cfg, &cfg, data, &out, &opts, &mut |e| {
                bar.set_message(format!(
                    "seed {seed}: training {} step {}/{} loss {:.3}",
                    method.key(),
                    e.step,
                    args.steps,
                    e.loss
                ))
            })?;
            trained.push((method, out));
            bar.inc(1);
        }
        // 4. Evaluation.
        for (method, dir) in &trained {
            let engine = ProposalEngine::load(dir, &RuntimeOptions { threads: 2 })
                .with_context(|| format!("loading {}", dir.display()))?;
            for (name, set_dir, gt) in &sets {
                bar.set_message(format!(
                    "seed {seed}: evaluating {} on {name}",
                    method.key()
                ));
                let r = commonfate_model::eval_cli::evaluate_dir(
                    &engine,
                    set_dir,
                    gt,
                    &ProposalOptions::default(),
                    &ProgressBar::hidden(),
                )?
                .report;
                scores.push(Score {
                    method: *method,
                    seed,
                    set: name.clone(),
                    ap30: r.ap30,
                    ap50: r.ap50,
                });
                bar.inc(1);
            }
        }
        // Keep what is done so far on disk.
        write_outputs(&args, started, &collections, &scores)?;
    }
    bar.finish_and_clear();
    let report = write_outputs(&args, started, &collections, &scores)?;
    eprintln!("{}", table1(&report));
    eprintln!(
        "experiments finished in {:.0} s: {}",
        report.seconds,
        args.out.join("experiments.md").display()
    );
    Ok(())
}

/// The bottom-up baseline's proposals on every image of `gt` (in `dir`) and their report.
pub(crate) fn evaluate_bottom_up(
    dir: &Path,
    gt: &CocoDataset,
) -> anyhow::Result<(EvalReport, Vec<CocoResult>)> {
    let mut dets = Vec::new();
    for img in &gt.images {
        let path = CocoDataset::image_path(dir, img);
        let rgb = image::open(&path)
            .with_context(|| format!("reading {}", path.display()))?
            .to_rgb8();
        for p in bottom_up::propose(&rgb, &BottomUpOptions::default())? {
            dets.push(CocoResult {
                image_id: img.id,
                category_id: OBJECT_CATEGORY_ID,
                segmentation: p.mask.to_rle(),
                score: f64::from(p.score),
            });
        }
    }
    let report =
        commonfate_model::eval::evaluate(gt, &dets).context("evaluating bottom-up proposals")?;
    Ok((report, dets))
}

/// B interactions by the sim robots on `model`'s hypotheses, positives exported to `out`.
fn collect(
    args: &ExperimentsArgs,
    seed: u64,
    model: &Path,
    root: &Path,
    out: &Path,
    bar: &ProgressBar,
) -> anyhow::Result<Collection> {
    let t = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let mut cfg = ServerConfig::defaults(root.join("data"));
    cfg.model = Some(model.to_path_buf());
    cfg.update_interval = 0;
    cfg.request_timeout_secs = 600;
    let server = rt.block_on(InProcessServer::start(cfg))?;
    let (url, state) = (server.url.clone(), server.state.clone());
    let mut workers = Vec::new();
    for k in 0..args.workers {
        let robot = SimWorker {
            interactions: Some(harness::share(args.interactions, k, args.workers)),
            ..SimWorker::numbered(k, seed, root.join(format!("spool-{k}")))
        };
        let url = url.clone();
        workers.push(std::thread::spawn(move || -> anyhow::Result<()> {
            harness::run_to_quota(&mut robot.daemon(&url)?)
        }));
    }
    let store = state.store.clone();
    while workers.iter().any(|w| !w.is_finished()) {
        std::thread::sleep(Duration::from_millis(500));
        let stored = rt.block_on(store.count_interactions())?;
        bar.set_message(format!(
            "seed {seed}: interactions {stored}/{}",
            args.interactions
        ));
    }
    for w in workers {
        w.join()
            .map_err(|_| anyhow::anyhow!("a sim robot thread panicked"))?
            .context("a sim robot failed")?;
    }
    let interactions = rt.block_on(store.count_interactions())?;
    let (pos, neg) = rt.block_on(store.label_outcomes(Some(0)))?;
    let ds = rt.block_on(commonfate_server::export::export_coco(
        &store,
        out,
        &CocoSelection::default(),
    ))?;
    rt.block_on(server.stop())?;
    if ds.images.is_empty() {
        anyhow::bail!(
            "seed {seed}: the robots' {interactions} interactions gave no positive label"
        );
    }
    Ok(Collection {
        seed,
        interactions,
        positive_camera0: pos,
        negative_camera0: neg,
        examples: ds.images.len(),
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Mean and sample standard deviation.
pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    let s = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (m, s)
}

fn cell(
    scores: &[Score],
    method: Method,
    set: &str,
    ap: impl Fn(&Score) -> f64,
) -> Option<(f64, f64)> {
    let v: Vec<f64> = scores
        .iter()
        .filter(|s| s.method == method && s.set == set)
        .map(ap)
        .collect();
    (!v.is_empty()).then(|| mean_std(&v))
}

fn fmt(c: Option<(f64, f64)>) -> String {
    c.map_or_else(|| "–".into(), |(m, s)| format!("{m:.3} ± {s:.3}"))
}

fn table1(r: &ExperimentsReport) -> String {
    let set = SETS[0].2;
    let mut s = format!(
        "Table 1 — {set}, AP as mean ± std over seeds {}\n\n| method | AP@0.3 | AP@0.5 |\n|---|---|---|\n",
        r.args["seeds"]
    );
    for m in Method::ALL {
        s += &format!(
            "| {} | {} | {} |\n",
            m.label(),
            fmt(cell(&r.scores, m, set, |x| x.ap30)),
            fmt(cell(&r.scores, m, set, |x| x.ap50)),
        );
    }
    s
}

fn markdown(r: &ExperimentsReport) -> String {
    let mut s = String::from("# commonfate bench experiments\n\n");
    s += &format!(
        "Machine: {}. Wall-clock: {:.0} s. Arguments: `{}`.\n\n",
        r.machine, r.seconds, r.args
    );
    s += &table1(r);
    s += "\n## Generalisation (AP@0.5, mean ± std)\n\n| method |";
    for (_, _, name) in SETS {
        s += &format!(" {name} |");
    }
    s += "\n|---|---|---|---|---|\n";
    for m in Method::ALL {
        s += &format!("| {} |", m.label());
        for (_, _, name) in SETS {
            s += &format!(" {} |", fmt(cell(&r.scores, m, name, |x| x.ap50)));
        }
        s += "\n";
    }
    let set = SETS[0].2;
    let get = |m| cell(&r.scores, m, set, |x: &Score| x.ap50).map(|c| c.0);
    s += "\n## Comparisons (test objects / test backgrounds, AP@0.5 means)\n\n";
    if let (Some(rsl), Some(ce)) = (get(Method::SelfRsl), get(Method::SelfCe)) {
        s += &format!(
            "- Robust set loss − cross-entropy on the same interactions: {:+.3}.\n",
            rsl - ce
        );
    }
    if let (Some(rsl), Some(strong)) = (get(Method::SelfRsl), get(Method::Strong))
        && strong > 0.0
    {
        s += &format!(
            "- Self-supervised (RSL) / strongly supervised: {:.2}.\n",
            rsl / strong
        );
    }
    s += "\n## Collections\n\n| seed | interactions | positive / negative labels (camera 0) | training examples (all cameras) | seconds |\n|---|---|---|---|---|\n";
    for c in &r.collections {
        s += &format!(
            "| {} | {} | {} / {} | {} | {:.0} |\n",
            c.seed, c.interactions, c.positive_camera0, c.negative_camera0, c.examples, c.seconds
        );
    }
    s
}

fn write_outputs(
    args: &ExperimentsArgs,
    started: Instant,
    collections: &[Collection],
    scores: &[Score],
) -> anyhow::Result<ExperimentsReport> {
    let report = ExperimentsReport {
        args: serde_json::json!({
            "seeds": args.seeds, "interactions": args.interactions, "workers": args.workers,
            "passive": args.passive, "passive_steps": args.passive_steps,
            "passive_object_interval": args.passive_object_interval, "steps": args.steps,
            "eval_images": args.eval_images, "preset": args.preset,
        }),
        machine: crate::demo::machine(),
        seconds: started.elapsed().as_secs_f64(),
        collections: collections.to_vec(),
        scores: scores.to_vec(),
    };
    std::fs::write(
        args.out.join("experiments.json"),
        serde_json::to_vec_pretty(&report)?,
    )?;
    std::fs::write(args.out.join("experiments.md"), markdown(&report))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_std() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        assert!((s - 1.0).abs() < 1e-12);
        assert_eq!(mean_std(&[0.5]), (0.5, 0.0));
    }

    #[test]
    fn tables_hold_every_method_and_set() {
        let mut scores = Vec::new();
        for (i, m) in Method::ALL.iter().enumerate() {
            for seed in [1, 2] {
                for (_, _, name) in SETS {
                    scores.push(Score {
                        method: *m,
                        seed,
                        set: name.into(),
                        ap30: 0.1 * i as f64,
                        ap50: 0.05 * i as f64 + 0.01 * seed as f64,
                    });
                }
            }
        }
        let r = ExperimentsReport {
            args: serde_json::json!({"seeds": [1, 2]}),
            machine: "test".into(),
            seconds: 1.0,
            collections: vec![],
            scores,
        };
        let md = markdown(&r);
        for m in Method::ALL {
            assert!(md.contains(m.label()), "{md}");
        }
        // self-rsl (i = 4): AP@0.5 mean 0.215, std of {0.21, 0.22} = 0.00707.
        assert!(md.contains("0.215 ± 0.007"), "{md}");
        // RSL − CE = 0.05, RSL / strong = 0.215 / 0.115.
        assert!(md.contains("+0.050"), "{md}");
        assert!(md.contains(&format!("{:.2}", 0.215 / 0.115)), "{md}");
    }
}
