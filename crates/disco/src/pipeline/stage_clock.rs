//! The wall time of each stage a pipeline run goes through, appended to
//! `<out>/stage_times.jsonl` as each stage ends: what a long run (the visual pipeline's hours)
//! is reported by, stage by stage. A stage that was done already is recorded too, with the
//! seconds its check took; a resumed run appends its own lines, each naming the process that
//! wrote it.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use serde::Serialize;

/// The file under the run directory.
pub const STAGE_TIMES_FILE: &str = "stage_times.jsonl";

/// One line of [`STAGE_TIMES_FILE`].
#[derive(Serialize)]
struct StageTime<'a> {
    stage: &'a str,
    seconds: f64,
    /// When the stage ended (seconds since the Unix epoch).
    ended_unix: u64,
    /// The process that ran it, so lines of a resumed run are told apart.
    pid: u32,
    git_revision: Option<String>,
    machine: String,
}

/// Announces stages and times them.
pub(super) struct StageClock {
    file: PathBuf,
    open: Option<(String, Instant)>,
}

impl StageClock {
    pub fn new(root: &Path) -> Self {
        Self {
            file: root.join(STAGE_TIMES_FILE),
            open: None,
        }
    }

    /// Ends the stage before (if any) and starts `name`, announcing it (`== name`).
    pub fn begin(&mut self, name: &str) -> Result<()> {
        self.end()?;
        crate::say!("== {name}");
        self.open = Some((name.to_string(), Instant::now()));
        Ok(())
    }

    /// Records the open stage's wall time, if a stage is open. A stage that fails is not
    /// recorded: its error ends the run before this is called.
    pub fn end(&mut self) -> Result<()> {
        let Some((stage, started)) = self.open.take() else {
            return Ok(());
        };
        let line = StageTime {
            stage: &stage,
            seconds: started.elapsed().as_secs_f64(),
            ended_unix: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            pid: std::process::id(),
            git_revision: crate::output::git_revision(),
            machine: crate::output::machine(),
        };
        let mut text = serde_json::to_string(&line).expect("a stage time serialises");
        text.push('\n');
        // One write of one line: a reader sees whole lines only.
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.file)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .with_context(|| format!("cannot append to {}", self.file.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_ended_stage_is_one_line_and_a_second_run_appends() {
        let dir = tempfile::tempdir().unwrap();
        for _ in 0..2 {
            let mut clock = StageClock::new(dir.path());
            clock.begin("play data").unwrap();
            clock.begin("base policy").unwrap();
            clock.end().unwrap();
            clock.end().unwrap();
        }
        let text = std::fs::read_to_string(dir.path().join(STAGE_TIMES_FILE)).unwrap();
        let stages: Vec<String> = text
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["stage"].to_string())
            .collect();
        assert_eq!(
            stages,
            [
                "\"play data\"",
                "\"base policy\"",
                "\"play data\"",
                "\"base policy\""
            ]
        );
    }
}
