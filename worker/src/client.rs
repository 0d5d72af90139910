//! The blocking HTTP client of the commonfate server (ureq, no async runtime): `POST
//! /segment` and `POST /interactions` with `Authorization: Bearer <token>`, the
//! classification of failures into retry / reject / fatal, and the capped, jittered
//! exponential [`Backoff`].

use std::time::Duration;

use commonfate_proto::wire::{ApiError, SegmentQuery, SegmentResponse};
use rand::Rng;

/// Largest `POST /segment` answer read (100 RLE masks are far below this).
const MAX_SEGMENT_BYTES: u64 = 32 << 20;
/// Longest `Retry-After` honoured; a longer one is treated as this.
pub const MAX_RETRY_AFTER: Duration = Duration::from_secs(600);

/// Server connection settings.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Base URL, e.g. `http://127.0.0.1:8080`.
    pub url: String,
    /// Bearer token (`None` when the server runs without authentication).
    pub token: Option<String>,
    /// Per-request timeout.
    pub timeout: Duration,
    /// Query of `POST /segment`.
    pub segment: SegmentQuery,
}

impl ClientConfig {
    /// Defaults for `url` and `token`: 60 s timeout, the default segment query.
    pub fn new(url: impl Into<String>, token: Option<String>) -> ClientConfig {
        ClientConfig {
            url: url.into(),
            token,
            timeout: Duration::from_secs(60),
            segment: SegmentQuery::default(),
        }
    }
}

/// A failed request.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ClientError {
    /// No answer: connection refused or reset, timeout, DNS.
    #[error("server unreachable at {url}: {message}")]
    Transport {
        /// The URL.
        url: String,
        /// The transport error.
        message: String,
    },
    /// An error status.
    #[error("server answered HTTP {status}: {message}")]
    Status {
        /// HTTP status.
        status: u16,
        /// `Retry-After` (seconds form), if sent.
        retry_after: Option<Duration>,
        /// The server's `{error:{code,message}}` or the start of the body.
        message: String,
    },
    /// A 2xx answer that is not what the protocol says.
    #[error("unexpected answer from {url}: {message}")]
    Decode {
        /// The URL.
        url: String,
        /// What was wrong.
        message: String,
    },
}

/// What to do about a failed upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Disposition {
    /// Try again later (`after` = the server's `Retry-After`, if any).
    Retry {
        /// Server-requested delay.
        after: Option<Duration>,
    },
    /// Refused for good: move the entry aside, never retry it.
    Reject,
    /// The worker is misconfigured (wrong token, wrong URL): stop, keep the spool.
    Fatal,
}

impl ClientError {
    /// The retry / reject / fatal table: connection errors, 408, 429 and 5xx are retried;
    /// 401, 403, 404 and 405 mean the worker is misconfigured (every upload would fail the
    /// same way, so rejecting them would throw away good data); other 4xx are rejected.
    pub fn disposition(&self) -> Disposition {
        match self {
            ClientError::Transport { .. } => Disposition::Retry { after: None },
            ClientError::Status {
                status,
                retry_after,
                ..
            } => match *status {
                408 | 429 | 500..=599 => Disposition::Retry {
                    after: *retry_after,
                },
                401 | 403 | 404 | 405 => Disposition::Fatal,
                _ => Disposition::Reject,
            },
            // A 2xx we cannot read: the server may have stored it; re-sending is safe
            // (idempotency key) and eventually reads a proper answer.
            ClientError::Decode { .. } => Disposition::Retry { after: None },
        }
    }
}

/// A successful upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Uploaded {
    /// 201: stored now; the server's interaction id.
    Created(Option<u64>),
    /// 200: the key was already stored with the same content.
    Duplicate(Option<u64>),
}

/// The answer of `POST /segment`.
#[derive(Debug, Clone, PartialEq)]
pub enum Segmentation {
    /// Hypotheses (possibly none).
    Hypotheses(SegmentResponse),
    /// 503: no model is active yet.
    NotReady,
}

/// Client of one server.
#[derive(Debug, Clone)]
pub struct Client {
    config: ClientConfig,
    agent: ureq::Agent,
}

