//! `/interactions`: upload (multipart, idempotent), list with filters and cursor, fetch one,
//! and per-camera images, masks and overlays as PNG.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use commonfate_proto::mask::Mask;
use commonfate_proto::wire::InteractionRecord;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::error::ApiError;
use crate::http::auth::{AdminAccess, ReadAccess, WorkerAccess};
use crate::http::{AppState, ErrorDoc, RecordDoc};
use crate::ingest::{Parsed, Part};
use crate::label::ExampleKind;
use crate::store::{Inserted, InteractionFilter};

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new()
        .route(
            "/interactions",
            get(list_interactions).post(create_interaction),
        )
        .route(
            "/interactions/{id}",
            get(get_interaction).delete(delete_interaction),
        )
        .route(
            "/interactions/{id}/cameras/{camera}/{name}",
            get(get_view_image),
        )
}

/// Documentation-only shape of the multipart upload.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct UploadForm {
    /// JSON `InteractionMeta`: idempotency_key, robot_id, model_version, hypothesis,
    /// cameras [{camera, pick_px, place_px}], gripper_angle_rad, started_at_ms,
    /// finished_at_ms, tags.
    #[schema(value_type = Object)]
    meta: String,
    /// PNG/JPEG of camera c before the pick (one part per camera, named `before.<c>`).
    #[schema(value_type = String, format = Binary, rename = "before.0")]
    before_0: Vec<u8>,
    /// Object lifted, not placed (`lifted.<c>`).
    #[schema(value_type = String, format = Binary, rename = "lifted.0")]
    lifted_0: Vec<u8>,
    /// After the place (`after.<c>`).
    #[schema(value_type = String, format = Binary, rename = "after.0")]
    after_0: Vec<u8>,
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// Releases a queue place when dropped (the request finished or was cancelled).
struct QueueTicket<'a>(&'a std::sync::atomic::AtomicUsize);

impl Drop for QueueTicket<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Upload one interaction. 201 with the stored record when new; 200 with the stored record
/// when the idempotency key is known with the same content (nothing is written); 409 when
/// the key is known with different content.
#[utoipa::path(post, path = "/interactions", tag = "interactions",
    request_body(content = UploadForm, content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "stored", body = RecordDoc),
        (status = 200, description = "already stored (same idempotency key)", body = RecordDoc),
        (status = 400, body = ErrorDoc), (status = 401, body = ErrorDoc), (status = 403, body = ErrorDoc),
        (status = 409, body = ErrorDoc), (status = 413, body = ErrorDoc), (status = 415, body = ErrorDoc),
        (status = 422, body = ErrorDoc), (status = 429, body = ErrorDoc)),
    security(("bearer" = [])))]
