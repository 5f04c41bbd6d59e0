//! GroupNorm (affine) followed by an activation — Mish (the U-Net), ReLU or none (the ResNet)
//! — on channels-last `[B, T, C]` or `[B, H, W, C]`: one pass over the input for the
//! statistics and one for the output forward, two backward.
//!
//! As burn ops ([`crate::channels_last::group_norm`] then [`crate::mish::mish`]) the pair is
//! about a dozen element-wise passes forward and as many again backward, each allocating its
//! result; in a cpu-preset training update Mish alone (forward and backward) was about a fifth
//! of the time.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::{contiguous, record_ternary, tensor, PARALLEL_ELEMENTS};
use crate::mish::MISH_CLAMP;

/// GroupNorm's settings: `groups` groups of consecutive channels, `epsilon` added to the
/// variance, and the activation applied to the normalised values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormSettings {
    pub groups: usize,
    pub epsilon: f64,
    pub activation: Activation,
}

/// What follows the normalisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Mish,
    Relu,
    /// The normalised values themselves.
    Identity,
}

impl Activation {
    /// The activation and its derivative at `z`.
    #[inline]
    fn value_and_slope(self, z: f32) -> (f32, f32) {
        match self {
            Activation::Mish => mish_and_slope(z),
            Activation::Relu if z > 0.0 => (z, 1.0),
            Activation::Relu => (0.0, 0.0),
            Activation::Identity => (z, 1.0),
        }
    }
}

/// Mish and its derivative at `z`, with one exponential: `tanh(softplus z) = n / (n + 2)`,
/// `n = e(e + 2)`, `e = eᶻ`; the derivative is `n/(n+2) + 4z·e(e+1)/(n+2)²`.
#[inline]
fn mish_and_slope(z: f32) -> (f32, f32) {
    let e = z.min(MISH_CLAMP).exp();
    let n = e * (e + 2.0);
    let inv = 1.0 / (n + 2.0);
    let tanh_softplus = n * inv;
    let slope = if z > MISH_CLAMP {
        tanh_softplus
    } else {
        tanh_softplus + 4.0 * z * e * (e + 1.0) * inv * inv
    };
    (z * tanh_softplus, slope)
}

/// The shapes of one normalisation.
#[derive(Clone, Copy, Debug)]
struct Shape {
    batch: usize,
    steps: usize,
    channels: usize,
    groups: usize,
}

impl Shape {
    fn new(x: &FlexTensor, gamma: &FlexTensor, settings: NormSettings) -> Self {
        let dims = x.layout().shape();
        let rank = dims.num_dims();
        assert!(
            (3..=4).contains(&rank),
            "GroupNorm input must be [B, T, C] or [B, H, W, C]"
        );
        let (channels, groups) = (dims[rank - 1], settings.groups);
        assert_eq!(
            gamma.layout().shape().num_elements(),
            channels,
            "GroupNorm γ against the input's channels"
        );
        assert!(
            groups > 0 && channels.is_multiple_of(groups),
            "GroupNorm: {channels} channels in {groups} groups"
        );
        Self {
            batch: dims[0],
            steps: dims[1..rank - 1].iter().product(),
            channels,
            groups,
        }
    }

    fn per_batch(&self) -> usize {
        self.steps * self.channels
    }

    fn group_width(&self) -> usize {
        self.channels / self.groups
    }

    /// Values per group statistic.
    fn group_size(&self) -> f32 {
        (self.steps * self.group_width()) as f32
    }
}

/// Mean and 1/√(var + ε) of each group of one batch element `x_b` `[T, C]` (two passes, as
/// burn's mean-of-squared-deviations). Each pass sums per channel down the steps, rows of C
/// contiguous values the compiler vectorises, then adds a group's channels.
fn group_stats(x_b: &[f32], shape: Shape, epsilon: f64) -> Vec<(f32, f32)> {
    let (c, w, n) = (shape.channels, shape.group_width(), shape.group_size());
    let mut sums = vec![0.0f32; c];
    for row in x_b.chunks_exact(c) {
        sums.iter_mut().zip(row).for_each(|(s, v)| *s += v);
    }
    // Each channel's group mean, so the second pass runs down whole rows too.
    let means: Vec<f32> = sums
        .chunks_exact(w)
        .flat_map(|group| std::iter::repeat_n(group.iter().sum::<f32>() / n, w))
        .collect();
    sums.fill(0.0);
    for row in x_b.chunks_exact(c) {
        for ((s, v), m) in sums.iter_mut().zip(row).zip(&means) {
            *s += (v - m) * (v - m);
        }
    }
    sums.chunks_exact(w)
        .zip(means.chunks_exact(w))
        .map(|(group, mean)| {
            let var = group.iter().sum::<f32>() / n;
            (mean[0], 1.0 / (var + epsilon as f32).sqrt())
        })
        .collect()
}

