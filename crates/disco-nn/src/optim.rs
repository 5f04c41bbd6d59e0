//! AdamW whose moments live in two copies of the model, so that they are saved and restored by
//! the same reference key names as the weights ([`keyed_tensors`] / [`load_keyed`]).
//!
//! burn's own optimisers key their state by `ParamId`, which a keyed load does not preserve
//! (every freshly initialised module draws new ids), so a resumed run could not find its
//! moments. Holding them as modules also gives a resumed load the same strict key and shape
//! checks as the weights.

use burn::config::Config;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};

use crate::{keyed_tensors, load_keyed, KeyNaming, KeyedModule, TensorMap, WeightsError};

/// PyTorch's `AdamW` hyper-parameters; the defaults are the reference policy's.
#[derive(Config, Debug, PartialEq)]
pub struct AdamWConfig {
    #[config(default = 0.95)]
    pub beta1: f64,
    #[config(default = 0.999)]
    pub beta2: f64,
    #[config(default = 1e-8)]
    pub epsilon: f64,
    /// Decoupled weight decay (`θ ← θ·(1 − lr·wd)` before the Adam step).
    #[config(default = 1e-6)]
    pub weight_decay: f64,
}

/// AdamW state for a model of type `M`: first and second moments shaped as the model.
#[derive(Clone, Debug)]
pub struct AdamW<M> {
    config: AdamWConfig,
    exp_avg: M,
    exp_avg_sq: M,
    steps: u64,
}

/// Key prefixes of the two moments inside a checkpoint's tensor map (PyTorch's state names).
const EXP_AVG: &str = "exp_avg.";
const EXP_AVG_SQ: &str = "exp_avg_sq.";

impl<M: Module + KeyedModule> AdamW<M> {
    /// Fresh state (zero moments) for `model`.
    pub fn new(config: AdamWConfig, model: &M) -> Self {
        let zeros = model.valid().map(&mut Zeros);
        Self {
            config,
            exp_avg: zeros.clone(),
            exp_avg_sq: zeros,
            steps: 0,
        }
    }

    /// State saved by [`to_tensors`](Self::to_tensors) under `prefix`, after `steps` updates.
    /// `template` gives the structure (a freshly initialised model of the right config).
    pub fn from_tensors(
        config: AdamWConfig,
        template: &M,
        tensors: &TensorMap,
        prefix: &str,
        steps: u64,
    ) -> Result<Self, WeightsError> {
        let template = template.valid();
        let load = |name: &str| {
            load_keyed(
                template.clone(),
                tensors,
                &format!("{prefix}{name}"),
                KeyNaming::Original,
            )
        };
        Ok(Self {
            exp_avg: load(EXP_AVG)?,
            exp_avg_sq: load(EXP_AVG_SQ)?,
            config,
            steps,
        })
    }

    /// Both moments on the host, each parameter's under `prefix` + `exp_avg.` / `exp_avg_sq.`
    /// + its reference key, in PyTorch layout.
    pub fn to_tensors(&self, prefix: &str) -> TensorMap {
        let mut map = keyed_tensors(&self.exp_avg, &format!("{prefix}{EXP_AVG}"));
        map.extend(keyed_tensors(
            &self.exp_avg_sq,
            &format!("{prefix}{EXP_AVG_SQ}"),
        ));
        map
    }

    /// Updates made so far (the bias-correction count).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update of every parameter of `model` that has a gradient in `grads`, as PyTorch's
    /// single-tensor AdamW:
    /// ```text
    /// θ ← θ·(1 − lr·wd);  m ← β₁m + (1 − β₁)g;  v ← β₂v + (1 − β₂)g²
    /// θ ← θ − (lr/(1 − β₁ᵗ))·m / (√v/√(1 − β₂ᵗ) + ε)
    /// ```
    /// Parameters without a gradient are left alone, moments included. One step count serves
    /// all parameters (PyTorch counts per parameter; they agree when every parameter is used).
    pub fn step(&mut self, model: M, grads: &Gradients, lr: f64) -> M {
        self.steps += 1;
        let t = self.steps as i32;
        let c = &self.config;
        let mut update = Update {
            grads,
            exp_avg: flatten(&self.exp_avg).into_iter(),
            exp_avg_sq: flatten(&self.exp_avg_sq).into_iter(),
            new_exp_avg: Vec::new(),
            new_exp_avg_sq: Vec::new(),
            decay: (1.0 - lr * c.weight_decay) as f32,
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            step_size: (lr / (1.0 - c.beta1.powi(t))) as f32,
            bias_correction2_sqrt: (1.0 - c.beta2.powi(t)).sqrt() as f32,
            epsilon: c.epsilon as f32,
        };
        let model = model.map(&mut update);
        let Update {
            new_exp_avg,
            new_exp_avg_sq,
            ..
        } = update;
        self.exp_avg = self
            .exp_avg
            .clone()
            .map(&mut Replace(new_exp_avg.into_iter()));
        self.exp_avg_sq = self
            .exp_avg_sq
            .clone()
            .map(&mut Replace(new_exp_avg_sq.into_iter()));
        model
    }
}

