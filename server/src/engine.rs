//! The inference engine: tract on one dedicated thread fed by a bounded queue, with a one-shot
//! reply per request, and an atomically swappable model.
//!
//! - Requests never run on tokio's workers. The engine thread owns the CPU-heavy work; tract's
//!   matmul executor uses `threads` threads inside it (2 on the target machine).
//! - `queue` requests may wait; one more is refused at once ([`EngineError::Busy`], 429 with
//!   `Retry-After`), so a burst never grows memory or latency without bound.
//! - A request whose client gave up (disconnected, or the request timeout dropped it) or
//!   whose deadline (the request timeout) passed while it waited is skipped, not computed:
//!   a burst of abandoned requests costs the requests behind it nothing. Every request's work
//!   is bounded before it is queued (`--max-segment-pixels`), so the wait of the last
//!   request in a full queue is at most `queue` such requests (about 1 s each on 2 cores).
//! - The served model sits behind a lock that the engine thread reads once per request: a swap
//!   is a pointer exchange between two requests, and each answer names the version that
//!   produced it. A model is only swapped in after [`LoadedModel::load`] validated it, so a
//!   corrupt model never replaces a good one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use commonfate_model::proposals::{ProposalEngine, ProposalOptions, ProposalSet};
use commonfate_model::runtime::RuntimeOptions;
use image::RgbImage;

/// Width and height of the probe image every model must segment before it is served (the
/// sim arena's camera size, so the probe also concretizes the plans real requests use).
pub const PROBE_SIZE: (u32, u32) = (430, 350);

/// Why the engine did not answer.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// No model is active.
    #[error(
        "no model is active yet: train one (`commonfate train`) and start the server with --model, or POST /models and activate it"
    )]
    NoModel,
    /// The queue is full.
    #[error("the segmentation queue is full ({0} waiting)")]
    Busy(usize),
    /// The request was invalid for the model (options, empty image).
    #[error("{0}")]
    Invalid(String),
    /// The request waited in the queue past its deadline (the request timeout) and was
    /// skipped.
    #[error("the request waited longer than the request timeout for the engine")]
    Expired,
    /// The engine thread is gone (a bug) or the model failed at run time.
    #[error("inference failed: {0}")]
    Failed(String),
}

/// A validated, loaded model with its version name.
#[derive(Debug)]
pub struct LoadedModel {
    /// `v<id>`.
    pub version: String,
    /// The model directory.
    pub dir: PathBuf,
    /// The proposal engine over it.
    pub engine: ProposalEngine,
    /// Probe time in ms (a whole request on a [`PROBE_SIZE`] image after warm-up).
    pub probe_ms: f64,
}

impl LoadedModel {
    /// Loads `dir` in tract, checks both graphs against the config (done by the runtime),
    /// concretizes the plans for [`PROBE_SIZE`], runs a probe image and checks every output.
    pub fn load(
        dir: &Path,
        version: impl Into<String>,
        runtime: &RuntimeOptions,
        options: &ProposalOptions,
    ) -> Result<LoadedModel, String> {
        let engine = ProposalEngine::load(dir, runtime).map_err(|e| e.to_string())?;
        let (w, h) = PROBE_SIZE;
        engine
            .warm_up(w, h, options)
            .map_err(|e| format!("concretizing the plans: {e}"))?;
        let probe = probe_image(w, h);
        let started = Instant::now();
        let set = engine
            .propose(&probe, options)
            .map_err(|e| format!("probe image: {e}"))?;
        let probe_ms = started.elapsed().as_secs_f64() * 1e3;
        if set.width != w || set.height != h {
            return Err(format!(
                "probe answer is {}×{} for a {w}×{h} image",
                set.width, set.height
            ));
        }
        for p in &set.proposals {
            if p.mask.width() != w || p.mask.height() != h || !p.score.is_finite() {
                return Err("probe produced a malformed proposal (mask size or score)".into());
            }
        }
        Ok(LoadedModel {
            version: version.into(),
            dir: dir.to_path_buf(),
            engine,
            probe_ms,
        })
    }
}

/// A deterministic textured image with a few blobs: exercises every stage of the pipeline.
pub fn probe_image(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let checker = ((x / 24 + y / 24) % 2) as u8 * 40;
        let blob = |cx: f64, cy: f64, r: f64| {
            let (dx, dy) = (f64::from(x) - cx, f64::from(y) - cy);
            dx * dx + dy * dy < r * r
        };
        if blob(120.0, 100.0, 30.0) {
            image::Rgb([200, 40, 40])
        } else if blob(300.0, 220.0, 45.0) {
            image::Rgb([40, 60, 210])
        } else {
            image::Rgb([90 + checker, 110 + checker, 80])
        }
    })
}

struct Job {
    image: RgbImage,
    options: ProposalOptions,
    queued: Instant,
    deadline: Instant,
    reply: tokio::sync::oneshot::Sender<Result<Segmented, EngineError>>,
}

/// One answer of the engine.
#[derive(Debug)]
pub struct Segmented {
    /// The version that produced it.
    pub version: String,
    /// The proposals.
    pub set: ProposalSet,
    /// Time spent waiting in the queue, ms.
    pub queue_ms: f64,
}

/// Handle to the engine thread. Cheap to clone; the thread ends when the last handle is
/// dropped.
#[derive(Clone)]
pub struct Engine {
    tx: SyncSender<Job>,
    current: Arc<RwLock<Option<Arc<LoadedModel>>>>,
    queue: usize,
    timeout: Duration,
    waiting: Arc<AtomicUsize>,
    counts: Arc<Counts>,
}

