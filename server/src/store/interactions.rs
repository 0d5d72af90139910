//! Interactions, their per-camera views and labels: insert (idempotent), fetch, list with
//! filters and cursor pagination, and the labelled examples behind the COCO dataset.

use commonfate_proto::mask::Rle;
use commonfate_proto::wire::{CameraLabels, InteractionMeta, InteractionRecord, Label};
use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Sql, Store, StoreError};
use crate::label::{ExampleKind, Outcome, Reason};

/// One label to store (computed by the ingest layer).
#[derive(Debug, Clone)]
pub struct NewLabel {
    /// Pick or place.
    pub kind: ExampleKind,
    /// Positive or negative.
    pub outcome: Outcome,
    /// Why (snake_case of [`crate::label::Reason`]).
    pub reason: String,
    /// Mask area.
    pub area: u64,
    /// Mask bbox, when a component was found.
    pub bbox: Option<[f64; 4]>,
    /// Mask RLE, when a component was found.
    pub rle: Option<Rle>,
    /// Mask PNG blob, when a component was found.
    pub mask_sha256: Option<String>,
    /// Threshold used.
    pub threshold: f32,
    /// Estimated noise.
    pub noise_sigma: f32,
    /// Labeler fingerprint.
    pub labeler: String,
}

/// One camera of an interaction to store.
#[derive(Debug, Clone)]
pub struct NewView {
    /// Camera index.
    pub camera: u32,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Blob names of the three images.
    pub before_sha256: String,
    /// See `before_sha256`.
    pub lifted_sha256: String,
    /// See `before_sha256`.
    pub after_sha256: String,
    /// `image/png` or `image/jpeg`.
    pub media_type: String,
    /// Pick pixel.
    pub pick: [f64; 2],
    /// Place pixel.
    pub place: [f64; 2],
    /// Pick and place labels.
    pub labels: Vec<NewLabel>,
}

/// A validated, labelled interaction whose blobs are already durable.
#[derive(Debug, Clone)]
pub struct NewInteraction {
    /// The metadata.
    pub meta: InteractionMeta,
    /// sha256 over the canonical meta and the parts (detects key reuse with other content).
    pub content_sha256: String,
    /// Server receive time, unix ms.
    pub received_at_ms: u64,
    /// Views, one per camera.
    pub views: Vec<NewView>,
}

/// What [`Store::insert_interaction`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Inserted {
    /// A new row with this id.
    Created(u64),
    /// The key was already stored with the same content: nothing was written.
    Existing(u64),
    /// The key was already stored with different content: nothing was written.
    Conflict(u64),
}

/// Filters of [`Store::list_interactions`]; `None` = no constraint.
#[derive(Debug, Clone, Default)]
pub struct InteractionFilter {
    /// Only this robot.
    pub robot_id: Option<String>,
    /// Only interactions acting on this model version.
    pub model_version: Option<String>,
    /// Only this `background` tag.
    pub background: Option<String>,
    /// Only interactions that have this camera; also the camera `outcome` refers to (default 0).
    pub camera: Option<u32>,
    /// Only interactions whose label of `kind` on `camera` has this outcome.
    pub outcome: Option<Outcome>,
    /// Which example `outcome` refers to (default pick).
    pub kind: Option<ExampleKind>,
    /// `started_at_ms >= since_ms`.
    pub since_ms: Option<u64>,
    /// `started_at_ms < until_ms`.
    pub until_ms: Option<u64>,
    /// Only ids below this (cursor of the previous page; pages go newest first).
    pub before_id: Option<u64>,
}

/// One stored view (for serving images).
#[derive(Debug, Clone)]
pub struct ViewRow {
    /// Camera index.
    pub camera: u32,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Blob names.
    pub before_sha256: String,
    /// See `before_sha256`.
    pub lifted_sha256: String,
    /// See `before_sha256`.
    pub after_sha256: String,
    /// Media type of the images.
    pub media_type: String,
    /// Pick pixel.
    pub pick: [f64; 2],
    /// Place pixel.
    pub place: [f64; 2],
}

/// One stored label (for masks and the dataset).
#[derive(Debug, Clone)]
pub struct LabelRow {
    /// Label id (also the COCO image/annotation id of the example).
    pub id: u64,
    /// Interaction id.
    pub interaction_id: u64,
    /// Camera index.
    pub camera: u32,
    /// Pick or place.
    pub kind: ExampleKind,
    /// Positive or negative.
    pub outcome: Outcome,
    /// Why.
    pub reason: String,
    /// Mask area.
    pub area: u64,
    /// Mask bbox.
    pub bbox: Option<[f64; 4]>,
    /// Mask RLE.
    pub rle: Option<Rle>,
    /// Mask PNG blob.
    pub mask_sha256: Option<String>,
}

