//! `disco report`: the tables and figures of an evaluation sweep, from its cell files.
//!
//! `disco eval` writes one file per cell (policy label × task × early-stop rule × seed). The
//! report groups cells over seeds: every table entry is the mean ± sample standard deviation
//! across seeds (the spread the research reports), and every chart draws each seed as a dot
//! over its bar, so a mean is never read without the seeds behind it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

mod aggregate;
mod charts;
mod forgetting;
mod markdown;
mod matrix;

pub use forgetting::{
    position_name, run_forgetting, ForgettingSpec, EARLIER, FORGETTING_FILE, POOLED,
};
pub use matrix::write_matrix;

pub use aggregate::Metric;
use aggregate::{aggregate, cell_files, read_cells, rules};
use charts::{chart_file, chart_png, ensure_font};
pub use charts::{chart_size, FONT_ENV};
use markdown::{check_reference, render_markdown};

use crate::eval::{EvalCell, ShownRecord};
use crate::output::write_file_atomic;
use crate::rollout::PolicyTiming;

/// What `disco report` writes: the tables and charts of a set of evaluation cells.
#[derive(Clone, Debug, PartialEq)]
pub struct ReportSpec {
    /// Cell files of `disco eval`, or directories searched recursively for `*.json` cells.
    pub inputs: Vec<PathBuf>,
    /// Directory that receives `report.md` and the charts (created if needed).
    pub out: PathBuf,
    /// Heading of the report and caption prefix of the charts.
    pub title: Option<String>,
    /// A summary table first, one column per LABEL:RULE:METRIC (METRIC strict or
    /// target-first), e.g. `base:none:strict,student:none:strict`: the research's Table 1
    /// layout for `disco pipeline`.
    pub headline: Vec<HeadlineColumn>,
    /// Measure every other label against LABEL (say, the merged multitask student): a table
    /// of each label's strict success as a share of LABEL's, per task, and whether it keeps at
    /// least `--keep` of it on every task (issue 8's bar for a continual method).
    pub reference: Option<String>,
    /// The share of `--reference`'s strict success a label must keep on every task.
    pub keep: f64,
}

/// One column of the headline table: one label's rate under one early-stop rule.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadlineColumn {
    pub label: String,
    pub early_stop: String,
    pub metric: Metric,
}

impl HeadlineColumn {
    pub fn new(label: &str, early_stop: &str, metric: Metric) -> Self {
        Self {
            label: label.into(),
            early_stop: early_stop.into(),
            metric,
        }
    }
}

impl std::str::FromStr for HeadlineColumn {
    type Err = String;

    /// `LABEL:RULE:METRIC`, split from the right (labels may hold `:`).
    fn from_str(s: &str) -> Result<Self, String> {
        let mut parts = s.rsplitn(3, ':');
        let (Some(metric), Some(rule), Some(label)) = (parts.next(), parts.next(), parts.next())
        else {
            return Err(format!("{s:?}: expected LABEL:RULE:METRIC"));
        };
        let metric = [Metric::Strict, Metric::TargetFirst]
            .into_iter()
            .find(|m| m.short() == metric)
            .ok_or_else(|| format!("{s:?}: metric {metric:?} is not strict or target-first"))?;
        rule.parse::<disco_sim::EarlyStop>()
            .map_err(|e| format!("{s:?}: {e}"))?;
        Ok(Self::new(label, rule, metric))
    }
}

/// The share of the reference a label must keep when `--keep` is not given: issue 8's bar,
/// 80 % of the merged multitask student's strict success on every task.
pub const DEFAULT_KEEP: f64 = 0.8;

/// The heading when `--title` is not given.
pub const DEFAULT_TITLE: &str = "DiSCo evaluation";

/// Name of the markdown file inside `--out`.
pub const MARKDOWN_FILE: &str = "report.md";

/// Chart height in pixels.
pub const CHART_HEIGHT: u32 = 500;

/// Minimum chart width in pixels; wider charts give every task room for its name.
pub const CHART_MIN_WIDTH: u32 = 1000;

/// Horizontal pixels per task group, enough for the longest task name (`blue_push_right`).
const PIXELS_PER_TASK: u32 = 130;

/// Mean and spread of one quantity over seeds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 for a single seed.
    pub std: f64,
}

impl MeanStd {
    /// Mean and sample standard deviation of `values` (0 ± 0 for none).
    pub fn of(values: &[f64]) -> MeanStd {
        let n = values.len();
        if n == 0 {
            return MeanStd {
                mean: 0.0,
                std: 0.0,
            };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = if n > 1 {
            values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64
        } else {
            0.0
        };
        MeanStd {
            mean,
            std: var.sqrt(),
        }
    }

    /// An entry over `seeds` seeds with `decimals` places: "mean ± std", or the mean alone for
    /// one seed, whose spread is not measured (not zero).
    pub(crate) fn text(&self, seeds: usize, decimals: usize) -> String {
        match seeds {
            0 | 1 => format!("{:.*}", decimals, self.mean),
            _ => format!("{:.*} ± {:.*}", decimals, self.mean, decimals, self.std),
        }
    }
}

/// One (label, task, early-stop rule) aggregated over its seeds. The per-seed vectors follow
/// `seeds` (ascending).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReportRow {
    pub label: String,
    pub task: String,
    pub early_stop: String,
    pub seeds: Vec<u64>,
    /// Episodes of each seed's cell.
    pub episodes: Vec<usize>,
    pub strict: MeanStd,
    pub target_first: MeanStd,
    pub strict_per_seed: Vec<f64>,
    pub target_first_per_seed: Vec<f64>,
    /// Mean over seeds of each first-event fraction (an event a seed never saw counts as 0).
    pub first_events: BTreeMap<String, f64>,
    /// The cell files behind this row, in seed order.
    pub files: Vec<PathBuf>,
}

