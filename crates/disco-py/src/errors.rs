//! Rust errors as Python exceptions, with the command line's one-line messages.

use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::PyErr;

create_exception!(
    _disco,
    DiscoError,
    PyRuntimeError,
    "A DiSCo stage or file failed: the message is the one the `disco` command prints."
);

/// A failure of the library (a file that is not what it should be, a stage that failed): a
/// [`DiscoError`] with the error and its causes on one line, as `disco` prints them.
pub fn failed(e: anyhow::Error) -> PyErr {
    DiscoError::new_err(format!("{e:#}"))
}

/// A bad argument from Python (a shape, a value, a name): a `ValueError`.
pub fn bad_value(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// Checks that every value of `values` (rows of `width`) is finite, naming `what`, the row and
/// the index of the first that is not.
pub fn check_finite(what: &str, values: &[f32], width: usize) -> Result<(), PyErr> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(bad_value(format!(
            "{what} has a non-finite value at row {}, index {} ({})",
            i / width.max(1),
            i % width.max(1),
            values[i]
        ))),
    }
}
