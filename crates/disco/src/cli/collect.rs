//! `disco collect`'s flags, made into a [`CollectSpec`].

use std::path::PathBuf;

use anyhow::Result;
use disco_nn::ComputeDevice;
use disco_sim::{EarlyStop, Task};

use super::guide::GuideArgs;
use crate::rollout::RolloutSpec;
use crate::teacher::{ChunkRanking, CollectSpec, Selection};

/// Arguments of `disco collect`.
#[derive(Clone, Debug, clap::Args)]
pub struct CollectArgs {
    /// Base policy run directory (its newest checkpoint) or checkpoint sidecar.
    #[arg(long)]
    pub policy: PathBuf,
    /// The task the teacher is steered towards and judged on.
    #[arg(long)]
    pub task: Task,
    /// Teacher dataset directory (written as a whole, or not at all).
    #[arg(long)]
    pub out: PathBuf,
    /// Teacher rollouts.
    #[arg(long, default_value_t = RolloutSpec::TEACHER.episodes)]
    pub episodes: u64,
    /// Seed of the resets and the policy noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Control steps per episode.
    #[arg(long, default_value_t = RolloutSpec::TEACHER.horizon)]
    pub horizon: usize,
    /// Environments stepped side by side (the policy's batch).
    #[arg(long, default_value_t = RolloutSpec::TEACHER.parallel_envs)]
    pub parallel_envs: usize,
    /// Actions executed per chunk (default: 14 guided, the policy's own unguided).
    #[arg(long)]
    pub executed_steps: Option<usize>,
    /// none: full episodes (DiSCo's teacher); first-motion: the prefix-only teacher that
    /// stops at the first interaction (the research's failed variant).
    #[arg(long, default_value = "none")]
    pub early_stop: EarlyStop,
    /// Which rollouts are kept.
    #[arg(long = "select", value_enum, default_value_t = Selection::Strict)]
    pub selection: Selection,
    /// Keep at most this many (the best, for --select progress).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Control steps kept after success (after the best frame, for --select progress).
    #[arg(long, default_value_t = 8)]
    pub after_success: usize,
    /// Replace a teacher dataset at --out that was collected with other settings.
    #[arg(long)]
    pub overwrite: bool,
    /// The steering: --guide and --examples make it DynaGuide; without them the teacher is
    /// the base policy itself (success-filtered self-imitation, a control).
    #[command(flatten)]
    pub guide: GuideArgs,
    /// Completion-aware chunk choice: a `disco train progress` run (or checkpoint) that ranks
    /// --candidates chunks per decision; the best-ranked one is executed.
    #[arg(long, requires = "candidates")]
    pub progress_model: Option<PathBuf>,
    /// Chunks drawn per decision for --progress-model to rank.
    #[arg(long, requires = "progress_model")]
    pub candidates: Option<usize>,
}

impl CollectArgs {
    /// The collection these flags ask for, a bad value named by its flag.
    pub fn spec(&self, device: ComputeDevice) -> Result<CollectSpec> {
        let rollouts = super::rollout_spec(
            self.episodes,
            self.horizon,
            self.parallel_envs,
            self.executed_steps,
        )?;
        let spec = CollectSpec {
            device,
            seed: self.seed,
            rollouts,
            early_stop: self.early_stop,
            selection: self.selection,
            top_k: self.top_k,
            after_success: self.after_success,
            overwrite: self.overwrite,
            steering: self.guide.steering()?,
            ranking: self.progress_model.as_ref().map(|m| ChunkRanking {
                progress_model: m.clone(),
                candidates: self.candidates.unwrap_or(1),
            }),
            ..CollectSpec::new(&self.policy, self.task, &self.out)
        };
        spec.check().map_err(|e| e.as_flag())?;
        Ok(spec)
    }
}
