//! The rollout loop.

use anyhow::Result;
use disco_sim::events::FirstEventTracker;
use disco_sim::{
    rng_for, sample_reset, EarlyStop, PlayTable, Snapshot, Task, ACTION_DIM, PROPRIO_DIM, SCENE_DIM,
};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::outcome::{EpisodeOutcome, RecordedEpisode, StopReason};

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
}

fn frame(s: &Snapshot) -> ObsFrame {
    let mut f = [0.0; OBS_DIM];
    f[..PROPRIO_DIM].copy_from_slice(&s.proprio.0);
    f[PROPRIO_DIM..].copy_from_slice(&s.scene.0);
    f
}

impl Slot {
    fn new(cfg: &RolloutConfig, episode: u64, obs_horizon: usize) -> Slot {
        let (mut reset_rng, policy_rng) = episode_rngs(cfg.seed, episode);
        let env = PlayTable::new(&sample_reset(Some(cfg.task), &mut reset_rng));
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
        }
    }

    fn needs_chunk(&self) -> bool {
        self.stop.is_none() && self.next >= self.queue.len()
    }

    /// One control step: act, observe, update metrics and the stop condition.
    fn step(&mut self, cfg: &RolloutConfig) -> Result<()> {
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
/// each finished episode with its outcome.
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
    let width = cfg.parallel_envs.max(1) as u64;
    let mut next_episode = width.min(cfg.episodes);
    let mut slots: Vec<Slot> = (0..next_episode)
        .into_par_iter()
        .map(|e| Slot::new(cfg, e, to))
        .collect();
    while !slots.is_empty() {
        obs.clear();
        actions.clear();
        let mut rngs: Vec<&mut ChaCha8Rng> = Vec::new();
        let mut needy: Vec<usize> = Vec::new();
        let mut episodes: Vec<u64> = Vec::new();
        for (i, s) in slots.iter_mut().enumerate() {
            if s.needs_chunk() {
                obs.extend_from_slice(&s.history);
                rngs.push(&mut s.policy_rng);
                needy.push(i);
                episodes.push(s.episode);
            }
        }
        if !needy.is_empty() {
            policy.rows_are_episodes(&episodes);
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
        slots.par_iter_mut().try_for_each(|s| s.step(cfg))?;
        for i in (0..slots.len()).rev() {
            if slots[i].stop.is_none() {
                continue;
            }
            let done = if next_episode < cfg.episodes {
                next_episode += 1;
                std::mem::replace(&mut slots[i], Slot::new(cfg, next_episode - 1, to))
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
