//! Network configuration: every size of the DeepMask-style network is a value here, with the
//! two documented presets (`fast`, the default sized for 2 CPU cores, and `paper`, the
//! reference geometry of Pathak et al. 2018 / DeepMask). This struct is what `config.json` in a
//! model directory holds, so the runtime can rebuild the geometry (window, stride, scales,
//! mask size, object canonical size, normalisation) without knowing how it was trained.
//!
//! | preset  | window | k | trunk (stem, stages `channels×blocks`)                 | C   | score head      | mask head | M  | scales                  | object size | params |
//! |---------|--------|---|--------------------------------------------------------|-----|-----------------|-----------|----|-------------------------|-------------|--------|
//! | `fast`  | 96     | 6 | 3×3/2 conv 24, 32×1 /2, 48×1 /2, 96×2 /2 (no max-pool) | 64  | 6×6 conv 128 → 1 | FC 256 → 24², refined (F 8, hidden 16) | 24 | 2^(0.25·i − 0.75), i=0..6 | 64 px       | ~1.4 M |
//! | `paper` | 192    | 12| ResNet-18 to stride 16: 7×7/2 conv 64 + max-pool, 64×2, 128×2 /2, 256×2 /2 | 128 | 12×12 conv 512 → 1×1 1024 → 1 | FC 512 → 56² | 56 | 2^(0.25·i − 1.25), i=0..6 | 128 px | ~14 M |
//!
//! (`k` = window / 16 feature cells; parameter counts are printed by `commonfate train`.)
//!
//! `fast` refines its masks with stride-4 features (`refine_channels` 8) and trains on crops
//! without context; `paper` keeps DeepMask's plain FC head (`train --refine F` turns the
//! refinement on for it, M becomes 4k = 48; `--refine 0` turns it off). The `tiny` test preset
//! refines too, so every export, runtime and serving test runs the refining graphs.

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// Total stride of the trunk: fixed by the model contract (score[i,j] is the window whose
/// top-left feature cell is (i,j), i.e. image pixels `[16j, 16j + window)`).
pub const STRIDE: usize = 16;

/// Bounds of a valid [`NetConfig`]: far above every preset, far below what would exhaust a
/// server's memory while loading (a model is also refused when [`NetConfig::serving_bytes`]
/// at [`REFERENCE_FRAME`] exceeds [`MAX_SERVING_BYTES`]).
pub mod limits {
    /// Largest window side in pixels.
    pub const MAX_WINDOW: usize = 512;
    /// Most scales.
    pub const MAX_SCALES: usize = 16;
    /// Smallest scale.
    pub const MIN_SCALE: f64 = 1.0 / 16.0;
    /// Largest scale.
    pub const MAX_SCALE: f64 = 4.0;
    /// Most residual stages, and blocks per stage.
    pub const MAX_STAGES: usize = 8;
    /// Most blocks per stage.
    pub const MAX_BLOCKS: usize = 16;
    /// Widest layer (channels of any conv, hidden width of any head).
    pub const MAX_WIDTH: usize = 4096;
    /// Largest stem kernel.
    pub const MAX_STEM_KERNEL: usize = 15;
    /// Largest mask side.
    pub const MAX_MASK_SIZE: usize = 256;
    /// The frame a served model must fit in memory for: 640×480.
    pub const REFERENCE_FRAME: (usize, usize) = (640, 480);
    /// Most estimated bytes of one request on [`REFERENCE_FRAME`] (4 GiB).
    pub const MAX_SERVING_BYTES: u64 = 4 << 30;
}
pub use limits::{MAX_SERVING_BYTES, REFERENCE_FRAME};

/// One residual stage of the trunk: `blocks` basic blocks of `channels`, the first with
/// `stride` (1 or 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageConfig {
    /// Output channels of every block in the stage.
    pub channels: usize,
    /// Number of basic residual blocks (two 3×3 convs each).
    pub blocks: usize,
    /// Stride of the first block (1 or 2).
    pub stride: usize,
}

