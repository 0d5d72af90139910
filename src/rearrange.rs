//! `commonfate rearrange`: the paper's downstream task. Given only a picture of how the
//! table should look, put the objects there.
//!
//! Each episode the sim makes a scene (test objects on test backgrounds, never seen in
//! training) and a copy of it with 1–3 objects displaced, whose camera-0 image is the
//! target. The agent, seeing only images:
//! 1. segments the target image once and the current image before every interaction, into
//!    the first `--candidates` hypotheses of the segmenter;
//! 2. describes each segment: an RGB histogram (4×4×4 bins) of its pixels, its area and,
//!    from the learned model, the trunk's features pooled inside the mask
//!    (`POST /segment?embed=true`);
//! 3. keeps the segments that lie where the current and the target image differ (at least
//!    `--min-changed` of a segment's pixels differ by more than [`CHANGE_THRESHOLD`] in some
//!    channel): a segment on unchanged background, or on an object already in place, has
//!    nothing to do; of each image's changed segments, in the segmenter's order, one that
//!    overlaps an already kept one by an IoU above `--nms-iou` is dropped (a learned model
//!    proposes many overlapping windows on one object, whose parts and duplicates would
//!    otherwise be matched and moved as if they were objects), and the first
//!    `--max-segments` of the rest are kept, so the segments on the displaced objects are
//!    not crowded out by better-scored ones elsewhere;
//! 4. matches current to target segments with an optimal assignment (Kuhn–Munkres, from the
//!    `pathfinding` crate), pairs costlier than `--max-match-cost` left unmatched;
//! 5. of the matched pairs whose centroids are more than `--tolerance` px apart, moves the
//!    best-matched of the least-tried: pick at its centroid (the nearest mask pixel if the
//!    centroid is off the mask) with the jaws across its major axis — turned by ±45° or 90°
//!    on later tries of the same target, as a grasp that fails once fails again — and
//!    place at the target segment's centroid;
//!
//! until no matched pair is out of place or `--max-interactions` are spent. Success (from
//! the sim's ground truth) = every object's centre within `--tolerance` px of its target
//! centre in camera 0. Three segmenters: the learned model (a running server), an oracle
//! with the ground-truth masks, and the bottom-up proposals (no learning). Each episode also
//! records how many of its picks left the gripper empty and when the goal was first reached
//! (from the ground truth); both are for the report, the agent uses neither.
//!
//! `--ground-truth` replaces chosen stages of the agent with the sim's truth, to measure
//! which stage limits a segmenter: `grasp` (pick at the centroid of the true mask of the
//! object under the chosen segment, across its true major axis), `place` (place at the
//! true target centre of the object under the target segment) and `match` (pair current
//! and target segments by the object under each, and move a pair only while that object is
//! out of place), or only the second half of that, `in-place` (the agent's own pairing,
//! a pair moved only while the object under its current segment is out of place, whatever
//! the segments' centroids say). "The object under a segment" is the one whose true mask
//! has the highest IoU with it, at least [`GT_MIN_IOU`]. The segments themselves still come from the
//! segmenter: what no segment covers is still never moved.

use std::path::PathBuf;

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

use anyhow::Context;
use clap::{Args, ValueEnum};
use commonfate_model::bottom_up::{self, BottomUpOptions};
use commonfate_proto::mask::Mask;
use commonfate_proto::wire::SegmentQuery;
use commonfate_sim::{Split, World, WorldConfig};
use commonfate_worker::cli_work::GraspKind;
use commonfate_worker::client::{Client, ClientConfig, Segmentation};
use commonfate_worker::grasp::{GraspMode, Gripper, plan_grasp};
use commonfate_worker::policy::fold_half_turn;
use commonfate_worker::robot::{Calibration, Frame, rig_calibration};
use image::RgbImage;
use indicatif::{ProgressBar, ProgressStyle};
use pathfinding::matrix::Matrix;
use serde::Serialize;

/// Rearrange objects to match a target image (sim robot), for the learned model, an oracle
/// and the bottom-up proposals.
#[derive(Debug, Clone, Args)]
pub struct RearrangeArgs {
    /// Server serving the learned model (needed for the `learned` method).
    #[arg(long)]
    pub server: Option<String>,
    /// Worker token for the server.
    #[arg(long, env = "COMMONFATE_WORKER_TOKEN")]
    pub token: Option<String>,
    /// Episodes per method (the same scenes for every method).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Seed of the scenes and of the sim physics.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Methods, comma separated: learned, oracle, bottom-up.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "learned,oracle,bottom-up"
    )]
    pub methods: Vec<String>,
    /// Output directory (table, JSON, failure strips).
    #[arg(long, default_value = "commonfate-rearrange")]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
    /// Interactions allowed per episode (paper: 10).
    #[arg(long, default_value_t = 10)]
    pub max_interactions: u32,
    /// An object is in place within this many pixels of its target (paper: 15).
    #[arg(long, default_value_t = 15.0)]
    pub tolerance: f64,
    /// Segment pairs costlier than this (0..1) are not matched.
    #[arg(long, default_value_t = 0.5)]
    pub max_match_cost: f64,
    /// Hypotheses asked of the segmenter (learned or bottom-up) per image, in its score
    /// order; at most 100 (`POST /segment`'s limit).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub candidates: u32,
    /// Of an image's candidates on changed pixels (see --min-changed), the first this many
    /// are matched. With --min-changed 0 they are simply the first this many candidates.
    #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_segments: u32,
    /// Only segments with at least this share (0..1) of their pixels where the current and
    /// the target image differ are matched and moved; 0 matches every segment.
    #[arg(long, default_value_t = 0.3, value_parser = commonfate_model::train_cli::parse_fraction)]
    pub min_changed: f64,
    /// Of an image's segments on changed pixels, in the segmenter's order, one whose mask
    /// IoU with an already kept one exceeds this (0..1) is dropped before --max-segments
    /// are taken; 1 keeps overlapping segments.
    #[arg(long, default_value_t = 0.3, value_parser = commonfate_model::train_cli::parse_fraction)]
    pub nms_iou: f64,
    /// The learned segmenter's `windows` (`POST /segment`): top-scoring windows sent
    /// through the mask head; the server's default (150) when not given.
    #[arg(long)]
    pub windows: Option<u32>,
    /// The learned segmenter's `scales` (`POST /segment`), comma separated; the model's
    /// when not given.
    #[arg(long)]
    pub scales: Option<String>,
    /// The learned segmenter's `stability_weight` (`POST /segment`): how much a mask's
    /// stability counts in its rank; the server's default (0) when not given.
    #[arg(long)]
    pub stability_weight: Option<f64>,
    /// Stages taken from the sim's ground truth instead of the segments, comma separated
    /// (grasp, place, match, in-place: `match`'s test of which objects are out of place
    /// alone): an ablation showing which stage limits a segmenter. Not
    /// something a robot can do; the report names the stages used.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub ground_truth: Vec<Stage>,
    /// Where the jaws go on a segment: `planned` (near its centroid, where the jaws meet
    /// the fewest of the image's segments: the worker's `--grasp planned`) or `centroid`
    /// (at the centroid, closing across the major axis). A retry of the same target turns
    /// the jaws 45°, −45° and 90° from the first try's angle.
    #[arg(long, value_enum, default_value_t = GraspKind::Planned)]
    pub grasp: GraspKind,
}

