//! The simulated tabletop world: a [`Scene`] plus the robot (pick, place, reset,
//! background changes), lighting changes between actions, the camera rig, and
//! ground truth. Deterministic from its seed.

use commonfate_proto::mask::Mask;
use image::RgbImage;
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::camera::{NUM_CAMERAS, rig};
use super::objects::object_ids;
use super::physics::{self, Held, PickPhysics, PickReport, PlaceReport};
use super::render::{self, Noise};
use super::rng::derive;
use super::scene::{Light, ObjectPose, Scene, random_layout};
use super::textures::{NUM_BACKGROUNDS, background_ids};
use super::{SimError, Split};

/// Configuration of a simulated world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Gripper geometry and error-mode rates.
    pub physics: PickPhysics,
    /// Probability that the room light changes during a pick or a place.
    pub lighting_change_rate: f64,
    /// Sensor-noise standard deviation (0..255 units, before each camera's own scale).
    pub noise_sigma: f64,
    /// Which object identities populate the arena.
    pub objects: Split,
    /// Which backgrounds the arena uses.
    pub backgrounds: Split,
    /// Fewest objects on the arena.
    pub min_objects: usize,
    /// Most objects on the arena.
    pub max_objects: usize,
    /// An automatic reset is due every this many interactions (0 = never).
    pub reset_interval: u32,
    /// The background changes every this many interactions (0 = never).
    pub background_interval: u32,
    /// Every this many interactions a person swaps the objects on the arena for a new
    /// draw of `min_objects..=max_objects` identities of the split, at random free poses
    /// (0 = never: the world keeps the objects it was made with).
    pub object_interval: u32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            physics: PickPhysics::default(),
            lighting_change_rate: 0.05,
            noise_sigma: 2.5,
            objects: Split::Train,
            backgrounds: Split::Train,
            min_objects: 4,
            max_objects: 8,
            reset_interval: 25,
            background_interval: 200,
            object_interval: 0,
        }
    }
}

impl WorldConfig {
    /// Checks that rates are probabilities, lengths positive and counts consistent.
    pub fn validate(&self) -> Result<(), SimError> {
        let p = &self.physics;
        let rates = [
            ("physics.miss_rate", p.miss_rate),
            ("physics.nudge_rate", p.nudge_rate),
            ("physics.drag_rate", p.drag_rate),
            ("physics.drag_lift_fraction", p.drag_lift_fraction),
            ("lighting_change_rate", self.lighting_change_rate),
        ];
        for (name, v) in rates {
            if !(0.0..=1.0).contains(&v) {
                return Err(SimError::InvalidConfig(format!(
                    "{name} = {v} is not a probability in [0, 1]"
                )));
            }
        }
        let lengths = [
            ("physics.gripper_opening", p.gripper_opening),
            ("physics.finger_width", p.finger_width),
            ("physics.jaw_thickness", p.jaw_thickness),
        ];
        for (name, v) in lengths {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::InvalidConfig(format!(
                    "{name} = {v} must be positive"
                )));
            }
        }
        let nonneg = [
            ("physics.closed_gap", p.closed_gap),
            ("physics.nudge_px", p.nudge_px),
            ("physics.nudge_deg", p.nudge_deg),
            ("physics.drag_radius", p.drag_radius),
            ("physics.place_jitter", p.place_jitter),
            ("noise_sigma", self.noise_sigma),
        ];
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::InvalidConfig(format!(
                    "{name} = {v} must be >= 0"
                )));
            }
        }
        let pool = object_ids(self.objects).len();
        if self.min_objects == 0 || self.min_objects > self.max_objects || self.max_objects > pool {
            return Err(SimError::InvalidConfig(format!(
                "object count range {}..={} must be non-empty, start at 1 or more and fit the {} {} objects",
                self.min_objects, self.max_objects, pool, self.objects
            )));
        }
        Ok(())
    }

    /// A usable configuration close to this one: rates clamped to [0, 1], lengths to
    /// sensible values, the object range ordered and fitted to the pool.
    fn sanitized(&self) -> WorldConfig {
        let mut c = self.clone();
        let d = PickPhysics::default();
        let prob = |v: f64| {
            if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            }
        };
        let pos = |v: f64, dflt: f64| if v.is_finite() && v > 0.0 { v } else { dflt };
        let nonneg = |v: f64| if v.is_finite() { v.max(0.0) } else { 0.0 };
        let p = &mut c.physics;
        p.miss_rate = prob(p.miss_rate);
        p.nudge_rate = prob(p.nudge_rate);
        p.drag_rate = prob(p.drag_rate);
        p.drag_lift_fraction = prob(p.drag_lift_fraction);
        p.gripper_opening = pos(p.gripper_opening, d.gripper_opening);
        p.finger_width = pos(p.finger_width, d.finger_width);
        p.jaw_thickness = pos(p.jaw_thickness, d.jaw_thickness);
        p.closed_gap = nonneg(p.closed_gap);
        p.nudge_px = nonneg(p.nudge_px);
        p.nudge_deg = nonneg(p.nudge_deg);
        p.drag_radius = nonneg(p.drag_radius);
        p.place_jitter = nonneg(p.place_jitter);
        c.lighting_change_rate = prob(c.lighting_change_rate);
        c.noise_sigma = nonneg(c.noise_sigma);
        let pool = object_ids(c.objects).len();
        let (lo, hi) = (
            c.min_objects.min(c.max_objects),
            c.min_objects.max(c.max_objects),
        );
        c.max_objects = hi.clamp(1, pool);
        c.min_objects = lo.clamp(1, c.max_objects);
        c
    }
}

