//! The channels-last convolution: one im2col gather and one GEMM forward; two strided GEMMs
//! (no transposed copies) and one scatter-add backward.
//!
//! Built from burn ops ([`crate::channels_last::ChannelsLastConv1d::forward_reference`]) the
//! gather cost two copies forward (`stack` unsqueezes each narrowed window, which copies it,
//! then concatenates) and, backward, per-tap slices, re-layout copies, zero-padded
//! `slice_assign`s and adds.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn_flex::FlexTensor;
use rayon::prelude::*;
use std::borrow::Cow;
use std::mem::MaybeUninit;

use super::gemm::{matmul, matmul_add, Strided};
use super::panels::{self, MIN_PANEL_KERNEL, PANEL};
use super::{contiguous, record_ternary, tensor, PARALLEL_ELEMENTS};

/// Where the kernel taps read: a convolution of `kernel` taps and `stride` over the input with
/// `input_dilation − 1` zero steps inserted between steps (a transposed convolution's
/// equivalent) and `pad_left`/`pad_right` zero steps at the ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: usize,
    pub stride: usize,
    pub pad_left: usize,
    pub pad_right: usize,
    pub input_dilation: usize,
}

impl ConvGeometry {
    /// Steps of the zero-extended input the taps slide over.
    fn virtual_steps(&self, steps: usize) -> usize {
        (steps - 1) * self.input_dilation + 1 + self.pad_left + self.pad_right
    }

    /// Output steps for an input of `steps` steps.
    ///
    /// # Panics
    /// If the zero-extended input is shorter than the kernel.
    pub fn out_steps(&self, steps: usize) -> usize {
        let padded = self.virtual_steps(steps);
        assert!(
            padded >= self.kernel,
            "convolution: {steps} steps are too short for kernel {}",
            self.kernel
        );
        (padded - self.kernel) / self.stride + 1
    }

    /// The input step behind position `position` of the zero-extended input; `None` for a
    /// padding or inserted zero.
    fn source(&self, position: usize, steps: usize) -> Option<usize> {
        let offset = position.checked_sub(self.pad_left)?;
        let d = self.input_dilation;
        (offset % d == 0 && offset / d < steps).then_some(offset / d)
    }

    /// A 1×1 convolution: the input itself is the im2col matrix.
    fn is_pointwise(&self) -> bool {
        self.kernel == 1
            && self.stride == 1
            && self.pad_left == 0
            && self.pad_right == 0
            && self.input_dilation == 1
    }
}

/// Records the convolution on the autodiff tape: one node with three parents.
pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    weight: FloatTensor<Autodiff<Flex, C>>,
    bias: FloatTensor<Autodiff<Flex, C>>,
    geometry: ConvGeometry,
) -> FloatTensor<Autodiff<Flex, C>> {
    record_ternary::<C, _, _>(
        ConvBackward,
        [x, weight, bias],
        |x, weight, bias| (forward(x, weight, bias, geometry, false), ()),
        |[x, weight, _], ()| ConvState {
            x,
            weight,
            geometry,
        },
    )
}

/// What the backward pass needs: the input (to rebuild the im2col matrix instead of keeping
/// it, K times the input's size) and the kernel.
#[derive(Clone, Debug)]
struct ConvState {
    x: FlexTensor,
    weight: FlexTensor,
    geometry: ConvGeometry,
}

#[derive(Debug)]
struct ConvBackward;

impl Backward<Flex, 3> for ConvBackward {
    type State = ConvState;

    fn backward(self, ops: Ops<ConvState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node, weight_node, bias_node] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let ConvState {
            x,
            weight,
            geometry,
        } = ops.state;
        let problem = Problem::new(&x, &weight, geometry);
        let dy = contiguous(&dy);
        let dy = dy.as_slice::<f32>().expect("contiguous");
        if let Some(node) = bias_node {
            grads.register::<Flex>(node.id, problem.bias_grad(dy));
        }
        if let Some(node) = weight_node {
            grads.register::<Flex>(node.id, problem.weight_grad(&x, dy));
        }
        if let Some(node) = x_node {
            grads.register::<Flex>(node.id, problem.input_grad(&weight, dy));
        }
    }
}

/// The shapes of one convolution.
struct Problem {
    batch: usize,
    steps: usize,
    c_in: usize,
    c_out: usize,
    out_steps: usize,
    geometry: ConvGeometry,
}

