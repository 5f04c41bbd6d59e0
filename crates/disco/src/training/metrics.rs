//! A run's metrics log: one JSON object per line in `RUN/metrics.jsonl`, appended as the run
//! goes and cut back to a checkpoint's step when the run resumes from it.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::marker::PhantomData;
use std::path::Path;

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// The run's metrics log, one JSON object per line (the pipeline's metrics line type).
pub const METRICS_FILE: &str = "metrics.jsonl";

/// One line of a pipeline's metrics log. The fields are the pipeline's own; what the log
/// needs from a line is its step.
pub(crate) trait MetricsEntry: Serialize + DeserializeOwned {
    /// Updates completed when the line was written; resuming keeps the lines up to the
    /// checkpoint's step.
    fn step(&self) -> u64;
    /// The progress bar's message for this line.
    fn progress(&self) -> String;
}

/// The metrics log of a run, open for appending lines of type `L`.
pub(crate) struct MetricsLog<L> {
    file: File,
    line: PhantomData<fn(&L)>,
}

impl<L: MetricsEntry> MetricsLog<L> {
    /// Opens (or creates) `run_dir`'s log for appending.
    pub(crate) fn open(run_dir: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(run_dir.join(METRICS_FILE))
            .with_context(|| format!("opening the metrics log in {}", run_dir.display()))?;
        Ok(Self {
            file,
            line: PhantomData,
        })
    }

    pub(crate) fn append(&mut self, line: &L) -> Result<()> {
        serde_json::to_writer(&mut self.file, line)?;
        writeln!(self.file)?;
        Ok(())
    }

    /// Drops the lines of `run_dir`'s log past `step` (the part a resumed run redoes: a run
    /// that stopped between checkpoints logged updates its checkpoint does not hold);
    /// atomic. Every line must parse as an `L`.
    pub(crate) fn truncate(run_dir: &Path, step: u64) -> Result<()> {
        let path = run_dir.join(METRICS_FILE);
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(()); // no log yet
        };
        let mut kept = String::new();
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let entry: L = serde_json::from_str(line)
                .with_context(|| format!("{}: bad line {line:?}", path.display()))?;
            if entry.step() <= step {
                kept.push_str(line);
                kept.push('\n');
            }
        }
        crate::output::write_file_atomic(&path, kept.as_bytes())
    }
}
