//! commonfate robot worker: the simulated tabletop world ([`sim`]), the [`robot::Robot`]
//! trait with its sim and HTTP-bridge backends, the paper's [`policy`], the durable
//! [`spool`], the server [`client`] and the worker loop ([`daemon`]).
//!
//! Builds without tokio, axum, sqlx or the ML stack: the robot PC installs only this crate
//! (`cargo install --path worker` gives the `commonfate-worker` binary).

#[cfg(feature = "cli")]
pub mod cli_work;
pub mod client;
pub mod daemon;
pub mod multipart;
pub mod policy;
pub mod robot;
pub mod sim;
pub mod spool;