impl Problem {
    fn new(x: &FlexTensor, weight: &FlexTensor, geometry: ConvGeometry) -> Self {
        let (xs, ws) = (x.layout().shape(), weight.layout().shape());
        assert_eq!(xs.num_dims(), 3, "convolution input must be [B, T, C]");
        assert_eq!(
            ws.num_dims(),
            3,
            "convolution kernel must be [K, C_in, C_out]"
        );
        assert_eq!(ws[0], geometry.kernel, "kernel taps");
        assert_eq!(xs[2], ws[1], "input channels against the kernel's");
        Self {
            batch: xs[0],
            steps: xs[1],
            c_in: xs[2],
            c_out: ws[2],
            out_steps: geometry.out_steps(xs[1]),
            geometry,
        }
    }

    /// Rows of the im2col matrix (one per output step).
    fn rows(&self) -> usize {
        self.batch * self.out_steps
    }

    /// Columns of the im2col matrix: tap-major, `j · C_in + c` (the kernel's row order).
    fn cols(&self) -> usize {
        self.geometry.kernel * self.c_in
    }

    /// Calls `f(output step, tap, input step)` for every im2col block of one batch element
    /// that reads the input (the others are padding or inserted zeros).
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize, usize)) {
        let g = self.geometry;
        for t in 0..self.out_steps {
            for j in 0..g.kernel {
                if let Some(q) = g.source(g.stride * t + j, self.steps) {
                    f(t, j, q);
                }
            }
        }
    }

    /// The im2col matrix `[rows, cols]` of `x`: `x` itself for a 1×1 convolution.
    fn matrix<'a>(&self, x: &'a [f32]) -> Cow<'a, [f32]> {
        if self.geometry.is_pointwise() {
            Cow::Borrowed(x)
        } else {
            Cow::Owned(self.im2col(x))
        }
    }

    /// The im2col matrix `[rows, cols]` of `x` (zeros where taps read padding).
    fn im2col(&self, x: &[f32]) -> Vec<f32> {
        let (c_in, cols, g) = (self.c_in, self.cols(), self.geometry);
        let per_batch = self.out_steps * cols;
        let len = self.rows() * cols;
        // Every value is written below (a copy or a padding zero), so the buffer is not
        // zero-filled first: that memset was 5 % of a training update.
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let gather = |(b, block): (usize, &mut [MaybeUninit<f32>])| {
            let x_b = &x[b * self.steps * c_in..(b + 1) * self.steps * c_in];
            for (t, row) in block.chunks_exact_mut(cols).enumerate() {
                for (j, dst) in row.chunks_exact_mut(c_in).enumerate() {
                    match g.source(g.stride * t + j, self.steps) {
                        Some(q) => {
                            let src = &x_b[q * c_in..(q + 1) * c_in];
                            dst.iter_mut().zip(src).for_each(|(d, s)| {
                                d.write(*s);
                            });
                        }
                        None => dst.iter_mut().for_each(|d| {
                            d.write(0.0);
                        }),
                    }
                }
            }
        };
        let spare = &mut out.spare_capacity_mut()[..len];
        if len >= PARALLEL_ELEMENTS {
            spare.par_chunks_mut(per_batch).enumerate().for_each(gather);
        } else {
            spare.chunks_mut(per_batch).enumerate().for_each(gather);
        }
        // SAFETY: `gather` wrote all `len` values: every batch element's block, every output
        // step's row, every tap's `c_in` values.
        unsafe { out.set_len(len) };
        out
    }

    /// The input gradient from the im2col matrix's: each block added back to the step it read.
    fn col2im(&self, dcols: &[f32]) -> Vec<f32> {
        let (c_in, cols) = (self.c_in, self.cols());
        let mut dx = vec![0.0f32; self.batch * self.steps * c_in];
        let scatter = |(b, dx_b): (usize, &mut [f32])| {
            let block = &dcols[b * self.out_steps * cols..(b + 1) * self.out_steps * cols];
            self.for_each_tap(|t, j, q| {
                let src = &block[t * cols + j * c_in..t * cols + (j + 1) * c_in];
                for (d, s) in dx_b[q * c_in..(q + 1) * c_in].iter_mut().zip(src) {
                    *d += s;
                }
            });
        };
        if dcols.len() >= PARALLEL_ELEMENTS {
            dx.par_chunks_mut(self.steps * c_in)
                .enumerate()
                .for_each(scatter);
        } else {
            dx.chunks_mut(self.steps * c_in)
                .enumerate()
                .for_each(scatter);
        }
        dx
    }

    /// `db = Σ_rows dy`.
    fn bias_grad(&self, dy: &[f32]) -> FlexTensor {
        let mut db = vec![0.0f32; self.c_out];
        for row in dy.chunks_exact(self.c_out) {
            for (d, g) in db.iter_mut().zip(row) {
                *d += g;
            }
        }
        tensor(db, &[self.c_out])
    }

    /// `dW = colsᵀ · dy`, shaped `[K, C_in, C_out]`.
    fn weight_grad(&self, x: &FlexTensor, dy: &[f32]) -> FlexTensor {
        let x = contiguous(x);
        let xs = x.as_slice::<f32>().expect("contiguous");
        let cols = self.matrix(xs);
        let (kc, c_out, rows) = (self.cols(), self.c_out, self.rows());
        // colsᵀ[i, r] = cols[r·kc + i]: row stride 1, column stride kc.
        let lhs = Strided::new(&cols, 1, kc as isize);
        let rhs = Strided::new(dy, c_out as isize, 1);
        let dw = matmul(kc, c_out, rows, lhs, rhs);
        tensor(dw, &[self.geometry.kernel, self.c_in, c_out])
    }

    /// `dx = col2im(dy · Wᵀ)`, shaped like the input.
    fn input_grad(&self, weight: &FlexTensor, dy: &[f32]) -> FlexTensor {
        let weight = contiguous(weight);
        let w = weight.as_slice::<f32>().expect("contiguous");
        let (kc, c_out, rows) = (self.cols(), self.c_out, self.rows());
        // Wᵀ[r, i] = W[i·c_out + r]: row stride 1, column stride c_out.
        let lhs = Strided::new(dy, c_out as isize, 1);
        let rhs = Strided::new(w, 1, c_out as isize);
        let dcols = matmul(rows, kc, c_out, lhs, rhs);
        let dx = if self.geometry.is_pointwise() {
            dcols
        } else {
            self.col2im(&dcols)
        };
        tensor(dx, &[self.batch, self.steps, self.c_in])
    }
}

