//! The JSON wire protocol between worker and server (README.md, "The server").
//!
//! - `POST /segment?max=&min_score=&nms_iou=` ([`SegmentQuery`]) answers a
//!   [`SegmentResponse`] of [`Hypothesis`]es with COCO RLE masks.
//! - `POST /interactions` carries an [`InteractionMeta`] JSON part (`meta`) plus the images,
//!   and answers the stored [`InteractionRecord`] with its labels.
//! - Every error is an [`ApiError`] `{"error":{"code","message"}}`.
//!
//! Timestamps are unix epoch milliseconds (UTC) in `u64` fields ending in `_ms`: they need no
//! date library on the robot PC, sort and subtract trivially, and are unambiguous.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::mask::Rle;

/// Default number of hypotheses `POST /segment` returns.
pub const DEFAULT_MAX_HYPOTHESES: u32 = 10;
/// Largest `max` the server accepts.
pub const MAX_HYPOTHESES_LIMIT: u32 = 100;
/// Longest accepted idempotency key, robot id, tag key or tag value.
pub const MAX_ID_LEN: usize = 128;
/// Most tags one interaction may carry (each key and value at most [`MAX_ID_LEN`] bytes).
pub const MAX_TAGS: usize = 64;
/// Latest timestamp accepted, unix ms: 9999-12-31T23:59:59.999Z (the store keeps signed
/// 64-bit milliseconds and its filters compare them).
pub const MAX_TIMESTAMP_MS: u64 = 253_402_300_799_999;

/// A request that is well-formed JSON but semantically invalid (HTTP 422).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ValidationError {
    /// The offending field (dotted path).
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> ValidationError {
    ValidationError {
        field: field.into(),
        message: message.into(),
    }
}

fn check_id(field: &str, value: &str) -> Result<(), ValidationError> {
    if value.is_empty() {
        return Err(invalid(field, "must not be empty"));
    }
    if value.len() > MAX_ID_LEN {
        return Err(invalid(field, format!("longer than {MAX_ID_LEN} bytes")));
    }
    if value.chars().any(char::is_control) {
        return Err(invalid(field, "contains control characters"));
    }
    Ok(())
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), ValidationError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(invalid(field, "must be finite"))
    }
}

/// Query parameters of `POST /segment`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentQuery {
    /// Most hypotheses to return (default 10, at most 100).
    #[serde(default = "default_max")]
    pub max: u32,
    /// Drop hypotheses scoring below this (probability in [0, 1]); `None` = server default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_score: Option<f64>,
    /// Mask-IoU threshold of non-maximum suppression in (0, 1]; `None` = server default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nms_iou: Option<f64>,
    /// Also return each hypothesis's feature vector ([`Hypothesis::embedding`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub embed: bool,
    /// Top-scoring windows (over all scales) sent through the mask head, in
    /// 1..=[`MAX_SEGMENT_WINDOWS`]; `None` = server default (150). The mask head is most of
    /// a request's cost, and a robot choosing among 10 hypotheses needs far fewer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub windows: Option<u32>,
    /// Scales to scan instead of the model's, comma separated (`"1.19,0.84"`): at most
    /// [`MAX_SEGMENT_SCALES`], each in [[`MIN_SEGMENT_SCALE`], [`MAX_SEGMENT_SCALE`]];
    /// `None` = the model's configured scales. Fewer scales are faster; objects far from the
    /// window's size at every chosen scale are missed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scales: Option<String>,
    /// Exponent of the mask's stability in a hypothesis's score, in
    /// [0, [`MAX_STABILITY_WEIGHT`]]; 0 ranks by the score head alone; `None` = server
    /// default (0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stability_weight: Option<f64>,
}

/// Largest `stability_weight` a `POST /segment` may ask for.
pub const MAX_STABILITY_WEIGHT: f64 = 4.0;

