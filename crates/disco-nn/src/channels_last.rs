//! The U-Net's convolutions and GroupNorm on channels-last activations `[B, T, C]`, each
//! convolution computed as ONE matrix product over the whole batch.
//!
//! Why not burn's `Conv1d`: on the Flex backend it multiplies one narrow matrix per sample
//! (the U-Net's sequences are only 16, 8 or 4 steps long, so 4–16 columns) and rebuilds the
//! weight layout on every call; a profile of the paper-size U-Net put most of its time in that
//! narrow GEMM kernel (issue 7). With activations kept as `[B, T, C]` and the kernel stored
//! `[K, C_in, C_out]`, a convolution is a gather of the K shifted windows into
//! `[B·T_out, K·C_in]` (one copy, in runs of C_in contiguous values) and one GEMM against the
//! kernel viewed — not copied — as `[K·C_in, C_out]`. The sequence dimension needs no
//! transposes either: the U-Net's input and output are already `[B, T, action_dim]`.
//!
//! Everything is plain burn tensor ops, so autodiff differentiates it. The kernels are keyed
//! in PyTorch's layouts ([`Layout::KernelMajor`], [`Layout::FlippedKernelMajor`]): reference
//! checkpoints load unchanged. Tests compare against burn's own layers, forward and gradient.

use burn::module::{Module, Param};
use burn::nn::GroupNorm;
use burn::nn::Initializer;
use burn::tensor::{Device, Tensor};

use crate::fused::{self, Activation, ConvGeometry, NormSettings};
use crate::keys::{join_key, KeyMapper, KeyedModule, Layout};
use crate::lora::{adapted_kernel, LoraDelta};
use crate::mish::mish;

/// A 1-D convolution (or transposed convolution) over `[B, T, C]`; groups and dilation 1.
///
/// A transposed convolution of stride s, kernel K and padding p is stored as its equivalent
/// ordinary convolution: s − 1 zeros inserted between input steps, K − 1 − p zero steps on
/// each side, the kernel flipped with its channel axes swapped. Half of that product
/// multiplies inserted zeros; the U-Net's two or three upsamplers are a small share of its
/// work, so the simplicity wins.
#[derive(Module, Debug)]
pub struct ChannelsLastConv1d {
    /// `[K, C_in, C_out]`.
    pub(crate) weight: Param<Tensor<3>>,
    pub(crate) bias: Param<Tensor<1>>,
    stride: usize,
    pad_left: usize,
    pad_right: usize,
    /// The stride of the transposed convolution this layer computes (1 otherwise).
    input_dilation: usize,
    /// Keyed as PyTorch's `ConvTranspose1d` (flipped, channel axes swapped).
    transposed: bool,
    /// A low-rank correction to `weight` ([`crate::lora`]); None for a plain layer.
    pub(crate) adapter: Option<LoraDelta>,
}

