//! `ConditionalResidualBlock1D`: two conv blocks with FiLM (or additive) conditioning between
//! them and a residual path.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::channels_last::ChannelsLastConv1d;
use crate::conv1d_block::{Conv1dBlock, Conv1dBlockConfig};
use crate::keys::{join_key, KeyMapper, KeyedModule};

/// Configuration of a [`ConditionalResidualBlock1D`]; defaults are the reference's.
#[derive(Config, Debug)]
pub struct ConditionalResidualBlock1DConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Width of the condition vector (step embedding + global condition).
    pub cond_dim: usize,
    /// Kernel size of both conv blocks.
    #[config(default = 3)]
    pub kernel_size: usize,
    /// GroupNorm groups of both conv blocks.
    #[config(default = 8)]
    pub n_groups: usize,
    /// FiLM: the condition predicts a per-channel scale and bias (else only a bias).
    #[config(default = false)]
    pub cond_predict_scale: bool,
}

impl ConditionalResidualBlock1DConfig {
    /// A block with PyTorch's default initialisation.
    pub fn init(&self, device: &Device) -> ConditionalResidualBlock1D {
        let block = |cin| {
            Conv1dBlockConfig::new(cin, self.channels_out, self.kernel_size)
                .with_n_groups(self.n_groups)
                .init(device)
        };
        let cond_channels = if self.cond_predict_scale {
            2 * self.channels_out
        } else {
            self.channels_out
        };
        ConditionalResidualBlock1D {
            block1: block(self.channels_in),
            block2: block(self.channels_out),
            cond_linear: LinearConfig::new(self.cond_dim, cond_channels).init(device),
            residual_conv: (self.channels_in != self.channels_out).then(|| {
                ChannelsLastConv1d::new(self.channels_in, self.channels_out, 1, 1, 0, device)
            }),
            channels_out: self.channels_out,
            cond_predict_scale: self.cond_predict_scale,
        }
    }
}

/// The reference block:
/// ```text
/// h = blocks[0](x)
/// e = Linear(Mish(cond))                  # cond_encoder = Sequential(Mish, Linear, Rearrange)
/// h = e[:, :C]·h + e[:, C:]  if FiLM      # plain scale, not (1 + scale)
///     h + e                  otherwise
/// out = blocks[1](h) + residual_conv(x)   # 1×1 conv when C_in ≠ C_out, identity otherwise
/// ```
/// Keys: `blocks.{0,1}.block.{0,1}.*`, `cond_encoder.1.{weight,bias}`,
/// `residual_conv.{weight,bias}` (only when C_in ≠ C_out).
#[derive(Module, Debug)]
pub struct ConditionalResidualBlock1D {
    block1: Conv1dBlock,
    block2: Conv1dBlock,
    cond_linear: Linear,
    residual_conv: Option<ChannelsLastConv1d>,
    channels_out: usize,
    cond_predict_scale: bool,
}

impl ConditionalResidualBlock1D {
    /// `x`: `[B, T, C_in]` (channels last); `mish_cond`: `[B, cond_dim]`, the condition with
    /// Mish *already applied* — every block of a U-Net sees the same condition, so the U-Net
    /// applies the cond encoder's Mish once per forward instead of once per block. Returns
    /// `[B, T, C_out]`.
    pub fn forward(&self, x: Tensor<3>, mish_cond: Tensor<2>) -> Tensor<3> {
        let h = self.block1.forward(x.clone());
        let e = self.cond_linear.forward(mish_cond);
        let c = self.channels_out;
        let h = if self.cond_predict_scale {
            let scale = e.clone().narrow(1, 0, c).unsqueeze_dim::<3>(1);
            let bias = e.narrow(1, c, c).unsqueeze_dim::<3>(1);
            h * scale + bias
        } else {
            h + e.unsqueeze_dim::<3>(1)
        };
        let h = self.block2.forward(h);
        let residual = match &self.residual_conv {
            Some(conv) => conv.forward(x),
            None => x,
        };
        h + residual
    }
}

impl KeyedModule for ConditionalResidualBlock1D {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.block1 = self.block1.map_keys(&join_key(prefix, "blocks.0"), mapper);
        self.block2 = self.block2.map_keys(&join_key(prefix, "blocks.1"), mapper);
        self.cond_linear = self
            .cond_linear
            .map_keys(&join_key(prefix, "cond_encoder.1"), mapper);
        self.residual_conv = self
            .residual_conv
            .map(|c| c.map_keys(&join_key(prefix, "residual_conv"), mapper));
        self
    }
}