#[tracing::instrument(skip_all, fields(key = tracing::field::Empty, id = tracing::field::Empty, outcome = tracing::field::Empty))]
pub async fn create_interaction(
    _auth: WorkerAccess,
    State(state): State<AppState>,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<Response, ApiError> {
    let started = Instant::now();
    let result = upload(&state, multipart).await;
    let status = match &result {
        Ok((s, _)) if *s == StatusCode::CREATED => "created",
        Ok(_) => "duplicate",
        Err(_) => "rejected",
    };
    metrics::counter!("commonfate_uploads_total", "status" => status).increment(1);
    metrics::histogram!("commonfate_upload_duration_seconds", "status" => status)
        .record(started.elapsed().as_secs_f64());
    if let Err(e) = &result {
        tracing::info!(error = %e, "upload rejected");
    }
    let (code, record) = result?;
    Ok((code, Json(record)).into_response())
}

async fn upload(
    state: &AppState,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<(StatusCode, InteractionRecord), ApiError> {
    let mut multipart = multipart?;
    // Admission: at most `ingest_queue + ingest_concurrency` uploads in the server at once
    // (arriving, waiting or in progress); beyond that, 429 rather than a queue that grows
    // without bound.
    let waiting = state.ingest_waiting.fetch_add(1, Ordering::SeqCst);
    let _ticket = QueueTicket(&state.ingest_waiting);
    if waiting >= state.config.ingest_queue + state.config.ingest_concurrency {
        return Err(ApiError::Overloaded(
            "too many uploads in progress, retry later".into(),
        ));
    }
    // The body next: a client that stalls mid-body holds a receiving place (at most
    // `ingest_receiving` of them, and never longer than `body_idle_secs` without a byte),
    // not one of the processing slots every other robot needs.
    let receiving = state.ingest_receiving.fetch_add(1, Ordering::SeqCst);
    let receive_ticket = QueueTicket(&state.ingest_receiving);
    if receiving >= state.config.ingest_receiving {
        return Err(ApiError::Overloaded(
            "too many uploads arriving at once, retry later".into(),
        ));
    }
    let idle = Duration::from_secs(state.config.body_idle_secs.max(1));
    let stalled = || {
        ApiError::Timeout(format!(
            "the upload body sent nothing for {} s",
            idle.as_secs()
        ))
    };
    let mut parts = Vec::new();
    while let Some(mut field) = tokio::time::timeout(idle, multipart.next_field())
        .await
        .map_err(|_| stalled())??
    {
        let name = field
            .name()
            .ok_or_else(|| ApiError::BadRequest("multipart part without a name".into()))?
            .to_string();
        let content_type = field.content_type().map(str::to_string);
        let mut bytes = Vec::new();
        while let Some(chunk) = tokio::time::timeout(idle, field.chunk())
            .await
            .map_err(|_| stalled())??
        {
            bytes.extend_from_slice(&chunk);
        }
        parts.push(Part {
            name,
            content_type,
            bytes: Bytes::from(bytes),
        });
    }
    drop(receive_ticket);
    let _permit = state
        .ingest_slots
        .acquire()
        .await
        .map_err(|_| ApiError::NotReady("shutting down".into()))?;

    let limits = state.limits.clone();
    let parsed = blocking(move || Parsed::parse(parts, &limits)).await??;
    let span = tracing::Span::current();
    span.record("key", parsed.meta.idempotency_key.as_str());

    // A re-send costs only the hashing above.
    if let Some((id, sha)) = state.store.find_key(&parsed.meta.idempotency_key).await? {
        return existing(state, id, sha == parsed.content_sha256).await;
    }

    let limits = state.limits.clone();
    let cfg = state.label_config.clone();
    let blob_store = state.store.blobs().clone();
    let prepared = blocking(move || -> Result<_, ApiError> {
        let prepared = parsed.label(&limits, &cfg)?;
        let blobs: Vec<(&str, &[u8])> = prepared
            .blobs
            .iter()
            .map(|(n, b)| (n.as_str(), b.as_ref()))
            .collect();
        blob_store
            .put_many(&blobs)
            .map_err(|e| ApiError::Internal(e.into()))?;
        Ok(prepared)
    })
    .await??;
    for s in &prepared.label_seconds {
        metrics::histogram!("commonfate_label_duration_seconds").record(*s);
    }
    let mut new = prepared.interaction;
    new.received_at_ms = now_ms();
    match state.store.insert_interaction(&new).await? {
        Inserted::Created(id) => {
            for v in &new.views {
                for l in &v.labels {
                    metrics::counter!("commonfate_labels_total",
                        "kind" => l.kind.as_str(), "outcome" => l.outcome.as_str())
                    .increment(1);
                }
            }
            span.record("id", id);
            // Wakes the training scheduler: a run may now be due.
            state.ingested.notify_one();
            let rec = state.store.get_interaction(id).await?.ok_or_else(|| {
                ApiError::Internal(anyhow::anyhow!("row {id} vanished after insert"))
            })?;
            if let Some(l) = rec.labels.first() {
                span.record(
                    "outcome",
                    if l.pick.positive {
                        "positive"
                    } else {
                        "negative"
                    },
                );
            }
            Ok((StatusCode::CREATED, rec))
        }
        // A concurrent upload of the same key won the race.
        Inserted::Existing(id) => existing(state, id, true).await,
        Inserted::Conflict(id) => existing(state, id, false).await,
    }
}

async fn existing(
    state: &AppState,
    id: u64,
    same: bool,
) -> Result<(StatusCode, InteractionRecord), ApiError> {
    if !same {
        return Err(ApiError::Conflict(format!(
            "idempotency key already used by interaction {id} with different content"
        )));
    }
    let rec = state
        .store
        .get_interaction(id)
        .await?
        .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("row {id} vanished")))?;
    Ok((StatusCode::OK, rec))
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    // CPU work (hashing, decoding, labeling) and fsyncs stay off the async workers.
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(f))
        .await
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("ingest task failed: {e}")))
}

/// Query of `GET /interactions`.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// `positive` or `negative`: the label of `kind` on `camera` (default camera 0, pick).
    pub label: Option<String>,
    /// `pick` (default) or `place`: which example `label` refers to.
    pub kind: Option<String>,
    /// Only this robot.
    pub robot: Option<String>,
    /// Only interactions having this camera (and the camera `label` refers to).
    pub camera: Option<u32>,
    /// Only interactions that acted on this model version.
    pub model_version: Option<String>,
    /// Only this `background` tag.
    pub background: Option<String>,
    /// Started at or after: unix ms or RFC 3339.
    pub since: Option<String>,
    /// Started before: unix ms or RFC 3339.
    pub until: Option<String>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
    /// Page size, 1..=500 (default 50).
    pub limit: Option<u32>,
}

