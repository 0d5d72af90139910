//! Model versions, the active-model pointer and training runs.
//!
//! A version's files live in `DATA/models/<dir>/`; its row is inserted only after the files
//! are durable and the model has loaded and passed the probe, so every row names a model
//! that can be served.

use std::collections::BTreeMap;

use serde::Serialize;
use sqlx::Row;
use sqlx::any::AnyRow;
use utoipa::ToSchema;

use super::{Store, StoreError};

/// How a model version came to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ModelSource {
    /// `POST /models`.
    Upload,
    /// `commonfate serve --model DIR`.
    Cli,
    /// The training scheduler.
    Training,
}

impl ModelSource {
    fn as_str(self) -> &'static str {
        match self {
            ModelSource::Upload => "upload",
            ModelSource::Cli => "cli",
            ModelSource::Training => "training",
        }
    }

    fn parse(s: &str) -> Result<Self, StoreError> {
        match s {
            "upload" => Ok(ModelSource::Upload),
            "cli" => Ok(ModelSource::Cli),
            "training" => Ok(ModelSource::Training),
            other => Err(StoreError::Corrupt(format!("model source {other:?}"))),
        }
    }
}

/// The public name of version `id` (`v<id>`), used in `/segment` answers and interactions.
pub fn version_name(id: i64) -> String {
    format!("v{id}")
}

/// Parses `v<id>` (or a bare number) back to the row id.
pub fn parse_version_name(s: &str) -> Option<i64> {
    s.strip_prefix('v')
        .unwrap_or(s)
        .parse()
        .ok()
        .filter(|&n| n > 0)
}

/// A model version to insert.
#[derive(Debug, Clone)]
pub struct NewModelVersion {
    /// Where it came from.
    pub source: ModelSource,
    /// The version it was trained from.
    pub parent_id: Option<i64>,
    /// Directory name under `DATA/models/`.
    pub dir: String,
    /// Its `config.json`.
    pub config: serde_json::Value,
    /// Labelled interactions its training data held.
    pub interactions_seen: Option<i64>,
    /// Counts of its training data.
    pub data: Option<serde_json::Value>,
    /// Metrics known at registration (validation AP, losses).
    pub metrics: serde_json::Value,
    /// sha256 over both ONNX files.
    pub onnx_sha256: String,
    /// sha256 of each file of the version's directory.
    pub files: BTreeMap<String, String>,
}

/// A stored model version.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ModelVersion {
    /// Row id.
    pub id: i64,
    /// `v<id>`: the name `/segment` answers carry.
    pub version: String,
    /// Where it came from.
    pub source: ModelSource,
    /// The version it was fine-tuned from.
    pub parent: Option<String>,
    /// Registration time, unix ms.
    pub created_at_ms: i64,
    /// Directory name under `DATA/models/`.
    pub dir: String,
    /// Network configuration.
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
    /// Labelled interactions in its training data (scheduler versions).
    pub interactions_seen: Option<i64>,
    /// Counts of its training data.
    #[schema(value_type = Option<Object>)]
    pub data: Option<serde_json::Value>,
    /// Metrics (validation AP, evaluations).
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    /// sha256 over trunk.onnx then mask.onnx.
    pub onnx_sha256: String,
    /// sha256 of each file of its directory (absent for versions registered before files
    /// were recorded). With blobs in a bucket each is a blob of that name there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub files: Option<BTreeMap<String, String>>,
    /// Whether it is the version being served.
    pub active: bool,
}

/// State of a training run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Training now.
    Running,
    /// Trained, registered and activated.
    Succeeded,
    /// Trained and registered, but kept inactive: validation AP dropped too far.
    Rejected,
    /// Failed (message says why); nothing was registered.
    Failed,
}

impl RunState {
    fn as_str(self) -> &'static str {
        match self {
            RunState::Running => "running",
            RunState::Succeeded => "succeeded",
            RunState::Rejected => "rejected",
            RunState::Failed => "failed",
        }
    }

    fn parse(s: &str) -> Result<Self, StoreError> {
        match s {
            "running" => Ok(RunState::Running),
            "succeeded" => Ok(RunState::Succeeded),
            "rejected" => Ok(RunState::Rejected),
            "failed" => Ok(RunState::Failed),
            other => Err(StoreError::Corrupt(format!("run state {other:?}"))),
        }
    }
}

