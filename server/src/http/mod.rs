//! The HTTP layer: shared state, one router per resource merged here, and the middleware
//! stack (JSON errors for every status, tracing with secrets redacted, request metrics,
//! timeout, body limit, panic catcher).

pub mod auth;
pub mod dashboard;
pub mod dataset;
pub mod health;
pub mod interactions;
pub mod models;
pub mod ops;
pub mod segment;
#[cfg(test)]
mod serving_tests;
#[cfg(test)]
mod tests;

use std::sync::Arc;
use std::sync::atomic::AtomicUsize;
use std::time::{Duration, Instant};

use axum::Router;
use axum::error_handling::HandleErrorLayer;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Serialize;
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa::{Modify, OpenApi, ToSchema};

use crate::config::ServerConfig;
use crate::error::ApiError;
use crate::ingest::IngestLimits;
use crate::label::LabelConfig;
use crate::store::Store;

/// State shared by all handlers. Cheap to clone.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The store.
    pub store: Store,
    /// The configuration.
    pub config: Arc<ServerConfig>,
    /// Labeling parameters.
    pub label_config: Arc<LabelConfig>,
    /// Upload limits.
    pub limits: IngestLimits,
    /// Tokens.
    pub auth: Arc<auth::Auth>,
    /// Processing slots for uploads.
    pub ingest_slots: Arc<tokio::sync::Semaphore>,
    /// Uploads admitted: arriving, waiting for a slot or in progress.
    pub ingest_waiting: Arc<AtomicUsize>,
    /// Uploads whose bodies are arriving.
    pub ingest_receiving: Arc<AtomicUsize>,
    /// Prometheus registry handle.
    pub metrics: PrometheusHandle,
    /// The inference engine (its own thread).
    pub engine: crate::engine::Engine,
    /// Model versions: registration and activation.
    pub registry: crate::models::Registry,
    /// Notified after every stored interaction (the training scheduler waits on it).
    pub ingested: Arc<tokio::sync::Notify>,
    /// This server's claim to the training lease (which of several servers trains).
    pub leadership: crate::leadership::Leadership,
}

impl AppState {
    /// State over an open store.
    pub fn new(store: Store, config: ServerConfig, label_config: LabelConfig) -> AppState {
        let engine = crate::engine::Engine::start(
            config.segment_queue,
            Duration::from_secs(config.request_timeout_secs.max(1)),
        );
        let registry = crate::models::Registry::new(
            store.clone(),
            engine.clone(),
            &config.data,
            commonfate_model::runtime::RuntimeOptions {
                threads: config.tract_threads.max(1),
            },
            commonfate_model::proposals::ProposalOptions::default(),
        );
        let limits = IngestLimits {
            max_image_pixels: config.max_image_pixels,
            max_cameras: config.max_cameras,
        };
        AppState {
            store,
            auth: Arc::new(auth::Auth::new(
                &config.worker_tokens,
                &config.admin_tokens,
                config.protect_reads,
            )),
            ingest_slots: Arc::new(tokio::sync::Semaphore::new(
                config.ingest_concurrency.max(1),
            )),
            ingest_waiting: Arc::new(AtomicUsize::new(0)),
            ingest_receiving: Arc::new(AtomicUsize::new(0)),
            limits,
            label_config: Arc::new(label_config),
            metrics: crate::telemetry::metrics_handle(),
            config: Arc::new(config),
            engine,
            registry,
            ingested: Arc::new(tokio::sync::Notify::new()),
            leadership: crate::leadership::Leadership::default(),
        }
    }
}

/// The error shape, for the OpenAPI document.
#[derive(Serialize, ToSchema)]
pub struct ErrorDoc {
    /// The error.
    pub error: ErrorBodyDoc,
}

/// Body of [`ErrorDoc`].
#[derive(Serialize, ToSchema)]
pub struct ErrorBodyDoc {
    /// Stable snake_case code (`bad_request`, `unauthorized`, `forbidden`, `not_found`,
    /// `conflict`, `timeout`, `payload_too_large`, `unsupported_media_type`, `unprocessable`,
    /// `overloaded`, `not_ready`, `internal`).
    pub code: String,
    /// Human-readable message.
    pub message: String,
}

/// A stored interaction (`commonfate_proto::wire::InteractionRecord`), for the OpenAPI document.
#[derive(Serialize, ToSchema)]
pub struct RecordDoc {
    /// Server id.
    pub id: u64,
    /// Receive time, unix ms.
    pub received_at_ms: u64,
    /// The `meta` part as accepted.
    #[schema(value_type = Object)]
    pub meta: serde_json::Value,
    /// Per camera: `{camera, pick: Label, place: Label}`.
    pub labels: Vec<CameraLabelsDoc>,
}

/// Labels of one camera.
#[derive(Serialize, ToSchema)]
pub struct CameraLabelsDoc {
    /// Camera index.
    pub camera: u32,
    /// `before` vs `lifted` at the pick pixel (mask on `before`).
    pub pick: LabelDoc,
    /// `lifted` vs `after` at the place pixel (mask on `after`).
    pub place: LabelDoc,
}

