//! `[goal_student]`: per seed, one student for every task conditioned on the goal it is shown,
//! its unconditioned merge, and students with one task held out (issue 30, item 2).
//!
//! Each seed's students need that seed's teacher of every task, so they are not part of any
//! shard's units: an unsharded run trains them after its units, a sharded one with
//! `--stage goals` once every shard is done.

use std::path::PathBuf;

use anyhow::{bail, Result};
use disco_nn::ComputeDevice;
use disco_sim::Task;

use super::{
    train_student, GoalStudentStage, Layout, PipelineConfig, Resolved, StageClock, StudentRun,
};
use crate::eval::{shuffled_goals, EvalSpec, Shown};
use crate::policy::stage::{Adapters, Condition};
use crate::policy::TaskConditionKind;
use crate::teacher::TeacherSummary;

/// The goal-conditioned student's label and directory name.
pub const GOAL_STUDENT_LABEL: &str = "goal-student";
/// The unconditioned merge of the same teachers: the control a goal condition must beat.
pub const MERGED_STUDENT_LABEL: &str = "merged-student";

/// One of a seed's `[goal_student]` runs.
struct GoalRun {
    /// Its label in reports and its directories' name.
    label: String,
    /// The teachers it trains on.
    data: Vec<PathBuf>,
    condition: Condition,
    steps: u64,
    /// Evaluated with the no-goal and shuffled-goal controls too.
    controls: bool,
}

/// A student conditioned on the goal-example embedding of each episode's task (`disco distill
/// --task-condition goal-demo` over the pipeline's goal examples), knowing every one of
/// `tasks`, so it can be shown a task it was not trained on.
pub(crate) fn goal_condition(tasks: &[Task], layout: &Layout) -> Condition {
    Condition {
        task_condition: Some(TaskConditionKind::GoalDemo),
        condition_tasks: tasks.iter().map(|t| t.name().to_string()).collect(),
        examples: Some(layout.play()),
        ..Condition::default()
    }
}

/// The runs of `seed`: the goal-conditioned student, the merge (`merge`), one student per
/// held-out task.
fn runs(
    stage: &GoalStudentStage,
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    seed: u64,
) -> Vec<GoalRun> {
    let per_task = stage.steps_per_task.unwrap_or(config.student.steps);
    let tasks = &resolved.tasks;
    let teachers = |without: Option<Task>| -> Vec<PathBuf> {
        let kept = tasks.iter().filter(|&&t| Some(t) != without);
        kept.map(|&t| layout.teacher(t, seed)).collect()
    };
    // Every task's goal embedding, held-out ones included: they are what it is shown.
    let goal = || goal_condition(tasks, layout);
    let all = tasks.len() as u64;
    let mut runs = vec![GoalRun {
        label: GOAL_STUDENT_LABEL.into(),
        data: teachers(None),
        condition: goal(),
        steps: per_task * all,
        controls: stage.controls,
    }];
    if stage.merge {
        runs.push(GoalRun {
            label: MERGED_STUDENT_LABEL.into(),
            data: teachers(None),
            condition: Condition::default(),
            steps: per_task * all,
            controls: false,
        });
    }
    for &task in &resolved.goal_heldout {
        runs.push(GoalRun {
            label: format!("{GOAL_STUDENT_LABEL}-without-{}", task.name()),
            data: teachers(Some(task)),
            condition: goal(),
            steps: per_task * (all - 1),
            controls: false,
        });
    }
    runs
}

impl Layout {
    /// A `[goal_student]` run of `seed`, by its label.
    fn goal_run(&self, label: &str, seed: u64) -> PathBuf {
        self.root.join(label).join(format!("seed{seed}"))
    }
}

/// Fails unless every task's teacher of every seed is collected: the goal students train on
/// all of them (a sharded run's shards collect them).
pub(super) fn require_teachers(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
) -> Result<()> {
    for &seed in &config.seeds {
        for &task in &resolved.tasks {
            let dir = layout.teacher(task, seed);
            if TeacherSummary::read(&dir)?.is_none() {
                bail!(
                    "{}: not collected yet, and the goal-conditioned students train on every task's teacher: finish every shard first",
                    dir.display()
                );
            }
        }
    }
    Ok(())
}

/// Trains every seed's `[goal_student]` runs (each skipped when done, resumed when cut off),
/// all from the base: the goal embedding is in the base's normalised units.
pub(super) fn train(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    device: ComputeDevice,
    clock: &mut StageClock,
) -> Result<()> {
    let Some(stage) = &config.goal_student else {
        return Ok(());
    };
    for &seed in &config.seeds {
        for run in runs(stage, config, resolved, layout, seed) {
            clock.begin(&format!("{}: seed {seed}", run.label))?;
            train_student(
                StudentRun {
                    data: run.data,
                    run: layout.goal_run(&run.label, seed),
                    init: Some(layout.base()),
                    steps: run.steps,
                    seed,
                    condition: run.condition,
                    train_only: Vec::new(),
                    adapters: Adapters::default(),
                    device,
                },
                config,
            )?;
        }
    }
    Ok(())
}

/// Runs every cell of [`sweeps`] not on disk yet.
pub(super) fn evaluate(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    device: ComputeDevice,
) -> Result<()> {
    let template = super::eval_template(config, resolved, device);
    for sweep in sweeps(config, resolved, layout, &template) {
        crate::eval::run_eval(&sweep)?;
    }
    Ok(())
}

/// The evaluation sweeps of every seed's `[goal_student]` runs: each on every task, unguided
/// (`template`'s rollouts and rules); the goal-conditioned student also shown no goal and,
/// when the tasks pair across objects, another task's goal ([`shuffled_goals`]).
pub(super) fn sweeps(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    template: &EvalSpec,
) -> Vec<EvalSpec> {
    let Some(stage) = &config.goal_student else {
        return Vec::new();
    };
    let mut sweeps = Vec::new();
    for &seed in &config.seeds {
        for run in runs(stage, config, resolved, layout, seed) {
            let own = EvalSpec {
                policy: layout.goal_run(&run.label, seed),
                tasks: resolved.tasks.clone(),
                seeds: vec![seed + config.eval.seed_offset],
                label: Some(run.label.clone()),
                out: layout.eval(&format!("{}/seed{seed}", run.label)),
                ..template.clone()
            };
            let mut controls = Vec::new();
            if run.controls {
                controls.push(vec![Shown::Nothing]);
                if let Some(others) = shuffled_goals(&resolved.tasks) {
                    controls.push(others.into_iter().map(Shown::Task).collect());
                }
            }
            let controls = controls.into_iter().map(|shown| EvalSpec {
                shown,
                ..own.clone()
            });
            sweeps.extend(std::iter::once(own.clone()).chain(controls));
        }
    }
    sweeps
}
