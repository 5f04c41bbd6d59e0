//! Fused operations on burn's Flex CPU backend, each with a hand-written backward pass: the
//! channels-last convolution (1-D for the U-Net, 2-D for the ResNet trunk), GroupNorm with
//! its activation, max pooling, and the post-norm transformer encoder with frozen weights
//! (the dynamics model under DynaGuide: the gradient to its input only); and, tape free on
//! host buffers, the pre-norm ViT block (DINOv2's inference).
//!
//! The U-Net built from burn tensor ops spends most of a training update outside its GEMMs:
//! in re-layout copies, zero-filled allocations and one element-wise pass per op, forward and
//! backward (`results/policy.md` has the profiles). Each op here is one autodiff node whose
//! forward and backward work directly on the tensors' f32 storage.
//!
//! Only f32 tensors on the Flex backend (with or without autodiff) take these paths
//! ([`supports`]); the CUDA backend and other dtypes keep the burn-op compositions, which are
//! also the references the tests compare against, forward and gradient.
//!
//! The ops enter burn through its `backend_extension` mechanism: a backend trait implemented
//! for `Flex` (forward) and for `Autodiff<Flex>` (forward + recorded backward), called on the
//! dispatch backend.

mod attention;
mod conv;
mod copies;
mod gemm;
mod group_norm;
mod host_layers;
mod max_pool;
mod pointwise;
mod post_norm_encoder;
mod strips;
mod vit_block;

pub use conv::{ConvGeometry, ConvGeometry2d};
pub use gemm::counted_flops;
pub use group_norm::{Activation, NormSettings};
pub(crate) use host_layers::{HostLayerNorm, HostLinear};
pub use max_pool::PoolSettings;
pub use post_norm_encoder::LayerSettings;
pub(crate) use vit_block::PreNormBlock;

use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::ops::{Backward, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, DispatchDevice, Flex};
use burn::tensor::{DType, Tensor, TensorData};
use burn_flex::FlexTensor;

/// `lhs [m, k] · rhs [k, n]`, both row-major, by the GEMM the fused ops call (all of rayon's
/// threads): the matrix-product rate `disco bench roofline` measures the machine with.
///
/// # Panics
/// If an operand does not hold its `m·k` or `k·n` values.
pub fn row_major_matmul(m: usize, n: usize, k: usize, lhs: &[f32], rhs: &[f32]) -> Vec<f32> {
    assert!(
        lhs.len() == m * k && rhs.len() == k * n,
        "matmul operand sizes"
    );
    let (lhs, rhs) = (
        gemm::Strided::new(lhs, k as isize, 1),
        gemm::Strided::new(rhs, n as isize, 1),
    );
    gemm::matmul(m, n, k, lhs, rhs, gemm::Threads::Shared)
}

/// Whether the fused ops can run on `x`'s device and dtype.
pub fn supports<const D: usize>(x: &Tensor<D>) -> bool {
    x.dtype() == DType::F32 && on_flex(x)
}

/// Whether `x` lives on the Flex CPU backend (with or without autodiff), where the fused ops
/// run.
pub(crate) fn on_flex<const D: usize>(x: &Tensor<D>) -> bool {
    matches!(x.device().inner().as_dispatch(), DispatchDevice::Flex(_))
}

/// `x` `[B, T, C_in]` convolved with `weight` `[K, C_in, C_out]` plus `bias` `[C_out]`:
/// `[B, T_out, C_out]`. The caller checks [`supports`].
///
/// # Panics
/// If the shapes disagree with each other or with `geometry`.
pub fn conv1d(
    x: Tensor<3>,
    weight: Tensor<3>,
    bias: Tensor<1>,
    geometry: ConvGeometry,
) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as FusedBackend>::channels_last_conv(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        ConvGeometry2d::along_width(geometry),
    ))
}

/// `x` `[B, H, W, C_in]` convolved with `weight` `[Kh, Kw, C_in, C_out]` plus `bias`
/// `[C_out]`: `[B, H_out, W_out, C_out]`. The caller checks [`supports`].
///
/// # Panics
/// If the shapes disagree with each other or with `geometry`.
pub fn conv2d(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    geometry: ConvGeometry2d,
) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as FusedBackend>::channels_last_conv(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        geometry,
    ))
}

