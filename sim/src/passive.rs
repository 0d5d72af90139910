//! Passive pretraining data (paper §4.3): the robot watches objects being moved by someone
//! else — actions it did not choose — and labels what moved by frame difference over the
//! whole frame. Each before/after pair gives one COCO image (`before`) whose annotations are
//! the connected components of the motion mask: the moved object where it was, but also,
//! noisily, where it landed, its shadow, and whatever else changed. That is the noise the
//! robust set loss is for.
//!
//! The mover (not the agent) knows where objects are: it grasps a random object at its
//! centre and puts it down at a random place, as a person tidying the table would.

use std::fs;
use std::path::Path;

use commonfate_proto::coco::{CocoAnnotation, CocoDataset, CocoImage};
use commonfate_proto::mask::Mask;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{SimError, World, WorldConfig};

/// Parameters of [`record_passive`].
#[derive(Debug, Clone)]
pub struct PassiveSpec {
    /// Before/after pairs to record (one COCO image each).
    pub count: usize,
    /// Seed of the world and of the mover.
    pub seed: u64,
    /// Cameras used in turn (0..cameras).
    pub cameras: usize,
    /// A pixel moved when a channel changed by more than this (0..255).
    pub threshold: u8,
    /// Components smaller than this (pixels) are dropped.
    pub min_area: u64,
    /// Components covering more than this fraction of the frame are dropped (lighting).
    pub max_area_frac: f64,
    /// Every this many pairs the mover swaps the arena's objects for a new draw of the
    /// training split ([`WorldConfig::object_interval`]; 0 = never: every pair moves one of
    /// the 4–8 objects the world was made with).
    pub object_interval: u32,
}

impl Default for PassiveSpec {
    fn default() -> Self {
        Self {
            count: 300,
            seed: 0,
            cameras: 4,
            threshold: 40,
            min_area: 150,
            max_area_frac: 0.2,
            object_interval: 0,
        }
    }
}

/// What [`record_passive`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct PassiveSummary {
    /// Images written.
    pub images: usize,
    /// Motion components annotated.
    pub annotations: usize,
    /// Pairs where nothing moved enough to annotate.
    pub empty: usize,
    /// Distinct object identities the mover moved.
    pub identities: usize,
}

/// Pixels where any channel differs by more than `threshold`.
pub fn motion_mask(before: &RgbImage, after: &RgbImage, threshold: u8) -> Mask {
    let (w, h) = before.dimensions();
    Mask::from_fn(w, h, |x, y| {
        let (a, b) = (before.get_pixel(x, y).0, after.get_pixel(x, y).0);
        (0..3).any(|c| a[c].abs_diff(b[c]) > threshold)
    })
}

