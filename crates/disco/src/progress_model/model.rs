//! The progress model's network, inputs and checkpoint: an MLP from the current proprio and
//! scene state and the next `chunk` actions to one completion value per task
//! ([`super::labels`]), sigmoid outputs.
//!
//! Checkpoints are laid out as the dynamics model's (`checkpoints/step-N.{json,safetensors,
//! optim.safetensors}`, written and pruned by [`crate::training::checkpoint`]); the inputs are
//! normalised with the dynamics model's fitted normalizers ([`DynamicsNormalizers`]), fitted
//! on the same training episodes, so a chunk means the same to both models.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::{activation::sigmoid, Device, Tensor, TensorData};
use disco_nn::{burn, Mlp, MlpConfig};
use disco_sim::Task;
use serde::{Deserialize, Serialize};

use super::train::ProgressTrainConfig;
use crate::dynamics::DynamicsNormalizers;
use crate::training::checkpoint::{self, CheckpointSidecar};

/// The sidecar's `format` value.
pub const SIDECAR_FORMAT: &str = "disco-progress/1";
/// Prefix of the network's weights in the weights file.
pub const MODEL_PREFIX: &str = "net.";
/// Prefix of the optimiser moments in the optimiser file.
pub const OPTIMIZER_PREFIX: &str = "optimizer.";

/// What the progress model predicts and from how much.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressModelConfig {
    /// One output per task, in this order.
    pub tasks: Vec<Task>,
    /// Actions of the chunk the model reads: the first `chunk` actions to be executed from
    /// the current frame (no more than a policy executes per call).
    pub chunk: usize,
    /// The per-step discount γ of the target.
    pub discount: f32,
    /// Steps looked ahead for a completion (the rollout horizon).
    pub horizon: usize,
    /// Hidden widths of the MLP.
    pub hidden: Vec<usize>,
}

impl Default for ProgressModelConfig {
    /// The eight articulated tasks and lights; 8 actions (a student's executed chunk, and the
    /// first 8 of a guided chunk's 14); γ = 0.99 per step (a completion 100 steps away is
    /// worth 0.37, 200 steps 0.13) over CALVIN's 400-step horizon; two hidden layers of 256.
    fn default() -> Self {
        Self {
            tasks: Task::ARTICULATED.to_vec(),
            chunk: 8,
            discount: 0.99,
            horizon: 400,
            hidden: vec![256, 256],
        }
    }
}

impl ProgressModelConfig {
    /// Checks what would otherwise fail deep inside training or ranking.
    pub fn validate(&self) -> Result<(), String> {
        if self.tasks.is_empty() {
            return Err("the progress model needs at least one task".into());
        }
        if let Some(t) = self.tasks.iter().find(|t| t.block().is_some()) {
            return Err(format!(
                "{t}: block tasks read contacts a dataset does not record"
            ));
        }
        if self.chunk == 0 || self.horizon == 0 {
            return Err("the progress model's chunk and horizon must be positive".into());
        }
        if !(self.discount > 0.0 && self.discount <= 1.0) {
            return Err(format!("discount {} must be in (0, 1]", self.discount));
        }
        Ok(())
    }

    /// The MLP for frames of `proprio` + `scene` values and actions of `action` values.
    pub fn mlp(&self, dims: InputDims) -> MlpConfig {
        MlpConfig::new(
            dims.proprio + dims.scene + self.chunk * dims.action,
            self.hidden.clone(),
            self.tasks.len(),
        )
    }
}

/// Widths of the model's inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputDims {
    pub proprio: usize,
    pub scene: usize,
    pub action: usize,
}

/// Appends one input row: the normalised proprio and scene of a frame and its chunk of
/// `chunk` actions (raw units, normalised here). `actions` may hold fewer actions than the
/// chunk: the last one is repeated (as the dynamics model pads chunks past a segment's end).
pub(crate) fn push_input(
    normalizers: &DynamicsNormalizers,
    proprio: &[f32],
    scene: &[f32],
    actions: &[f32],
    chunk: usize,
    out: &mut Vec<f32>,
) {
    let scene_norm = normalizers
        .scene
        .as_ref()
        .expect("a state model's normalizers have a scene");
    let a = normalizers.action.dim();
    let start = out.len();
    out.extend_from_slice(proprio);
    normalizers.proprio.normalize_in_place(&mut out[start..]);
    let at = out.len();
    out.extend_from_slice(scene);
    scene_norm.normalize_in_place(&mut out[at..]);
    let at = out.len();
    let have = actions.len() / a;
    for i in 0..chunk {
        let j = i.min(have - 1);
        out.extend_from_slice(&actions[j * a..(j + 1) * a]);
    }
    normalizers.action.normalize_in_place(&mut out[at..]);
}

/// The JSON half of a progress-model checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressSidecar {
    /// Always [`SIDECAR_FORMAT`].
    pub format: String,
    pub step: u64,
    /// File (beside the sidecar) with the network's weights.
    pub weights: String,
    pub model: ProgressModelConfig,
    pub dims: InputDims,
    /// Fitted once on the training episodes; loading uses them as they are.
    pub normalizer: DynamicsNormalizers,
    pub training: ProgressTrainingState,
    /// These weights on the held-out episodes (absent when the split holds none out).
    pub heldout: Option<ProgressHeldout>,
    pub git_revision: Option<String>,
    pub created_unix_s: u64,
}

/// What resuming needs besides the weights, and provenance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressTrainingState {
    /// File (beside the sidecar) with the optimiser moments.
    pub optimizer: String,
    pub config: ProgressTrainConfig,
    /// The training loss of these weights on this step's batch.
    pub loss: f32,
    pub optimizer_steps: u64,
    pub dataset: PathBuf,
    pub dataset_frames: usize,
    pub train_episodes: Vec<usize>,
    pub heldout_episodes: Vec<usize>,
}

