//! The channels-last convolution, 1-D `[B, T, C]` and 2-D `[B, H, W, C]`: one im2col gather
//! and one GEMM forward; two strided GEMMs (no transposed copies) and one scatter-add
//! backward. A 1-D convolution is the 2-D one with a single input row.
//!
//! Built from burn ops ([`crate::channels_last::ChannelsLastConv1d::forward_reference`]) the
//! gather cost two copies forward (`stack` unsqueezes each narrowed window, which copies it,
//! then concatenates) and, backward, per-tap slices, re-layout copies, zero-padded
//! `slice_assign`s and adds.
//!
//! Where the activations are large next to the kernel (the ResNet's early layers: a 50-image
//! batch of 200 px images makes a 288 MB im2col matrix for a 147 KB kernel), the batch is cut
//! into blocks of whole images, each gathered and multiplied by one thread on its own, so the
//! matrix is never whole in memory and each block is still in cache when its GEMM reads it.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::DType;
use burn_flex::FlexTensor;
use rayon::prelude::*;
use std::borrow::Cow;
use std::mem::MaybeUninit;
use std::ops::Range;

use super::copies::{self, MIN_STRIP_KERNEL};
use super::gemm::{matmul, matmul_add, Strided, Threads};
use super::strips;
use super::{contiguous, record_ternary, tensor, PARALLEL_ELEMENTS};

/// Where the kernel taps read along one axis: a convolution of `kernel` taps and `stride`
/// over the input with `input_dilation − 1` zero steps inserted between steps (a transposed
/// convolution's equivalent) and `pad_left`/`pad_right` zero steps at the ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: usize,
    pub stride: usize,
    pub pad_left: usize,
    pub pad_right: usize,
    pub input_dilation: usize,
}

impl ConvGeometry {
    /// One tap, stride 1, no padding: the axis a 1-D convolution does not have.
    pub const POINT: Self = Self::new(1, 1, 0);

    /// `kernel` taps, `stride`, `padding` zeros on both ends (an ordinary convolution).
    pub const fn new(kernel: usize, stride: usize, padding: usize) -> Self {
        Self {
            kernel,
            stride,
            pad_left: padding,
            pad_right: padding,
            input_dilation: 1,
        }
    }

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

    /// The input step that tap `tap` of output step `out` reads; `None` for a padding or
    /// inserted zero.
    fn source(&self, out: usize, tap: usize, steps: usize) -> Option<usize> {
        let offset = (self.stride * out + tap).checked_sub(self.pad_left)?;
        let d = self.input_dilation;
        (offset % d == 0 && offset / d < steps).then_some(offset / d)
    }
}

/// A 2-D convolution's geometry: one [`ConvGeometry`] per spatial axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry2d {
    pub height: ConvGeometry,
    pub width: ConvGeometry,
}

impl ConvGeometry2d {
    /// A 1-D convolution along the width of a one-row input.
    pub const fn along_width(width: ConvGeometry) -> Self {
        Self {
            height: ConvGeometry::POINT,
            width,
        }
    }

    /// A square `kernel × kernel` ordinary convolution.
    pub const fn square(kernel: usize, stride: usize, padding: usize) -> Self {
        let axis = ConvGeometry::new(kernel, stride, padding);
        Self {
            height: axis,
            width: axis,
        }
    }

    /// A 1×1 convolution: the input itself is the im2col matrix.
    fn is_pointwise(&self) -> bool {
        [self.height, self.width] == [ConvGeometry::POINT; 2]
    }
}

/// Records the convolution on the autodiff tape: one node with three parents.
pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    weight: FloatTensor<Autodiff<Flex, C>>,
    bias: FloatTensor<Autodiff<Flex, C>>,
    geometry: ConvGeometry2d,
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
    geometry: ConvGeometry2d,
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

/// im2col matrices larger than this (32 MiB) are made block by block when the kernel is
/// small next to them (see [`Problem::images_per_block`]); below, one matrix and one
/// multi-threaded GEMM, as the U-Net's products are computed.
const BLOCKED_MATRIX_BYTES: usize = 32 << 20;