/// What [`World::maintain`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Maintenance {
    /// The automatic reset ran.
    pub reset: bool,
    /// The background was changed to this id.
    pub background: Option<u32>,
    /// The objects were swapped for a new draw.
    #[serde(default)]
    pub objects_swapped: bool,
}

/// Counts of what really happened, for label-quality accounting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PickStats {
    /// Picks that touched nothing.
    pub nothing: u64,
    /// Missed grasps that left the object in place.
    pub missed: u64,
    /// Missed grasps that nudged the object.
    pub nudged: u64,
    /// Clean single-object grasps.
    pub grasped: u64,
    /// Grasps where a neighbour moved too.
    pub with_neighbour: u64,
}

/// The simulated tabletop. Cloning copies the whole state, random stream included, so a
/// clone evolves exactly like the original under the same calls.
#[derive(Clone, Debug)]
pub struct World {
    config: WorldConfig,
    seed: u64,
    rng: ChaCha8Rng,
    scene: Scene,
    held: Option<Held>,
    interactions: u64,
    captures: u64,
    maintained_at: u64,
    stats: PickStats,
}

impl World {
    /// A new world with a random background, 4..=8 random objects at random poses and
    /// a random room light, all from `seed`. An invalid configuration is sanitised
    /// (rates clamped, ranges fitted); use [`World::try_new`] to reject it instead.
    pub fn new(config: WorldConfig, seed: u64) -> World {
        Self::build(config.sanitized(), seed)
    }

    /// Like [`World::new`] but rejects an invalid configuration.
    pub fn try_new(config: WorldConfig, seed: u64) -> Result<World, SimError> {
        config.validate()?;
        Ok(Self::build(config, seed))
    }

