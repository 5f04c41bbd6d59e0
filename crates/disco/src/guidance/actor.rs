//! A diffusion policy steered by DynaGuide, as a rollout actor.

use anyhow::{bail, Context, Result};
use burn::tensor::Tensor;
use disco_nn::{burn, Modality};
use disco_sim::{ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
use rand_chacha::ChaCha8Rng;

use super::dynaguide::DynaGuide;
use crate::policy::DiffusionPolicy;
use crate::recording::PlayCamera;
use crate::rollout::{
    push_executed, CameraFrames, ChunkPolicy, DiffusionActor, ImageHistories, ObsFrame,
};

/// Actions executed per guided chunk: the reference's guided path overrides the policy's
/// action horizon with `Ta = 14` (slots 1..15 of the 16-step chunk, slot 0 being `t − 1`), and
/// its unguided "control" runs take the same path with scale 0, so base and guided cells
/// compare at 14.
pub const GUIDED_EXECUTED_STEPS: usize = 14;

/// Samples with [`DynaGuide`] steering every denoising step: each [`act`](ChunkPolicy::act)
/// first hands the guide the batch's newest observation frames, then samples all chunks in
/// one guided DDIM loop.
///
/// The base policy is a [`DiffusionActor`] of either modality: an image policy's camera
/// histories are rendered by the rollout and conditioned on as when it runs unguided. With an
/// image-modality guide the actor also observes the static camera
/// ([`ChunkPolicy::static_camera`], at the training frames' size): the rollout renders every
/// row's frame before the call, [`observe_static`](ChunkPolicy::observe_static) encodes the
/// batch with DINOv2 in one pass, and those tokens are the guide's states for every DDIM step
/// and repeat of the call.
pub struct GuidedActor {
    /// The policy being steered; its `executed_steps` are [`GUIDED_EXECUTED_STEPS`] by
    /// default (fewer if the policy's chunk is shorter).
    pub base: DiffusionActor,
    pub guide: DynaGuide,
    /// The patch tokens `[B, patches, width]` of the coming call's frames (image guides).
    patches: Option<Tensor<3>>,
}

impl GuidedActor {
    /// Fails, naming the shapes, when the policy does not fit the playtable (as
    /// [`DiffusionActor::of_any_modality`]) or the dynamics model takes other chunks or
    /// states.
    pub fn new(policy: DiffusionPolicy, guide: DynaGuide) -> Result<Self> {
        let mut base = DiffusionActor::of_any_modality(policy)?;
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
        let scene = match t.modality {
            Modality::State => SCENE_DIM,
            Modality::Image { .. } => 0,
        };
        if (t.proprio_dim, t.scene_dim()) != (PROPRIO_DIM, scene) {
            bail!(
                "the dynamics model takes {}-D proprio and {}-D scene states; the playtable has {PROPRIO_DIM} and {SCENE_DIM}",
                t.proprio_dim,
                t.scene_dim()
            );
        }
        base.executed_steps = GUIDED_EXECUTED_STEPS.min(c.horizon - c.now_slot());
        Ok(Self {
            base,
            guide,
            patches: None,
        })
    }

    /// The policy being steered.
    pub fn policy(&self) -> &DiffusionPolicy {
        &self.base.policy
    }
}

impl ChunkPolicy for GuidedActor {
    fn obs_horizon(&self) -> usize {
        self.base.obs_horizon()
    }

    fn executed_steps(&self) -> usize {
        self.base.executed_steps
    }

    fn static_camera(&self) -> Option<usize> {
        self.guide.dynamics().encoder_record().map(|r| r.image_size)
    }

    /// Encodes the call's frames once (one batched DINOv2 pass) for the coming `act`.
    fn observe_static(&mut self, frames: CameraFrames<'_>) -> Result<()> {
        let encoder = self
            .guide
            .dynamics()
            .encoder()
            .context("static-camera frames for a state-modality guide")?;
        let rgb: Vec<&[u8]> = frames.frames().collect();
        self.patches = Some(encoder.encode(&rgb, frames.size, frames.size));
        Ok(())
    }

    fn observed_cameras(&self) -> &[PlayCamera] {
        self.base.observed_cameras()
    }

    fn observe_images(&mut self, images: ImageHistories<'_>) -> Result<()> {
        self.base.observe_images(images)
    }

    fn act(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> Result<()> {
        let horizon = self.obs_horizon();
        if self.guide.dynamics().encoder().is_some() {
            let patches = self.patches.take().context(
                "an image-modality guide acts on static-camera frames: none were observed for this call",
            )?;
            let proprio: Vec<f32> = obs
                .chunks_exact(horizon)
                .flat_map(|history| history[horizon - 1][..PROPRIO_DIM].iter().copied())
                .collect();
            self.guide.set_image_states(&proprio, patches)?;
        } else {
            set_newest_states(&mut self.guide, obs, horizon)?;
        }
        let chunks = self.base.sample(obs, rngs, Some(&mut self.guide))?;
        push_executed(&chunks, self.base.executed_steps, out);
        Ok(())
    }
}

/// Hands `guide` the newest frame of each of the batch's `horizon`-frame histories `obs`:
/// the states `s_t` the dynamics model predicts from.
pub(crate) fn set_newest_states(
    guide: &mut DynaGuide,
    obs: &[ObsFrame],
    horizon: usize,
) -> Result<()> {
    let (mut proprio, mut scene) = (Vec::new(), Vec::new());
    for history in obs.chunks_exact(horizon) {
        let now = &history[horizon - 1];
        proprio.extend_from_slice(&now[..PROPRIO_DIM]);
        scene.extend_from_slice(&now[PROPRIO_DIM..]);
    }
    guide.set_states(&proprio, &scene)
}
