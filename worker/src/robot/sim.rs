//! [`SimRobot`]: the [`Robot`] trait over the simulated tabletop ([`World`]). The
//! calibration is the rig's homographies; the automatic reset is driven by the daemon
//! (the world's own reset interval is switched off so it never resets twice), while
//! background changes stay with the world's `maintain()`.

use std::collections::BTreeMap;

use super::{Calibration, Frame, PickFeedback, Robot, RobotError};
use commonfate_sim::{ARENA_H, ARENA_W, IMAGE_H, IMAGE_W, PickOutcome, World, WorldConfig};

/// The calibration of the simulated rig's first `cameras` cameras (its homographies).
pub fn rig_calibration(cameras: usize) -> Result<Calibration, RobotError> {
    let rig = commonfate_sim::camera::rig();
    let cams: Vec<(u32, u32, [f64; 9])> = rig[..cameras.min(rig.len())]
        .iter()
        .map(|c| (IMAGE_W, IMAGE_H, c.arena_to_image.m))
        .collect();
    Calibration::new(f64::from(ARENA_W), f64::from(ARENA_H), &cams)
}

/// The simulated robot.
#[derive(Debug)]
pub struct SimRobot {
    id: String,
    world: World,
    calibration: Calibration,
    cameras: usize,
}

impl SimRobot {
    /// A sim robot named `id` over a new world from `config` and `seed`, using the first
    /// `cameras` cameras of the rig (1..=4).
    pub fn new(
        id: impl Into<String>,
        mut config: WorldConfig,
        seed: u64,
        cameras: usize,
    ) -> Result<SimRobot, RobotError> {
        // The daemon calls `reset()` on its own schedule.
        config.reset_interval = 0;
        let world = World::try_new(config, seed)
            .map_err(|e| RobotError::InvalidCommand(format!("world configuration: {e}")))?;
        if cameras == 0 || cameras > world.num_cameras() {
            return Err(RobotError::InvalidCommand(format!(
                "the simulated rig has 1..={} cameras, not {cameras}",
                world.num_cameras()
            )));
        }
        let calibration = rig_calibration(cameras)?;
        Ok(SimRobot {
            id: id.into(),
            world,
            calibration,
            cameras,
        })
    }

    /// The simulated world (ground truth for tests and statistics).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Camera `cam`'s image as pixels, without the PNG encoding of [`Robot::capture`] (the
    /// in-process collection path).
    pub fn capture_rgb(&mut self, cam: usize) -> Result<image::RgbImage, RobotError> {
        if cam >= self.cameras {
            return Err(RobotError::NoSuchCamera {
                camera: cam,
                count: self.cameras,
            });
        }
        Ok(self.world.capture(cam))
    }
}

fn outcome_tag(o: PickOutcome) -> &'static str {
    match o {
        PickOutcome::Nothing => "nothing",
        PickOutcome::Missed { nudged: false } => "missed",
        PickOutcome::Missed { nudged: true } => "nudged",
        PickOutcome::Grasped => "grasped",
        PickOutcome::GraspedWithNeighbour => "grasped_with_neighbour",
    }
}

impl Robot for SimRobot {
    fn id(&self) -> &str {
        &self.id
    }

    fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    fn capture(&mut self, cam: usize) -> Result<Frame, RobotError> {
        if cam >= self.cameras {
            return Err(RobotError::NoSuchCamera {
                camera: cam,
                count: self.cameras,
            });
        }
        Ok(Frame::from_rgb(&self.world.capture(cam)))
    }

    fn pick(&mut self, xy: [f64; 2], angle: f64) -> Result<PickFeedback, RobotError> {
        if !(xy[0].is_finite() && xy[1].is_finite() && angle.is_finite()) {
            return Err(RobotError::InvalidCommand(format!(
                "pick at {xy:?} angle {angle}"
            )));
        }
        let r = self.world.pick(xy[0], xy[1], angle);
        let mut tags = BTreeMap::new();
        // The sim knows what really happened: recorded so label quality can be measured.
        tags.insert("sim_outcome".into(), outcome_tag(r.outcome).into());
        if let Some(o) = r.object {
            tags.insert("sim_object".into(), o.to_string());
            // The grasp's quality in [0, 1], to three decimals: 0 when a jaw came down on
            // material, when the material was thinner than the closed jaws, or when the
            // jaws sat where they give no hold (far off its centre, too little contact,
            // too wide for the opening).
            tags.insert("sim_quality".into(), format!("{:.3}", r.quality));
        }
        if let Some(c) = r.miss {
            // Why the jaws did not hold: a jaw on the object or a neighbour, too thin, no
            // grip, or slipped.
            tags.insert("sim_miss".into(), c.name().into());
        }
        if let Some(d) = r.dragged {
            tags.insert("sim_dragged".into(), d.to_string());
        }
        if r.lighting_changed {
            tags.insert("sim_lighting_changed".into(), "pick".into());
        }
        Ok(PickFeedback {
            holding: Some(self.world.holding().is_some()),
            tags,
        })
    }

