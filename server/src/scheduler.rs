//! The training scheduler: every `--update-interval` new labelled interactions, train in the
//! background from the active model's weights on the store's positive examples (robust set
//! loss by default), export, validate, register a new version and hot-swap it.
//!
//! Training runs on a blocking thread (burn's CPU backend), never on tokio's workers. One run
//! at a time: [`Scheduler::step`] does a whole run when one is due and is what tests call;
//! [`Scheduler::spawn`] calls it in a loop.
//!
//! Data: the positives and the failed picks' background windows. A positive is an image
//! (`before` of a pick, `after` of a place) with the one object the interaction moved; the
//! other objects in it are unlabelled, so the sampler's random negatives may occasionally
//! land on one — the label noise the paper lives with. A failed pick (no example of the
//! interaction positive) is one background window per camera at the hypothesis acted on
//! ([`crate::label::negatives`]), kept as a crop around it: a score-head negative there,
//! never "the whole image is background". Other negatives (a place where nothing appeared)
//! say nothing about a place the model proposed and are left out.
//!
//! With `--replay-coco`, every run also trains on those COCO sets (e.g. the passive pairs the
//! first model was pretrained on), repeated so that they make `--replay-share` of the images
//! with objects ([`commonfate_model::data::Replay`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::Context;
use commonfate_model::config::NetConfig;
use commonfate_model::data::{Dataset, Replay, TrainImage, TrainSet};
use commonfate_model::eval::EvalReport;
use commonfate_model::loss::MaskLoss;
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::train::{RunOptions, TrainConfig, files, train};
use commonfate_proto::coco::CocoDataset;
use commonfate_proto::mask::Mask;

use crate::config::ServerConfig;
use crate::label::{Outcome, Reason};
use crate::models::{Registration, Registry};
use crate::store::{ExampleFilter, ModelSource, NewTrainingRun, RunState, Store};

/// Most positive examples one run trains on (a uniform sample of all of them beyond): bounds
/// its memory (≈ 0.45 MB per 430×350 image).
pub const MAX_EXAMPLES: usize = 3000;

/// Most background windows one run trains on (a uniform sample beyond; each a small crop).
pub const MAX_BACKGROUNDS: usize = 3000;

/// Keeps a uniform random `keep` of `items` (all of them if there are no more), in their
/// order; the same `seed` keeps the same ones. Keeping the most recent instead made each
/// version forget the backgrounds the robots worked on earlier: on the sim, a version's
/// validation AP@0.3 fell from 0.29 to 0.09 when its parent's scenes dropped out of the
/// window (docs/results.md).
pub fn uniform_subset<T>(items: &mut Vec<T>, keep: usize, seed: u64) {
    use rand::SeedableRng;
    if items.len() <= keep {
        return;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut chosen = rand::seq::index::sample(&mut rng, items.len(), keep).into_vec();
    chosen.sort_unstable();
    let mut next = chosen.into_iter().peekable();
    let mut i = 0usize;
    items.retain(|_| {
        let hit = next.peek() == Some(&i);
        if hit {
            next.next();
        }
        i += 1;
        hit
    });
}

/// Steps of a run on `pending` new labelled interactions: `--train-steps`, or more when
/// `--train-steps-per-interaction` asks for more.
pub fn run_steps(steps: usize, per_interaction: f64, pending: i64) -> usize {
    let grown = (per_interaction * pending.max(0) as f64).ceil();
    if grown.is_finite() && grown > steps as f64 {
        grown as usize
    } else {
        steps
    }
}

/// The length of a run its caller sets ([`Scheduler::flush_with`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunLength {
    /// Training steps.
    pub steps: usize,
    /// Seconds the training itself (after loading the examples) may take: it stops when
    /// they are spent, even before `steps`, and its learning-rate schedule runs on whichever
    /// of the two is further along ([`TrainConfig::max_seconds`]). `None`: `steps` alone.
    pub max_seconds: Option<f64>,
}

/// The scheduler. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Scheduler {
    store: Store,
    registry: Registry,
    config: Arc<ServerConfig>,
    busy: Arc<AtomicBool>,
    leadership: crate::leadership::Leadership,
}

/// What one [`Scheduler::step`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum StepOutcome {
    /// Not enough new labelled interactions (`pending` of `interval`).
    NotDue {
        /// New labelled interactions since the last run.
        pending: i64,
    },
    /// No positive example yet: nothing to train on.
    NoPositives,
    /// A run finished; its id, state and the version it produced.
    Ran {
        /// Training run id.
        run: i64,
        /// Its final state.
        state: RunState,
        /// The version registered (`None` when the run failed).
        version: Option<String>,
    },
}

