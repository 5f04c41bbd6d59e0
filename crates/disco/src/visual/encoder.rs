//! The frozen DINOv2 of the image modality, with the provenance its tokens are keyed to.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{bail, Context, Result};
use burn::tensor::{Device, Tensor};
use disco_nn::{burn, Dinov2, Dinov2Config};
use serde::{Deserialize, Serialize};

/// A 64-bit FNV-1a digest of `bytes`, as `fnv1a64:` and 16 hex digits.
///
/// It identifies files (weights, dataset metadata) so that cached tokens and checkpoints can
/// tell whether they still describe them; it guards against mix-ups, not against tampering,
/// which is why a fast non-cryptographic hash with no dependency is enough.
pub fn fingerprint(bytes: &[u8]) -> String {
    fingerprint_parts(&[bytes])
}

/// [`fingerprint`] of the concatenation of `parts`.
pub fn fingerprint_parts(parts: &[&[u8]]) -> String {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h = OFFSET;
    for part in parts {
        for &b in *part {
            h = (h ^ u64::from(b)).wrapping_mul(PRIME);
        }
    }
    format!("fnv1a64:{h:016x}")
}

/// What an image-modality dynamics checkpoint records about the encoder its tokens came from:
/// enough to load it again, to check that the weights are the same ones, and to render
/// rollouts' frames as the training frames were.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderRecord {
    /// The weights file training used (absolute); the default when the checkpoint is loaded.
    pub weights: PathBuf,
    /// [`fingerprint`] of that file.
    pub fingerprint: String,
    /// The encoder's shape (ViT-S/14 at 224 px for `--dinov2`).
    pub config: Dinov2Config,
    /// The camera feature its frames are (`observation.images.static`).
    pub camera: String,
    /// That camera's square image side in the training data: rollouts render at it.
    pub image_size: usize,
}

/// DINOv2 loaded from a local weights file, frozen, counting the images it encodes (so that
/// callers and tests can see that cached tokens spared it work).
#[derive(Debug)]
pub struct PatchEncoder {
    dinov2: Dinov2,
    weights: PathBuf,
    fingerprint: String,
    images_encoded: AtomicU64,
}

impl PatchEncoder {
    /// ViT-S/14 at 224 px (DynaGuide's `dinov2_vits14`) from `path`, in torch-hub or Hugging
    /// Face naming. A missing file is [`disco_nn::Dinov2LoadError::NotFound`]'s error, which
    /// says where to put it. The encoder computes on `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        Self::load_with(path, &Dinov2Config::vit_small(), device)
    }

    /// [`load`](Self::load) for an encoder of shape `config` (tests use tiny ones).
    pub fn load_with(path: &Path, config: &Dinov2Config, device: &Device) -> Result<Self> {
        let dinov2 = Dinov2::load_with(path, config, None, device)?;
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let weights = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        Ok(Self {
            dinov2,
            weights,
            fingerprint: fingerprint(&bytes),
            images_encoded: AtomicU64::new(0),
        })
    }

    /// The encoder `record` describes, from `weights` if given, else from the file it names;
    /// fails when those weights are not the recorded ones (`checkpoint` is named in the error).
    pub fn from_record(
        record: &EncoderRecord,
        weights: Option<&Path>,
        checkpoint: &Path,
        device: &Device,
    ) -> Result<Self> {
        let path = weights.unwrap_or(&record.weights);
        let encoder = Self::load_with(path, &record.config, device)
            .with_context(|| format!("the DINOv2 encoder of {}", checkpoint.display()))?;
        if encoder.fingerprint != record.fingerprint {
            bail!(
                "{}: these DINOv2 weights ({}) are not the ones {} was trained with ({}, {})",
                path.display(),
                encoder.fingerprint,
                checkpoint.display(),
                record.fingerprint,
                record.weights.display()
            );
        }
        Ok(encoder)
    }

    /// The record of this encoder for a checkpoint trained on `camera` frames of side
    /// `image_size`.
    pub fn record(&self, camera: &str, image_size: usize) -> EncoderRecord {
        EncoderRecord {
            weights: self.weights.clone(),
            fingerprint: self.fingerprint.clone(),
            config: self.dinov2.config().clone(),
            camera: camera.to_string(),
            image_size,
        }
    }

    /// The weights file (absolute).
    pub fn weights(&self) -> &Path {
        &self.weights
    }

    /// [`fingerprint`] of the weights file.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Patch tokens per image (256 for ViT-S/14 at 224 px).
    pub fn patches(&self) -> usize {
        self.dinov2.config().num_patches()
    }

    /// Token width (384 for ViT-S).
    pub fn width(&self) -> usize {
        self.dinov2.config().width
    }

    /// The final-normed patch tokens `[B, patches, width]` (on the run's compute device, no
    /// autodiff) of RGB `u8` images `height × width × 3`, preprocessed as the reference (resize
    /// to the encoder's input side, ImageNet normalisation): one batched forward pass.
    pub fn encode(&self, images: &[&[u8]], height: usize, width: usize) -> Tensor<3> {
        self.images_encoded
            .fetch_add(images.len() as u64, Ordering::Relaxed);
        self.dinov2.encode_images(images, height, width)
    }

    /// Images encoded since this encoder was loaded.
    pub fn images_encoded(&self) -> u64 {
        self.images_encoded.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprints_are_fnv1a_and_split_invariant() {
        // FNV-1a 64 of "a" (the published test vector).
        assert_eq!(fingerprint(b"a"), "fnv1a64:af63dc4c8601ec8c");
        assert_eq!(fingerprint_parts(&[b"ab", b"c"]), fingerprint(b"abc"));
        assert_ne!(fingerprint(b"abc"), fingerprint(b"abd"));
    }
}