    fn build(config: WorldConfig, seed: u64) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(derive(seed, "world", 0));
        let bgs: Vec<u32> = background_ids(config.backgrounds).collect();
        let background = *bgs
            .choose(&mut rng)
            .expect("splits have backgrounds; this is a bug");
        let light = Light::random(&mut rng);
        let mut scene = Scene {
            background,
            objects: Vec::new(),
            light,
        };
        draw_objects(&mut scene, &config, &mut rng);
        World {
            config,
            seed,
            rng,
            scene,
            held: None,
            interactions: 0,
            captures: 0,
            maintained_at: 0,
            stats: PickStats::default(),
        }
    }

    /// The configuration in use.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The seed the world was made from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of cameras (4).
    pub fn num_cameras(&self) -> usize {
        NUM_CAMERAS
    }

    /// Maps an arena point into camera `cam`'s image.
    ///
    /// # Panics
    /// Panics if `cam >= num_cameras()`.
    pub fn arena_to_camera(&self, cam: usize, p: [f64; 2]) -> [f64; 2] {
        rig()[cam].arena_to_camera(p)
    }

    /// Maps a pixel of camera `cam` onto the arena plane.
    ///
    /// # Panics
    /// Panics if `cam >= num_cameras()`.
    pub fn camera_to_arena(&self, cam: usize, p: [f64; 2]) -> [f64; 2] {
        rig()[cam].camera_to_arena(p)
    }

    /// Captures an image (430x350) from camera `cam`; every capture has fresh sensor noise.
    ///
    /// # Panics
    /// Panics if `cam >= num_cameras()`.
    pub fn capture(&mut self, cam: usize) -> RgbImage {
        assert!(
            cam < NUM_CAMERAS,
            "camera {cam} does not exist (the rig has {NUM_CAMERAS})"
        );
        self.captures += 1;
        let noise = Noise {
            seed: derive(self.seed, "capture", self.captures),
            sigma: self.config.noise_sigma,
        };
        render::render(&self.scene, cam, noise).0
    }

    /// Exact visible instance masks (object id, mask) as camera `cam` sees the arena now.
    ///
    /// # Panics
    /// Panics if `cam >= num_cameras()`.
    pub fn ground_truth(&self, cam: usize) -> Vec<(u32, Mask)> {
        assert!(
            cam < NUM_CAMERAS,
            "camera {cam} does not exist (the rig has {NUM_CAMERAS})"
        );
        let ids = render::id_map(&self.scene, cam);
        render::masks_from_ids(&self.scene, &ids)
    }

    /// Objects on the arena with their poses (the held object is not on the arena).
    pub fn objects_arena(&self) -> Vec<ObjectPose> {
        self.scene.objects.clone()
    }

    /// The current scene (background, objects in z order, light).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The current background id.
    pub fn background(&self) -> u32 {
        self.scene.background
    }

    /// The id of the object in the gripper, if any.
    pub fn holding(&self) -> Option<u32> {
        self.held.as_ref().map(|h| h.object.id)
    }

    /// Completed interactions (places of a held object).
    pub fn interactions(&self) -> u64 {
        self.interactions
    }

    /// Counts of pick outcomes so far.
    pub fn stats(&self) -> PickStats {
        self.stats
    }

    fn maybe_change_light(&mut self) -> bool {
        if self.rng.random::<f64>() < self.config.lighting_change_rate {
            self.scene.light = self.scene.light.perturbed(&mut self.rng);
            true
        } else {
            false
        }
    }

    /// Picks at arena point (x, y) with the jaws closing along `angle` (radians).
    /// While already holding an object the gripper is closed and nothing happens.
    pub fn pick(&mut self, x: f64, y: f64, angle: f64) -> PickReport {
        if self.held.is_some() || !(x.is_finite() && y.is_finite() && angle.is_finite()) {
            return PickReport::nothing();
        }
        let lighting_changed = self.maybe_change_light();
        let (mut report, held) = physics::pick(
            &mut self.scene,
            x,
            y,
            angle,
            &self.config.physics,
            &mut self.rng,
        );
        report.lighting_changed = lighting_changed;
        self.held = held;
        use physics::PickOutcome as O;
        match report.outcome {
            O::Nothing => self.stats.nothing += 1,
            O::Missed { nudged: false } => self.stats.missed += 1,
            O::Missed { nudged: true } => self.stats.nudged += 1,
            O::Grasped => self.stats.grasped += 1,
            O::GraspedWithNeighbour => self.stats.with_neighbour += 1,
        }
        report
    }

    /// Opens the gripper over arena point (x, y): a held object drops there at a
    /// random pose. Counts one interaction.
    pub fn place(&mut self, x: f64, y: f64) -> PlaceReport {
        let lighting_changed = self.maybe_change_light();
        let mut report = PlaceReport {
            placed: None,
            passenger: None,
            on_top: false,
            lighting_changed,
            reset_due: false,
        };
        if let Some(held) = self.held.take() {
            let (x, y) = if x.is_finite() && y.is_finite() {
                (x, y)
            } else {
                (215.0, 175.0)
            };
            let (p, q, on_top) = physics::place(
                &mut self.scene,
                held,
                x,
                y,
                &self.config.physics,
                &mut self.rng,
            );
            report.placed = Some(p);
            report.passenger = q;
            report.on_top = on_top;
        }
        self.interactions += 1;
        report.reset_due = self.reset_due();
        report
    }

    fn reset_due(&self) -> bool {
        let k = u64::from(self.config.reset_interval);
        k > 0 && self.interactions > 0 && self.interactions.is_multiple_of(k)
    }

    /// Runs what is due between interactions: the automatic reset every
    /// `reset_interval` interactions and the background change every
    /// `background_interval`. Call it before capturing the next "before" image
    /// (it is not done inside `place`, whose "after" image must show the placed object).
    pub fn maintain(&mut self) -> Maintenance {
        let mut m = Maintenance::default();
        // Each due event runs once even if maintain() is called twice.
        if self.maintained_at == self.interactions {
            return m;
        }
        if self.reset_due() {
            self.reset();
            m.reset = true;
        }
        let k = u64::from(self.config.background_interval);
        if k > 0 && self.interactions > 0 && self.interactions.is_multiple_of(k) {
            let others: Vec<u32> = background_ids(self.config.backgrounds)
                .filter(|&b| b != self.scene.background)
                .collect();
            if let Some(&b) = others.choose(&mut self.rng) {
                self.scene.background = b;
                m.background = Some(b);
            }
        }
        let k = u64::from(self.config.object_interval);
        if k > 0 && self.interactions > 0 && self.interactions.is_multiple_of(k) {
            // Whatever the gripper still holds leaves with the rest.
            self.held = None;
            self.scene.objects.clear();
            draw_objects(&mut self.scene, &self.config, &mut self.rng);
            m.objects_swapped = true;
        }
        self.maintained_at = self.interactions;
        m
    }

    /// The paper's automatic reset: 8 sweeps of the gripper from random points on the
    /// arena boundary to its centre. A held object is dropped first.
    pub fn reset(&mut self) {
        if let Some(held) = self.held.take() {
            let (x, y) = (
                self.rng.random_range(60.0..370.0),
                self.rng.random_range(60.0..290.0),
            );
            physics::place(
                &mut self.scene,
                held,
                x,
                y,
                &self.config.physics,
                &mut self.rng,
            );
        }
        physics::reset_sweeps(&mut self.scene, 8, &mut self.rng);
    }

    /// Moves `count` distinct random objects of the arena to random free poses at least
    /// `min_shift` arena px from where they were (the downstream rearrangement task makes
    /// its targets this way); objects for which no such spot is found stay. Returns the ids
    /// moved.
    pub fn displace_random(&mut self, count: usize, min_shift: f64) -> Vec<u32> {
        let mut ids: Vec<u32> = self.scene.objects.iter().map(|o| o.id).collect();
        ids.shuffle(&mut self.rng);
        let mut moved = Vec::new();
        for id in ids.into_iter().take(count) {
            let Some(i) = self.scene.objects.iter().position(|o| o.id == id) else {
                continue;
            };
            let old = self.scene.objects.remove(i);
            let far = (0..50).find_map(|_| {
                super::scene::free_pose(&self.scene, id, 200, &mut self.rng)
                    .filter(|p| (p.x - old.x).hypot(p.y - old.y) >= min_shift)
            });
            match far {
                Some(p) => {
                    self.scene.objects.push(p);
                    moved.push(id);
                }
                None => self.scene.objects.insert(i, old),
            }
        }
        moved
    }

    /// Puts object `id` (on the arena) at arena point (x, y), keeping its angle; no
    /// collision check. For tests and scripted scenes.
    pub fn set_pose(&mut self, id: u32, x: f64, y: f64) -> Result<(), SimError> {
        let o = self
            .scene
            .objects
            .iter_mut()
            .find(|o| o.id == id)
            .ok_or_else(|| SimError::InvalidConfig(format!("object {id} is not on the arena")))?;
        o.x = x;
        o.y = y;
        Ok(())
    }

    /// Switches the arena surface to background `id` (any split).
    pub fn set_background(&mut self, id: u32) -> Result<(), SimError> {
        if id >= NUM_BACKGROUNDS {
            return Err(SimError::UnknownBackground(id));
        }
        self.scene.background = id;
        Ok(())
    }
}

