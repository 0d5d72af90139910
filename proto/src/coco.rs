//! COCO instances-format dataset and result types, and the on-disk dataset directory.
//!
//! A dataset directory is `DIR/annotations.json` (the COCO instances JSON) with the images
//! under `DIR/images/` (`file_name` is relative to that folder). Segmentations are always
//! compressed RLE ([`Rle`]); polygon segmentations are not supported and fail to load with a
//! clear error. Images may carry commonfate's extra fields (background id, object ids, camera,
//! split), which are omitted from the JSON when absent so plain COCO tools see plain COCO.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::mask::{Mask, MaskError, Rle};

/// File name of the annotations inside a dataset directory.
pub const ANNOTATIONS_FILE: &str = "annotations.json";
/// Folder of the images inside a dataset directory.
pub const IMAGES_DIR: &str = "images";
/// The single class-agnostic category id.
pub const OBJECT_CATEGORY_ID: u32 = 1;

/// Errors loading, saving or validating COCO data.
#[derive(Debug, thiserror::Error)]
pub enum CocoError {
    /// Filesystem error on `path`.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Malformed JSON (or a polygon segmentation) in `path`.
    #[error("{path}: invalid COCO JSON: {source}")]
    Json {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The dataset parses but is inconsistent.
    #[error("invalid COCO dataset: {0}")]
    Invalid(String),
    /// A segmentation does not decode.
    #[error("annotation {id}: {source}")]
    Mask {
        /// Annotation id.
        id: u64,
        /// The decoding error.
        source: MaskError,
    },
}

/// A COCO instances dataset.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CocoDataset {
    /// Free-form `info` block, kept as given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
    /// Images.
    #[serde(default)]
    pub images: Vec<CocoImage>,
    /// Instance annotations.
    #[serde(default)]
    pub annotations: Vec<CocoAnnotation>,
    /// Categories (commonfate uses one: `{"id":1,"name":"object"}`).
    #[serde(default)]
    pub categories: Vec<CocoCategory>,
}

/// One image entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoImage {
    /// Image id, unique in the dataset.
    pub id: u64,
    /// Path relative to `DIR/images/`.
    pub file_name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Background texture id (commonfate extra).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub background: Option<String>,
    /// Ids of the objects in the scene (commonfate extra).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_ids: Option<Vec<u32>>,
    /// Camera index the image was taken with (commonfate extra).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<u32>,
    /// Split name such as `train`, `val`, `test` (commonfate extra).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
    /// Windows known to hold no object (commonfate extra): where a robot acted on a
    /// hypothesis and nothing moved. Training uses each as a score-head negative at that
    /// place and scale; the rest of the image stays unlabelled.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub negative_windows: Vec<BackgroundWindow>,
    /// sha256 of the image file's bytes, lowercase hex (commonfate extra): a client that
    /// downloads the image checks it against this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

/// A window labelled background: its centre in image pixels and the extent (max of width
/// and height, pixels) of the object it was believed to be. `size` is `None` when no
/// hypothesis told it (a random exploratory pick): training then uses the data's typical
/// object size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BackgroundWindow {
    /// Centre `[x, y]` in image pixels.
    pub center: [f64; 2],
    /// Extent in image pixels, or `None` for the canonical object size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<f64>,
}

impl BackgroundWindow {
    /// Whether the window is usable: a finite centre and, when given, a finite positive size.
    pub fn is_valid(&self) -> bool {
        self.center.iter().all(|v| v.is_finite())
            && self.size.is_none_or(|s| s.is_finite() && s > 0.0)
    }
}

/// One instance annotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoAnnotation {
    /// Annotation id, unique in the dataset.
    pub id: u64,
    /// The image it belongs to.
    pub image_id: u64,
    /// Category id (1 for commonfate's single class).
    pub category_id: u32,
    /// Compressed RLE of the instance mask.
    pub segmentation: Rle,
    /// Mask area in pixels.
    pub area: f64,
    /// COCO bbox `[x, y, w, h]`.
    pub bbox: [f64; 4],
    /// 0 for instances (commonfate never writes crowd regions).
    #[serde(default)]
    pub iscrowd: u8,
    /// Which object this is (commonfate extra, from the simulator).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_id: Option<u32>,
    /// The segmentation is not this object's mask, only where it is (commonfate extra): a
    /// pick that pushed the object with an empty gripper, whose difference shows slivers of
    /// it at two poses. Training takes its window as a score-head positive and never as a
    /// mask target. Tools that do not know the field read an ordinary annotation.
    #[serde(default, skip_serializing_if = "is_false")]
    pub score_only: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// One category.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CocoCategory {
    /// Category id.
    pub id: u32,
    /// Category name.
    pub name: String,
    /// Optional super-category.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supercategory: Option<String>,
}

