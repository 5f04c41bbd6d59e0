//! The rollout loop.

use anyhow::{ensure, Result};
use disco_sim::{rng_for, EarlyStop, Task};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::episode::{EpisodeTrack, StopRule};
use super::outcome::{EpisodeOutcome, RecordedEpisode};
use super::policy::{CameraFrames, ImageHistories, ObsBatch, Policy};
use crate::env::{CameraView, EnvTask, Environment};

/// One evaluation cell's rollout settings, for a task of any environment (the playtable's by
/// default).
#[derive(Clone, Debug)]
pub struct RolloutConfig<T: EnvTask = Task> {
    pub task: T,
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

impl<T: EnvTask> RolloutConfig<T> {
    pub fn new(task: T, episodes: u64, seed: u64) -> Self {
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

    /// The environment episode `episode` of this cell starts as: what a recorded rollout is
    /// replayed from to render its camera frames.
    pub fn episode_start(&self, episode: u64) -> T::Env {
        T::Env::reset(self.task, &mut episode_rngs(self.seed, episode).0)
    }

    /// When this cell's episodes stop.
    pub fn stop_rule(&self) -> StopRule {
        StopRule {
            horizon: self.horizon,
            early_stop: self.early_stop,
            steps_after_success: self.steps_after_success,
        }
    }
}

/// RNG streams of episode `episode` of a cell seeded `seed`, (reset, policy noise): resets
/// use stream (seed, 2·episode), policy noise (seed, 2·episode + 1), so the two never
/// overlap. A caller that steps its own environments (the Python package) reproduces a
/// cell's episodes from them.
pub fn episode_rngs(seed: u64, episode: u64) -> (ChaCha8Rng, ChaCha8Rng) {
    (rng_for(seed, 2 * episode), rng_for(seed, 2 * episode + 1))
}

/// The reset episode `episode` of a playtable cell of `task` under `seed` starts from.
pub fn episode_reset(task: Task, seed: u64, episode: u64) -> disco_sim::ResetState {
    disco_sim::sample_reset(Some(task), &mut episode_rngs(seed, episode).0)
}

/// One environment slot's camera histories and renderer, kept across its episodes.
struct SlotImages<R> {
    renderer: R,
    /// Per camera, the last `obs_horizon` frames, oldest first.
    history: Vec<Vec<u8>>,
    /// Steps rendered since the slot's last policy call.
    renders: usize,
}

impl<R: Default> SlotImages<R> {
    fn new(cameras: &[CameraView], obs_horizon: usize) -> Self {
        Self {
            renderer: R::default(),
            history: cameras
                .iter()
                .map(|c| vec![0; obs_horizon * c.frame_len()])
                .collect(),
            renders: 0,
        }
    }

    /// Renders every camera's view of `env` as the newest frame of its history.
    fn push<E: Environment<Renderer = R>>(&mut self, env: &E, cameras: &[CameraView]) {
        for (&c, history) in cameras.iter().zip(&mut self.history) {
            let frame = c.frame_len();
            history.copy_within(frame.., 0);
            let newest = history.len() - frame;
            env.render(c, &mut self.renderer, &mut history[newest..]);
        }
        self.renders += 1;
    }

    /// A fresh episode's history: its first frame, rendered once, in every slot (the
    /// reference fills the observation history with the first frame at reset).
    fn reset<E: Environment<Renderer = R>>(&mut self, env: &E, cameras: &[CameraView]) {
        self.renders = 0;
        self.push(env, cameras);
        for (c, history) in cameras.iter().zip(&mut self.history) {
            let split = history.len() - c.frame_len();
            let (older, newest) = history.split_at_mut(split);
            for f in older.chunks_exact_mut(c.frame_len()) {
                f.copy_from_slice(newest);
            }
        }
    }
}

/// The renderers and the frame buffer of a rollout whose policy observes a current view, made
/// once per [`run_rollouts`] so that rendering allocates nothing per step.
struct CurrentView<R> {
    view: CameraView,
    /// One per batch row (each keeps its own scratch).
    renderers: Vec<R>,
    /// The current call's frames, row after row.
    rgb: Vec<u8>,
}

impl<R: Default + Send + Sync> CurrentView<R> {
    fn new(view: CameraView, slots: usize) -> Self {
        Self {
            view,
            renderers: (0..slots).map(|_| R::default()).collect(),
            rgb: Vec::with_capacity(slots * view.frame_len()),
        }
    }

