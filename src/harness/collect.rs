//! The fast collection path: interactions at the paper's scale on 2 cores.
//!
//! The same pieces as a deployment — the sim robot ([`SimRobot`]), the worker's policy
//! ([`policy::plan`]), the proposal engine behind `POST /segment`, the server's labeler
//! ([`label_camera`]) and its background-window rule ([`background_windows`]) — called in
//! process: no HTTP, no PNG encoding, no spool, no store. Each collector thread owns one
//! robot and one engine (one tract thread); `workers` of them run at once.
//!
//! What comes out is training data ([`TrainImage`]s: every positive with its one mask, every
//! failed pick as a background crop) plus what the sim knows and the labeler does not:
//! per camera the label yield and the masks' IoU against the true mask of the object that
//! moved, how often a background window really lies on an object, and for every positive
//! image the objects it holds that no label names (the "unlabelled objects" of the paper's
//! setup), so the share of random negatives that land on one can be measured.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Context;
use commonfate_model::data::{DataInfo, Dataset, Instance, SourceInfo, TrainImage};
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::RuntimeOptions;
use commonfate_proto::coco::BackgroundWindow;
use commonfate_proto::mask::Mask;
use commonfate_proto::wire::{CameraMeta, InteractionMeta};
use commonfate_server::label::negatives::{background_windows, view_scales};
use commonfate_server::label::{
    ExampleKind, GRIPPER_HOLDING_TAG, LabelConfig, Outcome, Reason, gripper_holding, label_camera,
};
use commonfate_sim::WorldConfig;
use commonfate_worker::daemon::clamp_px;
use commonfate_worker::policy::{self, PickSource, PolicyConfig};
use commonfate_worker::robot::{Robot, SimRobot};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::sample::{Sample, lock};

/// How to collect.
#[derive(Debug, Clone)]
pub struct CollectOptions {
    /// Collector threads (one sim robot and one engine each).
    pub workers: usize,
    /// Cameras per robot (1..=4).
    pub cameras: usize,
    /// The automatic reset before every `reset_every`-th interaction (paper: 25; 0 = never).
    pub reset_every: u32,
    /// Hypotheses the policy chooses among (the worker asks `POST /segment?max=10`).
    pub max_hypotheses: usize,
    /// Scales the policy's segmentation scans (`None`: the model's own).
    pub scales: Option<Vec<f64>>,
    /// Windows scored by the mask head per image.
    pub windows: usize,
    /// The labeler.
    pub label: LabelConfig,
    /// The simulated world.
    pub world: WorldConfig,
    /// A failed pick on a hypothesis scored at least this gives no background window
    /// (`None`: every failed pick gives one, as the server's labeler does).
    pub negative_max_score: Option<f64>,
    /// Where the robots' jaws go on a chosen hypothesis (default: the paper's centroid
    /// grasp).
    pub grasp: commonfate_worker::grasp::GraspMode,
}

impl Default for CollectOptions {
    fn default() -> Self {
        CollectOptions {
            workers: 2,
            cameras: 4,
            reset_every: 25,
            max_hypotheses: 10,
            scales: None,
            windows: 150,
            label: LabelConfig::default(),
            world: WorldConfig::default(),
            negative_max_score: None,
            grasp: Default::default(),
        }
    }
}

/// One camera's tally against the sim's truth.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CameraStats {
    /// Interactions in which the sim carried an object (grasped) — what a pick label should
    /// find.
    pub carried: u64,
    /// Positive pick labels.
    pub pick_positive: u64,
    /// Positive pick labels in interactions where an object was carried.
    pub pick_positive_carried: u64,
    /// Positive place labels.
    pub place_positive: u64,
    /// Sum of the positive pick masks' IoU with the true mask of the carried object.
    pub pick_iou_sum: f64,
    /// Positive pick masks with a true mask to compare to.
    pub pick_iou_n: u64,
    /// Positive picks of a push (the sim's `nudged`: the gripper stayed empty), which the
    /// labeler marks `not_held` when it trusts the gripper.
    pub pushed: u64,
    /// Sum of their masks' IoU with the true mask of the object the sim pushed.
    pub pushed_iou_sum: f64,
    /// Pushed picks with a true mask to compare to.
    pub pushed_iou_n: u64,
    /// Background windows written.
    pub backgrounds: u64,
    /// Background windows whose centre lies on an object (a wrong negative).
    pub backgrounds_on_object: u64,
    /// Windows of every interaction with no positive example, before the rule that drops
    /// a pick that touched something (a change too small to be an object).
    pub candidates: u64,
    /// Of those, on an object.
    pub candidates_on_object: u64,
    /// Failed-pick windows not kept because the hypothesis' score was at least
    /// `negative_max_score`.
    #[serde(default)]
    pub confident_dropped: u64,
    /// Of those, on an object.
    #[serde(default)]
    pub confident_dropped_on_object: u64,
}

