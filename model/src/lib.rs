//! commonfate learner: the DeepMask-style network, its training with the robust set loss,
//! ONNX export, the tract runtime with the proposal engine, and evaluation.

pub mod backend;
pub mod bottom_up;
pub mod config;
pub mod data;
pub mod error;
pub mod eval;
pub mod eval_cli;
pub mod export;
pub mod loss;
pub mod net;
pub mod proposals;
pub mod runtime;
pub mod soup;
#[cfg(feature = "tch")]
pub mod torch_train;
pub mod train;
pub mod train_bench;
pub mod train_cli;
