//! The schedule flags every `disco` training command takes; with `--resume` only `--steps`
//! and `--lr` may change (the rest is the run's and lives in its checkpoint).

use super::ResumeOptions;

/// Schedule flags of a training run (each `None` keeps the preset's value).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ScheduleArgs {
    /// Total optimiser updates (default: the preset's). With --resume: extends the run.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Training items per update (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default 1e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the initial weights, item order and noise.
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Checkpoint every N updates (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub checkpoint_every: Option<u64>,
}

/// The fields of a training configuration the flags set.
pub struct ScheduleFields<'a> {
    pub steps: &'a mut u64,
    pub batch_size: &'a mut usize,
    pub lr: &'a mut f64,
    pub seed: &'a mut u64,
    pub checkpoint_every: &'a mut u64,
}

impl ScheduleArgs {
    /// Overwrites the fields whose flags were given.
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
