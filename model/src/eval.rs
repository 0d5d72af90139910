//! Class-agnostic mask AP, computed exactly as pycocotools' `COCOeval` does for `segm` with
//! `useCats=0`, `iouThrs=[0.3, 0.5]`, one area range (`all`), `maxDets=[100]` and 101
//! recall thresholds; plus the VOC07 11-point and VOC all-point variants and the
//! precision–recall points for plotting.
//!
//! What "exactly" covers (each step mirrors `COCOeval.evaluateImg` / `accumulate`):
//! - images are all ground-truth images in ascending id order; detections on an image that
//!   is not in the ground truth are an error (pycocotools asserts), as are masks whose size
//!   differs from their image (pycocotools silently scores them IoU -1, i.e. never matching);
//! - ground truth and detections whose category is not among the dataset's categories are
//!   dropped; all others are pooled (`useCats=0`);
//! - per image, detections are sorted by score descending with a stable sort (numpy
//!   `mergesort`) from their input order, and only the first `max_dets` are kept;
//! - crowd regions (`iscrowd=1`) are supported as pycocotools does: IoU with a crowd region
//!   is intersection over the detection's area, a crowd region can absorb any number of
//!   detections, and detections matched to it are ignored (neither true nor false positives);
//! - greedy matching per IoU threshold: each detection in score order takes the unmatched
//!   ground truth with the highest IoU ≥ the threshold (ties go to the later ground truth,
//!   as pycocotools' `<` comparison does);
//! - accumulation over all images with a stable sort by score (images in id order, within an
//!   image the per-image order), precision `tp / (tp + fp + eps)` made monotone from the
//!   right, sampled at the recall thresholds `i * 0.01` by a left `searchsorted`, 0 where the
//!   recall is never reached; AP is the mean of the 101 samples, and -1 when there is no
//!   (non-crowd) ground truth at all, as `COCOeval.summarize` reports.
//!
//! Ground-truth annotation areas only matter for area ranges, and the one range used here
//! (`[0, 1e10]`) covers every mask, so they are not read. An empty detection list is scored
//! (AP 0 when there is ground truth), where pycocotools' `loadRes` would raise.
//! The golden tests below compare against numbers generated with pycocotools 2.0.11 by
//! `model/tests/fixtures/eval/gen_eval.py`.

use std::collections::{HashMap, HashSet};

use commonfate_proto::coco::{CocoDataset, CocoResult};
use commonfate_proto::mask::{MaskError, Runs};
use serde::{Deserialize, Serialize};

/// The IoU thresholds the paper reports.
pub const PAPER_IOU_THRS: [f64; 2] = [0.3, 0.5];
/// pycocotools' default (and our) detections kept per image.
pub const MAX_DETS: usize = 100;
/// Number of recall thresholds of the COCO interpolation (`np.linspace(0, 1, 101)`).
pub const NUM_REC_THRS: usize = 101;

/// Errors evaluating detections.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A detection names an image the ground truth does not have.
    #[error("detection {index} is on image {image_id}, which is not in the ground truth")]
    UnknownImage {
        /// Index of the detection in the input.
        index: usize,
        /// Its image id.
        image_id: u64,
    },
    /// A mask's size differs from its image's.
    #[error("{what} on image {image_id}: mask size {got:?} but the image is {expected:?} ([h, w])")]
    SizeMismatch {
        /// Which annotation or detection.
        what: String,
        /// The image.
        image_id: u64,
        /// `[h, w]` of the image.
        expected: [u32; 2],
        /// `[h, w]` of the mask.
        got: [u32; 2],
    },
    /// A mask does not decode.
    #[error("{what}: {source}")]
    Mask {
        /// Which annotation or detection.
        what: String,
        /// The decoding error.
        source: MaskError,
    },
    /// A detection score is NaN or infinite.
    #[error("detection {index} has non-finite score {score}")]
    BadScore {
        /// Index of the detection in the input.
        index: usize,
        /// The score.
        score: f64,
    },
    /// Parameters out of range.
    #[error("invalid evaluation parameters: {0}")]
    BadParams(String),
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalParams {
    /// IoU thresholds, each in `[0, 1]`.
    pub iou_thrs: Vec<f64>,
    /// Detections kept per image (highest scores).
    pub max_dets: usize,
}

impl Default for EvalParams {
    fn default() -> EvalParams {
        EvalParams {
            iou_thrs: PAPER_IOU_THRS.to_vec(),
            max_dets: MAX_DETS,
        }
    }
}

/// The ranked detections' precision and recall after each detection, for plotting.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PrCurve {
    /// Recall after each ranked detection (ignored detections included, not counted).
    pub recall: Vec<f64>,
    /// Precision `tp / (tp + fp)` after each ranked detection (raw, not made monotone).
    pub precision: Vec<f64>,
    /// Score of each ranked detection.
    pub score: Vec<f64>,
}

impl PrCurve {
    /// The highest recall reached at a precision of at least `min_precision` (0 if never).
    pub fn recall_at_precision(&self, min_precision: f64) -> f64 {
        self.recall
            .iter()
            .zip(&self.precision)
            .filter(|&(_, &p)| p >= min_precision)
            .map(|(&r, _)| r)
            .fold(0.0, f64::max)
    }
}

