//! `disco guidance-auc`'s flags, made into a [`GuidanceAucSpec`].

use std::path::PathBuf;

use disco_sim::Task;

use disco_nn::ComputeDevice;

use crate::guidance::discrimination::GuidanceAucSpec;
use crate::guidance::DEFAULT_MAX_EXAMPLES;

/// `disco guidance-auc`.
#[derive(Clone, Debug, clap::Args)]
pub struct GuidanceAucArgs {
    /// Dynamics run (its newest checkpoint) or checkpoint sidecar.
    #[arg(long)]
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file. The
    /// frames scored are that dataset's held-out episodes.
    #[arg(long)]
    pub examples: PathBuf,
    /// Behaviours to score, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "button_on,button_off,switch_on,switch_off,drawer_open,drawer_close,door_left,door_right"
    )]
    pub task: Vec<Task>,
    /// Equal phases each segment is split into.
    #[arg(long, default_value_t = 3)]
    pub phases: usize,
    /// Score every n-th frame.
    #[arg(long, default_value_t = 4)]
    pub stride: usize,
    /// Goal examples per behaviour.
    #[arg(long, default_value_t = DEFAULT_MAX_EXAMPLES)]
    pub max_examples: usize,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl GuidanceAucArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> GuidanceAucSpec {
        let a = self;
        GuidanceAucSpec {
            device,
            guide: a.guide.clone(),
            examples: a.examples.clone(),
            task: a.task.clone(),
            phases: a.phases,
            stride: a.stride,
            max_examples: a.max_examples,
            out: a.out.clone(),
        }
    }
}
