//! Training data: the [`Dataset`] abstraction (images with instance masks, in memory), its
//! sources ([`DataSource`]: a COCO directory now, the interaction store later), the DeepMask
//! window sampler with the augmentation described below, and a [`Loader`] that prepares batches
//! on its own thread behind a bounded channel so the model step never waits on it.
//!
//! Geometry. A window is a square of `window` pixels in network space, placed in the image by
//! its centre `(cx, cy)` (image pixels) and its scale `f` (network pixels per image pixel).
//! A training crop adds `context` cells of 16 px on every side (see
//! [`NetConfig::crop`]). Distances given "at 192" (shifts) are multiplied by `window / 192`.
//! - Positive: centred on an object's box centre, `f` making max(box w, h) equal to
//!   `object_size · 2^U(−j, j)` (j = 0.25), shifted by U(±pos_shift) per axis.
//! - Hard negative: a positive moved by more than `neg_shift` in L1 (up to twice that), or
//!   rescaled by `2^±U(wrong_scale)`; kept only if no object is near-positive for it.
//! - Negative: a random window (scale from the set's object sizes, jittered by 2^±1) with no
//!   object near-positive; object-free images contribute only these.
//!
//! "Near-positive" (rejected as a negative): the object's centre within `neg_shift` in L1 and
//! its size within `2^wrong_scale.0` of the canonical size. The mask target of a positive is
//! the object's mask sampled on an M×M grid over the central window.
//!
//! Augmentation, drawn per crop ([`Augment`]): horizontal flips and transposes (together
//! four of the square's eight symmetries, a 90° rotation among them), optionally a rotation
//! by any angle up to `rotate` degrees (the sampling grid turns about the window centre),
//! brightness, and colour: a random permutation of the RGB channels, a per-channel gain and
//! a saturation change. A model trained on the sim's 36 training objects without colour changes reached
//! AP@0.5 0.78 on training images and 0.27 on the unseen test objects: it had learned the
//! training objects rather than objectness.
//!
//! Copy-paste (`paste`, `paste_texture`): a share of the crops around a labelled object
//! (positives and hard negatives) keep only the object's mask pixels and take the rest from
//! another background — a random window of another training image, or a random texture
//! (oriented gratings of random period, sharpness and two random colours); the same share
//! of random negatives becomes a pure texture. A robot sees few table surfaces; pasting
//! teaches that an object is a thing on any surface, and that a pattern is not an object.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use commonfate_proto::coco::{BackgroundWindow, CocoDataset};
use commonfate_proto::mask::Mask;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::NetConfig;
use crate::error::ModelError;

/// One object instance: its mask cropped to its bounding box.
#[derive(Debug, Clone)]
pub struct Instance {
    /// Left of the bounding box in image pixels.
    pub x0: u32,
    /// Top of the bounding box in image pixels.
    pub y0: u32,
    /// The mask inside the box (`mask.width()` × `mask.height()` = box size).
    pub mask: Mask,
    /// The mask only says where the object is, not its shape (a pushed object's slivers):
    /// the instance is a score positive and never a mask target or a paste mask.
    pub score_only: bool,
}

impl Instance {
    /// An instance from a full-image mask; `None` when the mask is empty.
    pub fn from_mask(mask: &Mask) -> Option<Self> {
        let [x0, y0, x1, y1] = mask.bounds()?;
        let (w, h) = (x1 - x0, y1 - y0);
        Some(Self {
            x0,
            y0,
            mask: mask.crop(i64::from(x0), i64::from(y0), w, h),
            score_only: false,
        })
    }

    /// This instance as a score positive only (see [`Instance::score_only`]).
    pub fn score_only(mut self) -> Self {
        self.score_only = true;
        self
    }

    /// Box centre in image pixels.
    pub fn centre(&self) -> [f64; 2] {
        [
            f64::from(self.x0) + f64::from(self.mask.width()) / 2.0,
            f64::from(self.y0) + f64::from(self.mask.height()) / 2.0,
        ]
    }

    /// max(box width, box height) in image pixels.
    pub fn size(&self) -> f64 {
        f64::from(self.mask.width().max(self.mask.height()))
    }

    /// Whether image pixel (x, y) belongs to the object.
    pub fn contains(&self, x: i64, y: i64) -> bool {
        let (lx, ly) = (x - i64::from(self.x0), y - i64::from(self.y0));
        lx >= 0
            && ly >= 0
            && lx < i64::from(self.mask.width())
            && ly < i64::from(self.mask.height())
            && self.mask.get(lx as u32, ly as u32)
    }
}

/// One training image with its object instances.
#[derive(Debug, Clone)]
pub struct TrainImage {
    /// A name for logs (file name or id).
    pub name: String,
    /// The RGB image.
    pub rgb: RgbImage,
    /// The objects (may be empty: such images give negatives only).
    pub objects: Vec<Instance>,
    /// Windows known to be background (failed picks). An image that has any is otherwise
    /// unlabelled: no random negative is drawn from it.
    pub negatives: Vec<BackgroundWindow>,
    /// Per-channel mean in [0,1]: the fill for crop pixels outside the image.
    pub mean: [f32; 3],
}

impl TrainImage {
    /// Builds an image record from full-image masks (empty masks are skipped).
    pub fn new(name: impl Into<String>, rgb: RgbImage, masks: &[Mask]) -> Self {
        Self {
            name: name.into(),
            objects: masks.iter().filter_map(Instance::from_mask).collect(),
            negatives: Vec::new(),
            mean: mean_rgb(&rgb),
            rgb,
        }
    }

    /// This image with every object marked score-only ([`Instance::score_only`]).
    pub fn score_only(mut self) -> Self {
        self.objects = self.objects.into_iter().map(Instance::score_only).collect();
        self
    }

    /// A background-only record: the part of `rgb` around `window` that training can reach
    /// (its crops, shifts, scales and rotations), with the window in the crop's coordinates
    /// and the fill colour of the whole image. A failed pick then costs a few tens of KB
    /// instead of a whole frame. `typical` is the object extent used when the window has
    /// none.
    pub fn background(
        name: impl Into<String>,
        rgb: &RgbImage,
        window: BackgroundWindow,
        typical: f64,
    ) -> Self {
        let mean = mean_rgb(rgb);
        let size = window.size.unwrap_or(typical).max(1.0);
        // A crop reaches 1.5 window sides of the object extent at the smallest jittered
        // scale; 2.5 extents each side covers that with the shift and a 45° rotation.
        let half = (2.5 * size).ceil();
        let (iw, ih) = (f64::from(rgb.width()), f64::from(rgb.height()));
        let x0 = (window.center[0] - half).floor().clamp(0.0, iw);
        let y0 = (window.center[1] - half).floor().clamp(0.0, ih);
        let x1 = (window.center[0] + half).ceil().clamp(x0, iw);
        let y1 = (window.center[1] + half).ceil().clamp(y0, ih);
        let (w, h) = ((x1 - x0) as u32, (y1 - y0) as u32);
        let crop = if w == 0 || h == 0 {
            RgbImage::from_pixel(1, 1, image::Rgb(mean.map(|m| (m * 255.0) as u8)))
        } else {
            image::imageops::crop_imm(rgb, x0 as u32, y0 as u32, w, h).to_image()
        };
        Self {
            name: name.into(),
            rgb: crop,
            objects: Vec::new(),
            negatives: vec![BackgroundWindow {
                center: [window.center[0] - x0, window.center[1] - y0],
                size: window.size,
            }],
            mean,
        }
    }
}

fn mean_rgb(rgb: &RgbImage) -> [f32; 3] {
    let mut sum = [0f64; 3];
    for p in rgb.pixels() {
        for (s, v) in sum.iter_mut().zip(p.0) {
            *s += f64::from(v);
        }
    }
    let n = (f64::from(rgb.width()) * f64::from(rgb.height())).max(1.0) * 255.0;
    [
        (sum[0] / n) as f32,
        (sum[1] / n) as f32,
        (sum[2] / n) as f32,
    ]
}

