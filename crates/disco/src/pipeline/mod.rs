//! `disco pipeline`: play data → base policy → dynamics model → teacher collection → student
//! → evaluation → report, for the configured tasks and seeds, in one directory.
//!
//! Every stage is the command a user would run by hand, called with the configuration's
//! settings, and every stage skips what is already done: datasets and teacher sets that are
//! complete, training runs at their last step (an interrupted one resumes from its newest
//! checkpoint), evaluation cells already written. Rerunning an interrupted pipeline therefore
//! continues it; the configuration is stored in the directory and a rerun with another one is
//! refused rather than mixing results.
//!
//! The visuomotor setting (`configs/visual.toml`) runs the same stages: `[play] cameras`
//! renders the play data's frames, `[base] modality = "image"` trains an image base on them,
//! `[dynamics] modality = "image"` a dynamics model on the static camera's DINOv2 tokens. The
//! teacher's datasets then store the base's camera frames, and the students, from the base or
//! from scratch, observe what the base does.
//!
//! Layout of `--out`:
//!
//! ```text
//! pipeline.toml                 the configuration this directory was made with
//! play/                         play dataset + goal examples
//! base/  dynamics/              training runs
//! teacher/TASK/seedS/           teacher datasets (meta/disco_teacher.json: what was kept)
//! student/TASK/seedS/           student runs
//! teacher-rR/ student-rR/       round R's teachers (steering round R − 1's student) and
//!                               students (`teacher.rounds` ≥ R; round 1 is teacher/, student/)
//! student-nm/TASK/seedS/        noise-matching student runs ([noise_matching] only)
//! goal-student/seedS/ merged-student/seedS/ goal-student-without-TASK/seedS/
//!                               one student for every task per seed ([goal_student] only)
//! eval/base/ eval/dynaguide/ eval/student/TASK_seedS/ eval/student-rR/… eval/student-nm/…
//! eval/goal-student/seedS/ …    cells
//! report/                       report.md + charts (mean ± std over seeds, a dot per seed)
//! ```
//!
//! On a cluster the run splits into its shared stages (`--stage play|base|dynamics|shared`),
//! shards of its tasks and seeds (`--shard i/n`), the goal-conditioned students once every
//! shard is done (`--stage goals`) and the report (`--stage report`), as [`Stage`] and
//! [`Unit`] describe; `scripts/slurm/` wires them into job arrays.

mod config;
mod dinov2;
mod goals;
mod parts;
mod stage_clock;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::ComputeDevice;
use disco_sim::play::PlayConfig;
use disco_sim::{EarlyStop, Task};

pub use config::{
    BaseStage, Dinov2Missing, DynamicsStage, EvalStage, GoalStudentStage, NoiseMatchingStage,
    PipelineConfig, PlayStage, ProgressStage, Resolved, StudentStage, TeacherStage,
};
pub(crate) use goals::goal_condition;
pub use goals::{GOAL_STUDENT_LABEL, MERGED_STUDENT_LABEL};
pub use parts::{units, Stage, Unit};
pub use stage_clock::STAGE_TIMES_FILE;

use stage_clock::StageClock;

use crate::dynamics::{DynamicsModality, TrainDynamicsSpec};
use crate::eval::{run_eval, EvalSpec};
use crate::guidance::{GuideSpec, Negatives, Steering, Strength};
use crate::noise_matching::{run_match_noise, MatchNoiseSpec};
use crate::play_data::{write_play_dataset_with_cameras, PlayArgs};
use crate::policy::stage::{
    run_distill, run_train_policy, Adapters, Condition, DistillSpec, Observation, TrainPolicySpec,
};
use crate::progress_model::{run_train_progress, ProgressModelConfig, TrainProgressSpec};
use crate::recording::PlayCamera;
use crate::report::{run_report, HeadlineColumn, Metric, Report, ReportSpec, DEFAULT_KEEP};
use crate::rollout::RolloutSpec;
use crate::shard::Shard;
use crate::teacher::{run_collect, ChunkRanking, CollectSpec, TeacherSummary};
use crate::training::{checkpoint, ScheduleOverrides};

