//! The tract runtime on hand-built contract graphs: loading, validation against the config,
//! output layout, plan caching, thread counts and bad input.

mod common;

use common::{C, K, M, SCORE_BIAS, SCORE_WEIGHT};
use commonfate_model::runtime::{ModelRuntime, RuntimeError, RuntimeOptions, TrunkInput};

fn runtime(threads: usize) -> ModelRuntime {
    ModelRuntime::from_parts(
        common::config(vec![1.0]),
        &common::trunk_onnx(),
        &common::mask_onnx(),
        &RuntimeOptions { threads },
    )
    .unwrap()
}

/// A deterministic pseudo-random CHW image in [0, 1].
fn noise(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

#[test]
fn loads_a_model_directory() {
    let dir = tempfile::tempdir().unwrap();
    common::write_model_dir(dir.path(), vec![0.5, 1.0]);
    let rt = ModelRuntime::load(dir.path(), &RuntimeOptions::default()).unwrap();
    let g = rt.geometry();
    assert_eq!(
        (g.window, g.stride, g.cells, g.channels, g.mask_size),
        (64, 16, K, C, M)
    );
    assert_eq!(g.scales, vec![0.5, 1.0]);
}

#[test]
fn trunk_outputs_follow_the_contract_layout() {
    let rt = runtime(1);
    let (h, w) = (96, 128);
    let img = noise(3 * h * w, 7);
    let out = rt.run_trunk(&img, h, w).unwrap();
    assert_eq!((out.channels, out.fh, out.fw), (C, h / 16, w / 16));
    assert_eq!((out.sh, out.sw), (h / 16 - K + 1, w / 16 - K + 1));
    // Independent computation of channel 0 (mean R − G per 16×16 cell) and the score conv.
    let plane = h * w;
    let mut cell = vec![0f32; out.fh * out.fw];
    for i in 0..out.fh {
        for j in 0..out.fw {
            let mut s = 0f32;
            for y in 16 * i..16 * i + 16 {
                for x in 16 * j..16 * j + 16 {
                    s += img[y * w + x] - img[plane + y * w + x];
                }
            }
            cell[i * out.fw + j] = s / 256.0;
            assert!((out.features[i * out.fw + j] - s / 256.0).abs() < 1e-5);
        }
    }
    for i in 0..out.sh {
        for j in 0..out.sw {
            let mut s = SCORE_BIAS;
            for a in 0..K {
                for b in 0..K {
                    let centre = (1..K - 1).contains(&a) && (1..K - 1).contains(&b);
                    let w = if centre { SCORE_WEIGHT } else { -SCORE_WEIGHT };
                    s += w * cell[(i + a) * out.fw + j + b];
                }
            }
            assert!(
                (out.score[i * out.sw + j] - s).abs() < 1e-4,
                "score[{i},{j}]"
            );
        }
    }
}

#[test]
fn plans_are_cached_per_size_and_threads_agree() {
    let one = runtime(1);
    let two = runtime(2);
    for (h, w) in [(64, 64), (96, 128), (64, 64), (128, 96)] {
        let img = noise(3 * h * w, (h * w) as u64);
        let a = one.run_trunk(&img, h, w).unwrap();
        let b = two.run_trunk(&img, h, w).unwrap();
        assert_eq!(a.score.len(), b.score.len());
        for (x, y) in a
            .score
            .iter()
            .zip(&b.score)
            .chain(a.features.iter().zip(&b.features))
        {
            assert!((x - y).abs() < 1e-5);
        }
    }
    assert_eq!(one.cached_trunk_plans(), 3);
}

#[test]
fn mask_head_pads_batches_and_keeps_order() {
    let rt = runtime(2);
    let per = C * K * K;
    let n = 5;
    let windows = noise(n * per, 3);
    let out = rt.run_mask(&windows, &[], n, 4).unwrap();
    assert_eq!(out.len(), n * M * M);
    for i in 0..n {
        for u in 0..M {
            for v in 0..M {
                let (a, b) = (u * K / M, v * K / M);
                let want = 8.0 * windows[i * per + a * K + b];
                assert!((out[(i * M + u) * M + v] - want).abs() < 1e-4);
            }
        }
    }
    assert!(rt.run_mask(&[], &[], 0, 4).unwrap().is_empty());
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let rt = runtime(1);
    assert!(matches!(
        rt.run_trunk(&[0.0; 10], 64, 64),
        Err(RuntimeError::Input(_))
    ));
    assert!(matches!(
        rt.run_trunk(&vec![0.0; 3 * 64 * 70], 64, 70),
        Err(RuntimeError::Input(_))
    ));
    assert!(matches!(
        rt.run_trunk(&vec![0.0; 3 * 32 * 64], 32, 64),
        Err(RuntimeError::Input(_))
    ));
    assert!(matches!(
        rt.run_mask(&[0.0; 3], &[], 1, 1),
        Err(RuntimeError::Input(_))
    ));
}

/// Asserts that `err` is a graph error about `file`.
fn assert_graph_error(err: &RuntimeError, file: &str) {
    assert!(
        matches!(err, RuntimeError::Graph { file: f, .. } if *f == file),
        "{err}"
    );
}

#[test]
fn broken_models_are_rejected_at_load() {
    let opts = RuntimeOptions { threads: 1 };
    let cfg = common::config(vec![1.0]);
    let trunk = common::trunk_onnx();
    let mask = common::mask_onnx();
    // Corrupt bytes.
    let err = ModelRuntime::from_parts(cfg.clone(), b"not an onnx file", &mask, &opts).unwrap_err();
    assert_graph_error(&err, "trunk.onnx");
    // Config disagreeing with the graphs.
    let wrong_c = commonfate_model::config::NetConfig {
        feature_channels: 3,
        ..cfg.clone()
    };
    assert!(matches!(
        ModelRuntime::from_parts(wrong_c, &trunk, &mask, &opts),
        Err(RuntimeError::Graph { .. })
    ));
    let wrong_m = commonfate_model::config::NetConfig {
        mask_size: 16,
        ..cfg.clone()
    };
    assert!(matches!(
        ModelRuntime::from_parts(wrong_m, &trunk, &mask, &opts),
        Err(RuntimeError::Graph { .. })
    ));
    let err = ModelRuntime::from_parts(cfg.clone(), &trunk, &common::mask_onnx_with(4), &opts)
        .unwrap_err();
    assert_graph_error(&err, "mask.onnx");
    // A config asking for mask refinement against graphs without `fine`.
    let wants_fine = commonfate_model::config::NetConfig {
        refine_channels: 4,
        refine_hidden: 4,
        mask_size: 4 * cfg.cells(),
        ..cfg.clone()
    };
    let err = ModelRuntime::from_parts(wants_fine, &trunk, &mask, &opts).unwrap_err();
    assert_graph_error(&err, "trunk.onnx");
    // Swapped graphs.
    assert!(ModelRuntime::from_parts(cfg.clone(), &mask, &trunk, &opts).is_err());
    let bad_scales = commonfate_model::config::NetConfig {
        scales: vec![],
        ..cfg
    };
    assert!(matches!(
        ModelRuntime::from_parts(bad_scales, &trunk, &mask, &opts),
        Err(RuntimeError::Config(_))
    ));
    // Missing files.
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        ModelRuntime::load(dir.path(), &opts),
        Err(RuntimeError::Io { .. })
    ));
    std::fs::write(dir.path().join("config.json"), b"{").unwrap();
    assert!(matches!(
        ModelRuntime::load(dir.path(), &opts),
        Err(RuntimeError::Config(_))
    ));
}