/// What a training run that got as far as registering its model hands back: the model
/// version it registered and how the run ends.
#[derive(Debug)]
struct TrainOutcome {
    /// `Succeeded` (the version was activated) or `Rejected` (validation; kept, inactive).
    state: RunState,
    /// The registered version's id.
    version_id: i64,
    /// Its name (`vN`), for the step's report.
    version: String,
    /// The run's metrics, as stored with the run and the version.
    metrics: serde_json::Value,
    /// Why it was rejected.
    message: Option<String>,
}

/// AP@0.5 (and @0.3) of `dir`'s model on the validation set (blocking).
fn validate_model(
    model_dir: &Path,
    coco_dir: &Path,
    limit: usize,
    threads: usize,
) -> anyhow::Result<EvalReport> {
    let engine = ProposalEngine::load(
        model_dir,
        &commonfate_model::runtime::RuntimeOptions { threads },
    )?;
    let mut gt = CocoDataset::load(coco_dir)
        .with_context(|| format!("reading validation set {}", coco_dir.display()))?;
    gt.images.sort_by_key(|i| i.id);
    if limit > 0 {
        gt.images.truncate(limit);
        let keep: std::collections::HashSet<u64> = gt.images.iter().map(|i| i.id).collect();
        gt.annotations.retain(|a| keep.contains(&a.image_id));
    }
    let bar = indicatif::ProgressBar::hidden();
    let out = commonfate_model::eval_cli::evaluate_dir(
        &engine,
        coco_dir,
        &gt,
        &ProposalOptions::default(),
        &bar,
    )?;
    Ok(out.report)
}

fn ap50(r: &EvalReport) -> f64 {
    r.summary().ap50
}

impl Scheduler {
    /// A scheduler over the server's store and registry, training while this server holds
    /// the training lease (`leadership`; on SQLite it always does).
    pub fn new(
        store: Store,
        registry: Registry,
        config: Arc<ServerConfig>,
        leadership: crate::leadership::Leadership,
    ) -> Scheduler {
        Scheduler {
            store,
            registry,
            config,
            busy: Arc::new(AtomicBool::new(false)),
            leadership,
        }
    }

    /// Whether this server may start or finish a run: on PostgreSQL only the holder of the
    /// training lease may (as of its last renewal, at most a third of the lease's duration
    /// ago).
    fn leads(&self) -> bool {
        self.store.backend() == crate::store::Backend::Sqlite || self.leadership.held()
    }

    /// Whether a run is in progress.
    pub fn busy(&self) -> bool {
        self.busy.load(Ordering::Relaxed)
    }

