//! Errors of weight loading and saving.

use std::fmt;
use std::path::PathBuf;

/// Why a set of weights could not be read, written or applied to a model.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The bytes are not a valid safetensors file (or could not be serialised as one).
    #[error("{path}: safetensors: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What the safetensors crate reported.
        message: String,
    },
    /// A float tensor in the file holds NaN or an infinity (damaged data, or weights saved
    /// after training diverged): the first such value, in key order.
    #[error("{path}: tensor `{key}` is not finite ({value} at index {index})")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The tensor's key.
        key: String,
        /// Position of the value in the tensor's row-major data.
        index: usize,
        /// The value (NaN, inf or -inf).
        value: f32,
    },
    /// The tensors do not fit the model: every problem found, in key order.
    #[error("weights do not match the model ({} problem(s)): {}", .0.len(), join(.0))]
    Mismatch(Vec<KeyProblem>),
}

/// One tensor that does not fit the model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum KeyProblem {
    /// The model needs this key and the file lacks it.
    Missing {
        /// The full key looked up (prefix and naming applied).
        key: String,
    },
    /// The key is there with another shape. Shapes are in PyTorch layout.
    Shape {
        /// The full key.
        key: String,
        /// What the model needs.
        expected: Vec<usize>,
        /// What the file holds.
        found: Vec<usize>,
    },
    /// The key is there with a dtype other than F32.
    Dtype {
        /// The full key.
        key: String,
        /// The dtype in the file.
        dtype: String,
    },
    /// The file has this key under the model's prefix and the model has no use for it
    /// (a strict load, as PyTorch's `load_state_dict` default): usually a wrong naming or config.
    Unexpected {
        /// The full key.
        key: String,
    },
}

impl fmt::Display for KeyProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KeyProblem::Missing { key } => write!(f, "missing tensor `{key}`"),
            KeyProblem::Shape {
                key,
                expected,
                found,
            } => write!(
                f,
                "tensor `{key}` has shape {found:?} in the file but the model expects {expected:?}"
            ),
            KeyProblem::Dtype { key, dtype } => {
                write!(f, "tensor `{key}` is {dtype}; only F32 can be loaded")
            }
            KeyProblem::Unexpected { key } => write!(f, "unexpected tensor `{key}`"),
        }
    }
}

fn join(problems: &[KeyProblem]) -> String {
    problems
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("; ")
}