/// `y = im2col(x) · W + b`; `use_panels` lets few-row products read a large kernel from its
/// panel copy (sampling on the tape-free device only, see [`panels`]).
pub(super) fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    geometry: ConvGeometry,
    use_panels: bool,
) -> FlexTensor {
    let problem = Problem::new(x, weight, geometry);
    let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
    let xs = x.as_slice::<f32>().expect("contiguous");
    let w = weight.as_slice::<f32>().expect("contiguous");
    let b = bias.as_slice::<f32>().expect("contiguous");
    let (kc, c_out, rows) = (problem.cols(), problem.c_out, problem.rows());
    assert_eq!(b.len(), c_out, "bias length against output channels");
    let cols = problem.matrix(xs);
    let dims = [problem.batch, problem.out_steps, c_out];
    let lhs = Strided::new(&cols, kc as isize, 1);
    if use_panels && rows <= FEW_ROWS && kc * c_out >= MIN_PANEL_KERNEL {
        let panels = panels::panels(&weight, kc, c_out);
        return tensor(few_row_product(lhs, rows, kc, c_out, b, &panels), &dims);
    }
    let mut y: Vec<f32> = Vec::with_capacity(rows * c_out);
    for _ in 0..rows {
        y.extend_from_slice(b);
    }
    let rhs = Strided::new(w, c_out as isize, 1);
    matmul_add(&mut y, rows, c_out, kc, lhs, rhs);
    tensor(y, &dims)
}

/// Products with at most this many rows (batch-1 sampling: 16, 8 or 4 steps) may read a large
/// kernel from its panels ([`panels`]).
const FEW_ROWS: usize = 16;

