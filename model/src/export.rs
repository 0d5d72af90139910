//! ONNX export of a trained [`Net`]: burn writes no ONNX, so the graphs are built here from the
//! weights with the protobuf types `tract_onnx::pb` re-exports (prost 0.14), BatchNorm folded
//! into the preceding convolution, opset 13. Two files, exactly the model contract:
//! - `trunk.onnx`: `image` f32 [1,3,H,W] (symbolic H, W; RGB in [0,1], normalisation inside)
//!   → `features` f32 [1,C,H/16,W/16] and `score` f32 [1,1,H/16−k+1,W/16−k+1] (logits);
//! - `mask.onnx`: `window` f32 [N,C,k,k] (symbolic N) → `mask` f32 [N,1,M,M] (logits).
//!
//! A model whose mask head refines (`refine_channels` F > 0) has one more trunk output,
//! `fine` f32 [1,F,H/4,W/4], and one more mask input, `fine` f32 [N,F,M,M] (the window's
//! crop of it, M = 4k).

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, PaddingConfig2d};
use burn::tensor::Tensor;
use prost::Message;
use tract_onnx::pb::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto, attribute_proto::AttributeType,
    tensor_proto::DataType, tensor_shape_proto::Dimension, tensor_shape_proto::dimension,
    type_proto,
};

use crate::error::ModelError;
use crate::net::{ConvBn, Net};

/// ONNX opset the graphs are written for.
pub const OPSET: i64 = 13;
/// File name of the trunk + score graph in a model directory.
pub const TRUNK_FILE: &str = "trunk.onnx";
/// File name of the mask head graph in a model directory.
pub const MASK_FILE: &str = "mask.onnx";

fn floats<const D: usize>(t: Tensor<D>) -> Result<(Vec<f32>, Vec<usize>), ModelError> {
    let dims = t.dims().to_vec();
    let v = t
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| ModelError::Export(format!("{e:?}")))?;
    Ok((v, dims))
}

/// A convolution as ONNX needs it: weight [out, in, kh, kw], bias [out], attributes.
struct ConvSpec {
    weight: Vec<f32>,
    dims: Vec<usize>,
    bias: Vec<f32>,
    stride: [usize; 2],
    pads: [usize; 4],
}

fn pads_of(p: &PaddingConfig2d) -> Result<[usize; 4], ModelError> {
    match p {
        PaddingConfig2d::Valid => Ok([0; 4]),
        // ONNX pads: [top, left, bottom, right].
        PaddingConfig2d::Explicit(t, l, b, r) => Ok([*t, *l, *b, *r]),
        PaddingConfig2d::Same => Err(ModelError::Export("'same' padding is not exported".into())),
    }
}

fn conv_spec(conv: &Conv2d) -> Result<ConvSpec, ModelError> {
    if conv.groups != 1 || conv.dilation != [1, 1] {
        return Err(ModelError::Export(
            "only plain convolutions are exported".into(),
        ));
    }
    let (weight, dims) = floats(conv.weight.val())?;
    let bias = match &conv.bias {
        Some(b) => floats(b.val())?.0,
        None => vec![0.0; dims[0]],
    };
    Ok(ConvSpec {
        weight,
        dims,
        bias,
        stride: conv.stride,
        pads: pads_of(&conv.padding)?,
    })
}

/// Folds the batch norm into the conv: w' = w·γ/√(σ²+ε), b' = (b − μ)·γ/√(σ²+ε) + β.
fn folded(cb: &ConvBn) -> Result<ConvSpec, ModelError> {
    let mut spec = conv_spec(&cb.conv)?;
    let gamma = floats(cb.bn.gamma.val())?.0;
    let beta = floats(cb.bn.beta.val())?.0;
    let mean = floats(cb.bn.running_mean.value())?.0;
    let var = floats(cb.bn.running_var.value())?.0;
    let out = spec.dims[0];
    let per_out = spec.weight.len() / out;
    for o in 0..out {
        let s = (f64::from(gamma[o]) / (f64::from(var[o]) + cb.bn.epsilon).sqrt()) as f32;
        for w in &mut spec.weight[o * per_out..(o + 1) * per_out] {
            *w *= s;
        }
        spec.bias[o] = (spec.bias[o] - mean[o]) * s + beta[o];
    }
    Ok(spec)
}

