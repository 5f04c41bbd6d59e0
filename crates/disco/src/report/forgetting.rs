//! `disco forgetting`: a continual run's final checkpoints by where each task came in its
//! ordering — the forgetting curve behind the research's pooled numbers.
//!
//! `disco continual` writes ordering `T1+T2+…+Tn`'s cells into `…/T1+T2+…+Tn/MODE/` (MODE
//! `unguided` or `dynaguide`), so a cell's ordering is the name of the directory above its
//! own. Per label (a method, steered or not) and early-stop rule this report gives strict
//! success and target-first motion of the task trained 1st, 2nd, …, last, then two pools:
//! every earlier task (what forgetting costs) and every cell (the research's 1.5 % / 8.3 %
//! strict and 18.1 % / 44.3 % target-first pool all cells of its 24 orderings). Each
//! ordering is one sample: an entry is the mean ± sample standard deviation over orderings,
//! a pooled entry over each ordering's own mean of its cells. A per-ordering table per label
//! follows, the last-trained task in bold.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_sim::Task;

use super::aggregate::{cell_files, labels_of, read_cells, rules};
use super::charts::{chart_file, chart_png, ensure_font};
use super::markdown::{success_table, table_header, table_line};
use super::{LoadedCell, MeanStd, Metric, Report, ReportRow, DEFAULT_TITLE};
use crate::output::write_file_atomic;

/// What `disco forgetting` writes: the forgetting tables of continual cells.
#[derive(Clone, Debug, PartialEq)]
pub struct ForgettingSpec {
    /// Cell files of `disco continual`, or directories searched recursively for them; each
    /// must sit in an `ORDERING/MODE/` directory (ORDERING: the tasks joined by `+`).
    pub inputs: Vec<PathBuf>,
    /// Directory that receives `forgetting.md` and its charts (created if needed).
    pub out: PathBuf,
    /// Heading of the report and caption prefix of the charts.
    pub title: Option<String>,
}

/// Name of the markdown file inside `--out`.
pub const FORGETTING_FILE: &str = "forgetting.md";

/// The pool of every task but the last.
pub const EARLIER: &str = "earlier tasks";
/// The pool of every cell.
pub const POOLED: &str = "pooled";

/// The column of the task trained at `index` (from 0) of `n`: "1st", "2nd", …, "4th (last)".
/// The names sort in position order (up to nine tasks), as report columns do.
pub fn position_name(index: usize, n: usize) -> String {
    let k = index + 1;
    let suffix = match k {
        1 => "st",
        2 => "nd",
        3 => "rd",
        _ => "th",
    };
    match k == n {
        true => format!("{k}{suffix} (last)"),
        false => format!("{k}{suffix}"),
    }
}

/// A cell with the ordering it was evaluated in.
struct Placed {
    loaded: LoadedCell,
    ordering: Vec<String>,
    /// Where the cell's task came in `ordering` (from 0).
    position: usize,
}

/// Runs `disco forgetting`: reads and places every cell, checks that every ordering of a
/// label has one cell per task, then writes the markdown and the charts into `--out`. The
/// report's rows are per (rule, label) a row per position and pool, each row's "task" the
/// column's name ([`position_name`], [`EARLIER`], [`POOLED`]) and its seeds the orderings'.
pub fn run_forgetting(args: &ForgettingSpec) -> Result<Report> {
    let cells = read_cells(&cell_files(&args.inputs)?)?;
    let placed = cells.into_iter().map(place).collect::<Result<Vec<_>>>()?;
    let orderings = group(&placed)?;
    let rows = position_rows(&orderings);
    ensure_font()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let title = args.title.as_deref().unwrap_or(DEFAULT_TITLE);
    let mut charts = Vec::new();
    for rule in rules(&rows) {
        for metric in [Metric::Strict, Metric::TargetFirst] {
            let path = args.out.join(file_of(&chart_file(metric, &rule)));
            let caption = format!("{title}, by training position");
            let png = chart_png(&caption, &rows, &rule, metric)
                .with_context(|| format!("drawing {}", path.display()))?;
            write_file_atomic(&path, &png)?;
            charts.push(path);
        }
    }
    let markdown = args.out.join(FORGETTING_FILE);
    write_file_atomic(&markdown, render(title, &rows, &orderings).as_bytes())?;
    Ok(Report {
        rows,
        markdown,
        charts,
    })
}

/// `forgetting_` before a chart's report file name, so both reports can share a directory.
fn file_of(chart: &str) -> String {
    format!("forgetting_{chart}")
}

/// The cell's ordering, from the directory above its own, and its task's place in it.
fn place(loaded: LoadedCell) -> Result<Placed> {
    let path = &loaded.path;
    let name = path
        .parent()
        .and_then(Path::parent)
        .and_then(Path::file_name)
        .and_then(|n| n.to_str())
        .unwrap_or("");
    let ordering: Vec<String> = name.split('+').map(String::from).collect();
    let named = ordering.len() >= 2 && ordering.iter().all(|t| t.parse::<Task>().is_ok());
    match ordering.iter().position(|t| *t == loaded.cell.task) {
        Some(position) if named => Ok(Placed {
            loaded,
            ordering,
            position,
        }),
        _ => bail!(
            "{}: not in an ORDERING/MODE/ directory whose ORDERING (tasks joined by +) holds its task {}",
            path.display(),
            loaded.cell.task
        ),
    }
}

