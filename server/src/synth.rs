//! Synthetic interactions for the ingest bench and the server's own tests: a textured
//! tabletop with a few coloured blobs per camera, one of which is lifted and placed
//! elsewhere, with per-frame sensor noise; plus a multipart body builder.
//!
//! This is deliberately simpler than the worker's simulator (the server must not depend on
//! the worker); the label-quality test uses the real simulator as a dev-dependency.

use std::collections::BTreeMap;

use commonfate_proto::wire::{CameraMeta, InteractionMeta};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One synthetic interaction: its meta and its image parts (`before.c` … as PNG).
#[derive(Debug, Clone)]
pub struct SynthInteraction {
    /// The `meta` part.
    pub meta: InteractionMeta,
    /// `(part name, PNG bytes)` for every camera and stage.
    pub images: Vec<(String, Vec<u8>)>,
}

fn disc(img: &mut RgbImage, c: [f64; 2], r: f64, colour: [u8; 3]) {
    let (w, h) = img.dimensions();
    let x0 = (c[0] - r).floor().max(0.0) as u32;
    let y0 = (c[1] - r).floor().max(0.0) as u32;
    let x1 = ((c[0] + r).ceil() as u32).min(w);
    let y1 = ((c[1] + r).ceil() as u32).min(h);
    for y in y0..y1 {
        for x in x0..x1 {
            let (dx, dy) = (x as f64 + 0.5 - c[0], y as f64 + 0.5 - c[1]);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(x, y, Rgb(colour));
            }
        }
    }
}

