//! The report's inputs and their aggregation: cell files found and read, grouped over seeds
//! into rows of mean ± std.

use super::*;

/// The cell files named by `inputs`: files as given, directories searched recursively for
/// `*.json` (sorted, so the report does not depend on directory order). A file reached twice
/// (a directory and a file inside it) counts once.
pub(super) fn cell_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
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
pub(super) fn read_cells(files: &[PathBuf]) -> Result<Vec<LoadedCell>> {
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
pub(super) fn json_files_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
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

/// Groups cells over seeds. Two cells with the same label, task, rule and seed are an error:
/// averaging them would count a seed twice.
pub(super) fn aggregate(cells: &[LoadedCell]) -> Result<Vec<ReportRow>> {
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
pub(super) fn check_duplicates(cells: &[LoadedCell]) -> Result<()> {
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
pub(super) fn labels_in_order(cells: &[LoadedCell]) -> Vec<String> {
    let mut labels: Vec<String> = Vec::new();
    for c in cells {
        if !labels.contains(&c.cell.label) {
            labels.push(c.cell.label.clone());
        }
    }
    labels
}

/// One row from the cells of one (label, task, rule) group.
pub(super) fn row_of(mut group: Vec<&LoadedCell>) -> ReportRow {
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
pub(super) fn rules(rows: &[ReportRow]) -> Vec<String> {
    rows.iter()
        .map(|r| r.early_stop.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// Labels of `rule`'s rows in row order (first seen).
pub(super) fn labels_of(rows: &[ReportRow], rule: &str) -> Vec<String> {
    let mut labels: Vec<String> = Vec::new();
    for r in rows.iter().filter(|r| r.early_stop == rule) {
        if !labels.contains(&r.label) {
            labels.push(r.label.clone());
        }
    }
    labels
}

/// Tasks of `rule`'s rows, by name.
pub(super) fn tasks_of(rows: &[ReportRow], rule: &str) -> Vec<String> {
    rows.iter()
        .filter(|r| r.early_stop == rule)
        .map(|r| r.task.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

pub(super) fn find<'a>(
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
    pub(super) fn file_stem(self) -> &'static str {
        match self {
            Metric::Strict => "strict",
            Metric::TargetFirst => "target_first",
        }
    }

    pub(super) fn title(self) -> &'static str {
        match self {
            Metric::Strict => "Strict success",
            Metric::TargetFirst => "Target-first motion",
        }
    }

    pub(super) fn short(self) -> &'static str {
        match self {
            Metric::Strict => "strict",
            Metric::TargetFirst => "target-first",
        }
    }

    pub(super) fn of(self, row: &ReportRow) -> (MeanStd, &[f64]) {
        match self {
            Metric::Strict => (row.strict, &row.strict_per_seed),
            Metric::TargetFirst => (row.target_first, &row.target_first_per_seed),
        }
    }
}
