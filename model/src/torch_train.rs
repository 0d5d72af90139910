//! Training on LibTorch (the `tch` backend, cargo feature `tch`): the network of
//! [`crate::net`] rebuilt layer by layer in `tch::nn`, so a step runs PyTorch's own kernels
//! and autograd (mkldnn convolutions with their fused backward, native batch norm).
//!
//! It is not a second model format: a run starts from a burn [`Net`] (seeded initialisation
//! or `--init` weights, copied in) and ends as one (weights and batch-norm statistics copied
//! back), which the usual code saves, exports to ONNX and serves. Losses, targets (the robust
//! set loss search included), learning-rate schedule and optimizer settings are the burn
//! trainer's. Differences: batch norm normalises the whole batch (the Flex trainer's shards
//! each normalise their share), and its running variance is updated with the unbiased batch
//! variance, as PyTorch does.
//!
//! burn's own LibTorch backend (`burn-tch`) was measured too and is not used: it computes
//! convolution gradients through generic transposed and dilated convolutions and composes
//! batch norm from elementwise ops, which made a fast-preset step ~1.5× PyTorch's.

use burn::module::{Module as _, Param, RunningState};
use burn::nn::BatchNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor as BTensor, TensorData};
use tch::nn::{self, Module as _, ModuleT as _, OptimizerConfig as _};
use tch::{Kind, Reduction, Tensor};

use crate::config::NetConfig;
use crate::data::{Batch, BatchKind};
use crate::error::ModelError;
use crate::loss::{MaskLoss, latent_targets};
use crate::net::{ConvBn, Net};
use crate::train::{OptimizerKind, TrainConfig};

fn err(e: impl std::fmt::Display) -> ModelError {
    ModelError::Input(format!("libtorch: {e}"))
}

/// A burn tensor's values as a LibTorch tensor of the same shape.
fn to_torch<const D: usize>(t: BTensor<D>) -> Result<Tensor, ModelError> {
    let dims: Vec<i64> = t.dims().iter().map(|&d| d as i64).collect();
    let values = t
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| err(format!("{e:?}")))?;
    Ok(Tensor::from_slice(&values).reshape(dims.as_slice()))
}

/// A LibTorch tensor's values as a burn tensor on Flex.
fn to_burn<const D: usize>(t: &Tensor) -> Result<BTensor<D>, ModelError> {
    let dims: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    let flat = t.detach().to_kind(Kind::Float).contiguous().reshape([-1]);
    let values = Vec::<f32>::try_from(&flat).map_err(err)?;
    Ok(BTensor::from_data(
        TensorData::new(values, dims),
        &Device::flex(),
    ))
}

/// Copies `src` into the variable `dst` (same number of values; `dst`'s shape kept).
fn assign(dst: &mut Tensor, src: &Tensor) -> Result<(), ModelError> {
    if dst.numel() != src.numel() {
        return Err(err(format!(
            "shape mismatch copying weights: {:?} into {:?}",
            src.size(),
            dst.size()
        )));
    }
    let src = src.reshape(dst.size().as_slice());
    tch::no_grad(|| dst.copy_(&src));
    Ok(())
}

struct TConv {
    conv: nn::Conv2D,
}

impl TConv {
    fn new(p: nn::Path, burn: &Conv2d, stride: i64, padding: i64) -> Result<Self, ModelError> {
        let [cout, cin, k, _] = burn.weight.val().dims();
        let cfg = nn::ConvConfig {
            stride,
            padding,
            bias: burn.bias.is_some(),
            ..Default::default()
        };
        let mut conv = nn::conv2d(p, cin as i64, cout as i64, k as i64, cfg);
        assign(&mut conv.ws, &to_torch(burn.weight.val())?)?;
        if let (Some(bs), Some(b)) = (conv.bs.as_mut(), &burn.bias) {
            assign(bs, &to_torch(b.val())?)?;
        }
        Ok(Self { conv })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.conv.forward(x)
    }

