//! Spatial softmax keypoints (Finn et al., "Deep Spatial Autoencoders"), as robomimic's
//! `SpatialSoftmax` pooling layer of the reference's image encoder:
//!
//! ```text
//! a    = Conv2d(C → K, 1×1)(feature)                  [B, K, H, W]
//! p    = softmax(a / temperature) over the H·W cells  per keypoint
//! x_k  = Σ p · pos_x,   y_k = Σ p · pos_y             pos on meshgrid(linspace(−1, 1, W),
//!                                                                    linspace(−1, 1, H))
//! out  = [B, K, 2], each keypoint (x, y)
//! ```
//!
//! Only the reference's setting is built: a fixed temperature (`learnable_temperature=False`),
//! no keypoint noise (`noise_std=0`) and no variance output. robomimic keeps the grid and the
//! temperature as buffers (`pos_x`, `pos_y`, `temperature` in its state dict); here they follow
//! from the configuration, so only the 1×1 convolution (`nets.{weight,bias}`) is a keyed weight.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};

use crate::keys::{join_key, KeyMapper, KeyedModule};

/// NumPy's `linspace(-1, 1, n)` in `f64` (a single point is −1, as NumPy's start), rounded to
/// `f32` as robomimic's `torch.from_numpy(...).float()`.
fn linspace_unit(n: usize) -> Vec<f32> {
    if n == 1 {
        return vec![-1.0];
    }
    let step = 2.0 / (n - 1) as f64;
    (0..n)
        .map(|i| {
            if i == n - 1 {
                1.0
            } else {
                (i as f64 * step - 1.0) as f32
            }
        })
        .collect()
}

/// Configuration of a [`SpatialSoftmax`].
#[derive(Config, Debug, PartialEq)]
pub struct SpatialSoftmaxConfig {
    /// Channels of the input feature map.
    pub channels: usize,
    /// Height of the input feature map.
    pub height: usize,
    /// Width of the input feature map.
    pub width: usize,
    /// Keypoints (output channels of the 1×1 convolution).
    #[config(default = 32)]
    pub num_kp: usize,
    /// Softmax temperature (fixed).
    #[config(default = 1.0)]
    pub temperature: f64,
}

impl SpatialSoftmaxConfig {
    /// A layer whose 1×1 convolution has PyTorch's default `Conv2d` initialisation
    /// (`U(±1/√C)` weight and bias), drawn from the device's RNG when first used.
    ///
    /// # Panics
    /// If a size is zero or the temperature is not positive.
    pub fn init(&self, device: &Device) -> SpatialSoftmax {
        assert!(
            self.channels > 0 && self.height > 0 && self.width > 0 && self.num_kp > 0,
            "SpatialSoftmax: every size must be positive: {self:?}"
        );
        assert!(
            self.temperature > 0.0,
            "SpatialSoftmax: temperature {} is not positive",
            self.temperature
        );
        let (xs, ys) = (linspace_unit(self.width), linspace_unit(self.height));
        let grid: Vec<f32> = ys
            .iter()
            .flat_map(|&y| xs.iter().flat_map(move |&x| [x, y]))
            .collect();
        let cells = self.height * self.width;
        SpatialSoftmax {
            nets: Conv2dConfig::new([self.channels, self.num_kp], [1, 1]).init(device),
            positions: Tensor::from_data(TensorData::new(grid, [cells, 2]), device),
            height: self.height,
            width: self.width,
            temperature: self.temperature,
        }
    }
}

/// Spatial softmax over a `[B, C, H, W]` feature map: `[B, K, 2]` expected (x, y) keypoints in
/// [−1, 1] (x along the width, y along the height). See the module docs (in its source).
///
/// Key: `nets.{weight,bias}` (the 1×1 convolution, `[K, C, 1, 1]`), as robomimic.
#[derive(Module, Debug)]
pub struct SpatialSoftmax {
    nets: Conv2d,
    /// The (x, y) position of each row-major cell, `[H·W, 2]`: robomimic's `pos_x`, `pos_y`.
    positions: Tensor<2>,
    height: usize,
    width: usize,
    temperature: f64,
}

