//! Weight averaging: one network whose every float tensor (weights, biases, and batch norm's
//! running statistics) is the mean of the same tensor in several networks of one
//! configuration. Averaging networks fine-tuned from a common ancestor (a "model soup", or
//! the versions of one chain) gives a model that depends less on where each run's last
//! steps happened to land.

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::ModelError;
use crate::net::Net;
use crate::train::{
    DataManifest, TrainConfig, load_config, load_net, read_json, save_model_dir, write_json,
};

/// File of an averaged model directory that names the models it averages.
pub const SOURCES_FILE: &str = "averaged.json";

/// What `averaged.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Averaged {
    /// The model directories averaged, in the order given.
    pub sources: Vec<PathBuf>,
}

/// Sums every float tensor of the networks it visits, in visit order.
struct Summer {
    sums: Vec<(Vec<f32>, Vec<usize>)>,
    index: usize,
    error: Option<String>,
}

impl ModuleVisitor for Summer {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let dims = t.dims().to_vec();
        let values = match t.into_data().convert::<f32>().try_to_vec::<f32>() {
            Ok(v) => v,
            Err(e) => {
                self.error.get_or_insert(format!("{e:?}"));
                return;
            }
        };
        match self.sums.get_mut(self.index) {
            None => self.sums.push((values, dims)),
            Some((sum, sum_dims)) if *sum_dims == dims => {
                sum.iter_mut().zip(&values).for_each(|(s, v)| *s += v);
            }
            Some((_, sum_dims)) => {
                self.error.get_or_insert(format!(
                    "tensor {} has shape {dims:?} in one network and {sum_dims:?} in another",
                    self.index
                ));
            }
        }
        self.index += 1;
    }
}

/// Replaces every float tensor, in visit order, by the mean.
struct Replacer {
    means: std::vec::IntoIter<(Vec<f32>, Vec<usize>)>,
}

impl ModuleMapper for Replacer {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (values, dims) = self.means.next().expect("the summer visited every tensor");
        param.map(move |t| {
            let grad = t.is_require_grad();
            Tensor::<D>::from_data(TensorData::new(values, dims), &t.device())
                .set_require_grad(grad)
        })
    }
}

/// The network whose every float tensor is the mean of that tensor over `nets`. The nets
/// must share one configuration (the caller checks it; a shape mismatch is an error).
pub fn average(nets: Vec<Net>) -> Result<Net, ModelError> {
    let n = nets.len();
    if n == 0 {
        return Err(ModelError::Config(
            "averaging needs at least one network".into(),
        ));
    }
    let mut summer = Summer {
        sums: Vec::new(),
        index: 0,
        error: None,
    };
    let mut tensors = None;
    for net in &nets {
        summer.index = 0;
        net.visit(&mut summer);
        if let Some(e) = summer.error.take() {
            return Err(ModelError::Config(format!(
                "cannot average the networks: {e}"
            )));
        }
        match tensors {
            None => tensors = Some(summer.index),
            Some(t) if t != summer.index => {
                return Err(ModelError::Config(format!(
                    "cannot average the networks: one has {t} tensors, another {}",
                    summer.index
                )));
            }
            Some(_) => {}
        }
    }
    let scale = 1.0 / n as f32;
    let means: Vec<_> = summer
        .sums
        .into_iter()
        .map(|(mut v, dims)| {
            v.iter_mut().for_each(|x| *x *= scale);
            (v, dims)
        })
        .collect();
    let first = nets.into_iter().next().expect("n > 0");
    Ok(first.map(&mut Replacer {
        means: means.into_iter(),
    }))
}

