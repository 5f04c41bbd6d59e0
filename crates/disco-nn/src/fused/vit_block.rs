//! The pre-norm ViT block with LayerScale (DINOv2's `NestedTensorBlock` at inference), tape
//! free, on host f32 buffers: one GEMM per linear layer over every token of the batch, the
//! attention's two products per (image, head) side by side on rayon's threads, and each
//! element-wise step fused into one pass after its GEMM (bias + GELU; bias, LayerScale and
//! the residual add).
//!
//! Why host buffers rather than burn ops: the burn composition spends a third of a DINOv2
//! forward outside its GEMMs — a copy per reshape/slice of the fused qkv output, a pass and an
//! allocation per element-wise op, libm `exp`/`erf` per element (`results/performance.md`).
//! The weights are copied out of the module once, when the encoder is first run
//! (`Dinov2` keeps them), so a call reads them in place.

use burn::module::Param;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::gemm::{matmul, Strided, Threads};
use super::pointwise::{bias_gelu, layer_norm_rows, softmax_rows};

fn host<const D: usize>(param: &Param<Tensor<D>>) -> Vec<f32> {
    param
        .val()
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("float parameter")
}

/// A linear layer's weight `[inputs, outputs]` (burn's layout: the GEMM's right operand as
/// stored) and bias.
pub(crate) struct HostLinear {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

impl HostLinear {
    pub(crate) fn new(weight: Vec<f32>, bias: Vec<f32>) -> Self {
        let outputs = bias.len();
        assert!(
            outputs > 0 && weight.len().is_multiple_of(outputs),
            "linear weight of {} values for {outputs} outputs",
            weight.len()
        );
        Self {
            inputs: weight.len() / outputs,
            weight,
            bias,
        }
    }

    pub(crate) fn from_burn(linear: &Linear) -> Self {
        let bias = linear.bias.as_ref().expect("a linear layer with a bias");
        Self::new(host(&linear.weight), host(bias))
    }

    fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// `x [rows, inputs] · weight`, without the bias (the caller fuses it into its next pass).
    fn product(&self, x: &[f32]) -> Vec<f32> {
        let (k, n) = (self.inputs, self.outputs());
        matmul(
            x.len() / k,
            n,
            k,
            Strided::new(x, k as isize, 1),
            Strided::new(&self.weight, n as isize, 1),
            Threads::Shared,
        )
    }

    /// `x · weight + bias`.
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = self.product(x);
        for row in y.chunks_exact_mut(self.outputs()) {
            row.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
        }
        y
    }

    /// `residual += scale ⊙ (x · weight + bias)`, row by row.
    fn add_scaled(&self, x: &[f32], scale: &[f32], residual: &mut [f32]) {
        let y = self.product(x);
        let n = self.outputs();
        for (r, y) in residual.chunks_exact_mut(n).zip(y.chunks_exact(n)) {
            for (((r, y), b), s) in r.iter_mut().zip(y).zip(&self.bias).zip(scale) {
                *r += s * (y + b);
            }
        }
    }
}

/// A LayerNorm's γ, β and ε.
pub(crate) struct HostLayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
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
        Self {
            gamma,
            beta,
            epsilon: epsilon as f32,
        }
    }

    /// Each row of `x` normalised, as a new buffer.
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; x.len()];
        layer_norm_rows(x, &self.gamma, &self.beta, self.epsilon, &mut out);
        out
    }
}

/// `x = x + ls1 ⊙ proj(Attn(LN1 x));  x = x + ls2 ⊙ fc2(GELU(fc1(LN2 x)))`, the attention
/// `softmax(q kᵀ / √d_h) v` per head over the fused `qkv` (columns q, k, v, each head-major).
pub(crate) struct PreNormBlock {
    pub(crate) norm1: HostLayerNorm,
    pub(crate) qkv: HostLinear,
    pub(crate) proj: HostLinear,
    pub(crate) ls1: Vec<f32>,
    pub(crate) norm2: HostLayerNorm,
    pub(crate) fc1: HostLinear,
    pub(crate) fc2: HostLinear,
    pub(crate) ls2: Vec<f32>,
    pub(crate) heads: usize,
}

impl PreNormBlock {
    pub(crate) fn layer_scale(param: &Param<Tensor<1>>) -> Vec<f32> {
        host(param)
    }

    /// The block applied in place to `x`, `[images, tokens, W]` row-major.
    pub(crate) fn forward(&self, x: &mut [f32], tokens: usize) {
        let normed = self.norm1.forward(x);
        let context = self.attention(&self.qkv.forward(&normed), tokens);
        self.proj.add_scaled(&context, &self.ls1, x);
        let mut hidden = self.fc1.product(&self.norm2.forward(x));
        bias_gelu(&mut hidden, &self.fc1.bias);
        self.fc2.add_scaled(&hidden, &self.ls2, x);
    }

    /// Every head's `softmax(q kᵀ/√d_h) v`, heads side by side: `[images·tokens, W]`.
    fn attention(&self, qkv: &[f32], tokens: usize) -> Vec<f32> {
        let width = self.qkv.inputs;
        let (heads, stride) = (self.heads, 3 * width as isize);
        let dh = width / heads;
        let images = qkv.len() / (tokens * 3 * width);
        let scale = (dh as f32).powf(-0.5);
        let per_head: Vec<Vec<f32>> = (0..images * heads)
            .into_par_iter()
            .map(|job| {
                let (image, head) = (job / heads, job % heads);
                let at = |part: usize| image * tokens * 3 * width + part * width + head * dh;
                let (q, k, v) = (&qkv[at(0)..], &qkv[at(1)..], &qkv[at(2)..]);
                let mut scores = matmul(
                    tokens,
                    tokens,
                    dh,
                    Strided::new(q, stride, 1),
                    Strided::new(k, 1, stride),
                    Threads::One,
                );
                softmax_rows(&mut scores, tokens, scale);
                matmul(
                    tokens,
                    dh,
                    tokens,
                    Strided::new(&scores, tokens as isize, 1),
                    Strided::new(v, stride, 1),
                    Threads::One,
                )
            })
            .collect();
        let mut context = vec![0.0; images * tokens * width];
        for (job, values) in per_head.iter().enumerate() {
            let (image, head) = (job / heads, job % heads);
            let rows = context[image * tokens * width..(image + 1) * tokens * width]
                .chunks_exact_mut(width);
            for (row, head_row) in rows.zip(values.chunks_exact(dh)) {
                row[head * dh..(head + 1) * dh].copy_from_slice(head_row);
            }
        }
        context
    }
}
