//! One layer of PyTorch's post-norm `nn.TransformerEncoder` (ReLU, no dropout) with frozen
//! weights as one op on host buffers — the dynamics model's encoder as DynaGuide runs it:
//! forward from the (noisy) action chunk's tokens, then the gradient with respect to those
//! tokens only. On an autodiff device the op is one tape node whose backward is written out
//! here; the weights are constants, so no weight gradient is computed. The op reads the
//! weights' own storage (no copy, so nothing can go stale) and its backward keeps them by
//! reference count.
//!
//! Per layer: `u = x + out_proj(Attn(in_proj x))`, `x₁ = LN₁(u)`,
//! `z = x₁ + linear2(relu(linear1 x₁))`, `y = LN₂(z)`. The backward keeps `qkv`, the
//! attention probabilities, `u`, the ReLU output and `z`.

use std::fmt;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Flex};
use burn_flex::FlexTensor;

use super::attention::{self, Heads};
use super::host_layers::{HostLayerNorm, HostLinear};
use super::{contiguous, tensor};

/// The layer's weights, in this order: `in_proj` weight `[W, 3W]` and bias, `out_proj`,
/// `linear1`, `linear2` (weight `[in, out]`, bias), `norm1` γ and β, `norm2` γ and β.
pub(super) const LAYER_WEIGHTS: usize = 12;

/// What the op needs besides its tensors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerSettings {
    /// Attention heads.
    pub heads: usize,
    /// Both LayerNorms' ε.
    pub epsilon: f64,
}

/// One `nn.TransformerEncoderLayer(norm_first=False, activation=relu)` on the host.
struct PostNormLayer<'a> {
    in_proj: HostLinear<&'a [f32]>,
    out_proj: HostLinear<&'a [f32]>,
    linear1: HostLinear<&'a [f32]>,
    linear2: HostLinear<&'a [f32]>,
    norm1: HostLayerNorm<&'a [f32]>,
    norm2: HostLayerNorm<&'a [f32]>,
    heads: usize,
}

/// What one layer's backward reads.
#[derive(Clone)]
struct LayerTape {
    qkv: Vec<f32>,
    probs: Vec<Vec<f32>>,
    u: Vec<f32>,
    hidden: Vec<f32>,
    z: Vec<f32>,
}

impl<'a> PostNormLayer<'a> {
    /// The layer over `weights` (contiguous, in [`LAYER_WEIGHTS`] order).
    fn new(weights: &'a [FlexTensor; LAYER_WEIGHTS], settings: LayerSettings) -> Self {
        let w = |i: usize| weights[i].as_slice::<f32>().expect("contiguous f32 weight");
        Self {
            in_proj: HostLinear::new(w(0), w(1)),
            out_proj: HostLinear::new(w(2), w(3)),
            linear1: HostLinear::new(w(4), w(5)),
            linear2: HostLinear::new(w(6), w(7)),
            norm1: HostLayerNorm::new(w(8), w(9), settings.epsilon),
            norm2: HostLayerNorm::new(w(10), w(11), settings.epsilon),
            heads: settings.heads,
        }
    }

    fn shape(&self, tokens: usize) -> Heads {
        Heads {
            tokens,
            width: self.in_proj.inputs,
            heads: self.heads,
        }
    }

    fn forward(&self, x: &[f32], tokens: usize, keep: bool) -> (Vec<f32>, Option<LayerTape>) {
        let qkv = self.in_proj.forward(x);
        let (context, probs) = attention::forward(&qkv, self.shape(tokens), keep);
        let mut u = x.to_vec();
        self.out_proj.add_into(&context, None, &mut u);
        let x1 = self.norm1.forward(&u);
        let mut hidden = self.linear1.forward(&x1);
        hidden.iter_mut().for_each(|h| *h = h.max(0.0));
        let mut z = x1;
        self.linear2.add_into(&hidden, None, &mut z);
        let y = self.norm2.forward(&z);
        let tape = keep.then_some(LayerTape {
            qkv,
            probs,
            u,
            hidden,
            z,
        });
        (y, tape)
    }

