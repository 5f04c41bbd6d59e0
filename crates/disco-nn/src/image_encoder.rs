//! The policy's per-camera image encoder, trained from scratch with the policy: the reference's
//! robomimic `VisualCore` (DynaGuide's `diffusion_policy_image_calvin_ddim.json`, as
//! diffusion_policy's hybrid image policy) followed by the `ObservationEncoder`'s ReLU:
//!
//! ```text
//! image [B, 3, H, W] in [0, 1]
//!   → ResNet18 trunk, GroupNorm(C/16)     [B, 512, ⌈H/32⌉, ⌈W/32⌉]   (crate::resnet)
//!   → SpatialSoftmax, 32 keypoints        [B, 32, 2]                  (crate::spatial_softmax)
//!   → flatten → Linear(64, 64) → ReLU     [B, 64]
//! ```
//!
//! **Input.** As DynaGuide's robomimic: RGB scaled to [0, 1] (`process_frame`: `/ 255`, HWC →
//! CHW; [`rgb_to_unit`]), no ImageNet normalisation, and no crop or resize
//! (`obs_randomizer_class = null`), so each camera keeps its own size (static 200 × 200 → a 7 × 7
//! keypoint grid, gripper 84 × 84 → 3 × 3) and has its own encoder. diffusion_policy's own
//! hybrid configs instead random-crop (76 of 84) and map images to [−1, 1]; a caller that wants
//! that crops and rescales before [`ImageEncoder::forward`] and configures the cropped size.
//!
//! **Keys.** `backbone.` + torchvision's `resnet18` names (`backbone.conv1.weight`,
//! `backbone.layer1.0.bn1.weight`, …), `pool.nets.{weight,bias}` (robomimic's SpatialSoftmax
//! convolution) and `linear.{weight,bias}`. A robomimic `VisualCore` state dict maps onto these
//! by renaming its `backbone.nets.{0,1,4,5,6,7}` to `backbone.{conv1,bn1,layer1,…,layer4}` and
//! `nets.3` to `linear`, after dropping its aliases (`nets.0.*`, `nets.1.*`) and buffers
//! (`pool.pos_x`, `pool.pos_y`, `pool.temperature`).

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::WeightsError;
use crate::keys::{join_key, keyed_tensors, load_keyed, KeyMapper, KeyNaming, KeyedModule};
use crate::resnet::{ResNet18, ResNet18Config, RESNET18_STAGE_CHANNELS};
use crate::spatial_softmax::{SpatialSoftmax, SpatialSoftmaxConfig};
use crate::tensor_map::TensorMap;

/// Configuration of an [`ImageEncoder`] for one camera; the defaults are the reference's.
#[derive(Config, Debug, PartialEq)]
pub struct ImageEncoderConfig {
    /// Image height in pixels. Sides under 33 px leave a single keypoint cell along that axis
    /// (a 1 × 1 map makes every keypoint the constant (−1, −1), which carries no information).
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Image channels (3: RGB).
    #[config(default = 3)]
    pub channels_in: usize,
    /// SpatialSoftmax keypoints; the linear layer sees `2 · num_kp` values.
    #[config(default = 32)]
    pub num_kp: usize,
    /// Width of the output feature.
    #[config(default = 64)]
    pub feature_dim: usize,
    /// Channels per GroupNorm group in the trunk (16: `GroupNorm(C // 16, C)`).
    #[config(default = 16)]
    pub features_per_group: usize,
    /// SpatialSoftmax temperature (fixed).
    #[config(default = 1.0)]
    pub temperature: f64,
}

impl ImageEncoderConfig {
    /// The side lengths `[h, w]` of the trunk's feature map, on which the keypoints live.
    pub fn feature_map_size(&self) -> [usize; 2] {
        [
            ResNet18Config::output_side(self.height),
            ResNet18Config::output_side(self.width),
        ]
    }

    /// A freshly initialised encoder: torchvision's initialisation in the trunk, PyTorch's
    /// defaults for the keypoint convolution and the linear layer, drawn from the device's RNG
    /// when first used (see `Device::seed`).
    ///
    /// # Panics
    /// If a size is zero or `features_per_group` does not divide 64.
    pub fn init(&self, device: &Device) -> ImageEncoder {
        assert!(
            self.height > 0 && self.width > 0 && self.feature_dim > 0,
            "ImageEncoder: every size must be positive: {self:?}"
        );
        let [h, w] = self.feature_map_size();
        let trunk_channels = RESNET18_STAGE_CHANNELS[3];
        ImageEncoder {
            backbone: ResNet18Config::new()
                .with_channels_in(self.channels_in)
                .with_features_per_group(self.features_per_group)
                .init(device),
            pool: SpatialSoftmaxConfig::new(trunk_channels, h, w)
                .with_num_kp(self.num_kp)
                .with_temperature(self.temperature)
                .init(device),
            linear: LinearConfig::new(2 * self.num_kp, self.feature_dim).init(device),
            config: self.clone(),
        }
    }
}

