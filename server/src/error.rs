//! The one HTTP error type ([`ApiError`]) and its status table.
//!
//! Every failure a client can see leaves the server as `{"error":{"code","message"}}`
//! ([`commonfate_proto::wire::ApiError`]) with one of the statuses below. Internal failures
//! are logged with their cause and answered with a generic 500 message: details of the store
//! or the file system never reach the client.
//!
//! | variant | status | code |
//! |---|---|---|
//! | `BadRequest` | 400 | `bad_request` (malformed multipart, JSON syntax, bad query) |
//! | `Unauthorized` | 401 | `unauthorized` (missing or unknown bearer token) |
//! | `Forbidden` | 403 | `forbidden` (token lacks the role) |
//! | `NotFound` | 404 | `not_found` |
//! | `MethodNotAllowed` | 405 | `method_not_allowed` |
//! | `Conflict` | 409 | `conflict` (idempotency key reused with different content) |
//! | `Timeout` | 408 | `timeout` |
//! | `PayloadTooLarge` | 413 | `payload_too_large` (body over the limit) |
//! | `UriTooLong` | 414 | `uri_too_long` (request target over 8 KiB) |
//! | `UnsupportedMediaType` | 415 | `unsupported_media_type` (not multipart, not PNG/JPEG) |
//! | `Unprocessable` | 422 | `unprocessable` (well-formed but invalid: missing parts, bad image, sizes, pixels outside) |
//! | `Overloaded` | 429 | `overloaded` (ingest queue full) |
//! | `NotReady` | 503 | `not_ready` |
//! | `Internal` | 500 | `internal` |
//! | `InsufficientStorage` | 507 | `insufficient_storage` (the disk or database is full; nothing was stored) |
//!
//! An `Internal` error whose cause is a full disk (`ENOSPC`, SQLite's `SQLITE_FULL`) is
//! answered as 507. Responses that axum, hyper's routing or tower layers produce themselves
//! (an unknown method, a body-limit rejection, a timeout) are rewritten into the same JSON
//! shape by [`crate::http`]'s middleware.

use axum::Json;
use axum::extract::multipart::MultipartError;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use commonfate_proto::wire;

/// An error answered to an HTTP client.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400: the request could not be parsed.
    #[error("{0}")]
    BadRequest(String),
    /// 401: no or unknown credentials.
    #[error("{0}")]
    Unauthorized(String),
    /// 403: credentials without the needed role.
    #[error("{0}")]
    Forbidden(String),
    /// 404.
    #[error("{0}")]
    NotFound(String),
    /// 405: the route exists, not with this method.
    #[error("{0}")]
    MethodNotAllowed(String),
    /// 409: conflicts with stored state.
    #[error("{0}")]
    Conflict(String),
    /// 408: the request took longer than the configured timeout.
    #[error("{0}")]
    Timeout(String),
    /// 413: body over the configured limit.
    #[error("{0}")]
    PayloadTooLarge(String),
    /// 414: request target too long.
    #[error("{0}")]
    UriTooLong(String),
    /// 415: wrong content type.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// 422: parsed but semantically invalid.
    #[error("{0}")]
    Unprocessable(String),
    /// 429: too many concurrent requests of this kind.
    #[error("{0}")]
    Overloaded(String),
    /// 503: the service cannot answer yet.
    #[error("{0}")]
    NotReady(String),
    /// 507: storage is full; nothing of the request was stored.
    #[error("{0}")]
    InsufficientStorage(String),
    /// 500: a bug or an I/O failure; the cause is logged, not returned.
    #[error("internal error: {0:#}")]
    Internal(#[from] anyhow::Error),
}

