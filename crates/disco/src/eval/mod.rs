//! `disco eval`: rollouts of a trained policy in evaluation cells (task × early-stop rule ×
//! seed), one JSON file per cell with every episode's outcome and the cell's summary.
//!
//! A cell is the unit of resumption: a directory of cells that already holds a cell's file
//! with the same settings skips it, so an interrupted sweep continues where it stopped.
//!
//! With `--guide DYNAMICS_RUN --examples DIR` the policy is steered by DynaGuide towards each
//! cell's task (its goal examples are the targets, [`DynaGuideConfig::preset`](crate::guidance::DynaGuideConfig::preset) the default
//! scale and α); the cell file then also records the guidance settings under `guidance`
//! ([`GuidanceRecord`]), and a guided and an unguided cell never stand in for each other.

mod cell;
mod shown;
mod steering;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use disco_nn::{ComputeDevice, WeightPrecision};
use disco_sim::{EarlyStop, Task};
use serde::{Deserialize, Serialize};

pub use cell::{same_guidance, CellSpec, EvalCell, GuidanceRecord, PolicyKey, CELL_FORMAT};
pub use shown::{shuffled_goals, Shown, ShownOutcome, ShownRecord, ShownSuccess};
pub use steering::{planned_guidance, run_name, SweepActor};

use crate::env::{Environment, Playtable};
use crate::guidance::{SpecError, Steering};
use crate::output::{git_revision, write_file_atomic};
use crate::progress_model::{ProgressModel, RankedPolicy};
use crate::rollout::{
    run_rollouts, write_recorded, CellSummary, EpisodeOutcome, Policy, RecordedEpisode,
    RolloutConfig, RolloutSpec, TimedPolicy,
};
use crate::shard::Shard;

/// What `disco eval` rolls out: a sweep of cells, every task × early-stop rule × seed, each
/// [`RolloutSpec::episodes`] rollouts of one checkpoint, steered or not.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSpec {
    /// Policy run directory (its newest checkpoint) or a checkpoint sidecar `step-N.json`.
    pub policy: PathBuf,
    pub tasks: Vec<Task>,
    /// DynaGuide's first-motion protocol, full episodes, or both (each its own cell).
    pub early_stops: Vec<EarlyStop>,
    /// Seeds of the resets and the policy noise; each seed is its own cell.
    pub seeds: Vec<u64>,
    pub rollouts: RolloutSpec,
    /// The policy's name in reports (default: the run directory's name).
    pub label: Option<String>,
    /// A `.json` file for a single cell, or a directory that receives one file per cell;
    /// cells already there with the same settings are skipped.
    pub out: PathBuf,
    /// Recompute cells whose files already exist.
    pub overwrite: bool,
    /// Also record every rollout: one dataset per cell under this directory, named as the
    /// cell's file without `.json` (play-data layout plus the chunk each action came from, and
    /// an image policy's camera frames).
    pub record: Option<PathBuf>,
    pub steering: Steering,
    /// An image-modality guide's DINOv2 weights, instead of the file its checkpoint records
    /// (they must be the same weights).
    pub dinov2: Option<PathBuf>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    #[serde(default)]
    pub device: ComputeDevice,
    /// What a task-conditioned policy is told in each task's cells ([`Shown`]): one entry
    /// per task, or one for all; empty (the default) is every cell's own task.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shown: Vec<Shown>,
    /// Classifier-free guidance on a task-conditioned policy's condition, this weight
    /// ([`DiffusionPolicy::set_goal_guidance`](crate::policy::DiffusionPolicy::set_goal_guidance));
    /// None: the conditioned prediction alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_guidance: Option<f32>,
    /// How the policy stores its convolution kernels while it samples
    /// ([`DiffusionPolicy::set_weight_precision`](crate::policy::DiffusionPolicy::set_weight_precision)).
    #[serde(default)]
    pub weights: WeightPrecision,
}