impl ReportRow {
    /// "2 seeds × 50 episodes" (or a range of episode counts when the seeds differ).
    pub fn shape(&self) -> String {
        let lo = self.episodes.iter().min().copied().unwrap_or(0);
        let hi = self.episodes.iter().max().copied().unwrap_or(0);
        let episodes = if lo == hi {
            lo.to_string()
        } else {
            format!("{lo}–{hi}")
        };
        let s = if self.seeds.len() == 1 { "" } else { "s" };
        format!("{} seed{s} × {episodes} episodes", self.seeds.len())
    }
}

/// What `run_report` produced.
#[derive(Clone, Debug)]
pub struct Report {
    /// Rows ordered by early-stop rule (name), label (first seen), task (name).
    pub rows: Vec<ReportRow>,
    pub markdown: PathBuf,
    pub charts: Vec<PathBuf>,
}

/// A cell with the file it came from (for error messages and the rows' provenance).
struct LoadedCell {
    path: PathBuf,
    cell: EvalCell,
}

/// Runs `disco report`: reads every cell, checks the set (no duplicates), then writes the
/// markdown and the charts into `--out`. Inputs and the chart font are checked before anything
/// is written.
pub fn run_report(args: &ReportSpec) -> Result<Report> {
    let files = cell_files(&args.inputs)?;
    let cells = read_cells(&files)?;
    let rows = aggregate(&cells)?;
    if let Some(reference) = &args.reference {
        check_reference(&rows, reference, args.keep)?;
    }
    ensure_font()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let title = args.title.as_deref().unwrap_or(DEFAULT_TITLE);
    let mut charts = Vec::new();
    for rule in rules(&rows) {
        for metric in [Metric::Strict, Metric::TargetFirst] {
            let path = args.out.join(chart_file(metric, &rule));
            let png = chart_png(title, &rows, &rule, metric)
                .with_context(|| format!("drawing {}", path.display()))?;
            write_file_atomic(&path, &png)?;
            charts.push(path);
        }
    }
    let markdown = args.out.join(MARKDOWN_FILE);
    let md = render_markdown(title, &rows, &cells, args);
    write_file_atomic(&markdown, md.as_bytes())?;
    Ok(Report {
        rows,
        markdown,
        charts,
    })
}

#[cfg(test)]
mod tests {
    use super::aggregate::*;
    use super::charts::*;
    use super::markdown::*;
    use super::*;

    #[test]
    fn missing_font_lists_the_paths_tried() {
        let tried = [
            PathBuf::from("/nonexistent/a.ttf"),
            PathBuf::from("/nonexistent/b.ttf"),
        ];
        let msg = first_existing(&tried).unwrap_err().to_string();
        assert!(
            msg.contains("/nonexistent/a.ttf, /nonexistent/b.ttf") && msg.contains(FONT_ENV),
            "{msg}"
        );
        assert_eq!(msg.lines().count(), 1);
    }

    #[test]
    fn headline_columns_parse_from_the_right_and_name_bad_parts() {
        let c: HeadlineColumn = "a:b:none:target-first".parse().unwrap();
        assert_eq!(c, HeadlineColumn::new("a:b", "none", Metric::TargetFirst));
        for (bad, needle) in [
            ("base:none", "LABEL:RULE:METRIC"),
            ("base:none:mean", "\"mean\""),
            ("base:sometimes:strict", "sometimes"),
        ] {
            let err = bad.parse::<HeadlineColumn>().unwrap_err();
            assert!(err.contains(needle), "{bad}: {err}");
        }
    }

    #[test]
    fn sample_std_and_rule_names() {
        let m = MeanStd::of(&[0.2, 0.4]);
        assert!((m.mean - 0.3).abs() < 1e-12 && (m.std - 0.02f64.sqrt()).abs() < 1e-12);
        assert_eq!(MeanStd::of(&[0.7]).std, 0.0);
        assert_eq!(m.text(2, 3), "0.300 ± 0.141");
        assert_eq!(MeanStd::of(&[0.7]).text(1, 2), "0.70");
        assert_eq!(file_safe("first-motion"), "first-motion");
        assert_eq!(file_safe("a/b c"), "a_b_c");
        assert!(
            event_rank("door_left") < event_rank("pink_block")
                && event_rank("pink_block") < event_rank("none")
        );
    }
}