/// Replaces every float parameter with zeros of its shape.
struct Zeros;

impl ModuleMapper for Zeros {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| t.zeros_like())
    }
}

/// The float parameters of a (non-autodiff) module, flattened, in visit order.
fn flatten<M: Module>(module: &M) -> Vec<Tensor<1>> {
    struct Flatten(Vec<Tensor<1>>);
    impl ModuleVisitor for Flatten {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let value = param.val();
            let n = value.shape().num_elements();
            self.0.push(value.reshape([n]));
        }
    }
    let mut out = Flatten(Vec::new());
    module.visit(&mut out);
    out.0
}

/// Puts flattened tensors back into a module's parameters, in visit order.
struct Replace(std::vec::IntoIter<Tensor<1>>);

impl ModuleMapper for Replace {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let flat = self.0.next().expect("AdamW: one moment per parameter");
        param.map(|old| flat.reshape(old.dims()))
    }
}

/// Applies the AdamW update to each parameter and collects the new moments.
struct Update<'a> {
    grads: &'a Gradients,
    exp_avg: std::vec::IntoIter<Tensor<1>>,
    exp_avg_sq: std::vec::IntoIter<Tensor<1>>,
    new_exp_avg: Vec<Tensor<1>>,
    new_exp_avg_sq: Vec<Tensor<1>>,
    decay: f32,
    beta1: f32,
    beta2: f32,
    step_size: f32,
    bias_correction2_sqrt: f32,
    epsilon: f32,
}

impl ModuleMapper for Update<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let m = self.exp_avg.next().expect("AdamW: moments match the model");
        let v = self
            .exp_avg_sq
            .next()
            .expect("AdamW: moments match the model");
        let Some(grad) = tensor.grad(self.grads) else {
            self.new_exp_avg.push(m);
            self.new_exp_avg_sq.push(v);
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let dims = tensor.dims();
        let require_grad = tensor.is_require_grad();
        let m = m.reshape(dims).mul_scalar(self.beta1) + grad.clone().mul_scalar(1.0 - self.beta1);
        let v = v.reshape(dims).mul_scalar(self.beta2) + grad.square().mul_scalar(1.0 - self.beta2);
        let denom = v
            .clone()
            .sqrt()
            .div_scalar(self.bias_correction2_sqrt)
            .add_scalar(self.epsilon);
        let theta =
            tensor.inner().mul_scalar(self.decay) - m.clone().mul_scalar(self.step_size).div(denom);
        let n = m.shape().num_elements();
        self.new_exp_avg.push(m.reshape([n]));
        self.new_exp_avg_sq.push(v.reshape([n]));
        let theta = Tensor::from_inner(theta);
        let theta = if require_grad {
            theta.require_grad()
        } else {
            theta
        };
        Param::from_mapped_value(id, theta, mapper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, TensorData};

    /// Two steps on a 2×1 linear layer against PyTorch's AdamW, worked by hand:
    /// loss = Σ(w·x) with x = [1, −2] has constant gradient g = x, so after t steps
    /// m̂ = g, v̂ = g² and each step moves w by −lr·g/(|g| + ε) after the decay.
    #[test]
    fn matches_pytorch_adamw_on_a_constant_gradient() {
        let device = Device::flex().autodiff();
        let mut layer: Linear = LinearConfig::new(2, 1).with_bias(false).init(&device);
        layer.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(vec![0.5f32, -0.25], [2, 1]),
            &device,
        ));
        let config = AdamWConfig::new().with_weight_decay(0.1);
        let mut optim = AdamW::new(config, &layer);
        let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -2.0], [1, 2]), &device);
        let (lr, mut w) = (0.01f64, [0.5f64, -0.25]);
        for _ in 0..2 {
            let grads = layer.forward(x.clone()).sum().backward();
            layer = optim.step(layer, &grads, lr);
            for (wi, g) in w.iter_mut().zip([1.0f64, -2.0]) {
                *wi = *wi * (1.0 - lr * 0.1) - lr * g / (g.abs() + 1e-8);
            }
        }
        let got = layer
            .weight
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        for (g, e) in got.iter().zip(w) {
            assert!((f64::from(*g) - e).abs() < 1e-6, "{got:?} vs {w:?}");
        }
        assert_eq!(optim.steps(), 2);
    }
}
