//! The runtime and the proposal engine on a model directory written by the real exporter
//! (tiny config, random weights): outputs agree with the burn network, and proposals come out.

use burn::tensor::{Device, Distribution, Tensor};
use commonfate_model::config::NetConfig;
use commonfate_model::export::export_onnx;
use commonfate_model::export::max_abs_diff;
use commonfate_model::net::Net;
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::{ModelRuntime, RuntimeOptions};

#[test]
fn runtime_matches_burn_on_an_exported_model_dir() {
    let cfg = NetConfig {
        scales: vec![0.75, 1.0, 1.5],
        ..NetConfig::tiny()
    };
    let device = Device::flex();
    let net = Net::new(&cfg, &device).unwrap();
    let dir = tempfile::tempdir().unwrap();
    export_onnx(&net, dir.path()).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_vec(&cfg).unwrap(),
    )
    .unwrap();

    let rt = ModelRuntime::load(dir.path(), &RuntimeOptions { threads: 2 }).unwrap();
    assert_eq!(rt.geometry().cells, cfg.cells());
    for (h, w) in [(64usize, 96usize), (48, 32)] {
        let image = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let pixels = image.to_data().try_to_vec::<f32>().unwrap();
        let (features, fine) = net.trunk(image, true);
        let score = net.score_map(features.clone());
        let out = rt.run_trunk(&pixels, h, w).unwrap();
        let fine = fine.expect("tiny refines its masks");
        assert_eq!(out.fine_channels, cfg.refine_channels);
        let dfine = max_abs_diff(&out.fine, &fine.to_data().try_to_vec::<f32>().unwrap());
        assert!(dfine <= 1e-4, "fine {dfine}");
        assert_eq!([1, out.channels, out.fh, out.fw], features.dims());
        assert_eq!([1, 1, out.sh, out.sw], score.dims());
        let df = max_abs_diff(
            &out.features,
            &features.to_data().try_to_vec::<f32>().unwrap(),
        );
        let ds = max_abs_diff(&out.score, &score.to_data().try_to_vec::<f32>().unwrap());
        assert!(df <= 1e-4 && ds <= 1e-4, "features {df}, score {ds}");
    }
    let (c, k, m) = (cfg.feature_channels, cfg.cells(), cfg.mask_size);
    let windows = Tensor::<4>::random([3, c, k, k], Distribution::Uniform(0.0, 2.0), &device);
    let flat = windows.to_data().try_to_vec::<f32>().unwrap();
    let f = cfg.refine_channels;
    let fine = Tensor::<4>::random([3, f, m, m], Distribution::Uniform(0.0, 2.0), &device);
    let fine_flat = fine.to_data().try_to_vec::<f32>().unwrap();
    let want = net
        .mask(windows, Some(fine))
        .to_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!(
        rt.run_mask(&flat, &[], 3, 8).is_err(),
        "a refining head needs the fine features"
    );
    let got = rt.run_mask(&flat, &fine_flat, 3, 8).unwrap();
    assert_eq!(got.len(), 3 * m * m);
    assert!(max_abs_diff(&got, &want) <= 1e-4);

    // The engine runs end to end at the configured scales on an odd-sized image.
    let engine = ProposalEngine::new(rt);
    let img = image::RgbImage::from_fn(70, 45, |x, y| {
        image::Rgb([(x * 3) as u8, (y * 5) as u8, ((x + y) * 2) as u8])
    });
    let opts = ProposalOptions {
        max_area_frac: 1.0,
        min_area: 1,
        ..ProposalOptions::default()
    };
    let set = engine.propose(&img, &opts).unwrap();
    assert_eq!(set.timings.trunk_ms.len(), 3);
    assert!(set.timings.windows_scored > 0);
    assert!(set.proposals.windows(2).all(|p| p[0].score >= p[1].score));
    for p in &set.proposals {
        assert_eq!((p.mask.width(), p.mask.height()), (70, 45));
        assert_eq!(p.mask.area(), p.area);
    }
}
