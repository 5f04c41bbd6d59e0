//! The rollout settings a sweep's cells share, as a value checked on construction.

use disco_sim::EarlyStop;
use serde::{Deserialize, Serialize};

use super::engine::RolloutConfig;
use crate::env::EnvTask;
use crate::spec::{at_least_one, SpecError};

/// How many episodes of how many steps, how many side by side, and how much of each chunk is
/// executed: what `disco eval`, `disco collect` and the pipeline's evaluation and teacher
/// stages share. Which task, seed and early-stop rule make a cell of it ([`Self::cell`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RolloutSpec {
    /// Episodes per cell.
    pub episodes: u64,
    /// Control steps per episode.
    pub horizon: usize,
    /// Environments stepped side by side (the policy's batch).
    pub parallel_envs: usize,
    /// Actions executed per chunk; none: the policy's own (14 on DynaGuide's path). Checked
    /// against the policy's chunk when it is loaded.
    pub executed_steps: Option<usize>,
}

impl RolloutSpec {
    /// `disco eval`'s defaults: 50 episodes of 400 steps (DynaGuide's horizon), 50 side by
    /// side, the policy's own executed steps.
    pub const EVAL: Self = Self {
        episodes: 50,
        horizon: 400,
        parallel_envs: 50,
        executed_steps: None,
    };

    /// `disco collect`'s defaults: [`Self::EVAL`] with 100 teacher rollouts.
    pub const TEACHER: Self = Self {
        episodes: 100,
        ..Self::EVAL
    };

    /// `episodes` of `horizon` steps, `parallel_envs` side by side, each checked to be at
    /// least 1.
    pub fn new(episodes: u64, horizon: usize, parallel_envs: usize) -> Result<Self, SpecError> {
        Ok(Self {
            episodes: at_least_one("episodes", episodes)?,
            horizon: at_least_one("horizon", horizon)?,
            parallel_envs: at_least_one("parallel_envs", parallel_envs)?,
            executed_steps: None,
        })
    }

    /// Executes `steps` actions per chunk instead of the policy's own number.
    pub fn with_executed_steps(mut self, steps: Option<usize>) -> Result<Self, SpecError> {
        if let Some(n) = steps {
            at_least_one("executed_steps", n)?;
        }
        self.executed_steps = steps;
        Ok(self)
    }

    /// Rechecks a spec built field by field (or read from a file).
    pub fn check(self) -> Result<Self, SpecError> {
        Self::new(self.episodes, self.horizon, self.parallel_envs)?
            .with_executed_steps(self.executed_steps)
    }

    /// The engine's settings for the cell of `task` under `seed` and `early_stop`.
    pub fn cell<T: EnvTask>(&self, task: T, seed: u64, early_stop: EarlyStop) -> RolloutConfig<T> {
        let mut cfg = RolloutConfig::new(task, self.episodes, seed);
        cfg.horizon = self.horizon;
        cfg.early_stop = early_stop;
        cfg.parallel_envs = self.parallel_envs;
        cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_zero_count_is_refused_naming_its_field() {
        let err = RolloutSpec::new(5, 0, 2).unwrap_err();
        assert_eq!(err.to_string(), "horizon = 0: must be at least 1");
        assert_eq!(err.as_flag().to_string(), "--horizon 0: must be at least 1");
        let spec = RolloutSpec::new(5, 40, 2).unwrap();
        let err = spec.with_executed_steps(Some(0)).unwrap_err();
        assert_eq!(err.field, "executed_steps");
        let bad = RolloutSpec {
            parallel_envs: 0,
            ..spec
        };
        assert_eq!(bad.check().unwrap_err().field, "parallel_envs");
        let cell = spec.cell(disco_sim::Task::DoorLeft, 3, EarlyStop::None);
        assert_eq!(
            (cell.episodes, cell.horizon, cell.parallel_envs, cell.seed),
            (5, 40, 2, 3)
        );
    }
}
