//! DDPM ancestral sampling (Ho et al. 2020) with the semantics of diffusers' `DDPMScheduler`
//! as the reference configures it: epsilon prediction, `fixed_small` variance, clipped x₀.

use burn::config::Config;
use burn::tensor::Tensor;

use crate::noise_schedule::NoiseSchedule;

/// Configuration of a [`DdpmScheduler`]; the defaults are the reference's
/// (`train_diffusion_unet_*_workspace.yaml`; its `beta_start`/`beta_end` are ignored by
/// `squaredcos_cap_v2`).
#[derive(Config, Debug, PartialEq)]
pub struct DdpmConfig {
    /// Training timesteps of the `squaredcos_cap_v2` schedule.
    #[config(default = 100)]
    pub num_train_timesteps: usize,
    /// Clamp the predicted x₀ to [−1, 1].
    #[config(default = true)]
    pub clip_sample: bool,
}

impl DdpmConfig {
    /// A scheduler for `num_inference_steps` steps (the reference uses all 100).
    ///
    /// # Panics
    /// If `num_inference_steps` is 0 or exceeds the training timesteps.
    pub fn init(&self, num_inference_steps: usize) -> DdpmScheduler {
        let n_train = self.num_train_timesteps;
        assert!(
            (1..=n_train).contains(&num_inference_steps),
            "DDPM: {num_inference_steps} inference steps for {n_train} train timesteps"
        );
        let step_ratio = n_train / num_inference_steps;
        DdpmScheduler {
            schedule: NoiseSchedule::squaredcos_cap_v2(n_train),
            timesteps: (0..num_inference_steps)
                .rev()
                .map(|i| i * step_ratio)
                .collect(),
            step_ratio,
            clip_sample: self.clip_sample,
        }
    }
}

/// A DDPM sampler with its inference timesteps fixed.
#[derive(Clone, Debug)]
pub struct DdpmScheduler {
    schedule: NoiseSchedule,
    timesteps: Vec<usize>,
    step_ratio: usize,
    clip_sample: bool,
}

impl DdpmScheduler {
    /// The inference timesteps, descending (`[99, 98, …, 0]` for 100 steps).
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// The underlying noise schedule (`add_noise` for training).
    pub fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    /// One step from `t` to `t' = t − step_ratio` (ᾱ_{t'} = 1 below 0):
    /// ```text
    /// x0  = clamp((x_t − √(1 − ᾱ_t)·ε) / √ᾱ_t, −1, 1)
    /// β'  = 1 − ᾱ_t/ᾱ_{t'}
    /// μ   = √ᾱ_{t'}·β'/(1 − ᾱ_t) · x0 + √(1 − β')·(1 − ᾱ_{t'})/(1 − ᾱ_t) · x_t
    /// σ²  = max((1 − ᾱ_{t'})/(1 − ᾱ_t) · β', 1e−20)          (fixed_small)
    /// out = μ + σ·z  for t > 0 and z = `noise` given;  μ otherwise
    /// ```
    /// This is current diffusers'; 0.11.1 (the reference's pin) uses β_t and α_t in place of β'
    /// and 1 − β', which is the same for 100 inference steps up to f32 rounding and wrong for
    /// fewer.
    pub fn step<const D: usize>(
        &self,
        model_output: Tensor<D>,
        t: usize,
        sample: Tensor<D>,
        noise: Option<Tensor<D>>,
    ) -> Tensor<D> {
        let acp = self.schedule.alphas_cumprod();
        let alpha_prod_t = acp[t];
        let alpha_prod_t_prev = t.checked_sub(self.step_ratio).map_or(1.0, |p| acp[p]);
        let beta_prod_t = 1.0 - alpha_prod_t;
        let beta_prod_t_prev = 1.0 - alpha_prod_t_prev;
        let current_alpha_t = alpha_prod_t / alpha_prod_t_prev;
        let current_beta_t = 1.0 - current_alpha_t;

        let x0 = (sample.clone() - model_output.mul_scalar(beta_prod_t.sqrt()))
            .div_scalar(alpha_prod_t.sqrt());
        let x0 = if self.clip_sample {
            x0.clamp(-1.0, 1.0)
        } else {
            x0
        };
        let x0_coeff = alpha_prod_t_prev.sqrt() * current_beta_t / beta_prod_t;
        let sample_coeff = current_alpha_t.sqrt() * beta_prod_t_prev / beta_prod_t;
        let mean = x0.mul_scalar(x0_coeff) + sample.mul_scalar(sample_coeff);
        match noise {
            Some(z) if t > 0 => {
                let variance = (beta_prod_t_prev / beta_prod_t * current_beta_t).max(1e-20);
                mean + z.mul_scalar(variance.sqrt())
            }
            _ => mean,
        }
    }
}
