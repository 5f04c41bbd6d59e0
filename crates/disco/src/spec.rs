//! What a typed job's settings answer when one cannot be used: the field, its value and why.
//! Every spec (rollouts, steering, evaluation sweeps, teachers) validates on construction with
//! it, so the command line can name the flag (`--episodes 0: …`) and a pipeline config the
//! `[section] key`, from one check.

/// A setting that cannot be used: which field, its value, and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {reason}")]
pub struct SpecError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

impl SpecError {
    pub fn new(field: &'static str, value: impl std::fmt::Display, reason: &'static str) -> Self {
        Self {
            field,
            value: value.to_string(),
            reason,
        }
    }

    /// The error as the command line names it: `--field-name value: reason`.
    pub fn as_flag(&self) -> anyhow::Error {
        anyhow::anyhow!(
            "--{} {}: {}",
            self.field.replace('_', "-"),
            self.value,
            self.reason
        )
    }
}

/// Fails naming `field` unless `value` is at least 1.
pub fn at_least_one<T: PartialOrd + From<u8> + std::fmt::Display>(
    field: &'static str,
    value: T,
) -> Result<T, SpecError> {
    if value >= T::from(1) {
        Ok(value)
    } else {
        Err(SpecError::new(field, value, "must be at least 1"))
    }
}
