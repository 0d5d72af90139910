//! commonfate-proto: the types every commonfate crate and the robot PC share, with no async,
//! HTTP, database or ML dependencies (only serde, serde_json and thiserror; `image` with the
//! `png` feature).
//!
//! - [`mask`]: [`mask::Mask`], a row-major binary mask with area, COCO bbox, IoU, centroid,
//!   principal-axis angle, connected components, crop/resize/paste and hole filling; and
//!   [`mask::Rle`], compressed COCO RLE byte-identical to what pycocotools writes (checked
//!   against fixtures generated with pycocotools in `tests/fixtures/`).
//! - [`coco`]: COCO instances dataset/result types and the dataset directory layout
//!   (`DIR/annotations.json`, `DIR/images/`).
//! - [`wire`]: the HTTP JSON protocol between worker and server (README.md, "The server"): segment
//!   query/response, interaction metadata and records, and the one error shape.
//! - [`multipart`]: the `multipart/form-data` writer of uploads (and a parser for tests).
//! - [`geometry`]: the arena-to-image homography (robot calibration and the sim's cameras).
//! - `png` (feature `png`): PNG encoding of camera frames with the project's settings.

pub mod coco;
pub mod geometry;
pub mod mask;
pub mod multipart;
#[cfg(feature = "png")]
pub mod png;
pub mod wire;

pub use mask::{Mask, MaskError, Rle};
