//! [`HttpRobot`]: the [`Robot`] trait over the JSON-over-HTTP robot bridge a lab runs on
//! its arm controller (protocol version 1, documented in `worker/BRIDGE.md`):
//!
//! | request | body | answer |
//! |---|---|---|
//! | `GET /v1/info` | | [`BridgeInfo`] (robot id, arena size, per camera size + homography) |
//! | `GET /v1/cameras/{c}/image` | | PNG or JPEG bytes |
//! | `POST /v1/pick` | `{"x","y","angle_rad"}` | `{"holding": bool}` (optional field) |
//! | `POST /v1/place` | `{"x","y"}` | `{}` |
//! | `POST /v1/reset` | `{}` | `{}` |
//! | `POST /v1/park` | `{}` | `{}` |
//!
//! Any non-2xx answer is an error (preferably `{"error":{"code","message"}}`), which makes
//! the daemon park the arm and stop.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{Calibration, Frame, PickFeedback, Robot, RobotError};

/// The protocol version this worker speaks.
pub const BRIDGE_PROTOCOL: u32 = 1;

/// Largest image a bridge may send (bytes).
const MAX_IMAGE_BYTES: u64 = 64 << 20;

/// Connection settings of the bridge.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// Base URL, e.g. `http://10.0.0.5:8700`.
    pub url: String,
    /// Longest a motion command (pick, place, reset, park) may take.
    pub motion_timeout: Duration,
    /// Longest an image capture or the info request may take.
    pub capture_timeout: Duration,
}

impl BridgeConfig {
    /// Defaults for `url`: 120 s per motion, 15 s per capture.
    pub fn new(url: impl Into<String>) -> BridgeConfig {
        BridgeConfig {
            url: url.into(),
            motion_timeout: Duration::from_secs(120),
            capture_timeout: Duration::from_secs(15),
        }
    }
}

/// `GET /v1/info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeInfo {
    /// Must be 1.
    pub protocol: u32,
    /// Stable robot id (letters, digits, `-`, `_`, `.`; at most 64 bytes).
    pub robot_id: String,
    /// Arena width in the bridge's arena units (the units of pick/place coordinates).
    pub arena_width: f64,
    /// Arena height.
    pub arena_height: f64,
    /// Cameras, index = camera number; camera 0 is the one the policy segments.
    pub cameras: Vec<CameraInfo>,
    /// Scene tags recorded with every interaction (e.g. `background`).
    #[serde(default)]
    pub tags: BTreeMap<String, String>,
}

/// One camera in [`BridgeInfo`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Row-major 3x3 homography from arena coordinates to image pixels.
    pub arena_to_image: [f64; 9],
}

#[derive(Debug, Deserialize)]
struct PickAnswer {
    #[serde(default)]
    holding: Option<bool>,
}

#[derive(Debug, Serialize)]
struct PickCommand {
    x: f64,
    y: f64,
    angle_rad: f64,
}

#[derive(Debug, Serialize)]
struct PlaceCommand {
    x: f64,
    y: f64,
}

/// The robot behind an HTTP bridge.
#[derive(Debug)]
pub struct HttpRobot {
    config: BridgeConfig,
    motion: ureq::Agent,
    capture: ureq::Agent,
    info: BridgeInfo,
    calibration: Calibration,
}

fn agent(timeout: Duration) -> ureq::Agent {
    ureq::Agent::config_builder()
        .timeout_global(Some(timeout))
        .http_status_as_error(false)
        .build()
        .into()
}

fn valid_robot_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

impl HttpRobot {
    /// Connects: fetches `/v1/info`, checks the protocol version and the robot id, and
    /// validates the calibration. Fails (without moving anything) when the bridge is
    /// unreachable or its calibration is invalid.
    pub fn connect(config: BridgeConfig) -> Result<HttpRobot, RobotError> {
        let mut config = config;
        config.url = config.url.trim_end_matches('/').to_string();
        let motion = agent(config.motion_timeout);
        let capture = agent(config.capture_timeout);
        let url = format!("{}/v1/info", config.url);
        let resp = capture.get(&url).call().map_err(|e| unreachable(&url, e))?;
        let body = read_ok("info", resp, 1 << 20)?;
        let info: BridgeInfo = serde_json::from_slice(&body).map_err(|e| RobotError::Protocol {
            what: "info".into(),
            message: e.to_string(),
        })?;
        if info.protocol != BRIDGE_PROTOCOL {
            return Err(RobotError::Protocol {
                what: "info".into(),
                message: format!(
                    "bridge speaks protocol {}, this worker {BRIDGE_PROTOCOL}",
                    info.protocol
                ),
            });
        }
        if !valid_robot_id(&info.robot_id) {
            return Err(RobotError::Protocol {
                what: "info".into(),
                message: format!("invalid robot_id {:?}", info.robot_id),
            });
        }
        let cams: Vec<(u32, u32, [f64; 9])> = info
            .cameras
            .iter()
            .map(|c| (c.width, c.height, c.arena_to_image))
            .collect();
        let calibration = Calibration::new(info.arena_width, info.arena_height, &cams)?;
        Ok(HttpRobot {
            config,
            motion,
            capture,
            info,
            calibration,
        })
    }