    /// Runs the loop in the background: checks whether a run is due after every stored
    /// interaction (`ingested` is notified by the upload handler) and at least every `poll`,
    /// while this server holds the training lease.
    pub fn spawn(
        self,
        ingested: Arc<tokio::sync::Notify>,
        poll: Duration,
    ) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            loop {
                let _ = tokio::time::timeout(poll, ingested.notified()).await;
                if !self.leads() {
                    continue;
                }
                match self.step().await {
                    Ok(StepOutcome::Ran {
                        run,
                        state,
                        version,
                    }) => {
                        tracing::info!(run, ?state, ?version, "training run finished")
                    }
                    Ok(_) => {}
                    Err(e) => tracing::error!(error = %format!("{e:#}"), "training scheduler"),
                }
            }
        })
    }

    /// Does one training run if `--update-interval` new labelled interactions have arrived
    /// since the last (successful or rejected) run, and none is in progress.
    pub async fn step(&self) -> anyhow::Result<StepOutcome> {
        let interval = self.config.update_interval;
        self.step_if(|pending| interval > 0 && pending >= interval, None)
            .await
    }

    /// Does one run on every labelled interaction since the last run, however few (at least
    /// one), unless a run is in progress: for when no more interactions are coming, such as
    /// the end of a demo, so that the last version has seen them all.
    pub async fn flush(&self) -> anyhow::Result<StepOutcome> {
        self.step_if(|pending| pending > 0, None).await
    }

    /// A last run of the caller's `length` (instead of the steps of `--train-steps` and
    /// `--train-steps-per-interaction`) on every labelled interaction so far, unless a run is
    /// in progress: such as the demo's once its robots are done and the run has the cores to
    /// itself. It runs even when no interaction arrived since the last run: the active
    /// version then trains longer on what it has seen.
    pub async fn flush_with(&self, length: RunLength) -> anyhow::Result<StepOutcome> {
        self.step_if(|_| true, Some(length)).await
    }

    async fn step_if(
        &self,
        due: impl Fn(u64) -> bool,
        length: Option<RunLength>,
    ) -> anyhow::Result<StepOutcome> {
        let last = self.store.last_trained_upto().await?;
        let (pending, upto) = self.store.labelled_interactions_after(last).await?;
        if !due(pending.max(0) as u64) {
            return Ok(StepOutcome::NotDue { pending });
        }
        if self.busy.swap(true, Ordering::SeqCst) {
            return Ok(StepOutcome::NotDue { pending });
        }
        let result = self.run(upto, pending, length).await;
        self.busy.store(false, Ordering::SeqCst);
        result
    }

    async fn run(
        &self,
        upto: i64,
        pending: i64,
        length: Option<RunLength>,
    ) -> anyhow::Result<StepOutcome> {
        let (mut rows, mut backgrounds): (Vec<_>, Vec<_>) = self
            .store
            .list_examples(&ExampleFilter::default())
            .await?
            .into_iter()
            .filter(|r| {
                r.label.interaction_id as i64 <= upto
                    && ((r.label.outcome == Outcome::Positive && r.label.rle.is_some())
                        || r.negative_window.is_some())
            })
            .partition(|r| r.label.outcome == Outcome::Positive);
        if rows.is_empty() {
            return Ok(StepOutcome::NoPositives);
        }
        uniform_subset(&mut rows, MAX_EXAMPLES, upto as u64);
        uniform_subset(&mut backgrounds, MAX_BACKGROUNDS, !(upto as u64));
        let n_backgrounds = backgrounds.len();
        rows.extend(backgrounds);
        let seen = self.store.labelled_interactions_upto(upto).await?;
        let active = self.store.active_model_version().await?;
        let init_dir = match &active {
            // A version another replica trained is fetched from the bucket first.
            Some(v) => match self.registry.local_dir(v).await {
                Ok(d) => Some(d),
                Err(e) => {
                    tracing::warn!(version = %v.version, error = %e, "the active version's files are not here: training from scratch");
                    None
                }
            },
            None => None,
        }
        .filter(|d| d.join(files::WEIGHTS).is_file());
        let parent_id = init_dir.as_ref().and(active.as_ref()).map(|v| v.id);
        let length = length.unwrap_or_else(|| RunLength {
            steps: run_steps(
                self.config.train_steps,
                self.config.train_steps_per_interaction,
                pending,
            ),
            max_seconds: None,
        });
        let loss = self.config.train_loss.clone();
        let run_id = self
            .store
            .start_training_run(&NewTrainingRun {
                parent_id,
                upto_interaction: upto,
                examples: rows.len() as i64,
                positives: (rows.len() - n_backgrounds) as i64,
                steps: length.steps as i64,
                loss: loss.clone(),
            })
            .await?;
        tracing::info!(run = run_id, examples = rows.len(), backgrounds = n_backgrounds, interactions = seen, upto, parent = ?parent_id, "training run started");
        let work = self
            .config
            .data
            .join("training")
            .join(format!("run-{run_id}"));
        let outcome = self
            .train_register(
                run_id, &rows, length, &work, init_dir, parent_id, upto, seen,
            )
            .await;
        let _ = std::fs::remove_dir_all(&work);
        match outcome {
            Ok(done) => {
                self.store
                    .finish_training_run(
                        run_id,
                        done.state,
                        Some(done.version_id),
                        &done.metrics,
                        done.message.as_deref(),
                    )
                    .await?;
                Ok(StepOutcome::Ran {
                    run: run_id,
                    state: done.state,
                    version: Some(done.version),
                })
            }
            Err(e) => {
                let msg = format!("{e:#}");
                tracing::error!(run = run_id, error = %msg, "training run failed");
                self.store
                    .finish_training_run(
                        run_id,
                        RunState::Failed,
                        None,
                        &serde_json::json!({}),
                        Some(&msg),
                    )
                    .await?;
                Ok(StepOutcome::Ran {
                    run: run_id,
                    state: RunState::Failed,
                    version: None,
                })
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    async fn train_register(
        &self,
        run_id: i64,
        rows: &[crate::store::ExampleRow],
        length: RunLength,
        work: &Path,
        init_dir: Option<PathBuf>,
        parent_id: Option<i64>,
        upto: i64,
        seen: i64,
    ) -> anyhow::Result<TrainOutcome> {
        // Decode the examples (blocking: PNG decoding of up to MAX_EXAMPLES images).
        let blobs = self.store.blobs().clone();
        let n_rows = rows.iter().filter(|r| r.negative_window.is_none()).count();
        let n_backgrounds = rows.len() - n_rows;
        let rows = rows.to_vec();
        let (replay_dirs, replay_share) =
            (self.config.replay_coco.clone(), self.config.replay_share);
        // The store's examples and the replayed sets (--replay-coco), repeated to their share
        // of the positives; with the replay's (images, repeats).
        type Data = (Arc<dyn Dataset>, Option<(usize, usize)>);
        let loading = std::time::Instant::now();
        let (data, replay) = tokio::task::spawn_blocking(move || -> anyhow::Result<Data> {
            let mut images = Vec::with_capacity(rows.len());
            // The crop around a background window without an extent: the positives' median.
            let mut extents: Vec<f64> = rows
                .iter()
                .filter_map(|r| r.label.bbox.map(|b| b[2].max(b[3])))
                .collect();
            extents.sort_by(f64::total_cmp);
            let typical = extents.get(extents.len() / 2).copied().unwrap_or(64.0);
            // Decoding is most of the loading: the rows are split in order over the cores.
            let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
            let chunk = rows.len().div_ceil(threads).max(1);
            let decoded: Vec<anyhow::Result<Vec<TrainImage>>> = std::thread::scope(|s| {
                let parts: Vec<_> = rows
                    .chunks(chunk)
                    .map(|part| {
                        let blobs = &blobs;
                        s.spawn(move || {
                            part.iter()
                                .map(|r| train_image(r, blobs, typical))
                                .collect::<anyhow::Result<Vec<_>>>()
                        })
                    })
                    .collect();
                parts
                    .into_iter()
                    .map(|h| {
                        h.join()
                            .unwrap_or_else(|_| Err(anyhow::anyhow!("a decoding thread panicked")))
                    })
                    .collect()
            });
            for part in decoded {
                images.extend(part?);
            }
            let set = TrainSet::from_images("interaction store", images);
            let mut replay: Option<TrainSet> = None;
            for d in &replay_dirs {
                let next = TrainSet::from_coco(d)
                    .with_context(|| format!("replay set {}", d.display()))?;
                replay = Some(match replay {
                    Some(r) => r.merge(next),
                    None => next,
                });
            }
            Ok(match replay {
                None => (Arc::new(set), None),
                Some(replay) => {
                    let images = replay.len();
                    let blend = Replay::new(set, replay, replay_share);
                    let repeats = blend.repeats();
                    (Arc::new(blend), Some((images, repeats)))
                }
            })
        })
        .await??;
        let load_seconds = loading.elapsed().as_secs_f64();
        tracing::info!(
            run = run_id,
            examples = data.len(),
            seconds = load_seconds,
            "training examples loaded"
        );
        let net_cfg = NetConfig::preset(&self.config.train_preset)?;
        let cfg = TrainConfig {
            steps: length.steps,
            max_seconds: length.max_seconds,
            batch: self.config.train_batch,
            loss: MaskLoss::from_name(&self.config.train_loss)?,
            seed: run_id as u64,
            // Fine-tuning: a shorter warm-up than from scratch.
            warmup: if init_dir.is_some() { 10 } else { 50 },
            ..TrainConfig::default()
        };
        let out = work.join("model");
        let opts = RunOptions {
            init: init_dir,
            force: true,
        };
        let report = tokio::task::spawn_blocking({
            let out = out.clone();
            move || train(&net_cfg, &cfg, data, &out, &opts, &mut |_| {})
        })
        .await??;
        let last = report.log.last();
        let mut metrics = serde_json::json!({
            "load_seconds": load_seconds,
            "train_seconds": report.seconds,
            "steps_trained": last.map(|e| e.step),
            "time_budget_seconds": length.max_seconds,
            "loss": last.map(|e| e.loss),
            "score_loss": last.and_then(|e| e.score_loss),
            "mask_loss": last.and_then(|e| e.mask_loss),
            "training_run": run_id,
        });
        if let Some((images, repeats)) = replay {
            metrics["replay_images"] = serde_json::json!(images);
            metrics["replay_repeats"] = serde_json::json!(repeats);
        }
        let mut state = RunState::Succeeded;
        let mut message = None;
        if let Some(coco) = self.config.validation_coco.clone() {
            let (limit, threads) = (
                self.config.validation_images,
                self.config.tract_threads.max(1),
            );
            let new_dir = out.clone();
            let old_dir = match self.store.active_model_version().await? {
                Some(v) => Some(self.registry.local_dir(&v).await?),
                None => None,
            };
            let (new_ap, old_ap) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
                let new = ap50(&validate_model(&new_dir, &coco, limit, threads)?);
                let old = match old_dir {
                    Some(d) => Some(ap50(&validate_model(&d, &coco, limit, threads)?)),
                    None => None,
                };
                Ok((new, old))
            })
            .await??;
            metrics["validation_ap50"] = serde_json::json!(new_ap);
            metrics["validation_ap50_active"] = serde_json::json!(old_ap);
            if let Some(old) = old_ap
                && new_ap < old - self.config.max_ap_drop
            {
                state = RunState::Rejected;
                message = Some(format!(
                    "validation AP@0.5 {new_ap:.3} is more than {} below the active model's {old:.3}",
                    self.config.max_ap_drop
                ));
            }
        }
        // A server that lost the lease while it trained (a network partition, a pause longer
        // than the lease) registers nothing: another server trains now.
        if !self.leads() {
            anyhow::bail!(
                "this server lost the training lease during the run; its model is not registered"
            );
        }
        let (version, loaded) = self
            .registry
            .register_dir(
                &out,
                Registration {
                    source: ModelSource::Training,
                    parent_id,
                    interactions_seen: Some(seen),
                    data: Some(serde_json::json!({
                        "positives": n_rows,
                        "background_windows": n_backgrounds,
                        "replay_images": replay.map(|r| r.0),
                        "upto_interaction": upto,
                    })),
                    metrics: metrics.clone(),
                },
            )
            .await?;
        if state == RunState::Succeeded {
            self.registry.activate_loaded(version.id, loaded).await?;
        }
        Ok(TrainOutcome {
            state,
            version_id: version.id,
            version: version.version,
            metrics,
            message,
        })
    }
}

