//! Seeded, lazy parameter initialisation from host generators.
//!
//! burn draws initial weights from one process-wide generator, so two models initialised in
//! parallel threads interleave their draws. Here every parameter gets its own ChaCha8 stream
//! (the model's seed, stream = the parameter's creation index), drawn only when the parameter
//! is first used: a model's initial weights depend on its seed alone, and a model built only
//! to be overwritten by a checkpoint never draws at all.

use burn::module::{Param, ParamId};
use burn::nn::Linear;
use burn::tensor::{Device, Shape, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// How a parameter's initial values are drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Init {
    /// `U(−bound, bound)` (PyTorch's `uniform_`, `kaiming_uniform_`, `xavier_uniform_`).
    Uniform(f32),
    /// `N(0, 1)` (`torch.randn`).
    Normal,
    /// All zeros (`constant_(…, 0)`).
    Zeros,
}

/// Hands out lazily initialised parameters, each on its own stream of the seed.
pub(crate) struct SeededInit {
    seed: u64,
    next_stream: u64,
    device: Device,
}

impl SeededInit {
    pub(crate) fn new(seed: u64, device: &Device) -> Self {
        Self {
            seed,
            next_stream: 0,
            device: device.clone(),
        }
    }

    /// A trainable parameter of shape `dims` (burn layout) drawn from `init`.
    pub(crate) fn param<const D: usize>(
        &mut self,
        dims: [usize; D],
        init: Init,
    ) -> Param<Tensor<D>> {
        let (seed, stream) = (self.seed, self.next_stream);
        self.next_stream += 1;
        Param::uninitialized(
            ParamId::new(),
            move |device: &Device, require_grad: bool| {
                let n = dims.iter().product();
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(stream);
                let values: Vec<f32> = match init {
                    Init::Uniform(bound) => {
                        (0..n).map(|_| rng.random_range(-bound..bound)).collect()
                    }
                    Init::Normal => (0..n).map(|_| rng.sample(StandardNormal)).collect(),
                    Init::Zeros => vec![0.0; n],
                };
                let tensor = Tensor::from_data(TensorData::new(values, dims), device);
                if require_grad {
                    tensor.require_grad()
                } else {
                    tensor
                }
            },
            self.device.clone(),
            true,
            Shape::new(dims),
        )
    }

    /// PyTorch's default `nn.Linear(d_in, d_out)`: weight and bias `U(±1/√d_in)`.
    pub(crate) fn linear(&mut self, d_in: usize, d_out: usize) -> Linear {
        let bound = 1.0 / (d_in as f32).sqrt();
        Linear {
            weight: self.param([d_in, d_out], Init::Uniform(bound)),
            bias: Some(self.param([d_out], Init::Uniform(bound))),
        }
    }

    /// A linear layer whose weight is drawn from `weight` and whose bias starts at zero.
    pub(crate) fn linear_zero_bias(&mut self, d_in: usize, d_out: usize, weight: Init) -> Linear {
        Linear {
            weight: self.param([d_in, d_out], weight),
            bias: Some(self.param([d_out], Init::Zeros)),
        }
    }
}