/// A labelled example joined with its image, for COCO.
#[derive(Debug, Clone)]
pub struct ExampleRow {
    /// The label.
    pub label: LabelRow,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// The image the mask is on (`before` for pick, `after` for place).
    pub image_sha256: String,
    /// Its media type.
    pub media_type: String,
    /// Background tag of the interaction.
    pub background: Option<String>,
    /// Robot.
    pub robot_id: String,
    /// For a pick negative of an interaction none of whose examples is positive: the
    /// window the robot acted on, now known to be background
    /// ([`crate::label::negatives`]).
    pub negative_window: Option<commonfate_proto::coco::BackgroundWindow>,
}

/// Filters of [`Store::list_examples`].
#[derive(Debug, Clone, Default)]
pub struct ExampleFilter {
    /// Only this outcome (the dataset uses positives).
    pub outcome: Option<Outcome>,
    /// Only this camera.
    pub camera: Option<u32>,
    /// Only this kind.
    pub kind: Option<ExampleKind>,
    /// Only label ids above this (pagination, ascending).
    pub after_id: Option<u64>,
    /// At most this many.
    pub limit: Option<u32>,
}

fn corrupt(e: crate::label::UnknownName) -> StoreError {
    StoreError::Corrupt(format!("stored label: {e}"))
}

/// `kind outcome reason` triples, comma separated (the labels of one interaction).
fn parse_siblings(s: &str) -> Result<Vec<(ExampleKind, Outcome, Reason)>, StoreError> {
    s.split(',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            let mut it = t.split(' ');
            let (Some(k), Some(o), Some(r)) = (it.next(), it.next(), it.next()) else {
                return Err(StoreError::Corrupt(format!("label triple {t:?}")));
            };
            let kind: ExampleKind = k.parse().map_err(corrupt)?;
            let outcome: Outcome = o.parse().map_err(corrupt)?;
            let reason: Reason = r.parse().map_err(corrupt)?;
            Ok((kind, outcome, reason))
        })
        .collect()
}

fn json_opt<T: serde::de::DeserializeOwned>(s: Option<String>) -> Result<Option<T>, StoreError> {
    s.map(|s| serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(e.to_string())))
        .transpose()
}

fn label_from_row(r: &AnyRow) -> Result<LabelRow, StoreError> {
    Ok(LabelRow {
        id: r.try_get::<i64, _>("id")? as u64,
        interaction_id: r.try_get::<i64, _>("interaction_id")? as u64,
        camera: r.try_get::<i64, _>("camera")? as u32,
        kind: r.try_get::<&str, _>("kind")?.parse().map_err(corrupt)?,
        outcome: r.try_get::<&str, _>("outcome")?.parse().map_err(corrupt)?,
        reason: r.try_get("reason")?,
        area: r.try_get::<i64, _>("area")? as u64,
        bbox: json_opt(r.try_get("bbox_json")?)?,
        rle: json_opt(r.try_get("rle_json")?)?,
        mask_sha256: r.try_get("mask_sha256")?,
    })
}

const LABEL_COLS: &str = "l.id, l.interaction_id, l.camera, l.kind, l.outcome, l.reason, l.area, \
                          l.bbox_json, l.rle_json, l.mask_sha256";

impl Store {
    /// Stores an interaction with its views and labels in one transaction, unless its
    /// idempotency key is already stored (then nothing is written). The key's unique
    /// constraint decides (`ON CONFLICT DO NOTHING`), not a read before the write, so two
    /// uploads of one key at once, to one server or to two on the same database, store it
    /// once.
    #[tracing::instrument(skip_all, fields(key = %new.meta.idempotency_key))]
    pub async fn insert_interaction(&self, new: &NewInteraction) -> Result<Inserted, StoreError> {
        let _guard = self.write_guard().await;
        // The common retry case answers without taking a write lock.
        if let Some(existing) = self.existing_key(new).await? {
            return Ok(existing);
        }
        match self.try_insert(new).await? {
            Some(id) => Ok(Inserted::Created(id)),
            // Another writer committed the key between the check and the insert.
            None => self.existing_key(new).await?.ok_or_else(|| {
                StoreError::Corrupt(format!(
                    "idempotency key {:?} conflicted but is not stored",
                    new.meta.idempotency_key
                ))
            }),
        }
    }

