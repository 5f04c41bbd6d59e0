//! Low-rank adapters (LoRA) on the U-Net's convolutions: per-task capacity on a frozen trunk.
//!
//! Why: issue 8's anti-forgetting methods keep one trunk for every task and give each task a
//! small set of weights of its own. An adapter adds a rank-r correction to a frozen
//! convolution kernel,
//! ```text
//! W' = W + (α/r)·B·A        A: r × (C_in·K),  B: C_out × r
//! ```
//! so a task learns `r·(C_in·K + C_out)` numbers per convolution instead of `C_in·K·C_out`,
//! and the trunk — every other task's starting point — is never written.
//!
//! - **Start**: A is drawn Kaiming-uniform (±1/√(C_in·K), PyTorch LoRA's
//!   `kaiming_uniform_(a=√5)`) and B is zero, so ΔW = 0 and an adapted network computes
//!   exactly what its trunk does until the first update moves B.
//! - **Gradients** reach A and B only: [`with_adapters`] freezes every trunk parameter
//!   (`set_require_grad(false)`). The adapted kernel `W + ΔW` is an ordinary computed tensor
//!   fed to the convolution (the fused Flex kernel or the burn-op reference), whose backward
//!   returns the kernel's gradient to that tensor, and autodiff carries it on to A and B.
//! - **Keys**: an adapter is saved and loaded beside its convolution, as
//!   `<conv key>.lora_a` (PyTorch shape `[r, C_in, K]`: the kernel of a `Conv1d(C_in, r, K)`,
//!   which is A with its `C_in·K` columns in PyTorch's `c·K + j` order) and `<conv key>.lora_b`
//!   (`[C_out, r]`), through the same key walk as every other weight ([`crate::keys`]). A
//!   network without adapters has no such keys, so its checkpoints are exactly what they were;
//!   loading stays strict both ways (adapter keys into a plain network are unexpected, a
//!   checkpoint without them is missing them for an adapted one).
//! - **Transposed convolutions** (the upsamplers) are stored as their equivalent ordinary
//!   convolution ([`ChannelsLastConv1d`]); their adapter corrects that kernel, so `C_in` and
//!   `K` are the equivalent convolution's and the taps run in its (flipped) order.
//! - **Sampling** folds each adapter into its kernel once ([`merge_adapters`]): the same
//!   numbers as the adapted forward pass (it computes the same `W + ΔW`), at the trunk's cost.
//!
//! Every convolution of a module gets an adapter, the U-Net's residual 1×1 convolutions,
//! resamplers and final convolution included; its linear layers (step encoder, FiLM) and norms
//! stay as the trunk has them.
//!
//! Training touches only the adapters: [`adapters`] takes them out of a network as one
//! [`Adapters`] module — for an optimiser and an EMA that hold nothing of the trunk — and
//! [`set_adapters`] puts updated ones back.
//!
//! (burn 0.22's own `LoraAdapter` reparameterises a `Param` so that `val()` yields the
//! adapted weight; our key walk reads and writes parameters through `val()`, which would then
//! save the merged kernel under the trunk's key. Adapters here are modules beside the kernel.)

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::channels_last::ChannelsLastConv1d;
use crate::keys::{join_key, KeyMapper, KeyedModule, Layout};
use crate::seeded_init::{Init, SeededInit};

/// The shape of the adapters: rank r and scale numerator α (ΔW = (α/r)·B·A).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    /// The rank r of every adapter.
    pub rank: usize,
    /// α: ΔW is scaled by α/r, so the same α keeps the update's size comparable across ranks.
    pub alpha: f64,
}

impl Default for LoraConfig {
    /// Rank 8, α = 8.
    fn default() -> Self {
        Self::new(8)
    }
}

impl LoraConfig {
    /// Rank `rank` with α = r (a scale of 1).
    pub fn new(rank: usize) -> Self {
        Self {
            rank,
            alpha: rank as f64,
        }
    }

    pub fn with_alpha(mut self, alpha: f64) -> Self {
        self.alpha = alpha;
        self
    }

    /// α / r, the factor on B·A.
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }

    /// Checks the rank (≥ 1) and α (finite, positive).
    pub fn validate(&self) -> Result<(), String> {
        if self.rank == 0 {
            return Err("adapters need a rank of at least 1".into());
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(format!(
                "adapter alpha {} is not a positive number",
                self.alpha
            ));
        }
        Ok(())
    }
}