/// What reports and the layout call the noise-matching students.
pub const NOISE_MATCHING_LABEL: &str = "student-nm";

/// The configuration file a pipeline directory keeps.
pub const CONFIG_FILE: &str = "pipeline.toml";

/// What `disco pipeline` runs: a configuration into a run directory, whole, one shard of its
/// per-task work, or one stage alone.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSpec {
    pub config: PipelineConfig,
    /// Directory of the whole run (see the layout in `disco::pipeline`).
    pub out: PathBuf,
    /// This shard's tasks and seeds only: `i/n` takes the i-th, (i+n)-th, … of the
    /// configuration's (task, seed) pairs, task-major, with their teachers, students and
    /// cells. Shard 0 also builds the shared stages; the others need them finished. No shard
    /// writes the report (see [`Stage::Report`]).
    pub shard: Option<Shard>,
    /// One stage alone instead of the whole run.
    pub stage: Option<Stage>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

impl PipelineSpec {
    /// The whole run of `config` into `out`.
    pub fn new(config: PipelineConfig, out: impl Into<PathBuf>) -> Self {
        Self {
            config,
            out: out.into(),
            shard: None,
            stage: None,
            device: ComputeDevice::Cpu,
        }
    }
}

/// Where each stage writes inside the pipeline directory (also what later experiments built
/// on a pipeline, such as `disco continual`, read from it).
pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    pub fn play(&self) -> PathBuf {
        self.root.join("play")
    }
    pub fn base(&self) -> PathBuf {
        self.root.join("base")
    }
    pub fn dynamics(&self) -> PathBuf {
        self.root.join("dynamics")
    }

    /// The progress model's run (with a `[progress]` table).
    pub fn progress(&self) -> PathBuf {
        self.root.join("progress")
    }
    pub fn teacher(&self, task: Task, seed: u64) -> PathBuf {
        self.teacher_round(task, seed, 1)
    }
    pub fn student(&self, task: Task, seed: u64) -> PathBuf {
        self.student_round(task, seed, 1)
    }
    /// Round `round`'s teacher: round 1's is [`teacher`](Self::teacher), later ones sit
    /// in `teacher-rR/`.
    pub fn teacher_round(&self, task: Task, seed: u64, round: u32) -> PathBuf {
        self.in_round("teacher", round, task, seed)
    }
    /// Round `round`'s student: round 1's is [`student`](Self::student), later ones sit in
    /// `student-rR/`.
    pub fn student_round(&self, task: Task, seed: u64, round: u32) -> PathBuf {
        self.in_round("student", round, task, seed)
    }
    fn in_round(&self, stage: &str, round: u32, task: Task, seed: u64) -> PathBuf {
        self.root
            .join(round_label(stage, round))
            .join(task.name())
            .join(format!("seed{seed}"))
    }
    fn noise_matching(&self, task: Task, seed: u64) -> PathBuf {
        self.root
            .join(NOISE_MATCHING_LABEL)
            .join(task.name())
            .join(format!("seed{seed}"))
    }
    fn eval(&self, what: &str) -> PathBuf {
        self.root.join("eval").join(what)
    }
}

/// The configuration as `disco pipeline --print-config` shows it, checked as a run would check
/// it first: a printed configuration is one that runs.
pub fn checked_toml(config: &PipelineConfig) -> Result<String> {
    config.resolve()?;
    Ok(config.to_toml().trim_end().to_string())
}