/// `lhs [rows, kc] · W + bias` with `W` `[kc, c_out]` given as panels of [`PANEL`] columns:
/// one gemm call per panel, the panels shared out over rayon's threads.
fn few_row_product(
    lhs: Strided,
    rows: usize,
    kc: usize,
    c_out: usize,
    bias: &[f32],
    panels: &[f32],
) -> Vec<f32> {
    let starts: Vec<usize> = (0..c_out).step_by(PANEL).collect();
    let blocks: Vec<Vec<f32>> = starts
        .par_iter()
        .map(|&start| {
            let width = PANEL.min(c_out - start);
            // Every panel before this one is full width: `start · kc` values.
            let panel = &panels[start * kc..start * kc + kc * width];
            let mut out = Vec::with_capacity(rows * width);
            for _ in 0..rows {
                out.extend_from_slice(&bias[start..start + width]);
            }
            let rhs = Strided::new(panel, width as isize, 1);
            matmul_add(&mut out, rows, width, kc, lhs, rhs);
            out
        })
        .collect();
    let mut y = vec![0.0f32; rows * c_out];
    for (&start, block) in starts.iter().zip(&blocks) {
        let width = PANEL.min(c_out - start);
        for (r, src) in block.chunks_exact(width).enumerate() {
            y[r * c_out + start..r * c_out + start + width].copy_from_slice(src);
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution, Tensor};

    use crate::channels_last::ChannelsLastConv1d;
    use crate::fused::supports;
    use crate::test_util::{assert_close, project, values};

    /// Ordinary and transposed layers of every shape the U-Net uses, and odd ones.
    fn layers(device: &Device) -> Vec<ChannelsLastConv1d> {
        vec![
            ChannelsLastConv1d::new(7, 16, 5, 1, 2, device),
            ChannelsLastConv1d::new(16, 16, 3, 2, 1, device),
            ChannelsLastConv1d::new(16, 4, 1, 1, 0, device),
            ChannelsLastConv1d::new(3, 5, 3, 2, 1, device),
            ChannelsLastConv1d::new(4, 6, 3, 1, 0, device),
            ChannelsLastConv1d::transposed(8, 9, 4, 2, 1, device),
            ChannelsLastConv1d::transposed(5, 6, 3, 1, 1, device),
        ]
    }

    /// A `[B, T, C]` input that is a transposed view (not contiguous), as the fused kernel
    /// must accept any layout.
    fn input(batch: usize, steps: usize, channels: usize, device: &Device) -> Tensor<3> {
        Tensor::<3>::random(
            [batch, channels, steps],
            Distribution::Normal(0.0, 1.0),
            device,
        )
        .swap_dims(1, 2)
    }

    #[test]
    fn fused_equals_reference_forward_and_gradients() {
        let device = Device::flex().autodiff();
        for layer in layers(&device) {
            for (batch, steps) in [(3, 8), (1, 5), (2, 16)] {
                let c_in = layer.weight.dims()[1];
                let x = input(batch, steps, c_in, &device).require_grad();
                assert!(supports(&x));
                let (fused, reference) =
                    (layer.forward(x.clone()), layer.forward_reference(x.clone()));
                assert_eq!(fused.dims(), reference.dims(), "{layer:?}");
                assert_close("output", values(fused.clone()), values(reference.clone()));
                let (g_fused, g_ref) = (project(fused).backward(), project(reference).backward());
                let (kernel, bias) = (layer.weight.val(), layer.bias.val());
                for (what, fused, reference) in [
                    ("input", x.grad(&g_fused), x.grad(&g_ref)),
                    (
                        "bias",
                        bias.grad(&g_fused).map(|g| g.unsqueeze::<3>()),
                        bias.grad(&g_ref).map(|g| g.unsqueeze::<3>()),
                    ),
                    ("kernel", kernel.grad(&g_fused), kernel.grad(&g_ref)),
                ] {
                    assert_close(
                        &format!("{what} gradient ({batch}×{steps})"),
                        values(fused.expect("fused gradient")),
                        values(reference.expect("reference gradient")),
                    );
                }
            }
        }
    }

    /// The first layer's input (the noisy action chunk) is not tracked during training: the
    /// parameters still get their gradients, and no input gradient is made up.
    #[test]
    fn untracked_input_still_trains_the_kernel() {
        let device = Device::flex().autodiff();
        let layer = ChannelsLastConv1d::new(7, 16, 5, 1, 2, &device);
        let x = input(4, 16, 7, &device);
        let g_fused = project(layer.forward(x.clone())).backward();
        let g_ref = project(layer.forward_reference(x.clone())).backward();
        assert!(x.grad(&g_fused).is_none());
        assert_close(
            "kernel gradient",
            values(layer.weight.val().grad(&g_fused).unwrap()),
            values(layer.weight.val().grad(&g_ref).unwrap()),
        );
    }

    /// Batch-1 sampling with a large kernel reads it from its panel copy (a partial last
    /// panel too: 1000 = 15·64 + 40 columns); the result equals the reference path.
    #[test]
    fn few_row_products_read_large_kernels_from_panels() {
        let device = Device::flex();
        for c_out in [1024, 1000] {
            let layer = ChannelsLastConv1d::new(256, c_out, 5, 1, 2, &device);
            let x = input(1, 16, 256, &device);
            assert!(5 * 256 * c_out >= super::MIN_PANEL_KERNEL);
            for _ in 0..2 {
                // The second call finds the panels made by the first.
                assert_close(
                    "output",
                    values(layer.forward(x.clone())),
                    values(layer.forward_reference(x.clone())),
                );
            }
        }
    }

    /// Sampling runs on the tape-free Flex device, through the same kernel.
    #[test]
    fn tape_free_device_takes_the_fused_path() {
        let device = Device::flex();
        for layer in layers(&device) {
            let x = input(2, 8, layer.weight.dims()[1], &device);
            assert!(supports(&x));
            assert_close(
                "output",
                values(layer.forward(x.clone())),
                values(layer.forward_reference(x)),
            );
        }
    }
}