/// A stage of the agent that `--ground-truth` can take from the sim's truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Grasp the true mask's centroid across its true major axis.
    Grasp,
    /// Place at the object's true target centre.
    Place,
    /// Pair segments by the object under them; move only objects out of place.
    Match,
    /// Keep the agent's pairing, but move a pair only while the object under its current
    /// segment is out of place (instead of the centroids' test).
    InPlace,
}

/// Smallest IoU between a segment and a true mask for `--ground-truth` to take that object
/// as the one under the segment.
pub const GT_MIN_IOU: f64 = 0.1;

/// A pixel differs between the current and the target image when some channel differs by
/// more than this (0..255; the sim's sensor noise has σ 2.5 per image).
pub const CHANGE_THRESHOLD: u8 = 30;

/// Per pixel (row-major): whether `a` and `b` differ by more than `threshold` in some
/// channel. The images must have the same size.
pub fn changed_pixels(a: &RgbImage, b: &RgbImage, threshold: u8) -> Vec<bool> {
    debug_assert_eq!(a.dimensions(), b.dimensions());
    a.pixels()
        .zip(b.pixels())
        .map(|(p, q)| (0..3).any(|k| p.0[k].abs_diff(q.0[k]) > threshold))
        .collect()
}

/// The share of `mask`'s pixels that are set in `changed` (0 for an empty mask).
pub fn changed_share(mask: &Mask, changed: &[bool]) -> f64 {
    let (mut on, mut hit) = (0usize, 0usize);
    for (&m, &c) in mask.data().iter().zip(changed) {
        if m != 0 {
            on += 1;
            hit += usize::from(c);
        }
    }
    if on == 0 { 0.0 } else { hit as f64 / on as f64 }
}

/// A segment and its description.
#[derive(Debug, Clone)]
pub struct Segment {
    /// Full-image mask.
    pub mask: Mask,
    /// The mask's bounds `[x0, y0, x1, y1]` (exclusive ends).
    pub bounds: [u32; 4],
    /// Centroid `[x, y]`, pixels.
    pub centroid: [f64; 2],
    /// Major-axis angle (radians, y down).
    pub angle: f64,
    /// RGB histogram (4×4×4 bins, sums to 1).
    pub hist: Vec<f32>,
    /// Pooled trunk features (learned model only), L2-normalised.
    pub embedding: Option<Vec<f32>>,
}

impl Segment {
    /// Describes `mask` in `img`.
    pub fn describe(img: &RgbImage, mask: Mask, embedding: Option<Vec<f32>>) -> Option<Segment> {
        let centroid = mask.centroid()?;
        let bounds = mask.bounds()?;
        let angle = mask.principal_angle().unwrap_or(0.0);
        let mut hist = vec![0f32; 64];
        let mut n = 0f32;
        for (p, &m) in img.pixels().zip(mask.data()) {
            if m != 0 {
                let [r, g, b] = p.0;
                hist[usize::from(r / 64) * 16 + usize::from(g / 64) * 4 + usize::from(b / 64)] +=
                    1.0;
                n += 1.0;
            }
        }
        if n == 0.0 {
            return None;
        }
        hist.iter_mut().for_each(|h| *h /= n);
        Some(Segment {
            mask,
            bounds,
            centroid,
            angle,
            hist,
            embedding,
        })
    }

    /// Matching cost in [0, 1]: the mean of histogram distance (1 − intersection), an area
    /// term (|log₂ area ratio| / 2, capped at 1) and, when both carry one, the embedding's
    /// cosine distance / 2.
    pub fn cost(&self, other: &Segment) -> f64 {
        let inter: f32 = self
            .hist
            .iter()
            .zip(&other.hist)
            .map(|(a, b)| a.min(*b))
            .sum();
        let mut terms = vec![1.0 - f64::from(inter)];
        let (a, b) = (
            self.mask.area().max(1) as f64,
            other.mask.area().max(1) as f64,
        );
        terms.push(((a / b).log2().abs() / 2.0).min(1.0));
        if let (Some(x), Some(y)) = (&self.embedding, &other.embedding) {
            let cos: f32 = x.iter().zip(y).map(|(p, q)| p * q).sum();
            terms.push(((1.0 - f64::from(cos)) / 2.0).clamp(0.0, 1.0));
        }
        terms.iter().sum::<f64>() / terms.len() as f64
    }
}

/// Optimal one-to-one matching of rows to columns of `cost`, minimising the total; pairs
/// costlier than `max_cost` are dropped. Returns `(row, column)` pairs sorted by cost.
pub fn match_segments(cost: &[Vec<f64>], max_cost: f64) -> Vec<(usize, usize)> {
    let rows = cost.len();
    let cols = cost.first().map_or(0, Vec::len);
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    // Square, with padding at the threshold: assigning to padding means "unmatched".
    let n = rows.max(cols);
    let scale = 1e6;
    let pad = (max_cost * scale).round() as i64;
    let m = Matrix::from_fn(n, n, |(r, c)| {
        if r < rows && c < cols {
            ((cost[r][c].min(max_cost * 2.0 + 1.0)) * scale).round() as i64
        } else {
            pad
        }
    });
    let (_, assign) = pathfinding::kuhn_munkres::kuhn_munkres_min(&m);
    let mut pairs: Vec<(usize, usize)> = assign
        .iter()
        .enumerate()
        .filter(|&(r, &c)| r < rows && c < cols && cost[r][c] <= max_cost)
        .map(|(r, &c)| (r, c))
        .collect();
    pairs.sort_by(|a, b| cost[a.0][a.1].total_cmp(&cost[b.0][b.1]));
    pairs
}

