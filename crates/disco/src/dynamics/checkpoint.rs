//! Dynamics checkpoints: safetensors weights under the model's keys plus a JSON sidecar.
//!
//! A run directory holds `checkpoints/step-NNNNNNNN.{json,safetensors,optim.safetensors}`
//! (listed and resolved as the policy's, [`crate::policy::checkpoint::list`]):
//!
//! - `step-N.safetensors`: the model's weights (no EMA: the reference samples its dynamics model
//!   with the trained weights), keys as [`disco_nn::DynamicsModel::to_tensors`] with no prefix;
//! - `step-N.optim.safetensors`: the Adam moments under `optimizer.exp_avg.` /
//!   `optimizer.exp_avg_sq.` + the same keys, for resuming;
//! - `step-N.json`: the [`DynamicsSidecar`], written last, so a checkpoint exists exactly when
//!   its sidecar does. Every file goes through a temporary name and a rename.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::{DynamicsModelConfig, TensorMap};
use serde::{Deserialize, Serialize};

use super::config::DynamicsTrainConfig;
use super::data::DynamicsNormalizers;
use super::eval::HeldoutReport;
use crate::output::write_atomic;
use crate::policy::checkpoint::{list, CHECKPOINT_DIR};

/// The sidecar's `format` value.
pub const SIDECAR_FORMAT: &str = "disco-dynamics/1";
/// Prefix of the model weights in the weights file (none: the reference's state-dict keys).
pub const MODEL_PREFIX: &str = "";
/// Prefix of the optimiser moments in the optimiser file.
pub const OPTIMIZER_PREFIX: &str = "optimizer.";

/// The JSON half of a dynamics checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsSidecar {
    /// Always [`SIDECAR_FORMAT`].
    pub format: String,
    /// Optimiser updates behind these weights.
    pub step: u64,
    /// File (beside the sidecar) with the model weights.
    pub weights: String,
    pub model: DynamicsModelConfig,
    /// Fitted once on the training episodes; loading uses them as they are.
    pub normalizer: DynamicsNormalizers,
    pub training: DynamicsTrainingState,
    /// The held-out evaluation of these weights (absent when the split holds nothing out).
    pub heldout: Option<HeldoutReport>,
    /// `git describe --always --dirty` of the source tree that trained it, when known.
    pub git_revision: Option<String>,
    /// Seconds since the Unix epoch when the checkpoint was written.
    pub created_unix_s: u64,
}

/// What resuming needs besides the weights, and provenance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsTrainingState {
    /// File (beside the sidecar) with the optimiser moments.
    pub optimizer: String,
    /// The run's settings (the seed included); a resumed run continues with them.
    pub config: DynamicsTrainConfig,
    /// The training loss of these weights on this step's batch.
    pub loss: f32,
    /// Adam updates so far (its bias correction).
    pub optimizer_steps: u64,
    /// The dataset trained on, its frame count (checked on resume) and the episode split.
    pub dataset: PathBuf,
    pub dataset_frames: usize,
    pub train_episodes: Vec<usize>,
    pub heldout_episodes: Vec<usize>,
}

impl DynamicsSidecar {
    /// Reads and checks a sidecar; a file of another kind (a policy checkpoint, say) is named
    /// as such.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(SIDECAR_FORMAT) => {}
            other => bail!(
                "{}: format {other:?}, expected {SIDECAR_FORMAT:?} (a `disco train dynamics` checkpoint)",
                path.display()
            ),
        }
        serde_json::from_value(value)
            .with_context(|| format!("{}: not a {SIDECAR_FORMAT} sidecar", path.display()))
    }
}

/// The sidecar path of the checkpoint of `step`.
fn sidecar_path(run_dir: &Path, step: u64) -> PathBuf {
    run_dir
        .join(CHECKPOINT_DIR)
        .join(format!("step-{step:08}.json"))
}

/// Writes a checkpoint (the sidecar's file names are set here). Refuses tensors with a NaN or
/// infinite value, so a diverged model never becomes a checkpoint. Returns the sidecar path.
pub(super) fn write(
    run_dir: &Path,
    mut sidecar: DynamicsSidecar,
    weights: &TensorMap,
    optimizer: &TensorMap,
) -> Result<PathBuf> {
    for map in [weights, optimizer] {
        if let Some((key, _)) = map
            .iter()
            .find(|(_, t)| t.data.iter().any(|v| !v.is_finite()))
        {
            bail!(
                "refusing to checkpoint step {}: tensor `{key}` is not finite",
                sidecar.step
            );
        }
    }
    let sidecar_file = sidecar_path(run_dir, sidecar.step);
    let dir = sidecar_file.parent().expect("inside the run");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let stem = format!("step-{:08}", sidecar.step);
    sidecar.weights = format!("{stem}.safetensors");
    sidecar.training.optimizer = format!("{stem}.optim.safetensors");
    let metadata = HashMap::from([
        ("format".to_string(), SIDECAR_FORMAT.to_string()),
        ("step".to_string(), sidecar.step.to_string()),
    ]);
    for (name, map) in [
        (&sidecar.weights, weights),
        (&sidecar.training.optimizer, optimizer),
    ] {
        write_atomic(&dir.join(name), |tmp| {
            Ok(map.write(tmp, Some(metadata.clone()))?)
        })?;
    }
    let json = serde_json::to_vec_pretty(&sidecar)?;
    write_atomic(&sidecar_file, |tmp| Ok(std::fs::write(tmp, &json)?))?;
    Ok(sidecar_file)
}

/// Deletes all but the newest `keep` checkpoints of a run (sidecar first, so a checkpoint is
/// never half there).
pub(super) fn prune(run_dir: &Path, keep: usize) -> Result<()> {
    let all = list(run_dir)?;
    for (_, sidecar_file) in &all[..all.len().saturating_sub(keep)] {
        let sidecar = DynamicsSidecar::read(sidecar_file)?;
        std::fs::remove_file(sidecar_file)
            .with_context(|| format!("removing {}", sidecar_file.display()))?;
        for name in [&sidecar.weights, &sidecar.training.optimizer] {
            let path = sidecar_file.with_file_name(name);
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

/// A checkpoint's sidecar and model weights, as read back.
pub(super) fn read_weights(sidecar_file: &Path) -> Result<(DynamicsSidecar, TensorMap)> {
    let sidecar = DynamicsSidecar::read(sidecar_file)?;
    let weights = TensorMap::read(sidecar_file.with_file_name(&sidecar.weights))?;
    Ok((sidecar, weights))
}
