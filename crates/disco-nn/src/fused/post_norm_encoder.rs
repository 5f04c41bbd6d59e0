//! PyTorch's post-norm `nn.TransformerEncoder` (ReLU, no dropout) with frozen weights as one
//! op on host buffers — the dynamics model's encoder as DynaGuide runs it: forward from the
//! (noisy) action chunk's tokens, then the gradient with respect to those tokens only. On an
//! autodiff device the op is one tape node whose backward is written out here; the weights
//! are constants, so no weight gradient is computed.
//!
//! Per layer: `u = x + out_proj(Attn(in_proj x))`, `x₁ = LN₁(u)`,
//! `z = x₁ + linear2(relu(linear1 x₁))`, `y = LN₂(z)`. The backward keeps each layer's input,
//! `qkv`, attention probabilities, `u`, ReLU output and `z`.

use std::fmt;
use std::sync::Arc;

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

/// One `nn.TransformerEncoderLayer(norm_first=False, activation=relu)` on the host.
pub(crate) struct PostNormLayer {
    pub(crate) in_proj: HostLinear,
    pub(crate) out_proj: HostLinear,
    pub(crate) linear1: HostLinear,
    pub(crate) linear2: HostLinear,
    pub(crate) norm1: HostLayerNorm,
    pub(crate) norm2: HostLayerNorm,
    pub(crate) heads: usize,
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

impl PostNormLayer {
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

/// The frozen encoder's layers, shared by the op and its backward.
#[derive(Clone)]
pub struct FrozenEncoder(pub(crate) Arc<Vec<PostNormLayer>>);

impl fmt::Debug for FrozenEncoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "FrozenEncoder({} layers)", self.0.len())
    }
}

/// `[B, T, W]` through every layer; with the tapes when `keep`.
fn run(x: &FlexTensor, encoder: &FrozenEncoder, keep: bool) -> (FlexTensor, Vec<LayerTape>) {
    let x = contiguous(x);
    let shape = x.layout().shape().to_vec();
    let [_, tokens, _] = shape[..] else {
        panic!("the frozen encoder takes [B, T, W], not {shape:?}")
    };
    let mut values = x.as_slice::<f32>().expect("contiguous").to_vec();
    let mut tapes = Vec::new();
    for layer in encoder.0.iter() {
        let (y, tape) = layer.forward(&values, tokens, keep);
        tapes.extend(tape);
        values = y;
    }
    (tensor(values, &shape), tapes)
}

pub(super) fn forward(x: &FlexTensor, encoder: &FrozenEncoder) -> FlexTensor {
    run(x, encoder, false).0
}

pub(super) fn record<C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    encoder: FrozenEncoder,
) -> FloatTensor<Autodiff<Flex, C>> {
    let prep = FrozenEncoderBackward
        .prepare::<C>([x.node()])
        .compute_bound()
        .stateful();
    match prep {
        OpsKind::Tracked(prep) => {
            let (y, tapes) = run(x.primitive(), &encoder, true);
            let shape = x.primitive().layout().shape().to_vec();
            prep.finish(
                EncoderState {
                    encoder,
                    tapes,
                    shape,
                },
                y,
            )
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(x.primitive(), &encoder)),
    }
}

#[derive(Clone)]
struct EncoderState {
    encoder: FrozenEncoder,
    tapes: Vec<LayerTape>,
    shape: Vec<usize>,
}

impl fmt::Debug for EncoderState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "EncoderState({:?}, {:?})", self.encoder, self.shape)
    }
}

#[derive(Debug)]
struct FrozenEncoderBackward;

impl Backward<Flex, 1> for FrozenEncoderBackward {
    type State = EncoderState;

    fn backward(self, ops: Ops<EncoderState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let Some(node) = x_node else { return };
        let EncoderState {
            encoder,
            tapes,
            shape,
        } = ops.state;
        let dy = contiguous(&dy);
        let mut d = dy.as_slice::<f32>().expect("contiguous").to_vec();
        for (layer, tape) in encoder.0.iter().zip(&tapes).rev() {
            d = layer.backward(tape, &d, shape[1]);
        }
        grads.register::<Flex>(node.id, tensor(d, &shape));
    }
}
