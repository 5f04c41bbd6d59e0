//! A 2-D convolution on channels-last activations `[B, H, W, C]`, computed as one matrix
//! product over the whole batch (by blocks of images where the maps are large): the ResNet
//! trunk's layer.
//!
//! Why not burn's `Conv2d`: on the Flex backend it lowers each sample to its own narrow
//! product and re-lays the kernel out on every call; with the ResNet trunk built on it the
//! image encoder ran at 0.21–0.40 of PyTorch eager (issue 31). Here the kernel is stored
//! `[Kh, Kw, C_in, C_out]`, so it is the GEMM operand `[Kh·Kw·C_in, C_out]` as a view, and
//! the fused op of `crate::fused` gathers the input once ([`crate::fused::conv2d`]).
//!
//! The kernel is keyed in PyTorch's `Conv2d` layout `[C_out, C_in, Kh, Kw]`
//! ([`Layout::ChannelsLast2d`]), so torchvision state dicts load unchanged.

use burn::module::{Module, Param};
use burn::nn::Initializer;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

use crate::fused::{self, ConvGeometry2d};
use crate::keys::{join_key, KeyMapper, KeyedModule, Layout};

/// A bias-free square `k × k` convolution with stride and symmetric zero padding, over
/// `[B, H, W, C_in]`; groups and dilation 1.
#[derive(Module, Debug)]
pub struct ChannelsLastConv2d {
    /// `[Kh, Kw, C_in, C_out]`.
    pub(crate) weight: Param<Tensor<4>>,
    stride: usize,
    padding: usize,
}

impl ChannelsLastConv2d {
    /// `Conv2d(c_in, c_out, kernel, stride, padding, bias=False)` with its kernel drawn by
    /// `initializer` (fans as PyTorch counts them: `C_in·k²` in, `C_out·k²` out).
    pub fn new(
        [c_in, c_out]: [usize; 2],
        kernel: usize,
        stride: usize,
        padding: usize,
        initializer: &Initializer,
        device: &Device,
    ) -> Self {
        let taps = kernel * kernel;
        let weight = initializer.init_with(
            [kernel, kernel, c_in, c_out],
            Some(c_in * taps),
            Some(c_out * taps),
            device,
        );
        Self {
            weight,
            stride,
            padding,
        }
    }

    /// `[B, H, W, C_in]` → `[B, H_out, W_out, C_out]`, `H_out = (H + 2p − k)/s + 1`.
    ///
    /// f32 on the Flex backend runs the fused kernel of `crate::fused`; anything else (the
    /// CUDA backend) burn's own convolution in [`Self::forward_reference`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if !fused::supports(&x) {
            return self.forward_reference(x);
        }
        let [k, _, c_w, c_out] = self.weight.dims();
        let c_in = x.dims()[3];
        assert_eq!(
            c_in, c_w,
            "ChannelsLastConv2d: input has {c_in} channels, the kernel {c_w}"
        );
        let bias = Tensor::zeros([c_out], &x.device());
        let geometry = ConvGeometry2d::square(k, self.stride, self.padding);
        fused::conv2d(x, self.weight.val(), bias, geometry)
    }

    /// [`Self::forward`] as burn's `conv2d` on `[B, C, H, W]`, between transposes: what any
    /// backend and autodiff run, and the reference the fused path is tested against.
    pub fn forward_reference(&self, x: Tensor<4>) -> Tensor<4> {
        let (s, p) = (self.stride, self.padding);
        let options = ConvOptions::new([s, s], [p, p], [1, 1], 1);
        conv2d(x.permute([0, 3, 1, 2]), self.torch_kernel(), None, options).permute([0, 2, 3, 1])
    }

    /// The kernel in PyTorch's `[C_out, C_in, Kh, Kw]`.
    fn torch_kernel(&self) -> Tensor<4> {
        self.weight.val().permute([3, 2, 0, 1])
    }
}

impl KeyedModule for ChannelsLastConv2d {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        let key = join_key(prefix, "weight");
        self.weight = mapper.map(&key, Layout::ChannelsLast2d, self.weight);
        self
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;
    use crate::keys::{keyed_tensors, load_keyed, KeyNaming};
    use crate::test_util::{
        assert_close, assert_close_to, assert_same_output_and_input_gradient, values,
    };

