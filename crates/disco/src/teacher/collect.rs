//! `disco collect`: DynaGuide as a teacher. Full-episode guided rollouts of one task (no early
//! stop by default: what happens after first contact is what the student must learn), the
//! completion-quality ones kept ([`Selection`]) and written as a dataset the student trains on
//! as it is, with a summary of what was collected and kept. An image base policy's teacher
//! dataset also stores the frames of its cameras (rendered as play data's are), so the
//! student, of the base's modality, trains on it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::ComputeDevice;
use disco_sim::{EarlyStop, Task};
use serde::{Deserialize, Serialize};

use super::select::{cut, select, Kept, Selection};
use crate::eval::{run_cell, same_guidance, ChunkChoice, EvalCell, GuidanceRecord, SweepActor};
use crate::guidance::{SpecError, Steering};
use crate::output::{recorded_path, resolved_path, write_file_atomic};
use crate::progress_model::ProgressModel;
use crate::rollout::{write_recorded, RolloutSpec};

/// The teacher summary inside a teacher dataset; written last, so its presence marks a
/// finished collection.
pub const TEACHER_FILE: &str = "meta/disco_teacher.json";
/// Format tag of [`TEACHER_FILE`].
pub const TEACHER_FORMAT: &str = "disco-teacher/1";

/// What `disco collect` gathers: full-episode rollouts of one task by the base policy,
/// steered (DynaGuide, the teacher) or not (success-filtered self-imitation, a control), and
/// which of them are kept.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollectSpec {
    /// Base policy run directory (its newest checkpoint) or checkpoint sidecar.
    pub policy: PathBuf,
    /// The task the teacher is steered towards and judged on.
    pub task: Task,
    /// Teacher dataset directory (written as a whole, or not at all).
    pub out: PathBuf,
    /// Seed of the resets and the policy noise.
    pub seed: u64,
    pub rollouts: RolloutSpec,
    /// None: full episodes (DiSCo's teacher); first-motion: the prefix-only teacher that stops
    /// at the first interaction (the research's failed variant).
    pub early_stop: EarlyStop,
    pub selection: Selection,
    /// Keep at most this many (the best, for [`Selection::Progress`]).
    pub top_k: Option<usize>,
    /// Control steps kept after success (after the best frame, for progress selection).
    pub after_success: usize,
    /// Replace a teacher dataset at `out` that was collected with other settings.
    pub overwrite: bool,
    pub steering: Steering,
    /// Completion-aware chunk choice: candidates per decision, ranked by a progress model
    /// (none: each call's one chunk runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ranking: Option<ChunkRanking>,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    #[serde(default)]
    pub device: ComputeDevice,
}

impl CollectSpec {
    /// `disco collect`'s defaults: seed 0, 100 full episodes of 400 steps, 50 side by side,
    /// strict selection with 8 steps after success, unguided.
    pub fn new(policy: impl Into<PathBuf>, task: Task, out: impl Into<PathBuf>) -> Self {
        Self {
            policy: policy.into(),
            task,
            out: out.into(),
            seed: 0,
            rollouts: RolloutSpec::TEACHER,
            early_stop: EarlyStop::None,
            selection: Selection::Strict,
            top_k: None,
            after_success: 8,
            overwrite: false,
            steering: Steering::None,
            ranking: None,
            device: ComputeDevice::Cpu,
        }
    }

    /// Checks what can be checked without files: the rollouts, and a `top_k` that keeps some.
    pub fn check(&self) -> Result<(), SpecError> {
        self.rollouts.check()?;
        if self.top_k == Some(0) {
            return Err(SpecError::new("top_k", 0, "keeps nothing: give at least 1"));
        }
        if self.ranking.as_ref().is_some_and(|r| r.candidates == 0) {
            return Err(SpecError::new(
                "candidates",
                0,
                "draws no chunk: give at least 1",
            ));
        }
        Ok(())
    }
}

