//! Policy checkpoints: safetensors weights under the reference's key names, plus a JSON sidecar.
//!
//! A run directory holds `checkpoints/step-NNNNNNNN.{json,safetensors,train.safetensors}`:
//!
//! - `step-N.safetensors`: the EMA U-Net under `model.` — the reference's `ema_model` state dict
//!   without its normalizer, i.e. what sampling needs and nothing else;
//! - `step-N.train.safetensors`: what resuming needs besides: the live weights under `model.` and
//!   the AdamW moments under `optimizer.exp_avg.` / `optimizer.exp_avg_sq.` (same keys);
//! - `step-N.json`: the [`Sidecar`] — policy and training configs, the normalizers, step, seed,
//!   counters, git revision.
//!
//! The file set is written, listed, resolved and pruned as every pipeline's
//! ([`crate::training::checkpoint`]: atomic writes, sidecar last).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_nn::burn::tensor::Device;
use disco_nn::lora::with_adapters;
use disco_nn::{load_keyed, ConditionalUnet1D, KeyNaming, TensorMap, WeightsError};
use serde::{Deserialize, Serialize};

use super::config::{PolicyConfig, TrainConfig};
use super::data::Normalizers;
use super::obs_encoder::{ObsEncoder, OBS_ENCODER_PREFIX};
use crate::training::checkpoint::{read_weights, CheckpointSidecar};

// Listed and resolved as every pipeline's; `disco eval` names them from here.
pub use crate::training::checkpoint::{list, resolve, sidecar_path, CHECKPOINT_DIR};

/// The sidecar's `format` value.
pub const SIDECAR_FORMAT: &str = "disco-policy/1";
/// Prefix of the U-Net weights in both weight files (the reference policy's attribute name).
pub const UNET_PREFIX: &str = "model.";
/// Prefix of the optimiser moments in the training file.
pub const OPTIMIZER_PREFIX: &str = "optimizer.";
/// Prefix of an image policy's encoder moments in the training file (keys as its weights',
/// `obs_encoder.<camera>.…`, after `exp_avg.` / `exp_avg_sq.`).
pub const ENCODER_OPTIMIZER_PREFIX: &str = "optimizer.obs_encoder.";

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
    /// The checkpoint the run started from (a student fine-tuned from the base policy);
    /// absent for a run from random weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
}

impl TrainingState {
    /// The state of a policy that was not trained here (a LeRobot import): nothing to resume
    /// from.
    pub(crate) fn none() -> Self {
        Self {
            weights: String::new(),
            config: TrainConfig::new(),
            loss: f32::NAN,
            ema_updates: 0,
            optimizer_steps: 0,
            dataset: PathBuf::new(),
            dataset_frames: 0,
            train_episodes: Vec::new(),
            init: None,
        }
    }
}

impl Sidecar {
    /// Reads and checks a sidecar; a LeRobot directory's `config.json` reads as one
    /// ([`crate::interop::lerobot`]).
    pub fn read(path: &Path) -> Result<Self> {
        if path
            .file_name()
            .is_some_and(|n| n == crate::interop::LEROBOT_CONFIG)
        {
            return crate::interop::lerobot::sidecar_of(path);
        }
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

impl CheckpointSidecar for Sidecar {
    const FORMAT: &'static str = SIDECAR_FORMAT;
    const TENSOR_SUFFIXES: [&'static str; 2] = [".safetensors", ".train.safetensors"];

    fn read_sidecar(path: &Path) -> Result<Self> {
        Sidecar::read(path)
    }

    fn step(&self) -> u64 {
        self.step
    }

    fn tensor_files(&self) -> [&str; 2] {
        [&self.policy_weights, &self.training.weights]
    }

    fn set_tensor_files(&mut self, [policy_weights, train_weights]: [String; 2]) {
        self.policy_weights = policy_weights;
        self.training.weights = train_weights;
    }
}

/// The content key of the policy checkpoint at `sidecar_file`: the SHA-256 of the weights it
/// samples with ([`tensors_digest`](crate::digest::tensors_digest) of its weights file).
pub fn weights_digest(sidecar_file: &Path) -> Result<String> {
    crate::training::checkpoint::weights_digest::<Sidecar>(sidecar_file)
}

/// Weights and sidecar of one checkpoint, as read back.
pub(super) struct Loaded {
    pub sidecar: Sidecar,
    pub policy_weights: TensorMap,
}

/// Reads a checkpoint's sidecar and policy weights (not the training file).
pub(super) fn read_policy(sidecar_file: &Path) -> Result<Loaded> {
    let (sidecar, policy_weights) = read_weights(sidecar_file)?;
    Ok(Loaded {
        sidecar,
        policy_weights,
    })
}

/// `policy`'s network with the weights in `tensors` (each under `prefix` + its key in
/// `naming`), on `device`: with adapters attached first when the policy has them, so their
/// keys load too, as strictly as every other (an adapted network's trunk comes back frozen).
pub(crate) fn network(
    policy: &PolicyConfig,
    tensors: &TensorMap,
    prefix: &str,
    naming: KeyNaming,
    device: &Device,
) -> Result<ConditionalUnet1D, WeightsError> {
    let unet = policy.unet.init(device);
    let unet = match &policy.adapters {
        // The seed draws nothing: every adapter value comes from `tensors`.
        Some(adapters) => with_adapters(unet, adapters, 0),
        None => unet,
    };
    load_keyed(unet, tensors, prefix, naming)
}

/// An image policy's camera encoders with the weights in `tensors` (under
/// `obs_encoder.<camera>.`, strictly), on `device`; none for a state policy.
pub(crate) fn obs_encoder(
    policy: &PolicyConfig,
    tensors: &TensorMap,
    device: &Device,
) -> Result<Option<ObsEncoder>, WeightsError> {
    let cameras = policy.modality.cameras();
    if cameras.is_empty() {
        return Ok(None);
    }
    let encoder = ObsEncoder::init(cameras, device);
    load_keyed(encoder, tensors, OBS_ENCODER_PREFIX, KeyNaming::Original).map(Some)
}
