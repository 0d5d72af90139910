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
use std::time::Instant;

use anyhow::Context;
use commonfate_model::data::{Instance, TrainImage};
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
use serde::Serialize;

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
    /// Positives kept: a uniform sample of at most this many (`usize::MAX`: all). Each
    /// collector thread keeps a reservoir of this size and the threads' samples merge into
    /// one, so a collection holds at most `workers ×` this many at once. At ≈ 0.45 MB per
    /// positive a 12,000-interaction stage would otherwise hold ~40,000 of them (18 GB).
    pub keep_positives: usize,
    /// Background windows kept, the same way.
    pub keep_backgrounds: usize,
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
            keep_positives: usize::MAX,
            keep_backgrounds: usize::MAX,
        }
    }
}

/// A uniform sample of at most `cap` of the items pushed into it (reservoir sampling).
#[derive(Debug)]
pub struct Reservoir<T> {
    /// The sample.
    pub items: Vec<T>,
    seen: u64,
    cap: usize,
}

impl<T> Reservoir<T> {
    /// An empty reservoir of capacity `cap`.
    pub fn new(cap: usize) -> Self {
        Reservoir {
            items: Vec::new(),
            seen: 0,
            cap,
        }
    }

    /// Items offered so far.
    pub fn seen(&self) -> u64 {
        self.seen
    }

    /// Offers one item.
    pub fn push(&mut self, x: T, rng: &mut impl Rng) {
        self.seen += 1;
        if self.items.len() < self.cap {
            self.items.push(x);
        } else {
            let j = rng.random_range(0..self.seen);
            if (j as usize) < self.cap {
                self.items[j as usize] = x;
            }
        }
    }

    /// Merges `sample`, a uniform sample (at least `min(seen, cap)` items) of `seen` new
    /// items, so that the reservoir is again a uniform sample of everything offered: how many
    /// of the kept items are new follows the hypergeometric law of drawing `cap` from old and
    /// new together, then that many are taken at random from each side.
    pub fn merge(&mut self, mut sample: Vec<T>, seen: u64, rng: &mut impl Rng) {
        let total = self.seen + seen;
        let keep = (self.cap as u64).min(total) as usize;
        let (mut new_left, mut old_left, mut from_new) = (seen, self.seen, 0usize);
        for _ in 0..keep {
            if rng.random_range(0..new_left + old_left) < new_left {
                from_new += 1;
                new_left -= 1;
            } else {
                old_left -= 1;
            }
        }
        let from_new = from_new.min(sample.len());
        let from_old = (keep - from_new).min(self.items.len());
        choose_in_place(&mut self.items, from_old, rng);
        choose_in_place(&mut sample, from_new, rng);
        self.items.extend(sample);
        self.seen = total;
    }
}

/// Keeps `k` of `v`'s items, chosen uniformly at random (partial Fisher–Yates).
fn choose_in_place<T>(v: &mut Vec<T>, k: usize, rng: &mut impl Rng) {
    let n = v.len();
    for i in 0..k.min(n) {
        let j = rng.random_range(i..n);
        v.swap(i, j);
    }
    v.truncate(k);
}

/// One camera's tally against the sim's truth.
#[derive(Debug, Clone, Default, Serialize)]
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
    }
}

