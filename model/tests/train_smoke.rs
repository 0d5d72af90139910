//! Training smoke tests on tiny synthetic data: the loss goes down, the model directory is
//! complete and loadable, and `--init` fine-tunes from it.

use std::sync::Arc;

use burn::tensor::{Device, Distribution, Tensor};
use commonfate_model::config::NetConfig;
use commonfate_model::data::{BatchKind, DataSource, Dataset, Sampler, SamplingConfig, synthetic};
use commonfate_model::loss::{MaskLoss, RslParams};
use commonfate_model::net::Net;
use commonfate_model::train::{
    DataManifest, LogEntry, OptimizerKind, RunOptions, TrainConfig, Trainer, files, load_config,
    load_net, train,
};

fn tiny_train(steps: usize, loss: MaskLoss) -> TrainConfig {
    TrainConfig {
        steps,
        batch: 8,
        lr: 0.05,
        optimizer: OptimizerKind::Sgd,
        warmup: 0,
        loss,
        ..TrainConfig::default()
    }
}

#[test]
fn loss_decreases_on_a_fixed_batch() {
    let dir = tempfile::tempdir().unwrap();
    synthetic::write_coco(dir.path(), 4, 80, 64, 11).unwrap();
    let set: Arc<dyn Dataset> = Arc::new(
        DataSource::Coco {
            dir: dir.path().into(),
        }
        .load()
        .unwrap(),
    );
    let cfg = NetConfig::tiny();
    let mut sampler = Sampler::new(set, &cfg, &SamplingConfig::default(), 3).unwrap();
    for (kind, loss, optimizer) in [
        (BatchKind::Score, MaskLoss::Ce, OptimizerKind::Sgd),
        (BatchKind::Mask, MaskLoss::Ce, OptimizerKind::Sgd),
        (
            BatchKind::Mask,
            MaskLoss::Rsl(RslParams::default()),
            OptimizerKind::Sgd,
        ),
        (BatchKind::Score, MaskLoss::Ce, OptimizerKind::Adamw),
        (BatchKind::Mask, MaskLoss::Ce, OptimizerKind::Adamw),
        (
            BatchKind::Mask,
            MaskLoss::Rsl(RslParams::default()),
            OptimizerKind::Adamw,
        ),
    ] {
        let batch = sampler.batch(kind, 8);
        let net = Net::new(&cfg, &Device::flex()).unwrap();
        let mut tc = tiny_train(40, loss);
        tc.optimizer = optimizer;
        tc.lr = match (optimizer, kind) {
            // With SGD the mask head (an FC to M² logits under a per-pixel mean loss) moves
            // slower than the score head at the same rate; a larger rate lets 40 steps show it.
            (OptimizerKind::Sgd, BatchKind::Mask) => 0.2,
            (OptimizerKind::Sgd, _) => 0.05,
            (OptimizerKind::Adamw, _) => 0.01,
        };
        let mut trainer = Trainer::new(net, &tc).unwrap();
        let losses: Vec<f64> = (0..40)
            .map(|_| trainer.step(&batch).unwrap().loss)
            .collect();
        let first = losses[..3].iter().sum::<f64>() / 3.0;
        let last = losses[37..].iter().sum::<f64>() / 3.0;
        assert!(
            last < 0.8 * first,
            "{kind:?} {loss:?} {optimizer:?}: {losses:?}"
        );
    }
}

#[test]
fn train_writes_a_loadable_model_dir_and_init_fine_tunes() {
    let data = tempfile::tempdir().unwrap();
    synthetic::write_coco(data.path(), 3, 64, 64, 5).unwrap();
    let set: Arc<dyn Dataset> = Arc::new(
        DataSource::Coco {
            dir: data.path().into(),
        }
        .load()
        .unwrap(),
    );
    let models = tempfile::tempdir().unwrap();
    let out = models.path().join("m1");
    let cfg = NetConfig::tiny();
    let mut seen = 0;
    let report = train(
        &cfg,
        &tiny_train(3, MaskLoss::Ce),
        set.clone(),
        &out,
        &RunOptions::default(),
        &mut |_| seen += 1,
    )
    .unwrap();
    assert_eq!(seen, 3);
    assert_eq!(report.log.len(), 3);
    for f in [
        files::CONFIG,
        files::WEIGHTS,
        files::TRAIN,
        files::LOG,
        files::DATA,
        "trunk.onnx",
        "mask.onnx",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert_eq!(load_config(&out).unwrap(), cfg);
    let log: Vec<LogEntry> = std::fs::read_to_string(out.join(files::LOG))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(log.len(), 3);
    assert_eq!(log[0].kind, BatchKind::Score);
    let manifest: DataManifest =
        serde_json::from_str(&std::fs::read_to_string(out.join(files::DATA)).unwrap()).unwrap();
    assert_eq!(manifest.samples, 24);
    assert_eq!(manifest.data.images, 3);

    // The saved weights are the exported ones: the loaded burn network and tract running
    // trunk.onnx give the same scores.
    let loaded = load_net(&out, &Device::flex()).unwrap();
    assert_eq!(loaded.parameters(), report.parameters);
    let image = Tensor::<4>::random(
        [1, 3, 48, 64],
        Distribution::Uniform(0.0, 1.0),
        &Device::flex(),
    );
    let pixels = image.to_data().try_to_vec::<f32>().unwrap();
    let burn_score = loaded
        .score_map(loaded.features(image))
        .to_data()
        .try_to_vec::<f32>()
        .unwrap();
    let tract_score = onnx::trunk_score(&out.join("trunk.onnx"), pixels, 48, 64);
    assert_eq!(tract_score.len(), burn_score.len());
    for (a, b) in burn_score.iter().zip(tract_score.iter()) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }

    // No leftovers next to the output, and an existing output is refused without force.
    let names: Vec<String> = std::fs::read_dir(models.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["m1".to_string()]);
    assert!(
        train(
            &cfg,
            &tiny_train(1, MaskLoss::Ce),
            set.clone(),
            &out,
            &RunOptions::default(),
            &mut |_| ()
        )
        .is_err()
    );

    // Fine-tune with a different preset requested: the init directory's config wins.
    let out2 = models.path().join("m2");
    let opts = RunOptions {
        init: Some(out.clone()),
        force: false,
    };
    train(
        &NetConfig::fast(),
        &tiny_train(2, MaskLoss::Rsl(RslParams::default())),
        set,
        &out2,
        &opts,
        &mut |_| (),
    )
    .unwrap();
    assert_eq!(load_config(&out2).unwrap(), cfg);
    let manifest: DataManifest =
        serde_json::from_str(&std::fs::read_to_string(out2.join(files::DATA)).unwrap()).unwrap();
    assert_eq!(manifest.init.as_deref(), Some(out.as_path()));
}

mod onnx {
    use tract_onnx::prelude::*;

    /// The `score` output of a trunk.onnx on one image.
    pub fn trunk_score(path: &std::path::Path, pixels: Vec<f32>, h: usize, w: usize) -> Vec<f32> {
        let trunk = tract_onnx::onnx()
            .model_for_path(path)
            .unwrap()
            .into_optimized()
            .unwrap()
            .into_runnable()
            .unwrap();
        let input = tract_ndarray::Array4::from_shape_vec((1, 3, h, w), pixels).unwrap();
        let res = trunk.run(tvec!(Tensor::from(input).into())).unwrap();
        res[1]
            .try_as_plain_ram()
            .unwrap()
            .as_slice::<f32>()
            .unwrap()
            .to_vec()
    }
}
