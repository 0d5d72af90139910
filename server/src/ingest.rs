//! The upload pipeline behind `POST /interactions`, independent of HTTP: validate the parts,
//! decode the images under a pixel budget, label every camera, encode the masks, and hand
//! the store a [`NewInteraction`] plus the blobs to make durable first.
//!
//! Order matters for "nothing stored on failure": every check runs before the first blob is
//! written, and rows are inserted only after all blobs are durable, in one transaction.
//!
//! The work is split so that a re-sent upload costs only hashing: [`Parsed::parse`] checks
//! the structure and hashes the parts (the idempotency key can then be looked up), and
//! [`Parsed::label`] does the decoding and labeling.

use std::collections::BTreeMap;

use axum::body::Bytes;
use commonfate_proto::mask::Mask;
use commonfate_proto::wire::InteractionMeta;
use image::{ImageFormat, RgbImage};
use sha2::{Digest, Sha256};

use crate::imageio::{self, DecodeError, PixelLimits};
use crate::label::{self, Example, LabelConfig};
use crate::store::{NewInteraction, NewLabel, NewView, sha256_hex};

/// The three images of a camera, in capture order.
pub const STAGES: [&str; 3] = ["before", "lifted", "after"];

/// Smallest width and height of an interaction image: 32×32 is about the 1000-pixel
/// minimum of a moved object (`LabelConfig::min_area`'s default).
pub const MIN_IMAGE_SIDE: u32 = 32;

/// Limits on uploads.
#[derive(Debug, Clone)]
pub struct IngestLimits {
    /// Largest width × height of one image.
    pub max_image_pixels: u64,
    /// Largest number of cameras.
    pub max_cameras: usize,
}

impl Default for IngestLimits {
    fn default() -> Self {
        IngestLimits {
            max_image_pixels: 4096 * 4096,
            max_cameras: 16,
        }
    }
}

/// Why an upload was rejected; each maps to one HTTP status (see `From<IngestError>` for
/// `ApiError`).
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The `meta` part is not JSON (400).
    #[error("meta is not valid JSON: {0}")]
    MetaSyntax(String),
    /// The `meta` part is JSON of the wrong shape: unknown/missing fields, types (422).
    #[error("meta: {0}")]
    MetaInvalid(String),
    /// A part appears twice (400).
    #[error("part {0:?} appears more than once")]
    DuplicatePart(String),
    /// A required part is absent (422).
    #[error("missing part {0:?}")]
    MissingPart(String),
    /// A part that is not `meta` or an image of a listed camera (422).
    #[error("unexpected part {0:?}")]
    UnknownPart(String),
    /// A part declared with a content type that is not an image we read (415).
    #[error("part {part:?}: unsupported media type {media_type:?} (want image/png or image/jpeg)")]
    UnsupportedType {
        /// The part.
        part: String,
        /// Its declared or sniffed type.
        media_type: String,
    },
    /// Bytes that do not decode as the image they claim to be: garbage or truncated (422).
    #[error("part {part:?}: not a decodable image: {message}")]
    InvalidImage {
        /// The part.
        part: String,
        /// Decoder message.
        message: String,
    },
    /// An image with a side under [`MIN_IMAGE_SIDE`], refused before decoding (422): it
    /// cannot hold an object the labeler would accept.
    #[error("part {part:?}: {width}x{height} is under the minimum of {min}x{min} pixels")]
    ImageTooSmall {
        /// The part.
        part: String,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The minimum side.
        min: u32,
    },
    /// An image over the pixel budget, refused before decoding (422).
    #[error("part {part:?}: {width}x{height} exceeds the limit of {limit} pixels")]
    ImageTooLarge {
        /// The part.
        part: String,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The limit.
        limit: u64,
    },
    /// The three images of a camera differ in size (422).
    #[error("camera {camera}: {stage} is {got:?} but before is {want:?}")]
    SizeMismatch {
        /// Camera.
        camera: u32,
        /// Which image.
        stage: &'static str,
        /// Its size.
        got: (u32, u32),
        /// The before image's size.
        want: (u32, u32),
    },
    /// A pick or place pixel outside its camera's image (422).
    #[error("camera {camera}: {which} pixel {px:?} is outside the {width}x{height} image")]
    PixelOutside {
        /// Camera.
        camera: u32,
        /// `pick_px` or `place_px`.
        which: &'static str,
        /// The pixel.
        px: [f64; 2],
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
    },
}

