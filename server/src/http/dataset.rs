//! `GET /dataset/coco`: the self-labelled examples as a COCO instances dataset, images by URL.
//!
//! Each labelled example is one COCO image (the `before` image for a pick, the `after` image
//! for a place) whose id is the label id; positives carry one annotation with the same id.

use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::routing::get;
use axum::{Json, Router};
use commonfate_proto::coco::{CocoAnnotation, CocoCategory, CocoDataset, CocoImage};
use serde::Deserialize;
use utoipa::IntoParams;

use crate::error::ApiError;
use crate::http::auth::ReadAccess;
use crate::http::{AppState, ErrorDoc};
use crate::label::{ExampleKind, Outcome, Reason};
use crate::store::{ExampleFilter, ExampleRow};

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new().route("/dataset/coco", get(coco))
}

/// Query of `GET /dataset/coco`.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct CocoQuery {
    /// Only this camera.
    pub camera: Option<u32>,
    /// `pick` or `place` examples only.
    pub kind: Option<String>,
    /// Also list negative examples (images without annotations; failed picks carry their
    /// `negative_windows`).
    #[serde(default)]
    pub include_negatives: bool,
    /// Also list the failed picks' images with their `negative_windows` (the negatives a
    /// training run uses), but no other negative.
    #[serde(default)]
    pub background_windows: bool,
}

/// Which examples a COCO export holds.
#[derive(Debug, Clone, Default)]
pub struct CocoSelection {
    /// Only this camera.
    pub camera: Option<u32>,
    /// Only this kind.
    pub kind: Option<ExampleKind>,
    /// Include negatives as images without annotations.
    pub include_negatives: bool,
    /// Include the negatives that carry a background window (failed picks), with it.
    pub background_windows: bool,
}

impl CocoSelection {
    /// The store filter for this selection.
    pub fn filter(&self) -> ExampleFilter {
        ExampleFilter {
            outcome: (!self.include_negatives && !self.background_windows)
                .then_some(Outcome::Positive),
            camera: self.camera,
            kind: self.kind,
            after_id: None,
            limit: None,
        }
    }

    /// Whether a listed row belongs to the selection (the store filter cannot tell which
    /// negatives carry a window).
    pub fn keeps(&self, r: &ExampleRow) -> bool {
        r.label.outcome == Outcome::Positive
            || self.include_negatives
            || (self.background_windows && r.negative_window.is_some())
    }

    /// The selected rows of the store.
    pub async fn rows(
        &self,
        store: &crate::store::Store,
    ) -> Result<Vec<ExampleRow>, crate::store::StoreError> {
        let mut rows = store.list_examples(&self.filter()).await?;
        rows.retain(|r| self.keeps(r));
        Ok(rows)
    }
}

/// Builds the dataset from example rows; `file_name(row)` names each image.
pub fn build_dataset(
    rows: &[ExampleRow],
    file_name: impl Fn(&ExampleRow) -> String,
) -> CocoDataset {
    let mut ds = CocoDataset {
        info: Some(serde_json::json!({
            "description": "commonfate self-labelled interaction examples (frame difference)",
            "version": env!("CARGO_PKG_VERSION"),
        })),
        images: Vec::with_capacity(rows.len()),
        annotations: Vec::new(),
        categories: vec![CocoCategory::object()],
    };
    for r in rows {
        ds.images.push(CocoImage {
            id: r.label.id,
            file_name: file_name(r),
            width: r.width,
            height: r.height,
            background: r.background.clone(),
            object_ids: None,
            camera: Some(r.label.camera),
            split: None,
            negative_windows: r.negative_window.into_iter().collect(),
            sha256: Some(r.image_sha256.clone()),
        });
        if r.label.outcome == Outcome::Positive
            && let (Some(rle), Some(bbox)) = (&r.label.rle, r.label.bbox)
        {
            ds.annotations.push(CocoAnnotation {
                id: r.label.id,
                image_id: r.label.id,
                category_id: 1,
                segmentation: rle.clone(),
                area: r.label.area as f64,
                bbox,
                iscrowd: 0,
                object_id: None,
                score_only: r.label.reason == Reason::NotHeld.as_str(),
            });
        }
    }
    ds
}

/// The URL path of the image an example's mask is on.
pub fn image_path(r: &ExampleRow) -> String {
    let name = r.label.kind.image_stage();
    format!(
        "/interactions/{}/cameras/{}/{}",
        r.label.interaction_id, r.label.camera, name
    )
}

/// COCO instances JSON of the self-labelled examples (positives by default); `file_name` is
/// the image URL on this server.
#[utoipa::path(get, path = "/dataset/coco", tag = "dataset", params(CocoQuery),
    responses((status = 200, description = "COCO instances dataset", body = Object), (status = 400, body = ErrorDoc)))]
#[tracing::instrument(skip_all)]
pub async fn coco(
    _auth: ReadAccess,
    State(state): State<AppState>,
    headers: HeaderMap,
    query: Result<Query<CocoQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<CocoDataset>, ApiError> {
    let Query(q) = query?;
    let kind: Option<ExampleKind> = q
        .kind
        .as_deref()
        .map(str::parse)
        .transpose()
        .map_err(|e: crate::label::UnknownName| ApiError::BadRequest(e.to_string()))?;
    let sel = CocoSelection {
        camera: q.camera,
        kind,
        include_negatives: q.include_negatives,
        background_windows: q.background_windows,
    };
    let rows = sel.rows(&state.store).await?;
    let base = headers
        .get(axum::http::header::HOST)
        .and_then(|h| h.to_str().ok())
        .filter(|h| {
            h.chars()
                .all(|c| c.is_ascii_alphanumeric() || ".-:[]".contains(c))
        })
        .map(|h| format!("http://{h}"))
        .unwrap_or_default();
    Ok(Json(build_dataset(&rows, |r| {
        format!("{base}{}", image_path(r))
    })))
}