/// Runs a pipeline (`disco pipeline`) and returns the report it ends with (none for a shard
/// or a stage other than the report).
pub fn run_pipeline(args: &PipelineSpec) -> Result<Option<Report>> {
    let (stored, device) = (&args.config, args.device);
    let resolved = stored.resolve()?;
    // Hours of play data and training would come first: a missing file fails before them.
    let dinov2 = dinov2::resolve(&stored.dynamics, &args.out)?;
    adopt_directory(&args.out, stored)?;
    let mut effective = stored.clone();
    if let Some(w) = dinov2.as_ref().filter(|w| w.instead_of.is_some()) {
        dinov2::write_random(&w.path, stored.dynamics.seed)?;
        effective.dynamics.dinov2 = Some(w.path.clone());
    }
    let config = &effective;
    let note = dinov2.as_ref().and_then(|w| w.note());
    let layout = Layout {
        root: args.out.clone(),
    };
    let mut clock = StageClock::new(&layout.root);
    let clock = &mut clock;
    let units = parts::owned(units(config, &resolved), args.shard, resolved.tasks.len())?;
    match args.stage {
        Some(Stage::Report) => {
            let mut all = sweeps(config, &resolved, &layout, &units, device)?;
            let template = eval_template(config, &resolved, device);
            all.extend(goals::sweeps(config, &resolved, &layout, &template));
            parts::require_evaluated(&all)?;
            return report(config, &resolved, &layout, note, clock).map(Some);
        }
        Some(Stage::Goals) => {
            goals::require_teachers(config, &resolved, &layout)?;
            goals::train(config, &resolved, &layout, device, clock)?;
            clock.begin("evaluation")?;
            goals::evaluate(config, &resolved, &layout, device)?;
            clock.end()?;
            return Ok(None);
        }
        Some(only) => {
            shared(config, &resolved, &layout, only, device, clock)?;
            clock.end()?;
            return Ok(None);
        }
        None => {}
    }
    match args.shard {
        Some(s) if s.index != 0 => {
            parts::require_shared(config, &layout, s)?;
            check_goal_examples(&layout.play(), &config.play, &resolved.tasks)?;
        }
        _ => shared(config, &resolved, &layout, Stage::Shared, device, clock)?,
    }
    for &Unit { task, seed } in &units {
        for round in 1..=config.teacher.rounds {
            let what = match round {
                1 => String::new(),
                r => format!(", round {r}"),
            };
            clock.begin(&format!(
                "teacher and student: {} seed {seed}{what}",
                task.name()
            ))?;
            teacher(config, &resolved, &layout, (task, seed, round), device)?;
            student(config, &layout, (task, seed, round), device)?;
        }
        if let Some(stage) = &config.noise_matching {
            noise_matching(stage, config, &layout, (task, seed), device)?;
        }
    }
    if args.shard.is_none() {
        goals::train(config, &resolved, &layout, device, clock)?;
    }
    clock.begin("evaluation")?;
    for sweep in sweeps(config, &resolved, &layout, &units, device)? {
        run_eval(&sweep)?;
    }
    if args.shard.is_none() {
        goals::evaluate(config, &resolved, &layout, device)?;
    }
    if let Some(s) = args.shard {
        let goals = match config.goal_student {
            Some(_) => "train the goal-conditioned students with `--stage goals`, then ",
            None => "",
        };
        clock.end()?;
        crate::say!(
            "shard {s} done: once every shard is, {goals}write the report with `disco pipeline --stage report`"
        );
        return Ok(None);
    }
    report(config, &resolved, &layout, note, clock).map(Some)
}

/// The shared stages `which` asks for (`Stage::Shared`: all three), each skipped when done;
/// the goal examples are checked once the play data is there.
fn shared(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    which: Stage,
    device: ComputeDevice,
    clock: &mut StageClock,
) -> Result<()> {
    let all = which == Stage::Shared;
    if all || which == Stage::Play {
        clock.begin("play data")?;
        play(&config.play, &resolved.play_cameras, &layout.play())?;
    }
    parts::require_play(layout, "the base and the dynamics model")?;
    check_goal_examples(&layout.play(), &config.play, &resolved.tasks)?;
    if all || which == Stage::Base {
        clock.begin("base policy")?;
        base(&config.base, layout, device)?;
    }
    if all || which == Stage::Dynamics {
        clock.begin("dynamics model")?;
        dynamics(&config.dynamics, layout, device)?;
    }
    if let Some(p) = config.progress.as_ref().filter(|_| all) {
        clock.begin("progress model")?;
        progress(p, layout, device)?;
    }
    Ok(())
}

