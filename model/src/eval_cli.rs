//! `commonfate eval`: runs an exported model through the proposal engine over every image of
//! a COCO directory, scores the proposals with [`crate::eval`] (AP at IoU 0.3 and 0.5,
//! COCO 101-point and VOC07 11-point), optionally writes the COCO results JSON, and reports
//! where the time went per stage and where the first proposals of each image go
//! ([`crate::eval::ranking`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use commonfate_proto::coco::{self, CocoDataset, CocoResult, OBJECT_CATEGORY_ID};
use indicatif::{ProgressBar, ProgressStyle};

use crate::eval::{EvalReport, RANKING_IOU, evaluate, ranking};
use crate::proposals::{ProposalEngine, ProposalOptions, StageTimings};
use crate::runtime::RuntimeOptions;

/// Evaluate an exported model on a COCO directory.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Model directory (config.json, trunk.onnx, mask.onnx).
    #[arg(long, env = "COMMONFATE_EVAL_MODEL")]
    pub model: PathBuf,
    /// COCO directory (annotations.json + images/) with the ground truth.
    #[arg(long, env = "COMMONFATE_EVAL_COCO")]
    pub coco: PathBuf,
    /// Write the detections as a COCO results JSON file here.
    #[arg(long)]
    pub predictions: Option<PathBuf>,
    /// Print one JSON object (ap30, ap50, ap30_voc11, ap50_voc11, images, detections, and
    /// `ranking`: recall_any, recall_first, background_first and their counts).
    #[arg(long)]
    pub json: bool,
    /// Proposals per image (by score) counted as its first: the share of objects they find
    /// at IoU ≥ 0.3, against the share any proposal finds, and the share of them on
    /// background (under 0.2 of their pixels on an object).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=100))]
    pub first: u64,
    /// Evaluate only the first N images (by id).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Proposals kept per image (COCO evaluation scores at most 100).
    #[arg(long, default_value_t = 100)]
    pub max: usize,
    /// Top windows (over all scales) sent through the mask head.
    #[arg(long, default_value_t = 150)]
    pub windows: usize,
    /// Drop proposals scoring below this probability.
    #[arg(long, default_value_t = 0.0)]
    pub min_score: f32,
    /// Mask-IoU above which a lower-scored proposal is suppressed.
    #[arg(long, default_value_t = 0.5)]
    pub nms_iou: f64,
    /// Mask probability threshold.
    #[arg(long, default_value_t = 0.5)]
    pub mask_threshold: f32,
    /// Drop masks covering more than this fraction of the image.
    #[arg(long, default_value_t = 0.25)]
    pub max_area_frac: f64,
    /// Scales to scan, comma separated (default: the model's).
    #[arg(long, value_delimiter = ',')]
    pub scales: Option<Vec<f64>>,
    /// Exponent of the mask's stability in a proposal's score, 0..=4 (0, the default: rank
    /// by the score head alone, as DeepMask does).
    #[arg(long, default_value_t = crate::proposals::DEFAULT_STABILITY_WEIGHT)]
    pub stability_weight: f64,
    /// Threads of tract's matmul executor.
    #[arg(long, env = "COMMONFATE_TRACT_THREADS", default_value_t = 2)]
    pub threads: usize,
}

impl EvalArgs {
    fn proposal_options(&self) -> ProposalOptions {
        ProposalOptions {
            max: self.max,
            min_score: self.min_score,
            nms_iou: self.nms_iou,
            windows: self.windows,
            mask_threshold: self.mask_threshold,
            max_area_frac: self.max_area_frac,
            scales: self.scales.clone(),
            stability_weight: self.stability_weight,
            ..ProposalOptions::default()
        }
    }
}

/// What one evaluation run produced.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The AP report.
    pub report: EvalReport,
    /// All detections, in image order then score order.
    pub detections: Vec<CocoResult>,
    /// Mean per-stage timings over the images, in milliseconds.
    pub mean_timings: StageTimings,
}

/// Keeps the first `limit` images (by id) and their annotations.
fn subset(mut gt: CocoDataset, limit: Option<usize>) -> CocoDataset {
    gt.images.sort_by_key(|i| i.id);
    if let Some(n) = limit {
        gt.images.truncate(n);
        let keep: std::collections::HashSet<u64> = gt.images.iter().map(|i| i.id).collect();
        gt.annotations.retain(|a| keep.contains(&a.image_id));
    }
    gt
}

fn add_timings(sum: &mut StageTimings, t: &StageTimings) {
    sum.prepare_ms += t.prepare_ms;
    if sum.trunk_ms.len() < t.trunk_ms.len() {
        sum.trunk_ms.resize(t.trunk_ms.len(), (0.0, 0.0));
    }
    for (s, x) in sum.trunk_ms.iter_mut().zip(&t.trunk_ms) {
        *s = (x.0, s.1 + x.1);
    }
    sum.trunk_wall_ms += t.trunk_wall_ms;
    sum.select_ms += t.select_ms;
    sum.mask_ms += t.mask_ms;
    sum.paste_nms_ms += t.paste_nms_ms;
    sum.total_ms += t.total_ms;
    sum.windows_scored += t.windows_scored;
    sum.masks_run += t.masks_run;
}

fn mean_timings(sum: &StageTimings, n: usize) -> StageTimings {
    let d = n.max(1) as f64;
    StageTimings {
        prepare_ms: sum.prepare_ms / d,
        trunk_ms: sum.trunk_ms.iter().map(|&(s, t)| (s, t / d)).collect(),
        trunk_wall_ms: sum.trunk_wall_ms / d,
        select_ms: sum.select_ms / d,
        mask_ms: sum.mask_ms / d,
        paste_nms_ms: sum.paste_nms_ms / d,
        total_ms: sum.total_ms / d,
        windows_scored: sum.windows_scored / n.max(1),
        masks_run: sum.masks_run / n.max(1),
    }
}

