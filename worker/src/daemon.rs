//! The worker loop: one [`Daemon`] drives one robot, talks to one server and owns one
//! spool. [`Daemon::step`] does exactly one unit of work and says what it did
//! ([`StepOutcome`]), so tests drive the loop without sleeping and [`Daemon::run`] is a
//! thin loop around it.
//!
//! Each step either uploads the oldest spooled interaction (when its backoff has expired),
//! or performs one interaction (segment camera 0, pick, capture `lifted`, place, capture
//! `after`, spool), or says how long to wait. Spooled interactions go first, so a restarted
//! worker drains what it had before it starts new work. Uploads keep failing while the
//! server is away, but the robot keeps working (exploring without hypotheses) until
//! `max_spool` interactions wait.
//!
//! On any robot error the arm is parked and the error says which command failed and
//! whether parking worked.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use commonfate_proto::wire::{CameraMeta, InteractionMeta};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::client::{Backoff, Client, ClientError, Disposition, Segmentation, Uploaded};
use crate::multipart::{self, FormPart};
use crate::policy::{self, PickSource, PolicyConfig};
use crate::robot::{Frame, Robot, RobotError};
use crate::spool::{Spool, SpoolEntry, SpoolError};

/// Settings of the loop.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    /// Interactions to perform in this run (`None` = until stopped).
    pub interactions: Option<u64>,
    /// Cameras captured per image (the first `cameras` of the robot; `None` = all).
    pub cameras: Option<usize>,
    /// The automatic reset runs before every `reset_every`-th interaction (paper: 25;
    /// 0 = never).
    pub reset_every: u32,
    /// Stop interacting (keep uploading) while this many interactions wait in the spool.
    pub max_spool: usize,
    /// First upload retry delay.
    pub backoff_base: Duration,
    /// Largest upload retry delay.
    pub backoff_max: Duration,
    /// The policy.
    pub policy: PolicyConfig,
    /// Seed of the policy's choices (hypothesis, place point, exploration).
    pub seed: u64,
    /// `robot_id` sent with interactions (`None` = the robot's own id).
    pub robot_id: Option<String>,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            interactions: None,
            cameras: None,
            reset_every: 25,
            max_spool: 500,
            backoff_base: Duration::from_millis(250),
            backoff_max: Duration::from_secs(30),
            policy: PolicyConfig::default(),
            seed: 0,
            robot_id: None,
        }
    }
}

/// What one [`Daemon::step`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum StepOutcome {
    /// Performed one interaction and spooled it.
    Interacted {
        /// Its idempotency key.
        key: String,
        /// Whether it was a random exploratory pick (no hypotheses).
        explored: bool,
        /// Whether the automatic reset ran before it.
        reset: bool,
    },
    /// The server acknowledged a spooled interaction; it left the spool.
    Uploaded {
        /// Its key.
        key: String,
        /// 201 (`true`) or 200 for an already stored key (`false`).
        created: bool,
        /// The server's interaction id.
        id: Option<u64>,
    },
    /// An upload failed in a way worth retrying; the next attempt waits `wait`.
    RetryScheduled {
        /// Its key.
        key: String,
        /// Delay before the next attempt.
        wait: Duration,
        /// Why.
        error: String,
    },
    /// The server refused an interaction for good; it was moved to `rejected/`.
    Rejected {
        /// Its key (or the file name of a corrupt entry).
        key: String,
        /// The server's reason.
        reason: String,
    },
    /// Nothing to do before `0` has passed (uploads backing off; no interaction allowed).
    Waiting(Duration),
    /// All requested interactions are done and uploaded, or a stop was requested and
    /// nothing can be uploaded right now.
    Idle,
}

/// Why the worker stopped.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// A robot command failed; the arm was parked (or parking failed too).
    #[error("robot error during {during}: {source}; {parked}")]
    Robot {
        /// What the worker was doing.
        during: String,
        /// The error.
        source: RobotError,
        /// Whether parking worked.
        parked: String,
    },
    /// The server refused the worker itself (wrong token, wrong URL), or could not be
    /// reached at start-up.
    #[error("server ({context}): {source}")]
    Server {
        /// What was being done.
        context: String,
        /// The error.
        source: ClientError,
    },
    /// The spool failed (disk full, permissions).
    #[error(transparent)]
    Spool(#[from] SpoolError),
    /// A programming error building an upload.
    #[error("could not build the upload: {0}")]
    Build(String),
}

