//! Choosing the guidance scale by the strength it gives, not by a number from another latent.
//!
//! The size of `∇ₐG` depends on the dynamics model, the latent (our 24-D scene state, the
//! reference's 98,304-D DINOv2 patches), α and the task: at one scale the quick pipeline's
//! guidance term has RMS 0.13 on door_left and 0.02 on drawer_close. A target RMS of the term
//! `scale · ∇ₐG` (ε has unit RMS) makes "how hard DynaGuide pushes" comparable across tasks and
//! models; [`calibrated_scale`] finds the scale that gives it at the task's reset states.

use anyhow::{bail, Result};
use disco_sim::render::{CameraKind, Renderer};
use disco_sim::{rng_for, Task};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::actor::GuidedActor;
use super::dynaguide::DynaGuide;
use crate::env::{CameraView, Environment, Playtable};
use crate::rollout::{ImageHistories, ObsBatch};

/// Observation histories and current states of seeded resets of a task: what the rollout
/// engine's first call of each episode sees (the history is the reset frame repeated).
#[derive(Debug, Default)]
pub struct ResetStates {
    /// `[B, n_obs_steps, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[B, proprio]` and `[B, scene]`: the newest frame of each history.
    pub proprio: Vec<f32>,
    pub scene: Vec<f32>,
    /// The static camera's frames, `static_size²` RGB each, back to back (when sampled for an
    /// image guide; empty otherwise).
    pub static_rgb: Vec<u8>,
    pub static_size: usize,
    /// An image policy's cameras, and per camera its histories as the engine hands them to a
    /// policy in [`ObsBatch::images`] (`n_obs_steps` copies of the reset frame per row).
    pub cameras: Vec<CameraView>,
    pub histories: Vec<Vec<u8>>,
    pub n_obs_steps: usize,
    /// Row numbers, as the batch's episodes.
    pub rows: Vec<u64>,
}

impl ResetStates {
    /// `batch` resets of `task` from the streams `(seed, 0..batch)`.
    pub fn sample(task: Task, seed: u64, batch: usize, n_obs_steps: usize) -> Self {
        Self::sample_for(task, seed, batch, n_obs_steps, None, &[])
    }

    /// [`sample`](Self::sample), also rendering each reset's static camera at side
    /// `static_camera` when given (what an image guide observes) and the histories of
    /// `cameras` (what an image policy observes).
    pub fn sample_for(
        task: Task,
        seed: u64,
        batch: usize,
        n_obs_steps: usize,
        static_camera: Option<usize>,
        cameras: &[CameraView],
    ) -> Self {
        let mut states = Self {
            cameras: cameras.to_vec(),
            histories: vec![Vec::new(); cameras.len()],
            n_obs_steps,
            rows: (0..batch as u64).collect(),
            ..Self::default()
        };
        let mut renderer = Renderer::new();
        let mut render = |env: &Playtable, view: CameraView| {
            let mut frame = vec![0; view.frame_len()];
            env.render(view, &mut renderer, &mut frame);
            frame
        };
        for i in 0..batch as u64 {
            let env = Playtable::reset(task, &mut rng_for(seed, i));
            if let Some(size) = static_camera {
                let view = CameraView::of(CameraKind::Static, size);
                states.static_rgb.extend_from_slice(&render(&env, view));
                states.static_size = size;
            }
            for (&camera, history) in cameras.iter().zip(&mut states.histories) {
                let frame = render(&env, camera);
                for _ in 0..n_obs_steps {
                    history.extend_from_slice(&frame);
                }
            }
            let (proprio, scene) = (env.table().proprio().0, env.table().scene_obs().0);
            for _ in 0..n_obs_steps {
                states.obs.extend_from_slice(&proprio);
                states.obs.extend_from_slice(&scene);
            }
            states.proprio.extend_from_slice(&proprio);
            states.scene.extend_from_slice(&scene);
        }
        states
    }

    /// The histories as the engine hands them to a policy (without the static frames).
    pub fn batch(&self) -> ObsBatch<'_> {
        ObsBatch {
            images: ImageHistories {
                cameras: &self.cameras,
                rgb: &self.histories,
                renders: self.rows.len(),
            },
            ..ObsBatch::state(
                &self.obs,
                self.n_obs_steps,
                Playtable::SPEC.obs_dim(),
                &self.rows,
            )
        }
    }

    /// Makes these the states of `guide`'s next sampling call: the scene states, or for an
    /// image guide the static frames encoded by its DINOv2 (sampled with
    /// [`sample_for`](Self::sample_for) at its image side).
    pub fn set_on(&self, guide: &mut DynaGuide) -> Result<()> {
        let Some(encoder) = guide.dynamics().encoder() else {
            return guide.set_states(&self.proprio, &self.scene);
        };
        let size = self.static_size;
        if self.static_rgb.is_empty() {
            bail!("an image-modality guide needs the resets' static-camera frames");
        }
        let frames: Vec<&[u8]> = self.static_rgb.chunks_exact(size * size * 3).collect();
        let patches = encoder.encode(&frames, size, size);
        guide.set_image_states(&self.proprio, patches)
    }
}

/// Resets the calibration samples (the same for every task and run).
pub const CALIBRATION_STATES: usize = 32;

/// The scale at which `actor`'s guidance term `scale · ∇ₐG` has RMS `target` over one guided
/// chunk of each of [`CALIBRATION_STATES`] seeded resets of `task`, sampled by its base
/// policy from what it observes there (an image policy its cameras' reset frames).
///
/// The term is linear in the scale at a fixed sample, but the samples move with the scale, so
/// the estimate is refined twice: measure at scale s, take s·target/RMS. Leaves the guide at
/// the calibrated scale. Fails when the gradient vanishes (a model that cannot tell chunks
/// apart at these states).
pub fn calibrated_scale(actor: &mut GuidedActor, task: Task, target: f32) -> Result<f32> {
    if !(target.is_finite() && target > 0.0) {
        bail!("the target guidance RMS must be positive, got {target}");
    }
    let GuidedActor { base, guide, .. } = actor;
    let camera = guide.dynamics().encoder_record().map(|r| r.image_size);
    let io = base.io();
    let states = ResetStates::sample_for(
        task,
        0,
        CALIBRATION_STATES,
        io.obs_horizon,
        camera,
        &io.cameras,
    );
    states.set_on(guide)?;
    let batch = states.batch();
    let mut scale = 1.0f32;
    for _ in 0..3 {
        guide.set_scale(scale);
        guide.take_stats();
        let mut rngs: Vec<ChaCha8Rng> = (0..CALIBRATION_STATES as u64)
            .map(ChaCha8Rng::seed_from_u64)
            .collect();
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        base.sample(&batch, &mut refs, Some(guide))?;
        let rms = guide.take_stats().gradient_rms as f32;
        if !(rms.is_finite() && rms > 0.0) {
            bail!(
                "{}: the guidance gradient vanishes at the task's reset states (RMS {rms} at scale {scale}): the dynamics model does not tell the chunks apart there",
                task.name()
            );
        }
        scale *= target / rms;
    }
    guide.set_scale(scale);
    Ok(scale)
}