/// Averages the model directories `sources` (one network configuration) into the model
/// directory `out`: weights, ONNX graphs, the first source's config and training config,
/// the last source's data manifest, and `averaged.json` naming the sources.
pub fn average_dirs(sources: &[PathBuf], out: &Path) -> Result<(), ModelError> {
    let Some(first) = sources.first() else {
        return Err(ModelError::Config(
            "averaging needs at least one model".into(),
        ));
    };
    let cfg = load_config(first)?;
    for dir in &sources[1..] {
        if load_config(dir)? != cfg {
            return Err(ModelError::Config(format!(
                "{} has another network configuration than {}; only models of one \
                 configuration can be averaged",
                dir.display(),
                first.display()
            )));
        }
    }
    let device = Device::flex();
    let nets = sources
        .iter()
        .map(|d| load_net(d, &device))
        .collect::<Result<Vec<_>, _>>()?;
    let net = average(nets)?;
    let train: TrainConfig = read_json(&first.join(crate::train::files::TRAIN))?;
    let last = sources.last().expect("not empty");
    let manifest: DataManifest = read_json(&last.join(crate::train::files::DATA))?;
    save_model_dir(out, &net, &train, &manifest, &[])?;
    let record = Averaged {
        sources: sources.to_vec(),
    };
    write_json(&out.join(SOURCES_FILE), &record)
}

/// Average the weights of several model directories of one network configuration (versions
/// of one chain, or fine-tunings of one model) into a new model directory.
#[derive(Debug, Clone, clap::Args)]
pub struct AverageArgs {
    /// A model directory to average; give two or more.
    #[arg(long = "model", required = true, num_args = 1)]
    pub models: Vec<PathBuf>,
    /// Model directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out if it exists.
    #[arg(long)]
    pub force: bool,
}

/// `commonfate average`: writes the averaged model to a sibling of `--out` and renames it
/// into place, so a failure leaves no half-written model directory.
pub fn run(args: AverageArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    if args.models.len() < 2 {
        anyhow::bail!("give at least two --model directories to average");
    }
    if args.out.exists() && !args.force {
        anyhow::bail!("{} exists (use --force to replace it)", args.out.display());
    }
    let name = args
        .out
        .file_name()
        .with_context(|| format!("--out {} has no file name", args.out.display()))?;
    let tmp = args
        .out
        .with_file_name(format!(".{}.partial", name.to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    if let Err(e) = average_dirs(&args.models, &tmp) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e.into());
    }
    if args.out.exists() {
        std::fs::remove_dir_all(&args.out)
            .with_context(|| format!("removing {}", args.out.display()))?;
    }
    std::fs::rename(&tmp, &args.out)
        .with_context(|| format!("moving {} to {}", tmp.display(), args.out.display()))?;
    println!(
        "averaged {} models into {}",
        args.models.len(),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::NetConfig;

    fn floats(net: &Net) -> Vec<Vec<f32>> {
        let mut s = Summer {
            sums: Vec::new(),
            index: 0,
            error: None,
        };
        net.visit(&mut s);
        s.sums.into_iter().map(|(v, _)| v).collect()
    }

    #[test]
    fn the_average_is_the_mean_of_every_tensor_running_statistics_included() {
        let cfg = NetConfig::tiny();
        let device = Device::flex();
        device.seed(1);
        let a = Net::new(&cfg, &device).unwrap();
        device.seed(2);
        let b = Net::new(&cfg, &device).unwrap();
        let (fa, fb) = (floats(&a), floats(&b));
        assert_ne!(fa, fb, "two seeds give two networks");
        let avg = floats(&average(vec![a.clone(), b]).unwrap());
        assert_eq!(avg.len(), fa.len());
        for ((m, x), y) in avg.iter().zip(&fa).zip(&fb) {
            for ((m, x), y) in m.iter().zip(x).zip(y) {
                assert!((m - (x + y) / 2.0).abs() <= 1e-6 * (1.0 + x.abs() + y.abs()));
            }
        }
        // The average of one network is that network.
        assert_eq!(floats(&average(vec![a]).unwrap()), fa);
    }

    #[test]
    fn models_of_two_configurations_are_refused_and_nothing_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let tiny = NetConfig::tiny();
        let mut wider = tiny.clone();
        wider.mask_hidden += 4;
        crate::train::write_untrained(&dir.path().join("a"), &tiny, 1).unwrap();
        crate::train::write_untrained(&dir.path().join("b"), &wider, 1).unwrap();
        let out = dir.path().join("soup");
        let err = average_dirs(&[dir.path().join("a"), dir.path().join("b")], &out).unwrap_err();
        assert!(err.to_string().contains("configuration"), "{err}");
        assert!(!out.exists());
    }
}
