//! The one interface every acting policy answers: the unguided diffusion policy, the
//! DynaGuide-steered one, noise matching's student-with-teacher, timing and test wrappers.
//!
//! A policy says once what it needs ([`PolicyIo`]: how many frames of history, how many
//! actions it executes per chunk, which cameras) and then answers
//! [`predict_action_chunk`](Policy::predict_action_chunk) for a batch of observation histories
//! ([`ObsBatch`]) with the actions to execute, LeRobot's method name and meaning (its
//! `predict_action_chunk` also returns the executed slice of the sampled chunk). Everything a
//! call needs arrives in the batch, so a wrapper forwards [`io`](Policy::io) and wraps the one
//! call.

use anyhow::Result;
use rand_chacha::ChaCha8Rng;

use crate::env::CameraView;

/// What a policy needs from the rollout engine.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolicyIo {
    /// Observation frames per history (the most recent last).
    pub obs_horizon: usize,
    /// Actions executed from each chunk before the policy is asked again.
    pub executed_steps: usize,
    /// Cameras observed at every step of the history (an image policy), in the policy's order.
    pub cameras: Vec<CameraView>,
    /// A camera rendered once per call at the newest observation (an image-modality guide's
    /// static camera).
    pub current_view: Option<CameraView>,
}

impl PolicyIo {
    /// A state policy's needs: no cameras.
    pub fn state(obs_horizon: usize, executed_steps: usize) -> Self {
        Self {
            obs_horizon,
            executed_steps,
            cameras: Vec::new(),
            current_view: None,
        }
    }
}

/// One policy call's inputs: a history per row (a row is one environment asking for a chunk).
#[derive(Clone, Copy, Debug)]
pub struct ObsBatch<'a> {
    /// `rows × horizon × obs_dim` values, row after row, oldest frame first.
    pub frames: &'a [f32],
    pub horizon: usize,
    pub obs_dim: usize,
    /// The episode of each row (noise matching keys its records by it).
    pub episodes: &'a [u64],
    /// The camera histories of [`PolicyIo::cameras`] (empty without cameras).
    pub images: ImageHistories<'a>,
    /// The frames of [`PolicyIo::current_view`], one per row.
    pub current: Option<CameraFrames<'a>>,
}

impl<'a> ObsBatch<'a> {
    /// A batch of state histories only (no cameras).
    pub fn state(frames: &'a [f32], horizon: usize, obs_dim: usize, episodes: &'a [u64]) -> Self {
        Self {
            frames,
            horizon,
            obs_dim,
            episodes,
            images: ImageHistories::default(),
            current: None,
        }
    }

    pub fn rows(&self) -> usize {
        self.episodes.len()
    }

    /// Each row's history, `horizon × obs_dim` values.
    pub fn histories(&self) -> std::slice::ChunksExact<'a, f32> {
        self.frames.chunks_exact(self.horizon * self.obs_dim)
    }

    /// Each row's newest frame, `obs_dim` values.
    pub fn newest(&self) -> impl Iterator<Item = &'a [f32]> + '_ {
        let (frame, history) = (self.obs_dim, self.horizon * self.obs_dim);
        self.histories().map(move |h| &h[history - frame..])
    }
}

/// The camera histories of one policy call: per camera, `obs_horizon` square RGB frames per
/// row, oldest first, row after row (row-major pixels from the top-left, 3 bytes each).
#[derive(Clone, Copy, Debug, Default)]
pub struct ImageHistories<'a> {
    pub cameras: &'a [CameraView],
    /// One buffer per camera.
    pub rgb: &'a [Vec<u8>],
    /// Observation steps rendered (every camera at one step counts once) since the previous
    /// call: each step of a history is rendered once, when it happens, and only if it will be
    /// in a history (the `obs_horizon` steps before a call).
    pub renders: usize,
}

/// The current-view frames of one policy call: one `size × size` RGB frame per row, back to
/// back (row-major pixels from the top-left, 3 bytes each).
#[derive(Clone, Copy, Debug)]
pub struct CameraFrames<'a> {
    pub size: usize,
    pub rgb: &'a [u8],
}

impl<'a> CameraFrames<'a> {
    /// Frames held.
    pub fn len(&self) -> usize {
        self.rgb.len() / (self.size * self.size * 3)
    }

    pub fn is_empty(&self) -> bool {
        self.rgb.is_empty()
    }

    /// Each frame's bytes, in row order.
    pub fn frames(&self) -> impl Iterator<Item = &'a [u8]> {
        self.rgb.chunks_exact(self.size * self.size * 3)
    }
}

/// A policy that acts for a batch of environments at once (see the module documentation).
pub trait Policy {
    /// What the policy observes and how much of each chunk it executes; asked once per run.
    fn io(&self) -> PolicyIo;

    /// Appends [`PolicyIo::executed_steps`] actions per row of `obs` to `out` (row after row,
    /// each action `action_dim` values); `rngs[i]` is row i's own noise stream.
    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()>;
}

/// A boxed policy is one, so a caller can hold any of several kinds behind one type (the
/// Python package's loaded policies).
impl<P: Policy + ?Sized> Policy for Box<P> {
    fn io(&self) -> PolicyIo {
        (**self).io()
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        (**self).predict_action_chunk(obs, rngs, out)
    }
}