impl ChannelsLastConv1d {
    /// `Conv1d(c_in, c_out, kernel, stride, padding)` with PyTorch's default initialisation
    /// (weight and bias uniform in ±1/√(c_in·kernel)).
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        device: &Device,
    ) -> Self {
        let (weight, bias) = init([kernel, c_in, c_out], c_in * kernel, device);
        Self {
            weight,
            bias,
            stride,
            pad_left: padding,
            pad_right: padding,
            input_dilation: 1,
            transposed: false,
            adapter: None,
        }
    }

    /// `ConvTranspose1d(c_in, c_out, kernel, stride, padding)` (output padding 0) with
    /// PyTorch's default initialisation (±1/√(c_out·kernel)).
    ///
    /// # Panics
    /// If `padding ≥ kernel`.
    pub fn transposed(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        device: &Device,
    ) -> Self {
        assert!(
            padding < kernel,
            "ConvTranspose1d: padding {padding} ≥ kernel {kernel}"
        );
        let (weight, bias) = init([kernel, c_in, c_out], c_out * kernel, device);
        let pad = kernel - 1 - padding;
        Self {
            weight,
            bias,
            stride: 1,
            pad_left: pad,
            pad_right: pad,
            input_dilation: stride,
            transposed: true,
            adapter: None,
        }
    }

    /// `[B, T, C_in]` → `[B, T_out, C_out]`: `T_out = (T + 2p − K)/s + 1`, or
    /// `(T − 1)·s − 2p + K` for a transposed convolution.
    ///
    /// f32 on the Flex backend runs the fused kernel of `crate::fused`; anything else
    /// (the CUDA backend) the composition of burn ops in [`Self::forward_reference`].
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        if !fused::supports(&x) {
            return self.forward_reference(x);
        }
        let [k, c_w, _] = self.weight.dims();
        let c_in = x.dims()[2];
        assert_eq!(
            c_in, c_w,
            "ChannelsLastConv1d: input has {c_in} channels, the kernel {c_w}"
        );
        fused::conv1d(x, self.kernel(), self.bias.val(), self.geometry(k))
    }

    /// The kernel the layer computes with: `weight`, plus its adapter's correction if it has
    /// one (a computed tensor then, through which the gradient reaches the adapter).
    fn kernel(&self) -> Tensor<3> {
        adapted_kernel(self.weight.val(), self.adapter.as_ref())
    }

    fn geometry(&self, kernel: usize) -> ConvGeometry {
        ConvGeometry {
            kernel,
            stride: self.stride,
            pad_left: self.pad_left,
            pad_right: self.pad_right,
            input_dilation: self.input_dilation,
        }
    }

    /// [`Self::forward`] as plain burn tensor ops, which any backend and autodiff run: the
    /// zero-extended input's K shifted windows stacked into `[B·T_out, K·C_in]`, times the
    /// kernel viewed as `[K·C_in, C_out]`.
    pub fn forward_reference(&self, x: Tensor<3>) -> Tensor<3> {
        let x = dilate_steps(x, self.input_dilation);
        let [batch, steps, c_in] = x.dims();
        let [k, c_w, c_out] = self.weight.dims();
        assert_eq!(
            c_in, c_w,
            "ChannelsLastConv1d: input has {c_in} channels, the kernel {c_w}"
        );
        let (s, padded) = (self.stride, steps + self.pad_left + self.pad_right);
        assert!(
            padded >= k,
            "ChannelsLastConv1d: {steps} steps are too short for kernel {k}"
        );
        let out_steps = (padded - k) / s + 1;
        // Each tap reads `s · out_steps` steps from its start (see `window`).
        let extra = (k - 1 + s * out_steps).saturating_sub(padded);
        let x = pad_steps(x, self.pad_left, self.pad_right + extra);
        let cols = if k == 1 {
            window(x, 0, s, out_steps).reshape([batch * out_steps, c_in])
        } else {
            let taps = (0..k).map(|j| window(x.clone(), j, s, out_steps)).collect();
            // [B, T_out, K, C_in]: column j·C_in + c, the kernel's row order.
            Tensor::stack::<4>(taps, 2).reshape([batch * out_steps, k * c_in])
        };
        let y = cols.matmul(self.kernel().reshape([k * c_in, c_out]));
        (y + self.bias.val().reshape([1, c_out])).reshape([batch, out_steps, c_out])
    }
}

impl KeyedModule for ChannelsLastConv1d {
    /// Through [`KeyMapper::map_conv`], which maps `Self::map_params` unless the mapper
    /// works on the layer itself (the adapters of [`crate::lora`]).
    fn map_keys<M: KeyMapper>(self, prefix: &str, mapper: &mut M) -> Self {
        mapper.map_conv(prefix, self)
    }
}

impl ChannelsLastConv1d {
    /// Passes `weight` and `bias` (and an adapter's `lora_a`, `lora_b`) to `mapper` under
    /// `prefix`.
    pub(crate) fn map_params<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        let layout = if self.transposed {
            Layout::FlippedKernelMajor
        } else {
            Layout::KernelMajor
        };
        self.weight = mapper.map(&join_key(prefix, "weight"), layout, self.weight);
        self.bias = mapper.map(&join_key(prefix, "bias"), Layout::Same, self.bias);
        self.adapter = self.adapter.map(|a| a.map_keys(prefix, mapper));
        self
    }
}

/// Weight `[K, C_in, C_out]` and bias `[C_out]`, uniform in ±1/√fan_in (PyTorch's default;
/// the values are independent draws, so the layout does not change the distribution).
fn init(shape: [usize; 3], fan_in: usize, device: &Device) -> (Param<Tensor<3>>, Param<Tensor<1>>) {
    let init = Initializer::KaimingUniform {
        gain: 1.0 / 3f64.sqrt(),
        fan_out_only: false,
    };
    (
        init.init_with(shape, Some(fan_in), None, device),
        init.init_with([shape[2]], Some(fan_in), None, device),
    )
}

