//! `disco report`: the tables and figures of an evaluation sweep, from its cell files.
//!
//! `disco eval` writes one file per cell (policy label × task × early-stop rule × seed). The
//! report groups cells over seeds: every table entry is the mean ± sample standard deviation
//! across seeds (the spread the research reports), and every chart draws each seed as a dot
//! over its bar, so a mean is never read without the seeds behind it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use serde::Serialize;

mod forgetting;
mod matrix;

pub use forgetting::{
    position_name, run_forgetting, ForgettingArgs, EARLIER, FORGETTING_FILE, POOLED,
};
pub use matrix::write_matrix;

use crate::eval::EvalCell;
use crate::output::write_file_atomic;
use crate::rollout::PolicyTiming;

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
pub fn run_report(args: &ReportArgs) -> Result<Report> {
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

// ---- inputs ----

/// The cell files named by `inputs`: files as given, directories searched recursively for
/// `*.json` (sorted, so the report does not depend on directory order). A file reached twice
/// (a directory and a file inside it) counts once.
fn cell_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        if !input.exists() {
            bail!("input {} does not exist", input.display());
        }
        if input.is_dir() {
            json_files_under(input, &mut files)?;
        } else {
            files.push(input.clone());
        }
    }
    let mut seen = BTreeSet::new();
    files.retain(|f| seen.insert(std::fs::canonicalize(f).unwrap_or_else(|_| f.clone())));
    if files.is_empty() {
        let names: Vec<String> = inputs.iter().map(|p| p.display().to_string()).collect();
        bail!("no evaluation cells (*.json) found in {}", names.join(", "));
    }
    Ok(files)
}

/// Every file as a cell; the first that is not one fails the report, named.
fn read_cells(files: &[PathBuf]) -> Result<Vec<LoadedCell>> {
    let mut cells = Vec::with_capacity(files.len());
    for path in files {
        cells.push(LoadedCell {
            path: path.clone(),
            cell: EvalCell::read(path)?,
        });
    }
    Ok(cells)
}

/// Appends the `*.json` files below `dir` in name order, depth first.
fn json_files_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries = std::fs::read_dir(dir)
        .and_then(|rd| {
            rd.map(|e| e.map(|e| e.path()))
                .collect::<std::io::Result<Vec<_>>>()
        })
        .with_context(|| format!("cannot list {}", dir.display()))?;
    entries.sort();
    for path in entries {
        if path.is_dir() {
            json_files_under(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "json") {
            out.push(path);
        }
    }
    Ok(())
}

// ---- aggregation ----

/// Groups cells over seeds. Two cells with the same label, task, rule and seed are an error:
/// averaging them would count a seed twice.
fn aggregate(cells: &[LoadedCell]) -> Result<Vec<ReportRow>> {
    check_duplicates(cells)?;
    let labels = labels_in_order(cells);
    let mut groups: BTreeMap<(String, usize, String), Vec<&LoadedCell>> = BTreeMap::new();
    for c in cells {
        let label = labels
            .iter()
            .position(|l| *l == c.cell.label)
            .expect("label listed");
        groups
            .entry((c.cell.early_stop.clone(), label, c.cell.task.clone()))
            .or_default()
            .push(c);
    }
    Ok(groups.into_values().map(row_of).collect())
}

/// Fails on the first (label, task, rule, seed) given by two files, naming both.
fn check_duplicates(cells: &[LoadedCell]) -> Result<()> {
    let mut seen: HashMap<(&str, &str, &str, u64), &Path> = HashMap::new();
    for c in cells {
        let e = &c.cell;
        if let Some(first) = seen.insert((&e.label, &e.task, &e.early_stop, e.seed), &c.path) {
            bail!(
                "duplicate cell (label {}, task {}, early stop {}, seed {}): {} and {}",
                e.label,
                e.task,
                e.early_stop,
                e.seed,
                first.display(),
                c.path.display()
            );
        }
    }
    Ok(())
}