/// One label.
#[derive(Serialize, ToSchema)]
pub struct LabelDoc {
    /// An object moved (mask area over the minimum).
    pub positive: bool,
    /// Mask area in pixels.
    pub mask_area: u64,
    /// COCO RLE `{size:[h,w], counts}`, when a component was found.
    #[schema(value_type = Option<Object>)]
    pub mask: Option<serde_json::Value>,
    /// Why: `moved`, `no_change`, `too_small`, `scene_change`, or `not_held` (a positive
    /// pick whose gripper held nothing: a push, a score positive without a mask target).
    pub reason: Option<String>,
}

struct BearerScheme;

impl Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The OpenAPI 3 document, generated from the handlers' annotations.
#[derive(OpenApi)]
#[openapi(
    info(title = "commonfate", description = "Learning instance segmentation by interaction: segmentation, interaction store, labels, dataset, model versions."),
    paths(
        health::healthz,
        interactions::create_interaction,
        interactions::list_interactions,
        interactions::get_interaction,
        interactions::delete_interaction,
        interactions::get_view_image,
        dataset::coco,
        segment::segment,
        models::list_models,
        models::get_model,
        models::get_onnx,
        models::upload_model,
        models::activate_model,
        models::list_training,
        ops::metrics,
        ops::openapi,
        dashboard::dashboard,
    ),
    components(schemas(ErrorDoc, RecordDoc, interactions::InteractionPage, health::Health,
        models::ModelList, models::TrainingList, crate::store::ModelVersion, crate::store::TrainingRun)),
    modifiers(&BearerScheme),
)]
pub struct ApiDoc;

async fn track_metrics(req: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    metrics::counter!("commonfate_http_requests_total",
        "method" => method.clone(), "route" => route.clone(), "status" => status)
    .increment(1);
    metrics::histogram!("commonfate_http_request_duration_seconds", "method" => method, "route" => route)
        .record(start.elapsed().as_secs_f64());
    resp
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such route".into())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed("method not allowed on this route".into())
}

/// Longest request target (path and query) served; longer ones get a JSON 414.
pub const MAX_URI_BYTES: usize = 8 * 1024;

/// Query parameters whose values never reach the logs (matched as substrings of the
/// lower-cased name).
const SECRET_PARAMS: [&str; 6] = ["token", "key", "secret", "password", "auth", "signature"];

/// `uri` as logged: the values of token-like query parameters replaced by `REDACTED`.
pub fn redacted(uri: &axum::http::Uri) -> String {
    let Some(query) = uri.query() else {
        return uri.path().to_string();
    };
    let pairs: Vec<String> = query
        .split('&')
        .map(|pair| {
            let (name, value) = pair.split_once('=').unwrap_or((pair, ""));
            let lower = name.to_ascii_lowercase();
            if !value.is_empty() && SECRET_PARAMS.iter().any(|p| lower.contains(p)) {
                format!("{name}=REDACTED")
            } else {
                pair.to_string()
            }
        })
        .collect();
    format!("{}?{}", uri.path(), pairs.join("&"))
}

/// Every error leaves as `{"error":{"code","message"}}`: too-long targets are refused here
/// (hyper's own limit is far higher and answers with an empty body), and error responses
/// that axum's extractors or tower layers produced as plain text are rewritten (their text
/// becomes the message, their status and headers stay).
async fn json_errors(req: Request, next: Next) -> Response {
    let target = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if target > MAX_URI_BYTES {
        return ApiError::UriTooLong(format!(
            "the request target is {target} bytes, over the limit of {MAX_URI_BYTES}"
        ))
        .into_response();
    }
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096)
        .await
        .ok()
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .filter(|t| !t.is_empty())
        .unwrap_or_else(|| status.canonical_reason().unwrap_or("error").to_string());
    let fresh = ApiError::from_status(status, text).into_response();
    let (fresh_parts, fresh_body) = fresh.into_parts();
    parts.headers.remove(axum::http::header::CONTENT_LENGTH);
    for (name, value) in &fresh_parts.headers {
        parts.headers.insert(name, value.clone());
    }
    parts.status = fresh_parts.status;
    Response::from_parts(parts, fresh_body)
}

fn panic_response(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    ApiError::Internal(anyhow::anyhow!("handler panicked")).into_response()
}

/// The full application router with its middleware.
pub fn router(state: AppState) -> Router {
    let timeout = Duration::from_secs(state.config.request_timeout_secs.max(1));
    let body_limit = state.config.max_body_bytes;
    Router::new()
        .merge(health::router())
        .merge(interactions::router())
        .merge(dataset::router())
        .merge(segment::router())
        .merge(dashboard::router())
        .merge(models::router())
        .merge(ops::router())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(
            ServiceBuilder::new()
                .layer(axum::middleware::from_fn(json_errors))
                .layer(CatchPanicLayer::custom(panic_response))
                .layer(TraceLayer::new_for_http().make_span_with(|req: &Request| {
                    tracing::debug_span!("request", method = %req.method(),
                        uri = %redacted(req.uri()), version = ?req.version())
                }))
                .layer(axum::middleware::from_fn(track_metrics))
                .layer(HandleErrorLayer::new(|_: tower::BoxError| async {
                    ApiError::Timeout("request took too long".into())
                }))
                .timeout(timeout),
        )
        .with_state(state)
}
