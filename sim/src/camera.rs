//! The fixed four-camera rig: planar homographies between the arena plane and each
//! image, per-camera lighting (gain, gradient, vignette, tint) and sensor-noise level.
//!
//! Camera 0 looks almost straight down (near-identity homography); cameras 1-3 are
//! oblique views from three sides. The rig is fixed like a real installation, so
//! datasets made with different seeds share the same geometry.

use std::sync::OnceLock;

/// Arena width in arena pixels (the paper's images are 350x430, h x w).
pub const ARENA_W: u32 = 430;
/// Arena height in arena pixels.
pub const ARENA_H: u32 = 350;
/// Image width of every camera.
pub const IMAGE_W: u32 = 430;
/// Image height of every camera.
pub const IMAGE_H: u32 = 350;
/// Number of cameras in the rig.
pub const NUM_CAMERAS: usize = 4;

pub use commonfate_proto::geometry::Homography;

/// Per-camera lighting and sensor characteristics.
#[derive(Clone, Copy, Debug)]
pub struct CameraLight {
    /// Overall exposure gain.
    pub gain: f64,
    /// Linear brightness gradient across the image (fraction per image width/height).
    pub gradient: [f64; 2],
    /// Radial fall-off strength at the image corners.
    pub vignette: f64,
    /// RGB white-balance multipliers.
    pub tint: [f64; 3],
    /// Multiplier of the world's sensor-noise sigma.
    pub noise_scale: f64,
}

/// One camera of the rig.
#[derive(Debug)]
pub struct Camera {
    /// Index in the rig.
    pub index: usize,
    /// Arena plane -> image.
    pub arena_to_image: Homography,
    /// Image -> arena plane.
    pub image_to_arena: Homography,
    /// Lighting and noise characteristics.
    pub light: CameraLight,
    /// Arena coordinates of every image pixel centre (row-major), cached because every
    /// frame needs them.
    pub(crate) arena_of_pixel: Vec<[f32; 2]>,
    /// Camera-only brightness factor per pixel (gain, gradient, vignette).
    pub(crate) base_gain: Vec<f32>,
}

impl Camera {
    fn new(index: usize, dst: [[f64; 2]; 4], light: CameraLight) -> Camera {
        let (w, h) = (f64::from(ARENA_W), f64::from(ARENA_H));
        let src = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]];
        let arena_to_image = Homography::from_points(src, dst)
            .expect("rig corner points are not degenerate; this is a bug");
        let image_to_arena = arena_to_image
            .inverse()
            .expect("rig homography is invertible; this is a bug");
        let n = (IMAGE_W * IMAGE_H) as usize;
        let mut arena_of_pixel = Vec::with_capacity(n);
        let mut base_gain = Vec::with_capacity(n);
        let (iw, ih) = (f64::from(IMAGE_W), f64::from(IMAGE_H));
        for v in 0..IMAGE_H {
            for u in 0..IMAGE_W {
                let (x, y) = (f64::from(u) + 0.5, f64::from(v) + 0.5);
                let p = image_to_arena.apply([x, y]);
                arena_of_pixel.push([p[0] as f32, p[1] as f32]);
                let (nx, ny) = (x / iw - 0.5, y / ih - 0.5);
                let g = light.gain
                    * (1.0 + light.gradient[0] * nx + light.gradient[1] * ny)
                    * (1.0 - light.vignette * (nx * nx + ny * ny) * 2.0);
                base_gain.push(g as f32);
            }
        }
        Camera {
            index,
            arena_to_image,
            image_to_arena,
            light,
            arena_of_pixel,
            base_gain,
        }
    }

    /// Maps an arena point into this camera's image.
    pub fn arena_to_camera(&self, p: [f64; 2]) -> [f64; 2] {
        self.arena_to_image.apply(p)
    }

    /// Maps an image point of this camera onto the arena plane.
    pub fn camera_to_arena(&self, p: [f64; 2]) -> [f64; 2] {
        self.image_to_arena.apply(p)
    }

    /// Image-space bounding box `[u0, v0, u1, v1)` (clipped, in pixels) of an arena-space
    /// axis-aligned box, or `None` when it falls outside the image.
    pub(crate) fn image_bbox(&self, b: [f64; 4]) -> Option<[u32; 4]> {
        let corners = [[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]];
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for c in corners {
            let q = self.arena_to_image.apply(c);
            for k in 0..2 {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        let u0 = lo[0].floor().max(0.0);
        let v0 = lo[1].floor().max(0.0);
        let u1 = (hi[0].ceil() + 1.0).min(f64::from(IMAGE_W));
        let v1 = (hi[1].ceil() + 1.0).min(f64::from(IMAGE_H));
        (u1 > u0 && v1 > v0).then_some([u0 as u32, v0 as u32, u1 as u32, v1 as u32])
    }
}

/// The rig, built once.
pub fn rig() -> &'static [Camera; NUM_CAMERAS] {
    static RIG: OnceLock<[Camera; NUM_CAMERAS]> = OnceLock::new();
    RIG.get_or_init(|| {
        [
            // Near top-down: slightly rotated and scaled so the arena frame shows.
            Camera::new(
                0,
                [[13.0, 9.0], [421.0, 14.0], [417.0, 342.0], [8.0, 337.0]],
                CameraLight {
                    gain: 1.0,
                    gradient: [0.07, -0.05],
                    vignette: 0.10,
                    tint: [1.0, 0.99, 0.96],
                    noise_scale: 1.0,
                },
            ),
            // Oblique from the arena's lower edge (y = 350 is near the camera).
            Camera::new(
                1,
                [[78.0, 52.0], [350.0, 44.0], [426.0, 334.0], [2.0, 342.0]],
                CameraLight {
                    gain: 0.92,
                    gradient: [-0.14, 0.10],
                    vignette: 0.16,
                    tint: [1.05, 1.0, 0.90],
                    noise_scale: 1.2,
                },
            ),
            // Oblique from the arena's right edge, image rotated by 90 degrees.
            Camera::new(
                2,
                [[318.0, 38.0], [404.0, 332.0], [28.0, 328.0], [112.0, 44.0]],
                CameraLight {
                    gain: 1.06,
                    gradient: [0.10, 0.14],
                    vignette: 0.12,
                    tint: [0.93, 0.98, 1.07],
                    noise_scale: 1.0,
                },
            ),
            // Oblique from the arena's upper edge, seen upside down and a little skewed.
            Camera::new(
                3,
                [[398.0, 322.0], [22.0, 336.0], [118.0, 58.0], [334.0, 34.0]],
                CameraLight {
                    gain: 0.87,
                    gradient: [0.05, -0.16],
                    vignette: 0.2,
                    tint: [1.0, 1.03, 0.96],
                    noise_scale: 1.4,
                },
            ),
        ]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn homography_maps_corners_and_inverts() {
        for cam in rig() {
            let p = [123.0, 77.0];
            let q = cam.arena_to_camera(p);
            let r = cam.camera_to_arena(q);
            assert!((r[0] - p[0]).abs() < 1e-6 && (r[1] - p[1]).abs() < 1e-6);
            let i = cam.arena_to_camera([0.0, 0.0]);
            assert!(i[0] >= 0.0 && i[0] < f64::from(IMAGE_W));
        }
        // Camera 0 is near identity.
        let c = rig()[0].arena_to_camera([215.0, 175.0]);
        assert!((c[0] - 215.0).abs() < 10.0 && (c[1] - 175.0).abs() < 10.0);
    }
}
