//! `disco train progress`'s flags, made into a [`TrainProgressSpec`].

use std::path::PathBuf;

use disco_nn::ComputeDevice;
use disco_sim::Task;

use super::train::ScheduleArgs;
use crate::progress_model::{ProgressModelConfig, TrainProgressSpec};

/// Arguments of `disco train progress`.
#[derive(Clone, Debug, clap::Args)]
pub struct TrainProgressArgs {
    /// Play dataset (from `disco play`); trains on the episodes its split marks "train" and
    /// evaluates on the "heldout" ones.
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// The tasks predicted, comma-separated (default: the eight articulated tasks and lights).
    #[arg(long, value_delimiter = ',', conflicts_with = "resume")]
    pub tasks: Vec<Task>,
    /// Actions of the chunk the model reads (no more than the teacher executes per call).
    #[arg(long, default_value_t = ProgressModelConfig::default().chunk, conflicts_with = "resume")]
    pub chunk: usize,
    /// Per-step discount of the target (γ^steps to completion).
    #[arg(long, default_value_t = ProgressModelConfig::default().discount, conflicts_with = "resume")]
    pub discount: f32,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub schedule: ScheduleArgs,
}

impl TrainProgressArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> TrainProgressSpec {
        let defaults = ProgressModelConfig::default();
        TrainProgressSpec {
            device,
            model: ProgressModelConfig {
                tasks: if self.tasks.is_empty() {
                    defaults.tasks.clone()
                } else {
                    self.tasks.clone()
                },
                chunk: self.chunk,
                discount: self.discount,
                ..defaults
            },
            resume: self.resume,
            schedule: (&self.schedule).into(),
            ..TrainProgressSpec::new(&self.data, &self.out)
        }
    }
}
