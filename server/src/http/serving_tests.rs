//! Router tests of serving: `POST /segment` statuses and answers, model versions (upload,
//! activation, ONNX download), a corrupt model never replacing a good one, hot swap under a
//! steady stream of requests, and agreement with `commonfate eval`'s predictions.

use std::path::Path;
use std::sync::Arc;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use commonfate_model::config::NetConfig;
use commonfate_proto::mask::Mask;
use commonfate_proto::wire::SegmentResponse;
use serde_json::Value;

use super::tests::{TestApp, error_code};
use crate::config::Secret;
use crate::synth::{multipart_body, png};

const BOUNDARY: &str = "XmodelBOUNDARY";

fn tiny() -> NetConfig {
    NetConfig {
        scales: vec![0.5, 1.0],
        ..NetConfig::tiny()
    }
}

fn write_model(dir: &Path, seed: u64) {
    commonfate_model::train::write_untrained(dir, &tiny(), seed).unwrap();
}

fn scene_png(w: u32, h: u32) -> Vec<u8> {
    png(&crate::engine::probe_image(w, h))
}

async fn with_model(
    tweak: impl FnOnce(&mut crate::config::ServerConfig),
) -> (TestApp, tempfile::TempDir) {
    let app = TestApp::new(tweak).await;
    let models = tempfile::tempdir().unwrap();
    write_model(&models.path().join("a"), 1);
    app.state
        .registry
        .restore(Some(&models.path().join("a")))
        .await
        .unwrap();
    (app, models)
}

async fn segment(
    app: &TestApp,
    query: &str,
    ct: &str,
    body: Vec<u8>,
) -> (StatusCode, Value, header::HeaderMap) {
    let req = Request::post(format!("/segment{query}"))
        .header(header::CONTENT_TYPE, ct)
        .body(Body::from(body))
        .unwrap();
    let (s, b, h) = app.send(req).await;
    (s, serde_json::from_slice(&b).unwrap_or(Value::Null), h)
}

fn model_parts(dir: &Path) -> Vec<(String, Option<&'static str>, Vec<u8>)> {
    ["config.json", "trunk.onnx", "mask.onnx", "weights.bpk"]
        .iter()
        .map(|f| (f.to_string(), None, std::fs::read(dir.join(f)).unwrap()))
        .collect()
}

async fn upload(
    app: &TestApp,
    parts: &[(String, Option<&str>, Vec<u8>)],
    query: &str,
    token: Option<&str>,
) -> (StatusCode, Value) {
    let mut req = Request::post(format!("/models{query}")).header(
        header::CONTENT_TYPE,
        format!("multipart/form-data; boundary={BOUNDARY}"),
    );
    if let Some(t) = token {
        req = req.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    let (s, b, _) = app
        .send(
            req.body(Body::from(multipart_body(parts, BOUNDARY)))
                .unwrap(),
        )
        .await;
    (s, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

async fn post_empty(app: &TestApp, uri: &str) -> (StatusCode, Value) {
    let (s, b, _) = app
        .send(Request::post(uri).body(Body::empty()).unwrap())
        .await;
    (s, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

#[tokio::test]
async fn segment_without_a_model_is_503_with_retry_after() {
    let app = TestApp::new(|_| {}).await;
    let (s, v, h) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE, "{v}");
    assert_eq!(error_code(&v), "not_ready");
    assert!(v["error"]["message"].as_str().unwrap().contains("no model"));
    assert_eq!(h.get(header::RETRY_AFTER).unwrap(), "1");
    let (s, v, _) = app.get("/models").await;
    assert_eq!(s, StatusCode::OK);
    let v: Value = serde_json::from_slice(&v).unwrap();
    assert_eq!(v["active"], Value::Null);
    assert_eq!(v["models"].as_array().unwrap().len(), 0);
}

#[tokio::test]
async fn segment_answers_hypotheses_consistent_with_their_masks() {
    let (app, _m) = with_model(|_| {}).await;
    let (s, v, _) = segment(&app, "?max=5", "image/png", scene_png(200, 150)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let r: SegmentResponse = serde_json::from_value(v).unwrap();
    assert_eq!(r.model_version, "v1");
    assert_eq!((r.width, r.height), (200, 150));
    assert!(!r.hypotheses.is_empty() && r.hypotheses.len() <= 5);
    for (i, h) in r.hypotheses.iter().enumerate() {
        assert_eq!(h.id as usize, i);
        let m = Mask::from_rle(&h.mask).unwrap();
        assert_eq!((m.width(), m.height()), (200, 150));
        assert_eq!(m.area(), h.area);
        assert_eq!(m.bbox().unwrap(), h.bbox);
        assert_eq!(m.centroid().unwrap(), h.centroid);
        assert!((0.0..=1.0).contains(&h.score));
        if i > 0 {
            assert!(h.score <= r.hypotheses[i - 1].score);
        }
    }
    // min_score 1 keeps nothing above it.
    let (s, v, _) = segment(&app, "?min_score=1", "image/png", scene_png(200, 150)).await;
    assert_eq!(s, StatusCode::OK);
    assert!(v["hypotheses"].as_array().unwrap().is_empty());
    // No embeddings unless asked for; with embed=true the same hypotheses, each with a unit
    // vector of the model's feature width.
    assert!(r.hypotheses.iter().all(|h| h.embedding.is_none()));
    let (s, v, _) = segment(&app, "?max=5&embed=true", "image/png", scene_png(200, 150)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let e: SegmentResponse = serde_json::from_value(v).unwrap();
    assert_eq!(e.hypotheses.len(), r.hypotheses.len());
    let channels = tiny().feature_channels;
    for (a, b) in e.hypotheses.iter().zip(&r.hypotheses) {
        assert_eq!(a.mask, b.mask);
        let v = a.embedding.as_ref().expect("an embedding");
        assert_eq!(v.len(), channels);
        let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4 || norm == 0.0, "norm {norm}");
    }
    let (s, _, _) = segment(&app, "?embed=maybe", "image/png", scene_png(200, 150)).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
}

#[tokio::test]
async fn segment_error_statuses() {
    let (app, _m) = with_model(|c| c.max_body_bytes = 200_000).await;
    let img = scene_png(64, 48);
    let (s, v, _) = segment(&app, "", "text/plain", img.clone()).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
    );
    let (s, v, _) = segment(&app, "", "image/png", b"not a png at all".to_vec()).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable")
    );
    let (s, v, _) = segment(&app, "", "image/jpeg", img.clone()).await;
    assert_eq!(
        s,
        StatusCode::UNPROCESSABLE_ENTITY,
        "PNG bytes sent as JPEG: {v}"
    );
    let (s, v, _) = segment(&app, "?max=0", "image/png", img.clone()).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::BAD_REQUEST, "bad_request")
    );
    let (s, _, _) = segment(&app, "?nms_iou=2", "image/png", img.clone()).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (s, _, _) = segment(&app, "?bogus=1", "image/png", img.clone()).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (s, v, _) = segment(&app, "", "image/png", vec![0u8; 300_000]).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large")
    );
    let (s, _, _) = app.get("/segment").await;
    assert_eq!(s, StatusCode::METHOD_NOT_ALLOWED);
}

