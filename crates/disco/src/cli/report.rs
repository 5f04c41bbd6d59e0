//! `disco report`'s flags, made into a [`ReportSpec`].

use std::path::PathBuf;

use crate::report::{HeadlineColumn, ReportSpec, DEFAULT_KEEP};

/// Arguments of `disco report`.
#[derive(Clone, Debug, clap::Args)]
pub struct ReportArgs {
    /// Cell files of `disco eval`, or directories searched recursively for `*.json` cells.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Directory that receives `report.md` and the charts (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Heading of the report and caption prefix of the charts.
    #[arg(long)]
    pub title: Option<String>,
    /// A summary table first, one column per LABEL:RULE:METRIC (METRIC strict or
    /// target-first), e.g. `base:none:strict,student:none:strict`: the research's Table 1
    /// layout for `disco pipeline`.
    #[arg(long, value_delimiter = ',')]
    pub headline: Vec<HeadlineColumn>,
    /// Measure every other label against LABEL (say, the merged multitask student): a table
    /// of each label's strict success as a share of LABEL's, per task, and whether it keeps at
    /// least `--keep` of it on every task (issue 8's bar for a continual method).
    #[arg(long, value_name = "LABEL")]
    pub reference: Option<String>,
    /// The share of `--reference`'s strict success a label must keep on every task.
    #[arg(long, default_value_t = DEFAULT_KEEP, requires = "reference")]
    pub keep: f64,
}

impl From<&ReportArgs> for ReportSpec {
    fn from(a: &ReportArgs) -> Self {
        ReportSpec {
            inputs: a.inputs.clone(),
            out: a.out.clone(),
            title: a.title.clone(),
            headline: a.headline.clone(),
            reference: a.reference.clone(),
            keep: a.keep,
        }
    }
}
