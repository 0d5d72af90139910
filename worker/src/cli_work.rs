//! `commonfate work` / `commonfate-worker`: the command line of the worker daemon. Every
//! flag also reads a `COMMONFATE_*` environment variable (the token should come from the
//! environment, not the command line, so it stays out of `ps`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, ValueEnum};
use commonfate_proto::wire::SegmentQuery;

use crate::client::{Client, ClientConfig};
use crate::daemon::{Daemon, DaemonConfig, StepOutcome};
use crate::grasp::{GraspMode, Gripper};
use crate::policy::PolicyConfig;
#[cfg(feature = "sim")]
use crate::robot::SimRobot;
use crate::robot::{BridgeConfig, HttpRobot, Robot};
use crate::spool::Spool;
#[cfg(feature = "sim")]
use commonfate_sim::WorldConfig;

/// Which robot backend drives the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RobotKind {
    /// The simulated tabletop (`commonfate-sim`; needs a build with the `sim` feature, as
    /// the `commonfate` binary has).
    Sim,
    /// A real arm behind the JSON-over-HTTP robot bridge (worker/BRIDGE.md).
    Http,
}

/// Where the jaws go on a chosen hypothesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GraspKind {
    /// The paper's: at the mask's centroid, the jaws closing across its major axis.
    Centroid,
    /// Searched around the centroid for the jaws to come down on the fewest hypothesis
    /// masks (needs the gripper's size: --gripper-opening, --finger-width, --jaw-thickness).
    Planned,
}

impl GraspKind {
    /// Its command-line name (`centroid`, `planned`), as reports record it.
    pub fn name(self) -> &'static str {
        match self {
            GraspKind::Centroid => "centroid",
            GraspKind::Planned => "planned",
        }
    }
}

/// Why `--robot sim` is refused by a worker built without the `sim` feature.
#[cfg(not(feature = "sim"))]
const NO_SIMULATOR: &str = "this worker was built without the simulator: use --robot http \
    --bridge URL, or build it with `--features sim` (the `commonfate work` command has it)";

/// The default `--robot`: the simulator where it is built in, else the bridge.
const DEFAULT_ROBOT: &str = if cfg!(feature = "sim") { "sim" } else { "http" };