/// One convolution's adapter: ΔW = (α/r)·B·A, in the layer's kernel layout `[K, C_in, C_out]`.
#[derive(Module, Debug)]
pub struct LoraDelta {
    /// A as `[K, C_in, r]`: the kernel layout of the convolution it adapts, so `A` viewed as
    /// `[K·C_in, r]` times `B` is ΔW viewed as the convolution's GEMM operand `[K·C_in, C_out]`.
    a: Param<Tensor<3>>,
    /// B as `[r, C_out]` (PyTorch's `[C_out, r]` transposed).
    b: Param<Tensor<2>>,
    /// α / r.
    scale: f64,
}

impl LoraDelta {
    /// The correction to the kernel, `[K, C_in, C_out]`.
    pub fn delta(&self) -> Tensor<3> {
        let [k, c_in, rank] = self.a.dims();
        let c_out = self.b.dims()[1];
        self.a
            .val()
            .reshape([k * c_in, rank])
            .matmul(self.b.val().mul_scalar(self.scale))
            .reshape([k, c_in, c_out])
    }
}

impl KeyedModule for LoraDelta {
    /// `lora_a` as a PyTorch `Conv1d(C_in, r, K)` kernel `[r, C_in, K]`, `lora_b` as `[C_out, r]`.
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.a = mapper.map(&join_key(prefix, "lora_a"), Layout::KernelMajor, self.a);
        self.b = mapper.map(&join_key(prefix, "lora_b"), Layout::Transposed, self.b);
        self
    }
}

/// `weight` (`[K, C_in, C_out]`) with `adapter`'s correction, or as it is without one: the
/// kernel an adapted convolution computes with.
pub(crate) fn adapted_kernel(weight: Tensor<3>, adapter: Option<&LoraDelta>) -> Tensor<3> {
    match adapter {
        Some(adapter) => weight + adapter.delta(),
        None => weight,
    }
}

/// `module` with a fresh adapter of `config`'s shape on every convolution and every other
/// parameter frozen: it computes exactly what `module` does until its adapters train.
///
/// Each A is drawn, when first used, from its own stream of `seed` (streams in key order), so
/// the adapters depend on `seed` alone; B starts at zero. Nothing is drawn for adapters that a
/// checkpoint then overwrites.
///
/// # Panics
/// If a convolution has an adapter already (fold it in first: [`merge_adapters`]).
pub fn with_adapters<M: KeyedModule>(module: M, config: &LoraConfig, seed: u64) -> M {
    let mut attach = Attach {
        config,
        seed,
        init: None,
    };
    module.map_keys("", &mut attach)
}

/// Attaches adapters to the convolutions and freezes every parameter it passes.
struct Attach<'a> {
    config: &'a LoraConfig,
    seed: u64,
    /// Made at the first convolution, on its device.
    init: Option<SeededInit>,
}

impl KeyMapper for Attach<'_> {
    fn map<const D: usize>(
        &mut self,
        _: &str,
        _: Layout,
        param: Param<Tensor<D>>,
    ) -> Param<Tensor<D>> {
        param.set_require_grad(false)
    }

    fn map_conv(&mut self, key: &str, conv: ChannelsLastConv1d) -> ChannelsLastConv1d {
        assert!(
            conv.adapter.is_none(),
            "with_adapters: the convolution {key} has an adapter already"
        );
        let mut conv = conv.map_params(key, self);
        let [k, c_in, c_out] = conv.weight.lazy_shape().dims();
        let device: Device = conv.weight.lazy_device();
        let init = self
            .init
            .get_or_insert_with(|| SeededInit::new(self.seed, &device));
        let rank = self.config.rank;
        let bound = 1.0 / ((c_in * k) as f32).sqrt();
        conv.adapter = Some(LoraDelta {
            a: init.param([k, c_in, rank], Init::Uniform(bound)),
            b: init.param([rank, c_out], Init::Zeros),
            scale: self.config.scale(),
        });
        conv
    }
}

/// The adapters of a network, each with its convolution's key, as one module: what an
/// optimiser and an EMA of adapters alone hold. Keyed as in the network (`<conv key>.lora_a`,
/// `.lora_b`), so its tensors — optimiser moments, say — are saved and loaded under the
/// network's own adapter keys.
#[derive(Module, Debug)]
pub struct Adapters {
    deltas: Vec<LoraDelta>,
    #[module(skip)]
    keys: Vec<String>,
}