/// The im2col share of one block: 4 MiB, a few blocks per core in the shared L3 cache.
const BLOCK_BYTES: usize = 4 << 20;

/// The shapes of one convolution: a 1-D one as a 2-D one over a single input row.
struct Problem {
    batch: usize,
    /// Input rows and columns (1 and T for a 1-D convolution).
    input: [usize; 2],
    /// Output rows and columns.
    output: [usize; 2],
    c_in: usize,
    c_out: usize,
    geometry: ConvGeometry2d,
    /// The input's and kernel's own shapes, which their gradients take.
    x_dims: Vec<usize>,
    weight_dims: Vec<usize>,
}

impl Problem {
    /// `x` `[B, T, C_in]` with `weight` `[K, C_in, C_out]`, or `x` `[B, H, W, C_in]` with
    /// `weight` `[Kh, Kw, C_in, C_out]`.
    fn new(x: &FlexTensor, weight: &FlexTensor, geometry: ConvGeometry2d) -> Self {
        let x_dims = x.layout().shape().to_vec();
        let weight_dims = weight.layout().shape().to_vec();
        let (batch, input, c_in) = match x_dims[..] {
            [b, t, c] => (b, [1, t], c),
            [b, h, w, c] => (b, [h, w], c),
            _ => panic!("convolution input must be [B, T, C] or [B, H, W, C]"),
        };
        let (taps, c_w, c_out) = match weight_dims[..] {
            [k, ci, co] => ([1, k], ci, co),
            [kh, kw, ci, co] => ([kh, kw], ci, co),
            _ => panic!("convolution kernel must be [K, C_in, C_out] or [Kh, Kw, C_in, C_out]"),
        };
        assert_eq!(x_dims.len(), weight_dims.len(), "input and kernel ranks");
        let (gh, gw) = (geometry.height, geometry.width);
        assert_eq!(taps, [gh.kernel, gw.kernel], "kernel taps");
        assert_eq!(c_in, c_w, "input channels against the kernel's");
        Self {
            batch,
            input,
            output: [gh.out_steps(input[0]), gw.out_steps(input[1])],
            c_in,
            c_out,
            geometry,
            x_dims,
            weight_dims,
        }
    }

    /// Input positions per image.
    fn steps(&self) -> usize {
        self.input[0] * self.input[1]
    }

    /// Output positions per image: the im2col rows of one image.
    fn out_steps(&self) -> usize {
        self.output[0] * self.output[1]
    }

    /// Rows of the im2col matrix (one per output position).
    fn rows(&self) -> usize {
        self.batch * self.out_steps()
    }

    /// Kernel taps, row-major over (kernel row, kernel column).
    fn taps(&self) -> usize {
        self.geometry.height.kernel * self.geometry.width.kernel
    }

    /// Columns of the im2col matrix: tap-major, `j · C_in + c` (the kernel's row order).
    fn cols(&self) -> usize {
        self.taps() * self.c_in
    }

    /// The input position (within its image) that tap `j` of output position `t` reads;
    /// `None` for padding or an inserted zero.
    fn source(&self, t: usize, j: usize) -> Option<usize> {
        let (g, kw) = (self.geometry, self.geometry.width.kernel);
        let (ow, [ih, iw]) = (self.output[1], self.input);
        let row = g.height.source(t / ow, j / kw, ih)?;
        let col = g.width.source(t % ow, j % kw, iw)?;
        Some(row * iw + col)
    }

