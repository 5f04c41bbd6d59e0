//! The evaluation cell file: one (policy, task, early-stop rule, seed) with every episode's
//! outcome, the summary, how the policy was steered and where it ran.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::WeightPrecision;
use disco_sim::{EarlyStop, Task};
use serde::{Deserialize, Serialize};

use super::shown::{Shown, ShownRecord};
use crate::guidance::GuidanceStats;
use crate::output::{names_path, recorded_path, resolved_path};
use crate::progress_model::RankingStats;
use crate::rollout::{CellSummary, EpisodeOutcome, PolicyTiming};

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
    /// SHA-256 of the weights the policy sampled with
    /// ([`weights_digest`](crate::policy::checkpoint::weights_digest)): what a rerun matches
    /// the cell to when its checkpoint is on disk. Absent in cells from before it was recorded,
    /// which are matched by path and step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_digest: Option<String>,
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
    /// Time inside the policy (the deployment cost per chunk, guided or not); absent in cells
    /// from before it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_timing: Option<PolicyTiming>,
    /// How the executed chunks were chosen among candidates by a progress model (absent
    /// when each call's one chunk was executed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_ranking: Option<RankingStats>,
    /// What a task-conditioned policy was told when it was not the cell's task, and how
    /// often it did that instead (absent in every ordinary cell).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shown: Option<ShownRecord>,
    /// The classifier-free goal guidance weight the policy sampled with (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_guidance: Option<f32>,
    /// How the policy stored its convolution kernels (absent: f32, as trained).
    #[serde(default, skip_serializing_if = "is_f32")]
    pub weights: WeightPrecision,
}

fn is_f32(weights: &WeightPrecision) -> bool {
    *weights == WeightPrecision::F32
}

impl EvalCell {
    /// Reads a cell file, failing with its path on bad JSON or an unknown format.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut cell: EvalCell = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an evaluation cell", path.display()))?;
        if cell.format != CELL_FORMAT {
            bail!(
                "{}: format {:?}, expected {CELL_FORMAT:?}",
                path.display(),
                cell.format
            );
        }
        cell.locate(path.parent().unwrap_or(Path::new("")));
        Ok(cell)
    }

    /// Points the paths this cell names (policy, dynamics, goal examples), recorded in a file
    /// of `dir`, at their files as seen from this working directory ([`recorded_path`]).
    pub fn locate(&mut self, dir: &Path) {
        self.policy = recorded_path(&self.policy, dir);
        if let Some(g) = &mut self.guidance {
            g.locate(dir);
        }
    }

    /// One line for the terminal: the cell's rates, size and cost.
    pub fn describe(&self) -> String {
        let s = &self.summary;
        let strength = self
            .guidance_stats
            .map(|g| format!(", guidance RMS {:.4}", g.gradient_rms))
            .unwrap_or_default();
        let shown = match &self.shown {
            None => String::new(),
            Some(ShownRecord {
                condition,
                success: Some(s),
            }) => format!(
                " shown {condition}: its strict {:.3} of {} feasible;",
                s.strict_success, s.feasible
            ),
            Some(r) => format!(" shown {}:", r.condition),
        };
        format!(
            "{} {} seed {}:{shown} strict {:.3}, target-first {:.3} ({} episodes, {:.0} s{strength})",
            self.task,
            self.early_stop,
            self.seed,
            s.strict_success,
            s.target_first_motion,
            s.episodes,
            self.wall_s
        )
    }

    /// Whether this file, read from `dir`, answers `spec` for the policy checkpoint `policy`
    /// with these episodes and horizon. The checkpoint is the same one when its weights digest
    /// is the cell's; when either digest is unknown (a cell from before digests, or a
    /// checkpoint deleted since: `disco continual` on a fresh machine), when the cell names
    /// the same sidecar ([`names_path`]).
    pub(super) fn matches(
        &self,
        spec: &CellSpec,
        dir: &Path,
        policy: &PolicyKey,
        episodes: u64,
        horizon: usize,
    ) -> bool {
        let same_policy = match (&self.policy_digest, &policy.digest) {
            (Some(recorded), Some(now)) => recorded == now,
            _ => names_path(&self.policy, dir, &policy.sidecar),
        };
        self.task == spec.task.name()
            && self.shown.as_ref().map_or(Shown::Own, |s| s.condition) == spec.shown
            && self.early_stop == spec.early_stop.name()
            && self.seed == spec.seed
            && same_policy
            && self.outcomes.len() as u64 == episodes
            && self.horizon == horizon
    }
}

/// The policy checkpoint a cell is for: its sidecar, and its weights digest when the
/// checkpoint is on disk.
#[derive(Clone, Debug)]
pub struct PolicyKey {
    pub sidecar: PathBuf,
    pub digest: Option<String>,
}