#[tokio::test]
async fn segment_work_is_bounded_before_decoding() {
    // A uniform 3000×3000 PNG is a few tens of kB and under --max-image-pixels, but at the
    // model's two scales it is ~11.8 M trunk pixels: over the default budget, refused at once.
    let (app, _m) = with_model(|_| {}).await;
    let big = png(&image::RgbImage::from_pixel(
        3000,
        3000,
        image::Rgb([90, 90, 90]),
    ));
    assert!(big.len() < 200_000, "{} bytes", big.len());
    let started = std::time::Instant::now();
    let (s, v, _) = segment(&app, "", "image/png", big).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{v}"
    );
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("--max-segment-pixels"),
        "{v}"
    );
    assert!(started.elapsed().as_secs_f64() < 2.0);

    // The budget counts the scales asked for: fewer scales fit a tighter budget.
    let (app, _m) = with_model(|c| c.max_segment_pixels = 20_000).await;
    let img = scene_png(96, 80);
    let (s, v, _) = segment(&app, "", "image/png", img.clone()).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    let (s, v, _) = segment(&app, "?scales=0.5&windows=8", "image/png", img.clone()).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    for bad in ["?scales=3", "?scales=a", "?windows=0", "?windows=501"] {
        let (s, v, _) = segment(&app, bad, "image/png", img.clone()).await;
        assert_eq!(
            (s, error_code(&v)),
            (StatusCode::BAD_REQUEST, "bad_request"),
            "{bad}"
        );
    }
}

#[tokio::test]
async fn segment_refuses_a_decompression_bomb_from_its_header() {
    // 87 bytes declaring 100,000 × 100,000 RGB pixels (30 GB decoded): refused from the
    // header, before a decoder or a pixel buffer exists.
    let (app, _m) = with_model(|_| {}).await;
    let bomb = crate::synth::png_declaring(100_000, 100_000);
    assert!(bomb.len() < 100, "{} bytes", bomb.len());
    let started = std::time::Instant::now();
    let (s, v, _) = segment(&app, "", "image/png", bomb).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{v}"
    );
    let message = v["error"]["message"].as_str().unwrap();
    assert!(message.contains("100000x100000 exceeds the limit"), "{v}");
    assert!(started.elapsed().as_secs_f64() < 1.0);
    // Inside the limits, a header without the pixel data behind it is 422, not a 500.
    let (s, v, _) = segment(&app, "", "image/png", crate::synth::png_declaring(64, 64)).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{v}"
    );
    assert_eq!(app.state.engine.computed(), 0);
}

#[tokio::test]
async fn segment_needs_a_worker_token_when_auth_is_on() {
    let (app, _m) = with_model(|c| {
        c.worker_tokens = vec![Secret::new("w")];
        c.admin_tokens = vec![Secret::new("root")];
    })
    .await;
    let (s, _, _) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let req = Request::post("/segment")
        .header(header::CONTENT_TYPE, "image/png")
        .header(header::AUTHORIZATION, "Bearer w")
        .body(Body::from(scene_png(64, 48)))
        .unwrap();
    assert_eq!(app.send(req).await.0, StatusCode::OK);
    // Model management is for admins.
    let m = tempfile::tempdir().unwrap();
    write_model(m.path(), 2);
    let (s, _) = upload(&app, &model_parts(m.path()), "", Some("w")).await;
    assert_eq!(s, StatusCode::FORBIDDEN);
    let (s, v) = upload(&app, &model_parts(m.path()), "", Some("root")).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
}