/// DynaGuide (or the unguided policy) draws `candidates` chunks per decision and the one the
/// progress model at `progress_model` ranks best for the task runs
/// ([`RankedPolicy`](crate::progress_model::RankedPolicy)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChunkRanking {
    /// A `disco train progress` run directory (its newest checkpoint) or checkpoint sidecar;
    /// in [`TeacherSettings`], the sidecar.
    pub progress_model: PathBuf,
    pub candidates: usize,
}

/// What a collection was asked to do; a rerun with equal settings is skipped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TeacherSettings {
    pub policy: PathBuf,
    /// The base checkpoint's weights digest ([`EvalCell::policy_digest`]); absent in
    /// teachers from before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_digest: Option<String>,
    pub task: String,
    pub episodes: u64,
    pub seed: u64,
    pub horizon: usize,
    pub early_stop: String,
    pub executed_steps: usize,
    pub selection: Selection,
    pub top_k: Option<usize>,
    pub after_success: usize,
    pub guidance: Option<GuidanceRecord>,
    /// Absent in teachers that executed every call's one chunk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ranking: Option<ChunkRanking>,
}

impl TeacherSettings {
    /// Whether `other` is the same collection: its base policy compared by weights digest
    /// when both record one, else as a file ([`resolved_path`]) not as the path it was
    /// reached by; its guidance as [`same_guidance`] compares it.
    pub fn same_as(&self, other: &Self) -> bool {
        let by_digest = self.policy_digest.is_some() && other.policy_digest.is_some();
        let resolved = |s: &Self| Self {
            policy: if by_digest {
                PathBuf::new()
            } else {
                resolved_path(&s.policy)
            },
            policy_digest: s.policy_digest.clone().filter(|_| by_digest),
            guidance: None,
            ranking: s.ranking.as_ref().map(|r| ChunkRanking {
                progress_model: resolved_path(&r.progress_model),
                ..r.clone()
            }),
            ..s.clone()
        };
        resolved(self) == resolved(other) && same_guidance(&self.guidance, &other.guidance)
    }
}

/// [`TEACHER_FILE`]: the settings, what was kept, and the rollouts as an evaluation cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TeacherSummary {
    pub format: String,
    pub settings: TeacherSettings,
    pub collected: usize,
    pub kept: usize,
    pub kept_frames: usize,
    /// Strict success of the teacher's rollouts.
    pub success_rate: f64,
    pub target_first_motion: f64,
    pub episodes: Vec<Kept>,
    pub rollouts: EvalCell,
}

impl TeacherSummary {
    /// The summary of the teacher dataset at `dir`, if it has one; an unreadable one is an
    /// error naming the file.
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(TEACHER_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut summary: TeacherSummary = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a teacher summary", path.display()))?;
        if summary.format != TEACHER_FORMAT {
            bail!(
                "{}: format {:?}, expected {TEACHER_FORMAT:?}",
                path.display(),
                summary.format
            );
        }
        // What the summary names, as seen from here (`EvalCell::locate`).
        let settings = &mut summary.settings;
        settings.policy = recorded_path(&settings.policy, dir);
        if let Some(g) = &mut settings.guidance {
            g.locate(dir);
        }
        if let Some(r) = &mut settings.ranking {
            r.progress_model = recorded_path(&r.progress_model, dir);
        }
        summary.rollouts.locate(dir);
        Ok(Some(summary))
    }
}

