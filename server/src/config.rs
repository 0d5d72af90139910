//! Server configuration: one clap flag per setting, each also read from a `COMMONFATE_*`
//! environment variable (all listed in `deploy/env.sample`).
//!
//! Tokens are [`Secret`]s: their `Debug` prints `***`, so logging the config never leaks them.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;

use crate::label::LabelConfig;

/// Default of [`ServerConfig::max_segment_pixels`]: ~1 s of one `POST /segment` on 2 cores
/// (fast preset), a 640×480 image at its 7 scales and a 1280×720 one at 4 of them.
pub const DEFAULT_MAX_SEGMENT_PIXELS: u64 = 6_000_000;

/// A string that never appears in logs or `Debug` output.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps a secret value.
    pub fn new(s: impl Into<String>) -> Self {
        Secret(s.into())
    }

    /// The secret value (only for comparison).
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("\"***\"")
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Secret(s.to_string()))
    }
}

/// Everything `commonfate serve` / `commonfate-server` can be told.
#[derive(Debug, Clone, Args)]
pub struct ServerConfig {
    /// Data directory: holds `commonfate.sqlite` (unless `--database-url` names another
    /// database), the `blobs/` store and `models/` (created if missing).
    #[arg(long, env = "COMMONFATE_DATA", default_value = "data")]
    pub data: PathBuf,

    /// Database of the rows: `postgres://user:password@host:5432/db` for PostgreSQL (which
    /// several servers can share), or `sqlite:///path/file.sqlite`. Unset: the embedded
    /// SQLite file `DATA/commonfate.sqlite`. Migrations are applied at start-up.
    #[arg(long, env = "COMMONFATE_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<Secret>,

    /// Where the images and masks go: `s3://bucket/prefix`, an S3-compatible bucket
    /// (endpoint, region and credentials from `AWS_ENDPOINT`, `AWS_DEFAULT_REGION`,
    /// `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`; `AWS_ALLOW_HTTP=true` for plain HTTP).
    /// Unset: the directory `DATA/blobs`. Checked with a write and a read at start-up.
    #[arg(long, env = "COMMONFATE_BLOBS")]
    pub blobs: Option<String>,

    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "COMMONFATE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,

    /// Largest accepted request body in bytes (413 above).
    #[arg(long, env = "COMMONFATE_MAX_BODY_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Largest accepted image in pixels (width × height), checked before decoding (422 above).
    #[arg(long, env = "COMMONFATE_MAX_IMAGE_PIXELS", default_value_t = 4096 * 4096)]
    pub max_image_pixels: u64,

    /// Largest work of one `POST /segment`, in trunk input pixels summed over the scales it
    /// scans (the image resized by each scale and padded by half a window; 430×350 at the fast
    /// preset's 7 scales is ~1.9 M). Checked before decoding; 422 above.
    #[arg(long, env = "COMMONFATE_MAX_SEGMENT_PIXELS", default_value_t = DEFAULT_MAX_SEGMENT_PIXELS)]
    pub max_segment_pixels: u64,

    /// Largest number of cameras one interaction may carry.
    #[arg(long, env = "COMMONFATE_MAX_CAMERAS", default_value_t = 16)]
    pub max_cameras: usize,

    /// Request timeout in seconds (408 after).
    #[arg(long, env = "COMMONFATE_REQUEST_TIMEOUT_SECS", default_value_t = 60)]
    pub request_timeout_secs: u64,

    /// Uploads processed at once; more wait up to `--ingest-queue` deep, beyond that 429.
    #[arg(long, env = "COMMONFATE_INGEST_CONCURRENCY", default_value_t = 4)]
    pub ingest_concurrency: usize,

    /// Uploads allowed to wait for a processing slot before the server answers 429.
    #[arg(long, env = "COMMONFATE_INGEST_QUEUE", default_value_t = 64)]
    pub ingest_queue: usize,

    /// Of the uploads admitted (`--ingest-concurrency` + `--ingest-queue`), how many may be
    /// still arriving; one more gets 429. A processing slot is taken only once a body is
    /// complete, so a client that stalls mid-body holds one of these, never a slot. Bodies in
    /// memory are at most (`--ingest-concurrency` + `--ingest-queue`) × `--max-body-bytes`.
    #[arg(long, env = "COMMONFATE_INGEST_RECEIVING", default_value_t = 32)]
    pub ingest_receiving: usize,

    /// Seconds an upload body may send nothing before the server gives up on it (408).
    #[arg(long, env = "COMMONFATE_BODY_IDLE_SECS", default_value_t = 10)]
    pub body_idle_secs: u64,

    /// Bearer tokens of workers (upload, segment), comma separated. With no worker and no
    /// admin token configured, authentication is off (a warning is logged at start).
    #[arg(
        long,
        env = "COMMONFATE_WORKER_TOKENS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub worker_tokens: Vec<Secret>,