/// What a model was trained on (`data.json` of a model directory, together with the counts
/// of what training drew from it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataInfo {
    /// Where the data came from.
    pub sources: Vec<SourceInfo>,
    /// Images in the set.
    pub images: usize,
    /// Object instances in the set.
    pub objects: usize,
    /// Background windows (failed picks) in the set.
    #[serde(default)]
    pub negatives: usize,
}

/// One data source of a [`DataInfo`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum SourceInfo {
    /// A COCO directory.
    Coco {
        /// The directory.
        path: PathBuf,
        /// Images read from it.
        images: usize,
        /// Annotations read from it.
        annotations: usize,
    },
    /// Images given in memory (tests, or the interaction store through its own loader).
    Memory {
        /// A description.
        name: String,
        /// Images.
        images: usize,
    },
}

/// A set of training images in memory, read by the sampler.
pub trait Dataset: Send + Sync {
    /// Number of images.
    fn len(&self) -> usize;
    /// Whether there is no image.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Image `i` (`i < len()`).
    fn image(&self, i: usize) -> &TrainImage;
    /// Where the images came from.
    fn info(&self) -> DataInfo;
}

/// Where training images come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum DataSource {
    /// A COCO instances directory: `DIR/annotations.json` + `DIR/images/` (the sim's output).
    Coco {
        /// The directory.
        dir: PathBuf,
    },
}

impl DataSource {
    /// Reads the source into memory.
    pub fn load(&self) -> Result<TrainSet, ModelError> {
        match self {
            DataSource::Coco { dir } => TrainSet::from_coco(dir),
        }
    }
}

/// The in-memory [`Dataset`].
#[derive(Debug, Clone)]
pub struct TrainSet {
    images: Vec<TrainImage>,
    sources: Vec<SourceInfo>,
}

impl TrainSet {
    /// A set from images already in memory.
    pub fn from_images(name: impl Into<String>, images: Vec<TrainImage>) -> Self {
        let sources = vec![SourceInfo::Memory {
            name: name.into(),
            images: images.len(),
        }];
        Self { images, sources }
    }

    /// Reads a COCO directory (every image with its annotations; crowd annotations skipped).
    pub fn from_coco(dir: &Path) -> Result<Self, ModelError> {
        let data_err = |message: String| ModelError::Data {
            path: dir.to_path_buf(),
            message,
        };
        let ds = CocoDataset::load(dir).map_err(|e| data_err(e.to_string()))?;
        let by_image = ds.annotations_by_image();
        let mut images = Vec::with_capacity(ds.images.len());
        let mut annotations = 0;
        for im in &ds.images {
            let path = CocoDataset::image_path(dir, im);
            let rgb = image::open(&path)
                .map_err(|e| data_err(format!("{}: {e}", path.display())))?
                .to_rgb8();
            if rgb.width() != im.width || rgb.height() != im.height {
                return Err(data_err(format!(
                    "{}: image is {}x{}, annotations say {}x{}",
                    path.display(),
                    rgb.width(),
                    rgb.height(),
                    im.width,
                    im.height
                )));
            }
            let mut objects = Vec::new();
            for ann in by_image.get(&im.id).into_iter().flatten() {
                if ann.iscrowd != 0 {
                    continue;
                }
                let mask = ann.mask().map_err(|e| data_err(e.to_string()))?;
                objects.extend(
                    Instance::from_mask(&mask)
                        .map(|o| if ann.score_only { o.score_only() } else { o }),
                );
                annotations += 1;
            }
            let mut img = TrainImage::new(im.file_name.clone(), rgb, &[]);
            img.objects = objects;
            img.negatives = im.negative_windows.clone();
            images.push(img);
        }
        if images.is_empty() {
            return Err(data_err("no images".into()));
        }
        let sources = vec![SourceInfo::Coco {
            path: dir.to_path_buf(),
            images: images.len(),
            annotations,
        }];
        Ok(Self { images, sources })
    }

    /// Concatenates two sets.
    pub fn merge(mut self, other: TrainSet) -> Self {
        self.images.extend(other.images);
        self.sources.extend(other.sources);
        self
    }
}

impl Dataset for TrainSet {
    fn len(&self) -> usize {
        self.images.len()
    }

    fn image(&self, i: usize) -> &TrainImage {
        &self.images[i]
    }

    fn info(&self) -> DataInfo {
        DataInfo {
            sources: self.sources.clone(),
            images: self.images.len(),
            objects: self.images.iter().map(|i| i.objects.len()).sum(),
            negatives: self.images.iter().map(|i| i.negatives.len()).sum(),
        }
    }
}

/// Two sets as one, where `replay`'s images are repeated (by index, never copied) so that
/// they make about `share` of the images with objects, which is what the sampler draws
/// positives from: e.g. the passive pretraining pairs mixed into every retraining on a
/// robot's labels, so that the fine-tuned model keeps what it learnt from them however
/// many labels the robot adds.
#[derive(Debug, Clone)]
pub struct Replay {
    base: TrainSet,
    replay: TrainSet,
    repeats: usize,
}

impl Replay {
    /// `base` with `replay` repeated so that about `share` (`0 ≤ share < 1`) of the images
    /// with an object are `replay`'s; at least once each, whatever the share.
    pub fn new(base: TrainSet, replay: TrainSet, share: f64) -> Self {
        let with_objects = |s: &TrainSet| s.images.iter().filter(|i| !i.objects.is_empty()).count();
        let (b, r) = (with_objects(&base), with_objects(&replay));
        let share = share.clamp(0.0, 0.99);
        let repeats = if r == 0 {
            1
        } else {
            ((share / (1.0 - share) * b as f64 / r as f64).round() as usize).max(1)
        };
        Self {
            base,
            replay,
            repeats,
        }
    }

    /// How many times each replayed image is in the set.
    pub fn repeats(&self) -> usize {
        self.repeats
    }
}

impl Dataset for Replay {
    fn len(&self) -> usize {
        self.base.len() + self.replay.len() * self.repeats
    }

    fn image(&self, i: usize) -> &TrainImage {
        match i.checked_sub(self.base.len()) {
            None => &self.base.images[i],
            Some(j) => &self.replay.images[j % self.replay.len()],
        }
    }

    /// The distinct images of both sets (a replayed image counts once).
    fn info(&self) -> DataInfo {
        let (a, b) = (self.base.info(), self.replay.info());
        DataInfo {
            sources: a.sources.into_iter().chain(b.sources).collect(),
            images: a.images + b.images,
            objects: a.objects + b.objects,
            negatives: a.negatives + b.negatives,
        }
    }
}

