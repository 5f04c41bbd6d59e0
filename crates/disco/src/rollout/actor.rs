//! A trained diffusion policy as a rollout actor.

use std::ops::Range;

use anyhow::{bail, ensure, Result};
use disco_data::{OBS_ENV_STATE, OBS_STATE};
use disco_sim::{ACTION_DIM, PROPRIO_DIM};
use rand_chacha::ChaCha8Rng;

use super::engine::{ChunkPolicy, ImageHistories, ObsFrame, OBS_DIM};
use crate::policy::{ActionChunks, DiffusionPolicy, Guidance, Modality};
use crate::recording::{CameraKind, PlayCamera};

/// Samples one chunk per environment and executes `executed_steps` actions of it from the
/// "now" slot: 8 by default (the reference low-dim policy), 14 on DynaGuide's path.
pub struct DiffusionActor {
    pub policy: DiffusionPolicy,
    pub executed_steps: usize,
    /// What an image policy observes, and the current call's inputs.
    images: Option<ImageInputs>,
}

/// An image policy's rollout inputs: the cameras the engine renders, where the policy's
/// low-dim features sit in an observation frame, and buffers reused across calls.
struct ImageInputs {
    cameras: Vec<PlayCamera>,
    lowdim: Vec<Range<usize>>,
    /// The current call's camera histories, as [`ImageHistories::rgb`].
    frames: Vec<Vec<u8>>,
    /// The current call's low-dim rows.
    rows: Vec<f32>,
}

impl DiffusionActor {
    /// An actor for a state policy, executing its configured `n_action_steps` per chunk.
    /// Fails, naming both shapes, when the policy was trained for other observations or
    /// actions than the playtable's (or is an image policy: see
    /// [`of_any_modality`](Self::of_any_modality)), so a mismatched checkpoint stops before
    /// any rollout.
    pub fn new(policy: DiffusionPolicy) -> Result<Self> {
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
            images: None,
        })
    }

    /// [`new`](Self::new) for a state or an image policy: an image policy's cameras are
    /// rendered by the rollout at every step of its history. Fails for a camera the playtable
    /// does not have, a non-square image, or low-dim features other than the playtable's.
    pub fn of_any_modality(policy: DiffusionPolicy) -> Result<Self> {
        let c = policy.config();
        let Modality::Image { cameras } = &c.modality else {
            return Self::new(policy);
        };
        if c.action_dim() != ACTION_DIM {
            bail!(
                "the policy gives {}-D actions; the playtable's are {ACTION_DIM}-D",
                c.action_dim()
            );
        }
        let cameras = cameras
            .iter()
            .map(|camera| {
                let kind = CameraKind::ALL
                    .into_iter()
                    .find(|k| k.name() == camera.name);
                let (h, w) = (camera.encoder.height, camera.encoder.width);
                match kind {
                    Some(kind) if h == w => Ok(PlayCamera { kind, size: h }),
                    Some(_) => bail!(
                        "camera {:?} is {w}×{h}: rollouts render square frames",
                        camera.name
                    ),
                    None => bail!(
                        "the playtable has no camera {:?} (static, gripper)",
                        camera.name
                    ),
                }
            })
            .collect::<Result<_>>()?;
        let lowdim = c
            .obs_features
            .iter()
            .map(|f| match f.as_str() {
                OBS_STATE => Ok(0..PROPRIO_DIM),
                OBS_ENV_STATE => Ok(PROPRIO_DIM..OBS_DIM),
                other => bail!("the playtable observes no low-dim feature `{other}`"),
            })
            .collect::<Result<Vec<_>>>()?;
        let width: usize = lowdim.iter().map(ExactSizeIterator::len).sum();
        if width != c.lowdim_dim() {
            bail!(
                "the policy's low-dim rows are {}-D, its features {:?} {width}-D on the playtable",
                c.lowdim_dim(),
                c.obs_features
            );
        }
        let executed_steps = c.n_action_steps;
        Ok(DiffusionActor {
            policy,
            executed_steps,
            images: Some(ImageInputs {
                cameras,
                lowdim,
                frames: Vec::new(),
                rows: Vec::new(),
            }),
        })
    }

    /// One chunk per history of `obs` (`rngs.len()` histories of `obs_horizon` frames), steered
    /// by `guidance` when given: a state policy conditions on the frames, an image policy on
    /// its low-dim features of them and the camera histories of the last
    /// [`observe_images`](ChunkPolicy::observe_images). DynaGuide's actor samples through here
    /// too, so a guided image policy sees exactly what an unguided one does.
    pub fn sample(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        guidance: Option<&mut dyn Guidance>,
    ) -> Result<ActionChunks> {
        let Some(inputs) = &mut self.images else {
            return Ok(match guidance {
                None => self.policy.sample_chunks(obs.as_flattened(), rngs),
                Some(g) => self
                    .policy
                    .sample_chunks_guided(obs.as_flattened(), rngs, g),
            });
        };
        let expected = obs.len();
        for (camera, frames) in inputs.cameras.iter().zip(&inputs.frames) {
            let got = frames.len() / (camera.size * camera.size * 3);
            ensure!(
                got == expected,
                "camera {} gave {got} frames for {expected} observations",
                camera.kind.name()
            );
        }
        inputs.rows.clear();
        for frame in obs {
            for r in &inputs.lowdim {
                inputs.rows.extend_from_slice(&frame[r.clone()]);
            }
        }
        let images: Vec<&[u8]> = inputs.frames.iter().map(Vec::as_slice).collect();
        Ok(self
            .policy
            .sample_chunks_with_images(&inputs.rows, &images, rngs, guidance))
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
        let chunks = self.sample(obs, rngs, None)?;
        push_executed(&chunks, self.executed_steps, out);
        Ok(())
    }

    fn observed_cameras(&self) -> &[PlayCamera] {
        self.images.as_ref().map_or(&[], |i| &i.cameras)
    }

    fn observe_images(&mut self, images: ImageHistories<'_>) -> Result<()> {
        let inputs = self
            .images
            .as_mut()
            .expect("only an image policy observes cameras");
        inputs.frames.resize_with(images.rgb.len(), Vec::new);
        for (mine, theirs) in inputs.frames.iter_mut().zip(images.rgb) {
            mine.clear();
            mine.extend_from_slice(theirs);
        }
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