    /// Bearer tokens of admins (everything workers may, plus model management), comma separated.
    #[arg(
        long,
        env = "COMMONFATE_ADMIN_TOKENS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub admin_tokens: Vec<Secret>,

    /// Require a (worker or admin) token for reads (GET of interactions, dataset, images).
    #[arg(long, env = "COMMONFATE_PROTECT_READS", default_value_t = false)]
    pub protect_reads: bool,

    /// JSON file with labeling parameters (fields of `LabelConfig`; missing fields default).
    #[arg(long, env = "COMMONFATE_LABEL_CONFIG")]
    pub label_config: Option<PathBuf>,

    /// Log as JSON lines (for deployment) instead of human-readable text.
    #[arg(long, env = "COMMONFATE_LOG_JSON", default_value_t = false)]
    pub log_json: bool,

    /// Model directory (from `commonfate train`) to register and serve at start-up. Without
    /// it the server restores the version that was active, or serves none (503) until one
    /// is uploaded or trained.
    #[arg(long, env = "COMMONFATE_MODEL")]
    pub model: Option<PathBuf>,

    /// `POST /segment` requests allowed to wait for the engine; one more gets 429.
    #[arg(long, env = "COMMONFATE_SEGMENT_QUEUE", default_value_t = 16)]
    pub segment_queue: usize,

    /// Threads of tract's matmul executor in the engine (1 = single-threaded).
    #[arg(long, env = "COMMONFATE_TRACT_THREADS", default_value_t = 2)]
    pub tract_threads: usize,

    /// Retrain every this many new labelled interactions (0 = no scheduled training).
    #[arg(long, env = "COMMONFATE_UPDATE_INTERVAL", default_value_t = 0)]
    pub update_interval: u64,

    /// Optimizer steps of one scheduled training run.
    #[arg(long, env = "COMMONFATE_TRAIN_STEPS", default_value_t = 300)]
    pub train_steps: usize,

    /// More steps when more has arrived: a run trains at least this many steps per new
    /// labelled interaction since the last run (0 = always `--train-steps`). A run's steps are
    /// the larger of the two, so training keeps pace with the data when the robots get ahead.
    #[arg(
        long,
        env = "COMMONFATE_TRAIN_STEPS_PER_INTERACTION",
        default_value_t = 0.0,
        value_parser = non_negative_rate
    )]
    pub train_steps_per_interaction: f64,

    /// Batch size of scheduled training.
    #[arg(long, env = "COMMONFATE_TRAIN_BATCH", default_value_t = 32)]
    pub train_batch: usize,

    /// Mask loss of scheduled training: `rsl` (robust set loss, the paper's) or `ce`.
    #[arg(long, env = "COMMONFATE_TRAIN_LOSS", default_value = "rsl")]
    pub train_loss: String,

    /// Network preset when the first run has no active model to start from (fast, paper, tiny).
    #[arg(long, env = "COMMONFATE_TRAIN_PRESET", default_value = "fast")]
    pub train_preset: String,

    /// COCO directories mixed into every scheduled training run beside the store's examples
    /// (repeatable; comma separated in the variable): e.g. the passive pretraining pairs the
    /// first model learnt from, so that fine-tuning on the robots' labels does not forget
    /// them. Checked at startup; read again by each run.
    #[arg(long, env = "COMMONFATE_REPLAY_COCO", value_delimiter = ',')]
    pub replay_coco: Vec<PathBuf>,

    /// Share of a run's images with objects that come from `--replay-coco` (its images are
    /// repeated to reach it, each at least once): at 0.25 a quarter of the positives a run
    /// samples are replayed ones, however many labels the store holds.
    #[arg(
        long,
        env = "COMMONFATE_REPLAY_SHARE",
        default_value_t = 0.25,
        value_parser = share
    )]
    pub replay_share: f64,

    /// COCO directory to validate each trained model on (AP@0.5); with it a model whose AP
    /// drops more than `--max-ap-drop` below the active one's is kept but not activated.
    #[arg(long, env = "COMMONFATE_VALIDATION_COCO")]
    pub validation_coco: Option<PathBuf>,

    /// Largest tolerated drop of validation AP@0.5 (absolute) before a new model is rejected.
    #[arg(long, env = "COMMONFATE_MAX_AP_DROP", default_value_t = 0.05)]
    pub max_ap_drop: f64,

    /// Images of the validation set used (the first N by id; 0 = all).
    #[arg(long, env = "COMMONFATE_VALIDATION_IMAGES", default_value_t = 0)]
    pub validation_images: usize,
}

/// A rate that must be a finite number ≥ 0 (a clap value parser).
pub fn non_negative_rate(s: &str) -> Result<f64, String> {
    number_where(s, |v| v.is_finite() && v >= 0.0, "a finite number ≥ 0")
}