    fn write_back(&self, burn: &mut Conv2d) -> Result<(), ModelError> {
        burn.weight = Param::from_tensor(to_burn(&self.conv.ws)?);
        if let (Some(bs), Some(b)) = (&self.conv.bs, burn.bias.as_mut()) {
            *b = Param::from_tensor(to_burn(bs)?);
        }
        Ok(())
    }
}

struct TConvBn {
    conv: TConv,
    bn: nn::BatchNorm,
}

impl TConvBn {
    fn new(p: nn::Path, burn: &ConvBn, stride: i64) -> Result<Self, ModelError> {
        let k = burn.conv.weight.val().dims()[2] as i64;
        let conv = TConv::new(&p / "conv", &burn.conv, stride, k / 2)?;
        let c = burn.bn.gamma.val().dims()[0] as i64;
        let mut bn = nn::batch_norm2d(
            &p / "bn",
            c,
            nn::BatchNormConfig {
                eps: burn.bn.epsilon,
                momentum: burn.bn.momentum,
                ..Default::default()
            },
        );
        copy_bn(&mut bn, &burn.bn)?;
        Ok(Self { conv, bn })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.bn.forward_t(&self.conv.forward(x), true)
    }

    fn write_back(&self, burn: &mut ConvBn) -> Result<(), ModelError> {
        self.conv.write_back(&mut burn.conv)?;
        let bn = &self.bn;
        let (Some(ws), Some(bs)) = (&bn.ws, &bn.bs) else {
            return Err(err("batch norm without affine parameters"));
        };
        burn.bn.gamma = Param::from_tensor(to_burn(ws)?);
        burn.bn.beta = Param::from_tensor(to_burn(bs)?);
        burn.bn.running_mean = RunningState::new(to_burn(&bn.running_mean)?);
        burn.bn.running_var = RunningState::new(to_burn(&bn.running_var)?);
        Ok(())
    }
}

fn copy_bn(dst: &mut nn::BatchNorm, src: &BatchNorm) -> Result<(), ModelError> {
    if let Some(ws) = dst.ws.as_mut() {
        assign(ws, &to_torch(src.gamma.val())?)?;
    }
    if let Some(bs) = dst.bs.as_mut() {
        assign(bs, &to_torch(src.beta.val())?)?;
    }
    assign(&mut dst.running_mean, &to_torch(src.running_mean.value())?)?;
    assign(&mut dst.running_var, &to_torch(src.running_var.value())?)?;
    Ok(())
}

struct TBlock {
    conv1: TConvBn,
    conv2: TConvBn,
    down: Option<TConvBn>,
}

impl TBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        let shortcut = match &self.down {
            Some(d) => d.forward(x),
            None => x.shallow_clone(),
        };
        let y = self.conv1.forward(x).relu();
        (self.conv2.forward(&y) + shortcut).relu()
    }
}

struct TLinear {
    lin: nn::Linear,
}

impl TLinear {
    /// burn stores a linear layer's weight as `[in, out]`, LibTorch as `[out, in]`.
    fn new(p: nn::Path, burn: &burn::nn::Linear) -> Result<Self, ModelError> {
        let [din, dout] = burn.weight.val().dims();
        let mut lin = nn::linear(p, din as i64, dout as i64, Default::default());
        assign(&mut lin.ws, &to_torch(burn.weight.val())?.transpose(0, 1))?;
        if let (Some(bs), Some(b)) = (lin.bs.as_mut(), &burn.bias) {
            assign(bs, &to_torch(b.val())?)?;
        }
        Ok(Self { lin })
    }

    fn write_back(&self, burn: &mut burn::nn::Linear) -> Result<(), ModelError> {
        burn.weight = Param::from_tensor(to_burn(&self.lin.ws.transpose(0, 1))?);
        if let (Some(bs), Some(b)) = (&self.lin.bs, burn.bias.as_mut()) {
            *b = Param::from_tensor(to_burn(bs)?);
        }
        Ok(())
    }
}