/// One ordering's cells under one (rule, label), by position.
struct OrderingCells<'a> {
    ordering: &'a [String],
    /// `by_position[p]` is the cell of the task trained at position `p`.
    by_position: Vec<&'a LoadedCell>,
}

impl OrderingCells<'_> {
    fn seed(&self) -> u64 {
        self.by_position[0].cell.seed
    }

    fn rate(&self, position: usize, metric: Metric) -> f64 {
        let s = &self.by_position[position].cell.summary;
        match metric {
            Metric::Strict => s.strict_success,
            Metric::TargetFirst => s.target_first_motion,
        }
    }

    /// The mean of `metric` over `positions`.
    fn mean(&self, positions: std::ops::Range<usize>, metric: Metric) -> f64 {
        let n = positions.len() as f64;
        positions.map(|p| self.rate(p, metric)).sum::<f64>() / n
    }
}

/// An ordering's cells by (rule, label index, task order), one slot per task.
type CellsByOrdering<'a> = BTreeMap<(String, usize, &'a [String]), Vec<Option<&'a Placed>>>;

/// Per (rule, label in first-seen order), its orderings in name order, each complete: one
/// cell per task, all of one evaluation seed, every ordering of the same length.
fn group(placed: &[Placed]) -> Result<BTreeMap<(String, usize), Vec<OrderingCells<'_>>>> {
    let mut labels: Vec<&str> = Vec::new();
    let mut cells: CellsByOrdering<'_> = BTreeMap::new();
    for p in placed {
        let c = &p.loaded.cell;
        let label = match labels.iter().position(|l| *l == c.label) {
            Some(i) => i,
            None => {
                labels.push(&c.label);
                labels.len() - 1
            }
        };
        let slots = cells
            .entry((c.early_stop.clone(), label, &p.ordering))
            .or_insert_with(|| vec![None; p.ordering.len()]);
        if let Some(first) = slots[p.position].replace(p) {
            bail!(
                "duplicate cell (label {}, early stop {}, ordering {}, task {}): {} and {}",
                c.label,
                c.early_stop,
                p.ordering.join("+"),
                c.task,
                first.loaded.path.display(),
                p.loaded.path.display()
            );
        }
    }
    let mut out: BTreeMap<(String, usize), Vec<OrderingCells>> = BTreeMap::new();
    for ((rule, label, ordering), slots) in cells {
        let name = ordering.join("+");
        let present: Vec<&Placed> = slots.iter().flatten().copied().collect();
        if present.len() < ordering.len() {
            let missing: Vec<&str> = ordering
                .iter()
                .zip(&slots)
                .filter(|(_, s)| s.is_none())
                .map(|(t, _)| t.as_str())
                .collect();
            bail!(
                "{}: {} has no cell of {} in ordering {name} (early stop {rule}): a forgetting curve needs every task of every ordering",
                present[0].loaded.path.parent().unwrap_or(Path::new("")).display(),
                labels[label],
                missing.join(", ")
            );
        }
        let seed = present[0].loaded.cell.seed;
        if let Some(other) = present.iter().find(|p| p.loaded.cell.seed != seed) {
            bail!(
                "{}: seed {}, but ordering {name}'s other cells of {} are at seed {seed}",
                other.loaded.path.display(),
                other.loaded.cell.seed,
                labels[label]
            );
        }
        let group = out.entry((rule, label)).or_default();
        if let Some(first) = group.first().filter(|g| g.ordering.len() != ordering.len()) {
            bail!(
                "orderings of {} tasks ({}) and of {} ({name}) under one label: report them apart",
                first.ordering.len(),
                first.ordering.join("+"),
                ordering.len()
            );
        }
        group.push(OrderingCells {
            ordering,
            by_position: present.iter().map(|p| &p.loaded).collect(),
        });
    }
    Ok(out)
}

