//! The tape-free forward of [`Dinov2`](super::Dinov2) on host buffers (burn's Flex CPU
//! backend without autodiff): the same computation as the burn-op forward, which stays the
//! path on other devices and on autodiff ones, and the reference the tests compare against.

use crate::fused::{HostLayerNorm, HostLinear, PreNormBlock};

use super::{Dinov2Config, Weights, LAYER_NORM_EPS};

/// The encoder's weights copied out of the module once, laid out for the host forward.
pub(super) struct HostDinov2 {
    /// The patch Conv2d as a linear layer over flattened `(channel, row, column)` patches.
    patch: HostLinear,
    /// The CLS token plus its position row, `[W]`.
    cls: Vec<f32>,
    /// The position embedding of the patch tokens, `[grid², W]`.
    pos: Vec<f32>,
    blocks: Vec<PreNormBlock>,
    norm: HostLayerNorm,
    patch_size: usize,
    width: usize,
}

impl HostDinov2 {
    /// `pos`: the interpolated position embedding `[1 + grid², W]`, CLS row first.
    pub(super) fn new(config: &Dinov2Config, weights: &Weights, pos: &[f32]) -> Self {
        let (w, p) = (config.width, config.patch);
        let host = |t: burn::tensor::Tensor<1>| {
            t.into_data()
                .try_into_vec_as::<f32>()
                .expect("float parameter")
        };
        // [W, 3, p, p] → [3·p·p, W], the product's right operand.
        let kernel = weights
            .patch_weight
            .val()
            .reshape([w, 3 * p * p])
            .transpose();
        let kernel = host(kernel.reshape([3 * p * p * w]));
        let cls = host(weights.cls_token.val().reshape([w]));
        let blocks = weights
            .blocks
            .iter()
            .map(|b| PreNormBlock {
                norm1: HostLayerNorm::from_burn(&b.norm1, LAYER_NORM_EPS),
                qkv: HostLinear::from_burn(&b.qkv),
                proj: HostLinear::from_burn(&b.proj),
                ls1: PreNormBlock::layer_scale(&b.ls1),
                norm2: HostLayerNorm::from_burn(&b.norm2, LAYER_NORM_EPS),
                fc1: HostLinear::from_burn(&b.fc1),
                fc2: HostLinear::from_burn(&b.fc2),
                ls2: PreNormBlock::layer_scale(&b.ls2),
                heads: b.heads,
            })
            .collect();
        Self {
            patch: HostLinear::new(kernel, host(weights.patch_bias.val())),
            cls: cls.iter().zip(&pos[..w]).map(|(c, p)| c + p).collect(),
            pos: pos[w..].to_vec(),
            blocks,
            norm: HostLayerNorm::from_burn(&weights.norm, LAYER_NORM_EPS),
            patch_size: p,
            width: w,
        }
    }

    /// Every final-normed token `[B, 1 + grid², W]` of normalised images `[B, 3, S, S]`
    /// (row-major, `images.len() / (3·S²)` of them).
    pub(super) fn forward_tokens(&self, images: &[f32], size: usize) -> Vec<f32> {
        let (p, w) = (self.patch_size, self.width);
        let grid = size / p;
        let (patches_per_image, tokens) = (grid * grid, grid * grid + 1);
        let batch = images.len() / (3 * size * size);
        // Patches flattened (channel, row, column) like the kernel, one row per patch.
        let mut patches = Vec::with_capacity(batch * patches_per_image * 3 * p * p);
        for image in images.chunks_exact(3 * size * size) {
            for (gy, gx) in (0..grid).flat_map(|gy| (0..grid).map(move |gx| (gy, gx))) {
                for c in 0..3 {
                    for y in 0..p {
                        let at = (c * size + gy * p + y) * size + gx * p;
                        patches.extend_from_slice(&image[at..at + p]);
                    }
                }
            }
        }
        let embedded = self.patch.forward(&patches);
        let mut x = Vec::with_capacity(batch * tokens * w);
        for image in embedded.chunks_exact(patches_per_image * w) {
            x.extend_from_slice(&self.cls);
            x.extend(image.iter().zip(&self.pos).map(|(v, p)| v + p));
        }
        for block in &self.blocks {
            block.forward(&mut x, tokens);
        }
        self.norm.forward(&x)
    }
}

impl std::fmt::Debug for HostDinov2 {
    /// The shape only: the weights are the module's, printed there.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HostDinov2")
            .field("blocks", &self.blocks.len())
            .field("width", &self.width)
            .finish_non_exhaustive()
    }
}
