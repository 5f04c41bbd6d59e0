//! The `squaredcos_cap_v2` noise schedule shared by DDPM and DDIM, and the forward process.

use burn::tensor::{Tensor, TensorData};

/// β, α = 1 − β and ᾱ = ∏α over the training timesteps, as diffusers builds them:
/// `betas_for_alpha_bar` in f64 with `max_beta = 0.999`, then cast to f32; α and the cumulative
/// product in f32 (sequential products).
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseSchedule {
    betas: Vec<f32>,
    alphas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
}

impl NoiseSchedule {
    /// The `squaredcos_cap_v2` (Nichol & Dhariwal cosine) schedule over `num_train_timesteps`:
    /// `β_i = min(1 − ᾱ(i+1/N)/ᾱ(i/N), 0.999)` with `ᾱ(τ) = cos²((τ + 0.008)/1.008 · π/2)`.
    pub fn squaredcos_cap_v2(num_train_timesteps: usize) -> Self {
        let n = num_train_timesteps as f64;
        let alpha_bar = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
                .cos()
                .powi(2)
        };
        let betas: Vec<f32> = (0..num_train_timesteps)
            .map(|i| {
                let (t1, t2) = (i as f64 / n, (i + 1) as f64 / n);
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
            })
            .collect();
        let alphas: Vec<f32> = betas.iter().map(|b| 1.0 - b).collect();
        let alphas_cumprod = alphas
            .iter()
            .scan(1.0f32, |acc, a| {
                *acc *= a;
                Some(*acc)
            })
            .collect();
        Self {
            betas,
            alphas,
            alphas_cumprod,
        }
    }

    /// The number of training timesteps.
    pub fn num_train_timesteps(&self) -> usize {
        self.betas.len()
    }

    /// β per training timestep.
    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    /// α = 1 − β per training timestep.
    pub fn alphas(&self) -> &[f32] {
        &self.alphas
    }

    /// ᾱ per training timestep (indexed by the train timestep, as diffusers' `alphas_cumprod`).
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// The forward process `x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · ε` with one timestep per batch
    /// element (`timesteps.len()` = the first dimension), as diffusers' `add_noise`.
    ///
    /// # Panics
    /// If the number of timesteps is not the batch size or a timestep is out of range.
    pub fn add_noise<const D: usize>(
        &self,
        original: Tensor<D>,
        noise: Tensor<D>,
        timesteps: &[usize],
    ) -> Tensor<D> {
        let batch = original.dims()[0];
        assert_eq!(
            timesteps.len(),
            batch,
            "add_noise: {} timesteps for a batch of {batch}",
            timesteps.len()
        );
        let (sqrt_a, sqrt_1ma): (Vec<f32>, Vec<f32>) = timesteps
            .iter()
            .map(|&t| {
                let a = self.alphas_cumprod[t];
                (a.sqrt(), (1.0 - a).sqrt())
            })
            .unzip();
        let mut shape = [1; D];
        shape[0] = batch;
        let device = original.device();
        let column = |v: Vec<f32>| Tensor::<D>::from_data(TensorData::new(v, shape), &device);
        original * column(sqrt_a) + noise * column(sqrt_1ma)
    }
}
