//! PyTorch's post-norm `nn.TransformerEncoder` (`batch_first=True`, `norm_first=False`, ReLU,
//! no final norm, no mask), weight-compatible with its state dict.
//!
//! burn-nn 0.22's `TransformerEncoder` computes the same function when configured with ReLU and
//! `norm_first = false`, but it is not a drop-in replacement here:
//! - its attention has separate `query`/`key`/`value` projections, where PyTorch packs them into
//!   one `in_proj_weight` `[3W, W]`, so a reference state dict cannot be mapped key by key;
//! - its dropout is on whenever the input lives on an autodiff device and the module's training
//!   flag is set, which is also the case for a guidance gradient through a trained model, and its
//!   masks come from burn's process-wide generator (not reproducible across threads or resumes);
//! - its initialisation is burn's, not PyTorch's.
//!
//! So the layer is written out here, in PyTorch's order:
//! ```text
//! x = norm1(x + dropout1(out_proj(attention(in_proj(x)))))      attention weights: dropout
//! x = norm2(x + dropout2(linear2(dropout(relu(linear1(x))))))
//! ```
//! Dropout is explicit: [`DropoutMasks::none`] (evaluation, guidance) or masks drawn from a
//! caller's generator (training).

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, RngCore};

use crate::fused;
use crate::keys::{join_key, KeyMapper, KeyedModule, Layout};
use crate::seeded_init::{Init, SeededInit};

/// Where dropout masks come from during one forward pass.
pub struct DropoutMasks<'a> {
    rng: Option<&'a mut dyn RngCore>,
}

impl<'a> DropoutMasks<'a> {
    /// No dropout: evaluation and inference (guidance gradients included).
    pub fn none() -> Self {
        Self { rng: None }
    }

    /// Training: every dropout site keeps each element with probability `1 − p` and scales the
    /// kept ones by `1/(1 − p)` (PyTorch's inverted dropout); the masks are drawn on the host from
    /// `rng`, so a seeded generator makes them reproducible.
    pub fn sampled(rng: &'a mut dyn RngCore) -> Self {
        Self { rng: Some(rng) }
    }

    /// Whether masks are drawn (training mode).
    pub fn is_active(&self) -> bool {
        self.rng.is_some()
    }

