//! Router tests through `tower::ServiceExt::oneshot`: every error status of the API, the
//! idempotency contract, reads, images, dataset, metrics and OpenAPI.

use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use serde_json::Value;
use tower::ServiceExt;

use crate::config::{Secret, ServerConfig};
use crate::http::{AppState, router};
use crate::label::LabelConfig;
use crate::store::Store;
use crate::synth::{SynthInteraction, multipart_body, png};

const W: u32 = 160;
const H: u32 = 120;
const BOUNDARY: &str = "XtestBOUNDARY";

/// `(name, content type, bytes)` of the multipart parts.
type Parts = Vec<(String, Option<&'static str>, Vec<u8>)>;

pub(crate) struct TestApp {
    pub(crate) state: AppState,
    pub(crate) _dir: tempfile::TempDir,
}

impl TestApp {
    pub(crate) async fn new(tweak: impl FnOnce(&mut ServerConfig)) -> TestApp {
        Self::with_labeler(tweak, LabelConfig::default()).await
    }

    /// A server whose labeler has `labels`.
    pub(crate) async fn with_labeler(
        tweak: impl FnOnce(&mut ServerConfig),
        labels: LabelConfig,
    ) -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = ServerConfig::defaults(dir.path());
        tweak(&mut cfg);
        let store = Store::open(dir.path()).await.unwrap();
        TestApp {
            state: AppState::new(store, cfg, labels),
            _dir: dir,
        }
    }

    /// The same on a fresh PostgreSQL database, when the tests have a server
    /// (`COMMONFATE_TEST_POSTGRES_URL`).
    pub(crate) async fn on_postgres(tweak: impl FnOnce(&mut ServerConfig)) -> Option<TestApp> {
        let server = crate::store::testing::postgres_server()?;
        let url = crate::store::testing::fresh_postgres_database(&server).await;
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = ServerConfig::defaults(dir.path());
        tweak(&mut cfg);
        let store = Store::connect(Some(&url), dir.path()).await.unwrap();
        Some(TestApp {
            state: AppState::new(store, cfg, LabelConfig::default()),
            _dir: dir,
        })
    }

    pub(crate) fn router(&self) -> Router {
        router(self.state.clone())
    }

    pub(crate) async fn send(
        &self,
        req: Request<Body>,
    ) -> (StatusCode, Vec<u8>, header::HeaderMap) {
        let resp = self.router().oneshot(req).await.unwrap();
        let status = resp.status();
        let headers = resp.headers().clone();
        let body = axum::body::to_bytes(resp.into_body(), usize::MAX)
            .await
            .unwrap()
            .to_vec();
        (status, body, headers)
    }

    pub(crate) async fn get(&self, uri: &str) -> (StatusCode, Vec<u8>, header::HeaderMap) {
        self.send(Request::get(uri).body(Body::empty()).unwrap())
            .await
    }

    async fn post_parts(
        &self,
        parts: &[(String, Option<&str>, Vec<u8>)],
        token: Option<&str>,
    ) -> (StatusCode, Value) {
        let mut req = Request::post("/interactions").header(
            header::CONTENT_TYPE,
            format!("multipart/form-data; boundary={BOUNDARY}"),
        );
        if let Some(t) = token {
            req = req.header(header::AUTHORIZATION, format!("Bearer {t}"));
        }
        let (s, b, _) = self
            .send(
                req.body(Body::from(multipart_body(parts, BOUNDARY)))
                    .unwrap(),
            )
            .await;
        (s, serde_json::from_slice(&b).unwrap_or(Value::Null))
    }
}

fn synth(seed: u64) -> SynthInteraction {
    SynthInteraction::generate(seed, 2, W, H)
}

pub(crate) fn error_code(v: &Value) -> &str {
    v["error"]["code"]
        .as_str()
        .unwrap_or_else(|| panic!("not the error shape: {v}"))
}

