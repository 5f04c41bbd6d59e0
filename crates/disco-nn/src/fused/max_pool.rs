//! Max pooling over channels-last `[B, H, W, C]`: one pass forward, which remembers where
//! each maximum came from, and one scatter backward.
//!
//! The ResNet trunk's one pool (3×3, stride 2, padding 1) sits between its first convolution
//! and layer 1, where the maps are largest; burn's pool works on `[B, C, H, W]` and would
//! need a transposed copy on each side.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::{contiguous, tensor, PARALLEL_ELEMENTS};

/// A square pooling window: `kernel × kernel`, `stride`, `padding` positions on every side
/// that never win (as PyTorch's implicit −∞ padding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolSettings {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl PoolSettings {
    /// Output positions along a side of `n` (PyTorch's floor rule).
    ///
    /// # Panics
    /// If the padded side is shorter than the window, or the padding is more than half of it
    /// (a window could then see padding only).
    pub fn out_side(&self, n: usize) -> usize {
        assert!(
            2 * self.padding <= self.kernel && n + 2 * self.padding >= self.kernel,
            "max pool: side {n} with kernel {} and padding {}",
            self.kernel,
            self.padding
        );
        (n + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// The input positions along a side of `n` that output position `o`'s window covers.
    fn window(&self, o: usize, n: usize) -> std::ops::Range<usize> {
        let start = (o * self.stride).saturating_sub(self.padding);
        let end = (o * self.stride + self.kernel - self.padding).min(n);
        start..end
    }
}

/// The pooled map and, when `track`, for every output value the input position (within its
/// image) it came from; the first maximum wins a tie, as in PyTorch.
fn pool(x: &FlexTensor, settings: PoolSettings, track: bool) -> (FlexTensor, Vec<u32>) {
    let dims = x.layout().shape().to_vec();
    let [batch, h, w, c] = dims[..] else {
        panic!("max pool input must be [B, H, W, C]");
    };
    let (oh, ow) = (settings.out_side(h), settings.out_side(w));
    let x = contiguous(x);
    let xs = x.as_slice::<f32>().expect("contiguous");
    let mut y = vec![f32::NEG_INFINITY; batch * oh * ow * c];
    let mut from = vec![0u32; if track { y.len() } else { 0 }];
    let per_image = oh * ow * c;
    let pool_image = |b: usize, y_b: &mut [f32], mut from_b: Option<&mut [u32]>| {
        let x_b = &xs[b * h * w * c..(b + 1) * h * w * c];
        for oy in 0..oh {
            for ox in 0..ow {
                let at = (oy * ow + ox) * c;
                let best = &mut y_b[at..at + c];
                for iy in settings.window(oy, h) {
                    for ix in settings.window(ox, w) {
                        let q = iy * w + ix;
                        let row = &x_b[q * c..(q + 1) * c];
                        match from_b.as_deref_mut() {
                            // Selects, not branches, so the loop vectorises.
                            Some(from_b) => {
                                let index = &mut from_b[at..at + c];
                                for ((v, b), i) in row.iter().zip(best.iter_mut()).zip(index) {
                                    let wins = *v > *b;
                                    *b = if wins { *v } else { *b };
                                    *i = if wins { q as u32 } else { *i };
                                }
                            }
                            None => best
                                .iter_mut()
                                .zip(row)
                                .for_each(|(b, v)| *b = if *v > *b { *v } else { *b }),
                        }
                    }
                }
            }
        }
    };
    let parallel = xs.len() >= PARALLEL_ELEMENTS;
    match (track, parallel) {
        (true, true) => y
            .par_chunks_mut(per_image)
            .zip(from.par_chunks_mut(per_image))
            .enumerate()
            .for_each(|(b, (y_b, f_b))| pool_image(b, y_b, Some(f_b))),
        (true, false) => y
            .chunks_mut(per_image)
            .zip(from.chunks_mut(per_image))
            .enumerate()
            .for_each(|(b, (y_b, f_b))| pool_image(b, y_b, Some(f_b))),
        (false, true) => y
            .par_chunks_mut(per_image)
            .enumerate()
            .for_each(|(b, y_b)| pool_image(b, y_b, None)),
        (false, false) => y
            .chunks_mut(per_image)
            .enumerate()
            .for_each(|(b, y_b)| pool_image(b, y_b, None)),
    }
    (tensor(y, &[batch, oh, ow, c]), from)
}

pub(super) fn forward(x: &FlexTensor, settings: PoolSettings) -> FlexTensor {
    pool(x, settings, false).0
}

/// Records the pool on the autodiff tape: one node with one parent.
pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    settings: PoolSettings,
) -> FloatTensor<Autodiff<Flex, C>> {
    let prep = MaxPoolBackward
        .prepare::<C>([x.node()])
        .compute_bound()
        .stateful();
    match prep {
        OpsKind::Tracked(prep) => {
            let (y, from) = pool(x.primitive(), settings, true);
            let input = x.primitive().layout().shape().to_vec();
            prep.finish(MaxPoolState { input, from }, y)
        }
        OpsKind::UnTracked(prep) => prep.finish(pool(x.primitive(), settings, false).0),
    }
}

