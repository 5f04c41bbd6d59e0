//! Linear layers and LayerNorms on host f32 buffers, for the transformer paths outside burn's
//! ops (DINOv2's blocks, whose weights are copied out once; the frozen post-norm encoder,
//! which reads the weights' own storage): forward, and the gradient with respect to the
//! input only (the weights are frozen there). `W` is the storage: owned `Vec<f32>` or a
//! borrowed `&[f32]`.

use burn::module::Param;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;

use super::gemm::{matmul, Strided, Threads};
use super::pointwise::{few_rows_times_transposed, layer_norm_backward_rows, layer_norm_rows};

/// Up to this many rows the input gradient is dot products over the weight's rows
/// ([`few_rows_times_transposed`]): a batch-1 state model's ~10 tokens.
const FEW_ROWS: usize = 16;

pub(super) fn host<const D: usize>(param: &Param<Tensor<D>>) -> Vec<f32> {
    param
        .val()
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("float parameter")
}

/// A linear layer's weight `[inputs, outputs]` (burn's layout: the GEMM's right operand as
/// stored) and bias.
pub(crate) struct HostLinear<W = Vec<f32>> {
    weight: W,
    pub(super) bias: W,
    pub(super) inputs: usize,
}

impl HostLinear {
    pub(crate) fn from_burn(linear: &Linear) -> Self {
        let bias = linear.bias.as_ref().expect("a linear layer with a bias");
        Self::new(host(&linear.weight), host(bias))
    }
}

impl<W: AsRef<[f32]>> HostLinear<W> {
    pub(crate) fn new(weight: W, bias: W) -> Self {
        let (w, outputs) = (weight.as_ref().len(), bias.as_ref().len());
        assert!(
            outputs > 0 && w.is_multiple_of(outputs),
            "linear weight of {w} values for {outputs} outputs"
        );
        Self {
            inputs: w / outputs,
            weight,
            bias,
        }
    }

    pub(super) fn outputs(&self) -> usize {
        self.bias.as_ref().len()
    }

    /// `x [rows, inputs] · weight`, without the bias (the caller fuses it into its next pass).
    pub(super) fn product(&self, x: &[f32]) -> Vec<f32> {
        let (k, n) = (self.inputs, self.outputs());
        matmul(
            x.len() / k,
            n,
            k,
            Strided::new(x, k as isize, 1),
            Strided::new(self.weight.as_ref(), n as isize, 1),
            Threads::Shared,
        )
    }

    /// `x · weight + bias`.
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = self.product(x);
        for row in y.chunks_exact_mut(self.outputs()) {
            row.iter_mut()
                .zip(self.bias.as_ref())
                .for_each(|(v, b)| *v += b);
        }
        y
    }

    /// `residual += scale ⊙ (x · weight + bias)` row by row (`scale` `None`: all ones).
    pub(super) fn add_into(&self, x: &[f32], scale: Option<&[f32]>, residual: &mut [f32]) {
        let y = self.product(x);
        let n = self.outputs();
        for (r, y) in residual.chunks_exact_mut(n).zip(y.chunks_exact(n)) {
            match scale {
                Some(scale) => {
                    for (((r, y), b), s) in r.iter_mut().zip(y).zip(self.bias.as_ref()).zip(scale) {
                        *r += s * (y + b);
                    }
                }
                None => {
                    for ((r, y), b) in r.iter_mut().zip(y).zip(self.bias.as_ref()) {
                        *r += y + b;
                    }
                }
            }
        }
    }

    /// `dy [rows, outputs] · weightᵀ`: the gradient with respect to the input.
    pub(super) fn input_gradient(&self, dy: &[f32]) -> Vec<f32> {
        let (k, n) = (self.outputs(), self.inputs);
        if dy.len() / k <= FEW_ROWS {
            return few_rows_times_transposed(dy, self.weight.as_ref(), k);
        }
        matmul(
            dy.len() / k,
            n,
            k,
            Strided::new(dy, k as isize, 1),
            Strided::new(self.weight.as_ref(), 1, k as isize),
            Threads::Shared,
        )
    }
}

/// A LayerNorm's γ, β and ε.
pub(crate) struct HostLayerNorm<W = Vec<f32>> {
    gamma: W,
    beta: W,
    epsilon: f32,
}

impl HostLayerNorm {
    /// burn keeps a LayerNorm's ε private, so the caller gives the one it built it with.
    pub(crate) fn from_burn(norm: &LayerNorm, epsilon: f64) -> Self {
        let gamma = host(&norm.gamma);
        let beta = norm
            .beta
            .as_ref()
            .map_or_else(|| vec![0.0; gamma.len()], host);
        Self::new(gamma, beta, epsilon)
    }
}

impl<W: AsRef<[f32]>> HostLayerNorm<W> {
    pub(super) fn new(gamma: W, beta: W, epsilon: f64) -> Self {
        assert_eq!(
            gamma.as_ref().len(),
            beta.as_ref().len(),
            "layer norm γ and β"
        );
        Self {
            gamma,
            beta,
            epsilon: epsilon as f32,
        }
    }

    /// Each row of `x` normalised, as a new buffer.
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; x.len()];
        layer_norm_rows(
            x,
            self.gamma.as_ref(),
            self.beta.as_ref(),
            self.epsilon,
            &mut out,
        );
        out
    }

    /// The gradient with respect to `x` (the input the forward normalised) of `dy`.
    pub(super) fn input_gradient(&self, x: &[f32], dy: &[f32]) -> Vec<f32> {
        let mut dx = vec![0.0; x.len()];
        layer_norm_backward_rows(x, dy, self.gamma.as_ref(), self.epsilon, &mut dx);
        dx
    }
}