/// Whether every object of `target` lies within `tol` camera-0 pixels of its target centre
/// in `world` (a held or missing object is out of place). Returns (success, misplaced ids).
pub fn in_place(world: &World, target: &World, tol: f64) -> (bool, Vec<u32>) {
    let now = world.objects_arena();
    let mut misplaced = Vec::new();
    for t in target.objects_arena() {
        let ok = now.iter().find(|o| o.id == t.id).is_some_and(|o| {
            let a = world.arena_to_camera(0, [o.x, o.y]);
            let b = world.arena_to_camera(0, [t.x, t.y]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() <= tol
        });
        if !ok {
            misplaced.push(t.id);
        }
    }
    (misplaced.is_empty(), misplaced)
}

/// Turns camera-0 images into segments.
pub trait Segmenter {
    /// Segments `img`, an image of `world` (only the oracle looks at the world).
    fn segment(&mut self, img: &RgbImage, world: &World) -> anyhow::Result<Vec<Segment>>;
}

/// Ground-truth masks.
pub struct Oracle;

impl Segmenter for Oracle {
    fn segment(&mut self, img: &RgbImage, world: &World) -> anyhow::Result<Vec<Segment>> {
        Ok(world
            .ground_truth(0)
            .into_iter()
            .filter(|(_, m)| m.area() >= 100)
            .filter_map(|(_, m)| Segment::describe(img, m, None))
            .collect())
    }
}

/// The bottom-up baseline.
pub struct BottomUp(pub BottomUpOptions);

impl Segmenter for BottomUp {
    fn segment(&mut self, img: &RgbImage, _: &World) -> anyhow::Result<Vec<Segment>> {
        Ok(bottom_up::propose(img, &self.0)?
            .into_iter()
            .filter_map(|p| Segment::describe(img, p.mask, None))
            .collect())
    }
}

/// The learned model behind `POST /segment?embed=true`.
pub struct Learned(pub Client);

impl Segmenter for Learned {
    fn segment(&mut self, img: &RgbImage, _: &World) -> anyhow::Result<Vec<Segment>> {
        let frame = Frame::from_rgb(img);
        match self.0.segment(&frame.bytes)? {
            Segmentation::Hypotheses(r) => {
                let mut out = Vec::new();
                for h in r.hypotheses {
                    let mask = Mask::from_rle(&h.mask).context("a hypothesis mask")?;
                    if let Some(s) = Segment::describe(img, mask, h.embedding) {
                        out.push(s);
                    }
                }
                Ok(out)
            }
            Segmentation::NotReady => anyhow::bail!("the server has no active model"),
        }
    }
}

/// Episode knobs.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeConfig {
    /// Interaction cap.
    pub max_interactions: u32,
    /// In-place tolerance, pixels.
    pub tolerance: f64,
    /// Matching threshold.
    pub max_match_cost: f64,
    /// Share of a segment's pixels that must differ between the current and the target
    /// image for it to be matched (0: every segment).
    pub min_changed: f64,
    /// Of each image's segments that pass `min_changed`, one whose IoU with an earlier kept
    /// one exceeds this is dropped (1: none is).
    pub nms_iou: f64,
    /// Of each image's segments that pass `min_changed` and `nms_iou`, the first this many
    /// (in the segmenter's order) are matched.
    pub max_segments: usize,
    /// Stages taken from the ground truth (see [`Stage`]).
    pub ground_truth: GroundTruth,
    /// Where the jaws go on a segment (a grasp from the ground truth is never planned).
    pub grasp: GraspMode,
}

/// Which stages `run_episode` takes from the ground truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GroundTruth {
    /// See [`Stage::Grasp`].
    pub grasp: bool,
    /// See [`Stage::Place`].
    pub place: bool,
    /// See [`Stage::Match`].
    pub matching: bool,
    /// See [`Stage::InPlace`] (implied by `matching`).
    pub in_place: bool,
}

impl GroundTruth {
    /// The flags of `stages`.
    pub fn of(stages: &[Stage]) -> GroundTruth {
        GroundTruth {
            grasp: stages.contains(&Stage::Grasp),
            place: stages.contains(&Stage::Place),
            matching: stages.contains(&Stage::Match),
            in_place: stages.contains(&Stage::InPlace) || stages.contains(&Stage::Match),
        }
    }
}

/// The object under `mask` among `truth` (id and true mask): the highest IoU, if at least
/// [`GT_MIN_IOU`].
fn object_under<'a>(truth: &'a [(u32, Mask)], mask: &Mask) -> Option<&'a (u32, Mask)> {
    truth
        .iter()
        .map(|t| (t.1.iou(mask), t))
        .filter(|(iou, _)| *iou >= GT_MIN_IOU)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, t)| t)
}

/// The id of the object under `seg` among `truth` (see [`object_under`]).
fn object_id_under(truth: &[(u32, Mask)], seg: &Segment) -> Option<u32> {
    object_under(truth, &seg.mask).map(|o| o.0)
}

/// The indices of the segments to match, in `segs`' order: of those `live` accepts, each
/// one whose mask IoU with an already kept one exceeds `nms_iou` is dropped (greedy
/// suppression in the segmenter's score order), and at most `cap` are kept.
pub fn select_segments(
    segs: &[Segment],
    live: impl Fn(&Segment) -> bool,
    nms_iou: f64,
    cap: usize,
) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::new();
    for (i, s) in segs.iter().enumerate() {
        if kept.len() >= cap {
            break;
        }
        let overlaps = || kept.iter().any(|&k| overlap_exceeds(&segs[k], s, nms_iou));
        if live(s) && (nms_iou >= 1.0 || !overlaps()) {
            kept.push(i);
        }
    }
    kept
}

/// Whether the mask IoU of `a` and `b` exceeds `t`; segments whose bounds are disjoint are
/// not compared pixel by pixel.
fn overlap_exceeds(a: &Segment, b: &Segment, t: f64) -> bool {
    let (p, q) = (a.bounds, b.bounds);
    p[0] < q[2] && q[0] < p[2] && p[1] < q[3] && q[1] < p[3] && a.mask.iou(&b.mask) > t
}

/// How one episode went.
#[derive(Debug, Clone, Serialize)]
pub struct Episode {
    /// Episode index.
    pub index: usize,
    /// Objects displaced to make the target.
    pub displaced: usize,
    /// Interactions spent.
    pub interactions: u32,
    /// Every object within tolerance at the end (ground truth).
    pub success: bool,
    /// The first interaction after which every object was within tolerance (ground truth,
    /// not seen by the agent), if any. Below `interactions` on a success, moves were spent
    /// after the goal was reached; on a failure, the goal was reached and then undone.
    pub solved_at: Option<u32>,
    /// Picks after which the gripper held nothing: the jaws closed on background, or the
    /// grasp of an object failed.
    pub empty_picks: u32,
    /// Failure mode: `interaction-cap` (stopped by the cap), `not-moved` (the agent stopped
    /// believing it was done while a displaced object was never moved), `misplaced` (it
    /// stopped with a moved object still out of place), or `None` on success.
    pub failure: Option<String>,
}

