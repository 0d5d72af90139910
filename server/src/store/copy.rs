//! Copies every row of one store into another (`commonfate migrate-store`): from the
//! embedded SQLite file to PostgreSQL, or back. Ids are kept, so label ids (the COCO ids of
//! `/dataset/coco`), version names (`v<id>`) and model directories stay valid, and the blob
//! and model directories are used as they are. The destination must be empty; everything
//! is written in one transaction, so a failed copy leaves it empty.

use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Backend, Store, StoreError};

/// The type of a copied column.
#[derive(Debug, Clone, Copy)]
enum Ty {
    Int,
    Float,
    Text,
}

/// A table, in an order where every referenced row comes first, with the integer column
/// that pages through it (`None`: small, copied at once; a page is every row of the next
/// [`PAGE`] distinct values, so a key shared by several rows, like the views' interaction,
/// is never split), its row order, and whether `id` is an identity column whose sequence
/// PostgreSQL must move past the copied ids.
struct Table {
    name: &'static str,
    columns: &'static [(&'static str, Ty)],
    page_by: Option<&'static str>,
    order_by: &'static str,
    identity: bool,
}

use Ty::{Float, Int, Text};

const TABLES: &[Table] = &[
    Table {
        name: "robots",
        columns: &[("id", Text), ("first_seen_ms", Int), ("last_seen_ms", Int)],
        page_by: None,
        order_by: "",
        identity: false,
    },
    Table {
        name: "interactions",
        columns: &[
            ("id", Int),
            ("idempotency_key", Text),
            ("content_sha256", Text),
            ("robot_id", Text),
            ("model_version", Text),
            ("background", Text),
            ("started_at_ms", Int),
            ("finished_at_ms", Int),
            ("received_at_ms", Int),
            ("meta_json", Text),
            ("num_cameras", Int),
        ],
        page_by: Some("id"),
        order_by: "id",
        identity: true,
    },
    Table {
        name: "views",
        columns: &[
            ("interaction_id", Int),
            ("camera", Int),
            ("width", Int),
            ("height", Int),
            ("before_sha256", Text),
            ("lifted_sha256", Text),
            ("after_sha256", Text),
            ("media_type", Text),
            ("pick_x", Float),
            ("pick_y", Float),
            ("place_x", Float),
            ("place_y", Float),
        ],
        page_by: Some("interaction_id"),
        order_by: "interaction_id, camera",
        identity: false,
    },
    Table {
        name: "labels",
        columns: &[
            ("id", Int),
            ("interaction_id", Int),
            ("camera", Int),
            ("kind", Text),
            ("outcome", Text),
            ("reason", Text),
            ("area", Int),
            ("bbox_json", Text),
            ("rle_json", Text),
            ("mask_sha256", Text),
            ("threshold", Float),
            ("noise_sigma", Float),
            ("labeler", Text),
        ],
        page_by: Some("id"),
        order_by: "id",
        identity: true,
    },
    Table {
        name: "model_versions",
        columns: &[
            ("id", Int),
            ("source", Text),
            ("parent_id", Int),
            ("created_at_ms", Int),
            ("dir", Text),
            ("config_json", Text),
            ("interactions_seen", Int),
            ("data_json", Text),
            ("metrics_json", Text),
            ("onnx_sha256", Text),
            ("files_json", Text),
        ],
        page_by: Some("id"),
        order_by: "id",
        identity: true,
    },
    Table {
        name: "active_model",
        columns: &[
            ("singleton", Int),
            ("version_id", Int),
            ("activated_at_ms", Int),
        ],
        page_by: None,
        order_by: "",
        identity: false,
    },
    Table {
        name: "training_runs",
        columns: &[
            ("id", Int),
            ("state", Text),
            ("started_at_ms", Int),
            ("finished_at_ms", Int),
            ("parent_id", Int),
            ("result_id", Int),
            ("upto_interaction", Int),
            ("examples", Int),
            ("positives", Int),
            ("steps", Int),
            ("loss", Text),
            ("metrics_json", Text),
            ("message", Text),
        ],
        page_by: Some("id"),
        order_by: "id",
        identity: true,
    },
];

/// Distinct key values per page of a paged table.
const PAGE: i64 = 500;