/// Run a robot worker: segment, pick, place, spool, upload.
#[derive(Debug, Clone, Args)]
pub struct WorkArgs {
    /// Server base URL.
    #[arg(
        long,
        env = "COMMONFATE_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// Worker bearer token (prefer the environment variable).
    #[arg(long, env = "COMMONFATE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Robot backend.
    #[arg(long, env = "COMMONFATE_ROBOT", value_enum, default_value = DEFAULT_ROBOT)]
    pub robot: RobotKind,
    /// Robot bridge base URL (with `--robot http`).
    #[arg(long, env = "COMMONFATE_BRIDGE")]
    pub bridge: Option<String>,
    /// Seed of the policy (and of the simulated world with `--robot sim`).
    #[arg(long, env = "COMMONFATE_SEED", default_value_t = 0)]
    pub seed: u64,
    /// Interactions to perform, then drain the spool and exit (default: until stopped).
    #[arg(long, env = "COMMONFATE_INTERACTIONS")]
    pub interactions: Option<u64>,
    /// Cameras captured per image (default: all the robot has; the sim has 4).
    #[arg(long, env = "COMMONFATE_CAMERAS")]
    pub cameras: Option<usize>,
    /// Spool directory (interactions wait here until the server acknowledges them).
    #[arg(long, env = "COMMONFATE_SPOOL", default_value = "commonfate-spool")]
    pub spool: PathBuf,
    /// `robot_id` sent with interactions (default: `sim-<seed>`, or the bridge's id).
    #[arg(long, env = "COMMONFATE_ROBOT_ID")]
    pub robot_id: Option<String>,
    /// Automatic reset every this many interactions (paper: 25; 0 = never).
    #[arg(long, env = "COMMONFATE_RESET_EVERY", default_value_t = 25)]
    pub reset_every: u32,
    /// Pause interacting while this many interactions wait in the spool.
    #[arg(long, env = "COMMONFATE_MAX_SPOOL", default_value_t = 500)]
    pub max_spool: usize,
    /// Hypotheses requested from `POST /segment`.
    #[arg(long, env = "COMMONFATE_MAX_HYPOTHESES", default_value_t = 10)]
    pub max_hypotheses: u32,
    /// `min_score` of `POST /segment` (default: the server's).
    #[arg(long, env = "COMMONFATE_MIN_SCORE")]
    pub min_score: Option<f64>,
    /// `windows` of `POST /segment`: windows sent through the mask head (default: the
    /// server's, 150). 40 serves a policy choosing among 10 hypotheses and is ~3× cheaper
    /// for the server.
    #[arg(long, env = "COMMONFATE_SEGMENT_WINDOWS")]
    pub segment_windows: Option<u32>,
    /// `scales` of `POST /segment`, comma separated (default: the model's). One scale near
    /// the typical object size (e.g. `1.19`) is several times cheaper for the server.
    #[arg(long, env = "COMMONFATE_SEGMENT_SCALES")]
    pub segment_scales: Option<String>,
    /// Random picks and places keep this far from the arena border (arena units).
    #[arg(long, env = "COMMONFATE_MARGIN", default_value_t = 40.0)]
    pub margin: f64,
    /// Where the jaws go on a chosen hypothesis: `centroid` (the paper's) or `planned`
    /// (near the centroid, where the jaws meet the fewest hypothesis masks).
    #[arg(long, env = "COMMONFATE_GRASP", value_enum, default_value_t = GraspKind::Centroid)]
    pub grasp: GraspKind,
    /// With `--grasp planned`: the open jaws' inner distance (arena units; default: the
    /// simulated gripper's 84).
    #[arg(long, env = "COMMONFATE_GRIPPER_OPENING", default_value_t = 84.0)]
    pub gripper_opening: f64,
    /// With `--grasp planned`: a jaw's width across the closing direction (arena units).
    #[arg(long, env = "COMMONFATE_FINGER_WIDTH", default_value_t = 14.0)]
    pub finger_width: f64,
    /// With `--grasp planned`: a jaw's thickness along the closing direction (arena units).
    #[arg(long, env = "COMMONFATE_JAW_THICKNESS", default_value_t = 6.0)]
    pub jaw_thickness: f64,
    /// With `--grasp planned`: the largest share of the opening an object may span.
    #[arg(long, env = "COMMONFATE_GRASP_FILL", default_value_t = 0.85)]
    pub grasp_fill: f64,
    /// Sim world configuration (JSON `WorldConfig`; default: the paper's setup).
    #[arg(long, env = "COMMONFATE_WORLD_CONFIG")]
    pub world_config: Option<PathBuf>,
    /// How long the start-up check waits for an unreachable server, seconds.
    #[arg(long, env = "COMMONFATE_CONNECT_PATIENCE", default_value_t = 30.0)]
    pub connect_patience: f64,
    /// Per-request timeout to the server, seconds.
    #[arg(long, env = "COMMONFATE_HTTP_TIMEOUT", default_value_t = 60.0)]
    pub http_timeout: f64,
    /// Largest upload retry delay, seconds.
    #[arg(long, env = "COMMONFATE_BACKOFF_MAX", default_value_t = 30.0)]
    pub backoff_max: f64,
    /// Longest a motion command to the bridge may take, seconds.
    #[arg(long, env = "COMMONFATE_MOTION_TIMEOUT", default_value_t = 120.0)]
    pub motion_timeout: f64,
    /// No progress bar (log lines only).
    #[arg(long, env = "COMMONFATE_QUIET")]
    pub quiet: bool,
}

fn secs(name: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v).with_context(|| format!("--{name} must be >= 0 seconds"))
}

/// Logs to stderr with `RUST_LOG` (default `info`); for the thin binary (the umbrella
/// binary installs its own subscriber).
pub fn init_tracing() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .try_init();
}

