//! What can go wrong in training, each naming the thing and the fix.

use std::path::PathBuf;

/// A training error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A dataset that cannot be read or does not fit the training asked for.
    #[error("dataset {path}: {what}")]
    Dataset {
        /// The dataset's directory.
        path: PathBuf,
        /// What is wrong and what to do.
        what: String,
    },
    /// A setting that cannot be honoured.
    #[error("training setting: {0}")]
    Config(String),
    /// A checkpoint or output directory that cannot be written or read.
    #[error("{path}: {what}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        what: String,
    },
    /// The loss became non-finite: the run is stopped before a broken checkpoint is written.
    #[error(
        "the loss became {value} at step {step}; lower the learning rate or check the dataset for extreme values (the last good checkpoint is kept)"
    )]
    Diverged {
        /// Optimisation step.
        step: usize,
        /// The loss.
        value: f32,
    },
    /// An error of the tensor library.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of the datasets crate.
    #[error(transparent)]
    Datasets(#[from] dlo_datasets::DatasetError),
    /// An error of the runtime's model code (checkpoint round trips).
    #[error(transparent)]
    Model(#[from] ml_worker::ModelError),
}

/// The crate's result.
pub type Result<T> = std::result::Result<T, TrainError>;

impl TrainError {
    /// An error about the file at `path`.
    pub fn file(path: impl Into<PathBuf>, what: impl std::fmt::Display) -> Self {
        Self::File {
            path: path.into(),
            what: what.to_string(),
        }
    }
}