    /// `x` with dropout of probability `p` applied (unchanged when inactive or `p = 0`).
    pub fn apply<const D: usize>(&mut self, x: Tensor<D>, p: f64) -> Tensor<D> {
        let Some(rng) = self.rng.as_deref_mut() else {
            return x;
        };
        if p <= 0.0 {
            return x;
        }
        let keep = 1.0 - p;
        let (keep_f, scale) = (keep as f32, (1.0 / keep) as f32);
        let dims = x.dims();
        let n: usize = dims.iter().product();
        let mask: Vec<f32> = (0..n)
            .map(|_| {
                if rng.random::<f32>() < keep_f {
                    scale
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::<D>::from_data(TensorData::new(mask, dims), &x.device());
        x * mask
    }
}

/// Shape of a [`PostNormEncoder`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PostNormEncoderShape {
    /// Token width (`d_model`).
    pub width: usize,
    /// Number of layers.
    pub layers: usize,
    /// Attention heads (`nhead`); must divide `width`.
    pub heads: usize,
    /// Hidden width of the feed-forward block (`dim_feedforward`).
    pub feed_forward: usize,
    /// Dropout probability at every site, applied only in training.
    pub dropout: f64,
}

impl PostNormEncoderShape {
    /// A freshly initialised encoder, PyTorch's initialisation with every weight drawn from
    /// `seed` (see [`PostNormEncoder`]).
    ///
    /// # Panics
    /// If `heads` does not divide `width` or a size is zero.
    pub fn init(&self, device: &Device, seed: u64) -> PostNormEncoder {
        self.init_with(&mut SeededInit::new(seed, device), device)
    }

    pub(crate) fn init_with(&self, init: &mut SeededInit, device: &Device) -> PostNormEncoder {
        assert!(
            self.width > 0 && self.heads > 0 && self.feed_forward > 0,
            "PostNormEncoder: zero size in {self:?}"
        );
        assert!(
            self.width.is_multiple_of(self.heads),
            "PostNormEncoder: {} heads do not divide width {}",
            self.heads,
            self.width
        );
        let layers = (0..self.layers)
            .map(|_| PostNormEncoderLayer::init(self, init, device))
            .collect();
        PostNormEncoder { layers }
    }
}

/// A stack of [`PostNormEncoderLayer`]s (`nn.TransformerEncoder` without a final norm).
///
/// Initialisation follows PyTorch's distributions per layer (`in_proj_weight` Xavier-uniform,
/// `in_proj_bias` and `out_proj.bias` zero, the other linear layers `nn.Linear`'s default,
/// norms one/zero), but each layer is drawn independently: PyTorch deep-copies one initialised
/// layer `num_layers` times, so its layers start identical.
#[derive(Module, Debug)]
pub struct PostNormEncoder {
    layers: Vec<PostNormEncoderLayer>,
}

impl PostNormEncoder {
    /// `[B, T, W]` → `[B, T, W]` through every layer. Without dropout, with weights that take
    /// no gradient (DynaGuide's model: off the autodiff device, or on it after `no_grad`) and
    /// on burn's Flex CPU backend, each layer runs as one fused op on host buffers
    /// (`fused::frozen_post_norm_layer`), whose backward gives `x` its gradient; otherwise as
    /// burn ops ([`forward_reference`](Self::forward_reference)).
    pub fn forward(&self, x: Tensor<3>, dropout: &mut DropoutMasks) -> Tensor<3> {
        let frozen = self
            .layers
            .first()
            .is_some_and(|l| !l.in_proj.weight.val().is_require_grad());
        if frozen && !dropout.is_active() && fused::supports(&x) {
            return self.layers.iter().fold(x, |x, l| {
                let settings = fused::LayerSettings {
                    heads: l.heads,
                    epsilon: LAYER_NORM_EPS,
                };
                fused::frozen_post_norm_layer(x, l.weights(), settings)
            });
        }
        self.forward_reference(x, dropout)
    }

    /// [`forward`](Self::forward) composed of burn tensor ops, on any device.
    pub fn forward_reference(&self, x: Tensor<3>, dropout: &mut DropoutMasks) -> Tensor<3> {
        self.layers
            .iter()
            .fold(x, |x, layer| layer.forward(x, dropout))
    }

    /// Number of layers.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }
}

impl KeyedModule for PostNormEncoder {
    /// `layers.{i}.…`, as `nn.TransformerEncoder`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.layers = self
            .layers
            .into_iter()
            .enumerate()
            .map(|(i, l)| l.map_keys(&join_key(prefix, &format!("layers.{i}")), mapper))
            .collect();
        self
    }
}

/// `nn.TransformerEncoderLayer`'s LayerNorm ε (PyTorch's and burn's default).
const LAYER_NORM_EPS: f64 = 1e-5;

/// One `nn.TransformerEncoderLayer(d_model, nhead, dim_feedforward, dropout, activation=relu,
/// batch_first=True, norm_first=False)`, LayerNorm ε = 1e-5.
#[derive(Module, Debug)]
pub struct PostNormEncoderLayer {
    /// `self_attn.in_proj_{weight,bias}`: W → 3W, columns q, k, v.
    in_proj: Linear,
    /// `self_attn.out_proj`.
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    heads: usize,
    dropout: f64,
}

impl PostNormEncoderLayer {
    fn init(shape: &PostNormEncoderShape, init: &mut SeededInit, device: &Device) -> Self {
        let (w, ff) = (shape.width, shape.feed_forward);
        // xavier_uniform_ on the [3W, W] in_proj_weight: fan_in W, fan_out 3W.
        let xavier = (6.0 / (4 * w) as f32).sqrt();
        let out_bound = 1.0 / (w as f32).sqrt();
        Self {
            in_proj: init.linear_zero_bias(w, 3 * w, Init::Uniform(xavier)),
            out_proj: init.linear_zero_bias(w, w, Init::Uniform(out_bound)),
            linear1: init.linear(w, ff),
            linear2: init.linear(ff, w),
            norm1: LayerNormConfig::new(w)
                .with_epsilon(LAYER_NORM_EPS)
                .init(device),
            norm2: LayerNormConfig::new(w)
                .with_epsilon(LAYER_NORM_EPS)
                .init(device),
            heads: shape.heads,
            dropout: shape.dropout,
        }
    }