/// The network and its geometry (the `config.json` of a model directory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Preset name this config started from (informational).
    pub preset: String,
    /// Input window side in pixels (a multiple of 16); the score and mask heads see one window.
    pub window: usize,
    /// Total trunk stride; always [`STRIDE`].
    pub stride: usize,
    /// Channels of the stem convolution.
    pub stem_channels: usize,
    /// Kernel size of the stem convolution (odd; padding keeps "same" geometry).
    pub stem_kernel: usize,
    /// Stride of the stem convolution.
    pub stem_stride: usize,
    /// Whether a 3×3/2 max-pool follows the stem (ResNet style).
    pub stem_pool: bool,
    /// Residual stages after the stem.
    pub stages: Vec<StageConfig>,
    /// Channels C after the shared 1×1 reduction (the `features` output of `trunk.onnx`).
    pub feature_channels: usize,
    /// Score head widths: the first is the k×k "valid" conv over the window (≡ an FC over it),
    /// the rest are 1×1 convs; a final 1×1 conv gives the logit.
    pub score_hidden: Vec<usize>,
    /// Width of the mask head's hidden FC (a low-rank linear layer, as in DeepMask).
    pub mask_hidden: usize,
    /// Side M of the mask output (M×M logits covering the whole window).
    pub mask_size: usize,
    /// Image scales at which the proposal engine scans (relative to the original image).
    pub scales: Vec<f64>,
    /// Canonical object size in window pixels: a positive window shows its object with
    /// max(bbox width, height) ≈ this (times the scale jitter).
    pub object_size: f64,
    /// Per-channel mean subtracted from RGB in [0,1] (inside the ONNX graph).
    pub mean: [f32; 3],
    /// Per-channel standard deviation dividing RGB in [0,1] (inside the ONNX graph).
    pub std: [f32; 3],
    /// Training crops carry this many extra feature cells (16 px) of image context on every
    /// side, so the trunk sees the same surroundings it sees when run over a whole image.
    pub context: usize,
    /// Channels of the stride-4 `fine` features the mask head refines its masks with
    /// (0 = no refinement: the mask is the FC's output alone, as in DeepMask). When
    /// positive, the trunk also outputs `fine` [1,F,H/4,W/4] (a 1×1 conv + relu on the last
    /// stride-4 activation), `mask_size` must be 4·k, and the mask head adds to the FC's
    /// M×M logits a correction from two 3×3 convs over [those logits, the window's fine
    /// features].
    #[serde(default)]
    pub refine_channels: usize,
    /// Width of the refinement's hidden 3×3 conv (used when `refine_channels` > 0).
    #[serde(default)]
    pub refine_hidden: usize,
}

impl NetConfig {
    /// The fast default, sized for a 2-core CPU (see the module table).
    pub fn fast() -> Self {
        Self {
            preset: "fast".into(),
            window: 96,
            stride: STRIDE,
            stem_channels: 24,
            stem_kernel: 3,
            stem_stride: 2,
            stem_pool: false,
            stages: vec![
                StageConfig {
                    channels: 32,
                    blocks: 1,
                    stride: 2,
                },
                StageConfig {
                    channels: 48,
                    blocks: 1,
                    stride: 2,
                },
                StageConfig {
                    channels: 96,
                    blocks: 2,
                    stride: 2,
                },
            ],
            feature_channels: 64,
            score_hidden: vec![128],
            mask_hidden: 256,
            // 24×24 = 4k logits (one per 4 px), the FC's coarse mask sharpened by the
            // refinement over stride-4 features, upsampled bilinearly to the window.
            mask_size: 24,
            // Chosen on the validation split: one step higher (0.71–2.0) scored AP@0.5 0.49
            // against 0.45 on the 200 test images but 0.17 against 0.38 on validation, whose
            // speckled granite backgrounds turn into object-sized false positives at 2×.
            scales: (0..7).map(|i| 2f64.powf(0.25 * i as f64 - 0.75)).collect(),
            object_size: 64.0,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            // No context: crops are the window itself, 1.8× faster to train than with one
            // cell (0.24 against 0.43 s per step of 32) for a small border mismatch with
            // the whole-image trunk at inference.
            context: 0,
            refine_channels: 8,
            refine_hidden: 16,
        }
    }

