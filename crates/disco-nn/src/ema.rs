//! Exponential moving average of a model's parameters, as the reference's `EMAModel`
//! (`diffusion_policy/model/diffusion/ema_model.py`): the policy is always sampled with the
//! averaged weights.

use burn::config::Config;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

/// The warmup schedule of the averaging decay; defaults are the reference's.
#[derive(Config, Debug, PartialEq)]
pub struct EmaConfig {
    /// Steps before averaging starts.
    #[config(default = 0)]
    pub update_after_step: u64,
    /// Warmup time scale.
    #[config(default = 1.0)]
    pub inv_gamma: f64,
    /// Warmup exponent (0.75 reaches 0.999 at 10k steps).
    #[config(default = 0.75)]
    pub power: f64,
    /// Lower bound of the decay.
    #[config(default = 0.0)]
    pub min_value: f64,
    /// Upper bound of the decay (reached at about 215k steps).
    #[config(default = 0.9999)]
    pub max_value: f64,
}

impl EmaConfig {
    /// The decay used by the update that follows `optimization_step` earlier updates:
    /// `s = max(0, k − update_after_step − 1)`, 0 if `s = 0`, else
    /// `clamp(1 − (1 + s/inv_gamma)^(−power), min_value, max_value)`.
    ///
    /// So the first two updates copy the weights and the third uses 1 − 2^−0.75 ≈ 0.405.
    /// (diffusers' `EMAModel` increments its counter before computing the decay, one step
    /// ahead of this.)
    pub fn decay(&self, optimization_step: u64) -> f64 {
        let step = optimization_step.saturating_sub(self.update_after_step + 1);
        if step == 0 {
            return 0.0;
        }
        let value = 1.0 - (1.0 + step as f64 / self.inv_gamma).powf(-self.power);
        value.min(self.max_value).max(self.min_value)
    }

    /// Starts averaging from a copy of `model` (the reference deep-copies the policy at init).
    pub fn init<M: Module>(&self, model: &M) -> EmaModel<M> {
        EmaModel::resume(self.clone(), model, 0)
    }
}

/// The averaged copy of a model and the number of updates made so far.
///
/// Every float parameter is averaged: DiSCo's models have no BatchNorm statistics or frozen
/// parameters, which the reference copies instead. The copy holds plain (non-autodiff)
/// tensors, so updates record no graph.
#[derive(Clone, Debug)]
pub struct EmaModel<M> {
    averaged: M,
    optimization_step: u64,
    config: EmaConfig,
}

impl<M: Module> EmaModel<M> {
    /// Continues averaging from a saved average and its update count (from a checkpoint).
    pub fn resume(config: EmaConfig, averaged: &M, optimization_step: u64) -> Self {
        Self {
            averaged: averaged.valid(),
            optimization_step,
            config,
        }
    }

    /// One update with the live model's current weights:
    /// `ema = d·ema + (1 − d)·θ` with `d = config.decay(optimization_step)`, then the count
    /// goes up by one. Call it after every optimiser step.
    ///
    /// # Panics
    /// If `model` does not have the averaged model's structure.
    pub fn step(&mut self, model: &M) {
        let decay = self.decay();
        let mut collect = Collect(Vec::new());
        model.visit(&mut collect);
        let mut update = Update {
            current: collect.0.into_iter(),
            decay,
        };
        self.averaged = self.averaged.clone().map(&mut update);
        assert!(
            update.current.next().is_none(),
            "EMA: the model has more parameters than its average"
        );
        self.optimization_step += 1;
    }

    /// The averaged model.
    pub fn model(&self) -> &M {
        &self.averaged
    }

    /// Updates made so far (store it in checkpoints to resume the warmup).
    pub fn optimization_step(&self) -> u64 {
        self.optimization_step
    }

    /// The decay the next [`step`](Self::step) will use.
    pub fn decay(&self) -> f64 {
        self.config.decay(self.optimization_step)
    }
}

/// Gathers the live parameters, flattened and without autodiff, in visit order.
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().inner();
        let n = value.shape().num_elements();
        self.0.push(value.reshape([n]));
    }
}

/// Blends each averaged parameter with the live one at the same position.
struct Update {
    current: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Update {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let theta = self
            .current
            .next()
            .expect("EMA: the model has fewer parameters than its average");
        let decay = self.decay;
        param.map(|avg| {
            let dims = avg.dims();
            assert_eq!(
                theta.dims()[0],
                avg.shape().num_elements(),
                "EMA: parameter of shape {dims:?} changed size"
            );
            let theta = theta.reshape(dims);
            if decay == 0.0 {
                theta
            } else {
                avg.mul_scalar(decay as f32) + theta.mul_scalar((1.0 - decay) as f32)
            }
        })
    }
}
