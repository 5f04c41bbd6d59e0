//! DDIM sampling (Song et al. 2021) with the semantics of diffusers' `DDIMScheduler` as the
//! reference configures it: epsilon prediction, η = 0, "leading" timestep spacing.

use burn::config::Config;
use burn::tensor::Tensor;

use crate::noise_schedule::NoiseSchedule;

/// Configuration of a [`DdimScheduler`]; the defaults are the reference's
/// (`train_diffusion_unet_ddim_*_workspace.yaml`).
#[derive(Config, Debug, PartialEq)]
pub struct DdimConfig {
    /// Training timesteps of the `squaredcos_cap_v2` schedule.
    #[config(default = 100)]
    pub num_train_timesteps: usize,
    /// Clamp the predicted x₀ to [−1, 1] (the normalised action range).
    #[config(default = true)]
    pub clip_sample: bool,
    /// ᾱ_prev of the final step: 1 (so the last step returns the clipped x₀) instead of ᾱ_0.
    #[config(default = true)]
    pub set_alpha_to_one: bool,
    /// Added to every inference timestep.
    #[config(default = 0)]
    pub steps_offset: usize,
}

impl DdimConfig {
    /// A scheduler for `num_inference_steps` denoising steps.
    ///
    /// # Panics
    /// If `num_inference_steps` is 0 or exceeds the training timesteps.
    pub fn init(&self, num_inference_steps: usize) -> DdimScheduler {
        let n_train = self.num_train_timesteps;
        assert!(
            (1..=n_train).contains(&num_inference_steps),
            "DDIM: {num_inference_steps} inference steps for {n_train} train timesteps"
        );
        let schedule = NoiseSchedule::squaredcos_cap_v2(n_train);
        let step_ratio = n_train / num_inference_steps;
        // "leading": (arange(n) * ratio).round()[::-1] + steps_offset.
        let timesteps = (0..num_inference_steps)
            .rev()
            .map(|i| i * step_ratio + self.steps_offset)
            .collect();
        let final_alpha_cumprod = if self.set_alpha_to_one {
            1.0
        } else {
            schedule.alphas_cumprod()[0]
        };
        DdimScheduler {
            schedule,
            timesteps,
            step_ratio,
            final_alpha_cumprod,
            clip_sample: self.clip_sample,
        }
    }
}

/// A DDIM sampler with its inference timesteps fixed.
#[derive(Clone, Debug)]
pub struct DdimScheduler {
    schedule: NoiseSchedule,
    timesteps: Vec<usize>,
    step_ratio: usize,
    final_alpha_cumprod: f32,
    clip_sample: bool,
}

impl DdimScheduler {
    /// The inference timesteps, descending (8 steps of 100: `[84, 72, …, 12, 0]` — "leading"
    /// spacing never visits t = 99, so the first step treats pure noise as t = 84).
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// The underlying noise schedule (ᾱ for guidance scales, `add_noise` for training).
    pub fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    /// One deterministic (η = 0) step from timestep `t` to `t − step_ratio`:
    /// ```text
    /// x0     = (x_t − √(1 − ᾱ_t)·ε) / √ᾱ_t,  clamped to [−1, 1] if clip_sample
    /// x_prev = √ᾱ_prev·x0 + √(1 − ᾱ_prev)·ε      (ε unclipped: use_clipped_model_output=False)
    /// ```
    /// with ᾱ_prev = the final ᾱ when `t − step_ratio < 0`. The scalar coefficients are computed
    /// in f32 as diffusers does, so the result matches it to f32 rounding.
    pub fn step<const D: usize>(
        &self,
        model_output: Tensor<D>,
        t: usize,
        sample: Tensor<D>,
    ) -> Tensor<D> {
        let acp = self.schedule.alphas_cumprod();
        let alpha_prod_t = acp[t];
        let alpha_prod_t_prev = match t.checked_sub(self.step_ratio) {
            Some(prev) => acp[prev],
            None => self.final_alpha_cumprod,
        };
        let beta_prod_t = 1.0 - alpha_prod_t;
        let x0 = (sample - model_output.clone().mul_scalar(beta_prod_t.sqrt()))
            .div_scalar(alpha_prod_t.sqrt());
        let x0 = if self.clip_sample {
            x0.clamp(-1.0, 1.0)
        } else {
            x0
        };
        // η = 0 makes σ_t = 0, so the direction coefficient is √(1 − ᾱ_prev − 0).
        let direction = model_output.mul_scalar((1.0 - alpha_prod_t_prev).sqrt());
        x0.mul_scalar(alpha_prod_t_prev.sqrt()) + direction
    }
}