#[tokio::test]
async fn upload_then_resend_is_idempotent() {
    let app = TestApp::new(|_| {}).await;
    let s = synth(1);
    let (status, rec) = app.post_parts(&s.parts(), None).await;
    assert_eq!(status, StatusCode::CREATED, "{rec}");
    let id = rec["id"].as_u64().unwrap();
    assert_eq!(rec["labels"].as_array().unwrap().len(), 2);
    assert_eq!(
        rec["labels"][0]["pick"]["positive"], true,
        "{}",
        rec["labels"][0]
    );
    assert_eq!(rec["labels"][0]["place"]["positive"], true);
    let (status2, rec2) = app.post_parts(&s.parts(), None).await;
    assert_eq!(status2, StatusCode::OK);
    assert_eq!(rec2, rec);
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 1);

    // same key, other content
    let mut other = synth(2);
    other.meta.idempotency_key = s.meta.idempotency_key.clone();
    let (status3, err) = app.post_parts(&other.parts(), None).await;
    assert_eq!(status3, StatusCode::CONFLICT);
    assert_eq!(error_code(&err), "conflict");

    // reads
    let (st, body, _) = app.get(&format!("/interactions/{id}")).await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(serde_json::from_slice::<Value>(&body).unwrap(), rec);
    for name in [
        "before",
        "lifted",
        "after",
        "pick_mask",
        "place_mask",
        "pick_overlay",
        "place_overlay",
    ] {
        let (st, body, headers) = app
            .get(&format!("/interactions/{id}/cameras/1/{name}"))
            .await;
        assert_eq!(st, StatusCode::OK, "{name}");
        assert_eq!(headers[header::CONTENT_TYPE], "image/png");
        let img = image::load_from_memory(&body).unwrap();
        assert_eq!((img.width(), img.height()), (W, H), "{name}");
    }
    let (st, body, _) = app
        .get(&format!("/interactions/{id}/cameras/0/pick_mask"))
        .await;
    assert_eq!(st, StatusCode::OK);
    let mask = image::load_from_memory(&body).unwrap().into_luma8();
    let area = mask.pixels().filter(|p| p.0[0] > 0).count() as u64;
    assert_eq!(
        area,
        rec["labels"][0]["pick"]["mask_area"].as_u64().unwrap()
    );
}