/// One multipart part as received.
#[derive(Debug, Clone)]
pub struct Part {
    /// Part (field) name.
    pub name: String,
    /// Declared content type, if any.
    pub content_type: Option<String>,
    /// Body.
    pub bytes: Bytes,
}

#[derive(Debug, Clone)]
struct ImagePart {
    name: String,
    bytes: Bytes,
    sha256: String,
    format: ImageFormat,
}

/// An upload whose structure is valid and whose parts are hashed; images not yet decoded.
#[derive(Debug, Clone)]
pub struct Parsed {
    /// The validated metadata.
    pub meta: InteractionMeta,
    /// sha256 over the canonical meta and every part's name and sha256.
    pub content_sha256: String,
    // per camera (in meta order): before, lifted, after
    images: Vec<[ImagePart; 3]>,
}

/// A labelled upload: the rows to insert and the blobs to make durable before.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Rows (received time filled by the caller).
    pub interaction: NewInteraction,
    /// `(sha256, bytes)` of every image and mask.
    pub blobs: Vec<(String, Bytes)>,
    /// Labeling time per camera, seconds (for metrics and the bench).
    pub label_seconds: Vec<f64>,
}

fn sniff(part: &str, declared: Option<&str>, bytes: &[u8]) -> Result<ImageFormat, IngestError> {
    if let Some(ct) = declared {
        let ct = ct
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if !matches!(
            ct.as_str(),
            "image/png" | "image/jpeg" | "image/jpg" | "application/octet-stream"
        ) {
            return Err(IngestError::UnsupportedType {
                part: part.into(),
                media_type: ct,
            });
        }
    }
    match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Png | ImageFormat::Jpeg)) => Ok(f),
        Ok(other) => Err(IngestError::UnsupportedType {
            part: part.into(),
            media_type: other.to_mime_type().to_string(),
        }),
        Err(_) => Err(IngestError::InvalidImage {
            part: part.into(),
            message: "unrecognised image signature".into(),
        }),
    }
}

impl Parsed {
    /// Checks the parts: `meta` (JSON [`InteractionMeta`], validated) and `before.c`,
    /// `lifted.c`, `after.c` for each listed camera, nothing else; hashes every part.
    pub fn parse(parts: Vec<Part>, limits: &IngestLimits) -> Result<Parsed, IngestError> {
        let mut by_name: BTreeMap<String, Part> = BTreeMap::new();
        for p in parts {
            if by_name.contains_key(&p.name) {
                return Err(IngestError::DuplicatePart(p.name));
            }
            by_name.insert(p.name.clone(), p);
        }
        let meta_part = by_name
            .remove("meta")
            .ok_or_else(|| IngestError::MissingPart("meta".into()))?;
        let meta: InteractionMeta = serde_json::from_slice(&meta_part.bytes).map_err(|e| {
            use serde_json::error::Category;
            match e.classify() {
                Category::Data => IngestError::MetaInvalid(e.to_string()),
                _ => IngestError::MetaSyntax(e.to_string()),
            }
        })?;
        meta.validate()
            .map_err(|e| IngestError::MetaInvalid(e.to_string()))?;
        if meta.cameras.len() > limits.max_cameras {
            return Err(IngestError::MetaInvalid(format!(
                "{} cameras exceed the limit of {}",
                meta.cameras.len(),
                limits.max_cameras
            )));
        }
        let mut images = Vec::with_capacity(meta.cameras.len());
        for cam in &meta.cameras {
            let mut stage_parts = Vec::with_capacity(3);
            for stage in STAGES {
                let name = format!("{stage}.{}", cam.camera);
                let p = by_name
                    .remove(&name)
                    .ok_or_else(|| IngestError::MissingPart(name.clone()))?;
                let format = sniff(&name, p.content_type.as_deref(), &p.bytes)?;
                stage_parts.push(ImagePart {
                    sha256: sha256_hex(&p.bytes),
                    name,
                    bytes: p.bytes,
                    format,
                });
            }
            let [b, l, a]: [ImagePart; 3] =
                stage_parts.try_into().expect("three stages; this is a bug");
            images.push([b, l, a]);
        }
        if let Some(extra) = by_name.into_keys().next() {
            return Err(IngestError::UnknownPart(extra));
        }
        // Canonical meta (re-serialised) so formatting differences of a re-send don't matter.
        let mut h = Sha256::new();
        h.update(serde_json::to_vec(&meta).expect("InteractionMeta serialises; this is a bug"));
        for cam in &images {
            for p in cam {
                h.update(p.name.as_bytes());
                h.update(p.sha256.as_bytes());
            }
        }
        let content_sha256 = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Ok(Parsed {
            meta,
            content_sha256,
            images,
        })
    }

