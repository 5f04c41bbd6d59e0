//! `disco continual`: consolidating tasks one after another, and what forgets; and
//! `disco multitask` ([`run_multitask`]): consolidating them at once.
//!
//! Built on a finished `disco pipeline` directory (its base policy, its teacher datasets of one
//! seed, its dynamics model and goal examples, its student schedule). For every ordering of the
//! tasks (all 24 of four by default), the student is fine-tuned on one task's teacher data
//! after the other, each stage starting from the previous stage's weights with the pipeline's
//! student schedule, and the final checkpoint is evaluated on every task — unguided, and with
//! DynaGuide reapplied (the pipeline's teacher settings) — in full episodes, whose cells give
//! both strict success and target-first motion.
//!
//! Methods, under matched teacher data and updates per stage:
//! - `sequential`: each stage trains on its task's teacher data alone (the research's
//!   continual run, which forgets);
//! - `replay`: each stage trains on its task's teacher data plus every earlier task's, each
//!   earlier set repeated so that every task seen so far has about as many frames as the
//!   current one (balanced replay);
//! - `heads`: frozen-backbone task heads — per task, the base frozen but for its final block
//!   and convolution, trained on that task alone and used for it at test time (one head per
//!   task, the same for every ordering);
//! - `adapters`: per-task low-rank adapters on a frozen trunk — per task, rank-8 adapters
//!   (α = 8) on every convolution of the frozen base ([`disco_nn::lora`]), trained on that task
//!   alone and used for it at test time (one adapter set per task, the same for every
//!   ordering).
//!
//! With `--goal-condition` the sequential and replay students are told which goal to reach,
//! never a task ID: the first stage starts from the base conditioned on the goal-example
//! embedding of every task (`disco distill --task-condition goal-demo`, as `[goal_student]`),
//! each later stage inherits the condition from the one before, and every cell shows the
//! student its task's goal. Its runs go to `PIPELINE/continual/seedS-goal`, labelled
//! `goal-sequential` and `goal-replay`; the first stages are its own (`first/T`).
//!
//! Heads and adapters train each task's run from the base on the task's teacher data with the
//! pipeline's student schedule, the same data and updates as a sequential stage of that task.
//!
//! Orderings that share a prefix share its stage runs, and a first stage is the pipeline's
//! student of its task (when those start from the base; else one run both methods share): 60
//! fine-tunes per method for 24 orderings of four tasks, not 96. `--balanced` runs the 4
//! orderings of a Williams design instead (12 fine-tunes), every task at every position and
//! directly after every other once: what a 2-core machine can afford. Everything is resumable:
//! finished stages and cells are skipped, an interrupted stage resumes from its checkpoint, and
//! an ordering whose cells are all there is skipped before any training, so its stage runs may
//! be gone (cells kept from a machine that is not there any more). `--shard i/n` groups the
//! orderings by their first two tasks (12 groups of 2 orderings for four tasks; by the first
//! task, 4 groups of 6, when the first stages are not the pipeline's students, since then the
//! run trains those too) and takes every n-th group, so shards never train the same stage and
//! can run side by side (a cluster's job array, or one group at a time on a small machine;
//! a shard needs only the pipeline's students of its orderings' first tasks); their cells
//! land in the same tree and one `disco report` over it merges them. Heads and adapters
//! train one run per task that every ordering shares, so shards of theirs run at once would
//! each train all of them: train those runs first (unsharded) or run them one shard after
//! another.
//!
//! Layout of `--out` (default `PIPELINE/continual/seedS`):
//!
//! ```text
//! METHOD/runs/T1+T2+…/               the student after training on that prefix (two or more
//!                                    tasks; a first stage is the pipeline's student)
//! first/T/                           sequential and replay's shared first stage on T, when
//!                                    the pipeline's students start from scratch
//! METHOD/runs/T/                     heads, adapters: task T's own run
//! METHOD/eval/T1+T2+T3+T4/           the final checkpoint's cells, unguided and guided
//! report/                            every method's cells: mean ± std over orderings, and
//!                                    by training position (`forgetting.md`)
//! ```
//!
//! Evaluation seeds: ordering `k` (its index among all orderings of the task list) is
//! evaluated at seed `2000 + 100·S + k` for pipeline seed `S`, so every ordering sees its own
//! resets, each method sees the same ones, and none are a teacher's (seeds `S`) or the
//! pipeline's evaluation's (`1000 + S`).