/// Accumulates nodes and initializers of one graph.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    init: Vec<TensorProto>,
    next: usize,
}

fn attr_ints(name: &str, v: &[usize]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.iter().map(|&x| x as i64).collect(),
        ..Default::default()
    }
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

impl Builder {
    fn name(&mut self, prefix: &str) -> String {
        self.next += 1;
        format!("{prefix}_{}", self.next)
    }

    fn constant(&mut self, prefix: &str, data: Vec<f32>, dims: &[usize]) -> String {
        let name = self.name(prefix);
        self.init.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            float_data: data,
            ..Default::default()
        });
        name
    }

    fn constant_i64(&mut self, prefix: &str, data: Vec<i64>) -> String {
        let name = self.name(prefix);
        self.init.push(TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            int64_data: data,
            ..Default::default()
        });
        name
    }

    fn node(
        &mut self,
        op: &str,
        inputs: Vec<String>,
        attrs: Vec<AttributeProto>,
        output: Option<&str>,
    ) -> String {
        let out = output
            .map(str::to_string)
            .unwrap_or_else(|| self.name(&op.to_lowercase()));
        let name = self.name(&format!("{op}_node"));
        self.nodes.push(NodeProto {
            name,
            op_type: op.into(),
            input: inputs,
            output: vec![out.clone()],
            attribute: attrs,
            ..Default::default()
        });
        out
    }

    fn conv(&mut self, x: String, spec: ConvSpec, output: Option<&str>) -> String {
        let w = self.constant("w", spec.weight, &spec.dims);
        let b = self.constant("b", spec.bias, &spec.dims[..1]);
        let attrs = vec![
            attr_ints("kernel_shape", &spec.dims[2..4]),
            attr_ints("strides", &spec.stride),
            // ONNX order: [x1_begin, x2_begin, x1_end, x2_end] = [top, left, bottom, right].
            attr_ints("pads", &spec.pads),
            attr_ints("dilations", &[1, 1]),
            attr_int("group", 1),
        ];
        self.node("Conv", vec![x, w, b], attrs, output)
    }

    /// A 3×3 stride-1 convolution with padding 1 over a batch of small [N, C, M, M] images,
    /// run as one convolution over a single tall image: every image gets a zero row above and
    /// below, the N images are stacked vertically ([1, C, N·(M+2), M]), convolved with
    /// padding only at the sides, and cut apart again. Same result as the plain `Conv`, but
    /// tract runs a batch of small convolutions as one im2col and one small matrix product
    /// per image, the tall image as one of each: the fast preset's mask graph on 32 windows
    /// of 24×24 took 9.4 ms with plain convolutions and takes 3.4 ms (one thread).
    fn conv3x3_stacked(
        &mut self,
        x: String,
        mut spec: ConvSpec,
        m: usize,
    ) -> Result<String, ModelError> {
        let (cin, cout) = (spec.dims[1] as i64, spec.dims[0] as i64);
        if spec.dims[2..] != [3, 3] || spec.stride != [1, 1] || spec.pads != [1; 4] {
            return Err(ModelError::Export(format!(
                "a stacked convolution is 3×3, stride 1, padding 1; got {:?}, stride {:?}, pads {:?}",
                spec.dims, spec.stride, spec.pads
            )));
        }
        let (m, tall) = (m as i64, m as i64 + 2);
        // ONNX Pad: [begin of every axis, end of every axis].
        let rows = self.constant_i64("pad_rows", vec![0, 0, 1, 0, 0, 0, 1, 0]);
        let x = self.node("Pad", vec![x, rows], vec![], None);
        let x = self.node(
            "Transpose",
            vec![x],
            vec![attr_ints("perm", &[1, 0, 2, 3])],
            None,
        );
        let stack = self.constant_i64("stack", vec![1, cin, -1, m]);
        let x = self.node("Reshape", vec![x, stack], vec![], None);
        let y = if cout == 1 {
            self.single_channel_taps(x, spec, m)
        } else {
            // Top, left, bottom, right: the zero rows already separate the images.
            spec.pads = [0, 1, 0, 1];
            self.conv(x, spec, None)
        };
        // The tall output lacks the last image's two bottom rows: pad them back, cut apart.
        let tail = self.constant_i64("pad_tail", vec![0, 0, 0, 0, 0, 0, 2, 0]);
        let y = self.node("Pad", vec![y, tail], vec![], None);
        let unstack = self.constant_i64("unstack", vec![cout, -1, tall, m]);
        let y = self.node("Reshape", vec![y, unstack], vec![], None);
        let (starts, ends, axes) = (
            self.constant_i64("starts", vec![0]),
            self.constant_i64("ends", vec![m]),
            self.constant_i64("axes", vec![2]),
        );
        let y = self.node("Slice", vec![y, starts, ends, axes], vec![], None);
        Ok(self.node(
            "Transpose",
            vec![y],
            vec![attr_ints("perm", &[1, 0, 2, 3])],
            None,
        ))
    }

    /// The stacked convolution's core for one output channel, on [1, C, H, M] with zero rows
    /// between the images: a 1×1 convolution gives each of the 9 taps' weighted channel sum,
    /// and the output is the sum of the 9 taps' shifted views ([1, 1, H−2, M]). tract's
    /// matrix product with a single output row is as slow as one with 16.
    fn single_channel_taps(&mut self, x: String, spec: ConvSpec, m: i64) -> String {
        let cin = spec.dims[1];
        // Tap t = 3·dy + dx of the kernel [1, C, 3, 3] becomes output channel t.
        let w: Vec<f32> = (0..9)
            .flat_map(|t| (0..cin).map(move |c| (t, c)))
            .map(|(t, c)| spec.weight[c * 9 + t])
            .collect();
        let w = self.constant("w", w, &[9, cin, 1, 1]);
        let attrs = vec![
            attr_ints("kernel_shape", &[1, 1]),
            attr_ints("strides", &[1, 1]),
            attr_ints("pads", &[0, 0, 0, 0]),
            attr_ints("dilations", &[1, 1]),
            attr_int("group", 1),
        ];
        let taps = self.node("Conv", vec![x, w], attrs, None);
        let sides = self.constant_i64("pad_sides", vec![0, 0, 0, 1, 0, 0, 0, 1]);
        let taps = self.node("Pad", vec![taps, sides], vec![], None);
        let axes = self.constant_i64("axes", vec![1, 2, 3]);
        let mut sum = self.constant("b", spec.bias, &[1]);
        for dy in 0..3i64 {
            for dx in 0..3i64 {
                let t = 3 * dy + dx;
                // Rows dy .. H−2+dy; an end of i64::MAX means "to the end".
                let end = if dy == 2 { i64::MAX } else { dy - 2 };
                let starts = self.constant_i64("starts", vec![t, dy, dx]);
                let ends = self.constant_i64("ends", vec![t + 1, end, dx + m]);
                let view = self.node(
                    "Slice",
                    vec![taps.clone(), starts, ends, axes.clone()],
                    vec![],
                    None,
                );
                sum = self.node("Add", vec![sum, view], vec![], None);
            }
        }
        sum
    }

    fn relu(&mut self, x: String, output: Option<&str>) -> String {
        self.node("Relu", vec![x], vec![], output)
    }

    fn gemm(
        &mut self,
        x: String,
        lin: &Linear,
        output: Option<&str>,
    ) -> Result<String, ModelError> {
        let (w, dims) = floats(lin.weight.val())?;
        // burn's row layout stores [d_input, d_output]: Y = X·W + b, i.e. Gemm with transB = 0.
        let wname = self.constant("fc_w", w, &dims);
        let bias = match &lin.bias {
            Some(b) => floats(b.val())?.0,
            None => vec![0.0; dims[1]],
        };
        let bname = self.constant("fc_b", bias, &dims[1..2]);
        Ok(self.node(
            "Gemm",
            vec![x, wname, bname],
            vec![attr_int("transB", 0)],
            output,
        ))
    }

    fn finish(
        self,
        name: &str,
        inputs: Vec<ValueInfoProto>,
        outputs: Vec<ValueInfoProto>,
    ) -> ModelProto {
        let graph = GraphProto {
            name: name.into(),
            node: self.nodes,
            initializer: self.init,
            input: inputs,
            output: outputs,
            ..Default::default()
        };
        ModelProto {
            ir_version: 8,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "commonfate".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(graph),
            ..Default::default()
        }
    }
}