/// A training run.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TrainingRun {
    /// Row id.
    pub id: i64,
    /// State.
    pub state: RunState,
    /// Start, unix ms.
    pub started_at_ms: i64,
    /// End, unix ms.
    pub finished_at_ms: Option<i64>,
    /// Version it started from.
    pub parent: Option<String>,
    /// Version it produced.
    pub result: Option<String>,
    /// Labelled interactions up to this id were in its data.
    pub upto_interaction: i64,
    /// Training images (labelled examples).
    pub examples: i64,
    /// Positive examples among them.
    pub positives: i64,
    /// Optimizer steps.
    pub steps: i64,
    /// `rsl` or `ce`.
    pub loss: String,
    /// Final losses, seconds, validation AP.
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    /// Why it failed or was rejected.
    pub message: Option<String>,
}

/// A training run to start.
#[derive(Debug, Clone)]
pub struct NewTrainingRun {
    /// Version it starts from.
    pub parent_id: Option<i64>,
    /// Last interaction id in its data.
    pub upto_interaction: i64,
    /// Examples in its data.
    pub examples: i64,
    /// Positives among them.
    pub positives: i64,
    /// Steps.
    pub steps: i64,
    /// Loss name.
    pub loss: String,
}

/// Wall-clock time, unix ms.
pub(crate) fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

fn json_col(row: &AnyRow, col: &str) -> Result<serde_json::Value, StoreError> {
    let text: String = row.try_get(col)?;
    serde_json::from_str(&text).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
}

fn opt_json_col(row: &AnyRow, col: &str) -> Result<Option<serde_json::Value>, StoreError> {
    let text: Option<String> = row.try_get(col)?;
    text.map(|t| serde_json::from_str(&t).map_err(|e| StoreError::Corrupt(format!("{col}: {e}"))))
        .transpose()
}

const VERSION_COLUMNS: &str = "m.id, m.source, m.parent_id, m.created_at_ms, m.dir, m.config_json, \
     m.interactions_seen, m.data_json, m.metrics_json, m.onnx_sha256, m.files_json, \
     CASE WHEN a.version_id IS NULL THEN 0 ELSE 1 END AS active";

fn version_from_row(row: &AnyRow) -> Result<ModelVersion, StoreError> {
    let id: i64 = row.try_get("id")?;
    let parent: Option<i64> = row.try_get("parent_id")?;
    let source: String = row.try_get("source")?;
    Ok(ModelVersion {
        id,
        version: version_name(id),
        source: ModelSource::parse(&source)?,
        parent: parent.map(version_name),
        created_at_ms: row.try_get("created_at_ms")?,
        dir: row.try_get("dir")?,
        config: json_col(row, "config_json")?,
        interactions_seen: row.try_get("interactions_seen")?,
        data: opt_json_col(row, "data_json")?,
        metrics: json_col(row, "metrics_json")?,
        onnx_sha256: row.try_get("onnx_sha256")?,
        files: opt_json_col(row, "files_json")?
            .map(serde_json::from_value)
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("files_json: {e}")))?,
        active: row.try_get::<i64, _>("active")? != 0,
    })
}

const RUN_COLUMNS: &str = "id, state, started_at_ms, finished_at_ms, parent_id, result_id, \
     upto_interaction, examples, positives, steps, loss, metrics_json, message";

fn run_from_row(row: &AnyRow) -> Result<TrainingRun, StoreError> {
    let state: String = row.try_get("state")?;
    let parent: Option<i64> = row.try_get("parent_id")?;
    let result: Option<i64> = row.try_get("result_id")?;
    Ok(TrainingRun {
        id: row.try_get("id")?,
        state: RunState::parse(&state)?,
        started_at_ms: row.try_get("started_at_ms")?,
        finished_at_ms: row.try_get("finished_at_ms")?,
        parent: parent.map(version_name),
        result: result.map(version_name),
        upto_interaction: row.try_get("upto_interaction")?,
        examples: row.try_get("examples")?,
        positives: row.try_get("positives")?,
        steps: row.try_get("steps")?,
        loss: row.try_get("loss")?,
        metrics: json_col(row, "metrics_json")?,
        message: row.try_get("message")?,
    })
}