    /// The weights as the fused op takes them.
    fn weights(&self) -> fused::PostNormWeights {
        let linear = |l: &Linear| {
            let bias = l
                .bias
                .as_ref()
                .expect("the encoder's linear layers have biases");
            (l.weight.val(), bias.val())
        };
        let norm = |n: &LayerNorm| {
            let beta = n
                .beta
                .as_ref()
                .expect("the encoder's LayerNorms have a bias");
            (n.gamma.val(), beta.val())
        };
        fused::PostNormWeights {
            in_proj: linear(&self.in_proj),
            out_proj: linear(&self.out_proj),
            linear1: linear(&self.linear1),
            linear2: linear(&self.linear2),
            norm1: norm(&self.norm1),
            norm2: norm(&self.norm2),
        }
    }

    /// `[B, T, W]` → `[B, T, W]`.
    pub fn forward(&self, x: Tensor<3>, dropout: &mut DropoutMasks) -> Tensor<3> {
        let [b, t, w] = x.dims();
        let (h, p) = (self.heads, self.dropout);
        let dh = w / h;
        let qkv = self.in_proj.forward(x.clone());
        let head = |i: usize| {
            qkv.clone()
                .slice([0..b, 0..t, i * w..(i + 1) * w])
                .reshape([b, t, h, dh])
                .swap_dims(1, 2)
        };
        let (q, k, v) = (head(0), head(1), head(2));
        let scores = q.matmul(k.swap_dims(2, 3)).div_scalar((dh as f32).sqrt());
        let weights = dropout.apply(softmax(scores, 3), p);
        let context = weights.matmul(v).swap_dims(1, 2).reshape([b, t, w]);
        let attended = self.out_proj.forward(context);
        let x = self.norm1.forward(x + dropout.apply(attended, p));
        let hidden = dropout.apply(relu(self.linear1.forward(x.clone())), p);
        let ff = self.linear2.forward(hidden);
        self.norm2.forward(x + dropout.apply(ff, p))
    }
}

impl KeyedModule for PostNormEncoderLayer {
    /// PyTorch's keys in registration order: `self_attn.in_proj_weight`, `self_attn.in_proj_bias`,
    /// `self_attn.out_proj.*`, `linear1.*`, `linear2.*`, `norm1.*`, `norm2.*`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        let attn = join_key(prefix, "self_attn");
        self.in_proj.weight = mapper.map(
            &join_key(&attn, "in_proj_weight"),
            Layout::Transposed,
            self.in_proj.weight,
        );
        self.in_proj.bias = self
            .in_proj
            .bias
            .map(|b| mapper.map(&join_key(&attn, "in_proj_bias"), Layout::Same, b));
        self.out_proj = self.out_proj.map_keys(&join_key(&attn, "out_proj"), mapper);
        self.linear1 = self.linear1.map_keys(&join_key(prefix, "linear1"), mapper);
        self.linear2 = self.linear2.map_keys(&join_key(prefix, "linear2"), mapper);
        self.norm1 = self.norm1.map_keys(&join_key(prefix, "norm1"), mapper);
        self.norm2 = self.norm2.map_keys(&join_key(prefix, "norm2"), mapper);
        self
    }
}

impl KeyedModule for LayerNorm {
    /// burn's `gamma`/`beta` are PyTorch's `weight`/`bias`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.gamma = mapper.map(&join_key(prefix, "weight"), Layout::Same, self.gamma);
        self.beta = self
            .beta
            .map(|b| mapper.map(&join_key(prefix, "bias"), Layout::Same, b));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keys::keyed_tensors;
    use burn::module::Param;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn host(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_into_vec_as::<f32>().unwrap()
    }

