//! A scene: background, objects with their arena poses (in z order), and the state of
//! the room light. Also the geometry every other part uses: object-frame transforms,
//! arena bounding boxes, overlap tests and random non-overlapping layouts.

use std::f64::consts::TAU;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::camera::{ARENA_H, ARENA_W};
use super::objects::{ObjectModel, object};

/// An object resting on the arena.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPose {
    /// Object identity.
    pub id: u32,
    /// Centroid x in arena px.
    pub x: f64,
    /// Centroid y in arena px.
    pub y: f64,
    /// Rotation of the object frame (radians, image coordinates y-down).
    pub angle: f64,
}

impl ObjectPose {
    pub(crate) fn model(&self) -> &'static ObjectModel {
        object(self.id)
    }

    /// Arena point -> object frame.
    #[inline]
    pub(crate) fn local_point(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle.sin_cos();
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Object frame -> arena point.
    #[inline]
    pub(crate) fn arena_point(&self, q: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle.sin_cos();
        [self.x + c * q[0] - s * q[1], self.y + s * q[0] + c * q[1]]
    }

    /// Whether an arena point is on this object's material.
    pub(crate) fn contains(&self, p: [f64; 2]) -> bool {
        let m = self.model();
        let d2 = (p[0] - self.x).powi(2) + (p[1] - self.y).powi(2);
        d2 <= m.radius * m.radius && m.inside(self.local_point(p))
    }

    /// Material points in arena coordinates.
    pub(crate) fn arena_points(&self) -> impl Iterator<Item = [f64; 2]> + '_ {
        self.model()
            .points
            .iter()
            .map(|q| self.arena_point([f64::from(q[0]), f64::from(q[1])]))
    }

    /// Arena bounding box `[x0, y0, x1, y1]` of the material.
    pub(crate) fn material_bbox(&self) -> [f64; 4] {
        let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        for p in self.arena_points() {
            b = [
                b[0].min(p[0]),
                b[1].min(p[1]),
                b[2].max(p[0]),
                b[3].max(p[1]),
            ];
        }
        [b[0] - 1.5, b[1] - 1.5, b[2] + 1.5, b[3] + 1.5]
    }

    /// Whether the material lies inside the arena (with `margin` px to spare).
    pub(crate) fn inside_arena(&self, margin: f64) -> bool {
        let b = self.material_bbox();
        b[0] >= margin
            && b[1] >= margin
            && b[2] <= f64::from(ARENA_W) - margin
            && b[3] <= f64::from(ARENA_H) - margin
    }

    /// Whether two objects' materials overlap (tested on each other's sample points).
    pub(crate) fn overlaps(&self, other: &ObjectPose) -> bool {
        let (a, b) = (self.model(), other.model());
        let d2 = (self.x - other.x).powi(2) + (self.y - other.y).powi(2);
        if d2 > (a.radius + b.radius).powi(2) {
            return false;
        }
        self.arena_points().any(|p| other.contains(p))
            || other.arena_points().any(|p| self.contains(p))
    }

    /// Smallest distance between the two materials (sample-point resolution, 0 if
    /// they overlap), or `None` if it is certainly larger than `limit`.
    pub(crate) fn gap(&self, other: &ObjectPose, limit: f64) -> Option<f64> {
        let (a, b) = (self.model(), other.model());
        let d = ((self.x - other.x).powi(2) + (self.y - other.y).powi(2)).sqrt();
        if d > a.radius + b.radius + limit {
            return None;
        }
        let theirs: Vec<[f64; 2]> = other.arena_points().collect();
        let mut best = f64::MAX;
        for p in self.arena_points() {
            for q in &theirs {
                best = best.min((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2));
            }
        }
        let g = (best.sqrt() - 2.0).max(0.0);
        (g <= limit).then_some(g)
    }
}

/// The state of the room light, shared by all cameras.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// Overall brightness.
    pub gain: f64,
    /// RGB colour of the light.
    pub tint: [f64; 3],
    /// Centre of a soft brighter spot (arena px).
    pub spot: [f64; 2],
    /// Radius of the spot.
    pub spot_radius: f64,
    /// Relative extra brightness at the spot centre.
    pub spot_strength: f64,
    /// Shadow displacement per px of object height (arena px).
    pub shadow_dir: [f64; 2],
    /// Darkness of a full shadow (0..1).
    pub shadow_strength: f64,
}

