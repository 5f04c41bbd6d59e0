//! The rollout loop.

use anyhow::Result;
use disco_sim::events::FirstEventTracker;
use disco_sim::render::{Camera, Renderer};
use disco_sim::{
    rng_for, sample_reset, EarlyStop, PlayTable, ResetState, Snapshot, Task, ACTION_DIM,
    PROPRIO_DIM, SCENE_DIM,
};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::outcome::{EpisodeOutcome, RecordedEpisode, StopReason};
use crate::recording::PlayCamera;

/// One observation frame: proprio then scene state.
pub const OBS_DIM: usize = PROPRIO_DIM + SCENE_DIM;
pub type ObsFrame = [f32; OBS_DIM];

/// A policy that returns a chunk of actions per call, for a batch of environments at once.
pub trait ChunkPolicy {
    /// Observation frames the policy conditions on (the most recent last).
    fn obs_horizon(&self) -> usize;

    /// Actions executed from each chunk before the policy is asked again.
    fn executed_steps(&self) -> usize;

    /// `obs` holds `rngs.len()` rows of `obs_horizon()` frames each (row-major, oldest frame
    /// first); `rngs[i]` is row i's own noise stream. Appends `executed_steps()` actions per
    /// row to `out`, row after row.
    fn act(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> Result<()>;

    /// Called before each [`act`](Self::act) with the episode index of each of its rows, for
    /// policies that keep per-episode records (noise matching's visits); ignored by default.
    fn rows_are_episodes(&mut self, _episodes: &[u64]) {}

    /// The side in pixels of the static-camera frames this policy observes, if it observes any
    /// (an image-modality guide); none by default.
    fn static_camera(&self) -> Option<usize> {
        None
    }

    /// Called before each [`act`](Self::act) when [`static_camera`](Self::static_camera) is
    /// set, with one static-camera frame per row of that call, rendered from the row's
    /// environment as it is now (the newest observation frame).
    fn observe_static(&mut self, _frames: CameraFrames<'_>) -> Result<()> {
        Ok(())
    }

    /// The cameras this policy observes at every step of its history (an image policy), in
    /// its order; none by default.
    fn observed_cameras(&self) -> &[PlayCamera] {
        &[]
    }

    /// Called before each [`act`](Self::act) when [`observed_cameras`](Self::observed_cameras)
    /// names any, with each row's last `obs_horizon` frames of every camera.
    fn observe_images(&mut self, _images: ImageHistories<'_>) -> Result<()> {
        Ok(())
    }
}

/// The camera histories of one policy call ([`ChunkPolicy::observe_images`]): per camera,
/// `obs_horizon` square RGB frames per row, oldest first, row after row (row-major pixels
/// from the top-left, 3 bytes each).
#[derive(Clone, Copy, Debug)]
pub struct ImageHistories<'a> {
    pub cameras: &'a [PlayCamera],
    /// One buffer per camera.
    pub rgb: &'a [Vec<u8>],
    /// Observation steps rendered (every camera at one step counts once) since the previous
    /// call: each step of a history is rendered once, when it happens, and only if it will be
    /// in a history (the `obs_horizon` steps before a call).
    pub renders: usize,
}

/// One environment slot's camera histories and renderer, kept across its episodes.
struct SlotImages {
    renderer: Renderer,
    /// Per camera, the last `obs_horizon` frames, oldest first.
    history: Vec<Vec<u8>>,
    /// Steps rendered since the slot's last policy call.
    renders: usize,
}

impl SlotImages {
    fn new(cameras: &[PlayCamera], obs_horizon: usize) -> Self {
        Self {
            renderer: Renderer::new(),
            history: cameras
                .iter()
                .map(|c| vec![0; obs_horizon * c.size * c.size * 3])
                .collect(),
            renders: 0,
        }
    }

    /// Renders every camera's view of `env` as the newest frame of its history.
    fn push(&mut self, env: &PlayTable, cameras: &[PlayCamera]) {
        for (c, history) in cameras.iter().zip(&mut self.history) {
            let frame = c.size * c.size * 3;
            history.copy_within(frame.., 0);
            let newest = history.len() - frame;
            let camera = c.kind.camera(env, c.size);
            self.renderer
                .render_rgb(env, &camera, &mut history[newest..]);
        }
        self.renders += 1;
    }