/// Labels in the order the inputs first name them: the command line decides the columns
/// (baseline first, say), and sorted directory listings keep it deterministic.
fn labels_in_order(cells: &[LoadedCell]) -> Vec<String> {
    let mut labels: Vec<String> = Vec::new();
    for c in cells {
        if !labels.contains(&c.cell.label) {
            labels.push(c.cell.label.clone());
        }
    }
    labels
}

/// One row from the cells of one (label, task, rule) group.
fn row_of(mut group: Vec<&LoadedCell>) -> ReportRow {
    group.sort_by_key(|c| c.cell.seed);
    let strict: Vec<f64> = group
        .iter()
        .map(|c| c.cell.summary.strict_success)
        .collect();
    let first: Vec<f64> = group
        .iter()
        .map(|c| c.cell.summary.target_first_motion)
        .collect();
    let mut first_events = BTreeMap::new();
    for c in &group {
        for (event, fraction) in &c.cell.summary.first_events {
            *first_events.entry(event.clone()).or_insert(0.0) += fraction / group.len() as f64;
        }
    }
    let head = &group[0].cell;
    ReportRow {
        label: head.label.clone(),
        task: head.task.clone(),
        early_stop: head.early_stop.clone(),
        seeds: group.iter().map(|c| c.cell.seed).collect(),
        episodes: group.iter().map(|c| c.cell.summary.episodes).collect(),
        strict: MeanStd::of(&strict),
        target_first: MeanStd::of(&first),
        strict_per_seed: strict,
        target_first_per_seed: first,
        first_events,
        files: group.iter().map(|c| c.path.clone()).collect(),
    }
}

/// Early-stop rules present, by name.
fn rules(rows: &[ReportRow]) -> Vec<String> {
    rows.iter()
        .map(|r| r.early_stop.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// Labels of `rule`'s rows in row order (first seen).
pub(crate) fn labels_of(rows: &[ReportRow], rule: &str) -> Vec<String> {
    let mut labels: Vec<String> = Vec::new();
    for r in rows.iter().filter(|r| r.early_stop == rule) {
        if !labels.contains(&r.label) {
            labels.push(r.label.clone());
        }
    }
    labels
}

/// Tasks of `rule`'s rows, by name.
pub(crate) fn tasks_of(rows: &[ReportRow], rule: &str) -> Vec<String> {
    rows.iter()
        .filter(|r| r.early_stop == rule)
        .map(|r| r.task.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

pub(crate) fn find<'a>(
    rows: &'a [ReportRow],
    rule: &str,
    label: &str,
    task: &str,
) -> Option<&'a ReportRow> {
    rows.iter()
        .find(|r| r.early_stop == rule && r.label == label && r.task == task)
}

/// The two success rates a table or chart can show.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Metric {
    Strict,
    TargetFirst,
}

impl Metric {
    pub(crate) fn file_stem(self) -> &'static str {
        match self {
            Metric::Strict => "strict",
            Metric::TargetFirst => "target_first",
        }
    }

    pub(crate) fn title(self) -> &'static str {
        match self {
            Metric::Strict => "Strict success",
            Metric::TargetFirst => "Target-first motion",
        }
    }

    fn short(self) -> &'static str {
        match self {
            Metric::Strict => "strict",
            Metric::TargetFirst => "target-first",
        }
    }

    pub(crate) fn of(self, row: &ReportRow) -> (MeanStd, &[f64]) {
        match self {
            Metric::Strict => (row.strict, &row.strict_per_seed),
            Metric::TargetFirst => (row.target_first, &row.target_first_per_seed),
        }
    }
}

// ---- markdown ----

