//! commonfate robot worker: the [`robot::Robot`] trait with its HTTP-bridge backend (and,
//! with the `sim` feature, the simulated robot over `commonfate-sim`), the paper's [`policy`] (and a [`grasp`] planner), the durable
//! [`spool`], the server [`client`] and the worker loop ([`daemon`]).
//!
//! Builds without tokio, axum, sqlx, the ML stack or the simulator: the robot PC installs
//! only this crate (`cargo install --path worker` gives the `commonfate-worker` binary;
//! `--features sim` adds `--robot sim`).

#[cfg(feature = "cli")]
pub mod cli_work;
pub mod client;
pub mod daemon;
pub mod grasp;
pub use commonfate_proto::multipart;
pub mod policy;
pub mod robot;
pub mod spool;