/// The report over every cell in `eval/`, with the headline table; `note` (random DINOv2
/// weights) goes into its title.
fn report(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    note: Option<String>,
    clock: &mut StageClock,
) -> Result<Report> {
    clock.begin("report")?;
    let title = match note {
        Some(note) => format!("DiSCo pipeline — {note}"),
        None => "DiSCo pipeline".to_string(),
    };
    let report = run_report(&ReportSpec {
        inputs: vec![layout.root.join("eval")],
        out: layout.root.join("report"),
        title: Some(title),
        headline: headline(config, resolved),
        reference: None,
        keep: DEFAULT_KEEP,
    })?;
    clock.end()?;
    crate::say!("report: {}", report.markdown.display());
    Ok(report)
}

/// The research's Table 1 layout: base and base + DynaGuide as strict (full episodes) and
/// target-first motion (first-motion stop), the student's strict success; columns for rules
/// the configuration does not evaluate are left out.
fn headline(config: &PipelineConfig, resolved: &Resolved) -> Vec<HeadlineColumn> {
    let (none, first) = (EarlyStop::None.name(), EarlyStop::FirstMotion.name());
    let mut columns = Vec::new();
    for label in ["base", "base+dynaguide"] {
        columns.push(HeadlineColumn::new(label, none, Metric::Strict));
        columns.push(HeadlineColumn::new(label, first, Metric::TargetFirst));
    }
    for round in 1..=config.teacher.rounds {
        let label = round_label("student", round);
        columns.push(HeadlineColumn::new(&label, none, Metric::Strict));
    }
    if config.noise_matching.is_some() {
        columns.push(HeadlineColumn::new(
            NOISE_MATCHING_LABEL,
            none,
            Metric::Strict,
        ));
    }
    if let Some(g) = &config.goal_student {
        columns.push(HeadlineColumn::new(
            GOAL_STUDENT_LABEL,
            none,
            Metric::Strict,
        ));
        if g.merge {
            columns.push(HeadlineColumn::new(
                MERGED_STUDENT_LABEL,
                none,
                Metric::Strict,
            ));
        }
    }
    let evaluated: Vec<&str> = resolved.eval_early_stop.iter().map(|r| r.name()).collect();
    columns.retain(|c| evaluated.contains(&c.early_stop.as_str()));
    columns
}

/// A round's name for a stage's directory and label: `student` in round 1, `student-r2` in
/// round 2, …
fn round_label(stage: &str, round: u32) -> String {
    match round {
        1 => stage.to_string(),
        r => format!("{stage}-r{r}"),
    }
}

