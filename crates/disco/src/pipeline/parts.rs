//! The parts a pipeline run can be cut into for a cluster: its shared stages, run alone
//! (`--stage`), and shards of its per-task work (`--shard i/n`), each a set of [`Unit`]s.
//!
//! The shared stages (play data, base, dynamics model) feed every task, so they run once:
//! in an unsharded run, in shard 0, or alone with `--stage`. A unit is one task and seed:
//! its teachers and students of every round, its noise-matching student, and its evaluation
//! cells (the base's and base + DynaGuide's on that task and seed, each student's on its
//! own). Units write disjoint files, so shards, which take every n-th unit, never train or
//! write the same stage; the report, over every unit's cells, is left to `--stage report` (or
//! an unsharded rerun, which finds everything done).

use std::path::PathBuf;

use anyhow::{bail, Result};
use disco_sim::Task;

use super::{pending, Layout, PipelineConfig, Resolved};
use crate::eval::{cells_done, EvalSpec};
use crate::shard::Shard;

/// A stage `disco pipeline --stage` runs alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// The play dataset and its goal examples.
    Play,
    /// The base policy (needs the play data).
    Base,
    /// The dynamics model (needs the play data).
    Dynamics,
    /// Play data, base, dynamics model (and progress model): what every shard needs.
    Shared,
    /// The goal-conditioned students (`[goal_student]`) and their cells, once every shard
    /// has collected its teachers (refused before).
    Goals,
    /// The report, once every task and seed is evaluated (refused before).
    Report,
}

/// One task and seed: the work a shard takes whole.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Unit {
    pub task: Task,
    pub seed: u64,
}

/// Every unit of a configuration, task-major as an unsharded run trains them: unit `k` is
/// the same for every run of the configuration, so is its shard.
pub fn units(config: &PipelineConfig, resolved: &Resolved) -> Vec<Unit> {
    resolved
        .tasks
        .iter()
        .flat_map(|&task| config.seeds.iter().map(move |&seed| Unit { task, seed }))
        .collect()
}

/// The units `shard` takes (all without one), refusing more shards than units.
pub fn owned(all: Vec<Unit>, shard: Option<Shard>, tasks: usize) -> Result<Vec<Unit>> {
    if let Some(s) = shard {
        let why = format_args!(
            "for {tasks} tasks × {} seeds (a shard is one task and seed)",
            all.len() / tasks.max(1)
        );
        s.check_groups(all.len(), why)?;
    }
    Ok(all
        .into_iter()
        .enumerate()
        .filter(|(k, _)| crate::shard::owns(shard, *k))
        .map(|(_, u)| u)
        .collect())
}

/// Whether the play data is on disk (complete: its info file is written last).
pub fn play_done(layout: &Layout) -> bool {
    layout.play().join(disco_data::INFO_PATH).exists()
}

/// Fails unless the play data is there, for a stage that reads it (`what`).
pub fn require_play(layout: &Layout, what: &str) -> Result<()> {
    if !play_done(layout) {
        bail!(
            "{}: no play data yet, and {what} trains on it: run `disco pipeline --stage play` first",
            layout.play().display()
        );
    }
    Ok(())
}

/// Fails unless every shared stage is finished: a shard other than 0 never builds them, since
/// its siblings would build them too.
pub fn require_shared(config: &PipelineConfig, layout: &Layout, shard: Shard) -> Result<()> {
    let unfinished = |run: PathBuf, steps: u64| pending(&run, steps).is_some().then_some(run);
    let missing = match play_done(layout) {
        false => Some(layout.play()),
        true => unfinished(layout.base(), config.base.steps)
            .or_else(|| unfinished(layout.dynamics(), config.dynamics.steps))
            .or_else(|| {
                let p = config.progress.as_ref()?;
                unfinished(layout.progress(), p.steps)
            }),
    };
    if let Some(stage) = missing {
        bail!(
            "{}: not finished, and shard {shard} needs it: run `disco pipeline --stage shared` (or shard 0) first",
            stage.display()
        );
    }
    Ok(())
}

/// Fails unless every cell of `sweeps` is on disk for its policy's newest checkpoint: the
/// report of a sharded run waits for all its shards rather than reporting part of them.
pub fn require_evaluated(sweeps: &[EvalSpec]) -> Result<()> {
    for sweep in sweeps {
        let done = match crate::policy::checkpoint::resolve(&sweep.policy) {
            Ok(sidecar) => cells_done(sweep, &sidecar)?,
            Err(_) => false,
        };
        if !done {
            bail!(
                "{}: not every cell is there yet ({}): finish every shard before the report",
                sweep.out.display(),
                sweep_name(sweep)
            );
        }
    }
    Ok(())
}

/// `label on task,… seeds …`, naming a sweep in an error.
fn sweep_name(sweep: &EvalSpec) -> String {
    let tasks: Vec<&str> = sweep.tasks.iter().map(|t| t.name()).collect();
    let seeds: Vec<String> = sweep.seeds.iter().map(u64::to_string).collect();
    format!(
        "{} on {} seed {}",
        sweep.label.as_deref().unwrap_or("policy"),
        tasks.join(","),
        seeds.join(",")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_are_task_major_and_shards_take_every_nth() {
        let config = PipelineConfig {
            tasks: vec!["drawer_open".into(), "button_on".into()],
            seeds: vec![0, 1],
            ..PipelineConfig::default()
        };
        let resolved = config.resolve().unwrap();
        let all = units(&config, &resolved);
        let unit = |task, seed| Unit { task, seed };
        assert_eq!(
            all,
            [
                unit(Task::DrawerOpen, 0),
                unit(Task::DrawerOpen, 1),
                unit(Task::ButtonOn, 0),
                unit(Task::ButtonOn, 1),
            ]
        );
        let shard = |s: &str| owned(all.clone(), Some(s.parse().unwrap()), 2);
        assert_eq!(shard("1/3").unwrap(), [unit(Task::DrawerOpen, 1)]);
        assert_eq!(shard("0/3").unwrap(), [all[0], all[3]]);
        assert_eq!(owned(all.clone(), None, 2).unwrap(), all);
        let err = shard("0/5").unwrap_err().to_string();
        assert_eq!(
            err,
            "--shard 0/5: at most 4 shards for 2 tasks × 2 seeds (a shard is one task and seed)"
        );
    }
}
