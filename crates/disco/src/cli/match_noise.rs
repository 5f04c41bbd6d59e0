//! `disco match-noise`'s flags, made into a [`MatchNoiseSpec`].

use std::path::PathBuf;

use anyhow::Result;
use disco_nn::ComputeDevice;
use disco_sim::Task;

use super::guide::GuideArgs;
use crate::noise_matching::{MatchNoiseSpec, VisitSelection};

/// Arguments of `disco match-noise`.
#[derive(Clone, Debug, clap::Args)]
pub struct MatchNoiseArgs {
    /// The base policy (run directory or checkpoint sidecar): the student's initial weights
    /// and, steered by --guide, the teacher.
    #[arg(long, required_unless_present = "resume")]
    pub policy: Option<PathBuf>,
    /// The task the teacher steers towards and the student is rolled out on.
    #[arg(long, required_unless_present = "resume")]
    pub task: Option<Task>,
    /// The student's run directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Rounds of (rollouts, updates); on --resume, extends the run to this many.
    #[arg(long)]
    pub rounds: Option<u64>,
    /// Student rollouts per round.
    #[arg(long, default_value_t = 50, conflicts_with = "resume")]
    pub episodes_per_round: u64,
    /// Optimiser updates per round.
    #[arg(long, default_value_t = 250, conflicts_with = "resume")]
    pub updates_per_round: u64,
    /// Control steps per rollout.
    #[arg(long, default_value_t = 400, conflicts_with = "resume")]
    pub horizon: usize,
    /// Environments stepped side by side (the policies' batch).
    #[arg(long, default_value_t = 50, conflicts_with = "resume")]
    pub parallel_envs: usize,
    /// Visited states per update.
    #[arg(long, default_value_t = 64, conflicts_with = "resume")]
    pub batch_size: usize,
    /// Peak learning rate (cosine schedule over the whole run, the student's warmup).
    #[arg(long, default_value_t = 1e-4, conflicts_with = "resume")]
    pub lr: f64,
    /// Which rollouts' states a round learns from.
    #[arg(long, value_enum, default_value_t = VisitSelection::All, conflicts_with = "resume")]
    pub visits: VisitSelection,
    /// Seed of the rounds' rollouts and of the update order.
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    pub seed: u64,
    /// Continue the run in --out from its newest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// The teacher's DynaGuide steering (--guide and --examples are required for a new run).
    #[command(flatten)]
    pub guide: GuideArgs,
}

impl MatchNoiseArgs {
    /// The run these flags ask for, computing on `device`; a bad steering value is named by
    /// its flag.
    pub fn spec(&self, device: ComputeDevice) -> Result<MatchNoiseSpec> {
        let a = self;
        Ok(MatchNoiseSpec {
            device,
            policy: a.policy.clone(),
            task: a.task,
            out: a.out.clone(),
            rounds: a.rounds,
            episodes_per_round: a.episodes_per_round,
            updates_per_round: a.updates_per_round,
            horizon: a.horizon,
            parallel_envs: a.parallel_envs,
            batch_size: a.batch_size,
            lr: a.lr,
            visits: a.visits,
            seed: a.seed,
            resume: a.resume,
            steering: a.guide.steering()?,
        })
    }
}
