//! The renderer: draws a scene as seen by one camera of the rig — background texture
//! through the camera's homography, soft shadows displaced by the light direction
//! and each object's height, anti-aliased objects in z order (occlusion), the room
//! light (gain, moving spot, tint), the camera's own gain/gradient/vignette/tint, and
//! Gaussian sensor noise. The same pass yields the exact visible-instance id map,
//! so ground truth always agrees with the pixels.

use std::sync::{Arc, OnceLock};

use commonfate_proto::mask::Mask;
use image::RgbImage;

use super::camera::{Camera, IMAGE_H, IMAGE_W, NUM_CAMERAS, rig};
use super::rng::{mix64, normal_table};
use super::scene::{ObjectPose, Scene};
use super::textures::{NUM_BACKGROUNDS, texture};

/// Sensor-noise parameters of one capture.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Noise {
    /// Seed of this capture's noise field.
    pub(crate) seed: u64,
    /// Standard deviation in 0..255 units (scaled per camera).
    pub(crate) sigma: f64,
}

/// The background as seen by camera `cam` (before lighting), cached per process.
fn background_view(cam: usize, bg: u32) -> Arc<Vec<[u8; 3]>> {
    type Views = Vec<OnceLock<Arc<Vec<[u8; 3]>>>>;
    static CACHE: OnceLock<Views> = OnceLock::new();
    let cache = CACHE.get_or_init(|| {
        (0..NUM_CAMERAS * NUM_BACKGROUNDS as usize)
            .map(|_| OnceLock::new())
            .collect()
    });
    cache[cam * NUM_BACKGROUNDS as usize + bg as usize]
        .get_or_init(|| {
            let t = texture(bg);
            let c = &rig()[cam];
            Arc::new(
                c.arena_of_pixel
                    .iter()
                    .map(|p| {
                        let v = t.sample(p[0], p[1]);
                        [v[0].round() as u8, v[1].round() as u8, v[2].round() as u8]
                    })
                    .collect(),
            )
        })
        .clone()
}

/// Precomputed arena -> object-frame transform in f32.
struct LocalTf {
    x: f32,
    y: f32,
    c: f32,
    s: f32,
}

impl LocalTf {
    fn new(p: &ObjectPose, offset: [f64; 2]) -> LocalTf {
        let (s, c) = p.angle.sin_cos();
        LocalTf {
            x: (p.x + offset[0]) as f32,
            y: (p.y + offset[1]) as f32,
            c: c as f32,
            s: s as f32,
        }
    }

    #[inline]
    fn apply(&self, p: [f32; 2]) -> (f32, f32) {
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        (self.c * dx + self.s * dy, -self.s * dx + self.c * dy)
    }
}

/// Image pixel box covering a disc of radius `r` around arena point `(x, y)`.
fn pixel_box(cam: &Camera, x: f64, y: f64, r: f64) -> Option<[u32; 4]> {
    cam.image_bbox([x - r, y - r, x + r, y + r])
}

/// Visits every pixel an object covers, in z order: `f(pixel, object id, colour, alpha)`.
fn overlay(scene: &Scene, cam: &Camera, mut f: impl FnMut(usize, u32, [f32; 3], f32)) {
    let w = IMAGE_W as usize;
    for pose in &scene.objects {
        let m = pose.model();
        let Some([u0, v0, u1, v1]) = pixel_box(cam, pose.x, pose.y, m.radius + 1.0) else {
            continue;
        };
        let tf = LocalTf::new(pose, [0.0, 0.0]);
        let r2 = (m.radius as f32 + 1.5).powi(2);
        for v in v0..v1 {
            let row = v as usize * w;
            for u in u0..u1 {
                let i = row + u as usize;
                let (qx, qy) = tf.apply(cam.arena_of_pixel[i]);
                if qx * qx + qy * qy > r2 {
                    continue;
                }
                let (c, a) = m.sample(qx, qy);
                if a > 0.0 {
                    f(i, pose.id, c, a);
                }
            }
        }
    }
}

/// Visible-instance id map of camera `cam`: 0 for background, `id + 1` for an object.
pub(crate) fn id_map(scene: &Scene, cam: usize) -> Vec<u32> {
    let mut ids = vec![0u32; (IMAGE_W * IMAGE_H) as usize];
    overlay(scene, &rig()[cam], |i, id, _, a| {
        if a >= 0.5 {
            ids[i] = id + 1;
        }
    });
    ids
}