/// Makes `out` this configuration's directory: stores the configuration on the first run,
/// refuses a directory made with another one. A configuration that only adds tasks, seeds or
/// rounds extends the directory (its play data, base and dynamics model are reused, finished
/// seeds and rounds are skipped) and becomes the stored one.
fn adopt_directory(out: &Path, config: &PipelineConfig) -> Result<()> {
    let path = out.join(CONFIG_FILE);
    if path.exists() {
        let stored = PipelineConfig::load(&path)?;
        if &stored == config {
            return Ok(());
        }
        if !config.extends(&stored) {
            bail!(
                "{} was made with another configuration ({}): use another --out, or that \
                 configuration (adding tasks, seeds or rounds is allowed)",
                out.display(),
                path.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::output::write_file_atomic(&path, config.to_toml().as_bytes())
}

fn play(stage: &PlayStage, cameras: &[PlayCamera], dir: &Path) -> Result<()> {
    if dir.join(disco_data::INFO_PATH).exists() {
        crate::say!("{}: done already", dir.display());
        return Ok(());
    }
    let args = PlayArgs {
        out: dir.to_path_buf(),
        episodes: stage.episodes,
        seed: stage.seed,
        heldout: stage.heldout,
        goal_examples: stage.goal_examples,
        overwrite: false,
        config: PlayConfig::default(),
    };
    let summary = write_play_dataset_with_cameras(&args, cameras)?;
    crate::say!(
        "{}: {} episodes, {} frames",
        dir.display(),
        summary.dataset.total_episodes,
        summary.dataset.total_frames
    );
    Ok(())
}

/// DynaGuide (teacher and evaluation) needs goal examples of every configured task: fail
/// before hours of training, not at the teacher stage. (`disco play` writes no example file
/// when no behaviour has enough held-out segments.)
fn check_goal_examples(play: &Path, stage: &PlayStage, tasks: &[Task]) -> Result<()> {
    let file = play.join(disco_data::GOAL_EXAMPLES_FILE);
    let examples = if file.exists() {
        Some(crate::goals::load_goal_examples(play)?.0)
    } else {
        None
    };
    let missing: Vec<&str> = tasks
        .iter()
        .map(|t| t.name())
        .filter(|name| examples.as_ref().is_none_or(|e| e.get(name).is_none()))
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: no goal examples for {} (fewer than {} held-out segments): raise \
             play.episodes or play.heldout, or lower play.goal_examples",
            file.display(),
            missing.join(", "),
            stage.goal_examples
        );
    }
    Ok(())
}

/// What a training stage has left to do at `run`: `None` when it has reached `steps`, else
/// whether it resumes (`true`, a checkpoint exists) or starts.
pub(crate) fn pending(run: &Path, steps: u64) -> Option<bool> {
    match checkpoint::list(run).unwrap_or_default().last() {
        Some((step, _)) if *step >= steps => {
            crate::say!("{}: done already", run.display());
            None
        }
        Some(_) => Some(true),
        None => Some(false),
    }
}

fn base(stage: &BaseStage, layout: &Layout, device: ComputeDevice) -> Result<()> {
    let run = layout.base();
    let Some(resume) = pending(&run, stage.steps) else {
        return Ok(());
    };
    run_train_policy(TrainPolicySpec {
        device,
        data: layout.play(),
        out: run,
        preset: stage.preset,
        down_dims: Vec::new(),
        n_obs_steps: stage.n_obs_steps,
        observe: Observation {
            modality: stage.modality,
            cameras: stage.cameras.clone(),
        },
        resume,
        schedule: schedule(
            resume,
            stage.steps,
            stage.batch_size,
            Some(stage.lr),
            stage.seed,
            stage.checkpoint_every,
        ),
    })
}

/// The schedule flags of a stage's run; a resumed run takes only its length.
fn schedule(
    resume: bool,
    steps: u64,
    batch_size: usize,
    lr: Option<f64>,
    seed: u64,
    checkpoint_every: u64,
) -> ScheduleOverrides {
    if resume {
        return ScheduleOverrides {
            steps: Some(steps),
            ..Default::default()
        };
    }
    ScheduleOverrides {
        steps: Some(steps),
        batch_size: Some(batch_size),
        lr,
        seed: Some(seed),
        checkpoint_every: Some(checkpoint_every),
    }
}

fn dynamics(stage: &DynamicsStage, layout: &Layout, device: ComputeDevice) -> Result<()> {
    let run = layout.dynamics();
    let Some(resume) = pending(&run, stage.steps) else {
        return Ok(());
    };
    let args = TrainDynamicsSpec {
        device,
        data: layout.play(),
        out: run,
        preset: stage.preset,
        resume,
        schedule: schedule(
            resume,
            stage.steps,
            stage.batch_size,
            None,
            stage.seed,
            stage.checkpoint_every,
        ),
    };
    let modality = DynamicsModality {
        modality: stage.modality,
        dinov2: stage.dinov2.clone(),
    };
    crate::dynamics::run_train_dynamics_with(args, &modality)
}

fn progress(stage: &ProgressStage, layout: &Layout, device: ComputeDevice) -> Result<()> {
    let run = layout.progress();
    let Some(resume) = pending(&run, stage.steps) else {
        return Ok(());
    };
    let spec = TrainProgressSpec {
        device,
        model: ProgressModelConfig {
            chunk: stage.chunk,
            discount: stage.discount,
            ..ProgressModelConfig::default()
        },
        resume,
        schedule: schedule(
            resume,
            stage.steps,
            stage.batch_size,
            Some(stage.lr),
            stage.seed,
            stage.checkpoint_every,
        ),
        ..TrainProgressSpec::new(layout.play(), run)
    };
    run_train_progress(&spec).map(|_| ())
}

/// DynaGuide towards the task through the pipeline's dynamics model and goal examples, with
/// the teacher's settings.
pub fn guide(config: &PipelineConfig, layout: &Layout) -> Result<Steering> {
    let t = &config.teacher;
    let negatives = if t.other_negatives {
        Negatives::AllOthers
    } else {
        Negatives::Listed(Vec::new())
    };
    let spec = GuideSpec::new(layout.dynamics(), layout.play())
        .with_strength(Strength::from_options(t.scale, t.target_rms))?
        .with_negatives(negatives)
        .with_overrides(t.alpha, t.repeats)?;
    Ok(Steering::DynaGuide(spec))
}

fn teacher(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    (task, seed, round): (Task, u64, u32),
    device: ComputeDevice,
) -> Result<TeacherSummary> {
    let t = &config.teacher;
    let policy = match round {
        1 => layout.base(),
        r => layout.student_round(task, seed, r - 1),
    };
    run_collect(&CollectSpec {
        seed,
        device,
        rollouts: RolloutSpec {
            episodes: t.episodes,
            ..config.eval.rollouts()
        },
        early_stop: resolved.teacher_early_stop,
        selection: t.select,
        top_k: t.top_k,
        after_success: t.after_success,
        steering: if t.guided {
            guide(config, layout)?
        } else {
            Steering::None
        },
        ranking: (t.candidates > 1).then(|| ChunkRanking {
            progress_model: layout.progress(),
            candidates: t.candidates,
        }),
        ..CollectSpec::new(policy, task, layout.teacher_round(task, seed, round))
    })
}

fn student(
    config: &PipelineConfig,
    layout: &Layout,
    (task, seed, round): (Task, u64, u32),
    device: ComputeDevice,
) -> Result<()> {
    train_student(
        StudentRun {
            data: vec![layout.teacher_round(task, seed, round)],
            run: layout.student_round(task, seed, round),
            init: config.student.from_base.then(|| layout.base()),
            steps: config.student.steps,
            seed,
            condition: Condition::default(),
            train_only: Vec::new(),
            adapters: Adapters::default(),
            device,
        },
        config,
    )
}

/// A student trained with the pipeline's student schedule (its batch size, rate and
/// checkpoint cadence), as `disco pipeline`, `disco continual` and `disco multitask` train
/// theirs.
pub(crate) struct StudentRun {
    /// Teacher datasets (several are merged).
    pub data: Vec<PathBuf>,
    pub run: PathBuf,
    /// Where the weights start (None: from scratch, with the base's architecture).
    pub init: Option<PathBuf>,
    pub steps: u64,
    pub seed: u64,
    pub condition: Condition,
    pub train_only: Vec<String>,
    pub adapters: Adapters,
    pub device: ComputeDevice,
}

/// Trains `student` unless its run is at its last step already; an interrupted run resumes
/// (with its stored settings: `init`, `condition`, `train_only` and `adapters` only start a
/// run).
pub(crate) fn train_student(student: StudentRun, config: &PipelineConfig) -> Result<()> {
    let stage = &config.student;
    let Some(resume) = pending(&student.run, student.steps) else {
        return Ok(());
    };
    let fresh = !resume;
    let base = &config.base;
    let init = student.init.filter(|_| fresh);
    // From scratch, the student observes what the base does; from the base (or resumed) it
    // observes what that policy does already.
    let observe = match init {
        None if fresh => Observation {
            modality: base.modality,
            cameras: base.cameras.clone(),
        },
        _ => Observation::default(),
    };
    let args = DistillSpec {
        device: student.device,
        data: student.data,
        out: student.run.clone(),
        init,
        observe,
        // From scratch, the student gets the base's architecture and inputs (a fair
        // comparison; from the base it has them already).
        preset: base.preset,
        down_dims: Vec::new(),
        n_obs_steps: base.n_obs_steps,
        condition: if fresh {
            student.condition
        } else {
            Condition::default()
        },
        train_only: if fresh {
            student.train_only
        } else {
            Vec::new()
        },
        adapters: if fresh {
            student.adapters
        } else {
            Adapters::default()
        },
        resume,
        schedule: schedule(
            resume,
            student.steps,
            stage.batch_size,
            Some(stage.lr),
            student.seed,
            stage.checkpoint_every,
        ),
    };
    run_distill(args).with_context(|| format!("student {}", student.run.display()))
}

/// The noise-matching student of `task` and `seed`: the base as student, labelled by the
/// teacher's DynaGuide (its scale, α and negatives; M = 1, one ε' per visited state).
fn noise_matching(
    stage: &NoiseMatchingStage,
    config: &PipelineConfig,
    layout: &Layout,
    (task, seed): (Task, u64),
    device: ComputeDevice,
) -> Result<()> {
    let run = layout.noise_matching(task, seed);
    let Some(resume) = pending(&run, stage.rounds * stage.updates_per_round) else {
        return Ok(());
    };
    let steering = match guide(config, layout)? {
        // One teacher ε' labels a visited state: M = 1, whatever the teacher's.
        Steering::DynaGuide(g) if !resume => Steering::DynaGuide(g.with_repeats(1)?),
        _ => Steering::None,
    };
    run_match_noise(&MatchNoiseSpec {
        device,
        policy: (!resume).then(|| layout.base()),
        task: Some(task),
        out: run,
        rounds: Some(stage.rounds),
        episodes_per_round: stage.episodes_per_round,
        updates_per_round: stage.updates_per_round,
        horizon: config.eval.horizon,
        parallel_envs: config.eval.parallel_envs,
        batch_size: stage.batch_size,
        lr: stage.lr,
        visits: stage.visits,
        seed,
        resume,
        steering,
    })?;
    Ok(())
}

/// What every evaluation sweep of the pipeline shares: its rules, rollouts and device (the
/// policy, tasks, seeds, label and cells' directory are each sweep's).
fn eval_template(config: &PipelineConfig, resolved: &Resolved, device: ComputeDevice) -> EvalSpec {
    EvalSpec {
        early_stops: resolved.eval_early_stop.clone(),
        device,
        rollouts: config.eval.rollouts(),
        ..EvalSpec::new(PathBuf::new(), Vec::new(), PathBuf::new())
    }
}

/// The evaluation sweeps of `units`: base and base + DynaGuide on each unit's task and seed
/// (one sweep per task over its seeds, so a shard's cells are those of its units alone), then
/// each unit's students on their task. Seeds are offset from the teachers' so no policy is
/// judged on the resets its teacher saw.
fn sweeps(
    config: &PipelineConfig,
    resolved: &Resolved,
    layout: &Layout,
    units: &[Unit],
    device: ComputeDevice,
) -> Result<Vec<EvalSpec>> {
    let e = &config.eval;
    let template = eval_template(config, resolved, device);
    let cells =
        |policy: PathBuf, task: Task, seeds: Vec<u64>, label: &str, out: PathBuf| EvalSpec {
            policy,
            tasks: vec![task],
            seeds,
            label: Some(label.into()),
            out,
            ..template.clone()
        };
    let base: Vec<EvalSpec> = resolved
        .tasks
        .iter()
        .filter_map(|&task| {
            let seeds: Vec<u64> = units
                .iter()
                .filter(|u| u.task == task)
                .map(|u| u.seed + e.seed_offset)
                .collect();
            (!seeds.is_empty())
                .then(|| cells(layout.base(), task, seeds, "base", layout.eval("base")))
        })
        .collect();
    let steering = guide(config, layout)?;
    let guided = base.iter().map(|b| EvalSpec {
        label: Some("base+dynaguide".into()),
        out: layout.eval("dynaguide"),
        steering: steering.clone(),
        ..b.clone()
    });
    let mut sweeps: Vec<EvalSpec> = base.iter().cloned().chain(guided).collect();
    for &Unit { task, seed } in units {
        let eval_seed = seed + e.seed_offset;
        for round in 1..=config.teacher.rounds {
            let label = round_label("student", round);
            sweeps.push(cells(
                layout.student_round(task, seed, round),
                task,
                vec![eval_seed],
                &label,
                layout.eval(&format!("{label}/{}_seed{seed}", task.name())),
            ));
        }
        if config.noise_matching.is_some() {
            sweeps.push(cells(
                layout.noise_matching(task, seed),
                task,
                vec![eval_seed],
                NOISE_MATCHING_LABEL,
                layout.eval(&format!(
                    "{NOISE_MATCHING_LABEL}/{}_seed{seed}",
                    task.name()
                )),
            ));
        }
    }
    Ok(sweeps)
}
