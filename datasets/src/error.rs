//! What can go wrong writing or reading a dataset.

use std::path::PathBuf;

/// A dataset error, naming the file and, where there is one, the fix.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// The output directory is in the way.
    #[error("{path} already exists and is not empty: choose another --out, or remove it first")]
    Exists {
        /// The directory.
        path: PathBuf,
    },
    /// A parquet file could not be written or read.
    #[error("{path}: parquet: {what}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// What the parquet or arrow library said.
        what: String,
    },
    /// A frame does not fit the dataset.
    #[error("frame {frame} of the episode: {what}")]
    Frame {
        /// The frame's index in its episode.
        frame: usize,
        /// What is wrong with it.
        what: String,
    },
    /// The dataset on disk breaks an invariant a reader relies on.
    #[error("{path}: {what}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, and the fix where there is one.
        what: String,
    },
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, DatasetError>;

impl DatasetError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// A parquet or arrow error on `path`.
    pub fn parquet(path: impl Into<PathBuf>, what: impl std::fmt::Display) -> Self {
        Self::Parquet {
            path: path.into(),
            what: what.to_string(),
        }
    }

    /// An invariant broken in `path`.
    pub fn invalid(path: impl Into<PathBuf>, what: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.into(),
            what: what.into(),
        }
    }
}

/// Creates `root` for a new dataset: refused if it exists and is not empty (a dataset is never
/// written over another).
pub(crate) fn create_empty_dir(root: &std::path::Path) -> Result<()> {
    if let Ok(mut entries) = std::fs::read_dir(root)
        && entries.next().is_some()
    {
        return Err(DatasetError::Exists {
            path: root.to_path_buf(),
        });
    }
    std::fs::create_dir_all(root).map_err(|e| DatasetError::io(root, e))
}