/// Visible instance masks (object id, mask) in scene order, empty masks left out.
pub(crate) fn masks_from_ids(scene: &Scene, ids: &[u32]) -> Vec<(u32, Mask)> {
    let mut present = vec![
        false;
        scene
            .objects
            .iter()
            .map(|o| o.id as usize + 2)
            .max()
            .unwrap_or(1)
    ];
    for &v in ids {
        if v > 0 {
            present[v as usize] = true;
        }
    }
    scene
        .objects
        .iter()
        .filter(|o| present[o.id as usize + 1])
        .map(|o| {
            let key = o.id + 1;
            let data: Vec<u8> = ids.iter().map(|&v| u8::from(v == key)).collect();
            let mask = Mask::from_vec(IMAGE_W, IMAGE_H, data)
                .expect("id map has image size; this is a bug");
            (o.id, mask)
        })
        .collect()
}

/// The per-pixel brightness of `light` in camera `cam` (vignetting × gain × the soft spot),
/// which only changes with the light: kept per thread for the last light of each camera, so
/// a sequence of captures under one light computes it once.
fn light_factor(cam: usize, light: &super::scene::Light) -> Arc<Vec<f32>> {
    type Key = [u64; 5];
    type Cached = Option<(Key, Arc<Vec<f32>>)>;
    thread_local! {
        static LAST: std::cell::RefCell<Vec<Cached>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let key: Key = [
        light.gain.to_bits(),
        light.spot[0].to_bits(),
        light.spot[1].to_bits(),
        light.spot_radius.to_bits(),
        light.spot_strength.to_bits(),
    ];
    let key_exact = (
        light.gain,
        light.spot,
        light.spot_radius,
        light.spot_strength,
    );
    LAST.with(|last| {
        let mut last = last.borrow_mut();
        if last.len() <= cam {
            last.resize(cam + 1, None);
        }
        if let Some((k, f)) = &last[cam]
            && *k == key
        {
            return f.clone();
        }
        let (gain, spot, radius, strength) = key_exact;
        let camera = &rig()[cam];
        let gain = gain as f32;
        let spot = [spot[0] as f32, spot[1] as f32];
        let inv2r2 = (1.0 / (2.0 * radius * radius)) as f32;
        let spot_k = strength as f32;
        let f: Arc<Vec<f32>> = Arc::new(
            camera
                .arena_of_pixel
                .iter()
                .zip(&camera.base_gain)
                .map(|(p, g)| {
                    let d2 = (p[0] - spot[0]).powi(2) + (p[1] - spot[1]).powi(2);
                    g * gain * (1.0 + spot_k * (-d2 * inv2r2).exp())
                })
                .collect(),
        );
        last[cam] = Some((key, f.clone()));
        f
    })
}

/// `v.round() as u8` for `v` in 0..=255 (NaN gives 0, as the cast does), without the libm
/// call `f32::round` compiles to: the last pass rounds three values per pixel, and the call
/// was a fifth of a frame's time. Exact: `v - trunc(v)` is computed without rounding error for
/// these magnitudes, and ties round up, as `f32::round` does for positive values.
#[inline]
fn round_to_u8(v: f32) -> u8 {
    let t = v as u8;
    t + u8::from(v - f32::from(t) >= 0.5)
}

/// Renders `scene` through camera `cam`; returns the image and its id map.
pub(crate) fn render(scene: &Scene, cam: usize, noise: Noise) -> (RgbImage, Vec<u32>) {
    let camera = &rig()[cam];
    let n = (IMAGE_W * IMAGE_H) as usize;
    let w = IMAGE_W as usize;
    let bg = background_view(cam, scene.background);
    let light = &scene.light;

    // Soft shadows on the table, displaced away from the light by each object's height.
    let mut shadow = vec![0f32; n];
    for pose in &scene.objects {
        let m = pose.model();
        let off = [
            light.shadow_dir[0] * m.height,
            light.shadow_dir[1] * m.height,
        ];
        // The blurred silhouette reaches 6 px (two box blurs of radius 3) past the material.
        let r = m.radius + 7.0;
        let Some([u0, v0, u1, v1]) = pixel_box(camera, pose.x + off[0], pose.y + off[1], r) else {
            continue;
        };
        let tf = LocalTf::new(pose, off);
        for v in v0..v1 {
            let row = v as usize * w;
            for u in u0..u1 {
                let i = row + u as usize;
                let (qx, qy) = tf.apply(camera.arena_of_pixel[i]);
                let s = m.shadow_at(qx, qy);
                if s > shadow[i] {
                    shadow[i] = s;
                }
            }
        }
    }
    let k = light.shadow_strength as f32;
    let mut rgb: Vec<[f32; 3]> = bg
        .iter()
        .zip(&shadow)
        .map(|(c, &s)| {
            let f = 1.0 - k * s;
            [
                f32::from(c[0]) * f,
                f32::from(c[1]) * f,
                f32::from(c[2]) * f,
            ]
        })
        .collect();

    let mut ids = vec![0u32; n];
    overlay(scene, camera, |i, id, c, a| {
        let p = &mut rgb[i];
        for ch in 0..3 {
            p[ch] = c[ch] * a + p[ch] * (1.0 - a);
        }
        if a >= 0.5 {
            ids[i] = id + 1;
        }
    });

    // Lighting, white balance and sensor noise.
    let tint = [
        (light.tint[0] * camera.light.tint[0]) as f32,
        (light.tint[1] * camera.light.tint[1]) as f32,
        (light.tint[2] * camera.light.tint[2]) as f32,
    ];
    let sigma = (noise.sigma * camera.light.noise_scale) as f32;
    let table = normal_table();
    let factor = light_factor(cam, light);
    let mut out = vec![0u8; n * 3];
    for (i, ((o, c), &f)) in out
        .chunks_exact_mut(3)
        .zip(&rgb)
        .zip(factor.iter())
        .enumerate()
    {
        let h = mix64(noise.seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for ch in 0..3 {
            let z = table[((h >> (ch * 12)) & 0xfff) as usize];
            let v = c[ch] * f * tint[ch] + z * sigma;
            o[ch] = round_to_u8(v.clamp(0.0, 255.0));
        }
    }
    let image =
        RgbImage::from_raw(IMAGE_W, IMAGE_H, out).expect("buffer has image size; this is a bug");
    (image, ids)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Light, random_layout};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn scene() -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut s = Scene {
            background: 2,
            objects: vec![],
            light: Light::random(&mut rng),
        };
        random_layout(&mut s, &[4, 9, 13, 20, 33], &mut rng);
        s
    }

    #[test]
    fn render_is_deterministic_and_ids_match_ground_truth() {
        let s = scene();
        for cam in 0..NUM_CAMERAS {
            let (a, ids) = render(
                &s,
                cam,
                Noise {
                    seed: 9,
                    sigma: 2.0,
                },
            );
            let (b, _) = render(
                &s,
                cam,
                Noise {
                    seed: 9,
                    sigma: 2.0,
                },
            );
            assert_eq!(a, b);
            assert_eq!(ids, id_map(&s, cam));
            let masks = masks_from_ids(&s, &ids);
            assert!(
                masks.len() >= 4,
                "camera {cam} sees {} objects",
                masks.len()
            );
            let (c, _) = render(
                &s,
                cam,
                Noise {
                    seed: 10,
                    sigma: 2.0,
                },
            );
            assert_ne!(a, c);
        }
    }

    #[test]
    fn round_to_u8_is_f32_round() {
        let check = |v: f32| {
            let want = v.round() as u8;
            assert_eq!(round_to_u8(v), want, "{v:e} ({:#x})", v.to_bits());
        };
        // Every half and whole step and the floats on either side of it.
        for k in 0..=510u16 {
            let x = f32::from(k) * 0.5;
            for v in [x.next_down(), x, x.next_up()] {
                if (0.0..=255.0).contains(&v) {
                    check(v);
                }
            }
        }
        // A spread of all the floats in 0..=255, subnormals included.
        let top = 255f32.to_bits();
        for bits in (0..=top).step_by(4099) {
            check(f32::from_bits(bits));
        }
        check(f32::NAN);
    }

    #[test]
    fn occlusion_keeps_only_the_visible_part() {
        let mut s = scene();
        s.objects.truncate(1);
        let bottom = s.objects[0].id;
        let alone = masks_from_ids(&s, &id_map(&s, 0))[0].1.area();
        let mut top = s.objects[0];
        top.id = 40;
        top.x += 25.0;
        s.objects.push(top);
        let masks = masks_from_ids(&s, &id_map(&s, 0));
        let hidden = masks
            .iter()
            .find(|(id, _)| *id == bottom)
            .map_or(0, |(_, m)| m.area());
        assert!(
            hidden < alone,
            "the object below must lose its covered pixels"
        );
        if masks.len() == 2 {
            assert_eq!(masks[0].1.intersection(&masks[1].1), 0);
        }
    }
}
