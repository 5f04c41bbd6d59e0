//! `ConditionalUnet1D`: the diffusion policy's noise-prediction network, weight-compatible with
//! the reference (`diffusion_policy/model/diffusion/conditional_unet1d.py`).

use crate::mish::mish;
use burn::config::Config;
use burn::module::Module;
use burn::tensor::{DType, Device, Tensor};

use crate::channels_last::ChannelsLastConv1d;
use crate::conv1d_block::{Conv1dBlock, Conv1dBlockConfig};
use crate::error::WeightsError;
use crate::keys::{join_key, keyed_tensors, load_keyed, KeyMapper, KeyNaming, KeyedModule};
use crate::resample::{Downsample1d, Upsample1d};
use crate::residual_block::{ConditionalResidualBlock1D, ConditionalResidualBlock1DConfig};
use crate::step_embedding::DiffusionStepEncoder;
use crate::tensor_map::TensorMap;
use crate::weight_precision::{with_kernel_precision, WeightPrecision};

/// Configuration of a [`ConditionalUnet1D`]. Field names and defaults are the reference
/// constructor's, so the reference's model kwargs (and our checkpoint sidecars) deserialise
/// into it as they are. The shipped lowdim config overrides the defaults with kernel 5 and
/// `cond_predict_scale = true`.
#[derive(Config, Debug, PartialEq)]
pub struct ConditionalUnet1DConfig {
    /// Channels of the denoised sample (the action dimension for a global-cond policy).
    pub input_dim: usize,
    /// Width of the global condition (0: none).
    pub global_cond_dim: usize,
    /// Width of the diffusion-step embedding.
    #[config(default = 256)]
    pub diffusion_step_embed_dim: usize,
    /// Channels per level; the horizon must be divisible by `2^(levels − 1)`.
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    /// Kernel size of every conv block.
    #[config(default = 3)]
    pub kernel_size: usize,
    /// GroupNorm groups of the residual blocks (the final conv block always uses 8, as the
    /// reference does).
    #[config(default = 8)]
    pub n_groups: usize,
    /// FiLM conditioning (scale and bias) instead of a bias only.
    #[config(default = false)]
    pub cond_predict_scale: bool,
}

/// The reference never passes `n_groups` to the final conv block, so it keeps the default.
const FINAL_BLOCK_GROUPS: usize = 8;

impl ConditionalUnet1DConfig {
    /// A freshly initialised network (PyTorch's default initialisation, drawn from the device's
    /// RNG when first used: see `Device::seed`).
    ///
    /// # Panics
    /// If `down_dims` is empty, a GroupNorm's channels are not divisible by its groups, or the
    /// step-embedding width is odd.
    pub fn init(&self, device: &Device) -> ConditionalUnet1D {
        assert!(
            !self.down_dims.is_empty(),
            "ConditionalUnet1D: down_dims is empty"
        );
        let cond_dim = self.diffusion_step_embed_dim + self.global_cond_dim;
        let res = |cin: usize, cout: usize| {
            ConditionalResidualBlock1DConfig::new(cin, cout, cond_dim)
                .with_kernel_size(self.kernel_size)
                .with_n_groups(self.n_groups)
                .with_cond_predict_scale(self.cond_predict_scale)
                .init(device)
        };
        let mut dims = vec![self.input_dim];
        dims.extend(&self.down_dims);
        let levels = self.down_dims.len();
        let down = (0..levels)
            .map(|i| {
                let (din, dout) = (dims[i], dims[i + 1]);
                DownLevel {
                    res1: res(din, dout),
                    res2: res(dout, dout),
                    downsample: (i + 1 < levels).then(|| Downsample1d::new(dout, device)),
                }
            })
            .collect();
        let dmid = *self.down_dims.last().expect("non-empty");
        let mid = vec![res(dmid, dmid), res(dmid, dmid)];
        // Reference: `for ind, (din, dout) in enumerate(reversed(in_out[1:]))`, and the
        // `is_last` test there never fires, so every up level upsamples (diffusion_policy #86,
        // kept for checkpoint compatibility).
        let up = (1..levels)
            .rev()
            .map(|i| {
                let (din, dout) = (dims[i], dims[i + 1]);
                UpLevel {
                    res1: res(2 * dout, din),
                    res2: res(din, din),
                    upsample: Upsample1d::new(din, device),
                }
            })
            .collect();
        let d0 = self.down_dims[0];
        ConditionalUnet1D {
            step_encoder: DiffusionStepEncoder::new(self.diffusion_step_embed_dim, device),
            down,
            mid,
            up,
            final_block: Conv1dBlockConfig::new(d0, d0, self.kernel_size)
                .with_n_groups(FINAL_BLOCK_GROUPS)
                .init(device),
            final_conv: ChannelsLastConv1d::new(d0, self.input_dim, 1, 1, 0, device),
            config: self.clone(),
        }
    }
}