/// Most windows a `POST /segment` may send through the mask head.
pub const MAX_SEGMENT_WINDOWS: u32 = 500;
/// Most scales a `POST /segment` may ask for.
pub const MAX_SEGMENT_SCALES: usize = 8;
/// Smallest scale a `POST /segment` may ask for.
pub const MIN_SEGMENT_SCALE: f64 = 0.125;
/// Largest scale a `POST /segment` may ask for (the image is resized by it, so its cost grows
/// with its square).
pub const MAX_SEGMENT_SCALE: f64 = 2.0;

fn default_max() -> u32 {
    DEFAULT_MAX_HYPOTHESES
}

impl Default for SegmentQuery {
    fn default() -> SegmentQuery {
        SegmentQuery {
            max: DEFAULT_MAX_HYPOTHESES,
            min_score: None,
            nms_iou: None,
            embed: false,
            windows: None,
            scales: None,
            stability_weight: None,
        }
    }
}

impl SegmentQuery {
    /// Checks the ranges documented on the fields.
    pub fn validate(&self) -> Result<(), ValidationError> {
        if !(1..=MAX_HYPOTHESES_LIMIT).contains(&self.max) {
            return Err(invalid(
                "max",
                format!("must be in 1..={MAX_HYPOTHESES_LIMIT}"),
            ));
        }
        if let Some(s) = self.min_score
            && !(s.is_finite() && (0.0..=1.0).contains(&s))
        {
            return Err(invalid("min_score", "must be in [0, 1]"));
        }
        if let Some(t) = self.nms_iou
            && !(t.is_finite() && t > 0.0 && t <= 1.0)
        {
            return Err(invalid("nms_iou", "must be in (0, 1]"));
        }
        if let Some(w) = self.windows
            && !(1..=MAX_SEGMENT_WINDOWS).contains(&w)
        {
            return Err(invalid(
                "windows",
                format!("must be in 1..={MAX_SEGMENT_WINDOWS}"),
            ));
        }
        if let Some(w) = self.stability_weight
            && !(w.is_finite() && (0.0..=MAX_STABILITY_WEIGHT).contains(&w))
        {
            return Err(invalid(
                "stability_weight",
                format!("must be in [0, {MAX_STABILITY_WEIGHT}]"),
            ));
        }
        self.scale_list()?;
        Ok(())
    }

    /// The parsed [`SegmentQuery::scales`] (`None`: the model's scales).
    pub fn scale_list(&self) -> Result<Option<Vec<f64>>, ValidationError> {
        let Some(text) = &self.scales else {
            return Ok(None);
        };
        let mut out = Vec::new();
        for part in text.split(',') {
            let v: f64 = part.trim().parse().map_err(|_| {
                invalid(
                    "scales",
                    format!("{part:?} is not a number (want e.g. \"1.19,0.84\")"),
                )
            })?;
            if !(v.is_finite() && (MIN_SEGMENT_SCALE..=MAX_SEGMENT_SCALE).contains(&v)) {
                return Err(invalid(
                    "scales",
                    format!("{v} is outside [{MIN_SEGMENT_SCALE}, {MAX_SEGMENT_SCALE}]"),
                ));
            }
            out.push(v);
        }
        if out.len() > MAX_SEGMENT_SCALES {
            return Err(invalid(
                "scales",
                format!("{} scales, at most {MAX_SEGMENT_SCALES}", out.len()),
            ));
        }
        Ok(Some(out))
    }
}

/// Answer of `POST /segment`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentResponse {
    /// Version of the model that produced the hypotheses.
    pub model_version: String,
    /// Width of the input image.
    pub width: u32,
    /// Height of the input image.
    pub height: u32,
    /// Hypotheses, best score first.
    pub hypotheses: Vec<Hypothesis>,
}

/// One object hypothesis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hypothesis {
    /// Index within this response (0-based).
    pub id: u32,
    /// Objectness probability in [0, 1].
    pub score: f64,
    /// COCO bbox `[x, y, w, h]` of the mask.
    pub bbox: [f64; 4],
    /// Mask as compressed COCO RLE of the full image.
    pub mask: Rle,
    /// Mask centroid `[x, y]` (pixel centres at +0.5).
    pub centroid: [f64; 2],
    /// Angle of the mask's major principal axis from +x (y down), radians in (-pi/2, pi/2].
    pub angle_rad: f64,
    /// Mask area in pixels.
    pub area: u64,
    /// With `embed=true`: the trunk's features averaged over the feature cells inside the
    /// mask (at the scale the hypothesis was found), L2-normalised — compare two with a dot
    /// product to match segments across images.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embedding: Option<Vec<f32>>,
}

