//! `Downsample1d` and `Upsample1d`: the U-Net's change of temporal resolution.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::channels_last::ChannelsLastConv1d;
use crate::keys::{join_key, KeyMapper, KeyedModule};

/// `Conv1d(d, d, 3, stride 2, padding 1)`: length L → ⌈L/2⌉. Key: `conv.{weight,bias}`.
#[derive(Module, Debug)]
pub struct Downsample1d {
    conv: ChannelsLastConv1d,
}

impl Downsample1d {
    /// A downsampler over `channels` channels, PyTorch's default initialisation.
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: ChannelsLastConv1d::new(channels, channels, 3, 2, 1, device),
        }
    }

    /// `[B, L, C]` → `[B, ⌈L/2⌉, C]` (channels last).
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
    conv: ChannelsLastConv1d,
}

impl Upsample1d {
    /// An upsampler over `channels` channels, PyTorch's default initialisation.
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: ChannelsLastConv1d::transposed(channels, channels, 4, 2, 1, device),
        }
    }

    /// `[B, L, C]` → `[B, 2L, C]` (channels last).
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