impl ApiError {
    /// The status and stable code of this error (the table in the module doc).
    pub fn status_code(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::BadRequest(_) => (StatusCode::BAD_REQUEST, "bad_request"),
            ApiError::Unauthorized(_) => (StatusCode::UNAUTHORIZED, "unauthorized"),
            ApiError::Forbidden(_) => (StatusCode::FORBIDDEN, "forbidden"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::MethodNotAllowed(_) => (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed"),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, "conflict"),
            ApiError::Timeout(_) => (StatusCode::REQUEST_TIMEOUT, "timeout"),
            ApiError::PayloadTooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large"),
            ApiError::UriTooLong(_) => (StatusCode::URI_TOO_LONG, "uri_too_long"),
            ApiError::UnsupportedMediaType(_) => {
                (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
            }
            ApiError::Unprocessable(_) => (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
            ApiError::Overloaded(_) => (StatusCode::TOO_MANY_REQUESTS, "overloaded"),
            ApiError::NotReady(_) => (StatusCode::SERVICE_UNAVAILABLE, "not_ready"),
            ApiError::InsufficientStorage(_) => {
                (StatusCode::INSUFFICIENT_STORAGE, "insufficient_storage")
            }
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }

    /// Builds an error from a status and message (for rejections of tower layers).
    pub fn from_status(status: StatusCode, message: impl Into<String>) -> ApiError {
        let m = message.into();
        match status {
            StatusCode::BAD_REQUEST => ApiError::BadRequest(m),
            StatusCode::UNAUTHORIZED => ApiError::Unauthorized(m),
            StatusCode::FORBIDDEN => ApiError::Forbidden(m),
            StatusCode::NOT_FOUND => ApiError::NotFound(m),
            StatusCode::METHOD_NOT_ALLOWED => ApiError::MethodNotAllowed(m),
            StatusCode::CONFLICT => ApiError::Conflict(m),
            StatusCode::REQUEST_TIMEOUT => ApiError::Timeout(m),
            StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge(m),
            StatusCode::URI_TOO_LONG => ApiError::UriTooLong(m),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType(m),
            StatusCode::UNPROCESSABLE_ENTITY => ApiError::Unprocessable(m),
            StatusCode::TOO_MANY_REQUESTS => ApiError::Overloaded(m),
            StatusCode::SERVICE_UNAVAILABLE => ApiError::NotReady(m),
            StatusCode::INSUFFICIENT_STORAGE => ApiError::InsufficientStorage(m),
            _ if status.is_client_error() => ApiError::BadRequest(m),
            _ => ApiError::Internal(anyhow::anyhow!(m)),
        }
    }
}

/// Whether `e` was caused by a full disk: an `ENOSPC` I/O error or SQLite's `SQLITE_FULL`
/// anywhere in its chain.
pub fn storage_full(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        if let Some(io) = cause.downcast_ref::<std::io::Error>() {
            return io.kind() == std::io::ErrorKind::StorageFull || io.raw_os_error() == Some(28);
        }
        if let Some(sqlx::Error::Database(db)) = cause.downcast_ref::<sqlx::Error>() {
            // SQLITE_FULL is 13; extended codes keep it in the low byte.
            return db
                .code()
                .and_then(|c| c.parse::<i64>().ok())
                .is_some_and(|c| c & 0xff == 13);
        }
        false
    })
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let this = match self {
            ApiError::Internal(e) if storage_full(&e) => {
                tracing::error!(error = ?e, "storage full");
                ApiError::InsufficientStorage(
                    "the server's storage is full; nothing was stored, retry later".into(),
                )
            }
            other => other,
        };
        let (status, code) = this.status_code();
        let message = match &this {
            ApiError::Internal(e) => {
                tracing::error!(error = ?e, "internal error");
                "internal server error".to_string()
            }
            other => other.to_string(),
        };
        let mut resp = (status, Json(wire::ApiError::new(code, message))).into_response();
        if status == StatusCode::TOO_MANY_REQUESTS
            || status == StatusCode::SERVICE_UNAVAILABLE
            || status == StatusCode::INSUFFICIENT_STORAGE
        {
            // Both are transient: a worker waits this long (seconds) and retries.
            resp.headers_mut()
                .insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        ApiError::from_status(r.status(), r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError::from_status(r.status(), r.body_text())
    }
}

impl From<axum::extract::multipart::MultipartRejection> for ApiError {
    fn from(r: axum::extract::multipart::MultipartRejection) -> Self {
        if r.status() == StatusCode::BAD_REQUEST {
            // A missing or non-multipart Content-Type, or one without a boundary.
            ApiError::UnsupportedMediaType(r.body_text())
        } else {
            ApiError::from_status(r.status(), r.body_text())
        }
    }
}

impl From<MultipartError> for ApiError {
    fn from(e: MultipartError) -> Self {
        // The multipart reader reports the body limit as 413 and framing errors as 400; a
        // body that could not be read at all (the client's connection broke mid-upload) it
        // reports as 500, but that is the client's failure, not the server's.
        let status = e.status();
        if status.is_server_error() {
            ApiError::BadRequest(format!("the request body ended early: {}", e.body_text()))
        } else {
            ApiError::from_status(status, e.body_text())
        }
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(e: crate::store::StoreError) -> Self {
        ApiError::Internal(e.into())
    }
}

impl From<crate::engine::EngineError> for ApiError {
    fn from(e: crate::engine::EngineError) -> Self {
        use crate::engine::EngineError as E;
        let m = e.to_string();
        match e {
            E::NoModel => ApiError::NotReady(m),
            E::Busy(_) => ApiError::Overloaded(m),
            E::Invalid(_) => ApiError::Unprocessable(m),
            E::Expired => ApiError::Timeout(m),
            E::Failed(_) => ApiError::Internal(anyhow::anyhow!(m)),
        }
    }
}

impl From<crate::models::RegistryError> for ApiError {
    fn from(e: crate::models::RegistryError) -> Self {
        use crate::models::RegistryError as E;
        match e {
            E::Invalid(_) => ApiError::Unprocessable(e.to_string()),
            E::NotFound(_) => ApiError::NotFound(e.to_string()),
            other => ApiError::Internal(other.into()),
        }
    }
}

impl From<crate::ingest::IngestError> for ApiError {
    fn from(e: crate::ingest::IngestError) -> Self {
        use crate::ingest::IngestError as E;
        let m = e.to_string();
        match e {
            E::MetaSyntax(_) | E::DuplicatePart(_) => ApiError::BadRequest(m),
            E::UnsupportedType { .. } => ApiError::UnsupportedMediaType(m),
            E::MetaInvalid(_)
            | E::MissingPart(_)
            | E::UnknownPart(_)
            | E::InvalidImage { .. }
            | E::ImageTooLarge { .. }
            | E::ImageTooSmall { .. }
            | E::SizeMismatch { .. }
            | E::PixelOutside { .. } => ApiError::Unprocessable(m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_maps_to_its_status_and_back() {
        let all = [
            ApiError::BadRequest(String::new()),
            ApiError::Unauthorized(String::new()),
            ApiError::Forbidden(String::new()),
            ApiError::NotFound(String::new()),
            ApiError::MethodNotAllowed(String::new()),
            ApiError::Conflict(String::new()),
            ApiError::Timeout(String::new()),
            ApiError::PayloadTooLarge(String::new()),
            ApiError::UriTooLong(String::new()),
            ApiError::UnsupportedMediaType(String::new()),
            ApiError::Unprocessable(String::new()),
            ApiError::Overloaded(String::new()),
            ApiError::NotReady(String::new()),
            ApiError::InsufficientStorage(String::new()),
        ];
        for e in all {
            let (status, code) = e.status_code();
            let back = ApiError::from_status(status, "x");
            assert_eq!(back.status_code(), (status, code));
        }
        assert_eq!(
            ApiError::Internal(anyhow::anyhow!("secret path /x"))
                .status_code()
                .0,
            StatusCode::INTERNAL_SERVER_ERROR
        );
    }

    #[test]
    fn a_full_disk_is_507_with_retry_after_and_other_failures_stay_500() {
        let full = crate::store::StoreError::Blob(crate::store::BlobError::Io {
            path: "/data/blobs/x".into(),
            source: std::io::Error::from_raw_os_error(28),
        });
        let r = ApiError::from(full).into_response();
        assert_eq!(r.status(), StatusCode::INSUFFICIENT_STORAGE);
        assert_eq!(r.headers()[header::RETRY_AFTER], "1");
        let other = crate::store::StoreError::Blob(crate::store::BlobError::Io {
            path: "/data/blobs/x".into(),
            source: std::io::Error::from_raw_os_error(13),
        });
        let r = ApiError::from(other).into_response();
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
    }
}