fn parse_retry_after(v: Option<&ureq::http::HeaderValue>) -> Option<Duration> {
    let secs: u64 = v?.to_str().ok()?.trim().parse().ok()?;
    Some(Duration::from_secs(secs).min(MAX_RETRY_AFTER))
}

fn error_message(body: &[u8]) -> String {
    serde_json::from_slice::<ApiError>(body)
        .map(|e| e.to_string())
        .unwrap_or_else(|_| String::from_utf8_lossy(body).chars().take(300).collect())
}

impl Client {
    /// A client for `config`.
    pub fn new(config: ClientConfig) -> Client {
        let mut config = config;
        config.url = config.url.trim_end_matches('/').to_string();
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(config.timeout))
            .http_status_as_error(false)
            .user_agent(concat!("commonfate-worker/", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        Client { config, agent }
    }

    /// The server's base URL.
    pub fn url(&self) -> &str {
        &self.config.url
    }

    fn post(
        &self,
        url: &str,
        content_type: &str,
        body: &[u8],
    ) -> Result<(u16, Vec<u8>), ClientError> {
        let mut req = self.agent.post(url).header("Content-Type", content_type);
        if let Some(t) = &self.config.token {
            req = req.header("Authorization", format!("Bearer {t}"));
        }
        let resp = req.send(body).map_err(|e| ClientError::Transport {
            url: url.to_string(),
            message: e.to_string(),
        })?;
        let status = resp.status().as_u16();
        let retry_after = parse_retry_after(resp.headers().get("retry-after"));
        let bytes = resp
            .into_body()
            .with_config()
            .limit(MAX_SEGMENT_BYTES)
            .read_to_vec()
            .map_err(|e| ClientError::Transport {
                url: url.to_string(),
                message: format!("reading the answer: {e}"),
            })?;
        if (200..300).contains(&status) {
            Ok((status, bytes))
        } else {
            Err(ClientError::Status {
                status,
                retry_after,
                message: error_message(&bytes),
            })
        }
    }

    /// `POST /segment` with the image bytes (PNG or JPEG).
    pub fn segment(&self, image: &[u8]) -> Result<Segmentation, ClientError> {
        let q = &self.config.segment;
        let mut url = format!("{}/segment?max={}", self.config.url, q.max);
        if let Some(s) = q.min_score {
            url.push_str(&format!("&min_score={s}"));
        }
        if let Some(t) = q.nms_iou {
            url.push_str(&format!("&nms_iou={t}"));
        }
        if q.embed {
            url.push_str("&embed=true");
        }
        if let Some(w) = q.windows {
            url.push_str(&format!("&windows={w}"));
        }
        if let Some(w) = q.stability_weight {
            url.push_str(&format!("&stability_weight={w}"));
        }
        if let Some(s) = &q.scales {
            // Digits, dots and commas only once validated; anything else is escaped.
            let escaped: String = s
                .bytes()
                .map(|b| match b {
                    b'0'..=b'9' | b'.' | b'-' | b'e' | b'E' => (b as char).to_string(),
                    _ => format!("%{b:02X}"),
                })
                .collect();
            url.push_str(&format!("&scales={escaped}"));
        }
        let ct = if image.starts_with(&[0xFF, 0xD8]) {
            "image/jpeg"
        } else {
            "image/png"
        };
        match self.post(&url, ct, image) {
            Ok((_, body)) => serde_json::from_slice(&body)
                .map(Segmentation::Hypotheses)
                .map_err(|e| ClientError::Decode {
                    url,
                    message: e.to_string(),
                }),
            Err(ClientError::Status { status: 503, .. }) => Ok(Segmentation::NotReady),
            Err(e) => Err(e),
        }
    }

    /// `POST /interactions` with a spooled multipart body.
    pub fn upload(&self, content_type: &str, body: &[u8]) -> Result<Uploaded, ClientError> {
        let url = format!("{}/interactions", self.config.url);
        let (status, bytes) = self.post(&url, content_type, body)?;
        let id = serde_json::from_slice::<serde_json::Value>(&bytes)
            .ok()
            .and_then(|v| v.get("id").and_then(|i| i.as_u64()));
        match status {
            201 => Ok(Uploaded::Created(id)),
            200 => Ok(Uploaded::Duplicate(id)),
            s => Err(ClientError::Decode {
                url,
                message: format!("HTTP {s} is neither 201 (created) nor 200 (duplicate)"),
            }),
        }
    }
}

/// Capped exponential backoff with jitter: the n-th consecutive failure waits a uniformly
/// random time in [d/2, d] with d = min(max, base * 2^n), so many workers retrying after
/// a server restart do not arrive in lockstep.
#[derive(Debug, Clone)]
pub struct Backoff {
    /// First delay.
    pub base: Duration,
    /// Largest delay.
    pub max: Duration,
    failures: u32,
}

impl Backoff {
    /// Backoff from `base` up to `max`.
    pub fn new(base: Duration, max: Duration) -> Backoff {
        Backoff {
            base,
            max: max.max(base),
            failures: 0,
        }
    }