impl EvalSpec {
    /// `disco eval`'s defaults: the first-motion protocol, seed 0, 50 rollouts of 400 steps,
    /// 50 side by side, unguided, nothing recorded.
    pub fn new(policy: impl Into<PathBuf>, tasks: Vec<Task>, out: impl Into<PathBuf>) -> Self {
        Self {
            policy: policy.into(),
            tasks,
            early_stops: vec![EarlyStop::FirstMotion],
            seeds: vec![0],
            rollouts: RolloutSpec::EVAL,
            label: None,
            out: out.into(),
            overwrite: false,
            record: None,
            steering: Steering::None,
            dinov2: None,
            device: ComputeDevice::Cpu,
            shown: Vec::new(),
            goal_guidance: None,
            weights: WeightPrecision::F32,
        }
    }

    /// Checks what can be checked without files: some task, rule and seed, and the rollouts.
    pub fn check(&self) -> Result<(), SpecError> {
        for (field, n) in [
            ("tasks", self.tasks.len()),
            ("early_stops", self.early_stops.len()),
            ("seeds", self.seeds.len()),
        ] {
            if n == 0 {
                return Err(SpecError::new(field, "[]", "must name at least one"));
            }
        }
        if !matches!(self.shown.len(), 0 | 1) && self.shown.len() != self.tasks.len() {
            let listed = self.shown.iter().map(Shown::name).collect::<Vec<_>>();
            return Err(SpecError::new(
                "shown",
                listed.join(","),
                "must give one entry per task or one for all",
            ));
        }
        for (i, &task) in self.tasks.iter().enumerate() {
            if self.shown_for(i) == Shown::Task(task) {
                return Err(SpecError::new(
                    "shown",
                    task.name(),
                    "is that cell's own task: say `own`",
                ));
            }
        }
        self.rollouts.check().map(|_| ())
    }

    /// What the cells of the `i`-th task show the policy.
    fn shown_for(&self, i: usize) -> Shown {
        match self.shown.as_slice() {
            [] => Shown::Own,
            [all] => *all,
            each => each[i],
        }
    }

    fn cells(&self) -> Vec<CellSpec> {
        let mut cells = Vec::new();
        for (i, &task) in self.tasks.iter().enumerate() {
            for &early_stop in &self.early_stops {
                for &seed in &self.seeds {
                    cells.push(CellSpec {
                        task,
                        early_stop,
                        seed,
                        shown: self.shown_for(i),
                    });
                }
            }
        }
        cells
    }

    /// Whether `--out` names one cell's file rather than a directory of cells.
    fn out_is_file(&self) -> bool {
        self.out.extension().is_some_and(|e| e == "json")
    }

    /// Where each cell goes: `--out` itself for one cell named `.json`, else inside `--out`.
    fn cell_paths(&self, cells: &[CellSpec]) -> Result<Vec<PathBuf>> {
        if !self.out_is_file() {
            return Ok(cells.iter().map(|c| self.out.join(c.file_name())).collect());
        }
        if cells.len() != 1 {
            bail!(
                "--out {} is one file but {} cells were asked for: give a directory",
                self.out.display(),
                cells.len()
            );
        }
        Ok(vec![self.out.clone()])
    }

    /// Makes sure the cells at `paths` can be written before any is rolled out: `--out` is
    /// created when it is a directory, and the cells' directory must take a file.
    fn prepare_out(&self, paths: &[PathBuf]) -> Result<()> {
        if !self.out_is_file() {
            std::fs::create_dir_all(&self.out)
                .with_context(|| format!("cannot create {}", self.out.display()))?;
        }
        match paths.first() {
            Some(first) => crate::output::check_writable_file(first),
            None => Ok(()),
        }
    }

    /// The cell at `path` when it answers `spec` already, for the checkpoint `policy`
    /// steered as `planned`, with these episodes and horizon; None when there is none (or
    /// with `--overwrite`); an error when it holds other settings.
    fn finished(
        &self,
        spec: &CellSpec,
        path: &Path,
        policy: &PolicyKey,
        planned: &Option<GuidanceRecord>,
    ) -> Result<Option<EvalCell>> {
        if self.overwrite || !path.exists() {
            return Ok(None);
        }
        let existing = EvalCell::read(path)?;
        let dir = path.parent().unwrap_or(Path::new(""));
        if existing.matches(
            spec,
            dir,
            policy,
            self.rollouts.episodes,
            self.rollouts.horizon,
        ) && existing.goal_guidance == self.goal_guidance
            && existing.weights == self.weights
            && same_guidance(&existing.guidance, planned)
        {
            return Ok(Some(existing));
        }
        bail!(
            "{} holds a cell with other settings (policy weights or their precision, episodes, horizon, guidance or goal guidance): pass --overwrite or another --out",
            path.display()
        )
    }
}

