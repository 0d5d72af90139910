//! `commonfate bench abuse`: latency of normal traffic (one robot segmenting, one uploading)
//! idle and then with abuse running beside it — images whose work is over the segment budget,
//! uploads that stall mid-body, and segment requests whose clients hang up at once — on an
//! in-process server over loopback. Prints p50/p95 of both phases and their ratio (the target
//! is at most 2× the idle p95) and what the server answered the abusers.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use commonfate_server::config::ServerConfig;
use commonfate_server::startup::InProcessServer;
use commonfate_server::synth::{SynthInteraction, multipart_body, png};
use commonfate_sim::dataset::{DatasetSpec, Preset, sample};
use tokio::io::AsyncWriteExt;

/// `bench abuse`.
#[derive(Debug, Clone, Args)]
pub struct BenchAbuseArgs {
    /// Seconds of each phase (idle, then under abuse).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Uploads kept stalled mid-body at any time during the abuse phase.
    #[arg(long, default_value_t = 8)]
    pub stalled: usize,
    /// Requests per second of each of the two request abusers (oversized-work images, and
    /// segment requests hung up after 20 ms).
    #[arg(long, default_value_t = 20.0)]
    pub abuse_rate: f64,
    /// Preset of the untrained model served (latency does not depend on the weights).
    #[arg(long, default_value = "fast")]
    pub preset: String,
}

const BOUNDARY: &str = "commonfateabuseboundary";

#[derive(Default)]
struct Tally {
    oversized: AtomicU64,
    oversized_refused: AtomicU64,
    stalled_opened: AtomicU64,
    hung_up: AtomicU64,
}

/// Runs the bench (starts its own runtime).
pub fn run(a: BenchAbuseArgs) -> anyhow::Result<()> {
    if a.seconds.is_nan() || a.seconds <= 0.0 || a.abuse_rate.is_nan() || a.abuse_rate <= 0.0 {
        anyhow::bail!("--seconds and --abuse-rate must be positive");
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(bench(a))
}

fn percentiles(mut v: Vec<f64>) -> (usize, f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[(((v.len() - 1) as f64) * p).round() as usize]
        }
    };
    (v.len(), at(0.5), at(0.95))
}