/// One level of the encoder: two residual blocks, then a stride-2 conv except at the last level.
#[derive(Module, Debug)]
struct DownLevel {
    res1: ConditionalResidualBlock1D,
    res2: ConditionalResidualBlock1D,
    downsample: Option<Downsample1d>,
}

/// One level of the decoder: two residual blocks on `[x, skip]`, then a transposed conv.
#[derive(Module, Debug)]
struct UpLevel {
    res1: ConditionalResidualBlock1D,
    res2: ConditionalResidualBlock1D,
    upsample: Upsample1d,
}

/// The 1-D temporal U-Net over action sequences, conditioned on the diffusion step and a
/// global condition (the flattened observations).
///
/// Forward order, as the reference: step embedding, `g = [step_emb, global_cond]`; down levels
/// push their output before downsampling; two mid blocks; each up level concatenates
/// `[x, skip]` (x first) along channels, with the skips popped from the deepest, so the
/// full-resolution skip `h[0]` is never used; final Conv1dBlock and 1×1 conv. Local
/// conditioning is not supported (DiSCo's policies condition globally).
#[derive(Module, Debug)]
pub struct ConditionalUnet1D {
    step_encoder: DiffusionStepEncoder,
    down: Vec<DownLevel>,
    mid: Vec<ConditionalResidualBlock1D>,
    up: Vec<UpLevel>,
    final_block: Conv1dBlock,
    final_conv: ChannelsLastConv1d,
    #[module(skip)]
    config: ConditionalUnet1DConfig,
}

impl ConditionalUnet1D {
    /// A network with `config`'s shape and the weights in `tensors`, each looked up as
    /// `prefix` + its key in `naming` (see [`load_keyed`] for the strictness rules).
    pub fn from_tensors(
        config: &ConditionalUnet1DConfig,
        tensors: &TensorMap,
        prefix: &str,
        naming: KeyNaming,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        // Parameters are lazy, so the random initialisation is never computed.
        load_keyed(config.init(device), tensors, prefix, naming)
    }

    /// The weights on the host, in the original naming under `prefix` (empty for a bare
    /// U-Net file, `"model."` to match the reference policy's state dict).
    pub fn to_tensors(&self, prefix: &str) -> TensorMap {
        keyed_tensors(self, prefix)
    }

    /// This network with its convolution kernels stored in `precision` (for sampling: see
    /// [`WeightPrecision`]) where it computes on the CPU (Flex); on another device the kernels
    /// stay f32. Back to f32, the kernels keep their rounded values.
    pub fn with_weight_precision(self, precision: WeightPrecision) -> Self {
        with_kernel_precision(self, precision)
    }

    /// How the convolution kernels are stored ([`Self::with_weight_precision`]).
    pub fn weight_precision(&self) -> WeightPrecision {
        if self.final_conv.weight.val().dtype() == DType::BF16 {
            WeightPrecision::Bf16
        } else {
            WeightPrecision::F32
        }
    }

    /// The configuration this network was built with.
    pub fn config(&self) -> &ConditionalUnet1DConfig {
        &self.config
    }

