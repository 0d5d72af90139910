//! Pick-and-place physics with the paper's error modes, and the automatic reset.
//!
//! The gripper is a parallel jaw of fixed opening that descends vertically at the
//! pick point, rotated so its jaws close along `angle`, and then closes by a fixed
//! amount. What happens follows from the geometry of the object material between and
//! under the jaws, plus configured randomness:
//! - no material in the jaw band: nothing moves ([`PickOutcome::Nothing`]);
//! - a jaw lands on an object, the material is thinner than the closed gap, or the
//!   grasp fails: a missed grasp that may nudge the object a few px / degrees;
//! - otherwise the grasp succeeds with probability `(1 - miss_rate) * quality`, where
//!   `quality` falls with the distance of the object's centroid from the jaw line
//!   (torque), with poor jaw contact and with a fit too tight for the opening, so a
//!   PCA-aligned grasp at the centroid works best;
//! - a neighbour caught between the jaws is lifted too, and a neighbour within
//!   `drag_radius` is dragged along with probability `drag_rate`;
//! - the placed object lands at a random pose near the place point inside the arena.

use std::f64::consts::{PI, TAU};

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::camera::{ARENA_H, ARENA_W};
use super::rng::{gauss, smoothstep};
use super::scene::{ObjectPose, Scene};

/// Gripper geometry and error-mode rates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PickPhysics {
    /// Distance between the open jaws (arena px).
    pub gripper_opening: f64,
    /// Width of each jaw, across the closing direction (arena px).
    pub finger_width: f64,
    /// Thickness of each jaw along the closing direction (arena px).
    pub jaw_thickness: f64,
    /// Gap left between the jaws after the fixed closing motion; thinner material
    /// slips through (arena px).
    pub closed_gap: f64,
    /// Probability that a geometrically perfect grasp still fails.
    pub miss_rate: f64,
    /// Probability that a missed grasp nudges the object.
    pub nudge_rate: f64,
    /// Largest nudge translation (px); nudges are 1/4..1 of it.
    pub nudge_px: f64,
    /// Largest nudge rotation (degrees); nudges are 1/4..1 of it.
    pub nudge_deg: f64,
    /// Probability that a neighbour close to a grasped object is dragged along.
    pub drag_rate: f64,
    /// Neighbours with material within this distance of the grasped object can be dragged.
    pub drag_radius: f64,
    /// Fraction of dragged neighbours that are lifted with the object (the rest are
    /// pulled some px and left behind).
    pub drag_lift_fraction: f64,
    /// Standard deviation of the landing position around the place point (px).
    pub place_jitter: f64,
}

impl Default for PickPhysics {
    fn default() -> Self {
        PickPhysics {
            gripper_opening: 84.0,
            finger_width: 14.0,
            jaw_thickness: 6.0,
            closed_gap: 7.0,
            miss_rate: 0.15,
            nudge_rate: 0.7,
            nudge_px: 8.0,
            nudge_deg: 10.0,
            drag_rate: 0.3,
            drag_radius: 10.0,
            drag_lift_fraction: 0.35,
            place_jitter: 4.0,
        }
    }
}

/// What really happened in a pick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum PickOutcome {
    /// The jaws closed on nothing; nothing moved.
    Nothing,
    /// The grasp failed; the object stayed, possibly nudged a little.
    Missed {
        /// Whether the object was displaced.
        nudged: bool,
    },
    /// One object was lifted.
    Grasped,
    /// An object was lifted and a neighbour moved with it (dragged or lifted too).
    GraspedWithNeighbour,
}

/// Why a pick that touched material lifted nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissCause {
    /// A jaw came down on the object with the most material between the jaws: at this
    /// angle and point it does not fit in the opening.
    TooWide,
    /// A jaw came down on a neighbour of the object between the jaws.
    JawOnNeighbour,
    /// Nothing lay between the jaws, but a jaw came down on an object beside them.
    JawBeside,
    /// The material between the jaws was thinner than the closed jaws' gap.
    TooThin,
    /// The jaws closed on it where they give no hold: a grasp quality of 0 (far off its
    /// centre, too little contact, or too wide a span for the opening).
    NoGrip,
    /// The grasp had some quality and slipped (the random miss, likelier the worse the
    /// grasp).
    Slipped,
}