/// A collection's statistics.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CollectStats {
    /// Interactions done.
    pub interactions: u64,
    /// Interactions on a hypothesis (the rest explored at random).
    pub on_hypothesis: u64,
    /// Interactions in which the sim carried an object.
    pub carried: u64,
    /// Per camera.
    pub cameras: Vec<CameraStats>,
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

    fn add(&mut self, o: &CollectStats) {
        self.interactions += o.interactions;
        self.on_hypothesis += o.on_hypothesis;
        self.carried += o.carried;
        self.segment_seconds += o.segment_seconds;
        self.label_seconds += o.label_seconds;
        self.capture_seconds += o.capture_seconds;
        self.truth_seconds += o.truth_seconds;
        self.robot_seconds += o.robot_seconds;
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

/// What one collection produced.
#[derive(Debug, Default)]
pub struct Collected {
    /// Positive examples: all of them, or a uniform sample of each thread's when
    /// [`CollectOptions::keep_positives`] is smaller.
    pub positives: Vec<Positive>,
    /// How many positives the collection produced.
    pub positives_seen: u64,
    /// Failed picks: one background crop per camera (sampled the same way).
    pub backgrounds: Vec<TrainImage>,
    /// How many background windows the collection produced.
    pub backgrounds_seen: u64,
    /// Statistics.
    pub stats: CollectStats,
}

/// `n` interactions by `opts.workers` sim robots acting on `model`'s hypotheses (`None`:
/// every pick explores at random). `seed` fixes the worlds and the policies; `progress` is
/// called with the number done so far.
pub fn collect(
    model: Option<&Path>,
    n: u64,
    seed: u64,
    opts: &CollectOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> anyhow::Result<Collected> {
    if opts.workers == 0 {
        anyhow::bail!("at least one collector thread is needed");
    }
    let started = Instant::now();
    let done = AtomicU64::new(0);
    let results: Vec<anyhow::Result<Collected>> = std::thread::scope(|s| {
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
    let mut out = Collected::default();
    let mut positives = Reservoir::new(opts.keep_positives);
    let mut backgrounds = Reservoir::new(opts.keep_backgrounds);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d65_7267_6500);
    for r in results {
        let r = r?;
        // Each thread's sample is uniform over its own stream: merged, uniform over all.
        positives.merge(r.positives, r.positives_seen, &mut rng);
        backgrounds.merge(r.backgrounds, r.backgrounds_seen, &mut rng);
        out.stats.add(&r.stats);
    }
    out.positives_seen = positives.seen();
    out.positives = positives.items;
    out.backgrounds_seen = backgrounds.seen();
    out.backgrounds = backgrounds.items;
    out.stats.seconds = started.elapsed().as_secs_f64();
    Ok(out)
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
    tick: &dyn Fn(),
) -> anyhow::Result<Collected> {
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
    let policy_cfg = PolicyConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_c011);
    let seg_opts = ProposalOptions {
        max: opts.max_hypotheses,
        scales: opts.scales.clone(),
        windows: opts.windows,
        ..ProposalOptions::default()
    };
    let mut out = Collected {
        stats: CollectStats {
            cameras: vec![CameraStats::default(); opts.cameras],
            ..CollectStats::default()
        },
        ..Collected::default()
    };
    // A uniform sample of this thread's stream, as large as the collection keeps.
    let mut positives = Reservoir::new(opts.keep_positives);
    let mut backgrounds = Reservoir::new(opts.keep_backgrounds);
    let mut keep_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_a4b1_e000);
    let mut since_reset = 0u32;
    for i in 0..n {
        let t = Instant::now();
        if opts.reset_every > 0 && since_reset >= opts.reset_every {
            robot.reset()?;
            since_reset = 0;
        }
        robot.prepare()?;
        out.stats.robot_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let before: Vec<_> = (0..opts.cameras)
            .map(|c| robot.capture_rgb(c))
            .collect::<Result<_, _>>()?;
        out.stats.capture_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let truth_before: Vec<_> = (0..opts.cameras)
            .map(|c| robot.world().ground_truth(c))
            .collect();
        out.stats.truth_seconds += t.elapsed().as_secs_f64();
        let hyps = match &engine {
            Some(e) => {
                let t = Instant::now();
                let set = e.propose(&before[policy_cfg.primary_camera], &seg_opts)?;
                out.stats.segment_seconds += t.elapsed().as_secs_f64();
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
        out.stats.robot_seconds += t_pick + t.elapsed().as_secs_f64();
        let t = Instant::now();
        let after: Vec<_> = (0..opts.cameras)
            .map(|c| robot.capture_rgb(c))
            .collect::<Result<_, _>>()?;
        out.stats.capture_seconds += t_lifted + t.elapsed().as_secs_f64();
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
        out.stats.interactions += 1;
        out.stats.carried += u64::from(carried_id.is_some());
        let (model_version, hypothesis) = match plan.source {
            PickSource::Hypothesis {
                model_version,
                hypothesis,
            } => {
                out.stats.on_hypothesis += 1;
                (Some(model_version), Some(hypothesis))
            }
            PickSource::Explore => (None, None),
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
        out.stats.label_seconds += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let truth_after: Vec<_> = if examples.iter().any(|ex| ex[1].outcome == Outcome::Positive) {
            (0..opts.cameras)
                .map(|c| robot.world().ground_truth(c))
                .collect()
        } else {
            Vec::new()
        };
        out.stats.truth_seconds += t.elapsed().as_secs_f64();
        for (c, ex) in examples.into_iter().enumerate() {
            let st = &mut out.stats.cameras[c];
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
                // The object the label found: the true mask it overlaps most.
                let best = truth
                    .iter()
                    .map(|(id, m)| (*id, iou(&mask, m)))
                    .max_by(|a, b| a.1.total_cmp(&b.1));
                if e.kind == ExampleKind::Pick
                    && let Some(id) = carried_id
                    && let Some((_, m)) = truth.iter().find(|(o, _)| *o == id)
                {
                    st.pick_iou_sum += iou(&mask, m);
                    st.pick_iou_n += 1;
                }
                let named = best.filter(|b| b.1 > 0.0).map(|b| b.0);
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
                positives.push(
                    Positive {
                        image: if e.reason == Reason::NotHeld {
                            image.score_only()
                        } else {
                            image
                        },
                        unlabelled,
                    },
                    &mut keep_rng,
                );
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
                st.backgrounds += 1;
                st.backgrounds_on_object += u64::from(on_object(w));
                backgrounds.push(
                    TrainImage::background(
                        format!("fast-{k}-{i:07}-c{c}-background"),
                        &before[c],
                        *w,
                        64.0,
                    ),
                    &mut keep_rng,
                );
            }
        }
        tick();
    }
    out.positives_seen = positives.seen();
    out.positives = positives.items;
    out.backgrounds_seen = backgrounds.seen();
    out.backgrounds = backgrounds.items;
    Ok(out)
}

#[cfg(test)]
mod reservoir_tests {
    use super::Reservoir;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Stages of 3000, 1000 and 12,000 items, each sampled to at most the pool's size before
    /// merging, leave a uniform sample of all 16,000: each stage's share of the pool is its
    /// share of the items.
    #[test]
    fn merged_stages_are_a_uniform_sample_of_everything() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut pool: Reservoir<u32> = Reservoir::new(2000);
        let mut next = 0u32;
        for n in [3000u32, 1000, 12_000] {
            let mut stage = Reservoir::new(2000);
            for _ in 0..n {
                stage.push(next, &mut rng);
                next += 1;
            }
            assert!(stage.items.len() <= 2000);
            let seen = stage.seen();
            pool.merge(stage.items, seen, &mut rng);
            assert_eq!(pool.items.len(), 2000);
        }
        assert_eq!(pool.seen(), 16_000);
        let mut sorted = pool.items.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 2000, "no item twice");
        let share = |lo: u32, hi: u32| {
            pool.items
                .iter()
                .filter(|&&x| (lo..hi).contains(&x))
                .count() as f64
                / 2000.0
        };
        // Expected 0.1875, 0.0625, 0.75 (binomial sd ≤ 0.01).
        assert!((share(0, 3000) - 0.1875).abs() < 0.04, "{}", share(0, 3000));
        assert!(
            (share(3000, 4000) - 0.0625).abs() < 0.03,
            "{}",
            share(3000, 4000)
        );
        assert!(
            (share(4000, 16_000) - 0.75).abs() < 0.04,
            "{}",
            share(4000, 16_000)
        );
    }

    #[test]
    fn a_pool_under_its_capacity_keeps_everything() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut pool: Reservoir<u32> = Reservoir::new(100);
        pool.merge((0..30).collect(), 30, &mut rng);
        pool.merge((30..70).collect(), 40, &mut rng);
        let mut v = pool.items.clone();
        v.sort_unstable();
        assert_eq!(v, (0..70).collect::<Vec<_>>());
    }
}
