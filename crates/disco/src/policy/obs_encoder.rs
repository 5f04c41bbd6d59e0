//! The image policy's observation encoder (the reference's robomimic `ObservationEncoder` in
//! `DiffusionUnetHybridImagePolicy`): per observation step, each camera's image through its own
//! [`ImageEncoder`], then the normalised low-dim row, concatenated; the steps of a history
//! flattened time-major into the U-Net's global condition. Trained from scratch, end to end
//! with the U-Net, and averaged by the same EMA.

use anyhow::{bail, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::Dataset;
use disco_nn::burn;
use disco_nn::keys::{join_key, KeyMapper};
use disco_nn::{ImageEncoder, KeyedModule};

use super::config::{PolicyCamera, PolicyConfig};

/// Prefix of the encoders' weights in both weight files, beside the U-Net's `model.`: camera
/// `c`'s encoder is under `obs_encoder.<c>.`.
pub const OBS_ENCODER_PREFIX: &str = "obs_encoder.";

/// One [`ImageEncoder`] per camera of an image policy, in the policy's camera order.
#[derive(Module, Debug)]
pub struct ObsEncoder {
    cameras: Vec<ImageEncoder>,
    #[module(skip)]
    names: Vec<String>,
}

impl ObsEncoder {
    /// Fresh encoders for `cameras` (drawn from the device's RNG when first used).
    pub fn init(cameras: &[PolicyCamera], device: &Device) -> Self {
        Self {
            cameras: cameras.iter().map(|c| c.encoder.init(device)).collect(),
            names: cameras.iter().map(|c| c.name.clone()).collect(),
        }
    }

    /// The U-Net's global condition `[batch, To · obs_dim]` of `batch` histories of To steps:
    /// `images[c]` holds camera `c`'s frames `[batch · To, 3, H, W]` in [0, 1] and `lowdim` the
    /// normalised low-dim rows `[batch · To, L]`, both history after history, oldest step first.
    pub fn condition(&self, images: Vec<Tensor<4>>, lowdim: Tensor<2>, batch: usize) -> Tensor<2> {
        let mut parts: Vec<Tensor<2>> = self
            .cameras
            .iter()
            .zip(images)
            .map(|(encoder, x)| encoder.forward(x))
            .collect();
        parts.push(lowdim);
        let steps = Tensor::cat(parts, 1);
        let [rows, width] = steps.dims();
        steps.reshape([batch, rows / batch * width])
    }
}

impl KeyedModule for ObsEncoder {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        let names = &self.names;
        self.cameras = self
            .cameras
            .into_iter()
            .zip(names)
            .map(|(encoder, name)| encoder.map_keys(&join_key(prefix, name), mapper))
            .collect();
        self
    }
}

/// Appends an 8-bit RGB image (row-major, channels last) as `[3, H, W]` values in [0, 1]
/// (robomimic's `process_frame`), as the encoders take it.
pub fn push_unit_chw(rgb: &[u8], out: &mut Vec<f32>) {
    for c in 0..3 {
        out.extend(rgb.iter().skip(c).step_by(3).map(|&v| f32::from(v) / 255.0));
    }
}

/// `[rows, 3, height, width]` images from their [`push_unit_chw`] values.
pub fn image_tensor(values: Vec<f32>, height: usize, width: usize, device: &Device) -> Tensor<4> {
    let rows = values.len() / (3 * height * width);
    Tensor::from_data(TensorData::new(values, [rows, 3, height, width]), device)
}

/// Frames decoded per read in [`read_camera_frames`].
const DECODE_BLOCK: usize = 1024;

/// Every frame of each camera's image feature in `dataset`, decoded: one buffer per camera of
/// `num_frames × H × W × 3` bytes. Fails in one line naming the dataset and the feature when the
/// dataset has no such camera or stores it at another size than the policy's encoder.
pub fn read_camera_frames(dataset: &Dataset, config: &PolicyConfig) -> Result<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    for c in config.modality.cameras() {
        let Some(size) = dataset
            .spec()
            .feature(&c.feature)
            .and_then(|f| f.image_size())
        else {
            bail!(
                "{}: no image feature `{}` for camera {:?} (record it with `disco play --camera {}`)",
                dataset.root().display(),
                c.feature,
                c.name,
                c.name
            );
        };
        if (size.height, size.width) != (c.encoder.height, c.encoder.width) {
            bail!(
                "{}: `{}` is {size}, the policy's {:?} encoder takes {}×{}",
                dataset.root().display(),
                c.feature,
                c.name,
                c.encoder.width,
                c.encoder.height
            );
        }
        let n = dataset.num_frames();
        let mut rgb = Vec::with_capacity(n * size.height * size.width * 3);
        // Decoded a block at a time, so the decoded copies never all coexist.
        for start in (0..n).step_by(DECODE_BLOCK) {
            for image in dataset.images(&c.feature, start..(start + DECODE_BLOCK).min(n))? {
                rgb.extend_from_slice(&image.rgb);
            }
        }
        out.push(rgb);
    }
    Ok(out)
}