/// `activation(GroupNorm(x)·γ + β)` over `x` `[B, T, C]` or `[B, H, W, C]` with `gamma`,
/// `beta` `[C]`. The caller checks [`supports`].
///
/// # Panics
/// If the shapes disagree or `settings.groups` does not divide C.
pub fn group_norm_activation<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    settings: NormSettings,
) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedBackend>::group_norm_activation(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        settings,
    ))
}

/// Max pooling over `x` `[B, H, W, C]`. The caller checks [`supports`].
///
/// # Panics
/// If `x` is not 4-D or a side is too short for the window.
pub fn max_pool2d(x: Tensor<4>, settings: PoolSettings) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as FusedBackend>::channels_last_max_pool2d(
        x.into_dispatch(),
        settings,
    ))
}

/// A post-norm encoder layer's weights for [`frozen_post_norm_layer`], in burn's layouts:
/// each linear layer's weight `[in, out]` and bias, each LayerNorm's γ and β.
pub struct PostNormWeights {
    pub in_proj: (Tensor<2>, Tensor<1>),
    pub out_proj: (Tensor<2>, Tensor<1>),
    pub linear1: (Tensor<2>, Tensor<1>),
    pub linear2: (Tensor<2>, Tensor<1>),
    pub norm1: (Tensor<1>, Tensor<1>),
    pub norm2: (Tensor<1>, Tensor<1>),
}

/// `x` `[B, T, W]` through one post-norm encoder layer (ReLU, no dropout) whose weights are
/// frozen: on an autodiff device only `x` gets a gradient. The caller checks [`supports`] and
/// that no weight requires a gradient.
pub fn frozen_post_norm_layer(
    x: Tensor<3>,
    weights: PostNormWeights,
    settings: LayerSettings,
) -> Tensor<3> {
    let PostNormWeights {
        in_proj,
        out_proj,
        linear1,
        linear2,
        norm1,
        norm2,
    } = weights;
    Tensor::from_dispatch(<Dispatch as FusedBackend>::frozen_post_norm_layer(
        x.into_dispatch(),
        in_proj.0.into_dispatch(),
        in_proj.1.into_dispatch(),
        out_proj.0.into_dispatch(),
        out_proj.1.into_dispatch(),
        linear1.0.into_dispatch(),
        linear1.1.into_dispatch(),
        linear2.0.into_dispatch(),
        linear2.1.into_dispatch(),
        norm1.0.into_dispatch(),
        norm1.1.into_dispatch(),
        norm2.0.into_dispatch(),
        norm2.1.into_dispatch(),
        settings,
    ))
}

/// The fused ops as backend operations, so autodiff records each as one node.
#[backend_extension(Flex, Autodiff)]
pub trait FusedBackend: Backend {
    fn channels_last_conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: ConvGeometry2d,
    ) -> FloatTensor<Self>;

    fn group_norm_activation(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self>;

    fn channels_last_max_pool2d(x: FloatTensor<Self>, settings: PoolSettings) -> FloatTensor<Self>;

    #[allow(clippy::too_many_arguments)]
    fn frozen_post_norm_layer(
        x: FloatTensor<Self>,
        in_w: FloatTensor<Self>,
        in_b: FloatTensor<Self>,
        out_w: FloatTensor<Self>,
        out_b: FloatTensor<Self>,
        l1_w: FloatTensor<Self>,
        l1_b: FloatTensor<Self>,
        l2_w: FloatTensor<Self>,
        l2_b: FloatTensor<Self>,
        n1_g: FloatTensor<Self>,
        n1_b: FloatTensor<Self>,
        n2_g: FloatTensor<Self>,
        n2_b: FloatTensor<Self>,
        settings: LayerSettings,
    ) -> FloatTensor<Self>;
}

impl FusedBackend for Flex {
    fn channels_last_conv(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        geometry: ConvGeometry2d,
    ) -> FlexTensor {
        conv::forward(&x, &weight, &bias, geometry, true)
    }

    fn group_norm_activation(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        settings: NormSettings,
    ) -> FlexTensor {
        group_norm::forward(&x, &gamma, &beta, settings)
    }

    fn channels_last_max_pool2d(x: FlexTensor, settings: PoolSettings) -> FlexTensor {
        max_pool::forward(&x, settings)
    }