/// A page of interactions, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct InteractionPage {
    /// The interactions.
    #[schema(value_type = Vec<RecordDoc>)]
    pub items: Vec<InteractionRecord>,
    /// Pass as `cursor` for the next page; absent on the last page.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

/// Parses a time as unix ms or RFC 3339.
pub fn parse_time(field: &str, s: &str) -> Result<u64, ApiError> {
    if let Ok(ms) = s.parse::<u64>() {
        return Ok(ms);
    }
    let t = time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339)
        .map_err(|e| ApiError::BadRequest(format!("{field}: not unix ms or RFC 3339 ({e})")))?;
    let ms = t.unix_timestamp_nanos() / 1_000_000;
    u64::try_from(ms).map_err(|_| ApiError::BadRequest(format!("{field}: before 1970")))
}

fn bad_name(e: crate::label::UnknownName) -> ApiError {
    ApiError::BadRequest(e.to_string())
}

/// List interactions, newest first, with filters and cursor pagination.
#[utoipa::path(get, path = "/interactions", tag = "interactions", params(ListQuery),
    responses((status = 200, body = InteractionPage), (status = 400, body = ErrorDoc), (status = 401, body = ErrorDoc)))]
#[tracing::instrument(skip_all)]
pub async fn list_interactions(
    _auth: ReadAccess,
    State(state): State<AppState>,
    query: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<InteractionPage>, ApiError> {
    let Query(q) = query?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=500).contains(&limit) {
        return Err(ApiError::BadRequest("limit must be in 1..=500".into()));
    }
    let filter = InteractionFilter {
        robot_id: q.robot,
        model_version: q.model_version,
        background: q.background,
        camera: q.camera,
        outcome: q
            .label
            .as_deref()
            .map(str::parse)
            .transpose()
            .map_err(bad_name)?,
        kind: q
            .kind
            .as_deref()
            .map(str::parse)
            .transpose()
            .map_err(bad_name)?,
        since_ms: q
            .since
            .as_deref()
            .map(|s| parse_time("since", s))
            .transpose()?,
        until_ms: q
            .until
            .as_deref()
            .map(|s| parse_time("until", s))
            .transpose()?,
        before_id: q
            .cursor
            .as_deref()
            .map(|c| {
                c.parse::<u64>()
                    .map_err(|_| ApiError::BadRequest("invalid cursor".into()))
            })
            .transpose()?,
    };
    let items = state.store.list_interactions(&filter, limit).await?;
    let next_cursor = (items.len() == limit as usize)
        .then(|| items.last().map(|r| r.id.to_string()))
        .flatten();
    Ok(Json(InteractionPage { items, next_cursor }))
}

/// One interaction with its labels.
#[utoipa::path(get, path = "/interactions/{id}", tag = "interactions",
    params(("id" = u64, Path, description = "interaction id")),
    responses((status = 200, body = RecordDoc), (status = 404, body = ErrorDoc)))]
#[tracing::instrument(skip_all, fields(id = tracing::field::Empty))]
pub async fn get_interaction(
    _auth: ReadAccess,
    State(state): State<AppState>,
    path: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<InteractionRecord>, ApiError> {
    let Path(id) = path.map_err(|e| ApiError::NotFound(e.body_text()))?;
    tracing::Span::current().record("id", id);
    state
        .store
        .get_interaction(id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("no interaction {id}")))
}

/// Delete one interaction and its labels (admin; e.g. a known-bad recording).
#[utoipa::path(delete, path = "/interactions/{id}", tag = "interactions",
    params(("id" = u64, Path, description = "interaction id")),
    responses((status = 204), (status = 401, body = ErrorDoc), (status = 403, body = ErrorDoc), (status = 404, body = ErrorDoc)),
    security(("bearer" = [])))]
#[tracing::instrument(skip_all)]
pub async fn delete_interaction(
    _auth: AdminAccess,
    State(state): State<AppState>,
    path: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<StatusCode, ApiError> {
    let Path(id) = path.map_err(|e| ApiError::NotFound(e.body_text()))?;
    if state.store.delete_interaction(id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!("no interaction {id}")))
    }
}