/// Runs `f(b, chunk of a, chunk of b)` over the batch, on rayon when the work is large.
fn for_each_batch<A: Send, B: Send>(
    a: &mut [A],
    a_chunk: usize,
    b: &mut [B],
    b_chunk: usize,
    work: usize,
    f: impl Fn(usize, &mut [A], &mut [B]) + Sync,
) {
    if work >= PARALLEL_ELEMENTS {
        a.par_chunks_mut(a_chunk)
            .zip(b.par_chunks_mut(b_chunk))
            .enumerate()
            .for_each(|(i, (a, b))| f(i, a, b));
    } else {
        a.chunks_mut(a_chunk)
            .zip(b.chunks_mut(b_chunk))
            .enumerate()
            .for_each(|(i, (a, b))| f(i, a, b));
    }
}

/// `activation(GroupNorm(x)·γ + β)`, and the per-(batch, group) statistics the backward
/// reuses.
fn forward_with_stats(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    settings: NormSettings,
) -> (FlexTensor, Vec<(f32, f32)>) {
    let shape = Shape::new(x, gamma, settings);
    let dims = x.layout().shape().to_vec();
    let (x, gamma, beta) = (contiguous(x), contiguous(gamma), contiguous(beta));
    let xs = x.as_slice::<f32>().expect("contiguous");
    let (gamma, beta) = (
        gamma.as_slice::<f32>().expect("contiguous"),
        beta.as_slice::<f32>().expect("contiguous"),
    );
    let (c, w) = (shape.channels, shape.group_width());
    let mut y = vec![0.0f32; xs.len()];
    let mut stats = vec![(0.0f32, 0.0f32); shape.batch * shape.groups];
    for_each_batch(
        &mut y,
        shape.per_batch(),
        &mut stats,
        shape.groups,
        xs.len(),
        |b, y_b, stats_b| {
            let x_b = &xs[b * shape.per_batch()..(b + 1) * shape.per_batch()];
            stats_b.copy_from_slice(&group_stats(x_b, shape, settings.epsilon));
            // z = x·scale + shift per channel: (x − mean)·rstd·γ + β.
            let (mut scale, mut shift) = (vec![0.0f32; c], vec![0.0f32; c]);
            for ch in 0..c {
                let (mean, rstd) = stats_b[ch / w];
                scale[ch] = rstd * gamma[ch];
                shift[ch] = beta[ch] - mean * scale[ch];
            }
            for (row_x, row_y) in x_b.chunks_exact(c).zip(y_b.chunks_exact_mut(c)) {
                let z = row_x
                    .iter()
                    .zip(&scale)
                    .zip(&shift)
                    .map(|((x, a), b)| x * a + b);
                match settings.activation {
                    Activation::Relu => row_y.iter_mut().zip(z).for_each(|(y, z)| *y = z.max(0.0)),
                    Activation::Identity => row_y.iter_mut().zip(z).for_each(|(y, z)| *y = z),
                    Activation::Mish => row_y
                        .iter_mut()
                        .zip(z)
                        .for_each(|(y, z)| *y = mish_and_slope(z).0),
                }
            }
        },
    );
    (tensor(y, &dims), stats)
}

pub(super) fn forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    settings: NormSettings,
) -> FlexTensor {
    forward_with_stats(x, gamma, beta, settings).0
}

/// Records the op on the autodiff tape: one node with parents x, γ, β.
pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    gamma: FloatTensor<Autodiff<Flex, C>>,
    beta: FloatTensor<Autodiff<Flex, C>>,
    settings: NormSettings,
) -> FloatTensor<Autodiff<Flex, C>> {
    record_ternary::<C, _, _>(
        NormBackward,
        [x, gamma, beta],
        |x, gamma, beta| forward_with_stats(x, gamma, beta, settings),
        |[x, gamma, beta], stats| NormState {
            x,
            gamma,
            beta,
            stats,
            settings,
        },
    )
}

#[derive(Clone, Debug)]
struct NormState {
    x: FlexTensor,
    gamma: FlexTensor,
    beta: FlexTensor,
    /// (mean, 1/√(var + ε)) per batch element and group.
    stats: Vec<(f32, f32)>,
    settings: NormSettings,
}

#[derive(Debug)]
struct NormBackward;

impl Backward<Flex, 3> for NormBackward {
    type State = NormState;