/// A row per position and pool of every (rule, label), its samples the orderings.
fn position_rows(orderings: &BTreeMap<(String, usize), Vec<OrderingCells>>) -> Vec<ReportRow> {
    let mut rows = Vec::new();
    for ((rule, _), group) in orderings {
        let n = group[0].ordering.len();
        let mut columns: Vec<(String, std::ops::Range<usize>)> =
            (0..n).map(|p| (position_name(p, n), p..p + 1)).collect();
        columns.push((EARLIER.to_string(), 0..n - 1));
        columns.push((POOLED.to_string(), 0..n));
        for (name, positions) in columns {
            let per = |metric| -> Vec<f64> {
                group
                    .iter()
                    .map(|o| o.mean(positions.clone(), metric))
                    .collect()
            };
            let (strict, first) = (per(Metric::Strict), per(Metric::TargetFirst));
            let head = &group[0].by_position[0].cell;
            rows.push(ReportRow {
                label: head.label.clone(),
                task: name,
                early_stop: rule.clone(),
                seeds: group.iter().map(OrderingCells::seed).collect(),
                episodes: group
                    .iter()
                    .map(|o| {
                        positions
                            .clone()
                            .map(|p| o.by_position[p].cell.summary.episodes)
                            .sum()
                    })
                    .collect(),
                strict: MeanStd::of(&strict),
                target_first: MeanStd::of(&first),
                strict_per_seed: strict,
                target_first_per_seed: first,
                first_events: BTreeMap::new(),
                files: group
                    .iter()
                    .flat_map(|o| positions.clone().map(|p| o.by_position[p].path.clone()))
                    .collect(),
            });
        }
    }
    rows
}

/// `forgetting.md`: per rule the two position tables, their charts and each label's
/// per-ordering strict success.
fn render(
    title: &str,
    rows: &[ReportRow],
    orderings: &BTreeMap<(String, usize), Vec<OrderingCells>>,
) -> String {
    let mut md = format!("# {title}: by training position\n\n");
    md += "Rows: where a task came in its ordering (1st trained … last), then every earlier \
           task and every cell pooled. Entries: mean ± sample standard deviation over \
           orderings (a pool: over each ordering's mean of its cells).\n\n";
    for rule in rules(rows) {
        md += &format!("## Early stop: {rule}\n\n");
        let counts: Vec<String> = labels_of(rows, &rule)
            .iter()
            .filter_map(|l| rows.iter().find(|r| r.early_stop == rule && r.label == *l))
            .map(|r| format!("{} {}", r.label, r.seeds.len()))
            .collect();
        md += &format!("Orderings per label: {}.\n\n", counts.join(", "));
        for metric in [Metric::Strict, Metric::TargetFirst] {
            md += &format!(
                "### {}\n\n{}\n![{} by position ({rule})]({})\n\n",
                metric.title(),
                success_table(rows, &rule, metric).replacen("| task |", "| trained |", 1),
                metric.title(),
                file_of(&chart_file(metric, &rule))
            );
        }
        for ((r, _), group) in orderings.iter().filter(|((r, _), _)| *r == rule) {
            md += &task_position_table(r, group);
            md += &ordering_table(r, group);
        }
    }
    md
}

/// One label's strict success by task and position: a row per task (by name), a column per
/// position, each entry over the orderings that trained the task there ("mean ± std (n)"),
/// so a task that is forgotten more than another shows apart from where it came.
fn task_position_table(rule: &str, group: &[OrderingCells]) -> String {
    let label = &group[0].by_position[0].cell.label;
    let n = group[0].ordering.len();
    let mut tasks = group[0].ordering.to_vec();
    tasks.sort();
    let columns: Vec<String> = (0..n).map(|p| position_name(p, n)).collect();
    let mut t = table_header("task", &columns);
    for task in &tasks {
        let entries = (0..n).map(|p| {
            let at: Vec<f64> = group
                .iter()
                .filter(|o| o.ordering[p] == *task)
                .map(|o| o.rate(p, Metric::Strict))
                .collect();
            match at.len() {
                0 => "—".to_string(),
                k => format!("{} ({k})", MeanStd::of(&at).text(k, 2)),
            }
        });
        t += &table_line(task, entries);
    }
    format!(
        "### Strict success by task and position: {label} ({rule})\n\nEach entry over the \
         orderings that trained the task at that position (their number in parentheses).\n\n{t}\n"
    )
}

/// One label's strict success per ordering: a row per ordering, a column per task (by name,
/// as the report's tables), the task trained last in bold.
fn ordering_table(rule: &str, group: &[OrderingCells]) -> String {
    let label = &group[0].by_position[0].cell.label;
    let mut tasks = group[0].ordering.to_vec();
    tasks.sort();
    let mut t = table_header("ordering", &tasks);
    for o in group {
        let last = o.ordering.len() - 1;
        let entries = tasks.iter().map(|task| {
            let p = o.ordering.iter().position(|t| t == task);
            match p {
                Some(p) if p == last => format!("**{:.2}**", o.rate(p, Metric::Strict)),
                Some(p) => format!("{:.2}", o.rate(p, Metric::Strict)),
                None => "—".to_string(),
            }
        });
        t += &table_line(&o.ordering.join(" → "), entries);
    }
    format!("### Strict success per ordering: {label} ({rule})\n\n{t}\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_names_sort_in_position_order_and_mark_the_last() {
        let names: Vec<String> = (0..4).map(|p| position_name(p, 4)).collect();
        assert_eq!(names, ["1st", "2nd", "3rd", "4th (last)"]);
        let mut sorted = names.clone();
        sorted.extend([EARLIER.to_string(), POOLED.to_string()]);
        let order = sorted.clone();
        sorted.sort();
        assert_eq!(sorted, order);
        assert_eq!(position_name(1, 2), "2nd (last)");
    }
}
