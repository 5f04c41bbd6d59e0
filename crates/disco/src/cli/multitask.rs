//! `disco multitask`'s flags, made into a [`MultitaskSpec`].

use std::path::PathBuf;

use disco_sim::Task;

use disco_nn::ComputeDevice;

use crate::continual::MultitaskSpec;
use crate::policy::TaskConditionKind;
use crate::shard::Shard;

/// Arguments of `disco multitask`.
#[derive(Clone, Debug, clap::Args)]
pub struct MultitaskArgs {
    /// A finished `disco pipeline` directory (base, students and teachers of --seed).
    #[arg(long)]
    pub pipeline: PathBuf,
    /// Pipeline seeds whose teachers are merged, comma-separated; each is its own cell.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seed: Vec<u64>,
    /// Tasks, comma-separated (default: the pipeline's).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<Task>,
    /// Rollouts per evaluation cell (full episodes).
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Also train every merged student conditioned on its task (issue 8's controls), each
    /// beside its shuffled-condition control (`SET@KIND`, `SET@KIND-shuffled`), comma-separated.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub task_condition: Vec<TaskConditionKind>,
    /// Leave out the shuffled-condition controls of the --task-condition students.
    #[arg(long, requires = "task_condition")]
    pub no_shuffled_controls: bool,
    /// Train only the merged student of all the tasks, not every set of two or more (11
    /// for four tasks): the reference a continual run is measured against.
    #[arg(long)]
    pub whole_set_only: bool,
    /// This shard's students only: `i/n` takes the i-th, (i+n)-th, … (seed-major, single-task
    /// students first), with their cells; the report is left to an unsharded rerun.
    #[arg(long)]
    pub shard: Option<Shard>,
    /// Output directory (default: PIPELINE/multitask).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl MultitaskArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> MultitaskSpec {
        let a = self;
        MultitaskSpec {
            device,
            pipeline: a.pipeline.clone(),
            seed: a.seed.clone(),
            tasks: a.tasks.clone(),
            episodes: a.episodes,
            task_condition: a.task_condition.clone(),
            no_shuffled_controls: a.no_shuffled_controls,
            whole_set_only: a.whole_set_only,
            shard: a.shard,
            out: a.out.clone(),
        }
    }
}
