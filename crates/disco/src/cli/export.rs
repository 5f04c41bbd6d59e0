//! `disco export`'s subcommands and flags.

use std::path::PathBuf;

/// What `disco export` writes.
#[derive(Clone, Debug, clap::Subcommand)]
pub enum ExportCommand {
    /// A state policy (a base or a student) as a LeRobot `DiffusionPolicy` pretrained
    /// directory: `DiffusionPolicy.from_pretrained(OUT)` and
    /// `make_pre_post_processors(config, pretrained_path=OUT)` load it.
    Lerobot(ExportLerobotArgs),
}

/// Arguments of `disco export lerobot`.
#[derive(Clone, Debug, clap::Args)]
pub struct ExportLerobotArgs {
    /// Policy run directory (its newest checkpoint) or a checkpoint sidecar `step-N.json`.
    pub run: PathBuf,
    /// The new directory to write.
    pub out: PathBuf,
    /// Values of `observation.state` at the start of each observation frame; the rest are
    /// `observation.environment_state` (the playtable's 8 of 32 by default).
    #[arg(long)]
    pub state_dim: Option<usize>,
}