impl Adapters {
    /// The number of adapted convolutions.
    pub fn len(&self) -> usize {
        self.deltas.len()
    }

    /// Whether there is none (the network is not adapted).
    pub fn is_empty(&self) -> bool {
        self.deltas.is_empty()
    }
}

impl KeyedModule for Adapters {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.deltas = self
            .deltas
            .into_iter()
            .zip(&self.keys)
            .map(|(d, key)| d.map_keys(&join_key(prefix, key), mapper))
            .collect();
        self
    }
}

/// `module`'s adapters (the same parameters: their gradients are the network's), in key order.
pub fn adapters<M: KeyedModule + Clone>(module: &M) -> Adapters {
    struct Collect(Adapters);
    impl ConvWalk for Collect {
        fn conv(&mut self, key: &str, conv: ChannelsLastConv1d) -> ChannelsLastConv1d {
            if let Some(adapter) = &conv.adapter {
                self.0.deltas.push(adapter.clone());
                self.0.keys.push(key.to_string());
            }
            conv
        }
    }
    let mut walk = ConvsOnly(Collect(Adapters {
        deltas: Vec::new(),
        keys: Vec::new(),
    }));
    let _ = module.clone().map_keys("", &mut walk);
    walk.0 .0
}

/// `module` with its adapters replaced by `adapters` (from [`adapters`] of a network of the
/// same structure, e.g. after an optimiser step or averaged).
///
/// # Panics
/// If `adapters` are not those of `module`'s convolutions, key for key.
pub fn set_adapters<M: KeyedModule>(module: M, adapters: Adapters) -> M {
    struct Replace(std::iter::Zip<std::vec::IntoIter<LoraDelta>, std::vec::IntoIter<String>>);
    impl ConvWalk for Replace {
        fn conv(&mut self, key: &str, mut conv: ChannelsLastConv1d) -> ChannelsLastConv1d {
            if conv.adapter.is_some() {
                let (delta, expected) = self.0.next().expect("set_adapters: too few adapters");
                assert_eq!(expected, key, "set_adapters: adapters of another network");
                conv.adapter = Some(delta);
            }
            conv
        }
    }
    let mut replace = ConvsOnly(Replace(adapters.deltas.into_iter().zip(adapters.keys)));
    let module = module.map_keys("", &mut replace);
    assert!(
        replace.0 .0.next().is_none(),
        "set_adapters: more adapters than adapted convolutions"
    );
    module
}

/// `module` with every adapter folded into its kernel (`W ← W + ΔW`, detached) and removed:
/// the function the adapted network computes, at the plain network's cost and with its keys.
pub fn merge_adapters<M: KeyedModule>(module: M) -> M {
    struct Merge;
    impl ConvWalk for Merge {
        fn conv(&mut self, _: &str, mut conv: ChannelsLastConv1d) -> ChannelsLastConv1d {
            if let Some(adapter) = conv.adapter.take() {
                conv.weight = conv
                    .weight
                    .map(|w| adapted_kernel(w, Some(&adapter)).detach());
            }
            conv
        }
    }
    module.map_keys("", &mut ConvsOnly(Merge))
}

/// A walk over a network's convolutions alone, the shape of [`adapters`], [`set_adapters`] and
/// [`merge_adapters`]: [`ConvsOnly`] passes every other parameter through unchanged.
trait ConvWalk {
    fn conv(&mut self, key: &str, conv: ChannelsLastConv1d) -> ChannelsLastConv1d;
}

/// The [`KeyMapper`] of a [`ConvWalk`].
struct ConvsOnly<W>(W);

impl<W: ConvWalk> KeyMapper for ConvsOnly<W> {
    fn map<const D: usize>(&mut self, _: &str, _: Layout, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        p
    }