impl MissCause {
    /// Every cause, in the order reports list them.
    pub const ALL: [MissCause; 6] = [
        MissCause::TooWide,
        MissCause::JawOnNeighbour,
        MissCause::JawBeside,
        MissCause::TooThin,
        MissCause::NoGrip,
        MissCause::Slipped,
    ];

    /// The cause's name in tags and reports (`too_wide`, `jaw_on_neighbour`, ...).
    pub fn name(self) -> &'static str {
        match self {
            MissCause::TooWide => "too_wide",
            MissCause::JawOnNeighbour => "jaw_on_neighbour",
            MissCause::JawBeside => "jaw_beside",
            MissCause::TooThin => "too_thin",
            MissCause::NoGrip => "no_grip",
            MissCause::Slipped => "slipped",
        }
    }

    /// The cause of a name given by [`MissCause::name`].
    pub fn from_name(name: &str) -> Option<MissCause> {
        MissCause::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// Report of one pick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PickReport {
    /// The error mode.
    pub outcome: PickOutcome,
    /// The object the jaws acted on (grasped, missed or nudged), if any.
    pub object: Option<u32>,
    /// The neighbour that moved with it, if any.
    pub dragged: Option<u32>,
    /// Whether the dragged neighbour was lifted (else it was pulled and left behind).
    pub neighbour_lifted: bool,
    /// Whether that neighbour was caught between the jaws (lifted by geometry, not chance).
    pub neighbour_clamped: bool,
    /// Geometric grasp quality in [0, 1] (1: centred, good contact, good fit).
    pub quality: f64,
    /// Whether the room light changed during this action.
    pub lighting_changed: bool,
    /// Why a pick that touched material lifted nothing (`None` when it lifted an object or
    /// touched nothing).
    #[serde(default)]
    pub miss: Option<MissCause>,
}

impl PickReport {
    pub(crate) fn nothing() -> Self {
        PickReport {
            outcome: PickOutcome::Nothing,
            object: None,
            dragged: None,
            neighbour_lifted: false,
            neighbour_clamped: false,
            quality: 0.0,
            lighting_changed: false,
            miss: None,
        }
    }
}

/// Report of one place.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlaceReport {
    /// Where the held object landed (`None` if nothing was held).
    pub placed: Option<ObjectPose>,
    /// Where a neighbour lifted with it landed.
    pub passenger: Option<ObjectPose>,
    /// Whether it had to land on top of another object (no free spot nearby).
    pub on_top: bool,
    /// Whether the room light changed during this action.
    pub lighting_changed: bool,
    /// Whether the automatic reset is now due (see `World::maintain`).
    pub reset_due: bool,
}

/// Objects held by the gripper: the grasped one and possibly a lifted neighbour,
/// with poses as they were on the table.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Held {
    pub(crate) object: ObjectPose,
    pub(crate) passenger: Option<ObjectPose>,
}

/// Per-object material found around the gripper.
struct Contact {
    index: usize,
    between: usize,
    under_jaw: bool,
    s_min: f64,
    s_max: f64,
    rows: u32,
}

