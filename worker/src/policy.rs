//! The paper's interaction policy (Algorithm 1), as pure functions of the hypotheses, the
//! calibration and a seeded RNG: choose one hypothesis uniformly at random, grasp at its
//! centroid with the jaws closing perpendicular to its major axis, place at a uniformly
//! random arena location; with no hypotheses, a random exploratory pick. With
//! [`GraspMode::Planned`] the grasp on the chosen hypothesis is searched instead
//! ([`crate::grasp`]), drawing nothing more from the RNG.

use std::f64::consts::{FRAC_PI_2, PI};

use commonfate_proto::mask::Mask;
use commonfate_proto::wire::{ChosenHypothesis, Hypothesis};
use rand::Rng;

use crate::grasp::{GraspMode, plan_grasp};
use crate::robot::{Calibration, RobotError};

/// Policy settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyConfig {
    /// The camera whose image is segmented (the paper's near top-down view).
    pub primary_camera: usize,
    /// Random picks and places keep this far from the arena border (arena units).
    pub margin: f64,
    /// Where the jaws go on a chosen hypothesis (default: the paper's centroid grasp).
    pub grasp: GraspMode,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            primary_camera: 0,
            margin: 40.0,
            grasp: GraspMode::Centroid,
        }
    }
}

/// Why the pick is where it is.
#[derive(Debug, Clone, PartialEq)]
pub enum PickSource {
    /// At a hypothesis of this model version.
    Hypothesis {
        /// The model version that produced it.
        model_version: String,
        /// The hypothesis.
        hypothesis: ChosenHypothesis,
    },
    /// A random exploratory pick (no model, no hypotheses, or the server unavailable).
    Explore,
}

/// One planned pick-and-place.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Why.
    pub source: PickSource,
    /// Pick point in the primary camera's image.
    pub pick_px: [f64; 2],
    /// Pick point on the arena.
    pub pick_arena: [f64; 2],
    /// Jaw closing direction in the primary image (radians from +x, y down), in (-pi/2, pi/2].
    pub gripper_angle_px: f64,
    /// The same direction on the arena (what the robot is told).
    pub gripper_angle_arena: f64,
    /// Place point on the arena.
    pub place_arena: [f64; 2],
}

/// An angle folded into (-pi/2, pi/2]: a parallel-jaw gripper is symmetric under a half turn.
pub fn fold_half_turn(a: f64) -> f64 {
    let mut a = a.rem_euclid(PI);
    if a > FRAC_PI_2 {
        a -= PI;
    }
    a
}

/// Grasp geometry of a hypothesis in image coordinates: its centroid, and the jaws closing
/// perpendicular to the mask's major axis (`angle_rad + pi/2`, folded into (-pi/2, pi/2]),
/// so they close across the object's narrow side.
pub fn grasp_of(h: &Hypothesis) -> ([f64; 2], f64) {
    (h.centroid, fold_half_turn(h.angle_rad + FRAC_PI_2))
}

/// A uniformly random arena point at least `margin` inside the border.
pub fn random_arena_point(cal: &Calibration, margin: f64, rng: &mut impl Rng) -> [f64; 2] {
    let lo = cal.clamp([0.0, 0.0], margin);
    let hi = cal.clamp([cal.arena_width, cal.arena_height], margin);
    let pick = |lo: f64, hi: f64, rng: &mut dyn rand::RngCore| {
        if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        }
    };
    [pick(lo[0], hi[0], rng), pick(lo[1], hi[1], rng)]
}

/// The image direction (folded) of arena direction `angle` at arena point `arena`, for the
/// record.
fn image_angle(
    cal: &Calibration,
    cam: usize,
    arena: [f64; 2],
    angle: f64,
) -> Result<f64, RobotError> {
    let px = cal.arena_to_pixel(cam, arena)?;
    let q = [arena[0] + 8.0 * angle.cos(), arena[1] + 8.0 * angle.sin()];
    let qp = cal.arena_to_pixel(cam, q)?;
    Ok(fold_half_turn((qp[1] - px[1]).atan2(qp[0] - px[0])))
}

/// A grasp on a hypothesis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// Pick point in the primary camera's image.
    pub px: [f64; 2],
    /// Pick point on the arena.
    pub arena: [f64; 2],
    /// Jaw closing direction in the image, folded into (-pi/2, pi/2].
    pub angle_px: f64,
    /// The same direction on the arena.
    pub angle_arena: f64,
}

