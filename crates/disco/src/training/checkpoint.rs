//! The checkpoint file set of a run directory, whatever the pipeline.
//!
//! A run's checkpoints live in `RUN/checkpoints/`, one file set per checkpointed step:
//! `step-NNNNNNNN.json`, the sidecar (the pipeline's own JSON: configs, normalizers, counters,
//! provenance), and two safetensors files beside it whose names the sidecar records — the
//! weights inference loads and what only resuming needs. The pipelines differ in what goes
//! into the files (their `CheckpointSidecar` impls); how the files are named, written, found and
//! deleted is this module's:
//!
//! - the step is zero-padded to eight digits, so the files sort by step;
//! - every file goes through a temporary name and a rename, and the sidecar is written last,
//!   so a checkpoint exists exactly when its sidecar does and a crash mid-write never leaves a
//!   half-written file under a checkpoint's name;
//! - pruning deletes the sidecar first, for the same reason.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::TensorMap;
use serde::Serialize;

use crate::output::write_atomic;

/// Subdirectory of a run that holds its checkpoints.
pub const CHECKPOINT_DIR: &str = "checkpoints";

/// A pipeline's sidecar: what the file set needs to know of it.
pub(crate) trait CheckpointSidecar: Serialize + Sized {
    /// The sidecar's `format` value, also stored in its tensor files' metadata.
    const FORMAT: &'static str;
    /// What follows `step-NNNNNNNN` in the names of the two tensor files: first the weights
    /// inference loads ([`read_weights`]), then what only resuming needs.
    const TENSOR_SUFFIXES: [&'static str; 2];
    /// Reads and checks a sidecar file (each pipeline says in its own words what is wrong
    /// with a file of another kind).
    fn read_sidecar(path: &Path) -> Result<Self>;
    /// Optimiser updates behind the checkpoint.
    fn step(&self) -> u64;
    /// The names of the tensor files, in [`Self::TENSOR_SUFFIXES`] order.
    fn tensor_files(&self) -> [&str; 2];
    /// Records the names [`write()`] gave the tensor files.
    fn set_tensor_files(&mut self, names: [String; 2]);
}

/// The sidecar of the checkpoint at `path`: the newest one of a run directory, `path`
/// itself when it names a sidecar file, or a LeRobot policy directory's `config.json`.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if crate::interop::is_lerobot_dir(path) {
        return Ok(path.join(crate::interop::LEROBOT_CONFIG));
    }
    match list(path)?.pop() {
        Some((_, sidecar)) => Ok(sidecar),
        None => bail!(
            "{}: no checkpoint (expected {CHECKPOINT_DIR}/step-*.json)",
            path.display()
        ),
    }
}

/// Where the sidecar of `run_dir`'s checkpoint at `step` is (or will be) written.
pub fn sidecar_path(run_dir: &Path, step: u64) -> PathBuf {
    run_dir
        .join(CHECKPOINT_DIR)
        .join(format!("{}.json", stem(step)))
}