    /// PyTorch's post-norm layer computed by hand in f64 from the torch-layout weights:
    /// `x = LN1(x + SA(x)); x = LN2(x + W2 relu(W1 x + b1) + b2)`, LayerNorm with biased
    /// variance and ε = 1e-5, attention softmax(q kᵀ/√d_h) v per head.
    fn reference_layer(
        tensors: &crate::TensorMap,
        x: &[f32],
        t: usize,
        w: usize,
        h: usize,
    ) -> Vec<f64> {
        let get = |k: &str| -> Vec<f64> {
            tensors
                .get(k)
                .unwrap_or_else(|| panic!("{k}"))
                .data
                .iter()
                .map(|&v| f64::from(v))
                .collect()
        };
        // y = M x + b with M [out, in] row-major (torch layout).
        let affine = |m: &[f64], b: &[f64], x: &[f64], d_in: usize| -> Vec<f64> {
            (0..b.len())
                .map(|o| b[o] + (0..d_in).map(|i| m[o * d_in + i] * x[i]).sum::<f64>())
                .collect()
        };
        let layer_norm = |x: &[f64], g: &[f64], b: &[f64]| -> Vec<f64> {
            let n = x.len() as f64;
            let mean = x.iter().sum::<f64>() / n;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            x.iter()
                .enumerate()
                .map(|(i, v)| (v - mean) / (var + 1e-5).sqrt() * g[i] + b[i])
                .collect()
        };
        let (w_in, b_in) = (
            get("self_attn.in_proj_weight"),
            get("self_attn.in_proj_bias"),
        );
        let (w_out, b_out) = (
            get("self_attn.out_proj.weight"),
            get("self_attn.out_proj.bias"),
        );
        let (w1, b1, w2, b2) = (
            get("linear1.weight"),
            get("linear1.bias"),
            get("linear2.weight"),
            get("linear2.bias"),
        );
        let ff = b1.len();
        let rows: Vec<Vec<f64>> = (0..t)
            .map(|i| {
                x[i * w..(i + 1) * w]
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect()
            })
            .collect();
        let qkv: Vec<Vec<f64>> = rows.iter().map(|r| affine(&w_in, &b_in, r, w)).collect();
        let dh = w / h;
        let mut context = vec![vec![0.0; w]; t];
        for head in 0..h {
            for i in 0..t {
                let q = &qkv[i][head * dh..(head + 1) * dh];
                let scores: Vec<f64> = (0..t)
                    .map(|j| {
                        let k = &qkv[j][w + head * dh..w + (head + 1) * dh];
                        q.iter().zip(k).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt()
                    })
                    .collect();
                let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let exp: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                let z: f64 = exp.iter().sum();
                for (j, e) in exp.iter().enumerate() {
                    for d in 0..dh {
                        context[i][head * dh + d] += e / z * qkv[j][2 * w + head * dh + d];
                    }
                }
            }
        }
        let mut out = Vec::new();
        for i in 0..t {
            let sa = affine(&w_out, &b_out, &context[i], w);
            let x1: Vec<f64> = rows[i].iter().zip(&sa).map(|(a, b)| a + b).collect();
            let x1 = layer_norm(&x1, &get("norm1.weight"), &get("norm1.bias"));
            let hidden: Vec<f64> = affine(&w1, &b1, &x1, w)
                .into_iter()
                .map(|v| v.max(0.0))
                .collect();
            let f = affine(&w2, &b2, &hidden, ff);
            let x2: Vec<f64> = x1.iter().zip(&f).map(|(a, b)| a + b).collect();
            out.extend(layer_norm(&x2, &get("norm2.weight"), &get("norm2.bias")));
        }
        out
    }

