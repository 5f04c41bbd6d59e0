//! `Downsample1d` and `Upsample1d`: the U-Net's change of temporal resolution.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::PaddingConfig1d;
use burn::tensor::{Device, Tensor};

use crate::keys::{join_key, KeyMapper, KeyedModule};

/// `Conv1d(d, d, 3, stride 2, padding 1)`: length L → ⌈L/2⌉. Key: `conv.{weight,bias}`.
#[derive(Module, Debug)]
pub struct Downsample1d {
    conv: Conv1d,
}

impl Downsample1d {
    /// A downsampler over `channels` channels, PyTorch's default initialisation.
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(channels, channels, 3)
                .with_stride(2)
                .with_padding(PaddingConfig1d::Explicit(1, 1))
                .init(device),
        }
    }

    /// `[B, C, L]` → `[B, C, ⌈L/2⌉]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

impl KeyedModule for Downsample1d {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.conv = self.conv.map_keys(&join_key(prefix, "conv"), mapper);
        self
    }
}

/// `ConvTranspose1d(d, d, 4, stride 2, padding 1)`: length L → 2L. Key: `conv.{weight,bias}`,
/// the weight as `[in, out, 4]`.
#[derive(Module, Debug)]
pub struct Upsample1d {
    conv: ConvTranspose1d,
}

impl Upsample1d {
    /// An upsampler over `channels` channels, PyTorch's default initialisation.
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: ConvTranspose1dConfig::new([channels, channels], 4)
                .with_stride(2)
                .with_padding(1)
                .init(device),
        }
    }

    /// `[B, C, L]` → `[B, C, 2L]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

impl KeyedModule for Upsample1d {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.conv = self.conv.map_keys(&join_key(prefix, "conv"), mapper);
        self
    }
}