    /// What the bridge reported at connection.
    pub fn info(&self) -> &BridgeInfo {
        &self.info
    }

    fn command(&self, what: &str, body: serde_json::Value) -> Result<Vec<u8>, RobotError> {
        let url = format!("{}/v1/{what}", self.config.url);
        let resp = self
            .motion
            .post(&url)
            .header("Content-Type", "application/json")
            .send(body.to_string().as_bytes())
            .map_err(|e| unreachable(&url, e))?;
        read_ok(what, resp, 1 << 20)
    }
}

fn unreachable(url: &str, e: ureq::Error) -> RobotError {
    RobotError::Unreachable {
        url: url.to_string(),
        message: e.to_string(),
    }
}

/// The body of a 2xx answer, or the bridge's error.
fn read_ok(
    what: &str,
    resp: ureq::http::Response<ureq::Body>,
    limit: u64,
) -> Result<Vec<u8>, RobotError> {
    let status = resp.status().as_u16();
    let body = resp
        .into_body()
        .with_config()
        .limit(limit)
        .read_to_vec()
        .map_err(|e| RobotError::Protocol {
            what: what.into(),
            message: format!("reading the answer: {e}"),
        })?;
    if (200..300).contains(&status) {
        return Ok(body);
    }
    let message = serde_json::from_slice::<commonfate_proto::wire::ApiError>(&body)
        .map(|e| e.to_string())
        .unwrap_or_else(|_| String::from_utf8_lossy(&body).chars().take(300).collect());
    Err(RobotError::Refused {
        what: what.into(),
        status,
        message,
    })
}

impl Robot for HttpRobot {
    fn id(&self) -> &str {
        &self.info.robot_id
    }

    fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    fn capture(&mut self, cam: usize) -> Result<Frame, RobotError> {
        let n = self.calibration.num_cameras();
        if cam >= n {
            return Err(RobotError::NoSuchCamera {
                camera: cam,
                count: n,
            });
        }
        let url = format!("{}/v1/cameras/{cam}/image", self.config.url);
        let resp = self
            .capture
            .get(&url)
            .call()
            .map_err(|e| unreachable(&url, e))?;
        let what = format!("capture of camera {cam}");
        let bytes = read_ok(&what, resp, MAX_IMAGE_BYTES)?;
        let frame = Frame::from_encoded(bytes).map_err(|message| RobotError::Protocol {
            what: what.clone(),
            message,
        })?;
        let c = &self.calibration.cameras[cam];
        if (frame.width, frame.height) != (c.width, c.height) {
            return Err(RobotError::Protocol {
                what,
                message: format!(
                    "image is {}x{} but the calibration says {}x{}",
                    frame.width, frame.height, c.width, c.height
                ),
            });
        }
        Ok(frame)
    }

    fn pick(&mut self, xy: [f64; 2], angle: f64) -> Result<PickFeedback, RobotError> {
        if !self.calibration.contains(xy) || !angle.is_finite() {
            return Err(RobotError::InvalidCommand(format!(
                "pick at {xy:?} angle {angle} is outside the arena"
            )));
        }
        let cmd = PickCommand {
            x: xy[0],
            y: xy[1],
            angle_rad: angle,
        };
        let body = self.command("pick", serde_json::to_value(cmd).expect("plain struct"))?;
        let answer: PickAnswer = if body.iter().all(u8::is_ascii_whitespace) {
            PickAnswer { holding: None }
        } else {
            serde_json::from_slice(&body).map_err(|e| RobotError::Protocol {
                what: "pick".into(),
                message: e.to_string(),
            })?
        };
        Ok(PickFeedback {
            holding: answer.holding,
            tags: BTreeMap::new(),
        })
    }

    fn place(&mut self, xy: [f64; 2]) -> Result<(), RobotError> {
        if !self.calibration.contains(xy) {
            return Err(RobotError::InvalidCommand(format!(
                "place at {xy:?} is outside the arena"
            )));
        }
        let cmd = PlaceCommand { x: xy[0], y: xy[1] };
        self.command("place", serde_json::to_value(cmd).expect("plain struct"))?;
        Ok(())
    }

    fn reset(&mut self) -> Result<(), RobotError> {
        self.command("reset", serde_json::json!({}))?;
        Ok(())
    }

    fn prepare(&mut self) -> Result<BTreeMap<String, String>, RobotError> {
        Ok(self.info.tags.clone())
    }

    fn park(&mut self) -> Result<(), RobotError> {
        self.command("park", serde_json::json!({}))?;
        Ok(())
    }
}