impl PolicyKey {
    /// The key of the checkpoint `sidecar`, its digest read when the file is there.
    pub fn of(sidecar: &Path) -> Result<Self> {
        let digest = if sidecar.is_file() {
            Some(crate::policy::checkpoint::weights_digest(sidecar)?)
        } else {
            None
        };
        Ok(Self {
            sidecar: sidecar.to_path_buf(),
            digest,
        })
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
    /// SHA-256 of the dynamics model's weights; absent in records from before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dynamics_digest: Option<String>,
    /// The goal-example file.
    pub examples: PathBuf,
    /// SHA-256 of the goal-example file; absent in records from before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub examples_digest: Option<String>,
    /// The behaviour steered towards (the cell's task).
    pub target: String,
    /// Behaviours steered away from.
    #[serde(default)]
    pub negatives: Vec<String>,
    /// Positive and negative targets used.
    pub num_positives: usize,
    pub num_negatives: usize,
    pub scale: f32,
    /// The guidance-term RMS the scale was calibrated to, when it was (`--target-rms`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_rms: Option<f32>,
    pub alpha: f32,
    pub repeats: usize,
}

impl GuidanceRecord {
    /// [`EvalCell::locate`] for the dynamics checkpoint and the goal examples.
    pub fn locate(&mut self, dir: &Path) {
        self.dynamics = recorded_path(&self.dynamics, dir);
        self.examples = recorded_path(&self.examples, dir);
    }

    /// Whether `other` records the same steering: its dynamics checkpoint and goal examples
    /// compared by content when both records hold their digests, else as files
    /// ([`resolved_path`]), never as the paths they were reached by. Two records calibrated
    /// to the same RMS compare without their scales: a calibrated scale is a function of the
    /// rest (the policy, the dynamics, the targets, the RMS and fixed calibration states), so
    /// a planned sweep is checked against its finished cells before anything is calibrated.
    pub fn same_as(&self, other: &Self) -> bool {
        let calibrated = self.target_rms.is_some() && self.target_rms == other.target_rms;
        let by_content = [self, other]
            .iter()
            .all(|r| r.dynamics_digest.is_some() && r.examples_digest.is_some());
        // What is compared: the digests or the resolved paths, never both.
        let resolved = |r: &Self| {
            let mut r = r.clone();
            if by_content {
                (r.dynamics, r.examples) = (PathBuf::new(), PathBuf::new());
            } else {
                (r.dynamics, r.examples) = (resolved_path(&r.dynamics), resolved_path(&r.examples));
                (r.dynamics_digest, r.examples_digest) = (None, None);
            }
            if calibrated {
                r.scale = 0.0;
            }
            r
        };
        resolved(self) == resolved(other)
    }
}

/// [`GuidanceRecord::same_as`] for optional records: both absent, or the same steering.
pub fn same_guidance(a: &Option<GuidanceRecord>, b: &Option<GuidanceRecord>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(a), Some(b)) => a.same_as(b),
        _ => false,
    }
}

/// Which cell: task, early-stop rule, seed, and what a task-conditioned policy is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellSpec {
    pub task: Task,
    pub early_stop: EarlyStop,
    pub seed: u64,
    pub shown: Shown,
}

impl CellSpec {
    /// The cell's file name inside an output directory (`…__shown-TASK` when it shows
    /// another condition than its own task's).
    pub fn file_name(&self) -> String {
        let shown = match self.shown {
            Shown::Own => String::new(),
            other => format!("__shown-{other}"),
        };
        format!(
            "{}__{}__seed{}{shown}.json",
            self.task.name(),
            self.early_stop.name(),
            self.seed
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(scale: f32, target_rms: Option<f32>) -> GuidanceRecord {
        GuidanceRecord {
            method: "dynaguide".into(),
            dynamics: "no/such/dynamics/step-00000010.json".into(),
            dynamics_step: 10,
            dynamics_digest: None,
            examples: "no/such/goals.json".into(),
            examples_digest: None,
            target: "button_on".into(),
            negatives: Vec::new(),
            num_positives: 12,
            num_negatives: 0,
            scale,
            target_rms,
            alpha: 30.0,
            repeats: 4,
        }
    }

    #[test]
    fn records_calibrated_to_one_rms_compare_without_their_scales() {
        assert!(record(87.0, Some(0.12)).same_as(&record(1.5, Some(0.12))));
        assert!(!record(87.0, Some(0.12)).same_as(&record(87.0, Some(0.2))));
        assert!(!record(87.0, Some(0.12)).same_as(&record(87.0, None)));
        assert!(!record(1.5, None).same_as(&record(2.0, None)));
        assert!(record(1.5, None).same_as(&record(1.5, None)));
        let fewer = GuidanceRecord {
            num_positives: 11,
            ..record(1.5, Some(0.12))
        };
        assert!(!fewer.same_as(&record(1.5, Some(0.12))));
    }

    #[test]
    fn records_with_digests_compare_by_content_not_by_path() {
        let keyed = |dynamics: &str, digest: &str| GuidanceRecord {
            dynamics: dynamics.into(),
            dynamics_digest: Some(digest.into()),
            examples_digest: Some("e".into()),
            ..record(1.5, None)
        };
        // A tree copied elsewhere: other paths, the same files.
        assert!(keyed("a/dyn/step.json", "d").same_as(&keyed("b/dyn/step.json", "d")));
        // Another model retrained at the same path.
        assert!(!keyed("a/dyn/step.json", "d").same_as(&keyed("a/dyn/step.json", "d2")));
        // A record from before digests falls back to the paths.
        assert!(!keyed("a/dyn/step.json", "d").same_as(&record(1.5, None)));
        let old = GuidanceRecord {
            dynamics: "a/dyn/step.json".into(),
            ..record(1.5, None)
        };
        assert!(keyed("a/dyn/step.json", "d").same_as(&old));
    }
}