    /// Gives every parameter distinct non-trivial values (norm weights and all biases
    /// included), so that no term of the layer can hide behind a zero or a one.
    fn scramble<M: Module>(module: M, seed: u64) -> M {
        struct Scramble(ChaCha8Rng);
        impl burn::module::ModuleMapper for Scramble {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let rng = &mut self.0;
                param.map(|t| {
                    let dims = t.dims();
                    let n: usize = dims.iter().product();
                    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-0.8f32..0.8)).collect();
                    Tensor::from_data(TensorData::new(v, dims), &t.device())
                })
            }
        }
        module.map(&mut Scramble(ChaCha8Rng::seed_from_u64(seed)))
    }

    #[test]
    fn layer_matches_pytorch_post_norm_computed_by_hand() {
        let device = Device::flex();
        let shape = PostNormEncoderShape {
            width: 4,
            layers: 1,
            heads: 2,
            feed_forward: 3,
            dropout: 0.1,
        };
        let encoder = scramble(shape.init(&device, 3), 11);
        let (t, w) = (3, 4);
        let x: Vec<f32> = (0..t * w)
            .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.3)
            .collect();
        let got = host(encoder.forward(
            Tensor::from_data(TensorData::new(x.clone(), [1, t, w]), &device),
            &mut DropoutMasks::none(),
        ));
        let tensors = keyed_tensors(&encoder.layers[0], "");
        let expected = reference_layer(&tensors, &x, t, w, 2);
        for (g, e) in got.iter().zip(&expected) {
            assert!((f64::from(*g) - e).abs() < 1e-5, "{got:?} vs {expected:?}");
        }
    }

    #[test]
    fn frozen_encoder_equals_the_burn_ops_in_output_and_input_gradient() {
        let shape = PostNormEncoderShape {
            width: 8,
            layers: 2,
            heads: 2,
            feed_forward: 6,
            dropout: 0.1,
        };
        // Weights off the tape (as DynaGuide's model), the input on it.
        let encoder = scramble(shape.init(&Device::flex(), 4), 12);
        let tape = Device::flex().autodiff();
        let x: Vec<f32> = (0..2 * 5 * 8)
            .map(|i| ((i * 13 % 17) as f32 - 8.0) * 0.2)
            .collect();
        let x = Tensor::<3>::from_data(TensorData::new(x, [2, 5, 8]), &tape).require_grad();
        assert!(
            fused::supports(&x),
            "the fused op takes autodiff Flex inputs"
        );
        let fused = encoder.forward(x.clone(), &mut DropoutMasks::none());
        let reference = encoder.forward_reference(x.clone(), &mut DropoutMasks::none());
        crate::test_util::assert_same_output_and_input_gradient(&x, fused, reference);
        // Weights that train take the burn ops, so they get their gradients.
        let trainable = shape.init(&tape, 4);
        assert!(trainable.layers[0].in_proj.weight.val().is_require_grad());
        let y = trainable.forward(x, &mut DropoutMasks::none());
        let grads = y.sum().backward();
        assert!(trainable.layers[1].linear2.weight.grad(&grads).is_some());
    }

    #[test]
    fn pytorch_keys_and_shapes() {
        let shape = PostNormEncoderShape {
            width: 8,
            layers: 2,
            heads: 2,
            feed_forward: 5,
            dropout: 0.0,
        };
        let tensors = keyed_tensors(&shape.init(&Device::flex(), 0), "enc.");
        let keys: Vec<(String, Vec<usize>)> = tensors
            .iter()
            .filter(|(k, _)| k.starts_with("enc.layers.1."))
            .map(|(k, t)| (k.to_string(), t.shape.clone()))
            .collect();
        let expected = [
            ("enc.layers.1.linear1.bias", vec![5]),
            ("enc.layers.1.linear1.weight", vec![5, 8]),
            ("enc.layers.1.linear2.bias", vec![8]),
            ("enc.layers.1.linear2.weight", vec![8, 5]),
            ("enc.layers.1.norm1.bias", vec![8]),
            ("enc.layers.1.norm1.weight", vec![8]),
            ("enc.layers.1.norm2.bias", vec![8]),
            ("enc.layers.1.norm2.weight", vec![8]),
            ("enc.layers.1.self_attn.in_proj_bias", vec![24]),
            ("enc.layers.1.self_attn.in_proj_weight", vec![24, 8]),
            ("enc.layers.1.self_attn.out_proj.bias", vec![8]),
            ("enc.layers.1.self_attn.out_proj.weight", vec![8, 8]),
        ];
        let expected: Vec<(String, Vec<usize>)> = expected
            .iter()
            .map(|(k, s)| (k.to_string(), s.clone()))
            .collect();
        assert_eq!(keys, expected);
        assert_eq!(tensors.len(), 24);
        // PyTorch's initialisation: zero attention biases, unit norms, Xavier bound on in_proj.
        assert!(tensors
            .get("enc.layers.0.self_attn.in_proj_bias")
            .unwrap()
            .data
            .iter()
            .all(|&v| v == 0.0));
        assert!(tensors
            .get("enc.layers.0.norm2.weight")
            .unwrap()
            .data
            .iter()
            .all(|&v| v == 1.0));
        let bound = (6.0f32 / 32.0).sqrt();
        let w_in = &tensors
            .get("enc.layers.0.self_attn.in_proj_weight")
            .unwrap()
            .data;
        assert!(
            w_in.iter().all(|v| v.abs() <= bound) && w_in.iter().any(|v| v.abs() > bound / 2.0)
        );
    }

    #[test]
    fn dropout_is_inverted_and_only_drawn_when_sampled() {
        let device = Device::flex();
        let x = Tensor::<2>::ones([200, 50], &device);
        let same = DropoutMasks::none().apply(x.clone(), 0.5);
        assert_eq!(same.into_data(), x.clone().into_data());
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let y: Vec<f32> = DropoutMasks::sampled(&mut rng)
            .apply(x, 0.25)
            .into_data()
            .try_into_vec_as()
            .unwrap();
        let kept = y.iter().filter(|&&v| v != 0.0).count() as f64 / y.len() as f64;
        assert!((kept - 0.75).abs() < 0.02, "kept {kept}");
        assert!(y.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    }
}
