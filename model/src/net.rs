//! The burn network: a residual trunk to stride 16, a shared 1×1 reduction to C channels,
//! a score head (a k×k "valid" conv ≡ an FC over the window, 1×1 convs, one logit) and a mask
//! head (FC from the k×k×C window → hidden → M² logits, optionally refined by two 3×3 convs
//! over those logits and the window's stride-4 `fine` features, see
//! [`NetConfig::refine_channels`]). It computes exactly the graphs of the model contract
//! (`trunk.onnx`: image → features, score[, fine]; `mask.onnx`: window[, fine] → mask), so the
//! exporter in [`crate::export`] mirrors it layer by layer and the parity test compares them.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::NetConfig;
use crate::error::ModelError;

/// A bias-free convolution followed by batch normalisation (folded into one conv at export).
#[derive(Module, Debug)]
pub struct ConvBn {
    /// The convolution (no bias).
    pub conv: Conv2d,
    /// Its batch normalisation.
    pub bn: BatchNorm,
}

impl ConvBn {
    fn new(cin: usize, cout: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        let pad = kernel / 2;
        let conv = Conv2dConfig::new([cin, cout], [kernel, kernel])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .with_bias(false)
            .init(device);
        Self {
            conv,
            bn: BatchNormConfig::new(cout).init(device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.bn.forward(self.conv.forward(x))
    }
}

/// A ResNet basic block: conv-bn-relu, conv-bn, plus the (projected) shortcut, relu.
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// First 3×3 conv (carries the block's stride).
    pub conv1: ConvBn,
    /// Second 3×3 conv.
    pub conv2: ConvBn,
    /// 1×1 projection of the shortcut when channels or stride change.
    pub down: Option<ConvBn>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let down = (cin != cout || stride != 1).then(|| ConvBn::new(cin, cout, 1, stride, device));
        Self {
            conv1: ConvBn::new(cin, cout, 3, stride, device),
            conv2: ConvBn::new(cout, cout, 3, 1, device),
            down,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let shortcut = match &self.down {
            Some(down) => down.forward(x.clone()),
            None => x.clone(),
        };
        let y = relu(self.conv1.forward(x));
        relu(self.conv2.forward(y) + shortcut)
    }
}

/// The whole DeepMask-style network.
#[derive(Module, Debug)]
pub struct Net {
    /// Stem conv (+bn, relu).
    pub stem: ConvBn,
    /// Optional 3×3/2 max-pool after the stem.
    pub pool: Option<MaxPool2d>,
    /// All residual blocks of all stages, in order.
    pub blocks: Vec<BasicBlock>,
    /// Shared 1×1 reduction to C channels (+relu): the `features` output.
    pub reduce: Conv2d,
    /// Score head: k×k valid conv, then 1×1 convs; relu between, the last gives the logit.
    pub score: Vec<Conv2d>,
    /// Mask head hidden FC (linear, low rank as in DeepMask).
    pub mask_fc1: Linear,
    /// Mask head output FC to M² logits.
    pub mask_fc2: Linear,
    /// 1×1 conv (+relu) from the last stride-4 activation to the `fine` features.
    pub fine: Option<Conv2d>,
    /// Refinement: 3×3 conv over [FC logits, fine features] (+relu).
    pub refine1: Option<Conv2d>,
    /// Refinement: 3×3 conv to the logit correction (zero-initialised: training starts from
    /// the FC head alone).
    pub refine2: Option<Conv2d>,
    /// The configuration (not a parameter, not recorded).
    #[module(skip)]
    pub config: NetConfig,
}

impl Net {
    /// A randomly initialised network for `config`.
    pub fn new(config: &NetConfig, device: &Device) -> Result<Self, ModelError> {
        config.validate()?;
        let stem = ConvBn::new(
            3,
            config.stem_channels,
            config.stem_kernel,
            config.stem_stride,
            device,
        );
        let pool = config.stem_pool.then(|| {
            MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init()
        });
        let mut blocks = Vec::new();
        let mut cin = config.stem_channels;
        for stage in &config.stages {
            for b in 0..stage.blocks {
                let stride = if b == 0 { stage.stride } else { 1 };
                blocks.push(BasicBlock::new(cin, stage.channels, stride, device));
                cin = stage.channels;
            }
        }
        let c = config.feature_channels;
        let reduce = Conv2dConfig::new([cin, c], [1, 1]).init(device);
        let k = config.cells();
        let mut score = Vec::new();
        let mut prev = c;
        for (i, &h) in config.score_hidden.iter().enumerate() {
            let kernel = if i == 0 { k } else { 1 };
            score.push(Conv2dConfig::new([prev, h], [kernel, kernel]).init(device));
            prev = h;
        }
        score.push(Conv2dConfig::new([prev, 1], [1, 1]).init(device));
        let m = config.mask_size;
        let mask_fc1 = LinearConfig::new(c * k * k, config.mask_hidden).init(device);
        let mask_fc2 = LinearConfig::new(config.mask_hidden, m * m).init(device);
        let (mut fine, mut refine1, mut refine2) = (None, None, None);
        if config.refine_channels > 0 {
            let (_, tap_channels) = config.fine_tap().ok_or_else(|| {
                ModelError::Config("mask refinement needs a trunk activation at stride 4".into())
            })?;
            let (f, r) = (config.refine_channels, config.refine_hidden);
            let same = PaddingConfig2d::Explicit(1, 1, 1, 1);
            fine = Some(Conv2dConfig::new([tap_channels, f], [1, 1]).init(device));
            refine1 = Some(
                Conv2dConfig::new([1 + f, r], [3, 3])
                    .with_padding(same.clone())
                    .init(device),
            );
            refine2 = Some(
                Conv2dConfig::new([r, 1], [3, 3])
                    .with_padding(same)
                    .with_initializer(Initializer::Zeros)
                    .init(device),
            );
        }
        Ok(Self {
            stem,
            pool,
            blocks,
            reduce,
            score,
            mask_fc1,
            mask_fc2,
            fine,
            refine1,
            refine2,
            config: config.clone(),
        })
    }

