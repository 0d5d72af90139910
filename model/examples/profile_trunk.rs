//! Where tract spends its time on a model's trunk: a per-op profile at one input size and the
//! 7-scale total under two threading strategies. Developer tool, used for the serving notes.
//!
//!     cargo run --release -p commonfate-model --example profile_trunk -- MODEL_DIR [--size HxW] [--threads N]
//!
//! `--size` defaults to the padded input of the largest scale for a 430×350 image. tract's
//! knobs (`TRACT_*` environment variables) apply as usual.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use commonfate_model::config::NetConfig;
use commonfate_model::proposals::trunk_input_size;
use commonfate_model::runtime::{ModelRuntime, RuntimeOptions, TrunkInput};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::SimpleState;
use tract_onnx::tract_core::runtime::RunOptions;
use tract_onnx::tract_core::tract_linalg::multithread::Executor;

type Plan = Arc<TypedRunnableModel>;

fn plan(model: &TypedModel, (h, w): (usize, usize), threads: usize) -> Result<Plan> {
    let fact = model.input_fact(0)?.clone();
    let mut subs = HashMap::new();
    for (axis, v) in [(2, h), (3, w)] {
        if let TDim::Sym(s) = &fact.shape[axis] {
            subs.insert(s.clone(), TDim::Val(v as i64));
        }
    }
    let executor = if threads > 1 {
        Executor::multithread(threads)
    } else {
        Executor::SingleThread
    };
    let options = RunOptions {
        executor: Some(executor),
        ..RunOptions::default()
    };
    model
        .set_symbols(&subs)?
        .into_optimized()?
        .into_runnable_with_options(&options)
}

/// A deterministic CHW test image in [0, 1].
fn pixels((h, w): (usize, usize)) -> Vec<f32> {
    (0..3 * h * w)
        .map(|i| {
            let (c, y, x) = (i / (h * w), i / w % h, i % w);
            ((c + y * 7 + x * 3) % 17) as f32 / 17.0
        })
        .collect()
}

fn input(size: (usize, usize)) -> Result<TValue> {
    Ok(Tensor::from_shape(&[1, 3, size.0, size.1], &pixels(size))?.into_tvalue())
}

/// Minimum and median of `runs` timings of `f` after two warm-up calls, in ms.
fn time(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    f()?;
    f()?;
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs {
        let started = Instant::now();
        f()?;
        t.push(started.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok((t[0], t[runs / 2]))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args
        .first()
        .context("usage: profile_trunk MODEL_DIR [--size HxW] [--threads N]")?;
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
    };
    let threads: usize = flag("--threads").map_or(Ok(2), |t| t.parse())?;
    let config: NetConfig =
        serde_json::from_str(&std::fs::read_to_string(format!("{dir}/config.json"))?)?;
    let sizes: Vec<(usize, usize)> = config
        .scales
        .iter()
        .map(|&s| trunk_input_size(430, 350, s, config.window, config.stride))
        .collect();
    let size = match flag("--size") {
        Some(s) => {
            let (h, w) = s.split_once('x').context("--size HxW")?;
            (h.parse()?, w.parse()?)
        }
        None => *sizes
            .iter()
            .max_by_key(|(h, w)| h * w)
            .context("no scales")?,
    };
    let model = tract_onnx::onnx()
        .model_for_path(format!("{dir}/trunk.onnx"))?
        .into_typed()?
        .into_decluttered()?;

    // Per-op profile at one size.
    let p = plan(&model, size, threads)?;
    let x = input(size)?;
    let mut state = SimpleState::new(&p)?;
    let runs = 10;
    let mut per_node: HashMap<usize, f64> = HashMap::new();
    for _ in 0..2 {
        state.run(tvec!(x.clone()))?;
    }
    for _ in 0..runs {
        state.run_plan_with_eval(tvec!(x.clone()), |ctx, op_state, node, inputs| {
            let t = Instant::now();
            let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
            *per_node.entry(node.id).or_default() += t.elapsed().as_secs_f64() * 1e3 / runs as f64;
            r
        })?;
    }
    let total: f64 = per_node.values().sum();
    let mut by_kind: HashMap<String, f64> = HashMap::new();
    for (&id, &ms) in &per_node {
        *by_kind
            .entry(p.model().node(id).op().name().to_string())
            .or_default() += ms;
    }
    let mut kinds: Vec<_> = by_kind.into_iter().collect();
    kinds.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!(
        "trunk {}×{} on {threads} matmul threads: {total:.1} ms per run, by op kind:",
        size.0, size.1
    );
    for (kind, ms) in &kinds {
        println!("  {ms:7.2} ms  {:5.1} %  {kind}", 100.0 * ms / total);
    }
    let mut nodes: Vec<_> = per_node.into_iter().collect();
    nodes.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("slowest nodes:");
    for (id, ms) in nodes.iter().take(15) {
        let node = p.model().node(*id);
        let shape = format!("{:?}", p.model().outlet_fact(OutletId::new(*id, 0))?.shape);
        println!(
            "  {ms:7.2} ms  {} {} -> {shape}",
            node.op().name(),
            node.name
        );
    }

    // All scales: one at a time on `threads` matmul threads vs `threads` scales at once.
    let inputs: Vec<TValue> = sizes.iter().map(|&s| input(s)).collect::<Result<_>>()?;
    let multi: Vec<Plan> = sizes
        .iter()
        .map(|&s| plan(&model, s, threads))
        .collect::<Result<_>>()?;
    let (min, med) = time(10, || {
        for (p, x) in multi.iter().zip(&inputs) {
            p.run(tvec!(x.clone()))?;
        }
        Ok(())
    })?;
    println!(
        "{} scales one at a time, {threads} matmul threads: min {min:.1} ms, median {med:.1} ms",
        sizes.len()
    );
    // What the serving engine does: ModelRuntime::run_trunks, `threads` scales at once.
    let runtime = ModelRuntime::load(Path::new(dir), &RuntimeOptions { threads })?;
    let chw: Vec<Vec<f32>> = sizes.iter().map(|&s| pixels(s)).collect();
    let trunk_inputs: Vec<TrunkInput<'_>> = sizes
        .iter()
        .zip(&chw)
        .map(|(&(height, width), chw)| TrunkInput { chw, height, width })
        .collect();
    let (min, med) = time(10, || {
        runtime.run_trunks(&trunk_inputs)?;
        Ok(())
    })?;
    println!(
        "{} scales, {threads} at once, 1 thread each (run_trunks): min {min:.1} ms, median {med:.1} ms",
        sizes.len()
    );
    Ok(())
}
