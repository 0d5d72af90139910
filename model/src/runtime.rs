//! The tract runtime of an exported model directory: it loads `config.json`, `trunk.onnx`
//! and `mask.onnx` (the model contract in the team notes), checks that the two graphs agree
//! with the configuration, and runs them.
//!
//! A symbolic-size trunk runs about 2× slower in tract than one concretized to the input
//! size, and concretizing costs milliseconds, so the runtime keeps the decluttered symbolic
//! graphs and caches one optimized plan per trunk input size (H, W) and per mask batch size.
//! The mask plans run on a tract executor with the configured number of threads (tract's
//! matmul is single-threaded unless `tract-linalg`'s `multithread-mm` feature and a
//! multithread executor are both set). The trunk plans are single-threaded and
//! [`ModelRuntime::run_trunks`] runs that many scales at once instead: tract's pads,
//! downsamplings and element-wise ops do not split over its matmul executor, so on the
//! 2-core target two scales at a time finish the 7 scales of the fast preset in ~0.7× the
//! time of one scale at a time on 2 matmul threads (measured with
//! `model/examples/profile_trunk.rs`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::runtime::RunOptions;
use tract_onnx::tract_core::tract_linalg::multithread::Executor;

use crate::config::{NetConfig, STRIDE};

/// File names inside a model directory (the model contract).
pub const CONFIG_FILE: &str = "config.json";
/// The fully convolutional trunk + score head graph.
pub const TRUNK_FILE: &str = "trunk.onnx";
/// The mask head graph.
pub const MASK_FILE: &str = "mask.onnx";

/// At most this many concretized plans are kept per graph; beyond it the cache is cleared,
/// so a client sending images of ever-new sizes cannot grow memory without bound.
const MAX_CACHED_PLANS: usize = 64;

/// Errors from loading or running an exported model.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A file of the model directory could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// `config.json` is malformed or describes an impossible geometry.
    #[error("config: {0}")]
    Config(String),
    /// An ONNX graph could not be parsed or typed, or does not follow the model contract.
    #[error("{file}: {message}")]
    Graph {
        /// `trunk.onnx` or `mask.onnx`.
        file: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// The caller passed a tensor of the wrong size.
    #[error("invalid input: {0}")]
    Input(String),
    /// tract failed while concretizing or running a graph.
    #[error("{file}: {message}")]
    Run {
        /// `trunk.onnx` or `mask.onnx`.
        file: &'static str,
        /// tract's error chain.
        message: String,
    },
}

/// How the runtime runs its plans.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    /// Threads of tract's matmul executor (1 = tract's single-threaded default).
    pub threads: usize,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        // Measured on the 2-core target machine: 2 threads beat 1 on the trunk.
        Self { threads: 2 }
    }
}

/// The geometry the proposal engine needs, checked against both graphs at load.
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    /// Window side in image pixels (a multiple of [`STRIDE`]).
    pub window: usize,
    /// Trunk stride (16).
    pub stride: usize,
    /// Feature cells per window side, k = window / stride.
    pub cells: usize,
    /// Feature channels C of `features` and of the mask head input.
    pub channels: usize,
    /// Side M of the mask head output.
    pub mask_size: usize,
    /// Channels F of the trunk's stride-4 `fine` output and the mask head's second input
    /// (0: the mask head takes the window features alone).
    pub fine_channels: usize,
    /// Scales the proposal engine scans.
    pub scales: Vec<f64>,
}

/// One trunk input for [`ModelRuntime::run_trunks`]: CHW f32 RGB in [0,1], H and W
/// multiples of 16 and at least one window.
#[derive(Debug, Clone, Copy)]
pub struct TrunkInput<'a> {
    /// `3·height·width` values.
    pub chw: &'a [f32],
    /// H.
    pub height: usize,
    /// W.
    pub width: usize,
}

/// Output of the trunk for one image: features and window score logits, both row-major.
#[derive(Debug, Clone)]
pub struct TrunkOutput {
    /// `features` as [C, fh, fw].
    pub features: Vec<f32>,
    /// C.
    pub channels: usize,
    /// Feature map height (H / 16).
    pub fh: usize,
    /// Feature map width (W / 16).
    pub fw: usize,
    /// `score` logits as [sh, sw], sh = fh − k + 1.
    pub score: Vec<f32>,
    /// Score map height.
    pub sh: usize,
    /// Score map width.
    pub sw: usize,
    /// `fine` as [F, 4·fh, 4·fw] (empty when the model does not refine its masks).
    pub fine: Vec<f32>,
    /// F (0 when the model does not refine its masks).
    pub fine_channels: usize,
}