/// The network of [`Net`] in `tch::nn`, holding a copy of a burn network's weights.
pub struct TorchNet {
    vs: nn::VarStore,
    cfg: NetConfig,
    mean: Tensor,
    inv_std: Tensor,
    stem: TConvBn,
    blocks: Vec<TBlock>,
    reduce: TConv,
    score: Vec<TConv>,
    mask_fc1: TLinear,
    mask_fc2: TLinear,
    fine: Option<TConv>,
    refine1: Option<TConv>,
    refine2: Option<TConv>,
}

impl TorchNet {
    /// The twin of `net`, with its weights and batch-norm statistics, on the CPU.
    pub fn from_burn(net: &Net) -> Result<Self, ModelError> {
        let cfg = net.config().clone();
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let root = vs.root();
        let stem = TConvBn::new(&root / "stem", &net.stem, cfg.stem_stride as i64)?;
        let mut blocks = Vec::new();
        let mut i = 0;
        for stage in &cfg.stages {
            for b in 0..stage.blocks {
                let stride = if b == 0 { stage.stride } else { 1 } as i64;
                let src = &net.blocks[i];
                let p = &root / format!("block{i}");
                blocks.push(TBlock {
                    conv1: TConvBn::new(&p / "conv1", &src.conv1, stride)?,
                    conv2: TConvBn::new(&p / "conv2", &src.conv2, 1)?,
                    down: src
                        .down
                        .as_ref()
                        .map(|d| TConvBn::new(&p / "down", d, stride))
                        .transpose()?,
                });
                i += 1;
            }
        }
        let reduce = TConv::new(&root / "reduce", &net.reduce, 1, 0)?;
        let score = net
            .score
            .iter()
            .enumerate()
            .map(|(j, c)| TConv::new(&root / format!("score{j}"), c, 1, 0))
            .collect::<Result<_, _>>()?;
        let mask_fc1 = TLinear::new(&root / "mask_fc1", &net.mask_fc1)?;
        let mask_fc2 = TLinear::new(&root / "mask_fc2", &net.mask_fc2)?;
        let fine = net
            .fine
            .as_ref()
            .map(|c| TConv::new(&root / "fine", c, 1, 0))
            .transpose()?;
        let refine1 = net
            .refine1
            .as_ref()
            .map(|c| TConv::new(&root / "refine1", c, 1, 1))
            .transpose()?;
        let refine2 = net
            .refine2
            .as_ref()
            .map(|c| TConv::new(&root / "refine2", c, 1, 1))
            .transpose()?;
        let mean = Tensor::from_slice(&cfg.mean).reshape([1, 3, 1, 1]);
        let inv: Vec<f32> = cfg.std.iter().map(|s| 1.0 / s).collect();
        let inv_std = Tensor::from_slice(&inv).reshape([1, 3, 1, 1]);
        Ok(Self {
            vs,
            cfg,
            mean,
            inv_std,
            stem,
            blocks,
            reduce,
            score,
            mask_fc1,
            mask_fc2,
            fine,
            refine1,
            refine2,
        })
    }