/// The whole `report.md`: per rule the two success tables, their footnote and the first-event
/// tables; provenance last.
fn render_markdown(
    title: &str,
    rows: &[ReportRow],
    cells: &[LoadedCell],
    args: &ReportArgs,
) -> String {
    let mut md = format!("# {title}\n\n");
    let seeds: usize = rows.iter().map(|r| r.seeds.len()).sum();
    md += &format!(
        "{seeds} evaluation cells, {} (label, task, early-stop) groups.\n\n",
        rows.len()
    );
    if !args.headline.is_empty() {
        md += &headline_table(rows, &args.headline);
    }
    for rule in rules(rows) {
        md += &format!("## Early stop: {rule}\n\n");
        for metric in [Metric::Strict, Metric::TargetFirst] {
            md += &format!(
                "### {}\n\n{}\n",
                metric.title(),
                success_table(rows, &rule, metric)
            );
        }
        md += &footnote(rows, &rule);
        if let Some(reference) = &args.reference {
            md += &share_table(rows, &rule, reference, args.keep);
        }
        for metric in [Metric::Strict, Metric::TargetFirst] {
            md += &format!(
                "![{} ({rule})]({})\n\n",
                metric.title(),
                chart_file(metric, &rule)
            );
        }
        for label in labels_of(rows, &rule) {
            md += &format!(
                "### First events: {label} ({rule})\n\n{}\n",
                first_event_table(rows, &rule, &label)
            );
        }
    }
    md + &cost_table(cells) + &provenance(cells)
}

/// Deployment cost per label: policy time per action chunk inside the rollouts, summed over
/// the label's cells, and its ratio to the cheapest label (the point of consolidation: a
/// student costs what the base costs, a DynaGuide teacher several times more). Empty when no
/// cell was timed.
fn cost_table(cells: &[LoadedCell]) -> String {
    let mut costs: Vec<(String, usize, PolicyTiming)> = Vec::new();
    for label in labels_in_order(cells) {
        let timed: Vec<PolicyTiming> = cells
            .iter()
            .filter(|c| c.cell.label == label)
            .filter_map(|c| c.cell.policy_timing)
            .collect();
        if timed.is_empty() {
            continue;
        }
        let total: PolicyTiming = timed.iter().copied().sum();
        costs.push((label, timed.len(), total));
    }
    let Some(cheapest) = costs
        .iter()
        .map(|(_, _, t)| t.ms_per_chunk())
        .min_by(f64::total_cmp)
    else {
        return String::new();
    };
    let columns = [
        "cells",
        "chunks",
        "mean batch",
        "ms per call",
        "ms per chunk",
        "× cheapest",
    ];
    let mut t = table_header("policy", &columns.map(String::from));
    for (label, n, total) in &costs {
        t += &table_line(
            label,
            [
                n.to_string(),
                total.chunks.to_string(),
                format!("{:.1}", total.mean_batch()),
                format!("{:.1}", total.ms_per_call()),
                format!("{:.2}", total.ms_per_chunk()),
                format!("{:.2}", total.ms_per_chunk() / cheapest),
            ]
            .into_iter(),
        );
    }
    format!(
        "## Deployment cost\n\nPolicy time inside the rollouts (DDIM sampling, and guidance where \
         steered), batched over the environments that needed a chunk.\n\n{t}\n"
    )
}

/// Rows every task, columns the requested (label, rule, metric) rates as "mean ± std (n)"
/// over seeds, "—" where a column lacks the task.
fn headline_table(rows: &[ReportRow], columns: &[HeadlineColumn]) -> String {
    let names: Vec<String> = columns
        .iter()
        .map(|c| format!("{} {} ({})", c.label, c.metric.short(), c.early_stop))
        .collect();
    let tasks: BTreeSet<&str> = rows.iter().map(|r| r.task.as_str()).collect();
    let mut t = table_header("task", &names);
    for task in tasks {
        let entries = columns.iter().map(|c| {
            find(rows, &c.early_stop, &c.label, task).map_or("—".to_string(), |r| {
                let (m, _) = c.metric.of(r);
                format!("{} ({})", m.text(r.seeds.len(), 3), r.seeds.len())
            })
        });
        t += &table_line(task, entries);
    }
    format!(
        "## Summary\n\n{t}\nMean ± sample standard deviation over seeds (their number in \
         parentheses).\n\n"
    )
}

