//! `disco multitask`: merged consolidation — one student trained on the union of several
//! tasks' teacher data — and the transfer matrix of every such student on every task.
//!
//! For each pipeline seed and each set of two or more of the tasks (every pair and the whole
//! set), a student is fine-tuned from the base (or trained from scratch, as the pipeline's
//! student stage says) on the merged teacher datasets, for the pipeline's student updates
//! times the set's size (the same updates per task as a single-task student). The pipeline's
//! single-task students are evaluated on the other tasks too, so the matrix has a row per
//! training set: strict success and target-first motion on every task, full episodes, at the
//! pipeline's evaluation seed (1000 + S), mean ± std over seeds.
//!
//! With `--task-condition task-id,goal-demo` every merged student also comes conditioned on
//! its task (`disco distill --task-condition`), over all the tasks so it can be told one it
//! was not trained on, each beside its shuffled-condition control: the research's
//! conditioning controls.
//!
//! `--shard i/n` takes every n-th student (seed-major, in the order below: the pipeline's
//! single-task students, then every set's merged ones), its training and its cells, so no two
//! shards train or evaluate the same student; no shard writes the report, which an unsharded
//! rerun writes once every shard is done (finding every student and cell done).
//!
//! Layout of `--out` (default `PIPELINE/multitask`):
//!
//! ```text
//! seedS/runs/T1+T2/        merged students (their merged data in RUN/data)
//! seedS/eval/SET/          cells of the policy trained on SET (a single task: the pipeline's student)
//! report/                  the transfer matrix: a row per training set, a column per task
//! ```

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use disco_nn::ComputeDevice;
use disco_sim::{EarlyStop, Task};

use super::{names, open_pipeline, teacher_dataset};
use crate::eval::{run_eval, EvalSpec};
use crate::pipeline::{train_student, Layout, StudentRun};
use crate::policy::stage::{Adapters, Condition};
use crate::policy::TaskConditionKind;
use crate::report::{run_report, write_matrix, Metric, ReportSpec, DEFAULT_KEEP};
use crate::rollout::RolloutSpec;
use crate::shard::{owns, Shard};

/// What `disco multitask` trains and evaluates: merged multitask students.
#[derive(Clone, Debug, PartialEq)]
pub struct MultitaskSpec {
    /// A finished `disco pipeline` directory (base, students and teachers of --seed).
    pub pipeline: PathBuf,
    /// Pipeline seeds whose teachers are merged, comma-separated; each is its own cell.
    pub seed: Vec<u64>,
    /// Tasks, comma-separated (default: the pipeline's).
    pub tasks: Vec<Task>,
    /// Rollouts per evaluation cell (full episodes).
    pub episodes: u64,
    /// Also train every merged student conditioned on its task (issue 8's controls), each
    /// beside its shuffled-condition control (`SET@KIND`, `SET@KIND-shuffled`), comma-separated.
    pub task_condition: Vec<TaskConditionKind>,
    /// Leave out the shuffled-condition controls of the conditioned students (half their
    /// training, when the conditioned students alone are wanted).
    pub no_shuffled_controls: bool,
    /// Train only the merged student of all the tasks, not every set of two or more (11
    /// for four tasks): the reference a continual run is measured against.
    pub whole_set_only: bool,
    /// This shard's students only: `i/n` takes the i-th, (i+n)-th, … (seed-major, single-task
    /// students first), with their cells; the report is left to an unsharded rerun.
    pub shard: Option<Shard>,
    /// Output directory (default: PIPELINE/multitask).
    pub out: Option<PathBuf>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// One row of the matrix: a policy and the tasks it was trained on.
struct Student {
    name: String,
    set: Vec<usize>,
    run: PathBuf,
    condition: Option<Condition>,
}

fn kind_name(kind: TaskConditionKind) -> &'static str {
    match kind {
        TaskConditionKind::TaskId => "task-id",
        TaskConditionKind::GoalDemo => "goal-demo",
    }
}

/// Every set of two or more of `n` tasks (as sorted indices): the pairs first, the whole set
/// last.
pub fn task_sets(n: usize) -> Vec<Vec<usize>> {
    let mut sets: Vec<Vec<usize>> = (1u32..(1 << n))
        .map(|mask| (0..n).filter(|&i| mask & (1 << i) != 0).collect::<Vec<_>>())
        .filter(|s| s.len() >= 2)
        .collect();
    sets.sort_by(|a, b| a.len().cmp(&b.len()).then(a.cmp(b)));
    sets
}