impl CameraStats {
    /// Adds `o`'s counts to these.
    pub fn add(&mut self, o: &CameraStats) {
        self.carried += o.carried;
        self.pick_positive += o.pick_positive;
        self.pick_positive_carried += o.pick_positive_carried;
        self.place_positive += o.place_positive;
        self.pick_iou_sum += o.pick_iou_sum;
        self.pick_iou_n += o.pick_iou_n;
        self.pushed += o.pushed;
        self.pushed_iou_sum += o.pushed_iou_sum;
        self.pushed_iou_n += o.pushed_iou_n;
        self.backgrounds += o.backgrounds;
        self.backgrounds_on_object += o.backgrounds_on_object;
        self.candidates += o.candidates;
        self.candidates_on_object += o.candidates_on_object;
        self.confident_dropped += o.confident_dropped;
        self.confident_dropped_on_object += o.confident_dropped_on_object;
    }
}

/// What the sim did in a set of picks (the sim's `sim_outcome` and `sim_quality` tags).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct PickModes {
    /// The jaws closed on nothing.
    pub nothing: u64,
    /// A missed grasp that left the object in place with a grasp quality of 0 (to three
    /// decimals, or not reported): a jaw came down on material (the object itself at that
    /// angle, or a neighbour), the material was too thin to hold, or the jaws sat where they
    /// give no hold (far off its centre, too little contact, too wide for the opening).
    #[serde(alias = "blocked")]
    pub no_hold: u64,
    /// A missed grasp that left the object in place although its quality was above 0 (the
    /// sim's random miss, more likely the worse the grasp).
    pub slipped: u64,
    /// A missed grasp that nudged the object.
    pub nudged: u64,
    /// An object was lifted (alone or with a neighbour).
    pub grasped: u64,
    /// Why the missed picks (no hold, slipped and nudged) lifted nothing, where the sim
    /// said (its `sim_miss` tag).
    pub causes: MissCauses,
}

/// Why missed picks lifted nothing, as the sim's `sim_miss` tag says (its `MissCause`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct MissCauses {
    /// A jaw came down on the object between the jaws: it does not fit the opening there.
    pub too_wide: u64,
    /// A jaw came down on a neighbour of the object between the jaws.
    pub jaw_on_neighbour: u64,
    /// Nothing between the jaws; a jaw came down on an object beside them.
    pub jaw_beside: u64,
    /// The material between the jaws was thinner than the closed gap.
    pub too_thin: u64,
    /// The jaws closed where they give no hold (grasp quality 0).
    pub no_grip: u64,
    /// A grasp with some quality slipped.
    pub slipped: u64,
}

impl MissCauses {
    /// The counts in the order of [`commonfate_sim::physics::MissCause::ALL`].
    pub fn counts(&self) -> [u64; 6] {
        [
            self.too_wide,
            self.jaw_on_neighbour,
            self.jaw_beside,
            self.too_thin,
            self.no_grip,
            self.slipped,
        ]
    }

    fn count_mut(&mut self, c: commonfate_sim::physics::MissCause) -> &mut u64 {
        use commonfate_sim::physics::MissCause as C;
        match c {
            C::TooWide => &mut self.too_wide,
            C::JawOnNeighbour => &mut self.jaw_on_neighbour,
            C::JawBeside => &mut self.jaw_beside,
            C::TooThin => &mut self.too_thin,
            C::NoGrip => &mut self.no_grip,
            C::Slipped => &mut self.slipped,
        }
    }

    fn add(&mut self, o: &MissCauses) {
        for (c, n) in commonfate_sim::physics::MissCause::ALL
            .into_iter()
            .zip(o.counts())
        {
            *self.count_mut(c) += n;
        }
    }

    /// All misses with a cause.
    pub fn total(&self) -> u64 {
        self.counts().iter().sum()
    }
}