/// Runs the engine over every image of `gt` (in `coco_dir`) and evaluates the detections.
pub fn evaluate_dir(
    engine: &ProposalEngine,
    coco_dir: &Path,
    gt: &CocoDataset,
    options: &ProposalOptions,
    progress: &ProgressBar,
) -> anyhow::Result<EvalOutcome> {
    evaluate_dir_until(engine, coco_dir, gt, options, progress, &|| false)
        .map(|done| done.expect("an evaluation that is never stopped finishes"))
}

/// [`evaluate_dir`] that asks `stop` before every image, and gives `None` (the images done
/// so far are dropped) once it answers true.
pub fn evaluate_dir_until(
    engine: &ProposalEngine,
    coco_dir: &Path,
    gt: &CocoDataset,
    options: &ProposalOptions,
    progress: &ProgressBar,
    stop: &dyn Fn() -> bool,
) -> anyhow::Result<Option<EvalOutcome>> {
    let mut detections = Vec::new();
    let mut sum = StageTimings::default();
    let mut warmed = None;
    for img in &gt.images {
        if stop() {
            return Ok(None);
        }
        let path = CocoDataset::image_path(coco_dir, img);
        let rgb = image::open(&path)
            .with_context(|| format!("reading {}", path.display()))?
            .to_rgb8();
        if rgb.dimensions() != (img.width, img.height) {
            anyhow::bail!(
                "{} is {}×{} but annotations.json says {}×{}",
                path.display(),
                rgb.width(),
                rgb.height(),
                img.width,
                img.height
            );
        }
        // Concretize once per image size before timing, so timings show the steady state.
        if warmed != Some(rgb.dimensions()) {
            engine.warm_up(rgb.width(), rgb.height(), options)?;
            warmed = Some(rgb.dimensions());
        }
        let set = engine
            .propose(&rgb, options)
            .with_context(|| format!("segmenting {}", path.display()))?;
        add_timings(&mut sum, &set.timings);
        detections.extend(set.proposals.iter().map(|p| CocoResult {
            image_id: img.id,
            category_id: OBJECT_CATEGORY_ID,
            segmentation: p.mask.to_rle(),
            score: f64::from(p.score),
        }));
        progress.inc(1);
    }
    let report = evaluate(gt, &detections).context("evaluating the detections")?;
    Ok(Some(EvalOutcome {
        report,
        detections,
        mean_timings: mean_timings(&sum, gt.images.len()),
    }))
}

/// Runs `commonfate eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let gt = CocoDataset::load(&args.coco)
        .with_context(|| format!("loading COCO directory {}", args.coco.display()))?;
    let gt = subset(gt, args.limit);
    let engine = ProposalEngine::load(
        &args.model,
        &RuntimeOptions {
            threads: args.threads.max(1),
        },
    )
    .with_context(|| format!("loading model {}", args.model.display()))?;
    let options = args.proposal_options();

    let progress = ProgressBar::new(gt.images.len() as u64);
    progress.set_style(
        ProgressStyle::with_template(
            "{spinner} eval [{bar:30}] {pos}/{len} images {per_sec} ETA {eta}",
        )
        .expect("static progress template: this is a bug")
        .progress_chars("=> "),
    );
    let outcome = evaluate_dir(&engine, &args.coco, &gt, &options, &progress)?;
    progress.finish_and_clear();

    if let Some(path) = &args.predictions {
        coco::save_results(path, &outcome.detections)
            .with_context(|| format!("writing predictions {}", path.display()))?;
    }
    let r = &outcome.report;
    let rank =
        ranking(&gt, &outcome.detections, args.first as usize).context("ranking the detections")?;
    if args.json {
        let mut out = serde_json::to_value(r.summary()).context("serialising the summary")?;
        out["ranking"] = serde_json::to_value(rank).context("serialising the ranking")?;
        println!("{out}");
    } else {
        let t = &outcome.mean_timings;
        println!("model        {}", args.model.display());
        println!(
            "images       {}  ground truth {}  detections {}",
            r.images, r.ground_truth, r.detections
        );
        println!("             COCO (101-pt)   VOC07 (11-pt)");
        println!("AP@0.3       {:>13.4}   {:>13.4}", r.ap30, r.ap30_voc11);
        println!("AP@0.5       {:>13.4}   {:>13.4}", r.ap50, r.ap50_voc11);
        println!(
            "ranking      {:.1} % of the {} objects found (IoU ≥ {RANKING_IOU}) by some proposal, {:.1} % by one of the first {} of their image; {:.1} % of those first {} proposals on background",
            100.0 * rank.recall_any,
            rank.objects,
            100.0 * rank.recall_first,
            rank.first,
            100.0 * rank.background_first,
            rank.first_proposals
        );
        println!(
            "time/image   {:.1} ms (prepare {:.1}, trunk {:.1}, select {:.1}, mask head {:.1}, paste+nms {:.1}); {} windows scored, {} masks",
            t.total_ms,
            t.prepare_ms,
            t.trunk_wall_ms,
            t.select_ms,
            t.mask_ms,
            t.paste_nms_ms,
            t.windows_scored,
            t.masks_run
        );
        let per_scale: Vec<String> = t
            .trunk_ms
            .iter()
            .map(|(s, ms)| format!("{s:.3}: {ms:.1}"))
            .collect();
        println!("trunk ms per scale  {}", per_scale.join(", "));
        println!(
            "wall         {:.1} s ({} tract threads)",
            started.elapsed().as_secs_f64(),
            args.threads
        );
    }
    Ok(())
}