/// Runs `disco multitask`; returns the report's markdown file (none for a shard).
pub fn run_multitask(args: &MultitaskSpec) -> Result<Option<PathBuf>> {
    let (config, layout, tasks) = open_pipeline(&args.pipeline, &args.tasks, "merge")?;
    if args.episodes == 0 || args.seed.is_empty() {
        bail!("--episodes must be at least 1 and --seed must name a seed");
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.pipeline.join("multitask"));
    let stage = &config.student;
    let e = &config.eval;
    let mut work = Vec::new();
    for &seed in &args.seed {
        let teachers = tasks
            .iter()
            .map(|&t| teacher_dataset(&layout, t, seed))
            .collect::<Result<Vec<_>>>()?;
        let dir = out.join(format!("seed{seed}"));
        for student in students(args, &layout, &tasks, seed, &dir) {
            work.push((seed, teachers.clone(), dir.clone(), student));
        }
    }
    if let Some(s) = args.shard {
        let per_seed = work.len() / args.seed.len();
        s.check_groups(
            work.len(),
            format_args!(
                "for {per_seed} students × {} seeds (a shard is one student)",
                args.seed.len()
            ),
        )?;
    }
    for (k, (seed, teachers, dir, student)) in work.into_iter().enumerate() {
        if !owns(args.shard, k) {
            continue;
        }
        let Student {
            name,
            set,
            run,
            condition,
        } = student;
        if set.len() > 1 {
            crate::say!("== merged student {name} (seed {seed})");
            train_student(
                StudentRun {
                    data: set.iter().map(|&i| teachers[i].clone()).collect(),
                    run: run.clone(),
                    init: stage.from_base.then(|| layout.base()),
                    steps: stage.steps * set.len() as u64,
                    seed,
                    condition: condition.unwrap_or_default(),
                    device: args.device,
                    train_only: Vec::new(),
                    adapters: Adapters::default(),
                },
                &config,
            )?;
        } else if crate::policy::checkpoint::list(&run)?.is_empty() {
            bail!(
                "{}: the pipeline's {name} student of seed {seed} is not trained yet",
                run.display()
            );
        }
        run_eval(&EvalSpec {
            device: args.device,
            early_stops: vec![EarlyStop::None],
            seeds: vec![seed + e.seed_offset],
            rollouts: RolloutSpec {
                episodes: args.episodes,
                ..e.rollouts()
            },
            label: Some(name.clone()),
            ..EvalSpec::new(run, tasks.clone(), dir.join("eval").join(&name))
        })?;
    }
    if let Some(s) = args.shard {
        crate::say!("shard {s} done: once every shard is, rerun without --shard for the report");
        return Ok(None);
    }
    let report = run_report(&ReportSpec {
        inputs: args
            .seed
            .iter()
            .map(|s| out.join(format!("seed{s}")).join("eval"))
            .collect(),
        out: out.join("report"),
        title: Some(format!(
            "Multitask consolidation (pipeline {}): a column per training set, a row per evaluated task",
            args.pipeline.display()
        )),
        headline: Vec::new(),
        reference: None,
        keep: DEFAULT_KEEP,
    })?;
    let none = EarlyStop::None.name();
    for metric in [Metric::Strict, Metric::TargetFirst] {
        let png = write_matrix(
            &out.join("report"),
            "Transfer matrix",
            &report.rows,
            none,
            metric,
        )?;
        crate::say!("transfer matrix: {}", png.display());
    }
    crate::say!("report: {}", report.markdown.display());
    Ok(Some(report.markdown))
}

/// The students of `seed`, in their fixed order (a shard's index into it): the pipeline's
/// single-task students, then per set of tasks its merged student and its conditioned
/// variants (trained in `dir/runs`).
fn students(
    args: &MultitaskSpec,
    layout: &Layout,
    tasks: &[Task],
    seed: u64,
    dir: &Path,
) -> Vec<Student> {
    let mut students: Vec<Student> = (0..tasks.len())
        .map(|i| Student {
            name: names(tasks, &[i]),
            set: vec![i],
            run: layout.student(tasks[i], seed),
            condition: None,
        })
        .collect();
    let sets = if args.whole_set_only {
        vec![(0..tasks.len()).collect()]
    } else {
        task_sets(tasks.len())
    };
    for set in sets {
        let name = names(tasks, &set);
        let mut variants = vec![(name.clone(), None)];
        let shuffles: &[bool] = match args.no_shuffled_controls {
            true => &[false],
            false => &[false, true],
        };
        for &kind in &args.task_condition {
            for &shuffled in shuffles {
                let tag = format!(
                    "{name}@{}{}",
                    kind_name(kind),
                    if shuffled { "-shuffled" } else { "" }
                );
                let condition = Condition {
                    task_condition: Some(kind),
                    // Every task, so each student can be told a task it was not trained on.
                    condition_tasks: tasks.iter().map(|t| t.name().to_string()).collect(),
                    shuffled_condition: shuffled,
                    examples: Some(layout.play()),
                    ..Condition::default()
                };
                variants.push((tag, Some(condition)));
            }
        }
        for (name, condition) in variants {
            students.push(Student {
                run: dir.join("runs").join(&name),
                name,
                set: set.clone(),
                condition,
            });
        }
    }
    students
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_tasks_give_three_pairs_then_the_whole_set() {
        assert_eq!(
            task_sets(3),
            vec![vec![0, 1], vec![0, 2], vec![1, 2], vec![0, 1, 2]]
        );
        assert_eq!(task_sets(4).len(), 11);
        assert_eq!(task_sets(2), vec![vec![0, 1]]);
    }

    #[test]
    fn conditioned_students_come_with_their_shuffled_controls_unless_left_out() {
        let layout = Layout {
            root: PathBuf::from("pipe"),
        };
        let tasks = [Task::DrawerOpen, Task::ButtonOn];
        let mut args = MultitaskSpec {
            pipeline: PathBuf::from("pipe"),
            seed: vec![0],
            tasks: tasks.to_vec(),
            episodes: 2,
            task_condition: vec![TaskConditionKind::GoalDemo],
            no_shuffled_controls: false,
            whole_set_only: false,
            shard: None,
            out: None,
            device: ComputeDevice::Cpu,
        };
        let names = |args: &MultitaskSpec| -> Vec<String> {
            let list = students(args, &layout, &tasks, 0, Path::new("mt"));
            list.into_iter().map(|s| s.name).collect()
        };
        let pair = "drawer_open+button_on";
        assert_eq!(
            names(&args)[2..],
            [
                pair.to_string(),
                format!("{pair}@goal-demo"),
                format!("{pair}@goal-demo-shuffled")
            ]
        );
        args.no_shuffled_controls = true;
        assert_eq!(
            names(&args)[2..],
            [pair.to_string(), format!("{pair}@goal-demo")]
        );
    }
}