/// Runs one episode in `world` towards `target`; returns it and the initial, final and
/// target images.
pub fn run_episode(
    seg: &mut dyn Segmenter,
    world: &mut World,
    target: &World,
    cfg: &EpisodeConfig,
) -> anyhow::Result<(Episode, [RgbImage; 3])> {
    let mut target_cam = clone_world(target);
    let target_img = target_cam.capture(0);
    let goals = seg.segment(&target_img, target)?;
    let gt = cfg.ground_truth;
    // The true masks of the target, for the ablations that use them only.
    let target_truth = if gt.place || gt.matching {
        target.ground_truth(0)
    } else {
        Vec::new()
    };
    let initial = world.objects_arena();
    let initial_img = world.capture(0);
    // With `match` from the ground truth: the objects under the goal segments (fixed for
    // the episode).
    let goal_obj: Vec<Option<u32>> = if gt.matching {
        goals
            .iter()
            .map(|s| object_id_under(&target_truth, s))
            .collect()
    } else {
        Vec::new()
    };
    let calibration = rig_calibration(1)?;
    let mut interactions = 0u32;
    let (mut solved_at, mut empty_picks) = (None, 0u32);
    // Moves tried per target segment: a grasp that left the object where it was is retried
    // at another jaw angle (the sim's grasps fail when the jaws land on material or the
    // object is wider than the opening that way).
    let mut attempts = vec![0u32; goals.len()];
    let capped = loop {
        let img = world.capture(0);
        let current = seg.segment(&img, world)?;
        // Indices of the current and goal segments where the two images differ.
        let changed = changed_pixels(&img, &target_img, CHANGE_THRESHOLD);
        let live = |s: &Segment| {
            cfg.min_changed <= 0.0 || changed_share(&s.mask, &changed) >= cfg.min_changed
        };
        let cur_idx = select_segments(&current, live, cfg.nms_iou, cfg.max_segments);
        let goal_idx = select_segments(&goals, live, cfg.nms_iou, cfg.max_segments);
        let truth = if gt.grasp || gt.in_place {
            world.ground_truth(0)
        } else {
            Vec::new()
        };
        // With `match` or `in-place` from the ground truth: the objects under the current
        // segments, and the ones out of place.
        let (cur_obj, misplaced) = if gt.in_place {
            (
                current.iter().map(|s| object_id_under(&truth, s)).collect(),
                in_place(world, target, cfg.tolerance).1,
            )
        } else {
            (Vec::new(), Vec::new())
        };
        let cost: Vec<Vec<f64>> = cur_idx
            .iter()
            .map(|&c| {
                goal_idx
                    .iter()
                    .map(|&g| {
                        if gt.matching {
                            let same = cur_obj[c].is_some() && cur_obj[c] == goal_obj[g];
                            if same { 0.0 } else { 1.0 }
                        } else {
                            current[c].cost(&goals[g])
                        }
                    })
                    .collect()
            })
            .collect();
        // Costs from the ground truth are 0 (the same object) or 1: any threshold between
        // keeps exactly the pairs of one object.
        let max_cost = if gt.matching { 0.5 } else { cfg.max_match_cost };
        let mut todo: Vec<(usize, usize)> = match_segments(&cost, max_cost)
            .into_iter()
            .map(|(c, g)| (cur_idx[c], goal_idx[g]))
            .filter(|&(c, g)| {
                let true_object = gt.in_place.then(|| cur_obj[c]);
                still_to_move(
                    true_object,
                    &misplaced,
                    current[c].centroid,
                    goals[g].centroid,
                    cfg.tolerance,
                )
            })
            .collect();
        // Best-matched first among the least-tried (the sort is stable).
        todo.sort_by_key(|&(_, g)| attempts[g]);
        let Some(&(c, g)) = todo.first() else {
            break false;
        };
        if interactions >= cfg.max_interactions {
            break true;
        }
        // The grasp: the segment's centroid and axis, or the true mask's under it.
        let true_grasp = gt
            .grasp
            .then(|| object_under(&truth, &current[c].mask))
            .flatten()
            .and_then(|(_, m)| {
                let centroid = m.centroid()?;
                Some((grasp_point(m, centroid), m.principal_angle().unwrap_or(0.0)))
            });
        let (from, axis) = true_grasp.unwrap_or_else(|| {
            let s = &current[c];
            (grasp_point(&s.mask, s.centroid), s.angle)
        });
        let planned = match (&cfg.grasp, true_grasp) {
            (GraspMode::Planned(gripper), None) => {
                planned_grasp(gripper, &calibration, &current, c, cfg, from, axis)?
            }
            _ => None,
        };
        let to = gt
            .place
            .then(|| object_under(&target_truth, &goals[g].mask))
            .flatten()
            .and_then(|(_, m)| m.centroid())
            .unwrap_or(goals[g].centroid);
        const OFFSETS: [f64; 4] = [0.0, FRAC_PI_4, -FRAC_PI_4, FRAC_PI_2];
        let offset = OFFSETS[attempts[g] as usize % OFFSETS.len()];
        attempts[g] += 1;
        // Pixels and image angles reach the arena through the robot's calibration, as the
        // worker's policy and planner map them.
        let (a, arena_angle) = match planned {
            Some((p, angle)) => (p, fold_half_turn(angle + offset)),
            None => (
                calibration.pixel_to_arena(0, from)?,
                calibration.angle_to_arena(0, from, fold_half_turn(axis + FRAC_PI_2 + offset))?,
            ),
        };
        world.pick(a[0], a[1], arena_angle);
        empty_picks += u32::from(world.holding().is_none());
        let p = calibration.pixel_to_arena(0, to)?;
        world.place(p[0], p[1]);
        interactions += 1;
        if solved_at.is_none() && in_place(world, target, cfg.tolerance).0 {
            solved_at = Some(interactions);
        }
    };
    let final_img = world.capture(0);
    let (success, misplaced) = in_place(world, target, cfg.tolerance);
    let failure = (!success).then(|| {
        if capped {
            "interaction-cap".to_string()
        } else {
            let now = world.objects_arena();
            let untouched = misplaced.iter().any(|id| {
                let a = initial.iter().find(|o| o.id == *id);
                let b = now.iter().find(|o| o.id == *id);
                matches!((a, b), (Some(a), Some(b)) if a.x == b.x && a.y == b.y)
            });
            if untouched { "not-moved" } else { "misplaced" }.to_string()
        }
    });
    Ok((
        Episode {
            index: 0,
            displaced: 0,
            interactions,
            success,
            solved_at,
            empty_picks,
            failure,
        },
        [initial_img, final_img, target_img],
    ))
}

/// Whether a matched pair is still to be moved. The agent's test: its current and target
/// segments' centroids lie more than `tol` px apart. With the in-place test from the ground
/// truth, `true_object` is `Some(object under the current segment)`, and the pair is moved
/// exactly when that is an object among `misplaced` (a segment on no object never is).
fn still_to_move(
    true_object: Option<Option<u32>>,
    misplaced: &[u32],
    current: [f64; 2],
    goal: [f64; 2],
    tol: f64,
) -> bool {
    match true_object {
        Some(id) => id.is_some_and(|id| misplaced.contains(&id)),
        None => dist(current, goal) > tol,
    }
}

/// The planned grasp on segment `c` of `current` (arena point and closing angle): the jaws
/// kept off the image's segments that the agent would match (the first
/// `cfg.max_segments` after suppression at `cfg.nms_iou`, on changed pixels or not), the
/// search starting at `from` with the jaws across the segment's major axis `axis`. Retries
/// turn this plan (see `run_episode`): the plan is the same for the same image, and a grasp
/// that failed once fails again.
fn planned_grasp(
    gripper: &Gripper,
    calibration: &Calibration,
    current: &[Segment],
    c: usize,
    cfg: &EpisodeConfig,
    from: [f64; 2],
    axis: f64,
) -> anyhow::Result<Option<([f64; 2], f64)>> {
    let mut shown = select_segments(current, |_| true, cfg.nms_iou, cfg.max_segments);
    let chosen = match shown.iter().position(|&i| i == c) {
        Some(k) => k,
        None => {
            // Suppressed among all the segments: what suppressed it is another view of the
            // same object, not a neighbour to keep the jaws off.
            shown.retain(|&i| !overlap_exceeds(&current[i], &current[c], cfg.nms_iou));
            shown.push(c);
            shown.len() - 1
        }
    };
    let masks: Vec<Mask> = shown.iter().map(|&i| current[i].mask.clone()).collect();
    let closing = fold_half_turn(axis + FRAC_PI_2);
    Ok(plan_grasp(
        gripper,
        calibration,
        0,
        &masks,
        chosen,
        from,
        closing,
    )?)
}