/// Counters of a run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Stats {
    /// Interactions performed.
    pub interactions: u64,
    /// Of which random exploratory picks.
    pub explored: u64,
    /// Automatic resets run.
    pub resets: u64,
    /// Uploads acknowledged with 201.
    pub created: u64,
    /// Uploads acknowledged with 200 (already stored).
    pub duplicates: u64,
    /// Uploads moved to `rejected/`.
    pub rejected: u64,
    /// Failed upload attempts that were rescheduled.
    pub retries: u64,
}

/// The worker loop over one robot.
#[derive(Debug)]
pub struct Daemon<R: Robot> {
    robot: R,
    client: Client,
    spool: Spool,
    config: DaemonConfig,
    rng: ChaCha8Rng,
    backoff: Backoff,
    next_upload: Option<Instant>,
    since_reset: u64,
    run_id: String,
    robot_id: String,
    stop: Arc<AtomicBool>,
    stats: Stats,
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A run id unlikely to repeat across restarts (time and pid), so idempotency keys of a
/// restarted worker never collide with those of its earlier runs.
fn run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let mut x = (t as u64) ^ (u64::from(std::process::id()) << 40);
    // splitmix64 finaliser: spreads nearby times over all bits.
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    format!("{:012x}", (x ^ (x >> 31)) & 0xFFFF_FFFF_FFFF)
}

fn content_type(frame: &Frame) -> &'static str {
    if frame.bytes.starts_with(&[0xFF, 0xD8]) {
        "image/jpeg"
    } else {
        "image/png"
    }
}

/// `p` moved into a `w` x `h` image (the server refuses pixels outside the image).
pub fn clamp_px(p: [f64; 2], w: u32, h: u32) -> [f64; 2] {
    let hi = |n: u32| (f64::from(n) - 1e-3).max(0.0);
    [p[0].clamp(0.0, hi(w)), p[1].clamp(0.0, hi(h))]
}

impl<R: Robot> Daemon<R> {
    /// A daemon over `robot`, `client` and `spool`. Checks the configuration against the
    /// robot (camera count); does not touch the network.
    pub fn new(
        robot: R,
        client: Client,
        spool: Spool,
        config: DaemonConfig,
    ) -> Result<Daemon<R>, WorkerError> {
        let n = robot.calibration().num_cameras();
        let want = config.cameras.unwrap_or(n);
        if want == 0 || want > n || config.policy.primary_camera >= want {
            return Err(WorkerError::Robot {
                during: "start-up".into(),
                source: RobotError::InvalidCommand(format!(
                    "{want} cameras requested (primary {}), the robot has {n}",
                    config.policy.primary_camera
                )),
                parked: "nothing moved".into(),
            });
        }
        let robot_id = config
            .robot_id
            .clone()
            .unwrap_or_else(|| robot.id().to_string());
        Ok(Daemon {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            backoff: Backoff::new(config.backoff_base, config.backoff_max),
            robot,
            client,
            spool,
            config,
            next_upload: None,
            since_reset: 0,
            run_id: run_id(),
            robot_id,
            stop: Arc::new(AtomicBool::new(false)),
            stats: Stats::default(),
        })
    }

