//! Neural networks and schedulers of DiSCo, in burn 0.22 (Flex CPU backend by default).
//!
//! - [`ConditionalUnet1D`]: the diffusion policy's noise-prediction network, exactly the
//!   reference's architecture and weight-compatible with its PyTorch state dicts (original and
//!   LeRobot naming) through [`TensorMap`] and the key walk in [`keys`].
//! - [`DdpmScheduler`], [`DdimScheduler`]: diffusers' samplers as the reference configures
//!   them, on the [`NoiseSchedule`] (`squaredcos_cap_v2`).
//! - [`LinearNormalizer`] ("limits" mode) and [`EmaModel`].
//! - [`AdamW`]: PyTorch's AdamW over any burn module, its moments keyed like the weights, so
//!   every trainer (policy, dynamics model, noise matching) checkpoints and resumes it.
//! - [`DynamicsModel`]: DynaGuide's latent dynamics transformer h(s, a) (state modality) on a
//!   PyTorch-equivalent post-norm [`PostNormEncoder`].
//! - [`Dinov2`]: DINOv2 ViT-S/14 as DynaGuide's frozen image encoder (patch tokens), loaded
//!   from torch-hub or Hugging Face safetensors.
//! - [`ComputeDevice`], [`cpu_device`]: which device a job computes on, as a value
//!   (the CPU's Flex backend by default, a CUDA GPU with the `cuda` feature).
//!
//! Shapes follow the reference: samples are `[batch, horizon, channels]`.

pub mod channels_last;
mod channels_last_conv2d;
mod conv1d_block;
mod ddim;
mod ddpm;
mod device;
mod dinov2;
mod dynamics;
mod ema;
mod error;
mod fused;
mod image_encoder;
pub mod keys;
pub mod lora;
mod mish;
mod mlp;
mod noise_schedule;
mod normalizer;
mod optim;
mod resample;
mod residual_block;
mod resnet;
mod seeded_init;
mod spatial_softmax;
mod step_embedding;
mod tensor_map;
#[cfg(test)]
mod test_util;
mod transformer;
mod unet;
mod weight_precision;

pub use channels_last_conv2d::ChannelsLastConv2d;
pub use conv1d_block::{Conv1dBlock, Conv1dBlockConfig};
pub use ddim::{DdimConfig, DdimScheduler};
pub use ddpm::{DdpmConfig, DdpmScheduler};
pub use device::{cpu_device, ComputeDevice, DeviceError};
pub use dinov2::{
    interpolate_pos_embed, preprocess as dinov2_preprocess, resize_bilinear, Dinov2, Dinov2Config,
    Dinov2LoadError, Dinov2Naming, IMAGENET_MEAN_255, IMAGENET_STD_255, INTERPOLATE_OFFSET,
    LAYER_NORM_EPS,
};
pub use dynamics::{
    DynamicsModel, DynamicsModelConfig, DynamicsObservation, Modality, SceneEntity, TokenLayout,
};
pub use ema::{EmaConfig, EmaModel};
pub use error::{KeyProblem, WeightsError};
pub use fused::{counted_flops, row_major_matmul};
pub use image_encoder::{rgb_to_unit, ImageEncoder, ImageEncoderConfig};
pub use keys::{keyed_tensors, load_keyed, KeyNaming, KeyedModule};
pub use mlp::{Mlp, MlpConfig};
pub use noise_schedule::NoiseSchedule;
pub use normalizer::{InputStats, LinearNormalizer};
pub use optim::{AdamW, AdamWConfig};
pub use resample::{Downsample1d, Upsample1d};
pub use residual_block::{ConditionalResidualBlock1D, ConditionalResidualBlock1DConfig};
pub use resnet::{BasicBlock, BasicBlockConfig, ResNet18, ResNet18Config, RESNET18_STAGE_CHANNELS};
pub use spatial_softmax::{SpatialSoftmax, SpatialSoftmaxConfig};
pub use step_embedding::{DiffusionStepEncoder, SinusoidalPosEmb};
pub use tensor_map::{HostTensor, TensorMap};
pub use transformer::{DropoutMasks, PostNormEncoder, PostNormEncoderLayer, PostNormEncoderShape};
pub use unet::{ConditionalUnet1D, ConditionalUnet1DConfig};
pub use weight_precision::WeightPrecision;

/// Re-exported so dependents build against the same burn (0.22: no backend type parameters;
/// the backend is chosen at run time through [`burn::tensor::Device`]).
pub use burn;