    /// A fresh episode's history: its first frame, rendered once, in every slot (the
    /// reference fills the observation history with the first frame at reset).
    fn reset(&mut self, env: &PlayTable, cameras: &[PlayCamera]) {
        self.renders = 0;
        self.push(env, cameras);
        for (c, history) in cameras.iter().zip(&mut self.history) {
            let frame = c.size * c.size * 3;
            let split = history.len() - frame;
            let (older, newest) = history.split_at_mut(split);
            for f in older.chunks_exact_mut(frame) {
                f.copy_from_slice(newest);
            }
        }
    }
}

/// The static-camera frames of one policy call: one `size × size` RGB frame per row,
/// back to back (row-major pixels from the top-left, 3 bytes each).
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

/// The renderers and the frame buffer of a rollout whose policy observes the static camera,
/// made once per [`run_rollouts`] so that rendering allocates nothing per step.
struct StaticFrames {
    camera: Camera,
    size: usize,
    /// One per environment slot (each keeps its own scratch).
    renderers: Vec<Renderer>,
    /// The current call's frames, row after row.
    rgb: Vec<u8>,
}

impl StaticFrames {
    fn new(size: usize, slots: usize) -> Self {
        Self {
            camera: Camera::static_calvin(size, size),
            size,
            renderers: (0..slots).map(|_| Renderer::new()).collect(),
            rgb: Vec::with_capacity(slots * size * size * 3),
        }
    }

    /// Renders the environments of `slots[i]` for each `i` in `rows`, in parallel.
    fn render(&mut self, slots: &[Slot], rows: &[usize]) -> CameraFrames<'_> {
        let frame = self.size * self.size * 3;
        self.rgb.resize(rows.len() * frame, 0);
        let camera = &self.camera;
        self.rgb
            .par_chunks_mut(frame)
            .zip(self.renderers.par_iter_mut())
            .zip(rows.par_iter())
            .for_each(|((rgb, renderer), &i)| renderer.render_rgb(&slots[i].env, camera, rgb));
        CameraFrames {
            size: self.size,
            rgb: &self.rgb,
        }
    }
}

/// One evaluation cell's rollout settings.
#[derive(Clone, Debug)]
pub struct RolloutConfig {
    pub task: Task,
    pub episodes: u64,
    /// Control steps per episode (DynaGuide: 400).
    pub horizon: usize,
    pub early_stop: EarlyStop,
    pub seed: u64,
    /// Environments stepped side by side (the policy's batch size).
    pub parallel_envs: usize,
    /// Keep stepping this many control steps after strict success before stopping (0: stop
    /// at success). Lets teacher trajectories show the settled end state.
    pub steps_after_success: usize,
    /// Record every step of every episode.
    pub record: bool,
}

impl RolloutConfig {
    pub fn new(task: Task, episodes: u64, seed: u64) -> Self {
        RolloutConfig {
            task,
            episodes,
            horizon: 400,
            early_stop: EarlyStop::FirstMotion,
            seed,
            parallel_envs: 50,
            steps_after_success: 0,
            record: false,
        }
    }
}

/// RNG streams of an episode: resets use stream (seed, 2·episode), policy noise
/// (seed, 2·episode + 1), so the two never overlap.
fn episode_rngs(seed: u64, episode: u64) -> (ChaCha8Rng, ChaCha8Rng) {
    (rng_for(seed, 2 * episode), rng_for(seed, 2 * episode + 1))
}

/// The reset episode `episode` of a cell of `task` under `seed` starts from: what a recorded
/// rollout is replayed from to render its camera frames.
pub fn episode_reset(task: Task, seed: u64, episode: u64) -> ResetState {
    sample_reset(Some(task), &mut episode_rngs(seed, episode).0)
}

struct Slot {
    env: PlayTable,
    episode: u64,
    policy_rng: ChaCha8Rng,
    /// The last `obs_horizon` frames, oldest first.
    history: Vec<ObsFrame>,
    queue: Vec<[f32; ACTION_DIM]>,
    next: usize,
    chunks: u32,
    tracker: FirstEventTracker,
    start: Snapshot,
    success_step: Option<usize>,
    steps: usize,
    stop: Option<StopReason>,
    record: Option<RecordedEpisode>,
    /// The camera histories of an image policy.
    images: Option<SlotImages>,
}

