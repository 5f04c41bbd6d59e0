//! `Conv1dBlock`: Conv1d → GroupNorm → Mish, the U-Net's basic unit.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig};
use burn::tensor::{Device, Tensor};

use crate::channels_last::{self, ChannelsLastConv1d};
use crate::keys::{join_key, KeyMapper, KeyedModule};

/// Configuration of a [`Conv1dBlock`].
#[derive(Config, Debug)]
pub struct Conv1dBlockConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Kernel size; the padding is `kernel_size / 2` so odd kernels keep the length.
    pub kernel_size: usize,
    /// GroupNorm groups (must divide `channels_out`).
    #[config(default = 8)]
    pub n_groups: usize,
}

impl Conv1dBlockConfig {
    /// A block with PyTorch's default initialisation (±1/√fan_in), GroupNorm affine = (1, 0).
    ///
    /// # Panics
    /// If `n_groups` does not divide `channels_out`.
    pub fn init(&self, device: &Device) -> Conv1dBlock {
        assert!(
            self.channels_out.is_multiple_of(self.n_groups),
            "GroupNorm: {} channels are not divisible into {} groups",
            self.channels_out,
            self.n_groups
        );
        let pad = self.kernel_size / 2;
        Conv1dBlock {
            conv: ChannelsLastConv1d::new(
                self.channels_in,
                self.channels_out,
                self.kernel_size,
                1,
                pad,
                device,
            ),
            norm: GroupNormConfig::new(self.n_groups, self.channels_out).init(device),
        }
    }
}

/// `nn.Sequential(Conv1d(in, out, k, padding=k//2), GroupNorm(n_groups, out), Mish())`.
///
/// Keys: `block.0.{weight,bias}` (conv), `block.1.{weight,bias}` (GroupNorm γ, β).
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    conv: ChannelsLastConv1d,
    norm: GroupNorm,
}

impl Conv1dBlock {
    /// `[B, T, C_in]` → `[B, T, C_out]` (channels last: see [`crate::channels_last`]).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        channels_last::group_norm_mish(self.conv.forward(x), &self.norm)
    }
}

impl KeyedModule for Conv1dBlock {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.conv = self.conv.map_keys(&join_key(prefix, "block.0"), mapper);
        self.norm = self.norm.map_keys(&join_key(prefix, "block.1"), mapper);
        self
    }
}
