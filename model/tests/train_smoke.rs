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

/// A synthetic COCO set of `images` `w`×`h` images written to a temporary directory (kept
/// alive by the returned guard) and loaded.
fn synthetic_set(
    images: usize,
    w: u32,
    h: u32,
    seed: u64,
) -> (tempfile::TempDir, Arc<dyn Dataset>) {
    let dir = tempfile::tempdir().unwrap();
    synthetic::write_coco(dir.path(), images, w, h, seed).unwrap();
    let set = DataSource::Coco {
        dir: dir.path().into(),
    }
    .load()
    .unwrap();
    (dir, Arc::new(set))
}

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
    let (_dir, set) = synthetic_set(4, 80, 64, 11);
    let cfg = NetConfig::tiny();
    // The optimizers are under test here, not the data: without copy-paste's random textures
    // the fixed batch is the plain one the step sizes below were chosen for.
    let sampling = SamplingConfig {
        paste: 0.0,
        ..SamplingConfig::default()
    };
    let mut sampler = Sampler::new(set, &cfg, &sampling, 3).unwrap();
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
    let (_data, set) = synthetic_set(3, 64, 64, 5);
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

#[test]
fn sharded_steps_keep_the_batch_norm_statistics() {
    // burn keeps a batch norm's running statistics per thread and folds a thread's update in
    // when that thread comes back: shards on fresh threads every step would leave them at
    // their initial values (and the exported model useless). The sharded trainer's running
    // mean after 15 steps must be the single-threaded one's, up to the shards' own batch
    // statistics.
    let (_dir, set) = synthetic_set(4, 80, 64, 12);
    let cfg = NetConfig::tiny();
    let mut sampler = Sampler::new(set, &cfg, &SamplingConfig::default(), 5).unwrap();
    let batch = sampler.batch(BatchKind::Score, 16);
    let net = Net::new(&cfg, &Device::flex()).unwrap();
    let stats = |threads: usize| {
        let tc = TrainConfig {
            threads,
            lr: 1e-4,
            ..tiny_train(15, MaskLoss::Ce)
        };
        let mut trainer = Trainer::new(net.clone(), &tc).unwrap();
        for _ in 0..15 {
            trainer.step(&batch).unwrap();
        }
        let mean = trainer.finish().unwrap().stem.bn.running_mean.value();
        mean.into_data().try_to_vec::<f32>().unwrap()
    };
    let one = stats(1);
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!(norm(&one) > 1e-3, "the running mean moved: {one:?}");
    for threads in [2, 3] {
        let got = stats(threads);
        let ratio = norm(&got) / norm(&one);
        assert!(
            (0.8..1.25).contains(&ratio),
            "{threads} threads: running mean {got:?} against {one:?}"
        );
    }
}

#[test]
fn a_time_budget_ends_the_run_and_drives_the_schedule() {
    let tc = TrainConfig {
        steps: 1000,
        warmup: 10,
        max_seconds: Some(60.0),
        ..TrainConfig::default()
    };
    // By steps, step 100 of 1000 is before the first milestone; 70 % of the clock is past it.
    assert_eq!(tc.lr_at(100), tc.lr);
    assert!((tc.lr_at_progress(100, 0.7) - tc.lr * 0.1).abs() < 1e-12);
    assert!((tc.lr_at_progress(100, 0.9) - tc.lr * 0.01).abs() < 1e-12);
    assert!(
        tc.lr_at_progress(0, 0.9) < tc.lr * 0.01,
        "warm-up still applies"
    );
    for bad in [0.0, -1.0, f64::NAN] {
        let t = TrainConfig {
            max_seconds: Some(bad),
            ..TrainConfig::default()
        };
        assert!(t.validate().is_err(), "{bad}");
    }

    // A budget far shorter than the steps stops the run early; the model directory says how
    // many steps were taken.
    let (_data, set) = synthetic_set(3, 64, 64, 6);
    let models = tempfile::tempdir().unwrap();
    let out = models.path().join("budget");
    let cfg = TrainConfig {
        max_seconds: Some(1.0),
        ..tiny_train(1_000_000, MaskLoss::Ce)
    };
    let report = train(
        &NetConfig::tiny(),
        &cfg,
        set,
        &out,
        &RunOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    let steps = report.log.len();
    assert!(steps > 0 && steps < 1_000_000, "{steps} steps");
    assert!(report.seconds < 30.0, "{} s", report.seconds);
    let last = report.log.last().unwrap();
    assert!(
        last.lr < cfg.lr * 0.2,
        "the schedule followed the clock: {}",
        last.lr
    );
    let manifest: DataManifest =
        serde_json::from_str(&std::fs::read_to_string(out.join(files::DATA)).unwrap()).unwrap();
    assert_eq!(manifest.steps, steps);
    assert_eq!(manifest.samples, steps * cfg.batch);
    let written: TrainConfig =
        serde_json::from_str(&std::fs::read_to_string(out.join(files::TRAIN)).unwrap()).unwrap();
    assert_eq!(written.steps, steps);
    assert_eq!(written.max_seconds, Some(1.0));
}

#[test]
fn the_robust_set_loss_can_start_after_a_cross_entropy_share() {
    let (_dir, set) = synthetic_set(4, 80, 64, 12);
    let cfg = NetConfig::tiny();
    let mut sampler = Sampler::new(set, &cfg, &SamplingConfig::default(), 8).unwrap();
    let batch = sampler.batch(BatchKind::Mask, 8);
    let tc = TrainConfig {
        rsl_after: 0.5,
        ..tiny_train(8, MaskLoss::Rsl(RslParams::default()))
    };
    let mut trainer = Trainer::new(Net::new(&cfg, &Device::flex()).unwrap(), &tc).unwrap();
    // Only robust-set-loss steps run the latent-target search and report how often it met b.
    let searched: Vec<bool> = (0..8)
        .map(|_| trainer.step(&batch).unwrap().rsl_satisfied.is_some())
        .collect();
    assert_eq!(
        searched,
        [false, false, false, false, true, true, true, true]
    );

    for (loss, after) in [
        (MaskLoss::Rsl(RslParams::default()), 1.0),
        (MaskLoss::Rsl(RslParams::default()), -0.1),
        (MaskLoss::Rsl(RslParams::default()), f64::NAN),
        (MaskLoss::Ce, 0.5),
    ] {
        let t = TrainConfig {
            rsl_after: after,
            loss,
            ..TrainConfig::default()
        };
        assert!(t.validate().is_err(), "{loss:?} {after}");
    }
}