    fn map_conv(&mut self, key: &str, conv: ChannelsLastConv1d) -> ChannelsLastConv1d {
        self.0.conv(key, conv)
    }
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleMapper, ModuleVisitor};
    use burn::tensor::{Distribution, Gradients, TensorData};

    use super::*;
    use crate::keys::{keyed_tensors, load_keyed, KeyNaming};
    use crate::tensor_map::TensorMap;
    use crate::test_util::{assert_close, project, values};
    use crate::unet::{ConditionalUnet1D, ConditionalUnet1DConfig};
    use crate::{KeyProblem, WeightsError};

    const RANK: usize = 3;

    /// Two levels, kernel 3, FiLM: every kind of convolution (residual 1×1, down, up, final).
    fn tiny() -> ConditionalUnet1DConfig {
        ConditionalUnet1DConfig::new(3, 4)
            .with_down_dims(vec![8, 16])
            .with_kernel_size(3)
            .with_n_groups(4)
            .with_diffusion_step_embed_dim(8)
            .with_cond_predict_scale(true)
    }

    /// A fixed batch of 2: samples `[2, 4, 3]`, timesteps and conditions.
    fn inputs(device: &Device) -> (Tensor<3>, Tensor<1>, Tensor<2>) {
        let ramp = |n: usize, f: f32| {
            (0..n)
                .map(move |i| ((i as f32) * f).sin())
                .collect::<Vec<_>>()
        };
        (
            Tensor::from_data(TensorData::new(ramp(24, 0.7), [2, 4, 3]), device),
            Tensor::from_data(TensorData::new(vec![3.0f32, 41.0], [2]), device),
            Tensor::from_data(TensorData::new(ramp(8, 1.3), [2, 4]), device),
        )
    }

    fn run(model: &ConditionalUnet1D, device: &Device) -> Tensor<3> {
        let (x, t, g) = inputs(device);
        model.forward(x, t, Some(g))
    }

    fn is_adapter(key: &str) -> bool {
        key.ends_with(".lora_a") || key.ends_with(".lora_b")
    }

    /// `model`'s tensors with every `lora_b` set to fixed non-zero values, loaded back: an
    /// adapted network as it is after some training.
    fn trained_b(model: ConditionalUnet1D) -> ConditionalUnet1D {
        let mut tensors = keyed_tensors(&model, "");
        let keys: Vec<String> = tensors
            .keys()
            .filter(|k| k.ends_with(".lora_b"))
            .map(str::to_string)
            .collect();
        for (n, key) in keys.iter().enumerate() {
            let shape = tensors.get(key).unwrap().shape.clone();
            let len = shape.iter().product::<usize>();
            let data = (0..len)
                .map(|i| 0.3 * ((i + 7 * n) as f32 * 0.9).cos())
                .collect();
            tensors.insert(key.clone(), crate::HostTensor::new(shape, data));
        }
        load_keyed(model, &tensors, "", KeyNaming::Original).unwrap()
    }

    /// dL/dε at 0 of `loss(ε)` from central differences at steps `h` and `h/2`, extrapolated
    /// (Richardson): (4·D(h/2) − D(h)) / 3 with D(h) = (L(h) − L(−h)) / 2h cancels the h² term.
    fn extrapolated_difference(loss: impl Fn(f32) -> f64, h: f32) -> f64 {
        let central = |h: f32| (loss(h) - loss(-h)) / (2.0 * f64::from(h));
        (4.0 * central(h / 2.0) - central(h)) / 3.0
    }

    /// `model` with fixed weights in place of burn's random ones, which come from the
    /// backend's one RNG that the tests running beside this one draw from (and seed): so a
    /// finite-difference check sees the same function on every run. Weights are a sine
    /// scaled by 1/sqrt(fan-in); norm scales 1 and biases 0, each with a small ripple.
    fn fixed(model: ConditionalUnet1D) -> ConditionalUnet1D {
        let mut tensors = keyed_tensors(&model, "");
        let keys: Vec<String> = tensors.keys().map(str::to_string).collect();
        for (n, key) in keys.iter().enumerate() {
            let shape = tensors.get(key).unwrap().shape.clone();
            let len = shape.iter().product::<usize>();
            let fan_in = shape.iter().skip(1).product::<usize>().max(1) as f32;
            let wave = |i: usize| ((i + 13 * n) as f32 * 0.61).sin();
            let data = (0..len)
                .map(|i| match (shape.len(), key.ends_with(".weight")) {
                    (1, true) => 1.0 + 0.1 * wave(i),
                    (1, false) => 0.1 * wave(i),
                    _ => wave(i) / fan_in.sqrt(),
                })
                .collect();
            tensors.insert(key.clone(), crate::HostTensor::new(shape, data));
        }
        load_keyed(model, &tensors, "", KeyNaming::Original).unwrap()
    }

    #[test]
    fn zero_b_reproduces_the_trunk_exactly_and_adapters_sit_beside_their_convolutions() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let trunk = tiny().init(&device);
            let adapted = with_adapters(trunk.clone(), &LoraConfig::new(RANK), 1);
            assert_eq!(values(run(&trunk, &device)), values(run(&adapted, &device)));

            let plain = keyed_tensors(&trunk, "");
            let tensors = keyed_tensors(&adapted, "");
            let lora: Vec<&str> = tensors.keys().filter(|k| is_adapter(k)).collect();
            // 23 convolutions: 3 + 2 + 1 + 3 + 2 (down), 4 (mid), 3 + 2 + 1 (up), 1 + 1 (final).
            assert_eq!(lora.len(), 2 * 23);
            assert_eq!(adapters(&adapted).len(), 23);
            assert_eq!(tensors.len(), plain.len() + lora.len());
            for (key, t) in plain.iter() {
                assert_eq!(tensors.get(key), Some(t), "{key}");
            }
            let shape = |k: &str| tensors.get(k).unwrap().shape.clone();
            assert_eq!(shape("final_conv.1.lora_a"), [RANK, 8, 1]);
            assert_eq!(shape("final_conv.1.lora_b"), [3, RANK]);
            assert_eq!(
                shape("down_modules.0.0.blocks.0.block.0.lora_a"),
                [RANK, 3, 3]
            );
            assert_eq!(shape("up_modules.0.2.conv.lora_a"), [RANK, 8, 4]);
            assert!(tensors
                .iter()
                .filter(|(k, _)| k.ends_with(".lora_b"))
                .all(|(_, t)| t.data.iter().all(|&v| v == 0.0)));
        }
    }

    /// The fused kernel gets the adapted kernel as a computed tensor: its backward must hand
    /// the kernel's gradient back to it, as the burn-op reference's does.
    #[test]
    fn fused_convolution_passes_the_kernel_gradient_to_the_adapter() {
        let device = Device::flex().autodiff();
        for layer in [
            ChannelsLastConv1d::new(5, 6, 3, 1, 1, &device),
            ChannelsLastConv1d::new(6, 4, 1, 1, 0, &device),
            ChannelsLastConv1d::new(4, 4, 3, 2, 1, &device),
            ChannelsLastConv1d::transposed(4, 5, 4, 2, 1, &device),
        ] {
            let c_in = layer.weight.dims()[1];
            let layer = with_adapters(layer, &LoraConfig::new(2).with_alpha(3.0), 5);
            // B non-zero, so A's gradient is too.
            let mut adapter = adapters(&layer);
            adapter.deltas[0].b = Param::from_tensor(
                Tensor::random(
                    [2, layer.weight.dims()[2]],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                )
                .require_grad(),
            );
            let layer = set_adapters(layer, adapter);
            let x = Tensor::<3>::random([2, 6, c_in], Distribution::Normal(0.0, 1.0), &device);
            let g_fused = project(layer.forward(x.clone())).backward();
            let g_ref = project(layer.forward_reference(x)).backward();
            let delta = layer.adapter.as_ref().unwrap();
            let (a, b) = (delta.a.val(), delta.b.val());
            for (what, fused, reference) in [
                ("A", a.grad(&g_fused), a.grad(&g_ref)),
                (
                    "B",
                    b.grad(&g_fused).map(|g| g.unsqueeze::<3>()),
                    b.grad(&g_ref).map(|g| g.unsqueeze::<3>()),
                ),
            ] {
                assert_close(
                    &format!("{what} gradient"),
                    values(fused.expect("a fused gradient")),
                    values(reference.unwrap()),
                );
            }
            assert!(
                layer.weight.val().grad(&g_fused).is_none(),
                "the trunk is frozen"
            );
        }
    }

    /// Plain SGD on every parameter of `adapters` that has a gradient.
    fn sgd(adapters: Adapters, grads: &Gradients, lr: f64) -> Adapters {
        struct Step<'a>(&'a Gradients, f64);
        impl ModuleMapper for Step<'_> {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let grad = p
                    .val()
                    .grad(self.0)
                    .expect("every adapter tensor has a gradient");
                let lr = self.1;
                p.map(|t| Tensor::from_inner(t.inner() - grad.mul_scalar(lr)).require_grad())
            }
        }
        adapters.map(&mut Step(grads, lr))
    }

    /// How many of `model`'s parameters have a gradient in `grads`.
    fn with_gradient(model: &ConditionalUnet1D, grads: &Gradients) -> usize {
        struct Count<'a>(&'a Gradients, usize);
        impl ModuleVisitor for Count<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.1 += usize::from(p.val().grad(self.0).is_some());
            }
        }
        let mut count = Count(grads, 0);
        model.visit(&mut count);
        count.1
    }

    #[test]
    fn optimiser_steps_change_only_the_adapters() {
        let device = Device::flex().autodiff();
        let mut model = with_adapters(tiny().init(&device), &LoraConfig::new(RANK), 2);
        let trunk = keyed_tensors(&model.valid(), "");
        let mut before = trunk.clone();
        for step in 0..2 {
            let grads = run(&model, &device).square().mean().backward();
            let set = adapters(&model);
            assert_eq!(with_gradient(&model, &grads), 2 * set.len(), "A and B only");
            model = set_adapters(model, sgd(set, &grads, 0.1));
            let after = keyed_tensors(&model.valid(), "");
            for (key, t) in after.iter() {
                let changed = before.get(key) != Some(t);
                // B moves at once; A's gradient is zero until B is not, so A moves second.
                let expected = key.ends_with(".lora_b") || (step == 1 && key.ends_with(".lora_a"));
                assert_eq!(changed, expected, "step {step}: {key}");
                if !is_adapter(key) {
                    assert_eq!(trunk.get(key), Some(t), "{key}");
                }
            }
            before = after;
        }
    }

    /// The loss `Σ project(output)` of `tensors` loaded into an adapted tiny U-Net, in f64.
    fn loss_of(tensors: &TensorMap, device: &Device) -> f64 {
        let model = with_adapters(tiny().init(device), &LoraConfig::new(RANK), 0);
        let model = load_keyed(model, tensors, "", KeyNaming::Original).unwrap();
        let y = values(project(run(&model, device)));
        f64::from(y[0])
    }

    /// Central differences at steps h and h/2 combined by Richardson extrapolation
    /// (`extrapolated_difference`, h = 1e-2, each loss evaluated in f32 on the fused path)
    /// against the autodiff gradient of every adapter tensor of five convolutions, one entry
    /// of each, and along one direction through all adapters at once. The extrapolation
    /// cancels the O(h²) truncation term, which along the all-adapter direction is not small:
    /// the plain central difference there was 1e-2 · (1 + |g|) off at h = 1e-2 and fell as h²
    /// towards the autodiff value. What remains is O(h⁴) and the f32 rounding of the losses,
    /// ~1e-6, made ~1e-4 by the division by h. The bound is 1e-3 · (1 + |g|).
    #[test]
    fn adapter_gradients_match_finite_differences() {
        let device = Device::flex().autodiff();
        let model = trained_b(with_adapters(
            fixed(tiny().init(&device)),
            &LoraConfig::new(RANK),
            3,
        ));
        let tensors = keyed_tensors(&model.valid(), "");
        let grads = project(run(&model, &device)).backward();
        let mut grad_model = model.clone();
        // The gradients as a network of the same keys: lora_a/lora_b hold dL/dA, dL/dB.
        let mut set = adapters(&model);
        for d in &mut set.deltas {
            d.a = Param::from_tensor(d.a.val().grad(&grads).unwrap());
            d.b = Param::from_tensor(d.b.val().grad(&grads).unwrap());
        }
        grad_model = set_adapters(grad_model, set);
        let analytic = keyed_tensors(&grad_model.valid(), "");

        let (plain, step) = (Device::flex(), 1e-2f32);
        let shifted = |key: &str, index: usize, by: f32| {
            let mut t = tensors.clone();
            let mut h = t.get(key).unwrap().clone();
            h.data[index] += by;
            t.insert(key, h);
            t
        };
        let tolerance = |g: f64| 1e-3 * (1.0 + g.abs());
        for conv in [
            "down_modules.0.0.blocks.0.block.0",
            "down_modules.0.0.residual_conv",
            "down_modules.0.2.conv",
            "up_modules.0.2.conv",
            "final_conv.1",
        ] {
            for (tensor, index) in [("lora_a", 1), ("lora_b", 2)] {
                let key = format!("{conv}.{tensor}");
                let fd =
                    extrapolated_difference(|by| loss_of(&shifted(&key, index, by), &plain), step);
                let g = f64::from(analytic.get(&key).unwrap().data[index]);
                assert!(
                    (fd - g).abs() < tolerance(g),
                    "{key}[{index}]: FD {fd}, autodiff {g}"
                );
            }
        }
        // Along a unit vector v (a fixed ±1/√n pattern over the n adapter entries), so the
        // step moves the adapters by 1e-2 in all: dL/dε = g·v.
        let n: usize = tensors
            .iter()
            .filter(|(k, _)| is_adapter(k))
            .map(|(_, t)| t.data.len())
            .sum();
        let unit = 1.0 / (n as f32).sqrt();
        let direction = |i: usize| if i.is_multiple_of(3) { -unit } else { unit };
        let along = |by: f32| {
            let mut t = tensors.clone();
            for (n, key) in tensors.keys().filter(|k| is_adapter(k)).enumerate() {
                let mut h = t.get(key).unwrap().clone();
                h.data
                    .iter_mut()
                    .enumerate()
                    .for_each(|(i, v)| *v += by * direction(i + n));
                t.insert(key, h);
            }
            loss_of(&t, &plain)
        };
        let fd = extrapolated_difference(along, step);
        let g: f64 = analytic
            .iter()
            .filter(|(k, _)| is_adapter(k))
            .enumerate()
            .map(|(n, (_, t))| {
                t.data
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| f64::from(v) * f64::from(direction(i + n)))
                    .sum::<f64>()
            })
            .sum();
        assert!(
            (fd - g).abs() < tolerance(g),
            "directional: FD {fd}, autodiff {g}"
        );
    }

    #[test]
    fn adapted_checkpoints_round_trip_through_safetensors() {
        let device = Device::flex();
        let config = LoraConfig::new(RANK).with_alpha(1.5);
        let model = trained_b(with_adapters(tiny().init(&device), &config, 4));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adapted.safetensors");
        keyed_tensors(&model, "model.").write(&path, None).unwrap();
        let read = TensorMap::read(&path).unwrap();
        // Another seed: every adapter value must come from the file.
        let loaded = with_adapters(tiny().init(&device), &config, 77);
        let loaded = load_keyed(loaded, &read, "model.", KeyNaming::Original).unwrap();
        assert_eq!(
            keyed_tensors(&loaded, "model."),
            keyed_tensors(&model, "model.")
        );
        assert_eq!(values(run(&loaded, &device)), values(run(&model, &device)));
    }

    #[test]
    fn plain_checkpoints_load_as_before_and_loading_stays_strict() {
        let device = Device::flex();
        let trunk = tiny().init(&device);
        let plain = keyed_tensors(&trunk, "");
        assert!(plain.keys().all(|k| !k.contains("lora")));
        let reloaded = load_keyed(tiny().init(&device), &plain, "", KeyNaming::Original).unwrap();
        assert_eq!(
            values(run(&reloaded, &device)),
            values(run(&trunk, &device))
        );

        let config = LoraConfig::new(RANK);
        let adapted = keyed_tensors(&with_adapters(trunk.clone(), &config, 0), "");
        let problems = |r: Result<ConditionalUnet1D, WeightsError>| match r.unwrap_err() {
            WeightsError::Mismatch(p) => p,
            e => panic!("{e}"),
        };
        let missing = problems(load_keyed(
            with_adapters(tiny().init(&device), &config, 0),
            &plain,
            "",
            KeyNaming::Original,
        ));
        assert_eq!(missing.len(), 2 * 23);
        assert!(missing
            .iter()
            .all(|p| matches!(p, KeyProblem::Missing { key } if is_adapter(key))));
        let unexpected = problems(load_keyed(
            tiny().init(&device),
            &adapted,
            "",
            KeyNaming::Original,
        ));
        assert_eq!(unexpected.len(), 2 * 23);
        assert!(unexpected
            .iter()
            .all(|p| matches!(p, KeyProblem::Unexpected { key } if is_adapter(key))));
    }

    #[test]
    fn merging_folds_the_adapters_into_plain_kernels() {
        let device = Device::flex();
        let model = trained_b(with_adapters(
            tiny().init(&device),
            &LoraConfig::new(RANK),
            6,
        ));
        let merged = merge_adapters(model.clone());
        assert!(adapters(&merged).is_empty());
        assert_eq!(values(run(&merged, &device)), values(run(&model, &device)));
        let (before, after) = (keyed_tensors(&model, ""), keyed_tensors(&merged, ""));
        assert!(after.keys().all(|k| !is_adapter(k)));
        let w = "down_modules.0.0.blocks.0.block.0.weight";
        assert_ne!(before.get(w), after.get(w), "ΔW is in the kernel now");
    }
}