    /// Calls `f(output position, tap, input position)` for every im2col block of one image
    /// that reads the input (the others are padding or inserted zeros).
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize, usize)) {
        for t in 0..self.out_steps() {
            for j in 0..self.taps() {
                if let Some(q) = self.source(t, j) {
                    f(t, j, q);
                }
            }
        }
    }

    /// Images per block when the product is cut over the batch, `None` to make it whole: cut
    /// only with two or more threads, a matrix over [`BLOCKED_MATRIX_BYTES`], and more than
    /// four im2col rows per kernel column (so the threads, each reading the whole kernel,
    /// read far more activations than kernel). Blocks of about [`BLOCK_BYTES`], at least one
    /// per thread.
    fn images_per_block(&self) -> Option<usize> {
        let threads = rayon::current_num_threads();
        let per_image = self.out_steps() * self.cols() * size_of::<f32>();
        let cut = threads >= 2
            && self.batch >= 2
            && per_image * self.batch > BLOCKED_MATRIX_BYTES
            && self.rows() > 4 * self.c_out;
        cut.then(|| (BLOCK_BYTES / per_image).clamp(1, self.batch.div_ceil(threads)))
    }

    /// The im2col matrix `[images · out_steps, cols]` of images `images` of `x`: `x` itself
    /// for a 1×1 convolution.
    fn matrix<'a>(&self, x: &'a [f32], images: Range<usize>) -> Cow<'a, [f32]> {
        if self.geometry.is_pointwise() {
            let per_image = self.steps() * self.c_in;
            Cow::Borrowed(&x[images.start * per_image..images.end * per_image])
        } else {
            Cow::Owned(self.im2col(x, images))
        }
    }

    /// The im2col matrix of images `images` of `x` (zeros where taps read padding).
    fn im2col(&self, x: &[f32], images: Range<usize>) -> Vec<f32> {
        let (c_in, cols) = (self.c_in, self.cols());
        let per_image = self.out_steps() * cols;
        let len = images.len() * per_image;
        // Every value is written below (a copy or a padding zero), so the buffer is not
        // zero-filled first: that memset was 5 % of a training update.
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let gather = |(i, block): (usize, &mut [MaybeUninit<f32>])| {
            let b = images.start + i;
            let x_b = &x[b * self.steps() * c_in..(b + 1) * self.steps() * c_in];
            for (t, row) in block.chunks_exact_mut(cols).enumerate() {
                self.gather_row(x_b, t, row);
            }
        };
        let spare = &mut out.spare_capacity_mut()[..len];
        if len >= PARALLEL_ELEMENTS {
            spare.par_chunks_mut(per_image).enumerate().for_each(gather);
        } else {
            spare.chunks_mut(per_image).enumerate().for_each(gather);
        }
        // SAFETY: `gather` wrote all `len` values: every image's block, every output
        // position's row, every tap's `c_in` values.
        unsafe { out.set_len(len) };
        out
    }

    /// Writes im2col row `t` of one image `x_b`: taps whose sources follow each other in
    /// memory (the taps of one kernel row inside the image, channels last) are copied as one
    /// run — a 7×7 kernel over 3 channels reads 21 values at a time, not 3.
    fn gather_row(&self, x_b: &[f32], t: usize, row: &mut [MaybeUninit<f32>]) {
        let (c_in, taps) = (self.c_in, self.taps());
        let mut j = 0;
        while j < taps {
            let Some(q) = self.source(t, j) else {
                row[j * c_in..(j + 1) * c_in].iter_mut().for_each(|v| {
                    v.write(0.0);
                });
                j += 1;
                continue;
            };
            let mut len = 1;
            while j + len < taps && self.source(t, j + len) == Some(q + len) {
                len += 1;
            }
            row[j * c_in..(j + len) * c_in].write_copy_of_slice(&x_b[q * c_in..(q + len) * c_in]);
            j += len;
        }
    }

    /// Adds the im2col-matrix gradient `dcols` of some images into their input gradient
    /// `dx` (both starting at the first of those images): each block back to the position
    /// it read.
    fn col2im_add(&self, dcols: &[f32], dx: &mut [f32]) {
        let (c_in, cols) = (self.c_in, self.cols());
        let scatter = |(block, dx_b): (&[f32], &mut [f32])| {
            self.for_each_tap(|t, j, q| {
                let src = &block[t * cols + j * c_in..t * cols + (j + 1) * c_in];
                for (d, s) in dx_b[q * c_in..(q + 1) * c_in].iter_mut().zip(src) {
                    *d += s;
                }
            });
        };
        let (per_out, per_in) = (self.out_steps() * cols, self.steps() * c_in);
        if dcols.len() >= PARALLEL_ELEMENTS {
            dcols
                .par_chunks(per_out)
                .zip(dx.par_chunks_mut(per_in))
                .for_each(scatter);
        } else {
            dcols
                .chunks(per_out)
                .zip(dx.chunks_mut(per_in))
                .for_each(scatter);
        }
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

    /// `colsᵀ · dy` over images `images` (`dy` their rows): `[cols, C_out]`, added to `dw`
    /// when given.
    fn weight_product(
        &self,
        dw: Option<&mut [f32]>,
        x: &[f32],
        dy: &[f32],
        images: Range<usize>,
        threads: Threads,
    ) -> Option<Vec<f32>> {
        let cols = self.matrix(x, images.clone());
        let (kc, c_out) = (self.cols(), self.c_out);
        let rows = images.len() * self.out_steps();
        // colsᵀ[i, r] = cols[r·kc + i]: row stride 1, column stride kc.
        let lhs = Strided::new(&cols, 1, kc as isize);
        let rhs = Strided::new(dy, c_out as isize, 1);
        match dw {
            Some(dw) => {
                matmul_add(dw, kc, c_out, rows, lhs, rhs, threads);
                None
            }
            None => Some(matmul(kc, c_out, rows, lhs, rhs, threads)),
        }
    }

    /// `dW = colsᵀ · dy`, shaped like the kernel; by blocks, each thread summing its own.
    fn weight_grad(&self, x: &FlexTensor, dy: &[f32]) -> FlexTensor {
        let x = contiguous(x);
        let xs = x.as_slice::<f32>().expect("contiguous");
        let dw = match self.images_per_block() {
            None => self
                .weight_product(None, xs, dy, 0..self.batch, Threads::Shared)
                .expect("a new product"),
            Some(per_block) => {
                let (size, rows) = (
                    self.cols() * self.c_out,
                    per_block * self.out_steps() * self.c_out,
                );
                dy.par_chunks(rows)
                    .enumerate()
                    .fold(
                        || vec![0.0f32; size],
                        |mut dw, (i, dy)| {
                            let images = self.block(i, per_block);
                            self.weight_product(Some(&mut dw), xs, dy, images, Threads::One);
                            dw
                        },
                    )
                    .reduce_with(|mut a, b| {
                        a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                        a
                    })
                    .expect("at least one block")
            }
        };
        tensor(dw, &self.weight_dims)
    }

    /// Images of block `i` of `per_block` images.
    fn block(&self, i: usize, per_block: usize) -> Range<usize> {
        i * per_block..((i + 1) * per_block).min(self.batch)
    }

    /// The im2col-matrix gradient `dy · Wᵀ` of the rows `dy` holds.
    fn cols_grad(&self, w: &[f32], dy: &[f32], threads: Threads) -> Vec<f32> {
        let (kc, c_out) = (self.cols(), self.c_out);
        // Wᵀ[r, i] = W[i·c_out + r]: row stride 1, column stride c_out.
        let lhs = Strided::new(dy, c_out as isize, 1);
        let rhs = Strided::new(w, 1, c_out as isize);
        matmul(dy.len() / c_out, kc, c_out, lhs, rhs, threads)
    }

    /// `dx = col2im(dy · Wᵀ)`, shaped like the input; a 1×1 convolution's is `dy · Wᵀ`.
    fn input_grad(&self, weight: &FlexTensor, dy: &[f32]) -> FlexTensor {
        let weight = kernel_values(weight);
        let w = weight.as_slice::<f32>().expect("contiguous");
        let pointwise = self.geometry.is_pointwise();
        let zeros = || vec![0.0f32; self.batch * self.steps() * self.c_in];
        let dx = match self.images_per_block() {
            None if pointwise => self.cols_grad(w, dy, Threads::Shared),
            None => {
                let mut dx = zeros();
                self.col2im_add(&self.cols_grad(w, dy, Threads::Shared), &mut dx);
                dx
            }
            Some(per_block) => {
                let mut dx = zeros();
                let (out_rows, in_len) = (
                    per_block * self.out_steps() * self.c_out,
                    per_block * self.steps() * self.c_in,
                );
                dx.par_chunks_mut(in_len)
                    .zip(dy.par_chunks(out_rows))
                    .for_each(|(dx, dy)| {
                        let dcols = self.cols_grad(w, dy, Threads::One);
                        if pointwise {
                            dx.copy_from_slice(&dcols);
                        } else {
                            self.col2im_add(&dcols, dx);
                        }
                    });
                dx
            }
        };
        tensor(dx, &self.x_dims)
    }

    /// The output's shape: the input's with the output positions and channels.
    fn y_dims(&self) -> Vec<usize> {
        match self.x_dims.len() {
            3 => vec![self.batch, self.output[1], self.c_out],
            _ => vec![self.batch, self.output[0], self.output[1], self.c_out],
        }
    }
}