/// Rows tasks, columns labels, entries "mean ± std" (the mean alone for one seed; "—" where
/// a label lacks the task).
fn success_table(rows: &[ReportRow], rule: &str, metric: Metric) -> String {
    let labels = labels_of(rows, rule);
    let mut t = table_header("task", &labels);
    for task in tasks_of(rows, rule) {
        let entries = labels.iter().map(|l| {
            find(rows, rule, l, &task).map_or("—".to_string(), |r| {
                let (m, _) = metric.of(r);
                m.text(r.seeds.len(), 3)
            })
        });
        t += &table_line(&task, entries);
    }
    t
}

/// Fails unless `reference` labels some row and `keep` is a share above 0.
fn check_reference(rows: &[ReportRow], reference: &str, keep: f64) -> Result<()> {
    if !(keep > 0.0 && keep.is_finite()) {
        bail!("--keep {keep}: give a share above 0, such as 0.8");
    }
    if !rows.iter().any(|r| r.label == reference) {
        let labels = distinct(rows.iter().map(|r| r.label.clone()));
        bail!(
            "--reference {reference}: no cell has this label (labels: {})",
            labels.join(", ")
        );
    }
    Ok(())
}

/// Rows the labels other than `reference`, columns the tasks `reference` was evaluated on
/// under `rule`: each label's mean strict success as a percentage of the reference's, and
/// whether it keeps `keep` of it on every one of those tasks (a task the label lacks fails
/// it). A share of a reference at 0 is undefined ("—") and kept by anything. Empty when the
/// reference has no row under `rule`.
fn share_table(rows: &[ReportRow], rule: &str, reference: &str, keep: f64) -> String {
    let tasks: Vec<(String, f64)> = tasks_of(rows, rule)
        .into_iter()
        .filter_map(|t| find(rows, rule, reference, &t).map(|r| (t, r.strict.mean)))
        .collect();
    if tasks.is_empty() {
        return String::new();
    }
    let mut columns: Vec<String> = tasks.iter().map(|(t, _)| t.clone()).collect();
    columns.push(format!("≥ {:.0} % on every task", 100.0 * keep));
    let mut t = table_header("label", &columns);
    for label in labels_of(rows, rule).iter().filter(|l| *l != reference) {
        let strict = |task: &str| find(rows, rule, label, task).map(|r| r.strict.mean);
        let kept = tasks
            .iter()
            .all(|(task, of)| strict(task).is_some_and(|m| m >= keep * of));
        let shares = tasks.iter().map(|(task, of)| match strict(task) {
            Some(m) if *of > 0.0 => format!("{:.0} %", 100.0 * m / of),
            _ => "—".to_string(),
        });
        let bar = if kept { "yes" } else { "no" }.to_string();
        t += &table_line(label, shares.chain(std::iter::once(bar)));
    }
    format!(
        "### Strict success as a share of {reference}'s\n\nMeans over seeds; a label keeps the \
         bar when its mean is at least {:.0} % of {reference}'s on every task {reference} was \
         evaluated on.\n\n{t}\n",
        100.0 * keep
    )
}

/// What each entry of `rule`'s tables averages: seeds × episodes, or every distinct shape
/// when cells differ.
fn footnote(rows: &[ReportRow], rule: &str) -> String {
    let shapes: BTreeSet<String> = rows
        .iter()
        .filter(|r| r.early_stop == rule)
        .map(ReportRow::shape)
        .collect();
    let shapes: Vec<String> = shapes.into_iter().collect();
    let per_cell = if shapes.len() == 1 {
        format!("{} per cell", shapes[0])
    } else {
        format!("cells differ: {}", shapes.join("; "))
    };
    format!("Mean ± sample standard deviation over seeds; {per_cell}; early stop: {rule}.\n\n")
}

