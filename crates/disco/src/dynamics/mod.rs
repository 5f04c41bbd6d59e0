//! DynaGuide's latent dynamics model h(s, a): training on play data, checkpoints, held-out
//! evaluation, and loading for guidance.
//!
//! The network is [`disco_nn::DynamicsModel`]. A training sample is one frame `t` of a
//! behaviour segment: the input is the normalised proprio and observation at `t` and the action
//! chunk `a[t .. t+16]` (repeat-padded past the segment's end: see [`DynamicsData`]), the
//! target the observation at the segment's last frame, the loss their MSE. The observation is
//! the normalised scene (state modality) or, as the reference's `FinalStatePredictionDino`,
//! the static camera's 256 × 384 DINOv2 patch tokens (image modality, read from the dataset's
//! [`crate::visual::TokenCache`], so the frozen encoder runs once per frame, not per sample).
//! Training follows the reference's `train_dynaguide.py`: Adam (lr 1e-4, constant), dropout
//! 0.1, and the noise augmentation of the action chunk ([`NoiseAugmentation`]). Each checkpoint
//! is scored on the split's held-out episodes against the copy-the-current-state baseline
//! ([`HeldoutReport`]).
//!
//! **Action spaces.** The model sees actions normalised by its own "limits" normalizer, fitted
//! on the training episodes' actions exactly as the diffusion policy fits its action
//! normalizer; the policy's DDIM works in that normalised space, so on the same dataset and
//! split the policy's (noisy) chunks are this model's inputs as they are.
//! [`TrainedDynamics::action_map`] gives the affine map (the identity in that case) for a
//! policy trained on something else.
//!
//! - [`DynamicsTrainer`]: the loop, checkpoints under `RUN/checkpoints/`, `metrics.jsonl`,
//!   `heldout.json`, exact resume.
//! - [`TrainedDynamics`]: loads a checkpoint for inference and guidance.
//! - [`run_train_dynamics_with`]: `disco train dynamics [--modality image --dinov2 W]`.

pub mod checkpoint;
mod config;
mod data;
mod eval;
mod model;
pub mod stage;
mod train;

pub use config::{preset_model, preset_training, DynamicsTrainConfig, NoiseAugmentation};
pub use data::{
    DynamicsData, DynamicsNormalizers, HostBatch, Split, ACTION_FEATURE, PROPRIO_FEATURE,
    SCENE_FEATURE,
};
pub use eval::{evaluate, EntityError, ErrorPair, HeldoutReport, CHANGE_THRESHOLD};
pub use model::{ActionMap, TrainedDynamics};
pub use stage::{run_train_dynamics, run_train_dynamics_with, DynamicsModality, TrainDynamicsSpec};
pub use train::{DynamicsMetricsLine, DynamicsTrainSummary, DynamicsTrainer, HELDOUT_FILE};
