//! `disco eval`: rollouts of a trained policy in evaluation cells (task × early-stop rule ×
//! seed), one JSON file per cell with every episode's outcome and the cell's summary.
//!
//! A cell is the unit of resumption: a directory of cells that already holds a cell's file
//! with the same settings skips it, so an interrupted sweep continues where it stopped.
//!
//! With `--guide DYNAMICS_RUN --examples DIR` the policy is steered by DynaGuide towards each
//! cell's task (its goal examples are the targets, [`DynaGuideConfig::preset`] the default
//! scale and α); the cell file then also records the guidance settings under `guidance`
//! ([`GuidanceRecord`]), and a guided and an unguided cell never stand in for each other.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use disco_sim::{EarlyStop, Task};
use serde::{Deserialize, Serialize};

use crate::dynamics::TrainedDynamics;
use crate::guidance::{
    load_goal_examples, DynaGuide, DynaGuideConfig, GoalTargets, GuidanceStats, GuidedActor,
    DEFAULT_MAX_EXAMPLES,
};
use crate::output::{git_revision, write_file_atomic};
use crate::policy::{checkpoint, DiffusionPolicy};
use crate::rollout::{
    run_rollouts, write_recorded, CellSummary, ChunkPolicy, DiffusionActor, EpisodeOutcome,
    RecordedEpisode, RolloutConfig,
};

/// Format tag of a cell file.
pub const CELL_FORMAT: &str = "disco-eval-cell/1";

/// One evaluated cell as written to disk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalCell {
    pub format: String,
    /// What the report calls this policy (a column of its tables).
    pub label: String,
    /// The checkpoint sidecar that was evaluated.
    pub policy: PathBuf,
    /// Training updates behind the checkpoint.
    pub policy_step: u64,
    pub task: String,
    pub early_stop: String,
    pub seed: u64,
    pub horizon: usize,
    pub executed_steps: usize,
    pub summary: CellSummary,
    pub outcomes: Vec<EpisodeOutcome>,
    pub wall_s: f64,
    pub machine: String,
    pub command: String,
    pub git_revision: Option<String>,
    /// How the policy was steered; absent for unguided cells (and cells from before
    /// guidance existed, which therefore read as unguided).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance: Option<GuidanceRecord>,
    /// How strong the guidance term was in this cell (guided cells only; measured, so not
    /// part of the settings a rerun compares).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance_stats: Option<GuidanceStats>,
}

impl EvalCell {
    /// Reads a cell file, failing with its path on bad JSON or an unknown format.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let cell: EvalCell = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an evaluation cell", path.display()))?;
        if cell.format != CELL_FORMAT {
            bail!(
                "{}: format {:?}, expected {CELL_FORMAT:?}",
                path.display(),
                cell.format
            );
        }
        Ok(cell)
    }

    /// Whether this file answers `spec` for the same policy checkpoint and episode count.
    fn matches(&self, spec: &CellSpec, policy: &Path, episodes: u64, horizon: usize) -> bool {
        self.task == spec.task.name()
            && self.early_stop == spec.early_stop.name()
            && self.seed == spec.seed
            && self.policy == policy
            && self.outcomes.len() as u64 == episodes
            && self.horizon == horizon
    }
}

/// How a guided cell was steered ([`EvalCell::guidance`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuidanceRecord {
    /// The steering method (`"dynaguide"`).
    pub method: String,
    /// The dynamics checkpoint sidecar.
    pub dynamics: PathBuf,
    /// Training updates behind it.
    pub dynamics_step: u64,
    /// The goal-example file.
    pub examples: PathBuf,
    /// The behaviour steered towards (the cell's task).
    pub target: String,
    /// Behaviours steered away from.
    #[serde(default)]
    pub negatives: Vec<String>,
    /// Positive and negative targets used.
    pub num_positives: usize,
    pub num_negatives: usize,
    pub scale: f32,
    pub alpha: f32,
    pub repeats: usize,
}

/// Which cell: task, early-stop rule, seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellSpec {
    pub task: Task,
    pub early_stop: EarlyStop,
    pub seed: u64,
}

impl CellSpec {
    /// The cell's file name inside an output directory.
    pub fn file_name(&self) -> String {
        format!(
            "{}__{}__seed{}.json",
            self.task.name(),
            self.early_stop.name(),
            self.seed
        )
    }
}

