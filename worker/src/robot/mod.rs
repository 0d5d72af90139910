//! The robot behind one trait ([`Robot`]): capture per camera, pick, place, the automatic
//! reset, a safe `park`, and the calibration between camera pixels and arena coordinates
//! ([`Calibration`]). Two backends: `SimRobot` (the simulated tabletop of `commonfate-sim`,
//! with the `sim` feature) and [`HttpRobot`] (the JSON-over-HTTP robot bridge of `worker/BRIDGE.md`). The policy
//! and the daemon never know which one they drive.

mod http;
#[cfg(feature = "sim")]
mod sim;

use std::collections::BTreeMap;

pub use http::{BridgeConfig, BridgeInfo, CameraInfo, HttpRobot};
#[cfg(feature = "sim")]
pub use sim::{SimRobot, rig_calibration};

pub use commonfate_proto::geometry::Homography;
pub use commonfate_proto::png::{encode_png, save_png};

/// Why a robot command failed. Any of these makes the daemon park the arm and stop.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The bridge could not be reached or the connection broke.
    #[error("robot bridge unreachable at {url}: {message}")]
    Unreachable {
        /// The URL requested.
        url: String,
        /// Transport error.
        message: String,
    },
    /// The bridge answered with an error status.
    #[error("robot bridge refused {what} (HTTP {status}): {message}")]
    Refused {
        /// The command.
        what: String,
        /// HTTP status.
        status: u16,
        /// The bridge's message (its `error.message` when it sent the JSON error shape).
        message: String,
    },
    /// The bridge answered something that is not the documented protocol.
    #[error("robot bridge protocol error in {what}: {message}")]
    Protocol {
        /// The command.
        what: String,
        /// What was wrong.
        message: String,
    },
    /// The calibration is unusable (not finite, degenerate, or the arena not in view).
    #[error("invalid calibration: {0}")]
    Calibration(String),
    /// A camera index the robot does not have.
    #[error("camera {camera} does not exist (the robot has {count})")]
    NoSuchCamera {
        /// Requested index.
        camera: usize,
        /// Number of cameras.
        count: usize,
    },
    /// A command the robot cannot carry out (e.g. a target outside the arena).
    #[error("invalid command: {0}")]
    InvalidCommand(String),
}

/// One captured image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// PNG or JPEG bytes, uploaded as they are.
    pub bytes: Vec<u8>,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

impl Frame {
    /// A frame from encoded bytes, reading the size from the image header (no decoding).
    pub fn from_encoded(bytes: Vec<u8>) -> Result<Frame, String> {
        let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
            .with_guessed_format()
            .map_err(|e| e.to_string())?;
        match reader.format() {
            Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
            Some(other) => return Err(format!("{other:?} is not PNG or JPEG")),
            None => return Err("not an image (unrecognised signature)".into()),
        }
        let (width, height) = reader.into_dimensions().map_err(|e| e.to_string())?;
        Ok(Frame {
            bytes,
            width,
            height,
        })
    }

    /// A frame holding `img` encoded as PNG ([`encode_png`]).
    pub fn from_rgb(img: &image::RgbImage) -> Frame {
        Frame {
            bytes: encode_png(img),
            width: img.width(),
            height: img.height(),
        }
    }
}

/// What a pick did, as far as the robot can tell.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PickFeedback {
    /// Whether the gripper believes it holds something (`None` if it cannot tell).
    pub holding: Option<bool>,
    /// Backend-specific facts worth recording as tags (the sim: its true outcome).
    pub tags: BTreeMap<String, String>,
}

/// Calibration of one camera: homographies between its image and the arena plane.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Arena -> image.
    pub arena_to_image: Homography,
    /// Image -> arena (the inverse).
    pub image_to_arena: Homography,
}

/// Pixel <-> arena calibration of every camera plus the arena's size.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Arena width (arena units: the sim uses arena pixels, a lab may use millimetres).
    pub arena_width: f64,
    /// Arena height.
    pub arena_height: f64,
    /// Per camera, index = camera number.
    pub cameras: Vec<CameraCalibration>,
}