impl PickModes {
    /// Counts one pick by the sim's tags on its feedback.
    pub fn count(&mut self, tags: &std::collections::BTreeMap<String, String>) {
        let quality = tags
            .get("sim_quality")
            .and_then(|q| q.parse::<f64>().ok())
            .unwrap_or(0.0);
        match tags.get("sim_outcome").map(String::as_str) {
            Some("nothing") => self.nothing += 1,
            Some("missed") if quality > 0.0 => self.slipped += 1,
            Some("missed") => self.no_hold += 1,
            Some("nudged") => self.nudged += 1,
            Some("grasped" | "grasped_with_neighbour") => self.grasped += 1,
            _ => {}
        }
        if let Some(c) = tags
            .get("sim_miss")
            .and_then(|n| commonfate_sim::physics::MissCause::from_name(n))
        {
            *self.causes.count_mut(c) += 1;
        }
    }

    fn add(&mut self, o: &PickModes) {
        self.nothing += o.nothing;
        self.no_hold += o.no_hold;
        self.slipped += o.slipped;
        self.nudged += o.nudged;
        self.grasped += o.grasped;
        self.causes.add(&o.causes);
    }

    /// All picks counted.
    pub fn total(&self) -> u64 {
        self.nothing + self.no_hold + self.slipped + self.nudged + self.grasped
    }
}

/// Bins of the acted-on hypothesis' score (tenths of [0, 1]).
pub const SCORE_BINS: usize = 10;

/// The failed picks on a hypothesis that give a background window by the labeler's rule,
/// on the camera that was segmented, by the hypothesis' score.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScoreBin {
    /// Windows the labeler gave (kept or, by `negative_max_score`, dropped).
    pub windows: u64,
    /// Of them, on an object (the sim knows).
    pub on_object: u64,
}

/// The score bin of `score`.
pub fn score_bin(score: f64) -> usize {
    ((score.clamp(0.0, 1.0) * SCORE_BINS as f64) as usize).min(SCORE_BINS - 1)
}

/// A collection's statistics.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CollectStats {
    /// Interactions done.
    pub interactions: u64,
    /// Interactions on a hypothesis (the rest explored at random).
    pub on_hypothesis: u64,
    /// Interactions in which the sim carried an object.
    pub carried: u64,
    /// Per camera.
    pub cameras: Vec<CameraStats>,
    /// What the sim did in the picks on a hypothesis.
    #[serde(default)]
    pub hypothesis_picks: PickModes,
    /// What the sim did in the exploratory picks.
    #[serde(default)]
    pub explore_picks: PickModes,
    /// The failed-pick windows of the labeler's rule on the segmented camera by the
    /// acted-on hypothesis' score ([`SCORE_BINS`] bins; empty before any), before
    /// `negative_max_score` drops the confident ones.
    #[serde(default)]
    pub failed_by_score: Vec<ScoreBin>,
    /// Wall seconds.
    pub seconds: f64,
    /// Seconds the collector threads spent segmenting (summed over threads).
    pub segment_seconds: f64,
    /// Seconds spent labelling (summed over threads).
    pub label_seconds: f64,
    /// Seconds spent rendering the cameras' frames (summed over threads).
    pub capture_seconds: f64,
    /// Seconds spent on the sim's truth for the statistics (summed over threads).
    pub truth_seconds: f64,
    /// Seconds spent in the robot's motions, resets and scene upkeep (summed over threads).
    pub robot_seconds: f64,
}

impl CollectStats {
    /// Interactions per second of wall time.
    pub fn rate(&self) -> f64 {
        self.interactions as f64 / self.seconds.max(1e-9)
    }

    /// Share of interactions whose pick was labelled positive on camera 0 (what the
    /// robots' pick success is taken to be, as in the demo).
    pub fn pick_success(&self) -> f64 {
        self.cameras.first().map_or(0.0, |c| {
            c.pick_positive as f64 / self.interactions.max(1) as f64
        })
    }

    /// The cameras' counts summed.
    pub fn all_cameras(&self) -> CameraStats {
        let mut t = CameraStats::default();
        for c in &self.cameras {
            t.add(c);
        }
        t
    }