/// The chosen hypothesis as recorded with an interaction (the mask is not repeated).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChosenHypothesis {
    /// Its `id` in the segment response.
    pub id: u32,
    /// Its score.
    pub score: f64,
    /// Its bbox `[x, y, w, h]`.
    pub bbox: [f64; 4],
    /// Its centroid `[x, y]`.
    pub centroid: [f64; 2],
    /// Its principal-axis angle (radians).
    pub angle_rad: f64,
    /// Its area in pixels.
    pub area: u64,
    /// The camera whose image was segmented (the bbox and centroid are in its pixels);
    /// `None` = the first camera of `cameras`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<u32>,
}

impl From<&Hypothesis> for ChosenHypothesis {
    fn from(h: &Hypothesis) -> ChosenHypothesis {
        ChosenHypothesis {
            id: h.id,
            score: h.score,
            bbox: h.bbox,
            centroid: h.centroid,
            angle_rad: h.angle_rad,
            area: h.area,
            camera: None,
        }
    }
}

/// Where the pick and the place happened as seen by one camera (image pixels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMeta {
    /// Camera index; the multipart parts for it are `before.{camera}`, `lifted.{camera}`,
    /// `after.{camera}`.
    pub camera: u32,
    /// Pick point `[x, y]` in this camera's image.
    pub pick_px: [f64; 2],
    /// Place point `[x, y]` in this camera's image.
    pub place_px: [f64; 2],
}

/// The `meta` part of `POST /interactions`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InteractionMeta {
    /// Client-chosen key; re-sending the same key returns the stored record (no duplicate).
    pub idempotency_key: String,
    /// Which robot performed the interaction.
    pub robot_id: String,
    /// Model version whose hypothesis was acted on (`None` for random exploration).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_version: Option<String>,
    /// The hypothesis acted on (`None` for random exploration).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hypothesis: Option<ChosenHypothesis>,
    /// Per camera pick and place pixels; at least one, camera indices unique.
    pub cameras: Vec<CameraMeta>,
    /// Gripper closing direction (radians from +x in the primary camera image).
    pub gripper_angle_rad: f64,
    /// When the interaction began (first capture), unix ms.
    pub started_at_ms: u64,
    /// When it ended (last capture), unix ms.
    pub finished_at_ms: u64,
    /// Scene tags, e.g. `background` -> `wood-03`. The labeler reads one:
    /// [`GRIPPER_HOLDING_TAG`].
    #[serde(default)]
    pub tags: BTreeMap<String, String>,
}

/// Tag in which a robot reports whether its gripper held something after the pick (`true`
/// or `false`). A pick that moved something with an empty gripper pushed it: the server does
/// not take its difference for the object's mask. Robots without the sensor leave it out.
pub const GRIPPER_HOLDING_TAG: &str = "gripper_holding";

