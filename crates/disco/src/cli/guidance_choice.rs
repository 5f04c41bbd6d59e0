//! `disco guidance-choice`'s flags, made into a [`GuidanceChoiceSpec`].

use std::path::PathBuf;

use disco_nn::ComputeDevice;

use crate::guidance::choice::GuidanceChoiceSpec;
use crate::guidance::DEFAULT_MAX_EXAMPLES;

/// `disco guidance-choice`.
#[derive(Clone, Debug, clap::Args)]
pub struct GuidanceChoiceArgs {
    /// Dynamics run (its newest checkpoint) or checkpoint sidecar.
    #[arg(long)]
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file.
    #[arg(long)]
    pub examples: PathBuf,
    /// Reset states sampled (each compares the chunks of the behaviours feasible there).
    #[arg(long, default_value_t = 200)]
    pub states: usize,
    /// Seed of the reset states and the scripts' noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Goal examples per behaviour.
    #[arg(long, default_value_t = DEFAULT_MAX_EXAMPLES)]
    pub max_examples: usize,
    /// Score each behaviour with the goal examples of all other articulated behaviours as
    /// negative targets (the score's second log-sum-exp).
    #[arg(long)]
    pub other_negatives: bool,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl GuidanceChoiceArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> GuidanceChoiceSpec {
        let a = self;
        GuidanceChoiceSpec {
            device,
            guide: a.guide.clone(),
            examples: a.examples.clone(),
            states: a.states,
            seed: a.seed,
            max_examples: a.max_examples,
            other_negatives: a.other_negatives,
            out: a.out.clone(),
        }
    }
}