#[tokio::test]
async fn list_filters_cursor_and_dataset() {
    let app = TestApp::new(|_| {}).await;
    for seed in 0..3 {
        let (st, _) = app.post_parts(&synth(seed).parts(), None).await;
        assert_eq!(st, StatusCode::CREATED);
    }
    let (st, body, _) = app.get("/interactions?limit=2").await;
    assert_eq!(st, StatusCode::OK);
    let page: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(page["items"].as_array().unwrap().len(), 2);
    let cursor = page["next_cursor"].as_str().unwrap().to_string();
    let (_, body, _) = app
        .get(&format!("/interactions?limit=2&cursor={cursor}"))
        .await;
    let page2: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(page2["items"].as_array().unwrap().len(), 1);
    assert!(page2.get("next_cursor").is_none());
    for (q, n) in [
        ("label=positive", 3),
        ("label=negative", 0),
        ("robot=synth-robot", 3),
        ("robot=other", 0),
        ("background=checker&camera=1", 3),
        ("camera=7", 0),
        ("since=1700000001000&until=1700000002000", 1),
        ("since=2023-11-14T22:13:21Z", 2),
        ("model_version=m9", 0),
    ] {
        let (st, body, _) = app.get(&format!("/interactions?{q}")).await;
        assert_eq!(st, StatusCode::OK, "{q}");
        let v: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(v["items"].as_array().unwrap().len(), n, "{q}");
    }
    let (st, body, _) = app
        .send(
            Request::get("/dataset/coco")
                .header(header::HOST, "example:8080")
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(st, StatusCode::OK);
    let ds: commonfate_proto::coco::CocoDataset = serde_json::from_slice(&body).unwrap();
    assert_eq!(
        ds.images.len(),
        12,
        "3 interactions x 2 cameras x pick/place, all positive"
    );
    assert_eq!(ds.annotations.len(), 12);
    assert!(
        ds.images[0]
            .file_name
            .starts_with("http://example:8080/interactions/")
    );
    ds.validate().unwrap();
    let (_, body, _) = app.get("/dataset/coco?camera=0&kind=place").await;
    let ds: commonfate_proto::coco::CocoDataset = serde_json::from_slice(&body).unwrap();
    assert_eq!(ds.images.len(), 3);

    // export writes a loadable COCO dir
    let out = tempfile::tempdir().unwrap();
    let sel = crate::http::dataset::CocoSelection::default();
    crate::export::export_coco(&app.state.store, out.path(), &sel)
        .await
        .unwrap();
    let back = commonfate_proto::coco::CocoDataset::load(out.path()).unwrap();
    assert_eq!(back.images.len(), 12);
    for im in &back.images {
        let p = commonfate_proto::coco::CocoDataset::image_path(out.path(), im);
        assert_eq!(image::open(&p).unwrap().width(), W);
    }
}

#[tokio::test]
async fn a_push_with_an_empty_gripper_is_exported_as_a_score_only_positive() {
    let trusting = LabelConfig {
        trust_gripper: true,
        ..LabelConfig::default()
    };
    let app = TestApp::with_labeler(|_| {}, trusting).await;
    for (seed, holding) in [(1, "true"), (2, "false")] {
        let mut s = synth(seed);
        s.meta.idempotency_key = format!("held-{holding}");
        s.meta.tags.insert(
            commonfate_proto::wire::GRIPPER_HOLDING_TAG.into(),
            holding.into(),
        );
        let (st, rec) = app.post_parts(&s.parts(), None).await;
        assert_eq!(st, StatusCode::CREATED, "{rec}");
        assert_eq!(rec["labels"][0]["pick"]["positive"], true, "{rec}");
        let reason = if holding == "true" {
            "moved"
        } else {
            "not_held"
        };
        assert_eq!(rec["labels"][0]["pick"]["reason"], reason, "{rec}");
    }
    let (_, body, _) = app.get("/dataset/coco?camera=0&kind=pick").await;
    let ds: commonfate_proto::coco::CocoDataset = serde_json::from_slice(&body).unwrap();
    assert_eq!(ds.annotations.len(), 2);
    let flags: Vec<bool> = ds.annotations.iter().map(|a| a.score_only).collect();
    assert_eq!(flags, [false, true], "only the push is score-only");
    // `export` writes the flag, and `train --coco` reads the push as a score positive only.
    let out = tempfile::tempdir().unwrap();
    let sel = crate::http::dataset::CocoSelection {
        camera: Some(0),
        kind: Some(crate::label::ExampleKind::Pick),
        ..Default::default()
    };
    crate::export::export_coco(&app.state.store, out.path(), &sel)
        .await
        .unwrap();
    use commonfate_model::data::Dataset;
    let set = commonfate_model::data::TrainSet::from_coco(out.path()).unwrap();
    let score_only: Vec<bool> = (0..set.len())
        .flat_map(|i| set.image(i).objects.iter().map(|o| o.score_only))
        .collect();
    assert_eq!(score_only, [false, true]);

    // The default labeler ignores the tag: the same push is an ordinary positive.
    let plain = TestApp::new(|_| {}).await;
    let mut s = synth(2);
    s.meta.tags.insert(
        commonfate_proto::wire::GRIPPER_HOLDING_TAG.into(),
        "false".into(),
    );
    let (st, rec) = plain.post_parts(&s.parts(), None).await;
    assert_eq!(st, StatusCode::CREATED, "{rec}");
    assert_eq!(rec["labels"][0]["pick"]["reason"], "moved", "{rec}");
}

#[tokio::test]
async fn malformed_uploads_get_4xx_and_store_nothing() {
    let app = TestApp::new(|c| c.max_image_pixels = 200 * 200).await;
    let good = synth(5);
    let base = good.parts();
    let replace = |name: &str, ct: Option<&'static str>, bytes: Vec<u8>| -> Parts {
        base.iter()
            .map(|(n, c, b)| {
                if n == name {
                    (n.clone(), ct, bytes.clone())
                } else {
                    (n.clone(), *c, b.clone())
                }
            })
            .collect()
    };
    let without =
        |name: &str| -> Parts { base.iter().filter(|(n, _, _)| n != name).cloned().collect() };
    let mut meta_json: Value = serde_json::to_value(&good.meta).unwrap();
    meta_json["surprise"] = Value::from(1);
    let unknown_field = serde_json::to_vec(&meta_json).unwrap();
    let mut bad_px = good.meta.clone();
    bad_px.cameras[1].pick_px = [f64::from(W) + 5.0, 10.0];
    let bad_px = serde_json::to_vec(&bad_px).unwrap();
    let mut place_px = good.meta.clone();
    place_px.cameras[0].place_px = [-1.0, 10.0];
    let place_px = serde_json::to_vec(&place_px).unwrap();
    let png_bytes = &base.iter().find(|(n, _, _)| n == "before.0").unwrap().2;
    let truncated = png_bytes[..png_bytes.len() / 2].to_vec();
    let big = png(&image::RgbImage::new(300, 300));
    let other_size = png(&image::RgbImage::new(W, H + 1));
    let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec();
    let mut extra = base.clone();
    extra.push(("before.9".into(), Some("image/png"), png_bytes.clone()));
    let mut dup = base.clone();
    dup.push(("after.1".into(), Some("image/png"), png_bytes.clone()));

    let cases: Vec<(&str, Parts, StatusCode, &str)> = vec![
        (
            "bad json",
            replace("meta", Some("application/json"), b"{not json".to_vec()),
            StatusCode::BAD_REQUEST,
            "bad_request",
        ),
        (
            "unknown field",
            replace("meta", Some("application/json"), unknown_field),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "missing meta",
            without("meta"),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "missing image",
            without("lifted.1"),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "unknown part",
            extra,
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "duplicate part",
            dup,
            StatusCode::BAD_REQUEST,
            "bad_request",
        ),
        (
            "not an image",
            replace("after.0", Some("image/png"), b"hello, world".to_vec()),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "truncated",
            replace("before.0", Some("image/png"), truncated),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "text part",
            replace("before.0", Some("text/plain"), png_bytes.clone()),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "gif",
            replace("before.0", Some("application/octet-stream"), gif),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "over pixel limit",
            replace("lifted.0", Some("image/png"), big),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "size mismatch",
            replace("after.1", Some("image/png"), other_size),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "pick outside",
            replace("meta", Some("application/json"), bad_px),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
        (
            "place outside",
            replace("meta", Some("application/json"), place_px),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unprocessable",
        ),
    ];
    for (what, parts, want, code) in cases {
        let (st, body) = app.post_parts(&parts, None).await;
        assert_eq!(st, want, "{what}: {body}");
        assert_eq!(error_code(&body), code, "{what}");
    }
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 0);
    // not one blob written either
    let blobs = app
        .state
        .store
        .blobs()
        .root()
        .expect("a blob directory")
        .to_path_buf();
    let n = std::fs::read_dir(&blobs)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name() != "tmp")
        .count();
    assert_eq!(n, 0, "no blob for rejected uploads");

    // not multipart at all
    let (st, body, _) = app
        .send(
            Request::post("/interactions")
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{}"))
                .unwrap(),
        )
        .await;
    assert_eq!(st, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    assert_eq!(
        error_code(&serde_json::from_slice(&body).unwrap()),
        "unsupported_media_type"
    );
    // broken multipart framing
    let (st, body, _) = app
        .send(
            Request::post("/interactions")
                .header(
                    header::CONTENT_TYPE,
                    format!("multipart/form-data; boundary={BOUNDARY}"),
                )
                .body(Body::from(format!(
                    "--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"meta\"\r\n\r\n{{"
                )))
                .unwrap(),
        )
        .await;
    assert_eq!(
        st,
        StatusCode::BAD_REQUEST,
        "{}",
        String::from_utf8_lossy(&body)
    );
}