/// Rows tasks, columns the first events any task saw; entries mean fractions over seeds.
fn first_event_table(rows: &[ReportRow], rule: &str, label: &str) -> String {
    let mine: Vec<&ReportRow> = rows
        .iter()
        .filter(|r| r.early_stop == rule && r.label == label)
        .collect();
    let mut events: Vec<String> = mine
        .iter()
        .flat_map(|r| r.first_events.keys().cloned())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    events.sort_by_key(|e| event_rank(e));
    let mut t = table_header("task", &events);
    for r in mine {
        let entries = events
            .iter()
            .map(|e| format!("{:.3}", r.first_events.get(e).copied().unwrap_or(0.0)));
        t += &table_line(&r.task, entries);
    }
    t
}

/// Event columns in the simulator's order, unknown names after them, "none" last.
fn event_rank(name: &str) -> (usize, String) {
    if name == "none" {
        return (usize::MAX, String::new());
    }
    let known = disco_sim::Event::ALL.iter().position(|e| e.name() == name);
    (
        known.unwrap_or(disco_sim::Event::ALL.len()),
        name.to_string(),
    )
}

fn table_header(first: &str, columns: &[String]) -> String {
    let mut t = table_line(first, columns.iter().cloned());
    t += &format!("|{}\n", "---|".repeat(columns.len() + 1));
    t
}

fn table_line(first: &str, entries: impl Iterator<Item = String>) -> String {
    let mut line = format!("| {} |", md_escape(first));
    for e in entries {
        line += &format!(" {} |", md_escape(&e));
    }
    line + "\n"
}

/// A label or task name with `|` would split a table cell.
fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

/// The distinct commands, machines and revisions behind the cells, in first-seen order.
fn provenance(cells: &[LoadedCell]) -> String {
    let commands = distinct(cells.iter().map(|c| c.cell.command.clone()));
    let machines = distinct(cells.iter().map(|c| c.cell.machine.clone()));
    let revisions = distinct(cells.iter().map(|c| {
        c.cell
            .git_revision
            .clone()
            .unwrap_or_else(|| "unknown".into())
    }));
    let mut md = "## Provenance\n\nCommands:\n\n```text\n".to_string();
    md += &commands.join("\n");
    md += "\n```\n\nMachines:\n\n";
    md += &machines
        .iter()
        .map(|m| format!("- {m}\n"))
        .collect::<String>();
    md += "\nGit revisions:\n\n";
    md += &revisions
        .iter()
        .map(|r| format!("- {r}\n"))
        .collect::<String>();
    md
}

