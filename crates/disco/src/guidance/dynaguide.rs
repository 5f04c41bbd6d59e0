//! The guidance hook: `scale · ∇_a G(h(s_t, a))` at the policy's noisy chunk.

use anyhow::{bail, Result};
use burn::tensor::{Device, Tensor};
use disco_nn::{burn, DropoutMasks, DynamicsObservation, LinearNormalizer, Modality};
use serde::{Deserialize, Serialize};

use super::config::DynaGuideConfig;
use super::score::score;
use super::targets::GoalTargets;
use crate::dynamics::{ActionMap, TrainedDynamics};
use crate::policy::Guidance;

/// DynaGuide's classifier guidance for a batch of environments.
///
/// Before each sampling call, [`set_states`](Self::set_states) (state models) or
/// [`set_image_states`](Self::set_image_states) (image models) gives it the batch's current
/// states `s_t` (the newest observation frame of each history, as the reference's
/// `obs[:, -1]`). They are turned into the dynamics model's observation tokens once per policy
/// query, not per denoising step: for an image model the frames are encoded by DINOv2 once
/// (where the reference re-encodes them at every call) and their embedded patch tokens reused
/// for every DDIM step and repeat. Each [`gradient`](Guidance::gradient) call then runs the
/// encoder of the dynamics model on the whole batch's noisy chunks — mapped from the policy's
/// normalised action space into the model's ([`ActionMap`], the identity when both were
/// fitted on the same data) — and backward once from `Σ_b G_b`. The rows do not interact, so
/// that sum's gradient is each row's own `∇G_b`.
pub struct DynaGuide {
    dynamics: TrainedDynamics,
    map: ActionMap,
    targets: GoalTargets,
    /// `targets` on `tape`, made once per (re)target rather than at every denoising step (an
    /// image model's are 20 × 98,304 values).
    target_tensors: (Tensor<2>, Option<Tensor<2>>),
    config: DynaGuideConfig,
    tape: Device,
    states: Option<States>,
    stats: GuidanceStats,
}

/// The current states of a batch, in the form every denoising step reuses (on the tape
/// device, constants there).
struct States {
    /// Normalised proprio `[B, P]`.
    proprio: Tensor<2>,
    /// The observations' tokens `[B, N, width]` ([`disco_nn::DynamicsModel::observation_tokens`]).
    tokens: Tensor<3>,
}

/// How strong the steering was: the root mean square of the guidance term `scale · ∇_a G`
/// per action element, over every denoising call since the last [`DynaGuide::take_stats`].
/// ε itself has unit RMS (the network predicts standard normal noise), so this is the
/// guidance's size relative to the policy's own prediction, before the sampler's √(1 − ᾱ_t)
/// factor (≤ 1). It is what tells whether a scale tuned for one latent space (the reference's
/// DINOv2 patch tokens) carries over to another (our scene state).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GuidanceStats {
    /// Guided denoising calls (each covers the whole batch).
    pub calls: u64,
    /// RMS of `scale · ∇_a G` over all elements of all calls (0 when there were none).
    pub gradient_rms: f64,
    #[serde(skip)]
    sum_squares: f64,
    #[serde(skip)]
    elements: u64,
}

impl GuidanceStats {
    fn add(&mut self, sum_squares: f64, elements: usize) {
        self.calls += 1;
        self.sum_squares += sum_squares;
        self.elements += elements as u64;
        self.gradient_rms = (self.sum_squares / self.elements.max(1) as f64).sqrt();
    }
}

impl DynaGuide {
    /// A guide for a policy whose actions were normalised by `policy_action`. Fails when the
    /// targets are not the model's prediction width, the action spaces differ in dimension, or
    /// the configuration is invalid.
    pub fn new(
        dynamics: TrainedDynamics,
        policy_action: &LinearNormalizer,
        targets: GoalTargets,
        config: DynaGuideConfig,
    ) -> Result<Self> {
        let map = dynamics.action_map(policy_action)?;
        check(&dynamics, &targets, &config)?;
        // The model's own device (the run's compute device) with autodiff.
        let tape = dynamics.device().clone().autodiff();
        Ok(Self {
            dynamics,
            map,
            target_tensors: targets.tensors(&tape),
            targets,
            config,
            tape,
            states: None,
            stats: GuidanceStats::default(),
        })
    }

    /// New targets and settings (e.g. for the next task of a sweep), same model.
    pub fn retarget(&mut self, targets: GoalTargets, config: DynaGuideConfig) -> Result<()> {
        check(&self.dynamics, &targets, &config)?;
        self.target_tensors = targets.tensors(&self.tape);
        self.targets = targets;
        self.config = config;
        Ok(())
    }

    /// Changes the guidance scale alone (what a calibration searches over).
    pub fn set_scale(&mut self, scale: f32) {
        self.config.scale = scale;
    }

    pub fn dynamics(&self) -> &TrainedDynamics {
        &self.dynamics
    }

    pub fn targets(&self) -> &GoalTargets {
        &self.targets
    }

    pub fn config(&self) -> &DynaGuideConfig {
        &self.config
    }