/// A dimension: a fixed size, a named symbol, or unknown.
enum Dim<'a> {
    Fixed(usize),
    Symbol(&'a str),
    Unknown,
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: match d {
                Dim::Fixed(v) => Some(dimension::Value::DimValue(*v as i64)),
                Dim::Symbol(s) => Some(dimension::Value::DimParam((*s).into())),
                Dim::Unknown => None,
            },
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The largest absolute difference between two outputs of the same graph (infinite when
/// their lengths differ): the measure of the parity checks between burn, the exported
/// graphs in tract and the LibTorch twin (≤ 1e-4).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The `trunk.onnx` graph of `net`.
pub fn trunk_model(net: &Net) -> Result<ModelProto, ModelError> {
    let net = net.valid();
    let cfg = net.config().clone();
    let mut g = Builder::default();
    let mean = g.constant("mean", cfg.mean.to_vec(), &[1, 3, 1, 1]);
    let inv_std = g.constant(
        "inv_std",
        cfg.std.iter().map(|s| 1.0 / s).collect(),
        &[1, 3, 1, 1],
    );
    let x = g.node("Sub", vec!["image".into(), mean], vec![], None);
    let x = g.node("Mul", vec![x, inv_std], vec![], None);
    let x = g.conv(x, folded(&net.stem)?, None);
    let mut x = g.relu(x, None);
    if net.pool.is_some() {
        let attrs = vec![
            attr_ints("kernel_shape", &[3, 3]),
            attr_ints("strides", &[2, 2]),
            attr_ints("pads", &[1, 1, 1, 1]),
        ];
        x = g.node("MaxPool", vec![x], attrs, None);
    }
    let tap = if net.fine.is_some() {
        cfg.fine_tap().map(|(n, _)| n)
    } else {
        None
    };
    let mut fine = None;
    let mut fine_of = |g: &mut Builder, x: &str| -> Result<(), ModelError> {
        if let Some(conv) = &net.fine {
            let y = g.conv(x.to_string(), conv_spec(conv)?, None);
            fine = Some(g.relu(y, Some("fine")));
        }
        Ok(())
    };
    if tap == Some(0) {
        fine_of(&mut g, &x)?;
    }
    for (i, block) in net.blocks.iter().enumerate() {
        let shortcut = match &block.down {
            Some(down) => g.conv(x.clone(), folded(down)?, None),
            None => x.clone(),
        };
        let y = g.conv(x, folded(&block.conv1)?, None);
        let y = g.relu(y, None);
        let y = g.conv(y, folded(&block.conv2)?, None);
        let y = g.node("Add", vec![y, shortcut], vec![], None);
        x = g.relu(y, None);
        if tap == Some(i + 1) {
            fine_of(&mut g, &x)?;
        }
    }
    let f = g.conv(x, conv_spec(&net.reduce)?, None);
    let features = g.relu(f, Some("features"));
    let last = net.score.len() - 1;
    let mut s = features.clone();
    for (i, conv) in net.score.iter().enumerate() {
        if i == last {
            s = g.conv(s, conv_spec(conv)?, Some("score"));
        } else {
            let y = g.conv(s, conv_spec(conv)?, None);
            s = g.relu(y, None);
        }
    }
    let c = cfg.feature_channels;
    let mut outputs = vec![
        value_info(
            "features",
            &[Dim::Fixed(1), Dim::Fixed(c), Dim::Unknown, Dim::Unknown],
        ),
        value_info(
            "score",
            &[Dim::Fixed(1), Dim::Fixed(1), Dim::Unknown, Dim::Unknown],
        ),
    ];
    if fine.is_some() {
        outputs.push(value_info(
            "fine",
            &[
                Dim::Fixed(1),
                Dim::Fixed(cfg.refine_channels),
                Dim::Unknown,
                Dim::Unknown,
            ],
        ));
    }
    Ok(g.finish(
        "commonfate_trunk",
        vec![value_info(
            "image",
            &[
                Dim::Fixed(1),
                Dim::Fixed(3),
                Dim::Symbol("H"),
                Dim::Symbol("W"),
            ],
        )],
        outputs,
    ))
}

/// The `mask.onnx` graph of `net`.
pub fn mask_model(net: &Net) -> Result<ModelProto, ModelError> {
    let net = net.valid();
    let cfg = net.config().clone();
    let (c, k, m) = (cfg.feature_channels, cfg.cells(), cfg.mask_size);
    let mut g = Builder::default();
    // Flatten [N,C,k,k] → [N, C·k·k] in NCHW order, as burn's reshape does.
    let x = g.node(
        "Flatten",
        vec!["window".into()],
        vec![attr_int("axis", 1)],
        None,
    );
    let x = g.gemm(x, &net.mask_fc1, None)?;
    let x = g.gemm(x, &net.mask_fc2, None)?;
    let shape = g.constant_i64("mask_shape", vec![-1, 1, m as i64, m as i64]);
    let mut inputs = vec![value_info(
        "window",
        &[
            Dim::Symbol("N"),
            Dim::Fixed(c),
            Dim::Fixed(k),
            Dim::Fixed(k),
        ],
    )];
    match (&net.refine1, &net.refine2) {
        (Some(r1), Some(r2)) => {
            let coarse = g.node("Reshape", vec![x, shape], vec![], None);
            let x = g.node(
                "Concat",
                vec![coarse.clone(), "fine".into()],
                vec![attr_int("axis", 1)],
                None,
            );
            let h = g.conv3x3_stacked(x, conv_spec(r1)?, m)?;
            let h = g.relu(h, None);
            let r = g.conv3x3_stacked(h, conv_spec(r2)?, m)?;
            g.node("Add", vec![coarse, r], vec![], Some("mask"));
            inputs.push(value_info(
                "fine",
                &[
                    Dim::Symbol("N"),
                    Dim::Fixed(cfg.refine_channels),
                    Dim::Fixed(m),
                    Dim::Fixed(m),
                ],
            ));
        }
        _ => {
            g.node("Reshape", vec![x, shape], vec![], Some("mask"));
        }
    }
    Ok(g.finish(
        "commonfate_mask",
        inputs,
        vec![value_info(
            "mask",
            &[
                Dim::Symbol("N"),
                Dim::Fixed(1),
                Dim::Fixed(m),
                Dim::Fixed(m),
            ],
        )],
    ))
}

/// Writes `trunk.onnx` and `mask.onnx` of `net` into `dir`.
pub fn export_onnx(net: &Net, dir: &Path) -> Result<(), ModelError> {
    for (file, model) in [
        (TRUNK_FILE, trunk_model(net)?),
        (MASK_FILE, mask_model(net)?),
    ] {
        let path = dir.join(file);
        std::fs::write(&path, model.encode_to_vec()).map_err(|e| ModelError::io(&path, e))?;
    }
    Ok(())
}