impl InteractionMeta {
    /// Checks ids, camera list, finite numbers and time order.
    pub fn validate(&self) -> Result<(), ValidationError> {
        check_id("idempotency_key", &self.idempotency_key)?;
        check_id("robot_id", &self.robot_id)?;
        if let Some(v) = &self.model_version {
            check_id("model_version", v)?;
        }
        if self.cameras.is_empty() {
            return Err(invalid("cameras", "at least one camera is required"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, c) in self.cameras.iter().enumerate() {
            if !seen.insert(c.camera) {
                return Err(invalid(
                    format!("cameras[{i}].camera"),
                    format!("camera {} listed twice", c.camera),
                ));
            }
            check_finite(&format!("cameras[{i}].pick_px"), &c.pick_px)?;
            check_finite(&format!("cameras[{i}].place_px"), &c.place_px)?;
        }
        check_finite("gripper_angle_rad", &[self.gripper_angle_rad])?;
        if let Some(h) = &self.hypothesis {
            check_finite("hypothesis", &[h.score, h.angle_rad])?;
            check_finite("hypothesis.bbox", &h.bbox)?;
            check_finite("hypothesis.centroid", &h.centroid)?;
            if let Some(c) = h.camera
                && !seen.contains(&c)
            {
                return Err(invalid(
                    "hypothesis.camera",
                    format!("camera {c} is not in cameras"),
                ));
            }
        }
        for (field, t) in [
            ("started_at_ms", self.started_at_ms),
            ("finished_at_ms", self.finished_at_ms),
        ] {
            if t > MAX_TIMESTAMP_MS {
                return Err(invalid(
                    field,
                    format!("{t} is after 9999-12-31 (at most {MAX_TIMESTAMP_MS} unix ms)"),
                ));
            }
        }
        if self.finished_at_ms < self.started_at_ms {
            return Err(invalid("finished_at_ms", "is before started_at_ms"));
        }
        if self.tags.len() > MAX_TAGS {
            return Err(invalid(
                "tags",
                format!("{} tags, at most {MAX_TAGS}", self.tags.len()),
            ));
        }
        for (k, v) in &self.tags {
            check_id("tags (key)", k)?;
            if v.len() > MAX_ID_LEN {
                return Err(invalid(
                    format!("tags.{k}"),
                    format!("longer than {MAX_ID_LEN} bytes"),
                ));
            }
        }
        Ok(())
    }

    /// The camera entry for `camera`.
    pub fn camera(&self, camera: u32) -> Option<&CameraMeta> {
        self.cameras.iter().find(|c| c.camera == camera)
    }
}

/// A label derived from one frame difference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Label {
    /// Whether an object was found (mask area above the threshold).
    pub positive: bool,
    /// Area of the extracted mask in pixels (0 if none).
    pub mask_area: u64,
    /// The extracted mask (full image), when one was found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Rle>,
    /// Why the labeler decided so: `moved`, `no_change`, `too_small`, `scene_change`, or
    /// `not_held` (a positive pick whose gripper held nothing: a push, score positive only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// The labels of one camera of an interaction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraLabels {
    /// Camera index.
    pub camera: u32,
    /// Label from `lifted - before` around the pick point.
    pub pick: Label,
    /// Label from `lifted` vs `after` around the place point.
    pub place: Label,
}

/// Answer of `POST /interactions` and element of `GET /interactions`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InteractionRecord {
    /// Server-assigned id.
    pub id: u64,
    /// When the server stored it, unix ms.
    pub received_at_ms: u64,
    /// The metadata as sent.
    pub meta: InteractionMeta,
    /// Labels per camera.
    pub labels: Vec<CameraLabels>,
}

/// The one error shape of the API: `{"error":{"code","message"}}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ApiError {
    /// The error.
    pub error: ApiErrorBody,
}

/// Body of [`ApiError`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ApiErrorBody {
    /// Stable machine-readable code, snake_case (e.g. `bad_request`, `unauthorized`,
    /// `not_found`, `conflict`, `payload_too_large`, `unsupported_media_type`,
    /// `unprocessable`, `overloaded`, `not_ready`).
    pub code: String,
    /// Human-readable explanation (never internal details).
    pub message: String,
}

impl ApiError {
    /// An error with `code` and `message`.
    pub fn new(code: impl Into<String>, message: impl Into<String>) -> ApiError {
        ApiError {
            error: ApiErrorBody {
                code: code.into(),
                message: message.into(),
            },
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.error.code, self.error.message)
    }
}

impl std::error::Error for ApiError {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mask::Mask;

