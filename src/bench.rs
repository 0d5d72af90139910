//! `commonfate bench …`: ingest throughput, training speed, and `bench segment` — latency and
//! throughput of `POST /segment` over HTTP on loopback, with onnxruntime running the same
//! graphs on the same sizes as the reference.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::RuntimeOptions;
use commonfate_server::config::ServerConfig;
use commonfate_server::startup::InProcessServer;
use commonfate_sim::dataset::{DatasetSpec, Preset, sample};

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Ingest over HTTP on loopback: interactions/s and labeling ms per camera.
    Ingest(commonfate_server::bench::BenchIngestArgs),
    /// Training: robust set loss search, loader samples/s, seconds per step, peak RSS.
    Train(commonfate_model::train_bench::TrainBenchArgs),
    /// `POST /segment`: p50/p95 latency and throughput at 1 and 4 clients, engine stage
    /// times, and onnxruntime on the same graphs for the ratio.
    Segment(BenchSegmentArgs),
    /// The paper's Table 1 and 2×2 generalisation analysis on the sim: bottom-up, strong
    /// supervision, self-supervised CE / RSL / + human labels, 3 seeds; a markdown table.
    Experiments(crate::experiments::ExperimentsArgs),
    /// Normal `/segment` and upload latency idle and under abuse (oversized-work images,
    /// stalled uploads, clients that hang up): p50/p95 of both phases and their ratio.
    Abuse(crate::abuse::BenchAbuseArgs),
    /// The learning curve (paper Fig. 3a): the active loop at growing interaction budgets
    /// through the fast in-process collection path, each stage continuing from the last
    /// version, beside strong supervision, bottom-up, CE vs RSL and passive pairs.
    Curve(crate::curve::CurveArgs),
    /// The paper's centroid grasp against the planned grasp on the same picks (true masks
    /// or a model's hypotheses): what the sim did, and why the misses missed.
    Grasps(crate::grasps::BenchGraspsArgs),
}

/// `bench segment`.
#[derive(Debug, Clone, Args)]
pub struct BenchSegmentArgs {
    /// Model directory to serve (default: an untrained model of --preset; latency does not
    /// depend on the weights: the same number of windows reaches the mask head).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Preset of the untrained model when --model is not given.
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Distinct sim test images (430×350) the clients cycle through.
    #[arg(long, default_value_t = 8)]
    pub images: usize,
    /// Requests per client count.
    #[arg(long, default_value_t = 40)]
    pub requests: usize,
    /// Client counts to run, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub clients: Vec<usize>,
    /// Threads of the engine (scales run at once by the trunk, matmul threads of the mask head).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// onnxruntime reference script (needs `pip install onnxruntime numpy`).
    #[arg(long, default_value = "model/bench/ort_bench.py")]
    pub ort_script: PathBuf,
    /// Skip the onnxruntime reference.
    #[arg(long)]
    pub no_ort: bool,
}

/// Runs a benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Ingest(a) => commonfate_server::bench::run(a),
        BenchCommand::Train(a) => commonfate_model::train_bench::run(a),
        BenchCommand::Segment(a) => segment(a),
        BenchCommand::Experiments(a) => crate::experiments::run(a),
        BenchCommand::Curve(a) => crate::curve::run(a),
        BenchCommand::Abuse(a) => crate::abuse::run(a),
        BenchCommand::Grasps(a) => crate::grasps::run(a),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