/// Arguments of `disco eval`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// Policy run directory (its newest checkpoint) or a checkpoint sidecar `step-N.json`.
    #[arg(long)]
    pub policy: PathBuf,
    /// Task(s) to evaluate, comma-separated (e.g. drawer_open,door_left).
    #[arg(long, value_delimiter = ',', required = true)]
    pub task: Vec<Task>,
    /// Rollouts per cell.
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Early-stop rule(s): first-motion (DynaGuide's protocol) or none (full episodes).
    #[arg(long, value_delimiter = ',', default_value = "first-motion")]
    pub early_stop: Vec<EarlyStop>,
    /// Seed(s) of the resets and the policy noise; each seed is its own cell.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seed: Vec<u64>,
    /// Control steps per episode.
    #[arg(long, default_value_t = 400)]
    pub horizon: usize,
    /// Environments stepped side by side (the policy's batch).
    #[arg(long, default_value_t = 50)]
    pub parallel_envs: usize,
    /// Actions executed per chunk (default: the policy's n_action_steps; with --guide 14, the
    /// reference's guided path).
    #[arg(long)]
    pub executed_steps: Option<usize>,
    /// The policy's name in reports (default: the run directory's name).
    #[arg(long)]
    pub label: Option<String>,
    /// A `.json` file for a single cell, or a directory that receives one file per cell;
    /// cells already there with the same settings are skipped.
    #[arg(long)]
    pub out: PathBuf,
    /// Recompute cells whose files already exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Also record every rollout: one dataset per cell under this directory, named as the
    /// cell's file without `.json` (play-data layout plus the chunk each action came from).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// DynaGuide steering (none by default).
    #[command(flatten)]
    pub guide: GuideArgs,
}

/// DynaGuide options of `disco eval`; the default is no guidance.
#[derive(Clone, Debug, clap::Args)]
pub struct GuideArgs {
    /// Steer the policy with DynaGuide through this dynamics run (its newest checkpoint) or
    /// checkpoint sidecar.
    #[arg(long, requires = "examples")]
    pub guide: Option<PathBuf>,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file. Each
    /// cell steers towards its task's examples.
    #[arg(long, requires = "guide")]
    pub examples: Option<PathBuf>,
    /// Guidance scale (default: the reference's per-task preset).
    #[arg(long, requires = "guide")]
    pub scale: Option<f32>,
    /// Distance temperature α (default: the per-task preset).
    #[arg(long, requires = "guide")]
    pub alpha: Option<f32>,
    /// DDIM updates per timestep M (default 4).
    #[arg(long, requires = "guide")]
    pub repeats: Option<usize>,
    /// Behaviours to steer away from, comma-separated (their goal examples become negative
    /// targets).
    #[arg(long, value_delimiter = ',', requires = "guide")]
    pub negatives: Vec<String>,
    /// Goal examples used per behaviour.
    #[arg(long, default_value_t = DEFAULT_MAX_EXAMPLES)]
    pub max_examples: usize,
}

impl Default for GuideArgs {
    /// No guidance; [`DEFAULT_MAX_EXAMPLES`] examples per behaviour once `guide` is set.
    fn default() -> Self {
        Self {
            guide: None,
            examples: None,
            scale: None,
            alpha: None,
            repeats: None,
            negatives: Vec::new(),
            max_examples: DEFAULT_MAX_EXAMPLES,
        }
    }
}

impl GuideArgs {
    /// The settings for `task`: its preset, overridden by the options given.
    pub fn config(&self, task: Task) -> DynaGuideConfig {
        let preset = DynaGuideConfig::preset(task);
        DynaGuideConfig {
            scale: self.scale.unwrap_or(preset.scale),
            alpha: self.alpha.unwrap_or(preset.alpha),
            repeats: self.repeats.unwrap_or(preset.repeats),
        }
    }
}

impl EvalArgs {
    fn cells(&self) -> Vec<CellSpec> {
        let mut cells = Vec::new();
        for &task in &self.task {
            for &early_stop in &self.early_stop {
                for &seed in &self.seed {
                    cells.push(CellSpec {
                        task,
                        early_stop,
                        seed,
                    });
                }
            }
        }
        cells
    }

    /// Where each cell goes: `--out` itself for one cell named `.json`, else inside `--out`.
    fn cell_paths(&self, cells: &[CellSpec]) -> Result<Vec<PathBuf>> {
        if self.out.extension().is_some_and(|e| e == "json") {
            if cells.len() != 1 {
                bail!(
                    "--out {} is one file but {} cells were asked for: give a directory",
                    self.out.display(),
                    cells.len()
                );
            }
            crate::output::check_writable_file(&self.out)?;
            return Ok(vec![self.out.clone()]);
        }
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("cannot create {}", self.out.display()))?;
        Ok(cells.iter().map(|c| self.out.join(c.file_name())).collect())
    }
}

