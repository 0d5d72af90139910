//! COCO benchmark sets from the simulator: fresh scenes of 4-8 objects of one object
//! split on backgrounds of one background split, one image each (cameras in turn),
//! with exact visible instance masks as COCO RLE annotations. Presets follow the paper:
//! validation 30 images (5 per validation background), test 200 (20 per test
//! background), "human-labelled" training set 1470 images.
//!
//! The set is written to a temporary directory next to the target and renamed into
//! place at the end, so a failure leaves nothing behind. Images are rendered on
//! several threads, each from its own derived seed, so output is byte-identical for a
//! seed whatever the thread count.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use commonfate_proto::coco::{CocoAnnotation, CocoDataset, CocoImage};
use commonfate_proto::mask::Mask;
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::corrupt::{CorruptConfig, Corruption, corrupt};
use super::objects::{object, object_ids};
use super::render::{self, Noise};
use super::rng::derive;
use super::scene::{Light, ObjectPose, Scene, free_pose};
use super::textures::{background_ids, background_info};
use super::{NUM_CAMERAS, SimError, Split};

/// The paper's benchmark sets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Validation objects on validation backgrounds, 30 images (5 per background).
    Val,
    /// Test objects on test backgrounds, 200 images (20 per background).
    Test,
    /// Training objects on training backgrounds, 1470 images (the "human-labelled" set).
    Human,
}

/// What to generate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Object identities to use.
    pub objects: Split,
    /// Backgrounds to use (spread evenly over the images, in blocks).
    pub backgrounds: Split,
    /// Number of images.
    pub count: usize,
    /// Seed.
    pub seed: u64,
    /// A fixed camera, or `None` to take cameras 0..4 in turn.
    pub camera: Option<usize>,
    /// Fewest objects per scene.
    pub min_objects: usize,
    /// Most objects per scene.
    pub max_objects: usize,
    /// Sensor-noise sigma (0..255 units).
    pub noise_sigma: f64,
    /// Corrupt the labels like interaction labels (images stay identical).
    pub corrupt: Option<CorruptConfig>,
}

impl DatasetSpec {
    /// A spec with paper defaults for the given splits and count.
    pub fn new(objects: Split, backgrounds: Split, count: usize, seed: u64) -> DatasetSpec {
        DatasetSpec {
            objects,
            backgrounds,
            count,
            seed,
            camera: None,
            min_objects: 4,
            max_objects: 8,
            noise_sigma: 2.5,
            corrupt: None,
        }
    }

    /// The spec of a paper preset.
    pub fn preset(preset: Preset, seed: u64) -> DatasetSpec {
        match preset {
            Preset::Val => DatasetSpec::new(Split::Val, Split::Val, 30, seed),
            Preset::Test => DatasetSpec::new(Split::Test, Split::Test, 200, seed),
            Preset::Human => DatasetSpec::new(Split::Train, Split::Train, 1470, seed),
        }
    }

    /// Rejects empty sets, bad object ranges, cameras out of range and bad rates.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.count == 0 {
            return Err(SimError::InvalidConfig("count must be at least 1".into()));
        }
        let pool = object_ids(self.objects).len();
        if self.min_objects == 0 || self.min_objects > self.max_objects || self.max_objects > pool {
            return Err(SimError::InvalidConfig(format!(
                "objects per scene {}..={} must be non-empty, start at 1 or more and fit the {} {} objects",
                self.min_objects, self.max_objects, pool, self.objects
            )));
        }
        if let Some(c) = self.camera
            && c >= NUM_CAMERAS
        {
            return Err(SimError::InvalidConfig(format!(
                "camera {c} does not exist (0..{NUM_CAMERAS})"
            )));
        }
        if !(self.noise_sigma.is_finite() && self.noise_sigma >= 0.0) {
            return Err(SimError::InvalidConfig(format!(
                "noise sigma {} must be >= 0",
                self.noise_sigma
            )));
        }
        if let Some(c) = &self.corrupt {
            c.validate()?;
        }
        Ok(())
    }

    /// The split name written into each image entry: `test` for test objects on test
    /// backgrounds, `train-objects/test-backgrounds` for the generalisation sets.
    pub fn split_name(&self) -> String {
        if self.objects == self.backgrounds {
            self.objects.to_string()
        } else {
            format!("{}-objects/{}-backgrounds", self.objects, self.backgrounds)
        }
    }

    /// Background of image `i`: the split's backgrounds in equal contiguous blocks.
    fn background_of(&self, i: usize) -> u32 {
        let bgs: Vec<u32> = background_ids(self.backgrounds).collect();
        bgs[i * bgs.len() / self.count]
    }

    fn camera_of(&self, i: usize) -> usize {
        self.camera.unwrap_or(i % NUM_CAMERAS)
    }
}

