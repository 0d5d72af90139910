//! `GET /healthz`: liveness plus a database round trip (503 if the store does not answer).

use axum::extract::State;
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::ApiError;
use crate::http::AppState;

/// Health report.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub status: &'static str,
    /// Server version.
    pub version: &'static str,
    /// Stored interactions.
    pub interactions: u64,
    /// The database engine: `sqlite` or `postgres`.
    pub database: &'static str,
    /// This server's part in training: `leader` (it holds the training lease and runs the
    /// scheduler), `standby` (another server holds it; this one takes over if that one
    /// dies) or `off` (no `--update-interval`).
    pub training: &'static str,
}

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new().route("/healthz", get(healthz))
}

/// Liveness and readiness.
#[utoipa::path(get, path = "/healthz", tag = "ops",
    responses((status = 200, body = Health), (status = 503, body = crate::http::ErrorDoc)))]
#[tracing::instrument(skip_all)]
pub async fn healthz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    let n = state.store.count_interactions().await.map_err(|e| {
        tracing::warn!(error = %e, "health check: store unavailable");
        ApiError::NotReady("store unavailable".into())
    })?;
    Ok(Json(Health {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
        interactions: n,
        database: state.store.backend().name(),
        training: match (state.config.update_interval, state.leadership.held()) {
            (0, _) => "off",
            (_, true) => "leader",
            (_, false) => "standby",
        },
    }))
}