/// Results at one IoU threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThresholdResult {
    /// The IoU threshold.
    pub iou_thr: f64,
    /// COCO AP (mean of `precision101`); -1 without ground truth.
    pub ap: f64,
    /// VOC07 11-point AP; -1 without ground truth.
    pub ap_voc11: f64,
    /// VOC (2010+) all-point AP; -1 without ground truth.
    pub ap_voc_all: f64,
    /// Final recall (pycocotools' `recall`); -1 without ground truth.
    pub recall: f64,
    /// Interpolated precision at recall `0, 0.01, ..., 1` (pycocotools' `precision`); all -1
    /// without ground truth.
    pub precision101: Vec<f64>,
    /// The raw curve.
    pub pr: PrCurve,
}

/// Evaluation at arbitrary thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Ground-truth images evaluated.
    pub images: usize,
    /// Non-crowd ground-truth instances.
    pub ground_truth: usize,
    /// Detections given (of an evaluated category).
    pub detections: usize,
    /// Detections scored after keeping the top `max_dets` per image.
    pub detections_evaluated: usize,
    /// One result per requested threshold, in the requested order.
    pub thresholds: Vec<ThresholdResult>,
}

impl Evaluation {
    /// The result at `iou_thr` (exact match), if it was requested.
    pub fn at(&self, iou_thr: f64) -> Option<&ThresholdResult> {
        self.thresholds.iter().find(|t| t.iou_thr == iou_thr)
    }
}

/// The paper's numbers: AP at IoU 0.3 and 0.5, COCO-style and VOC07 11-point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// COCO AP at IoU 0.3.
    pub ap30: f64,
    /// COCO AP at IoU 0.5.
    pub ap50: f64,
    /// VOC07 11-point AP at IoU 0.3.
    pub ap30_voc11: f64,
    /// VOC07 11-point AP at IoU 0.5.
    pub ap50_voc11: f64,
    /// VOC all-point AP at IoU 0.3.
    pub ap30_voc_all: f64,
    /// VOC all-point AP at IoU 0.5.
    pub ap50_voc_all: f64,
    /// Ground-truth images.
    pub images: usize,
    /// Non-crowd ground-truth instances.
    pub ground_truth: usize,
    /// Detections given.
    pub detections: usize,
    /// Detections scored (top 100 per image).
    pub detections_evaluated: usize,
    /// Details per threshold (0.3, then 0.5), including the PR curves.
    pub thresholds: Vec<ThresholdResult>,
}

/// The summary `commonfate eval --json` prints (with a [`Ranking`] under `ranking`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// COCO AP at IoU 0.3.
    pub ap30: f64,
    /// COCO AP at IoU 0.5.
    pub ap50: f64,
    /// VOC07 11-point AP at IoU 0.3.
    pub ap30_voc11: f64,
    /// VOC07 11-point AP at IoU 0.5.
    pub ap50_voc11: f64,
    /// Ground-truth images.
    pub images: usize,
    /// Detections given.
    pub detections: usize,
}

impl EvalReport {
    /// The six headline numbers.
    pub fn summary(&self) -> EvalSummary {
        EvalSummary {
            ap30: self.ap30,
            ap50: self.ap50,
            ap30_voc11: self.ap30_voc11,
            ap50_voc11: self.ap50_voc11,
            images: self.images,
            detections: self.detections,
        }
    }
}

/// The recall thresholds `np.linspace(0, 1, 101)`: `i * 0.01`, the last exactly 1.
pub fn rec_thrs() -> [f64; NUM_REC_THRS] {
    let mut t = [0.0; NUM_REC_THRS];
    for (i, v) in t.iter_mut().enumerate() {
        *v = i as f64 * 0.01;
    }
    t[NUM_REC_THRS - 1] = 1.0;
    t
}

/// Evaluates `dets` against `gt` at IoU 0.3 and 0.5 with 100 detections per image.
pub fn evaluate(gt: &CocoDataset, dets: &[CocoResult]) -> Result<EvalReport, EvalError> {
    let ev = evaluate_with(gt, dets, &EvalParams::default())?;
    let [t30, t50] = [&ev.thresholds[0], &ev.thresholds[1]];
    Ok(EvalReport {
        ap30: t30.ap,
        ap50: t50.ap,
        ap30_voc11: t30.ap_voc11,
        ap50_voc11: t50.ap_voc11,
        ap30_voc_all: t30.ap_voc_all,
        ap50_voc_all: t50.ap_voc_all,
        images: ev.images,
        ground_truth: ev.ground_truth,
        detections: ev.detections,
        detections_evaluated: ev.detections_evaluated,
        thresholds: ev.thresholds,
    })
}

/// A decoded mask with what matching needs.
struct Inst {
    runs: Runs,
    area: u64,
    /// `[x0, y0, x1, y1]` exclusive, for the overlap prefilter; `None` when empty.
    bounds: Option<[f64; 4]>,
}

impl Inst {
    fn new(runs: Runs) -> Inst {
        let bounds = runs.bbox().map(|[x, y, w, h]| [x, y, x + w, y + h]);
        Inst {
            area: runs.area(),
            runs,
            bounds,
        }
    }

    /// Pixels set in both; 0 without decoding when the boxes do not overlap.
    fn intersection(&self, other: &Inst) -> Result<u64, MaskError> {
        let (Some(a), Some(b)) = (self.bounds, other.bounds) else {
            return Ok(0);
        };
        if a[2].min(b[2]) <= a[0].max(b[0]) || a[3].min(b[3]) <= a[1].max(b[1]) {
            return Ok(0);
        }
        self.runs.intersection(&other.runs)
    }