/// Sampling and augmentation parameters (the module notes describe each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplingConfig {
    /// Positive scale jitter: log2 of the size factor is U(−j, j) (paper 0.25).
    pub scale_jitter: f64,
    /// Positive shift per axis U(±s) in pixels at window 192 (DeepMask ±16).
    pub pos_shift: f64,
    /// Hard negative L1 shift lower bound in pixels at window 192 (paper 64).
    pub neg_shift: f64,
    /// Wrong-scale hard negatives: log2 size factor magnitude in this range (ref 0.5..1).
    pub wrong_scale: (f64, f64),
    /// Fraction of positives in a score batch.
    pub pos_fraction: f64,
    /// Fraction of the negatives that are hard negatives (the rest are random windows).
    pub hard_fraction: f64,
    /// Random horizontal flips.
    pub flip: bool,
    /// Brightness jitter: pixel values are scaled by U(1 − b, 1 + b).
    pub brightness: f32,
    /// Random transposes (with `flip`: rotations by 90°).
    #[serde(default)]
    pub transpose: bool,
    /// Random permutations of the RGB channels.
    #[serde(default)]
    pub channel_shuffle: bool,
    /// Per-channel gain jitter: channel c is scaled by U(1 − g, 1 + g).
    #[serde(default)]
    pub colour_gain: f32,
    /// Saturation jitter: pixels move away from (or toward) their grey value by a factor
    /// U(1 − s, 1 + s).
    #[serde(default)]
    pub saturation: f32,
    /// Rotation about the window centre by U(±r) degrees (0 = none; default 45): stripes,
    /// grids and the edges of the mat then come at every angle, not only the few the
    /// training backgrounds show. Configurations written before it existed read as 0.
    #[serde(default)]
    pub rotate: f64,
    /// Share of a score batch's negatives drawn from the data's background windows (failed
    /// picks), when it has any; the rest are hard and random negatives as before.
    #[serde(default = "default_background_fraction")]
    pub background_fraction: f64,
    /// Copy-paste: share of the crops built around a labelled object (positives and hard
    /// negatives) whose pixels off the object's mask are replaced by another background
    /// (0 = off; default 0.5). The object then comes on backgrounds its own image never
    /// showed, so the network cannot tie "object" to the few table textures the robot saw.
    /// Configurations written before it existed read as 0.
    #[serde(default)]
    pub paste: f64,
    /// Of those pastes, the share whose new background is a random texture (oriented
    /// gratings of random period, sharpness and colours) rather than a random window of
    /// another training image; the same share of random negatives becomes a pure texture
    /// crop, so patterns alone are background (default 0.5). On the sim, 1200 RSL steps on
    /// a demo's self-labels gave test AP@0.3 0.21 / 0.17 (two seeds) without pasting, 0.16
    /// with image pastes only, 0.29 with textures only and 0.29 with half of each
    /// (docs/results.md).
    #[serde(default)]
    pub paste_texture: f64,
}

/// 0.2: on the sim a third of the windows lie on a real object (a missed grasp looks like
/// background), and at 0.5 they cost AP; at 0.2 they are on par with none (docs/results.md).
fn default_background_fraction() -> f64 {
    0.2
}

/// The augmentation of one crop (see the module notes), applied identically to its mask.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augment {
    /// Mirror left-right (after the transpose).
    pub flip: bool,
    /// Swap rows and columns.
    pub transpose: bool,
    /// Output channel c takes input channel `perm[c]`.
    pub perm: [usize; 3],
    /// Per output channel gain (brightness included).
    pub gain: [f32; 3],
    /// Saturation factor (1 = unchanged, 0 = grey).
    pub saturation: f32,
    /// Rotation of the sampling grid about the window centre, in radians (counter-clockwise
    /// in image coordinates, applied before the flip and transpose).
    pub angle: f64,
}

impl Augment {
    /// No change.
    pub const NONE: Augment = Augment {
        flip: false,
        transpose: false,
        perm: [0, 1, 2],
        gain: [1.0; 3],
        saturation: 1.0,
        angle: 0.0,
    };

    /// Where sample (v, u) of a side×side grid lands: (row, column).
    fn place(&self, v: usize, u: usize, side: usize) -> (usize, usize) {
        let (r, c) = if self.transpose { (u, v) } else { (v, u) };
        (r, if self.flip { side - 1 - c } else { c })
    }

    /// The image-space offset of a sampling-grid offset `(dx, dy)` (both in image pixels
    /// from the window centre) under the rotation.
    fn rotate(&self, dx: f64, dy: f64) -> (f64, f64) {
        if self.angle == 0.0 {
            return (dx, dy);
        }
        let (sin, cos) = self.angle.sin_cos();
        (cos * dx - sin * dy, sin * dx + cos * dy)
    }
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            scale_jitter: 0.25,
            pos_shift: 16.0,
            neg_shift: 64.0,
            wrong_scale: (0.5, 1.0),
            pos_fraction: 0.5,
            hard_fraction: 0.5,
            flip: true,
            brightness: 0.1,
            transpose: true,
            channel_shuffle: true,
            colour_gain: 0.2,
            saturation: 0.5,
            rotate: 45.0,
            background_fraction: default_background_fraction(),
            paste: 0.5,
            paste_texture: 0.5,
        }
    }
}

/// Which loss a batch is for (they alternate 50/50).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BatchKind {
    /// Positives and negatives with 0/1 labels for the score head.
    Score,
    /// Positives only, with their mask targets, for the mask head.
    Mask,
}

/// One prepared batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// What the batch trains.
    pub kind: BatchKind,
    /// Number of samples.
    pub size: usize,
    /// Crop side in pixels.
    pub crop: usize,
    /// Crops `[size, 3, crop, crop]`, RGB in [0,1], row-major.
    pub images: Vec<f32>,
    /// Score labels `[size]` (1 positive, 0 negative); all 1 for mask batches.
    pub labels: Vec<f32>,
    /// Mask targets `[size, M, M]` 0/1 (empty for score batches).
    pub masks: Vec<u8>,
}

/// A window placement: centre in image pixels and scale (network px per image px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// Centre x in image pixels.
    pub cx: f64,
    /// Centre y in image pixels.
    pub cy: f64,
    /// Network pixels per image pixel.
    pub f: f64,
}

/// Draws training windows from a [`Dataset`].
pub struct Sampler {
    data: Arc<dyn Dataset>,
    net: NetConfig,
    cfg: SamplingConfig,
    rng: ChaCha8Rng,
    /// Images with at least one object.
    with_objects: Vec<usize>,
    /// Images with at least one object whose mask is a mask target (not score-only).
    with_masks: Vec<usize>,
    /// Object sizes over the set, for random negative scales.
    sizes: Vec<f64>,
    /// The median object size: the extent of a background window that has none.
    typical: f64,
    /// Background windows `(image, index)` that no object of their image contradicts.
    backgrounds: Vec<(usize, usize)>,
    /// Images random negatives are drawn from: those without background windows (an image
    /// with one is unlabelled apart from it).
    random_pool: Vec<usize>,
}

impl std::fmt::Debug for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sampler")
            .field("images", &self.data.len())
            .finish_non_exhaustive()
    }
}