/// One camera's encoder: `[B, C, H, W]` images in [0, 1] → `[B, feature_dim]` features. See the
/// module docs (in its source).
#[derive(Module, Debug)]
pub struct ImageEncoder {
    backbone: ResNet18,
    pool: SpatialSoftmax,
    linear: Linear,
    #[module(skip)]
    config: ImageEncoderConfig,
}

impl ImageEncoder {
    /// An encoder with `config`'s shape and the weights in `tensors`, each looked up as
    /// `prefix` + its key (see [`load_keyed`] for the strictness rules).
    pub fn from_tensors(
        config: &ImageEncoderConfig,
        tensors: &TensorMap,
        prefix: &str,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        // Parameters are lazy, so the random initialisation is never drawn.
        load_keyed(config.init(device), tensors, prefix, KeyNaming::Original)
    }

    /// The weights on the host in PyTorch layout, each under `prefix` + its key.
    pub fn to_tensors(&self, prefix: &str) -> TensorMap {
        keyed_tensors(self, prefix)
    }

    /// The configuration this encoder was built with.
    pub fn config(&self) -> &ImageEncoderConfig {
        &self.config
    }

    /// The trunk (for its GroupNorm layout and feature maps).
    pub fn backbone(&self) -> &ResNet18 {
        &self.backbone
    }

    /// The features `[B, feature_dim]` of images `[B, C, H, W]` scaled to [0, 1].
    ///
    /// # Panics
    /// If the images are not `channels_in × height × width`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let c = &self.config;
        let [b, channels, h, w] = images.dims();
        assert_eq!(
            [channels, h, w],
            [c.channels_in, c.height, c.width],
            "ImageEncoder: images must be [B, {}, {}, {}]",
            c.channels_in,
            c.height,
            c.width
        );
        let keypoints = self.pool.forward(self.backbone.forward(images));
        relu(self.linear.forward(keypoints.reshape([b, 2 * c.num_kp])))
    }
}

impl KeyedModule for ImageEncoder {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.backbone = self
            .backbone
            .map_keys(&join_key(prefix, "backbone"), mapper);
        self.pool = self.pool.map_keys(&join_key(prefix, "pool"), mapper);
        self.linear = self.linear.map_keys(&join_key(prefix, "linear"), mapper);
        self
    }
}

/// RGB `u8` images `height × width × 3` (row-major, channels last) → `[B, 3, height, width]`
/// in [0, 1], robomimic's `process_frame` (`/ 255`, HWC → CHW): the encoder's input.
///
/// # Panics
/// If an image does not have `height · width · 3` bytes.
pub fn rgb_to_unit(images: &[&[u8]], height: usize, width: usize, device: &Device) -> Tensor<4> {
    let plane = height * width;
    let mut data = Vec::with_capacity(images.len() * 3 * plane);
    for image in images {
        assert_eq!(
            image.len(),
            plane * 3,
            "rgb_to_unit: {} bytes for a {height}×{width} RGB image",
            image.len()
        );
        for c in 0..3 {
            data.extend((0..plane).map(|i| f32::from(image[i * 3 + c]) / 255.0));
        }
    }
    Tensor::from_data(
        TensorData::new(data, [images.len(), 3, height, width]),
        device,
    )
}

#[cfg(test)]
mod tests {
    use burn::module::Module;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::test_util::{assert_close, values};