#[tokio::test]
async fn body_over_limit_is_413() {
    let app = TestApp::new(|c| c.max_body_bytes = 50_000).await;
    let (st, body) = app.post_parts(&synth(1).parts(), None).await;
    assert_eq!(st, StatusCode::PAYLOAD_TOO_LARGE, "{body}");
    assert_eq!(error_code(&body), "payload_too_large");
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 0);
}

#[tokio::test]
async fn auth_statuses() {
    let app = TestApp::new(|c| {
        c.worker_tokens = vec![Secret::new("wtok")];
        c.admin_tokens = vec![Secret::new("atok")];
    })
    .await;
    let parts = synth(3).parts();
    let (st, body) = app.post_parts(&parts, None).await;
    assert_eq!(
        (st, error_code(&body)),
        (StatusCode::UNAUTHORIZED, "unauthorized")
    );
    let (st, _) = app.post_parts(&parts, Some("wrong")).await;
    assert_eq!(st, StatusCode::UNAUTHORIZED);
    let (st, rec) = app.post_parts(&parts, Some("wtok")).await;
    assert_eq!(st, StatusCode::CREATED);
    let id = rec["id"].as_u64().unwrap();
    // reads are open by default
    assert_eq!(
        app.get(&format!("/interactions/{id}")).await.0,
        StatusCode::OK
    );
    let del = |tok: Option<&str>| {
        let mut r = Request::delete(format!("/interactions/{id}"));
        if let Some(t) = tok {
            r = r.header(header::AUTHORIZATION, format!("Bearer {t}"));
        }
        r.body(Body::empty()).unwrap()
    };
    let (st, body, _) = app.send(del(Some("wtok"))).await;
    assert_eq!(st, StatusCode::FORBIDDEN);
    assert_eq!(
        error_code(&serde_json::from_slice(&body).unwrap()),
        "forbidden"
    );
    assert_eq!(app.send(del(Some("atok"))).await.0, StatusCode::NO_CONTENT);
    assert_eq!(app.send(del(Some("atok"))).await.0, StatusCode::NOT_FOUND);

    let protected = TestApp::new(|c| {
        c.worker_tokens = vec![Secret::new("wtok")];
        c.protect_reads = true;
    })
    .await;
    assert_eq!(
        protected.get("/interactions").await.0,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        protected.get("/dataset/coco").await.0,
        StatusCode::UNAUTHORIZED
    );
    let ok = Request::get("/interactions")
        .header(header::AUTHORIZATION, "Bearer wtok")
        .body(Body::empty())
        .unwrap();
    assert_eq!(protected.send(ok).await.0, StatusCode::OK);
    // health stays open for probes
    assert_eq!(protected.get("/healthz").await.0, StatusCode::OK);
}

