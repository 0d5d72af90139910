//! The error type of the training side of the model crate (configuration, network, data,
//! losses, training, checkpoints and ONNX export).

use std::path::PathBuf;

/// Errors from configuring, training, checkpointing or exporting a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A network or training configuration is inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A dataset could not be read or holds nothing to train on.
    #[error("dataset {path}: {message}")]
    Data {
        /// The dataset directory or file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A file of a model directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// `config.json` (or another JSON file of a model directory) is malformed.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The burn weights could not be saved or loaded.
    #[error("weights {path}: {message}")]
    Record {
        /// The weights file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// Building or checking the ONNX graphs failed.
    #[error("onnx export: {0}")]
    Export(String),
    /// Input of the wrong shape or content was passed to the network or a loss.
    #[error("invalid input: {0}")]
    Input(String),
}

impl ModelError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