    fn frozen_post_norm_layer(
        x: FlexTensor,
        in_w: FlexTensor,
        in_b: FlexTensor,
        out_w: FlexTensor,
        out_b: FlexTensor,
        l1_w: FlexTensor,
        l1_b: FlexTensor,
        l2_w: FlexTensor,
        l2_b: FlexTensor,
        n1_g: FlexTensor,
        n1_b: FlexTensor,
        n2_g: FlexTensor,
        n2_b: FlexTensor,
        settings: LayerSettings,
    ) -> FlexTensor {
        let weights = [
            &in_w, &in_b, &out_w, &out_b, &l1_w, &l1_b, &l2_w, &l2_b, &n1_g, &n1_b, &n2_g, &n2_b,
        ];
        post_norm_encoder::forward(&x, weights, settings)
    }
}

impl<C: CheckpointStrategy> FusedBackend for Autodiff<Flex, C> {
    fn channels_last_conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        geometry: ConvGeometry2d,
    ) -> FloatTensor<Self> {
        conv::record::<C>(x, weight, bias, geometry)
    }

    fn group_norm_activation(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        settings: NormSettings,
    ) -> FloatTensor<Self> {
        group_norm::record::<C>(x, gamma, beta, settings)
    }

    fn channels_last_max_pool2d(x: FloatTensor<Self>, settings: PoolSettings) -> FloatTensor<Self> {
        max_pool::record::<C>(x, settings)
    }

    fn frozen_post_norm_layer(
        x: FloatTensor<Self>,
        in_w: FloatTensor<Self>,
        in_b: FloatTensor<Self>,
        out_w: FloatTensor<Self>,
        out_b: FloatTensor<Self>,
        l1_w: FloatTensor<Self>,
        l1_b: FloatTensor<Self>,
        l2_w: FloatTensor<Self>,
        l2_b: FloatTensor<Self>,
        n1_g: FloatTensor<Self>,
        n1_b: FloatTensor<Self>,
        n2_g: FloatTensor<Self>,
        n2_b: FloatTensor<Self>,
        settings: LayerSettings,
    ) -> FloatTensor<Self> {
        let weights = [
            in_w, in_b, out_w, out_b, l1_w, l1_b, l2_w, l2_b, n1_g, n1_b, n2_g, n2_b,
        ];
        post_norm_encoder::record::<C>(x, weights, settings)
    }
}

/// Records a fused op with three inputs as one autodiff node: `forward` runs on the inputs'
/// primitives and returns the output and whatever else the backward reuses; `state` turns the
/// inputs and that extra into `op`'s backward state, only when some input is tracked.
fn record_ternary<C, Op, Extra>(
    op: Op,
    [a, b, c]: [FloatTensor<Autodiff<Flex, C>>; 3],
    forward: impl FnOnce(&FlexTensor, &FlexTensor, &FlexTensor) -> (FlexTensor, Extra),
    state: impl FnOnce([FlexTensor; 3], Extra) -> Op::State,
) -> FloatTensor<Autodiff<Flex, C>>
where
    C: CheckpointStrategy,
    Op: Backward<Flex, 3>,
{
    let prep = op
        .prepare::<C>([a.node(), b.node(), c.node()])
        .compute_bound()
        .stateful();
    let (y, extra) = forward(a.primitive(), b.primitive(), c.primitive());
    match prep {
        OpsKind::Tracked(prep) => {
            let inputs = [a.into_primitive(), b.into_primitive(), c.into_primitive()];
            prep.finish(state(inputs, extra), y)
        }
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

/// Below this many elements the fused ops' own loops stay on one thread (rayon's hand-off
/// costs more than the work; batch-1 sampling has 16-row matrices).
const PARALLEL_ELEMENTS: usize = 1 << 16;

/// `t` itself when its f32 values are one contiguous run, a contiguous copy otherwise.
fn contiguous(t: &FlexTensor) -> FlexTensor {
    assert_eq!(t.dtype(), DType::F32, "the fused ops take f32 tensors");
    if t.as_slice::<f32>().is_some() {
        t.clone()
    } else {
        t.to_contiguous()
    }
}

fn tensor(values: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.to_vec()))
}