    /// The network configuration.
    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// Image `[B,3,H,W]` (RGB in [0,1]) → features `[B,C,H/16,W/16]` (after the shared 1×1
    /// reduction and its relu), normalisation included — `trunk.onnx`'s `features`.
    pub fn features(&self, image: Tensor<4>) -> Tensor<4> {
        self.trunk(image, false).0
    }

    /// Image → (`features`, `fine`): the trunk with, when the mask head refines and `want_fine`,
    /// the stride-4 features `[B,F,H/4,W/4]` — `trunk.onnx`'s `fine`.
    pub fn trunk(&self, image: Tensor<4>, want_fine: bool) -> (Tensor<4>, Option<Tensor<4>>) {
        let cfg = self.config();
        let tap = match (&self.fine, want_fine) {
            (Some(_), true) => cfg.fine_tap().map(|(n, _)| n),
            _ => None,
        };
        let device = image.device();
        let mean = Tensor::<1>::from_data(TensorData::new(cfg.mean.to_vec(), [3]), &device)
            .reshape([1, 3, 1, 1]);
        let inv_std: Vec<f32> = cfg.std.iter().map(|s| 1.0 / s).collect();
        let inv_std =
            Tensor::<1>::from_data(TensorData::new(inv_std, [3]), &device).reshape([1, 3, 1, 1]);
        let x = (image - mean) * inv_std;
        let mut x = relu(self.stem.forward(x));
        if let Some(pool) = &self.pool {
            x = pool.forward(x);
        }
        let mut fine = None;
        let fine_of = |x: &Tensor<4>| self.fine.as_ref().map(|c| relu(c.forward(x.clone())));
        if tap == Some(0) {
            fine = fine_of(&x);
        }
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(x);
            if tap == Some(i + 1) {
                fine = fine_of(&x);
            }
        }
        (relu(self.reduce.forward(x)), fine)
    }