#[test]
fn several_scales_at_once_match_one_at_a_time_in_input_order() {
    // Sizes out of area order, so the largest-first schedule differs from the input order;
    // a bad size among them fails the whole call with that input's error.
    let sizes = [(64, 80), (128, 144), (96, 96), (80, 160), (64, 64)];
    let images: Vec<Vec<f32>> = sizes
        .iter()
        .enumerate()
        .map(|(i, &(h, w))| noise(3 * h * w, 100 + i as u64))
        .collect();
    let inputs: Vec<TrunkInput<'_>> = sizes
        .iter()
        .zip(&images)
        .map(|(&(height, width), chw)| TrunkInput { chw, height, width })
        .collect();
    let sequential = runtime(1);
    for threads in [2, 3] {
        let rt = runtime(threads);
        let outs = rt.run_trunks(&inputs).unwrap();
        assert_eq!(outs.len(), sizes.len());
        for ((out, ms), (input, &(h, w))) in outs.iter().zip(inputs.iter().zip(&sizes)) {
            assert!(*ms >= 0.0);
            assert_eq!((out.fh, out.fw), (h / 16, w / 16));
            let want = sequential.run_trunk(input.chw, h, w).unwrap();
            assert_eq!(out.features, want.features, "{h}×{w} at {threads} threads");
            assert_eq!(out.score, want.score, "{h}×{w} at {threads} threads");
        }
        let mut bad = inputs.clone();
        bad[2].height = 90;
        assert!(matches!(rt.run_trunks(&bad), Err(RuntimeError::Input(_))));
    }
}