impl Store {
    /// Registers a model version (its files must already be in place); returns its id.
    pub async fn insert_model_version(&self, v: &NewModelVersion) -> Result<i64, StoreError> {
        let _guard = self.write_guard().await;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO model_versions (source, parent_id, created_at_ms, dir, config_json, \
             interactions_seen, data_json, metrics_json, onnx_sha256, files_json) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) RETURNING id",
        )
        .bind(v.source.as_str())
        .bind(v.parent_id)
        .bind(now_ms())
        .bind(&v.dir)
        .bind(v.config.to_string())
        .bind(v.interactions_seen)
        .bind(v.data.as_ref().map(|d| d.to_string()))
        .bind(v.metrics.to_string())
        .bind(&v.onnx_sha256)
        .bind(serde_json::to_string(&v.files).map_err(|e| StoreError::Corrupt(e.to_string()))?)
        .fetch_one(&self.pool)
        .await?;
        Ok(id)
    }

    /// Records the files of a version registered before they were recorded.
    pub async fn set_model_files(
        &self,
        id: i64,
        files: &BTreeMap<String, String>,
    ) -> Result<(), StoreError> {
        let _guard = self.write_guard().await;
        let json = serde_json::to_string(files).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        sqlx::query("UPDATE model_versions SET files_json = $1 WHERE id = $2")
            .bind(json)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// All model versions, newest first.
    pub async fn list_model_versions(&self) -> Result<Vec<ModelVersion>, StoreError> {
        let rows = sqlx::query(&format!(
            "SELECT {VERSION_COLUMNS} FROM model_versions m \
             LEFT JOIN active_model a ON a.version_id = m.id ORDER BY m.id DESC"
        ))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(version_from_row).collect()
    }

    /// One model version.
    pub async fn get_model_version(&self, id: i64) -> Result<Option<ModelVersion>, StoreError> {
        let row = sqlx::query(&format!(
            "SELECT {VERSION_COLUMNS} FROM model_versions m \
             LEFT JOIN active_model a ON a.version_id = m.id WHERE m.id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(version_from_row).transpose()
    }

    /// The version marked active, if any.
    pub async fn active_model_version(&self) -> Result<Option<ModelVersion>, StoreError> {
        let id: Option<i64> = sqlx::query_scalar("SELECT version_id FROM active_model")
            .fetch_optional(&self.pool)
            .await?;
        match id {
            Some(id) => self.get_model_version(id).await,
            None => Ok(None),
        }
    }

    /// Marks `id` as the active version.
    pub async fn set_active_model(&self, id: i64) -> Result<(), StoreError> {
        let _guard = self.write_guard().await;
        sqlx::query(
            "INSERT INTO active_model (singleton, version_id, activated_at_ms) VALUES (1, $1, $2) \
             ON CONFLICT (singleton) DO UPDATE SET version_id = excluded.version_id, \
             activated_at_ms = excluded.activated_at_ms",
        )
        .bind(id)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Merges `patch`'s keys into the version's metrics object.
    pub async fn merge_model_metrics(
        &self,
        id: i64,
        patch: &serde_json::Value,
    ) -> Result<(), StoreError> {
        let _guard = self.write_guard().await;
        // Read, merge and write in one transaction; on PostgreSQL the row stays locked
        // until the write, so two servers merging at once do not lose a key.
        let lock = match self.backend {
            super::Backend::Postgres => " FOR UPDATE",
            super::Backend::Sqlite => "",
        };
        let mut tx = self.begin_write().await?;
        let text: Option<String> = sqlx::query_scalar(&format!(
            "SELECT metrics_json FROM model_versions WHERE id = $1{lock}"
        ))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(text) = text else {
            return Err(StoreError::Corrupt(format!("no model version {id}")));
        };
        let mut metrics: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| StoreError::Corrupt(format!("metrics_json: {e}")))?;
        if let (Some(m), Some(p)) = (metrics.as_object_mut(), patch.as_object()) {
            for (k, v) in p {
                m.insert(k.clone(), v.clone());
            }
        }
        sqlx::query("UPDATE model_versions SET metrics_json = $1 WHERE id = $2")
            .bind(metrics.to_string())
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Records the start of a training run; returns its id.
    pub async fn start_training_run(&self, r: &NewTrainingRun) -> Result<i64, StoreError> {
        let _guard = self.write_guard().await;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO training_runs (state, started_at_ms, parent_id, upto_interaction, \
             examples, positives, steps, loss) VALUES ('running', $1, $2, $3, $4, $5, $6, $7) RETURNING id",
        )
        .bind(now_ms())
        .bind(r.parent_id)
        .bind(r.upto_interaction)
        .bind(r.examples)
        .bind(r.positives)
        .bind(r.steps)
        .bind(&r.loss)
        .fetch_one(&self.pool)
        .await?;
        Ok(id)
    }

    /// Records the end of a training run.
    pub async fn finish_training_run(
        &self,
        id: i64,
        state: RunState,
        result_id: Option<i64>,
        metrics: &serde_json::Value,
        message: Option<&str>,
    ) -> Result<(), StoreError> {
        let _guard = self.write_guard().await;
        sqlx::query(
            "UPDATE training_runs SET state = $1, finished_at_ms = $2, result_id = $3, \
             metrics_json = $4, message = $5 WHERE id = $6",
        )
        .bind(state.as_str())
        .bind(now_ms())
        .bind(result_id)
        .bind(metrics.to_string())
        .bind(message)
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Marks runs left `running` by a previous process as failed (called at start-up).
    pub async fn fail_interrupted_runs(&self) -> Result<u64, StoreError> {
        let _guard = self.write_guard().await;
        let done = sqlx::query(
            "UPDATE training_runs SET state = 'failed', finished_at_ms = $1, \
             message = 'interrupted: the server stopped during the run' WHERE state = 'running'",
        )
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    /// Training runs, newest first.
    pub async fn list_training_runs(&self, limit: i64) -> Result<Vec<TrainingRun>, StoreError> {
        let rows = sqlx::query(&format!(
            "SELECT {RUN_COLUMNS} FROM training_runs ORDER BY id DESC LIMIT $1"
        ))
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(run_from_row).collect()
    }

    /// The `upto_interaction` of the latest run that did not fail (0 if none): the scheduler
    /// counts new labelled interactions from here.
    pub async fn last_trained_upto(&self) -> Result<i64, StoreError> {
        let v: Option<i64> = sqlx::query_scalar(
            "SELECT MAX(upto_interaction) FROM training_runs WHERE state != 'failed'",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(v.unwrap_or(0))
    }

    /// Interactions with at least one label and an id up to `upto`.
    pub async fn labelled_interactions_upto(&self, upto: i64) -> Result<i64, StoreError> {
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(DISTINCT interaction_id) FROM labels WHERE interaction_id <= $1",
        )
        .bind(upto)
        .fetch_one(&self.pool)
        .await?;
        Ok(n)
    }

    /// Interactions with at least one label, with id above `after` (and the largest such id).
    pub async fn labelled_interactions_after(&self, after: i64) -> Result<(i64, i64), StoreError> {
        let row = sqlx::query(
            "SELECT COUNT(DISTINCT interaction_id) AS n, MAX(interaction_id) AS upto \
             FROM labels WHERE interaction_id > $1",
        )
        .bind(after)
        .fetch_one(&self.pool)
        .await?;
        let n: i64 = row.try_get("n")?;
        let upto: Option<i64> = row.try_get("upto")?;
        Ok((n, upto.unwrap_or(after)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testing::{store_pairs, stores};

    fn version(dir: &str, parent: Option<i64>) -> NewModelVersion {
        NewModelVersion {
            source: ModelSource::Training,
            parent_id: parent,
            dir: dir.into(),
            config: serde_json::json!({"preset": "tiny"}),
            interactions_seen: Some(7),
            data: Some(serde_json::json!({"examples": 3})),
            metrics: serde_json::json!({"val_ap": 0.25}),
            onnx_sha256: format!("sha-{dir}"),
            files: BTreeMap::from([("trunk.onnx".to_string(), format!("sha-{dir}"))]),
        }
    }

    #[tokio::test]
    async fn versions_activation_metrics_and_runs() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            assert!(s.active_model_version().await.unwrap().is_none());
            let v1 = s.insert_model_version(&version("d1", None)).await.unwrap();
            let v2 = s
                .insert_model_version(&version("d2", Some(v1)))
                .await
                .unwrap();
            assert!(v2 > v1);
            assert!(
                s.insert_model_version(&version("d1", None)).await.is_err(),
                "dir is unique"
            );
            s.set_active_model(v1).await.unwrap();
            s.set_active_model(v2).await.unwrap();
            let active = s.active_model_version().await.unwrap().unwrap();
            assert_eq!((active.id, active.active), (v2, true));
            assert_eq!(active.parent, Some(version_name(v1)));
            let all = s.list_model_versions().await.unwrap();
            assert_eq!(
                all.iter().map(|v| (v.id, v.active)).collect::<Vec<_>>(),
                vec![(v2, true), (v1, false)],
                "{:?}",
                s.backend()
            );
            s.merge_model_metrics(v2, &serde_json::json!({"test_ap": 0.5}))
                .await
                .unwrap();
            let got = s.get_model_version(v2).await.unwrap().unwrap();
            assert_eq!(
                got.metrics,
                serde_json::json!({"val_ap": 0.25, "test_ap": 0.5})
            );
            assert_eq!(got.files, Some(version("d2", None).files));
            s.set_model_files(v2, &BTreeMap::from([("a".into(), "b".into())]))
                .await
                .unwrap();
            let got = s.get_model_version(v2).await.unwrap().unwrap();
            assert_eq!(got.files, Some(BTreeMap::from([("a".into(), "b".into())])));
            assert!(
                s.merge_model_metrics(999, &serde_json::json!({}))
                    .await
                    .is_err()
            );

            let run = NewTrainingRun {
                parent_id: Some(v1),
                upto_interaction: 40,
                examples: 80,
                positives: 30,
                steps: 100,
                loss: "rsl".into(),
            };
            let r1 = s.start_training_run(&run).await.unwrap();
            s.finish_training_run(
                r1,
                RunState::Succeeded,
                Some(v2),
                &serde_json::json!({"s": 1}),
                None,
            )
            .await
            .unwrap();
            let r2 = s
                .start_training_run(&NewTrainingRun {
                    upto_interaction: 90,
                    ..run.clone()
                })
                .await
                .unwrap();
            assert_eq!(s.last_trained_upto().await.unwrap(), 90);
            assert_eq!(s.fail_interrupted_runs().await.unwrap(), 1);
            assert_eq!(s.last_trained_upto().await.unwrap(), 40);
            let runs = s.list_training_runs(10).await.unwrap();
            assert_eq!(runs.len(), 2);
            assert_eq!((runs[0].id, runs[0].state), (r2, RunState::Failed));
            assert_eq!(runs[1].result, Some(version_name(v2)));
            assert_eq!(runs[1].metrics, serde_json::json!({"s": 1}));
            assert_eq!(s.labelled_interactions_upto(100).await.unwrap(), 0);
            assert_eq!(s.labelled_interactions_after(0).await.unwrap(), (0, 0));
        }
    }

    #[tokio::test]
    async fn metrics_merged_from_two_servers_at_once_keep_every_key() {
        let dir = tempfile::tempdir().unwrap();
        for (a, b) in store_pairs(dir.path()).await {
            let id = a.insert_model_version(&version("d", None)).await.unwrap();
            let tasks: Vec<_> = (0..10)
                .map(|i| {
                    let s = if i % 2 == 0 { a.clone() } else { b.clone() };
                    tokio::spawn(async move {
                        s.merge_model_metrics(id, &serde_json::json!({ format!("k{i}"): i }))
                            .await
                    })
                })
                .collect();
            for t in tasks {
                t.await.unwrap().unwrap();
            }
            let m = b.get_model_version(id).await.unwrap().unwrap().metrics;
            assert_eq!(m.as_object().unwrap().len(), 11, "{:?}: {m}", a.backend());
        }
    }
}