type Plan = Arc<TypedRunnableModel>;

/// A loaded model: the two symbolic graphs, the geometry, and the per-size plan caches.
///
/// All methods take `&self`; the caches are behind mutexes so one runtime can be shared,
/// though the serving engine runs it on a single dedicated thread.
pub struct ModelRuntime {
    config: NetConfig,
    geometry: Geometry,
    trunk: TypedModel,
    /// Output index of `features`, `score` and (when refining) `fine` in the trunk graph.
    trunk_outputs: (usize, usize, Option<usize>),
    mask: TypedModel,
    /// Threads: scales run at once by [`ModelRuntime::run_trunks`], matmul threads of the mask plans.
    threads: usize,
    /// Single-threaded: trunk plans.
    trunk_run_options: RunOptions,
    /// `threads` matmul threads: mask plans.
    run_options: RunOptions,
    trunk_plans: Mutex<HashMap<(usize, usize), Plan>>,
    mask_plans: Mutex<HashMap<usize, Plan>>,
}

impl std::fmt::Debug for ModelRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelRuntime")
            .field("geometry", &self.geometry)
            .field(
                "trunk_plans",
                &self.trunk_plans.lock().map(|p| p.len()).unwrap_or(0),
            )
            .field(
                "mask_plans",
                &self.mask_plans.lock().map(|p| p.len()).unwrap_or(0),
            )
            .finish_non_exhaustive()
    }
}

fn graph_err(file: &'static str) -> impl Fn(anyhow::Error) -> RuntimeError {
    move |e| RuntimeError::Graph {
        file,
        message: format!("{e:#}"),
    }
}

fn run_err(file: &'static str) -> impl Fn(anyhow::Error) -> RuntimeError {
    move |e| RuntimeError::Run {
        file,
        message: format!("{e:#}"),
    }
}

/// Parses an ONNX graph and declutters it, keeping its symbolic dimensions.
fn typed_model(file: &'static str, bytes: &[u8]) -> Result<TypedModel, RuntimeError> {
    let mut reader = bytes;
    tract_onnx::onnx()
        .model_for_read(&mut reader)
        .and_then(|m| m.into_typed())
        .and_then(|m| m.into_decluttered())
        .map_err(graph_err(file))
}

/// The dimensions of input 0 of a typed model.
fn input_dims(model: &TypedModel, file: &'static str) -> Result<TVec<TDim>, RuntimeError> {
    let fact = model.input_fact(0).map_err(graph_err(file))?;
    Ok(fact.shape.to_tvec())
}

fn output_dims(
    model: &TypedModel,
    ix: usize,
    file: &'static str,
) -> Result<TVec<TDim>, RuntimeError> {
    let fact = model.output_fact(ix).map_err(graph_err(file))?;
    Ok(fact.shape.to_tvec())
}

/// Checks that a dimension is either the given value or symbolic.
fn dim_is(dim: &TDim, want: usize) -> bool {
    match dim.to_i64() {
        Ok(v) => v == want as i64,
        Err(_) => true,
    }
}

/// Binds the symbolic dimensions of input 0 to `values` (axis → value) and returns the
/// concretized model; a dimension already concrete must equal its value.
fn concretize(
    model: &TypedModel,
    values: &[(usize, usize)],
    file: &'static str,
) -> Result<TypedModel, RuntimeError> {
    let dims = input_dims(model, file)?;
    let mut subs = HashMap::new();
    for &(axis, value) in values {
        let dim = dims.get(axis).ok_or_else(|| RuntimeError::Graph {
            file,
            message: format!("input has no axis {axis}"),
        })?;
        match dim {
            TDim::Sym(sym) => {
                subs.insert(sym.clone(), TDim::Val(value as i64));
            }
            other => {
                if other.to_i64().ok() != Some(value as i64) {
                    return Err(RuntimeError::Input(format!(
                        "{file} has a fixed input axis {axis} of {other}, asked for {value}"
                    )));
                }
            }
        }
    }
    if subs.is_empty() {
        return Ok(model.clone());
    }
    model.set_symbols(&subs).map_err(run_err(file))
}