    /// pycocotools' `rleIou` for one pair: `i / u`, with `u` the detection's area for a
    /// crowd region; 0 when the boxes do not overlap.
    fn iou(&self, gt: &Inst, crowd: bool) -> Result<f64, MaskError> {
        let i = self.intersection(gt)?;
        Ok(self.iou_from(gt, crowd, i))
    }

    /// [`Inst::iou`] from an already computed intersection `i`.
    fn iou_from(&self, gt: &Inst, crowd: bool, i: u64) -> f64 {
        let u = if crowd {
            self.area
        } else {
            self.area + gt.area - i
        };
        if u == 0 { 0.0 } else { i as f64 / u as f64 }
    }
}

/// One image's matches (pycocotools' `evalImgs` entry).
struct ImageEval {
    scores: Vec<f64>,
    /// `[threshold][detection]`.
    matched: Vec<Vec<bool>>,
    ignored: Vec<Vec<bool>>,
    /// Non-ignored ground truth on this image.
    num_gt: usize,
}

/// Evaluates at arbitrary thresholds and detection limit.
pub fn evaluate_with(
    gt: &CocoDataset,
    dets: &[CocoResult],
    params: &EvalParams,
) -> Result<Evaluation, EvalError> {
    if params.iou_thrs.is_empty() || params.iou_thrs.iter().any(|t| !(0.0..=1.0).contains(t)) {
        return Err(EvalError::BadParams(format!(
            "IoU thresholds must be non-empty and in [0, 1], got {:?}",
            params.iou_thrs
        )));
    }
    if params.max_dets == 0 {
        return Err(EvalError::BadParams("max_dets must be at least 1".into()));
    }
    let Grouped {
        image_ids,
        mut gts_by_image,
        mut dets_by_image,
        num_dets,
    } = group(gt, dets)?;

    let mut evals = Vec::new();
    for id in &image_ids {
        let g = gts_by_image.remove(id).unwrap_or_default();
        let d = dets_by_image.remove(id).unwrap_or_default();
        if g.is_empty() && d.is_empty() {
            continue;
        }
        evals.push(evaluate_image(g, d, params)?);
    }

    let num_gt: usize = evals.iter().map(|e| e.num_gt).sum();
    // Global ranking: concatenation in image order, then a stable sort by score.
    let scores: Vec<f64> = evals
        .iter()
        .flat_map(|e| e.scores.iter().copied())
        .collect();
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let ranked_scores: Vec<f64> = order.iter().map(|&i| scores[i]).collect();

    let thresholds = (0..params.iou_thrs.len())
        .map(|t| {
            let matched: Vec<bool> = evals
                .iter()
                .flat_map(|e| e.matched[t].iter().copied())
                .collect();
            let ignored: Vec<bool> = evals
                .iter()
                .flat_map(|e| e.ignored[t].iter().copied())
                .collect();
            let ranked: Vec<(bool, bool)> =
                order.iter().map(|&i| (matched[i], ignored[i])).collect();
            accumulate(params.iou_thrs[t], &ranked, &ranked_scores, num_gt)
        })
        .collect();
    Ok(Evaluation {
        images: image_ids.len(),
        ground_truth: num_gt,
        detections: num_dets,
        detections_evaluated: scores.len(),
        thresholds,
    })
}

/// IoU at which [`ranking`] counts an object as found.
pub const RANKING_IOU: f64 = 0.3;

/// A proposal with less than this share of its pixels on the ground-truth objects is
/// background for [`ranking`].
pub const BACKGROUND_OVERLAP: f64 = 0.2;

/// Where the first proposals of each image go (docs/results.md): how many objects the
/// proposals find at all against how many the first `first` of their image find, and how
/// many of those first ones lie on background.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ranking {
    /// Proposals per image (by score) counted as its first.
    pub first: usize,
    /// Ground-truth objects (non-crowd) the shares below are of.
    pub objects: usize,
    /// Share of the objects matched at IoU ≥ [`RANKING_IOU`] by some proposal of their image.
    pub recall_any: f64,
    /// Share of the objects matched at IoU ≥ [`RANKING_IOU`] by one of the first proposals.
    pub recall_first: f64,
    /// First proposals counted (`first` per image, fewer where an image has fewer).
    pub first_proposals: usize,
    /// Share of the first proposals with under [`BACKGROUND_OVERLAP`] of their pixels on
    /// the objects (crowd regions included).
    pub background_first: f64,
}

