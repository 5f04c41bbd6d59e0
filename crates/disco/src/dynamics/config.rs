//! How the dynamics model is trained, and the `cpu`/`paper` presets of model and training.

use burn::config::Config;
use disco_nn::burn;
use disco_nn::{AdamWConfig, DynamicsModelConfig};

use crate::policy::Preset;
use crate::training::Schedule;

/// The reference's noise augmentation of the action chunk (`train_dynaguide.py --noised`): each
/// sample of update `s` of `S`, with probability `min(max_prob, s/S)`, has its chunk replaced by
/// the forward diffusion `add_noise(a, ε, k)`, `k ~ Geometric(geometric_p)` (failures before the
/// first success: support 0, 1, …, mean (1 − p)/p = 19) clipped to `max_timestep`, on the
/// policy's `squaredcos_cap_v2` schedule of `num_train_timesteps` steps.
#[derive(Config, Debug, PartialEq)]
pub struct NoiseAugmentation {
    #[config(default = 0.5)]
    pub max_prob: f64,
    #[config(default = 0.05)]
    pub geometric_p: f64,
    #[config(default = 99)]
    pub max_timestep: usize,
    #[config(default = 100)]
    pub num_train_timesteps: usize,
}

impl NoiseAugmentation {
    /// The probability that a sample of update `step` (0-based) of `total` is noised.
    pub fn prob_at(&self, step: u64, total: u64) -> f64 {
        (step as f64 / total.max(1) as f64).min(self.max_prob)
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.max_prob) {
            return Err(format!(
                "noise.max_prob {} is outside [0, 1]",
                self.max_prob
            ));
        }
        if !(self.geometric_p > 0.0 && self.geometric_p <= 1.0) {
            return Err(format!(
                "noise.geometric_p {} is outside (0, 1]",
                self.geometric_p
            ));
        }
        if self.max_timestep >= self.num_train_timesteps {
            return Err(format!(
                "noise.max_timestep {} is not below num_train_timesteps {}",
                self.max_timestep, self.num_train_timesteps
            ));
        }
        Ok(())
    }
}

/// How a dynamics model is trained: the reference's settings by default (MSE on the predicted
/// end-of-segment state, Adam lr 1e-4 with no schedule and no weight decay, batch 16, noise
/// augmentation on).
#[derive(Config, Debug, PartialEq)]
pub struct DynamicsTrainConfig {
    /// Optimiser updates in the whole run (also the noise-probability ramp's length).
    #[config(default = 300_000)]
    pub steps: u64,
    #[config(default = 16)]
    pub batch_size: usize,
    /// Constant learning rate.
    #[config(default = 1e-4)]
    pub lr: f64,
    /// PyTorch's `Adam` defaults (AdamW with weight decay 0 is Adam).
    #[config(default = "AdamWConfig::new().with_beta1(0.9).with_weight_decay(0.0)")]
    pub optimizer: AdamWConfig,
    #[config(default = "NoiseAugmentation::new()")]
    pub noise: NoiseAugmentation,
    /// Seeds the initial weights, the sample order, the noise augmentation and dropout.
    #[config(default = 42)]
    pub seed: u64,
    /// A checkpoint (with a held-out evaluation) every this many updates, and at the end.
    #[config(default = 10_000)]
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (the newest).
    #[config(default = 2)]
    pub keep_checkpoints: usize,
    /// A metrics line every this many updates.
    #[config(default = 50)]
    pub log_every: u64,
}

impl DynamicsTrainConfig {
    /// The part of these settings that the shared training loop follows.
    pub fn schedule(&self) -> Schedule {
        Schedule {
            steps: self.steps,
            batch_size: self.batch_size,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            log_every: self.log_every,
        }
    }

    /// Checks the settings that would otherwise fail deep inside a run.
    pub fn validate(&self) -> Result<(), String> {
        self.schedule().validate()?;
        crate::training::check_lr(self.lr)?;
        self.noise.validate()
    }
}

/// The dynamics model of a preset: [`DynamicsModelConfig::cpu`] or [`DynamicsModelConfig::paper`].
pub fn preset_model(preset: Preset) -> DynamicsModelConfig {
    match preset {
        Preset::Cpu => DynamicsModelConfig::cpu(),
        Preset::Paper => DynamicsModelConfig::paper(),
    }
}

/// The training settings of a preset: the reference's (300k updates of batch 16, the length
/// of the paper's checkpoint 3000), or for `cpu` a run that finishes on a laptop CPU.
pub fn preset_training(preset: Preset) -> DynamicsTrainConfig {
    match preset {
        Preset::Cpu => DynamicsTrainConfig::new()
            .with_steps(20_000)
            .with_batch_size(64)
            .with_checkpoint_every(1000),
        Preset::Paper => DynamicsTrainConfig::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_probability_ramps_to_its_cap() {
        let n = NoiseAugmentation::new();
        assert_eq!(n.prob_at(0, 100), 0.0);
        assert_eq!(n.prob_at(25, 100), 0.25);
        assert_eq!(n.prob_at(80, 100), 0.5);
        n.validate().unwrap();
        assert!(n.clone().with_max_timestep(100).validate().is_err());
    }

    #[test]
    fn presets_validate() {
        for p in [Preset::Cpu, Preset::Paper] {
            preset_training(p).validate().unwrap();
            preset_model(p).validate().unwrap();
        }
        let adam = DynamicsTrainConfig::new().optimizer;
        assert_eq!(
            (adam.beta1, adam.beta2, adam.epsilon, adam.weight_decay),
            (0.9, 0.999, 1e-8, 0.0)
        );
    }
}