#[tokio::test]
async fn models_list_get_onnx_upload_activate() {
    let (app, _m) = with_model(|_| {}).await;
    let (s, b, _) = app.get("/models").await;
    assert_eq!(s, StatusCode::OK);
    let v: Value = serde_json::from_slice(&b).unwrap();
    assert_eq!(v["active"], "v1");
    assert_eq!(v["models"][0]["source"], "cli");
    assert_eq!(v["models"][0]["active"], true);
    let (s, b, _) = app.get("/models/v1").await;
    assert_eq!(s, StatusCode::OK);
    let v1: Value = serde_json::from_slice(&b).unwrap();
    let dir = app
        .state
        .config
        .data
        .join("models")
        .join(v1["dir"].as_str().unwrap());
    let (s, b, h) = app.get("/models/v1/onnx").await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(h.get(header::CONTENT_TYPE).unwrap(), "application/onnx");
    assert_eq!(b, std::fs::read(dir.join("trunk.onnx")).unwrap());
    let (_, b, _) = app.get("/models/1/onnx?part=mask").await;
    assert_eq!(b, std::fs::read(dir.join("mask.onnx")).unwrap());
    assert_eq!(
        app.get("/models/v1/onnx?part=head").await.0,
        StatusCode::BAD_REQUEST
    );
    assert_eq!(app.get("/models/v9").await.0, StatusCode::NOT_FOUND);
    assert_eq!(app.get("/models/vx").await.0, StatusCode::BAD_REQUEST);
    assert_eq!(
        post_empty(&app, "/models/v9/activate").await.0,
        StatusCode::NOT_FOUND
    );

    // Upload a second model: registered inactive, then activated.
    let m = tempfile::tempdir().unwrap();
    write_model(m.path(), 2);
    let (s, v) = upload(&app, &model_parts(m.path()), "", None).await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(
        (v["version"].as_str(), v["active"].as_bool()),
        (Some("v2"), Some(false))
    );
    assert!(v["metrics"]["probe_ms"].as_f64().unwrap() > 0.0);
    let (_, r, _) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(r["model_version"], "v1");
    let (s, v) = post_empty(&app, "/models/v2/activate").await;
    assert_eq!(
        (s, v["active"].as_bool()),
        (StatusCode::OK, Some(true)),
        "{v}"
    );
    let (_, r, _) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(r["model_version"], "v2");
    let (_, b, _) = app.get("/models").await;
    let v: Value = serde_json::from_slice(&b).unwrap();
    assert_eq!(v["active"], "v2");
    assert_eq!(v["models"][1]["active"], false);

    // Upload with ?activate=true.
    let (s, v) = upload(&app, &model_parts(m.path()), "?activate=true", None).await;
    assert_eq!(
        (s, v["version"].as_str()),
        (StatusCode::CREATED, Some("v3"))
    );
    assert_eq!(app.state.engine.active_version().as_deref(), Some("v3"));
}

#[tokio::test]
async fn restore_sweeps_staging_leftovers_and_matches_models_by_config_too() {
    let app = TestApp::new(|_| {}).await;
    let models_dir = app.state.config.data.join("models");
    for d in [".upload-1-2", ".incoming-3"] {
        std::fs::create_dir_all(models_dir.join(d)).unwrap();
        std::fs::write(models_dir.join(d).join("trunk.onnx"), b"partial").unwrap();
    }
    let m = tempfile::tempdir().unwrap();
    write_model(&m.path().join("a"), 1);
    app.state
        .registry
        .restore(Some(&m.path().join("a")))
        .await
        .unwrap();
    assert!(!models_dir.join(".upload-1-2").exists());
    assert!(!models_dir.join(".incoming-3").exists());
    // The same directory again: the stored version is reused.
    app.state
        .registry
        .restore(Some(&m.path().join("a")))
        .await
        .unwrap();
    assert_eq!(
        app.state.store.list_model_versions().await.unwrap().len(),
        1
    );
    // The same ONNX graphs with another config.json: another model, registered and served.
    let b = m.path().join("b");
    std::fs::create_dir_all(&b).unwrap();
    for f in ["trunk.onnx", "mask.onnx", "weights.bpk", "config.json"] {
        std::fs::copy(m.path().join("a").join(f), b.join(f)).unwrap();
    }
    let mut cfg: Value =
        serde_json::from_slice(&std::fs::read(b.join("config.json")).unwrap()).unwrap();
    cfg["scales"] = serde_json::json!([1.0]);
    std::fs::write(b.join("config.json"), serde_json::to_vec(&cfg).unwrap()).unwrap();
    app.state.registry.restore(Some(&b)).await.unwrap();
    let versions = app.state.store.list_model_versions().await.unwrap();
    assert_eq!(versions.len(), 2);
    let active = app
        .state
        .store
        .active_model_version()
        .await
        .unwrap()
        .unwrap();
    assert_eq!(active.config["scales"], serde_json::json!([1.0]));
}