/// The [`Ranking`] of `dets` against `gt`, with the first `first` proposals of each image
/// (by score, ties in input order). Matching is not one-to-one: a proposal may find several
/// objects, and a second proposal on a found object is neither background nor a find.
pub fn ranking(gt: &CocoDataset, dets: &[CocoResult], first: usize) -> Result<Ranking, EvalError> {
    if first == 0 {
        return Err(EvalError::BadParams(
            "the first proposals must be at least 1".into(),
        ));
    }
    let Grouped {
        image_ids,
        mut gts_by_image,
        mut dets_by_image,
        ..
    } = group(gt, dets)?;
    let (mut objects, mut any, mut found, mut counted, mut background) = (0, 0, 0, 0, 0);
    for id in &image_ids {
        let gts = gts_by_image.remove(id).unwrap_or_default();
        let mut dets = dets_by_image.remove(id).unwrap_or_default();
        dets.sort_by(|a, b| b.1.total_cmp(&a.1));
        // `best[g]`: the first rank at which object g is found.
        let mut best: Vec<Option<usize>> = vec![None; gts.len()];
        for (rank, (d, _)) in dets.iter().enumerate() {
            let mask_error = |source| EvalError::Mask {
                what: format!("detection {rank} of image {id}"),
                source,
            };
            let mut on_objects = 0u64;
            for (g, (inst, crowd)) in gts.iter().enumerate() {
                let i = d.intersection(inst).map_err(mask_error)?;
                on_objects += i;
                if !crowd && best[g].is_none() && d.iou_from(inst, false, i) >= RANKING_IOU {
                    best[g] = Some(rank);
                }
            }
            if rank < first {
                counted += 1;
                if (on_objects as f64) < BACKGROUND_OVERLAP * d.area as f64 {
                    background += 1;
                }
            }
        }
        for (g, (_, crowd)) in gts.iter().enumerate() {
            if *crowd {
                continue;
            }
            objects += 1;
            any += usize::from(best[g].is_some());
            found += usize::from(best[g].is_some_and(|r| r < first));
        }
    }
    let share = |n: usize, d: usize| if d == 0 { 0.0 } else { n as f64 / d as f64 };
    Ok(Ranking {
        first,
        objects,
        recall_any: share(any, objects),
        recall_first: share(found, objects),
        first_proposals: counted,
        background_first: share(background, counted),
    })
}

/// Ground truth and detections decoded and grouped by image.
struct Grouped {
    /// Every ground-truth image id, ascending.
    image_ids: Vec<u64>,
    /// Per image, its annotations (with the crowd flag) in input order.
    gts_by_image: HashMap<u64, Vec<(Inst, bool)>>,
    /// Per image, its detections (with their scores) in input order.
    dets_by_image: HashMap<u64, Vec<(Inst, f64)>>,
    /// Detections kept (of the dataset's categories).
    num_dets: usize,
}

/// Decodes and groups `gt` and `dets` by image, with the checks the module notes list.
fn group(gt: &CocoDataset, dets: &[CocoResult]) -> Result<Grouped, EvalError> {
    let cats: HashSet<u32> = gt.categories.iter().map(|c| c.id).collect();
    let mut image_ids: Vec<u64> = gt.images.iter().map(|i| i.id).collect();
    image_ids.sort_unstable();
    image_ids.dedup();
    let sizes: HashMap<u64, [u32; 2]> = gt
        .images
        .iter()
        .map(|i| (i.id, [i.height, i.width]))
        .collect();

    // Group by image, keeping input order within an image (as pycocotools' index does).
    let mut gts_by_image: HashMap<u64, Vec<(Inst, bool)>> = HashMap::new();
    for ann in gt
        .annotations
        .iter()
        .filter(|a| cats.contains(&a.category_id))
    {
        let what = || format!("annotation {}", ann.id);
        let Some(&size) = sizes.get(&ann.image_id) else {
            // pycocotools evaluates only listed images, so such annotations never count.
            continue;
        };
        let runs = ann
            .segmentation
            .to_runs()
            .map_err(|source| EvalError::Mask {
                what: what(),
                source,
            })?;
        check_size(what(), ann.image_id, size, &runs)?;
        gts_by_image
            .entry(ann.image_id)
            .or_default()
            .push((Inst::new(runs), ann.iscrowd != 0));
    }
    let mut dets_by_image: HashMap<u64, Vec<(Inst, f64)>> = HashMap::new();
    let mut num_dets = 0;
    for (index, det) in dets.iter().enumerate() {
        let Some(&size) = sizes.get(&det.image_id) else {
            return Err(EvalError::UnknownImage {
                index,
                image_id: det.image_id,
            });
        };
        if !det.score.is_finite() {
            return Err(EvalError::BadScore {
                index,
                score: det.score,
            });
        }
        if !cats.contains(&det.category_id) {
            continue;
        }
        let what = || format!("detection {index}");
        let runs = det
            .segmentation
            .to_runs()
            .map_err(|source| EvalError::Mask {
                what: what(),
                source,
            })?;
        check_size(what(), det.image_id, size, &runs)?;
        dets_by_image
            .entry(det.image_id)
            .or_default()
            .push((Inst::new(runs), det.score));
        num_dets += 1;
    }

    Ok(Grouped {
        image_ids,
        gts_by_image,
        dets_by_image,
        num_dets,
    })
}

fn check_size(
    what: String,
    image_id: u64,
    expected: [u32; 2],
    runs: &Runs,
) -> Result<(), EvalError> {
    let got = [runs.height, runs.width];
    if got != expected {
        return Err(EvalError::SizeMismatch {
            what,
            image_id,
            expected,
            got,
        });
    }
    Ok(())
}

