//! How a policy is steered, as a value: [`Steering::None`] or [`Steering::DynaGuide`] with
//! its settings ([`GuideSpec`]), checked when they are set, so a sweep, a teacher or a noise
//! matcher never starts with a setting its first guided call would refuse. The command line
//! (`--guide`, `--scale`, … of `disco eval`, `collect`, `match-noise`) is one way to make it.

use std::path::{Path, PathBuf};

use disco_sim::Task;
use serde::{Deserialize, Serialize};

use super::{DynaGuideConfig, DEFAULT_MAX_EXAMPLES};

pub use crate::spec::SpecError;

/// How a policy is steered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "lowercase")]
pub enum Steering {
    /// The policy as trained.
    None,
    /// DynaGuide towards each rolled-out task's goal examples.
    DynaGuide(GuideSpec),
}

/// The guidance term's strength.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strength {
    /// Each task's preset scale ([`DynaGuideConfig::preset`]).
    Preset,
    /// One scale for every task.
    Scale(f32),
    /// Each task's scale calibrated so that the guidance term has this RMS (ε has unit RMS).
    TargetRms(f32),
}

/// Which behaviours are steered away from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Negatives {
    /// These (possibly none).
    Listed(Vec<String>),
    /// Every other behaviour that has goal examples (each task's own excluded).
    AllOthers,
}

/// DynaGuide's settings for a sweep of tasks. What is not set takes each task's preset.
/// Built with [`GuideSpec::new`] and checked `with_*` setters; a deserialised spec is checked
/// as it is read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Unchecked")]
pub struct GuideSpec {
    dynamics: PathBuf,
    examples: PathBuf,
    strength: Strength,
    alpha: Option<f32>,
    repeats: Option<usize>,
    negatives: Negatives,
    max_examples: usize,
}

/// A [`GuideSpec`] as read, before its checks.
#[derive(Deserialize)]
struct Unchecked {
    dynamics: PathBuf,
    examples: PathBuf,
    strength: Strength,
    alpha: Option<f32>,
    repeats: Option<usize>,
    negatives: Negatives,
    max_examples: usize,
}

impl TryFrom<Unchecked> for GuideSpec {
    type Error = SpecError;

    fn try_from(u: Unchecked) -> Result<Self, SpecError> {
        GuideSpec::new(u.dynamics, u.examples)
            .with_strength(u.strength)?
            .with_negatives(u.negatives)
            .with_max_examples(u.max_examples)?
            .with_overrides(u.alpha, u.repeats)
    }
}

impl Strength {
    /// A fixed `scale` when given, else a `target_rms` to calibrate to, else each task's
    /// preset: how the command line's `--scale` / `--target-rms` and a pipeline's `[teacher]`
    /// keys read.
    pub fn from_options(scale: Option<f32>, target_rms: Option<f32>) -> Self {
        match (scale, target_rms) {
            (Some(s), _) => Strength::Scale(s),
            (None, Some(r)) => Strength::TargetRms(r),
            (None, None) => Strength::Preset,
        }
    }
}

impl GuideSpec {
    /// DynaGuide through the dynamics run or checkpoint `dynamics`, towards the goal examples
    /// at `examples` (a play dataset or its `goal_examples.json`), every setting the task's
    /// preset, no negatives, [`DEFAULT_MAX_EXAMPLES`] examples per behaviour.
    pub fn new(dynamics: impl Into<PathBuf>, examples: impl Into<PathBuf>) -> Self {
        Self {
            dynamics: dynamics.into(),
            examples: examples.into(),
            strength: Strength::Preset,
            alpha: None,
            repeats: None,
            negatives: Negatives::Listed(Vec::new()),
            max_examples: DEFAULT_MAX_EXAMPLES,
        }
    }

    /// [`with_alpha`](Self::with_alpha) and [`with_repeats`](Self::with_repeats) for those
    /// given; the others keep the task's preset.
    pub fn with_overrides(
        self,
        alpha: Option<f32>,
        repeats: Option<usize>,
    ) -> Result<Self, SpecError> {
        let spec = match alpha {
            Some(a) => self.with_alpha(a)?,
            None => self,
        };
        match repeats {
            Some(m) => spec.with_repeats(m),
            None => Ok(spec),
        }
    }

    /// The strength: a scale must be finite and not negative, a target RMS finite and positive.
    pub fn with_strength(mut self, strength: Strength) -> Result<Self, SpecError> {
        match strength {
            Strength::Scale(s) if !(s.is_finite() && s >= 0.0) => {
                return Err(bad("scale", s, "must be finite and not negative"))
            }
            Strength::TargetRms(r) if !(r.is_finite() && r > 0.0) => {
                return Err(bad("target_rms", r, "must be finite and positive"))
            }
            _ => {}
        }
        self.strength = strength;
        Ok(self)
    }

