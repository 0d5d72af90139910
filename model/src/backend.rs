//! Where training computes. Two backends share one network definition, one training loop
//! and one model-directory format:
//!
//! - `flex`: burn's pure-Rust CPU backend. Always built; the default of a plain build.
//! - `tch`: LibTorch, through the `tch` crate: PyTorch's own CPU kernels and autograd
//!   (`torch_train.rs`). Built only with the `tch` cargo feature, against the libtorch
//!   inside an installed PyPI `torch` wheel (`pip install torch==2.9.0`, then
//!   `LIBTORCH_USE_PYTORCH=1 cargo build --release --features tch`); such a build trains on
//!   it by default. A binary built this way needs that torch installation at run time too
//!   (it links `libtorch*.so` from the wheel).
//!
//! Both start from and end as the same burn network, saved and exported the same way; serving
//! never uses either (it runs the exported ONNX graphs in tract).

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// The backend a [`crate::train::Trainer`] computes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TrainBackend {
    /// burn's Flex CPU backend (pure Rust).
    Flex,
    /// LibTorch (PyTorch's kernels and autograd) on the CPU; needs a build with the `tch`
    /// feature.
    Tch,
}

impl TrainBackend {
    /// Whether this build can train on the backend.
    pub const fn available(self) -> bool {
        match self {
            Self::Flex => true,
            Self::Tch => cfg!(feature = "tch"),
        }
    }

    /// The fastest backend this build has: LibTorch when built in, else Flex.
    pub const fn best() -> Self {
        if cfg!(feature = "tch") {
            Self::Tch
        } else {
            Self::Flex
        }
    }

    /// What a `train.json` written before the choice existed was trained on.
    pub const fn legacy() -> Self {
        Self::Flex
    }

    /// Its name on the command line and in `train.json`.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Flex => "flex",
            Self::Tch => "tch",
        }
    }

    /// Refuses a backend this build does not have, saying how to get it.
    pub fn check(self) -> Result<(), ModelError> {
        if self.available() {
            Ok(())
        } else {
            Err(ModelError::Config(format!(
                "this build has no {} backend: install PyTorch (`pip install torch==2.9.0`) \
                 and rebuild with `LIBTORCH_USE_PYTORCH=1 cargo build --release --features tch`",
                self.name()
            )))
        }
    }

    /// A one-line description for progress output, e.g. "tch (LibTorch, CPU, 2 threads)".
    pub fn describe(self, threads: usize) -> String {
        match self {
            Self::Flex => format!("flex (burn's Rust CPU backend, {threads} threads)"),
            Self::Tch => format!("tch (LibTorch, CPU, {threads} threads)"),
        }
    }
}

impl std::fmt::Display for TrainBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flex_is_always_there_and_tch_only_with_the_feature() {
        assert!(TrainBackend::Flex.check().is_ok());
        assert_eq!(TrainBackend::Tch.check().is_ok(), cfg!(feature = "tch"));
        assert!(TrainBackend::best().available());
        if !cfg!(feature = "tch") {
            let err = TrainBackend::Tch.check().unwrap_err().to_string();
            assert!(err.contains("--features tch"), "{err}");
        }
    }

    #[test]
    fn names_round_trip_through_train_json() {
        for b in [TrainBackend::Flex, TrainBackend::Tch] {
            let json = serde_json::to_string(&b).unwrap();
            assert_eq!(json, format!("\"{}\"", b.name()));
            assert_eq!(serde_json::from_str::<TrainBackend>(&json).unwrap(), b);
        }
    }
}
