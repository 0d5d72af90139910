//! The proposal engine (DeepMask inference): multi-scale fully convolutional window scoring,
//! the top windows through the mask head, masks pasted back into the image, thresholded,
//! filtered by area and de-duplicated with mask-IoU NMS.
//!
//! Geometry, for each scale s of the configuration:
//! 1. the image is resized bilinearly to `round(W·s) × round(H·s)` (half-pixel centres,
//!    no antialiasing, the same sampling a training crop resize uses);
//! 2. it is padded with the image's mean colour by `window / 2` pixels on the left and top
//!    and by at least that on the right and bottom (rounded up so both sides are multiples of
//!    16): a window can then centre on an object touching the border, and the trunk's
//!    stride-16 grid tiles the padded image exactly;
//! 3. the trunk gives `score[i, j]`, the logit of the window covering padded pixels
//!    `x ∈ [16j, 16j + window)`, `y ∈ [16i, 16i + window)` (the model contract), and the
//!    features of which that window's `k × k` cells go to the mask head.
//!
//! The top `windows` windows over all scales (by score) are cropped and batched through the
//! mask head in score order. Each M×M mask is upsampled bilinearly (on logits) to the window's
//! footprint in the original image, thresholded, and kept unless empty, smaller than
//! `min_area`, larger than `max_area_frac` of the image (the paper drops masks too large to
//! be one object) or overlapping a higher-scored kept mask by more than `nms_iou`.
//!
//! Ranking: a proposal's score is its window's object probability times its mask's
//! *stability* raised to `stability_weight` (default 0: the window probability alone).
//! Stability is the mask's area on the mask head's M×M grid with the logit threshold raised
//! by [`STABILITY_MARGIN`] over its area with the threshold lowered by as much: 1 for a
//! crisp mask, near 0 for a diffuse one (the stability score of Segment Anything, Kirillov
//! et al. 2023). The score head alone may rank many windows on one object, and on
//! background, above the only window on another object; the mask head's confidence can
//! separate them. With a weight, every chosen window goes through the mask head and NMS
//! runs in the combined order; at weight 0 the window score alone ranks (DeepMask's rule)
//! and work stops as soon as `max` proposals are kept, so small `max` values skip most of
//! the mask head.

use std::path::Path;
use std::time::Instant;

use commonfate_proto::mask::Mask;
use image::RgbImage;

use crate::config::STRIDE;
use crate::runtime::{ModelRuntime, RuntimeError, RuntimeOptions, TrunkInput, TrunkOutput};

/// Errors of the proposal engine.
#[derive(Debug, thiserror::Error)]
pub enum ProposalError {
    /// Loading or running the model failed.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The options are out of range.
    #[error("invalid proposal options: {0}")]
    Options(String),
    /// The image cannot be segmented (empty).
    #[error("invalid image: {0}")]
    Image(String),
}

/// Knobs of one proposal request.
#[derive(Debug, Clone, PartialEq)]
pub struct ProposalOptions {
    /// At most this many proposals are returned.
    pub max: usize,
    /// Proposals (windows) scoring below this probability are dropped.
    pub min_score: f32,
    /// A mask overlapping a better kept mask with IoU above this is dropped (NMS).
    pub nms_iou: f64,
    /// How many top-scoring windows (over all scales) may go through the mask head.
    pub windows: usize,
    /// Mask probability threshold.
    pub mask_threshold: f32,
    /// Masks covering more than this fraction of the image are dropped.
    pub max_area_frac: f64,
    /// Masks with fewer pixels than this are dropped.
    pub min_area: u64,
    /// Mask-head batch size (batches are padded to it, so one plan serves every request).
    pub mask_batch: usize,
    /// Scales to scan instead of the model's configured scales.
    pub scales: Option<Vec<f64>>,
    /// Also compute each proposal's [`Proposal::embedding`].
    pub embed: bool,
    /// Exponent of the mask's stability in a proposal's score, in [0, 4]; 0 ranks by the
    /// window score alone.
    pub stability_weight: f64,
}

/// Logit margin of the mask stability: the area above `threshold + margin` over the area
/// above `threshold − margin` (in logits, so 1.0 compares p ≈ 0.73 with p ≈ 0.27 at the
/// default threshold 0.5).
pub const STABILITY_MARGIN: f32 = 1.0;

/// Default [`ProposalOptions::stability_weight`]: the score head alone. Over four demo
/// chains, ranking by stability at 0.5 raised the last version's test AP@0.3 in three, but
/// lowered it for 10 of the 14 earlier versions (docs/results.md).
pub const DEFAULT_STABILITY_WEIGHT: f64 = 0.0;

/// Largest [`ProposalOptions::stability_weight`] (the bound `POST /segment` checks).
pub use commonfate_proto::wire::MAX_STABILITY_WEIGHT;

impl Default for ProposalOptions {
    fn default() -> Self {
        Self {
            max: 100,
            min_score: 0.0,
            nms_iou: 0.5,
            windows: 150,
            mask_threshold: 0.5,
            // The paper gives no number; a quarter of a 430×350 arena is far more than any
            // single tabletop object covers.
            max_area_frac: 0.25,
            min_area: 16,
            mask_batch: 32,
            scales: None,
            embed: false,
            stability_weight: DEFAULT_STABILITY_WEIGHT,
        }
    }
}

