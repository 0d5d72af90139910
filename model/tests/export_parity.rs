//! Parity of the exported ONNX graphs (run by tract) with the burn network they came from.

use std::sync::Arc;

use burn::tensor::{Device, Distribution, Tensor};
use commonfate_model::backend::TrainBackend;
use commonfate_model::config::NetConfig;
use commonfate_model::data::{BatchKind, Sampler, SamplingConfig, TrainImage, TrainSet, synthetic};
use commonfate_model::export::{MASK_FILE, TRUNK_FILE, export_onnx, max_abs_diff};
use commonfate_model::net::Net;
use commonfate_model::train::{TrainConfig, Trainer};
use rand::SeedableRng;
use tract_onnx::prelude::{Framework, InferenceModelExt, IntoRunnable, tract_ndarray, tvec};

fn values(v: &tract_onnx::prelude::TValue) -> Vec<f32> {
    v.try_as_plain_ram()
        .unwrap()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

/// A tiny network with non-trivial weights and batch-norm statistics (a few training steps
/// on `backend`), on the Flex device.
fn trained_tiny(cfg: NetConfig, backend: TrainBackend) -> Net {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let images = (0..3)
        .map(|i| {
            let (img, masks) = synthetic::image(80, 64, 2, &mut rng);
            TrainImage::new(format!("{i}"), img, &masks)
        })
        .collect();
    let set = Arc::new(TrainSet::from_images("parity", images));
    let mut sampler = Sampler::new(set, &cfg, &SamplingConfig::default(), 7).unwrap();
    let net = Net::new(&cfg, &Device::flex()).unwrap();
    let train = TrainConfig {
        lr: 0.01,
        warmup: 0,
        backend,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(net, &train).unwrap();
    for kind in [BatchKind::Score, BatchKind::Mask, BatchKind::Score] {
        trainer.step(&sampler.batch(kind, 8)).unwrap();
    }
    trainer.finish().unwrap()
}

#[test]
fn tract_runs_the_exported_graphs_like_burn() {
    // tiny refines its masks with the stride-4 `fine` features.
    assert!(NetConfig::tiny().refine_channels > 0);
    check_parity(NetConfig::tiny(), TrainBackend::Flex);
}

/// A network trained on LibTorch exports graphs that tract runs like burn (the twin's own
/// agreement with burn is tested in `torch_train`).
#[cfg(feature = "tch")]
#[test]
fn graphs_of_a_network_trained_on_libtorch_match_too() {
    let before = Net::new(&NetConfig::tiny(), &Device::flex()).unwrap();
    let net = check_parity(NetConfig::tiny(), TrainBackend::Tch);
    // Training changed the weights (they came back from LibTorch).
    let w = |n: &Net| {
        n.mask_fc1
            .weight
            .val()
            .to_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    assert_ne!(w(&before), w(&net));
}

#[test]
fn a_backend_the_build_lacks_is_refused_before_training() {
    let train = TrainConfig {
        backend: TrainBackend::Tch,
        ..TrainConfig::default()
    };
    let net = Net::new(&NetConfig::tiny(), &Device::flex()).unwrap();
    let made = Trainer::new(net, &train);
    assert_eq!(made.is_ok(), cfg!(feature = "tch"));
    if let Err(e) = made {
        assert!(e.to_string().contains("--features tch"), "{e}");
    }
}

#[test]
fn tract_runs_the_exported_graphs_like_burn_without_refinement() {
    check_parity(
        NetConfig {
            refine_channels: 0,
            refine_hidden: 0,
            ..NetConfig::tiny()
        },
        TrainBackend::Flex,
    );
}

/// Checks the exported graphs of a tiny network trained on `backend` against burn on Flex;
/// returns the network.
fn check_parity(cfg: NetConfig, backend: TrainBackend) -> Net {
    let net = trained_tiny(cfg, backend);
    let cfg = net.config().clone();
    let refine = cfg.refine_channels > 0;
    let dir = tempfile::tempdir().unwrap();
    export_onnx(&net, dir.path()).unwrap();

    let trunk = tract_onnx::onnx()
        .model_for_path(dir.path().join(TRUNK_FILE))
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let mask = tract_onnx::onnx()
        .model_for_path(dir.path().join(MASK_FILE))
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();

    let device = Device::flex();
    // Two image sizes through the same symbolic-size graph, one not square.
    for (h, w) in [(64usize, 80usize), (48, 48)] {
        let image = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let pixels = image.to_data().try_to_vec::<f32>().unwrap();
        let (features, fine) = net.trunk(image, true);
        assert_eq!(fine.is_some(), refine);
        let score = net.score_map(features.clone());
        let burn_f = features.to_data().try_to_vec::<f32>().unwrap();
        let burn_s = score.to_data().try_to_vec::<f32>().unwrap();

        let input = tract_ndarray::Array4::from_shape_vec((1, 3, h, w), pixels).unwrap();
        let out = trunk
            .run(tvec!(tract_onnx::prelude::Tensor::from(input).into()))
            .unwrap();
        assert_eq!(out.len(), if refine { 3 } else { 2 });
        if let Some(fine) = fine {
            assert_eq!(out[2].shape(), fine.dims().as_slice());
            assert_eq!(fine.dims(), [1, cfg.refine_channels, h / 4, w / 4]);
            let burn = fine.to_data().try_to_vec::<f32>().unwrap();
            let d = max_abs_diff(&burn, &values(&out[2]));
            assert!(d <= 1e-4, "fine differs by {d}");
        }
        assert_eq!(out[0].shape(), features.dims().as_slice());
        assert_eq!(out[1].shape(), score.dims().as_slice());
        let df = max_abs_diff(&burn_f, &values(&out[0]));
        let ds = max_abs_diff(&burn_s, &values(&out[1]));
        assert!(df <= 1e-4, "features differ by {df}");
        assert!(ds <= 1e-4, "score differs by {ds}");
    }

    // The mask head on a batch of three windows.
    let k = cfg.cells();
    let windows = Tensor::<4>::random(
        [3, cfg.feature_channels, k, k],
        Distribution::Uniform(0.0, 2.0),
        &device,
    );
    let window_values = windows.to_data().try_to_vec::<f32>().unwrap();
    let (m, f) = (cfg.mask_size, cfg.refine_channels);
    let fine =
        refine.then(|| Tensor::<4>::random([3, f, m, m], Distribution::Uniform(0.0, 2.0), &device));
    let fine_values = fine
        .as_ref()
        .map(|t| t.to_data().try_to_vec::<f32>().unwrap());
    let burn_m = net
        .mask(windows, fine)
        .to_data()
        .try_to_vec::<f32>()
        .unwrap();
    let input =
        tract_ndarray::Array4::from_shape_vec((3, cfg.feature_channels, k, k), window_values)
            .unwrap();
    let mut inputs = tvec!(tract_onnx::prelude::Tensor::from(input).into());
    if let Some(v) = fine_values {
        let t = tract_ndarray::Array4::from_shape_vec((3, f, m, m), v).unwrap();
        inputs.push(tract_onnx::prelude::Tensor::from(t).into());
    }
    let out = mask.run(inputs).unwrap();
    assert_eq!(out[0].shape(), &[3, 1, cfg.mask_size, cfg.mask_size]);
    let dm = max_abs_diff(&burn_m, &values(&out[0]));
    assert!(dm <= 1e-4, "mask differs by {dm}");
    net
}
