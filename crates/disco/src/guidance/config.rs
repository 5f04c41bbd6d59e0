//! DynaGuide's hyperparameters and the reference's per-task settings.

use disco_sim::Task;
use serde::{Deserialize, Serialize};

/// Guidance strength, distance temperature and same-timestep repeats.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynaGuideConfig {
    /// Multiplies `∇_a G` before it enters ε (`ε' = ε − √(1−ᾱ_t)·scale·∇G`); 0 turns the
    /// steering off while keeping the guided sampling path.
    pub scale: f32,
    /// Temperature α of the soft nearest-target distance `−‖z − ẑ‖/α`.
    pub alpha: f32,
    /// DDIM updates per timestep (the reference's "stochastic sampling" M; 1 is plain
    /// classifier guidance).
    pub repeats: usize,
}

impl Default for DynaGuideConfig {
    /// The README's and paper scripts' defaults: scale 1.5, α 30, M 4 (`run_dynaguide.py`
    /// itself defaults α to 20, which no experiment uses).
    fn default() -> Self {
        Self {
            scale: 1.5,
            alpha: 30.0,
            repeats: 4,
        }
    }
}

impl DynaGuideConfig {
    /// The reference's settings for `task` (`paper_experiments/calvin_articulated_object.sh`
    /// for the articulated tasks, scale 2 / α 30 for block lifts), M = 4; the defaults for
    /// tasks the reference did not run (block pushes).
    pub fn preset(task: Task) -> Self {
        let (scale, alpha) = match task {
            Task::SwitchOn | Task::SwitchOff => (1.5, 30.0),
            Task::DrawerOpen | Task::DrawerClose => (1.0, 40.0),
            Task::ButtonOn | Task::ButtonOff => (1.0, 30.0),
            Task::DoorLeft => (1.5, 30.0),
            Task::DoorRight => (2.0, 15.0),
            Task::Lift(_) => (2.0, 30.0),
            Task::Push(..) => return Self::default(),
        };
        Self {
            scale,
            alpha,
            ..Self::default()
        }
    }

    /// Checks the values can steer: finite non-negative scale, positive α, M ≥ 1.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.scale.is_finite() && self.scale >= 0.0) {
            return Err(format!(
                "guidance scale {} must be finite and ≥ 0",
                self.scale
            ));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(format!("alpha {} must be finite and > 0", self.alpha));
        }
        if self.repeats == 0 {
            return Err("repeats must be at least 1".into());
        }
        Ok(())
    }
}