/// A share: a number in [0, 1) (a clap value parser).
pub fn share(s: &str) -> Result<f64, String> {
    number_where(s, |v| (0.0..1.0).contains(&v), "in [0, 1)")
}

/// `s` as a number for which `ok` holds; otherwise an error saying it is not `wanted`.
fn number_where(s: &str, ok: fn(f64) -> bool, wanted: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if ok(v) => Ok(v),
        Ok(_) => Err(format!("{s} is not {wanted}")),
        Err(e) => Err(format!("{s}: {e}")),
    }
}

impl ServerConfig {
    /// The configuration `commonfate serve --data DATA --addr 127.0.0.1:0` starts with: every
    /// other setting is the flag's own default, read from the clap definitions above (the one
    /// place defaults are written), with no `COMMONFATE_*` variable consulted — an in-process
    /// server (demo, benches, tests) is not configured by the caller's environment.
    pub fn defaults(data: impl Into<PathBuf>) -> Self {
        use clap::{CommandFactory, FromArgMatches, Parser};
        #[derive(Parser)]
        struct Flags {
            #[command(flatten)]
            config: ServerConfig,
        }
        let data: PathBuf = data.into();
        // `--data=PATH` in one argument: a path starting with `-` is not read as a flag.
        let mut data_arg = std::ffi::OsString::from("--data=");
        data_arg.push(data.as_os_str());
        let matches = Flags::command()
            .mut_args(|arg| arg.env(None))
            .try_get_matches_from([
                std::ffi::OsString::from("commonfate-server"),
                std::ffi::OsString::from("--addr=127.0.0.1:0"),
                data_arg,
            ])
            .expect("the server's own defaults parse; this is a bug");
        Flags::from_arg_matches(&matches)
            .expect("the server's own defaults parse; this is a bug")
            .config
    }

    /// Loads the labeling parameters (`--label-config`), or the defaults.
    pub fn load_label_config(&self) -> anyhow::Result<LabelConfig> {
        match &self.label_config {
            None => Ok(LabelConfig::default()),
            Some(p) => LabelConfig::from_file(p).map_err(|e| anyhow::anyhow!(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        cfg: ServerConfig,
    }

    #[test]
    fn defaults_are_the_flags_defaults() {
        let d = ServerConfig::defaults("/tmp/x");
        assert_eq!(d.data, PathBuf::from("/tmp/x"));
        assert_eq!(d.addr.port(), 0);
        assert_eq!(
            (d.max_body_bytes, d.max_image_pixels, d.max_segment_pixels),
            (64 * 1024 * 1024, 4096 * 4096, DEFAULT_MAX_SEGMENT_PIXELS)
        );
        assert_eq!(
            (d.ingest_concurrency, d.ingest_queue, d.body_idle_secs),
            (4, 64, 10)
        );
        assert_eq!(
            (d.train_loss.as_str(), d.train_preset.as_str()),
            ("rsl", "fast")
        );
        assert!(d.worker_tokens.is_empty() && d.admin_tokens.is_empty() && d.model.is_none());
        assert_eq!(d.train_steps_per_interaction, 0.0);
    }

    #[test]
    fn steps_per_interaction_must_be_finite_and_not_negative() {
        let w = Wrap::parse_from(["x", "--train-steps-per-interaction", "1.5"]);
        assert_eq!(w.cfg.train_steps_per_interaction, 1.5);
        for bad in ["-1", "NaN", "inf", "many"] {
            let r = Wrap::try_parse_from(["x", "--train-steps-per-interaction", bad]);
            assert!(r.is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn replay_sets_repeat_or_split_and_the_share_is_checked() {
        let w = Wrap::parse_from(["x", "--replay-coco", "a,b", "--replay-coco", "c"]);
        assert_eq!(w.cfg.replay_coco.len(), 3);
        assert_eq!(w.cfg.replay_share, 0.25);
        assert!(ServerConfig::defaults("/tmp/x").replay_coco.is_empty());
        assert_eq!(
            Wrap::parse_from(["x", "--replay-share", "0"])
                .cfg
                .replay_share,
            0.0
        );
        for bad in ["1", "-0.1", "NaN", "half"] {
            let r = Wrap::try_parse_from(["x", "--replay-share", bad]);
            assert!(r.is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn tokens_parse_comma_separated_and_never_print() {
        let w = Wrap::parse_from(["x", "--worker-tokens", "aaa,bbb", "--admin-tokens", "root"]);
        assert_eq!(w.cfg.worker_tokens.len(), 2);
        assert_eq!(w.cfg.worker_tokens[1].expose(), "bbb");
        let dbg = format!("{:?}", w.cfg);
        assert!(!dbg.contains("aaa") && !dbg.contains("root"), "{dbg}");
    }
}