mod multitask;
mod orderings;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_data::Dataset;
use disco_nn::lora::LoraConfig;
use disco_nn::ComputeDevice;
use disco_sim::{EarlyStop, Task};

pub use multitask::{run_multitask, task_sets, MultitaskSpec};
pub use orderings::{balanced_orderings, orderings, Shard};

use crate::eval::{cells_done, run_eval, EvalSpec};
use crate::pipeline::{
    guide, pending, train_student, Layout, PipelineConfig, StudentRun, CONFIG_FILE,
};
use crate::policy::checkpoint;
use crate::policy::stage::{Adapters, Condition};
use crate::report::{run_forgetting, run_report, ForgettingSpec, ReportSpec, DEFAULT_KEEP};
use crate::rollout::RolloutSpec;

/// How a stage's training data is made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// The stage's task alone.
    Sequential,
    /// The stage's task plus every earlier one's, balanced by frames.
    Replay,
    /// A frozen-backbone task head per task: the base's weights frozen but for the final
    /// block and convolution ([`HEAD_PARTS`]), trained on the task alone; each task is
    /// evaluated with its own head (the task is known at test time). Nothing is shared
    /// between tasks, so nothing is forgotten and the ordering does not matter: what it
    /// measures is what a head alone can learn.
    Heads,
    /// Low-rank adapters per task on the frozen base: rank [`ADAPTER_RANK`] adapters
    /// (α = rank) on every convolution, trained on the task alone; each task is evaluated
    /// with its own adapters. Like heads, nothing is shared and the ordering does not matter;
    /// the adapters reach every layer where a head reaches the last two.
    Adapters,
}

/// The parts a [`Method::Heads`] student trains (`disco distill --train-only`).
pub const HEAD_PARTS: [&str; 2] = ["final_block", "final_conv"];

/// The rank of a [`Method::Adapters`] student's adapters (`disco distill --adapters`).
pub const ADAPTER_RANK: usize = 8;

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Sequential => "sequential",
            Method::Replay => "replay",
            Method::Heads => "heads",
            Method::Adapters => "adapters",
        }
    }
}

