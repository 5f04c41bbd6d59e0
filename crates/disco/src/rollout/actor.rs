//! A trained diffusion policy as a rollout actor.

use std::ops::Range;

use anyhow::{bail, ensure, Result};
use rand_chacha::ChaCha8Rng;

use super::policy::{ObsBatch, Policy, PolicyIo};
use crate::env::{CameraView, EnvSpec};
use crate::policy::{ActionChunks, DiffusionPolicy, Guidance, Modality};

/// Samples one chunk per environment and executes `executed_steps` actions of it from the
/// "now" slot: 8 by default (the reference low-dim policy), 14 on DynaGuide's path.
pub struct DiffusionActor {
    pub policy: DiffusionPolicy,
    pub executed_steps: usize,
    /// What an image policy observes.
    images: Option<ImageInputs>,
}

/// An image policy's rollout inputs: the cameras the engine renders, where the policy's
/// low-dim features sit in an observation frame, and the low-dim rows of the current call.
struct ImageInputs {
    cameras: Vec<CameraView>,
    lowdim: Vec<Range<usize>>,
    rows: Vec<f32>,
}

impl DiffusionActor {
    /// An actor for a state policy in the environment `env`, executing its configured
    /// `n_action_steps` per chunk. Fails, naming both shapes, when the policy was trained for
    /// other observations or actions than the environment's (or is an image policy: see
    /// [`of_any_modality`](Self::of_any_modality)), so a mismatched checkpoint stops before
    /// any rollout.
    pub fn new(policy: DiffusionPolicy, env: &EnvSpec) -> Result<Self> {
        let c = policy.config();
        if c.modality != Modality::State {
            bail!(
                "an image policy (cameras {:?}): this path takes state policies",
                c.modality
                    .cameras()
                    .iter()
                    .map(|c| &c.name)
                    .collect::<Vec<_>>()
            );
        }
        let (obs_dim, action_dim) = (env.obs_dim(), env.action_dim);
        if (c.obs_dim(), c.action_dim()) != (obs_dim, action_dim) {
            bail!(
                "the policy takes {}-D observations and gives {}-D actions; {} has {obs_dim}-D observations ({}) and {action_dim}-D actions",
                c.obs_dim(),
                c.action_dim(),
                env.name,
                env.features.iter().map(|f| f.name).collect::<Vec<_>>().join(" + ")
            );
        }
        let executed_steps = c.n_action_steps;
        Ok(DiffusionActor {
            policy,
            executed_steps,
            images: None,
        })
    }

    /// [`new`](Self::new) for a state or an image policy: an image policy's cameras are
    /// rendered by the rollout at every step of its history. Fails for a camera the
    /// environment does not have, a non-square image, or low-dim features it does not observe.
    pub fn of_any_modality(policy: DiffusionPolicy, env: &EnvSpec) -> Result<Self> {
        let c = policy.config();
        let Modality::Image { cameras } = &c.modality else {
            return Self::new(policy, env);
        };
        if c.action_dim() != env.action_dim {
            bail!(
                "the policy gives {}-D actions; {}'s are {}-D",
                c.action_dim(),
                env.name,
                env.action_dim
            );
        }
        let cameras = cameras
            .iter()
            .map(|camera| {
                let (h, w) = (camera.encoder.height, camera.encoder.width);
                match env.camera(&camera.name, h) {
                    Some(view) if h == w => Ok(view),
                    Some(_) => bail!(
                        "camera {:?} is {w}×{h}: rollouts render square frames",
                        camera.name
                    ),
                    None => bail!(
                        "{} has no camera {:?} ({})",
                        env.name,
                        camera.name,
                        env.cameras.join(", ")
                    ),
                }
            })
            .collect::<Result<_>>()?;
        let lowdim = c
            .obs_features
            .iter()
            .map(|f| match env.feature_range(f) {
                Some(r) => Ok(r),
                None => bail!("{} observes no low-dim feature `{f}`", env.name),
            })
            .collect::<Result<Vec<_>>>()?;
        let width: usize = lowdim.iter().map(ExactSizeIterator::len).sum();
        if width != c.lowdim_dim() {
            bail!(
                "the policy's low-dim rows are {}-D, its features {:?} {width}-D in {}",
                c.lowdim_dim(),
                c.obs_features,
                env.name
            );
        }
        let executed_steps = c.n_action_steps;
        Ok(DiffusionActor {
            policy,
            executed_steps,
            images: Some(ImageInputs {
                cameras,
                lowdim,
                rows: Vec::new(),
            }),
        })
    }

    /// One chunk per history of `obs`, steered by `guidance` when given: a state policy
    /// conditions on the frames, an image policy on its low-dim features of them and the
    /// batch's camera histories. DynaGuide's actor samples through here too, so a guided image
    /// policy sees exactly what an unguided one does.
    pub fn sample(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        guidance: Option<&mut dyn Guidance>,
    ) -> Result<ActionChunks> {
        let Some(inputs) = &mut self.images else {
            return Ok(match guidance {
                None => self.policy.sample_chunks(obs.frames, rngs),
                Some(g) => self.policy.sample_chunks_guided(obs.frames, rngs, g),
            });
        };
        let expected = obs.rows() * obs.horizon;
        ensure!(
            obs.images.cameras == inputs.cameras.as_slice(),
            "the rollout rendered cameras {:?}, the policy observes {:?}",
            obs.images.cameras,
            inputs.cameras
        );
        for (camera, frames) in inputs.cameras.iter().zip(obs.images.rgb) {
            let got = frames.len() / camera.frame_len();
            ensure!(
                got == expected,
                "camera {} gave {got} frames for {expected} observations",
                camera.index
            );
        }
        inputs.rows.clear();
        for frame in obs.frames.chunks_exact(obs.obs_dim) {
            for r in &inputs.lowdim {
                inputs.rows.extend_from_slice(&frame[r.clone()]);
            }
        }
        let images: Vec<&[u8]> = obs.images.rgb.iter().map(Vec::as_slice).collect();
        Ok(self
            .policy
            .sample_chunks_with_images(&inputs.rows, &images, rngs, guidance))
    }

    /// What this actor observes, executing `executed_steps` per chunk.
    pub fn io(&self) -> PolicyIo {
        PolicyIo {
            obs_horizon: self.policy.config().n_obs_steps,
            executed_steps: self.executed_steps,
            cameras: self
                .images
                .as_ref()
                .map_or_else(Vec::new, |i| i.cameras.clone()),
            current_view: None,
        }
    }
}

impl Policy for DiffusionActor {
    fn io(&self) -> PolicyIo {
        DiffusionActor::io(self)
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let chunks = self.sample(obs, rngs, None)?;
        chunks.push_executed(self.executed_steps, out);
        Ok(())
    }
}