    fn backward(self, ops: Ops<NormState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node, gamma_node, beta_node] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let NormState {
            x,
            gamma,
            beta,
            stats,
            settings,
        } = ops.state;
        let shape = Shape::new(&x, &gamma, settings);
        let dims = x.layout().shape().to_vec();
        let (x, gamma, beta, dy) = (
            contiguous(&x),
            contiguous(&gamma),
            contiguous(&beta),
            contiguous(&dy),
        );
        let xs = x.as_slice::<f32>().expect("contiguous");
        let dy = dy.as_slice::<f32>().expect("contiguous");
        let (gamma, beta) = (
            gamma.as_slice::<f32>().expect("contiguous"),
            beta.as_slice::<f32>().expect("contiguous"),
        );
        let (c, w, n) = (shape.channels, shape.group_width(), shape.group_size());
        let mut dx = vec![0.0f32; xs.len()];
        // Per batch element: dγ (first C values) and dβ (next C), summed afterwards.
        let mut affine = vec![0.0f32; shape.batch * 2 * c];
        for_each_batch(
            &mut dx,
            shape.per_batch(),
            &mut affine,
            2 * c,
            xs.len(),
            |b, dx_b, affine_b| {
                let range = b * shape.per_batch()..(b + 1) * shape.per_batch();
                let (x_b, dy_b) = (&xs[range.clone()], &dy[range]);
                let stats_b = &stats[b * shape.groups..(b + 1) * shape.groups];
                let (d_gamma, d_beta) = affine_b.split_at_mut(c);
                // Σ dx̂ and Σ dx̂·x̂ per group.
                let mut sums = vec![(0.0f32, 0.0f32); shape.groups];
                for ((row_x, row_dy), row_dx) in x_b
                    .chunks_exact(c)
                    .zip(dy_b.chunks_exact(c))
                    .zip(dx_b.chunks_exact_mut(c))
                {
                    for (g, &(mean, rstd)) in stats_b.iter().enumerate() {
                        let (mut s1, mut s2) = sums[g];
                        for ch in g * w..(g + 1) * w {
                            let x_hat = (row_x[ch] - mean) * rstd;
                            let z = x_hat * gamma[ch] + beta[ch];
                            let slope = settings.activation.value_and_slope(z).1;
                            let dz = row_dy[ch] * slope;
                            d_gamma[ch] += dz * x_hat;
                            d_beta[ch] += dz;
                            let dx_hat = dz * gamma[ch];
                            row_dx[ch] = dx_hat;
                            s1 += dx_hat;
                            s2 += dx_hat * x_hat;
                        }
                        sums[g] = (s1, s2);
                    }
                }
                for (row_x, row_dx) in x_b.chunks_exact(c).zip(dx_b.chunks_exact_mut(c)) {
                    for (g, (&(mean, rstd), &(s1, s2))) in stats_b.iter().zip(&sums).enumerate() {
                        let (m1, m2) = (s1 / n, s2 / n);
                        for ch in g * w..(g + 1) * w {
                            let x_hat = (row_x[ch] - mean) * rstd;
                            row_dx[ch] = rstd * (row_dx[ch] - m1 - x_hat * m2);
                        }
                    }
                }
            },
        );
        let mut d_affine = vec![0.0f32; 2 * c];
        for part in affine.chunks_exact(2 * c) {
            for (d, p) in d_affine.iter_mut().zip(part) {
                *d += p;
            }
        }
        if let Some(node) = gamma_node {
            grads.register::<Flex>(node.id, tensor(d_affine[..c].to_vec(), &[c]));
        }
        if let Some(node) = beta_node {
            grads.register::<Flex>(node.id, tensor(d_affine[c..].to_vec(), &[c]));
        }
        if let Some(node) = x_node {
            grads.register::<Flex>(node.id, tensor(dx, &dims));
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::GroupNormConfig;
    use burn::tensor::{Device, Distribution, Tensor, TensorData};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution as _, Normal};

    use super::{Activation, NormSettings};
    use crate::channels_last::{group_norm, group_norm_mish};
    use crate::fused::{group_norm_activation, supports};
    use crate::mish::mish;
    use crate::test_util::{assert_close_to, values};
    use burn::nn::GroupNorm;
    use burn::tensor::activation::relu;

    /// The bound of this op's comparisons (two implementations summing in different orders).
    fn assert_close(what: &str, fused: Vec<f32>, reference: Vec<f32>) {
        assert_close_to(what, fused, reference, 2e-5);
    }