/// The images of one camera of an interaction: `before`, `lifted`, `after` (as uploaded),
/// `pick_mask` / `place_mask` (PNG, 255 = object) and `pick_overlay` / `place_overlay`
/// (the image the mask is on, mask tinted green, the pick/place pixel marked red).
#[utoipa::path(get, path = "/interactions/{id}/cameras/{camera}/{name}", tag = "interactions",
    params(("id" = u64, Path), ("camera" = u32, Path),
        ("name" = String, Path, description = "before | lifted | after | pick_mask | place_mask | pick_overlay | place_overlay")),
    responses((status = 200, content_type = "image/png", body = Vec<u8>), (status = 404, body = ErrorDoc)))]
#[tracing::instrument(skip_all)]
pub async fn get_view_image(
    _auth: ReadAccess,
    State(state): State<AppState>,
    path: Result<Path<(u64, u32, String)>, axum::extract::rejection::PathRejection>,
) -> Result<Response, ApiError> {
    let Path((id, camera, name)) = path.map_err(|e| ApiError::NotFound(e.body_text()))?;
    let view = state
        .store
        .get_view(id, camera)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no camera {camera} in interaction {id}")))?;
    let blob = |sha: String| {
        let blobs = state.store.blobs().clone();
        async move {
            let name = sha.clone();
            blocking(move || blobs.get(&name))
                .await?
                .map_err(|e| ApiError::Internal(e.into()))?
                .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("blob {sha} missing")))
        }
    };
    let (image_sha, kind, overlay) = match name.as_str() {
        "before" => (view.before_sha256.clone(), None, false),
        "lifted" => (view.lifted_sha256.clone(), None, false),
        "after" => (view.after_sha256.clone(), None, false),
        "pick_mask" => (view.before_sha256.clone(), Some(ExampleKind::Pick), false),
        "place_mask" => (view.after_sha256.clone(), Some(ExampleKind::Place), false),
        "pick_overlay" => (view.before_sha256.clone(), Some(ExampleKind::Pick), true),
        "place_overlay" => (view.after_sha256.clone(), Some(ExampleKind::Place), true),
        other => return Err(ApiError::NotFound(format!("no image {other:?}"))),
    };
    let Some(kind) = kind else {
        let bytes = blob(image_sha).await?;
        return Ok(image_response(bytes));
    };
    let label = state
        .store
        .get_label(id, camera, kind)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no {} label", kind.as_str())))?;
    let mask = match &label.rle {
        Some(rle) => Mask::from_rle(rle)
            .map_err(|e| ApiError::Internal(anyhow::anyhow!("stored rle: {e}")))?,
        None => Mask::new(view.width, view.height),
    };
    if !overlay {
        if let Some(sha) = label.mask_sha256 {
            return Ok(image_response(blob(sha).await?));
        }
        let png = blocking(move || crate::ingest::mask_png(&mask)).await?;
        return Ok(image_response(png));
    }
    let base = blob(image_sha).await?;
    let point = match kind {
        ExampleKind::Pick => view.pick,
        ExampleKind::Place => view.place,
    };
    let (w, h) = (view.width, view.height);
    let png = blocking(move || overlay_png(&base, (w, h), &mask, point))
        .await?
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("overlay: {e}")))?;
    Ok(image_response(png))
}

fn image_response(bytes: Vec<u8>) -> Response {
    let ct = match image::guess_format(&bytes) {
        Ok(image::ImageFormat::Jpeg) => "image/jpeg",
        _ => "image/png",
    };
    (
        [
            (header::CONTENT_TYPE, ct),
            (header::CACHE_CONTROL, "public, max-age=31536000, immutable"),
        ],
        bytes,
    )
        .into_response()
}

/// The image with the mask tinted green and a red cross at `point`.
fn overlay_png(
    base: &[u8],
    (width, height): (u32, u32),
    mask: &Mask,
    point: [f64; 2],
) -> Result<Vec<u8>, crate::imageio::DecodeError> {
    // The stored view's own size is the most its image may declare.
    let limits = crate::imageio::PixelLimits::at_most(u64::from(width) * u64::from(height));
    let mut img = crate::imageio::decode_sniffed(base, &limits)?;
    let (w, h) = img.dimensions();
    for y in 0..h.min(mask.height()) {
        for x in 0..w.min(mask.width()) {
            if mask.get(x, y) {
                let p = img.get_pixel_mut(x, y);
                p.0 = [p.0[0] / 2, p.0[1] / 2 + 127, p.0[2] / 2];
            }
        }
    }
    let (px, py) = (point[0] as i64, point[1] as i64);
    for d in -6i64..=6 {
        for (x, y) in [(px + d, py), (px, py + d)] {
            if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
                img.put_pixel(x as u32, y as u32, image::Rgb([255, 0, 0]));
            }
        }
    }
    Ok(commonfate_proto::png::encode_raw(
        img.as_raw(),
        w,
        h,
        image::ExtendedColorType::Rgb8,
    ))
}