impl Calibration {
    /// Builds and validates a calibration from row-major arena->image homographies.
    ///
    /// Refused: a non-positive arena, no camera, non-finite or singular matrices, an arena
    /// corner behind a camera (projective scale <= 0) or the arena centre outside an image.
    pub fn new(
        arena_width: f64,
        arena_height: f64,
        cameras: &[(u32, u32, [f64; 9])],
    ) -> Result<Calibration, RobotError> {
        let bad = |m: String| RobotError::Calibration(m);
        if !(arena_width.is_finite() && arena_height.is_finite())
            || arena_width <= 0.0
            || arena_height <= 0.0
        {
            return Err(bad(format!(
                "arena size {arena_width} x {arena_height} must be positive"
            )));
        }
        if cameras.is_empty() {
            return Err(bad("no cameras".into()));
        }
        let mut out = Vec::with_capacity(cameras.len());
        for (i, &(width, height, m)) in cameras.iter().enumerate() {
            if width == 0 || height == 0 {
                return Err(bad(format!("camera {i}: image size {width}x{height}")));
            }
            if m.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("camera {i}: homography is not finite")));
            }
            let h = Homography { m };
            let inv = h
                .inverse()
                .ok_or_else(|| bad(format!("camera {i}: homography is singular")))?;
            let corners = [
                [0.0, 0.0],
                [arena_width, 0.0],
                [arena_width, arena_height],
                [0.0, arena_height],
            ];
            for c in corners {
                let w = m[6] * c[0] + m[7] * c[1] + m[8];
                if w <= 0.0 || !w.is_finite() {
                    return Err(bad(format!(
                        "camera {i}: arena corner {c:?} maps behind the camera"
                    )));
                }
            }
            let centre = h.apply([arena_width / 2.0, arena_height / 2.0]);
            if !(0.0..f64::from(width)).contains(&centre[0])
                || !(0.0..f64::from(height)).contains(&centre[1])
            {
                return Err(bad(format!(
                    "camera {i}: the arena centre maps to pixel {centre:?}, outside the {width}x{height} image"
                )));
            }
            let back = inv.apply(centre);
            let err = (back[0] - arena_width / 2.0).hypot(back[1] - arena_height / 2.0);
            if err.is_nan() || err >= 1e-3 * arena_width.max(arena_height) {
                return Err(bad(format!("camera {i}: homography is ill-conditioned")));
            }
            out.push(CameraCalibration {
                width,
                height,
                arena_to_image: h,
                image_to_arena: inv,
            });
        }
        Ok(Calibration {
            arena_width,
            arena_height,
            cameras: out,
        })
    }

    /// Number of cameras.
    pub fn num_cameras(&self) -> usize {
        self.cameras.len()
    }

    fn camera(&self, cam: usize) -> Result<&CameraCalibration, RobotError> {
        self.cameras.get(cam).ok_or(RobotError::NoSuchCamera {
            camera: cam,
            count: self.cameras.len(),
        })
    }

    /// Maps pixel `p` of camera `cam` onto the arena plane.
    pub fn pixel_to_arena(&self, cam: usize, p: [f64; 2]) -> Result<[f64; 2], RobotError> {
        Ok(self.camera(cam)?.image_to_arena.apply(p))
    }

    /// Maps arena point `p` into camera `cam`'s image.
    pub fn arena_to_pixel(&self, cam: usize, p: [f64; 2]) -> Result<[f64; 2], RobotError> {
        Ok(self.camera(cam)?.arena_to_image.apply(p))
    }

    /// The arena direction of an image direction `angle` (radians from +x, y down) at
    /// pixel `p` of camera `cam`: a homography bends angles, so map a short segment.
    pub fn angle_to_arena(&self, cam: usize, p: [f64; 2], angle: f64) -> Result<f64, RobotError> {
        let step = 8.0;
        let q = [p[0] + step * angle.cos(), p[1] + step * angle.sin()];
        let a = self.pixel_to_arena(cam, p)?;
        let b = self.pixel_to_arena(cam, q)?;
        Ok((b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// Whether arena point `p` lies on the arena.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        (0.0..=self.arena_width).contains(&p[0]) && (0.0..=self.arena_height).contains(&p[1])
    }

    /// `p` moved onto the arena, at least `margin` inside its border (where possible).
    pub fn clamp(&self, p: [f64; 2], margin: f64) -> [f64; 2] {
        let m = margin
            .min(self.arena_width / 2.0)
            .min(self.arena_height / 2.0)
            .max(0.0);
        [
            p[0].clamp(m, self.arena_width - m),
            p[1].clamp(m, self.arena_height - m),
        ]
    }
}

/// A robot arm with cameras over a planar arena. Coordinates of `pick`/`place` are arena
/// coordinates; angles are arena radians. Implementations must fall into a safe state in
/// [`Robot::park`] and report every failure as a [`RobotError`] instead of panicking.
pub trait Robot {
    /// A stable id of this robot (used in idempotency keys and `robot_id`).
    fn id(&self) -> &str;
    /// The pixel <-> arena calibration (validated at construction).
    fn calibration(&self) -> &Calibration;
    /// Captures camera `cam`.
    fn capture(&mut self, cam: usize) -> Result<Frame, RobotError>;
    /// Moves over arena point `xy`, opens, descends, closes the jaws along `angle`
    /// (arena radians) and lifts.
    fn pick(&mut self, xy: [f64; 2], angle: f64) -> Result<PickFeedback, RobotError>;
    /// Moves over `xy`, lowers and opens the gripper (drops what it holds).
    fn place(&mut self, xy: [f64; 2]) -> Result<(), RobotError>;
    /// The paper's automatic reset (sweeps from the arena border to the centre).
    fn reset(&mut self) -> Result<(), RobotError>;
    /// Called before each interaction's first capture: backend housekeeping that is due
    /// (the sim: background changes). Returns scene tags for the interaction's metadata.
    fn prepare(&mut self) -> Result<BTreeMap<String, String>, RobotError>;
    /// Stops motion and moves to a safe pose with the gripper open. Called on every error
    /// and at shutdown; must be safe to call repeatedly.
    fn park(&mut self) -> Result<(), RobotError>;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity() -> [f64; 9] {
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    }

    #[test]
    fn frames_are_lossless_png() {
        let img = image::RgbImage::from_fn(37, 23, |x, y| {
            image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x ^ y) * 5) as u8])
        });
        let f = Frame::from_rgb(&img);
        assert_eq!((f.width, f.height), (37, 23));
        let back = image::load_from_memory_with_format(&f.bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(back, img);
        let read = Frame::from_encoded(f.bytes.clone()).unwrap();
        assert_eq!((read.width, read.height), (37, 23));
    }

    #[test]
    fn calibration_validates() {
        let c = Calibration::new(430.0, 350.0, &[(430, 350, identity())]).unwrap();
        assert_eq!(c.pixel_to_arena(0, [3.0, 4.0]).unwrap(), [3.0, 4.0]);
        assert!(c.pixel_to_arena(1, [3.0, 4.0]).is_err());
        let rotated = [0.0, -1.0, 350.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let c = Calibration::new(430.0, 350.0, &[(350, 430, rotated)]).unwrap();
        // Image +y is arena +x after a 90-degree rotation.
        let a = c
            .angle_to_arena(0, [100.0, 100.0], std::f64::consts::FRAC_PI_2)
            .unwrap();
        assert!(a.abs() < 1e-9, "{a}");
        for bad in [
            Calibration::new(0.0, 350.0, &[(430, 350, identity())]),
            Calibration::new(430.0, 350.0, &[]),
            Calibration::new(430.0, 350.0, &[(430, 350, [0.0; 9])]),
            Calibration::new(430.0, 350.0, &[(430, 350, [f64::NAN; 9])]),
            // Arena centre far outside the image.
            Calibration::new(
                430.0,
                350.0,
                &[(430, 350, [1.0, 0.0, 5000.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])],
            ),
            // Behind the camera.
            Calibration::new(
                430.0,
                350.0,
                &[(430, 350, [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0])],
            ),
        ] {
            assert!(matches!(bad, Err(RobotError::Calibration(_))), "{bad:?}");
        }
    }

    #[test]
    fn clamp_keeps_a_margin() {
        let c = Calibration::new(100.0, 50.0, &[(100, 50, identity())]).unwrap();
        assert_eq!(c.clamp([-5.0, 80.0], 10.0), [10.0, 40.0]);
        assert!(c.contains([0.0, 50.0]) && !c.contains([-0.1, 1.0]));
    }

    #[test]
    fn frame_reads_png_size_without_decoding_and_rejects_garbage() {
        let f = Frame::from_rgb(&image::RgbImage::new(7, 5));
        let g = Frame::from_encoded(f.bytes.clone()).unwrap();
        assert_eq!((g.width, g.height), (7, 5));
        assert!(Frame::from_encoded(b"not an image".to_vec()).is_err());
    }
}
