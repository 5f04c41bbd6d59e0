//! `disco pipeline`'s flags: the configuration file, the run directory and which part to run.

use std::path::PathBuf;

use anyhow::Result;
use disco_nn::ComputeDevice;

use crate::pipeline::{PipelineConfig, PipelineSpec, Stage};
use crate::shard::Shard;

/// Arguments of `disco pipeline`.
#[derive(Clone, Debug, clap::Args)]
pub struct PipelineArgs {
    /// TOML configuration (default: the built-in quick configuration; `configs/paper.toml`
    /// is the research's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory of the whole run (see the layout in `disco::pipeline`).
    #[arg(long, default_value = "runs/pipeline")]
    pub out: PathBuf,
    /// Print the resolved configuration and exit.
    #[arg(long)]
    pub print_config: bool,
    /// This shard's tasks and seeds only: `i/n` takes the i-th, (i+n)-th, … of the
    /// configuration's (task, seed) pairs, task-major, with their teachers, students and
    /// cells. Shard 0 also builds the shared stages; the others need them finished. No
    /// shard writes the report (see --stage report).
    #[arg(long, conflicts_with = "stage")]
    pub shard: Option<Shard>,
    /// Run one stage alone: `play`, `base` or `dynamics` (both need the play data),
    /// `shared` (those three), or `report` (once every task and seed is evaluated).
    #[arg(long, value_enum)]
    pub stage: Option<Stage>,
}

impl PipelineArgs {
    /// The configuration the flags name: the file's, or the built-in quick one.
    pub fn config(&self) -> Result<PipelineConfig> {
        match &self.config {
            Some(path) => PipelineConfig::load(path),
            None => Ok(PipelineConfig::default()),
        }
    }

    /// The run these flags ask for (`--print-config` aside, which is the binary's to print).
    pub fn spec(&self, device: ComputeDevice) -> Result<PipelineSpec> {
        Ok(PipelineSpec {
            device,
            shard: self.shard,
            stage: self.stage,
            ..PipelineSpec::new(self.config()?, &self.out)
        })
    }
}
