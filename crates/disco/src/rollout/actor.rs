//! A trained diffusion policy as a rollout actor.

use anyhow::{bail, Result};
use disco_sim::ACTION_DIM;
use rand_chacha::ChaCha8Rng;

use super::engine::{ChunkPolicy, ObsFrame, OBS_DIM};
use crate::policy::{ActionChunks, DiffusionPolicy};

/// Samples one chunk per environment and executes `executed_steps` actions of it from the
/// "now" slot: 8 by default (the reference low-dim policy), 14 on DynaGuide's path.
pub struct DiffusionActor {
    pub policy: DiffusionPolicy,
    pub executed_steps: usize,
}

impl DiffusionActor {
    /// Executes the policy's configured `n_action_steps` per chunk. Fails, naming both
    /// shapes, when the policy was trained for other observations or actions than the
    /// playtable's, so a mismatched checkpoint stops before any rollout.
    pub fn new(policy: DiffusionPolicy) -> Result<Self> {
        let c = policy.config();
        if (c.obs_dim(), c.action_dim()) != (OBS_DIM, ACTION_DIM) {
            bail!(
                "the policy takes {}-D observations and gives {}-D actions; the playtable has {OBS_DIM}-D observations (proprio + scene) and {ACTION_DIM}-D actions",
                c.obs_dim(),
                c.action_dim()
            );
        }
        let executed_steps = c.n_action_steps;
        Ok(DiffusionActor {
            policy,
            executed_steps,
        })
    }
}

impl ChunkPolicy for DiffusionActor {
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
        let chunks = self.policy.sample_chunks(obs.as_flattened(), rngs);
        push_executed(&chunks, self.executed_steps, out);
        Ok(())
    }
}

/// Appends the first `steps` actions from the now slot of every chunk, batch row by batch
/// row, as [`ChunkPolicy::act`] hands them to the engine. The chunks must be playtable-wide.
pub(crate) fn push_executed(chunks: &ActionChunks, steps: usize, out: &mut Vec<[f32; ACTION_DIM]>) {
    for b in 0..chunks.batch() {
        for a in chunks.executed(b, steps).chunks_exact(ACTION_DIM) {
            out.push(a.try_into().expect("chunks_exact yields ACTION_DIM values"));
        }
    }
}
