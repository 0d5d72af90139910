//! `commonfate bench ingest`: interactions per second over HTTP on loopback (labelled and
//! committed), and labeling time per camera. Prints a table; asserts nothing.
//!
//! Without `--url` the bench starts the server in-process on 127.0.0.1:0 with a temporary
//! data directory, once per `--database-url` (the embedded SQLite default, PostgreSQL, or
//! both one after the other, side by side in one table), each with the blob store of its
//! `--blobs` (the directory, or an S3-compatible bucket). Uploads are synthetic ([`crate::synth`]) scenes; each upload gets unique
//! bytes (a PNG text chunk) so every image is hashed, decoded, labelled and written anew.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;

use crate::config::ServerConfig;
use crate::label::{LabelConfig, label_camera};
use crate::startup::InProcessServer;
use crate::synth::{SynthInteraction, multipart_body, png_with_nonce};

/// Arguments of `commonfate bench ingest`.
#[derive(Debug, Clone, Args)]
pub struct BenchIngestArgs {
    /// Interactions to upload.
    #[arg(long, default_value_t = 300)]
    pub n: u64,
    /// Concurrent client connections.
    #[arg(long, default_value_t = 4)]
    pub concurrency: usize,
    /// Cameras per interaction.
    #[arg(long, default_value_t = 4)]
    pub cameras: u32,
    /// Image width.
    #[arg(long, default_value_t = 430)]
    pub width: u32,
    /// Image height.
    #[arg(long, default_value_t = 350)]
    pub height: u32,
    /// Server to upload to (e.g. http://127.0.0.1:8080); default: an in-process server.
    #[arg(long)]
    pub url: Option<String>,
    /// Bearer token for `--url`.
    #[arg(long, env = "COMMONFATE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Database of the in-process server: `sqlite` (the embedded default, in a temporary
    /// directory) or a `postgres://…` URL (use a scratch database: the bench's rows stay).
    /// Repeat to measure several one after the other, side by side.
    #[arg(
        long = "database-url",
        value_name = "sqlite|URL",
        conflicts_with = "url"
    )]
    pub database_urls: Vec<String>,
    /// Blob store of the in-process server of the `--database-url` in the same position:
    /// `dir` (the data directory, default) or `s3://bucket/prefix` (see `serve --blobs`).
    #[arg(long = "blobs", value_name = "dir|s3://…", conflicts_with = "url")]
    pub blobs: Vec<String>,
}

/// Runs the bench (starts its own runtime).
pub fn run(args: BenchIngestArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(bench(args))
}

async fn bench(args: BenchIngestArgs) -> anyhow::Result<()> {
    const BASES: u64 = 6;
    println!(
        "generating {BASES} synthetic interactions ({} cameras x 3 PNG at {}x{}) ...",
        args.cameras, args.width, args.height
    );
    let bases: Vec<SynthInteraction> = (0..BASES)
        .map(|s| SynthInteraction::generate(s, args.cameras, args.width, args.height))
        .collect();

    // Labeling time per camera, on decoded images (no I/O).
    let cfg = LabelConfig::default();
    let decoded: Vec<_> = bases
        .iter()
        .flat_map(|b| {
            b.meta.cameras.iter().map(move |c| {
                let img = |stage: &str| {
                    let name = format!("{stage}.{}", c.camera);
                    let bytes = &b.images.iter().find(|(n, _)| *n == name).expect("part").1;
                    image::load_from_memory(bytes)
                        .expect("synthetic png")
                        .into_rgb8()
                };
                (
                    img("before"),
                    img("lifted"),
                    img("after"),
                    c.pick_px,
                    c.place_px,
                )
            })
        })
        .collect();
    let reps = 20;
    let t0 = Instant::now();
    for _ in 0..reps {
        for (b, l, a, pick, place) in &decoded {
            std::hint::black_box(label_camera(b, l, a, *pick, *place, None, &cfg));
        }
    }
    let label_ms = t0.elapsed().as_secs_f64() * 1000.0 / (reps * decoded.len()) as f64;

    let bases = Arc::new(bases);
    anyhow::ensure!(
        args.blobs.len() <= args.database_urls.len().max(1),
        "more --blobs than --database-url: each --blobs goes with the --database-url in its position"
    );
    let databases: Vec<Option<String>> = match (&args.url, args.database_urls.is_empty()) {
        (Some(_), _) | (None, true) => vec![None],
        (None, false) => args
            .database_urls
            .iter()
            .map(|u| (u != "sqlite").then(|| u.clone()))
            .collect(),
    };
    let targets: Vec<(Option<String>, Option<String>)> = databases
        .into_iter()
        .enumerate()
        .map(|(i, db)| (db, args.blobs.get(i).filter(|b| *b != "dir").cloned()))
        .collect();
    let mut columns = Vec::new();
    for (target, blobs) in &targets {
        let tmp = tempfile_dir()?;
        let (url, server, name) = match &args.url {
            Some(u) => (u.trim_end_matches('/').to_string(), None, u.clone()),
            None => {
                let mut cfg = ServerConfig::defaults(tmp.join("data"));
                cfg.ingest_queue = args.concurrency * 4 + 16;
                cfg.database_url = target.as_deref().map(crate::config::Secret::new);
                cfg.blobs = blobs.clone();
                let server = InProcessServer::start(cfg).await?;
                let rows = match target {
                    Some(u) => format!("PostgreSQL ({})", crate::store::redact_url(u)),
                    None => "SQLite".to_string(),
                };
                let name = match blobs {
                    Some(b) => format!("{rows} + {b}"),
                    None => format!("{rows} + blob directory"),
                };
                (server.url.clone(), Some(server), name)
            }
        };
        println!("uploading {} interactions to {name} ...", args.n);
        let run = upload_stream(&args, &url, bases.clone()).await;
        if let Some(server) = server {
            server.stop().await?;
        }
        let _ = std::fs::remove_dir_all(&tmp);
        columns.push((name, run?));
    }
    println!();
    let header: Vec<&str> = columns.iter().map(|(n, _)| n.as_str()).collect();
    println!("| metric | {} | target |", header.join(" | "));
    println!("|---|{}---|", "---|".repeat(columns.len()));
    let row = |metric: &str, f: &dyn Fn(&Run) -> String, target: &str| {
        let cells: Vec<String> = columns.iter().map(|(_, r)| f(r)).collect();
        println!("| {metric} | {} | {target} |", cells.join(" | "));
    };
    row(
        "interactions",
        &|_| {
            format!(
                "{} ({} cameras x 3 PNG {}x{})",
                args.n, args.cameras, args.width, args.height
            )
        },
        "",
    );
    row(
        "mean body size",
        &|r| format!("{:.2} MB", r.body_bytes as f64 / args.n as f64 / 1e6),
        "",
    );
    row("client concurrency", &|_| args.concurrency.to_string(), "");
    row(
        "ingest rate",
        &|r| format!("{:.1} interactions/s", args.n as f64 / r.secs),
        ">= 50/s",
    );
    row(
        "upload latency p50 / p95 / max",
        &|r| {
            format!(
                "{:.1} / {:.1} / {:.1} ms",
                r.pct(0.5),
                r.pct(0.95),
                r.pct(1.0)
            )
        },
        "",
    );
    row(
        "labeling per camera (pick + place), no I/O",
        &|_| format!("{label_ms:.2} ms"),
        "<= 2 ms",
    );
    Ok(())
}