    /// Crops → the central window's features and (for `want_fine`, when refining) its
    /// stride-4 fine features, as [`Net`]'s training forward computes them.
    fn window_trunk(&self, crops: &Tensor, want_fine: bool) -> (Tensor, Option<Tensor>) {
        let cfg = &self.cfg;
        let tap = match (&self.fine, want_fine) {
            (Some(_), true) => cfg.fine_tap().map(|(n, _)| n),
            _ => None,
        };
        let x = (crops - &self.mean) * &self.inv_std;
        let mut x = self.stem.forward(&x).relu();
        if cfg.stem_pool {
            x = x.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        }
        let fine_of = |x: &Tensor| self.fine.as_ref().map(|c| c.forward(x).relu());
        let mut fine = if tap == Some(0) { fine_of(&x) } else { None };
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x);
            if tap == Some(i + 1) {
                fine = fine_of(&x);
            }
        }
        let f = self.reduce.forward(&x).relu();
        let (k, ctx) = (cfg.cells() as i64, cfg.context as i64);
        let window = f.narrow(2, ctx, k).narrow(3, ctx, k);
        let fine = fine.map(|t| t.narrow(2, 4 * ctx, 4 * k).narrow(3, 4 * ctx, 4 * k));
        (window, fine)
    }

    /// Crops `[B,3,s,s]` → the window score logits `[B]`.
    fn window_score(&self, crops: &Tensor) -> Tensor {
        let (mut x, _) = self.window_trunk(crops, false);
        let last = self.score.len() - 1;
        for (i, conv) in self.score.iter().enumerate() {
            x = conv.forward(&x);
            if i < last {
                x = x.relu();
            }
        }
        x.reshape([-1])
    }

    /// Crops → the window's mask logits `[B, M²]`.
    fn window_mask(&self, crops: &Tensor) -> Tensor {
        let (window, fine) = self.window_trunk(crops, true);
        let n = window.size()[0];
        let m = self.cfg.mask_size as i64;
        let flat = window.reshape([n, -1]);
        let coarse = self
            .mask_fc2
            .lin
            .forward(&self.mask_fc1.lin.forward(&flat))
            .reshape([n, 1, m, m]);
        let out = match (&self.refine1, &self.refine2, fine) {
            (Some(r1), Some(r2), Some(fine)) => {
                let h = r1.forward(&Tensor::cat(&[&coarse, &fine], 1)).relu();
                &coarse + r2.forward(&h)
            }
            _ => coarse,
        };
        out.reshape([n, m * m])
    }

    /// Writes the weights and batch-norm statistics back into `net` (its twin).
    pub fn write_back(&self, net: &mut Net) -> Result<(), ModelError> {
        self.stem.write_back(&mut net.stem)?;
        for (t, b) in self.blocks.iter().zip(net.blocks.iter_mut()) {
            t.conv1.write_back(&mut b.conv1)?;
            t.conv2.write_back(&mut b.conv2)?;
            if let (Some(t), Some(b)) = (&t.down, b.down.as_mut()) {
                t.write_back(b)?;
            }
        }
        self.reduce.write_back(&mut net.reduce)?;
        for (t, b) in self.score.iter().zip(net.score.iter_mut()) {
            t.write_back(b)?;
        }
        self.mask_fc1.write_back(&mut net.mask_fc1)?;
        self.mask_fc2.write_back(&mut net.mask_fc2)?;
        for (t, b) in [
            (&self.fine, &mut net.fine),
            (&self.refine1, &mut net.refine1),
            (&self.refine2, &mut net.refine2),
        ] {
            if let (Some(t), Some(b)) = (t, b.as_mut()) {
                t.write_back(b)?;
            }
        }
        Ok(())
    }
}

/// The optimizer of [`TrainConfig`] over a [`TorchNet`], with burn's settings.
pub struct TorchTrainer {
    net: TorchNet,
    /// The burn network the run started from; [`Self::finish`] writes the result into it.
    start: Net,
    opt: nn::Optimizer,
}

impl TorchTrainer {
    /// A trainer starting from `net`'s weights, computing on `threads` LibTorch threads.
    pub fn new(net: Net, cfg: &TrainConfig) -> Result<Self, ModelError> {
        tch::set_num_threads(i32::try_from(cfg.threads.max(1)).unwrap_or(i32::MAX));
        let start = net.valid();
        let twin = TorchNet::from_burn(&start)?;
        let opt = match cfg.optimizer {
            // burn's AdamW defaults: betas 0.9 / 0.999, epsilon 1e-5, decoupled decay.
            OptimizerKind::Adamw => nn::AdamW::default()
                .eps(1e-5)
                .wd(cfg.weight_decay)
                .build(&twin.vs, cfg.lr),
            OptimizerKind::Sgd => nn::Sgd {
                momentum: cfg.momentum,
                dampening: 0.0,
                wd: cfg.weight_decay,
                nesterov: false,
            }
            .build(&twin.vs, cfg.lr),
        }
        .map_err(err)?;
        Ok(Self {
            net: twin,
            start,
            opt,
        })
    }