/// Rows copied, per table, in copy order.
pub type CopyCounts = Vec<(&'static str, u64)>;

enum Value {
    Int(Option<i64>),
    Float(Option<f64>),
    Text(Option<String>),
}

fn read(row: &AnyRow, columns: &[(&str, Ty)]) -> Result<Vec<Value>, StoreError> {
    columns
        .iter()
        .enumerate()
        .map(|(i, (_, ty))| {
            Ok(match ty {
                Int => Value::Int(row.try_get(i)?),
                Float => Value::Float(row.try_get(i)?),
                Text => Value::Text(row.try_get(i)?),
            })
        })
        .collect()
}

impl Store {
    /// The rows of `t` whose `key` is among the next [`PAGE`] distinct values above
    /// `after`, in `t.order_by`; `None` when there are no more.
    async fn next_page(
        &self,
        t: &Table,
        key: &str,
        cols: &str,
        after: i64,
    ) -> Result<Option<Vec<AnyRow>>, StoreError> {
        let upper: Option<i64> = sqlx::query_scalar(&format!(
            "SELECT MAX({key}) FROM (SELECT DISTINCT {key} FROM {0} WHERE {key} > $1 \
             ORDER BY {key} LIMIT $2) AS page",
            t.name
        ))
        .bind(after)
        .bind(PAGE)
        .fetch_one(&self.pool)
        .await?;
        let Some(upper) = upper else {
            return Ok(None);
        };
        let rows = sqlx::query(&format!(
            "SELECT {cols} FROM {} WHERE {key} > $1 AND {key} <= $2 ORDER BY {}",
            t.name, t.order_by
        ))
        .bind(after)
        .bind(upper)
        .fetch_all(&self.pool)
        .await?;
        Ok(Some(rows))
    }

    /// Rows per table of the store (the tables [`Store::copy_into`] copies).
    pub async fn table_counts(&self) -> Result<CopyCounts, StoreError> {
        let mut out = Vec::new();
        for t in TABLES {
            let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {}", t.name))
                .fetch_one(&self.pool)
                .await?;
            out.push((t.name, n as u64));
        }
        Ok(out)
    }

    /// Copies every row of `self` into `dest`, which must hold no rows, keeping ids.
    /// `progress` is called after every page with the table and the rows copied from it
    /// so far. Returns the rows copied per table.
    pub async fn copy_into(
        &self,
        dest: &Store,
        mut progress: impl FnMut(&str, u64),
    ) -> Result<CopyCounts, StoreError> {
        let occupied: Vec<String> = dest
            .table_counts()
            .await?
            .into_iter()
            .filter(|(_, n)| *n > 0)
            .map(|(t, n)| format!("{t}: {n}"))
            .collect();
        if !occupied.is_empty() {
            return Err(StoreError::NotEmpty(occupied.join(", ")));
        }
        let _guard = dest.write_guard().await;
        let mut tx = dest.begin_write().await?;
        let mut counts = Vec::new();
        for t in TABLES {
            let names: Vec<&str> = t.columns.iter().map(|(n, _)| *n).collect();
            let cols = names.join(", ");
            let placeholders: Vec<String> = (1..=names.len()).map(|i| format!("${i}")).collect();
            let insert = format!(
                "INSERT INTO {} ({cols}) VALUES ({})",
                t.name,
                placeholders.join(", ")
            );
            let mut copied = 0u64;
            let mut after = i64::MIN;
            loop {
                let rows = match t.page_by {
                    Some(key) => match self.next_page(t, key, &cols, after).await? {
                        Some(rows) => rows,
                        None => break,
                    },
                    None if copied == 0 => {
                        sqlx::query(&format!("SELECT {cols} FROM {}", t.name))
                            .fetch_all(&self.pool)
                            .await?
                    }
                    None => Vec::new(),
                };
                if rows.is_empty() {
                    break;
                }
                for row in &rows {
                    let mut q = sqlx::query(&insert);
                    for v in read(row, t.columns)? {
                        q = match v {
                            Value::Int(v) => q.bind(v),
                            Value::Float(v) => q.bind(v),
                            Value::Text(v) => q.bind(v),
                        };
                    }
                    q.execute(&mut *tx).await?;
                }
                copied += rows.len() as u64;
                if let Some(key) = t.page_by {
                    after = rows
                        .last()
                        .map(|r| r.try_get::<i64, _>(key))
                        .transpose()?
                        .unwrap_or(after);
                }
                progress(t.name, copied);
                if t.page_by.is_none() {
                    break;
                }
            }
            if t.identity && dest.backend == Backend::Postgres {
                // The next generated id follows the copied ones.
                sqlx::query(&format!(
                    "SELECT setval(pg_get_serial_sequence('{0}', 'id'), \
                     COALESCE((SELECT MAX(id) FROM {0}), 0) + 1, false)",
                    t.name
                ))
                .execute(&mut *tx)
                .await?;
            }
            counts.push((t.name, copied));
        }
        tx.commit().await?;
        Ok(counts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testing::{interaction, stores};
    use crate::store::{Inserted, ModelSource, NewModelVersion, NewTrainingRun, RunState};

    #[tokio::test]
    async fn a_copy_keeps_every_row_and_id_and_new_ids_follow_the_copied_ones() {
        let dir = tempfile::tempdir().unwrap();
        let src = Store::open(&dir.path().join("source")).await.unwrap();
        for i in 0..7u64 {
            src.insert_interaction(&interaction(
                &format!("k{i}"),
                "r",
                "wood",
                10 + i,
                i % 2 == 0,
            ))
            .await
            .unwrap();
        }
        // A gap in the ids, as deletes leave.
        assert!(src.delete_interaction(3).await.unwrap());
        let version = |dir: &str, parent| NewModelVersion {
            source: ModelSource::Training,
            parent_id: parent,
            dir: dir.into(),
            config: serde_json::json!({}),
            interactions_seen: None,
            data: None,
            metrics: serde_json::json!({"ap": 0.5}),
            onnx_sha256: "x".into(),
            files: [("config.json".to_string(), "y".to_string())].into(),
        };
        let v1 = src.insert_model_version(&version("a", None)).await.unwrap();
        let v2 = src
            .insert_model_version(&version("b", Some(v1)))
            .await
            .unwrap();
        src.set_active_model(v2).await.unwrap();
        let run = src
            .start_training_run(&NewTrainingRun {
                parent_id: Some(v1),
                upto_interaction: 7,
                examples: 6,
                positives: 4,
                steps: 3,
                loss: "rsl".into(),
            })
            .await
            .unwrap();
        src.finish_training_run(
            run,
            RunState::Succeeded,
            Some(v2),
            &serde_json::json!({}),
            None,
        )
        .await
        .unwrap();
        let want = src.table_counts().await.unwrap();
        assert_eq!(want[0], ("robots", 1));
        assert_eq!(want[1], ("interactions", 6));

        for dest in stores(&dir.path().join("dest")).await {
            let mut pages = 0;
            let copied = src.copy_into(&dest, |_, _| pages += 1).await.unwrap();
            assert_eq!(copied, want, "{:?}", dest.backend());
            assert!(pages >= TABLES.len());
            assert_eq!(dest.table_counts().await.unwrap(), want);
            for id in [1, 2, 4, 7] {
                let (a, b) = (
                    src.get_interaction(id).await.unwrap().unwrap(),
                    dest.get_interaction(id).await.unwrap().unwrap(),
                );
                assert_eq!(
                    (a.id, a.meta, a.received_at_ms),
                    (b.id, b.meta, b.received_at_ms)
                );
                assert_eq!(a.labels.len(), b.labels.len());
            }
            assert!(dest.get_interaction(3).await.unwrap().is_none());
            let ex_src = src.list_examples(&Default::default()).await.unwrap();
            let ex_dest = dest.list_examples(&Default::default()).await.unwrap();
            assert_eq!(
                ex_src
                    .iter()
                    .map(|e| (e.label.id, e.label.rle.clone()))
                    .collect::<Vec<_>>(),
                ex_dest
                    .iter()
                    .map(|e| (e.label.id, e.label.rle.clone()))
                    .collect::<Vec<_>>()
            );
            let active = dest.active_model_version().await.unwrap().unwrap();
            assert_eq!((active.id, active.parent.as_deref()), (v2, Some("v1")));
            assert_eq!(
                dest.list_training_runs(5).await.unwrap()[0]
                    .result
                    .as_deref(),
                Some("v2")
            );
            // New rows get ids after the copied ones.
            let next = dest
                .insert_interaction(&interaction("new", "r", "wood", 99, true))
                .await
                .unwrap();
            assert_eq!(next, Inserted::Created(8), "{:?}", dest.backend());
            assert_eq!(
                dest.insert_model_version(&version("c", None))
                    .await
                    .unwrap(),
                v2 + 1
            );
            // A second copy into the now non-empty store is refused and writes nothing.
            let before = dest.table_counts().await.unwrap();
            let err = src.copy_into(&dest, |_, _| {}).await.unwrap_err();
            assert!(matches!(err, StoreError::NotEmpty(_)), "{err}");
            assert!(err.to_string().contains("interactions: 7"), "{err}");
            assert_eq!(dest.table_counts().await.unwrap(), before);
        }
    }
}