    fn meta() -> InteractionMeta {
        InteractionMeta {
            idempotency_key: "robot-1-000042".into(),
            robot_id: "robot-1".into(),
            model_version: Some("m-0003".into()),
            hypothesis: Some(ChosenHypothesis {
                id: 2,
                score: 0.8,
                bbox: [1.0, 2.0, 3.0, 4.0],
                centroid: [2.5, 4.0],
                angle_rad: 0.3,
                area: 12,
                camera: Some(0),
            }),
            cameras: vec![
                CameraMeta {
                    camera: 0,
                    pick_px: [10.0, 20.0],
                    place_px: [100.0, 200.0],
                },
                CameraMeta {
                    camera: 1,
                    pick_px: [11.0, 21.0],
                    place_px: [101.0, 201.0],
                },
            ],
            gripper_angle_rad: 1.87,
            started_at_ms: 1_700_000_000_000,
            finished_at_ms: 1_700_000_004_000,
            tags: BTreeMap::from([("background".into(), "wood-03".into())]),
        }
    }

    #[test]
    fn meta_round_trip_and_validate() {
        let m = meta();
        m.validate().unwrap();
        let json = serde_json::to_string(&m).unwrap();
        let back: InteractionMeta = serde_json::from_str(&json).unwrap();
        assert_eq!(back, m);
        assert_eq!(m.camera(1).unwrap().pick_px, [11.0, 21.0]);
    }

    #[test]
    fn meta_rejects_unknown_fields_and_bad_values() {
        let mut v = serde_json::to_value(meta()).unwrap();
        v["surprise"] = 1.into();
        assert!(serde_json::from_value::<InteractionMeta>(v).is_err());
        let mut v = serde_json::to_value(meta()).unwrap();
        v["cameras"][0]["extra"] = 1.into();
        assert!(serde_json::from_value::<InteractionMeta>(v).is_err());

        let mut m = meta();
        m.cameras[1].camera = 0;
        assert_eq!(m.validate().unwrap_err().field, "cameras[1].camera");
        let mut m = meta();
        m.idempotency_key.clear();
        assert_eq!(m.validate().unwrap_err().field, "idempotency_key");
        let mut m = meta();
        m.finished_at_ms = 0;
        assert!(m.validate().is_err());
        let mut m = meta();
        m.cameras.clear();
        assert!(m.validate().is_err());
        let mut m = meta();
        m.gripper_angle_rad = f64::NAN;
        assert!(m.validate().is_err());
        let mut m = meta();
        m.robot_id = "x".repeat(MAX_ID_LEN + 1);
        assert!(m.validate().is_err());
        // Timestamps the store could not keep as signed milliseconds.
        let mut m = meta();
        m.finished_at_ms = u64::MAX;
        assert!(m.validate().is_err());
        let mut m = meta();
        m.started_at_ms = MAX_TIMESTAMP_MS + 1;
        m.finished_at_ms = MAX_TIMESTAMP_MS + 1;
        assert!(m.validate().is_err());
        let mut m = meta();
        m.finished_at_ms = MAX_TIMESTAMP_MS;
        m.validate().unwrap();
        let mut m = meta();
        m.tags = (0..=MAX_TAGS)
            .map(|i| (format!("k{i}"), "v".into()))
            .collect();
        assert!(m.validate().is_err());
        m.tags.pop_first();
        m.validate().unwrap();
    }

