//! A diffusion policy steered by DynaGuide, as a rollout actor.

use std::ops::Range;

use anyhow::{bail, Context, Result};
use disco_data::{OBS_ENV_STATE, OBS_STATE};
use disco_nn::Modality;
use disco_sim::render::CameraKind;
use rand_chacha::ChaCha8Rng;

use super::dynaguide::DynaGuide;
use crate::env::{CameraView, EnvSpec};
use crate::policy::DiffusionPolicy;
use crate::rollout::{DiffusionActor, ObsBatch, Policy, PolicyIo};

/// Actions executed per guided chunk: the reference's guided path overrides the policy's
/// action horizon with `Ta = 14` (slots 1..15 of the 16-step chunk, slot 0 being `t − 1`), and
/// its unguided "control" runs take the same path with scale 0, so base and guided cells
/// compare at 14.
pub const GUIDED_EXECUTED_STEPS: usize = 14;

/// Samples with [`DynaGuide`] steering every denoising step: each call first hands the guide
/// the batch's newest observation frames, then samples all chunks in one guided DDIM loop.
///
/// The base policy is a [`DiffusionActor`] of either modality: an image policy's camera
/// histories are rendered by the rollout and conditioned on as when it runs unguided. With an
/// image-modality guide the actor also observes the static camera at the newest observation
/// ([`PolicyIo::current_view`], at the training frames' size): the rollout renders every
/// row's frame, the call encodes the batch with DINOv2 in one pass, and those tokens are the
/// guide's states for every DDIM step and repeat of the call.
pub struct GuidedActor {
    /// The policy being steered; its `executed_steps` are [`GUIDED_EXECUTED_STEPS`] by
    /// default (fewer if the policy's chunk is shorter).
    pub base: DiffusionActor,
    pub guide: DynaGuide,
    /// Where the guide's proprio and scene states sit in an observation frame.
    pub(crate) states: GuideStates,
}

/// Where the dynamics model's states sit in the environment's observation frames:
/// LeRobot's `observation.state` (proprio) and `observation.environment_state` (the scene,
/// for a state-modality guide), and for an image guide the static camera it was trained on.
#[derive(Clone, Debug)]
pub(crate) struct GuideStates {
    proprio: Range<usize>,
    scene: Option<Range<usize>>,
    view: Option<CameraView>,
}

impl GuideStates {
    /// Fails, naming the shapes, when `env` does not observe what `guide` predicts from.
    pub(crate) fn new(guide: &DynaGuide, env: &EnvSpec) -> Result<Self> {
        let t = &guide.dynamics().config().tokens;
        let feature = |name: &str| {
            env.feature_range(name).with_context(|| {
                format!("{} observes no `{name}` for the dynamics model", env.name)
            })
        };
        let proprio = feature(OBS_STATE)?;
        let scene = match t.modality {
            Modality::State => Some(feature(OBS_ENV_STATE)?),
            Modality::Image { .. } => None,
        };
        let widths = (
            proprio.len(),
            scene.as_ref().map_or(0, ExactSizeIterator::len),
        );
        if (t.proprio_dim, t.scene_dim()) != widths {
            bail!(
                "the dynamics model takes {}-D proprio and {}-D scene states; {} has {} and {}",
                t.proprio_dim,
                t.scene_dim(),
                env.name,
                widths.0,
                widths.1
            );
        }
        let view = match guide.dynamics().encoder_record() {
            None => None,
            Some(r) => Some(
                env.camera(CameraKind::Static.name(), r.image_size)
                    .with_context(|| {
                        format!("{} has no static camera for the image guide", env.name)
                    })?,
            ),
        };
        Ok(Self {
            proprio,
            scene,
            view,
        })
    }

    /// Hands `guide` the newest frame of each history of `obs`: the states `s_t` the dynamics
    /// model predicts from (for an image guide, the proprio and the DINOv2 tokens of the
    /// batch's static-camera frames, encoded in one pass).
    pub(crate) fn set_on(&self, guide: &mut DynaGuide, obs: &ObsBatch<'_>) -> Result<()> {
        let proprio: Vec<f32> = obs
            .newest()
            .flat_map(|now| now[self.proprio.clone()].iter().copied())
            .collect();
        let Some(scene) = &self.scene else {
            let frames = obs.current.context(
                "an image-modality guide acts on static-camera frames: none were observed for this call",
            )?;
            let encoder = guide
                .dynamics()
                .encoder()
                .context("static-camera frames for a state-modality guide")?;
            let rgb: Vec<&[u8]> = frames.frames().collect();
            let patches = encoder.encode(&rgb, frames.size, frames.size);
            return guide.set_image_states(&proprio, patches);
        };
        let scene: Vec<f32> = obs
            .newest()
            .flat_map(|now| now[scene.clone()].iter().copied())
            .collect();
        guide.set_states(&proprio, &scene)
    }
}

impl GuidedActor {
    /// Fails, naming the shapes, when the policy does not fit the environment `env` (as
    /// [`DiffusionActor::of_any_modality`]) or the dynamics model takes other chunks or
    /// states.
    pub fn new(policy: DiffusionPolicy, guide: DynaGuide, env: &EnvSpec) -> Result<Self> {
        let mut base = DiffusionActor::of_any_modality(policy, env)?;
        let c = base.policy.config();
        let t = &guide.dynamics().config().tokens;
        if (t.horizon, t.action_dim) != (c.horizon, c.action_dim()) {
            bail!(
                "the dynamics model takes {} × {} action chunks, the policy samples {} × {}",
                t.horizon,
                t.action_dim,
                c.horizon,
                c.action_dim()
            );
        }
        let states = GuideStates::new(&guide, env)?;
        base.executed_steps = GUIDED_EXECUTED_STEPS.min(c.horizon - c.now_slot());
        Ok(Self {
            base,
            guide,
            states,
        })
    }

    /// The policy being steered.
    pub fn policy(&self) -> &DiffusionPolicy {
        &self.base.policy
    }
}

impl Policy for GuidedActor {
    fn io(&self) -> PolicyIo {
        PolicyIo {
            current_view: self.states.view,
            ..self.base.io()
        }
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        self.states.set_on(&mut self.guide, obs)?;
        let chunks = self.base.sample(obs, rngs, Some(&mut self.guide))?;
        chunks.push_executed(self.base.executed_steps, out);
        Ok(())
    }
}
