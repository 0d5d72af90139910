//! The preview contact sheet: eight scenes (train, validation and test splits, all
//! four cameras) with ground-truth outlines, then one pick-and-place as the four
//! cameras see it before the pick, with the object lifted, and after the place.

use commonfate_proto::mask::Mask;
use image::{Rgb, RgbImage};

use super::dataset::{DatasetSpec, sample};
use super::physics::PickOutcome;
use super::rng::hsv;
use super::world::{World, WorldConfig};
use super::{IMAGE_H, IMAGE_W, NUM_CAMERAS, SimError, Split};

/// Draws 2 px outlines of `masks` on `img`, one colour per object.
pub fn draw_outlines(img: &mut RgbImage, masks: &[(u32, Mask)]) {
    for (k, (id, m)) in masks.iter().enumerate() {
        let c = hsv(f64::from(*id) * 0.618 + k as f64 * 0.05, 0.9, 1.0).map(|v| (v * 255.0) as u8);
        let (w, h) = (m.width(), m.height());
        for y in 0..h {
            for x in 0..w {
                if !m.get(x, y) {
                    continue;
                }
                let edge = [
                    (-1i64, 0i64),
                    (1, 0),
                    (0, -1),
                    (0, 1),
                    (-2, 0),
                    (2, 0),
                    (0, -2),
                    (0, 2),
                ]
                .iter()
                .any(|&(dx, dy)| {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    nx < 0
                        || ny < 0
                        || nx >= w as i64
                        || ny >= h as i64
                        || !m.get(nx as u32, ny as u32)
                });
                if edge && x < img.width() && y < img.height() {
                    img.put_pixel(x, y, Rgb(c));
                }
            }
        }
    }
}

/// Box-downscales by an integer factor.
fn shrink(img: &RgbImage, f: u32) -> RgbImage {
    if f <= 1 {
        return img.clone();
    }
    let (w, h) = (img.width() / f, img.height() / f);
    RgbImage::from_fn(w, h, |x, y| {
        let mut s = [0u32; 3];
        for dy in 0..f {
            for dx in 0..f {
                let p = img.get_pixel(x * f + dx, y * f + dy);
                for c in 0..3 {
                    s[c] += u32::from(p[c]);
                }
            }
        }
        let n = f * f;
        Rgb([(s[0] / n) as u8, (s[1] / n) as u8, (s[2] / n) as u8])
    })
}

/// A pick-and-place with a successful grasp: the world seeds tried from `seed` until
/// a PCA-aligned grasp at a ground-truth centroid lifts an object. Returns the frames
/// before / lifted / after for each camera.
fn pick_and_place(seed: u64) -> Result<[Vec<RgbImage>; 3], SimError> {
    for attempt in 0..50u64 {
        let mut world = World::new(WorldConfig::default(), seed.wrapping_add(attempt));
        let gt = world.ground_truth(0);
        let Some((_, m)) = gt.iter().max_by_key(|(_, m)| m.area()) else {
            continue;
        };
        let (Some(c), Some(a)) = (m.centroid(), m.principal_angle()) else {
            continue;
        };
        let p = world.camera_to_arena(0, c);
        let q = world.camera_to_arena(0, [c[0] + a.cos(), c[1] + a.sin()]);
        let major = (q[1] - p[1]).atan2(q[0] - p[0]);
        let before: Vec<RgbImage> = (0..NUM_CAMERAS).map(|k| world.capture(k)).collect();
        let r = world.pick(p[0], p[1], major + std::f64::consts::FRAC_PI_2);
        if !matches!(
            r.outcome,
            PickOutcome::Grasped | PickOutcome::GraspedWithNeighbour
        ) {
            continue;
        }
        let lifted: Vec<RgbImage> = (0..NUM_CAMERAS).map(|k| world.capture(k)).collect();
        // Put it down far from where it was.
        let (tx, ty) = (
            430.0 - p[0].clamp(80.0, 350.0),
            350.0 - p[1].clamp(80.0, 270.0),
        );
        world.place(tx, ty);
        let after: Vec<RgbImage> = (0..NUM_CAMERAS).map(|k| world.capture(k)).collect();
        return Ok([before, lifted, after]);
    }
    Err(SimError::InvalidConfig(
        "no successful grasp found for the preview".into(),
    ))
}

/// Builds the contact sheet; `scale` is the integer down-scaling of each tile (1 or 2).
pub fn contact_sheet(seed: u64, scale: u32) -> Result<RgbImage, SimError> {
    let scale = scale.clamp(1, 4);
    let (tw, th) = (IMAGE_W / scale, IMAGE_H / scale);
    let gap = 4;
    let cols = 4u32;
    let rows = 5u32;
    let mut sheet = RgbImage::from_pixel(
        cols * tw + (cols + 1) * gap,
        rows * th + (rows + 1) * gap + gap * 2,
        Rgb([24, 24, 28]),
    );
    let mut put = |tile: &RgbImage, col: u32, row: u32| {
        let extra = if row >= 2 { gap * 2 } else { 0 };
        let (x0, y0) = (gap + col * (tw + gap), gap + row * (th + gap) + extra);
        for (x, y, p) in tile.enumerate_pixels() {
            sheet.put_pixel(x0 + x, y0 + y, *p);
        }
    };
    let splits = [
        (Split::Train, 0),
        (Split::Train, 1),
        (Split::Train, 2),
        (Split::Train, 3),
        (Split::Val, 0),
        (Split::Val, 2),
        (Split::Test, 1),
        (Split::Test, 3),
    ];
    for (k, &(split, cam)) in splits.iter().enumerate() {
        let mut spec = DatasetSpec::new(split, split, 1, seed.wrapping_add(k as u64 * 7919));
        spec.camera = Some(cam);
        let mut s = sample(&spec, 0);
        draw_outlines(&mut s.image, &s.masks);
        put(&shrink(&s.image, scale), k as u32 % cols, k as u32 / cols);
    }
    let frames = pick_and_place(seed)?;
    for (r, row) in frames.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            put(&shrink(img, scale), c as u32, 2 + r as u32);
        }
    }
    Ok(sheet)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sheet_has_expected_size_and_content() {
        let s = contact_sheet(1, 4).unwrap();
        assert_eq!(s.width(), 4 * (IMAGE_W / 4) + 5 * 4);
        let distinct: std::collections::BTreeSet<[u8; 3]> = s.pixels().map(|p| p.0).collect();
        assert!(distinct.len() > 1000);
    }
}
