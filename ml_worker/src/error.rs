//! Errors of the model side: every one names the file, key or setting at fault and what fits.

use std::path::PathBuf;

/// What went wrong while loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor the network needs is not in the checkpoint.
    #[error(
        "{source_name}: tensor `{key}` is missing (expected shape {expected:?}); is this checkpoint for this network and configuration?"
    )]
    MissingTensor {
        /// The checkpoint.
        source_name: String,
        /// The key looked up.
        key: String,
        /// The shape the network needs.
        expected: Vec<usize>,
    },
    /// A tensor has another shape than the network needs.
    #[error(
        "{source_name}: tensor `{key}` has shape {got:?}, the network needs {expected:?}; the checkpoint's configuration (metadata) does not match its weights"
    )]
    ShapeMismatch {
        /// The checkpoint.
        source_name: String,
        /// The key.
        key: String,
        /// The shape in the checkpoint.
        got: Vec<usize>,
        /// The shape the network needs.
        expected: Vec<usize>,
    },
    /// A tensor holds NaN or infinity.
    #[error(
        "{source_name}: tensor `{key}` holds {count} non-finite values (NaN or ±inf); the checkpoint is corrupt or training diverged"
    )]
    NonFiniteTensor {
        /// The checkpoint.
        source_name: String,
        /// The key.
        key: String,
        /// How many values are not finite.
        count: usize,
    },
    /// A file could not be read.
    #[error("{}: {what}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What failed, with the fix where one is known.
        what: String,
    },
    /// The checkpoint's metadata is missing a setting or holds an unusable one.
    #[error("{source_name}: {what}")]
    Metadata {
        /// The metadata file.
        source_name: String,
        /// What is wrong.
        what: String,
    },
    /// An input given to the model has the wrong size or is not finite.
    #[error("input `{name}`: {what}")]
    Input {
        /// The input.
        name: String,
        /// What is wrong with it.
        what: String,
    },
    /// candle failed inside a computation.
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Result of the model side.
pub type Result<T> = std::result::Result<T, ModelError>;