/// `COCOeval.evaluateImg` for one image (one category, area range `all`).
fn evaluate_image(
    mut gts: Vec<(Inst, bool)>,
    mut dets: Vec<(Inst, f64)>,
    params: &EvalParams,
) -> Result<ImageEval, EvalError> {
    // Non-ignored ground truth first (stable), so matching prefers real instances.
    gts.sort_by_key(|(_, crowd)| *crowd);
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    dets.truncate(params.max_dets);
    let mut ious = vec![vec![0.0; gts.len()]; dets.len()];
    for (d, (det, _)) in dets.iter().enumerate() {
        for (g, (gt, crowd)) in gts.iter().enumerate() {
            ious[d][g] = det.iou(gt, *crowd).map_err(|source| EvalError::Mask {
                what: "IoU".into(),
                source,
            })?;
        }
    }
    let ignore_gt: Vec<bool> = gts.iter().map(|(_, crowd)| *crowd).collect();
    let mut matched = Vec::with_capacity(params.iou_thrs.len());
    let mut ignored = Vec::with_capacity(params.iou_thrs.len());
    for &thr in &params.iou_thrs {
        let mut gt_taken = vec![false; gts.len()];
        let mut dm = vec![false; dets.len()];
        let mut di = vec![false; dets.len()];
        for d in 0..dets.len() {
            let mut best = thr.min(1.0 - 1e-10);
            let mut m: Option<usize> = None;
            for g in 0..gts.len() {
                // A matched instance is taken; a crowd region can absorb more detections.
                if gt_taken[g] && !ignore_gt[g] {
                    continue;
                }
                // Once a real instance matched, stop at the (sorted-last) ignored ones.
                if m.is_some_and(|m| !ignore_gt[m]) && ignore_gt[g] {
                    break;
                }
                if ious[d][g] < best {
                    continue;
                }
                best = ious[d][g];
                m = Some(g);
            }
            if let Some(m) = m {
                dm[d] = true;
                di[d] = ignore_gt[m];
                gt_taken[m] = true;
            }
        }
        matched.push(dm);
        ignored.push(di);
    }
    Ok(ImageEval {
        scores: dets.iter().map(|(_, s)| *s).collect(),
        matched,
        ignored,
        num_gt: ignore_gt.iter().filter(|&&i| !i).count(),
    })
}

/// `COCOeval.accumulate` for one threshold over the globally ranked detections
/// (`(matched, ignored)` pairs), plus the VOC variants and the raw curve.
fn accumulate(
    iou_thr: f64,
    ranked: &[(bool, bool)],
    scores: &[f64],
    num_gt: usize,
) -> ThresholdResult {
    if num_gt == 0 {
        return ThresholdResult {
            iou_thr,
            ap: -1.0,
            ap_voc11: -1.0,
            ap_voc_all: -1.0,
            recall: -1.0,
            precision101: vec![-1.0; NUM_REC_THRS],
            pr: PrCurve::default(),
        };
    }
    let npig = num_gt as f64;
    let (mut tp, mut fp) = (0.0f64, 0.0f64);
    let mut rc = Vec::with_capacity(ranked.len());
    let mut pr = Vec::with_capacity(ranked.len());
    let mut voc_pr = Vec::with_capacity(ranked.len());
    for &(m, ig) in ranked {
        if !ig {
            if m {
                tp += 1.0;
            } else {
                fp += 1.0;
            }
        }
        rc.push(tp / npig);
        // np.spacing(1) is f64::EPSILON.
        pr.push(tp / (fp + tp + f64::EPSILON));
        voc_pr.push(tp / (tp + fp).max(f64::EPSILON));
    }
    let recall = rc.last().copied().unwrap_or(0.0);
    let mut mono = pr.clone();
    for i in (1..mono.len()).rev() {
        if mono[i] > mono[i - 1] {
            mono[i - 1] = mono[i];
        }
    }
    let precision101: Vec<f64> = rec_thrs()
        .iter()
        .map(|&r| {
            // searchsorted(rc, r, side='left'): the first index with rc >= r.
            let i = rc.partition_point(|&x| x < r);
            mono.get(i).copied().unwrap_or(0.0)
        })
        .collect();
    let ap = numpy_sum(&precision101) / NUM_REC_THRS as f64;
    ThresholdResult {
        iou_thr,
        ap,
        ap_voc11: ap_voc11(&rc, &voc_pr),
        ap_voc_all: ap_voc_all(&rc, &voc_pr),
        recall,
        precision101,
        pr: PrCurve {
            recall: rc,
            precision: voc_pr,
            score: scores.to_vec(),
        },
    }
}

/// VOC07 11-point AP (py-faster-rcnn `voc_ap(use_07_metric=True)`): the mean over
/// `t = 0, 0.1, ..., 1` (as `np.arange(0, 1.1, 0.1)` computes them) of the highest precision
/// at recall ≥ t, 0 where no such point exists.
pub fn ap_voc11(recall: &[f64], precision: &[f64]) -> f64 {
    let mut ap = 0.0;
    for i in 0..11 {
        let t = i as f64 * 0.1;
        let p = recall
            .iter()
            .zip(precision)
            .filter(|&(&r, _)| r >= t)
            .map(|(_, &p)| p)
            .fold(None, |acc: Option<f64>, p| {
                Some(acc.map_or(p, |a| a.max(p)))
            })
            .unwrap_or(0.0);
        ap += p / 11.0;
    }
    ap
}