fn frame(s: &Snapshot) -> ObsFrame {
    let mut f = [0.0; OBS_DIM];
    f[..PROPRIO_DIM].copy_from_slice(&s.proprio.0);
    f[PROPRIO_DIM..].copy_from_slice(&s.scene.0);
    f
}

impl Slot {
    /// Episode `episode` in a slot whose camera histories (for an image policy observing
    /// `cameras`) are `images`, reused from the slot's previous episode.
    fn new(
        cfg: &RolloutConfig,
        episode: u64,
        obs_horizon: usize,
        mut images: Option<SlotImages>,
        cameras: &[PlayCamera],
    ) -> Slot {
        let policy_rng = episode_rngs(cfg.seed, episode).1;
        let env = PlayTable::new(&episode_reset(cfg.task, cfg.seed, episode));
        if let Some(images) = &mut images {
            images.reset(&env, cameras);
        }
        let start = env.snapshot();
        Slot {
            env,
            episode,
            policy_rng,
            // The reference fills the observation history with the first frame at reset.
            history: vec![frame(&start); obs_horizon],
            queue: Vec::new(),
            next: 0,
            chunks: 0,
            tracker: FirstEventTracker::new(start),
            start,
            success_step: None,
            steps: 0,
            stop: None,
            record: cfg.record.then(|| RecordedEpisode {
                episode,
                ..Default::default()
            }),
            images,
        }
    }

    fn needs_chunk(&self) -> bool {
        self.stop.is_none() && self.next >= self.queue.len()
    }

    /// One control step: act, observe, update metrics and the stop condition; for an image
    /// policy, render the new observation if it will be in the next call's history.
    fn step(&mut self, cfg: &RolloutConfig, cameras: &[PlayCamera]) -> Result<()> {
        let action = self.queue[self.next];
        self.next += 1;
        if let Some(rec) = &mut self.record {
            let s = self.env.snapshot();
            rec.proprio.push(s.proprio);
            rec.scene.push(s.scene);
            rec.action.push(action);
            rec.chunk.push(self.chunks - 1);
        }
        self.env.step(&action)?;
        self.steps += 1;
        let now = self.env.snapshot();
        let had_event = self.tracker.first().is_some();
        if let Some(first) = self.tracker.observe(&now) {
            if !had_event {
                if let Some(rec) = &mut self.record {
                    rec.events.push((self.steps - 1, first.event));
                }
            }
        }
        if self.success_step.is_none() && cfg.task.success(&self.start, &now) {
            self.success_step = Some(self.steps);
        }
        self.history.rotate_left(1);
        *self.history.last_mut().expect("obs horizon >= 1") = frame(&now);
        self.stop = if self
            .success_step
            .is_some_and(|s| self.steps >= s + cfg.steps_after_success)
        {
            Some(StopReason::Success)
        } else if self.success_step.is_none() && cfg.early_stop.should_stop(&self.start, &now) {
            Some(StopReason::EarlyStop)
        } else if self.steps >= cfg.horizon {
            Some(StopReason::Horizon)
        } else {
            None
        };
        if let Some(images) = &mut self.images {
            let left = self.queue.len() - self.next;
            let next_call = self.steps + left;
            if self.stop.is_none() && left < self.history.len() && next_call < cfg.horizon {
                images.push(&self.env, cameras);
            }
        }
        Ok(())
    }

    fn outcome(&self, task: Task) -> EpisodeOutcome {
        let first = self.tracker.first();
        EpisodeOutcome {
            episode: self.episode,
            success: self.success_step.is_some(),
            steps_to_success: self.success_step,
            first_event: first,
            target_first: first.is_some_and(|f| f.event == task.event()),
            steps: self.steps,
            stop: self.stop.unwrap_or(StopReason::Horizon),
        }
    }
}