impl Light {
    /// A random plausible room light.
    pub(crate) fn random<R: Rng + ?Sized>(rng: &mut R) -> Light {
        let a = rng.random::<f64>() * TAU;
        let len = rng.random_range(0.3..0.55);
        let warm = rng.random_range(-0.04..0.04);
        Light {
            gain: rng.random_range(0.9..1.08),
            tint: [1.0 + warm, 1.0, 1.0 - warm],
            spot: [
                rng.random_range(0.0..f64::from(ARENA_W)),
                rng.random_range(0.0..f64::from(ARENA_H)),
            ],
            spot_radius: rng.random_range(120.0..260.0),
            spot_strength: rng.random_range(0.0..0.18),
            shadow_dir: [a.cos() * len, a.sin() * len],
            shadow_strength: rng.random_range(0.4..0.6),
        }
    }

    /// The same room with the lighting changed a little (a cloud, a lamp switched,
    /// someone walking past): brightness, spot and shadow direction shift.
    pub(crate) fn perturbed<R: Rng + ?Sized>(&self, rng: &mut R) -> Light {
        let mut l = *self;
        l.gain = (l.gain * rng.random_range(0.9..1.1)).clamp(0.75, 1.2);
        l.spot[0] += rng.random_range(-60.0..60.0);
        l.spot[1] += rng.random_range(-60.0..60.0);
        l.spot_strength = (l.spot_strength + rng.random_range(-0.08..0.08)).clamp(0.0, 0.3);
        let rot = rng.random_range(-0.3..0.3f64);
        let (s, c) = rot.sin_cos();
        l.shadow_dir = [
            c * l.shadow_dir[0] - s * l.shadow_dir[1],
            s * l.shadow_dir[0] + c * l.shadow_dir[1],
        ];
        l
    }
}

/// Everything needed to render a frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Background id.
    pub background: u32,
    /// Objects on the arena; later entries lie on top of earlier ones.
    pub objects: Vec<ObjectPose>,
    /// Room light.
    pub light: Light,
}

impl Scene {
    /// Whether `pose` would overlap any object other than those with ids in `ignore`.
    pub(crate) fn collides(&self, pose: &ObjectPose, ignore: &[u32]) -> bool {
        self.objects
            .iter()
            .filter(|o| o.id != pose.id && !ignore.contains(&o.id))
            .any(|o| o.overlaps(pose))
    }
}

/// A random pose for `id` inside the arena not overlapping `scene`'s objects, tried
/// `tries` times; `None` if no free spot was found.
pub(crate) fn free_pose<R: Rng + ?Sized>(
    scene: &Scene,
    id: u32,
    tries: usize,
    rng: &mut R,
) -> Option<ObjectPose> {
    let r = object(id).radius;
    for _ in 0..tries {
        let pose = ObjectPose {
            id,
            x: rng.random_range(r.min(200.0)..(f64::from(ARENA_W) - r).max(230.0)),
            y: rng.random_range(r.min(160.0)..(f64::from(ARENA_H) - r).max(190.0)),
            angle: rng.random::<f64>() * TAU,
        };
        if pose.inside_arena(3.0) && !scene.collides(&pose, &[]) {
            return Some(pose);
        }
    }
    None
}

/// Places the objects `ids` at random non-overlapping poses (objects that find no
/// free spot are left out).
pub(crate) fn random_layout<R: Rng + ?Sized>(scene: &mut Scene, ids: &[u32], rng: &mut R) {
    for &id in ids {
        if let Some(p) = free_pose(scene, id, 200, rng) {
            scene.objects.push(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn transforms_round_trip_and_layouts_do_not_overlap() {
        let p = ObjectPose {
            id: 3,
            x: 100.0,
            y: 80.0,
            angle: 0.7,
        };
        let q = p.local_point([120.0, 60.0]);
        let r = p.arena_point(q);
        assert!((r[0] - 120.0).abs() < 1e-9 && (r[1] - 60.0).abs() < 1e-9);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut scene = Scene {
            background: 0,
            objects: vec![],
            light: Light::random(&mut rng),
        };
        random_layout(&mut scene, &[0, 1, 2, 3, 4, 5, 6, 7], &mut rng);
        assert_eq!(scene.objects.len(), 8);
        for (i, a) in scene.objects.iter().enumerate() {
            assert!(a.inside_arena(0.0));
            for b in &scene.objects[i + 1..] {
                assert!(!a.overlaps(b));
            }
        }
    }
}