/// One generated sample: image, its scene and camera, and visible instance masks.
#[derive(Debug)]
pub struct Sample {
    /// The rendered image.
    pub image: RgbImage,
    /// The scene behind it.
    pub scene: Scene,
    /// Camera index.
    pub camera: usize,
    /// Visible instance masks (object id, mask).
    pub masks: Vec<(u32, Mask)>,
}

/// A random scene for image `index` of a spec: some objects are set down next to
/// others (as after a reset sweep) so touching neighbours are common.
pub fn random_scene(spec: &DatasetSpec, index: usize) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(derive(spec.seed, "dataset-scene", index as u64));
    let light = Light::random(&mut rng);
    let mut scene = Scene {
        background: spec.background_of(index),
        objects: Vec::new(),
        light,
    };
    let n = rng.random_range(spec.min_objects..=spec.max_objects);
    let mut pool: Vec<u32> = object_ids(spec.objects).collect();
    pool.shuffle(&mut rng);
    for &id in &pool[..n] {
        let mut placed = None;
        if !scene.objects.is_empty() && rng.random_bool(0.35) {
            // Try to set it down close to an object already there.
            for _ in 0..30 {
                let other = scene.objects[rng.random_range(0..scene.objects.len())];
                let d = other.model().radius * rng.random_range(0.5..1.0)
                    + object(id).radius * rng.random_range(0.5..1.0);
                let a = rng.random::<f64>() * std::f64::consts::TAU;
                let p = ObjectPose {
                    id,
                    x: other.x + d * a.cos(),
                    y: other.y + d * a.sin(),
                    angle: rng.random::<f64>() * std::f64::consts::TAU,
                };
                if p.inside_arena(3.0) && !scene.collides(&p, &[]) {
                    placed = Some(p);
                    break;
                }
            }
        }
        if placed.is_none() {
            placed = free_pose(&scene, id, 200, &mut rng);
        }
        scene.objects.extend(placed);
    }
    scene
}

/// Renders image `index` of a spec.
pub fn sample(spec: &DatasetSpec, index: usize) -> Sample {
    let scene = random_scene(spec, index);
    let camera = spec.camera_of(index);
    let noise = Noise {
        seed: derive(spec.seed, "dataset-noise", index as u64),
        sigma: spec.noise_sigma,
    };
    let (image, ids) = render::render(&scene, camera, noise);
    let masks = render::masks_from_ids(&scene, &ids);
    Sample {
        image,
        scene,
        camera,
        masks,
    }
}

/// What a written dataset holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// Images written.
    pub images: usize,
    /// Annotations written.
    pub annotations: usize,
    /// Corruptions applied (0 for clean sets).
    pub corruptions: usize,
    /// Wall time in seconds.
    pub seconds: f64,
}

/// Corruption records of one image, written to `corruption.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct ImageCorruptions {
    image_id: u64,
    corruptions: Vec<Corruption>,
}

/// Removes a partly written directory unless the write completed.
struct PartialDir {
    path: PathBuf,
    keep: bool,
}

impl Drop for PartialDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> SimError {
    let context = context.into();
    move |source| SimError::Io { context, source }
}