impl ProposalOptions {
    fn validate(&self) -> Result<(), ProposalError> {
        let bad = |m: &str| Err(ProposalError::Options(m.into()));
        if !(0.0..=1.0).contains(&self.min_score) {
            return bad("min_score must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.nms_iou) {
            return bad("nms_iou must be in [0, 1]");
        }
        if !(self.mask_threshold > 0.0 && self.mask_threshold < 1.0) {
            return bad("mask_threshold must be in (0, 1)");
        }
        if !(self.max_area_frac > 0.0 && self.max_area_frac <= 1.0) {
            return bad("max_area_frac must be in (0, 1]");
        }
        if self.mask_batch == 0 {
            return bad("mask_batch must be positive");
        }
        if !(0.0..=MAX_STABILITY_WEIGHT).contains(&self.stability_weight) {
            return Err(ProposalError::Options(format!(
                "stability_weight must be in [0, {MAX_STABILITY_WEIGHT}]"
            )));
        }
        if let Some(scales) = &self.scales
            && (scales.is_empty()
                || scales
                    .iter()
                    .any(|s| !(s.is_finite() && *s > 0.0 && *s <= 8.0)))
        {
            return bad("scales must be non-empty, positive and at most 8");
        }
        Ok(())
    }
}

/// The window a proposal came from.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowInfo {
    /// The scale it was scored at.
    pub scale: f64,
    /// Score-map row i (the window's top-left feature cell).
    pub row: usize,
    /// Score-map column j.
    pub col: usize,
    /// The window's footprint in original image pixels, COCO `[x, y, w, h]` (it may extend
    /// past the image).
    pub rect: [f64; 4],
}

/// One object hypothesis.
#[derive(Debug, Clone)]
pub struct Proposal {
    /// Full-image binary mask.
    pub mask: Mask,
    /// The ranking score: the window's object probability (sigmoid of the score logit)
    /// times [`Proposal::stability`] to the power [`ProposalOptions::stability_weight`].
    pub score: f32,
    /// The mask's stability in [0, 1] (see the module documentation).
    pub stability: f32,
    /// Tight COCO `[x, y, w, h]` of the mask.
    pub bbox: [f64; 4],
    /// Number of mask pixels.
    pub area: u64,
    /// Where the window was.
    pub window: WindowInfo,
    /// With [`ProposalOptions::embed`]: the trunk features (`features`, C channels) at the
    /// proposal's scale averaged over the feature cells whose centres fall inside the mask
    /// (the cell nearest the mask's centroid when none does), L2-normalised.
    pub embedding: Option<Vec<f32>>,
}

/// Wall-clock time of each stage of one request, in milliseconds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageTimings {
    /// Resizing and padding the image for every scale.
    pub prepare_ms: f64,
    /// Trunk + score head per scale, `(scale, ms)` (scales run concurrently, see
    /// [`ModelRuntime::run_trunks`], so these may add up to more than `trunk_wall_ms`).
    pub trunk_ms: Vec<(f64, f64)>,
    /// Trunk + score head over all scales.
    pub trunk_wall_ms: f64,
    /// Ranking windows and cropping their features.
    pub select_ms: f64,
    /// Mask head.
    pub mask_ms: f64,
    /// Upsampling, thresholding, pasting and NMS.
    pub paste_nms_ms: f64,
    /// The whole request.
    pub total_ms: f64,
    /// Windows scored over all scales.
    pub windows_scored: usize,
    /// Windows that went through the mask head.
    pub masks_run: usize,
}

/// The answer to one request.
#[derive(Debug, Clone)]
pub struct ProposalSet {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Proposals, best score first.
    pub proposals: Vec<Proposal>,
    /// Per-stage timings.
    pub timings: StageTimings,
}

/// The proposal engine over a loaded model.
#[derive(Debug)]
pub struct ProposalEngine {
    runtime: ModelRuntime,
}

/// One image prepared for one scale.
struct ScaledInput {
    scale: f64,
    /// Actual horizontal and vertical factors (rounding makes them differ from `scale`).
    sx: f64,
    sy: f64,
    /// Padding on the left and top.
    pad: usize,
    /// Padded size.
    width: usize,
    height: usize,
    chw: Vec<f32>,
}

/// A window chosen for the mask head.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    logit: f32,
    scale_ix: usize,
    row: usize,
    col: usize,
}

/// A thresholded mask clipped to its window: a bitmap over `[x0, x1) × [y0, y1)`.
#[derive(Debug, Clone)]
struct LocalMask {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    bits: Vec<u8>,
    area: u64,
    /// Tight bounds `[x0, y0, x1, y1]` (exclusive end) of the set pixels, image coordinates.
    bounds: [usize; 4],
}

impl LocalMask {
    fn width(&self) -> usize {
        self.x1 - self.x0
    }

    /// Pixel lookup in image coordinates; only the unit tests need single-pixel reads.
    #[cfg(test)]
    fn get(&self, x: usize, y: usize) -> bool {
        self.bits[(y - self.y0) * self.width() + (x - self.x0)] != 0
    }

    fn intersection(&self, other: &LocalMask) -> u64 {
        let x0 = self.bounds[0].max(other.bounds[0]);
        let y0 = self.bounds[1].max(other.bounds[1]);
        let x1 = self.bounds[2].min(other.bounds[2]);
        let y1 = self.bounds[3].min(other.bounds[3]);
        if x0 >= x1 || y0 >= y1 {
            return 0;
        }
        let mut n = 0u64;
        for y in y0..y1 {
            let a = &self.bits[(y - self.y0) * self.width()..][x0 - self.x0..x1 - self.x0];
            let b = &other.bits[(y - other.y0) * other.width()..][x0 - other.x0..x1 - other.x0];
            n += a.iter().zip(b).map(|(p, q)| u64::from(p & q)).sum::<u64>();
        }
        n
    }