#[tokio::test]
async fn not_found_bad_query_overload_and_not_ready() {
    let app = TestApp::new(|c| {
        c.ingest_concurrency = 1;
        c.ingest_queue = 0;
    })
    .await;
    for uri in [
        "/interactions/99",
        "/nope",
        "/interactions/abc",
        "/interactions/1/cameras/0/before",
    ] {
        let (st, body, _) = app.get(uri).await;
        assert_eq!(st, StatusCode::NOT_FOUND, "{uri}");
        assert_eq!(
            error_code(&serde_json::from_slice(&body).unwrap()),
            "not_found"
        );
    }
    for uri in [
        "/interactions?label=maybe",
        "/interactions?cursor=x",
        "/interactions?limit=0",
        "/interactions?since=yesterday",
        "/interactions?bogus=1",
        "/dataset/coco?kind=x",
    ] {
        let (st, body, _) = app.get(uri).await;
        assert_eq!(st, StatusCode::BAD_REQUEST, "{uri}");
        assert_eq!(
            error_code(&serde_json::from_slice(&body).unwrap()),
            "bad_request"
        );
    }
    let (st, _, _) = app
        .send(Request::put("/healthz").body(Body::empty()).unwrap())
        .await;
    assert_eq!(st, StatusCode::METHOD_NOT_ALLOWED);

    // one upload "in flight" fills the only slot (concurrency 1, queue 0): the next is 429
    app.state
        .ingest_waiting
        .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let (st, body) = app.post_parts(&synth(1).parts(), None).await;
    assert_eq!(
        (st, error_code(&body)),
        (StatusCode::TOO_MANY_REQUESTS, "overloaded")
    );
    app.state
        .ingest_waiting
        .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    let (st, _) = app.post_parts(&synth(1).parts(), None).await;
    assert_eq!(st, StatusCode::CREATED);

    assert_eq!(app.get("/healthz").await.0, StatusCode::OK);
    app.state.store.close().await;
    let (st, body, _) = app.get("/healthz").await;
    assert_eq!(st, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(
        error_code(&serde_json::from_slice(&body).unwrap()),
        "not_ready"
    );
}

#[tokio::test]
async fn metrics_and_openapi() {
    let app = TestApp::new(|_| {}).await;
    let (st, _) = app.post_parts(&synth(8).parts(), None).await;
    assert_eq!(st, StatusCode::CREATED);
    let (st, body, _) = app.get("/metrics").await;
    assert_eq!(st, StatusCode::OK);
    let text = String::from_utf8(body).unwrap();
    for name in [
        "commonfate_uploads_total",
        "commonfate_labels_total",
        "commonfate_label_duration_seconds_bucket",
        "commonfate_http_requests_total",
    ] {
        assert!(text.contains(name), "{name} missing from:\n{text}");
    }
    let (st, body, _) = app.get("/openapi.json").await;
    assert_eq!(st, StatusCode::OK);
    let doc: Value = serde_json::from_slice(&body).unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for p in [
        "/interactions",
        "/interactions/{id}",
        "/interactions/{id}/cameras/{camera}/{name}",
        "/dataset/coco",
        "/healthz",
        "/metrics",
    ] {
        assert!(doc["paths"].get(p).is_some(), "{p} missing");
    }
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
}

/// Serves `app` on a loopback port it keeps bound (no bind-drop-rebind race).
async fn serve(app: &TestApp) -> std::net::SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let router = app.router();
    tokio::spawn(async move { axum::serve(listener, router).await });
    addr
}