    /// Seeded normal draws (the test must not depend on the backend's unseeded RNG).
    fn normal<const D: usize>(
        shape: [usize; D],
        mean: f32,
        std: f32,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Tensor<D> {
        let n = shape.iter().product();
        let dist = Normal::new(mean, std).unwrap();
        let v: Vec<f32> = (0..n).map(|_| dist.sample(rng)).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// The fused op with `activation` on `x` `[B, T, C]`, and the burn-op composition.
    fn both(x: Tensor<3>, norm: &GroupNorm, activation: Activation) -> (Tensor<3>, Tensor<3>) {
        let reference = group_norm(x.clone(), norm);
        let (gamma, beta) = (norm.gamma.as_ref().unwrap(), norm.beta.as_ref().unwrap());
        let settings = NormSettings {
            groups: norm.num_groups,
            epsilon: norm.epsilon,
            activation,
        };
        let fused = match activation {
            Activation::Mish => group_norm_mish(x, norm),
            _ => group_norm_activation(x, gamma.val(), beta.val(), settings),
        };
        let reference = match activation {
            Activation::Mish => mish(reference),
            Activation::Relu => relu(reference),
            Activation::Identity => reference,
        };
        (fused, reference)
    }

    /// γ and β away from (1, 0) (wide enough to pass Mish's clamp at 20), an input with an
    /// offset, on a transposed (non-contiguous) view, seeded, for every activation. The
    /// tolerance allows for f32 rounding in the two implementations' different summation
    /// orders (5e-5 for γ and β, whose gradients sum B·T products each). Every group holds ≥ 6
    /// values: with 2, x̂ = ±1, the true input gradient is 0 and both sides return rounding
    /// amplified by 1/σ.
    #[test]
    fn fused_equals_group_norm_then_activation_forward_and_gradients() {
        let device = Device::flex().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for activation in [Activation::Mish, Activation::Relu, Activation::Identity] {
            for (batch, steps, channels, groups) in
                [(3, 8, 16, 8), (1, 16, 8, 4), (2, 4, 32, 8), (5, 3, 6, 3)]
            {
                let mut norm = GroupNormConfig::new(groups, channels).init(&device);
                norm.gamma = norm.gamma.map(|g| {
                    g.map(|_| normal([channels], 1.0, 8.0, &mut rng, &device).require_grad())
                });
                norm.beta = norm.beta.map(|b| {
                    b.map(|_| normal([channels], 0.0, 2.0, &mut rng, &device).require_grad())
                });
                let x = normal([batch, channels, steps], 5.0, 4.0, &mut rng, &device)
                    .swap_dims(1, 2)
                    .require_grad();
                assert!(supports(&x));
                let (fused, reference) = both(x.clone(), &norm, activation);
                assert_close("output", values(fused.clone()), values(reference.clone()));
                let weights = normal(fused.dims(), 0.0, 1.0, &mut rng, &device);
                let g_fused = (fused * weights.clone()).sum().backward();
                let g_ref = (reference * weights).sum().backward();
                assert_close(
                    &format!("{activation:?} input gradient"),
                    values(x.grad(&g_fused).unwrap()),
                    values(x.grad(&g_ref).unwrap()),
                );
                for (what, p) in [
                    ("γ", norm.gamma.as_ref().unwrap()),
                    ("β", norm.beta.as_ref().unwrap()),
                ] {
                    assert_close_to(
                        &format!("{activation:?} {what} gradient"),
                        values(p.val().grad(&g_fused).unwrap()),
                        values(p.val().grad(&g_ref).unwrap()),
                        5e-5,
                    );
                }
            }
        }
    }

    /// A `[B, H, W, C]` input is normalised over both spatial axes, as `[B, H·W, C]`.
    #[test]
    fn four_dimensional_input_is_normalised_over_height_and_width() {
        let device = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let norm = GroupNormConfig::new(4, 16).init(&device);
        let x = normal([2, 5, 3, 16], 1.0, 3.0, &mut rng, &device);
        let settings = NormSettings {
            groups: 4,
            epsilon: norm.epsilon,
            activation: Activation::Relu,
        };
        let (gamma, beta) = (norm.gamma.as_ref().unwrap(), norm.beta.as_ref().unwrap());
        let fused = group_norm_activation(x.clone(), gamma.val(), beta.val(), settings);
        assert_eq!(fused.dims(), [2, 5, 3, 16]);
        let flat = relu(group_norm(x.reshape([2, 15, 16]), &norm));
        assert_close("output", values(fused), values(flat));
    }

    #[test]
    fn tape_free_device_matches_the_reference() {
        let device = Device::flex();
        let norm = GroupNormConfig::new(4, 16).init(&device);
        let x = Tensor::<3>::random([2, 8, 16], Distribution::Normal(0.0, 30.0), &device);
        assert_close(
            "output",
            values(group_norm_mish(x.clone(), &norm)),
            values(mish(group_norm(x, &norm))),
        );
    }
}