/// VOC all-point AP (py-faster-rcnn `voc_ap(use_07_metric=False)`): the area under the
/// monotone precision envelope, summed where the recall changes.
pub fn ap_voc_all(recall: &[f64], precision: &[f64]) -> f64 {
    let mut mrec = Vec::with_capacity(recall.len() + 2);
    mrec.push(0.0);
    mrec.extend_from_slice(recall);
    mrec.push(1.0);
    let mut mpre = Vec::with_capacity(precision.len() + 2);
    mpre.push(0.0);
    mpre.extend_from_slice(precision);
    mpre.push(0.0);
    for i in (1..mpre.len()).rev() {
        mpre[i - 1] = mpre[i - 1].max(mpre[i]);
    }
    let areas: Vec<f64> = (0..mrec.len() - 1)
        .filter(|&i| mrec[i + 1] != mrec[i])
        .map(|i| (mrec[i + 1] - mrec[i]) * mpre[i + 1])
        .collect();
    numpy_sum(&areas)
}

/// numpy's pairwise summation (`np.add.reduce` on a contiguous float64 array), so means and
/// sums agree with pycocotools / numpy to the last bit rather than to ~1e-16.
pub fn numpy_sum(a: &[f64]) -> f64 {
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |acc, &x| acc + x)
    } else if n <= BLOCK {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let full = n - n % 8;
        for chunk in a[8..full].chunks_exact(8) {
            for (acc, &x) in r.iter_mut().zip(chunk) {
                *acc += x;
            }
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[full..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        numpy_sum(&a[..n2]) + numpy_sum(&a[n2..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use commonfate_proto::coco::{CocoAnnotation, CocoImage};
    use commonfate_proto::mask::Mask;

    #[derive(Deserialize)]
    struct Fixtures {
        pycocotools: String,
        iou_thrs: Vec<f64>,
        cases: Vec<Case>,
    }

    #[derive(Deserialize)]
    struct Case {
        name: String,
        gt: CocoDataset,
        dets: Vec<CocoResult>,
        expected: Vec<Expected>,
    }

    #[derive(Deserialize)]
    struct Expected {
        iou_thr: f64,
        ap: f64,
        recall: f64,
        precision101: Vec<f64>,
        voc11: Option<f64>,
        voc_all: Option<f64>,
        raw_recall: Option<Vec<f64>>,
        raw_precision: Option<Vec<f64>>,
    }

    fn fixtures() -> Fixtures {
        serde_json::from_str(include_str!("../tests/fixtures/eval/cases.json"))
            .expect("cases.json parses")
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12
    }

    #[test]
    fn golden_cases_match_pycocotools() {
        let f = fixtures();
        assert!(f.pycocotools.starts_with("2.0."), "{}", f.pycocotools);
        assert!(f.cases.len() >= 8);
        let params = EvalParams {
            iou_thrs: f.iou_thrs.clone(),
            max_dets: MAX_DETS,
        };
        for case in &f.cases {
            let ev = evaluate_with(&case.gt, &case.dets, &params)
                .unwrap_or_else(|e| panic!("{}: {e}", case.name));
            assert_eq!(ev.images, case.gt.images.len(), "{}", case.name);
            for (got, want) in ev.thresholds.iter().zip(&case.expected) {
                let ctx = format!("{} @ {}", case.name, want.iou_thr);
                assert_eq!(got.iou_thr, want.iou_thr);
                // Bit-identical: same matching, same arithmetic, numpy's summation order.
                assert_eq!(got.ap, want.ap, "{ctx}: ap");
                assert_eq!(got.recall, want.recall, "{ctx}: recall");
                // The interpolated precision is element-wise identical, not just close.
                assert_eq!(got.precision101, want.precision101, "{ctx}: precision101");
                if let Some(v) = want.voc11 {
                    assert_eq!(got.ap_voc11, v, "{ctx}: voc11");
                }
                if let Some(v) = want.voc_all {
                    assert_eq!(got.ap_voc_all, v, "{ctx}: voc_all");
                }
                if let (Some(r), Some(p)) = (&want.raw_recall, &want.raw_precision) {
                    assert_eq!(&got.pr.recall, r, "{ctx}: raw recall");
                    assert_eq!(&got.pr.precision, p, "{ctx}: raw precision");
                }
            }
        }
    }

    #[test]
    fn design_golden_case() {
        let f = fixtures();
        let case = f
            .cases
            .iter()
            .find(|c| c.name == "design_golden")
            .expect("golden case");
        let r = evaluate(&case.gt, &case.dets).unwrap();
        // pycocotools 2.0.11 gives 0.834983; VOC all-point would be 0.8333.
        assert!((r.ap30 - 0.834983).abs() < 5e-7, "{}", r.ap30);
        assert!((r.ap50 - 0.834983).abs() < 5e-7, "{}", r.ap50);
        assert!((r.ap30_voc_all - 5.0 / 6.0).abs() < 1e-12);
        assert!((r.ap30_voc11 - (6.0 + 5.0 * 2.0 / 3.0) / 11.0).abs() < 1e-12);
        assert_eq!((r.images, r.detections, r.ground_truth), (1, 3, 2));
        let s = serde_json::to_value(r.summary()).unwrap();
        let keys: Vec<&String> = s.as_object().unwrap().keys().collect();
        assert_eq!(
            keys,
            [
                "ap30",
                "ap30_voc11",
                "ap50",
                "ap50_voc11",
                "detections",
                "images"
            ]
        );
    }

    fn one_image(gts: &[Mask]) -> CocoDataset {
        let mut ds = CocoDataset::new();
        ds.images.push(CocoImage {
            id: 1,
            file_name: "1.png".into(),
            width: gts[0].width(),
            height: gts[0].height(),
            background: None,
            object_ids: None,
            camera: None,
            split: None,
            negative_windows: Vec::new(),
            sha256: None,
        });
        for (i, m) in gts.iter().enumerate() {
            ds.annotations
                .push(CocoAnnotation::from_mask(i as u64 + 1, 1, m));
        }
        ds
    }

    fn det(m: &Mask, score: f64) -> CocoResult {
        CocoResult {
            image_id: 1,
            category_id: 1,
            segmentation: m.to_rle(),
            score,
        }
    }

    fn square(x: u32, y: u32, s: u32) -> Mask {
        Mask::from_fn(32, 32, |px, py| {
            (x..x + s).contains(&px) && (y..y + s).contains(&py)
        })
    }

    #[test]
    fn perfect_and_empty_detections() {
        let gts = [square(0, 0, 8), square(16, 16, 8)];
        let ds = one_image(&gts);
        let r = evaluate(&ds, &[det(&gts[0], 0.9), det(&gts[1], 0.8)]).unwrap();
        // Not exactly 1: pycocotools' precision is tp / (tp + fp + eps).
        for ap in [r.ap30, r.ap50, r.ap50_voc11, r.ap50_voc_all] {
            assert!(close(ap, 1.0), "{ap}");
        }
        let r = evaluate(&ds, &[]).unwrap();
        assert_eq!(
            (r.ap30, r.ap50_voc11, r.thresholds[0].recall),
            (0.0, 0.0, 0.0)
        );
        // No ground truth at all: pycocotools reports -1.
        let mut empty = ds.clone();
        empty.annotations.clear();
        let r = evaluate(&empty, &[det(&gts[0], 0.9)]).unwrap();
        assert_eq!(r.ap30, -1.0);
    }

    #[test]
    fn ranking_counts_finds_within_the_first_proposals_and_background() {
        // Three objects (8×8 squares); the proposals in score order: background (off every
        // object), object 0, a second find of object 0 (shifted), background touching
        // object 1 on 1/8 of it (under the 0.2 rule), then object 2.
        let gts = [square(0, 0, 8), square(16, 0, 8), square(0, 16, 8)];
        let ds = one_image(&gts);
        let touching = Mask::from_fn(32, 32, |x, y| (23..31).contains(&x) && (0..8).contains(&y));
        let dets = [
            det(&square(24, 24, 8), 0.9),
            det(&gts[0], 0.8),
            det(&square(1, 0, 8), 0.7),
            det(&touching, 0.6),
            det(&gts[2], 0.5),
        ];
        let r = ranking(&ds, &dets, 2).unwrap();
        assert_eq!((r.first, r.objects, r.first_proposals), (2, 3, 2));
        assert!(close(r.recall_any, 2.0 / 3.0), "{r:?}");
        assert!(close(r.recall_first, 1.0 / 3.0), "{r:?}");
        assert!(close(r.background_first, 0.5), "{r:?}");
        // The first 5 hold both finds and both background proposals; the duplicate is
        // neither. Input order does not matter: the proposals are ranked by score.
        let mut shuffled = dets.to_vec();
        shuffled.reverse();
        let r = ranking(&ds, &shuffled, 5).unwrap();
        assert!(close(r.recall_first, 2.0 / 3.0), "{r:?}");
        assert!(close(r.background_first, 2.0 / 5.0), "{r:?}");
        // More first proposals than an image has: all of them count, no more.
        assert_eq!(ranking(&ds, &dets, 100).unwrap().first_proposals, 5);
        assert!(matches!(
            ranking(&ds, &dets, 0),
            Err(EvalError::BadParams(_))
        ));
    }

    #[test]
    fn max_dets_truncates_per_image() {
        let gts = [square(0, 0, 8)];
        let ds = one_image(&gts);
        // The only true positive has the lowest score; with max_dets 2 it is dropped.
        let dets = [
            det(&square(20, 20, 4), 0.9),
            det(&square(20, 0, 4), 0.8),
            det(&gts[0], 0.1),
        ];
        let full = evaluate_with(&ds, &dets, &EvalParams::default()).unwrap();
        assert!(full.thresholds[0].ap > 0.3);
        let cut = evaluate_with(
            &ds,
            &dets,
            &EvalParams {
                iou_thrs: vec![0.5],
                max_dets: 2,
            },
        )
        .unwrap();
        assert_eq!(cut.thresholds[0].ap, 0.0);
        assert_eq!(cut.detections_evaluated, 2);
    }

    #[test]
    fn recall_at_precision_from_curve() {
        let gts = [square(0, 0, 8), square(16, 16, 8)];
        let ds = one_image(&gts);
        let r = evaluate(
            &ds,
            &[
                det(&gts[0], 0.9),
                det(&square(0, 20, 6), 0.8),
                det(&gts[1], 0.7),
            ],
        )
        .unwrap();
        let pr = &r.thresholds[1].pr;
        assert_eq!(pr.score, vec![0.9, 0.8, 0.7]);
        assert_eq!(pr.recall_at_precision(0.9), 0.5);
        assert_eq!(pr.recall_at_precision(0.6), 1.0);
        assert_eq!(pr.recall_at_precision(1.01), 0.0);
    }

    #[test]
    fn bad_input_is_an_error() {
        let gts = [square(0, 0, 8)];
        let ds = one_image(&gts);
        let mut d = det(&gts[0], 0.5);
        d.image_id = 9;
        assert!(matches!(
            evaluate(&ds, &[d]),
            Err(EvalError::UnknownImage { image_id: 9, .. })
        ));
        let d = det(&Mask::new(16, 16), 0.5);
        assert!(matches!(
            evaluate(&ds, &[d]),
            Err(EvalError::SizeMismatch { .. })
        ));
        let d = det(&gts[0], f64::NAN);
        assert!(matches!(
            evaluate(&ds, &[d]),
            Err(EvalError::BadScore { .. })
        ));
        let mut d = det(&gts[0], 0.5);
        d.segmentation.counts = "~~".into();
        assert!(matches!(evaluate(&ds, &[d]), Err(EvalError::Mask { .. })));
        let bad = EvalParams {
            iou_thrs: vec![1.5],
            max_dets: 100,
        };
        assert!(matches!(
            evaluate_with(&ds, &[], &bad),
            Err(EvalError::BadParams(_))
        ));
        // Detections of a category the dataset does not have are dropped, not errors.
        let mut d = det(&gts[0], 0.5);
        d.category_id = 7;
        assert_eq!(evaluate(&ds, &[d]).unwrap().detections, 0);
    }

    fn scene(seed: u64) -> (CocoDataset, Vec<CocoResult>) {
        // Squares on a 32x32 image; detections shifted copies with distinct scores.
        let mut s = seed | 1;
        let mut next = move |m: u64| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s % m
        };
        let gts: Vec<Mask> = (0..1 + next(4))
            .map(|_| square(next(24) as u32, next(24) as u32, 4 + next(5) as u32))
            .collect();
        let ds = one_image(&gts);
        let mut dets = Vec::new();
        for k in 0..next(8) {
            let g = &gts[next(gts.len() as u64) as usize];
            let (dx, dy) = (next(5) as i64 - 2, next(5) as i64 - 2);
            let mut m = Mask::new(32, 32);
            m.paste(g, dx, dy);
            dets.push(det(&m, 0.05 + k as f64 * 0.1 + next(1000) as f64 * 1e-6));
        }
        (ds, dets)
    }

    proptest::proptest! {
        #[test]
        fn prop_input_order_does_not_matter(seed in proptest::prelude::any::<u64>()) {
            let (ds, mut dets) = scene(seed);
            let a = evaluate(&ds, &dets).unwrap();
            dets.reverse();
            let b = evaluate(&ds, &dets).unwrap();
            let aps = |e: &EvalReport| e.thresholds.iter().map(|t| t.ap).collect::<Vec<_>>();
            proptest::prop_assert_eq!(aps(&a), aps(&b));
            for t in &a.thresholds {
                proptest::prop_assert!((0.0..=1.0).contains(&t.ap));
                // 11 x (1/11) may sum to 1 + 2e-16, as in Python.
                proptest::prop_assert!((0.0..=1.0 + 1e-12).contains(&t.ap_voc11));
                proptest::prop_assert!(t.precision101.windows(2).all(|w| w[0] >= w[1]));
            }
        }

        #[test]
        fn prop_trailing_false_positive_keeps_ap(seed in proptest::prelude::any::<u64>()) {
            let (ds, mut dets) = scene(seed);
            let a = evaluate(&ds, &dets).unwrap();
            // An empty mask overlaps nothing, so it is a false positive ranked last.
            dets.push(det(&Mask::new(32, 32), 0.0));
            let b = evaluate(&ds, &dets).unwrap();
            proptest::prop_assert_eq!(a.ap30, b.ap30);
            proptest::prop_assert_eq!(a.ap50, b.ap50);
            proptest::prop_assert_eq!(a.ap50_voc11, b.ap50_voc11);
        }
    }

    #[test]
    fn numpy_sum_matches_numpy() {
        // np.add.reduce(1.0 / np.arange(1, n + 1)) with numpy 2.4; for n = 300 a sequential
        // sum gives 6.282663880299502, so this checks the pairwise order, recursion included.
        for (n, want) in [
            (5, 2.283333333333333),
            (101, 5.1972785077386305),
            (300, 6.282663880299504),
        ] {
            let a: Vec<f64> = (1..=n).map(|i| 1.0 / i as f64).collect();
            assert_eq!(numpy_sum(&a), want, "n = {n}");
        }
        assert_eq!(numpy_sum(&[]), 0.0);
    }

    #[test]
    fn voc_formulas() {
        // One detection, correct: recall 1 at precision 1.
        assert!((ap_voc11(&[1.0], &[1.0]) - 1.0).abs() < 1e-15);
        assert_eq!(ap_voc_all(&[1.0], &[1.0]), 1.0);
        assert_eq!(ap_voc11(&[], &[]), 0.0);
        assert_eq!(ap_voc_all(&[], &[]), 0.0);
        // Recall 0.3 exactly does not reach the 11-point threshold 3 * 0.1 = 0.30000000000000004.
        assert!((ap_voc11(&[0.3], &[1.0]) - 3.0 / 11.0).abs() < 1e-15);
        let t = rec_thrs();
        assert_eq!((t[0], t[3], t[100]), (0.0, 3.0 * 0.01, 1.0));
    }
}
