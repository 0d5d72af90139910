//! commonfate server: HTTP API, interaction store, labeling, model training and serving, evaluation.
//!
//! Layers: [`config`] → [`startup`] (build, then run) → [`http`] (one router per resource)
//! → [`ingest`] (upload pipeline) / [`label`] (frame difference) → [`store`] (all SQL, blobs).

pub mod bench;
pub mod cli;
pub mod config;
pub mod engine;
pub mod error;
pub mod export;
pub mod http;
pub mod imageio;
pub mod ingest;
pub mod label;
pub mod leadership;
pub mod models;
pub mod scheduler;
pub mod startup;
pub mod store;
pub mod synth;
pub mod telemetry;