/// What one upload stream measured.
struct Run {
    /// Per-upload latencies in seconds, sorted.
    lat: Vec<f64>,
    body_bytes: usize,
    secs: f64,
}

impl Run {
    fn pct(&self, p: f64) -> f64 {
        self.lat[((self.lat.len() as f64 - 1.0) * p).round() as usize] * 1000.0
    }
}

/// Uploads `args.n` interactions to `url` over `args.concurrency` connections.
async fn upload_stream(
    args: &BenchIngestArgs,
    url: &str,
    bases: Arc<Vec<SynthInteraction>>,
) -> anyhow::Result<Run> {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(args.concurrency)
        .build()?;
    let next = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let run_id = std::process::id() as u64 * 1_000_000 + rand::random::<u32>() as u64 % 1_000_000;
    let started = Instant::now();
    let mut tasks = Vec::new();
    let mut body_bytes = 0usize;
    for _ in 0..args.concurrency {
        let (client, bases, next, url, token) = (
            client.clone(),
            bases.clone(),
            next.clone(),
            url.to_string(),
            args.token.clone(),
        );
        let n = args.n;
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut bytes = 0usize;
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if i >= n {
                    break;
                }
                let base = &bases[(i % bases.len() as u64) as usize];
                let mut meta = base.meta.clone();
                meta.idempotency_key = format!("bench-{run_id}-{i}");
                let mut parts = vec![(
                    "meta".to_string(),
                    Some("application/json"),
                    serde_json::to_vec(&meta)?,
                )];
                for (name, png) in &base.images {
                    parts.push((
                        name.clone(),
                        Some("image/png"),
                        png_with_nonce(png, run_id * 10_000 + i),
                    ));
                }
                let boundary = format!("cfbench{i}");
                let body = multipart_body(&parts, &boundary);
                bytes += body.len();
                let t = Instant::now();
                let mut req = client
                    .post(format!("{url}/interactions"))
                    .header(
                        "content-type",
                        format!("multipart/form-data; boundary={boundary}"),
                    )
                    .body(body);
                if let Some(tok) = &token {
                    req = req.bearer_auth(tok);
                }
                let resp = req.send().await?;
                let status = resp.status();
                let text = resp.text().await?;
                anyhow::ensure!(status.as_u16() == 201, "upload {i}: {status} {text}");
                lat.push(t.elapsed().as_secs_f64());
            }
            anyhow::Ok((lat, bytes))
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        let (l, b) = t.await??;
        lat.extend(l);
        body_bytes += b;
    }
    let secs = started.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    Ok(Run {
        lat,
        body_bytes,
        secs,
    })
}

fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!(
        "commonfate-bench-{}-{}",
        std::process::id(),
        rand::random::<u32>()
    ));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
