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
use burn::tensor::Tensor;

use super::attention::{self, Heads};
use super::host_layers::{host, HostLayerNorm, HostLinear};
use super::pointwise::bias_gelu;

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
        let shape = Heads {
            tokens,
            width: self.qkv.inputs,
            heads: self.heads,
        };
        let qkv = self.qkv.forward(&self.norm1.forward(x));
        let (context, _) = attention::forward(&qkv, shape, false);
        self.proj.add_into(&context, Some(&self.ls1), x);
        let mut hidden = self.fc1.product(&self.norm2.forward(x));
        bias_gelu(&mut hidden, self.fc1.bias.as_ref());
        self.fc2.add_into(&hidden, Some(&self.ls2), x);
    }
}
