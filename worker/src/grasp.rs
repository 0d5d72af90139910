//! Where the jaws go on a hypothesis.
//!
//! The paper's policy grasps at the mask's centroid with the jaws closing across its major
//! axis ([`GraspMode::Centroid`]). That ignores where the jaws come down: on a neighbour, or
//! on the object itself when it is wider than the opening at that angle, the gripper cannot
//! close and the pick moves nothing, a failed pick that the labeler then records as
//! background at a real object. [`GraspMode::Planned`] searches angles and small shifts
//! around the centroid for the grasp with the fewest samples of its two jaw footprints on
//! a hypothesis' mask (the chosen one included, with room to spare in the opening), whose
//! jaws still close across the chosen mask, and which stays closest to the paper's grasp.
//! It sees only the masks: where a mask is smaller than its object, a jaw can still come
//! down on the object.

use std::f64::consts::{FRAC_PI_2, PI};

use commonfate_proto::mask::Mask;

use crate::policy::fold_half_turn;
use crate::robot::{Calibration, RobotError};

/// A parallel-jaw gripper's geometry on the arena plane (arena units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Distance between the open jaws' inner faces.
    pub opening: f64,
    /// Width of a jaw across the closing direction.
    pub finger_width: f64,
    /// Thickness of a jaw along the closing direction.
    pub jaw_thickness: f64,
    /// Largest share of the opening the object may span: the jaws' footprints are kept
    /// off the masks from this far out (half of it on each side of the grasp point).
    pub fill: f64,
}

impl Default for Gripper {
    /// The simulated robot's gripper (84 arena px open, 14 px wide jaws, 6 px thick), the
    /// object allowed to span at most 85 % of the opening.
    fn default() -> Self {
        Gripper {
            opening: 84.0,
            finger_width: 14.0,
            jaw_thickness: 6.0,
            fill: 0.85,
        }
    }
}

impl Gripper {
    /// Checks that every length is positive and finite and `fill` in (0, 1].
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("opening", self.opening),
            ("finger width", self.finger_width),
            ("jaw thickness", self.jaw_thickness),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("gripper {name} {v} must be positive"));
            }
        }
        if !(self.fill > 0.0 && self.fill <= 1.0) {
            return Err(format!("gripper fill {} must be in (0, 1]", self.fill));
        }
        Ok(())
    }
}

/// How a pick on a hypothesis is placed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum GraspMode {
    /// The paper's: at the mask's centroid, the jaws closing across its major axis.
    #[default]
    Centroid,
    /// Searched around the centroid for jaw footprints off every mask (see the module).
    Planned(Gripper),
}

/// Angles tried, as steps of `PI / ANGLES` from the paper's.
const ANGLES: i32 = 12;
/// Shifts tried across the closing direction (along the jaws), in half extents of the
/// chosen mask that way: a grasp far off the object's centre along the jaws holds poorly.
const ACROSS: [f64; 5] = [0.0, -0.15, 0.15, -0.3, 0.3];
/// Shifts tried along the closing direction, in half openings.
const ALONG: [f64; 5] = [0.0, -0.1, 0.1, -0.2, 0.2];
/// Rows across a jaw that are sampled (its width) and samples along its thickness.
const ROWS: usize = 5;
const DEPTH: usize = 6;
/// Most points of the chosen mask read for its extents.
const MAX_POINTS: usize = 4000;
/// Rows of the gap between the jaws that must hold the chosen mask.
const MIN_ROWS: usize = 3;

/// A mask read at an image point (outside the image: empty).
fn on(mask: &Mask, p: [f64; 2]) -> bool {
    p[0] >= 0.0
        && p[1] >= 0.0
        && p[0] < f64::from(mask.width())
        && p[1] < f64::from(mask.height())
        && mask.get(p[0] as u32, p[1] as u32)
}

/// `n` evenly spaced values from `a` to `b` (both included; `a` alone when `n` is 1).
fn spaced(a: f64, b: f64, n: usize) -> impl Iterator<Item = f64> {
    (0..n).map(move |i| {
        if n == 1 {
            a
        } else {
            a + (b - a) * i as f64 / (n - 1) as f64
        }
    })
}