/// The name every file of the checkpoint at `step` starts with.
fn stem(step: u64) -> String {
    format!("step-{step:08}")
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

/// Fails if `run_dir` already has checkpoints: a fresh run never overwrites one, it is
/// resumed or written elsewhere. Fails too if `run_dir` is a dataset (it has LeRobot's
/// `meta/info.json`): a run written into one would be deleted by a later `play --overwrite`.
pub(crate) fn ensure_none(run_dir: &Path) -> Result<()> {
    if run_dir.join(disco_data::INFO_PATH).is_file() {
        bail!(
            "{} is a dataset: write the run to a directory of its own",
            run_dir.display()
        );
    }
    if let Some((step, _)) = list(run_dir)?.pop() {
        bail!(
            "{} already has checkpoints (up to step {step}): resume it or use another directory",
            run_dir.display()
        );
    }
    Ok(())
}

/// Writes a checkpoint: `tensors` in [`CheckpointSidecar::TENSOR_SUFFIXES`] order, then the
/// sidecar with their names set. Refuses tensors with a NaN or infinite value, so a diverged
/// model never becomes a checkpoint. Returns the sidecar path.
pub(super) fn write<S: CheckpointSidecar>(
    run_dir: &Path,
    mut sidecar: S,
    tensors: [&TensorMap; 2],
) -> Result<PathBuf> {
    let step = sidecar.step();
    for map in tensors {
        if let Some((key, _)) = map
            .iter()
            .find(|(_, t)| t.data.iter().any(|v| !v.is_finite()))
        {
            bail!("refusing to checkpoint step {step}: tensor `{key}` is not finite");
        }
    }
    let dir = run_dir.join(CHECKPOINT_DIR);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let stem = stem(step);
    let names = S::TENSOR_SUFFIXES.map(|suffix| format!("{stem}{suffix}"));
    let metadata = HashMap::from([
        ("format".to_string(), S::FORMAT.to_string()),
        ("step".to_string(), step.to_string()),
    ]);
    for (name, map) in names.iter().zip(tensors) {
        write_atomic(&dir.join(name), |tmp| {
            Ok(map.write(tmp, Some(metadata.clone()))?)
        })?;
    }
    sidecar.set_tensor_files(names);
    let sidecar_file = sidecar_path(run_dir, step);
    let json = serde_json::to_vec_pretty(&sidecar)?;
    write_atomic(&sidecar_file, |tmp| Ok(std::fs::write(tmp, &json)?))?;
    Ok(sidecar_file)
}

/// Deletes all but the newest `keep` checkpoints of a run (sidecar first, so a checkpoint is
/// never half there).
pub(super) fn prune<S: CheckpointSidecar>(run_dir: &Path, keep: usize) -> Result<()> {
    let all = list(run_dir)?;
    for (_, sidecar_file) in &all[..all.len().saturating_sub(keep)] {
        let sidecar = S::read_sidecar(sidecar_file)?;
        std::fs::remove_file(sidecar_file)
            .with_context(|| format!("removing {}", sidecar_file.display()))?;
        for name in sidecar.tensor_files() {
            let path = sidecar_file.with_file_name(name);
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

/// The sidecar of `format` at `path`: a file of another format (another model's checkpoint)
/// is named as such, with `made_by`, the command that writes the expected one.
pub(crate) fn read_sidecar_of<S: serde::de::DeserializeOwned>(
    path: &Path,
    format: &str,
    made_by: &str,
) -> Result<S> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    match value.get("format").and_then(|f| f.as_str()) {
        Some(f) if f == format => {}
        other => bail!(
            "{}: format {other:?}, expected {format:?} (a `{made_by}` checkpoint)",
            path.display()
        ),
    }
    serde_json::from_value(value)
        .with_context(|| format!("{}: not a {format} sidecar", path.display()))
}

/// A checkpoint's sidecar and the weights inference loads (not the resume-only file).
pub(crate) fn read_weights<S: CheckpointSidecar>(sidecar_file: &Path) -> Result<(S, TensorMap)> {
    let sidecar = S::read_sidecar(sidecar_file)?;
    let weights = TensorMap::read(sidecar_file.with_file_name(sidecar.tensor_files()[0]))?;
    Ok((sidecar, weights))
}

/// The SHA-256 (lowercase hex) of the weights inference loads, in the file beside
/// `sidecar_file` ([`tensors_digest`](crate::digest::tensors_digest)):
/// the content key of work done with a checkpoint (an evaluation cell), so a different model
/// retrained at the same path and step never passes for the old one. The weights, not the
/// sidecar: a sidecar records provenance (wall time, machine, command) that differs between
/// two runs which trained bitwise the same model.
pub(crate) fn weights_digest<S: CheckpointSidecar>(sidecar_file: &Path) -> Result<String> {
    let sidecar = S::read_sidecar(sidecar_file)?;
    crate::digest::tensors_digest(&sidecar_file.with_file_name(sidecar.tensor_files()[0]))
}