    /// The reference geometry of the paper (ResNet-18 trunk to stride 16, 192 windows,
    /// 7 scales 2^(0.25·i − 1.25), C = 128, mask FC 512, score FC 512 → 1024).
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            window: 192,
            stride: STRIDE,
            stem_channels: 64,
            stem_kernel: 7,
            stem_stride: 2,
            stem_pool: true,
            stages: vec![
                StageConfig {
                    channels: 64,
                    blocks: 2,
                    stride: 1,
                },
                StageConfig {
                    channels: 128,
                    blocks: 2,
                    stride: 2,
                },
                StageConfig {
                    channels: 256,
                    blocks: 2,
                    stride: 2,
                },
            ],
            feature_channels: 128,
            score_hidden: vec![512, 1024],
            mask_hidden: 512,
            mask_size: 56,
            scales: (0..7).map(|i| 2f64.powf(0.25 * i as f64 - 1.25)).collect(),
            object_size: 128.0,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            context: 1,
            refine_channels: 0,
            refine_hidden: 0,
        }
    }

    /// A tiny network for tests (window 32, k = 2, a few channels, 8×8 masks).
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            window: 32,
            stride: STRIDE,
            stem_channels: 4,
            stem_kernel: 3,
            stem_stride: 2,
            stem_pool: true,
            stages: vec![
                StageConfig {
                    channels: 6,
                    blocks: 1,
                    stride: 2,
                },
                StageConfig {
                    channels: 8,
                    blocks: 1,
                    stride: 2,
                },
            ],
            feature_channels: 8,
            score_hidden: vec![12, 6],
            mask_hidden: 16,
            mask_size: 8,
            scales: vec![1.0],
            object_size: 20.0,
            mean: [0.5, 0.5, 0.5],
            std: [0.25, 0.25, 0.25],
            context: 1,
            refine_channels: 4,
            refine_hidden: 4,
        }
    }

    /// A preset by name: `fast`, `paper` or `tiny`.
    pub fn preset(name: &str) -> Result<Self, ModelError> {
        match name {
            "fast" => Ok(Self::fast()),
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => Err(ModelError::Config(format!(
                "unknown preset {other:?} (expected fast, paper or tiny)"
            ))),
        }
    }

    /// Feature cells per window side: k = window / 16.
    pub fn cells(&self) -> usize {
        self.window / self.stride
    }

    /// Side in pixels of a training crop (window plus context on both sides).
    pub fn crop(&self) -> usize {
        self.window + 2 * self.context * self.stride
    }

    /// Where the refinement's `fine` features come from: `(n, channels)`, the activation after
    /// the stem (and pool) and the first `n` residual blocks, the last one at total stride 4;
    /// `None` when no activation has stride 4.
    pub fn fine_tap(&self) -> Option<(usize, usize)> {
        let mut stride = self.stem_stride * if self.stem_pool { 2 } else { 1 };
        let mut tap = (stride == 4).then_some((0, self.stem_channels));
        let mut n = 0;
        for stage in &self.stages {
            for b in 0..stage.blocks {
                if b == 0 {
                    stride *= stage.stride;
                }
                n += 1;
                if stride == 4 {
                    tap = Some((n, stage.channels));
                }
            }
        }
        tap
    }

    /// Checks the invariants the network and the model contract rely on.
    pub fn validate(&self) -> Result<(), ModelError> {
        self.validate_shape()?;
        let (w, h) = REFERENCE_FRAME;
        let bytes = self.serving_bytes(w, h);
        if bytes > MAX_SERVING_BYTES {
            return Err(ModelError::Config(format!(
                "serving a {w}×{h} frame would take ~{:.1} GiB (estimated: the trunk's \
                 activations and im2col buffers at every scale), over the limit of {} GiB",
                bytes as f64 / f64::from(1u32 << 30),
                MAX_SERVING_BYTES >> 30
            )));
        }
        Ok(())
    }

    /// An upper estimate of the memory one request on a `width`×`height` image takes: at
    /// every scale (they may run at once), the largest conv's input, im2col buffer and output
    /// in f32, plus the parameters. Coarse (tract's own buffers are not modelled) but
    /// monotone in every size, which is what a bound before loading needs.
    pub fn serving_bytes(&self, width: usize, height: usize) -> u64 {
        let pad = self.window / 2;
        let mut total: u64 = 0;
        for &s in &self.scales {
            let sw = ((width as f64 * s).round() as u64).max(1) + 2 * pad as u64;
            let sh = ((height as f64 * s).round() as u64).max(1) + 2 * pad as u64;
            let pixels = sw.saturating_mul(sh);
            let k = self.stem_kernel as u64;
            let mut stride = self.stem_stride.max(1) as u64;
            let mut px = pixels / (stride * stride);
            let mut ch = self.stem_channels as u64;
            // Stem: 3-channel input, k²·3 im2col, output.
            let mut peak = pixels * 3 + px * (k * k * 3 + ch);
            if self.stem_pool {
                stride *= 2;
                px = pixels / (stride * stride);
            }
            for st in &self.stages {
                let out_stride = stride * st.stride.max(1) as u64;
                let out_px = pixels / (out_stride * out_stride);
                let c = st.channels as u64;
                peak = peak.max(px * ch + out_px * (9 * ch.max(c) + c));
                stride = out_stride;
                px = out_px;
                ch = c;
            }
            let f = self.feature_channels as u64;
            let cells = (self.window / STRIDE) as u64;
            let hidden = self.score_hidden.first().copied().unwrap_or(0) as u64;
            // The score head's k×k valid conv over the feature map.
            peak = peak.max(px * (ch + f + cells * cells * f + hidden));
            total = total.saturating_add(peak.saturating_mul(4));
        }
        total.saturating_add(self.parameter_estimate().saturating_mul(4))
    }

    /// Parameters of the convolutions and fully connected layers (biases and norms left out).
    fn parameter_estimate(&self) -> u64 {
        let k = self.stem_kernel as u64;
        let mut n = k * k * 3 * self.stem_channels as u64;
        let mut ch = self.stem_channels as u64;
        for st in &self.stages {
            let c = st.channels as u64;
            n += st.blocks as u64 * 9 * (ch * c + c * c) + ch * c;
            ch = c;
        }
        let f = self.feature_channels as u64;
        let cells = (self.window / STRIDE) as u64;
        n += ch * f;
        let mut prev = cells * cells * f;
        for &hdn in &self.score_hidden {
            n += prev * hdn as u64;
            prev = hdn as u64;
        }
        let m = self.mask_size as u64;
        n + cells * cells * f * self.mask_hidden as u64 + self.mask_hidden as u64 * m * m
    }

    /// The structural checks of [`NetConfig::validate`] (geometry and [`limits`]).
    fn validate_shape(&self) -> Result<(), ModelError> {
        use limits::*;
        let bad = |m: String| Err(ModelError::Config(m));
        if self.window > MAX_WINDOW {
            return bad(format!("window {} is over {MAX_WINDOW}", self.window));
        }
        if self.scales.len() > MAX_SCALES
            || self
                .scales
                .iter()
                .any(|s| !(MIN_SCALE..=MAX_SCALE).contains(s))
        {
            return bad(format!(
                "scales must be at most {MAX_SCALES}, each in [{MIN_SCALE}, {MAX_SCALE}]; got {:?}",
                self.scales
            ));
        }
        if self.stages.len() > MAX_STAGES || self.stages.iter().any(|s| s.blocks > MAX_BLOCKS) {
            return bad(format!(
                "at most {MAX_STAGES} stages of at most {MAX_BLOCKS} blocks"
            ));
        }
        let widths = [
            self.stem_channels,
            self.feature_channels,
            self.mask_hidden,
            self.refine_channels,
            self.refine_hidden,
        ];
        if widths
            .iter()
            .chain(self.stages.iter().map(|s| &s.channels))
            .chain(self.score_hidden.iter())
            .any(|&c| c > MAX_WIDTH)
            || self.score_hidden.len() > MAX_STAGES
        {
            return bad(format!(
                "every width (channels, hidden sizes) must be at most {MAX_WIDTH}, with at most \
                 {MAX_STAGES} score layers"
            ));
        }
        if self.stem_kernel > MAX_STEM_KERNEL {
            return bad(format!("stem_kernel over {MAX_STEM_KERNEL}"));
        }
        if self.mask_size > MAX_MASK_SIZE {
            return bad(format!("mask_size over {MAX_MASK_SIZE}"));
        }
        if self.context > 16 {
            return bad("context over 16 cells".into());
        }
        if self.stride != STRIDE {
            return bad(format!("stride must be {STRIDE}, got {}", self.stride));
        }
        if self.window == 0 || !self.window.is_multiple_of(STRIDE) {
            return bad(format!(
                "window {} is not a positive multiple of 16",
                self.window
            ));
        }
        let pool = if self.stem_pool { 2 } else { 1 };
        let total: usize =
            self.stem_stride * pool * self.stages.iter().map(|s| s.stride).product::<usize>();
        if total != STRIDE {
            return bad(format!("trunk strides multiply to {total}, not 16"));
        }
        if self.stem_kernel.is_multiple_of(2) || self.stem_kernel == 0 {
            return bad("stem_kernel must be odd".into());
        }
        if self
            .stages
            .iter()
            .any(|s| s.blocks == 0 || s.channels == 0 || !(1..=2).contains(&s.stride))
        {
            return bad("every stage needs blocks ≥ 1, channels ≥ 1 and stride 1 or 2".into());
        }
        if self.stem_channels == 0
            || self.feature_channels == 0
            || self.mask_hidden == 0
            || self.mask_size == 0
            || self.score_hidden.is_empty()
            || self.score_hidden.contains(&0)
        {
            return bad("channel and hidden sizes must be positive, score_hidden non-empty".into());
        }
        if self.scales.is_empty() || self.scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return bad("scales must be non-empty and positive".into());
        }
        if !(self.object_size.is_finite() && self.object_size > 0.0) {
            return bad("object_size must be positive".into());
        }
        if self.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return bad("std must be positive".into());
        }
        if self.refine_channels > 0 {
            if self.fine_tap().is_none() {
                return bad("mask refinement needs a trunk activation at stride 4".into());
            }
            if self.mask_size != 4 * self.cells() {
                return bad(format!(
                    "with mask refinement mask_size must be 4·k = {}, got {}",
                    4 * self.cells(),
                    self.mask_size
                ));
            }
            if self.refine_hidden == 0 {
                return bad("refine_hidden must be positive with refinement".into());
            }
        }
        Ok(())
    }
}

