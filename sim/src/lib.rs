//! The simulated tabletop world of the paper's setup: a 430x350 arena
//! seen by four cameras, procedural objects and backgrounds in train / validation /
//! test splits, a parallel-jaw robot with the paper's error modes, soft shadows,
//! lighting changes, sensor noise, exact visible-instance ground truth, and COCO
//! benchmark sets. Everything is deterministic from a seed.
//!
//! Module map: [`camera`] (rig, homographies, per-camera light), [`textures`]
//! (backgrounds), [`objects`] (identities), [`scene`] (poses, light, layouts),
//! `render` (frames and id maps), [`physics`] (pick / place / reset), [`world`]
//! (the robot-facing API), [`dataset`] (COCO writer), [`corrupt`] (label noise like
//! interaction labels), [`preview`] (contact sheet), [`bench`] (error-mode mix, render
//! timings), `cli` (behind the `cli` feature).
//!
//! One interaction of the paper's loop, with ground truth standing in for the model:
//!
//! ```
//! use commonfate_sim::{PickOutcome, World, WorldConfig};
//!
//! let mut world = World::new(WorldConfig::default(), 7);
//! world.maintain(); // the automatic reset / background change, when due
//! let before: Vec<_> = (0..world.num_cameras()).map(|c| world.capture(c)).collect();
//! let (id, mask) = world.ground_truth(0).into_iter().next().expect("4-8 objects");
//! let c = world.camera_to_arena(0, mask.centroid().unwrap());
//! // Jaws close across the major axis (perpendicular to it), as in the paper.
//! let angle = mask.principal_angle().unwrap() + std::f64::consts::FRAC_PI_2;
//! let report = world.pick(c[0], c[1], angle);
//! let lifted = world.capture(0);
//! let placed = world.place(300.0, 200.0);
//! let after = world.capture(0);
//! if report.outcome == PickOutcome::Grasped {
//!     assert_eq!(report.object, Some(id));
//!     assert_eq!(placed.placed.map(|p| p.id), Some(id));
//! }
//! assert_eq!((before.len(), lifted.width(), after.height()), (4, 430, 350));
//! ```

pub mod bench;
pub mod camera;
#[cfg(feature = "cli")]
pub mod cli;
pub mod corrupt;
pub mod dataset;
pub mod objects;
pub mod passive;
pub mod physics;
pub mod preview;
mod render;
mod rng;
pub mod scene;
pub mod textures;
pub mod world;

use serde::{Deserialize, Serialize};

pub use camera::{ARENA_H, ARENA_W, IMAGE_H, IMAGE_W, NUM_CAMERAS};
pub use objects::{NUM_OBJECTS, object_ids};
pub use physics::{PickOutcome, PickPhysics, PickReport, PlaceReport};
pub use scene::{Light, ObjectPose, Scene};
pub use textures::{BackgroundInfo, NUM_BACKGROUNDS, background_ids, background_info};
pub use world::{Maintenance, PickStats, World, WorldConfig};

/// A split of object identities or backgrounds (paper: 36/8/15 objects, 24/6/10 backgrounds).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training identities / backgrounds.
    Train,
    /// Validation.
    Val,
    /// Test (held out).
    Test,
}

impl Split {
    /// Lower-case name ("train", "val", "test").
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Split {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            other => Err(SimError::UnknownSplit(other.to_string())),
        }
    }
}

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A split name that is not train, val or test.
    #[error("unknown split {0:?} (expected train, val or test)")]
    UnknownSplit(String),
    /// A background id that does not exist.
    #[error("unknown background {0} (ids are 0..{NUM_BACKGROUNDS})")]
    UnknownBackground(u32),
    /// A configuration value out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Writing output failed.
    #[error("{context}")]
    Io {
        /// What was being done.
        context: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Encoding an image or JSON failed.
    #[error("encoding failed: {0}")]
    Encode(String),
}