/// What `disco continual` runs: sequential consolidation over task orderings, and its controls.
#[derive(Clone, Debug, PartialEq)]
pub struct ContinualSpec {
    /// A finished `disco pipeline` directory (base, dynamics model, teachers of --seed).
    pub pipeline: PathBuf,
    /// Whose teacher datasets (teacher/TASK/seedS) the stages train on.
    pub seed: u64,
    /// Tasks to order, comma-separated (default: the pipeline's).
    pub tasks: Vec<Task>,
    /// Anti-forgetting methods, comma-separated.
    pub method: Vec<Method>,
    /// Only the first N orderings (lexicographic in the task list's order).
    pub orderings: Option<usize>,
    /// Only a balanced subset of the orderings (a Williams design): every task at every
    /// position, and directly after every other task, equally often (4 of the 24 for four
    /// tasks). Each keeps its index, so its evaluation seed, among all.
    pub balanced: bool,
    /// This shard's orderings only: `i/n` takes the i-th, (i+n)-th, … group of orderings
    /// sharing their first two tasks (0-based, lexicographic; n at most 12 for four tasks),
    /// or their first task when the first stages are not the pipeline's students.
    pub shard: Option<Shard>,
    /// Rollouts per evaluation cell (full episodes).
    pub episodes: u64,
    /// Skip the evaluation with DynaGuide reapplied.
    pub unguided_only: bool,
    /// Condition the sequential and replay students on the goal they are shown (every
    /// task's goal-example embedding from the first stage on) instead of nothing.
    pub goal_condition: bool,
    /// Output directory (default: PIPELINE/continual/seedS, or seedS-goal with
    /// `goal_condition`).
    pub out: Option<PathBuf>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// First evaluation seed of the orderings (see the module documentation).
pub const EVAL_SEED_BASE: u64 = 2000;

/// Runs `disco continual`; returns the report's markdown file.
pub fn run_continual(args: &ContinualSpec) -> Result<PathBuf> {
    let (config, layout, tasks) = open_pipeline(&args.pipeline, &args.tasks, "order")?;
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let teachers = tasks
        .iter()
        .map(|&t| teacher_dataset(&layout, t, args.seed))
        .collect::<Result<Vec<_>>>()?;
    if args.goal_condition {
        if let Some(m) = args
            .method
            .iter()
            .find(|m| matches!(m, Method::Heads | Method::Adapters))
        {
            bail!(
                "--goal-condition is for sequential and replay: {} students are told their task by their own weights",
                m.name()
            );
        }
    }
    let out = args.out.clone().unwrap_or_else(|| {
        let goal = if args.goal_condition { "-goal" } else { "" };
        args.pipeline
            .join("continual")
            .join(format!("seed{}{goal}", args.seed))
    });
    // A first stage is the pipeline's student when those start from the base (and are not
    // to be goal-conditioned): trained already, so shards may share it, and the first stage
    // a shard trains ends a prefix of two.
    let pipeline_firsts = config.student.from_base && !args.goal_condition;
    let shard_depth = match pipeline_firsts {
        true => 2,
        false => 1,
    };
    if let Some(s) = args.shard {
        s.check(tasks.len(), shard_depth)?;
    }
    let mut all: Vec<(usize, Vec<usize>)> =
        orderings(tasks.len()).into_iter().enumerate().collect();
    if args.balanced {
        let keep = balanced_orderings(tasks.len());
        all.retain(|(k, _)| keep.contains(k));
    }
    all.truncate(args.orderings.unwrap_or(all.len()));
    let chosen: Vec<(usize, Vec<usize>)> = all
        .into_iter()
        .filter(|(_, o)| {
            args.shard
                .is_none_or(|s| s.takes(o, shard_depth, tasks.len()))
        })
        .collect();
    if args.shard.is_some() && pipeline_firsts {
        // The students this shard's orderings start from must be trained (by the pipeline),
        // since its sibling shards share them; the other tasks' students are not needed.
        let mut firsts: Vec<usize> = chosen.iter().map(|(_, o)| o[0]).collect();
        firsts.sort_unstable();
        firsts.dedup();
        for task in firsts.into_iter().map(|t| tasks[t]) {
            let student = layout.student(task, args.seed);
            if pending(&student, config.student.steps).is_some() {
                bail!(
                    "{}: the pipeline's student of {} is not finished, and every shard starting from it would train it: finish it first (disco pipeline)",
                    student.display(),
                    task.name()
                );
            }
        }
    }
    let plan = Plan {
        config: &config,
        layout: &layout,
        tasks: &tasks,
        teachers: &teachers,
        seed: args.seed,
        out: &out,
        device: args.device,
        goal: args
            .goal_condition
            .then(|| crate::pipeline::goal_condition(&tasks, &layout)),
    };
    for &method in &args.method {
        for (index, ordering) in &chosen {
            crate::say!(
                "== {} ordering {index}: {}",
                method.name(),
                names(&tasks, ordering)
            );
            if plan.evaluated(method, *index, ordering, args)? {
                crate::say!("every cell done already");
                continue;
            }
            let policies = match method {
                Method::Heads | Method::Adapters => plan.per_task(method, ordering)?,
                Method::Sequential | Method::Replay => {
                    vec![plan.train(method, ordering)?; tasks.len()]
                }
            };
            for cell in plan.sweeps(method, *index, ordering, &policies, args)? {
                run_eval(&cell)?;
            }
        }
    }
    let inputs: Vec<PathBuf> = args
        .method
        .iter()
        .map(|m| out.join(m.name()).join("eval"))
        .filter(|d| d.exists())
        .collect();
    let report = run_report(&ReportSpec {
        inputs: inputs.clone(),
        out: out.join("report"),
        title: Some(format!(
            "Continual consolidation (pipeline {}, teacher seed {}): final checkpoints, mean ± std over orderings",
            args.pipeline.display(),
            args.seed
        )),
        headline: Vec::new(),
        reference: None,
        keep: DEFAULT_KEEP,
    })?;
    let forgetting = run_forgetting(&ForgettingSpec {
        inputs,
        out: out.join("report"),
        title: Some(format!(
            "Continual consolidation (pipeline {}, teacher seed {})",
            args.pipeline.display(),
            args.seed
        )),
    })?;
    crate::say!(
        "report: {} and {}",
        report.markdown.display(),
        forgetting.markdown.display()
    );
    Ok(report.markdown)
}

/// The pipeline at `dir`: its configuration, its layout and the tasks to use (`tasks`, or
/// the pipeline's when empty; at least two, to `what`).
fn open_pipeline(
    dir: &Path,
    tasks: &[Task],
    what: &str,
) -> Result<(PipelineConfig, Layout, Vec<Task>)> {
    let config = PipelineConfig::load(&dir.join(CONFIG_FILE))
        .with_context(|| format!("{} is not a pipeline directory", dir.display()))?;
    let tasks = if tasks.is_empty() {
        config.resolve()?.tasks
    } else {
        tasks.to_vec()
    };
    if tasks.len() < 2 {
        bail!("--tasks: give at least two tasks to {what}");
    }
    let layout = Layout {
        root: dir.to_path_buf(),
    };
    Ok((config, layout, tasks))
}

/// The teacher dataset of `task` in the pipeline, which must be finished.
fn teacher_dataset(layout: &Layout, task: Task, seed: u64) -> Result<PathBuf> {
    let dir = layout.teacher(task, seed);
    if crate::teacher::TeacherSummary::read(&dir)?.is_none() {
        bail!(
            "{}: no finished teacher for {} seed {seed}: run the pipeline with this task and seed first",
            dir.display(),
            task.name()
        );
    }
    Ok(dir)
}

/// `+`-joined task names of an ordering (or a prefix).
fn names(tasks: &[Task], ordering: &[usize]) -> String {
    ordering
        .iter()
        .map(|&i| tasks[i].name())
        .collect::<Vec<_>>()
        .join("+")
}

/// What every stage and cell of a run reads.
struct Plan<'a> {
    config: &'a PipelineConfig,
    layout: &'a Layout,
    tasks: &'a [Task],
    teachers: &'a [PathBuf],
    seed: u64,
    out: &'a Path,
    device: ComputeDevice,
    /// The first stage's goal condition (`--goal-condition`), which later stages inherit.
    goal: Option<Condition>,
}