/// Where to grasp a mask whose centroid is `centroid`: there, or the mask pixel nearest to
/// it when the centroid falls outside the mask (a crescent, an L).
fn grasp_point(mask: &Mask, centroid: [f64; 2]) -> [f64; 2] {
    let [cx, cy] = centroid;
    let w = mask.width();
    if mask.get((cx as u32).min(w - 1), (cy as u32).min(mask.height() - 1)) {
        return centroid;
    }
    mask.data()
        .iter()
        .enumerate()
        .filter(|(_, v)| **v != 0)
        .map(|(i, _)| {
            let (x, y) = ((i as u32 % w) as f64 + 0.5, (i as u32 / w) as f64 + 0.5);
            [x, y]
        })
        .min_by(|a, b| dist(*a, centroid).total_cmp(&dist(*b, centroid)))
        .unwrap_or(centroid)
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn clone_world(w: &World) -> World {
    w.clone()
}

/// The sim world of episode `i`: test objects and backgrounds, no resets or background
/// changes, and its target with 1–3 objects displaced. Returns (world, target, displaced).
pub fn episode_worlds(seed: u64, i: usize) -> (World, World, usize) {
    let config = WorldConfig {
        objects: Split::Test,
        backgrounds: Split::Test,
        reset_interval: 0,
        background_interval: 0,
        lighting_change_rate: 0.0,
        ..WorldConfig::default()
    };
    let world = World::new(config, seed * 100_003 + i as u64);
    let mut target = world.clone();
    let n = 1 + (seed as usize + i) % 3;
    // At least 40 arena px (≈ 3 tolerances in camera 0) from where each object was.
    let moved = target.displace_random(n, 40.0);
    (world, target, moved.len())
}

/// Method results.
#[derive(Debug, Clone, Serialize)]
pub struct MethodResult {
    /// Method name.
    pub method: String,
    /// Episodes.
    pub episodes: Vec<Episode>,
    /// Success rate.
    pub success_rate: f64,
    /// Mean interactions per episode.
    pub mean_interactions: f64,
    /// Share of all picks after which the gripper held nothing.
    pub empty_pick_share: f64,
    /// Stages taken from the ground truth (`--ground-truth`); empty for the agent itself.
    pub ground_truth: Vec<Stage>,
    /// Where the jaws went on a segment: `planned` or `centroid` (`--grasp`); with the
    /// `grasp` stage in `ground_truth`, only where no true mask lies under the segment.
    pub grasp: String,
}

fn strip(images: &[RgbImage; 3]) -> RgbImage {
    let (w, h) = images[0].dimensions();
    let gap = 6;
    let mut out = RgbImage::from_pixel(3 * w + 2 * gap, h, image::Rgb([255, 255, 255]));
    for (k, img) in images.iter().enumerate() {
        image::imageops::replace(&mut out, img, i64::from(k as u32 * (w + gap)), 0);
    }
    out
}

/// Runs `commonfate rearrange`.
pub fn run(args: RearrangeArgs) -> anyhow::Result<()> {
    if args.episodes == 0 {
        anyhow::bail!("--episodes must be positive");
    }
    for m in &args.methods {
        if !["learned", "oracle", "bottom-up"].contains(&m.as_str()) {
            anyhow::bail!("unknown method {m:?} (learned, oracle, bottom-up)");
        }
    }
    if args.methods.iter().any(|m| m == "learned") && args.server.is_none() {
        anyhow::bail!("the learned method needs --server URL (a server with an active model)");
    }
    // The learned segmenter's query, checked before anything is written or segmented.
    let query = SegmentQuery {
        max: args.candidates,
        embed: true,
        windows: args.windows,
        scales: args.scales.clone(),
        stability_weight: args.stability_weight,
        ..SegmentQuery::default()
    };
    query
        .validate()
        .map_err(|e| anyhow::anyhow!("the learned segmenter's query: {e}"))?;
    crate::demo::prepare_out(&args.out, args.force)?;
    let cfg = EpisodeConfig {
        max_interactions: args.max_interactions,
        tolerance: args.tolerance,
        max_match_cost: args.max_match_cost,
        min_changed: args.min_changed,
        nms_iou: args.nms_iou,
        max_segments: args.max_segments as usize,
        ground_truth: GroundTruth::of(&args.ground_truth),
        grasp: crate::harness::grasp_mode(args.grasp, &WorldConfig::default()),
    };
    let bar = ProgressBar::new((args.episodes * args.methods.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("rearrange {bar:30} {pos}/{len} [{elapsed_precise}] {msg}")
            .context("progress template")?,
    );
    let mut results = Vec::new();
    for method in &args.methods {
        let mut seg: Box<dyn Segmenter> = match method.as_str() {
            "learned" => {
                let mut cc =
                    ClientConfig::new(args.server.clone().unwrap_or_default(), args.token.clone());
                cc.segment = query.clone();
                let client = Client::new(cc);
                Box::new(Learned(client))
            }
            "oracle" => Box::new(Oracle),
            _ => Box::new(BottomUp(BottomUpOptions {
                max: args.candidates as usize,
                ..BottomUpOptions::default()
            })),
        };
        let mut episodes = Vec::new();
        let mut saved_modes: Vec<String> = Vec::new();
        for i in 0..args.episodes {
            bar.set_message(format!("{method}: episode {i}"));
            let (mut world, target, displaced) = episode_worlds(args.seed, i);
            let (mut ep, images) = run_episode(seg.as_mut(), &mut world, &target, &cfg)
                .with_context(|| format!("{method}, episode {i}"))?;
            ep.index = i;
            ep.displaced = displaced;
            if let Some(mode) = &ep.failure
                && !saved_modes.contains(mode)
            {
                let path = args.out.join(format!("failure-{method}-{mode}.png"));
                strip(&images)
                    .save(&path)
                    .with_context(|| format!("writing {}", path.display()))?;
                saved_modes.push(mode.clone());
            }
            episodes.push(ep);
            bar.inc(1);
        }
        let n = episodes.len() as f64;
        results.push(MethodResult {
            method: method.clone(),
            success_rate: episodes.iter().filter(|e| e.success).count() as f64 / n,
            mean_interactions: episodes
                .iter()
                .map(|e| f64::from(e.interactions))
                .sum::<f64>()
                / n,
            empty_pick_share: {
                let picks: u32 = episodes.iter().map(|e| e.interactions).sum();
                let empty: u32 = episodes.iter().map(|e| e.empty_picks).sum();
                if picks == 0 {
                    0.0
                } else {
                    f64::from(empty) / f64::from(picks)
                }
            },
            episodes,
            ground_truth: args.ground_truth.clone(),
            grasp: args.grasp.name().to_string(),
        });
    }
    bar.finish_and_clear();
    let md = markdown(&args, &results);
    std::fs::write(args.out.join("rearrange.md"), &md)?;
    std::fs::write(
        args.out.join("rearrange.json"),
        serde_json::to_vec_pretty(&results)?,
    )?;
    println!("{md}");
    Ok(())
}

fn markdown(args: &RearrangeArgs, results: &[MethodResult]) -> String {
    let ablation = if args.ground_truth.is_empty() {
        String::new()
    } else {
        let stages: Vec<String> = args
            .ground_truth
            .iter()
            .filter_map(|st| Some(st.to_possible_value()?.get_name().to_string()))
            .collect();
        format!(
            "; ablation: {} from the sim's ground truth",
            stages.join(", ")
        )
    };
    let mut s = format!(
        "Rearrangement, {} episodes (seed {}), success = every object within {} px, at most {} interactions, the {} grasp{}, of {} candidates per image the first {} with at least {} of their pixels changed and no IoU above {} with a better-ranked one matched{}\n\n\
         | segmentation | success rate | mean interactions | empty picks | failures (cap / not moved / misplaced) |\n|---|---|---|---|---|\n",
        args.episodes,
        args.seed,
        args.tolerance,
        args.max_interactions,
        args.grasp.name(),
        if args.ground_truth.contains(&Stage::Grasp) {
            " (the true mask's centroid where a true mask lies under the segment)"
        } else {
            ""
        },
        args.candidates,
        args.max_segments,
        args.min_changed,
        args.nms_iou,
        ablation
    );
    for r in results {
        let count = |m: &str| {
            r.episodes
                .iter()
                .filter(|e| e.failure.as_deref() == Some(m))
                .count()
        };
        s += &format!(
            "| {} | {:.0}% | {:.1} | {:.0}% | {} / {} / {} |\n",
            r.method,
            100.0 * r.success_rate,
            r.mean_interactions,
            100.0 * r.empty_pick_share,
            count("interaction-cap"),
            count("not-moved"),
            count("misplaced")
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CLI's caps (10 interactions, 15 px, overlaps above IoU 0.3 suppressed, 15
    /// segments) with the given matching threshold and change filter.
    fn config(max_match_cost: f64, min_changed: f64) -> EpisodeConfig {
        EpisodeConfig {
            max_interactions: 10,
            tolerance: 15.0,
            max_match_cost,
            min_changed,
            nms_iou: 0.3,
            max_segments: 15,
            ground_truth: GroundTruth::default(),
            grasp: GraspMode::Centroid,
        }
    }

    #[test]
    fn matching_finds_the_optimal_assignment_and_drops_costly_pairs() {
        // Greedy would take (0, 0) at 0.1 and then be forced into (1, 1) at 0.9; the optimum
        // is (0, 1) + (1, 0) = 0.4. Row 2 matches nothing below the threshold.
        let cost = vec![
            vec![0.1, 0.2, 0.9],
            vec![0.2, 0.9, 0.9],
            vec![0.95, 0.95, 0.95],
        ];
        let mut pairs = match_segments(&cost, 0.5);
        pairs.sort();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
        // Rectangular both ways.
        assert_eq!(match_segments(&[vec![0.3, 0.1]], 0.5), vec![(0, 1)]);
        let mut p = match_segments(&[vec![0.3], vec![0.1]], 0.5);
        p.sort();
        assert_eq!(p, vec![(1, 0)]);
        assert!(match_segments(&[], 0.5).is_empty());
    }

    #[test]
    fn overlapping_segments_are_suppressed_in_score_order_before_the_cap() {
        let img = RgbImage::from_pixel(100, 100, image::Rgb([90, 120, 150]));
        let square = |x0: u32, y0: u32, w: u32| {
            let m = Mask::from_fn(100, 100, |x, y| {
                (x0..x0 + w).contains(&x) && (y0..y0 + 20).contains(&y)
            });
            Segment::describe(&img, m, None).unwrap()
        };
        let segs = [
            square(0, 0, 20),   // 0: the best-scored
            square(2, 0, 20),   // 1: IoU 18/22 with 0
            square(50, 0, 20),  // 2: disjoint from every other
            square(15, 0, 20),  // 3: IoU 5/35 with 0, 7/33 with 1
            square(60, 78, 20), // 4: not live
            square(60, 80, 20), // 5: IoU 18/22 with 4, which was not kept
            square(51, 0, 20),  // 6: IoU 19/21 with 2
        ];
        let live = |s: &Segment| s.bounds[1] != 78;
        assert_eq!(select_segments(&segs, live, 0.3, 15), vec![0, 2, 3, 5]);
        // 1 and 6 overlap a kept segment by more than 0.5 too; at 0.1, 3 goes as well.
        assert_eq!(select_segments(&segs, live, 0.5, 15), vec![0, 2, 3, 5]);
        assert_eq!(select_segments(&segs, live, 0.1, 15), vec![0, 2, 5]);
        // Suppression off: every live segment, in order.
        assert_eq!(
            select_segments(&segs, live, 1.0, 15),
            vec![0, 1, 2, 3, 5, 6]
        );
        // The cap counts kept segments only: a dropped one takes no place.
        assert_eq!(select_segments(&segs, live, 0.3, 2), vec![0, 2]);
        assert_eq!(select_segments(&segs, live, 1.0, 2), vec![0, 1]);
        assert!(select_segments(&segs, |_| false, 0.3, 15).is_empty());
    }

    #[test]
    fn in_place_uses_the_15_px_rule() {
        let (world, target, displaced) = episode_worlds(3, 0);
        assert!(displaced >= 1);
        // The target is not reached by doing nothing...
        let (ok, misplaced) = in_place(&world, &target, 15.0);
        assert!(!ok);
        assert_eq!(misplaced.len(), displaced);
        // ... and a world is in place with respect to itself, and to a copy whose objects
        // sit 10 px (in camera 0) away but not 20 px away.
        assert!(in_place(&target, &target, 15.0).0);
        let t = target.objects_arena()[0];
        let px = target.arena_to_camera(0, [t.x, t.y]);
        for (shift, expect) in [(10.0, true), (20.0, false)] {
            let p = target.camera_to_arena(0, [px[0] + shift, px[1]]);
            let mut moved = target.clone();
            moved.set_pose(t.id, p[0], p[1]).unwrap();
            assert_eq!(in_place(&moved, &target, 15.0).0, expect, "shift {shift}");
        }
    }

    /// Sees one square segment: on the first image (the target) at x = 200, on every later
    /// one at x = 40, so it is always out of place and the agent never finishes.
    struct Stuck {
        calls: usize,
    }

    impl Segmenter for Stuck {
        fn segment(&mut self, img: &RgbImage, _: &World) -> anyhow::Result<Vec<Segment>> {
            let x = if self.calls == 0 { 200 } else { 40 };
            self.calls += 1;
            let m = Mask::from_fn(img.width(), img.height(), |px, py| {
                (x..x + 20).contains(&px) && (40..60).contains(&py)
            });
            Ok(Segment::describe(img, m, None).into_iter().collect())
        }
    }

    #[test]
    fn episodes_stop_at_the_interaction_cap() {
        let (mut world, target, _) = episode_worlds(7, 1);
        // No object lies within the jaws' reach of the square (they open 84 arena px, about
        // as many camera-0 px): every pick closes on nothing.
        let img = world.capture(0);
        let reach = Mask::from_fn(img.width(), img.height(), |x, y| x < 150 && y < 150);
        assert!(
            world
                .ground_truth(0)
                .iter()
                .all(|(_, m)| m.intersection(&reach) == 0)
        );
        // With the change filter off the square is matched wherever it lies.
        let cfg = config(1.0, 0.0);
        let mut seg = Stuck { calls: 0 };
        let (ep, images) = run_episode(&mut seg, &mut world, &target, &cfg).unwrap();
        assert_eq!(ep.interactions, 10);
        assert_eq!(world.interactions(), 10);
        assert_eq!(ep.empty_picks, 10);
        assert_eq!(ep.solved_at, None);
        // The target, then one look before each of the 10 moves and the one that hit the cap.
        assert_eq!(seg.calls, 12);
        assert!(!ep.success);
        assert_eq!(ep.failure.as_deref(), Some("interaction-cap"));
        assert_eq!(images[0].dimensions(), images[2].dimensions());
    }

    #[test]
    fn changed_share_counts_the_mask_pixels_that_differ() {
        let a = RgbImage::from_pixel(10, 10, image::Rgb([100, 100, 100]));
        let mut b = a.clone();
        // Columns 0..5 differ by 40 in green, column 5 by the threshold exactly (not a change).
        for y in 0..10 {
            for x in 0..5 {
                b.put_pixel(x, y, image::Rgb([100, 140, 100]));
            }
            b.put_pixel(5, y, image::Rgb([100 + CHANGE_THRESHOLD, 100, 100]));
        }
        let changed = changed_pixels(&a, &b, CHANGE_THRESHOLD);
        assert_eq!(changed.iter().filter(|&&c| c).count(), 50);
        let left = Mask::from_fn(10, 10, |x, _| x < 2);
        let half = Mask::from_fn(10, 10, |x, _| (3..7).contains(&x));
        assert_eq!(changed_share(&left, &changed), 1.0);
        assert_eq!(changed_share(&half, &changed), 0.5);
        assert_eq!(
            changed_share(&Mask::from_fn(10, 10, |_, _| false), &changed),
            0.0
        );
    }

    #[test]
    fn segments_on_unchanged_background_are_not_moved() {
        // The stuck square sits where the current and target images agree: with the change
        // filter on, the agent has nothing to do and stops at once.
        let (mut world, target, _) = episode_worlds(5, 1);
        let img = world.capture(0);
        let square = Mask::from_fn(img.width(), img.height(), |x, y| {
            (40..60).contains(&x) && (40..60).contains(&y)
        });
        let changed = changed_pixels(&img, &clone_world(&target).capture(0), CHANGE_THRESHOLD);
        assert!(changed_share(&square, &changed) < 0.3);
        let cfg = config(1.0, 0.3);
        let mut seg = Stuck { calls: 0 };
        let (ep, _) = run_episode(&mut seg, &mut world, &target, &cfg).unwrap();
        assert_eq!(ep.interactions, 0);
        assert_eq!(world.interactions(), 0);
        assert_eq!(ep.failure.as_deref(), Some("not-moved"));
    }

    /// The oracle's masks behind `decoys` better-ranked squares on the unchanged top-left
    /// corner of the image.
    struct Crowded {
        decoys: u32,
    }

    impl Segmenter for Crowded {
        fn segment(&mut self, img: &RgbImage, world: &World) -> anyhow::Result<Vec<Segment>> {
            let mut out: Vec<Segment> = (0..self.decoys)
                .filter_map(|k| {
                    let x0 = 2 * k;
                    let m = Mask::from_fn(img.width(), img.height(), |x, y| {
                        (x0..x0 + 12).contains(&x) && y < 12
                    });
                    Segment::describe(img, m, None)
                })
                .collect();
            out.extend(Oracle.segment(img, world)?);
            Ok(out)
        }
    }

    #[test]
    fn the_segment_cap_applies_to_the_changed_segments_only() {
        // 20 decoys on unchanged pixels rank above the real objects. Capped at 15 before the
        // change filter the agent would see only decoys; capped after it, it sees the objects.
        let cfg = config(0.5, 0.3);
        let mut solved = None;
        for i in 0..6 {
            let (mut world, target, _) = episode_worlds(11, i);
            let img = world.capture(0);
            let corner = Mask::from_fn(img.width(), img.height(), |x, y| x < 50 && y < 12);
            let changed = changed_pixels(&img, &clone_world(&target).capture(0), CHANGE_THRESHOLD);
            assert_eq!(changed_share(&corner, &changed), 0.0, "episode {i}");
            let (plain, _) = run_episode(&mut Oracle, &mut world.clone(), &target, &cfg).unwrap();
            if !plain.success {
                continue;
            }
            let (crowded, _) =
                run_episode(&mut Crowded { decoys: 20 }, &mut world, &target, &cfg).unwrap();
            solved = Some((plain.interactions, crowded.interactions, crowded.success));
            break;
        }
        let (plain, crowded, success) = solved.expect("the oracle solves one of 6 episodes");
        assert!(success);
        assert_eq!(plain, crowded);
    }

    #[test]
    fn the_oracle_solves_an_easy_episode() {
        // With ground-truth masks the agent reaches the target in most episodes; check a
        // few and that no episode spends more than the cap.
        let cfg = config(0.5, 0.3);
        let mut wins = 0;
        for i in 0..4 {
            let (mut world, target, displaced) = episode_worlds(11, i);
            let (ep, _) = run_episode(&mut Oracle, &mut world, &target, &cfg).unwrap();
            assert!(ep.interactions <= 10);
            assert!(ep.interactions as usize >= usize::from(ep.success) * displaced.min(1));
            assert!(ep.empty_picks <= ep.interactions);
            if ep.success {
                // Reached at some move, by a grasp that held.
                assert!(
                    ep.solved_at
                        .is_some_and(|k| (1..=ep.interactions).contains(&k))
                );
                assert!(ep.empty_picks < ep.interactions);
            }
            wins += usize::from(ep.success);
        }
        assert!(wins >= 2, "the oracle solved {wins}/4");
    }

    /// The left half (pixels left of the centroid) of every mask of the oracle: segments whose
    /// centroids, axes and areas are all off, as a weak segmenter's partial masks are.
    struct HalfOracle;

    impl Segmenter for HalfOracle {
        fn segment(&mut self, img: &RgbImage, world: &World) -> anyhow::Result<Vec<Segment>> {
            Ok(Oracle
                .segment(img, world)?
                .into_iter()
                .filter_map(
                    |Segment {
                         mask: m, centroid, ..
                     }| {
                        let cx = centroid[0];
                        let half = Mask::from_fn(m.width(), m.height(), |x, y| {
                            m.get(x, y) && f64::from(x) + 0.5 < cx
                        });
                        Segment::describe(img, half, None)
                    },
                )
                .collect())
        }
    }

    #[test]
    fn a_planned_grasp_keeps_the_jaws_off_a_neighbouring_segment() {
        let cal = rig_calibration(1).unwrap();
        let (cx, cy) = (cal.arena_width / 2.0, cal.arena_height / 2.0);
        // A bar 20 × 60 arena units, long along y, and a block right of it where the jaws
        // of a grasp across the bar's axis come down.
        let bar = |p: [f64; 2]| (p[0] - cx).abs() < 10.0 && (p[1] - cy).abs() < 30.0;
        let block = |p: [f64; 2]| (p[0] - cx - 45.0).abs() < 12.0 && (p[1] - cy).abs() < 30.0;
        let img = RgbImage::new(commonfate_sim::IMAGE_W, commonfate_sim::IMAGE_H);
        let segment = |inside: &dyn Fn([f64; 2]) -> bool| {
            let m = Mask::from_fn(img.width(), img.height(), |x, y| {
                let p = [f64::from(x) + 0.5, f64::from(y) + 0.5];
                inside(cal.pixel_to_arena(0, p).unwrap())
            });
            Segment::describe(&img, m, None).unwrap()
        };
        // The block first, and again (suppressed): the chosen bar, segment 2, is the second
        // mask the planner sees.
        let segs = vec![segment(&block), segment(&block), segment(&bar)];
        let gripper = Gripper::default();
        let on_material = |p: [f64; 2], angle: f64| {
            let (d, e) = ([angle.cos(), angle.sin()], [-angle.sin(), angle.cos()]);
            let mut hits = 0;
            for side in [-1.0, 1.0] {
                for s in [36.0, 42.0, 48.0] {
                    for t in [-7.0, 0.0, 7.0] {
                        let q = [
                            p[0] + side * s * d[0] + t * e[0],
                            p[1] + side * s * d[1] + t * e[1],
                        ];
                        hits += usize::from(bar(q) || block(q));
                    }
                }
            }
            hits
        };
        let (from, axis) = (segs[2].centroid, segs[2].angle);
        let centroid = cal.pixel_to_arena(0, from).unwrap();
        let across = cal
            .angle_to_arena(0, from, fold_half_turn(axis + FRAC_PI_2))
            .unwrap();
        assert!(
            on_material(centroid, across) > 0,
            "the centroid grasp's jaw lands on the block"
        );
        let (p, angle) = planned_grasp(&gripper, &cal, &segs, 2, &config(0.5, 0.3), from, axis)
            .unwrap()
            .expect("a plan on a non-empty mask");
        assert_eq!(on_material(p, angle), 0, "planned at {p:?}, {angle}");
        // Still on the bar: its point lies within the bar's extent.
        assert!(
            (p[0] - cx).abs() < 10.0 && (p[1] - cy).abs() < 30.0,
            "{p:?}"
        );
    }

    #[test]
    fn the_object_under_a_segment_is_the_best_overlap_above_the_floor() {
        let square =
            |x0: u32, w: u32| Mask::from_fn(100, 40, |x, y| (x0..x0 + w).contains(&x) && y < 20);
        let truth = vec![(7, square(0, 20)), (9, square(30, 20))];
        // IoU 0.5 with object 9, 0 with object 7.
        assert_eq!(object_under(&truth, &square(40, 10)).map(|o| o.0), Some(9));
        // Overlaps both, object 7 more (IoU 15/35 against 5/45).
        assert_eq!(object_under(&truth, &square(5, 30)).map(|o| o.0), Some(7));
        // IoU 2/38 ≈ 0.05 with object 9, below GT_MIN_IOU: nothing is under it.
        assert_eq!(object_under(&truth, &square(48, 20)).map(|o| o.0), None);
        assert_eq!(object_under(&truth, &square(70, 20)).map(|o| o.0), None);
    }

    #[test]
    fn the_in_place_test_from_the_truth_ignores_the_centroids() {
        let (near, far) = (([10.0, 10.0], [12.0, 10.0]), ([10.0, 10.0], [90.0, 10.0]));
        // The agent's test: centroids more than 15 px apart.
        assert!(!still_to_move(None, &[], near.0, near.1, 15.0));
        assert!(still_to_move(None, &[], far.0, far.1, 15.0));
        // From the truth: an out-of-place object is moved however close the centroids, an
        // object in place or a segment on no object never is, however far.
        assert!(still_to_move(Some(Some(7)), &[7], near.0, near.1, 15.0));
        assert!(!still_to_move(Some(Some(7)), &[3], far.0, far.1, 15.0));
        assert!(!still_to_move(Some(None), &[3, 7], far.0, far.1, 15.0));
    }

    #[test]
    fn in_place_from_the_truth_is_part_of_match_and_solves_easy_episodes() {
        assert!(GroundTruth::of(&[Stage::Match]).in_place);
        let only = GroundTruth::of(&[Stage::InPlace]);
        assert!(only.in_place && !only.matching && !only.grasp && !only.place);
        // With whole masks the truth's in-place test agrees with the agent's: the oracle
        // solves as many episodes as without it, and stops once they are solved.
        let mut cfg = config(0.5, 0.3);
        cfg.ground_truth = only;
        let plain = config(0.5, 0.3);
        let (mut solved, mut solved_plain) = (0, 0);
        for i in 0..3 {
            let (mut world, target, _) = episode_worlds(5, i);
            let (ep, _) = run_episode(&mut Oracle, &mut world, &target, &cfg).unwrap();
            if ep.success {
                solved += 1;
                assert_eq!(ep.solved_at, Some(ep.interactions), "episode {i} went on");
            }
            let (mut world, target, _) = episode_worlds(5, i);
            solved_plain += usize::from(
                run_episode(&mut Oracle, &mut world, &target, &plain)
                    .unwrap()
                    .0
                    .success,
            );
        }
        assert!(
            solved >= 2,
            "the oracle solved {solved}/3 with in-place from the truth"
        );
        assert!(
            solved >= solved_plain,
            "{solved}/3 against {solved_plain}/3 without"
        );
    }

    /// Whole true masks on its first image (the target), left halves after that: the
    /// current segments' centroids lie a quarter of an object's width off the target
    /// segments', in place or not.
    struct WholeThenHalf(bool);

    impl Segmenter for WholeThenHalf {
        fn segment(&mut self, img: &RgbImage, world: &World) -> anyhow::Result<Vec<Segment>> {
            if std::mem::replace(&mut self.0, true) {
                HalfOracle.segment(img, world)
            } else {
                Oracle.segment(img, world)
            }
        }
    }

    #[test]
    fn with_the_truths_in_place_test_an_episode_stops_when_it_is_solved() {
        // Off-centre current segments keep the agent's centroid test saying "move" after the
        // goal is reached; the truth's test stops exactly there.
        let mut truth = config(0.5, 0.3);
        truth.ground_truth = GroundTruth::of(&[Stage::InPlace]);
        let plain = config(0.5, 0.3);
        let (mut went_on, mut solved) = (0, 0);
        for i in 0..6 {
            let (mut world, target, _) = episode_worlds(11, i);
            let (ep, _) =
                run_episode(&mut WholeThenHalf(false), &mut world, &target, &plain).unwrap();
            went_on += usize::from(ep.solved_at.is_some_and(|k| k < ep.interactions));
            let (mut world, target, _) = episode_worlds(11, i);
            let (ep, _) =
                run_episode(&mut WholeThenHalf(false), &mut world, &target, &truth).unwrap();
            if let Some(k) = ep.solved_at {
                solved += 1;
                assert_eq!(
                    k, ep.interactions,
                    "episode {i} went on after it was solved"
                );
                assert!(ep.success, "episode {i} was solved and then undone");
            }
        }
        assert!(
            went_on > 0,
            "the agent's own test never went on after a solved goal"
        );
        assert!(
            solved > 0,
            "no episode was solved with the truth's in-place test"
        );
    }

    #[test]
    fn ground_truth_stages_make_partial_masks_act_like_true_ones() {
        // Half masks put the grasp and the place point a quarter of an object's width off,
        // and their areas and colours differ from the whole objects' less than their
        // positions do. With every stage from the ground truth they do what the oracle does.
        let mut all = config(0.5, 0.3);
        all.ground_truth = GroundTruth::of(&[Stage::Grasp, Stage::Place, Stage::Match]);
        let plain = config(0.5, 0.3);
        let (mut with, mut without) = (0, 0);
        for i in 0..4 {
            let (mut world, target, _) = episode_worlds(11, i);
            let (ep, _) = run_episode(&mut HalfOracle, &mut world, &target, &all).unwrap();
            assert!(ep.interactions <= 10);
            with += usize::from(ep.success);
            let (mut world, target, _) = episode_worlds(11, i);
            let (ep, _) = run_episode(&mut HalfOracle, &mut world, &target, &plain).unwrap();
            without += usize::from(ep.success);
        }
        assert!(
            with >= 2,
            "with the ground truth the half masks solved {with}/4"
        );
        assert!(
            with > without,
            "{with}/4 with the ground truth, {without}/4 without"
        );
    }
}