/// One stored example as a training image: its view decoded, with its mask (a positive) or
/// the crop around its background window (a negative, `typical` its size if it has none).
fn train_image(
    r: &crate::store::ExampleRow,
    blobs: &crate::store::BlobStore,
    typical: f64,
) -> anyhow::Result<TrainImage> {
    let bytes = blobs
        .get(&r.image_sha256)?
        .with_context(|| format!("image blob {} is missing", r.image_sha256))?;
    // The stored view's size is the most its image may declare.
    let stored_limits =
        crate::imageio::PixelLimits::at_most(u64::from(r.width) * u64::from(r.height));
    let rgb = crate::imageio::decode_sniffed(&bytes, &stored_limits)
        .with_context(|| format!("decoding the image of label {}", r.label.id))?;
    if let Some(w) = r.negative_window {
        return Ok(TrainImage::background(
            format!("label-{}", r.label.id),
            &rgb,
            w,
            typical,
        ));
    }
    let rle = r.label.rle.as_ref().context("positive without a mask")?;
    let mask = Mask::from_rle(rle).with_context(|| format!("mask of label {}", r.label.id))?;
    let mut image = TrainImage::new(
        format!("label-{}", r.label.id),
        rgb,
        std::slice::from_ref(&mask),
    );
    if r.label.reason == Reason::NotHeld.as_str() {
        image = image.score_only();
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::{run_steps, uniform_subset};

    #[test]
    fn run_steps_grow_with_the_pending_interactions() {
        assert_eq!(run_steps(300, 0.0, 5000), 300, "off: always --train-steps");
        assert_eq!(
            run_steps(300, 1.0, 100),
            300,
            "never fewer than --train-steps"
        );
        assert_eq!(run_steps(300, 1.0, 1200), 1200);
        assert_eq!(run_steps(300, 0.75, 1001), 751, "rounded up");
        assert_eq!(run_steps(0, 2.0, 0), 0);
        assert_eq!(run_steps(10, 2.0, -4), 10, "no pending count below zero");
    }

    #[test]
    fn uniform_subset_keeps_an_ordered_spread_sample() {
        let mut v: Vec<u32> = (0..10_000).collect();
        uniform_subset(&mut v, 3000, 7);
        assert_eq!(v.len(), 3000);
        assert!(v.windows(2).all(|w| w[0] < w[1]), "order kept, no repeats");
        // Old examples stay: about 30 % of the first half, not none of it.
        let old = v.iter().filter(|&&x| x < 5000).count();
        assert!((1300..1700).contains(&old), "{old} of the first half");
        let mut again: Vec<u32> = (0..10_000).collect();
        uniform_subset(&mut again, 3000, 7);
        assert_eq!(v, again, "same seed, same sample");
        let mut few: Vec<u32> = (0..5).collect();
        uniform_subset(&mut few, 3000, 7);
        assert_eq!(few, vec![0, 1, 2, 3, 4]);
    }
}