/// GroupNorm over `x` `[B, T, C]`: statistics per sample and group of `C / groups`
/// consecutive channels, over all steps (as `nn.GroupNorm` on `[B, C, T]`).
///
/// # Panics
/// If `x` does not have `norm.num_channels` channels.
pub fn group_norm(x: Tensor<3>, norm: &GroupNorm) -> Tensor<3> {
    let [batch, steps, channels] = x.dims();
    assert_eq!(
        channels, norm.num_channels,
        "channels_last::group_norm: {channels} channels, the layer has {}",
        norm.num_channels
    );
    let groups = norm.num_groups;
    let x = x.reshape([batch, steps, groups, channels / groups]);
    let mean = x.clone().mean_dim(1).mean_dim(3);
    let centered = x - mean;
    let var = centered.clone().square().mean_dim(1).mean_dim(3);
    let y = (centered / (var + norm.epsilon).sqrt()).reshape([batch, steps, channels]);
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) if norm.affine => {
            y * gamma.val().reshape([1, 1, channels]) + beta.val().reshape([1, 1, channels])
        }
        _ => y,
    }
}

/// `mish(group_norm(x, norm))`: the fused op of `crate::fused` for f32 on Flex with an affine
/// norm, the two burn-op compositions otherwise.
pub fn group_norm_mish(x: Tensor<3>, norm: &GroupNorm) -> Tensor<3> {
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) if norm.affine && fused::supports(&x) => {
            let settings = NormSettings {
                groups: norm.num_groups,
                epsilon: norm.epsilon,
                activation: Activation::Mish,
            };
            fused::group_norm_activation(x, gamma.val(), beta.val(), settings)
        }
        _ => mish(group_norm(x, norm)),
    }
}

/// `x` `[B, T, C]` with `factor − 1` zero steps between consecutive steps.
fn dilate_steps(x: Tensor<3>, factor: usize) -> Tensor<3> {
    if factor == 1 {
        return x;
    }
    let [batch, steps, channels] = x.dims();
    let zeros = Tensor::zeros([batch, steps, factor - 1, channels], &x.device());
    Tensor::cat(vec![x.unsqueeze_dim::<4>(2), zeros], 2)
        .reshape([batch, steps * factor, channels])
        .narrow(1, 0, (steps - 1) * factor + 1)
}

/// Steps `start, start + stride, …` (`len` of them) of `x` `[B, T, C]`; `x` must hold
/// `start + stride · len` steps.
fn window(x: Tensor<3>, start: usize, stride: usize, len: usize) -> Tensor<3> {
    if stride == 1 {
        return x.narrow(1, start, len);
    }
    let [batch, _, channels] = x.dims();
    x.narrow(1, start, stride * len)
        .reshape([batch, len, stride, channels])
        .narrow(2, 0, 1)
        .reshape([batch, len, channels])
}