/// `y = im2col(x) · W + b`. With `use_strips` (sampling on the tape-free device), products of
/// at most [`FEW_ROWS`] rows read a large f32 kernel, or any bf16 one, from its strips
/// ([`copies`], [`strips`]); a bf16 kernel's other products use its values widened to f32.
pub(super) fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    geometry: ConvGeometry2d,
    use_strips: bool,
) -> FlexTensor {
    let problem = Problem::new(x, weight, geometry);
    let (x, bias) = (contiguous(x), contiguous(bias));
    let xs = x.as_slice::<f32>().expect("contiguous");
    let b = bias.as_slice::<f32>().expect("contiguous");
    let (kc, c_out, rows) = (problem.cols(), problem.c_out, problem.rows());
    assert_eq!(b.len(), c_out, "bias length against output channels");
    let dims = problem.y_dims();
    if use_strips && rows <= FEW_ROWS {
        let cols = || problem.matrix(xs, 0..problem.batch);
        if weight.dtype() == DType::BF16 {
            let strips = copies::bf16_strips(weight, kc, c_out);
            let y = strips::few_row_product(&cols(), rows, kc, c_out, b, &strips);
            return tensor(y, &dims);
        }
        if kc * c_out >= MIN_STRIP_KERNEL {
            let strips = copies::f32_strips(weight, kc, c_out);
            let y = strips::few_row_product(&cols(), rows, kc, c_out, b, &strips);
            return tensor(y, &dims);
        }
    }
    let weight = kernel_values(weight);
    let w = weight.as_slice::<f32>().expect("contiguous");
    let mut y: Vec<f32> = Vec::with_capacity(rows * c_out);
    for _ in 0..rows {
        y.extend_from_slice(b);
    }
    let rhs = Strided::new(w, c_out as isize, 1);
    let product = |y: &mut [f32], images: Range<usize>, threads| {
        let cols = problem.matrix(xs, images);
        let lhs = Strided::new(&cols, kc as isize, 1);
        matmul_add(y, y.len() / c_out, c_out, kc, lhs, rhs, threads);
    };
    match problem.images_per_block() {
        None => product(&mut y, 0..problem.batch, Threads::Shared),
        Some(per_block) => y
            .par_chunks_mut(per_block * problem.out_steps() * c_out)
            .enumerate()
            .for_each(|(i, y)| product(y, problem.block(i, per_block), Threads::One)),
    }
    tensor(y, &dims)
}

/// The kernel's f32 values, contiguous: a bf16 kernel's widened copy ([`copies::widened`]).
fn kernel_values(weight: &FlexTensor) -> FlexTensor {
    if weight.dtype() == DType::BF16 {
        copies::widened(weight)
    } else {
        contiguous(weight)
    }
}

/// Products with at most this many rows (batch-1 sampling: 16, 8 or 4 steps) may read their
/// kernel from its strips.
const FEW_ROWS: usize = 16;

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

    /// Batch-1 sampling with a large kernel reads it from its strips (a partial last strip
    /// too: 1000 = 62·16 + 8 columns); the result equals the reference path.
    #[test]
    fn few_row_products_read_large_kernels_from_strips() {
        let device = Device::flex();
        for c_out in [1024, 1000] {
            let layer = ChannelsLastConv1d::new(256, c_out, 5, 1, 2, &device);
            let x = input(1, 16, 256, &device);
            assert!(5 * 256 * c_out >= super::MIN_STRIP_KERNEL);
            for _ in 0..2 {
                // The second call finds the strips made by the first.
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
