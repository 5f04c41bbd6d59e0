//! The low-dimensional diffusion policy: training, checkpoints and sampling.
//!
//! The reference's `DiffusionUnetLowdimPolicy` with global conditioning, on the playtable's
//! state: an observation row is proprio (8) then scene state (24), normalised ("limits", fitted
//! on the training episodes), and the last `n_obs_steps = 2` rows, flattened time-major,
//! condition a [`ConditionalUnet1D`](disco_nn::ConditionalUnet1D) that denoises a chunk of
//! `horizon = 16` normalised actions.
//!
//! - [`Trainer`]: ε-MSE, AdamW, cosine schedule with warmup, EMA, seeded windowed batches over
//!   the training episodes, metrics JSONL, atomic checkpoints and exact `resume` (the run
//!   directory's part is every pipeline's: [`crate::training`]).
//! - [`DiffusionPolicy`]: loads a checkpoint (EMA weights, stored normalizers) and samples
//!   chunks with DDIM (10 steps), batched and seeded, with an optional [`Guidance`] hook.
//! - [`checkpoint`]: the on-disk format.
//!
//! Time within a chunk: slot `n_obs_steps − 1` (slot 1) is the action for the newest
//! observation's time `t`, slot 0 the one for `t − 1`. The default execution takes
//! `n_action_steps = 8` actions from slot 1 on, as the reference; DynaGuide's guided path takes
//! 14 from the same slot (slots 1..15): see [`ActionChunks::executed`].

pub mod checkpoint;
mod config;
mod data;
mod obs_encoder;
mod sample;
pub mod stage;
mod train;

pub use config::{
    Modality, PolicyCamera, PolicyConfig, Preset, TaskCondition, TaskConditionKind, TrainConfig,
    ACTION_FEATURE, OBS_FEATURES,
};
pub use data::{feature_dim, read_train_episodes, Normalizers};
/// For the image-policy benchmark, which times the encoder on its own inputs.
#[cfg(feature = "bench")]
pub(crate) use obs_encoder::{image_tensor, push_unit_chw};
pub use obs_encoder::{ObsEncoder, OBS_ENCODER_PREFIX};
pub use sample::{ActionChunks, DiffusionPolicy, Guidance};
pub(crate) use train::Learner;
pub use train::{epsilon_mse, MetricsLine, Trainer};

// Every pipeline's, re-exported where the policy's users have always found them.
pub use crate::training::{ResumeOptions, TrainError, TrainSummary, METRICS_FILE};