/// The label of a policy path: its run directory's name.
fn default_label(sidecar: &Path) -> String {
    // .../RUN/checkpoints/step-N.json
    sidecar
        .parent()
        .and_then(Path::parent)
        .and_then(Path::file_name)
        .map_or_else(
            || "policy".to_string(),
            |n| n.to_string_lossy().into_owned(),
        )
}

/// The actor of a sweep.
enum Actor {
    Plain(Box<DiffusionActor>),
    Guided(Box<GuidedActor>),
}

impl Actor {
    fn policy(&self) -> &DiffusionPolicy {
        match self {
            Actor::Plain(a) => &a.policy,
            Actor::Guided(a) => &a.policy,
        }
    }

    fn executed_steps_mut(&mut self) -> &mut usize {
        match self {
            Actor::Plain(a) => &mut a.executed_steps,
            Actor::Guided(a) => &mut a.executed_steps,
        }
    }

    fn chunk_policy(&mut self) -> &mut dyn ChunkPolicy {
        match self {
            Actor::Plain(a) => a.as_mut(),
            Actor::Guided(a) => a.as_mut(),
        }
    }
}

/// One task's guidance in a sweep.
#[derive(Clone)]
struct PlannedTask {
    task: Task,
    targets: GoalTargets,
    config: DynaGuideConfig,
    record: GuidanceRecord,
}

/// A guided sweep's targets and settings per task, all computed before the first rollout so
/// a missing label fails early.
fn guidance_plan(
    guide: &GuideArgs,
    tasks: &[Task],
    dynamics: &TrainedDynamics,
) -> Result<Vec<PlannedTask>> {
    let examples_path = guide
        .examples
        .as_ref()
        .context("--guide needs --examples")?;
    let (examples, dataset, file) = load_goal_examples(examples_path)?;
    let mut plan: Vec<PlannedTask> = Vec::new();
    for &task in tasks {
        if plan.iter().any(|p| p.task == task) {
            continue;
        }
        let targets = GoalTargets::from_examples(
            dynamics,
            &dataset,
            &examples,
            task.name(),
            &guide.negatives,
            guide.max_examples,
        )
        .with_context(|| format!("goal targets for {}", task.name()))?;
        let config = guide.config(task);
        config.validate().map_err(anyhow::Error::msg)?;
        let record = GuidanceRecord {
            method: "dynaguide".into(),
            dynamics: dynamics.checkpoint().to_path_buf(),
            dynamics_step: dynamics.step(),
            examples: file.clone(),
            target: task.name().to_string(),
            negatives: guide.negatives.clone(),
            num_positives: targets.num_positives(),
            num_negatives: targets.num_negatives(),
            scale: config.scale,
            alpha: config.alpha,
            repeats: config.repeats,
        };
        plan.push(PlannedTask {
            task,
            targets,
            config,
            record,
        });
    }
    Ok(plan)
}

