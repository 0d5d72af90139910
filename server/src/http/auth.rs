//! Bearer-token authentication: worker tokens may upload and segment, admin tokens may also
//! manage models; reads are open unless `--protect-reads`. With no token configured at all,
//! authentication is off (start-up logs a warning).
//!
//! Handlers opt in by taking an extractor: [`ReadAccess`], [`WorkerAccess`] or
//! [`AdminAccess`]. Tokens are compared in constant time and never logged.

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use crate::config::Secret;
use crate::error::ApiError;
use crate::http::AppState;

/// What a presented token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Upload interactions, ask for segmentations.
    Worker,
    /// Everything, including model management.
    Admin,
}

/// The configured tokens.
#[derive(Debug, Clone, Default)]
pub struct Auth {
    workers: Vec<Secret>,
    admins: Vec<Secret>,
    protect_reads: bool,
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    // Length is not secret (tokens are random and of fixed length in practice).
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Auth {
    /// Tokens by role; empty tokens are ignored.
    pub fn new(workers: &[Secret], admins: &[Secret], protect_reads: bool) -> Auth {
        let keep = |v: &[Secret]| {
            v.iter()
                .filter(|s| !s.expose().is_empty())
                .cloned()
                .collect()
        };
        Auth {
            workers: keep(workers),
            admins: keep(admins),
            protect_reads,
        }
    }

    /// Whether any token is configured.
    pub fn enabled(&self) -> bool {
        !self.workers.is_empty() || !self.admins.is_empty()
    }

    fn role_of(&self, token: &str) -> Option<Role> {
        let hit = |v: &[Secret]| {
            v.iter()
                .any(|s| constant_time_eq(s.expose().as_bytes(), token.as_bytes()))
        };
        if hit(&self.admins) {
            Some(Role::Admin)
        } else if hit(&self.workers) {
            Some(Role::Worker)
        } else {
            None
        }
    }

    /// Checks the request's `Authorization: Bearer` header for at least `need`
    /// (`None` = a read).
    pub fn check(&self, parts: &Parts, need: Option<Role>) -> Result<(), ApiError> {
        if !self.enabled() || (need.is_none() && !self.protect_reads) {
            return Ok(());
        }
        let header = parts
            .headers
            .get(AUTHORIZATION)
            .ok_or_else(|| ApiError::Unauthorized("missing bearer token".into()))?;
        let token = header
            .to_str()
            .ok()
            .and_then(|h| {
                h.strip_prefix("Bearer ")
                    .or_else(|| h.strip_prefix("bearer "))
            })
            .map(str::trim)
            .ok_or_else(|| {
                ApiError::Unauthorized("Authorization must be `Bearer <token>`".into())
            })?;
        let role = self
            .role_of(token)
            .ok_or_else(|| ApiError::Unauthorized("unknown token".into()))?;
        match need {
            Some(n) if role < n => Err(ApiError::Forbidden(format!(
                "this token may not do this (needs the {n:?} role)"
            ))),
            _ => Ok(()),
        }
    }
}

macro_rules! access_extractor {
    ($(#[$doc:meta])* $name:ident, $need:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy)]
        pub struct $name;

        impl FromRequestParts<AppState> for $name {
            type Rejection = ApiError;

            async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
                state.auth.check(parts, $need)?;
                Ok($name)
            }
        }
    };
}

access_extractor!(
    /// Passes reads (token required only with `--protect-reads`).
    ReadAccess,
    None
);
access_extractor!(
    /// Requires a worker or admin token.
    WorkerAccess,
    Some(Role::Worker)
);
access_extractor!(
    /// Requires an admin token.
    AdminAccess,
    Some(Role::Admin)
);

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::Request;

    fn parts(auth: Option<&str>) -> Parts {
        let mut b = Request::builder().uri("/x");
        if let Some(a) = auth {
            b = b.header(AUTHORIZATION, a);
        }
        b.body(()).unwrap().into_parts().0
    }

    #[test]
    fn roles_and_statuses() {
        let a = Auth::new(&[Secret::new("w")], &[Secret::new("root")], false);
        assert!(a.check(&parts(None), None).is_ok(), "reads open");
        let st = |r: Result<(), ApiError>| r.unwrap_err().status_code().0.as_u16();
        assert_eq!(st(a.check(&parts(None), Some(Role::Worker))), 401);
        assert_eq!(
            st(a.check(&parts(Some("Bearer nope")), Some(Role::Worker))),
            401
        );
        assert_eq!(
            st(a.check(&parts(Some("Basic w")), Some(Role::Worker))),
            401
        );
        assert!(
            a.check(&parts(Some("Bearer w")), Some(Role::Worker))
                .is_ok()
        );
        assert_eq!(
            st(a.check(&parts(Some("Bearer w")), Some(Role::Admin))),
            403
        );
        assert!(
            a.check(&parts(Some("Bearer root")), Some(Role::Admin))
                .is_ok()
        );
        assert!(
            a.check(&parts(Some("Bearer root")), Some(Role::Worker))
                .is_ok()
        );
        let p = Auth::new(&[Secret::new("w")], &[], true);
        assert_eq!(st(p.check(&parts(None), None)), 401);
        assert!(p.check(&parts(Some("Bearer w")), None).is_ok());
        let off = Auth::new(&[], &[], true);
        assert!(!off.enabled());
        assert!(off.check(&parts(None), Some(Role::Admin)).is_ok());
    }
}