/// Whether every cell of `args` is on disk already for the checkpoint `sidecar`, which need
/// not exist: checked without loading the policy or calibrating (a guided sweep loads its
/// dynamics model and goal examples only), so a caller that would have to retrain a lost
/// checkpoint before evaluating it (`disco continual` on a fresh machine, its cells kept)
/// can skip both. An error when a cell holds other settings, as [`run_eval`] would give.
pub fn cells_done(args: &EvalSpec, sidecar: &Path) -> Result<bool> {
    let cells = args.cells();
    let planned = planned_guidance(&args.steering, &args.tasks, &args.device.device()?)?;
    let policy = PolicyKey::of(sidecar)?;
    for (spec, path) in cells.iter().zip(args.cell_paths(&cells)?) {
        let guidance = planned.as_ref().map(|p| {
            let i = args.tasks.iter().position(|&t| t == spec.task);
            p[i.expect("a cell's task is one of the sweep's")].clone()
        });
        if args.finished(spec, &path, &policy, &guidance)?.is_none() {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Runs `disco eval`, guided when its steering is DynaGuide. Everything is checked
/// (checkpoints, shapes, goal examples, output paths) before the first rollout. Returns every
/// cell of the sweep, those done already and those rolled out now, in sweep order.
pub fn run_eval(args: &EvalSpec) -> Result<Vec<EvalCell>> {
    run_eval_shard(args, None)
}

/// [`run_eval`], only the cells `shard` takes (`disco eval --shard i/n`): cell `k` of the
/// sweep (task-major, then early-stop rule, then seed) is shard `k mod n`'s. Each cell is its
/// own file, so shards run side by side into one `--out`, and `disco report` over it merges
/// them.
pub fn run_eval_shard(args: &EvalSpec, shard: Option<Shard>) -> Result<Vec<EvalCell>> {
    args.check().map_err(|e| e.as_flag())?;
    let cells = args.cells();
    if let Some(s) = shard {
        s.check_groups(
            cells.len(),
            format_args!("for {} cells (a shard is one cell)", cells.len()),
        )?;
    }
    let mut actor = SweepActor::load_with(
        &args.policy,
        &args.steering,
        &args.tasks,
        args.rollouts.executed_steps,
        args.dinov2.as_deref(),
        &args.device.device()?,
    )?;
    if let Some(w) = args.goal_guidance {
        actor.set_goal_guidance(w)?;
    }
    actor.set_weight_precision(args.weights)?;
    let label = args.label.clone().unwrap_or_else(|| actor.default_label());
    let paths = args.cell_paths(&cells)?;
    args.prepare_out(&paths)?;
    let mine = cells
        .iter()
        .zip(&paths)
        .enumerate()
        .filter(|(k, _)| crate::shard::owns(shard, *k));
    let mut swept = Vec::new();
    for (_, (spec, path)) in mine {
        let planned = actor.planned(spec.task)?;
        if let Some(done) = args.finished(spec, path, actor.key(), &planned)? {
            crate::say!(
                "{}: done already (strict {:.3})",
                path.display(),
                done.summary.strict_success
            );
            swept.push(done);
            continue;
        }
        let guidance = actor.retarget(spec.task)?;
        actor.show(spec.shown)?;
        let mut cfg = args.rollouts.cell(spec.task, spec.seed, spec.early_stop);
        cfg.record = args.record.is_some() || matches!(spec.shown, Shown::Task(_));
        let label = spec.shown.label(&label);
        let (mut cell, recorded) = run_cell(&mut actor, &cfg, &label, guidance, None)?;
        cell.goal_guidance = args.goal_guidance;
        cell.weights = args.weights;
        if spec.shown != Shown::Own {
            let success = match spec.shown {
                Shown::Task(task) => Some(ShownSuccess::judge(&cfg, task, &recorded)?),
                _ => None,
            };
            cell.shown = Some(ShownRecord {
                condition: spec.shown,
                success,
            });
        }
        if let Some(root) = &args.record {
            let name = spec.file_name();
            let dir = root.join(name.trim_end_matches(".json"));
            let cameras = actor.chunk_policy().io().cameras;
            write_recorded(
                &dir,
                &cfg,
                &cameras,
                &recorded,
                &cell.outcomes,
                args.overwrite,
            )?;
        }
        write_file_atomic(path, &serde_json::to_vec_pretty(&cell)?)?;
        crate::say!("{}: {}", path.display(), cell.describe());
        swept.push(cell);
    }
    Ok(swept)
}

/// Completion-aware chunk choice for a cell: `candidates` chunks per decision from the actor,
/// the one `model` ranks best for the cell's task executed ([`RankedPolicy`]).
pub struct ChunkChoice<'a> {
    pub model: &'a ProgressModel,
    pub candidates: usize,
}

/// Rolls out the cell `cfg` with `actor` (already pointed at `cfg.task`, steered as
/// `guidance` records, its chunks chosen as `choice` says) and returns it as a cell labelled
/// `label`, with the recordings when `cfg.record`.
pub fn run_cell(
    actor: &mut SweepActor,
    cfg: &RolloutConfig,
    label: &str,
    guidance: Option<GuidanceRecord>,
    choice: Option<ChunkChoice<'_>>,
) -> Result<(EvalCell, Vec<RecordedEpisode>)> {
    let t0 = Instant::now();
    let (outcomes, recorded, policy_timing, chunk_ranking) = match choice {
        None => {
            let mut timed = TimedPolicy::new(actor.chunk_policy());
            let (outcomes, recorded) = evaluate(&mut timed, cfg)?;
            (outcomes, recorded, timed.timing(), None)
        }
        Some(c) => {
            let mut ranked = RankedPolicy::new(
                actor.chunk_policy(),
                c.model,
                cfg.task,
                c.candidates,
                &Playtable::SPEC,
            )?;
            let mut timed = TimedPolicy::new(&mut ranked);
            let (outcomes, recorded) = evaluate(&mut timed, cfg)?;
            let timing = timed.timing();
            (outcomes, recorded, timing, Some(ranked.stats()))
        }
    };
    let cell = EvalCell {
        format: CELL_FORMAT.to_string(),
        label: label.to_string(),
        policy: actor.sidecar().to_path_buf(),
        policy_step: actor.policy().step(),
        policy_digest: actor.key().digest.clone(),
        task: cfg.task.name().to_string(),
        early_stop: cfg.early_stop.name().to_string(),
        seed: cfg.seed,
        horizon: cfg.horizon,
        executed_steps: actor.chunk_policy().io().executed_steps,
        summary: CellSummary::from_outcomes(&outcomes),
        outcomes,
        wall_s: t0.elapsed().as_secs_f64(),
        machine: crate::output::machine(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        git_revision: git_revision(),
        guidance,
        guidance_stats: actor.take_stats(),
        policy_timing: Some(policy_timing),
        chunk_ranking,
        shown: None,
        goal_guidance: None,
        weights: WeightPrecision::F32,
    };
    Ok((cell, recorded))
}
/// The episodes of one cell (and their recordings, with `cfg.record`), with a progress bar
/// showing strict and target-first success so far.
pub fn evaluate(
    policy: &mut dyn Policy,
    cfg: &RolloutConfig,
) -> Result<(Vec<EpisodeOutcome>, Vec<RecordedEpisode>)> {
    let pb = crate::progress::Progress::new(cfg.episodes, "episodes");
    pb.set_message(&format!("{} {}", cfg.task.name(), cfg.early_stop.name()));
    let (mut done, mut strict, mut first) = (0u64, 0u64, 0u64);
    let result = run_rollouts(policy, cfg, |o| {
        done += 1;
        strict += o.success as u64;
        first += o.target_first as u64;
        pb.set_position(done);
        pb.set_message(&format!(
            "{} {}: strict {strict}/{done}, target-first {first}/{done}",
            cfg.task.name(),
            cfg.early_stop.name()
        ));
    })?;
    drop(pb);
    Ok(result)
}