    fn add(&mut self, o: &CollectStats) {
        self.interactions += o.interactions;
        self.on_hypothesis += o.on_hypothesis;
        self.carried += o.carried;
        self.segment_seconds += o.segment_seconds;
        self.label_seconds += o.label_seconds;
        self.capture_seconds += o.capture_seconds;
        self.truth_seconds += o.truth_seconds;
        self.robot_seconds += o.robot_seconds;
        self.hypothesis_picks.add(&o.hypothesis_picks);
        self.explore_picks.add(&o.explore_picks);
        if self.failed_by_score.len() < o.failed_by_score.len() {
            self.failed_by_score
                .resize(o.failed_by_score.len(), ScoreBin::default());
        }
        for (a, b) in self.failed_by_score.iter_mut().zip(&o.failed_by_score) {
            a.windows += b.windows;
            a.on_object += b.on_object;
        }
        if self.cameras.len() < o.cameras.len() {
            self.cameras.resize(o.cameras.len(), CameraStats::default());
        }
        for (a, b) in self.cameras.iter_mut().zip(&o.cameras) {
            a.add(b);
        }
    }
}

/// One positive example with the objects its image holds that its label does not name.
#[derive(Debug, Clone)]
pub struct Positive {
    /// The image with its one labelled object.
    pub image: TrainImage,
    /// The true instances of the other objects in the image (measurement only).
    pub unlabelled: Vec<Instance>,
}

/// The examples a run keeps: a uniform sample of at most `positives_cap` of every positive
/// and of at most `background_cap` of every background window its collections produced
/// ([`Sample`], shared by the collector threads). Memory stays at the caps however many
/// interactions the run collects; one pool carries over from stage to stage.
#[derive(Debug)]
pub struct Pool {
    positives: Mutex<Sample<Arc<Positive>>>,
    backgrounds: Mutex<Sample<Arc<TrainImage>>>,
}

impl Pool {
    /// An empty pool.
    pub fn new(positives_cap: usize, background_cap: usize) -> Self {
        Pool {
            positives: Mutex::new(Sample::new(positives_cap)),
            backgrounds: Mutex::new(Sample::new(background_cap)),
        }
    }

    /// The kept positives, in the order of their sampling keys (the same for the same seeds).
    pub fn positives(&self) -> Vec<Arc<Positive>> {
        lock(&self.positives).items().into_iter().cloned().collect()
    }

    /// The kept background windows, the same way.
    pub fn backgrounds(&self) -> Vec<Arc<TrainImage>> {
        lock(&self.backgrounds)
            .items()
            .into_iter()
            .cloned()
            .collect()
    }

    /// Positives and background windows kept.
    pub fn sizes(&self) -> (usize, usize) {
        (lock(&self.positives).len(), lock(&self.backgrounds).len())
    }

    /// Positives and background windows offered so far (kept or not).
    pub fn seen(&self) -> (u64, u64) {
        (lock(&self.positives).seen(), lock(&self.backgrounds).seen())
    }

    /// Calls `f` with the two samples (a checkpoint reads them, [`super::pool_file`]).
    pub fn with_samples<R>(
        &self,
        f: impl FnOnce(&Sample<Arc<Positive>>, &Sample<Arc<TrainImage>>) -> R,
    ) -> R {
        let (p, b) = (lock(&self.positives), lock(&self.backgrounds));
        f(&p, &b)
    }

    /// The pool of two samples (a checkpoint's, restored).
    pub fn from_samples(
        positives: Sample<Arc<Positive>>,
        backgrounds: Sample<Arc<TrainImage>>,
    ) -> Self {
        Pool {
            positives: Mutex::new(positives),
            backgrounds: Mutex::new(backgrounds),
        }
    }
}

/// A training set over pooled examples that shares their images instead of copying them:
/// the positives' images first, then the background windows.
pub struct PoolSet {
    name: String,
    positives: Vec<Arc<Positive>>,
    backgrounds: Vec<Arc<TrainImage>>,
}

impl PoolSet {
    /// The set of `positives` and `backgrounds` (e.g. a [`Pool`]'s), named `name` in
    /// `train.json`.
    pub fn new(
        name: impl Into<String>,
        positives: Vec<Arc<Positive>>,
        backgrounds: Vec<Arc<TrainImage>>,
    ) -> Self {
        PoolSet {
            name: name.into(),
            positives,
            backgrounds,
        }
    }
}

impl Dataset for PoolSet {
    fn len(&self) -> usize {
        self.positives.len() + self.backgrounds.len()
    }

    fn image(&self, i: usize) -> &TrainImage {
        match i.checked_sub(self.positives.len()) {
            None => &self.positives[i].image,
            Some(j) => &self.backgrounds[j],
        }
    }