impl Sampler {
    /// A sampler over `data`; fails when the set has no object at all.
    pub fn new(
        data: Arc<dyn Dataset>,
        net: &NetConfig,
        cfg: &SamplingConfig,
        seed: u64,
    ) -> Result<Self, ModelError> {
        let with_objects: Vec<usize> = (0..data.len())
            .filter(|&i| !data.image(i).objects.is_empty())
            .collect();
        let sizes: Vec<f64> = with_objects
            .iter()
            .flat_map(|&i| data.image(i).objects.iter().map(Instance::size))
            .collect();
        let refuse = |message: &str| {
            let path = match data.info().sources.first() {
                Some(SourceInfo::Coco { path, .. }) => path.clone(),
                _ => PathBuf::from("<memory>"),
            };
            Err(ModelError::Data {
                path,
                message: message.into(),
            })
        };
        if with_objects.is_empty() {
            return refuse("no object instance to train on");
        }
        let with_masks: Vec<usize> = with_objects
            .iter()
            .copied()
            .filter(|&i| data.image(i).objects.iter().any(|o| !o.score_only))
            .collect();
        if with_masks.is_empty() {
            return refuse("every object instance is score-only: no mask to train on");
        }
        let random_pool: Vec<usize> = (0..data.len())
            .filter(|&i| data.image(i).negatives.is_empty())
            .collect();
        let typical = {
            let mut v = sizes.clone();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let mut s = Self {
            typical,
            data,
            net: net.clone(),
            cfg: cfg.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            with_objects,
            with_masks,
            sizes,
            backgrounds: Vec::new(),
            random_pool,
        };
        // A background window never overrides a positive: one that an object of its own
        // image is near-positive for (at the window's own scale) is dropped.
        for i in 0..s.data.len() {
            for k in 0..s.data.image(i).negatives.len() {
                let w = s.background_at(i, k, 0.0, [0.0, 0.0]);
                if w.is_some_and(|w| s.clear_negative(i, &w)) {
                    s.backgrounds.push((i, k));
                }
            }
        }
        Ok(s)
    }

    /// Background windows the sampler draws from (those no positive contradicts).
    pub fn background_windows(&self) -> usize {
        self.backgrounds.len()
    }

    /// Window `k` of image `img` at log2 scale offset `e` and shift `d` (network pixels).
    fn background_at(&self, img: usize, k: usize, e: f64, d: [f64; 2]) -> Option<Window> {
        let b = self.data.image(img).negatives.get(k)?;
        let size = b.size.unwrap_or(self.typical);
        let f = self.net.object_size * 2f64.powf(e) / size.max(1.0);
        Some(Window {
            cx: b.center[0] + d[0] / f,
            cy: b.center[1] + d[1] / f,
            f,
        })
    }

    /// A score negative at one of the data's background windows, jittered like a positive.
    pub fn background_negative(&mut self) -> Option<(usize, Window)> {
        if self.backgrounds.is_empty() {
            return None;
        }
        let (img, k) = self.backgrounds[self.rng.random_range(0..self.backgrounds.len())];
        let j = self.cfg.scale_jitter;
        let s = self.cfg.pos_shift * self.unit();
        for _ in 0..5 {
            let e = self.rng.random_range(-j..=j);
            let d = [self.rng.random_range(-s..=s), self.rng.random_range(-s..=s)];
            if let Some(w) = self.background_at(img, k, e, d)
                && self.clear_negative(img, &w)
            {
                return Some((img, w));
            }
        }
        self.background_at(img, k, 0.0, [0.0, 0.0])
            .map(|w| (img, w))
    }

    fn unit(&self) -> f64 {
        self.net.window as f64 / 192.0
    }

    /// A positive window for object `o` of image `img`.
    pub fn positive(&mut self, img: usize, o: usize) -> Window {
        let obj = &self.data.image(img).objects[o];
        let [ox, oy] = obj.centre();
        let j = self.cfg.scale_jitter;
        let f =
            self.net.object_size * 2f64.powf(self.rng.random_range(-j..=j)) / obj.size().max(1.0);
        let s = self.cfg.pos_shift * self.unit();
        let (dx, dy) = (self.rng.random_range(-s..=s), self.rng.random_range(-s..=s));
        Window {
            cx: ox + dx / f,
            cy: oy + dy / f,
            f,
        }
    }

    /// Whether object `obj` is near-positive for window `w` (so `w` must not be a negative).
    pub fn near_positive(&self, obj: &Instance, w: &Window) -> bool {
        let [ox, oy] = obj.centre();
        let l1 = ((ox - w.cx).abs() + (oy - w.cy).abs()) * w.f;
        let ratio = (obj.size() * w.f / self.net.object_size).log2().abs();
        l1 <= self.cfg.neg_shift * self.unit() && ratio < self.cfg.wrong_scale.0
    }

    fn clear_negative(&self, img: usize, w: &Window) -> bool {
        self.data
            .image(img)
            .objects
            .iter()
            .all(|o| !self.near_positive(o, w))
    }

    /// A hard negative near object `o` of image `img`, if one was found in a few tries.
    pub fn hard_negative(&mut self, img: usize, o: usize) -> Option<Window> {
        for _ in 0..10 {
            let mut w = self.positive(img, o);
            if self.rng.random_bool(0.5) {
                let min = self.cfg.neg_shift * self.unit();
                let l1 = self.rng.random_range(min * 1.01..=min * 2.0) / w.f;
                let t = self.rng.random_range(0.0..=1.0);
                let sx = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let sy = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                w.cx += sx * t * l1;
                w.cy += sy * (1.0 - t) * l1;
            } else {
                let (a, b) = self.cfg.wrong_scale;
                let e = self.rng.random_range(a..=b);
                w.f *= 2f64.powf(if self.rng.random_bool(0.5) { e } else { -e });
            }
            if self.clear_negative(img, &w) {
                return Some(w);
            }
        }
        None
    }

    /// A random window of image `img` with no near-positive object, if found in a few tries.
    pub fn random_negative(&mut self, img: usize) -> Option<Window> {
        let (iw, ih) = {
            let im = &self.data.image(img).rgb;
            (f64::from(im.width()), f64::from(im.height()))
        };
        for _ in 0..20 {
            let size = self.sizes[self.rng.random_range(0..self.sizes.len())];
            let f =
                self.net.object_size * 2f64.powf(self.rng.random_range(-1.0..=1.0)) / size.max(1.0);
            let w = Window {
                cx: self.rng.random_range(0.0..iw),
                cy: self.rng.random_range(0.0..ih),
                f,
            };
            if self.clear_negative(img, &w) {
                return Some(w);
            }
        }
        None
    }

    /// A uniformly drawn image with objects and one of its objects; for a mask target
    /// (`mask`), one whose mask is known.
    fn random_object(&mut self, mask: bool) -> (usize, usize) {
        let pool = if mask {
            &self.with_masks
        } else {
            &self.with_objects
        };
        let img = pool[self.rng.random_range(0..pool.len())];
        let objects = &self.data.image(img).objects;
        if !mask {
            return (img, self.rng.random_range(0..objects.len()));
        }
        let known = objects.iter().filter(|o| !o.score_only).count();
        let k = self.rng.random_range(0..known);
        let o = (0..objects.len())
            .filter(|&i| !objects[i].score_only)
            .nth(k)
            .expect("with_masks holds images with a known mask");
        (img, o)
    }

    /// Draws one batch of `size` samples of `kind`.
    pub fn batch(&mut self, kind: BatchKind, size: usize) -> Batch {
        let crop = self.net.crop();
        let m = self.net.mask_size;
        let mut out = Batch {
            kind,
            size,
            crop,
            images: Vec::with_capacity(size * 3 * crop * crop),
            labels: Vec::with_capacity(size),
            masks: Vec::with_capacity(if kind == BatchKind::Mask {
                size * m * m
            } else {
                0
            }),
        };
        for n in 0..size {
            let positive =
                kind == BatchKind::Mask || (n as f64) < self.cfg.pos_fraction * size as f64;
            let (img, w, obj) = if positive {
                let (img, o) = self.random_object(kind == BatchKind::Mask);
                (img, self.positive(img, o), Some(o))
            } else {
                self.negative()
            };
            let aug = self.augment();
            let start = out.images.len();
            render_crop(self.data.image(img), &w, &self.net, &aug, &mut out.images);
            let paste = self.cfg.paste > 0.0 && self.rng.random_bool(self.cfg.paste.min(1.0));
            if paste {
                let texture = self.rng.random_bool(self.cfg.paste_texture.clamp(0.0, 1.0));
                let donor = if texture {
                    self.texture_crop()
                } else {
                    self.donor_crop(w.f)
                };
                let crop = &mut out.images[start..];
                match obj {
                    // A score-only object's mask is not its shape: nothing is pasted around it.
                    Some(o) if self.data.image(img).objects[o].score_only => {}
                    Some(o) => {
                        let keep = crop_mask(&self.data.image(img).objects[o], &w, &self.net, &aug);
                        paste_over(crop, &donor, &keep);
                    }
                    // A random or background negative: only a texture replaces it whole.
                    None if texture => crop.copy_from_slice(&donor),
                    None => {}
                }
            }
            out.labels.push(if positive { 1.0 } else { 0.0 });
            if kind == BatchKind::Mask {
                let obj = obj.expect("mask batches hold positives only; this is a bug");
                render_mask(
                    &self.data.image(img).objects[obj],
                    &w,
                    &self.net,
                    &aug,
                    &mut out.masks,
                );
            }
        }
        out
    }

    /// Draws one crop's augmentation.
    fn augment(&mut self) -> Augment {
        let cfg = &self.cfg;
        let flip = cfg.flip && self.rng.random_bool(0.5);
        let transpose = cfg.transpose && self.rng.random_bool(0.5);
        let mut perm = [0, 1, 2];
        if cfg.channel_shuffle {
            // Fisher–Yates over the three channels.
            for i in (1..3).rev() {
                perm.swap(i, self.rng.random_range(0..=i));
            }
        }
        let mut jitter = |r: f32| {
            if r > 0.0 {
                1.0 + self.rng.random_range(-r..=r)
            } else {
                1.0
            }
        };
        let brightness = jitter(cfg.brightness);
        let gain = [0; 3].map(|_| brightness * jitter(cfg.colour_gain));
        let saturation = jitter(cfg.saturation);
        let angle = if cfg.rotate > 0.0 {
            self.rng.random_range(-cfg.rotate..=cfg.rotate).to_radians()
        } else {
            0.0
        };
        Augment {
            flip,
            transpose,
            perm,
            gain,
            saturation,
            angle,
        }
    }

    /// The crop of a random window of a random image at about scale `f`, with its own
    /// augmentation: another background for a pasted object.
    fn donor_crop(&mut self, f: f64) -> Vec<f32> {
        let img = self.rng.random_range(0..self.data.len());
        let (iw, ih) = {
            let im = &self.data.image(img).rgb;
            (f64::from(im.width()), f64::from(im.height()))
        };
        let w = Window {
            cx: self.rng.random_range(0.0..iw.max(1.0)),
            cy: self.rng.random_range(0.0..ih.max(1.0)),
            f: f * 2f64.powf(self.rng.random_range(-0.5..=0.5)),
        };
        let aug = self.augment();
        let mut out = Vec::new();
        render_crop(self.data.image(img), &w, &self.net, &aug, &mut out);
        out
    }

    /// A random texture crop: one to three oriented gratings of random period and phase,
    /// summed and passed through a sigmoid of random sharpness (from soft waves to hard
    /// stripes and checkers), blending two random colours, plus pixel noise.
    fn texture_crop(&mut self) -> Vec<f32> {
        let crop = self.net.crop();
        let waves: Vec<(f64, f64, f64)> = (0..self.rng.random_range(1..=3))
            .map(|_| {
                let angle = self.rng.random_range(0.0..std::f64::consts::PI);
                let period = 2f64.powf(self.rng.random_range(2.0..=(crop as f64 / 2.0).log2()));
                let k = std::f64::consts::TAU / period;
                let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
                (k * angle.cos(), k * angle.sin(), phase)
            })
            .collect();
        let sharp = 2f64.powf(self.rng.random_range(-1.0..=4.0));
        let colours: [[f32; 3]; 2] =
            [0; 2].map(|_| [0; 3].map(|_| self.rng.random_range(0.0..=1.0)));
        let noise = self.rng.random_range(0.0..=0.08f32);
        let plane = crop * crop;
        let mut out = vec![0.0; 3 * plane];
        for v in 0..crop {
            for u in 0..crop {
                let s: f64 = waves
                    .iter()
                    .map(|&(kx, ky, ph)| (kx * u as f64 + ky * v as f64 + ph).sin())
                    .sum();
                let t = (1.0 / (1.0 + (-sharp * s).exp())) as f32;
                for c in 0..3 {
                    let n = if noise > 0.0 {
                        self.rng.random_range(-noise..=noise)
                    } else {
                        0.0
                    };
                    let val = colours[0][c] * (1.0 - t) + colours[1][c] * t + n;
                    out[c * plane + v * crop + u] = val.clamp(0.0, 1.0);
                }
            }
        }
        out
    }

    fn negative(&mut self) -> (usize, Window, Option<usize>) {
        if !self.backgrounds.is_empty()
            && self
                .rng
                .random_bool(self.cfg.background_fraction.clamp(0.0, 1.0))
            && let Some((img, w)) = self.background_negative()
        {
            return (img, w, None);
        }
        for _ in 0..200 {
            if self.rng.random_bool(self.cfg.hard_fraction) {
                let (img, o) = self.random_object(true);
                if let Some(w) = self.hard_negative(img, o) {
                    return (img, w, Some(o));
                }
            } else if !self.random_pool.is_empty() {
                let img = self.random_pool[self.rng.random_range(0..self.random_pool.len())];
                if let Some(w) = self.random_negative(img) {
                    return (img, w, None);
                }
            }
        }
        // Crowded set: zoom out until every object of a random image is far below the
        // canonical size (a wrong-scale negative by construction).
        let img = self.with_objects[self.rng.random_range(0..self.with_objects.len())];
        let im = self.data.image(img);
        let largest = im.objects.iter().map(Instance::size).fold(1.0, f64::max);
        let w = Window {
            cx: f64::from(im.rgb.width()) / 2.0,
            cy: f64::from(im.rgb.height()) / 2.0,
            f: self.net.object_size / (largest * 2f64.powf(self.cfg.wrong_scale.0 + 1.0)),
        };
        (img, w, None)
    }
}

/// Appends the `[3, crop, crop]` planes of window `w` (with context) to `out`: bilinear
/// samples of the image, the image mean outside it, transformed by `aug`.
pub fn render_crop(
    img: &TrainImage,
    w: &Window,
    net: &NetConfig,
    aug: &Augment,
    out: &mut Vec<f32>,
) {
    let crop = net.crop();
    let half = crop as f64 / 2.0;
    let (iw, ih) = (img.rgb.width() as i64, img.rgb.height() as i64);
    let raw = img.rgb.as_raw();
    let start = out.len();
    out.resize(start + 3 * crop * crop, 0.0);
    let plane = crop * crop;
    let fetch = |x: i64, y: i64, c: usize| -> f32 {
        if x < 0 || y < 0 || x >= iw || y >= ih {
            img.mean[c]
        } else {
            f32::from(raw[((y * iw + x) * 3) as usize + c]) / 255.0
        }
    };
    for v in 0..crop {
        let dy = (v as f64 + 0.5 - half) / w.f;
        for u in 0..crop {
            let (ox, oy) = aug.rotate((u as f64 + 0.5 - half) / w.f, dy);
            let (x, y) = (w.cx + ox - 0.5, w.cy + oy - 0.5);
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
            let (x0, y0) = (x0 as i64, y0 as i64);
            let (row, col) = aug.place(v, u, crop);
            let rgb = [0, 1, 2].map(|c| {
                let top = fetch(x0, y0, c) * (1.0 - fx) + fetch(x0 + 1, y0, c) * fx;
                let bot = fetch(x0, y0 + 1, c) * (1.0 - fx) + fetch(x0 + 1, y0 + 1, c) * fx;
                top * (1.0 - fy) + bot * fy
            });
            let grey = (rgb[0] + rgb[1] + rgb[2]) / 3.0;
            for c in 0..3 {
                let val = grey + (rgb[aug.perm[c]] - grey) * aug.saturation;
                out[start + c * plane + row * crop + col] = (val * aug.gain[c]).clamp(0.0, 1.0);
            }
        }
    }
}

/// Whether each sample of the crop grid of `w` (row-major, as `aug` places the crop's
/// pixels) lies on `obj`: the pixels a paste keeps.
pub fn crop_mask(obj: &Instance, w: &Window, net: &NetConfig, aug: &Augment) -> Vec<bool> {
    let crop = net.crop();
    let half = crop as f64 / 2.0;
    let mut keep = vec![false; crop * crop];
    for v in 0..crop {
        let dy = (v as f64 + 0.5 - half) / w.f;
        for u in 0..crop {
            let (ox, oy) = aug.rotate((u as f64 + 0.5 - half) / w.f, dy);
            let (x, y) = ((w.cx + ox).floor() as i64, (w.cy + oy).floor() as i64);
            let (row, col) = aug.place(v, u, crop);
            keep[row * crop + col] = obj.contains(x, y);
        }
    }
    keep
}

/// Replaces the pixels of `crop` (`[3, side, side]` planes) where `keep` is false by
/// `donor`'s.
fn paste_over(crop: &mut [f32], donor: &[f32], keep: &[bool]) {
    let plane = keep.len();
    for c in 0..3 {
        for (i, &k) in keep.iter().enumerate() {
            if !k {
                crop[c * plane + i] = donor[c * plane + i];
            }
        }
    }
}

/// Appends the M×M mask target of `obj` over the central window of `w` to `out` (nearest
/// sample at each cell centre, placed as `aug` places the crop's pixels).
pub fn render_mask(obj: &Instance, w: &Window, net: &NetConfig, aug: &Augment, out: &mut Vec<u8>) {
    let m = net.mask_size;
    let win = net.window as f64;
    let start = out.len();
    out.resize(start + m * m, 0);
    for p in 0..m {
        let wy = (p as f64 + 0.5) * win / m as f64 - win / 2.0;
        for q in 0..m {
            let wx = (q as f64 + 0.5) * win / m as f64 - win / 2.0;
            let (ox, oy) = aug.rotate(wx / w.f, wy / w.f);
            let (x, y) = ((w.cx + ox).floor() as i64, (w.cy + oy).floor() as i64);
            let (row, col) = aug.place(p, q, m);
            out[start + row * m + col] = u8::from(obj.contains(x, y));
        }
    }
}

/// Prepares batches on a background thread; score and mask batches alternate, starting with
/// a score batch. Dropping the loader stops the thread.
pub struct Loader {
    rx: Option<Receiver<Batch>>,
    handle: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Loader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Loader").finish_non_exhaustive()
    }
}

