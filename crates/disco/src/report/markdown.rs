//! The report's markdown: headline, success, share, first-event and cost tables, and the
//! provenance of the cells behind them.

use super::aggregate::{find, labels_in_order, labels_of, tasks_of};
use super::*;

/// The whole `report.md`: per rule the two success tables, their footnote and the first-event
/// tables; provenance last.
pub(super) fn render_markdown(
    title: &str,
    rows: &[ReportRow],
    cells: &[LoadedCell],
    args: &ReportSpec,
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
    md + &shown_table(cells) + &cost_table(cells) + &provenance(cells)
}

/// The shuffled-goal control's two rates: per label, rule, cell task and shown task, the
/// cell's own strict success (the task its resets pose) beside the shown task's (over the
/// resets that left it feasible), each "mean ± std" over seeds. Empty when no cell showed
/// another task.
pub(super) fn shown_table(cells: &[LoadedCell]) -> String {
    type Key<'a> = (&'a str, &'a str, &'a str, &'a str);
    let mut groups: BTreeMap<Key<'_>, (Vec<f64>, Vec<f64>, usize)> = BTreeMap::new();
    for c in cells {
        let e = &c.cell;
        let Some(ShownRecord {
            condition,
            success: Some(s),
        }) = &e.shown
        else {
            continue;
        };
        let g = groups
            .entry((&e.label, &e.early_stop, &e.task, condition.name()))
            .or_default();
        g.0.push(e.summary.strict_success);
        g.1.push(s.strict_success);
        g.2 += s.feasible;
    }
    if groups.is_empty() {
        return String::new();
    }
    let columns = [
        "early stop",
        "cell task",
        "shown",
        "seeds",
        "cell task strict",
        "shown task strict",
        "feasible episodes",
    ];
    let mut t = table_header("policy", &columns.map(String::from));
    for ((label, rule, task, shown), (own, other, feasible)) in &groups {
        let n = own.len();
        t += &table_line(
            &md_escape(label),
            [
                rule.to_string(),
                task.to_string(),
                shown.to_string(),
                n.to_string(),
                MeanStd::of(own).text(n, 3),
                MeanStd::of(other).text(n, 3),
                feasible.to_string(),
            ]
            .into_iter(),
        );
    }
    format!(
        "## Shown another task's condition\n\nEach cell's episodes are posed as its task (resets, \
         predicate, stop rule) while the policy is conditioned on the shown task; the shown \
         task's strict success counts the episodes whose reset left it feasible (summed over \
         seeds in the last column). A policy that follows its condition does the shown task.\n\n{t}\n"
    )
}

/// Deployment cost per label: policy time per action chunk inside the rollouts, summed over
/// the label's cells, and its ratio to the cheapest label (the point of consolidation: a
/// student costs what the base costs, a DynaGuide teacher several times more). Empty when no
/// cell was timed.
pub(super) fn cost_table(cells: &[LoadedCell]) -> String {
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
pub(super) fn headline_table(rows: &[ReportRow], columns: &[HeadlineColumn]) -> String {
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
pub(super) fn success_table(rows: &[ReportRow], rule: &str, metric: Metric) -> String {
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
pub(super) fn check_reference(rows: &[ReportRow], reference: &str, keep: f64) -> Result<()> {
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
pub(super) fn share_table(rows: &[ReportRow], rule: &str, reference: &str, keep: f64) -> String {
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
pub(super) fn footnote(rows: &[ReportRow], rule: &str) -> String {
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
pub(super) fn first_event_table(rows: &[ReportRow], rule: &str, label: &str) -> String {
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
pub(super) fn event_rank(name: &str) -> (usize, String) {
    if name == "none" {
        return (usize::MAX, String::new());
    }
    let known = disco_sim::Event::ALL.iter().position(|e| e.name() == name);
    (
        known.unwrap_or(disco_sim::Event::ALL.len()),
        name.to_string(),
    )
}

pub(super) fn table_header(first: &str, columns: &[String]) -> String {
    let mut t = table_line(first, columns.iter().cloned());
    t += &format!("|{}\n", "---|".repeat(columns.len() + 1));
    t
}

pub(super) fn table_line(first: &str, entries: impl Iterator<Item = String>) -> String {
    let mut line = format!("| {} |", md_escape(first));
    for e in entries {
        line += &format!(" {} |", md_escape(&e));
    }
    line + "\n"
}

/// A label or task name with `|` would split a table cell.
pub(super) fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

/// The distinct commands, machines and revisions behind the cells, in first-seen order.
pub(super) fn provenance(cells: &[LoadedCell]) -> String {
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

pub(super) fn distinct(items: impl Iterator<Item = String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for i in items {
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}