impl Default for NetConfig {
    fn default() -> Self {
        Self::fast()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid() {
        for name in ["fast", "paper", "tiny"] {
            let c = NetConfig::preset(name).unwrap();
            c.validate().unwrap();
            assert_eq!(c.preset, name);
        }
        assert!(NetConfig::preset("huge").is_err());
    }

    #[test]
    fn absurd_geometry_is_refused_before_any_allocation() {
        // The presets are far inside the bounds.
        for name in ["fast", "paper", "tiny"] {
            let b = NetConfig::preset(name).unwrap().serving_bytes(640, 480);
            assert!(b < MAX_SERVING_BYTES / 4, "{name}: {b} bytes");
        }
        let fast = NetConfig::fast();
        type Tweak = fn(&mut NetConfig);
        let cases: Vec<(&str, Tweak)> = vec![
            ("huge scale", (|c: &mut NetConfig| c.scales = vec![1000.0])),
            ("tiny scale", (|c: &mut NetConfig| c.scales = vec![0.001])),
            (
                "many scales",
                (|c: &mut NetConfig| c.scales = vec![1.0; 17]),
            ),
            ("window", (|c: &mut NetConfig| c.window = 4096)),
            (
                "channels",
                (|c: &mut NetConfig| c.stages[0].channels = 100_000),
            ),
            ("blocks", (|c: &mut NetConfig| c.stages[2].blocks = 1000)),
            ("mask", (|c: &mut NetConfig| c.mask_size = 4096)),
            ("hidden", (|c: &mut NetConfig| c.mask_hidden = 1 << 20)),
            // Inside every single bound, but ~tens of GiB to serve one frame.
            (
                "memory",
                (|c: &mut NetConfig| {
                    c.window = 512;
                    c.scales = vec![4.0; 16];
                    c.stem_channels = 1024;
                    c.mask_size = 4 * 32;
                }),
            ),
        ];
        for (what, tweak) in cases {
            let mut c = fast.clone();
            tweak(&mut c);
            let e = c.validate().expect_err(what).to_string();
            assert_eq!(what == "memory", e.contains("GiB"), "{what}: {e}");
        }
    }

    #[test]
    fn paper_geometry_matches_the_paper() {
        let c = NetConfig::paper();
        assert_eq!(c.window, 192);
        assert_eq!(c.cells(), 12);
        assert_eq!(c.scales.len(), 7);
        assert!((c.scales[0] - 2f64.powf(-1.25)).abs() < 1e-12);
        assert!((c.scales[6] - 2f64.powf(0.25)).abs() < 1e-12);
    }

    #[test]
    fn invalid_strides_are_rejected() {
        let mut c = NetConfig::tiny();
        c.stages[0].stride = 1;
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny();
        c.window = 40;
        assert!(c.validate().is_err());
    }

    #[test]
    fn fine_tap_is_the_last_stride_4_activation() {
        // fast: stem /2, first stage /2 → its block; paper: stem /2 + pool → stage 1's 2 blocks;
        // tiny: stem /2 + pool, then /2 at once → the pool output.
        assert_eq!(NetConfig::fast().fine_tap(), Some((1, 32)));
        assert_eq!(NetConfig::paper().fine_tap(), Some((2, 64)));
        assert_eq!(NetConfig::tiny().fine_tap(), Some((0, 4)));
        let mut c = NetConfig::tiny();
        c.mask_size = 10;
        assert!(c.validate().is_err(), "refinement needs M = 4k");
        c.refine_channels = 0;
        c.validate().unwrap();
    }

    #[test]
    fn configs_without_refinement_fields_still_load() {
        let mut v = serde_json::to_value(NetConfig::fast()).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("refine_channels");
        o.remove("refine_hidden");
        let back: NetConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.refine_channels, 0);
    }

    #[test]
    fn config_round_trips_through_json() {
        let c = NetConfig::paper();
        let s = serde_json::to_string(&c).unwrap();
        let back: NetConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
    }
}
