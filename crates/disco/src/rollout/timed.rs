//! A policy wrapper that times its own calls: what deployment costs per action chunk, measured
//! inside real rollouts (same batch, same machine as the outcomes it sits beside).

use std::time::Instant;

use anyhow::Result;
use disco_sim::ACTION_DIM;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::engine::{CameraFrames, ChunkPolicy, ImageHistories, ObsFrame};
use crate::recording::PlayCamera;

/// Time spent in the policy over a batch of rollouts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PolicyTiming {
    /// Batched policy calls (one per decision step with at least one environment asking).
    pub calls: usize,
    /// Action chunks sampled (the calls' batch rows summed).
    pub chunks: usize,
    /// Wall time inside the policy.
    pub policy_s: f64,
}

impl PolicyTiming {
    /// Mean environments per call.
    pub fn mean_batch(&self) -> f64 {
        self.chunks as f64 / self.calls.max(1) as f64
    }

    /// Milliseconds per batched call.
    pub fn ms_per_call(&self) -> f64 {
        1e3 * self.policy_s / self.calls.max(1) as f64
    }

    /// Milliseconds of policy time per action chunk (a call's time shared over its rows).
    pub fn ms_per_chunk(&self) -> f64 {
        1e3 * self.policy_s / self.chunks.max(1) as f64
    }
}

impl std::iter::Sum for PolicyTiming {
    /// The timing of several rollout batches together (a report's cells of one policy).
    fn sum<I: Iterator<Item = Self>>(iter: I) -> Self {
        iter.fold(Self::default(), |a, t| PolicyTiming {
            calls: a.calls + t.calls,
            chunks: a.chunks + t.chunks,
            policy_s: a.policy_s + t.policy_s,
        })
    }
}

/// `inner`, timed.
pub struct TimedPolicy<'a> {
    inner: &'a mut dyn ChunkPolicy,
    timing: PolicyTiming,
}

impl<'a> TimedPolicy<'a> {
    pub fn new(inner: &'a mut dyn ChunkPolicy) -> Self {
        Self {
            inner,
            timing: PolicyTiming::default(),
        }
    }

    pub fn timing(&self) -> PolicyTiming {
        self.timing
    }
}

impl ChunkPolicy for TimedPolicy<'_> {
    fn obs_horizon(&self) -> usize {
        self.inner.obs_horizon()
    }

    fn executed_steps(&self) -> usize {
        self.inner.executed_steps()
    }

    fn act(
        &mut self,
        obs: &[ObsFrame],
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> Result<()> {
        let t0 = Instant::now();
        self.inner.act(obs, rngs, out)?;
        self.timing.policy_s += t0.elapsed().as_secs_f64();
        self.timing.calls += 1;
        self.timing.chunks += rngs.len();
        Ok(())
    }

    fn rows_are_episodes(&mut self, episodes: &[u64]) {
        self.inner.rows_are_episodes(episodes);
    }

    fn static_camera(&self) -> Option<usize> {
        self.inner.static_camera()
    }

    /// Timed as part of the call: an image policy encodes its frames here.
    fn observe_static(&mut self, frames: CameraFrames<'_>) -> Result<()> {
        let t0 = Instant::now();
        self.inner.observe_static(frames)?;
        self.timing.policy_s += t0.elapsed().as_secs_f64();
        Ok(())
    }

    fn observed_cameras(&self) -> &[PlayCamera] {
        self.inner.observed_cameras()
    }

    /// Timed as part of the call, as [`observe_static`](Self::observe_static).
    fn observe_images(&mut self, images: ImageHistories<'_>) -> Result<()> {
        let t0 = Instant::now();
        self.inner.observe_images(images)?;
        self.timing.policy_s += t0.elapsed().as_secs_f64();
        Ok(())
    }
}