    #[test]
    fn minimal_meta_parses() {
        let json = r#"{"idempotency_key":"k","robot_id":"r","cameras":[{"camera":0,
            "pick_px":[1,2],"place_px":[3,4]}],"gripper_angle_rad":0,
            "started_at_ms":5,"finished_at_ms":6}"#;
        let m: InteractionMeta = serde_json::from_str(json).unwrap();
        m.validate().unwrap();
        assert!(m.tags.is_empty() && m.hypothesis.is_none());
        let out = serde_json::to_value(&m).unwrap();
        assert!(out.get("model_version").is_none());
    }

    #[test]
    fn segment_query_defaults_and_ranges() {
        let q: SegmentQuery = serde_json::from_str("{}").unwrap();
        assert_eq!(q, SegmentQuery::default());
        assert_eq!(q.max, 10);
        q.validate().unwrap();
        for bad in [
            SegmentQuery {
                max: 0,
                ..q.clone()
            },
            SegmentQuery {
                max: 101,
                ..q.clone()
            },
            SegmentQuery {
                min_score: Some(1.5),
                ..q.clone()
            },
            SegmentQuery {
                nms_iou: Some(0.0),
                ..q.clone()
            },
            SegmentQuery {
                nms_iou: Some(f64::NAN),
                ..q.clone()
            },
            SegmentQuery {
                windows: Some(0),
                ..q.clone()
            },
            SegmentQuery {
                windows: Some(MAX_SEGMENT_WINDOWS + 1),
                ..q.clone()
            },
            SegmentQuery {
                scales: Some("1.0,x".into()),
                ..q.clone()
            },
            SegmentQuery {
                scales: Some("".into()),
                ..q.clone()
            },
            SegmentQuery {
                scales: Some("2.5".into()),
                ..q.clone()
            },
            SegmentQuery {
                scales: Some("NaN".into()),
                ..q.clone()
            },
            SegmentQuery {
                stability_weight: Some(-0.1),
                ..q.clone()
            },
            SegmentQuery {
                stability_weight: Some(MAX_STABILITY_WEIGHT + 0.5),
                ..q.clone()
            },
            SegmentQuery {
                stability_weight: Some(f64::INFINITY),
                ..q.clone()
            },
            SegmentQuery {
                scales: Some(["1"; MAX_SEGMENT_SCALES + 1].join(",")),
                ..q.clone()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        let ok = SegmentQuery {
            windows: Some(40),
            stability_weight: Some(0.0),
            scales: Some("1.19, 0.84".into()),
            ..q.clone()
        };
        ok.validate().unwrap();
        assert_eq!(ok.scale_list().unwrap(), Some(vec![1.19, 0.84]));
        assert_eq!(q.scale_list().unwrap(), None);
        assert!(serde_json::from_str::<SegmentQuery>(r#"{"maxx":3}"#).is_err());
        let e: SegmentQuery = serde_json::from_str(r#"{"embed":true}"#).unwrap();
        assert!(e.embed);
    }

    #[test]
    fn segment_response_shape() {
        let mask = Mask::from_fn(8, 6, |x, y| x > 2 && y < 3);
        let h = Hypothesis {
            id: 0,
            score: 0.9,
            bbox: mask.bbox().unwrap(),
            mask: mask.to_rle(),
            centroid: mask.centroid().unwrap(),
            angle_rad: mask.principal_angle().unwrap(),
            area: mask.area(),
            embedding: None,
        };
        let r = SegmentResponse {
            model_version: "m-1".into(),
            width: 8,
            height: 6,
            hypotheses: vec![h.clone()],
        };
        let v = serde_json::to_value(&r).unwrap();
        assert_eq!(
            v["hypotheses"][0]["mask"]["size"],
            serde_json::json!([6, 8])
        );
        assert_eq!(v["hypotheses"][0]["area"], 15);
        let back: SegmentResponse = serde_json::from_value(v).unwrap();
        assert_eq!(back, r);
        assert_eq!(ChosenHypothesis::from(&h).area, 15);
    }

    #[test]
    fn api_error_shape() {
        let e = ApiError::new("not_found", "no such model");
        assert_eq!(
            serde_json::to_string(&e).unwrap(),
            r#"{"error":{"code":"not_found","message":"no such model"}}"#
        );
        assert_eq!(e.to_string(), "not_found: no such model");
    }

    #[test]
    fn record_round_trip() {
        let rec = InteractionRecord {
            id: 7,
            received_at_ms: 1_700_000_005_000,
            meta: meta(),
            labels: vec![CameraLabels {
                camera: 0,
                pick: Label {
                    positive: true,
                    mask_area: 1500,
                    mask: Some(Rle::empty(4, 4)),
                    reason: Some("moved".into()),
                },
                place: Label {
                    positive: false,
                    mask_area: 0,
                    mask: None,
                    reason: None,
                },
            }],
        };
        let json = serde_json::to_string(&rec).unwrap();
        assert_eq!(
            serde_json::from_str::<InteractionRecord>(&json).unwrap(),
            rec
        );
    }
}