/// What the engine thread did with the requests it took off the queue.
#[derive(Debug, Default)]
struct Counts {
    computed: AtomicU64,
    abandoned: AtomicU64,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("queue", &self.queue)
            .field("active", &self.active_version())
            .finish()
    }
}

impl Engine {
    /// Starts the engine thread with room for `queue` waiting requests; a request not started
    /// within `timeout` of being queued is skipped.
    pub fn start(queue: usize, timeout: Duration) -> Engine {
        let queue = queue.max(1);
        let (tx, rx) = sync_channel::<Job>(queue);
        let current: Arc<RwLock<Option<Arc<LoadedModel>>>> = Arc::new(RwLock::new(None));
        let waiting = Arc::new(AtomicUsize::new(0));
        let counts = Arc::new(Counts::default());
        let (c, w, n) = (current.clone(), waiting.clone(), counts.clone());
        std::thread::Builder::new()
            .name("commonfate-engine".into())
            .spawn(move || run(rx, c, w, n))
            .expect("spawning the engine thread");
        Engine {
            tx,
            current,
            queue,
            timeout,
            waiting,
            counts,
        }
    }

    /// Requests computed since start.
    pub fn computed(&self) -> u64 {
        self.counts.computed.load(Ordering::Relaxed)
    }

    /// Requests skipped since start because their client had gone or their deadline passed.
    pub fn abandoned(&self) -> u64 {
        self.counts.abandoned.load(Ordering::Relaxed)
    }

    /// The model being served.
    pub fn active(&self) -> Option<Arc<LoadedModel>> {
        self.current
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Name of the model being served.
    pub fn active_version(&self) -> Option<String> {
        self.active().map(|m| m.version.clone())
    }

    /// Serves `model` from the next request on; returns the one it replaced.
    pub fn swap(&self, model: Arc<LoadedModel>) -> Option<Arc<LoadedModel>> {
        tracing::info!(version = %model.version, dir = %model.dir.display(), probe_ms = model.probe_ms, "model activated");
        metrics::gauge!("commonfate_model_swaps").increment(1.0);
        self.current
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .replace(model)
    }

    /// Segments `image`: queued at once or refused with [`EngineError::Busy`].
    pub async fn segment(
        &self,
        image: RgbImage,
        options: ProposalOptions,
    ) -> Result<Segmented, EngineError> {
        if self.active().is_none() {
            return Err(EngineError::NoModel);
        }
        let (reply, rx) = tokio::sync::oneshot::channel();
        let queued = Instant::now();
        let job = Job {
            image,
            options,
            queued,
            deadline: queued + self.timeout,
            reply,
        };
        let depth = self.waiting.fetch_add(1, Ordering::Relaxed);
        metrics::gauge!("commonfate_segment_in_engine").set((depth + 1) as f64);
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.waiting.fetch_sub(1, Ordering::Relaxed);
                return Err(EngineError::Busy(self.queue));
            }
            Err(TrySendError::Disconnected(_)) => {
                self.waiting.fetch_sub(1, Ordering::Relaxed);
                return Err(EngineError::Failed("the engine thread has stopped".into()));
            }
        }
        rx.await
            .map_err(|_| EngineError::Failed("the engine dropped the request".into()))?
    }
}

fn run(
    rx: Receiver<Job>,
    current: Arc<RwLock<Option<Arc<LoadedModel>>>>,
    waiting: Arc<AtomicUsize>,
    counts: Arc<Counts>,
) {
    while let Ok(job) = rx.recv() {
        let queue_ms = job.queued.elapsed().as_secs_f64() * 1e3;
        if job.reply.is_closed() || Instant::now() >= job.deadline {
            // Nobody waits for this answer any more (client gone, or the request timeout
            // already answered 408): computing it would only delay the requests behind it.
            let depth = waiting.fetch_sub(1, Ordering::Relaxed);
            metrics::gauge!("commonfate_segment_in_engine").set(depth.saturating_sub(1) as f64);
            metrics::counter!("commonfate_segment_abandoned_total").increment(1);
            counts.abandoned.fetch_add(1, Ordering::Relaxed);
            let _ = job.reply.send(Err(EngineError::Expired));
            continue;
        }
        let model = current.read().unwrap_or_else(|p| p.into_inner()).clone();
        let result = match model {
            None => Err(EngineError::NoModel),
            Some(m) => {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    m.engine.propose(&job.image, &job.options)
                }));
                match r {
                    Ok(Ok(set)) => Ok(Segmented {
                        version: m.version.clone(),
                        set,
                        queue_ms,
                    }),
                    Ok(Err(commonfate_model::proposals::ProposalError::Options(e)))
                    | Ok(Err(commonfate_model::proposals::ProposalError::Image(e))) => {
                        Err(EngineError::Invalid(e))
                    }
                    Ok(Err(e)) => Err(EngineError::Failed(e.to_string())),
                    Err(_) => Err(EngineError::Failed("the model panicked".into())),
                }
            }
        };
        counts.computed.fetch_add(1, Ordering::Relaxed);
        let depth = waiting.fetch_sub(1, Ordering::Relaxed);
        metrics::gauge!("commonfate_segment_in_engine").set(depth.saturating_sub(1) as f64);
        metrics::histogram!("commonfate_segment_queue_seconds").record(queue_ms / 1e3);
        // The client may have gone away meanwhile; nothing to do then.
        let _ = job.reply.send(result);
    }
}
