//! `disco forgetting`'s flags, made into a [`ForgettingSpec`].

use std::path::PathBuf;

use crate::report::ForgettingSpec;

/// Arguments of `disco forgetting`.
#[derive(Clone, Debug, clap::Args)]
pub struct ForgettingArgs {
    /// Cell files of `disco continual`, or directories searched recursively for them; each
    /// must sit in an `ORDERING/MODE/` directory (ORDERING: the tasks joined by `+`).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Directory that receives `forgetting.md` and its charts (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Heading of the report and caption prefix of the charts.
    #[arg(long)]
    pub title: Option<String>,
}

impl From<&ForgettingArgs> for ForgettingSpec {
    fn from(a: &ForgettingArgs) -> Self {
        ForgettingSpec {
            inputs: a.inputs.clone(),
            out: a.out.clone(),
            title: a.title.clone(),
        }
    }
}