    fn random_images(batch: usize, h: usize, w: usize, seed: u64, device: &Device) -> Tensor<4> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..batch * 3 * h * w)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        Tensor::from_data(TensorData::new(v, [batch, 3, h, w]), device)
    }

    #[test]
    fn image_encoder_gives_64_features_per_camera() {
        let device = Device::flex();
        // The gripper camera's 84 × 84 (a 3 × 3 keypoint grid) and a configured smaller,
        // non-square size (2 × 3), which would trip the SpatialSoftmax's size check if height
        // and width were swapped anywhere.
        for (h, w, map) in [(84, 84, [3, 3]), (40, 72, [2, 3])] {
            let config = ImageEncoderConfig::new(h, w);
            assert_eq!(config.feature_map_size(), map);
            let encoder = config.init(&device);
            let features = encoder.forward(random_images(2, h, w, 1, &device));
            assert_eq!(features.dims(), [2, 64]);
            let v = values(features);
            assert!(v.iter().all(|x| x.is_finite() && *x >= 0.0), "ReLU output");
        }
    }

    /// The gradient norms of the trunk's first convolution and first norm (γ) for a fixed
    /// projection of the features of random `side × side` images.
    fn first_layer_gradient_norms(side: usize) -> (f32, f32) {
        let device = Device::flex().autodiff();
        device.seed(3);
        let encoder = ImageEncoderConfig::new(side, side).init(&device);
        let features = encoder.forward(random_images(2, side, side, 2, &device));
        let n = features.shape().num_elements();
        let weights: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0).collect();
        let weights = Tensor::from_data(TensorData::new(weights, [2, 64]), &device);
        let grads = (features * weights).sum().backward();
        let l2 = |v: Vec<f32>| {
            assert!(v.iter().all(|x| x.is_finite()));
            v.iter().map(|x| x * x).sum::<f32>().sqrt()
        };
        let conv1 = encoder
            .backbone
            .conv1
            .weight
            .grad(&grads)
            .expect("conv1 grad");
        assert_eq!(conv1.dims(), [7, 7, 3, 64]);
        let gamma = encoder.backbone.bn1.gamma.as_ref().expect("affine");
        let bn1 = gamma.grad(&grads).expect("bn1 grad");
        (l2(values(conv1)), l2(values(bn1)))
    }

    /// On an autodiff device a loss on the features reaches the trunk's first convolution and
    /// norm. Only from 33 px up: below, the keypoint map is 1 × 1, its only keypoint is the
    /// constant (−1, −1), and the softmax passes no gradient back (the reference trunk would not
    /// learn either).
    #[test]
    fn image_encoder_gradient_reaches_the_first_conv() {
        let (conv1, bn1) = first_layer_gradient_norms(64);
        assert!(conv1 > 1e-6 && bn1 > 1e-6, "gradient norms {conv1}, {bn1}");
        assert_eq!(first_layer_gradient_norms(32), (0.0, 0.0));
    }

    /// Saved under their keys to a safetensors file and loaded into a differently seeded
    /// encoder, the weights give bit-identical features; the loader is strict about shapes.
    #[test]
    fn image_encoder_key_round_trip_reproduces_outputs() {
        let device = Device::flex();
        let config = ImageEncoderConfig::new(64, 48);
        device.seed(11);
        let encoder = config.init(&device);
        let images = random_images(2, 64, 48, 4, &device);
        let expected = values(encoder.forward(images.clone()));

        let tensors = encoder.to_tensors("rgb.static.");
        // 60 trunk tensors (torchvision's 62 less `fc`), the keypoint conv's 2, the linear's 2.
        assert_eq!(tensors.len(), 64);
        let shape = |k: &str| {
            tensors
                .get(k)
                .unwrap_or_else(|| panic!("{k}"))
                .shape
                .clone()
        };
        assert_eq!(shape("rgb.static.backbone.conv1.weight"), [64, 3, 7, 7]);
        assert_eq!(shape("rgb.static.backbone.layer1.0.bn1.bias"), [64]);
        assert_eq!(shape("rgb.static.pool.nets.weight"), [32, 512, 1, 1]);
        assert_eq!(shape("rgb.static.linear.weight"), [64, 64]);

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("encoder.safetensors");
        tensors.write(&path, None).unwrap();
        let read = TensorMap::read(&path).unwrap();
        assert_eq!(read, tensors);

        device.seed(12);
        let fresh = config.init(&device);
        assert_ne!(values(fresh.forward(images.clone())), expected);
        let loaded = ImageEncoder::from_tensors(&config, &read, "rgb.static.", &device).unwrap();
        assert_eq!(values(loaded.forward(images)), expected);
        assert_eq!(loaded.to_tensors("rgb.static."), tensors);

        let fewer_keypoints = config.clone().with_num_kp(16);
        let err = ImageEncoder::from_tensors(&fewer_keypoints, &read, "rgb.static.", &device)
            .unwrap_err()
            .to_string();
        assert!(err.contains("rgb.static.pool.nets.weight"), "{err}");
        assert!(err.contains("rgb.static.linear.weight"), "{err}");
    }

    /// The autodiff-free copy (`valid`) computes the same features (to rounding: the two
    /// backends' kernels sum in different orders): the constant keypoint grid moves with the
    /// module.
    #[test]
    fn image_encoder_valid_copy_matches() {
        let device = Device::flex().autodiff();
        let encoder = ImageEncoderConfig::new(40, 40).init(&device);
        let images = random_images(1, 40, 40, 5, &device);
        let trained = values(encoder.forward(images.clone()));
        let valid = encoder.valid();
        assert_close("valid()", values(valid.forward(images.inner())), trained);
    }

    #[test]
    fn rgb_to_unit_is_channels_first_over_255() {
        // One 1 × 2 image: pixel (0, 0) = (255, 0, 51), pixel (0, 1) = (0, 102, 255).
        let image: [u8; 6] = [255, 0, 51, 0, 102, 255];
        let x = rgb_to_unit(&[&image], 1, 2, &Device::flex());
        assert_eq!(x.dims(), [1, 3, 1, 2]);
        assert_eq!(values(x), [1.0, 0.0, 0.0, 0.4, 0.2, 1.0]);
    }
}