    /// Renders the environments of `slots[i]` for each `i` in `rows`, in parallel.
    fn render<E: Environment<Renderer = R>>(
        &mut self,
        slots: &[Slot<E>],
        rows: &[usize],
    ) -> CameraFrames<'_> {
        let view = self.view;
        self.rgb.resize(rows.len() * view.frame_len(), 0);
        self.rgb
            .par_chunks_mut(view.frame_len())
            .zip(self.renderers.par_iter_mut())
            .zip(rows.par_iter())
            .for_each(|((rgb, renderer), &i)| slots[i].env.render(view, renderer, rgb));
        CameraFrames {
            size: view.size,
            rgb: &self.rgb,
        }
    }
}

struct Slot<E: Environment> {
    env: E,
    episode: u64,
    policy_rng: ChaCha8Rng,
    /// The last `obs_horizon` frames, oldest first.
    history: Vec<f32>,
    /// The current chunk's actions to execute, `action_dim` values each.
    queue: Vec<f32>,
    next: usize,
    chunks: u32,
    track: EpisodeTrack,
    record: Option<RecordedEpisode>,
    /// The camera histories of an image policy.
    images: Option<SlotImages<E::Renderer>>,
}

impl<E: Environment> Slot<E> {
    /// Episode `episode` in a slot whose camera histories (for an image policy observing
    /// `cameras`) are `images`, reused from the slot's previous episode.
    fn new(
        cfg: &RolloutConfig<E::Task>,
        episode: u64,
        obs_horizon: usize,
        mut images: Option<SlotImages<E::Renderer>>,
        cameras: &[CameraView],
    ) -> Self {
        let (obs_dim, action_dim) = (E::SPEC.obs_dim(), E::SPEC.action_dim);
        let (mut reset_rng, policy_rng) = episode_rngs(cfg.seed, episode);
        let env = E::reset(cfg.task, &mut reset_rng);
        if let Some(images) = &mut images {
            images.reset(&env, cameras);
        }
        // The reference fills the observation history with the first frame at reset.
        let mut history = vec![0.0; obs_horizon * obs_dim];
        env.observe(&mut history[..obs_dim]);
        for t in 1..obs_horizon {
            history.copy_within(..obs_dim, t * obs_dim);
        }
        Slot {
            env,
            episode,
            policy_rng,
            history,
            queue: Vec::new(),
            next: 0,
            chunks: 0,
            track: EpisodeTrack::default(),
            record: cfg
                .record
                .then(|| RecordedEpisode::new(episode, obs_dim, action_dim)),
            images,
        }
    }

    fn needs_chunk(&self) -> bool {
        self.track.stop.is_none() && self.next >= self.queue.len()
    }

    /// One control step: act, observe, update metrics and the stop condition; for an image
    /// policy, render the new observation if it will be in the next call's history.
    fn step(&mut self, cfg: &RolloutConfig<E::Task>, cameras: &[CameraView]) -> Result<()> {
        let (obs_dim, action_dim) = (E::SPEC.obs_dim(), E::SPEC.action_dim);
        let action = &self.queue[self.next..self.next + action_dim];
        self.next += action_dim;
        if let Some(rec) = &mut self.record {
            let newest = self.history.len() - obs_dim;
            rec.obs.extend_from_slice(&self.history[newest..]);
            rec.action.extend_from_slice(action);
            rec.chunk.push(self.chunks - 1);
        }
        self.env.step(action)?;
        let first = self.track.record_step(&self.env, &cfg.stop_rule());
        if let (Some(event), Some(rec)) = (first, &mut self.record) {
            rec.events.push((self.track.steps - 1, event));
        }
        self.history.copy_within(obs_dim.., 0);
        let newest = self.history.len() - obs_dim;
        self.env.observe(&mut self.history[newest..]);
        if let Some(images) = &mut self.images {
            let left = (self.queue.len() - self.next) / action_dim;
            let next_call = self.track.steps + left;
            let horizon = self.history.len() / obs_dim;
            if self.track.stop.is_none() && left < horizon && next_call < cfg.horizon {
                images.push(&self.env, cameras);
            }
        }
        Ok(())
    }