    fn backward(&self, tape: &LayerTape, dy: &[f32], tokens: usize) -> Vec<f32> {
        let dz = self.norm2.input_gradient(&tape.z, dy);
        let mut d_hidden = self.linear2.input_gradient(&dz);
        d_hidden
            .iter_mut()
            .zip(&tape.hidden)
            .for_each(|(d, h)| *d = if *h > 0.0 { *d } else { 0.0 });
        let mut dx1 = self.linear1.input_gradient(&d_hidden);
        dx1.iter_mut().zip(&dz).for_each(|(d, g)| *d += g);
        let du = self.norm1.input_gradient(&tape.u, &dx1);
        let d_context = self.out_proj.input_gradient(&du);
        let dqkv = attention::backward(&tape.qkv, &tape.probs, &d_context, self.shape(tokens));
        let mut dx = self.in_proj.input_gradient(&dqkv);
        dx.iter_mut().zip(&du).for_each(|(d, g)| *d += g);
        dx
    }
}

fn contiguous_weights(weights: [&FlexTensor; LAYER_WEIGHTS]) -> [FlexTensor; LAYER_WEIGHTS] {
    weights.map(contiguous)
}

/// `x` `[B, T, W]` through the layer; with its tape when `keep`.
fn run(
    x: &FlexTensor,
    weights: &[FlexTensor; LAYER_WEIGHTS],
    settings: LayerSettings,
    keep: bool,
) -> (FlexTensor, Option<LayerTape>) {
    let x = contiguous(x);
    let shape = x.layout().shape().to_vec();
    let [_, tokens, _] = shape[..] else {
        panic!("the frozen encoder layer takes [B, T, W], not {shape:?}")
    };
    let layer = PostNormLayer::new(weights, settings);
    let (y, tape) = layer.forward(x.as_slice::<f32>().expect("contiguous"), tokens, keep);
    (tensor(y, &shape), tape)
}

pub(super) fn forward(
    x: &FlexTensor,
    weights: [&FlexTensor; LAYER_WEIGHTS],
    settings: LayerSettings,
) -> FlexTensor {
    run(x, &contiguous_weights(weights), settings, false).0
}

pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    weights: [FloatTensor<Autodiff<Flex, C>>; LAYER_WEIGHTS],
    settings: LayerSettings,
) -> FloatTensor<Autodiff<Flex, C>> {
    let weights = contiguous_weights(std::array::from_fn(|i| weights[i].primitive()));
    let prep = FrozenLayerBackward
        .prepare::<C>([x.node()])
        .compute_bound()
        .stateful();
    match prep {
        OpsKind::Tracked(prep) => {
            let (y, tape) = run(x.primitive(), &weights, settings, true);
            let state = LayerState {
                weights,
                settings,
                tape: tape.expect("kept"),
                shape: x.primitive().layout().shape().to_vec(),
            };
            prep.finish(state, y)
        }
        OpsKind::UnTracked(prep) => prep.finish(run(x.primitive(), &weights, settings, false).0),
    }
}

#[derive(Clone)]
struct LayerState {
    weights: [FlexTensor; LAYER_WEIGHTS],
    settings: LayerSettings,
    tape: LayerTape,
    shape: Vec<usize>,
}

impl fmt::Debug for LayerState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "LayerState({:?}, {:?})", self.settings, self.shape)
    }
}

#[derive(Debug)]
struct FrozenLayerBackward;

impl Backward<Flex, 1> for FrozenLayerBackward {
    type State = LayerState;

    fn backward(self, ops: Ops<LayerState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let Some(node) = x_node else { return };
        let LayerState {
            weights,
            settings,
            tape,
            shape,
        } = ops.state;
        let dy = contiguous(&dy);
        let layer = PostNormLayer::new(&weights, settings);
        let dx = layer.backward(&tape, dy.as_slice::<f32>().expect("contiguous"), shape[1]);
        grads.register::<Flex>(node.id, tensor(dx, &shape));
    }
}