    /// A flag that asks the loop to stop after the current interaction (set it from a
    /// signal handler).
    pub fn stop_handle(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Counters so far.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// The robot.
    pub fn robot(&self) -> &R {
        &self.robot
    }

    /// The spool.
    pub fn spool(&self) -> &Spool {
        &self.spool
    }

    fn cameras(&self) -> usize {
        self.config
            .cameras
            .unwrap_or(self.robot.calibration().num_cameras())
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Changes the total number of interactions this daemon performs (`None`: no limit).
    /// Raising it after [`Daemon::run`] returned lets the same robot and world go on, in
    /// rounds (the demo pauses the robots while the server retrains).
    pub fn set_quota(&mut self, total: Option<u64>) {
        self.config.interactions = total;
    }

    fn quota_left(&self) -> bool {
        self.config
            .interactions
            .is_none_or(|n| self.stats.interactions < n)
    }

    /// Checks that the server accepts this worker before anything moves: `POST /segment`
    /// of a camera-0 capture. A wrong token (401/403) or a wrong URL (404) fails at once;
    /// an unreachable server is retried with backoff until `patience` has passed.
    pub fn preflight(&mut self, patience: Duration) -> Result<(), WorkerError> {
        let frame = self.robot_call("the start-up capture", |r| r.capture(0))?;
        let deadline = Instant::now() + patience;
        let mut backoff = Backoff::new(self.config.backoff_base, self.config.backoff_max);
        loop {
            match self.client.segment(&frame.bytes) {
                Ok(_) => return Ok(()),
                Err(e) => match e.disposition() {
                    Disposition::Fatal => {
                        return Err(WorkerError::Server {
                            context: "start-up check".into(),
                            source: e,
                        });
                    }
                    Disposition::Retry { after } if Instant::now() < deadline => {
                        let wait = backoff
                            .fail(after, &mut self.rng)
                            .min(deadline.saturating_duration_since(Instant::now()));
                        tracing::warn!(error = %e, wait_ms = wait.as_millis() as u64, "server not answering yet");
                        std::thread::sleep(wait);
                    }
                    Disposition::Retry { .. } => {
                        return Err(WorkerError::Server {
                            context: format!("start-up check, gave up after {patience:?}"),
                            source: e,
                        });
                    }
                    // The server is there and knows us; it disliked the image (logged).
                    Disposition::Reject => {
                        tracing::warn!(error = %e, "start-up segment request refused");
                        return Ok(());
                    }
                },
            }
        }
    }

    /// One unit of work at the current time. See [`Daemon::step_at`].
    pub fn step(&mut self) -> Result<StepOutcome, WorkerError> {
        self.step_at(Instant::now())
    }

    /// One unit of work as if the time were `now` (tests pass a later instant instead of
    /// sleeping through a backoff): upload the oldest spooled interaction if its retry time
    /// has come, else perform an interaction if one is due, else say how long to wait.
    #[tracing::instrument(skip_all, fields(robot = %self.robot_id))]
    pub fn step_at(&mut self, now: Instant) -> Result<StepOutcome, WorkerError> {
        let pending = self.spool.pending()?;
        let due = self.next_upload.is_none_or(|t| now >= t);
        if let (Some(first), true) = (pending.first(), due) {
            return self.upload(first, now);
        }
        if !self.stopping() && self.quota_left() && pending.len() < self.config.max_spool {
            return self.interact();
        }
        match (pending.is_empty(), self.next_upload) {
            (false, Some(t)) if !self.stopping() => Ok(StepOutcome::Waiting(t - now)),
            _ => Ok(StepOutcome::Idle),
        }
    }

    fn upload(
        &mut self,
        p: &crate::spool::Pending,
        now: Instant,
    ) -> Result<StepOutcome, WorkerError> {
        let entry = match self.spool.load(p) {
            Ok(e) => e,
            Err(SpoolError::Corrupt { message, .. }) => {
                tracing::error!(entry = %p.name(), %message, "corrupt spool entry moved to rejected/");
                self.spool.reject(p, &format!("corrupt: {message}"))?;
                self.stats.rejected += 1;
                return Ok(StepOutcome::Rejected {
                    key: p.name(),
                    reason: message,
                });
            }
            Err(e) => return Err(e.into()),
        };
        match self.client.upload(&entry.content_type, &entry.body) {
            Ok(u) => {
                self.spool.ack(p)?;
                self.backoff.succeed();
                self.next_upload = None;
                let (created, id) = match u {
                    Uploaded::Created(id) => (true, id),
                    Uploaded::Duplicate(id) => (false, id),
                };
                if created {
                    self.stats.created += 1;
                } else {
                    self.stats.duplicates += 1;
                }
                tracing::debug!(key = %entry.key, ?id, created, "uploaded");
                Ok(StepOutcome::Uploaded {
                    key: entry.key,
                    created,
                    id,
                })
            }
            Err(e) => match e.disposition() {
                Disposition::Retry { after } => {
                    let wait = self.backoff.fail(after, &mut self.rng);
                    self.next_upload = Some(now + wait);
                    self.stats.retries += 1;
                    tracing::warn!(key = %entry.key, error = %e, wait_ms = wait.as_millis() as u64,
                        failures = self.backoff.failures(), "upload failed, will retry");
                    Ok(StepOutcome::RetryScheduled {
                        key: entry.key,
                        wait,
                        error: e.to_string(),
                    })
                }
                Disposition::Reject => {
                    let reason = e.to_string();
                    let dest = self.spool.reject(p, &reason)?;
                    self.backoff.succeed();
                    self.next_upload = None;
                    self.stats.rejected += 1;
                    tracing::error!(key = %entry.key, %reason, moved_to = %dest.display(),
                        "SERVER REJECTED AN INTERACTION: it will not be retried");
                    Ok(StepOutcome::Rejected {
                        key: entry.key,
                        reason,
                    })
                }
                Disposition::Fatal => Err(WorkerError::Server {
                    context: format!("uploading {}", entry.key),
                    source: e,
                }),
            },
        }
    }

    /// Runs `f` on the robot; on error parks the arm and reports both.
    fn robot_call<T>(
        &mut self,
        during: &str,
        f: impl FnOnce(&mut R) -> Result<T, RobotError>,
    ) -> Result<T, WorkerError> {
        f(&mut self.robot).map_err(|source| {
            let parked = match self.robot.park() {
                Ok(()) => "the arm was parked".to_string(),
                Err(e) => format!("PARKING FAILED TOO: {e}"),
            };
            tracing::error!(%during, error = %source, %parked, "robot error");
            WorkerError::Robot {
                during: during.to_string(),
                source,
                parked,
            }
        })
    }

    fn capture_all(&mut self, stage: &str) -> Result<Vec<Frame>, WorkerError> {
        (0..self.cameras())
            .map(|c| self.robot_call(&format!("capture of {stage}.{c}"), |r| r.capture(c)))
            .collect()
    }

    #[tracing::instrument(skip_all, fields(n = self.stats.interactions))]
    fn interact(&mut self) -> Result<StepOutcome, WorkerError> {
        let mut reset = false;
        let every = u64::from(self.config.reset_every);
        if every > 0 && self.since_reset >= every {
            self.robot_call("the automatic reset", |r| r.reset())?;
            self.since_reset = 0;
            self.stats.resets += 1;
            reset = true;
        }
        let mut tags = self.robot_call("preparation", |r| r.prepare())?;
        let started_at_ms = now_ms();
        let before = self.capture_all("before")?;
        let primary = self.config.policy.primary_camera;
        let seg = match self.client.segment(&before[primary].bytes) {
            Ok(Segmentation::Hypotheses(r)) => {
                if (r.width, r.height) == (before[primary].width, before[primary].height) {
                    Some(r)
                } else {
                    tracing::warn!(
                        "segmentation is {}x{} for a {}x{} image; exploring",
                        r.width,
                        r.height,
                        before[primary].width,
                        before[primary].height
                    );
                    None
                }
            }
            Ok(Segmentation::NotReady) => None,
            Err(e) if e.disposition() == Disposition::Fatal => {
                return Err(WorkerError::Server {
                    context: "POST /segment".into(),
                    source: e,
                });
            }
            Err(e) => {
                tracing::warn!(error = %e, "segmentation unavailable; exploring");
                None
            }
        };
        let hyps = seg
            .as_ref()
            .map(|r| (r.model_version.as_str(), r.hypotheses.as_slice()));
        let cal = self.robot.calibration().clone();
        let plan = policy::plan(&self.config.policy, &cal, hyps, &mut self.rng)
            .map_err(|e| WorkerError::Build(format!("policy: {e}")))?;
        let feedback = self.robot_call("the pick", |r| {
            r.pick(plan.pick_arena, plan.gripper_angle_arena)
        })?;
        let lifted = self.capture_all("lifted")?;
        self.robot_call("the place", |r| r.place(plan.place_arena))?;
        let after = self.capture_all("after")?;
        let finished_at_ms = now_ms().max(started_at_ms);

        let mut cameras = Vec::with_capacity(before.len());
        for (c, f) in before.iter().enumerate() {
            let pick = cal
                .arena_to_pixel(c, plan.pick_arena)
                .map_err(|e| WorkerError::Build(e.to_string()))?;
            let place = cal
                .arena_to_pixel(c, plan.place_arena)
                .map_err(|e| WorkerError::Build(e.to_string()))?;
            cameras.push(CameraMeta {
                camera: c as u32,
                pick_px: clamp_px(pick, f.width, f.height),
                place_px: clamp_px(place, f.width, f.height),
            });
        }
        let explored = plan.source == PickSource::Explore;
        tags.extend(feedback.tags);
        tags.insert(
            "policy".into(),
            if explored { "explore" } else { "hypothesis" }.into(),
        );
        if let Some(h) = feedback.holding {
            tags.insert(
                commonfate_proto::wire::GRIPPER_HOLDING_TAG.into(),
                h.to_string(),
            );
        }
        let (model_version, hypothesis) = match plan.source {
            PickSource::Hypothesis {
                model_version,
                hypothesis,
            } => (Some(model_version), Some(hypothesis)),
            // The contract: no model version for random exploration. Which model answered
            // with nothing usable is still worth knowing.
            PickSource::Explore => {
                if let Some(r) = seg {
                    tags.insert("segment_model_version".into(), r.model_version);
                }
                (None, None)
            }
        };
        let seq = self.stats.interactions;
        let key = format!("{}-{}-{seq:06}", self.robot_id, self.run_id);
        let meta = InteractionMeta {
            idempotency_key: key.clone(),
            robot_id: self.robot_id.clone(),
            model_version,
            hypothesis,
            cameras,
            gripper_angle_rad: plan.gripper_angle_px,
            started_at_ms,
            finished_at_ms,
            tags: tags
                .into_iter()
                .map(|(k, v)| (k, v.chars().take(128).collect()))
                .collect::<BTreeMap<_, _>>(),
        };
        meta.validate()
            .map_err(|e| WorkerError::Build(format!("metadata: {e}")))?;
        let mut parts = vec![FormPart {
            name: "meta".into(),
            content_type: "application/json".into(),
            body: serde_json::to_vec(&meta).expect("metadata serializes"),
        }];
        for (stage, frames) in [("before", before), ("lifted", lifted), ("after", after)] {
            for (c, f) in frames.into_iter().enumerate() {
                parts.push(FormPart {
                    name: format!("{stage}.{c}"),
                    content_type: content_type(&f).into(),
                    body: f.bytes,
                });
            }
        }
        let body = multipart::build(&parts, rand::Rng::random(&mut self.rng))
            .map_err(|e| WorkerError::Build(e.to_string()))?;
        self.spool.put(&SpoolEntry {
            key: key.clone(),
            content_type: body.content_type(),
            created_ms: finished_at_ms,
            body: body.body,
        })?;
        self.stats.interactions += 1;
        self.since_reset += 1;
        if explored {
            self.stats.explored += 1;
        }
        Ok(StepOutcome::Interacted {
            key,
            explored,
            reset,
        })
    }

    /// Parks the arm (safe to call repeatedly).
    pub fn park(&mut self) -> Result<(), WorkerError> {
        self.robot.park().map_err(|source| WorkerError::Robot {
            during: "parking".into(),
            source,
            parked: "parking failed".into(),
        })
    }

    /// Runs steps until the work is done ([`StepOutcome::Idle`]), a stop is requested or
    /// an error occurs; `progress` sees every outcome. Waits in slices of at most
    /// `poll` so a stop request is noticed quickly. On a stop request, the current
    /// interaction finishes, the arm is parked, and uploads are tried once more for at
    /// most `flush` (what is not uploaded stays in the spool for the next run).
    pub fn run(
        &mut self,
        poll: Duration,
        flush: Duration,
        mut progress: impl FnMut(&StepOutcome, &Stats),
    ) -> Result<Stats, WorkerError> {
        let result = loop {
            if self.stopping() {
                break Ok(());
            }
            match self.step() {
                Ok(StepOutcome::Idle) => break Ok(()),
                Ok(StepOutcome::Waiting(d)) => {
                    progress(&StepOutcome::Waiting(d), &self.stats);
                    std::thread::sleep(d.min(poll));
                }
                Ok(o) => progress(&o, &self.stats),
                Err(e) => break Err(e),
            }
        };
        // Parked on every exit path; a robot error already parked (parking twice is safe).
        let parked = self.park();
        result?;
        parked?;
        if self.stopping() {
            let deadline = Instant::now() + flush;
            while Instant::now() < deadline {
                match self.step_at(Instant::now())? {
                    o @ StepOutcome::Uploaded { .. } | o @ StepOutcome::Rejected { .. } => {
                        progress(&o, &self.stats)
                    }
                    o => {
                        progress(&o, &self.stats);
                        break;
                    }
                }
            }
        }
        Ok(self.stats.clone())
    }
}
