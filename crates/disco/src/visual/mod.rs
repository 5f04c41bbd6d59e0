//! The image modality's observation encoder for DynaGuide: the frozen DINOv2 ViT-S/14 whose
//! patch tokens the dynamics model reads ([`PatchEncoder`]), and those tokens for every frame of
//! a dataset, computed once and cached beside it ([`TokenCache`]).
//!
//! The reference runs DINOv2 on every dynamics-model call, i.e. at every denoising step of
//! every guided chunk and on every training sample. Its weights are frozen, so DiSCo encodes
//! each observation once: a dataset's frames into the cache before training, a rollout's frames
//! once per policy call (the guide reuses them for every DDIM step and repeat).

mod cache;
mod encoder;

pub use cache::{camera_size, TokenCache, CACHE_DIR, CACHE_FORMAT, STATIC_CAMERA};
pub use encoder::{fingerprint, fingerprint_parts, EncoderRecord, PatchEncoder};
