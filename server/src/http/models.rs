//! Model versions and training runs: `GET /models`, `GET /models/{id}`,
//! `GET /models/{id}/onnx`, `POST /models` (admin), `POST /models/{id}/activate` (admin),
//! `GET /training`.

use axum::Json;
use axum::Router;
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::error::ApiError;
use crate::http::auth::{AdminAccess, ReadAccess};
use crate::http::{AppState, ErrorDoc};
use crate::models::{OPTIONAL_FILES, REQUIRED_FILES, Registration};
use crate::store::{ModelSource, ModelVersion, TrainingRun, parse_version_name};

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/models", get(list_models).post(upload_model))
        .route("/models/{id}", get(get_model))
        .route("/models/{id}/onnx", get(get_onnx))
        .route("/models/{id}/activate", post(activate_model))
        .route("/training", get(list_training))
}

/// `GET /models` answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelList {
    /// The version being served (`None` before the first activation).
    pub active: Option<String>,
    /// Versions, newest first.
    pub models: Vec<ModelVersion>,
}

fn parse_id(s: &str) -> Result<i64, ApiError> {
    parse_version_name(s)
        .ok_or_else(|| ApiError::BadRequest(format!("{s:?} is not a model version (v<N> or N)")))
}

/// The stored version named by a path segment (`v<N>` or `N`): 400 or 404 otherwise.
async fn find_version(state: &AppState, id: &str) -> Result<ModelVersion, ApiError> {
    let id = parse_id(id)?;
    state
        .store
        .get_model_version(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no model version {id}")))
}

/// All model versions, newest first, and which one is being served.
#[utoipa::path(get, path = "/models", tag = "models",
    responses((status = 200, body = ModelList), (status = 401, body = ErrorDoc)))]
pub async fn list_models(
    _r: ReadAccess,
    State(state): State<AppState>,
) -> Result<Json<ModelList>, ApiError> {
    Ok(Json(ModelList {
        active: state.engine.active_version(),
        models: state.store.list_model_versions().await?,
    }))
}

/// One model version.
#[utoipa::path(get, path = "/models/{id}", tag = "models",
    params(("id" = String, Path, description = "v<N> or N")),
    responses((status = 200, body = ModelVersion), (status = 400, body = ErrorDoc), (status = 404, body = ErrorDoc)))]
pub async fn get_model(
    _r: ReadAccess,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ModelVersion>, ApiError> {
    Ok(Json(find_version(&state, &id).await?))
}

/// Which graph `GET /models/{id}/onnx` returns.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct OnnxQuery {
    /// `trunk` (image → features, window scores; the default) or `mask` (features → mask logits).
    pub part: Option<String>,
}

/// One of the version's two ONNX graphs (`?part=trunk`, the default, or `?part=mask`).
#[utoipa::path(get, path = "/models/{id}/onnx", tag = "models",
    params(("id" = String, Path, description = "v<N> or N"), OnnxQuery),
    responses((status = 200, content_type = "application/onnx", body = Vec<u8>),
        (status = 400, body = ErrorDoc), (status = 404, body = ErrorDoc)))]
pub async fn get_onnx(
    _r: ReadAccess,
    State(state): State<AppState>,
    Path(id): Path<String>,
    query: Result<Query<OnnxQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = query?;
    let file = match q.part.as_deref().unwrap_or("trunk") {
        "trunk" => "trunk.onnx",
        "mask" => "mask.onnx",
        other => {
            return Err(ApiError::BadRequest(format!(
                "part {other:?} is neither trunk nor mask"
            )));
        }
    };
    let v = find_version(&state, &id).await?;
    let path = state.registry.local_dir(&v).await?.join(file);
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("reading {}: {e}", path.display())))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/onnx".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{}-{file}\"", v.version),
            ),
        ],
        bytes,
    )
        .into_response())
}

/// Query of `POST /models`.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct UploadQuery {
    /// Activate the new version at once (default false).
    #[serde(default)]
    pub activate: bool,
}

/// Register a model trained elsewhere (admin). Multipart parts are named by file:
/// `config.json`, `trunk.onnx`, `mask.onnx` (required) and `weights.bpk`, `train.json`,
/// `data.json`, `train_log.jsonl` (optional; `weights.bpk` lets the scheduler fine-tune from
/// it). The model is loaded and probed before it is registered: 422 when it does not load.
#[utoipa::path(post, path = "/models", tag = "models",
    params(UploadQuery),
    request_body(content = Vec<u8>, content_type = "multipart/form-data"),
    responses((status = 201, body = ModelVersion), (status = 400, body = ErrorDoc),
        (status = 401, body = ErrorDoc), (status = 403, body = ErrorDoc),
        (status = 408, body = ErrorDoc), (status = 413, body = ErrorDoc),
        (status = 415, body = ErrorDoc), (status = 422, body = ErrorDoc),
        (status = 507, body = ErrorDoc)),
    security(("bearer" = [])))]