fn segment(a: BenchSegmentArgs) -> anyhow::Result<()> {
    if a.images == 0 || a.requests == 0 || a.clients.contains(&0) {
        anyhow::bail!("--images, --requests and every --clients value must be positive");
    }
    let tmp = tempfile::tempdir().context("creating a temporary directory")?;
    let model = match &a.model {
        Some(m) => m.clone(),
        None => {
            let dir = tmp.path().join("model");
            let cfg = commonfate_model::config::NetConfig::preset(&a.preset)?;
            commonfate_model::train::write_untrained(&dir, &cfg, 0)?;
            dir
        }
    };
    let config = commonfate_model::train::load_config(&model)?;
    let spec = DatasetSpec {
        count: a.images,
        ..DatasetSpec::preset(Preset::Test, 7)
    };
    let images: Vec<image::RgbImage> = (0..a.images).map(|i| sample(&spec, i).image).collect();
    let pngs: Vec<Vec<u8>> = images
        .iter()
        .map(|img| {
            let mut buf = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)
                .map(|_| buf)
        })
        .collect::<Result<_, _>>()
        .context("encoding PNG")?;
    let (w, h) = images[0].dimensions();
    eprintln!(
        "model {} (preset {}, window {}, {} scales), {} images {w}×{h}, tract {} threads",
        model.display(),
        config.preset,
        config.window,
        config.scales.len(),
        a.images,
        a.threads
    );

    // Engine alone: per-stage times, the "same work" onnxruntime repeats.
    let engine = ProposalEngine::load(&model, &RuntimeOptions { threads: a.threads })?;
    let opts = ProposalOptions::default();
    engine.warm_up(w, h, &opts)?;
    let mut total = Vec::new();
    let mut trunk = Vec::new();
    let mut mask = Vec::new();
    let mut masks_run = 0;
    for round in 0..3 {
        for img in &images {
            let set = engine.propose(img, &opts)?;
            if round > 0 {
                total.push(set.timings.total_ms);
                trunk.push(set.timings.trunk_wall_ms);
                mask.push(set.timings.mask_ms);
                masks_run = masks_run.max(set.timings.masks_run);
            }
        }
    }
    drop(engine);
    let (engine_ms, trunk_ms, mask_ms) = (median(total), median(trunk), median(mask));

    // Over HTTP.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let mut cfg = ServerConfig::defaults(tmp.path().join("data"));
    cfg.model = Some(model.clone());
    cfg.tract_threads = a.threads;
    cfg.segment_queue = 64;
    let server = rt.block_on(InProcessServer::start(cfg))?;
    let url = format!("{}/segment", server.url);
    let client = reqwest::Client::new();
    let mut rows = Vec::new();
    for &c in &a.clients {
        let per = a.requests.div_ceil(c);
        let started = Instant::now();
        let lat: Vec<f64> = rt.block_on(async {
            let mut tasks = Vec::new();
            for k in 0..c {
                let (client, url, pngs) = (client.clone(), url.clone(), pngs.clone());
                tasks.push(tokio::spawn(async move {
                    let mut lat = Vec::with_capacity(per);
                    for i in 0..per {
                        let body = pngs[(k + i * c) % pngs.len()].clone();
                        let t = Instant::now();
                        let resp = client
                            .post(&url)
                            .header("content-type", "image/png")
                            .body(body)
                            .send()
                            .await?;
                        let status = resp.status();
                        let _ = resp.bytes().await?;
                        if !status.is_success() {
                            anyhow::bail!("POST /segment answered {status}");
                        }
                        lat.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    Ok::<_, anyhow::Error>(lat)
                }));
            }
            let mut all = Vec::new();
            for t in tasks {
                all.extend(t.await??);
            }
            Ok::<_, anyhow::Error>(all)
        })?;
        let wall = started.elapsed().as_secs_f64();
        let mut sorted = lat.clone();
        sorted.sort_by(f64::total_cmp);
        rows.push((
            c,
            sorted.len(),
            percentile(&sorted, 0.5),
            percentile(&sorted, 0.95),
            sorted.len() as f64 / wall,
        ));
    }
    rt.block_on(server.stop())?;

    // onnxruntime on the same graphs and sizes.
    let batches = masks_run.div_ceil(opts.mask_batch).max(1);
    let ort = if a.no_ort {
        None
    } else {
        match run_ort(&a, &model, w, h, opts.mask_batch) {
            Ok(v) => Some(v),
            Err(e) => {
                eprintln!("onnxruntime reference skipped: {e:#}");
                None
            }
        }
    };

    println!("| measurement | value |\n|---|---|");
    println!(
        "| engine, whole request (median) | {engine_ms:.1} ms |\n| engine, trunk at {} scales | {trunk_ms:.1} ms |\n| engine, mask head ({masks_run} windows, {batches} batches of {}) | {mask_ms:.1} ms |",
        config.scales.len(),
        opts.mask_batch
    );
    for (c, n, p50, p95, rps) in &rows {
        println!(
            "| POST /segment, {c} client(s), {n} requests | p50 {p50:.1} ms, p95 {p95:.1} ms, {rps:.1} req/s |"
        );
    }
    if let Some((trunk_total, ort_mask, runtime)) = ort {
        let same = trunk_total + ort_mask * batches as f64;
        println!(
            "| {runtime}: trunk at {} scales + {batches} mask batches | {same:.1} ms (trunk {trunk_total:.1}, mask {ort_mask:.1} per batch) |",
            config.scales.len()
        );
        println!(
            "| tract engine (trunk + mask) / onnxruntime | {:.2} |",
            (trunk_ms + mask_ms) / same
        );
        if let Some((_, _, p50, _, _)) = rows.iter().find(|r| r.0 == 1) {
            println!(
                "| POST /segment p50 (1 client) / onnxruntime | {:.2} |",
                p50 / same
            );
        }
    }
    Ok(())
}

/// Runs the onnxruntime script; `(trunk total ms, mask ms per batch, runtime name)`.
fn run_ort(
    a: &BenchSegmentArgs,
    model: &std::path::Path,
    w: u32,
    h: u32,
    mask_batch: usize,
) -> anyhow::Result<(f64, f64, String)> {
    if !a.ort_script.is_file() {
        anyhow::bail!(
            "{} not found (run from the repository root or pass --ort-script)",
            a.ort_script.display()
        );
    }
    let out = std::process::Command::new("python3")
        .arg(&a.ort_script)
        .arg("--model")
        .arg(model)
        .args(["--width", &w.to_string(), "--height", &h.to_string()])
        .args(["--threads", &a.threads.to_string()])
        .args(["--mask-batch", &mask_batch.to_string(), "--json"])
        .output()
        .context("running python3")?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed: {}",
            a.ort_script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("parsing the script's JSON")?;
    let f = |k: &str| {
        v[k].as_f64()
            .with_context(|| format!("no {k} in the script's JSON"))
    };
    Ok((
        f("trunk_total_ms")?,
        f("mask_ms")?,
        v["runtime"].as_str().unwrap_or("onnxruntime").to_string(),
    ))
}