/// Lays out a new draw of `min_objects..=max_objects` distinct identities of the
/// configured split on `scene` at random free poses.
fn draw_objects(scene: &mut Scene, config: &WorldConfig, rng: &mut ChaCha8Rng) {
    let n = rng.random_range(config.min_objects..=config.max_objects);
    let mut pool: Vec<u32> = object_ids(config.objects).collect();
    pool.shuffle(rng);
    random_layout(scene, &pool[..n], rng);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PickOutcome;

    #[test]
    fn displacing_moves_exactly_the_named_objects_and_clones_are_independent() {
        let w = World::new(WorldConfig::default(), 21);
        let mut t = w.clone();
        let moved = t.displace_random(2, 40.0);
        assert_eq!(moved.len(), 2);
        for o in w.objects_arena() {
            let n = t
                .objects_arena()
                .into_iter()
                .find(|p| p.id == o.id)
                .unwrap();
            let shift = (n.x - o.x).hypot(n.y - o.y);
            if moved.contains(&o.id) {
                assert!(shift >= 40.0, "object {} moved only {shift}", o.id);
            } else {
                assert_eq!(shift, 0.0, "object {}", o.id);
            }
        }
        // The original is untouched, and a clone behaves like its original.
        assert_eq!(w.objects_arena().len(), t.objects_arena().len());
        let (mut a, mut b) = (w.clone(), w.clone());
        assert_eq!(a.capture(0), b.capture(0));
        assert!(t.set_pose(9999, 1.0, 1.0).is_err());
    }

    #[test]
    fn same_seed_same_world_other_seed_differs() {
        let mut a = World::new(WorldConfig::default(), 5);
        let mut b = World::new(WorldConfig::default(), 5);
        let mut c = World::new(WorldConfig::default(), 6);
        assert_eq!(a.capture(1), b.capture(1));
        assert_ne!(a.capture(0), c.capture(0));
        let (n, m) = (a.objects_arena().len(), c.objects_arena().len());
        assert!((4..=8).contains(&n) && (4..=8).contains(&m));
        for _ in 0..5 {
            let ra = a.pick(200.0, 170.0, 0.3);
            let rb = b.pick(200.0, 170.0, 0.3);
            assert_eq!(ra, rb);
            a.place(100.0, 100.0);
            b.place(100.0, 100.0);
        }
        assert_eq!(a.objects_arena(), b.objects_arena());
        assert_eq!(a.ground_truth(2), b.ground_truth(2));
    }

    #[test]
    fn pick_place_cycle_moves_the_object_and_ground_truth_follows() {
        let cfg = WorldConfig {
            physics: PickPhysics {
                miss_rate: 0.0,
                drag_rate: 0.0,
                ..PickPhysics::default()
            },
            ..WorldConfig::default()
        };
        for seed in 0..20 {
            let mut w = World::new(cfg.clone(), seed);
            let gt = w.ground_truth(0);
            let (id, m) = gt.iter().max_by_key(|(_, m)| m.area()).unwrap().clone();
            let c = w.camera_to_arena(0, m.centroid().unwrap());
            let a = m.principal_angle().unwrap();
            let r = w.pick(c[0], c[1], a + std::f64::consts::FRAC_PI_2);
            if r.outcome != PickOutcome::Grasped {
                continue;
            }
            assert_eq!(w.holding(), Some(id));
            assert!(
                w.ground_truth(0).iter().all(|(i, _)| *i != id),
                "held object must not be visible"
            );
            assert_eq!(
                w.pick(c[0], c[1], 0.0).outcome,
                PickOutcome::Nothing,
                "gripper is closed while holding"
            );
            let p = w.place(60.0, 60.0);
            assert_eq!(p.placed.map(|p| p.id), Some(id));
            assert_eq!(w.holding(), None);
            assert!(w.ground_truth(0).iter().any(|(i, _)| *i == id));
            return;
        }
        panic!("no seed gave a clean grasp");
    }

    #[test]
    fn reset_is_due_every_interval_and_keeps_objects_inside() {
        let cfg = WorldConfig {
            reset_interval: 3,
            background_interval: 6,
            ..WorldConfig::default()
        };
        let mut w = World::new(cfg, 1);
        let bg = w.background();
        let mut resets = 0;
        let mut changes = 0;
        for i in 1..=6u64 {
            let r = w.place(10.0, 10.0);
            assert_eq!(r.placed, None);
            assert_eq!(r.reset_due, i % 3 == 0);
            let before = w.objects_arena();
            let m = w.maintain();
            assert_eq!(
                w.maintain(),
                Maintenance::default(),
                "maintenance runs once"
            );
            if m.reset {
                resets += 1;
                assert_ne!(before, w.objects_arena(), "sweeps should push something");
            }
            changes += usize::from(m.background.is_some());
        }
        assert_eq!((resets, changes), (2, 1));
        assert_ne!(w.background(), bg);
        for o in w.objects_arena() {
            assert!(o.inside_arena(0.0));
        }
        assert!(w.set_background(NUM_BACKGROUNDS).is_err());
        assert!(w.set_background(31).is_ok());
        assert_eq!(w.background(), 31);
    }

    #[test]
    fn objects_are_swapped_every_interval_for_a_new_draw_of_the_split() {
        let cfg = WorldConfig {
            reset_interval: 0,
            background_interval: 0,
            object_interval: 4,
            ..WorldConfig::default()
        };
        let mut w = World::new(cfg.clone(), 5);
        let first: Vec<u32> = w.objects_arena().iter().map(|o| o.id).collect();
        let mut seen: std::collections::BTreeSet<u32> = first.iter().copied().collect();
        let mut swaps = 0;
        for i in 1..=40u64 {
            w.place(10.0, 10.0);
            let before = w.objects_arena();
            let m = w.maintain();
            assert_eq!(m.objects_swapped, i % 4 == 0, "interaction {i}");
            assert!(!w.maintain().objects_swapped, "a swap runs once");
            let after = w.objects_arena();
            if !m.objects_swapped {
                assert_eq!(before, after, "between swaps nothing moves");
                continue;
            }
            swaps += 1;
            assert!((4..=8).contains(&after.len()), "{} objects", after.len());
            for (k, a) in after.iter().enumerate() {
                assert!(object_ids(Split::Train).any(|id| id == a.id), "{}", a.id);
                assert!(a.inside_arena(0.0));
                for b in &after[k + 1..] {
                    assert_ne!(a.id, b.id, "identities are distinct");
                    assert!(!a.overlaps(b));
                }
                seen.insert(a.id);
            }
        }
        assert_eq!(swaps, 10);
        assert!(
            seen.len() > first.len() + 10,
            "10 swaps showed only {} identities",
            seen.len()
        );
        // The same seed swaps to the same objects; interval 0 never swaps.
        let mut again = World::new(cfg.clone(), 5);
        for _ in 0..40 {
            again.place(10.0, 10.0);
            again.maintain();
        }
        assert_eq!(again.objects_arena(), w.objects_arena());
        let mut never = World::new(
            WorldConfig {
                object_interval: 0,
                ..cfg
            },
            5,
        );
        for _ in 0..40 {
            never.place(10.0, 10.0);
            assert!(!never.maintain().objects_swapped);
        }
        let ids: Vec<u32> = never.objects_arena().iter().map(|o| o.id).collect();
        assert_eq!(ids, first);
    }

    #[test]
    fn lighting_changes_at_the_configured_rate_and_empty_picks_move_nothing() {
        let always = WorldConfig {
            lighting_change_rate: 1.0,
            ..WorldConfig::default()
        };
        let mut w = World::new(always, 3);
        let light = w.scene().light;
        let r = w.pick(1.0, 1.0, 0.0);
        assert!(r.lighting_changed);
        assert_ne!(w.scene().light, light);
        let never = WorldConfig {
            lighting_change_rate: 0.0,
            ..WorldConfig::default()
        };
        let mut w = World::new(never, 3);
        let (scene, gt) = (w.scene().clone(), w.ground_truth(0));
        let r = w.pick(1.0, 1.0, 0.0);
        assert_eq!(r.outcome, PickOutcome::Nothing);
        assert!(!r.lighting_changed);
        assert_eq!(w.scene(), &scene);
        assert_eq!(w.ground_truth(0), gt);
        assert_eq!(w.stats().nothing, 1);
    }

    #[test]
    fn bad_configs_are_rejected_or_sanitised() {
        let bad = WorldConfig {
            min_objects: 9,
            max_objects: 3,
            lighting_change_rate: 2.0,
            ..WorldConfig::default()
        };
        assert!(bad.validate().is_err());
        assert!(World::try_new(bad.clone(), 0).is_err());
        let w = World::new(bad, 0);
        assert!((3..=9).contains(&w.objects_arena().len()));
        assert!(w.config().validate().is_ok());
        let json = serde_json::to_string(&WorldConfig::default()).unwrap();
        let back: WorldConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, WorldConfig::default());
    }
}