/// Records `spec.count` passive pairs into the COCO directory `out` (must not exist).
pub fn record_passive(
    spec: &PassiveSpec,
    out: &Path,
    progress: &dyn Fn(usize),
) -> Result<PassiveSummary, SimError> {
    let io = |what: String| {
        move |source| SimError::Io {
            context: what,
            source,
        }
    };
    if out.exists() {
        return Err(SimError::InvalidConfig(format!(
            "{} already exists",
            out.display()
        )));
    }
    if spec.cameras == 0 || spec.count == 0 {
        return Err(SimError::InvalidConfig(
            "count and cameras must be positive".into(),
        ));
    }
    let images_dir = out.join("images");
    fs::create_dir_all(&images_dir).map_err(io(format!("creating {}", images_dir.display())))?;
    let config = WorldConfig {
        object_interval: spec.object_interval,
        ..WorldConfig::default()
    };
    let mut world = World::try_new(config, spec.seed)?;
    let cameras = spec.cameras.min(world.num_cameras());
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x0070_6173_7369_7665);
    let mut ds = CocoDataset::new();
    ds.info = Some(serde_json::json!({
        "description": "commonfate passive pretraining: motion masks of moves the agent did not choose",
        "generator": "commonfate sim passive",
        "seed": spec.seed,
        "threshold": spec.threshold,
        "object_interval": spec.object_interval,
    }));
    let mut ann_id = 1u64;
    let mut empty = 0;
    let mut moved = std::collections::BTreeSet::new();
    for i in 0..spec.count {
        world.maintain();
        let cam = i % cameras;
        let before = world.capture(cam);
        let objects = world.objects_arena();
        if !objects.is_empty() {
            let o = &objects[rng.random_range(0..objects.len())];
            moved.insert(o.id);
            let angle = o.angle + std::f64::consts::FRAC_PI_2;
            world.pick(o.x, o.y, angle);
            let (aw, ah) = (super::ARENA_W as f64, super::ARENA_H as f64);
            let (x, y) = (
                rng.random_range(40.0..aw - 40.0),
                rng.random_range(40.0..ah - 40.0),
            );
            world.place(x, y);
        }
        let after = world.capture(cam);
        let motion = motion_mask(&before, &after, spec.threshold);
        let max_area =
            (f64::from(before.width()) * f64::from(before.height()) * spec.max_area_frac) as u64;
        let file_name = format!("{:06}_c{cam}_before.png", i + 1);
        commonfate_proto::png::save_png(&before, &images_dir.join(&file_name))
            .map_err(|e| SimError::Encode(format!("writing {file_name}: {e}")))?;
        let img = CocoImage {
            id: i as u64 + 1,
            file_name,
            width: before.width(),
            height: before.height(),
            background: None,
            object_ids: None,
            camera: Some(cam as u32),
            split: Some("passive".into()),
            negative_windows: Vec::new(),
            sha256: None,
        };
        let mut n = 0;
        for comp in motion.components(true) {
            let area = comp.area();
            if area < spec.min_area || area > max_area {
                continue;
            }
            let comp = comp.fill_holes();
            ds.annotations
                .push(CocoAnnotation::from_mask(ann_id, img.id, &comp));
            ann_id += 1;
            n += 1;
        }
        if n == 0 {
            empty += 1;
        }
        ds.images.push(img);
        progress(i + 1);
    }
    ds.save(out)
        .map_err(|e| SimError::Encode(format!("writing annotations: {e}")))?;
    Ok(PassiveSummary {
        images: ds.images.len(),
        annotations: ds.annotations.len(),
        empty,
        identities: moved.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_masks_find_the_moved_object() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("passive");
        let spec = PassiveSpec {
            count: 6,
            seed: 3,
            ..PassiveSpec::default()
        };
        let s = record_passive(&spec, &out, &|_| {}).unwrap();
        assert_eq!(s.images, 6);
        assert!(s.annotations >= 4, "{s:?}");
        let ds = CocoDataset::load(&out).unwrap();
        ds.validate().unwrap();
        assert_eq!(ds.annotations.len(), s.annotations);
        assert!(out.join("images").join(&ds.images[0].file_name).is_file());
        assert!(
            record_passive(&spec, &out, &|_| {}).is_err(),
            "refuses to overwrite"
        );
    }

    #[test]
    fn object_swaps_let_the_mover_handle_more_identities() {
        let dir = tempfile::tempdir().unwrap();
        let record = |object_interval, name: &str| {
            let spec = PassiveSpec {
                count: 40,
                seed: 5,
                cameras: 1,
                object_interval,
                ..PassiveSpec::default()
            };
            record_passive(&spec, &dir.path().join(name), &|_| {}).unwrap()
        };
        let fixed = record(0, "fixed");
        let swapped = record(4, "swapped");
        // Without swaps the mover only ever touches the world's first 4–8 objects.
        assert!((1..=8).contains(&fixed.identities), "{fixed:?}");
        // Ten draws of 4–8 from the 36 training objects cover far more of them.
        assert!(swapped.identities > 12, "{swapped:?}");
        assert_eq!(swapped.images, 40);
        assert!(swapped.annotations >= 30, "{swapped:?}");
        let ds = CocoDataset::load(&dir.path().join("swapped")).unwrap();
        ds.validate().unwrap();
        assert_eq!(ds.info.unwrap()["object_interval"], 4);
    }

    #[test]
    fn motion_mask_thresholds_each_channel() {
        let a = RgbImage::from_pixel(4, 3, image::Rgb([100, 100, 100]));
        let mut b = a.clone();
        b.put_pixel(1, 1, image::Rgb([100, 160, 100]));
        b.put_pixel(2, 2, image::Rgb([110, 100, 100]));
        let m = motion_mask(&a, &b, 40);
        assert_eq!(m.area(), 1);
        assert!(m.get(1, 1));
    }
}