    fn outcome(&self, task: E::Task) -> EpisodeOutcome {
        self.track.outcome(self.episode, task)
    }
}

/// Runs `cfg.episodes` episodes of `cfg.task` in its environment with `policy`, up to
/// `cfg.parallel_envs` at a time: a finished episode's slot is refilled with the next episode
/// at once, so the policy's batch stays full until the last episodes. Returns the outcomes (in
/// episode order) and, with `cfg.record`, the recorded episodes (also in episode order).
/// `progress` is called after each finished episode with its outcome. A policy that observes a
/// current view gets each call's frames rendered in parallel into buffers reused for the
/// whole run; camera histories are rendered as the steps happen.
pub fn run_rollouts<T: EnvTask>(
    policy: &mut dyn Policy,
    cfg: &RolloutConfig<T>,
    mut progress: impl FnMut(&EpisodeOutcome),
) -> Result<(Vec<EpisodeOutcome>, Vec<RecordedEpisode>)> {
    let spec = T::Env::SPEC;
    let (obs_dim, action_dim) = (spec.obs_dim(), spec.action_dim);
    let io = policy.io();
    let (to, exec) = (io.obs_horizon, io.executed_steps);
    ensure!(
        to >= 1 && exec >= 1,
        "policy must observe >= 1 frame and execute >= 1 action"
    );
    for c in io.cameras.iter().chain(&io.current_view) {
        ensure!(
            c.index < spec.cameras.len(),
            "{} has no camera {}",
            spec.name,
            c.index
        );
    }
    let mut outcomes = Vec::with_capacity(cfg.episodes as usize);
    let mut recorded = Vec::new();
    let mut obs: Vec<f32> = Vec::new();
    let mut actions: Vec<f32> = Vec::new();
    let (mut needy, mut episodes): (Vec<usize>, Vec<u64>) = (Vec::new(), Vec::new());
    let width = cfg.parallel_envs.max(1) as u64;
    let mut current = io.current_view.map(|v| CurrentView::new(v, width as usize));
    let cameras = io.cameras;
    let slot_images = || (!cameras.is_empty()).then(|| SlotImages::new(&cameras, to));
    let mut histories: Vec<Vec<u8>> = cameras.iter().map(|_| Vec::new()).collect();
    let mut next_episode = width.min(cfg.episodes);
    let mut slots: Vec<Slot<T::Env>> = (0..next_episode)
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
            let current = current.as_mut().map(|c| c.render(&slots, &needy));
            let renders = if cameras.is_empty() {
                0
            } else {
                gather_histories(&mut slots, &needy, &mut histories)
            };
            let batch = ObsBatch {
                frames: &obs,
                horizon: to,
                obs_dim,
                episodes: &episodes,
                images: ImageHistories {
                    cameras: &cameras,
                    rgb: &histories,
                    renders,
                },
                current,
            };
            let mut rngs: Vec<&mut ChaCha8Rng> = slots
                .iter_mut()
                .filter(|s| s.needs_chunk())
                .map(|s| &mut s.policy_rng)
                .collect();
            policy.predict_action_chunk(&batch, &mut rngs, &mut actions)?;
            let per_row = exec * action_dim;
            ensure!(
                actions.len() == needy.len() * per_row,
                "policy returned {} actions for {} environments × {exec} steps",
                actions.len() / action_dim,
                needy.len()
            );
            for (row, &i) in needy.iter().enumerate() {
                let s = &mut slots[i];
                s.queue.clear();
                s.queue
                    .extend_from_slice(&actions[row * per_row..(row + 1) * per_row]);
                s.next = 0;
                s.chunks += 1;
            }
        }
        slots
            .par_iter_mut()
            .try_for_each(|s| s.step(cfg, &cameras))?;
        for i in (0..slots.len()).rev() {
            if slots[i].track.stop.is_none() {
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
fn gather_histories<E: Environment>(
    slots: &mut [Slot<E>],
    rows: &[usize],
    histories: &mut [Vec<u8>],
) -> usize {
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