fn distinct(items: impl Iterator<Item = String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

// ---- charts ----

/// Bar colours by label (Tableau 10): distinct, and readable with black seed dots on top.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// A chart's file name inside `--out`, e.g. `strict_first-motion.png`.
fn chart_file(metric: Metric, rule: &str) -> String {
    format!("{}_{}.png", metric.file_stem(), file_safe(rule))
}

/// Pixel size of a chart with `tasks` task groups.
pub fn chart_size(tasks: usize) -> (u32, u32) {
    (
        CHART_MIN_WIDTH.max(PIXELS_PER_TASK * tasks as u32 + 120),
        CHART_HEIGHT,
    )
}

/// A chart file name part from a rule name (rules come from JSON, so they may hold anything).
fn file_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// One rule's chart of `metric` as PNG bytes: per task a group of bars (one per label), the
/// bar the mean, a ±std error bar, and one dot per seed.
fn chart_png(title: &str, rows: &[ReportRow], rule: &str, metric: Metric) -> Result<Vec<u8>> {
    let tasks = tasks_of(rows, rule);
    let (w, h) = chart_size(tasks.len());
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    draw_chart(
        &mut rgb,
        (w, h),
        &format!("{title}: {} (early stop {rule})", metric.title()),
        rows,
        rule,
        &tasks,
        metric,
    )
    .map_err(|e| anyhow!("{e}"))?;
    encode_png(&rgb, w, h)
}

pub(crate) type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

fn draw_chart(
    rgb: &mut [u8],
    size: (u32, u32),
    caption: &str,
    rows: &[ReportRow],
    rule: &str,
    tasks: &[String],
    metric: Metric,
) -> DrawResult {
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE)?;
    // The legend gets its own strip below the chart: inside the plot it would hide bars.
    let (plot, legend) = root.split_vertically(size.1 - LEGEND_HEIGHT);
    let name_at = |x: &f64| {
        tasks
            .get(x.floor().max(0.0) as usize)
            .cloned()
            .unwrap_or_default()
    };
    // The largest size up to 22 px at which the caption fits: a long `--title` would
    // otherwise be cut at both edges.
    let mut caption_px = 22;
    while caption_px > 10
        && root
            .estimate_text_size(caption, &("sans-serif", caption_px).into_text_style(&root))?
            .0
            > size.0 - 30
    {
        caption_px -= 1;
    }
    let mut chart = ChartBuilder::on(&plot)
        .caption(caption, ("sans-serif", caption_px))
        .margin(15)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(TaskAxis::new(tasks.len()), 0.0..1.0)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(tasks.len())
        .x_label_formatter(&name_at)
        .y_labels(11)
        .y_label_formatter(&|y| format!("{y:.1}"))
        .y_desc(metric.title())
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(TRANSPARENT)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw()?;
    let labels = labels_of(rows, rule);
    let width = 0.8 / labels.len() as f64;
    for (j, label) in labels.iter().enumerate() {
        let bars: Vec<(f64, &ReportRow)> = tasks
            .iter()
            .enumerate()
            .filter_map(|(i, t)| {
                find(rows, rule, label, t).map(|r| (i as f64 + 0.1 + j as f64 * width, r))
            })
            .collect();
        draw_bars(&mut chart, &bars, width, colour(j), metric)?;
    }
    draw_legend(&legend, &labels)?;
    root.present()?;
    Ok(())
}

/// Pixels below the chart for the legend.
const LEGEND_HEIGHT: u32 = 30;

fn colour(label_index: usize) -> RGBColor {
    PALETTE[label_index % PALETTE.len()]
}

/// One row of colour swatches and label names, centred.
fn draw_legend(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    labels: &[String],
) -> DrawResult {
    let font: TextStyle = ("sans-serif", 15).into();
    let (swatch, gap) = (14i32, 28i32);
    let widths: Vec<i32> = labels
        .iter()
        .map(|l| area.estimate_text_size(l, &font).map(|(w, _)| w as i32))
        .collect::<std::result::Result<_, _>>()?;
    let total: i32 =
        widths.iter().map(|w| swatch + 6 + w).sum::<i32>() + gap * (labels.len() as i32 - 1).max(0);
    let mut x = (area.dim_in_pixel().0 as i32 - total).max(0) / 2;
    for (j, (label, w)) in labels.iter().zip(widths).enumerate() {
        area.draw(&Rectangle::new(
            [(x, 6), (x + swatch, 6 + swatch)],
            colour(j).filled(),
        ))?;
        area.draw(&Text::new(
            label.as_str(),
            (x + swatch + 6, 5),
            font.clone(),
        ))?;
        x += swatch + 6 + w + gap;
    }
    Ok(())
}

type Chart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<TaskAxis, RangedCoordf64>>;

/// The x axis: task `i` spans `i..i + 1` (a float axis, since bars sit at fractions of a
/// task) with its tick, and so its name, at the centre. Plotters' float axes pick round
/// numbers as ticks and have no default label formatting, hence this axis of our own.
struct TaskAxis {
    inner: RangedCoordf64,
    tasks: usize,
}

