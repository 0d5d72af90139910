//! Measurements of the simulator: the error-mode mix of random pick-and-places
//! against the configured rates, and rendering speed.

use std::f64::consts::{FRAC_PI_2, PI};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::physics::PickOutcome;
use super::rng::derive;
use super::world::{World, WorldConfig};
use super::{ARENA_H, ARENA_W, NUM_CAMERAS};

/// One measured rate beside what the configuration says it should be.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RateRow {
    /// What is counted, e.g. "missed | ideal grasp".
    pub name: String,
    /// Events.
    pub hits: u64,
    /// Trials (the conditioning set).
    pub trials: u64,
    /// Configured rate, if the configuration fixes one.
    pub configured: Option<f64>,
    /// 99.9 % Wilson interval of the measured rate.
    pub interval: [f64; 2],
}

impl RateRow {
    fn new(name: &str, hits: u64, trials: u64, configured: Option<f64>) -> RateRow {
        RateRow {
            name: name.into(),
            hits,
            trials,
            configured,
            interval: wilson(hits, trials, 3.29),
        }
    }

    /// Measured rate.
    pub fn rate(&self) -> f64 {
        if self.trials == 0 {
            0.0
        } else {
            self.hits as f64 / self.trials as f64
        }
    }

    /// Whether the configured rate lies in the measured interval (true if none configured).
    pub fn consistent(&self) -> bool {
        self.configured
            .is_none_or(|c| self.trials == 0 || (self.interval[0]..=self.interval[1]).contains(&c))
    }
}

/// Wilson score interval for `hits / n` at normal quantile `z`.
fn wilson(hits: u64, n: u64, z: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n) = (hits as f64, n as f64);
    let p = k / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / d;
    [(c - h).max(0.0), (c + h).min(1.0)]
}

/// Result of [`pick_bench`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PickBench {
    /// Overall mix of outcomes over all picks: (mode, count).
    pub mix: Vec<(String, u64)>,
    /// Conditional rates against the configuration.
    pub rates: Vec<RateRow>,
    /// Pick-and-places per second (physics only, no rendering).
    pub per_second: f64,
}

/// Runs `count` random pick-and-places: 15 % at random arena points with random
/// angles, 60 % PCA-aligned at a ground-truth centroid (the paper's policy with a
/// perfect segmenter), 25 % perturbed (random angle, off-centre). Places are uniform
/// over the arena, and `maintain` runs between interactions (resets every 25).
pub fn pick_bench(config: &WorldConfig, count: usize, seed: u64) -> PickBench {
    let start = Instant::now();
    let mut world = World::new(config.clone(), seed);
    let mut rng = ChaCha8Rng::seed_from_u64(derive(seed, "pick-bench", 0));
    let phys = world.config().physics.clone();
    let (mut nothing, mut missed, mut nudged, mut grasped, mut neighbour) = (0, 0, 0, 0, 0);
    let (mut random_picks, mut random_nothing) = (0, 0);
    let (mut ideal, mut ideal_missed) = (0, 0);
    let (mut good_q_trials, mut good_q_missed) = (0u64, 0u64);
    let (mut off_q, mut off_n, mut ideal_q) = (0.0, 0u64, 0.0);
    let (mut misses, mut misses_nudged) = (0, 0);
    let (mut near_trials, mut near_dragged, mut dragged, mut lifted) = (0, 0, 0, 0);
    for _ in 0..count {
        world.maintain();
        let u: f64 = rng.random();
        let gt = world.ground_truth(0);
        let (x, y, angle, kind) = if u < 0.15 || gt.is_empty() {
            (
                rng.random_range(0.0..f64::from(ARENA_W)),
                rng.random_range(0.0..f64::from(ARENA_H)),
                rng.random_range(0.0..PI),
                0,
            )
        } else {
            let (_, m) = &gt[rng.random_range(0..gt.len())];
            let c = m
                .centroid()
                .expect("visible masks are non-empty; this is a bug");
            let a = m.principal_angle().unwrap_or(0.0);
            let p = world.camera_to_arena(0, c);
            let q = world.camera_to_arena(0, [c[0] + a.cos(), c[1] + a.sin()]);
            let major = (q[1] - p[1]).atan2(q[0] - p[0]);
            if u < 0.75 {
                (p[0], p[1], major + FRAC_PI_2, 1)
            } else {
                let r = rng.random_range(0.0..25.0);
                let t = rng.random_range(0.0..2.0 * PI);
                (
                    p[0] + r * t.cos(),
                    p[1] + r * t.sin(),
                    rng.random_range(0.0..PI),
                    2,
                )
            }
        };
        // Was a neighbour within drag range of the object under the gripper?
        let scene = world.scene().clone();
        let report = world.pick(x, y, angle);
        let near = report.object.is_some_and(|id| {
            let o = scene
                .objects
                .iter()
                .find(|o| o.id == id)
                .expect("picked object was on the table; this is a bug");
            scene
                .objects
                .iter()
                .any(|n| n.id != id && o.gap(n, phys.drag_radius).is_some())
        });
        match report.outcome {
            PickOutcome::Nothing => nothing += 1,
            PickOutcome::Missed { nudged: n } => {
                if n {
                    nudged += 1;
                } else {
                    missed += 1;
                }
                misses += 1;
                misses_nudged += u64::from(n);
            }
            PickOutcome::Grasped => grasped += 1,
            PickOutcome::GraspedWithNeighbour => neighbour += 1,
        }
        if kind == 0 {
            random_picks += 1;
            random_nothing += u64::from(report.outcome == PickOutcome::Nothing);
        }
        let success = matches!(
            report.outcome,
            PickOutcome::Grasped | PickOutcome::GraspedWithNeighbour
        );
        let is_miss = matches!(report.outcome, PickOutcome::Missed { .. });
        if kind == 1 {
            ideal += 1;
            ideal_missed += u64::from(!success);
            ideal_q += report.quality;
        }
        if kind == 2 {
            off_q += report.quality;
            off_n += 1;
        }
        // Grasps that are geometrically perfect fail at exactly the configured miss rate.
        if report.quality >= 0.999 && (success || is_miss) {
            good_q_trials += 1;
            good_q_missed += u64::from(is_miss);
        }
        // Neighbour dragging is only random when the jaws did not clamp two objects.
        let clamped_two = report.neighbour_clamped;
        if success && near && !clamped_two {
            near_trials += 1;
            if report.dragged.is_some() {
                near_dragged += 1;
                dragged += 1;
                lifted += u64::from(report.neighbour_lifted);
            }
        }
        let (px, py) = (
            rng.random_range(0.0..f64::from(ARENA_W)),
            rng.random_range(0.0..f64::from(ARENA_H)),
        );
        world.place(px, py);
    }
    let n = count as u64;
    let mix = vec![
        ("nothing".to_string(), nothing),
        ("missed (not moved)".to_string(), missed),
        ("missed + nudged".to_string(), nudged),
        ("grasped".to_string(), grasped),
        ("grasped + neighbour".to_string(), neighbour),
        ("total".to_string(), n),
    ];
    let rates = vec![
        RateRow::new(
            "missed | quality-1 grasp",
            good_q_missed,
            good_q_trials,
            Some(phys.miss_rate),
        ),
        RateRow::new(
            "nudged | missed",
            misses_nudged,
            misses,
            Some(phys.nudge_rate),
        ),
        RateRow::new(
            "neighbour moved | grasp, neighbour within drag radius",
            near_dragged,
            near_trials,
            Some(phys.drag_rate),
        ),
        RateRow::new(
            "lifted | neighbour moved",
            lifted,
            dragged,
            Some(phys.drag_lift_fraction),
        ),
        RateRow::new("failed | PCA grasp at centroid", ideal_missed, ideal, None),
        RateRow::new("nothing | random point", random_nothing, random_picks, None),
        RateRow::new(
            &format!(
                "mean quality: PCA-centroid {:.2} vs perturbed {:.2}",
                ideal_q / ideal.max(1) as f64,
                off_q / off_n.max(1) as f64
            ),
            0,
            0,
            None,
        ),
    ];
    PickBench {
        mix,
        rates,
        per_second: count as f64 / start.elapsed().as_secs_f64(),
    }
}