/// Runs the worker until its interactions are done and uploaded, or SIGINT/SIGTERM.
pub fn run(args: WorkArgs) -> anyhow::Result<()> {
    #[cfg(not(feature = "sim"))]
    if args.robot == RobotKind::Sim {
        anyhow::bail!(NO_SIMULATOR);
    }
    let spool = Spool::open(&args.spool)
        .with_context(|| format!("opening the spool {}", args.spool.display()))?;
    let waiting = spool.len()?;
    if waiting > 0 {
        eprintln!(
            "spool {}: {waiting} interactions from an earlier run are uploaded first",
            args.spool.display()
        );
    }
    let segment = SegmentQuery {
        max: args.max_hypotheses,
        min_score: args.min_score,
        nms_iou: None,
        embed: false,
        windows: args.segment_windows,
        scales: args.segment_scales.clone(),
        stability_weight: None,
    };
    segment
        .validate()
        .map_err(|e| anyhow::anyhow!("invalid segment query: {e}"))?;
    let client = Client::new(ClientConfig {
        url: args.server.clone(),
        token: args.token.clone().filter(|t| !t.is_empty()),
        timeout: secs("http-timeout", args.http_timeout)?,
        segment,
    });
    let grasp = match args.grasp {
        GraspKind::Centroid => GraspMode::Centroid,
        GraspKind::Planned => {
            let g = Gripper {
                opening: args.gripper_opening,
                finger_width: args.finger_width,
                jaw_thickness: args.jaw_thickness,
                fill: args.grasp_fill,
            };
            g.validate()
                .map_err(|e| anyhow::anyhow!("--grasp planned: {e}"))?;
            GraspMode::Planned(g)
        }
    };
    let config = DaemonConfig {
        interactions: args.interactions,
        cameras: args.cameras,
        reset_every: args.reset_every,
        max_spool: args.max_spool.max(1),
        backoff_max: secs("backoff-max", args.backoff_max)?,
        policy: PolicyConfig {
            primary_camera: 0,
            margin: args.margin,
            grasp,
        },
        seed: args.seed,
        robot_id: args.robot_id.clone(),
        ..DaemonConfig::default()
    };
    match args.robot {
        #[cfg(not(feature = "sim"))]
        RobotKind::Sim => anyhow::bail!(NO_SIMULATOR),
        #[cfg(feature = "sim")]
        RobotKind::Sim => {
            let world = match &args.world_config {
                Some(p) => {
                    let text = std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?;
                    serde_json::from_str::<WorldConfig>(&text)
                        .with_context(|| format!("parsing {}", p.display()))?
                }
                None => WorldConfig::default(),
            };
            let id = args
                .robot_id
                .clone()
                .unwrap_or_else(|| format!("sim-{}", args.seed));
            let robot = SimRobot::new(id, world, args.seed, args.cameras.unwrap_or(4))
                .context("starting the simulated robot")?;
            drive(robot, client, spool, config, &args)
        }
        RobotKind::Http => {
            let url = args
                .bridge
                .clone()
                .context("--robot http needs --bridge URL (or COMMONFATE_BRIDGE)")?;
            let mut bc = BridgeConfig::new(url.clone());
            bc.motion_timeout = secs("motion-timeout", args.motion_timeout)?;
            let robot = HttpRobot::connect(bc)
                .with_context(|| format!("connecting to the robot bridge at {url}"))?;
            eprintln!(
                "robot bridge {url}: robot {:?}, {} cameras, arena {} x {}",
                robot.info().robot_id,
                robot.info().cameras.len(),
                robot.info().arena_width,
                robot.info().arena_height
            );
            drive(robot, client, spool, config, &args)
        }
    }
}

fn drive<R: Robot>(
    robot: R,
    client: Client,
    spool: Spool,
    config: DaemonConfig,
    args: &WorkArgs,
) -> anyhow::Result<()> {
    let mut daemon = Daemon::new(robot, client, spool, config)?;
    daemon
        .preflight(secs("connect-patience", args.connect_patience)?)
        .with_context(|| format!("checking the server at {}", args.server))?;
    let stop = daemon.stop_handle();
    ctrlc::set_handler(move || {
        if stop.swap(true, std::sync::atomic::Ordering::SeqCst) {
            eprintln!("second signal: exiting now (the spool keeps what was not uploaded)");
            std::process::exit(130);
        }
        eprintln!("stopping: finishing the current interaction, then parking the arm");
    })
    .context("installing the SIGINT/SIGTERM handler")?;

    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        match args.interactions {
            Some(n) => indicatif::ProgressBar::new(n),
            None => indicatif::ProgressBar::new_spinner(),
        }
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {pos}/{len} interactions {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let result = daemon.run(
        Duration::from_millis(200),
        Duration::from_secs(10),
        |o, s| {
            bar.set_position(s.interactions);
            let per_min = s.interactions as f64 / started.elapsed().as_secs_f64().max(1e-9) * 60.0;
            bar.set_message(format!(
                "| uploaded {} (+{} dup) | retries {} | rejected {} | explored {} | {per_min:.1}/min",
                s.created, s.duplicates, s.retries, s.rejected, s.explored
            ));
            match o {
                StepOutcome::Rejected { key, reason } => {
                    bar.println(format!("REJECTED {key}: {reason} (moved to rejected/)"));
                }
                StepOutcome::RetryScheduled { wait, error, .. } if args.quiet => {
                    eprintln!("upload failed ({error}); retrying in {wait:?}");
                }
                StepOutcome::Interacted { key, reset: true, .. } => {
                    bar.println(format!("automatic reset before {key}"));
                }
                _ => {}
            }
        },
    );
    bar.finish();
    let stats = result.context("the worker stopped")?;
    let left = daemon.spool().len()?;
    let minutes = started.elapsed().as_secs_f64() / 60.0;
    eprintln!(
        "done: {} interactions ({} exploratory, {} resets) in {:.1} min ({:.1}/min); uploaded {} new + {} duplicate, {} rejected, {} retries; {left} left in the spool",
        stats.interactions,
        stats.explored,
        stats.resets,
        minutes,
        stats.interactions as f64 / minutes.max(1e-9),
        stats.created,
        stats.duplicates,
        stats.rejected,
        stats.retries
    );
    Ok(())
}