    /// Predicts the noise.
    ///
    /// - `sample`: `[B, T, input_dim]` noisy actions (T divisible by `2^(levels − 1)`).
    /// - `timesteps`: `[B]` diffusion steps as floats, or `[1]` for one step for the whole batch.
    /// - `global_cond`: `[B, global_cond_dim]`, required iff `global_cond_dim > 0`.
    ///
    /// Returns `[B, T, input_dim]`. Differentiable in every input: give `sample` autodiff and
    /// `require_grad` for DynaGuide's ∇ w.r.t. the noisy sample; a module from `.valid()` then
    /// acts as a constant and records no parameter gradients.
    ///
    /// # Panics
    /// On shapes that contradict the configuration.
    pub fn forward(
        &self,
        sample: Tensor<3>,
        timesteps: Tensor<1>,
        global_cond: Option<Tensor<2>>,
    ) -> Tensor<3> {
        let [batch, horizon, dim] = sample.dims();
        let cfg = &self.config;
        assert_eq!(
            dim, cfg.input_dim,
            "ConditionalUnet1D: sample has {dim} channels, config {}",
            cfg.input_dim
        );
        let factor = 1 << (cfg.down_dims.len() - 1);
        assert!(
            horizon % factor == 0,
            "ConditionalUnet1D: horizon {horizon} is not divisible by {factor} (2^(levels − 1))"
        );
        let timesteps = match timesteps.dims()[0] {
            1 if batch > 1 => timesteps.expand([batch]),
            n => {
                assert_eq!(
                    n, batch,
                    "ConditionalUnet1D: {n} timesteps for a batch of {batch}"
                );
                timesteps
            }
        };
        let mut g = self.step_encoder.forward(timesteps);
        match global_cond {
            Some(gc) => {
                assert_eq!(
                    gc.dims(),
                    [batch, cfg.global_cond_dim],
                    "ConditionalUnet1D: global_cond shape"
                );
                g = Tensor::cat(vec![g, gc], 1);
            }
            None => assert_eq!(
                cfg.global_cond_dim, 0,
                "ConditionalUnet1D: global_cond missing"
            ),
        }
        // Every cond encoder starts with the same Mish of the same g.
        let g = mish(g);

        // Channels last throughout (see `crate::channels_last`): `[B, T, C]` needs no
        // transposes.
        let mut x = sample;
        let mut skips = Vec::with_capacity(self.down.len());
        for (i, level) in self.down.iter().enumerate() {
            x = level.res1.forward(x, g.clone());
            x = level.res2.forward(x, g.clone());
            // h[0] is pushed by the reference but never popped: don't keep it alive.
            if i > 0 {
                skips.push(x.clone());
            }
            if let Some(down) = &level.downsample {
                x = down.forward(x);
            }
        }
        for block in &self.mid {
            x = block.forward(x, g.clone());
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per up level");
            x = Tensor::cat(vec![x, skip], 2);
            x = level.res1.forward(x, g.clone());
            x = level.res2.forward(x, g.clone());
            x = level.upsample.forward(x);
        }
        self.final_conv.forward(self.final_block.forward(x))
    }
}

impl KeyedModule for ConditionalUnet1D {
    /// Keys in the reference's registration order: mid, step encoder, up, down, final.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.mid = self
            .mid
            .into_iter()
            .enumerate()
            .map(|(i, b)| b.map_keys(&join_key(prefix, &format!("mid_modules.{i}")), mapper))
            .collect();
        self.step_encoder = self
            .step_encoder
            .map_keys(&join_key(prefix, "diffusion_step_encoder"), mapper);
        self.up = self
            .up
            .into_iter()
            .enumerate()
            .map(|(i, mut l)| {
                let p = join_key(prefix, &format!("up_modules.{i}"));
                l.res1 = l.res1.map_keys(&join_key(&p, "0"), mapper);
                l.res2 = l.res2.map_keys(&join_key(&p, "1"), mapper);
                l.upsample = l.upsample.map_keys(&join_key(&p, "2"), mapper);
                l
            })
            .collect();
        self.down = self
            .down
            .into_iter()
            .enumerate()
            .map(|(i, mut l)| {
                let p = join_key(prefix, &format!("down_modules.{i}"));
                l.res1 = l.res1.map_keys(&join_key(&p, "0"), mapper);
                l.res2 = l.res2.map_keys(&join_key(&p, "1"), mapper);
                l.downsample = l.downsample.map(|d| d.map_keys(&join_key(&p, "2"), mapper));
                l
            })
            .collect();
        self.final_block = self
            .final_block
            .map_keys(&join_key(prefix, "final_conv.0"), mapper);
        self.final_conv = self
            .final_conv
            .map_keys(&join_key(prefix, "final_conv.1"), mapper);
        self
    }
}