    /// Features `[B,C,h,w]` → score logits `[B,1,h-k+1,w-k+1]` — `trunk.onnx`'s `score`.
    pub fn score_map(&self, features: Tensor<4>) -> Tensor<4> {
        let last = self.score.len() - 1;
        let mut x = features;
        for (i, conv) in self.score.iter().enumerate() {
            x = conv.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }

    /// Window features `[N,C,k,k]` (and, when the head refines, the window's fine features
    /// `[N,F,M,M]`) → mask logits `[N,1,M,M]` — `mask.onnx`'s `mask`.
    ///
    /// # Panics
    /// When the head refines and `fine` is `None`.
    pub fn mask(&self, window: Tensor<4>, fine: Option<Tensor<4>>) -> Tensor<4> {
        let [n, c, kh, kw] = window.dims();
        let m = self.config().mask_size;
        let x = window.reshape([n, c * kh * kw]);
        let coarse = self
            .mask_fc2
            .forward(self.mask_fc1.forward(x))
            .reshape([n, 1, m, m]);
        match (&self.refine1, &self.refine2) {
            (Some(r1), Some(r2)) => {
                let fine = fine.expect("a refining mask head needs the window's fine features");
                let h = relu(r1.forward(Tensor::cat(vec![coarse.clone(), fine], 1)));
                coarse + r2.forward(h)
            }
            _ => coarse,
        }
    }

    /// Training crops `[B,3,crop,crop]` (window plus context, see [`NetConfig::crop`]) →
    /// the features of the central window `[B,C,k,k]`.
    pub fn window_features(&self, crops: Tensor<4>) -> Tensor<4> {
        self.window_trunk(crops, false).0
    }

    /// Training crops → the central window's features `[B,C,k,k]` and (when refining and
    /// `want_fine`) its fine features `[B,F,4k,4k]`.
    fn window_trunk(&self, crops: Tensor<4>, want_fine: bool) -> (Tensor<4>, Option<Tensor<4>>) {
        let cfg = self.config();
        let (k, ctx) = (cfg.cells(), cfg.context);
        let (f, fine) = self.trunk(crops, want_fine);
        let [b, c, _, _] = f.dims();
        let fine = fine.map(|t| {
            let [b, fc, _, _] = t.dims();
            let (lo, hi) = (4 * ctx, 4 * (ctx + k));
            t.slice([0..b, 0..fc, lo..hi, lo..hi])
        });
        (f.slice([0..b, 0..c, ctx..ctx + k, ctx..ctx + k]), fine)
    }

    /// Training crops → score logit of the central window `[B]`.
    pub fn window_score(&self, crops: Tensor<4>) -> Tensor<1> {
        let b = crops.dims()[0];
        self.score_map(self.window_features(crops)).reshape([b])
    }

    /// Training crops → mask logits of the central window `[B,M²]`.
    pub fn window_mask(&self, crops: Tensor<4>) -> Tensor<2> {
        let b = crops.dims()[0];
        let m = self.config().mask_size;
        let (window, fine) = self.window_trunk(crops, true);
        self.mask(window, fine).reshape([b, m * m])
    }

    /// Number of scalar values the module records: the trainable parameters plus batch
    /// norm's running means and variances.
    pub fn parameters(&self) -> usize {
        self.num_params()
    }

    /// Number of trainable scalar parameters (what `sum(p.numel() for p in
    /// net.parameters())` counts in PyTorch): [`Self::parameters`] without the two running
    /// statistics per channel of every batch norm.
    pub fn trainable_parameters(&self) -> usize {
        let blocks = self.blocks.iter().flat_map(|b| {
            [Some(&b.conv1), Some(&b.conv2), b.down.as_ref()]
                .into_iter()
                .flatten()
        });
        let running: usize = std::iter::once(&self.stem)
            .chain(blocks)
            .map(|c| 2 * c.bn.gamma.val().dims()[0])
            .sum();
        self.num_params() - running
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn trainable_parameters_leave_out_the_running_statistics() {
        let net = Net::new(&NetConfig::fast(), &Device::flex()).unwrap();
        // The fast preset's 10 batch norms have 744 channels in all; PyTorch counts
        // 1,391,250 trainable parameters for the same network (model/bench/torch_bench.py).
        assert_eq!(net.parameters() - net.trainable_parameters(), 2 * 744);
        assert_eq!(net.trainable_parameters(), 1_391_250);
    }

    #[test]
    fn shapes_follow_the_contract() {
        let device = Device::flex();
        let cfg = NetConfig::tiny();
        let net = Net::new(&cfg, &device).unwrap();
        let image = Tensor::<4>::random([1, 3, 64, 48], Distribution::Uniform(0.0, 1.0), &device);
        let f = net.features(image);
        assert_eq!(f.dims(), [1, cfg.feature_channels, 4, 3]);
        let s = net.score_map(f.clone());
        let k = cfg.cells();
        assert_eq!(s.dims(), [1, 1, 4 - k + 1, 3 - k + 1]);
        let w = f.slice([0..1, 0..cfg.feature_channels, 0..k, 0..k]);
        let (_, fine) = net.trunk(
            Tensor::<4>::random([1, 3, 64, 48], Distribution::Uniform(0.0, 1.0), &device),
            true,
        );
        let fine = fine.expect("tiny refines its masks");
        assert_eq!(fine.dims(), [1, cfg.refine_channels, 16, 12]);
        let m = cfg.mask_size;
        let fw = fine.slice([0..1, 0..cfg.refine_channels, 0..m, 0..m]);
        assert_eq!(net.mask(w, Some(fw)).dims(), [1, 1, m, m]);
        let crops = Tensor::<4>::random(
            [2, 3, cfg.crop(), cfg.crop()],
            Distribution::Uniform(0.0, 1.0),
            &device,
        );
        assert_eq!(net.window_score(crops.clone()).dims(), [2]);
        assert_eq!(
            net.window_mask(crops).dims(),
            [2, cfg.mask_size * cfg.mask_size]
        );
    }

    #[test]
    fn window_score_equals_the_score_map_entry() {
        // The score of a training crop is the score map entry of its central window: the
        // training path and the fully convolutional path compute the same function.
        let device = Device::flex();
        let cfg = NetConfig::tiny();
        let net = Net::new(&cfg, &device).unwrap().valid();
        let crops = Tensor::<4>::random(
            [1, 3, cfg.crop(), cfg.crop()],
            Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let a = net
            .window_score(crops.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()[0];
        let map = net
            .score_map(net.features(crops))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let side = 2 * cfg.context + 1;
        assert_eq!(map.len(), side * side);
        let b = map[cfg.context * side + cfg.context];
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}