/// `x` `[B, T, C]` with `left` and `right` zero steps added.
fn pad_steps(x: Tensor<3>, left: usize, right: usize) -> Tensor<3> {
    if left == 0 && right == 0 {
        return x;
    }
    let [batch, _, channels] = x.dims();
    let device = x.device();
    let mut parts = Vec::with_capacity(3);
    if left > 0 {
        parts.push(Tensor::zeros([batch, left, channels], &device));
    }
    parts.push(x);
    if right > 0 {
        parts.push(Tensor::zeros([batch, right, channels], &device));
    }
    Tensor::cat(parts, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::nn::{GroupNormConfig, PaddingConfig1d};
    use burn::tensor::Distribution;
    use burn::tensor::Gradients;

    use crate::keys::{keyed_tensors, load_keyed, KeyNaming};
    use crate::tensor_map::{HostTensor, TensorMap};
    use crate::test_util::{assert_close, project, values};

    /// Runs `ours` on `[B, T, C]` and `reference` on `[B, C, T]` for the same input; asserts
    /// equal outputs and input gradients; returns both gradient sets.
    fn compare(
        input: [usize; 3],
        ours: impl Fn(Tensor<3>) -> Tensor<3>,
        reference: impl Fn(Tensor<3>) -> Tensor<3>,
    ) -> (Gradients, Gradients) {
        let device = Device::flex().autodiff();
        let x = Tensor::<3>::random(input, Distribution::Normal(0.0, 1.0), &device).require_grad();
        let y_ours = ours(x.clone());
        let y_ref = reference(x.clone().swap_dims(1, 2)).swap_dims(1, 2);
        assert_eq!(y_ours.dims(), y_ref.dims());
        assert_close("output", values(y_ours.clone()), values(y_ref.clone()));
        let (g_ours, g_ref) = (project(y_ours).backward(), project(y_ref).backward());
        assert_close(
            "input gradient",
            values(x.grad(&g_ours).unwrap()),
            values(x.grad(&g_ref).unwrap()),
        );
        (g_ours, g_ref)
    }

    /// Our layer loaded with a PyTorch-layout kernel and bias.
    fn load(layer: ChannelsLastConv1d, weight: Tensor<3>, bias: Tensor<1>) -> ChannelsLastConv1d {
        let mut tensors = TensorMap::new();
        tensors.insert(
            "weight",
            HostTensor::new(weight.dims().to_vec(), values(weight)),
        );
        tensors.insert("bias", HostTensor::new(bias.dims().to_vec(), values(bias)));
        load_keyed(layer, &tensors, "", KeyNaming::Original).unwrap()
    }

    /// Our kernel gradient in PyTorch layout (through the same key walk as saving).
    fn torch_weight_grad(layer: &ChannelsLastConv1d, grads: &Gradients) -> Vec<f32> {
        let mut g = layer.clone();
        g.weight = Param::from_tensor(layer.weight.val().grad(grads).unwrap());
        keyed_tensors(&g, "").get("weight").unwrap().data.clone()
    }

    #[test]
    fn conv1d_matches_burn_forward_and_gradient() {
        let device = Device::flex().autodiff();
        for (c_in, c_out, k, stride, pad, steps) in [
            (7, 16, 5, 1, 2, 16),
            (16, 16, 3, 2, 1, 8),
            (16, 4, 1, 1, 0, 4),
            (3, 5, 3, 2, 1, 7),
        ] {
            let burn_conv = Conv1dConfig::new(c_in, c_out, k)
                .with_stride(stride)
                .with_padding(PaddingConfig1d::Explicit(pad, pad))
                .init(&device);
            let bias = burn_conv.bias.as_ref().unwrap().val();
            let ours = load(
                ChannelsLastConv1d::new(c_in, c_out, k, stride, pad, &device),
                burn_conv.weight.val(),
                bias.clone(),
            );
            let (g_ours, g_ref) = compare(
                [3, steps, c_in],
                |x| ours.forward(x),
                |x| burn_conv.forward(x),
            );
            assert_close(
                "kernel gradient",
                torch_weight_grad(&ours, &g_ours),
                values(burn_conv.weight.val().grad(&g_ref).unwrap()),
            );
            assert_close(
                "bias gradient",
                values(ours.bias.val().grad(&g_ours).unwrap()),
                values(bias.grad(&g_ref).unwrap()),
            );
        }
    }

    #[test]
    fn conv_transpose1d_matches_burn_forward_and_gradient() {
        let device = Device::flex().autodiff();
        for (c, k, stride, pad, steps) in [(8, 4, 2, 1, 4), (5, 3, 1, 1, 6), (4, 4, 2, 1, 1)] {
            let burn_conv = ConvTranspose1dConfig::new([c, c + 1], k)
                .with_stride(stride)
                .with_padding(pad)
                .init(&device);
            let bias = burn_conv.bias.as_ref().unwrap().val();
            let ours = load(
                ChannelsLastConv1d::transposed(c, c + 1, k, stride, pad, &device),
                burn_conv.weight.val(),
                bias.clone(),
            );
            let (g_ours, g_ref) =
                compare([2, steps, c], |x| ours.forward(x), |x| burn_conv.forward(x));
            assert_close(
                "kernel gradient",
                torch_weight_grad(&ours, &g_ours),
                values(burn_conv.weight.val().grad(&g_ref).unwrap()),
            );
            assert_close(
                "bias gradient",
                values(ours.bias.val().grad(&g_ours).unwrap()),
                values(bias.grad(&g_ref).unwrap()),
            );
        }
    }

    #[test]
    fn group_norm_matches_burn_forward_and_gradient() {
        let device = Device::flex().autodiff();
        let norm = GroupNormConfig::new(4, 16).init(&device);
        let (g_ours, g_ref) = compare([3, 8, 16], |x| group_norm(x, &norm), |x| norm.forward(x));
        for p in [norm.gamma.as_ref().unwrap(), norm.beta.as_ref().unwrap()] {
            assert_close(
                "affine gradient",
                values(p.val().grad(&g_ours).unwrap()),
                values(p.val().grad(&g_ref).unwrap()),
            );
        }
    }
}
