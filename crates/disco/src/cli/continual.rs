//! `disco continual`'s flags, made into a [`ContinualSpec`].

use std::path::PathBuf;

use disco_sim::Task;

use disco_nn::ComputeDevice;

use crate::continual::{ContinualSpec, Method};
use crate::shard::Shard;

/// Arguments of `disco continual`.
#[derive(Clone, Debug, clap::Args)]
pub struct ContinualArgs {
    /// A finished `disco pipeline` directory (base, dynamics model, teachers of --seed).
    #[arg(long)]
    pub pipeline: PathBuf,
    /// Whose teacher datasets (teacher/TASK/seedS) the stages train on.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Tasks to order, comma-separated (default: the pipeline's).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<Task>,
    /// Anti-forgetting methods, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "sequential")]
    pub method: Vec<Method>,
    /// Only the first N orderings (lexicographic in the task list's order).
    #[arg(long, conflicts_with = "balanced")]
    pub orderings: Option<usize>,
    /// Only a balanced subset of the orderings (a Williams design): every task at every
    /// position, and directly after every other task, equally often (4 of the 24 for four
    /// tasks). Each keeps its index, so its evaluation seed, among all.
    #[arg(long)]
    pub balanced: bool,
    /// This shard's orderings only: `i/n` takes the i-th, (i+n)-th, … group of orderings
    /// sharing their first two tasks (0-based, lexicographic; n at most 12 for four tasks),
    /// or their first task when the first stages are not the pipeline's students.
    #[arg(long)]
    pub shard: Option<Shard>,
    /// Rollouts per evaluation cell (full episodes).
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Skip the evaluation with DynaGuide reapplied.
    #[arg(long)]
    pub unguided_only: bool,
    /// Condition the sequential and replay students on the goal they are shown (every task's
    /// goal-example embedding, from the first stage on): told which goal to reach, never a
    /// task ID. Runs go to PIPELINE/continual/seedS-goal, labelled goal-sequential, goal-replay.
    #[arg(long)]
    pub goal_condition: bool,
    /// Output directory (default: PIPELINE/continual/seedS, or seedS-goal with
    /// --goal-condition).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl ContinualArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> ContinualSpec {
        let a = self;
        ContinualSpec {
            device,
            pipeline: a.pipeline.clone(),
            seed: a.seed,
            tasks: a.tasks.clone(),
            method: a.method.clone(),
            orderings: a.orderings,
            balanced: a.balanced,
            shard: a.shard,
            episodes: a.episodes,
            unguided_only: a.unguided_only,
            goal_condition: a.goal_condition,
            out: a.out.clone(),
        }
    }
}