pub async fn upload_model(
    _a: AdminAccess,
    State(state): State<AppState>,
    query: Result<Query<UploadQuery>, axum::extract::rejection::QueryRejection>,
    form: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<(StatusCode, Json<ModelVersion>), ApiError> {
    let Query(q) = query?;
    let mut form = form?;
    let staging = state.config.data.join("models").join(format!(
        ".upload-{}-{}",
        std::process::id(),
        rand::random::<u64>()
    ));
    tokio::fs::create_dir_all(&staging)
        .await
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("creating {}: {e}", staging.display())))?;
    // Removed however this ends: an error, the client going away mid-body, or a timeout
    // while the model loads (the load then finishes in its own task and cleans up after it).
    let guard = RemoveOnDrop(staging.clone());
    let result = async {
        let mut seen = std::collections::HashSet::new();
        while let Some(field) = form.next_field().await? {
            let name = field.name().unwrap_or("").to_string();
            if !REQUIRED_FILES.contains(&name.as_str()) && !OPTIONAL_FILES.contains(&name.as_str())
            {
                return Err(ApiError::Unprocessable(format!(
                    "unknown part {name:?}: parts are {} and optionally {}",
                    REQUIRED_FILES.join(", "),
                    OPTIONAL_FILES.join(", ")
                )));
            }
            if !seen.insert(name.clone()) {
                return Err(ApiError::BadRequest(format!("part {name:?} given twice")));
            }
            let bytes = field.bytes().await?;
            tokio::fs::write(staging.join(&name), &bytes)
                .await
                .map_err(|e| ApiError::Internal(anyhow::anyhow!("writing {name}: {e}")))?;
        }
        // Loading and probing run in a task of their own, so a request that times out or is
        // dropped does not leave a half-registered model or its files behind.
        let registry = state.registry.clone();
        let staging = staging.clone();
        let activate = q.activate;
        tokio::spawn(async move {
            let _guard = guard;
            let registered = register_upload(&registry, &staging, activate).await;
            let _ = tokio::fs::remove_dir_all(&staging).await;
            registered
        })
        .await
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("model registration panicked: {e}")))?
    }
    .await;
    Ok((StatusCode::CREATED, Json(result?)))
}

/// Registers (and with `activate` serves) the model files uploaded into `staging`.
async fn register_upload(
    registry: &crate::models::Registry,
    staging: &std::path::Path,
    activate: bool,
) -> Result<ModelVersion, ApiError> {
    let registration = Registration {
        source: ModelSource::Upload,
        parent_id: None,
        interactions_seen: None,
        data: None,
        metrics: serde_json::json!({}),
    };
    let (v, loaded) = registry.register_dir(staging, registration).await?;
    if activate {
        registry.activate_loaded(v.id, loaded).await?;
        return Ok(ModelVersion { active: true, ..v });
    }
    Ok(v)
}

/// Removes a staging directory when dropped: the path of a request that ends early (the
/// normal path removes it on the blocking pool first).
struct RemoveOnDrop(std::path::PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Serve this version (admin): it is loaded and probed first, then swapped in between two
/// requests. 422 when it does not load; the previous version keeps serving.
#[utoipa::path(post, path = "/models/{id}/activate", tag = "models",
    params(("id" = String, Path, description = "v<N> or N")),
    responses((status = 200, body = ModelVersion), (status = 400, body = ErrorDoc),
        (status = 401, body = ErrorDoc), (status = 403, body = ErrorDoc),
        (status = 404, body = ErrorDoc), (status = 408, body = ErrorDoc),
        (status = 422, body = ErrorDoc)),
    security(("bearer" = [])))]
pub async fn activate_model(
    _a: AdminAccess,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ModelVersion>, ApiError> {
    let id = parse_id(&id)?;
    Ok(Json(state.registry.activate(id).await?))
}

/// Query of `GET /training`.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct TrainingQuery {
    /// Most runs to list (default 50, at most 1000).
    pub limit: Option<i64>,
}

/// `GET /training` answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrainingList {
    /// New labelled interactions between two scheduled runs (0: scheduler off).
    pub update_interval: u64,
    /// Labelled interactions not yet in any run's data.
    pub pending: i64,
    /// Runs, newest first.
    pub runs: Vec<TrainingRun>,
}

/// Training runs of the scheduler, newest first, with their state and metrics.
#[utoipa::path(get, path = "/training", tag = "models", params(TrainingQuery),
    responses((status = 200, body = TrainingList), (status = 400, body = ErrorDoc)))]
pub async fn list_training(
    _r: ReadAccess,
    State(state): State<AppState>,
    query: Result<Query<TrainingQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<TrainingList>, ApiError> {
    let Query(q) = query?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::BadRequest("limit must be in 1..=1000".into()));
    }
    let upto = state.store.last_trained_upto().await?;
    let (pending, _) = state.store.labelled_interactions_after(upto).await?;
    Ok(Json(TrainingList {
        update_interval: state.config.update_interval,
        pending,
        runs: state.store.list_training_runs(limit).await?,
    }))
}