impl CocoCategory {
    /// commonfate's only category, `{"id":1,"name":"object"}`.
    pub fn object() -> CocoCategory {
        CocoCategory {
            id: OBJECT_CATEGORY_ID,
            name: "object".into(),
            supercategory: None,
        }
    }
}

/// One detection in the COCO results format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoResult {
    /// The image it was detected in.
    pub image_id: u64,
    /// Category id (1).
    pub category_id: u32,
    /// Compressed RLE of the detected mask.
    pub segmentation: Rle,
    /// Confidence.
    pub score: f64,
}

impl CocoAnnotation {
    /// An annotation for `mask`, with area and bbox computed from it.
    pub fn from_mask(id: u64, image_id: u64, mask: &Mask) -> CocoAnnotation {
        CocoAnnotation {
            id,
            image_id,
            category_id: OBJECT_CATEGORY_ID,
            segmentation: mask.to_rle(),
            area: mask.area() as f64,
            bbox: mask.bbox().unwrap_or([0.0; 4]),
            iscrowd: 0,
            object_id: None,
            score_only: false,
        }
    }

    /// Decodes the segmentation.
    pub fn mask(&self) -> Result<Mask, CocoError> {
        Mask::from_rle(&self.segmentation).map_err(|source| CocoError::Mask {
            id: self.id,
            source,
        })
    }
}

impl CocoDataset {
    /// An empty dataset with the `object` category.
    pub fn new() -> CocoDataset {
        CocoDataset {
            categories: vec![CocoCategory::object()],
            ..CocoDataset::default()
        }
    }

    /// Path of the annotations file of dataset directory `dir`.
    pub fn annotations_path(dir: &Path) -> PathBuf {
        dir.join(ANNOTATIONS_FILE)
    }

    /// Path of `image`'s file in dataset directory `dir`.
    pub fn image_path(dir: &Path, image: &CocoImage) -> PathBuf {
        dir.join(IMAGES_DIR).join(&image.file_name)
    }

    /// Reads `dir/annotations.json` and validates it.
    pub fn load(dir: &Path) -> Result<CocoDataset, CocoError> {
        let ds = CocoDataset::load_json(&CocoDataset::annotations_path(dir))?;
        ds.validate()?;
        Ok(ds)
    }

    /// Reads a COCO instances JSON file (no validation).
    pub fn load_json(path: &Path) -> Result<CocoDataset, CocoError> {
        read_json(path)
    }

    /// Writes `dir/annotations.json` (creating `dir` and `dir/images/`), through a temporary
    /// file renamed into place so readers never see half a file.
    pub fn save(&self, dir: &Path) -> Result<(), CocoError> {
        let images = dir.join(IMAGES_DIR);
        fs::create_dir_all(&images).map_err(|source| CocoError::Io {
            path: images.clone(),
            source,
        })?;
        write_json_atomic(&CocoDataset::annotations_path(dir), self)
    }

