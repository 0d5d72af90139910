//! Helpers shared by the process-level tests: plain HTTP/1.0 over std sockets (no client
//! dependency).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Spawns `cmd` (a `commonfate serve …` command line, possibly behind a wrapper such as
/// `prlimit`) with warnings-only logging, waits for its "listening" line and returns the
/// child and its `host:port`.
#[allow(dead_code)]
pub fn spawn_server(cmd: &mut Command) -> (Child, String) {
    let mut child = cmd
        .env("RUST_LOG", "warn")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn commonfate serve");
    let stdout = child.stdout.take().unwrap();
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let addr = line
        .trim()
        .strip_prefix("commonfate listening on http://")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    (child, addr)
}

/// One HTTP/1.0 request; returns (status, body).
pub fn request(
    addr: &str,
    method: &str,
    path: &str,
    ctype: Option<&str>,
    body: &[u8],
) -> std::io::Result<(u16, Vec<u8>)> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    let mut head = format!(
        "{method} {path} HTTP/1.0\r\nHost: {addr}\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(ct) = ctype {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes())?;
    s.write_all(body)?;
    let mut resp = Vec::new();
    s.read_to_end(&mut resp)?;
    let split = resp
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| std::io::Error::other("no header end"))?;
    let status = std::str::from_utf8(&resp[..split])
        .ok()
        .and_then(|h| h.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| std::io::Error::other("bad status line"))?;
    Ok((status, resp[split + 4..].to_vec()))
}

/// Every stored interaction record, following `GET /interactions` cursor pages.
#[allow(dead_code)]
pub fn all_interactions(addr: &str) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let path = match &cursor {
            Some(c) => format!("/interactions?limit=100&cursor={c}"),
            None => "/interactions?limit=100".to_string(),
        };
        let (st, body) = request(addr, "GET", &path, None, b"").unwrap();
        assert_eq!(st, 200);
        let page: serde_json::Value = serde_json::from_slice(&body).unwrap();
        out.extend(page["items"].as_array().unwrap().iter().cloned());
        match page.get("next_cursor").and_then(|c| c.as_str()) {
            Some(c) => cursor = Some(c.to_string()),
            None => return out,
        }
    }
}

#[allow(dead_code)]
pub fn start_worker(port: u16, seed: u64, n: u64, spool: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["work", "--server", &format!("http://127.0.0.1:{port}")])
        .args(["--robot", "sim", "--seed", &seed.to_string()])
        .args(["--robot-id", &format!("sim-{seed}")])
        .args([
            "--interactions",
            &n.to_string(),
            "--cameras",
            "1",
            "--quiet",
        ])
        .args(["--backoff-max", "1"])
        .arg("--spool")
        .arg(spool)
        .env("RUST_LOG", "warn")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn commonfate work")
}

#[allow(dead_code)]
/// One request to the server on `port`; (status, body).
pub fn port_request(
    port: u16,
    method: &str,
    path: &str,
    ct: Option<&str>,
    body: &[u8],
) -> std::io::Result<(u16, Vec<u8>)> {
    request(&format!("127.0.0.1:{port}"), method, path, ct, body)
}

#[allow(dead_code)]
pub fn get_json(port: u16, path: &str) -> serde_json::Value {
    let (st, body) = port_request(port, "GET", path, None, b"").unwrap();
    assert_eq!(st, 200, "{path}: {}", String::from_utf8_lossy(&body));
    serde_json::from_slice(&body).unwrap()
}

#[allow(dead_code)]
pub fn stored(port: u16) -> u64 {
    port_request(port, "GET", "/healthz", None, b"")
        .ok()
        .and_then(|(_, b)| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["interactions"].as_u64())
        .unwrap_or(0)
}

#[allow(dead_code)]
pub fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[allow(dead_code)]
pub fn all_keys(port: u16) -> Vec<String> {
    all_interactions(&format!("127.0.0.1:{port}"))
        .iter()
        .map(|it| it["meta"]["idempotency_key"].as_str().unwrap().to_string())
        .collect()
}

/// A PNG of one test-split scene, for `POST /segment`.
#[allow(dead_code)]
pub fn test_scene_png() -> Vec<u8> {
    let spec = commonfate_sim::dataset::DatasetSpec {
        count: 1,
        ..commonfate_sim::dataset::DatasetSpec::preset(commonfate_sim::dataset::Preset::Test, 1)
    };
    let img = commonfate_sim::dataset::sample(&spec, 0).image;
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)
        .unwrap();
    buf
}

/// Starts `commonfate serve` on `port` (0: a port the kernel picks) from `model`, retraining
/// the tiny preset for a few steps every `interval` labelled interactions, with `extra`
/// arguments; returns it with the port it listens on.
#[allow(dead_code)]
pub fn spawn_training_server(
    data: &Path,
    model: &Path,
    port: u16,
    interval: u64,
    extra: &[&str],
) -> (Child, u16) {
    let (child, addr) = spawn_server(
        Command::new(env!("CARGO_BIN_EXE_commonfate"))
            .args(["serve", "--data"])
            .arg(data)
            .args(["--addr", &format!("127.0.0.1:{port}")])
            .arg("--model")
            .arg(model)
            .args(["--update-interval", &interval.to_string()])
            .args([
                "--train-preset",
                "tiny",
                "--train-steps",
                "4",
                "--train-batch",
                "8",
            ])
            .args(extra),
    );
    let bound: u16 = addr
        .rsplit_once(':')
        .and_then(|(_, p)| p.parse().ok())
        .unwrap_or_else(|| panic!("server address {addr}"));
    assert!(port == 0 || bound == port, "asked for {port}, got {addr}");
    (child, bound)
}

/// An untrained tiny-preset model directory under `dir` (the servers' `--model`).
#[allow(dead_code)]
pub fn untrained_tiny_model(dir: &Path) -> std::path::PathBuf {
    let model = dir.join("model0");
    commonfate_model::train::write_untrained(
        &model,
        &commonfate_model::config::NetConfig::tiny(),
        0,
    )
    .unwrap();
    model
}

/// A fresh prefix in the tests' bucket for replicas' `--blobs`, when one is configured
/// (COMMONFATE_TEST_S3_URL); `None`: the replicas share the blob directory.
#[allow(dead_code)]
pub fn replicas_bucket() -> Option<String> {
    let blobs = commonfate_server::store::testing::fresh_s3_prefix();
    if blobs.is_none() {
        eprintln!("COMMONFATE_TEST_S3_URL is not set: the replicas share the blob directory");
    }
    blobs
}
