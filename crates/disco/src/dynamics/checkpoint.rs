//! Dynamics checkpoints: safetensors weights under the model's keys plus a JSON sidecar.
//!
//! A run directory holds `checkpoints/step-NNNNNNNN.{json,safetensors,optim.safetensors}`:
//!
//! - `step-N.safetensors`: the model's weights (no EMA: the reference samples its dynamics model
//!   with the trained weights), keys as [`disco_nn::DynamicsModel::to_tensors`] with no prefix;
//! - `step-N.optim.safetensors`: the Adam moments under `optimizer.exp_avg.` /
//!   `optimizer.exp_avg_sq.` + the same keys, for resuming;
//! - `step-N.json`: the [`DynamicsSidecar`].
//!
//! The file set is written, listed, resolved and pruned as the policy's
//! ([`crate::training::checkpoint`]: atomic writes, sidecar last), so the same run-directory
//! tools serve both.

use std::path::{Path, PathBuf};

use anyhow::Result;
use disco_nn::DynamicsModelConfig;
use serde::{Deserialize, Serialize};

use super::config::DynamicsTrainConfig;
use super::data::DynamicsNormalizers;
use super::eval::HeldoutReport;
use crate::training::checkpoint::{self, CheckpointSidecar};
use crate::visual::EncoderRecord;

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
    /// The frozen encoder an image model's patch tokens come from (absent for state models,
    /// and in checkpoints from before the image modality).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<EncoderRecord>,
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
        checkpoint::read_sidecar_of(path, SIDECAR_FORMAT, "disco train dynamics")
    }
}

impl CheckpointSidecar for DynamicsSidecar {
    const FORMAT: &'static str = SIDECAR_FORMAT;
    const TENSOR_SUFFIXES: [&'static str; 2] = [".safetensors", ".optim.safetensors"];

    fn read_sidecar(path: &Path) -> Result<Self> {
        DynamicsSidecar::read(path)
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