impl ModelRuntime {
    /// Loads a model directory (`config.json`, `trunk.onnx`, `mask.onnx`).
    pub fn load(dir: &Path, options: &RuntimeOptions) -> Result<Self, RuntimeError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read(&path).map_err(|source| RuntimeError::Io { path, source })
        };
        let config_bytes = read(CONFIG_FILE)?;
        let config: NetConfig = serde_json::from_slice(&config_bytes).map_err(|e| {
            RuntimeError::Config(format!("{}: {e}", dir.join(CONFIG_FILE).display()))
        })?;
        let trunk = read(TRUNK_FILE)?;
        let mask = read(MASK_FILE)?;
        Self::from_parts(config, &trunk, &mask, options)
    }

    /// Builds a runtime from a configuration and the bytes of the two ONNX graphs (for
    /// models uploaded over HTTP or built in memory).
    pub fn from_parts(
        config: NetConfig,
        trunk_onnx: &[u8],
        mask_onnx: &[u8],
        options: &RuntimeOptions,
    ) -> Result<Self, RuntimeError> {
        if config.stride != STRIDE || config.window == 0 || !config.window.is_multiple_of(STRIDE) {
            return Err(RuntimeError::Config(format!(
                "window {} / stride {} break the model contract (stride 16, window a multiple of 16)",
                config.window, config.stride
            )));
        }
        if config.scales.is_empty() || config.scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(RuntimeError::Config(
                "scales must be non-empty and positive".into(),
            ));
        }
        if config.mask_size == 0 || config.feature_channels == 0 {
            return Err(RuntimeError::Config(
                "mask_size and feature_channels must be positive".into(),
            ));
        }
        if config.refine_channels > 0 && config.mask_size != 4 * (config.window / STRIDE) {
            return Err(RuntimeError::Config(format!(
                "a refining mask head needs mask_size = 4·k = {}, found {}",
                4 * (config.window / STRIDE),
                config.mask_size
            )));
        }
        let geometry = Geometry {
            window: config.window,
            stride: STRIDE,
            cells: config.window / STRIDE,
            channels: config.feature_channels,
            mask_size: config.mask_size,
            fine_channels: config.refine_channels,
            scales: config.scales.clone(),
        };
        let trunk = typed_model(TRUNK_FILE, trunk_onnx)?;
        let mask = typed_model(MASK_FILE, mask_onnx)?;
        let trunk_outputs = Self::check_trunk(&trunk, &geometry)?;
        Self::check_mask(&mask, &geometry)?;
        let executor = if options.threads > 1 {
            Executor::multithread(options.threads)
        } else {
            Executor::SingleThread
        };
        let run_options = RunOptions {
            executor: Some(executor),
            ..RunOptions::default()
        };
        let trunk_run_options = RunOptions {
            executor: Some(Executor::SingleThread),
            ..RunOptions::default()
        };
        Ok(Self {
            config,
            geometry,
            trunk,
            trunk_outputs,
            mask,
            threads: options.threads.max(1),
            trunk_run_options,
            run_options,
            trunk_plans: Mutex::new(HashMap::new()),
            mask_plans: Mutex::new(HashMap::new()),
        })
    }

    /// Checks the trunk's input and outputs against the contract and returns the output
    /// indices of `features`, `score` and (when the geometry refines) `fine`.
    fn check_trunk(
        trunk: &TypedModel,
        g: &Geometry,
    ) -> Result<(usize, usize, Option<usize>), RuntimeError> {
        let bad = |message: String| RuntimeError::Graph {
            file: TRUNK_FILE,
            message,
        };
        let input = input_dims(trunk, TRUNK_FILE)?;
        if trunk.inputs.len() != 1
            || input.len() != 4
            || !dim_is(&input[0], 1)
            || !dim_is(&input[1], 3)
        {
            return Err(bad(format!(
                "expected one input `image` [1,3,H,W], found {input:?}"
            )));
        }
        let outputs = trunk.output_outlets().map_err(graph_err(TRUNK_FILE))?;
        let mut features = None;
        let mut score = None;
        let mut fine = None;
        for (ix, outlet) in outputs.iter().enumerate() {
            match trunk.outlet_label(*outlet) {
                Some("features") => features = Some(ix),
                Some("score") => score = Some(ix),
                Some("fine") => fine = Some(ix),
                _ => {}
            }
        }
        let (Some(features), Some(score)) = (features, score) else {
            return Err(bad("expected outputs named `features` and `score`".into()));
        };
        let f = output_dims(trunk, features, TRUNK_FILE)?;
        if f.len() != 4 || !dim_is(&f[1], g.channels) {
            return Err(bad(format!(
                "`features` should be [1,{},h,w], found {f:?}",
                g.channels
            )));
        }
        let s = output_dims(trunk, score, TRUNK_FILE)?;
        if s.len() != 4 || !dim_is(&s[1], 1) {
            return Err(bad(format!("`score` should be [1,1,h,w], found {s:?}")));
        }
        if g.fine_channels == 0 {
            return Ok((features, score, None));
        }
        let Some(fine) = fine else {
            return Err(bad(
                "config.json asks for mask refinement but there is no output `fine`".into(),
            ));
        };
        let f = output_dims(trunk, fine, TRUNK_FILE)?;
        if f.len() != 4 || !dim_is(&f[1], g.fine_channels) {
            return Err(bad(format!(
                "`fine` should be [1,{},H/4,W/4], found {f:?}",
                g.fine_channels
            )));
        }
        Ok((features, score, Some(fine)))
    }

    fn check_mask(mask: &TypedModel, g: &Geometry) -> Result<(), RuntimeError> {
        let bad = |message: String| RuntimeError::Graph {
            file: MASK_FILE,
            message,
        };
        // [N, a, b, c] with the three fixed sizes `want`.
        let batch_of = |dims: &[TDim], want: [usize; 3]| {
            dims.len() == 4
                && dims[1..]
                    .iter()
                    .zip(want)
                    .all(|(d, w)| d.to_i64().ok() == Some(w as i64))
        };
        let inputs = if g.fine_channels > 0 { 2 } else { 1 };
        if mask.inputs.len() != inputs {
            return Err(bad(format!(
                "expected {inputs} input(s) (`window`{}), found {}",
                if inputs == 2 { ", `fine`" } else { "" },
                mask.inputs.len()
            )));
        }
        let input = input_dims(mask, MASK_FILE)?;
        if !batch_of(&input, [g.channels, g.cells, g.cells]) {
            return Err(bad(format!(
                "expected the input `window` [N,{},{},{}], found {input:?}",
                g.channels, g.cells, g.cells
            )));
        }
        if g.fine_channels > 0 {
            let fine = mask
                .outlet_fact(mask.inputs[1])
                .map_err(graph_err(MASK_FILE))?
                .shape
                .to_tvec();
            let m = g.mask_size;
            if !batch_of(&fine, [g.fine_channels, m, m]) {
                return Err(bad(format!(
                    "expected a second input `fine` [N,{},{m},{m}], found {fine:?}",
                    g.fine_channels
                )));
            }
        }
        if mask.outputs.len() != 1 {
            return Err(bad("expected one output `mask`".into()));
        }
        let out = output_dims(mask, 0, MASK_FILE)?;
        let m = g.mask_size;
        if out.len() != 4 || !dim_is(&out[1], 1) || !dim_is(&out[2], m) || !dim_is(&out[3], m) {
            return Err(bad(format!(
                "`mask` should be [N,1,{m},{m}], found {out:?}"
            )));
        }
        Ok(())
    }

    /// The network configuration from `config.json`.
    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// The geometry the graphs were checked against.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// The concretized, optimized trunk plan for an input of `height`×`width`, from the cache
    /// or built now.
    fn trunk_plan(&self, height: usize, width: usize) -> Result<Plan, RuntimeError> {
        let key = (height, width);
        if let Some(plan) = self
            .trunk_plans
            .lock()
            .expect("plan cache poisoned: this is a bug")
            .get(&key)
        {
            return Ok(plan.clone());
        }
        let started = Instant::now();
        let plan = concretize(&self.trunk, &[(2, height), (3, width)], TRUNK_FILE)?
            .into_optimized()
            .and_then(|m| m.into_runnable_with_options(&self.trunk_run_options))
            .map_err(run_err(TRUNK_FILE))?;
        tracing::debug!(
            height,
            width,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "concretized trunk"
        );
        let mut cache = self
            .trunk_plans
            .lock()
            .expect("plan cache poisoned: this is a bug");
        if cache.len() >= MAX_CACHED_PLANS {
            cache.clear();
        }
        cache.insert(key, plan.clone());
        Ok(plan)
    }

    fn mask_plan(&self, batch: usize) -> Result<Plan, RuntimeError> {
        if let Some(plan) = self
            .mask_plans
            .lock()
            .expect("plan cache poisoned: this is a bug")
            .get(&batch)
        {
            return Ok(plan.clone());
        }
        let plan = concretize(&self.mask, &[(0, batch)], MASK_FILE)?
            .into_optimized()
            .and_then(|m| m.into_runnable_with_options(&self.run_options))
            .map_err(run_err(MASK_FILE))?;
        let mut cache = self
            .mask_plans
            .lock()
            .expect("plan cache poisoned: this is a bug");
        if cache.len() >= MAX_CACHED_PLANS {
            cache.clear();
        }
        cache.insert(batch, plan.clone());
        Ok(plan)
    }

    /// Builds (and caches) the trunk plans for the given input sizes and the mask plan for
    /// `mask_batch`, so the first request is not slowed by concretization.
    pub fn warm_up(&self, sizes: &[(usize, usize)], mask_batch: usize) -> Result<(), RuntimeError> {
        for &(h, w) in sizes {
            self.trunk_plan(h, w)?;
        }
        if mask_batch > 0 {
            self.mask_plan(mask_batch)?;
        }
        Ok(())
    }

    /// Number of cached trunk plans (for tests and metrics).
    pub fn cached_trunk_plans(&self) -> usize {
        self.trunk_plans.lock().map(|c| c.len()).unwrap_or(0)
    }

    /// Runs the trunk on several images (typically one per scale), up to `threads` of them at
    /// once, each on one thread: the largest first, every thread taking the next one when it
    /// is done. Returns, in input order, each output with the milliseconds its run took.
    pub fn run_trunks(
        &self,
        images: &[TrunkInput<'_>],
    ) -> Result<Vec<(TrunkOutput, f64)>, RuntimeError> {
        type Done = Result<(TrunkOutput, f64), RuntimeError>;
        let run = |input: &TrunkInput<'_>| -> Done {
            let t = Instant::now();
            self.run_trunk(input.chw, input.height, input.width)
                .map(|out| (out, t.elapsed().as_secs_f64() * 1e3))
        };
        let workers = self.threads.min(images.len());
        if workers <= 1 {
            return images.iter().map(run).collect();
        }
        let mut order: Vec<usize> = (0..images.len()).collect();
        order.sort_by_key(|&i| std::cmp::Reverse(images[i].height * images[i].width));
        let next = AtomicUsize::new(0);
        let work = || -> Vec<(usize, Done)> {
            let mut done = Vec::new();
            while let Some(&i) = order.get(next.fetch_add(1, Ordering::Relaxed)) {
                done.push((i, run(&images[i])));
            }
            done
        };
        let mut done = std::thread::scope(|scope| {
            let helpers: Vec<_> = (1..workers).map(|_| scope.spawn(work)).collect();
            let mut done = work();
            for h in helpers {
                done.extend(h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)));
            }
            done
        });
        done.sort_by_key(|(i, _)| *i);
        done.into_iter().map(|(_, r)| r).collect()
    }

    /// Runs the trunk on one image given as CHW f32 RGB in [0,1] (`image.len() == 3·H·W`).
    /// H and W must be multiples of 16 and at least one window.
    pub fn run_trunk(
        &self,
        image: &[f32],
        height: usize,
        width: usize,
    ) -> Result<TrunkOutput, RuntimeError> {
        let g = &self.geometry;
        if image.len() != 3 * height * width {
            return Err(RuntimeError::Input(format!(
                "image buffer has {} values, expected 3×{height}×{width}",
                image.len()
            )));
        }
        if height < g.window
            || width < g.window
            || !height.is_multiple_of(STRIDE)
            || !width.is_multiple_of(STRIDE)
        {
            return Err(RuntimeError::Input(format!(
                "trunk input {width}×{height} must be multiples of 16 and at least the {} px window",
                g.window
            )));
        }
        let plan = self.trunk_plan(height, width)?;
        let input =
            Tensor::from_shape(&[1, 3, height, width], image).map_err(run_err(TRUNK_FILE))?;
        let outputs = plan
            .run(tvec!(input.into_tvalue()))
            .map_err(run_err(TRUNK_FILE))?;
        let (fi, si, fine_ix) = self.trunk_outputs;
        let (fh, fw) = (height / STRIDE, width / STRIDE);
        let (sh, sw) = (fh + 1 - g.cells, fw + 1 - g.cells);
        let features = Self::take(
            &outputs[fi],
            &[1, g.channels, fh, fw],
            TRUNK_FILE,
            "features",
        )?;
        let score = Self::take(&outputs[si], &[1, 1, sh, sw], TRUNK_FILE, "score")?;
        let fine = match fine_ix {
            Some(ix) => Self::take(
                &outputs[ix],
                &[1, g.fine_channels, height / 4, width / 4],
                TRUNK_FILE,
                "fine",
            )?,
            None => Vec::new(),
        };
        Ok(TrunkOutput {
            features,
            channels: g.channels,
            fh,
            fw,
            score,
            sh,
            sw,
            fine,
            fine_channels: g.fine_channels,
        })
    }

    /// Runs the mask head on `n` windows given as [n, C, k, k] row-major (and, for a model
    /// that refines its masks, their fine features as [n, F, M, M]; empty otherwise),
    /// returning the mask logits as [n, M, M]. Batches are padded to a multiple of `pad_to`
    /// (≥ 1) so a handful of plans serve every request.
    pub fn run_mask(
        &self,
        windows: &[f32],
        fine: &[f32],
        n: usize,
        pad_to: usize,
    ) -> Result<Vec<f32>, RuntimeError> {
        let g = &self.geometry;
        let per = g.channels * g.cells * g.cells;
        if windows.len() != n * per {
            return Err(RuntimeError::Input(format!(
                "window buffer has {} values, expected {n}×{}×{}×{}",
                windows.len(),
                g.channels,
                g.cells,
                g.cells
            )));
        }
        let m = g.mask_size;
        let fine_per = g.fine_channels * m * m;
        if fine.len() != n * fine_per {
            return Err(RuntimeError::Input(format!(
                "fine buffer has {} values, expected {n}×{}×{m}×{m}",
                fine.len(),
                g.fine_channels
            )));
        }
        if n == 0 {
            return Ok(Vec::new());
        }
        let batch = n.div_ceil(pad_to.max(1)) * pad_to.max(1);
        let plan = self.mask_plan(batch)?;
        let padded = |values: &[f32], shape: &[usize]| -> Result<TValue, RuntimeError> {
            let mut t = Tensor::zero::<f32>(shape).map_err(run_err(MASK_FILE))?;
            t.try_as_plain_ram_mut()
                .and_then(|mut v| {
                    v.as_slice_mut::<f32>()
                        .map(|s| s[..values.len()].copy_from_slice(values))
                })
                .map_err(run_err(MASK_FILE))?;
            Ok(t.into_tvalue())
        };
        let mut inputs = tvec!(padded(windows, &[batch, g.channels, g.cells, g.cells])?);
        if g.fine_channels > 0 {
            inputs.push(padded(fine, &[batch, g.fine_channels, m, m])?);
        }
        let outputs = plan.run(inputs).map_err(run_err(MASK_FILE))?;
        let mut logits = Self::take(&outputs[0], &[batch, 1, m, m], MASK_FILE, "mask")?;
        logits.truncate(n * m * m);
        Ok(logits)
    }

    /// Copies an output tensor out after checking its shape.
    fn take(
        value: &TValue,
        shape: &[usize],
        file: &'static str,
        name: &str,
    ) -> Result<Vec<f32>, RuntimeError> {
        if value.shape() != shape {
            return Err(RuntimeError::Run {
                file,
                message: format!("`{name}` has shape {:?}, expected {shape:?}", value.shape()),
            });
        }
        value
            .try_as_plain_ram()
            .and_then(|v| v.as_slice::<f32>().map(|s| s.to_vec()))
            .map_err(run_err(file))
    }
}
