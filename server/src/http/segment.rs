//! `POST /segment`: object hypotheses for one PNG or JPEG image, from the active model.

use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::{Query, State};
use axum::http::{HeaderMap, header};
use axum::routing::post;
use commonfate_model::proposals::ProposalOptions;
use commonfate_proto::wire::{Hypothesis, SegmentQuery, SegmentResponse};
use utoipa::IntoParams;

use crate::error::ApiError;
use crate::http::auth::WorkerAccess;
use crate::http::{AppState, ErrorDoc};
use crate::imageio::{self, DecodeError, PixelLimits};

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new().route("/segment", post(segment))
}

/// Query of `POST /segment` (documentation twin of [`SegmentQuery`]).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct SegmentParams {
    /// Most hypotheses to return, 1..=100 (default 10).
    max: Option<u32>,
    /// Drop hypotheses scoring below this probability, [0, 1] (default 0).
    min_score: Option<f64>,
    /// Mask IoU above which NMS drops the lower-scoring hypothesis, (0, 1] (default 0.5).
    nms_iou: Option<f64>,
    /// `true`: add each hypothesis's L2-normalised feature vector (`embedding`), the trunk's
    /// features pooled inside its mask, for matching segments across images (default false).
    embed: Option<bool>,
    /// Top-scoring windows (over all scales) sent through the mask head, 1..=500 (default
    /// 150). The mask head is most of a request's cost: a robot choosing among 10 hypotheses
    /// is served as well by ~40.
    windows: Option<u32>,
    /// Scales to scan instead of the model's, comma separated (e.g. `1.19,0.84`): at most 8,
    /// each in [0.125, 2] (default: the model's scales, in `GET /models`' config). Fewer
    /// scales are faster; objects far from the window's size at every chosen scale are
    /// missed.
    scales: Option<String>,
    /// Exponent of the mask's stability in a hypothesis's score, [0, 4] (default 0: the
    /// score head alone, DeepMask's rule, which is also cheaper with a small `max` because
    /// the mask head stops once `max` hypotheses are kept): score = window probability ×
    /// stability^weight, where stability is the share of the mask that stays on when the
    /// mask threshold moves by ±1 logit.
    stability_weight: Option<f64>,
}

/// The media type of an image body: from `Content-Type`, which must be PNG or JPEG.
fn media_type(headers: &HeaderMap) -> Result<image::ImageFormat, ApiError> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match ct.as_str() {
        "image/png" => Ok(image::ImageFormat::Png),
        "image/jpeg" | "image/jpg" => Ok(image::ImageFormat::Jpeg),
        "" => Err(ApiError::UnsupportedMediaType(
            "Content-Type is missing: send the image as image/png or image/jpeg".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {other} is not image/png or image/jpeg"
        ))),
    }
}

fn unprocessable(e: DecodeError) -> ApiError {
    ApiError::Unprocessable(format!("image: {e}"))
}

/// Hypotheses of one proposal set, in the wire form.
pub fn hypotheses(set: &commonfate_model::proposals::ProposalSet) -> Vec<Hypothesis> {
    set.proposals
        .iter()
        .filter_map(|p| Some((p, p.mask.centroid()?)))
        .enumerate()
        .map(|(i, (p, centroid))| Hypothesis {
            id: i as u32,
            score: f64::from(p.score),
            bbox: p.bbox,
            mask: p.mask.to_rle(),
            centroid,
            angle_rad: p.mask.principal_angle().unwrap_or(0.0),
            area: p.area,
            embedding: p.embedding.clone(),
        })
        .collect()
}

/// Segment one image into object hypotheses (best score first), with the version of the
/// model that produced them. 503 while no model is active; 429 (with `Retry-After`) when the
/// engine's queue is full.
#[utoipa::path(post, path = "/segment", tag = "segment",
    params(SegmentParams),
    request_body(content = Vec<u8>, content_type = "image/png", description = "PNG or JPEG image"),
    responses(
        (status = 200, description = "hypotheses", body = Object),
        (status = 400, body = ErrorDoc), (status = 401, body = ErrorDoc), (status = 413, body = ErrorDoc),
        (status = 415, body = ErrorDoc), (status = 422, body = ErrorDoc), (status = 429, body = ErrorDoc),
        (status = 503, body = ErrorDoc)),
    security(("bearer" = [])))]
#[tracing::instrument(skip_all, fields(version = tracing::field::Empty, n = tracing::field::Empty))]
pub async fn segment(
    _auth: WorkerAccess,
    State(state): State<AppState>,
    query: Result<Query<SegmentQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Json<SegmentResponse>, ApiError> {
    let Query(q) = query?;
    let body = body.map_err(|r| ApiError::from_status(r.status(), r.body_text()))?;
    q.validate()
        .map_err(|e| ApiError::BadRequest(e.to_string()))?;
    let format = media_type(&headers)?;
    let Some(model) = state.engine.active() else {
        return Err(crate::engine::EngineError::NoModel.into());
    };
    let defaults = ProposalOptions::default();
    let options = ProposalOptions {
        max: q.max as usize,
        min_score: q.min_score.map_or(defaults.min_score, |s| s as f32),
        nms_iou: q.nms_iou.unwrap_or(defaults.nms_iou),
        embed: q.embed,
        windows: q.windows.map_or(defaults.windows, |w| w as usize),
        stability_weight: q.stability_weight.unwrap_or(defaults.stability_weight),
        scales: q
            .scale_list()
            .map_err(|e| ApiError::BadRequest(e.to_string()))?,
        ..defaults
    };
    // The work is bounded before any pixel is decoded: the header gives the size.
    let limits = PixelLimits::at_most(state.config.max_image_pixels);
    let (w, h) = imageio::dimensions(&body, format, &limits).map_err(unprocessable)?;
    let work = model.engine.scan_pixels(w, h, &options);
    let budget = state.config.max_segment_pixels;
    if work > budget {
        return Err(ApiError::Unprocessable(format!(
            "a {w}×{h} image at {} scales is {work} pixels of work, over the server's \
             budget of {budget} (--max-segment-pixels): send a smaller image or fewer `scales`",
            options
                .scales
                .as_ref()
                .map_or(model.engine.runtime().geometry().scales.len(), Vec::len)
        )));
    }
    drop(model);
    let img = tokio::task::spawn_blocking(move || imageio::decode(&body, format, &limits))
        .await
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("decoding panicked: {e}")))?
        .map_err(unprocessable)?;
    let (width, height) = img.dimensions();
    let started = std::time::Instant::now();
    let out = state.engine.segment(img, options).await?;
    metrics::histogram!("commonfate_segment_seconds").record(started.elapsed().as_secs_f64());
    let hyps = hypotheses(&out.set);
    let span = tracing::Span::current();
    span.record("version", out.version.as_str());
    span.record("n", hyps.len());
    Ok(Json(SegmentResponse {
        model_version: out.version,
        width,
        height,
        hypotheses: hyps,
    }))
}