/// Executes a pick on `scene`. On success the lifted objects are removed from the
/// scene and returned as [`Held`].
pub(crate) fn pick<R: Rng + ?Sized>(
    scene: &mut Scene,
    x: f64,
    y: f64,
    angle: f64,
    phys: &PickPhysics,
    rng: &mut R,
) -> (PickReport, Option<Held>) {
    let (su, cu) = angle.sin_cos();
    let half = phys.gripper_opening / 2.0;
    let reach = half + phys.jaw_thickness;
    let hw = phys.finger_width / 2.0;
    let nrows = ((phys.finger_width / 2.0).ceil() as u32).clamp(1, 31);
    let mut contacts = Vec::new();
    for (index, o) in scene.objects.iter().enumerate() {
        let m = o.model();
        if ((o.x - x).powi(2) + (o.y - y).powi(2)).sqrt() > m.radius + reach + hw {
            continue;
        }
        let mut c = Contact {
            index,
            between: 0,
            under_jaw: false,
            s_min: f64::MAX,
            s_max: f64::MIN,
            rows: 0,
        };
        for p in o.arena_points() {
            let (dx, dy) = (p[0] - x, p[1] - y);
            let s = dx * cu + dy * su;
            let t = -dx * su + dy * cu;
            if t.abs() > hw || s.abs() > reach {
                continue;
            }
            if s.abs() <= half {
                c.between += 1;
                c.s_min = c.s_min.min(s);
                c.s_max = c.s_max.max(s);
                let row = (((t + hw) / phys.finger_width) * f64::from(nrows))
                    .floor()
                    .clamp(0.0, f64::from(nrows - 1));
                c.rows |= 1 << (row as u32);
            } else {
                c.under_jaw = true;
            }
        }
        if c.between > 0 || c.under_jaw {
            contacts.push(c);
        }
    }
    if contacts.is_empty() {
        return (PickReport::nothing(), None);
    }
    // The object the gripper mostly acts on: most material between the jaws.
    let main = contacts
        .iter()
        .max_by_key(|c| (c.between, usize::MAX - c.index))
        .expect("non-empty; this is a bug");
    let main_index = main.index;
    let main_between = main.between;
    let main_id = scene.objects[main_index].id;

    let missed = |scene: &mut Scene, rng: &mut R, index: usize, quality: f64, cause| {
        let id = scene.objects[index].id;
        let nudged = rng.random::<f64>() < phys.nudge_rate && nudge(scene, index, angle, phys, rng);
        let report = PickReport {
            outcome: PickOutcome::Missed { nudged },
            object: Some(id),
            quality,
            miss: Some(cause),
            ..PickReport::nothing()
        };
        (report, None)
    };

    if let Some(hit) = contacts
        .iter()
        .filter(|c| c.under_jaw)
        .max_by_key(|c| (c.index == main_index, c.index))
    {
        // A jaw came down on material (the object itself if it is too wide this way,
        // or a neighbour): the gripper cannot close, and what it hit may be pushed.
        let cause = if main_between == 0 {
            MissCause::JawBeside
        } else if hit.index == main_index {
            MissCause::TooWide
        } else {
            MissCause::JawOnNeighbour
        };
        return missed(scene, rng, hit.index, 0.0, cause);
    }
    let clamped: Vec<&Contact> = contacts.iter().filter(|c| c.between > 0).collect();
    let s_min = clamped.iter().map(|c| c.s_min).fold(f64::MAX, f64::min) - 1.0;
    let s_max = clamped.iter().map(|c| c.s_max).fold(f64::MIN, f64::max) + 1.0;
    let width = s_max - s_min;
    if width < phys.closed_gap {
        return missed(scene, rng, main_index, 0.0, MissCause::TooThin);
    }

    // Grasp quality of the main object.
    let o = scene.objects[main_index];
    let (dx, dy) = (o.x - x, o.y - y);
    let t_c = -dx * su + dy * cu;
    let (t_lo, t_hi) = o
        .arena_points()
        .map(|p| -(p[0] - x) * su + (p[1] - y) * cu)
        .fold((f64::MAX, f64::MIN), |(a, b), t| (a.min(t), b.max(t)));
    let half_len = ((t_hi - t_lo) / 2.0).max(1.0);
    let f_center = 1.0 - smoothstep(0.25, 0.9, t_c.abs() / half_len);
    let coverage = f64::from(main.rows.count_ones()) / f64::from(nrows);
    let f_cov = smoothstep(0.15, 0.55, coverage);
    let f_fit = 1.0 - smoothstep(0.88, 1.0, width / phys.gripper_opening);
    let quality = f_center * f_cov * f_fit;
    if rng.random::<f64>() >= (1.0 - phys.miss_rate) * quality {
        let cause = if quality > 0.0 {
            MissCause::Slipped
        } else {
            MissCause::NoGrip
        };
        return missed(scene, rng, main_index, quality, cause);
    }

    // Success: the main object and anything clamped with it leave the table.
    let mut report = PickReport {
        outcome: PickOutcome::Grasped,
        object: Some(main_id),
        quality,
        ..PickReport::nothing()
    };
    let other_clamped: Option<usize> = clamped
        .iter()
        .filter(|c| c.index != main_index)
        .max_by_key(|c| c.between)
        .map(|c| c.index);
    let mut passenger_index = other_clamped;
    let mut dragged_index = None;
    if passenger_index.is_none() {
        let near: Option<(usize, f64)> = scene
            .objects
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != main_index)
            .filter_map(|(i, n)| o.gap(n, phys.drag_radius).map(|g| (i, g)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = near
            && rng.random::<f64>() < phys.drag_rate
        {
            if rng.random::<f64>() < phys.drag_lift_fraction {
                passenger_index = Some(i);
            } else {
                dragged_index = Some(i);
            }
        }
    }
    if let Some(i) = dragged_index
        && drag(scene, i, main_index, [x, y], rng)
    {
        report.outcome = PickOutcome::GraspedWithNeighbour;
        report.dragged = Some(scene.objects[i].id);
    }
    let passenger = passenger_index.map(|i| {
        report.outcome = PickOutcome::GraspedWithNeighbour;
        report.dragged = Some(scene.objects[i].id);
        report.neighbour_lifted = true;
        report.neighbour_clamped = other_clamped.is_some();
        scene.objects[i]
    });
    let held = Held {
        object: o,
        passenger,
    };
    scene
        .objects
        .retain(|p| p.id != main_id && Some(p.id) != passenger.map(|q| q.id));
    (report, Some(held))
}

/// Moves object `index` a few px / degrees (a jaw brushing it). Returns whether it
/// moved: when the first direction is blocked by the arena wall or a neighbour, the
/// push glances off in another direction.
fn nudge<R: Rng + ?Sized>(
    scene: &mut Scene,
    index: usize,
    angle: f64,
    phys: &PickPhysics,
    rng: &mut R,
) -> bool {
    let orig = scene.objects[index];
    // An object resting on another may keep resting on it.
    let under = resting_on(scene, index);
    let dist = phys.nudge_px * rng.random_range(0.25..1.0);
    let rot = phys.nudge_deg.to_radians()
        * rng.random_range(0.25..1.0)
        * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    // Mostly pushed along the closing direction, either way.
    let first = angle + if rng.random_bool(0.5) { 0.0 } else { PI } + rng.random_range(-0.6..0.6);
    // Try twelve directions at full, half and quarter distance.
    for k in 0..36 {
        let dir = first + PI * f64::from(k % 12) / 6.0;
        let f = [1.0, 0.5, 0.25][k as usize / 12];
        let p = ObjectPose {
            x: orig.x + dir.cos() * dist * f,
            y: orig.y + dir.sin() * dist * f,
            angle: orig.angle + rot * f,
            ..orig
        };
        if p.inside_arena(0.0) && !scene.collides(&p, &under) {
            scene.objects[index] = p;
            return true;
        }
    }
    // Boxed in: it can still turn in place.
    let p = ObjectPose {
        angle: orig.angle + rot,
        ..orig
    };
    if p.inside_arena(0.0) && !scene.collides(&p, &under) {
        scene.objects[index] = p;
        return true;
    }
    false
}

/// Ids of the objects that object `index` already overlaps (it was dropped on them).
fn resting_on(scene: &Scene, index: usize) -> Vec<u32> {
    let o = scene.objects[index];
    scene
        .objects
        .iter()
        .filter(|n| n.id != o.id && n.overlaps(&o))
        .map(|n| n.id)
        .collect()
}

/// Pulls neighbour `index` towards the grasp as the grasped object leaves. Returns
/// whether it moved.
fn drag<R: Rng + ?Sized>(
    scene: &mut Scene,
    index: usize,
    main: usize,
    grasp: [f64; 2],
    rng: &mut R,
) -> bool {
    let orig = scene.objects[index];
    let mut ignore = resting_on(scene, index);
    ignore.push(scene.objects[main].id);
    let (dx, dy) = (grasp[0] - orig.x, grasp[1] - orig.y);
    let d = (dx * dx + dy * dy).sqrt().max(1e-6);
    let dist = rng.random_range(6.0..22.0f64).min(d).max(4.0);
    let rot = rng.random_range(-0.3..0.3);
    let base = dy.atan2(dx);
    for k in 0..21 {
        let f = [1.0, 0.6, 0.3][k / 7];
        let dir = base + [0.0, 0.4, -0.4, 0.8, -0.8, 1.2, -1.2][k % 7];
        let p = ObjectPose {
            x: orig.x + dir.cos() * dist * f,
            y: orig.y + dir.sin() * dist * f,
            angle: orig.angle + rot * f,
            ..orig
        };
        if p.inside_arena(0.0) && !scene.collides(&p, &ignore) {
            scene.objects[index] = p;
            return true;
        }
    }
    false
}

/// Drops the held objects near `(x, y)` at a random pose. Returns the landed poses
/// and whether the main object had to land on top of another one.
pub(crate) fn place<R: Rng + ?Sized>(
    scene: &mut Scene,
    held: Held,
    x: f64,
    y: f64,
    phys: &PickPhysics,
    rng: &mut R,
) -> (ObjectPose, Option<ObjectPose>, bool) {
    let target = [
        x + gauss(rng) * phys.place_jitter,
        y + gauss(rng) * phys.place_jitter,
    ];
    let rot = rng.random::<f64>() * TAU;
    let main = ObjectPose {
        x: target[0],
        y: target[1],
        angle: held.object.angle + rot,
        ..held.object
    };
    let (main, on_top) = settle(scene, main, rng);
    scene.objects.push(main);
    let passenger = held.passenger.map(|p| {
        // The neighbour keeps its offset from the grasped object, rotated with it.
        let (dx, dy) = (p.x - held.object.x, p.y - held.object.y);
        let (s, c) = rot.sin_cos();
        let q = ObjectPose {
            x: main.x + c * dx - s * dy,
            y: main.y + s * dx + c * dy,
            angle: p.angle + rot,
            ..p
        };
        let (q, _) = settle(scene, q, rng);
        scene.objects.push(q);
        q
    });
    (main, passenger, on_top)
}

/// Moves a dropped object inside the arena and, if it lands on another one, lets it
/// slide to a free spot nearby; returns the pose and whether it stays on top of another.
fn settle<R: Rng + ?Sized>(scene: &Scene, mut p: ObjectPose, rng: &mut R) -> (ObjectPose, bool) {
    let (cx, cy) = (f64::from(ARENA_W) / 2.0, f64::from(ARENA_H) / 2.0);
    for _ in 0..200 {
        if p.inside_arena(1.0) {
            break;
        }
        // Step towards the centre until the whole object is inside the arena.
        let (dx, dy) = (cx - p.x, cy - p.y);
        let d = (dx * dx + dy * dy).sqrt().max(1e-6);
        p.x += dx / d * 2.0;
        p.y += dy / d * 2.0;
    }
    if !scene.collides(&p, &[]) {
        return (p, false);
    }
    for k in 0..40 {
        let r = 4.0 + f64::from(k) * 2.0;
        let a = rng.random::<f64>() * TAU;
        let q = ObjectPose {
            x: p.x + r * a.cos(),
            y: p.y + r * a.sin(),
            ..p
        };
        if q.inside_arena(1.0) && !scene.collides(&q, &[]) {
            return (q, false);
        }
    }
    (p, true)
}

/// The paper's automatic reset: the closed gripper sweeps from `sweeps` random points
/// on the arena boundary to its centre, pushing the objects it meets.
pub(crate) fn reset_sweeps<R: Rng + ?Sized>(scene: &mut Scene, sweeps: usize, rng: &mut R) {
    let (w, h) = (f64::from(ARENA_W), f64::from(ARENA_H));
    let centre = [w / 2.0, h / 2.0];
    let pusher = 9.0;
    let step = 2.0;
    for _ in 0..sweeps {
        let t = rng.random::<f64>() * 2.0 * (w + h);
        let start = if t < w {
            [t, 0.0]
        } else if t < w + h {
            [w, t - w]
        } else if t < 2.0 * w + h {
            [t - w - h, h]
        } else {
            [0.0, t - 2.0 * w - h]
        };
        let (dx, dy) = (centre[0] - start[0], centre[1] - start[1]);
        let len = (dx * dx + dy * dy).sqrt();
        let dir = [dx / len, dy / len];
        let n = (len / step) as usize;
        for k in 0..=n {
            let c = [
                start[0] + dir[0] * step * k as f64,
                start[1] + dir[1] * step * k as f64,
            ];
            for i in 0..scene.objects.len() {
                let o = scene.objects[i];
                if ((o.x - c[0]).powi(2) + (o.y - c[1]).powi(2)).sqrt() > o.model().radius + pusher
                {
                    continue;
                }
                let touching = o
                    .arena_points()
                    .any(|p| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) <= pusher * pusher);
                if !touching {
                    continue;
                }
                // Pushed along the sweep; an off-centre contact also turns it.
                let lever = (o.x - c[0]) * dir[1] - (o.y - c[1]) * dir[0];
                let turn = -(lever / o.model().radius.max(1.0)) * 0.03;
                let moved = ObjectPose {
                    x: o.x + dir[0] * step,
                    y: o.y + dir[1] * step,
                    angle: o.angle + turn,
                    ..o
                };
                scene.objects[i] = keep_inside(moved, o);
                shove_chain(scene, i, 8);
            }
        }
    }
}