    /// Decodes every image within `limits`, checks sizes and pixels, labels each camera.
    pub fn label(self, limits: &IngestLimits, cfg: &LabelConfig) -> Result<Prepared, IngestError> {
        let labeler = cfg.fingerprint();
        let scales = label::negatives::view_scales(&self.meta);
        let holding = label::gripper_holding(&self.meta.tags);
        let mut views = Vec::with_capacity(self.images.len());
        let mut blobs = Vec::new();
        let mut label_seconds = Vec::with_capacity(self.images.len());
        for (cam, parts) in self.meta.cameras.iter().zip(self.images) {
            let mut decoded: Vec<RgbImage> = Vec::with_capacity(3);
            for (i, p) in parts.iter().enumerate() {
                let img = decode(p, limits)?;
                if i > 0 && img.dimensions() != decoded[0].dimensions() {
                    return Err(IngestError::SizeMismatch {
                        camera: cam.camera,
                        stage: STAGES[i],
                        got: img.dimensions(),
                        want: decoded[0].dimensions(),
                    });
                }
                decoded.push(img);
            }
            let (w, h) = decoded[0].dimensions();
            for (which, px) in [("pick_px", cam.pick_px), ("place_px", cam.place_px)] {
                if !(px[0] >= 0.0 && px[1] >= 0.0 && px[0] < f64::from(w) && px[1] < f64::from(h)) {
                    return Err(IngestError::PixelOutside {
                        camera: cam.camera,
                        which,
                        px,
                        width: w,
                        height: h,
                    });
                }
            }
            let t0 = std::time::Instant::now();
            let view_cfg = cfg.for_view(scales.get(&cam.camera).copied().flatten().unwrap_or(1.0));
            let examples = label::label_camera(
                &decoded[0],
                &decoded[1],
                &decoded[2],
                cam.pick_px,
                cam.place_px,
                holding,
                &view_cfg,
            );
            label_seconds.push(t0.elapsed().as_secs_f64());
            let mut labels = Vec::with_capacity(2);
            for ex in examples {
                let (nl, blob) = stored_label(&ex, w, h, &labeler);
                if let Some(b) = blob {
                    blobs.push(b);
                }
                labels.push(nl);
            }
            let [b, l, a] = parts;
            let media_type = b.format.to_mime_type().to_string();
            views.push(NewView {
                camera: cam.camera,
                width: w,
                height: h,
                before_sha256: b.sha256.clone(),
                lifted_sha256: l.sha256.clone(),
                after_sha256: a.sha256.clone(),
                media_type,
                pick: cam.pick_px,
                place: cam.place_px,
                labels,
            });
            for p in [b, l, a] {
                blobs.push((p.sha256, p.bytes));
            }
        }
        Ok(Prepared {
            interaction: NewInteraction {
                meta: self.meta,
                content_sha256: self.content_sha256,
                received_at_ms: 0,
                views,
            },
            blobs,
            label_seconds,
        })
    }
}

fn decode(p: &ImagePart, limits: &IngestLimits) -> Result<RgbImage, IngestError> {
    let pixel_limits = PixelLimits {
        max_pixels: limits.max_image_pixels,
        min_side: MIN_IMAGE_SIDE,
    };
    imageio::decode(&p.bytes, p.format, &pixel_limits).map_err(|e| match e {
        DecodeError::Undecodable(message) => IngestError::InvalidImage {
            part: p.name.clone(),
            message,
        },
        DecodeError::TooSmall { width, height, min } => IngestError::ImageTooSmall {
            part: p.name.clone(),
            width,
            height,
            min,
        },
        DecodeError::TooLarge {
            width,
            height,
            limit,
        } => IngestError::ImageTooLarge {
            part: p.name.clone(),
            width,
            height,
            limit,
        },
    })
}