    fn iou(&self, other: &LocalMask) -> f64 {
        let inter = self.intersection(other);
        let union = self.area + other.area - inter;
        if union == 0 {
            0.0
        } else {
            inter as f64 / union as f64
        }
    }

    fn to_mask(&self, width: u32, height: u32) -> Mask {
        let w = width as usize;
        let mut data = vec![0u8; w * height as usize];
        let lw = self.width();
        for y in self.y0..self.y1 {
            data[y * w + self.x0..y * w + self.x1]
                .copy_from_slice(&self.bits[(y - self.y0) * lw..][..lw]);
        }
        Mask::from_vec(width, height, data)
            .expect("buffer sized from the mask's own dimensions: this is a bug")
    }
}

/// Per output sample along one axis: the two source indices and the weight of the second.
fn bilinear_taps(
    out_len: usize,
    in_len: usize,
    scale: f64,
    offset: f64,
) -> Vec<(usize, usize, f32)> {
    // Source coordinate of output sample t (centre t + 0.5) is (t + 0.5 + offset) / scale − 0.5.
    let last = in_len.saturating_sub(1);
    (0..out_len)
        .map(|t| {
            let u = ((t as f64 + 0.5 + offset) / scale - 0.5).clamp(0.0, last as f64);
            let u0 = u.floor() as usize;
            let u1 = (u0 + 1).min(last);
            (u0, u1, (u - u0 as f64) as f32)
        })
        .collect()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// `(scaled width, scaled height, padded width, padded height)` of a `w`×`h` image at
/// `scale`: resized, padded by half a window on every side, rounded up to the stride.
fn scaled_sizes(w: usize, h: usize, scale: f64, window: usize, stride: usize) -> [usize; 4] {
    let sw = ((w as f64 * scale).round() as usize).max(1);
    let sh = ((h as f64 * scale).round() as usize).max(1);
    let pad = window / 2;
    let width = (sw + 2 * pad).div_ceil(stride) * stride;
    let height = (sh + 2 * pad).div_ceil(stride) * stride;
    [sw, sh, width, height]
}

/// The trunk input size `(height, width)` the engine builds for a `width`×`height` image
/// at `scale` (what its plans are concretized for).
pub fn trunk_input_size(
    width: usize,
    height: usize,
    scale: f64,
    window: usize,
    stride: usize,
) -> (usize, usize) {
    let [_, _, pw, ph] = scaled_sizes(width, height, scale, window, stride);
    (ph, pw)
}

/// Resizes `image` by `scale` (bilinear) into a padded CHW f32 buffer in [0, 1].
fn prepare(
    image: &RgbImage,
    scale: f64,
    window: usize,
    stride: usize,
    mean: [f32; 3],
) -> ScaledInput {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let [sw, sh, width, height] = scaled_sizes(w, h, scale, window, stride);
    let (sx, sy) = (sw as f64 / w as f64, sh as f64 / h as f64);
    let pad = window / 2;
    let plane = width * height;
    let mut chw = vec![0f32; 3 * plane];
    for (c, m) in mean.iter().enumerate() {
        chw[c * plane..(c + 1) * plane].fill(*m);
    }
    let xs = bilinear_taps(sw, w, sx, 0.0);
    let ys = bilinear_taps(sh, h, sy, 0.0);
    let src = image.as_raw();
    let inv = 1.0 / 255.0;
    for (oy, &(y0, y1, wy)) in ys.iter().enumerate() {
        let r0 = &src[y0 * w * 3..(y0 + 1) * w * 3];
        let r1 = &src[y1 * w * 3..(y1 + 1) * w * 3];
        let base = (oy + pad) * width + pad;
        for (ox, &(x0, x1, wx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let a = f32::from(r0[x0 * 3 + c]) * (1.0 - wx) + f32::from(r0[x1 * 3 + c]) * wx;
                let b = f32::from(r1[x0 * 3 + c]) * (1.0 - wx) + f32::from(r1[x1 * 3 + c]) * wx;
                chw[c * plane + base + ox] = (a * (1.0 - wy) + b * wy) * inv;
            }
        }
    }
    ScaledInput {
        scale,
        sx,
        sy,
        pad,
        width,
        height,
        chw,
    }
}

/// Mean colour of an image in [0, 1].
fn mean_colour(image: &RgbImage) -> [f32; 3] {
    let mut sum = [0u64; 3];
    for p in image.pixels() {
        for (s, v) in sum.iter_mut().zip(p.0) {
            *s += u64::from(v);
        }
    }
    let n = (image.width() as u64 * image.height() as u64).max(1) as f32 * 255.0;
    [sum[0] as f32 / n, sum[1] as f32 / n, sum[2] as f32 / n]
}

/// Keeps the `n` best candidates, best first.
fn top_candidates(mut all: Vec<Candidate>, n: usize) -> Vec<Candidate> {
    let by_score = |a: &Candidate, b: &Candidate| b.logit.total_cmp(&a.logit);
    if all.len() > n && n > 0 {
        all.select_nth_unstable_by(n - 1, by_score);
        all.truncate(n);
    } else if n == 0 {
        all.clear();
    }
    all.sort_by(by_score);
    all
}

/// Greedy mask-IoU NMS step: whether `mask` survives against the already kept masks.
fn survives(mask: &LocalMask, kept: &[Ranked], nms_iou: f64) -> bool {
    kept.iter().all(|k| mask.iou(&k.local) <= nms_iou)
}

/// Stability of one mask-head output (logits on its M×M grid): the share of the cells above
/// `threshold − margin` that are also above `threshold + margin`; 0 when none is.
pub fn mask_stability(logits: &[f32], threshold: f32, margin: f32) -> f32 {
    let loose = logits.iter().filter(|&&l| l > threshold - margin).count();
    if loose == 0 {
        return 0.0;
    }
    let tight = logits.iter().filter(|&&l| l > threshold + margin).count();
    tight as f32 / loose as f32
}

/// A proposal's ranking score from its window probability and mask stability.
fn ranking_score(window_prob: f32, stability: f32, weight: f64) -> f32 {
    if weight == 0.0 {
        window_prob
    } else {
        window_prob * stability.max(0.0).powf(weight as f32)
    }
}

/// A pasted mask waiting for NMS.
struct Ranked {
    local: LocalMask,
    cand: Candidate,
    info: WindowInfo,
    stability: f32,
    score: f32,
}

/// Greedy NMS over `ranked` in descending score (ties keep their order), up to `max`.
fn nms_in_score_order(mut ranked: Vec<Ranked>, nms_iou: f64, max: usize) -> Vec<Ranked> {
    ranked.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Ranked> = Vec::new();
    for r in ranked {
        if kept.len() >= max {
            break;
        }
        if survives(&r.local, &kept, nms_iou) {
            kept.push(r);
        }
    }
    kept
}

impl ProposalEngine {
    /// Wraps a loaded runtime.
    pub fn new(runtime: ModelRuntime) -> Self {
        Self { runtime }
    }

    /// Loads a model directory.
    pub fn load(dir: &Path, options: &RuntimeOptions) -> Result<Self, ProposalError> {
        Ok(Self::new(ModelRuntime::load(dir, options)?))
    }

    /// The trunk's work for one request: the pixels of every padded, resized input it scans
    /// (one per scale of `options`, or of the model), summed. A request's time grows with it
    /// (the mask head's share is bounded by `options.windows`), so servers bound it before
    /// computing.
    pub fn scan_pixels(&self, width: u32, height: u32, options: &ProposalOptions) -> u64 {
        let g = self.runtime.geometry();
        let scales = options.scales.as_ref().unwrap_or(&g.scales);
        scales
            .iter()
            .map(|&s| {
                let (h, w) =
                    trunk_input_size(width as usize, height as usize, s, g.window, g.stride);
                (h as u64).saturating_mul(w as u64)
            })
            .fold(0u64, u64::saturating_add)
    }

    /// The runtime underneath.
    pub fn runtime(&self) -> &ModelRuntime {
        &self.runtime
    }

    /// Concretizes the trunk for every scale of a `width`×`height` image and the mask head for
    /// the batch size of `options`, so the first request runs at full speed.
    pub fn warm_up(
        &self,
        width: u32,
        height: u32,
        options: &ProposalOptions,
    ) -> Result<(), ProposalError> {
        options.validate()?;
        let g = self.runtime.geometry();
        let scales = options.scales.clone().unwrap_or_else(|| g.scales.clone());
        let (w, h) = (width.max(1) as usize, height.max(1) as usize);
        let sizes: Vec<(usize, usize)> = scales
            .iter()
            .map(|&s| trunk_input_size(w, h, s, g.window, g.stride))
            .collect();
        self.runtime.warm_up(&sizes, options.mask_batch)?;
        Ok(())
    }

    /// Segments one image into object hypotheses, best first.
    pub fn propose(
        &self,
        image: &RgbImage,
        options: &ProposalOptions,
    ) -> Result<ProposalSet, ProposalError> {
        options.validate()?;
        let started = Instant::now();
        let (width, height) = image.dimensions();
        if width == 0 || height == 0 {
            return Err(ProposalError::Image("empty image".into()));
        }
        let g = self.runtime.geometry().clone();
        let scales = options.scales.clone().unwrap_or_else(|| g.scales.clone());
        let mut timings = StageTimings::default();

        let t = Instant::now();
        let mean = mean_colour(image);
        let inputs: Vec<ScaledInput> = scales
            .iter()
            .map(|&s| prepare(image, s, g.window, g.stride, mean))
            .collect();
        timings.prepare_ms = ms(t);

        let t = Instant::now();
        let trunk_inputs: Vec<TrunkInput<'_>> = inputs
            .iter()
            .map(|input| TrunkInput {
                chw: &input.chw,
                height: input.height,
                width: input.width,
            })
            .collect();
        let mut outputs: Vec<TrunkOutput> = Vec::with_capacity(inputs.len());
        for (input, (out, took)) in inputs.iter().zip(self.runtime.run_trunks(&trunk_inputs)?) {
            outputs.push(out);
            timings.trunk_ms.push((input.scale, took));
        }
        timings.trunk_wall_ms = ms(t);

        let t = Instant::now();
        let min_logit = if options.min_score > 0.0 {
            logit(options.min_score)
        } else {
            f32::NEG_INFINITY
        };
        let mut all = Vec::new();
        for (scale_ix, out) in outputs.iter().enumerate() {
            timings.windows_scored += out.score.len();
            for (ix, &l) in out.score.iter().enumerate() {
                // NaN logits (a broken model) never pass this comparison.
                if l >= min_logit {
                    all.push(Candidate {
                        logit: l,
                        scale_ix,
                        row: ix / out.sw,
                        col: ix % out.sw,
                    });
                }
            }
        }
        let candidates = top_candidates(all, options.windows);
        timings.select_ms = ms(t);

        let k = g.cells;
        let per = g.channels * k * k;
        let (m, f) = (g.mask_size, g.fine_channels);
        let fine_per = f * m * m;
        let threshold = logit(options.mask_threshold);
        let image_area = f64::from(width) * f64::from(height);
        let weight = options.stability_weight;
        let mut ranked: Vec<Ranked> = Vec::new();
        'chunks: for chunk in candidates.chunks(options.mask_batch) {
            // At weight 0 the window order is final, so work stops once `max` are kept.
            if weight == 0.0 && ranked.len() >= options.max {
                break;
            }
            let t = Instant::now();
            let mut batch = vec![0f32; chunk.len() * per];
            let mut fine = vec![0f32; chunk.len() * fine_per];
            for (n, cand) in chunk.iter().enumerate() {
                let out = &outputs[cand.scale_ix];
                let map = (out.channels, out.fh, out.fw);
                let dst = &mut batch[n * per..(n + 1) * per];
                crop(&out.features, map, cand.row, cand.col, k, dst);
                if f > 0 {
                    // Stride-4 cells: the window starting at feature cell (row, col) starts
                    // at fine cell (4·row, 4·col) and spans M = 4k of them.
                    let map = (f, 4 * out.fh, 4 * out.fw);
                    let dst = &mut fine[n * fine_per..(n + 1) * fine_per];
                    crop(&out.fine, map, 4 * cand.row, 4 * cand.col, m, dst);
                }
            }
            timings.select_ms += ms(t);
            let t = Instant::now();
            let logits = self
                .runtime
                .run_mask(&batch, &fine, chunk.len(), options.mask_batch)?;
            timings.mask_ms += ms(t);
            timings.masks_run += chunk.len();

            let t = Instant::now();
            for (n, cand) in chunk.iter().enumerate() {
                let input = &inputs[cand.scale_ix];
                let mask_logits = &logits[n * m * m..(n + 1) * m * m];
                let Some(local) = paste(
                    mask_logits,
                    m,
                    cand,
                    input,
                    g.window,
                    width,
                    height,
                    threshold,
                ) else {
                    continue;
                };
                if local.area < options.min_area.max(1)
                    || local.area as f64 > options.max_area_frac * image_area
                {
                    continue;
                }
                let stability = mask_stability(mask_logits, threshold, STABILITY_MARGIN);
                let score = ranking_score(sigmoid(cand.logit), stability, weight);
                if weight == 0.0 && !survives(&local, &ranked, options.nms_iou) {
                    continue;
                }
                ranked.push(Ranked {
                    info: window_info(cand, input, g.window),
                    local,
                    cand: *cand,
                    stability,
                    score,
                });
                if weight == 0.0 && ranked.len() >= options.max {
                    timings.paste_nms_ms += ms(t);
                    break 'chunks;
                }
            }
            timings.paste_nms_ms += ms(t);
        }

        let t = Instant::now();
        if weight > 0.0 {
            ranked = nms_in_score_order(ranked, options.nms_iou, options.max);
        }
        let proposals = ranked
            .iter()
            .map(|r| {
                let (local, cand) = (&r.local, &r.cand);
                let [x0, y0, x1, y1] = local.bounds;
                let embedding = options
                    .embed
                    .then(|| embed(local, &outputs[cand.scale_ix], &inputs[cand.scale_ix]));
                Proposal {
                    mask: local.to_mask(width, height),
                    score: r.score,
                    stability: r.stability,
                    bbox: [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64],
                    area: local.area,
                    window: r.info.clone(),
                    embedding,
                }
            })
            .collect();
        timings.paste_nms_ms += ms(t);
        timings.total_ms = ms(started);
        Ok(ProposalSet {
            width,
            height,
            proposals,
            timings,
        })
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Copies the side×side cells starting at (row, col) of a `(channels, h, w)` row-major map
/// into `dst` as [channels, side, side].
fn crop(
    map: &[f32],
    (channels, h, w): (usize, usize, usize),
    row: usize,
    col: usize,
    side: usize,
    dst: &mut [f32],
) {
    debug_assert!(row + side <= h && col + side <= w);
    for c in 0..channels {
        for a in 0..side {
            let src = (c * h + row + a) * w + col;
            let d = (c * side + a) * side;
            dst[d..d + side].copy_from_slice(&map[src..src + side]);
        }
    }
}

/// Mean of the feature cells whose centres fall inside `mask`, L2-normalised. Cell (fy, fx)
/// of a scale covers padded pixels [16fx, 16fx + 16) × [16fy, 16fy + 16); its centre maps to
/// image pixel ((16fx + 8 − pad) / sx, (16fy + 8 − pad) / sy).
fn embed(mask: &LocalMask, out: &TrunkOutput, input: &ScaledInput) -> Vec<f32> {
    let centre = |f: usize, s: f64| ((f * STRIDE + STRIDE / 2) as f64 - input.pad as f64) / s;
    let plane = out.fh * out.fw;
    let mut sum = vec![0f32; out.channels];
    let mut n = 0usize;
    let (mut sx, mut sy, mut count) = (0f64, 0f64, 0f64);
    for fy in 0..out.fh {
        let y = centre(fy, input.sy);
        if y < mask.bounds[1] as f64 || y >= mask.bounds[3] as f64 {
            continue;
        }
        for fx in 0..out.fw {
            let x = centre(fx, input.sx);
            if x < mask.bounds[0] as f64 || x >= mask.bounds[2] as f64 {
                continue;
            }
            let (px, py) = (x as usize, y as usize);
            if mask.bits[(py - mask.y0) * mask.width() + (px - mask.x0)] != 0 {
                for (c, s) in sum.iter_mut().enumerate() {
                    *s += out.features[c * plane + fy * out.fw + fx];
                }
                n += 1;
            }
        }
    }
    if n == 0 {
        // A mask thinner than a cell: the cell nearest its centroid.
        let w = mask.width();
        for (i, &b) in mask.bits.iter().enumerate() {
            if b != 0 {
                sx += (mask.x0 + i % w) as f64 + 0.5;
                sy += (mask.y0 + i / w) as f64 + 0.5;
                count += 1.0;
            }
        }
        let to_cell = |v: f64, s: f64, len: usize| {
            let f = ((v / count.max(1.0)) * s + input.pad as f64) / STRIDE as f64;
            (f.max(0.0) as usize).min(len - 1)
        };
        let (fx, fy) = (to_cell(sx, input.sx, out.fw), to_cell(sy, input.sy, out.fh));
        for (c, s) in sum.iter_mut().enumerate() {
            *s = out.features[c * plane + fy * out.fw + fx];
        }
    }
    let norm = sum.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        sum.iter_mut().for_each(|v| *v /= norm);
    }
    sum
}

/// The window's footprint in original image coordinates.
fn window_info(cand: &Candidate, input: &ScaledInput, window: usize) -> WindowInfo {
    let x = (cand.col * STRIDE) as f64 - input.pad as f64;
    let y = (cand.row * STRIDE) as f64 - input.pad as f64;
    WindowInfo {
        scale: input.scale,
        row: cand.row,
        col: cand.col,
        rect: [
            x / input.sx,
            y / input.sy,
            window as f64 / input.sx,
            window as f64 / input.sy,
        ],
    }
}

/// Upsamples one window's M×M logits bilinearly onto the original image pixels the window
/// covers and thresholds them; `None` when the window misses the image or the mask is empty.
#[allow(clippy::too_many_arguments)]
fn paste(
    logits: &[f32],
    m: usize,
    cand: &Candidate,
    input: &ScaledInput,
    window: usize,
    width: u32,
    height: u32,
    threshold: f32,
) -> Option<LocalMask> {
    // Window origin in scaled-image coordinates (the padding removed).
    let ox = (cand.col * STRIDE) as f64 - input.pad as f64;
    let oy = (cand.row * STRIDE) as f64 - input.pad as f64;
    let (w, h) = (width as f64, height as f64);
    let x0 = (ox / input.sx).floor().clamp(0.0, w) as usize;
    let y0 = (oy / input.sy).floor().clamp(0.0, h) as usize;
    let x1 = ((ox + window as f64) / input.sx).ceil().clamp(0.0, w) as usize;
    let y1 = ((oy + window as f64) / input.sy).ceil().clamp(0.0, h) as usize;
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    // The centre of original pixel x sits at (x + 0.5)·sx in scaled-image edge coordinates
    // (the resize uses half-pixel centres); mask cell u covers [ox + u·window/M, ox +
    // (u + 1)·window/M) there, so pixel x samples the mask at ((x + 0.5)·sx − ox)·M/window − 0.5
    // in cell-centre coordinates.
    let cell = m as f64 / window as f64;
    let taps = |from: usize, to: usize, s: f64, o: f64| -> Vec<(usize, usize, f32)> {
        (from..to)
            .map(|x| {
                let u = (((x as f64 + 0.5) * s - o) * cell - 0.5).clamp(0.0, (m - 1) as f64);
                let u0 = u.floor() as usize;
                (u0, (u0 + 1).min(m - 1), (u - u0 as f64) as f32)
            })
            .collect()
    };
    let xs = taps(x0, x1, input.sx, ox);
    let ys = taps(y0, y1, input.sy, oy);
    let lw = x1 - x0;
    let mut bits = vec![0u8; lw * (y1 - y0)];
    let mut area = 0u64;
    let (mut bx0, mut by0, mut bx1, mut by1) = (usize::MAX, usize::MAX, 0, 0);
    // Logits interpolated along x for the two mask rows a pixel row needs: computing them
    // per pixel row keeps the inner loop at two taps.
    let mut row_a = vec![0f32; lw];
    let mut row_b = vec![0f32; lw];
    let interp_row = |v: usize, dst: &mut [f32]| {
        let r = &logits[v * m..(v + 1) * m];
        for (d, &(u0, u1, wu)) in dst.iter_mut().zip(&xs) {
            *d = r[u0] + (r[u1] - r[u0]) * wu;
        }
    };
    let mut cached = (usize::MAX, usize::MAX);
    for (ly, &(v0, v1, wv)) in ys.iter().enumerate() {
        if cached != (v0, v1) {
            interp_row(v0, &mut row_a);
            interp_row(v1, &mut row_b);
            cached = (v0, v1);
        }
        let out = &mut bits[ly * lw..(ly + 1) * lw];
        let mut any = false;
        for (lx, o) in out.iter_mut().enumerate() {
            let l = row_a[lx] + (row_b[lx] - row_a[lx]) * wv;
            if l > threshold {
                *o = 1;
                area += 1;
                any = true;
                bx0 = bx0.min(lx);
                bx1 = bx1.max(lx + 1);
            }
        }
        if any {
            by0 = by0.min(ly);
            by1 = ly + 1;
        }
    }
    if area == 0 {
        return None;
    }
    Some(LocalMask {
        x0,
        y0,
        x1,
        y1,
        bits,
        area,
        bounds: [x0 + bx0, y0 + by0, x0 + bx1, y0 + by1],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn local(
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        f: impl Fn(usize, usize) -> bool,
    ) -> LocalMask {
        let mut bits = vec![0u8; w * h];
        let mut area = 0;
        let (mut bx0, mut by0, mut bx1, mut by1) = (usize::MAX, usize::MAX, 0, 0);
        for y in 0..h {
            for x in 0..w {
                if f(x0 + x, y0 + y) {
                    bits[y * w + x] = 1;
                    area += 1;
                    bx0 = bx0.min(x0 + x);
                    by0 = by0.min(y0 + y);
                    bx1 = bx1.max(x0 + x + 1);
                    by1 = by1.max(y0 + y + 1);
                }
            }
        }
        LocalMask {
            x0,
            y0,
            x1: x0 + w,
            y1: y0 + h,
            bits,
            area,
            bounds: [bx0, by0, bx1, by1],
        }
    }

    #[test]
    fn local_iou_matches_the_full_mask_iou() {
        let a = local(2, 3, 20, 15, |x, y| (x + y) % 3 != 0 && x < 18);
        let b = local(10, 0, 25, 20, |x, y| x * y % 5 != 1);
        let (fa, fb) = (a.to_mask(40, 30), b.to_mask(40, 30));
        assert_eq!(fa.area(), a.area);
        assert!((a.iou(&b) - fa.iou(&fb)).abs() < 1e-12);
        assert!((a.iou(&a) - 1.0).abs() < 1e-12);
        let far = local(30, 25, 5, 5, |_, _| true);
        assert_eq!(a.intersection(&far), 0);
        assert_eq!(fa.bbox().unwrap(), {
            let [x0, y0, x1, y1] = a.bounds;
            [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64]
        });
    }

    #[test]
    fn top_candidates_keeps_the_best_in_order() {
        let all: Vec<Candidate> = [0.5f32, -1.0, 3.0, 2.0, 0.0]
            .iter()
            .enumerate()
            .map(|(i, &l)| Candidate {
                logit: l,
                scale_ix: 0,
                row: i,
                col: 0,
            })
            .collect();
        let top = top_candidates(all.clone(), 3);
        assert_eq!(
            top.iter().map(|c| c.logit).collect::<Vec<_>>(),
            vec![3.0, 2.0, 0.5]
        );
        assert_eq!(top_candidates(all.clone(), 10).len(), 5);
        assert!(top_candidates(all, 0).is_empty());
    }

    #[test]
    fn prepare_pads_with_the_mean_and_keeps_scale_one_exact() {
        let img = RgbImage::from_fn(40, 24, |x, y| {
            image::Rgb([(x * 6) as u8, (y * 10) as u8, 7])
        });
        let mean = mean_colour(&img);
        let p = prepare(&img, 1.0, 32, 16, mean);
        assert_eq!((p.pad, p.width % 16, p.height % 16), (16, 0, 0));
        assert!(p.width >= 40 + 32 && p.height >= 24 + 32);
        let plane = p.width * p.height;
        // Scale 1 reproduces the pixels exactly.
        for (x, y) in [(0usize, 0usize), (39, 23), (17, 5)] {
            let px = img.get_pixel(x as u32, y as u32).0;
            for (c, &value) in px.iter().enumerate() {
                let v = p.chw[c * plane + (y + 16) * p.width + x + 16];
                assert!((v - f32::from(value) / 255.0).abs() < 1e-6);
            }
        }
        // Padding is the mean colour.
        assert!((p.chw[0] - mean[0]).abs() < 1e-6);
        assert!((p.chw[2 * plane + plane - 1] - mean[2]).abs() < 1e-6);
        // Half scale of a constant image is that constant.
        let flat = RgbImage::from_pixel(50, 30, image::Rgb([200, 100, 50]));
        let h = prepare(&flat, 0.5, 32, 16, [0.0; 3]);
        let v = h.chw[(16 + 5) * h.width + 16 + 7];
        assert!((v - 200.0 / 255.0).abs() < 1e-6);
        assert_eq!((h.sx, h.sy), (25.0 / 50.0, 15.0 / 30.0));
    }

    #[test]
    fn paste_maps_mask_cells_back_to_image_pixels() {
        // Window 32 at scale 1 with pad 16: window (row 1, col 2) covers image x ∈ [16, 48),
        // y ∈ [0, 32). A 4×4 mask whose left half is on gives x ∈ [16, 32).
        let img = RgbImage::new(64, 40);
        let input = prepare(&img, 1.0, 32, 16, [0.0; 3]);
        let m = 4;
        let logits: Vec<f32> = (0..m * m)
            .map(|i| if i % m < 2 { 5.0 } else { -5.0 })
            .collect();
        let cand = Candidate {
            logit: 1.0,
            scale_ix: 0,
            row: 1,
            col: 2,
        };
        let mask = paste(&logits, m, &cand, &input, 32, 64, 40, 0.0).unwrap();
        assert_eq!(mask.bounds, [16, 0, 32, 32]);
        assert_eq!(mask.area, 16 * 32);
        assert!(mask.get(16, 0) && mask.get(31, 31) && !mask.get(32, 10));
        let info = window_info(&cand, &input, 32);
        assert_eq!(info.rect, [16.0, 0.0, 32.0, 32.0]);
        // Window (0, 0) covers image x, y ∈ [−16, 16): its "on" cells fall in the padding,
        // left of the image, so nothing is pasted.
        let off = Candidate {
            logit: 1.0,
            scale_ix: 0,
            row: 0,
            col: 0,
        };
        let left_on: Vec<f32> = (0..m * m)
            .map(|i| if i % m < 2 { 5.0 } else { -5.0 })
            .collect();
        assert!(paste(&left_on, m, &off, &input, 32, 64, 40, 0.0).is_none());
    }

    fn ranked(local: LocalMask, score: f32) -> Ranked {
        Ranked {
            local,
            cand: Candidate {
                logit: 0.0,
                scale_ix: 0,
                row: 0,
                col: 0,
            },
            info: WindowInfo {
                scale: 1.0,
                row: 0,
                col: 0,
                rect: [0.0; 4],
            },
            stability: 1.0,
            score,
        }
    }

    #[test]
    fn nms_drops_overlapping_masks_only() {
        let a = local(0, 0, 20, 20, |_, _| true);
        let b = local(2, 0, 20, 20, |_, _| true);
        let c = local(30, 30, 10, 10, |_, _| true);
        let kept_a = [ranked(a.clone(), 1.0)];
        assert!(!survives(&b, &kept_a, 0.5));
        assert!(survives(&b, &kept_a, 0.9));
        assert!(survives(&c, &[ranked(a, 1.0), ranked(b, 0.5)], 0.0));
    }

    #[test]
    fn stability_is_the_share_of_the_mask_that_survives_the_margin() {
        // Crisp: every "on" cell is far above the threshold, every "off" cell far below.
        let crisp = [4.0, 4.0, -4.0, -4.0];
        assert_eq!(mask_stability(&crisp, 0.0, 1.0), 1.0);
        // Diffuse: of the 4 cells above −1, only 1 is above +1.
        let diffuse = [2.0, 0.5, -0.5, -0.9];
        assert_eq!(mask_stability(&diffuse, 0.0, 1.0), 0.25);
        // Nothing near the threshold at all: no mask, stability 0 (not NaN).
        assert_eq!(mask_stability(&[-5.0; 4], 0.0, 1.0), 0.0);
        // The threshold shifts the test.
        assert_eq!(mask_stability(&diffuse, 0.5, 1.0), 0.5);
    }

    #[test]
    fn the_weight_lets_a_crisp_mask_outrank_a_slightly_higher_window() {
        assert_eq!(ranking_score(0.9, 0.25, 0.0), 0.9);
        assert!((ranking_score(0.9, 0.25, 0.5) - 0.45).abs() < 1e-6);
        assert!((ranking_score(0.9, 0.25, 1.0) - 0.225).abs() < 1e-6);
        assert!(ranking_score(0.8, 1.0, 0.5) > ranking_score(0.9, 0.25, 0.5));
        // NMS runs in the combined order: the crisp mask (lower window score, higher
        // combined score) suppresses its diffuse duplicate, and a disjoint mask survives.
        let diffuse = ranked(
            local(0, 0, 20, 20, |_, _| true),
            ranking_score(0.9, 0.25, 0.5),
        );
        let crisp = ranked(
            local(1, 0, 20, 20, |_, _| true),
            ranking_score(0.8, 1.0, 0.5),
        );
        let other = ranked(local(40, 40, 8, 8, |_, _| true), 0.1);
        let kept = nms_in_score_order(vec![diffuse, other, crisp], 0.5, 10);
        let xs: Vec<usize> = kept.iter().map(|r| r.local.x0).collect();
        assert_eq!(xs, vec![1, 40]);
        // `max` caps the kept list.
        let one = nms_in_score_order(
            vec![
                ranked(local(0, 0, 8, 8, |_, _| true), 0.2),
                ranked(local(40, 40, 8, 8, |_, _| true), 0.3),
            ],
            0.5,
            1,
        );
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].local.x0, 40);
    }

    #[test]
    fn options_are_validated() {
        let ok = ProposalOptions::default();
        assert!(ok.validate().is_ok());
        for bad in [
            ProposalOptions {
                min_score: 1.5,
                ..ok.clone()
            },
            ProposalOptions {
                nms_iou: -0.1,
                ..ok.clone()
            },
            ProposalOptions {
                mask_threshold: 1.0,
                ..ok.clone()
            },
            ProposalOptions {
                max_area_frac: 0.0,
                ..ok.clone()
            },
            ProposalOptions {
                mask_batch: 0,
                ..ok.clone()
            },
            ProposalOptions {
                scales: Some(vec![]),
                ..ok.clone()
            },
            ProposalOptions {
                scales: Some(vec![f64::NAN]),
                ..ok.clone()
            },
            ProposalOptions {
                stability_weight: -0.5,
                ..ok.clone()
            },
            ProposalOptions {
                stability_weight: f64::NAN,
                ..ok.clone()
            },
            ProposalOptions {
                stability_weight: MAX_STABILITY_WEIGHT + 1.0,
                ..ok.clone()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