impl TaskAxis {
    fn new(tasks: usize) -> Self {
        TaskAxis {
            inner: (0.0..tasks as f64).into(),
            tasks,
        }
    }
}

impl Ranged for TaskAxis {
    type ValueType = f64;
    type FormatOption = DefaultFormatting;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, _hint: H) -> Vec<f64> {
        (0..self.tasks).map(|i| i as f64 + 0.5).collect()
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

/// One label's bars (each given by its left edge), error bars and seed dots.
fn draw_bars(
    chart: &mut Chart,
    bars: &[(f64, &ReportRow)],
    width: f64,
    colour: RGBColor,
    metric: Metric,
) -> DrawResult {
    let rects = bars.iter().map(|&(x, r)| {
        Rectangle::new(
            [
                (x + 0.05 * width, 0.0),
                (x + 0.95 * width, metric.of(r).0.mean),
            ],
            colour.filled(),
        )
    });
    chart.draw_series(rects)?;
    for &(x, r) in bars {
        let (m, per_seed) = metric.of(r);
        let mid = x + width / 2.0;
        let (lo, hi) = ((m.mean - m.std).max(0.0), (m.mean + m.std).min(1.0));
        let cap = width * 0.15;
        let lines = [
            vec![(mid, lo), (mid, hi)],
            vec![(mid - cap, lo), (mid + cap, lo)],
            vec![(mid - cap, hi), (mid + cap, hi)],
        ];
        chart.draw_series(
            lines
                .into_iter()
                .map(|l| PathElement::new(l, BLACK.stroke_width(2))),
        )?;
        let n = per_seed.len() as f64;
        let dots = per_seed.iter().enumerate().map(|(k, &v)| {
            Circle::new(
                (x + width * (k as f64 + 1.0) / (n + 1.0), v),
                4,
                BLACK.filled(),
            )
        });
        chart.draw_series(dots)?;
    }
    Ok(())
}

/// 8-bit RGB pixels to PNG bytes.
pub(crate) fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let image = disco_io::ImageView::new(w as usize, h as usize, rgb);
    disco_io::encode_png(image, disco_io::PngCompression::Default, &mut bytes)?;
    Ok(bytes)
}

// ---- font ----

/// Environment variable naming the chart font (a `.ttf` file).
pub const FONT_ENV: &str = "DISCO_FONT";

/// Where DejaVu Sans lives on Debian, Arch and Fedora.
const SYSTEM_FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// The font registered for this process (plotters keeps one global table).
static FONT: OnceLock<PathBuf> = OnceLock::new();

/// Registers the charts' "sans-serif" font once per process. Plotters is built without
/// fontconfig/freetype (nothing to install on a fresh machine), so the font is a TTF file
/// read at run time.
pub(crate) fn ensure_font() -> Result<()> {
    if FONT.get().is_some() {
        return Ok(());
    }
    let path = first_existing(&font_candidates())?;
    let bytes =
        std::fs::read(&path).with_context(|| format!("cannot read font {}", path.display()))?;
    // Plotters wants 'static font data; one font per process, so leaking it is bounded.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| {
        anyhow!(
            "{}: not a usable TrueType font (set {FONT_ENV} to another .ttf)",
            path.display()
        )
    })?;
    FONT.get_or_init(|| path);
    Ok(())
}

/// `$DISCO_FONT` (when set), then the usual DejaVu Sans paths.
fn font_candidates() -> Vec<PathBuf> {
    let env = std::env::var_os(FONT_ENV).map(PathBuf::from);
    env.into_iter()
        .chain(SYSTEM_FONTS.iter().map(PathBuf::from))
        .collect()
}

/// The first candidate that exists, or an error listing every path tried.
fn first_existing(candidates: &[PathBuf]) -> Result<PathBuf> {
    if let Some(found) = candidates.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    bail!(
        "no chart font found (tried {}); set {FONT_ENV} to a .ttf file",
        tried.join(", ")
    )
}

#[cfg(test)]
mod tests {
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