    fn info(&self) -> DataInfo {
        let images = || {
            self.positives
                .iter()
                .map(|p| &p.image)
                .chain(self.backgrounds.iter().map(|b| &**b))
        };
        DataInfo {
            sources: vec![SourceInfo::Memory {
                name: self.name.clone(),
                images: self.len(),
            }],
            images: self.len(),
            objects: images().map(|i| i.objects.len()).sum(),
            negatives: images().map(|i| i.negatives.len()).sum(),
        }
    }
}

/// `n` interactions by `opts.workers` sim robots acting on `model`'s hypotheses (`None`:
/// every pick explores at random); their positives and background windows are offered to
/// `pool`. `seed` fixes the worlds, the policies and the sampling keys, so the pool keeps
/// the same examples however the threads interleave; `progress` is called with the number
/// done so far.
pub fn collect(
    model: Option<&Path>,
    n: u64,
    seed: u64,
    opts: &CollectOptions,
    pool: &Pool,
    progress: &(dyn Fn(u64) + Sync),
) -> anyhow::Result<CollectStats> {
    if opts.workers == 0 {
        anyhow::bail!("at least one collector thread is needed");
    }
    let started = Instant::now();
    let done = AtomicU64::new(0);
    let results: Vec<anyhow::Result<CollectStats>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..opts.workers)
            .map(|k| {
                let share =
                    n / opts.workers as u64 + u64::from((k as u64) < n % opts.workers as u64);
                let done = &done;
                s.spawn(move || {
                    collect_one(
                        model,
                        share,
                        seed.wrapping_mul(1000).wrapping_add(k as u64),
                        k,
                        opts,
                        pool,
                        &|| progress(done.fetch_add(1, Ordering::Relaxed) + 1),
                    )
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a collector thread panicked")))
            })
            .collect()
    });
    let mut stats = CollectStats::default();
    for r in results {
        stats.add(&r?);
    }
    stats.seconds = started.elapsed().as_secs_f64();
    Ok(stats)
}

fn iou(a: &Mask, b: &Mask) -> f64 {
    a.iou(b)
}