impl Loader {
    /// Starts the loader thread with a queue of `queue` prepared batches.
    pub fn spawn(mut sampler: Sampler, batch: usize, queue: usize) -> Self {
        let (tx, rx): (SyncSender<Batch>, Receiver<Batch>) = sync_channel(queue.max(1));
        let handle = std::thread::Builder::new()
            .name("commonfate-loader".into())
            .spawn(move || {
                for i in 0u64.. {
                    let kind = if i % 2 == 0 {
                        BatchKind::Score
                    } else {
                        BatchKind::Mask
                    };
                    if tx.send(sampler.batch(kind, batch)).is_err() {
                        break;
                    }
                }
            })
            .expect("spawning the loader thread failed; the OS is out of threads");
        Self {
            rx: Some(rx),
            handle: Some(handle),
        }
    }

    /// The next batch (blocks until it is ready).
    pub fn next_batch(&self) -> Batch {
        self.rx
            .as_ref()
            .and_then(|rx| rx.recv().ok())
            .expect("the loader thread ended early; this is a bug")
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the receiver makes the thread's next send fail, ending its loop.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Synthetic COCO sets for tests and benchmarks: coloured rectangles and discs on noise.
pub mod synthetic {
    use super::*;
    use commonfate_proto::coco::{CocoAnnotation, CocoImage};
    use image::Rgb;

    /// An image with `objects` coloured shapes on a noisy background, and their masks.
    pub fn image(
        width: u32,
        height: u32,
        objects: usize,
        rng: &mut impl Rng,
    ) -> (RgbImage, Vec<Mask>) {
        let mut img = RgbImage::from_fn(width, height, |_, _| {
            let n = rng.random_range(90u8..130);
            Rgb([n, n.saturating_add(5), n])
        });
        let mut masks: Vec<Mask> = Vec::new();
        let mut taken = Mask::new(width, height);
        let min_side = (width.min(height) / 6).max(4);
        let max_side = (width.min(height) / 3).max(min_side + 1);
        for _ in 0..objects {
            for _try in 0..20 {
                let w = rng.random_range(min_side..=max_side);
                let h = rng.random_range(min_side..=max_side);
                if w >= width || h >= height {
                    break;
                }
                let x = rng.random_range(0..width - w);
                let y = rng.random_range(0..height - h);
                let disc = rng.random_bool(0.5);
                let m = Mask::from_fn(width, height, |px, py| {
                    if px < x || py < y || px >= x + w || py >= y + h {
                        return false;
                    }
                    if !disc {
                        return true;
                    }
                    let (dx, dy) = (
                        (f64::from(px - x) + 0.5) / f64::from(w) - 0.5,
                        (f64::from(py - y) + 0.5) / f64::from(h) - 0.5,
                    );
                    dx * dx + dy * dy <= 0.25
                });
                if m.intersection(&taken) > 0 {
                    continue;
                }
                let colour = Rgb([
                    rng.random_range(150..=255),
                    rng.random_range(0..=100),
                    rng.random_range(0..=255),
                ]);
                for py in 0..height {
                    for px in 0..width {
                        if m.get(px, py) {
                            img.put_pixel(px, py, colour);
                        }
                    }
                }
                taken = taken
                    .or(&m)
                    .expect("masks of one image share its size; this is a bug");
                masks.push(m);
                break;
            }
        }
        (img, masks)
    }

    /// Writes a COCO directory of `images` synthetic images to `dir`.
    pub fn write_coco(
        dir: &Path,
        images: usize,
        width: u32,
        height: u32,
        seed: u64,
    ) -> Result<(), ModelError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut ds = CocoDataset::new();
        std::fs::create_dir_all(dir.join("images")).map_err(|e| ModelError::io(dir, e))?;
        let mut ann_id = 1;
        for i in 0..images {
            let (img, masks) = image(width, height, rng.random_range(1..=3), &mut rng);
            let file_name = format!("{i:05}.png");
            let path = dir.join("images").join(&file_name);
            img.save(&path).map_err(|e| ModelError::Data {
                path: path.clone(),
                message: e.to_string(),
            })?;
            let id = i as u64 + 1;
            ds.images.push(CocoImage {
                id,
                file_name,
                width,
                height,
                background: None,
                object_ids: None,
                camera: None,
                split: None,
                negative_windows: Vec::new(),
                sha256: None,
            });
            for m in &masks {
                ds.annotations
                    .push(CocoAnnotation::from_mask(ann_id, id, m));
                ann_id += 1;
            }
        }
        ds.save(dir).map_err(|e| ModelError::Data {
            path: dir.to_path_buf(),
            message: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_set() -> Arc<dyn Dataset> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let images = (0..4)
            .map(|i| {
                let (img, masks) = synthetic::image(96, 80, 2, &mut rng);
                TrainImage::new(format!("{i}"), img, &masks)
            })
            .collect();
        Arc::new(TrainSet::from_images("tiny", images))
    }

    #[test]
    fn replay_makes_its_share_of_the_images_with_objects_without_copying() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let set = |n: usize, name: &str, rng: &mut ChaCha8Rng| {
            let images = (0..n)
                .map(|i| {
                    let (img, masks) = synthetic::image(64, 48, 1, rng);
                    TrainImage::new(format!("{name}{i}"), img, &masks)
                })
                .collect();
            TrainSet::from_images(name, images)
        };
        let base = set(30, "robot", &mut rng);
        let replay = set(5, "passive", &mut rng);
        let r = Replay::new(base, replay, 0.25);
        // 0.25 / 0.75 × 30 / 5 = 2 repeats: 10 of the 40 images are replayed.
        assert_eq!(r.repeats(), 2);
        assert_eq!(r.len(), 40);
        let replayed = (0..r.len())
            .filter(|&i| r.image(i).name.starts_with("passive"))
            .count();
        assert_eq!(replayed, 10);
        assert!(std::ptr::eq(r.image(30), r.image(35)));
        assert_eq!(r.image(34).name, "passive4");
        // The set's description counts each image once.
        assert_eq!(r.info().images, 35);
        assert_eq!(r.info().sources.len(), 2);
        // A share of 0 still replays every image once.
        let r0 = Replay::new(set(3, "a", &mut rng), set(2, "b", &mut rng), 0.0);
        assert_eq!((r0.repeats(), r0.len()), (1, 5));
    }

    #[test]
    fn batches_have_the_promised_shapes_and_labels() {
        let net = NetConfig::tiny();
        let mut s = Sampler::new(tiny_set(), &net, &SamplingConfig::default(), 1).unwrap();
        let b = s.batch(BatchKind::Score, 8);
        assert_eq!(b.images.len(), 8 * 3 * net.crop() * net.crop());
        assert_eq!(b.labels.iter().filter(|&&l| l == 1.0).count(), 4);
        assert!(b.images.iter().all(|v| (0.0..=1.0).contains(v)));
        let b = s.batch(BatchKind::Mask, 5);
        assert_eq!(b.masks.len(), 5 * net.mask_size * net.mask_size);
        // Positives are centred on their object: the target's centre cell is (almost always)
        // foreground and the mask is not the whole window.
        let m = net.mask_size;
        for t in b.masks.chunks(m * m) {
            let area: usize = t.iter().map(|&v| usize::from(v)).sum();
            assert!(area > 0 && area < m * m, "area {area}");
        }
    }

    #[test]
    fn negatives_are_far_from_every_object() {
        let net = NetConfig::tiny();
        let mut s = Sampler::new(tiny_set(), &net, &SamplingConfig::default(), 2).unwrap();
        for _ in 0..50 {
            let (img, w, _) = s.negative();
            assert!(s.clear_negative(img, &w));
        }
        // And a positive for an object is near-positive for it.
        let w = s.positive(0, 0);
        assert!(s.near_positive(&s.data.image(0).objects[0], &w));
    }

    #[test]
    fn augmentation_moves_crop_and_mask_together() {
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (rgb, masks) = synthetic::image(90, 70, 2, &mut rng);
        let img = TrainImage::new("x", rgb, &masks);
        let obj = &img.objects[0];
        let w = Window {
            cx: 40.3,
            cy: 33.7,
            f: 0.9,
        };
        let (crop, m) = (net.crop(), net.mask_size);
        let plane = crop * crop;
        let (mut base, mut base_mask) = (Vec::new(), Vec::new());
        render_crop(&img, &w, &net, &Augment::NONE, &mut base);
        render_mask(obj, &w, &net, &Augment::NONE, &mut base_mask);
        assert!(base_mask.contains(&1) && base_mask.contains(&0));
        for (flip, transpose) in [(true, false), (false, true), (true, true)] {
            let aug = Augment {
                flip,
                transpose,
                perm: [2, 0, 1],
                ..Augment::NONE
            };
            let (mut got, mut got_mask) = (Vec::new(), Vec::new());
            render_crop(&img, &w, &net, &aug, &mut got);
            render_mask(obj, &w, &net, &aug, &mut got_mask);
            for v in 0..crop {
                for u in 0..crop {
                    let (r, c) = aug.place(v, u, crop);
                    for ch in 0..3 {
                        let want = base[aug.perm[ch] * plane + v * crop + u];
                        assert_eq!(got[ch * plane + r * crop + c], want);
                    }
                }
            }
            for p in 0..m {
                for q in 0..m {
                    let (r, c) = aug.place(p, q, m);
                    assert_eq!(got_mask[r * m + c], base_mask[p * m + q]);
                }
            }
            assert_ne!(got_mask, base_mask, "{flip} {transpose}: the mask moved");
        }
        // Saturation 0 is grey; a gain scales its channel.
        let grey = Augment {
            saturation: 0.0,
            gain: [1.0, 0.5, 1.0],
            ..Augment::NONE
        };
        let mut got = Vec::new();
        render_crop(&img, &w, &net, &grey, &mut got);
        for i in 0..plane {
            let g = (base[i] + base[plane + i] + base[2 * plane + i]) / 3.0;
            assert!((got[i] - g).abs() < 1e-6);
            assert!((got[plane + i] - 0.5 * g).abs() < 1e-6);
        }
    }

    #[test]
    fn a_quarter_turn_moves_crop_and_mask_together() {
        // Rotating the sampling grid by 90° reads at (−dy, dx) what the plain grid reads at
        // (dx, dy): output (v, u) is the plain crop's (u, side − 1 − v), in pixels and mask.
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (rgb, masks) = synthetic::image(90, 70, 2, &mut rng);
        let img = TrainImage::new("x", rgb, &masks);
        let obj = &img.objects[0];
        let [cx, cy] = obj.centre();
        let w = Window {
            cx: cx + 0.3,
            cy: cy - 0.2,
            f: 0.9,
        };
        let (crop, m) = (net.crop(), net.mask_size);
        let plane = crop * crop;
        let quarter = Augment {
            angle: std::f64::consts::FRAC_PI_2,
            ..Augment::NONE
        };
        let (mut base, mut base_mask, mut got, mut got_mask) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        render_crop(&img, &w, &net, &Augment::NONE, &mut base);
        render_mask(obj, &w, &net, &Augment::NONE, &mut base_mask);
        render_crop(&img, &w, &net, &quarter, &mut got);
        render_mask(obj, &w, &net, &quarter, &mut got_mask);
        for ch in 0..3 {
            for v in 0..crop {
                for u in 0..crop {
                    let want = base[ch * plane + u * crop + (crop - 1 - v)];
                    assert!((got[ch * plane + v * crop + u] - want).abs() < 1e-4);
                }
            }
        }
        for v in 0..m {
            for u in 0..m {
                assert_eq!(got_mask[v * m + u], base_mask[u * m + (m - 1 - v)]);
            }
        }
        assert!(base_mask.contains(&1));
        assert_ne!(got_mask, base_mask, "the mask turned with the crop");
    }

    #[test]
    fn sampled_augmentations_stay_in_range() {
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let images = (0..2)
            .map(|i| {
                let (img, masks) = synthetic::image(80, 64, 2, &mut rng);
                TrainImage::new(format!("{i}"), img, &masks)
            })
            .collect();
        let set = Arc::new(TrainSet::from_images("aug", images));
        let cfg = SamplingConfig {
            rotate: 30.0,
            ..SamplingConfig::default()
        };
        let mut sampler = Sampler::new(set, &net, &cfg, 1).unwrap();
        let mut perms = std::collections::HashSet::new();
        let mut widest: f64 = 0.0;
        for _ in 0..200 {
            let a = sampler.augment();
            widest = widest.max(a.angle.abs());
            let mut sorted = a.perm;
            sorted.sort_unstable();
            assert_eq!(sorted, [0, 1, 2]);
            perms.insert(a.perm);
            let lo = (1.0 - cfg.brightness) * (1.0 - cfg.colour_gain);
            let hi = (1.0 + cfg.brightness) * (1.0 + cfg.colour_gain);
            assert!(a.gain.iter().all(|g| (lo..=hi).contains(g)));
            assert!((1.0 - cfg.saturation..=1.0 + cfg.saturation).contains(&a.saturation));
            assert!(a.angle.abs() <= cfg.rotate.to_radians() + 1e-12);
        }
        assert_eq!(perms.len(), 6, "every channel order is drawn");
        assert!(widest > 20f64.to_radians(), "rotations are drawn: {widest}");
        let batch = sampler.batch(BatchKind::Mask, 4);
        assert!(batch.images.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    /// A one-object image exactly the tiny preset's crop in size, and the window whose crop
    /// is the image itself.
    fn crop_sized_image() -> (NetConfig, RgbImage, Vec<Mask>, TrainImage, Window) {
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (rgb, masks) = synthetic::image(net.crop() as u32, net.crop() as u32, 1, &mut rng);
        let img = TrainImage::new("x", rgb.clone(), &masks);
        let half = net.crop() as f64 / 2.0;
        let w = Window {
            cx: half,
            cy: half,
            f: 1.0,
        };
        (net, rgb, masks, img, w)
    }

    #[test]
    fn identity_window_reproduces_the_image() {
        let (net, rgb, _, img, w) = crop_sized_image();
        let mut out = Vec::new();
        render_crop(&img, &w, &net, &Augment::NONE, &mut out);
        let plane = net.crop() * net.crop();
        for (i, p) in rgb.pixels().enumerate() {
            assert!((out[i] - f32::from(p.0[0]) / 255.0).abs() < 1e-6);
            assert!((out[2 * plane + i] - f32::from(p.0[2]) / 255.0).abs() < 1e-6);
        }
    }

    #[test]
    fn a_paste_keeps_the_object_and_replaces_the_rest() {
        let (net, _, masks, img, w) = crop_sized_image();
        let aug = Augment {
            flip: true,
            ..Augment::NONE
        };
        let mut crop = Vec::new();
        render_crop(&img, &w, &net, &aug, &mut crop);
        let original = crop.clone();
        let keep = crop_mask(&img.objects[0], &w, &net, &aug);
        assert_eq!(keep.iter().filter(|&&k| k).count() as u64, masks[0].area());
        let donor = vec![0.25; crop.len()];
        paste_over(&mut crop, &donor, &keep);
        let plane = keep.len();
        for c in 0..3 {
            for (i, &k) in keep.iter().enumerate() {
                let want = if k { original[c * plane + i] } else { 0.25 };
                assert_eq!(crop[c * plane + i], want);
            }
        }
    }

    #[test]
    fn texture_crops_are_patterns_in_range() {
        let set = tiny_set();
        let net = NetConfig::tiny();
        let mut s = Sampler::new(set, &net, &SamplingConfig::default(), 9).unwrap();
        for _ in 0..20 {
            let t = s.texture_crop();
            assert_eq!(t.len(), 3 * net.crop() * net.crop());
            assert!(t.iter().all(|v| (0.0..=1.0).contains(v)));
            let (lo, hi) = t
                .iter()
                .fold((1f32, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
            assert!(hi > lo, "a flat texture");
        }
    }

    #[test]
    fn loader_alternates_and_stops() {
        let net = NetConfig::tiny();
        let s = Sampler::new(tiny_set(), &net, &SamplingConfig::default(), 4).unwrap();
        let loader = Loader::spawn(s, 4, 2);
        assert_eq!(loader.next_batch().kind, BatchKind::Score);
        assert_eq!(loader.next_batch().kind, BatchKind::Mask);
        assert_eq!(loader.next_batch().kind, BatchKind::Score);
        drop(loader);
    }

    #[test]
    fn coco_directory_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        synthetic::write_coco(dir.path(), 3, 64, 48, 9).unwrap();
        let set = DataSource::Coco {
            dir: dir.path().to_path_buf(),
        }
        .load()
        .unwrap();
        assert_eq!(set.len(), 3);
        let info = set.info();
        assert!(info.objects >= 3);
        assert!(matches!(
            info.sources[0],
            SourceInfo::Coco { images: 3, .. }
        ));
    }

    #[test]
    fn a_background_window_never_overrides_a_positive() {
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (img, masks) = synthetic::image(96, 80, 1, &mut rng);
        let mut im = TrainImage::new("with-object", img.clone(), &masks);
        let obj = im.objects[0].clone();
        let on_object = BackgroundWindow {
            center: obj.centre(),
            size: Some(obj.size()),
        };
        im.negatives = vec![on_object];
        // The only window contradicts the object: dropped, the positive stays.
        let data: Arc<dyn Dataset> = Arc::new(TrainSet::from_images("x", vec![im]));
        let mut s = Sampler::new(data, &net, &SamplingConfig::default(), 1).unwrap();
        assert_eq!(s.background_windows(), 0);
        assert!(s.background_negative().is_none());
        let b = s.batch(BatchKind::Mask, 4);
        assert!(b.labels.iter().all(|&l| l == 1.0));
        assert!(b.masks.contains(&1), "the object is still a mask target");
        // A background crop elsewhere is used, and its negatives keep clear of objects.
        let far = TrainImage::background(
            "failed-pick",
            &img,
            BackgroundWindow {
                center: [5.0, 5.0],
                size: Some(10.0),
            },
            10.0,
        );
        assert_eq!(far.negatives.len(), 1);
        assert!(far.rgb.width() <= 96 && far.rgb.height() <= 80);
        let plain = TrainImage::new("with-object", img.clone(), &masks);
        let data: Arc<dyn Dataset> = Arc::new(TrainSet::from_images("y", vec![plain, far]));
        let cfg = SamplingConfig {
            background_fraction: 1.0,
            ..SamplingConfig::default()
        };
        let mut s = Sampler::new(data, &net, &cfg, 1).unwrap();
        assert_eq!(s.background_windows(), 1);
        for _ in 0..20 {
            let (img, w, _) = s.negative();
            assert_eq!(img, 1, "every negative at the background window");
            assert!(s.clear_negative(img, &w));
            assert!((w.cx - 5.0).abs() * w.f <= s.cfg.pos_shift * s.unit() + 1e-9);
        }
        // No random negative is drawn from an image whose only label is a window.
        assert_eq!(s.random_pool, vec![0]);
    }

    #[test]
    fn a_score_only_object_is_a_score_positive_and_never_a_mask_target() {
        let net = NetConfig::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut images = Vec::new();
        for i in 0..4 {
            let (img, masks) = synthetic::image(96, 80, 1, &mut rng);
            let im = TrainImage::new(format!("{i}"), img, &masks);
            images.push(if i == 0 { im } else { im.score_only() });
        }
        let data: Arc<dyn Dataset> = Arc::new(TrainSet::from_images("pushed", images));
        let mut s = Sampler::new(data.clone(), &net, &SamplingConfig::default(), 1).unwrap();
        let (mut score_draws, mut score_only_draws) = (0, 0);
        for _ in 0..200 {
            assert_eq!(
                s.random_object(true),
                (0, 0),
                "mask targets: the one known mask"
            );
            let (img, _) = s.random_object(false);
            score_draws += 1;
            score_only_draws += usize::from(img != 0);
        }
        // Score positives come from every image with an object (3 of 4 are score-only).
        assert!(
            score_only_draws > score_draws / 2,
            "{score_only_draws} of {score_draws}"
        );
        for _ in 0..50 {
            let (img, w, obj) = s.negative();
            assert!(
                s.clear_negative(img, &w),
                "negatives keep clear of score-only objects too"
            );
            if let Some(o) = obj {
                assert!(
                    !data.image(img).objects[o].score_only,
                    "hard negatives need a shape"
                );
            }
        }
        // A set whose objects are all score-only cannot train the mask head.
        let (img, masks) = synthetic::image(96, 80, 1, &mut rng);
        let only: Arc<dyn Dataset> = Arc::new(TrainSet::from_images(
            "only",
            vec![TrainImage::new("p", img, &masks).score_only()],
        ));
        let err = Sampler::new(only, &net, &SamplingConfig::default(), 1).unwrap_err();
        assert!(err.to_string().contains("score-only"), "{err}");
    }

    #[test]
    fn coco_score_only_annotations_are_read() {
        let dir = tempfile::tempdir().unwrap();
        synthetic::write_coco(dir.path(), 2, 64, 48, 9).unwrap();
        let mut ds = CocoDataset::load(dir.path()).unwrap();
        let first = ds.annotations[0].image_id;
        for a in ds.annotations.iter_mut().filter(|a| a.image_id == first) {
            a.score_only = true;
        }
        ds.save(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join("annotations.json")).unwrap();
        assert!(text.contains("\"score_only\":true"));
        let set = TrainSet::from_coco(dir.path()).unwrap();
        let i = (first - 1) as usize;
        assert!(set.image(i).objects.iter().all(|o| o.score_only));
        assert!(set.image(1 - i).objects.iter().all(|o| !o.score_only));
    }

    #[test]
    fn coco_negative_windows_are_read() {
        let dir = tempfile::tempdir().unwrap();
        synthetic::write_coco(dir.path(), 2, 64, 48, 9).unwrap();
        let mut ds = CocoDataset::load(dir.path()).unwrap();
        ds.images[1].negative_windows = vec![BackgroundWindow {
            center: [10.0, 12.0],
            size: None,
        }];
        ds.save(dir.path()).unwrap();
        let set = TrainSet::from_coco(dir.path()).unwrap();
        assert_eq!(set.info().negatives, 1);
        assert_eq!(set.image(1).negatives[0].center, [10.0, 12.0]);
    }
}