/// The planned grasp on `masks[chosen]` (image masks of camera `cam`): the arena point and
/// closing angle, or `None` when the chosen mask is empty. `centroid_px` and `angle_px` are
/// the paper's grasp (the centroid and the image closing angle), where the search starts.
///
/// Every candidate (12 angles; 5 shifts along the jaws, up to 0.3 of the chosen mask's half
/// extent that way, times 5 along the closing direction, up to 0.2 of the half opening) is
/// ranked by the jaw samples that land on a mask (the chosen one, or another that is not
/// mostly a second view of it; 6 × 5 samples per jaw, from `fill` of the half opening out
/// to the jaw's back), then by whether at least 3 of 5 rows between the jaws hold the
/// chosen mask, then by its distance from the paper's grasp. The fewest jaw samples on a
/// mask is not always none: then the least blocked candidate is taken.
pub fn plan_grasp(
    gripper: &Gripper,
    cal: &Calibration,
    cam: usize,
    masks: &[Mask],
    chosen: usize,
    centroid_px: [f64; 2],
    angle_px: f64,
) -> Result<Option<([f64; 2], f64)>, RobotError> {
    let Some(target) = masks.get(chosen).filter(|m| !m.is_empty()) else {
        return Ok(None);
    };
    // Other hypotheses that are mostly the chosen one again (a larger or shifted view of
    // the same object) say nothing about where its neighbours are.
    let area = target.area() as f64;
    let others: Vec<&Mask> = masks
        .iter()
        .enumerate()
        .filter(|&(i, m)| {
            i != chosen
                && m.width() == target.width()
                && m.height() == target.height()
                && (m.intersection(target) as f64) < 0.5 * area
        })
        .map(|(_, m)| m)
        .collect();
    let blocked = |p: [f64; 2]| on(target, p) || others.iter().any(|m| on(m, p));

    let centre = cal.clamp(cal.pixel_to_arena(cam, centroid_px)?, 0.0);
    let base = cal.angle_to_arena(cam, centroid_px, angle_px)?;
    // The chosen mask on the arena (pixel centres, every n-th), for its extent along the
    // jaws at each angle.
    let Some([x0, y0, x1, y1]) = target.bounds() else {
        return Ok(None);
    };
    let stride = (target.area() as usize).div_ceil(MAX_POINTS).max(1);
    let mut points = Vec::new();
    let mut n = 0usize;
    for y in y0..y1 {
        for x in x0..x1 {
            if target.get(x, y) {
                if n.is_multiple_of(stride) {
                    points.push(cal.pixel_to_arena(cam, [f64::from(x) + 0.5, f64::from(y) + 0.5])?);
                }
                n += 1;
            }
        }
    }
    let half = gripper.opening / 2.0;
    let hw = gripper.finger_width / 2.0;
    let mut best: Option<(f64, [f64; 2], f64)> = None;
    for k in 0..ANGLES {
        // 0, +1, -1, +2, ... steps: the paper's angle first.
        let step = if k % 2 == 0 { -(k / 2) } else { k / 2 + 1 };
        let turn = PI * f64::from(step) / f64::from(ANGLES);
        let angle = fold_half_turn(base + turn);
        let (d, e) = ([angle.cos(), angle.sin()], [-angle.sin(), angle.cos()]);
        let (lo, hi) = points.iter().fold((f64::MAX, f64::MIN), |(lo, hi), q| {
            let t = (q[0] - centre[0]) * e[0] + (q[1] - centre[1]) * e[1];
            (lo.min(t), hi.max(t))
        });
        let half_len = ((hi - lo) / 2.0).max(1.0);
        for &a in &ACROSS {
            for &b in &ALONG {
                let p = [
                    centre[0] + a * half_len * e[0] + b * half * d[0],
                    centre[1] + a * half_len * e[1] + b * half * d[1],
                ];
                let at = |s: f64, t: f64| -> Result<[f64; 2], RobotError> {
                    cal.arena_to_pixel(
                        cam,
                        [p[0] + s * d[0] + t * e[0], p[1] + s * d[1] + t * e[1]],
                    )
                };
                let mut hits = 0usize;
                for side in [-1.0, 1.0] {
                    for s in spaced(gripper.fill * half, half + gripper.jaw_thickness, DEPTH) {
                        for t in spaced(-hw, hw, ROWS) {
                            hits += usize::from(blocked(at(side * s, t)?));
                        }
                    }
                }
                let mut rows = 0usize;
                for t in spaced(-hw, hw, ROWS) {
                    let mut held = false;
                    for s in spaced(-gripper.fill * half, gripper.fill * half, 17) {
                        if on(target, at(s, t)?) {
                            held = true;
                            break;
                        }
                    }
                    rows += usize::from(held);
                }
                let shift = a.abs() / 0.3 + b.abs() / 0.2;
                let cost = 100.0 * hits as f64
                    + if rows < MIN_ROWS { 50.0 } else { 0.0 }
                    + shift
                    + turn.abs() / FRAC_PI_2;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, cal.clamp(p, 0.0), angle));
                }
            }
        }
    }
    Ok(best.map(|(_, p, a)| (p, a)))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::policy::tests::identity_cal;

    /// The paper's grasp on a bar along x: at its centroid `c`, the jaws closing along y.
    fn assert_centred_across_y(p: [f64; 2], a: f64, c: [f64; 2]) {
        assert!(
            (p[0] - c[0]).abs() < 1e-9 && (p[1] - c[1]).abs() < 1e-9,
            "{p:?}"
        );
        assert!((a.abs() - FRAC_PI_2).abs() < 1e-9, "{a}");
    }

    fn rect(x0: u32, x1: u32, y0: u32, y1: u32) -> Mask {
        Mask::from_fn(430, 350, |x, y| {
            (x0..x1).contains(&x) && (y0..y1).contains(&y)
        })
    }

    /// The jaw samples of a grasp that land on `m`.
    fn jaw_hits(g: &Gripper, m: &Mask, p: [f64; 2], angle: f64) -> usize {
        let (d, e) = ([angle.cos(), angle.sin()], [-angle.sin(), angle.cos()]);
        let half = g.opening / 2.0;
        let mut n = 0;
        for side in [-1.0, 1.0] {
            for s in spaced(g.fill * half, half + g.jaw_thickness, DEPTH) {
                for t in spaced(-g.finger_width / 2.0, g.finger_width / 2.0, ROWS) {
                    let q = [
                        p[0] + side * s * d[0] + t * e[0],
                        p[1] + side * s * d[1] + t * e[1],
                    ];
                    n += usize::from(on(m, q));
                }
            }
        }
        n
    }

    #[test]
    fn a_free_object_keeps_the_papers_grasp() {
        let g = Gripper::default();
        // A 40 x 16 bar alone: the paper's grasp (across its 16 px side) is already free.
        let bar = rect(180, 220, 142, 158);
        let c = bar.centroid().unwrap();
        let (p, a) = plan_grasp(&g, &identity_cal(), 0, &[bar], 0, c, FRAC_PI_2)
            .unwrap()
            .unwrap();
        assert_centred_across_y(p, a, c);
    }

    #[test]
    fn the_jaws_turn_away_from_a_neighbour() {
        let g = Gripper::default();
        let cal = identity_cal();
        // A 30 x 30 block with a neighbour 10 px below it: closing along y puts the lower
        // jaw on the neighbour; along x both jaws are free.
        let block = rect(185, 215, 135, 165);
        let neighbour = rect(170, 230, 175, 200);
        let c = block.centroid().unwrap();
        let masks = [block.clone(), neighbour.clone()];
        assert!(
            jaw_hits(&g, &neighbour, c, FRAC_PI_2) > 0,
            "the paper's grasp is blocked"
        );
        let (p, a) = plan_grasp(&g, &cal, 0, &masks, 0, c, FRAC_PI_2)
            .unwrap()
            .unwrap();
        for m in &masks {
            assert_eq!(jaw_hits(&g, m, p, a), 0, "planned {p:?} at {a}");
        }
        // Still across the block.
        assert!(on(&block, p), "{p:?}");
    }

    #[test]
    fn an_object_too_long_for_the_opening_is_grasped_across() {
        let g = Gripper::default();
        // A 100 x 20 bar with a wrong major axis: told to close along x (the 100 px side,
        // wider than the 84 px opening), the plan closes along y.
        let bar = rect(150, 250, 140, 160);
        let c = bar.centroid().unwrap();
        assert!(jaw_hits(&g, &bar, c, 0.0) > 0);
        let (p, a) = plan_grasp(
            &g,
            &identity_cal(),
            0,
            std::slice::from_ref(&bar),
            0,
            c,
            0.0,
        )
        .unwrap()
        .unwrap();
        assert_eq!(jaw_hits(&g, &bar, p, a), 0, "{p:?} {a}");
        // Turned at least two steps away from closing along the bar.
        assert!(a.abs() > 0.5, "{a}");
    }

    #[test]
    fn a_second_view_of_the_object_is_not_a_neighbour() {
        let g = Gripper::default();
        let bar = rect(180, 220, 142, 158);
        // The same bar with the table around it, under both jaws of the paper's grasp:
        // mostly the chosen mask again, so not in the way.
        let larger = rect(150, 250, 95, 205);
        let c = bar.centroid().unwrap();
        let (p, a) = plan_grasp(&g, &identity_cal(), 0, &[bar, larger], 0, c, FRAC_PI_2)
            .unwrap()
            .unwrap();
        assert_centred_across_y(p, a, c);
    }

    #[test]
    fn an_empty_mask_has_no_plan_and_bad_grippers_are_refused() {
        let g = Gripper::default();
        let empty = Mask::new(430, 350);
        assert_eq!(
            plan_grasp(&g, &identity_cal(), 0, &[empty], 0, [10.0, 10.0], 0.0).unwrap(),
            None
        );
        assert!(g.validate().is_ok());
        for bad in [
            Gripper { opening: 0.0, ..g },
            Gripper {
                finger_width: f64::NAN,
                ..g
            },
            Gripper { fill: 1.5, ..g },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
