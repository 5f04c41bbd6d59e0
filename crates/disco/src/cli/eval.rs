//! `disco eval`'s flags, made into an [`EvalSpec`].

use std::path::PathBuf;

use anyhow::Result;
use disco_nn::{ComputeDevice, WeightPrecision};
use disco_sim::{EarlyStop, Task};

use super::guide::{GuideArgs, GuideEncoderArgs};
use crate::eval::{EvalSpec, Shown};
use crate::rollout::RolloutSpec;

/// Arguments of `disco eval`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// Policy run directory (its newest checkpoint) or a checkpoint sidecar `step-N.json`.
    #[arg(long)]
    pub policy: PathBuf,
    /// Task(s) to evaluate, comma-separated (e.g. drawer_open,door_left).
    #[arg(long, value_delimiter = ',', required = true)]
    pub task: Vec<Task>,
    /// Rollouts per cell.
    #[arg(long, default_value_t = RolloutSpec::EVAL.episodes)]
    pub episodes: u64,
    /// Early-stop rule(s): first-motion (DynaGuide's protocol) or none (full episodes).
    #[arg(long, value_delimiter = ',', default_value = "first-motion")]
    pub early_stop: Vec<EarlyStop>,
    /// Seed(s) of the resets and the policy noise; each seed is its own cell.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seed: Vec<u64>,
    /// Control steps per episode.
    #[arg(long, default_value_t = RolloutSpec::EVAL.horizon)]
    pub horizon: usize,
    /// Environments stepped side by side (the policy's batch).
    #[arg(long, default_value_t = RolloutSpec::EVAL.parallel_envs)]
    pub parallel_envs: usize,
    /// Actions executed per chunk (default: the policy's n_action_steps; with --guide 14, the
    /// reference's guided path).
    #[arg(long)]
    pub executed_steps: Option<usize>,
    /// The policy's name in reports (default: the run directory's name).
    #[arg(long)]
    pub label: Option<String>,
    /// A `.json` file for a single cell, or a directory that receives one file per cell;
    /// cells already there with the same settings are skipped.
    #[arg(long)]
    pub out: PathBuf,
    /// Recompute cells whose files already exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Also record every rollout: one dataset per cell under this directory, named as the
    /// cell's file without `.json` (play-data layout plus the chunk each action came from,
    /// and an image policy's camera frames).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// What a task-conditioned policy is told in each task's cells, one entry per --task or one
    /// for all: `own` (the cell's task), `none` (a zero condition: the no-goal control) or
    /// another task (the shuffled-goal control: the cell also reports how often the shown
    /// task was done, over the resets that leave it feasible).
    #[arg(long, value_delimiter = ',', default_value = "own")]
    pub shown: Vec<Shown>,
    /// Classifier-free guidance on a task-conditioned policy's condition: ε(no task) +
    /// W·(ε(task) − ε(no task)), for a student trained with --condition-dropout (1: none).
    #[arg(long, value_name = "W")]
    pub goal_guidance: Option<f32>,
    /// How the policy stores its convolution kernels while it samples: `f32` (as trained) or
    /// `bf16` (half the bytes a batch-1 chunk reads; the arithmetic stays f32).
    #[arg(long, default_value_t = WeightPrecision::F32)]
    pub weights: WeightPrecision,
    /// DynaGuide steering (none by default).
    #[command(flatten)]
    pub guide: GuideArgs,
    #[command(flatten)]
    pub encoder: GuideEncoderArgs,
}

impl EvalArgs {
    /// The sweep these flags ask for, a bad value named by its flag.
    pub fn spec(&self, device: ComputeDevice) -> Result<EvalSpec> {
        let rollouts = super::rollout_spec(
            self.episodes,
            self.horizon,
            self.parallel_envs,
            self.executed_steps,
        )?;
        Ok(EvalSpec {
            device,
            early_stops: self.early_stop.clone(),
            seeds: self.seed.clone(),
            rollouts,
            label: self.label.clone(),
            overwrite: self.overwrite,
            record: self.record.clone(),
            steering: self.guide.steering()?,
            dinov2: self.encoder.dinov2.clone(),
            shown: if self.shown == [Shown::Own] {
                Vec::new()
            } else {
                self.shown.clone()
            },
            goal_guidance: self.goal_guidance,
            weights: self.weights,
            ..EvalSpec::new(&self.policy, self.task.clone(), &self.out)
        })
    }
}