/// The grasp on hypothesis `i` of `hs` (masks of the primary camera), as `cfg.grasp` places
/// it. The hypothesis' centroid must be finite.
pub fn grasp_on(
    cfg: &PolicyConfig,
    cal: &Calibration,
    hs: &[Hypothesis],
    i: usize,
) -> Result<Grasp, RobotError> {
    let cam = cfg.primary_camera;
    let (px, angle_px) = grasp_of(&hs[i]);
    let planned = match &cfg.grasp {
        GraspMode::Centroid => None,
        GraspMode::Planned(gripper) => {
            // A mask that does not decode is left out of the plan (and the paper's grasp
            // taken when it is the chosen one's).
            let masks: Vec<Mask> = hs
                .iter()
                .map(|h| Mask::from_rle(&h.mask).unwrap_or_else(|_| Mask::new(1, 1)))
                .collect();
            plan_grasp(gripper, cal, cam, &masks, i, px, angle_px)?
        }
    };
    let (arena, angle_arena) = match planned {
        Some(p) => p,
        None => (
            cal.pixel_to_arena(cam, px)?,
            cal.angle_to_arena(cam, px, angle_px)?,
        ),
    };
    // A centroid on the image border can fall just off the arena: pick at the nearest
    // arena point (the arm must never be sent outside its workspace).
    let arena = cal.clamp(arena, 0.0);
    let px = cal.arena_to_pixel(cam, arena)?;
    let angle_px = if planned.is_some() {
        image_angle(cal, cam, arena, angle_arena)?
    } else {
        angle_px
    };
    Ok(Grasp {
        px,
        arena,
        angle_px,
        angle_arena,
    })
}