/// The weights on the held-out episodes' frames: the loss, and per task how well the
/// predictions order frames by their target (the probability that a frame whose task
/// completes within `within` steps scores above one where it does not: an AUC).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressHeldout {
    pub frames: usize,
    /// Mean binary cross-entropy against the soft targets.
    pub loss: f32,
    /// Steps that split "soon" from "not soon" for the AUC.
    pub within: usize,
    /// Per task (in the model's order): the AUC, absent when the episodes have no frame of one
    /// class.
    pub auc: Vec<Option<f64>>,
}

impl ProgressSidecar {
    /// Reads and checks a sidecar; a file of another kind is named as such.
    pub fn read(path: &Path) -> Result<Self> {
        checkpoint::read_sidecar_of(path, SIDECAR_FORMAT, "disco train progress")
    }
}

impl CheckpointSidecar for ProgressSidecar {
    const FORMAT: &'static str = SIDECAR_FORMAT;
    const TENSOR_SUFFIXES: [&'static str; 2] = [".safetensors", ".optim.safetensors"];

    fn read_sidecar(path: &Path) -> Result<Self> {
        ProgressSidecar::read(path)
    }

    fn step(&self) -> u64 {
        self.step
    }

    fn tensor_files(&self) -> [&str; 2] {
        [&self.weights, &self.training.optimizer]
    }

    fn set_tensor_files(&mut self, [weights, optimizer]: [String; 2]) {
        self.weights = weights;
        self.training.optimizer = optimizer;
    }
}

/// A trained progress model, for inference.
pub struct ProgressModel {
    net: Mlp,
    config: ProgressModelConfig,
    dims: InputDims,
    normalizers: DynamicsNormalizers,
    sidecar: PathBuf,
    step: u64,
    device: Device,
}

impl ProgressModel {
    /// The newest checkpoint of the run directory `path`, or the checkpoint sidecar `path`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let sidecar_file = checkpoint::resolve(path)?;
        let (sidecar, weights) = checkpoint::read_weights::<ProgressSidecar>(&sidecar_file)?;
        let net = Mlp::from_tensors(
            &sidecar.model.mlp(sidecar.dims),
            &weights,
            MODEL_PREFIX,
            device,
        )
        .with_context(|| format!("{}", sidecar_file.display()))?;
        Ok(Self::from_parts(
            net,
            sidecar.model,
            sidecar.dims,
            sidecar.normalizer,
            sidecar_file,
            sidecar.step,
            device,
        ))
    }

    pub(crate) fn from_parts(
        net: Mlp,
        config: ProgressModelConfig,
        dims: InputDims,
        normalizers: DynamicsNormalizers,
        sidecar: PathBuf,
        step: u64,
        device: &Device,
    ) -> Self {
        Self {
            net,
            config,
            dims,
            normalizers,
            sidecar,
            step,
            device: device.clone(),
        }
    }

    pub fn config(&self) -> &ProgressModelConfig {
        &self.config
    }

    pub fn dims(&self) -> InputDims {
        self.dims
    }

    /// The checkpoint sidecar it was loaded from.
    pub fn sidecar(&self) -> &Path {
        &self.sidecar
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    /// The output of `task`, if the model predicts it.
    pub fn task_index(&self, task: Task) -> Option<usize> {
        self.config.tasks.iter().position(|&t| t == task)
    }

    /// Predicted completion values, `rows × tasks` in [0, 1], for `rows` frames: `proprio` and
    /// `scene` hold one frame's values per row (raw units), `actions` `actions_per_row` raw
    /// actions per row, of which the first [`ProgressModelConfig::chunk`] are read.
    pub fn predict(
        &self,
        proprio: &[f32],
        scene: &[f32],
        actions: &[f32],
        actions_per_row: usize,
    ) -> Result<Vec<f32>> {
        let InputDims {
            proprio: p,
            scene: s,
            action: a,
        } = self.dims;
        let rows = proprio.len() / p;
        if proprio.len() != rows * p
            || scene.len() != rows * s
            || actions.len() != rows * actions_per_row * a
            || actions_per_row == 0
        {
            bail!(
                "the progress model takes {p}-D proprio, {s}-D scene and {a}-D actions per row; got {}, {} and {} values for {rows} rows of {actions_per_row} actions",
                proprio.len(),
                scene.len(),
                actions.len()
            );
        }
        let per_row = actions_per_row * a;
        let mut inputs = Vec::with_capacity(rows * (p + s + self.config.chunk * a));
        for r in 0..rows {
            push_input(
                &self.normalizers,
                &proprio[r * p..(r + 1) * p],
                &scene[r * s..(r + 1) * s],
                &actions[r * per_row..(r + 1) * per_row],
                self.config.chunk,
                &mut inputs,
            );
        }
        let width = inputs.len() / rows.max(1);
        let x = Tensor::<2>::from_data(TensorData::new(inputs, [rows, width]), &self.device);
        Ok(sigmoid(self.net.forward(x))
            .into_data()
            .try_into_vec_as()
            .expect("f32 outputs"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_tasks_are_refused() {
        let lift: Task = "red_lift".parse().unwrap();
        let config = ProgressModelConfig {
            tasks: vec![Task::SwitchOn, lift],
            ..Default::default()
        };
        let err = config.validate().unwrap_err();
        assert!(
            err.contains("red_lift") && err.contains("contacts"),
            "{err}"
        );
        assert!(ProgressModelConfig::default().validate().is_ok());
    }
}