    async fn existing_key(&self, new: &NewInteraction) -> Result<Option<Inserted>, StoreError> {
        Ok(self
            .find_key(&new.meta.idempotency_key)
            .await?
            .map(|(id, sha)| {
                if sha == new.content_sha256 {
                    Inserted::Existing(id)
                } else {
                    Inserted::Conflict(id)
                }
            }))
    }

    /// The insert transaction; `None` when the key's unique constraint turned it away.
    async fn try_insert(&self, new: &NewInteraction) -> Result<Option<u64>, StoreError> {
        let meta = &new.meta;
        let meta_json =
            serde_json::to_string(meta).expect("InteractionMeta serialises; this is a bug");
        let now = new.received_at_ms as i64;
        let mut tx = self.begin_write().await?;
        sqlx::query(
            "INSERT INTO robots (id, first_seen_ms, last_seen_ms) VALUES ($1, $2, $2) \
             ON CONFLICT (id) DO UPDATE SET last_seen_ms = CASE \
             WHEN robots.last_seen_ms > excluded.last_seen_ms THEN robots.last_seen_ms \
             ELSE excluded.last_seen_ms END",
        )
        .bind(&meta.robot_id)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let id: Option<i64> = sqlx::query_scalar(
            "INSERT INTO interactions (idempotency_key, content_sha256, robot_id, model_version, \
             background, started_at_ms, finished_at_ms, received_at_ms, meta_json, num_cameras) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING id",
        )
        .bind(&meta.idempotency_key)
        .bind(&new.content_sha256)
        .bind(&meta.robot_id)
        .bind(&meta.model_version)
        .bind(meta.tags.get("background").cloned())
        .bind(meta.started_at_ms as i64)
        .bind(meta.finished_at_ms as i64)
        .bind(now)
        .bind(&meta_json)
        .bind(new.views.len() as i64)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(id) = id else {
            tx.rollback().await?;
            return Ok(None);
        };
        for v in &new.views {
            sqlx::query(
                "INSERT INTO views (interaction_id, camera, width, height, before_sha256, \
                 lifted_sha256, after_sha256, media_type, pick_x, pick_y, place_x, place_y) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
            )
            .bind(id)
            .bind(i64::from(v.camera))
            .bind(i64::from(v.width))
            .bind(i64::from(v.height))
            .bind(&v.before_sha256)
            .bind(&v.lifted_sha256)
            .bind(&v.after_sha256)
            .bind(&v.media_type)
            .bind(v.pick[0])
            .bind(v.pick[1])
            .bind(v.place[0])
            .bind(v.place[1])
            .execute(&mut *tx)
            .await?;
            for l in &v.labels {
                sqlx::query(
                    "INSERT INTO labels (interaction_id, camera, kind, outcome, reason, area, \
                     bbox_json, rle_json, mask_sha256, threshold, noise_sigma, labeler) \
                     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
                )
                .bind(id)
                .bind(i64::from(v.camera))
                .bind(l.kind.as_str())
                .bind(l.outcome.as_str())
                .bind(&l.reason)
                .bind(l.area as i64)
                .bind(
                    l.bbox
                        .map(|b| serde_json::to_string(&b).expect("bbox serialises")),
                )
                .bind(
                    l.rle
                        .as_ref()
                        .map(|r| serde_json::to_string(r).expect("rle serialises")),
                )
                .bind(&l.mask_sha256)
                .bind(f64::from(l.threshold))
                .bind(f64::from(l.noise_sigma))
                .bind(&l.labeler)
                .execute(&mut *tx)
                .await?;
            }
        }
        tx.commit().await?;
        Ok(Some(id as u64))
    }

    /// The id and content hash stored under an idempotency key.
    pub async fn find_key(&self, key: &str) -> Result<Option<(u64, String)>, StoreError> {
        let row =
            sqlx::query("SELECT id, content_sha256 FROM interactions WHERE idempotency_key = $1")
                .bind(key)
                .fetch_optional(&self.pool)
                .await?;
        row.map(|r| -> Result<_, StoreError> {
            Ok((r.try_get::<i64, _>(0)? as u64, r.try_get(1)?))
        })
        .transpose()
    }