/// Runs `cfg.episodes` episodes of `cfg.task` with `policy`, up to `cfg.parallel_envs` at a
/// time: a finished episode's slot is refilled with the next episode at once, so the policy's
/// batch stays full until the last episodes. Returns the outcomes (in episode order) and, with
/// `cfg.record`, the recorded episodes (also in episode order). `progress` is called after
/// each finished episode with its outcome. A policy that observes the static camera gets each
/// call's frames first, rendered in parallel into buffers reused for the whole run.
pub fn run_rollouts(
    policy: &mut dyn ChunkPolicy,
    cfg: &RolloutConfig,
    mut progress: impl FnMut(&EpisodeOutcome),
) -> Result<(Vec<EpisodeOutcome>, Vec<RecordedEpisode>)> {
    let to = policy.obs_horizon();
    let exec = policy.executed_steps();
    anyhow::ensure!(
        to >= 1 && exec >= 1,
        "policy must observe >= 1 frame and execute >= 1 action"
    );
    let mut outcomes = Vec::with_capacity(cfg.episodes as usize);
    let mut recorded = Vec::new();
    let mut obs: Vec<ObsFrame> = Vec::new();
    let mut actions: Vec<[f32; ACTION_DIM]> = Vec::new();
    let (mut needy, mut episodes): (Vec<usize>, Vec<u64>) = (Vec::new(), Vec::new());
    let width = cfg.parallel_envs.max(1) as u64;
    let mut frames = policy
        .static_camera()
        .map(|size| StaticFrames::new(size, width as usize));
    let cameras = policy.observed_cameras().to_vec();
    let slot_images = || (!cameras.is_empty()).then(|| SlotImages::new(&cameras, to));
    let mut histories: Vec<Vec<u8>> = cameras.iter().map(|_| Vec::new()).collect();
    let mut next_episode = width.min(cfg.episodes);
    let mut slots: Vec<Slot> = (0..next_episode)
        .into_par_iter()
        .map(|e| Slot::new(cfg, e, to, slot_images(), &cameras))
        .collect();
    while !slots.is_empty() {
        obs.clear();
        actions.clear();
        needy.clear();
        episodes.clear();
        for (i, s) in slots.iter().enumerate() {
            if s.needs_chunk() {
                obs.extend_from_slice(&s.history);
                needy.push(i);
                episodes.push(s.episode);
            }
        }
        if !needy.is_empty() {
            policy.rows_are_episodes(&episodes);
            if let Some(frames) = &mut frames {
                policy.observe_static(frames.render(&slots, &needy))?;
            }
            if !cameras.is_empty() {
                let renders = gather_histories(&mut slots, &needy, &mut histories);
                policy.observe_images(ImageHistories {
                    cameras: &cameras,
                    rgb: &histories,
                    renders,
                })?;
            }
            let mut rngs: Vec<&mut ChaCha8Rng> = slots
                .iter_mut()
                .filter(|s| s.needs_chunk())
                .map(|s| &mut s.policy_rng)
                .collect();
            policy.act(&obs, &mut rngs, &mut actions)?;
            anyhow::ensure!(
                actions.len() == needy.len() * exec,
                "policy returned {} actions for {} environments × {exec} steps",
                actions.len(),
                needy.len()
            );
            for (row, &i) in needy.iter().enumerate() {
                let s = &mut slots[i];
                s.queue.clear();
                s.queue
                    .extend_from_slice(&actions[row * exec..(row + 1) * exec]);
                s.next = 0;
                s.chunks += 1;
            }
        }
        slots
            .par_iter_mut()
            .try_for_each(|s| s.step(cfg, &cameras))?;
        for i in (0..slots.len()).rev() {
            if slots[i].stop.is_none() {
                continue;
            }
            let done = if next_episode < cfg.episodes {
                next_episode += 1;
                let images = slots[i].images.take();
                let next = Slot::new(cfg, next_episode - 1, to, images, &cameras);
                std::mem::replace(&mut slots[i], next)
            } else {
                slots.swap_remove(i)
            };
            let outcome = done.outcome(cfg.task);
            progress(&outcome);
            outcomes.push(outcome);
            recorded.extend(done.record);
        }
    }
    outcomes.sort_by_key(|o| o.episode);
    recorded.sort_by_key(|r| r.episode);
    Ok((outcomes, recorded))
}

/// Copies the camera histories of `slots[i]` for each `i` in `rows` into `histories` (one
/// buffer per camera, reused across calls) and returns the steps rendered for them since
/// their previous calls.
fn gather_histories(slots: &mut [Slot], rows: &[usize], histories: &mut [Vec<u8>]) -> usize {
    histories.iter_mut().for_each(Vec::clear);
    let mut renders = 0;
    for &i in rows {
        let images = slots[i]
            .images
            .as_mut()
            .expect("an image policy's slots have images");
        for (out, history) in histories.iter_mut().zip(&images.history) {
            out.extend_from_slice(history);
        }
        renders += std::mem::take(&mut images.renders);
    }
    renders
}