    /// Checks unique ids, references to existing images and categories, RLE sizes equal to
    /// the image size, and decodable segmentations.
    pub fn validate(&self) -> Result<(), CocoError> {
        let mut images = HashMap::new();
        for img in &self.images {
            if images.insert(img.id, img).is_some() {
                return Err(CocoError::Invalid(format!("duplicate image id {}", img.id)));
            }
            if let Some(w) = img.negative_windows.iter().find(|w| !w.is_valid()) {
                return Err(CocoError::Invalid(format!(
                    "image {}: negative window {w:?} needs a finite centre and a positive size",
                    img.id
                )));
            }
            if let Some(sha) = &img.sha256
                && !(sha.len() == 64 && sha.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')))
            {
                return Err(CocoError::Invalid(format!(
                    "image {}: sha256 {sha:?} is not 64 lowercase hex digits",
                    img.id
                )));
            }
        }
        let cats: HashSet<u32> = self.categories.iter().map(|c| c.id).collect();
        if cats.len() != self.categories.len() {
            return Err(CocoError::Invalid("duplicate category id".into()));
        }
        let mut ids = HashSet::new();
        for ann in &self.annotations {
            if !ids.insert(ann.id) {
                return Err(CocoError::Invalid(format!(
                    "duplicate annotation id {}",
                    ann.id
                )));
            }
            let Some(img) = images.get(&ann.image_id) else {
                return Err(CocoError::Invalid(format!(
                    "annotation {} refers to missing image {}",
                    ann.id, ann.image_id
                )));
            };
            if !cats.contains(&ann.category_id) {
                return Err(CocoError::Invalid(format!(
                    "annotation {} refers to missing category {}",
                    ann.id, ann.category_id
                )));
            }
            if ann.segmentation.size != [img.height, img.width] {
                return Err(CocoError::Invalid(format!(
                    "annotation {}: mask size {:?} but image {} is {}x{} (h x w)",
                    ann.id, ann.segmentation.size, img.id, img.height, img.width
                )));
            }
            ann.segmentation
                .to_runs()
                .map_err(|source| CocoError::Mask { id: ann.id, source })?;
        }
        Ok(())
    }

    /// The image with id `id`.
    pub fn image(&self, id: u64) -> Option<&CocoImage> {
        self.images.iter().find(|i| i.id == id)
    }

    /// Annotations of image `image_id`, in file order.
    pub fn annotations_for(&self, image_id: u64) -> impl Iterator<Item = &CocoAnnotation> {
        self.annotations
            .iter()
            .filter(move |a| a.image_id == image_id)
    }

    /// All annotations grouped by image id (every image present, possibly with none).
    pub fn annotations_by_image(&self) -> BTreeMap<u64, Vec<&CocoAnnotation>> {
        let mut map: BTreeMap<u64, Vec<&CocoAnnotation>> =
            self.images.iter().map(|i| (i.id, Vec::new())).collect();
        for a in &self.annotations {
            map.entry(a.image_id).or_default().push(a);
        }
        map
    }

    /// One more than the largest image id (1 for an empty dataset), for appending.
    pub fn next_image_id(&self) -> u64 {
        self.images.iter().map(|i| i.id).max().map_or(1, |m| m + 1)
    }

    /// One more than the largest annotation id (1 for none), for appending.
    pub fn next_annotation_id(&self) -> u64 {
        self.annotations
            .iter()
            .map(|a| a.id)
            .max()
            .map_or(1, |m| m + 1)
    }
}

/// Reads a COCO results file (a JSON array of detections).
pub fn load_results(path: &Path) -> Result<Vec<CocoResult>, CocoError> {
    read_json(path)
}

/// Writes a COCO results file atomically.
pub fn save_results(path: &Path, results: &[CocoResult]) -> Result<(), CocoError> {
    write_json_atomic(path, &results)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CocoError> {
    let bytes = fs::read(path).map_err(|source| CocoError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| CocoError::Json {
        path: path.to_owned(),
        source,
    })
}

fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), CocoError> {
    let io = |source| CocoError::Io {
        path: path.to_owned(),
        source,
    };
    let json = serde_json::to_vec(value).map_err(|source| CocoError::Json {
        path: path.to_owned(),
        source,
    })?;
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(&json)?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        // Leave nothing half-written behind.
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> CocoDataset {
        let mut ds = CocoDataset::new();
        ds.images.push(CocoImage {
            id: 1,
            file_name: "000001.png".into(),
            width: 6,
            height: 4,
            background: Some("wood-03".into()),
            object_ids: Some(vec![4, 9]),
            camera: Some(0),
            split: Some("test".into()),
            negative_windows: Vec::new(),
            sha256: None,
        });
        ds.images.push(CocoImage {
            id: 2,
            file_name: "000002.png".into(),
            width: 6,
            height: 4,
            background: None,
            object_ids: None,
            camera: None,
            split: None,
            negative_windows: Vec::new(),
            sha256: None,
        });
        let m = Mask::from_fn(6, 4, |x, y| x < 2 && y > 0);
        let mut a = CocoAnnotation::from_mask(1, 1, &m);
        a.object_id = Some(4);
        ds.annotations.push(a);
        ds
    }

    #[test]
    fn save_load_round_trip() {
        let dir = std::env::temp_dir().join(format!("cf-proto-coco-{}", std::process::id()));
        let ds = sample();
        ds.save(&dir).unwrap();
        assert!(dir.join(IMAGES_DIR).is_dir());
        let back = CocoDataset::load(&dir).unwrap();
        assert_eq!(back, ds);
        assert_eq!(back.annotations[0].mask().unwrap().area(), 6);
        let path = dir.join("res.json");
        let res = vec![CocoResult {
            image_id: 1,
            category_id: 1,
            segmentation: ds.annotations[0].segmentation.clone(),
            score: 0.5,
        }];
        save_results(&path, &res).unwrap();
        assert_eq!(load_results(&path).unwrap(), res);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn extras_skipped_when_none() {
        let ds = sample();
        let v = serde_json::to_value(&ds).unwrap();
        let img2 = &v["images"][1];
        assert_eq!(
            img2.as_object().unwrap().keys().collect::<Vec<_>>(),
            ["file_name", "height", "id", "width"]
        );
        assert_eq!(v["images"][0]["background"], "wood-03");
        assert_eq!(v["categories"][0]["name"], "object");
        assert_eq!(
            v["annotations"][0]["bbox"],
            serde_json::json!([0.0, 1.0, 2.0, 3.0])
        );
        assert!(v.get("info").is_none());
    }

    #[test]
    fn annotations_per_image() {
        let ds = sample();
        let by = ds.annotations_by_image();
        assert_eq!(by[&1].len(), 1);
        assert!(by[&2].is_empty());
        assert_eq!(ds.annotations_for(2).count(), 0);
        assert_eq!(ds.image(2).unwrap().file_name, "000002.png");
        assert_eq!(ds.next_image_id(), 3);
        assert_eq!(ds.next_annotation_id(), 2);
    }

    #[test]
    fn validate_catches_inconsistencies() {
        let mut ds = sample();
        ds.annotations[0].image_id = 7;
        assert!(matches!(ds.validate(), Err(CocoError::Invalid(_))));
        let mut ds = sample();
        ds.annotations[0].segmentation = Rle::empty(5, 6);
        assert!(matches!(ds.validate(), Err(CocoError::Invalid(_))));
        let mut ds = sample();
        ds.annotations[0].segmentation.counts = "zz".into();
        assert!(matches!(ds.validate(), Err(CocoError::Mask { .. })));
        let mut ds = sample();
        ds.images[1].id = 1;
        assert!(ds.validate().is_err());
        let mut ds = sample();
        ds.images[0].sha256 = Some("ABC".into());
        assert!(matches!(ds.validate(), Err(CocoError::Invalid(_))));
        ds.images[0].sha256 = Some("0f".repeat(32));
        ds.validate().unwrap();
    }

    #[test]
    fn load_errors_are_clear() {
        let missing = Path::new("/nonexistent/commonfate");
        let err = CocoDataset::load(missing).unwrap_err();
        assert!(matches!(err, CocoError::Io { .. }));
        assert!(err.to_string().contains("annotations.json"));
        // Polygon segmentations are rejected, not silently misread.
        let poly = r#"{"images":[],"categories":[],"annotations":[{"id":1,"image_id":1,
            "category_id":1,"segmentation":[[0,0,1,0,1,1]],"area":1,"bbox":[0,0,1,1],"iscrowd":0}]}"#;
        assert!(serde_json::from_str::<CocoDataset>(poly).is_err());
    }

    #[test]
    fn reads_pycocotools_style_json() {
        // Integer area, uncompressed crowd-style counts, extra unknown keys (licenses).
        let json = r#"{"licenses":[],"images":[{"id":3,"file_name":"a.png","width":2,"height":2}],
            "categories":[{"id":1,"name":"object","supercategory":"thing"}],
            "annotations":[{"id":5,"image_id":3,"category_id":1,"segmentation":{"size":[2,2],"counts":[0,4]},
            "area":4,"bbox":[0,0,2,2],"iscrowd":0}]}"#;
        let ds: CocoDataset = serde_json::from_str(json).unwrap();
        ds.validate().unwrap();
        assert_eq!(ds.annotations[0].segmentation.counts, "04");
        assert_eq!(ds.annotations[0].area, 4.0);
    }
}