impl SpatialSoftmax {
    /// The keypoints `[B, K, 2]` of a feature map `[B, C, H, W]`.
    ///
    /// # Panics
    /// If the map's size is not the configured one.
    pub fn forward(&self, feature: Tensor<4>) -> Tensor<3> {
        let [b, _, h, w] = feature.dims();
        assert_eq!(
            [h, w],
            [self.height, self.width],
            "SpatialSoftmax: a {h}×{w} map for a layer built for {}×{}",
            self.height,
            self.width
        );
        let logits = self.nets.forward(feature);
        let k = logits.dims()[1];
        let attention = softmax(
            logits.reshape([b * k, h * w]).div_scalar(self.temperature),
            1,
        );
        attention.matmul(self.positions.clone()).reshape([b, k, 2])
    }
}

impl KeyedModule for SpatialSoftmax {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.nets = self.nets.map_keys(&join_key(prefix, "nets"), mapper);
        self
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;

    use super::*;
    use crate::test_util::values;

    #[test]
    fn spatial_softmax_grid_is_numpys_linspace() {
        assert_eq!(linspace_unit(1), [-1.0]);
        assert_eq!(linspace_unit(2), [-1.0, 1.0]);
        assert_eq!(linspace_unit(3), [-1.0, 0.0, 1.0]);
        assert_eq!(linspace_unit(5), [-1.0, -0.5, 0.0, 0.5, 1.0]);
    }

    /// Two channels passed through unchanged (identity 1×1 convolution), each with one sharp
    /// peak per image at a different cell of a 5 × 7 map: every keypoint is that cell's
    /// normalised (x, y), in (batch, keypoint) order.
    #[test]
    fn spatial_softmax_keypoint_lands_on_a_single_peak() {
        let device = Device::flex();
        let (h, w) = (5, 7);
        let mut layer = SpatialSoftmaxConfig::new(2, h, w)
            .with_num_kp(2)
            .init(&device);
        let identity = TensorData::new(vec![1.0f32, 0.0, 0.0, 1.0], [2, 2, 1, 1]);
        layer.nets.weight = Param::from_tensor(Tensor::from_data(identity, &device));
        layer.nets.bias = Some(Param::from_tensor(Tensor::zeros([2], &device)));

        // (batch, channel) → peak at (row, column).
        let peaks = [[(3, 1), (0, 6)], [(4, 0), (2, 3)]];
        let mut map = vec![0.0f32; 2 * 2 * h * w];
        for (b, row) in peaks.iter().enumerate() {
            for (c, &(i, j)) in row.iter().enumerate() {
                map[((b * 2 + c) * h + i) * w + j] = 60.0;
            }
        }
        let feature = Tensor::from_data(TensorData::new(map, [2, 2, h, w]), &device);
        let keypoints = layer.forward(feature);
        assert_eq!(keypoints.dims(), [2, 2, 2]);

        let (xs, ys) = (linspace_unit(w), linspace_unit(h));
        let expected: Vec<f32> = peaks
            .iter()
            .flatten()
            .flat_map(|&(i, j)| [xs[j], ys[i]])
            .collect();
        assert_eq!(expected[..2], [-2.0 / 3.0, 0.5]);
        for (got, want) in values(keypoints).iter().zip(&expected) {
            assert!((got - want).abs() < 1e-6, "keypoints {got} vs {want}");
        }
    }

    /// A flat map spreads the attention evenly: the keypoint is the grid's centre, (0, 0).
    #[test]
    fn spatial_softmax_flat_map_gives_the_centre() {
        let device = Device::flex();
        let layer = SpatialSoftmaxConfig::new(4, 3, 6).init(&device);
        let keypoints = values(layer.forward(Tensor::ones([2, 4, 3, 6], &device)));
        assert_eq!(keypoints.len(), 2 * 32 * 2);
        assert!(keypoints.iter().all(|v| v.abs() < 1e-6), "{keypoints:?}");
    }
}