    fn place(&mut self, xy: [f64; 2]) -> Result<(), RobotError> {
        if !(xy[0].is_finite() && xy[1].is_finite()) {
            return Err(RobotError::InvalidCommand(format!("place at {xy:?}")));
        }
        self.world.place(xy[0], xy[1]);
        Ok(())
    }

    fn reset(&mut self) -> Result<(), RobotError> {
        self.world.reset();
        Ok(())
    }

    fn prepare(&mut self) -> Result<BTreeMap<String, String>, RobotError> {
        self.world.maintain();
        let bg = self.world.background();
        let mut tags = BTreeMap::new();
        tags.insert("robot".into(), "sim".into());
        match commonfate_sim::background_info(bg) {
            Some(info) => {
                tags.insert("background".into(), info.name);
                tags.insert("background_split".into(), info.split.to_string());
            }
            None => {
                tags.insert("background".into(), format!("bg{bg:02}"));
            }
        }
        Ok(tags)
    }

    fn park(&mut self) -> Result<(), RobotError> {
        // Open the gripper over the arena centre if something is still held.
        if self.world.holding().is_some() {
            self.world.place(
                self.calibration.arena_width / 2.0,
                self.calibration.arena_height / 2.0,
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_robot_calibration_matches_the_world() {
        let mut r = SimRobot::new("sim-1", WorldConfig::default(), 3, 4).unwrap();
        assert_eq!(r.calibration().num_cameras(), 4);
        for cam in 0..4 {
            let p = [123.0, 77.0];
            let px = r.calibration().arena_to_pixel(cam, p).unwrap();
            assert_eq!(px, r.world().arena_to_camera(cam, p));
        }
        let f = r.capture(2).unwrap();
        assert_eq!((f.width, f.height), (430, 350));
        assert!(r.capture(4).is_err());
        assert!(SimRobot::new("x", WorldConfig::default(), 3, 5).is_err());
        assert!(SimRobot::new("x", WorldConfig::default(), 3, 0).is_err());
        let tags = r.prepare().unwrap();
        assert!(tags["background"].starts_with("bg"));
        assert!(r.pick([f64::NAN, 1.0], 0.0).is_err());
        r.park().unwrap();
    }

    /// Every pick that acts on an object tags the grasp's quality, and every miss its cause;
    /// picks at objects' centres give both kinds: quality 0 (no hold) and above 0.
    #[test]
    fn a_pick_on_an_object_tags_its_grasp_quality() {
        let (mut zero, mut positive) = (0, 0);
        for seed in 0..12 {
            for angle in [0.0, std::f64::consts::FRAC_PI_2] {
                let mut r = SimRobot::new("sim-q", WorldConfig::default(), seed, 1).unwrap();
                let o = r.world().objects_arena()[0];
                let fb = r.pick([o.x, o.y], angle).unwrap();
                let outcome = fb.tags["sim_outcome"].as_str();
                if outcome == "nothing" {
                    assert!(!fb.tags.contains_key("sim_quality"), "{:?}", fb.tags);
                    continue;
                }
                let q: f64 = fb.tags["sim_quality"].parse().unwrap();
                assert!((0.0..=1.0).contains(&q), "{:?}", fb.tags);
                if outcome.starts_with("grasped") {
                    assert!(q > 0.0, "a lift needs a hold: {:?}", fb.tags);
                }
                // A miss says why; a lift has nothing to explain.
                let missed = matches!(outcome, "missed" | "nudged");
                assert_eq!(fb.tags.contains_key("sim_miss"), missed, "{:?}", fb.tags);
                if q == 0.0 {
                    zero += 1;
                } else {
                    positive += 1;
                }
            }
        }
        assert!(zero > 0 && positive > 0, "{zero} at 0, {positive} above");
    }
}