    /// The trunk's layer shapes (7×7/2, 3×3/1, 3×3/2, 1×1/2) and odd sides, on a transposed
    /// (non-contiguous) input: fused equals burn's convolution, output and every gradient.
    #[test]
    fn fused_equals_burns_convolution_forward_and_gradients() {
        let device = Device::flex().autodiff();
        let init = Initializer::Normal {
            mean: 0.0,
            std: 0.2,
        };
        for ((c_in, c_out), k, s, p, side) in [
            ((3, 8), 7, 2, 3, 21),
            ((8, 8), 3, 1, 1, 9),
            ((8, 16), 3, 2, 1, 9),
            ((8, 16), 1, 2, 0, 10),
            ((4, 6), 1, 1, 0, 5),
        ] {
            let layer = ChannelsLastConv2d::new([c_in, c_out], k, s, p, &init, &device);
            let x = Tensor::<4>::random(
                [2, c_in, side, side + 2],
                Distribution::Normal(0.0, 1.0),
                &device,
            )
            .permute([0, 2, 3, 1])
            .require_grad();
            assert!(fused::supports(&x));
            let (fused, want) = (layer.forward(x.clone()), layer.forward_reference(x.clone()));
            let (g_fused, g_ref) = assert_same_output_and_input_gradient(&x, fused, want);
            let kernel = layer.weight.val();
            assert_close(
                &format!("kernel gradient, {k}×{k}/{s}"),
                values(kernel.grad(&g_fused).unwrap()),
                values(kernel.grad(&g_ref).unwrap()),
            );
        }
    }

    /// Blocks of images (a batch whose im2col matrix is over the blocking threshold) give the
    /// same output and gradients as the reference. The kernel gradient sums 74 k products per
    /// value, in another order on each side: 5e-4 of 1 + |value|.
    #[test]
    fn large_batches_computed_by_blocks_match_the_reference() {
        let device = Device::flex().autodiff();
        device.seed(9);
        let init = Initializer::Normal {
            mean: 0.0,
            std: 0.1,
        };
        let layer = ChannelsLastConv2d::new([16, 8], 3, 1, 1, &init, &device);
        // 32 images of 48 × 48 × (9·16) values: a 41 MiB matrix, blocks of 3 images (with
        // two or more threads).
        let x = Tensor::<4>::random([32, 48, 48, 16], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let (fused, want) = (layer.forward(x.clone()), layer.forward_reference(x.clone()));
        let (g_fused, g_ref) = assert_same_output_and_input_gradient(&x, fused, want);
        assert_close_to(
            "kernel gradient",
            values(layer.weight.val().grad(&g_fused).unwrap()),
            values(layer.weight.val().grad(&g_ref).unwrap()),
            5e-4,
        );
    }

    /// A PyTorch-layout kernel `[C_out, C_in, Kh, Kw]` loads into `[Kh, Kw, C_in, C_out]` and
    /// saves back unchanged.
    #[test]
    fn kernel_round_trips_through_pytorchs_layout() {
        let device = Device::flex();
        let init = Initializer::Zeros;
        let layer = ChannelsLastConv2d::new([2, 3], 3, 1, 1, &init, &device);
        let torch: Vec<f32> = (0..3 * 2 * 3 * 3).map(|i| i as f32).collect();
        let mut tensors = crate::tensor_map::TensorMap::new();
        tensors.insert(
            "weight",
            crate::tensor_map::HostTensor::new(vec![3, 2, 3, 3], torch.clone()),
        );
        let layer = load_keyed(layer, &tensors, "", KeyNaming::Original).unwrap();
        assert_eq!(layer.weight.dims(), [3, 3, 2, 3]);
        let ours = values(layer.weight.val());
        // Row-major flat indices: ours [ky][kx][i][o], torch [o][i][ky][kx].
        let (kernel, c_in, c_out) = (3, 2, 3);
        for (ky, kx, i, o) in [(2, 1, 0, 1), (0, 2, 1, 2), (1, 0, 1, 0)] {
            let at_ours = ((ky * kernel + kx) * c_in + i) * c_out + o;
            let at_torch = ((o * c_in + i) * kernel + ky) * kernel + kx;
            assert_eq!(ours[at_ours], torch[at_torch], "{ky} {kx} {i} {o}");
        }
        let saved = keyed_tensors(&layer, "");
        assert_eq!(saved.get("weight").unwrap().shape, [3, 2, 3, 3]);
        assert_eq!(saved.get("weight").unwrap().data, torch);
    }
}