    /// Consecutive failures so far.
    pub fn failures(&self) -> u32 {
        self.failures
    }

    /// Records a failure and returns how long to wait; a server `Retry-After` wins over the
    /// computed delay.
    pub fn fail(&mut self, retry_after: Option<Duration>, rng: &mut impl Rng) -> Duration {
        let exp = self.failures.min(30);
        self.failures = self.failures.saturating_add(1);
        if let Some(d) = retry_after {
            return d;
        }
        let d = self.base.saturating_mul(1u32 << exp.min(31)).min(self.max);
        d.mul_f64(rng.random_range(0.5..=1.0))
    }

    /// Records a success.
    pub fn succeed(&mut self) {
        self.failures = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn dispositions() {
        let st = |s: u16| ClientError::Status {
            status: s,
            retry_after: None,
            message: String::new(),
        };
        for s in [408, 429, 500, 502, 503] {
            assert!(
                matches!(st(s).disposition(), Disposition::Retry { .. }),
                "{s}"
            );
        }
        for s in [401, 403, 404, 405] {
            assert_eq!(st(s).disposition(), Disposition::Fatal, "{s}");
        }
        for s in [400, 409, 413, 415, 422] {
            assert_eq!(st(s).disposition(), Disposition::Reject, "{s}");
        }
        let t = ClientError::Transport {
            url: "u".into(),
            message: "refused".into(),
        };
        assert_eq!(t.disposition(), Disposition::Retry { after: None });
    }

    #[test]
    fn backoff_grows_is_capped_jittered_and_resets() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_secs(2));
        let mut last_cap = Duration::ZERO;
        for n in 0..10u32 {
            let d = b.fail(None, &mut rng);
            let cap = (Duration::from_millis(100) * 2u32.pow(n)).min(Duration::from_secs(2));
            assert!(d <= cap && d >= cap / 2, "{n}: {d:?} vs {cap:?}");
            assert!(cap >= last_cap);
            last_cap = cap;
        }
        assert_eq!(b.failures(), 10);
        assert_eq!(
            b.fail(Some(Duration::from_secs(7)), &mut rng),
            Duration::from_secs(7)
        );
        b.succeed();
        assert!(b.fail(None, &mut rng) <= Duration::from_millis(100));
        // Jitter: not every delay is the same.
        let ds: Vec<_> = (0..8)
            .map(|_| {
                let mut b = Backoff::new(Duration::from_secs(1), Duration::from_secs(1));
                b.fail(None, &mut rng)
            })
            .collect();
        assert!(ds.iter().any(|d| *d != ds[0]));
    }

    #[test]
    fn retry_after_parsing() {
        let h = |s: &str| ureq::http::HeaderValue::from_str(s).unwrap();
        assert_eq!(
            parse_retry_after(Some(&h("3"))),
            Some(Duration::from_secs(3))
        );
        assert_eq!(parse_retry_after(Some(&h("99999"))), Some(MAX_RETRY_AFTER));
        assert_eq!(
            parse_retry_after(Some(&h("Wed, 21 Oct 2015 07:28:00 GMT"))),
            None
        );
        assert_eq!(parse_retry_after(None), None);
    }
}