/// Writes the head of an upload and `sent` bytes of its `body` on a new connection.
async fn start_upload(
    addr: std::net::SocketAddr,
    body: &[u8],
    sent: usize,
) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST /interactions HTTP/1.1\r\nhost: test\r\nconnection: close\r\n\
         content-type: multipart/form-data; boundary={BOUNDARY}\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    conn.write_all(head.as_bytes()).await.unwrap();
    conn.write_all(&body[..sent]).await.unwrap();
    conn
}

/// Reads a whole `connection: close` response: its status and JSON body.
async fn read_response(mut conn: tokio::net::TcpStream) -> (u16, Value) {
    use tokio::io::AsyncReadExt;
    let mut raw = Vec::new();
    conn.read_to_end(&mut raw).await.unwrap();
    let text = String::from_utf8_lossy(&raw);
    let status = text[9..12].parse().unwrap();
    let body = text.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    (status, serde_json::from_str(body).unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_uploads_hold_no_processing_slot_and_time_out() {
    let app = TestApp::new(|c| {
        c.ingest_concurrency = 2;
        c.ingest_queue = 8;
        c.body_idle_secs = 2;
    })
    .await;
    let addr = serve(&app).await;
    let body = multipart_body(&synth(1).parts(), BOUNDARY);
    // Twice as many stalled clients as processing slots: headers and half the body, then
    // nothing.
    let mut stalled = Vec::new();
    for _ in 0..4 {
        stalled.push(start_upload(addr, &body, body.len() / 2).await);
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let started = std::time::Instant::now();
    let good = multipart_body(&synth(2).parts(), BOUNDARY);
    let (status, rec) = read_response(start_upload(addr, &good, good.len()).await).await;
    let waited = started.elapsed();
    assert_eq!(status, 201, "{rec}");
    assert!(
        waited < std::time::Duration::from_millis(1500),
        "a complete upload waited {waited:?} behind stalled ones"
    );
    // Each stalled upload is given up after the body's idle time, with the JSON error.
    for conn in stalled {
        let (status, err) = read_response(conn).await;
        assert_eq!((status, error_code(&err)), (408, "timeout"), "{err}");
    }
    assert!(started.elapsed() < std::time::Duration::from_secs(10));
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 1);
    assert_eq!(
        app.state
            .ingest_receiving
            .load(std::sync::atomic::Ordering::SeqCst),
        0
    );
}

#[tokio::test]
async fn every_error_status_is_the_json_shape() {
    let app = TestApp::new(|c| c.max_body_bytes = 10_000).await;
    let json = |h: &header::HeaderMap| {
        h.get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.starts_with("application/json"))
    };
    let long = format!("/interactions?cursor={}", "a".repeat(9000));
    let cases: Vec<(Request<Body>, StatusCode, &str)> = vec![
        (
            Request::put("/healthz").body(Body::empty()).unwrap(),
            StatusCode::METHOD_NOT_ALLOWED,
            "method_not_allowed",
        ),
        (
            Request::get(long.as_str()).body(Body::empty()).unwrap(),
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
        ),
        (
            Request::post("/models")
                .header(header::CONTENT_TYPE, "text/plain")
                .body(Body::from("x"))
                .unwrap(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            Request::post("/segment")
                .header(header::CONTENT_TYPE, "image/png")
                .body(Body::from(vec![0u8; 20_000]))
                .unwrap(),
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
        ),
    ];
    for (req, want, code) in cases {
        let what = format!(
            "{} {}",
            req.method(),
            &req.uri().to_string()[..20.min(req.uri().to_string().len())]
        );
        let (st, body, headers) = app.send(req).await;
        assert_eq!(st, want, "{what}: {}", String::from_utf8_lossy(&body));
        assert!(json(&headers), "{what}: {headers:?}");
        let v: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(error_code(&v), code, "{what}");
    }
}

#[tokio::test]
async fn tiny_images_are_refused_and_nothing_is_stored() {
    let app = TestApp::new(|_| {}).await;
    let mut parts = synth(3).parts();
    let small = png(&image::RgbImage::new(16, 16));
    for p in parts.iter_mut().filter(|p| p.0 != "meta") {
        p.2 = small.clone();
    }
    let (st, body) = app.post_parts(&parts, None).await;
    assert_eq!(
        (st, error_code(&body)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{body}"
    );
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("minimum")
    );
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 0);
}

#[test]
fn token_like_query_parameters_are_redacted_in_logs() {
    let uri: axum::http::Uri = "/models/3/onnx?access_token=s3cr3t&limit=5&api_key=k&x"
        .parse()
        .unwrap();
    let logged = crate::http::redacted(&uri);
    assert_eq!(
        logged,
        "/models/3/onnx?access_token=REDACTED&limit=5&api_key=REDACTED&x"
    );
    assert_eq!(
        crate::http::redacted(&"/healthz".parse().unwrap()),
        "/healthz"
    );
}

#[tokio::test]
async fn timestamps_beyond_the_stored_range_are_refused() {
    let app = TestApp::new(|_| {}).await;
    let mut s = synth(4);
    // Above i64::MAX: once stored wrapped (as −1) and then mis-filtered.
    s.meta.started_at_ms = 1 << 63;
    s.meta.finished_at_ms = (1 << 63) + 5;
    let (st, body) = app.post_parts(&s.parts(), None).await;
    assert_eq!(
        (st, error_code(&body)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{body}"
    );
    assert_eq!(app.state.store.count_interactions().await.unwrap(), 0);
}