async fn bench(a: BenchAbuseArgs) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir().context("creating a temporary directory")?;
    let model = tmp.path().join("model");
    let net = commonfate_model::config::NetConfig::preset(&a.preset)?;
    commonfate_model::train::write_untrained(&model, &net, 0)?;
    let mut cfg = ServerConfig::defaults(tmp.path().join("data"));
    cfg.model = Some(model);
    let server = InProcessServer::start(cfg.clone()).await?;
    let (base, addr) = (server.url.clone(), server.addr);

    let spec = DatasetSpec {
        count: 4,
        ..DatasetSpec::preset(Preset::Test, 7)
    };
    let frames: Arc<Vec<Vec<u8>>> =
        Arc::new((0..4).map(|i| png(&sample(&spec, i).image)).collect());
    let (fw, fh) = sample(&spec, 0).image.dimensions();
    let uploads: Arc<Vec<SynthInteraction>> = Arc::new(
        (0..4)
            .map(|i| SynthInteraction::generate(100 + i, 2, fw, fh))
            .collect(),
    );
    // A flat 4000×3000 PNG: a few tens of KB on the wire, 12 M pixels — within the upload
    // pixel limit, far over one request's segment budget.
    let oversized = Arc::new(png(&image::RgbImage::from_pixel(
        4000,
        3000,
        image::Rgb([120, 130, 110]),
    )));
    eprintln!(
        "server at {base}; normal traffic: POST /segment of {fw}×{fh} frames and 2-camera uploads, \
         one client each; oversized image {} KB; phases of {} s",
        oversized.len() / 1024,
        a.seconds
    );
    let client = reqwest::Client::new();
    let phase = Duration::from_secs_f64(a.seconds);
    let pace = Duration::from_secs_f64(1.0 / a.abuse_rate);

    eprintln!("idle phase ...");
    let idle = normal_traffic(&client, &base, &frames, &uploads, phase, 0).await?;

    eprintln!("abuse phase ...");
    let stop = Arc::new(AtomicBool::new(false));
    let tally = Arc::new(Tally::default());
    let mut abusers = Vec::new();
    {
        // Oversized work, back to back.
        let (client, url, img, stop, tally) = (
            client.clone(),
            format!("{base}/segment"),
            oversized.clone(),
            stop.clone(),
            tally.clone(),
        );
        abusers.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(pace);
            while !stop.load(Ordering::Relaxed) {
                tick.tick().await;
                tally.oversized.fetch_add(1, Ordering::Relaxed);
                if let Ok(r) = client
                    .post(&url)
                    .header("content-type", "image/png")
                    .body(img.as_ref().clone())
                    .send()
                    .await
                    && r.status() == reqwest::StatusCode::UNPROCESSABLE_ENTITY
                {
                    tally.oversized_refused.fetch_add(1, Ordering::Relaxed);
                }
            }
        }));
    }
    for k in 0..a.stalled {
        // An upload that sends its head and half its body, then nothing; reopened when the
        // server gives up on it.
        let body = multipart_body(&uploads[k % uploads.len()].parts(), BOUNDARY);
        let (stop, tally) = (stop.clone(), tally.clone());
        abusers.push(tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                let Ok(mut conn) = tokio::net::TcpStream::connect(addr).await else {
                    break;
                };
                tally.stalled_opened.fetch_add(1, Ordering::Relaxed);
                let head = format!(
                    "POST /interactions HTTP/1.1\r\nhost: bench\r\ncontent-type: multipart/form-data; \
                     boundary={BOUNDARY}\r\ncontent-length: {}\r\n\r\n",
                    body.len()
                );
                if conn.write_all(head.as_bytes()).await.is_err()
                    || conn.write_all(&body[..body.len() / 2]).await.is_err()
                {
                    continue;
                }
                let mut buf = [0u8; 1024];
                // Wait until the server answers (408) or the phase ends.
                loop {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    if tokio::time::timeout(Duration::from_millis(200), conn.readable())
                        .await
                        .is_ok()
                        && match conn.try_read(&mut buf) {
                            Ok(n) => n == 0,
                            Err(e) => e.kind() != std::io::ErrorKind::WouldBlock,
                        }
                    {
                        break;
                    }
                }
            }
        }));
    }
    {
        // Clients that queue a normal segment request and hang up after 20 ms.
        let (url, frames, stop, tally) = (
            format!("{base}/segment"),
            frames.clone(),
            stop.clone(),
            tally.clone(),
        );
        let impatient = reqwest::Client::builder()
            .timeout(Duration::from_millis(20))
            .build()?;
        abusers.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(pace);
            let mut i = 0;
            while !stop.load(Ordering::Relaxed) {
                tick.tick().await;
                i += 1;
                tally.hung_up.fetch_add(1, Ordering::Relaxed);
                let _ = impatient
                    .post(&url)
                    .header("content-type", "image/png")
                    .body(frames[i % frames.len()].clone())
                    .send()
                    .await;
            }
        }));
    }
    let abused = normal_traffic(&client, &base, &frames, &uploads, phase, 1_000_000).await?;
    stop.store(true, Ordering::Relaxed);
    for t in abusers {
        let _ = t.await;
    }
    let metrics = client
        .get(format!("{base}/metrics"))
        .send()
        .await?
        .text()
        .await?;
    let abandoned: f64 = metrics
        .lines()
        .find(|l| l.starts_with("commonfate_segment_abandoned_total"))
        .and_then(|l| l.split_whitespace().last())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    server.stop().await?;

    println!(
        "| normal traffic | idle: n, p50, p95 | under abuse: n, p50, p95 | p95 ratio (target ≤ 2) |"
    );
    println!("|---|---|---|---|");
    for (name, i, b) in [
        ("POST /segment", &idle.0, &abused.0),
        ("POST /interactions", &idle.1, &abused.1),
    ] {
        let (n0, p50_0, p95_0) = percentiles(i.clone());
        let (n1, p50_1, p95_1) = percentiles(b.clone());
        println!(
            "| {name} | {n0}, {p50_0:.0} ms, {p95_0:.0} ms | {n1}, {p50_1:.0} ms, {p95_1:.0} ms | {:.2} |",
            p95_1 / p95_0
        );
    }
    println!(
        "\nabuse at {} req/s per request abuser: {} oversized-work images ({} answered 422), {} stalled uploads opened ({} at a time), \
         {} segment requests hung up after 20 ms ({abandoned:.0} skipped by the engine uncomputed)",
        a.abuse_rate,
        tally.oversized.load(Ordering::Relaxed),
        tally.oversized_refused.load(Ordering::Relaxed),
        tally.stalled_opened.load(Ordering::Relaxed),
        a.stalled,
        tally.hung_up.load(Ordering::Relaxed),
    );
    Ok(())
}

/// One robot segmenting and one uploading, back to back, for `phase`; their latencies in ms.
async fn normal_traffic(
    client: &reqwest::Client,
    base: &str,
    frames: &Arc<Vec<Vec<u8>>>,
    uploads: &Arc<Vec<SynthInteraction>>,
    phase: Duration,
    key_offset: u64,
) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let until = Instant::now() + phase;
    let seg = {
        let (client, url, frames) = (client.clone(), format!("{base}/segment"), frames.clone());
        tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut i = 0;
            while Instant::now() < until {
                let t = Instant::now();
                let r = client
                    .post(&url)
                    .header("content-type", "image/png")
                    .body(frames[i % frames.len()].clone())
                    .send()
                    .await?;
                let status = r.status();
                r.bytes().await?;
                if !status.is_success() {
                    anyhow::bail!("a normal POST /segment answered {status}");
                }
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                i += 1;
            }
            Ok::<_, anyhow::Error>(lat)
        })
    };
    let up = {
        let (client, url, uploads) = (
            client.clone(),
            format!("{base}/interactions"),
            uploads.clone(),
        );
        tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut i = 0u64;
            while Instant::now() < until {
                let mut s = uploads[i as usize % uploads.len()].clone();
                s.meta.idempotency_key = format!("abuse-bench-{}", key_offset + i);
                let body = multipart_body(&s.parts(), BOUNDARY);
                let t = Instant::now();
                let r = client
                    .post(&url)
                    .header(
                        "content-type",
                        format!("multipart/form-data; boundary={BOUNDARY}"),
                    )
                    .body(body)
                    .send()
                    .await?;
                let status = r.status();
                r.bytes().await?;
                if status != reqwest::StatusCode::CREATED {
                    anyhow::bail!("a normal upload answered {status}");
                }
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                i += 1;
            }
            Ok::<_, anyhow::Error>(lat)
        })
    };
    Ok((seg.await??, up.await??))
}
