//! What the rollout engine needs from a simulated world, so that evaluation, teacher
//! collection and noise matching run on any environment, not only the playtable.
//!
//! An [`Environment`] is one episode's world: reset from a task and a seed stream, stepped one
//! action at a time, observed as a flat frame of named low-dim features (LeRobot's
//! `observation.state`, `observation.environment_state`, …), asked whether the task's strict
//! predicate holds, whether anything has been interacted with (DynaGuide's first-motion early
//! stop) and which event it shows, and optionally rendered from its cameras. The engine
//! ([`crate::rollout::run_rollouts`]) batches it: it keeps many episodes side by side, steps
//! them in parallel and makes one policy call per decision for all that need a chunk, so an
//! environment is written as a single episode (as a gymnasium `Env` is) and gets vectorised
//! rollouts for free.
//!
//! The playtable is [`Playtable`]; the integration tests add a 2-D point mass to prove the
//! engine is not bound to it.

pub(crate) mod playtable;

use std::fmt::Debug;
use std::ops::Range;

use anyhow::Result;
use disco_data::DatasetSpec;
use rand_chacha::ChaCha8Rng;

pub use playtable::{Playtable, PLAYTABLE_ROBOT_TYPE};

/// One low-dim observation feature: its LeRobot name and width.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsFeature {
    pub name: &'static str,
    pub dim: usize,
}

/// The static description of an environment: what a frame holds, how wide an action is, which
/// cameras it can render. Policies are checked against it before any rollout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    /// Names the environment in errors ("the playtable has no camera …").
    pub name: &'static str,
    /// The features of an observation frame, in frame order.
    pub features: &'static [ObsFeature],
    pub action_dim: usize,
    /// Camera names, as datasets and policies spell them (`observation.images.<name>`).
    pub cameras: &'static [&'static str],
}

impl EnvSpec {
    /// Width of one observation frame: every feature, in order.
    pub const fn obs_dim(&self) -> usize {
        let mut dim = 0;
        let mut i = 0;
        while i < self.features.len() {
            dim += self.features[i].dim;
            i += 1;
        }
        dim
    }

    /// Where each feature sits in a frame, in frame order.
    pub fn feature_ranges(&self) -> Vec<Range<usize>> {
        let mut start = 0;
        self.features
            .iter()
            .map(|f| {
                start += f.dim;
                start - f.dim..start
            })
            .collect()
    }

    /// Where feature `name` sits in a frame, if the environment observes it.
    pub fn feature_range(&self, name: &str) -> Option<Range<usize>> {
        let i = self.features.iter().position(|f| f.name == name)?;
        self.feature_ranges().into_iter().nth(i)
    }

    /// The camera called `name`, if the environment has one, at `size` × `size` pixels.
    pub fn camera(&self, name: &str, size: usize) -> Option<CameraView> {
        let index = self.cameras.iter().position(|c| *c == name)?;
        Some(CameraView { index, size })
    }
}

/// One camera of an environment ([`EnvSpec::cameras`], by index) at a square size: what a
/// policy asks the engine to render.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CameraView {
    pub index: usize,
    pub size: usize,
}

impl CameraView {
    /// Bytes of one RGB frame of this view.
    pub fn frame_len(&self) -> usize {
        self.size * self.size * 3
    }
}

/// What an episode is asked to do.
pub trait EnvTask: Copy + Debug + Send + Sync + 'static {
    /// The environment the task is posed in, so a rollout's settings name it.
    type Env: Environment<Task = Self>;

    /// The task's name in cells, datasets and reports (`drawer_open`).
    fn name(&self) -> &'static str;

    /// The event that shows the task being done; an episode whose first event is this one
    /// reached its target first.
    fn event(&self) -> &'static str;
}

/// One episode of a simulated world (see the module documentation).
///
/// Implementations must be deterministic: the same task, seed stream and actions give the
/// same frames bit for bit. Recorded rollouts are rendered afterwards by replaying their
/// actions ([`replay`]), and cells must not depend on how many episodes run side by side.
pub trait Environment: Send + Sync + Sized {
    type Task: EnvTask<Env = Self>;
    /// Per-slot rendering scratch, kept across episodes (`()` for an environment without
    /// cameras).
    type Renderer: Default + Send + Sync;

    const SPEC: EnvSpec;

    /// A fresh episode of `task` from an initial state drawn from `rng` (the engine gives each
    /// episode its own stream).
    fn reset(task: Self::Task, rng: &mut ChaCha8Rng) -> Self;

    /// Applies one action of [`EnvSpec::action_dim`] values; fails on one that cannot be
    /// applied (a non-finite value), naming it.
    fn step(&mut self, action: &[f32]) -> Result<()>;

    /// Writes the current observation frame ([`EnvSpec::features`] in order) into `frame`.
    fn observe(&self, frame: &mut [f32]);

    /// The task's strict success predicate, now against the episode's start.
    fn success(&self) -> bool;

    /// Whether any object has clearly been interacted with since the start: the rule of
    /// [`disco_sim::EarlyStop::FirstMotion`].
    fn interacted(&self) -> bool;

    /// The event the episode shows now against its start, if any; the engine keeps the first.
    fn event(&self) -> Option<&'static str>;

    /// The dataset layout of this environment's episodes without cameras: its observation
    /// features, `action`, the frame rate and the segment labels (every task's name and
    /// "other"), so that play data and recorded rollouts are LeRobot datasets that train a
    /// policy as they are.
    fn dataset_spec() -> DatasetSpec;

    /// Renders `view` of the current state as `view.size²` RGB pixels (row-major from the
    /// top-left, 3 bytes each) into `rgb`.
    fn render(&self, view: CameraView, renderer: &mut Self::Renderer, rgb: &mut [u8]);
}

/// Replays `actions` (rows of [`EnvSpec::action_dim`]) in `env` from its start, checking that
/// every frame equals the recorded `frames` bit for bit, and calls `visit(t, env)` with the
/// state before action `t`. What a recorded episode's camera frames are rendered from after the
/// fact (simulating is cheap next to rendering), so a rollout never has to keep images. `what`
/// names the episode in errors.
pub fn replay<E: Environment>(
    what: &str,
    mut env: E,
    frames: &[f32],
    actions: &[f32],
    mut visit: impl FnMut(usize, &E) -> Result<()>,
) -> Result<()> {
    let (obs_dim, action_dim) = (E::SPEC.obs_dim(), E::SPEC.action_dim);
    let steps = actions.len() / action_dim;
    anyhow::ensure!(
        frames.len() == steps * obs_dim,
        "{what}: {} observation frames recorded for {steps} actions",
        frames.len() / obs_dim
    );
    let mut now = vec![0.0; obs_dim];
    for (t, (recorded, action)) in frames
        .chunks_exact(obs_dim)
        .zip(actions.chunks_exact(action_dim))
        .enumerate()
    {
        env.observe(&mut now);
        if !now
            .iter()
            .zip(recorded)
            .all(|(a, b)| a.to_bits() == b.to_bits())
        {
            anyhow::bail!(
                "{what}: replaying its actions from its reset for the cameras left the recorded \
                 states at frame {t} (the simulation is not deterministic, or the episode did not \
                 start from the reset it is replayed from)"
            );
        }
        visit(t, &env)?;
        env.step(action)?;
    }
    Ok(())
}