/// Writes the dataset of `spec` to `out` (`out/images/*.png`, `out/annotations.json`,
/// plus `out/corruption.json` for corrupted sets). `out` must not exist unless
/// `overwrite`; its parent must exist. `progress` is called once per image.
pub fn write_dataset(
    spec: &DatasetSpec,
    out: &Path,
    overwrite: bool,
    threads: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<DatasetSummary, SimError> {
    let start = Instant::now();
    spec.validate()?;
    let name = out
        .file_name()
        .ok_or_else(|| {
            SimError::InvalidConfig(format!(
                "output path {} has no directory name",
                out.display()
            ))
        })?
        .to_string_lossy()
        .into_owned();
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !parent.is_dir() {
        return Err(SimError::InvalidConfig(format!(
            "parent directory {} does not exist",
            parent.display()
        )));
    }
    if out.exists() && !overwrite {
        return Err(SimError::InvalidConfig(format!(
            "{} already exists (pass --overwrite to replace it)",
            out.display()
        )));
    }
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(format!("removing stale {}", tmp.display())))?;
    }
    fs::create_dir(&tmp).map_err(io(format!("creating {}", tmp.display())))?;
    let mut guard = PartialDir {
        path: tmp.clone(),
        keep: false,
    };
    let images_dir = tmp.join(commonfate_proto::coco::IMAGES_DIR);
    fs::create_dir(&images_dir).map_err(io(format!("creating {}", images_dir.display())))?;

    type Slot = Option<(CocoImage, Vec<(u32, Mask)>)>;
    let slots: Mutex<Vec<Slot>> = Mutex::new((0..spec.count).map(|_| None).collect());
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<SimError>> = Mutex::new(None);
    let threads = threads.clamp(1, 16);
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= spec.count || failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let smp = sample(spec, i);
                    let file_name = format!("{i:06}.png");
                    let path = images_dir.join(&file_name);
                    if let Err(e) = commonfate_proto::png::save_png(&smp.image, &path) {
                        failed.store(true, Ordering::Relaxed);
                        let mut fe = first_error.lock().expect("lock poisoned; this is a bug");
                        fe.get_or_insert(SimError::Encode(format!(
                            "writing {}: {e}",
                            path.display()
                        )));
                        break;
                    }
                    let info = background_info(smp.scene.background)
                        .expect("valid background; this is a bug");
                    let img = CocoImage {
                        id: i as u64 + 1,
                        file_name,
                        width: smp.image.width(),
                        height: smp.image.height(),
                        background: Some(info.name),
                        object_ids: Some(smp.scene.objects.iter().map(|o| o.id).collect()),
                        camera: Some(smp.camera as u32),
                        split: Some(spec.split_name()),
                        negative_windows: Vec::new(),
                        sha256: None,
                    };
                    slots.lock().expect("lock poisoned; this is a bug")[i] = Some((img, smp.masks));
                    progress();
                }
            });
        }
    });
    if let Some(e) = first_error
        .into_inner()
        .expect("lock poisoned; this is a bug")
    {
        return Err(e);
    }
    let mut ds = CocoDataset::new();
    ds.info = Some(serde_json::json!({
        "description": "commonfate simulated tabletop",
        "generator": "commonfate sim dataset",
        "seed": spec.seed,
        "objects": spec.objects,
        "backgrounds": spec.backgrounds,
        "count": spec.count,
        "corrupted": spec.corrupt.is_some(),
    }));
    let mut records = Vec::new();
    let mut ann_id = 1u64;
    for (i, slot) in slots
        .into_inner()
        .expect("lock poisoned; this is a bug")
        .into_iter()
        .enumerate()
    {
        let (img, masks) = slot.expect("every image was rendered; this is a bug");
        let labels: Vec<(Option<u32>, Mask)> =
            masks.into_iter().map(|(id, m)| (Some(id), m)).collect();
        let labels = match &spec.corrupt {
            Some(cfg) => {
                // Own stream: corrupted and clean sets of one seed share their images.
                let mut rng = ChaCha8Rng::seed_from_u64(derive(spec.seed, "corrupt", i as u64));
                let (labels, recs) = corrupt(labels, cfg, &mut rng);
                if !recs.is_empty() {
                    records.push(ImageCorruptions {
                        image_id: img.id,
                        corruptions: recs,
                    });
                }
                labels
            }
            None => labels,
        };
        for (object_id, mask) in labels {
            let mut a = CocoAnnotation::from_mask(ann_id, img.id, &mask);
            a.object_id = object_id;
            ds.annotations.push(a);
            ann_id += 1;
        }
        ds.images.push(img);
    }
    ds.save(&tmp)
        .map_err(|e| SimError::Encode(format!("writing annotations: {e}")))?;
    let corruptions = records.iter().map(|r| r.corruptions.len()).sum();
    if spec.corrupt.is_some() {
        let json =
            serde_json::to_vec_pretty(&records).map_err(|e| SimError::Encode(e.to_string()))?;
        fs::write(tmp.join("corruption.json"), json).map_err(io("writing corruption.json"))?;
    }
    if out.exists() {
        fs::remove_dir_all(out).map_err(io(format!("removing old {}", out.display())))?;
    }
    fs::rename(&tmp, out).map_err(io(format!(
        "renaming {} to {}",
        tmp.display(),
        out.display()
    )))?;
    guard.keep = true;
    Ok(DatasetSummary {
        images: ds.images.len(),
        annotations: ds.annotations.len(),
        corruptions,
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.push((
                        p.strip_prefix(dir).unwrap().display().to_string(),
                        fs::read(&p).unwrap(),
                    ));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn same_seed_same_bytes_other_seed_differs() {
        let tmp = tempfile::tempdir().unwrap();
        let spec = DatasetSpec::new(Split::Test, Split::Test, 5, 7);
        let (a, b, c) = (
            tmp.path().join("a"),
            tmp.path().join("b"),
            tmp.path().join("c"),
        );
        write_dataset(&spec, &a, false, 2, &|| {}).unwrap();
        write_dataset(&spec, &b, false, 1, &|| {}).unwrap();
        write_dataset(
            &DatasetSpec {
                seed: 8,
                ..spec.clone()
            },
            &c,
            false,
            2,
            &|| {},
        )
        .unwrap();
        assert_eq!(tree(&a), tree(&b));
        assert_ne!(tree(&a), tree(&c));
        let ds = CocoDataset::load(&a).unwrap();
        assert_eq!(ds.images.len(), 5);
        for img in &ds.images {
            let n = ds.annotations_for(img.id).count();
            assert!((4..=8).contains(&n), "image {} has {n} annotations", img.id);
            for id in img.object_ids.as_ref().unwrap() {
                assert!(object_ids(Split::Test).contains(id));
            }
        }
        for ann in &ds.annotations {
            assert_eq!(ann.mask().unwrap().area() as f64, ann.area);
        }
        // Only the dataset directories remain: no partial directories.
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 3);
    }

    #[test]
    fn bad_input_leaves_nothing() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("x");
        let zero = DatasetSpec::new(Split::Val, Split::Val, 0, 1);
        assert!(write_dataset(&zero, &out, false, 1, &|| {}).is_err());
        let missing = tmp.path().join("no/such/dir/x");
        assert!(
            write_dataset(
                &DatasetSpec::new(Split::Val, Split::Val, 1, 1),
                &missing,
                false,
                1,
                &|| {}
            )
            .is_err()
        );
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 0);
        fs::create_dir(&out).unwrap();
        assert!(
            write_dataset(
                &DatasetSpec::new(Split::Val, Split::Val, 1, 1),
                &out,
                false,
                1,
                &|| {}
            )
            .is_err()
        );
    }

    #[test]
    fn corruption_keeps_images_and_changes_labels() {
        let tmp = tempfile::tempdir().unwrap();
        let spec = DatasetSpec::new(Split::Train, Split::Train, 4, 3);
        let noisy = DatasetSpec {
            corrupt: Some(CorruptConfig {
                partial_rate: 0.5,
                merge_rate: 0.5,
                ..CorruptConfig::default()
            }),
            ..spec.clone()
        };
        let (a, b) = (tmp.path().join("clean"), tmp.path().join("noisy"));
        write_dataset(&spec, &a, false, 2, &|| {}).unwrap();
        let s = write_dataset(&noisy, &b, false, 2, &|| {}).unwrap();
        assert!(s.corruptions > 0);
        let ta: Vec<_> = tree(&a)
            .into_iter()
            .filter(|f| f.0.ends_with(".png"))
            .collect();
        let tb: Vec<_> = tree(&b)
            .into_iter()
            .filter(|f| f.0.ends_with(".png"))
            .collect();
        assert_eq!(ta, tb);
        assert_ne!(
            fs::read(a.join("annotations.json")).unwrap(),
            fs::read(b.join("annotations.json")).unwrap()
        );
    }
}