impl Plan<'_> {
    /// What reports call `method`'s students: `goal-METHOD` when goal-conditioned.
    fn label(&self, method: Method) -> String {
        match self.goal {
            Some(_) => format!("goal-{}", method.name()),
            None => method.name().to_string(),
        }
    }

    /// Trains (or finds) every stage of `ordering`; returns the final stage's run.
    fn train(&self, method: Method, ordering: &[usize]) -> Result<PathBuf> {
        let stage = &self.config.student;
        let mut previous = self.layout.base();
        for k in 1..=ordering.len() {
            let prefix = &ordering[..k];
            let run = self.stage_run(method, prefix);
            train_student(
                StudentRun {
                    data: self.stage_data(method, prefix)?,
                    run: run.clone(),
                    init: Some(previous.clone()),
                    steps: stage.steps,
                    seed: self.seed,
                    condition: match k {
                        1 => self.goal.clone().unwrap_or_default(),
                        _ => Condition::default(),
                    },
                    device: self.device,
                    train_only: Vec::new(),
                    adapters: Adapters::default(),
                },
                self.config,
            )?;
            previous = run;
        }
        Ok(previous)
    }

    /// Where the stage that ends `prefix` trains. A first stage, from the base on its task's
    /// teacher data alone, is the same for both methods: the pipeline's student of that task
    /// and seed when the pipeline's students start from the base (the same data, initial
    /// weights, updates and seed) and this run is not goal-conditioned, else one run in
    /// `first/` that both share.
    fn stage_run(&self, method: Method, prefix: &[usize]) -> PathBuf {
        if let [task] = prefix {
            let task = self.tasks[*task];
            return match self.config.student.from_base && self.goal.is_none() {
                true => self.layout.student(task, self.seed),
                false => self.out.join("first").join(task.name()),
            };
        }
        self.out
            .join(method.name())
            .join("runs")
            .join(names(self.tasks, prefix))
    }

    /// The run of every task (indexed as the task list) for a method that gives each task
    /// its own, trained when missing: the base with only [`HEAD_PARTS`] trained (heads) or
    /// with adapters of rank [`ADAPTER_RANK`] on its frozen weights (adapters), on the task's
    /// teacher data.
    fn per_task(&self, method: Method, ordering: &[usize]) -> Result<Vec<PathBuf>> {
        let stage = &self.config.student;
        let (train_only, adapters) = match method {
            Method::Heads => (HEAD_PARTS.map(String::from).to_vec(), Adapters::default()),
            Method::Adapters => (Vec::new(), Adapters::of(&LoraConfig::new(ADAPTER_RANK))),
            Method::Sequential | Method::Replay => {
                unreachable!("{} trains in stages (Plan::train)", method.name())
            }
        };
        let mut runs = vec![PathBuf::new(); self.tasks.len()];
        for &t in ordering {
            let run = self
                .out
                .join(method.name())
                .join("runs")
                .join(self.tasks[t].name());
            train_student(
                StudentRun {
                    data: vec![self.teachers[t].clone()],
                    run: run.clone(),
                    init: Some(self.layout.base()),
                    steps: stage.steps,
                    seed: self.seed,
                    condition: Condition::default(),
                    train_only: train_only.clone(),
                    adapters: adapters.clone(),
                    device: self.device,
                },
                self.config,
            )?;
            runs[t] = run;
        }
        Ok(runs)
    }

    /// The teacher datasets a stage trains on (repeated ones are merged repeatedly).
    fn stage_data(&self, method: Method, prefix: &[usize]) -> Result<Vec<PathBuf>> {
        let current = *prefix.last().expect("a non-empty prefix");
        match method {
            Method::Sequential => Ok(vec![self.teachers[current].clone()]),
            Method::Heads | Method::Adapters => {
                unreachable!("{} train per task (Plan::per_task)", method.name())
            }
            Method::Replay => {
                let frames = |i: usize| -> Result<usize> {
                    let dir = &self.teachers[i];
                    Ok(Dataset::open(dir)
                        .with_context(|| format!("cannot open {}", dir.display()))?
                        .num_frames())
                };
                let target = frames(current)?;
                let mut data = vec![self.teachers[current].clone()];
                for &earlier in &prefix[..prefix.len() - 1] {
                    let repeats = replay_repeats(target, frames(earlier)?);
                    data.extend(std::iter::repeat_n(self.teachers[earlier].clone(), repeats));
                }
                Ok(data)
            }
        }
    }

    /// The final policy of every task (indexed as the task list) as `train` or `per_task`
    /// will leave it: the checkpoint sidecar of the student schedule's last update, which
    /// need not exist yet.
    fn final_checkpoints(&self, method: Method, ordering: &[usize]) -> Vec<PathBuf> {
        let step = self.config.student.steps;
        match method {
            Method::Sequential | Method::Replay => {
                let last = self.stage_run(method, ordering);
                vec![checkpoint::sidecar_path(&last, step); self.tasks.len()]
            }
            Method::Heads | Method::Adapters => self
                .tasks
                .iter()
                .map(|t| {
                    let run = self.out.join(method.name()).join("runs").join(t.name());
                    checkpoint::sidecar_path(&run, step)
                })
                .collect(),
        }
    }

    /// Whether every cell of ordering `index` is done already for its final checkpoints:
    /// then nothing of it needs training again, even where its stage runs are gone (a shard
    /// rerun on a fresh machine with its cells kept).
    fn evaluated(
        &self,
        method: Method,
        index: usize,
        ordering: &[usize],
        args: &ContinualSpec,
    ) -> Result<bool> {
        let finals = self.final_checkpoints(method, ordering);
        for sweep in self.sweeps(method, index, ordering, &finals, args)? {
            if !cells_done(&sweep, &sweep.policy)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// The evaluations of ordering `index`'s final policies on every task (`policies[t]`
    /// plays task `t`: the last stage's run for every task, or each task's own run):
    /// per task, unguided and then (unless `--unguided-only`) with DynaGuide reapplied.
    fn sweeps(
        &self,
        method: Method,
        index: usize,
        ordering: &[usize],
        policies: &[PathBuf],
        args: &ContinualSpec,
    ) -> Result<Vec<EvalSpec>> {
        let e = &self.config.eval;
        let dir = self
            .out
            .join(method.name())
            .join("eval")
            .join(names(self.tasks, ordering));
        let mut sweeps = Vec::new();
        for (&task, policy) in self.tasks.iter().zip(policies) {
            let unguided = EvalSpec {
                device: self.device,
                early_stops: vec![EarlyStop::None],
                seeds: vec![EVAL_SEED_BASE + 100 * self.seed + index as u64],
                rollouts: RolloutSpec {
                    episodes: args.episodes,
                    ..e.rollouts()
                },
                label: Some(self.label(method)),
                ..EvalSpec::new(policy, vec![task], dir.join("unguided"))
            };
            let guided = EvalSpec {
                label: Some(format!("{}+dynaguide", self.label(method))),
                out: dir.join("dynaguide"),
                steering: guide(self.config, self.layout)?,
                ..unguided.clone()
            };
            sweeps.push(unguided);
            if !args.unguided_only {
                sweeps.push(guided);
            }
        }
        Ok(sweeps)
    }
}

/// How many times an earlier task's teacher set of `frames` frames is replayed beside the
/// current task's `target` frames: the nearest whole number of copies, at least one.
fn replay_repeats(target: usize, frames: usize) -> usize {
    ((target as f64 / frames.max(1) as f64).round() as usize).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_first_stage_is_one_run_for_sequential_and_replay() {
        let layout = Layout {
            root: PathBuf::from("pipe"),
        };
        let tasks = [Task::DrawerOpen, Task::ButtonOn];
        let out = PathBuf::from("pipe/continual/seed3");
        let mut config = PipelineConfig::default();
        for from_base in [true, false] {
            config.student.from_base = from_base;
            let plan = Plan {
                config: &config,
                layout: &layout,
                tasks: &tasks,
                teachers: &[],
                seed: 3,
                out: &out,
                device: ComputeDevice::Cpu,
                goal: None,
            };
            let first = plan.stage_run(Method::Sequential, &[1]);
            assert_eq!(first, plan.stage_run(Method::Replay, &[1]));
            let expected = match from_base {
                true => layout.student(Task::ButtonOn, 3),
                false => out.join("first/button_on"),
            };
            assert_eq!(first, expected);
            assert_eq!(
                plan.stage_run(Method::Replay, &[1, 0]),
                out.join("replay/runs/button_on+drawer_open")
            );
        }
    }

    #[test]
    fn replay_balances_earlier_sets_by_whole_copies() {
        assert_eq!(replay_repeats(3000, 1000), 3);
        assert_eq!(replay_repeats(3000, 1400), 2);
        assert_eq!(
            replay_repeats(1000, 5000),
            1,
            "a larger earlier set is kept whole"
        );
        assert_eq!(replay_repeats(10, 0), 10);
    }
}
