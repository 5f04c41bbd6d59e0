//! One error type for the crate.
//!
//! Every variant that comes from a file carries that file's path, so the binary can report a
//! failure in one line (`<path>: <what is wrong>`) without the caller threading context through.

use std::path::{Path, PathBuf};

/// Errors from writing, reading, sampling and goal-example selection.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or directory that should exist does not.
    #[error("{}: not found", path.display())]
    Missing { path: PathBuf },

    /// An operating-system error on a path (permissions, disk full, ...).
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The parquet library failed to read or write a file.
    #[error("{}: {source}", path.display())]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },

    /// Building or decoding arrow data failed.
    #[error("{}: {source}", path.display())]
    Arrow {
        path: PathBuf,
        #[source]
        source: arrow_schema::ArrowError,
    },

    /// A JSON file could not be parsed or does not have the expected structure.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// A file parsed, but its content is wrong (missing column, wrong shape, counts that
    /// disagree with `meta/info.json`, ...).
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },

    /// The target directory already holds a dataset (or other files) and overwriting was not
    /// asked for, or is not safe.
    #[error("{}: {message}", path.display())]
    AlreadyExists { path: PathBuf, message: String },

    /// Overwriting was asked for, but the target is not a dataset (no `meta/info.json`) nor an
    /// empty directory: it is never replaced.
    #[error("{} is not a dataset: refusing to overwrite it ({what})", path.display())]
    NotADataset { path: PathBuf, what: String },

    /// The dataset spec is inconsistent (duplicate feature, reserved name, wrong `names` length).
    #[error("invalid dataset spec: {0}")]
    Spec(String),

    /// A frame or episode does not match the spec it is written against.
    #[error("invalid episode: {0}")]
    Episode(String),

    /// Bad arguments to the sampler, split or goal-example selection.
    #[error("{0}")]
    Argument(String),
}

impl From<disco_io::IoError> for DataError {
    fn from(e: disco_io::IoError) -> Self {
        DataError::io(e.path, e.source)
    }
}

/// Crate-wide result type.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    /// An I/O error on `path`; "not found" becomes [`DataError::Missing`] so messages stay short.
    pub(crate) fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        let path = path.as_ref().to_path_buf();
        if source.kind() == std::io::ErrorKind::NotFound {
            DataError::Missing { path }
        } else {
            DataError::Io { path, source }
        }
    }

    pub(crate) fn invalid(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    pub(crate) fn parquet(path: impl AsRef<Path>, source: parquet::errors::ParquetError) -> Self {
        DataError::Parquet {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub(crate) fn arrow(path: impl AsRef<Path>, source: arrow_schema::ArrowError) -> Self {
        DataError::Arrow {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub(crate) fn json(path: impl AsRef<Path>, source: serde_json::Error) -> Self {
        DataError::Json {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}