fn collect_one(
    model: Option<&Path>,
    n: u64,
    seed: u64,
    k: usize,
    opts: &CollectOptions,
    pool: &Pool,
    tick: &dyn Fn(),
) -> anyhow::Result<CollectStats> {
    let engine = model
        .map(|m| {
            ProposalEngine::load(m, &RuntimeOptions { threads: 1 })
                .with_context(|| format!("loading {}", m.display()))
        })
        .transpose()?;
    let version = model
        .and_then(|m| m.file_name())
        .map_or("none".to_string(), |f| f.to_string_lossy().into_owned());
    let mut robot = SimRobot::new(format!("fast-{k}"), opts.world.clone(), seed, opts.cameras)?;
    let cal = robot.calibration().clone();
    let policy_cfg = PolicyConfig {
        grasp: opts.grasp,
        ..PolicyConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_c011);
    let seg_opts = ProposalOptions {
        max: opts.max_hypotheses,
        scales: opts.scales.clone(),
        windows: opts.windows,
        ..ProposalOptions::default()
    };
    let mut stats = CollectStats {
        cameras: vec![CameraStats::default(); opts.cameras],
        ..CollectStats::default()
    };
    // The sampling keys of this thread's offers to the pool.
    let mut keep_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_a4b1_e000);
    let mut since_reset = 0u32;
    for i in 0..n {
        let t = Instant::now();
        if opts.reset_every > 0 && since_reset >= opts.reset_every {
            robot.reset()?;
            since_reset = 0;
        }
        robot.prepare()?;
        stats.robot_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let before: Vec<_> = (0..opts.cameras)
            .map(|c| robot.capture_rgb(c))
            .collect::<Result<_, _>>()?;
        stats.capture_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let truth_before: Vec<_> = (0..opts.cameras)
            .map(|c| robot.world().ground_truth(c))
            .collect();
        stats.truth_seconds += t.elapsed().as_secs_f64();
        let hyps = match &engine {
            Some(e) => {
                let t = Instant::now();
                let set = e.propose(&before[policy_cfg.primary_camera], &seg_opts)?;
                stats.segment_seconds += t.elapsed().as_secs_f64();
                Some(commonfate_server::http::segment::hypotheses(&set))
            }
            None => None,
        };
        let plan = policy::plan(
            &policy_cfg,
            &cal,
            hyps.as_deref().map(|h| (version.as_str(), h)),
            &mut rng,
        )?;
        let t = Instant::now();
        let feedback = robot.pick(plan.pick_arena, plan.gripper_angle_arena)?;
        let t_pick = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let lifted: Vec<_> = (0..opts.cameras)
            .map(|c| robot.capture_rgb(c))
            .collect::<Result<_, _>>()?;
        let t_lifted = t.elapsed().as_secs_f64();
        let t = Instant::now();
        robot.place(plan.place_arena)?;
        stats.robot_seconds += t_pick + t.elapsed().as_secs_f64();
        let t = Instant::now();
        let after: Vec<_> = (0..opts.cameras)
            .map(|c| robot.capture_rgb(c))
            .collect::<Result<_, _>>()?;
        stats.capture_seconds += t_lifted + t.elapsed().as_secs_f64();
        since_reset += 1;
        let carried_id: Option<u32> = match feedback.tags.get("sim_outcome").map(String::as_str) {
            Some("grasped" | "grasped_with_neighbour") => {
                feedback.tags.get("sim_object").and_then(|o| o.parse().ok())
            }
            _ => None,
        };
        let pushed_id: Option<u32> = match feedback.tags.get("sim_outcome").map(String::as_str) {
            Some("nudged") => feedback.tags.get("sim_object").and_then(|o| o.parse().ok()),
            _ => None,
        };
        stats.interactions += 1;
        stats.carried += u64::from(carried_id.is_some());
        let (model_version, hypothesis) = match plan.source {
            PickSource::Hypothesis {
                model_version,
                hypothesis,
            } => {
                stats.on_hypothesis += 1;
                stats.hypothesis_picks.count(&feedback.tags);
                (Some(model_version), Some(hypothesis))
            }
            PickSource::Explore => {
                stats.explore_picks.count(&feedback.tags);
                (None, None)
            }
        };
        let mut cameras = Vec::with_capacity(opts.cameras);
        for (c, img) in before.iter().enumerate() {
            let (w, h) = img.dimensions();
            cameras.push(CameraMeta {
                camera: c as u32,
                pick_px: clamp_px(cal.arena_to_pixel(c, plan.pick_arena)?, w, h),
                place_px: clamp_px(cal.arena_to_pixel(c, plan.place_arena)?, w, h),
            });
        }
        let t = Instant::now();
        let meta = InteractionMeta {
            idempotency_key: format!("fast-{k}-{i:07}"),
            robot_id: format!("fast-{k}"),
            model_version,
            hypothesis,
            cameras,
            gripper_angle_rad: plan.gripper_angle_px,
            started_at_ms: 0,
            finished_at_ms: 0,
            // What the worker reports of the pick (the labeler reads the gripper feedback).
            tags: feedback
                .holding
                .map(|h| (GRIPPER_HOLDING_TAG.to_string(), h.to_string()))
                .into_iter()
                .collect(),
        };
        // Labelled as the server labels an upload (per-camera rule and gripper included).
        let scales = view_scales(&meta);
        let holding = gripper_holding(&meta.tags);
        let mut facts = Vec::with_capacity(2 * opts.cameras);
        let mut examples = Vec::with_capacity(opts.cameras);
        for (c, cm) in meta.cameras.iter().enumerate() {
            let cfg = opts
                .label
                .for_view(scales.get(&cm.camera).copied().flatten().unwrap_or(1.0));
            let ex = label_camera(
                &before[c],
                &lifted[c],
                &after[c],
                cm.pick_px,
                cm.place_px,
                holding,
                &cfg,
            );
            facts.extend(ex.iter().map(|e| (e.kind, e.outcome, e.reason)));
            examples.push(ex);
        }
        // What the windows would be without the "touched" rule, for the statistics.
        let untouched: Vec<_> = facts
            .iter()
            .map(|&(k, o, r)| {
                (
                    k,
                    o,
                    if r == Reason::TooSmall {
                        Reason::NoChange
                    } else {
                        r
                    },
                )
            })
            .collect();
        let all_windows = background_windows(&meta, &untouched);
        let windows = background_windows(&meta, &facts);
        // A failed pick on a confident hypothesis can be a missed grasp on an object rather
        // than background: with `negative_max_score` its windows are not kept.
        let confident = match (&meta.hypothesis, opts.negative_max_score) {
            (Some(h), Some(t)) => h.score >= t,
            _ => false,
        };
        stats.label_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let truth_after: Vec<_> = if examples.iter().any(|ex| ex[1].outcome == Outcome::Positive) {
            (0..opts.cameras)
                .map(|c| robot.world().ground_truth(c))
                .collect()
        } else {
            Vec::new()
        };
        stats.truth_seconds += t.elapsed().as_secs_f64();
        for (c, ex) in examples.into_iter().enumerate() {
            let st = &mut stats.cameras[c];
            st.carried += u64::from(carried_id.is_some());
            for e in ex {
                // A positive pick of a push, whether or not the labeler marks it `not_held`.
                if e.kind == ExampleKind::Pick
                    && e.outcome == Outcome::Positive
                    && pushed_id.is_some()
                {
                    st.pushed += 1;
                    if let Some(id) = pushed_id
                        && let Some((_, m)) = truth_before[c].iter().find(|(o, _)| *o == id)
                    {
                        st.pushed_iou_sum += iou(&e.mask, m);
                        st.pushed_iou_n += 1;
                    }
                }
                if e.outcome != Outcome::Positive {
                    continue;
                }
                let (w, h) = before[c].dimensions();
                let mask = e.mask;
                anyhow::ensure!(
                    (mask.width(), mask.height()) == (w, h),
                    "labeler mask has the image size"
                );
                let (img, truth) = match e.kind {
                    ExampleKind::Pick => {
                        st.pick_positive += 1;
                        if carried_id.is_some() {
                            st.pick_positive_carried += 1;
                        }
                        (&before[c], &truth_before[c])
                    }
                    ExampleKind::Place => {
                        st.place_positive += 1;
                        (&after[c], &truth_after[c])
                    }
                };
                if e.kind == ExampleKind::Pick
                    && let Some(id) = carried_id
                    && let Some((_, m)) = truth.iter().find(|(o, _)| *o == id)
                {
                    st.pick_iou_sum += iou(&mask, m);
                    st.pick_iou_n += 1;
                }
                // Built only when the pool keeps it (building copies the image).
                let make = || {
                    // The object the label found: the true mask it overlaps most.
                    let named = truth
                        .iter()
                        .map(|(id, m)| (*id, iou(&mask, m)))
                        .max_by(|a, b| a.1.total_cmp(&b.1))
                        .filter(|b| b.1 > 0.0)
                        .map(|b| b.0);
                    let unlabelled = truth
                        .iter()
                        .filter(|(id, _)| Some(*id) != named)
                        .filter_map(|(_, m)| Instance::from_mask(m))
                        .collect();
                    let image = TrainImage::new(
                        format!("fast-{k}-{i:07}-c{c}-{}", e.kind.as_str()),
                        img.clone(),
                        std::slice::from_ref(&mask),
                    );
                    Arc::new(Positive {
                        image: if e.reason == Reason::NotHeld {
                            image.score_only()
                        } else {
                            image
                        },
                        unlabelled,
                    })
                };
                Sample::offer_shared(&pool.positives, keep_rng.random(), make);
            }
            let on_object = |w: &BackgroundWindow| {
                let (x, y) = (w.center[0].floor() as i64, w.center[1].floor() as i64);
                truth_before[c].iter().any(|(_, m)| {
                    x >= 0
                        && y >= 0
                        && (x as u32) < m.width()
                        && (y as u32) < m.height()
                        && m.get(x as u32, y as u32)
                })
            };
            if let Some(w) = all_windows.get(&(c as u32)) {
                st.candidates += 1;
                st.candidates_on_object += u64::from(on_object(w));
            }
            if let Some(w) = windows.get(&(c as u32)) {
                let wrong = on_object(w);
                if confident {
                    st.confident_dropped += 1;
                    st.confident_dropped_on_object += u64::from(wrong);
                } else {
                    st.backgrounds += 1;
                    st.backgrounds_on_object += u64::from(wrong);
                }
                if let Some(h) = &meta.hypothesis
                    && h.camera.unwrap_or(0) == c as u32
                {
                    if stats.failed_by_score.is_empty() {
                        stats.failed_by_score = vec![ScoreBin::default(); SCORE_BINS];
                    }
                    let b = &mut stats.failed_by_score[score_bin(h.score)];
                    b.windows += 1;
                    b.on_object += u64::from(wrong);
                }
                // The key is drawn either way, so that the option changes no other offer's key.
                let key = keep_rng.random();
                if confident {
                    continue;
                }
                Sample::offer_shared(&pool.backgrounds, key, || {
                    Arc::new(TrainImage::background(
                        format!("fast-{k}-{i:07}-c{c}-background"),
                        &before[c],
                        *w,
                        64.0,
                    ))
                });
            }
        }
        tick();
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::{CollectOptions, Pool, PoolSet, collect};
    use commonfate_model::data::Dataset;

    /// Two runs with the same seed on two threads leave the same examples in the pool, in
    /// the same order, however the threads interleaved; the pool holds no more than its caps,
    /// counts every offer, and the set over it lists the positives, then the windows.
    #[test]
    fn a_seeded_collection_fills_the_pool_with_the_same_examples() {
        let opts = CollectOptions {
            workers: 2,
            cameras: 1,
            ..CollectOptions::default()
        };
        let run = || {
            let pool = Pool::new(3, 2);
            let stats = collect(None, 20, 7, &opts, &pool, &|_| {}).unwrap();
            (pool, stats)
        };
        let ((a, stats), (b, _)) = (run(), run());
        let names = |p: &Pool| {
            let pos: Vec<String> = p.positives().iter().map(|x| x.image.name.clone()).collect();
            let bg: Vec<String> = p.backgrounds().iter().map(|x| x.name.clone()).collect();
            (pos, bg)
        };
        assert_eq!(names(&a), names(&b));
        let cam = &stats.cameras[0];
        let offered = (cam.pick_positive + cam.place_positive, cam.backgrounds);
        assert_eq!(a.seen(), offered);
        assert!(
            offered.0 > 3 && offered.1 > 2,
            "20 random picks: {offered:?}"
        );
        assert_eq!(a.sizes(), (3, 2));
        let set = PoolSet::new("pool", a.positives(), a.backgrounds());
        assert_eq!(set.len(), 5);
        assert_eq!(set.image(0).name, names(&a).0[0]);
        assert_eq!(set.image(3).name, names(&a).1[0]);
        assert_eq!(set.info().negatives, 2, "one window per background crop");
        // Without a model every pick explores; the sim's modes account for each of them,
        // and what it lifted is what it carried.
        assert_eq!(stats.on_hypothesis, 0);
        assert_eq!(stats.hypothesis_picks, Default::default());
        let m = stats.explore_picks;
        assert_eq!(m.total(), 20, "{m:?}");
        assert_eq!(m.grasped, stats.carried, "{m:?}");
        assert!(
            m.nothing > 0,
            "20 random picks touch nothing somewhere: {m:?}"
        );
        assert!(stats.failed_by_score.is_empty(), "no hypothesis, no score");
    }

    #[test]
    fn pick_modes_read_the_sims_tags() {
        let mut m = super::PickModes::default();
        let tags = |o: &str, q: Option<&str>| {
            let mut t = std::collections::BTreeMap::new();
            t.insert("sim_outcome".to_string(), o.to_string());
            if let Some(q) = q {
                t.insert("sim_quality".to_string(), q.to_string());
            }
            t
        };
        m.count(&tags("nothing", None));
        m.count(&tags("missed", Some("0.000")));
        m.count(&tags("missed", Some("0.412")));
        m.count(&tags("nudged", Some("0.000")));
        m.count(&tags("grasped", Some("0.9")));
        m.count(&tags("grasped_with_neighbour", Some("0.8")));
        m.count(&std::collections::BTreeMap::new());
        let mut t = tags("nudged", Some("0.000"));
        t.insert("sim_miss".to_string(), "jaw_on_neighbour".to_string());
        m.count(&t);
        // A cause the sim does not name is not counted.
        t.insert("sim_miss".to_string(), "bad_luck".to_string());
        m.count(&t);
        let want = super::PickModes {
            nothing: 1,
            no_hold: 1,
            slipped: 1,
            nudged: 3,
            grasped: 2,
            causes: super::MissCauses {
                jaw_on_neighbour: 1,
                ..Default::default()
            },
        };
        assert_eq!(m, want);
        assert_eq!(super::score_bin(0.0), 0);
        assert_eq!(super::score_bin(0.69), 6);
        assert_eq!(super::score_bin(1.0), super::SCORE_BINS - 1);
    }
}
