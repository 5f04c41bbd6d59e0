//! The schedule every training stage takes as changes to its preset's; resuming, only the
//! steps and the learning rate may change (the rest is the run's and lives in its
//! checkpoint).

use serde::{Deserialize, Serialize};

use super::ResumeOptions;

/// Changes to a training preset's schedule (each `None` keeps the preset's value); a resumed
/// run takes only `steps` and `lr` (the rest is the run's and lives in its checkpoint).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScheduleOverrides {
    /// Total optimiser updates. Resuming: extends the run to this many.
    pub steps: Option<u64>,
    /// Training items per update.
    pub batch_size: Option<usize>,
    /// Peak learning rate.
    pub lr: Option<f64>,
    /// Seed of the initial weights, item order and noise.
    pub seed: Option<u64>,
    /// Checkpoint every N updates.
    pub checkpoint_every: Option<u64>,
}

/// The fields of a training configuration a [`ScheduleOverrides`] sets.
pub struct ScheduleFields<'a> {
    pub steps: &'a mut u64,
    pub batch_size: &'a mut usize,
    pub lr: &'a mut f64,
    pub seed: &'a mut u64,
    pub checkpoint_every: &'a mut u64,
}

impl ScheduleOverrides {
    /// Overwrites the fields that are given.
    pub fn apply(&self, fields: ScheduleFields<'_>) {
        if let Some(v) = self.steps {
            *fields.steps = v;
        }
        if let Some(v) = self.batch_size {
            *fields.batch_size = v;
        }
        if let Some(v) = self.lr {
            *fields.lr = v;
        }
        if let Some(v) = self.seed {
            *fields.seed = v;
        }
        if let Some(v) = self.checkpoint_every {
            *fields.checkpoint_every = v;
        }
    }

    /// What a resumed run may change.
    pub fn resume_options(&self) -> ResumeOptions {
        ResumeOptions {
            steps: self.steps,
            lr: self.lr,
        }
    }
}