#[tokio::test]
async fn corrupt_models_are_refused_and_the_old_one_keeps_serving() {
    let (app, _m) = with_model(|_| {}).await;
    let m = tempfile::tempdir().unwrap();
    write_model(m.path(), 2);
    let models_dir = app.state.config.data.join("models");
    let entries = || std::fs::read_dir(&models_dir).unwrap().count();
    let before = entries();

    // Absurd geometry is refused before loading.
    let mut parts = model_parts(m.path());
    let mut cfg: Value = serde_json::from_slice(&parts[0].2).unwrap();
    cfg["scales"] = serde_json::json!([1000.0]);
    parts[0].2 = serde_json::to_vec(&cfg).unwrap();
    let started = std::time::Instant::now();
    let (s, v) = upload(&app, &parts, "?activate=true", None).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{v}"
    );
    assert!(
        v["error"]["message"].as_str().unwrap().contains("scales"),
        "{v}"
    );
    assert!(started.elapsed().as_secs_f64() < 5.0);
    // An oversized config.json is refused too; neither leaves a file behind.
    let mut parts = model_parts(m.path());
    let mut cfg: Value = serde_json::from_slice(&parts[0].2).unwrap();
    cfg["padding"] = Value::String("x".repeat(100_000));
    parts[0].2 = serde_json::to_vec(&cfg).unwrap();
    let (s, v) = upload(&app, &parts, "", None).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert_eq!(entries(), before);
    assert_eq!(
        app.state.store.list_model_versions().await.unwrap().len(),
        1
    );

    // A corrupt trunk.onnx is refused at upload: 422, nothing registered, nothing left.
    let mut parts = model_parts(m.path());
    let half = parts[1].2.len() / 2;
    parts[1].2.truncate(half);
    let (s, v) = upload(&app, &parts, "?activate=true", None).await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
        "{v}"
    );
    assert_eq!(entries(), before);
    // Missing a required part.
    let (s, v) = upload(&app, &model_parts(m.path())[..2], "", None).await;
    assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("mask.onnx"),
        "{v}"
    );
    // Unknown part.
    let mut parts = model_parts(m.path());
    parts.push(("evil.sh".into(), None, b"rm -rf".to_vec()));
    assert_eq!(
        upload(&app, &parts, "", None).await.0,
        StatusCode::UNPROCESSABLE_ENTITY
    );
    assert_eq!(
        app.state.store.list_model_versions().await.unwrap().len(),
        1
    );

    // A good upload whose files are later corrupted on disk: activation answers 422.
    let (s, v) = upload(&app, &model_parts(m.path()), "", None).await;
    assert_eq!(s, StatusCode::CREATED);
    let dir = models_dir.join(v["dir"].as_str().unwrap());
    std::fs::write(dir.join("mask.onnx"), b"garbage").unwrap();
    let (s, v) = post_empty(&app, "/models/v2/activate").await;
    assert_eq!(
        (s, error_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable")
    );
    assert_eq!(app.state.engine.active_version().as_deref(), Some("v1"));
    let (s, r, _) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(
        (s, r["model_version"].as_str()),
        (StatusCode::OK, Some("v1"))
    );
    assert_eq!(
        app.state
            .store
            .active_model_version()
            .await
            .unwrap()
            .unwrap()
            .version,
        "v1"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn hot_swap_under_four_clients_fails_no_request() {
    let (app, _m) = with_model(|c| c.segment_queue = 64).await;
    let m = tempfile::tempdir().unwrap();
    write_model(m.path(), 2);
    let (s, _) = upload(&app, &model_parts(m.path()), "", None).await;
    assert_eq!(s, StatusCode::CREATED);
    let app = Arc::new(app);
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let swapped = Arc::new(std::sync::atomic::AtomicBool::new(false));
    // Requests answered, and those of them sent after the swap returned.
    let done = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let done_after = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut clients = Vec::new();
    for _ in 0..4 {
        let (app, stop, swapped) = (app.clone(), stop.clone(), swapped.clone());
        let (done, done_after) = (done.clone(), done_after.clone());
        clients.push(tokio::spawn(async move {
            let mut seen = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let after_swap = swapped.load(std::sync::atomic::Ordering::SeqCst);
                let (s, v, _) = segment(&app, "", "image/png", scene_png(96, 80)).await;
                assert_eq!(s, StatusCode::OK, "{v}");
                let version = v["model_version"].as_str().unwrap().to_string();
                if after_swap {
                    assert_eq!(
                        version, "v2",
                        "a request sent after the swap returned got the old model"
                    );
                    done_after.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                }
                done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                seen.push(version);
            }
            seen
        }));
    }
    // Waits on counts, not on time: the swap happens while all four clients are busy, and
    // the test stops once requests sent after it have come back.
    let until = |n: &Arc<std::sync::atomic::AtomicUsize>, at_least: usize| {
        let n = n.clone();
        async move {
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
            while n.load(std::sync::atomic::Ordering::SeqCst) < at_least {
                assert!(std::time::Instant::now() < deadline, "clients stalled");
                tokio::time::sleep(std::time::Duration::from_millis(5)).await;
            }
        }
    };
    until(&done, 8).await;
    let (s, v) = post_empty(&app, "/models/v2/activate").await;
    assert_eq!(s, StatusCode::OK, "{v}");
    swapped.store(true, std::sync::atomic::Ordering::SeqCst);
    until(&done_after, 8).await;
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let mut all = Vec::new();
    for c in clients {
        all.extend(c.await.unwrap());
    }
    assert!(
        all.iter().any(|v| v == "v1") && all.iter().any(|v| v == "v2"),
        "{all:?}"
    );
    assert!(all.iter().all(|v| v == "v1" || v == "v2"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn full_queue_answers_429_with_retry_after() {
    let (app, _m) = with_model(|c| c.segment_queue = 1).await;
    let app = Arc::new(app);
    let img = scene_png(430, 350);
    let mut tasks = Vec::new();
    for _ in 0..24 {
        let (app, img) = (app.clone(), img.clone());
        tasks.push(tokio::spawn(async move {
            let (s, _, h) = segment(&app, "", "image/png", img).await;
            (s, h.get(header::RETRY_AFTER).cloned())
        }));
    }
    let mut busy = 0;
    for t in tasks {
        let (s, retry) = t.await.unwrap();
        match s {
            StatusCode::OK => {}
            StatusCode::TOO_MANY_REQUESTS => {
                busy += 1;
                assert_eq!(retry.unwrap(), "1");
            }
            other => panic!("unexpected {other}"),
        }
    }
    assert!(
        busy > 0,
        "24 simultaneous requests on a queue of 1 never saw 429"
    );
}

#[tokio::test]
async fn segment_matches_eval_predictions_on_sim_test_images() {
    use commonfate_sim::dataset::{DatasetSpec, Preset, write_dataset};
    let (app, m) = with_model(|_| {}).await;
    let data = tempfile::tempdir().unwrap();
    let spec = DatasetSpec {
        count: 2,
        ..DatasetSpec::preset(Preset::Test, 3)
    };
    let coco = data.path().join("test");
    write_dataset(&spec, &coco, false, 1, &|| {}).unwrap();
    let gt = commonfate_proto::coco::CocoDataset::load(&coco).unwrap();
    let engine = commonfate_model::proposals::ProposalEngine::load(
        &m.path().join("a"),
        &commonfate_model::runtime::RuntimeOptions { threads: 2 },
    )
    .unwrap();
    let out = commonfate_model::eval_cli::evaluate_dir(
        &engine,
        &coco,
        &gt,
        &commonfate_model::proposals::ProposalOptions::default(),
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    // Told to stop before the second image: no outcome, and the second image never run.
    let bar = indicatif::ProgressBar::hidden();
    let stopped = commonfate_model::eval_cli::evaluate_dir_until(
        &engine,
        &coco,
        &gt,
        &commonfate_model::proposals::ProposalOptions::default(),
        &bar,
        &|| bar.position() >= 1,
    )
    .unwrap();
    assert!(stopped.is_none());
    assert_eq!(bar.position(), 1);
    let mut compared = 0;
    for img in &gt.images {
        let bytes =
            std::fs::read(commonfate_proto::coco::CocoDataset::image_path(&coco, img)).unwrap();
        let (s, v, _) = segment(&app, "?max=100", "image/png", bytes).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        let r: SegmentResponse = serde_json::from_value(v).unwrap();
        let want: Vec<_> = out
            .detections
            .iter()
            .filter(|d| d.image_id == img.id)
            .collect();
        assert_eq!(r.hypotheses.len(), want.len(), "image {}", img.id);
        for (h, d) in r.hypotheses.iter().zip(&want) {
            assert_eq!(h.mask, d.segmentation);
            assert!((h.score - d.score).abs() < 1e-9);
            compared += 1;
        }
    }
    assert!(
        compared > 0,
        "the model proposed nothing: the comparison would be vacuous"
    );
}

/// `GET /training`'s body.
async fn training(app: &TestApp) -> Value {
    let (_, b, _) = app.get("/training").await;
    serde_json::from_slice(&b).unwrap()
}

async fn upload_synth(app: &TestApp, seeds: std::ops::Range<u64>) {
    for seed in seeds {
        let s = crate::synth::SynthInteraction::generate(seed, 2, 160, 120);
        let req = Request::post("/interactions")
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={BOUNDARY}"),
            )
            .body(Body::from(multipart_body(&s.parts(), BOUNDARY)))
            .unwrap();
        let (status, b, _) = app.send(req).await;
        assert_eq!(
            status,
            StatusCode::CREATED,
            "{}",
            String::from_utf8_lossy(&b)
        );
    }
}

fn scheduler(app: &TestApp) -> crate::scheduler::Scheduler {
    crate::scheduler::Scheduler::new(
        app.state.store.clone(),
        app.state.registry.clone(),
        app.state.config.clone(),
        app.state.leadership.clone(),
    )
}

fn fast_training(c: &mut crate::config::ServerConfig) {
    c.update_interval = 3;
    c.train_steps = 2;
    c.train_batch = 4;
    c.train_preset = "tiny".into();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scheduler_trains_from_scratch_then_fine_tunes_and_swaps() {
    use crate::scheduler::StepOutcome;
    use crate::store::RunState;
    let app = TestApp::new(fast_training).await;
    let s = scheduler(&app);
    assert_eq!(s.step().await.unwrap(), StepOutcome::NotDue { pending: 0 });
    upload_synth(&app, 1..3).await;
    assert_eq!(s.step().await.unwrap(), StepOutcome::NotDue { pending: 2 });
    upload_synth(&app, 3..4).await;
    // Due: no active model yet, so it trains the tiny preset from scratch and serves it.
    let StepOutcome::Ran { state, version, .. } = s.step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!(
        (state, version.as_deref()),
        (RunState::Succeeded, Some("v1"))
    );
    assert_eq!(app.state.engine.active_version().as_deref(), Some("v1"));
    let v1 = app.state.store.get_model_version(1).await.unwrap().unwrap();
    assert_eq!(
        (v1.parent.as_deref(), v1.interactions_seen),
        (None, Some(3))
    );
    assert_eq!(s.step().await.unwrap(), StepOutcome::NotDue { pending: 0 });

    // Three more: fine-tuned from v1, swapped in, answers name it.
    upload_synth(&app, 4..7).await;
    let StepOutcome::Ran { state, version, .. } = s.step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!(
        (state, version.as_deref()),
        (RunState::Succeeded, Some("v2"))
    );
    let v2 = app.state.store.get_model_version(2).await.unwrap().unwrap();
    assert_eq!(
        (v2.parent.as_deref(), v2.interactions_seen),
        (Some("v1"), Some(6))
    );
    assert!(v2.metrics["train_seconds"].as_f64().unwrap() > 0.0);
    assert!(v2.metrics["load_seconds"].as_f64().unwrap() > 0.0);
    let (_, r, _) = segment(&app, "", "image/png", scene_png(64, 48)).await;
    assert_eq!(r["model_version"], "v2");

    let (status, b, _) = app.get("/training").await;
    assert_eq!(status, StatusCode::OK);
    let t: Value = serde_json::from_slice(&b).unwrap();
    assert_eq!(t["update_interval"], 3);
    assert_eq!(t["pending"], 0);
    let runs = t["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert_eq!(runs[0]["state"], "succeeded");
    assert_eq!(runs[0]["result"], "v2");
    assert_eq!(runs[0]["parent"], "v1");
    assert_eq!(runs[0]["upto_interaction"], 6);
    assert_eq!(
        app.get("/training?limit=0").await.0,
        StatusCode::BAD_REQUEST
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_trains_more_steps_when_more_interactions_wait() {
    use crate::scheduler::StepOutcome;
    let app = TestApp::new(|c| {
        fast_training(c);
        c.train_steps_per_interaction = 1.5;
    })
    .await;
    let s = scheduler(&app);
    upload_synth(&app, 1..6).await;
    let StepOutcome::Ran { version, .. } = s.step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!(version.as_deref(), Some("v1"));
    let t = training(&app).await;
    // 5 waiting × 1.5 = 7.5, rounded up; more than --train-steps' 2.
    assert_eq!(t["runs"][0]["steps"], 8, "{t}");
    // The optimizer ran them: the training log's last step, not only the run's record.
    assert_eq!(t["runs"][0]["metrics"]["steps_trained"], 8, "{t}");

    // Fewer than --update-interval (3) waiting: not due, but a flush trains on them.
    upload_synth(&app, 6..8).await;
    assert_eq!(s.step().await.unwrap(), StepOutcome::NotDue { pending: 2 });
    let StepOutcome::Ran { version, .. } = s.flush().await.unwrap() else {
        panic!("a flush with interactions waiting runs")
    };
    assert_eq!(version.as_deref(), Some("v2"));
    let v2 = app.state.store.get_model_version(2).await.unwrap().unwrap();
    assert_eq!(v2.interactions_seen, Some(7));
    assert_eq!(s.flush().await.unwrap(), StepOutcome::NotDue { pending: 0 });

    // A flush with its own step count trains that many, not --train-steps (2) or the
    // per-interaction count (1 waiting × 1.5 → 2).
    upload_synth(&app, 8..9).await;
    let five = crate::scheduler::RunLength {
        steps: 5,
        max_seconds: None,
    };
    let StepOutcome::Ran { version, .. } = s.flush_with(five).await.unwrap() else {
        panic!("a flush with interactions waiting runs")
    };
    assert_eq!(version.as_deref(), Some("v3"));
    let t = training(&app).await;
    assert_eq!(t["runs"][0]["steps"], 5, "{t}");
    assert_eq!(t["runs"][0]["metrics"]["steps_trained"], 5, "{t}");
    // With nothing waiting it still runs: the active version trains on what it has seen.
    let four = crate::scheduler::RunLength {
        steps: 4,
        max_seconds: Some(600.0),
    };
    let StepOutcome::Ran { version, .. } = s.flush_with(four).await.unwrap() else {
        panic!("a flush with its own steps runs on what is there")
    };
    assert_eq!(version.as_deref(), Some("v4"));
    let t = training(&app).await;
    assert_eq!(t["runs"][0]["steps"], 4, "{t}");
    assert_eq!(t["runs"][0]["parent"], "v3", "{t}");
    assert_eq!(
        t["runs"][0]["metrics"]["steps_trained"], 4,
        "the budget is ample: {t}"
    );
    assert_eq!(t["runs"][0]["metrics"]["time_budget_seconds"], 600.0, "{t}");
    assert_eq!(
        t["runs"][0]["upto_interaction"],
        t["runs"][1]["upto_interaction"]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_mixes_the_replay_sets_in_at_their_share() {
    use crate::scheduler::StepOutcome;
    use commonfate_sim::dataset::{DatasetSpec, Preset, write_dataset};
    let dir = tempfile::tempdir().unwrap();
    let coco = dir.path().join("passive");
    let spec = DatasetSpec {
        count: 2,
        ..DatasetSpec::preset(Preset::Human, 7)
    };
    write_dataset(&spec, &coco, false, 1, &|| {}).unwrap();
    let app = TestApp::new(|c| {
        fast_training(c);
        c.replay_coco = vec![coco.clone()];
        c.replay_share = 0.5;
    })
    .await;
    upload_synth(&app, 1..4).await;
    let StepOutcome::Ran { version, .. } = scheduler(&app).step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!(version.as_deref(), Some("v1"));
    let v1 = app.state.store.get_model_version(1).await.unwrap().unwrap();
    let positives = v1.data.as_ref().unwrap()["positives"].as_u64().unwrap();
    assert!(positives > 0, "{:?}", v1.data);
    assert_eq!(v1.data.as_ref().unwrap()["replay_images"], 2);
    // Half of the images with objects are replayed: the 2 replayed images are repeated to
    // match the store's positives.
    let repeats = v1.metrics["replay_repeats"].as_u64().unwrap();
    assert_eq!(repeats, (positives as f64 / 2.0).round().max(1.0) as u64);
    assert_eq!(v1.metrics["replay_images"], 2);
}

#[tokio::test]
async fn a_replay_set_that_cannot_be_read_stops_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = crate::config::ServerConfig::defaults(dir.path().join("data"));
    cfg.replay_coco = vec![dir.path().join("missing")];
    let Err(e) = crate::startup::Application::build(cfg.clone()).await else {
        panic!("a missing replay set is an error")
    };
    assert!(format!("{e:#}").contains("--replay-coco"), "{e:#}");
    // A set without a single annotation has nothing to replay.
    let empty = dir.path().join("empty");
    commonfate_proto::coco::CocoDataset::new()
        .save(&empty)
        .unwrap();
    cfg.replay_coco = vec![empty];
    let Err(e) = crate::startup::Application::build(cfg).await else {
        panic!("an empty replay set is an error")
    };
    assert!(format!("{e:#}").contains("no annotation"), "{e:#}");
}

/// Runs the due training step, which must fail with `message` in the run's message (as
/// `GET /training` lists it) and leave the store without a model version.
async fn step_fails_registering_nothing(app: &TestApp, message: &str) {
    use crate::scheduler::StepOutcome;
    use crate::store::RunState;
    let StepOutcome::Ran { state, version, .. } = scheduler(app).step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!((state, version), (RunState::Failed, None));
    let t = training(app).await;
    assert!(
        t["runs"][0]["message"].as_str().unwrap().contains(message),
        "{t}"
    );
    assert!(
        app.state
            .store
            .list_model_versions()
            .await
            .unwrap()
            .is_empty()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_whose_image_blob_is_gone_fails_naming_it_and_registers_nothing() {
    use crate::store::ExampleFilter;
    let app = TestApp::new(fast_training).await;
    upload_synth(&app, 1..7).await;
    // The decoding is split over threads: take away the image of the last example, so the
    // error comes from the last part.
    let rows = app
        .state
        .store
        .list_examples(&ExampleFilter::default())
        .await
        .unwrap();
    let gone = &rows.last().unwrap().image_sha256;
    let blobs = app.state.store.blobs();
    std::fs::remove_file(blobs.path(gone).unwrap()).unwrap();
    step_fails_registering_nothing(&app, &format!("image blob {gone} is missing")).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_without_the_training_lease_registers_no_version() {
    let Some(app) = TestApp::on_postgres(fast_training).await else {
        eprintln!("COMMONFATE_TEST_POSTGRES_URL is not set: the lease fence test is skipped");
        return;
    };
    upload_synth(&app, 1..4).await;
    // Another server holds the lease, as after this one lost it mid-run.
    let ttl = std::time::Duration::from_secs(60);
    assert!(
        app.state
            .store
            .acquire_lease("training", "elsewhere", ttl)
            .await
            .unwrap()
    );
    assert!(!app.state.leadership.renew(&app.state.store).await);
    step_fails_registering_nothing(&app, "lost the training lease").await;
    assert_eq!(app.state.engine.active_version(), None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scheduler_keeps_the_old_model_when_validation_ap_drops() {
    use crate::scheduler::StepOutcome;
    use crate::store::RunState;
    use commonfate_sim::dataset::{DatasetSpec, Preset, write_dataset};
    let data = tempfile::tempdir().unwrap();
    let coco = data.path().join("val");
    let spec = DatasetSpec {
        count: 2,
        ..DatasetSpec::preset(Preset::Val, 5)
    };
    write_dataset(&spec, &coco, false, 1, &|| {}).unwrap();
    let (app, _m) = with_model(|c| {
        fast_training(c);
        c.validation_coco = Some(coco.clone());
        // Any drop at all rejects: a negative margin makes even an equal AP a "drop".
        c.max_ap_drop = -1.0;
    })
    .await;
    upload_synth(&app, 1..4).await;
    let StepOutcome::Ran { state, version, .. } = scheduler(&app).step().await.unwrap() else {
        panic!("a run was due")
    };
    assert_eq!(
        (state, version.as_deref()),
        (RunState::Rejected, Some("v2"))
    );
    assert_eq!(app.state.engine.active_version().as_deref(), Some("v1"));
    let runs = app.state.store.list_training_runs(10).await.unwrap();
    assert!(
        runs[0]
            .message
            .as_deref()
            .unwrap()
            .contains("validation AP@0.5")
    );
    assert!(runs[0].metrics["validation_ap50"].is_number());
    // A rejected run still counts: the next one waits for new interactions.
    assert_eq!(
        scheduler(&app).step().await.unwrap(),
        StepOutcome::NotDue { pending: 0 }
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_lists_interactions_models_and_runs() {
    let (app, _m) = with_model(fast_training).await;
    upload_synth(&app, 1..4).await;
    scheduler(&app).step().await.unwrap();
    let (s, b, h) = app.get("/").await;
    assert_eq!(s, StatusCode::OK);
    assert!(
        h.get(header::CONTENT_TYPE)
            .unwrap()
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    let page = String::from_utf8(b).unwrap();
    for needle in [
        "id=\"summary\"",
        "3 interactions",
        "<b id=\"active-model\">v2</b>",
        "id=\"interactions\"",
        "/interactions/3/cameras/0/pick_overlay",
        "id=\"models\"",
        "id=\"training\"",
        "id=\"ap-curve\"",
    ] {
        assert!(page.contains(needle), "no {needle:?} in the dashboard");
    }
    assert_eq!(page.matches("class=\"interaction\"").count(), 3);
    assert_eq!(page.matches("class=\"model\"").count(), 2);
    assert_eq!(page.matches("class=\"run\"").count(), 1);
    // The overlay it links to is served.
    let (s, _, h) = app.get("/interactions/3/cameras/0/pick_overlay").await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(h.get(header::CONTENT_TYPE).unwrap(), "image/png");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn requests_whose_clients_gave_up_are_not_computed() {
    let (app, _m) = with_model(|_| {}).await;
    let app = Arc::new(app);
    let engine = app.state.engine.clone();
    let before = (engine.computed(), engine.abandoned());
    // A long request occupies the engine...
    let big = scene_png(2000, 1500);
    let long = {
        let app = app.clone();
        tokio::spawn(async move {
            let t = std::time::Instant::now();
            let (s, _, _) = segment(&app, "", "image/png", big).await;
            (s, t.elapsed())
        })
    };
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    // ...while five clients queue behind it and give up after 100 ms.
    let img = scene_png(430, 350);
    let mut quitters = Vec::new();
    for _ in 0..5 {
        let (app, img) = (app.clone(), img.clone());
        quitters.push(tokio::spawn(async move {
            tokio::time::timeout(
                std::time::Duration::from_millis(100),
                segment(&app, "", "image/png", img),
            )
            .await
            .is_err()
        }));
    }
    let mut gave_up = 0;
    for q in quitters {
        gave_up += u64::from(q.await.unwrap());
    }
    let (status, took) = long.await.unwrap();
    assert_eq!(status, StatusCode::OK);
    // The next request is answered, and only it and the long one were computed.
    let (s, _, _) = segment(&app, "", "image/png", img).await;
    assert_eq!(s, StatusCode::OK);
    let computed = engine.computed() - before.0;
    let abandoned = engine.abandoned() - before.1;
    assert_eq!(
        computed + abandoned,
        7,
        "{computed} computed, {abandoned} abandoned"
    );
    eprintln!("long request {took:?}: {computed} computed, {abandoned} abandoned");
    if took > std::time::Duration::from_millis(250) {
        assert_eq!(gave_up, 5);
        assert_eq!(abandoned, 5, "the long request took {took:?}");
    }
}

#[tokio::test]
async fn requests_past_their_deadline_are_skipped() {
    let (app, _m) = with_model(|_| {}).await;
    let model = app.state.engine.active().unwrap();
    let engine = crate::engine::Engine::start(4, std::time::Duration::ZERO);
    engine.swap(model);
    let img = crate::engine::probe_image(64, 48);
    let r = engine
        .segment(img, commonfate_model::proposals::ProposalOptions::default())
        .await;
    assert!(
        matches!(r, Err(crate::engine::EngineError::Expired)),
        "{r:?}"
    );
    assert_eq!((engine.computed(), engine.abandoned()), (0, 1));
}