    /// The steering strength since the last call (or since construction), and a fresh start.
    pub fn take_stats(&mut self) -> GuidanceStats {
        std::mem::take(&mut self.stats)
    }

    /// The map from the policy's normalised actions to the model's.
    pub fn action_map(&self) -> &ActionMap {
        &self.map
    }

    /// The current states of the next sampling call's batch for a state model, in dataset
    /// units: `proprio` rows `[B, P]` and `scene` rows `[B, S]`.
    pub fn set_states(&mut self, proprio: &[f32], scene: &[f32]) -> Result<()> {
        let (proprio, scene) = self.dynamics.state_tensors(proprio, scene, &self.tape)?;
        self.set_observation(proprio, DynamicsObservation::Scene(scene))
    }

    /// The current states of the next sampling call's batch for an image model: `proprio`
    /// rows `[B, P]` in dataset units and the static camera's patch tokens `[B, patches,
    /// width]` (from [`crate::visual::PatchEncoder::encode`], on any device).
    pub fn set_image_states(&mut self, proprio: &[f32], patches: Tensor<3>) -> Result<()> {
        let proprio = self.dynamics.proprio_tensor(proprio, &self.tape)?;
        let [b, n, w] = patches.dims();
        let expected = match self.dynamics.config().tokens.modality {
            Modality::Image {
                patches,
                patch_width,
            } => [patches, patch_width],
            Modality::State => bail!(
                "{}: a state-modality guide steers from scene states, not patch tokens",
                self.dynamics.checkpoint().display()
            ),
        };
        if [n, w] != expected || b != proprio.dims()[0] {
            bail!(
                "{b} observations of {n} × {w} patch tokens for {} proprio rows and a model of {} × {}",
                proprio.dims()[0],
                expected[0],
                expected[1]
            );
        }
        let patches = patches.to_device(&self.tape).autodiff();
        self.set_observation(proprio, DynamicsObservation::Patches(patches))
    }

    fn set_observation(
        &mut self,
        proprio: Tensor<2>,
        observation: DynamicsObservation,
    ) -> Result<()> {
        let tokens = self.dynamics.model().observation_tokens(observation);
        self.states = Some(States { proprio, tokens });
        Ok(())
    }

    /// The batch size of the states set last, if any.
    pub fn batch(&self) -> Option<usize> {
        self.states.as_ref().map(|s| s.proprio.dims()[0])
    }

    /// `G` per row and the unscaled `∇_x G` (same shape and device as `sample`) at the noisy
    /// chunks `sample` (`[B, horizon, A]`, the policy's normalised action space): one forward
    /// and one backward pass of the dynamics model for the whole batch.
    ///
    /// # Panics
    /// If no states were set or their batch differs from `sample`'s.
    pub fn score_and_gradient(&self, sample: &Tensor<3>) -> (Vec<f32>, Tensor<3>) {
        let states = self
            .states
            .as_ref()
            .expect("DynaGuide: set_states before sampling");
        let [b, _, _] = sample.dims();
        assert_eq!(
            states.proprio.dims()[0],
            b,
            "DynaGuide: states for {} environments, chunks for {b}",
            states.proprio.dims()[0]
        );
        // A fresh leaf on the tape (a no-op move when the policy shares the model's device).
        let chunk = sample
            .clone()
            .without_autodiff()
            .to_device(&self.tape)
            .autodiff()
            .require_grad();
        let model = self.dynamics.model();
        let z_hat = model.decode(model.encode(
            states.tokens.clone(),
            states.proprio.clone(),
            self.map.apply(chunk.clone()),
            &mut DropoutMasks::none(),
        ));
        let (positives, negatives) = self.target_tensors.clone();
        let g = score(z_hat, positives, negatives, self.config.alpha);
        let values = g
            .clone()
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("f32 scores");
        let grads = g.sum().backward();
        let grad = chunk
            .grad(&grads)
            .expect("the chunk is on the tape with require_grad");
        (values, grad.to_device(&sample.device()))
    }
}

/// The configuration is valid and the targets are as wide as the model's prediction.
fn check(
    dynamics: &TrainedDynamics,
    targets: &GoalTargets,
    config: &DynaGuideConfig,
) -> Result<()> {
    config.validate().map_err(anyhow::Error::msg)?;
    let width = dynamics.config().tokens.prediction_dim();
    if targets.dim() != width {
        bail!(
            "{}-wide targets for a dynamics model that predicts {width} values",
            targets.dim()
        );
    }
    Ok(())
}

impl Guidance for DynaGuide {
    fn repeats(&self) -> usize {
        self.config.repeats
    }

    /// `scale · ∇_x G`; the noise level `t` does not enter (the reference evaluates the
    /// gradient at the noisy sample itself, not at a denoised estimate).
    fn gradient(&mut self, sample: &Tensor<3>, _t: usize) -> Tensor<3> {
        let (_, grad) = self.score_and_gradient(sample);
        let term = grad.mul_scalar(self.config.scale);
        let sum_squares: f32 = term.clone().square().sum().into_scalar();
        self.stats
            .add(f64::from(sum_squares), term.shape().num_elements());
        term
    }
}
