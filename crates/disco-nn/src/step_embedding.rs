//! The diffusion-step encoder: a sinusoidal embedding of the timestep followed by an MLP.

use crate::mish::mish;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};

use crate::keys::{join_key, KeyMapper, KeyedModule};

/// The reference `SinusoidalPosEmb(dim)`: `[sin(t·f_0), …, sin(t·f_{h−1}), cos(t·f_0), …]` with
/// `h = dim/2` and `f_i = exp(−i·ln(10000)/(h−1))` — all the sines first, then all the cosines.
#[derive(Module, Debug)]
pub struct SinusoidalPosEmb {
    /// The `h` frequencies, computed as PyTorch does (`arange(h) * -(ln 10000/(h−1))` in f32,
    /// then `exp` in f32) so the embedding matches to the last bits.
    #[module(skip)]
    freqs: Vec<f32>,
}

impl SinusoidalPosEmb {
    /// An embedding of width `dim`.
    ///
    /// # Panics
    /// If `dim` is odd or below 4 (the reference divides by `dim/2 − 1`).
    pub fn new(dim: usize) -> Self {
        assert!(
            dim.is_multiple_of(2) && dim >= 4,
            "SinusoidalPosEmb: dim must be even and ≥ 4, got {dim}"
        );
        let half = dim / 2;
        let step = -((10000f64).ln() / (half - 1) as f64) as f32;
        let freqs = (0..half).map(|i| (i as f32 * step).exp()).collect();
        Self { freqs }
    }

    /// `t`: `[B]` timesteps (as floats) → `[B, dim]`.
    pub fn forward(&self, t: Tensor<1>) -> Tensor<2> {
        let half = self.freqs.len();
        let freqs =
            Tensor::<2>::from_data(TensorData::new(self.freqs.clone(), [1, half]), &t.device());
        let e = t.unsqueeze_dim::<2>(1) * freqs;
        Tensor::cat(vec![e.clone().sin(), e.cos()], 1)
    }
}

/// `Sequential(SinusoidalPosEmb(d), Linear(d, 4d), Mish(), Linear(4d, d))`.
///
/// Keys: `1.{weight,bias}` and `3.{weight,bias}` (the Sequential indices).
#[derive(Module, Debug)]
pub struct DiffusionStepEncoder {
    pos_emb: SinusoidalPosEmb,
    linear1: Linear,
    linear2: Linear,
}

impl DiffusionStepEncoder {
    /// An encoder of width `dim`, PyTorch's default initialisation.
    pub fn new(dim: usize, device: &Device) -> Self {
        Self {
            pos_emb: SinusoidalPosEmb::new(dim),
            linear1: LinearConfig::new(dim, 4 * dim).init(device),
            linear2: LinearConfig::new(4 * dim, dim).init(device),
        }
    }

    /// `t`: `[B]` timesteps → `[B, dim]`.
    pub fn forward(&self, t: Tensor<1>) -> Tensor<2> {
        self.linear2
            .forward(mish(self.linear1.forward(self.pos_emb.forward(t))))
    }
}

impl KeyedModule for DiffusionStepEncoder {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.linear1 = self.linear1.map_keys(&join_key(prefix, "1"), mapper);
        self.linear2 = self.linear2.map_keys(&join_key(prefix, "3"), mapper);
        self
    }
}