fn add_noise(img: &mut RgbImage, sigma: f64, rng: &mut ChaCha8Rng) {
    for p in img.pixels_mut() {
        for c in 0..3 {
            // Uniform noise with the given standard deviation (cheap, bounded).
            let n: f64 = rng.random_range(-1.0..1.0) * sigma * 1.732;
            p.0[c] = (f64::from(p.0[c]) + n).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Encodes an RGB image as PNG (the project's frame settings).
pub use commonfate_proto::png::encode_png as png;

impl SynthInteraction {
    /// A deterministic interaction from `seed` with `cameras` views of `w`×`h`.
    pub fn generate(seed: u64, cameras: u32, w: u32, h: u32) -> SynthInteraction {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n_obj = rng.random_range(3..6);
        let objs: Vec<([f64; 2], f64, [u8; 3])> = (0..n_obj)
            .map(|_| {
                (
                    [
                        rng.random_range(40.0..f64::from(w) - 40.0),
                        rng.random_range(40.0..f64::from(h) - 40.0),
                    ],
                    rng.random_range(20.0..30.0),
                    [
                        rng.random_range(0..255),
                        rng.random_range(0..255),
                        rng.random_range(0..255),
                    ],
                )
            })
            .collect();
        let place = [
            rng.random_range(40.0..f64::from(w) - 40.0),
            rng.random_range(40.0..f64::from(h) - 40.0),
        ];
        let mut images = Vec::new();
        let mut cams = Vec::new();
        for cam in 0..cameras {
            // Each camera sees the table shifted a little (a crude stand-in for a viewpoint).
            let shift = [f64::from(cam) * 3.0, f64::from(cam) * -2.0];
            let at = |p: [f64; 2]| {
                [
                    (p[0] + shift[0]).clamp(0.0, f64::from(w) - 1.0),
                    (p[1] + shift[1]).clamp(0.0, f64::from(h) - 1.0),
                ]
            };
            let table = RgbImage::from_fn(w, h, |x, y| {
                let v = ((x / 16 + y / 16) % 2) as u8 * 12;
                Rgb([120 + v, 100 + v, 80 + v])
            });
            // The object picked (objs[0]) lies on top, so all of it is visible.
            let mut lifted = table.clone();
            for (c, r, col) in objs.iter().skip(1) {
                disc(&mut lifted, at(*c), *r, *col);
            }
            let mut before = lifted.clone();
            disc(&mut before, at(objs[0].0), objs[0].1, objs[0].2);
            let mut after = lifted.clone();
            disc(&mut after, at(place), objs[0].1, objs[0].2);
            for (stage, mut img) in [("before", before), ("lifted", lifted), ("after", after)] {
                add_noise(&mut img, 2.0, &mut rng);
                images.push((format!("{stage}.{cam}"), png(&img)));
            }
            cams.push(CameraMeta {
                camera: cam,
                pick_px: at(objs[0].0),
                place_px: at(place),
            });
        }
        SynthInteraction {
            meta: InteractionMeta {
                idempotency_key: format!("synth-{seed}"),
                robot_id: "synth-robot".into(),
                model_version: None,
                hypothesis: None,
                cameras: cams,
                gripper_angle_rad: 0.0,
                started_at_ms: 1_700_000_000_000 + seed * 1000,
                finished_at_ms: 1_700_000_000_000 + seed * 1000 + 500,
                tags: BTreeMap::from([("background".to_string(), "checker".to_string())]),
            },
            images,
        }
    }

    /// All parts: `meta` (JSON) first, then the images.
    pub fn parts(&self) -> Vec<(String, Option<&'static str>, Vec<u8>)> {
        let mut v = vec![(
            "meta".to_string(),
            Some("application/json"),
            serde_json::to_vec(&self.meta).expect("meta serialises"),
        )];
        for (n, b) in &self.images {
            v.push((n.clone(), Some("image/png"), b.clone()));
        }
        v
    }
}

/// A `multipart/form-data` body of `parts` `(name, content type, bytes)` with `boundary`
/// (the project's one writer, unchecked: [`commonfate_proto::multipart::write_body`]).
pub fn multipart_body(parts: &[(String, Option<&str>, Vec<u8>)], boundary: &str) -> Vec<u8> {
    commonfate_proto::multipart::write_body(
        parts.iter().map(|(n, ct, b)| (n.as_str(), *ct, &b[..])),
        boundary,
    )
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// The PNG with a `tEXt` chunk `commonfate-nonce=<nonce>` after IHDR: same pixels, different
/// bytes (and so a different blob). The bench uses it to make every upload unique without
/// re-encoding.
pub fn png_with_nonce(png: &[u8], nonce: u64) -> Vec<u8> {
    const IHDR_END: usize = 8 + 4 + 4 + 13 + 4;
    let mut text = b"commonfate-nonce\0".to_vec();
    text.extend_from_slice(nonce.to_string().as_bytes());
    let mut out = Vec::with_capacity(png.len() + text.len() + 12);
    out.extend_from_slice(&png[..IHDR_END]);
    png_chunk(&mut out, b"tEXt", &text);
    out.extend_from_slice(&png[IHDR_END..]);
    out
}

/// A well-formed PNG of under 100 bytes (signature, IHDR, one tiny IDAT, IEND) whose header
/// declares `width`×`height` RGB pixels: a decompression bomb when the size is large, and a
/// truncated image for any size (its IDAT holds no pixel data).
pub fn png_declaring(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB, deflate, no filter, no interlace
    png_chunk(&mut out, b"IHDR", &ihdr);
    // A zlib stream of one empty stored block.
    png_chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x01, 0x01, 0x00, 0x00, 0xff, 0xff, 0, 0, 0, 1],
    );
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// Appends one PNG chunk (length, type, data, CRC over type and data).
fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_known_value() {
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
    }

    #[test]
    fn nonce_png_decodes_to_the_same_pixels() {
        let img = RgbImage::from_fn(20, 10, |x, y| Rgb([x as u8, y as u8, 7]));
        let a = png(&img);
        let b = png_with_nonce(&a, 42);
        assert_ne!(a, b);
        assert_eq!(image::load_from_memory(&b).unwrap().into_rgb8(), img);
    }
}