    /// One interaction with its labels.
    #[tracing::instrument(skip(self))]
    pub async fn get_interaction(&self, id: u64) -> Result<Option<InteractionRecord>, StoreError> {
        let row =
            sqlx::query("SELECT id, received_at_ms, meta_json FROM interactions WHERE id = $1")
                .bind(id as i64)
                .fetch_optional(&self.pool)
                .await?;
        let Some(row) = row else { return Ok(None) };
        let mut recs = self.records_from_rows(vec![row]).await?;
        Ok(recs.pop())
    }

    async fn records_from_rows(
        &self,
        rows: Vec<AnyRow>,
    ) -> Result<Vec<InteractionRecord>, StoreError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let mut records = Vec::with_capacity(rows.len());
        for r in &rows {
            let meta: InteractionMeta = serde_json::from_str(r.try_get("meta_json")?)
                .map_err(|e| StoreError::Corrupt(format!("meta_json: {e}")))?;
            records.push(InteractionRecord {
                id: r.try_get::<i64, _>("id")? as u64,
                received_at_ms: r.try_get::<i64, _>("received_at_ms")? as u64,
                meta,
                labels: Vec::new(),
            });
        }
        let mut qb = Sql::new(format!(
            "SELECT {LABEL_COLS} FROM labels l WHERE l.interaction_id IN ("
        ));
        for (i, rec) in records.iter().enumerate() {
            if i > 0 {
                qb.push(", ");
            }
            qb.bind(rec.id as i64);
        }
        qb.push(") ORDER BY l.interaction_id, l.camera, l.kind");
        let label_rows = qb.query().fetch_all(&self.pool).await?;
        for lr in &label_rows {
            let l = label_from_row(lr)?;
            let rec = records
                .iter_mut()
                .find(|r| r.id == l.interaction_id)
                .expect("label of a fetched interaction; this is a bug");
            let wire_label = Label {
                positive: l.outcome == Outcome::Positive,
                mask_area: l.area,
                mask: l.rle.clone(),
                reason: Some(l.reason.clone()),
            };
            let pos = rec.labels.iter().position(|c| c.camera == l.camera);
            let idx = match pos {
                Some(i) => i,
                None => {
                    let empty = Label {
                        positive: false,
                        mask_area: 0,
                        mask: None,
                        reason: None,
                    };
                    rec.labels.push(CameraLabels {
                        camera: l.camera,
                        pick: empty.clone(),
                        place: empty,
                    });
                    rec.labels.len() - 1
                }
            };
            match l.kind {
                ExampleKind::Pick => rec.labels[idx].pick = wire_label,
                ExampleKind::Place => rec.labels[idx].place = wire_label,
            }
        }
        Ok(records)
    }

    /// A page of interactions, newest first, matching `filter`; `limit` at most.
    #[tracing::instrument(skip_all, fields(limit))]
    pub async fn list_interactions(
        &self,
        filter: &InteractionFilter,
        limit: u32,
    ) -> Result<Vec<InteractionRecord>, StoreError> {
        let mut qb =
            Sql::new("SELECT i.id, i.received_at_ms, i.meta_json FROM interactions i WHERE 1=1");
        if let Some(r) = &filter.robot_id {
            qb.push(" AND i.robot_id = ").bind(r.as_str());
        }
        if let Some(m) = &filter.model_version {
            qb.push(" AND i.model_version = ").bind(m.as_str());
        }
        if let Some(b) = &filter.background {
            qb.push(" AND i.background = ").bind(b.as_str());
        }
        if let Some(s) = filter.since_ms {
            qb.push(" AND i.started_at_ms >= ").bind(s as i64);
        }
        if let Some(u) = filter.until_ms {
            qb.push(" AND i.started_at_ms < ").bind(u as i64);
        }
        if let Some(c) = filter.before_id {
            qb.push(" AND i.id < ").bind(c as i64);
        }
        if let Some(cam) = filter.camera {
            qb.push(
                " AND EXISTS (SELECT 1 FROM views v WHERE v.interaction_id = i.id AND v.camera = ",
            )
            .bind(i64::from(cam))
            .push(")");
        }
        if let Some(o) = filter.outcome {
            let cam = filter.camera.unwrap_or(0);
            let kind = filter.kind.unwrap_or(ExampleKind::Pick);
            qb.push(
                " AND EXISTS (SELECT 1 FROM labels l WHERE l.interaction_id = i.id AND l.camera = ",
            )
            .bind(i64::from(cam))
            .push(" AND l.kind = ")
            .bind(kind.as_str())
            .push(" AND l.outcome = ")
            .bind(o.as_str())
            .push(")");
        }
        qb.push(" ORDER BY i.id DESC LIMIT ").bind(i64::from(limit));
        let rows = qb.query().fetch_all(&self.pool).await?;
        self.records_from_rows(rows).await
    }

    /// One stored view.
    pub async fn get_view(&self, id: u64, camera: u32) -> Result<Option<ViewRow>, StoreError> {
        let row = sqlx::query(
            "SELECT camera, width, height, before_sha256, lifted_sha256, after_sha256, media_type, \
             pick_x, pick_y, place_x, place_y FROM views WHERE interaction_id = $1 AND camera = $2",
        )
        .bind(id as i64)
        .bind(i64::from(camera))
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| -> Result<ViewRow, StoreError> {
            Ok(ViewRow {
                camera: r.try_get::<i64, _>(0)? as u32,
                width: r.try_get::<i64, _>(1)? as u32,
                height: r.try_get::<i64, _>(2)? as u32,
                before_sha256: r.try_get(3)?,
                lifted_sha256: r.try_get(4)?,
                after_sha256: r.try_get(5)?,
                media_type: r.try_get(6)?,
                pick: [r.try_get(7)?, r.try_get(8)?],
                place: [r.try_get(9)?, r.try_get(10)?],
            })
        })
        .transpose()
    }

    /// One stored label.
    pub async fn get_label(
        &self,
        id: u64,
        camera: u32,
        kind: ExampleKind,
    ) -> Result<Option<LabelRow>, StoreError> {
        let row = sqlx::query(&format!(
            "SELECT {LABEL_COLS} FROM labels l WHERE l.interaction_id = $1 AND l.camera = $2 AND l.kind = $3"
        ))
        .bind(id as i64)
        .bind(i64::from(camera))
        .bind(kind.as_str())
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(label_from_row).transpose()
    }

    /// Labelled examples with their images, ascending by label id.
    pub async fn list_examples(
        &self,
        filter: &ExampleFilter,
    ) -> Result<Vec<ExampleRow>, StoreError> {
        let siblings = self
            .backend
            .group_concat("p.kind || ' ' || p.outcome || ' ' || p.reason");
        let mut qb = Sql::new(format!(
            "SELECT {LABEL_COLS}, v.width, v.height, v.media_type, \
             CASE l.kind WHEN 'pick' THEN v.before_sha256 ELSE v.after_sha256 END AS image_sha256, \
             i.background, i.robot_id, \
             CASE WHEN l.kind = 'pick' AND l.outcome = 'negative' THEN i.meta_json END AS negative_meta, \
             CASE WHEN l.kind = 'pick' AND l.outcome = 'negative' THEN \
               (SELECT {siblings} \
                FROM labels p WHERE p.interaction_id = l.interaction_id) END AS siblings \
             FROM labels l JOIN views v ON v.interaction_id = l.interaction_id AND v.camera = l.camera \
             JOIN interactions i ON i.id = l.interaction_id WHERE 1=1"
        ));
        if let Some(o) = filter.outcome {
            qb.push(" AND l.outcome = ").bind(o.as_str());
        }
        if let Some(c) = filter.camera {
            qb.push(" AND l.camera = ").bind(i64::from(c));
        }
        if let Some(k) = filter.kind {
            qb.push(" AND l.kind = ").bind(k.as_str());
        }
        if let Some(a) = filter.after_id {
            qb.push(" AND l.id > ").bind(a as i64);
        }
        qb.push(" ORDER BY l.id");
        if let Some(n) = filter.limit {
            qb.push(" LIMIT ").bind(i64::from(n));
        }
        let rows = qb.query().fetch_all(&self.pool).await?;
        rows.iter()
            .map(|r| -> Result<ExampleRow, StoreError> {
                let label = label_from_row(r)?;
                let siblings: Option<String> = r.try_get("siblings")?;
                let negative_window = match r.try_get::<Option<String>, _>("negative_meta")? {
                    Some(json) => {
                        let examples = parse_siblings(siblings.as_deref().unwrap_or(""))?;
                        let meta: InteractionMeta = serde_json::from_str(&json).map_err(|e| {
                            StoreError::Corrupt(format!(
                                "meta of interaction {}: {e}",
                                label.interaction_id
                            ))
                        })?;
                        crate::label::negatives::background_windows(&meta, &examples)
                            .remove(&label.camera)
                    }
                    None => None,
                };
                Ok(ExampleRow {
                    negative_window,
                    label,
                    width: r.try_get::<i64, _>("width")? as u32,
                    height: r.try_get::<i64, _>("height")? as u32,
                    image_sha256: r.try_get("image_sha256")?,
                    media_type: r.try_get("media_type")?,
                    background: r.try_get("background")?,
                    robot_id: r.try_get("robot_id")?,
                })
            })
            .collect()
    }

    /// Deletes an interaction with its views and labels (blobs stay: they are content
    /// addressed and may be shared). Returns whether it existed.
    pub async fn delete_interaction(&self, id: u64) -> Result<bool, StoreError> {
        let _guard = self.write_guard().await;
        let mut tx = self.begin_write().await?;
        // Explicit order instead of relying on cascades through the composite key.
        sqlx::query("DELETE FROM labels WHERE interaction_id = $1")
            .bind(id as i64)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM views WHERE interaction_id = $1")
            .bind(id as i64)
            .execute(&mut *tx)
            .await?;
        let n = sqlx::query("DELETE FROM interactions WHERE id = $1")
            .bind(id as i64)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        tx.commit().await?;
        Ok(n > 0)
    }

    /// Number of stored interactions.
    pub async fn count_interactions(&self) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT count(*) FROM interactions")
            .fetch_one(&self.pool)
            .await?;
        Ok(n as u64)
    }

    /// Labels by outcome: `(positive, negative)`, optionally of one camera.
    pub async fn label_outcomes(&self, camera: Option<u32>) -> Result<(u64, u64), StoreError> {
        let mut qb = Sql::new(
            "SELECT COALESCE(SUM(CASE WHEN outcome = 'positive' THEN 1 ELSE 0 END), 0) AS p, \
             COALESCE(SUM(CASE WHEN outcome = 'negative' THEN 1 ELSE 0 END), 0) AS n \
             FROM labels",
        );
        if let Some(c) = camera {
            qb.push(" WHERE camera = ").bind(i64::from(c));
        }
        let row = qb.query().fetch_one(&self.pool).await?;
        let p: i64 = row.try_get("p")?;
        let n: i64 = row.try_get("n")?;
        Ok((p as u64, n as u64))
    }

    /// Per model version acted on (`None`: random exploration): interactions, and how many
    /// of them had a positive pick label on `camera` (the robot grasped an object).
    pub async fn pick_success_by_version(
        &self,
        camera: u32,
    ) -> Result<Vec<(Option<String>, u64, u64)>, StoreError> {
        let rows = sqlx::query(
            "SELECT i.model_version AS v, COUNT(*) AS n, \
             COALESCE(SUM(CASE WHEN l.outcome = 'positive' THEN 1 ELSE 0 END), 0) AS p \
             FROM interactions i LEFT JOIN labels l \
             ON l.interaction_id = i.id AND l.camera = $1 AND l.kind = 'pick' \
             GROUP BY i.model_version ORDER BY MIN(i.id)",
        )
        .bind(i64::from(camera))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let v: Option<String> = r.try_get("v")?;
                let n: i64 = r.try_get("n")?;
                let p: i64 = r.try_get("p")?;
                Ok((v, n as u64, p as u64))
            })
            .collect()
    }

    /// Every blob name referenced by a row (images and masks), for integrity checks.
    pub async fn referenced_blobs(&self) -> Result<Vec<String>, StoreError> {
        let rows: Vec<String> = sqlx::query_scalar(
            "SELECT before_sha256 FROM views UNION SELECT lifted_sha256 FROM views \
             UNION SELECT after_sha256 FROM views \
             UNION SELECT mask_sha256 FROM labels WHERE mask_sha256 IS NOT NULL",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows)
    }

    /// All idempotency keys (for the crash test and the worker's reconciliation).
    pub async fn idempotency_keys(&self) -> Result<Vec<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT idempotency_key FROM interactions ORDER BY id")
                .fetch_all(&self.pool)
                .await?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testing::{store_pairs, stores};

    use super::super::sha256_hex;
    use crate::store::testing::interaction as new;

    #[tokio::test]
    async fn insert_is_idempotent_and_detects_conflicts() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            let a = new("k1", "r1", "wood", 1000, true);
            let Inserted::Created(id) = s.insert_interaction(&a).await.unwrap() else {
                panic!("first insert must create")
            };
            assert_eq!(
                s.insert_interaction(&a).await.unwrap(),
                Inserted::Existing(id)
            );
            let mut other = a.clone();
            other.content_sha256 = "different".into();
            assert_eq!(
                s.insert_interaction(&other).await.unwrap(),
                Inserted::Conflict(id)
            );
            assert_eq!(s.count_interactions().await.unwrap(), 1);
            let rec = s.get_interaction(id).await.unwrap().unwrap();
            assert_eq!(rec.meta, a.meta);
            assert_eq!(rec.labels.len(), 1);
            assert!(rec.labels[0].pick.positive && rec.labels[0].place.positive);
            assert_eq!(rec.labels[0].pick.mask_area, 1200);
            assert!(s.get_interaction(id + 1).await.unwrap().is_none());
        }
    }

    #[tokio::test]
    async fn a_failed_pick_is_one_background_window_at_the_hypothesis() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            let hyp = commonfate_proto::wire::ChosenHypothesis {
                id: 3,
                score: 0.7,
                bbox: [4.0, 6.0, 12.0, 8.0],
                centroid: [10.0, 10.0],
                angle_rad: 0.0,
                area: 80,
                camera: Some(0),
            };
            // Nothing moved: pick and place negative.
            let mut failed = new("k-neg", "r1", "wood", 1000, false);
            failed.meta.hypothesis = Some(hyp.clone());
            s.insert_interaction(&failed).await.unwrap();
            // Something moved on the pick but not at the place: no background window.
            let mut moved = new("k-pos", "r1", "wood", 2000, false);
            moved.meta.hypothesis = Some(hyp);
            moved.views[0].labels[0].outcome = Outcome::Positive;
            s.insert_interaction(&moved).await.unwrap();
            let rows = s.list_examples(&ExampleFilter::default()).await.unwrap();
            assert_eq!(rows.len(), 4);
            let windows: Vec<_> = rows
                .iter()
                .filter_map(|r| r.negative_window.map(|w| (r, w)))
                .collect();
            assert_eq!(windows.len(), 1, "exactly one background window");
            let (row, w) = windows[0];
            assert_eq!(row.label.kind, ExampleKind::Pick);
            assert_eq!(row.label.outcome, Outcome::Negative);
            assert_eq!(row.image_sha256, sha256_hex(b"b"), "on the before image");
            assert_eq!(w.center, [10.0, 10.0]);
            assert_eq!(w.size, Some(12.0));
            // The positive of the other interaction is untouched.
            let pos: Vec<_> = rows
                .iter()
                .filter(|r| r.label.outcome == Outcome::Positive)
                .collect();
            assert_eq!(pos.len(), 1);
            assert!(pos[0].negative_window.is_none());
        }
    }

    #[tokio::test]
    async fn list_filters_and_paginates() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            for i in 0..10u64 {
                let robot = if i % 2 == 0 { "even" } else { "odd" };
                let bg = if i < 5 { "wood" } else { "cloth" };
                s.insert_interaction(&new(
                    &format!("k{i}"),
                    robot,
                    bg,
                    1000 + i * 100,
                    i % 3 == 0,
                ))
                .await
                .unwrap();
            }
            let all = s
                .list_interactions(&InteractionFilter::default(), 100)
                .await
                .unwrap();
            assert_eq!(all.len(), 10);
            assert!(all.windows(2).all(|w| w[0].id > w[1].id), "newest first");
            let f = InteractionFilter {
                robot_id: Some("even".into()),
                ..Default::default()
            };
            assert_eq!(s.list_interactions(&f, 100).await.unwrap().len(), 5);
            let f = InteractionFilter {
                background: Some("cloth".into()),
                ..Default::default()
            };
            assert_eq!(s.list_interactions(&f, 100).await.unwrap().len(), 5);
            let f = InteractionFilter {
                outcome: Some(Outcome::Positive),
                ..Default::default()
            };
            assert_eq!(s.list_interactions(&f, 100).await.unwrap().len(), 4); // 0,3,6,9
            let f = InteractionFilter {
                since_ms: Some(1200),
                until_ms: Some(1500),
                ..Default::default()
            };
            assert_eq!(s.list_interactions(&f, 100).await.unwrap().len(), 3);
            let f = InteractionFilter {
                camera: Some(1),
                ..Default::default()
            };
            assert!(s.list_interactions(&f, 100).await.unwrap().is_empty());
            let f = InteractionFilter {
                model_version: Some("nope".into()),
                ..Default::default()
            };
            assert!(s.list_interactions(&f, 100).await.unwrap().is_empty());
            // pagination by cursor visits every row once
            let mut seen = Vec::new();
            let mut f = InteractionFilter::default();
            loop {
                let page = s.list_interactions(&f, 3).await.unwrap();
                if page.is_empty() {
                    break;
                }
                f.before_id = Some(page.last().unwrap().id);
                seen.extend(page.into_iter().map(|r| r.id));
            }
            assert_eq!(seen, all.iter().map(|r| r.id).collect::<Vec<_>>());
        }
    }

    #[tokio::test]
    async fn examples_and_blob_references() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            s.insert_interaction(&new("a", "r", "wood", 1, true))
                .await
                .unwrap();
            s.insert_interaction(&new("b", "r", "wood", 2, false))
                .await
                .unwrap();
            let pos = s
                .list_examples(&ExampleFilter {
                    outcome: Some(Outcome::Positive),
                    ..Default::default()
                })
                .await
                .unwrap();
            assert_eq!(pos.len(), 2);
            assert_eq!(
                pos[0].image_sha256,
                sha256_hex(b"b"),
                "pick mask is on before"
            );
            assert_eq!(
                pos[1].image_sha256,
                sha256_hex(b"a"),
                "place mask is on after"
            );
            let refs = s.referenced_blobs().await.unwrap();
            assert_eq!(refs.len(), 5); // 3 images shared + 2 masks
            assert_eq!(s.idempotency_keys().await.unwrap(), vec!["a", "b"]);
            let l = s
                .get_label(1, 0, ExampleKind::Place)
                .await
                .unwrap()
                .unwrap();
            assert_eq!(l.kind, ExampleKind::Place);
            assert!(s.get_view(1, 0).await.unwrap().is_some());
            assert!(s.get_view(1, 3).await.unwrap().is_none());
        }
    }

    #[tokio::test]
    async fn one_key_sent_to_two_servers_at_once_is_stored_once() {
        let dir = tempfile::tempdir().unwrap();
        for (a, b) in store_pairs(dir.path()).await {
            let item = new("same-key", "r1", "wood", 1000, true);
            let tasks: Vec<_> = (0..8)
                .map(|i| {
                    let s = if i % 2 == 0 { a.clone() } else { b.clone() };
                    let item = item.clone();
                    tokio::spawn(async move { s.insert_interaction(&item).await })
                })
                .collect();
            let mut created = Vec::new();
            let mut existing = Vec::new();
            for t in tasks {
                match t.await.unwrap().unwrap() {
                    Inserted::Created(id) => created.push(id),
                    Inserted::Existing(id) => existing.push(id),
                    Inserted::Conflict(id) => panic!("same content reported as conflict ({id})"),
                }
            }
            assert_eq!(created.len(), 1, "{:?}: created {created:?}", a.backend());
            assert_eq!(existing.len(), 7);
            assert!(existing.iter().all(|&id| id == created[0]));
            assert_eq!(a.count_interactions().await.unwrap(), 1);
            assert_eq!(b.count_interactions().await.unwrap(), 1);
            let (p, n) = b.label_outcomes(None).await.unwrap();
            assert_eq!((p, n), (2, 0), "the labels of one interaction, once");
        }
    }

    #[tokio::test]
    async fn counts_by_outcome_camera_and_version() {
        let dir = tempfile::tempdir().unwrap();
        for s in stores(dir.path()).await {
            for i in 0..5u64 {
                let mut item = new(&format!("k{i}"), "r", "wood", 100 + i, i < 2);
                if i == 4 {
                    item.meta.model_version = None;
                }
                s.insert_interaction(&item).await.unwrap();
            }
            assert_eq!(s.label_outcomes(None).await.unwrap(), (4, 6));
            assert_eq!(s.label_outcomes(Some(0)).await.unwrap(), (4, 6));
            assert_eq!(s.label_outcomes(Some(1)).await.unwrap(), (0, 0));
            let by_version = s.pick_success_by_version(0).await.unwrap();
            assert_eq!(
                by_version,
                vec![(Some("m1".to_string()), 4, 2), (None, 1, 0)],
                "{:?}",
                s.backend()
            );
            // The robot's last_seen only moves forward.
            let late = new("late", "r", "wood", 5000, true);
            s.insert_interaction(&late).await.unwrap();
            assert!(s.delete_interaction(1).await.unwrap());
            assert!(!s.delete_interaction(1).await.unwrap());
            assert_eq!(s.count_interactions().await.unwrap(), 5);
            assert!(
                s.get_label(1, 0, ExampleKind::Pick)
                    .await
                    .unwrap()
                    .is_none()
            );
        }
    }
}