/// Runs `disco collect` and returns the summary (also at `--out`/[`TEACHER_FILE`]). A teacher
/// dataset already at `--out` with the same settings is kept as it is.
pub fn run_collect(args: &CollectSpec) -> Result<TeacherSummary> {
    args.check().map_err(|e| e.as_flag())?;
    let tasks = [args.task];
    let mut actor = SweepActor::load(
        &args.policy,
        &args.steering,
        &tasks,
        args.rollouts.executed_steps,
        &args.device.device()?,
    )?;
    // Checked against the steering as planned, so a finished teacher costs no calibration.
    let mut settings = TeacherSettings {
        policy: actor.sidecar().to_path_buf(),
        policy_digest: actor.key().digest.clone(),
        task: args.task.name().to_string(),
        episodes: args.rollouts.episodes,
        seed: args.seed,
        horizon: args.rollouts.horizon,
        early_stop: args.early_stop.name().to_string(),
        executed_steps: actor.chunk_policy().io().executed_steps,
        selection: args.selection,
        top_k: args.top_k,
        after_success: args.after_success,
        guidance: actor.planned(args.task)?,
        ranking: None,
    };
    let progress = match &args.ranking {
        None => None,
        Some(r) => {
            let model = ProgressModel::load(&r.progress_model, &args.device.device()?)?;
            settings.ranking = Some(ChunkRanking {
                progress_model: model.sidecar().to_path_buf(),
                candidates: r.candidates,
            });
            Some((model, r.candidates))
        }
    };
    let existing = TeacherSummary::read(&args.out)?;
    match &existing {
        Some(s) if s.settings.same_as(&settings) && !args.overwrite => {
            crate::say!(
                "{}: collected already ({} of {} rollouts kept)",
                args.out.display(),
                s.kept,
                s.collected
            );
            return Ok(s.clone());
        }
        Some(_) | None if args.out.exists() && !args.overwrite => bail!(
            "{} already exists{}: pass --overwrite or another --out",
            args.out.display(),
            if existing.is_some() {
                " with a teacher collected under other settings"
            } else {
                " and is not a finished teacher dataset"
            }
        ),
        _ => {}
    }

    // The dataset's directory must take files before any rollout is spent on it.
    let parent = match args.out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    crate::output::check_writable_dir(parent)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let guidance = actor.retarget(args.task)?;
    settings.guidance = guidance.clone();
    let mut cfg = args.rollouts.cell(args.task, args.seed, args.early_stop);
    cfg.steps_after_success = args.after_success;
    cfg.record = true;
    let label = format!("{}-teacher", actor.default_label());
    let choice = progress.as_ref().map(|(model, candidates)| ChunkChoice {
        model,
        candidates: *candidates,
    });
    let (cell, recorded) = run_cell(&mut actor, &cfg, &label, guidance, choice)?;
    let kept = select(
        args.task,
        args.selection,
        args.top_k,
        args.after_success,
        &recorded,
        &cell.outcomes,
    );
    if kept.is_empty() {
        bail!(
            "{}: the teacher kept none of its {} rollouts (--select {}; strict success {:.3}, target-first {:.3}); nothing to distill, nothing written. More --episodes, another --select or a stronger teacher may help",
            args.task.name(),
            cell.outcomes.len(),
            args.selection.name(),
            cell.summary.strict_success,
            cell.summary.target_first_motion
        );
    }
    let episodes = cut(&recorded, &kept);
    // An image base policy's teacher data carries the frames of the cameras it observes, at
    // its sizes, so a student of the same modality trains on it.
    let cameras = actor.chunk_policy().io().cameras;
    write_recorded(&args.out, &cfg, &cameras, &episodes, &cell.outcomes, true)?;
    let summary = TeacherSummary {
        format: TEACHER_FORMAT.to_string(),
        settings,
        collected: cell.outcomes.len(),
        kept: kept.len(),
        kept_frames: kept.iter().map(|k| k.frames).sum(),
        success_rate: cell.summary.strict_success,
        target_first_motion: cell.summary.target_first_motion,
        episodes: kept,
        rollouts: cell,
    };
    write_file_atomic(
        &args.out.join(TEACHER_FILE),
        &serde_json::to_vec_pretty(&summary)?,
    )?;
    crate::say!(
        "{}: teacher {}; kept {} of {} rollouts ({} frames)",
        args.out.display(),
        summary.rollouts.describe(),
        summary.kept,
        summary.collected,
        summary.kept_frames
    );
    Ok(summary)
}