/// Plans one interaction. `hypotheses` is `None` when there is no usable segmentation
/// (no model yet, the server unavailable) or `Some((model_version, list))`.
pub fn plan(
    cfg: &PolicyConfig,
    cal: &Calibration,
    hypotheses: Option<(&str, &[Hypothesis])>,
    rng: &mut impl Rng,
) -> Result<Plan, RobotError> {
    let cam = cfg.primary_camera;
    let chosen = hypotheses.and_then(|(v, hs)| {
        if hs.is_empty() {
            None
        } else {
            let i = rng.random_range(0..hs.len());
            Some((v, hs, i))
        }
    });
    let (source, pick_px, pick_arena, angle_px, angle_arena) = match chosen {
        Some((version, hs, i)) if hs[i].centroid.iter().all(|v| v.is_finite()) => {
            let g = grasp_on(cfg, cal, hs, i)?;
            (
                PickSource::Hypothesis {
                    model_version: version.to_string(),
                    hypothesis: ChosenHypothesis {
                        camera: Some(cam as u32),
                        ..ChosenHypothesis::from(&hs[i])
                    },
                },
                g.px,
                g.arena,
                g.angle_px,
                g.angle_arena,
            )
        }
        _ => {
            let arena = random_arena_point(cal, cfg.margin, rng);
            let angle_arena = fold_half_turn(rng.random_range(-PI..PI));
            let px = cal.arena_to_pixel(cam, arena)?;
            let angle_px = image_angle(cal, cam, arena, angle_arena)?;
            (PickSource::Explore, px, arena, angle_px, angle_arena)
        }
    };
    let place_arena = random_arena_point(cal, cfg.margin, rng);
    Ok(Plan {
        source,
        pick_px,
        pick_arena,
        gripper_angle_px: angle_px,
        gripper_angle_arena: angle_arena,
        place_arena,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use commonfate_proto::mask::Mask;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn identity_cal() -> Calibration {
        Calibration::new(
            430.0,
            350.0,
            &[(430, 350, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])],
        )
        .unwrap()
    }

    /// A hand-made hypothesis: a bar 60 px long (x) and 10 px tall, centred on (100, 50).
    fn bar() -> Hypothesis {
        let mask = Mask::from_fn(430, 350, |x, y| {
            (70..130).contains(&x) && (45..55).contains(&y)
        });
        Hypothesis {
            id: 0,
            score: 0.9,
            bbox: mask.bbox().unwrap(),
            mask: mask.to_rle(),
            centroid: mask.centroid().unwrap(),
            angle_rad: mask.principal_angle().unwrap(),
            area: mask.area(),
            embedding: None,
        }
    }

    #[test]
    fn grasp_is_at_the_centroid_perpendicular_to_the_major_axis() {
        let h = bar();
        assert!((h.centroid[0] - 100.0).abs() < 1e-9 && (h.centroid[1] - 50.0).abs() < 1e-9);
        assert!(h.angle_rad.abs() < 1e-9, "major axis along +x");
        let (px, a) = grasp_of(&h);
        assert_eq!(px, h.centroid);
        // Jaws close along y: across the bar's 10 px side.
        assert!((a.abs() - FRAC_PI_2).abs() < 1e-9, "{a}");
        // A diagonal major axis at +30 degrees gets jaws at -60 degrees.
        let mut d = bar();
        d.angle_rad = PI / 6.0;
        let (_, a) = grasp_of(&d);
        assert!((a - (-PI / 3.0)).abs() < 1e-9, "{a}");
    }

    #[test]
    fn plan_uses_the_hypothesis_and_maps_through_the_calibration() {
        // Camera image is the arena scaled by 2 and shifted.
        let cal = Calibration::new(
            200.0,
            100.0,
            &[(430, 350, [2.0, 0.0, 10.0, 0.0, 2.0, 20.0, 0.0, 0.0, 1.0])],
        )
        .unwrap();
        let h = bar();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let p = plan(
            &PolicyConfig::default(),
            &cal,
            Some(("m-1", std::slice::from_ref(&h))),
            &mut rng,
        )
        .unwrap();
        assert!(
            matches!(&p.source, PickSource::Hypothesis { model_version, .. } if model_version == "m-1")
        );
        assert!((p.pick_arena[0] - 45.0).abs() < 1e-9 && (p.pick_arena[1] - 15.0).abs() < 1e-9);
        assert_eq!(p.pick_px, h.centroid);
        assert!((p.gripper_angle_arena.abs() - FRAC_PI_2).abs() < 1e-9);
        assert!(cal.contains(p.place_arena));
        let m = PolicyConfig::default().margin;
        assert!(p.place_arena[0] >= m && p.place_arena[0] <= 200.0 - m);
    }

    /// The planned grasp draws nothing more from the RNG: the same hypothesis and place as
    /// the paper's grasp, the jaws turned off the neighbour it would put a jaw on.
    #[test]
    fn a_planned_grasp_changes_only_the_grasp() {
        let cal = identity_cal();
        // The bar (jaws closing along y) with a second bar 25 px below it.
        let a = bar();
        let mut b = bar();
        let below = Mask::from_fn(430, 350, |x, y| {
            (70..130).contains(&x) && (80..92).contains(&y)
        });
        b.id = 1;
        b.mask = below.to_rle();
        b.bbox = below.bbox().unwrap();
        b.centroid = below.centroid().unwrap();
        let hs = [a.clone(), b];
        let planned = PolicyConfig {
            grasp: GraspMode::Planned(crate::grasp::Gripper::default()),
            ..PolicyConfig::default()
        };
        let (mut turned, mut same) = (0, 0);
        for seed in 0..16 {
            let paper = plan(
                &PolicyConfig::default(),
                &cal,
                Some(("v", &hs)),
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
            .unwrap();
            let p = plan(
                &planned,
                &cal,
                Some(("v", &hs)),
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
            .unwrap();
            assert_eq!(p.source, paper.source, "seed {seed}");
            assert_eq!(p.place_arena, paper.place_arena, "seed {seed}");
            // Closing along y puts a jaw on the other bar: the plan turns.
            assert!((paper.gripper_angle_arena.abs() - FRAC_PI_2).abs() < 1e-9);
            if (p.gripper_angle_arena.abs() - FRAC_PI_2).abs() > 0.2 {
                turned += 1;
            } else {
                same += 1;
            }
            assert!(
                (p.gripper_angle_px - p.gripper_angle_arena).abs() < 1e-9,
                "identity calibration: {p:?}"
            );
            assert_eq!(p.pick_px, p.pick_arena);
        }
        assert_eq!((turned, same), (16, 0));
    }

    #[test]
    fn hypotheses_are_chosen_uniformly() {
        let cal = identity_cal();
        let hs: Vec<Hypothesis> = (0..4)
            .map(|i| {
                let mut h = bar();
                h.id = i;
                h.centroid = [50.0 + 50.0 * f64::from(i), 100.0];
                h
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut counts = [0u32; 4];
        for _ in 0..4000 {
            let p = plan(&PolicyConfig::default(), &cal, Some(("v", &hs)), &mut rng).unwrap();
            let PickSource::Hypothesis { hypothesis, .. } = p.source else {
                panic!("explored with hypotheses present");
            };
            counts[hypothesis.id as usize] += 1;
        }
        // Binomial(4000, 1/4): sd ~27, so 850..1150 is over 5 sd.
        assert!(
            counts.iter().all(|&c| (850..1150).contains(&c)),
            "{counts:?}"
        );
    }

    #[test]
    fn no_hypotheses_means_a_random_exploratory_pick_inside_the_margin() {
        let cal = identity_cal();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let cfg = PolicyConfig::default();
        let mut xs = Vec::new();
        for hs in [None, Some(("v", &[][..]))] {
            for _ in 0..200 {
                let p = plan(&cfg, &cal, hs, &mut rng).unwrap();
                assert_eq!(p.source, PickSource::Explore);
                for q in [p.pick_arena, p.place_arena] {
                    assert!(q[0] >= cfg.margin && q[0] <= 430.0 - cfg.margin, "{q:?}");
                    assert!(q[1] >= cfg.margin && q[1] <= 350.0 - cfg.margin, "{q:?}");
                }
                assert!(p.gripper_angle_arena > -FRAC_PI_2 - 1e-12);
                assert!(p.gripper_angle_arena <= FRAC_PI_2 + 1e-12);
                assert!((p.gripper_angle_px - p.gripper_angle_arena).abs() < 1e-9);
                xs.push(p.pick_arena[0]);
            }
        }
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - 215.0).abs() < 20.0, "{mean}");
    }

    #[test]
    fn fold_half_turn_range() {
        for a in [-7.0, -PI, -FRAC_PI_2, 0.0, FRAC_PI_2, PI, 4.0] {
            let f = fold_half_turn(a);
            assert!(
                f > -FRAC_PI_2 - 1e-12 && f <= FRAC_PI_2 + 1e-12,
                "{a} -> {f}"
            );
            assert!(((a - f) / PI - ((a - f) / PI).round()).abs() < 1e-9);
        }
    }
}