/// Timings of rendering (ms per frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderBench {
    /// Mean ms per `capture` (one camera frame with noise), per camera.
    pub capture_ms: [f64; NUM_CAMERAS],
    /// Mean ms per `ground_truth` call.
    pub ground_truth_ms: f64,
    /// Mean ms to encode one frame as PNG.
    pub png_ms: f64,
}

/// Times `frames` captures per camera on a fresh world (after one warm-up frame each).
pub fn render_bench(frames: usize, seed: u64) -> RenderBench {
    let mut world = World::new(WorldConfig::default(), seed);
    let frames = frames.max(1);
    let mut capture_ms = [0.0; NUM_CAMERAS];
    let mut last = None;
    for (cam, ms) in capture_ms.iter_mut().enumerate() {
        world.capture(cam);
        let t = Instant::now();
        for _ in 0..frames {
            last = Some(world.capture(cam));
        }
        *ms = t.elapsed().as_secs_f64() * 1000.0 / frames as f64;
    }
    let t = Instant::now();
    for i in 0..frames {
        std::hint::black_box(world.ground_truth(i % NUM_CAMERAS));
    }
    let ground_truth_ms = t.elapsed().as_secs_f64() * 1000.0 / frames as f64;
    let img = last.expect("at least one frame; this is a bug");
    let t = Instant::now();
    for _ in 0..frames.min(20) {
        std::hint::black_box(commonfate_proto::png::encode_png(&img));
    }
    let png_ms = t.elapsed().as_secs_f64() * 1000.0 / frames.min(20) as f64;
    RenderBench {
        capture_ms,
        ground_truth_ms,
        png_ms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_modes_follow_configured_rates() {
        // Few hundred picks with exaggerated rates so each conditional set is large.
        let mut cfg = WorldConfig::default();
        cfg.physics.miss_rate = 0.3;
        cfg.physics.nudge_rate = 0.5;
        cfg.physics.drag_rate = 0.5;
        let b = pick_bench(&cfg, 400, 11);
        for row in &b.rates {
            assert!(row.consistent(), "{row:?}");
        }
        let get = |n: &str| {
            b.rates
                .iter()
                .find(|r| r.name.starts_with(n))
                .unwrap()
                .clone()
        };
        assert!(get("missed | quality-1").trials > 100);
        assert!(get("nudged | missed").trials > 30);
        assert!(get("neighbour moved").trials > 10);
        assert!(get("nothing | random").rate() > 0.3);
        assert_eq!(b.mix.last().unwrap().1, 400);
    }

    #[test]
    fn wilson_interval_brackets_the_rate() {
        let [lo, hi] = wilson(30, 100, 2.576);
        assert!(lo < 0.3 && hi > 0.3 && lo > 0.15 && hi < 0.45);
    }
}
