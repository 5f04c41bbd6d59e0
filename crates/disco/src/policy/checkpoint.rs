//! Policy checkpoints: safetensors weights under the reference's key names, plus a JSON sidecar.
//!
//! A run directory holds `checkpoints/step-NNNNNNNN.{json,safetensors,train.safetensors}`:
//!
//! - `step-N.safetensors`: the EMA U-Net under `model.` — the reference's `ema_model` state dict
//!   without its normalizer, i.e. what sampling needs and nothing else;
//! - `step-N.train.safetensors`: what resuming needs besides: the live weights under `model.` and
//!   the AdamW moments under `optimizer.exp_avg.` / `optimizer.exp_avg_sq.` (same keys);
//! - `step-N.json`: the [`Sidecar`] — policy and training configs, the normalizers, step, seed,
//!   counters, git revision. It is written last, so a checkpoint exists exactly when its
//!   sidecar does; every file goes through a temporary name and a rename, so a crash mid-write
//!   never leaves a half-written file under a checkpoint's name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::{KeyNaming, TensorMap};
use serde::{Deserialize, Serialize};

use super::config::{PolicyConfig, TrainConfig};
use super::data::Normalizers;
use crate::output::write_atomic;

/// Subdirectory of a run that holds its checkpoints.
pub const CHECKPOINT_DIR: &str = "checkpoints";
/// The sidecar's `format` value.
pub const SIDECAR_FORMAT: &str = "disco-policy/1";
/// Prefix of the U-Net weights in both weight files (the reference policy's attribute name).
pub const UNET_PREFIX: &str = "model.";
/// Prefix of the optimiser moments in the training file.
pub const OPTIMIZER_PREFIX: &str = "optimizer.";

/// The JSON half of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sidecar {
    /// Always [`SIDECAR_FORMAT`].
    pub format: String,
    /// Optimiser updates behind these weights.
    pub step: u64,
    /// File (beside the sidecar) with the EMA U-Net, the weights a policy samples with.
    pub policy_weights: String,
    /// Key prefix and naming of the U-Net tensors in the weight files.
    pub unet_prefix: String,
    pub key_naming: KeyNaming,
    pub policy: PolicyConfig,
    /// Fitted once on the training episodes; loading uses them as they are.
    pub normalizer: Normalizers,
    pub training: TrainingState,
    /// `git describe --always --dirty` of the source tree that trained it, when known.
    pub git_revision: Option<String>,
    /// Seconds since the Unix epoch when the checkpoint was written.
    pub created_unix_s: u64,
}

/// What resuming needs besides the weights, and provenance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    /// File (beside the sidecar) with the live weights and the optimiser moments.
    pub weights: String,
    /// The run's settings (the seed included); a resumed run continues with them.
    pub config: TrainConfig,
    /// The training loss of these weights on this step's batch.
    pub loss: f32,
    /// EMA updates so far (its decay warmup).
    pub ema_updates: u64,
    /// AdamW updates so far (its bias correction).
    pub optimizer_steps: u64,
    /// The dataset trained on, its frame count (checked on resume) and training episodes.
    pub dataset: PathBuf,
    pub dataset_frames: usize,
    pub train_episodes: Vec<usize>,
}

impl Sidecar {
    /// Reads and checks a sidecar.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        let sidecar: Sidecar = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a {SIDECAR_FORMAT} sidecar", path.display()))?;
        if sidecar.format != SIDECAR_FORMAT {
            bail!(
                "{}: format {:?}, expected {SIDECAR_FORMAT:?}",
                path.display(),
                sidecar.format
            );
        }
        Ok(sidecar)
    }
}

/// The sidecar of the checkpoint at `path`: the newest one of a run directory, or `path`
/// itself when it names a sidecar file.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    match list(path)?.pop() {
        Some((_, sidecar)) => Ok(sidecar),
        None => bail!(
            "{}: no checkpoint (expected {CHECKPOINT_DIR}/step-*.json)",
            path.display()
        ),
    }
}

/// The checkpoints of a run, oldest first (none when there is no checkpoint directory).
pub fn list(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let dir = run_dir.join(CHECKPOINT_DIR);
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(&dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let step = name
            .strip_prefix("step-")
            .and_then(|n| n.strip_suffix(".json"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(step) = step {
            out.push((step, path));
        }
    }
    out.sort();
    Ok(out)
}

/// The sidecar path of the checkpoint of `step` (files are named so they sort by step).
fn sidecar_path(run_dir: &Path, step: u64) -> PathBuf {
    run_dir
        .join(CHECKPOINT_DIR)
        .join(format!("step-{step:08}.json"))
}

/// Writes a checkpoint; `sidecar`'s file names are set here. Refuses tensors with a NaN or
/// infinite value, so a diverged model never becomes a checkpoint. Returns the sidecar path.
pub(super) fn write(
    run_dir: &Path,
    mut sidecar: Sidecar,
    policy_weights: &TensorMap,
    train_weights: &TensorMap,
) -> Result<PathBuf> {
    for map in [policy_weights, train_weights] {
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
    sidecar.policy_weights = format!("{stem}.safetensors");
    sidecar.training.weights = format!("{stem}.train.safetensors");
    let metadata = HashMap::from([
        ("format".to_string(), SIDECAR_FORMAT.to_string()),
        ("step".to_string(), sidecar.step.to_string()),
    ]);
    for (name, map) in [
        (&sidecar.policy_weights, policy_weights),
        (&sidecar.training.weights, train_weights),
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
        let sidecar = Sidecar::read(sidecar_file)?;
        std::fs::remove_file(sidecar_file)
            .with_context(|| format!("removing {}", sidecar_file.display()))?;
        for name in [&sidecar.policy_weights, &sidecar.training.weights] {
            let path = sidecar_file.with_file_name(name);
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

/// Weights and sidecar of one checkpoint, as read back.
pub(super) struct Loaded {
    pub sidecar: Sidecar,
    pub policy_weights: TensorMap,
}

/// Reads a checkpoint's sidecar and policy weights (not the training file).
pub(super) fn read_policy(sidecar_file: &Path) -> Result<Loaded> {
    let sidecar = Sidecar::read(sidecar_file)?;
    let policy_weights = TensorMap::read(sidecar_file.with_file_name(&sidecar.policy_weights))?;
    Ok(Loaded {
        sidecar,
        policy_weights,
    })
}
