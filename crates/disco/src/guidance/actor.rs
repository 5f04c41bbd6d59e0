//! A diffusion policy steered by DynaGuide, as a rollout actor.

use anyhow::{bail, Result};
use disco_sim::{ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
use rand_chacha::ChaCha8Rng;

use super::dynaguide::DynaGuide;
use crate::policy::DiffusionPolicy;
use crate::rollout::{push_executed, ChunkPolicy, DiffusionActor, ObsFrame};

/// Actions executed per guided chunk: the reference's guided path overrides the policy's
/// action horizon with `Ta = 14` (slots 1..15 of the 16-step chunk, slot 0 being `t − 1`), and
/// its unguided "control" runs take the same path with scale 0, so base and guided cells
/// compare at 14.
pub const GUIDED_EXECUTED_STEPS: usize = 14;

/// Samples with [`DynaGuide`] steering every denoising step: each [`act`](ChunkPolicy::act)
/// first hands the guide the batch's newest observation frames, then samples all chunks in
/// one guided DDIM loop.
pub struct GuidedActor {
    pub policy: DiffusionPolicy,
    pub guide: DynaGuide,
    /// Actions executed per chunk from the now slot ([`GUIDED_EXECUTED_STEPS`] by default,
    /// fewer if the policy's chunk is shorter).
    pub executed_steps: usize,
}

impl GuidedActor {
    /// Fails, naming the shapes, when the policy does not fit the playtable (as
    /// [`DiffusionActor::new`]) or the dynamics model takes other chunks or states.
    pub fn new(policy: DiffusionPolicy, guide: DynaGuide) -> Result<Self> {
        // The playtable shape check is DiffusionActor's; the actor itself is not needed.
        let policy = DiffusionActor::new(policy)?.policy;
        let c = policy.config();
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
        if (t.proprio_dim, t.scene_dim()) != (PROPRIO_DIM, SCENE_DIM) {
            bail!(
                "the dynamics model takes {}-D proprio and {}-D scene states; the playtable has {PROPRIO_DIM} and {SCENE_DIM}",
                t.proprio_dim,
                t.scene_dim()
            );
        }
        let executed_steps = GUIDED_EXECUTED_STEPS.min(c.horizon - c.now_slot());
        Ok(Self {
            policy,
            guide,
            executed_steps,
        })
    }
}

impl ChunkPolicy for GuidedActor {
    fn obs_horizon(&self) -> usize {
        self.policy.config().n_obs_steps
    }

    fn executed_steps(&self) -> usize {
        self.executed_steps
    }

    fn act(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> Result<()> {
        let horizon = self.obs_horizon();
        set_newest_states(&mut self.guide, obs, horizon)?;
        let chunks = self
            .policy
            .sample_chunks_guided(obs.as_flattened(), rngs, &mut self.guide);
        push_executed(&chunks, self.executed_steps, out);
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