    /// The distance temperature α: finite and positive.
    pub fn with_alpha(mut self, alpha: f32) -> Result<Self, SpecError> {
        if !(alpha.is_finite() && alpha > 0.0) {
            return Err(bad("alpha", alpha, "must be finite and positive"));
        }
        self.alpha = Some(alpha);
        Ok(self)
    }

    /// DDIM updates per timestep M: at least 1.
    pub fn with_repeats(mut self, repeats: usize) -> Result<Self, SpecError> {
        if repeats == 0 {
            return Err(bad("repeats", repeats, "must be at least 1"));
        }
        self.repeats = Some(repeats);
        Ok(self)
    }

    pub fn with_negatives(mut self, negatives: Negatives) -> Self {
        self.negatives = negatives;
        self
    }

    /// Goal examples used per behaviour: at least 1.
    pub fn with_max_examples(mut self, max_examples: usize) -> Result<Self, SpecError> {
        if max_examples == 0 {
            return Err(bad("max_examples", max_examples, "must be at least 1"));
        }
        self.max_examples = max_examples;
        Ok(self)
    }

    pub fn dynamics(&self) -> &Path {
        &self.dynamics
    }

    pub fn examples(&self) -> &Path {
        &self.examples
    }

    pub fn strength(&self) -> Strength {
        self.strength
    }

    /// The RMS each task's scale is calibrated to, when it is.
    pub fn target_rms(&self) -> Option<f32> {
        match self.strength {
            Strength::TargetRms(r) => Some(r),
            _ => None,
        }
    }

    pub fn negatives(&self) -> &Negatives {
        &self.negatives
    }

    /// DDIM updates per timestep M, when set (else the task's preset).
    pub fn repeats(&self) -> Option<usize> {
        self.repeats
    }

    pub fn max_examples(&self) -> usize {
        self.max_examples
    }

    /// The settings for `task`: its preset, overridden by what is set. (A target RMS leaves
    /// the preset scale until the task is calibrated.)
    pub fn config(&self, task: Task) -> DynaGuideConfig {
        self.config_over(DynaGuideConfig::preset(task))
    }

    /// `preset` overridden by what is set: for a task of another environment, which has no
    /// playtable preset (DynaGuide's defaults, [`DynaGuideConfig::default`], are the usual
    /// choice).
    pub fn config_over(&self, preset: DynaGuideConfig) -> DynaGuideConfig {
        DynaGuideConfig {
            scale: match self.strength {
                Strength::Scale(s) => s,
                Strength::Preset | Strength::TargetRms(_) => preset.scale,
            },
            alpha: self.alpha.unwrap_or(preset.alpha),
            repeats: self.repeats.unwrap_or(preset.repeats),
        }
    }
}

fn bad(field: &'static str, value: impl std::fmt::Display, reason: &'static str) -> SpecError {
    SpecError::new(field, value, reason)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_are_checked_as_they_are_set_naming_field_and_value() {
        let spec = || GuideSpec::new("dyn", "play");
        let err = spec().with_strength(Strength::Scale(-1.0)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "scale = -1: must be finite and not negative"
        );
        let err = spec().with_strength(Strength::TargetRms(0.0)).unwrap_err();
        assert_eq!(err.field, "target_rms");
        assert_eq!(spec().with_alpha(f32::NAN).unwrap_err().value, "NaN");
        assert_eq!(spec().with_repeats(0).unwrap_err().field, "repeats");
        assert_eq!(
            spec().with_max_examples(0).unwrap_err().field,
            "max_examples"
        );
        assert!(spec().with_strength(Strength::Scale(0.0)).is_ok());
    }

    #[test]
    fn unset_settings_take_each_tasks_preset() {
        let preset = DynaGuideConfig::preset(Task::DoorLeft);
        assert_eq!(GuideSpec::new("d", "e").config(Task::DoorLeft), preset);
        let spec = GuideSpec::new("d", "e")
            .with_strength(Strength::TargetRms(0.12))
            .unwrap()
            .with_repeats(1)
            .unwrap();
        let config = spec.config(Task::DoorLeft);
        assert_eq!(
            (config.scale, config.alpha, config.repeats),
            (preset.scale, preset.alpha, 1)
        );
        assert_eq!(spec.target_rms(), Some(0.12));
    }

    #[test]
    fn a_spec_reads_back_as_written_and_a_bad_file_is_refused() {
        let spec = Steering::DynaGuide(
            GuideSpec::new("runs/dyn", "runs/play")
                .with_strength(Strength::Scale(1.5))
                .unwrap()
                .with_negatives(Negatives::AllOthers),
        );
        let json = serde_json::to_string(&spec).unwrap();
        assert_eq!(serde_json::from_str::<Steering>(&json).unwrap(), spec);
        let bad = json.replace("1.5", "-2.0");
        let err = serde_json::from_str::<Steering>(&bad)
            .unwrap_err()
            .to_string();
        assert!(err.contains("scale = -2"), "{err}");
        assert_eq!(
            serde_json::from_str::<Steering>(r#"{"method":"none"}"#).unwrap(),
            Steering::None
        );
    }
}
