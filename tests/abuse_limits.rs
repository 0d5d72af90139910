//! Process-level test of the request cost model: the real server binary, under an
//! address-space ceiling (`prlimit --as`, so a regression fails this test instead of
//! exhausting the machine), receives the requests that once took it down or stalled it —
//! a model whose config.json asks for absurd geometry, a small PNG with a huge pixel count
//! for `POST /segment`, uploads that stall mid-body — and must answer each quickly with the
//! documented JSON error, keep serving a normal upload and segmentation at once, leave no
//! staging directory behind, and stay within a resident-memory bound (VmHWM).

use std::io::Write;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

mod common;

use common::{request, spawn_server};
use commonfate_server::synth::{SynthInteraction, multipart_body, png};

/// Address-space ceiling of the server process (virtual: thread stacks and allocator arenas
/// reserve far more than they touch).
const ADDRESS_SPACE: u64 = 8 << 30;
/// Peak resident memory allowed for the whole run.
const MAX_RSS_KB: u64 = 512 * 1024;

fn start(data: &Path, model: &Path) -> (Child, String) {
    let bin = env!("CARGO_BIN_EXE_commonfate");
    let limited = Command::new("prlimit").arg("--version").output().is_ok();
    let mut cmd = if limited {
        let mut c = Command::new("prlimit");
        c.arg(format!("--as={ADDRESS_SPACE}")).arg("--").arg(bin);
        c
    } else {
        eprintln!("prlimit not found: running without the address-space ceiling");
        Command::new(bin)
    };
    spawn_server(
        cmd.args(["serve", "--data"])
            .arg(data)
            .args(["--addr", "127.0.0.1:0", "--model"])
            .arg(model)
            .args(["--ingest-concurrency", "2", "--body-idle-secs", "2"]),
    )
}

fn peak_rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn code(body: &[u8]) -> String {
    let v: serde_json::Value = serde_json::from_slice(body)
        .unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(body)));
    v["error"]["code"].as_str().unwrap_or("").to_string()
}

#[test]
fn abusive_requests_are_refused_cheaply_and_normal_work_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let net = commonfate_model::config::NetConfig {
        scales: vec![0.5, 1.0],
        ..commonfate_model::config::NetConfig::tiny()
    };
    commonfate_model::train::write_untrained(&model, &net, 1).unwrap();
    let data = dir.path().join("data");
    let (mut child, addr) = start(&data, &model);

    // Class 2: a few tens of KB, 12 M pixels: over one request's segment budget.
    let flat = png(&image::RgbImage::from_pixel(
        4000,
        3000,
        image::Rgb([120, 130, 110]),
    ));
    let t = Instant::now();
    let (st, body) = request(&addr, "POST", "/segment", Some("image/png"), &flat).unwrap();
    assert_eq!((st, code(&body).as_str()), (422, "unprocessable"));
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());

    // Class 1: a model whose config asks for absurd geometry.
    let boundary = "abuseboundary";
    let mut parts: Vec<(String, Option<&str>, Vec<u8>)> = Vec::new();
    for f in ["config.json", "trunk.onnx", "mask.onnx"] {
        let mut bytes = std::fs::read(model.join(f)).unwrap();
        if f == "config.json" {
            let mut cfg: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
            cfg["scales"] = serde_json::json!([1000.0, 1000.0, 1000.0]);
            bytes = serde_json::to_vec(&cfg).unwrap();
        }
        parts.push((f.to_string(), None, bytes));
    }
    let t = Instant::now();
    let (st, body) = request(
        &addr,
        "POST",
        "/models",
        Some(&format!("multipart/form-data; boundary={boundary}")),
        &multipart_body(&parts, boundary),
    )
    .unwrap();
    assert_eq!((st, code(&body).as_str()), (422, "unprocessable"));
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());

    // Class 3: twice as many stalled uploads as processing slots, then a normal upload and a
    // normal segmentation, which must not wait for them.
    let upload = multipart_body(
        &SynthInteraction::generate(7, 2, 200, 150).parts(),
        boundary,
    );
    let mut stalled = Vec::new();
    for _ in 0..4 {
        let mut s = std::net::TcpStream::connect(&addr).unwrap();
        write!(
            s,
            "POST /interactions HTTP/1.0\r\nHost: x\r\nContent-Length: {}\r\n\
             Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n",
            upload.len()
        )
        .unwrap();
        s.write_all(&upload[..upload.len() / 2]).unwrap();
        stalled.push(s);
    }
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    let (st, body) = request(
        &addr,
        "POST",
        "/interactions",
        Some(&format!("multipart/form-data; boundary={boundary}")),
        &upload,
    )
    .unwrap();
    assert_eq!(st, 201, "{}", String::from_utf8_lossy(&body));
    let frame = png(&image::RgbImage::from_pixel(
        430,
        350,
        image::Rgb([90, 110, 80]),
    ));
    let (st, _) = request(&addr, "POST", "/segment", Some("image/png"), &frame).unwrap();
    assert_eq!(st, 200);
    assert!(
        t.elapsed() < Duration::from_millis(1500),
        "normal work waited {:?} behind stalled uploads",
        t.elapsed()
    );

    let (st, _) = request(&addr, "GET", "/healthz", None, b"").unwrap();
    assert_eq!(st, 200);
    let leftovers: Vec<_> = std::fs::read_dir(data.join("models"))
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
                .map(|e| e.file_name())
                .collect()
        })
        .unwrap_or_default();
    assert!(leftovers.is_empty(), "staging left behind: {leftovers:?}");
    let rss = peak_rss_kb(child.id());
    eprintln!("server peak RSS {} MB", rss / 1024);
    assert!(rss < MAX_RSS_KB, "server peak RSS {rss} kB");
    drop(stalled);
    child.kill().unwrap();
    child.wait().unwrap();
}