/// Runs `disco eval`, guided when `--guide` is given. Everything is checked (checkpoints,
/// shapes, goal examples, output paths) before the first rollout.
pub fn run_eval(args: &EvalArgs) -> Result<()> {
    if args.episodes == 0 || args.parallel_envs == 0 || args.horizon == 0 {
        bail!("--episodes, --parallel-envs and --horizon must be at least 1");
    }
    let sidecar = checkpoint::resolve(&args.policy)?;
    let policy = DiffusionPolicy::load(&sidecar)?;
    let (mut actor, plan) = match &args.guide.guide {
        None => {
            let actor =
                DiffusionActor::new(policy).with_context(|| format!("{}", sidecar.display()))?;
            (Actor::Plain(Box::new(actor)), None)
        }
        Some(run) => {
            let dynamics = TrainedDynamics::load(run)?;
            let plan = guidance_plan(&args.guide, &args.task, &dynamics)?;
            let first = plan[0].clone();
            let guide = DynaGuide::new(
                dynamics,
                &policy.normalizers().action,
                first.targets,
                first.config,
            )?;
            let actor = GuidedActor::new(policy, guide)
                .with_context(|| format!("{}", sidecar.display()))?;
            (Actor::Guided(Box::new(actor)), Some(plan))
        }
    };
    if let Some(n) = args.executed_steps {
        let c = actor.policy().config();
        if n == 0 || c.now_slot() + n > c.horizon {
            bail!(
                "--executed-steps {n}: the chunk has {} steps from the now slot {}",
                c.horizon - c.now_slot(),
                c.now_slot()
            );
        }
        *actor.executed_steps_mut() = n;
    }
    let label = args.label.clone().unwrap_or_else(|| match plan {
        None => default_label(&sidecar),
        Some(_) => format!("{}+dynaguide", default_label(&sidecar)),
    });
    let cells = args.cells();
    let paths = args.cell_paths(&cells)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    for (spec, path) in cells.iter().zip(&paths) {
        let guidance = match (&plan, &mut actor) {
            (Some(plan), Actor::Guided(a)) => {
                let p = plan
                    .iter()
                    .find(|p| p.task == spec.task)
                    .expect("a plan entry per task")
                    .clone();
                a.guide.retarget(p.targets, p.config)?;
                Some(p.record)
            }
            _ => None,
        };
        if path.exists() && !args.overwrite {
            let existing = EvalCell::read(path)?;
            if existing.matches(spec, &sidecar, args.episodes, args.horizon)
                && existing.guidance == guidance
            {
                println!(
                    "{}: done already (strict {:.3})",
                    path.display(),
                    existing.summary.strict_success
                );
                continue;
            }
            bail!(
                "{} holds a cell with other settings (policy, episodes, horizon or guidance): pass --overwrite or another --out",
                path.display()
            );
        }
        let mut cfg = RolloutConfig::new(spec.task, args.episodes, spec.seed);
        cfg.horizon = args.horizon;
        cfg.early_stop = spec.early_stop;
        cfg.parallel_envs = args.parallel_envs;
        cfg.record = args.record.is_some();
        let t0 = Instant::now();
        let (outcomes, recorded) = evaluate(actor.chunk_policy(), &cfg)?;
        let guidance_stats = match &mut actor {
            Actor::Guided(a) => Some(a.guide.take_stats()),
            Actor::Plain(_) => None,
        };
        if let Some(root) = &args.record {
            let name = spec.file_name();
            let dir = root.join(name.trim_end_matches(".json"));
            write_recorded(&dir, spec.task, &recorded, &outcomes, args.overwrite)?;
        }
        let cell = EvalCell {
            format: CELL_FORMAT.to_string(),
            label: label.clone(),
            policy: sidecar.clone(),
            policy_step: actor.policy().step(),
            task: spec.task.name().to_string(),
            early_stop: spec.early_stop.name().to_string(),
            seed: spec.seed,
            horizon: args.horizon,
            executed_steps: actor.chunk_policy().executed_steps(),
            summary: CellSummary::from_outcomes(&outcomes),
            outcomes,
            wall_s: t0.elapsed().as_secs_f64(),
            machine: crate::bench::machine(),
            command: command.clone(),
            git_revision: git_revision(),
            guidance,
            guidance_stats,
        };
        write_file_atomic(path, &serde_json::to_vec_pretty(&cell)?)?;
        let s = &cell.summary;
        let strength = cell
            .guidance_stats
            .map(|g| format!(", guidance RMS {:.4}", g.gradient_rms))
            .unwrap_or_default();
        println!(
            "{}: {} {} seed {}: strict {:.3}, target-first {:.3} ({} episodes, {:.0} s{strength})",
            path.display(),
            cell.task,
            cell.early_stop,
            cell.seed,
            s.strict_success,
            s.target_first_motion,
            s.episodes,
            cell.wall_s
        );
    }
    Ok(())
}

/// The episodes of one cell (and their recordings, with `cfg.record`), with a progress bar
/// showing strict and target-first success so far.
pub fn evaluate(
    policy: &mut dyn ChunkPolicy,
    cfg: &RolloutConfig,
) -> Result<(Vec<EpisodeOutcome>, Vec<RecordedEpisode>)> {
    let pb = crate::progress::bar(cfg.episodes, "episodes");
    pb.set_message(format!("{} {}", cfg.task.name(), cfg.early_stop.name()));
    let (mut done, mut strict, mut first) = (0u64, 0u64, 0u64);
    let result = run_rollouts(policy, cfg, |o| {
        done += 1;
        strict += o.success as u64;
        first += o.target_first as u64;
        pb.set_position(done);
        pb.set_message(format!(
            "{} {}: strict {strict}/{done}, target-first {first}/{done}",
            cfg.task.name(),
            cfg.early_stop.name()
        ));
    })?;
    pb.finish_and_clear();
    Ok(result)
}
