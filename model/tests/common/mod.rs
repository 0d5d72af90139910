//! Hand-built ONNX graphs that follow the model contract, with weights chosen so the right
//! answer is known: a "red square detector".
//!
//! - `trunk.onnx`: `features` = a 16×16/16 conv with channel 0 = mean(R − G) and channel 1 =
//!   mean(B) of each 16×16 cell; `score` = a k×k valid conv (k = 4, window 64) scoring +1 per
//!   red centre cell (the inner 2×2), −1 per red border cell, bias −1. A 32×32 red square
//!   aligned on the 16-pixel grid, seen by the window centred on it, scores 3; every other
//!   window scores at most −1. Channel 0 is v = R − G ∈ [−1, 1] (−1 on the green background),
//!   so the red fraction is r = (v + 1)/2 and Σ w·r − 1 = Σ (w/2)·v + (Σ w)/2 − 1: the conv
//!   weights are ±[`SCORE_WEIGHT`] with bias [`SCORE_BIAS`] (Σ w = 4 − 12 = −8).
//! - `mask.onnx`: Flatten → Gemm → Reshape to [N, 1, 8, 8]: mask cell (u, v) = 8 · channel 0 of
//!   feature cell (u/2, v/2), so the mask is the red area of the window at cell resolution,
//!   with logits ±8 so the 0.5 contour falls exactly on cell edges.
#![allow(dead_code)]

use std::path::Path;

use commonfate_model::config::NetConfig;
use prost::Message;
use tract_onnx::pb;

/// Window side of the test model.
pub const WINDOW: usize = 64;
/// Feature cells per window side.
pub const K: usize = WINDOW / 16;
/// Feature channels.
pub const C: usize = 2;
/// Mask side.
pub const M: usize = 8;
/// Magnitude of the score conv weights on channel 0: + on the inner 2×2 cells, − on the border.
pub const SCORE_WEIGHT: f32 = 0.5;
/// Bias of the score conv: −1 − (4 − 12)/2 (see the module doc).
pub const SCORE_BIAS: f32 = -5.0;

fn dims_info(name: &str, dims: &[Result<i64, &str>]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Ok(v) => Value::DimValue(*v),
                Err(s) => Value::DimParam((*s).to_string()),
            }),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn float_tensor(name: &str, dims: &[i64], data: Vec<f32>) -> pb::TensorProto {
    assert_eq!(dims.iter().product::<i64>() as usize, data.len());
    pb::TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: data,
        ..Default::default()
    }
}

fn int_tensor(name: &str, data: Vec<i64>) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![data.len() as i64],
        data_type: pb::tensor_proto::DataType::Int64 as i32,
        int64_data: data,
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn node(
    op: &str,
    inputs: &[&str],
    outputs: &[&str],
    attribute: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.into(),
        name: format!("{op}_{}", outputs[0]),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute,
        ..Default::default()
    }
}

fn model(graph: pb::GraphProto) -> Vec<u8> {
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
        producer_name: "commonfate-tests".into(),
        graph: Some(graph),
        ..Default::default()
    }
    .encode_to_vec()
}

/// The trunk graph (symbolic H, W).
pub fn trunk_onnx() -> Vec<u8> {
    let mut wf = vec![0f32; C * 3 * 16 * 16];
    // Weight layout [out, in, 16, 16]: out 0 = mean(R) − mean(G), out 1 = mean(B).
    wf[..256].fill(1.0 / 256.0);
    wf[256..512].fill(-1.0 / 256.0);
    wf[(3 + 2) * 256..(3 + 3) * 256].fill(1.0 / 256.0);
    let mut ws = vec![0f32; C * K * K];
    for a in 0..K {
        for b in 0..K {
            let centre = (1..K - 1).contains(&a) && (1..K - 1).contains(&b);
            ws[a * K + b] = if centre { SCORE_WEIGHT } else { -SCORE_WEIGHT };
        }
    }
    let graph = pb::GraphProto {
        name: "trunk".into(),
        node: vec![
            node(
                "Conv",
                &["image", "wf"],
                &["features"],
                vec![ints("kernel_shape", &[16, 16]), ints("strides", &[16, 16])],
            ),
            node(
                "Conv",
                &["features", "ws", "bs"],
                &["score"],
                vec![ints("kernel_shape", &[K as i64, K as i64])],
            ),
        ],
        initializer: vec![
            float_tensor("wf", &[C as i64, 3, 16, 16], wf),
            float_tensor("ws", &[1, C as i64, K as i64, K as i64], ws),
            float_tensor("bs", &[1], vec![SCORE_BIAS]),
        ],
        input: vec![dims_info("image", &[Ok(1), Ok(3), Err("H"), Err("W")])],
        output: vec![
            dims_info("features", &[Ok(1), Ok(C as i64), Err("h"), Err("w")]),
            dims_info("score", &[Ok(1), Ok(1), Err("sh"), Err("sw")]),
        ],
        ..Default::default()
    };
    model(graph)
}

/// The mask graph (symbolic N), with mask side `m` (the contract's M; tests break it on purpose).
pub fn mask_onnx_with(m: usize) -> Vec<u8> {
    let inputs = C * K * K;
    let mut w = vec![0f32; inputs * m * m];
    for u in 0..m {
        for v in 0..m {
            let (a, b) = (u * K / m, v * K / m);
            w[(a * K + b) * m * m + u * m + v] = 8.0;
        }
    }
    let graph = pb::GraphProto {
        name: "mask".into(),
        node: vec![
            node("Flatten", &["window"], &["flat"], vec![int("axis", 1)]),
            node("Gemm", &["flat", "w", "b"], &["logits"], vec![]),
            node("Reshape", &["logits", "shape"], &["mask"], vec![]),
        ],
        initializer: vec![
            float_tensor("w", &[inputs as i64, (m * m) as i64], w),
            float_tensor("b", &[(m * m) as i64], vec![0.0; m * m]),
            int_tensor("shape", vec![-1, 1, m as i64, m as i64]),
        ],
        input: vec![dims_info(
            "window",
            &[Err("N"), Ok(C as i64), Ok(K as i64), Ok(K as i64)],
        )],
        output: vec![dims_info(
            "mask",
            &[Err("N"), Ok(1), Ok(m as i64), Ok(m as i64)],
        )],
        ..Default::default()
    };
    model(graph)
}

/// The mask graph of the test model.
pub fn mask_onnx() -> Vec<u8> {
    mask_onnx_with(M)
}

/// The configuration matching the test graphs.
pub fn config(scales: Vec<f64>) -> NetConfig {
    NetConfig {
        preset: "test-red-squares".into(),
        window: WINDOW,
        feature_channels: C,
        mask_size: M,
        scales,
        refine_channels: 0,
        refine_hidden: 0,
        ..NetConfig::tiny()
    }
}

/// Writes a complete model directory.
pub fn write_model_dir(dir: &Path, scales: Vec<f64>) {
    std::fs::write(
        dir.join("config.json"),
        serde_json::to_vec_pretty(&config(scales)).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.join("trunk.onnx"), trunk_onnx()).unwrap();
    std::fs::write(dir.join("mask.onnx"), mask_onnx()).unwrap();
}

/// A green image with 32×32 red squares at the given top-left corners.
pub fn squares_image(width: u32, height: u32, corners: &[(u32, u32)]) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        let red = corners
            .iter()
            .any(|&(cx, cy)| (cx..cx + 32).contains(&x) && (cy..cy + 32).contains(&y));
        if red {
            image::Rgb([255, 0, 0])
        } else {
            image::Rgb([0, 255, 0])
        }
    })
}