/// The input's shape and where each output value came from.
#[derive(Clone, Debug)]
struct MaxPoolState {
    input: Vec<usize>,
    from: Vec<u32>,
}

#[derive(Debug)]
struct MaxPoolBackward;

impl Backward<Flex, 1> for MaxPoolBackward {
    type State = MaxPoolState;

    fn backward(self, ops: Ops<MaxPoolState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let Some(node) = x_node else { return };
        let MaxPoolState { input, from } = ops.state;
        let [batch, h, w, c] = input[..] else {
            unreachable!("checked forward")
        };
        let dy = contiguous(&dy);
        let dy = dy.as_slice::<f32>().expect("contiguous");
        let mut dx = vec![0.0f32; batch * h * w * c];
        let per_image = dy.len() / batch;
        let scatter = |((dx_b, dy_b), from_b): ((&mut [f32], &[f32]), &[u32])| {
            for (at, (g, &q)) in dy_b.iter().zip(from_b).enumerate() {
                dx_b[q as usize * c + at % c] += g;
            }
        };
        if dx.len() >= PARALLEL_ELEMENTS {
            dx.par_chunks_mut(h * w * c)
                .zip(dy.par_chunks(per_image))
                .zip(from.par_chunks(per_image))
                .for_each(scatter);
        } else {
            dx.chunks_mut(h * w * c)
                .zip(dy.chunks(per_image))
                .zip(from.chunks(per_image))
                .for_each(scatter);
        }
        grads.register::<Flex>(node.id, tensor(dx, &input));
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::pool::MaxPool2dConfig;
    use burn::nn::PaddingConfig2d;
    use burn::tensor::{Device, Distribution, Tensor};

    use super::PoolSettings;
    use crate::fused::{max_pool2d as fused_max_pool2d, supports};
    use crate::test_util::assert_same_output_and_input_gradient;

    /// burn's pool on `[B, C, H, W]` around the transposes, the reference.
    fn reference(x: Tensor<4>, s: PoolSettings) -> Tensor<4> {
        let (k, st, p) = (s.kernel, s.stride, s.padding);
        let pool = MaxPool2dConfig::new([k, k])
            .with_strides([st, st])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init();
        pool.forward(x.permute([0, 3, 1, 2])).permute([0, 2, 3, 1])
    }

    /// The trunk's pool and others (odd sides, no padding, stride 1), forward and gradient.
    #[test]
    fn fused_pool_equals_burns_forward_and_gradient() {
        let device = Device::flex().autodiff();
        for (settings, side) in [
            ((3, 2, 1), 42),
            ((3, 2, 1), 21),
            ((2, 2, 0), 8),
            ((3, 1, 1), 5),
        ] {
            let (kernel, stride, padding) = settings;
            let s = PoolSettings {
                kernel,
                stride,
                padding,
            };
            let x = Tensor::<4>::random([2, side, side + 1, 5], Distribution::Default, &device)
                .require_grad();
            assert!(supports(&x));
            let (fused, want) = (fused_max_pool2d(x.clone(), s), reference(x.clone(), s));
            assert_eq!(fused.dims()[1], s.out_side(side), "{s:?}");
            assert_same_output_and_input_gradient(&x, fused, want);
        }
    }
}