/// Returns `p` if it is inside the arena, else `fallback` (the arena wall stops it).
fn keep_inside(p: ObjectPose, fallback: ObjectPose) -> ObjectPose {
    if p.inside_arena(0.0) { p } else { fallback }
}

/// Resolves overlaps caused by moving object `i` by shoving the others away.
fn shove_chain(scene: &mut Scene, i: usize, depth: usize) {
    if depth == 0 {
        return;
    }
    let o = scene.objects[i];
    for j in 0..scene.objects.len() {
        if j == i {
            continue;
        }
        let n = scene.objects[j];
        if !o.overlaps(&n) {
            continue;
        }
        let (dx, dy) = (n.x - o.x, n.y - o.y);
        let d = (dx * dx + dy * dy).sqrt().max(1e-6);
        let mut moved = n;
        for _ in 0..6 {
            moved.x += dx / d * 2.0;
            moved.y += dy / d * 2.0;
            if !o.overlaps(&moved) {
                break;
            }
        }
        scene.objects[j] = keep_inside(moved, n);
        shove_chain(scene, j, depth - 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Light;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn lone(id: u32) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        Scene {
            background: 0,
            objects: vec![ObjectPose {
                id,
                x: 215.0,
                y: 175.0,
                angle: 0.3,
            }],
            light: Light::random(&mut rng),
        }
    }

    #[test]
    fn pick_on_empty_table_moves_nothing() {
        let mut s = lone(0);
        let before = s.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (r, held) = pick(&mut s, 20.0, 20.0, 0.0, &PickPhysics::default(), &mut rng);
        assert_eq!(r.outcome, PickOutcome::Nothing);
        assert!(held.is_none());
        assert_eq!(s, before);
    }

    /// The material point with the least x among those within `band` px of row `y` (or of
    /// any row when `y` is `None`).
    fn leftmost(o: &ObjectPose, y: Option<f64>, band: f64) -> Option<[f64; 2]> {
        o.arena_points()
            .filter(|p| y.is_none_or(|y| (p[1] - y).abs() <= band))
            .min_by(|a, b| a[0].total_cmp(&b[0]))
    }

    #[test]
    fn a_miss_says_why_the_jaws_did_not_hold() {
        let phys = PickPhysics::default();
        let half = phys.gripper_opening / 2.0;
        let jaw_mid = half + phys.jaw_thickness / 2.0;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut too_wide, mut neighbour, mut checked, mut thin) = (0, 0, 0, 0);
        for id in 0..36 {
            let s = lone(id);
            let o = s.objects[0];
            // The right jaw (closing along x) lands on the object's leftmost point with
            // nothing between the jaws.
            let l = leftmost(&o, None, 0.0).unwrap();
            let (r, held) = pick(&mut s.clone(), l[0] - jaw_mid, l[1], 0.0, &phys, &mut rng);
            assert!(held.is_none(), "id {id}: {r:?}");
            assert_eq!(r.miss, Some(MissCause::JawBeside), "id {id}: {r:?}");
            assert_eq!((r.object, r.quality), (Some(o.id), 0.0), "id {id}");
            // The same point just between the jaws, the right jaw on the material
            // beyond it: the object does not fit in the opening.
            let l = leftmost(&o, Some(o.y), 0.5).unwrap();
            let (r, _) = pick(
                &mut s.clone(),
                l[0] - half + 2.0,
                l[1],
                0.0,
                &phys,
                &mut rng,
            );
            if r.miss == Some(MissCause::TooWide) {
                too_wide += 1;
                assert_eq!(r.object, Some(o.id), "id {id}");
            }
            // Only the object's topmost tip between the jaws (closing along x, the jaws'
            // width reaching just past it): too thin to hold.
            let top = o
                .arena_points()
                .min_by(|a, b| a[1].total_cmp(&b[1]))
                .unwrap();
            let (r, _) = pick(
                &mut s.clone(),
                top[0],
                top[1] - phys.finger_width / 2.0 + 0.5,
                0.0,
                &phys,
                &mut rng,
            );
            if r.miss == Some(MissCause::TooThin) {
                thin += 1;
                assert_eq!((r.object, r.quality), (Some(o.id), 0.0), "id {id}");
            }
            // Centred on an object that fits the opening, a neighbour under the right jaw.
            let fits = o.arena_points().all(|p| {
                (p[1] - o.y).abs() > phys.finger_width / 2.0 || (p[0] - o.x).abs() <= half
            });
            if fits {
                checked += 1;
                let b0 = ObjectPose {
                    id: (id + 7) % 36,
                    ..o
                };
                let lb = leftmost(&b0, None, 0.0).unwrap();
                let b = ObjectPose {
                    x: b0.x + o.x + jaw_mid - lb[0],
                    y: b0.y + o.y - lb[1],
                    ..b0
                };
                let mut two = s.clone();
                two.objects.push(b);
                let (r, held) = pick(&mut two, o.x, o.y, 0.0, &phys, &mut rng);
                assert!(held.is_none(), "id {id}: {r:?}");
                if r.miss == Some(MissCause::JawOnNeighbour) {
                    neighbour += 1;
                    assert_eq!(r.object, Some(b.id), "the pushed one is the neighbour");
                }
            }
        }
        assert!(too_wide >= 30, "{too_wide} of 36 too wide");
        assert!(thin >= 18, "{thin} of 36 too thin");
        assert!(checked >= 10, "{checked} objects fit the opening");
        assert_eq!(neighbour, checked, "a jaw on the neighbour each time");

        // Over random picks near objects: a cause exactly when the jaws touched material
        // and lifted nothing; a quality above 0 only for what slipped (or was lifted).
        let mut seen = std::collections::BTreeSet::new();
        for k in 0..2000 {
            let mut s = lone(k % 36);
            let o = s.objects[0];
            let (x, y) = (
                o.x + rng.random_range(-60.0..60.0),
                o.y + rng.random_range(-60.0..60.0),
            );
            let (r, _) = pick(&mut s, x, y, rng.random_range(-PI..PI), &phys, &mut rng);
            let missed = matches!(r.outcome, PickOutcome::Missed { .. });
            assert_eq!(r.miss.is_some(), missed, "{r:?}");
            if let Some(c) = r.miss {
                assert_eq!(c == MissCause::Slipped, r.quality > 0.0, "{r:?}");
                assert_eq!(MissCause::from_name(c.name()), Some(c));
                seen.insert(c.name());
            }
        }
        for c in ["too_wide", "jaw_beside", "no_grip", "slipped"] {
            assert!(seen.contains(c), "{c} never happened: {seen:?}");
        }
    }

    #[test]
    fn centred_grasps_beat_off_centre_ones() {
        let phys = PickPhysics {
            miss_rate: 0.0,
            ..PickPhysics::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (mut good, mut bad) = (0.0, 0.0);
        for id in 0..36 {
            let s = lone(id);
            let o = s.objects[0];
            // Closing across the minor axis through the centroid (from the material PCA).
            let pts: Vec<[f64; 2]> = o.arena_points().collect();
            let n = pts.len() as f64;
            let (mx, my) = (
                pts.iter().map(|p| p[0]).sum::<f64>() / n,
                pts.iter().map(|p| p[1]).sum::<f64>() / n,
            );
            let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
            for p in &pts {
                sxx += (p[0] - mx).powi(2);
                syy += (p[1] - my).powi(2);
                sxy += (p[0] - mx) * (p[1] - my);
            }
            let major = 0.5 * (2.0 * sxy).atan2(sxx - syy);
            let (r, _) = pick(&mut s.clone(), mx, my, major + PI / 2.0, &phys, &mut rng);
            good += r.quality;
            let (r, _) = pick(
                &mut s.clone(),
                mx + major.cos() * 0.4 * o.model().size,
                my + major.sin() * 0.4 * o.model().size,
                major + PI / 2.0,
                &phys,
                &mut rng,
            );
            bad += r.quality;
        }
        assert!(good > 30.0 * 0.6, "ideal grasps quality {good}");
        assert!(good > bad + 5.0, "good {good} bad {bad}");
    }

    #[test]
    fn place_puts_object_back_inside_arena() {
        let mut s = lone(5);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let held = Held {
            object: s.objects.pop().unwrap(),
            passenger: None,
        };
        let (p, _, _) = place(&mut s, held, 2.0, 400.0, &PickPhysics::default(), &mut rng);
        assert!(p.inside_arena(0.0));
        assert_eq!(s.objects.len(), 1);
    }
}

#[cfg(test)]
mod rate_tests {
    use super::*;
    use crate::scene::Light;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn perfect_grasps_fail_at_the_miss_rate() {
        let phys = PickPhysics::default();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let light = Light::random(&mut rng);
        let (mut n, mut miss) = (0u32, 0u32);
        for k in 0..3000 {
            let mut s = Scene {
                background: 0,
                objects: vec![ObjectPose {
                    id: 0,
                    x: 215.0,
                    y: 175.0,
                    angle: 0.0,
                }],
                light,
            };
            // Object 0 closed across its short side (vary the angle to find a quality-1 grasp).
            let (r, _) = pick(
                &mut s,
                215.0,
                175.0,
                f64::from(k % 2) * FRAC_PI_2,
                &phys,
                &mut rng,
            );
            if r.quality >= 0.999 {
                n += 1;
                miss += u32::from(matches!(r.outcome, PickOutcome::Missed { .. }));
            }
        }
        let rate = f64::from(miss) / f64::from(n);
        eprintln!("n {n} miss {miss} rate {rate}");
        assert!(
            n > 1000 && (rate - phys.miss_rate).abs() < 0.03,
            "n {n} rate {rate}"
        );
    }
}