/// The stored form of one example: mask as RLE, bbox and a PNG blob (when a component was
/// found at all; negatives with a small blob keep it for auditing).
fn stored_label(
    ex: &Example,
    w: u32,
    h: u32,
    labeler: &str,
) -> (NewLabel, Option<(String, Bytes)>) {
    let reason = ex.reason.as_str().to_string();
    let (bbox, rle, blob) = if ex.area > 0 {
        assert_eq!(
            (ex.mask.width(), ex.mask.height()),
            (w, h),
            "the labeler's mask has the image's size; this is a bug"
        );
        let mask = &ex.mask;
        let png = mask_png(mask);
        let sha = sha256_hex(&png);
        (
            mask.bbox(),
            Some(mask.to_rle()),
            Some((sha, Bytes::from(png))),
        )
    } else {
        (None, None, None)
    };
    let nl = NewLabel {
        kind: ex.kind,
        outcome: ex.outcome,
        reason,
        area: ex.area,
        bbox,
        rle,
        mask_sha256: blob.as_ref().map(|b| b.0.clone()),
        threshold: ex.threshold,
        noise_sigma: ex.noise_sigma,
        labeler: labeler.to_string(),
    };
    (nl, blob)
}

/// A mask as an 8-bit grayscale PNG (0 / 255), fast compression.
pub fn mask_png(mask: &Mask) -> Vec<u8> {
    let data: Vec<u8> = mask
        .data()
        .iter()
        .map(|&v| if v != 0 { 255 } else { 0 })
        .collect();
    commonfate_proto::png::encode_raw(
        &data,
        mask.width(),
        mask.height(),
        image::ExtendedColorType::L8,
    )
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use crate::synth::{SynthInteraction, png};
    use proptest::prelude::*;

    /// A JSON value of the kinds a hostile client sends.
    fn hostile_value(k: u8) -> serde_json::Value {
        use serde_json::json;
        match k % 9 {
            0 => json!(null),
            1 => json!(-1),
            2 => json!(1e300),
            3 => json!("x"),
            4 => json!([]),
            5 => json!({}),
            6 => json!("é".repeat(5000)),
            7 => json!(u64::MAX),
            _ => json!([[1.0, 2.0], [f64::MAX, 0.0]]),
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]
        /// Fuzz of the multipart/meta parser and the labeler behind it: a valid upload with
        /// one hostile change (a meta field set to a strange value, the meta or an image
        /// replaced by random bytes, a truncated or odd-sized image, a part dropped or
        /// renamed) is either accepted or refused with a client error: never a panic,
        /// never a 5xx.
        #[test]
        fn hostile_uploads_are_accepted_or_refused_with_a_4xx(
            seed in 0u64..1000, change in 0u8..6, field in 0usize..16, k in any::<u8>(),
            junk in proptest::collection::vec(any::<u8>(), 0..200), side in 1u32..80,
        ) {
            let s = SynthInteraction::generate(seed, 2, 128, 96);
            let mut parts: Vec<Part> = s.parts().into_iter().map(|(name, ct, bytes)| Part {
                name, content_type: ct.map(str::to_string), bytes: Bytes::from(bytes),
            }).collect();
            let pick = 1 + field % (parts.len() - 1);
            match change {
                0 => {
                    let mut meta = serde_json::to_value(&s.meta).unwrap();
                    let obj = meta.as_object_mut().unwrap();
                    let keys: Vec<String> = obj.keys().cloned().collect();
                    let key = keys[field % keys.len()].clone();
                    obj.insert(key, hostile_value(k));
                    parts[0].bytes = Bytes::from(serde_json::to_vec(&meta).unwrap());
                }
                1 => parts[0].bytes = Bytes::from(junk),
                2 => parts[pick].bytes = Bytes::from(junk),
                3 => {
                    let b = parts[pick].bytes.clone();
                    parts[pick].bytes = b.slice(..b.len() * usize::from(k) / 256);
                }
                4 => parts[pick].bytes = Bytes::from(png(&image::RgbImage::new(side, side))),
                _ => {
                    if k % 2 == 0 {
                        parts.remove(pick);
                    } else {
                        parts[pick].name = format!("lifted.{}", k);
                    }
                }
            }
            let limits = IngestLimits::default();
            let result = Parsed::parse(parts, &limits)
                .and_then(|p| p.label(&limits, &LabelConfig::default()));
            if let Err(e) = result {
                let status = crate::error::ApiError::from(e).status_code().0;
                prop_assert!(status.is_client_error(), "{status}");
            }
        }
    }
}