    /// One optimizer step on the whole batch at `lr`: the loss and, for robust set loss
    /// mask steps, the share of IoU constraints met.
    pub fn step(
        &mut self,
        batch: &Batch,
        lr: f64,
        loss: MaskLoss,
    ) -> Result<(f64, Option<f64>), ModelError> {
        let (b, s) = (batch.size as i64, batch.crop as i64);
        let x = Tensor::from_slice(&batch.images).reshape([b, 3, s, s]);
        let mut satisfied = None;
        let value = match batch.kind {
            BatchKind::Score => {
                let logits = self.net.window_score(&x);
                let y = Tensor::from_slice(&batch.labels);
                logits.binary_cross_entropy_with_logits::<Tensor>(&y, None, None, Reduction::Mean)
            }
            BatchKind::Mask => {
                let logits = self.net.window_mask(&x);
                let m2 = self.net.cfg.mask_size.pow(2);
                let target: Vec<f32> = match &loss {
                    MaskLoss::Ce => batch.masks.iter().map(|&v| f32::from(v)).collect(),
                    MaskLoss::Rsl(p) => {
                        let flat = logits.detach().contiguous().reshape([-1]);
                        let q = Vec::<f32>::try_from(&flat).map_err(err)?;
                        let (t, met) = latent_targets(&q, &batch.masks, m2, p)?;
                        satisfied = Some(met);
                        t
                    }
                };
                let y = Tensor::from_slice(&target).reshape([b, m2 as i64]);
                logits.binary_cross_entropy_with_logits::<Tensor>(&y, None, None, Reduction::Mean)
            }
        };
        self.opt.set_lr(lr);
        self.opt.backward_step(&value);
        Ok((value.double_value(&[]), satisfied))
    }

    /// The trained network, as a burn network on Flex.
    pub fn finish(self) -> Result<Net, ModelError> {
        let mut net = self.start;
        self.net.write_back(&mut net)?;
        Ok(net)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::max_abs_diff;
    use burn::tensor::Distribution;

    #[test]
    fn the_twin_computes_what_the_burn_network_computes() {
        let device = Device::flex();
        device.seed(3);
        for cfg in [NetConfig::tiny(), NetConfig::fast()] {
            // Training mode on both sides: batch statistics.
            let net = Net::new(&cfg, &device.clone().autodiff()).unwrap().train();
            let twin = TorchNet::from_burn(&net.valid()).unwrap();
            let s = cfg.crop();
            let crops =
                BTensor::<4>::random([4, 3, s, s], Distribution::Uniform(0.0, 1.0), &device);
            let x = to_torch(crops.clone()).unwrap();
            let crops = crops.to_device(&device.clone().autodiff());
            let burn_score = flat(net.window_score(crops.clone()));
            let burn_mask = flat(net.window_mask(crops));
            let t_score = Vec::<f32>::try_from(&twin.window_score(&x).detach()).unwrap();
            let t_mask =
                Vec::<f32>::try_from(&twin.window_mask(&x).detach().reshape([-1])).unwrap();
            let ds = max_abs_diff(&burn_score, &t_score);
            let dm = max_abs_diff(&burn_mask, &t_mask);
            assert!(ds <= 1e-4, "{}: score differs by {ds}", cfg.preset);
            assert!(dm <= 1e-4, "{}: mask differs by {dm}", cfg.preset);
        }
    }

    /// A burn tensor's values.
    fn flat<const D: usize>(t: BTensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn weights_survive_the_round_trip() {
        let net = Net::new(&NetConfig::tiny(), &Device::flex()).unwrap();
        let twin = TorchNet::from_burn(&net).unwrap();
        let mut back = Net::new(&NetConfig::tiny(), &Device::flex()).unwrap();
        twin.write_back(&mut back).unwrap();
        let w = |n: &Net| flat(n.mask_fc1.weight.val());
        assert_eq!(w(&net), w(&back));
        let v = |n: &Net| flat(n.blocks[0].conv1.bn.running_var.value());
        assert_eq!(v(&net), v(&back));
    }
}
