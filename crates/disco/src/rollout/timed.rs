//! A policy wrapper that times its own calls: what deployment costs per action chunk, measured
//! inside real rollouts (same batch, same machine as the outcomes it sits beside).

use std::time::Instant;

use anyhow::Result;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::policy::{ObsBatch, Policy, PolicyIo};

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
    inner: &'a mut dyn Policy,
    timing: PolicyTiming,
}

impl<'a> TimedPolicy<'a> {
    pub fn new(inner: &'a mut dyn Policy) -> Self {
        Self {
            inner,
            timing: PolicyTiming::default(),
        }
    }

    pub fn timing(&self) -> PolicyTiming {
        self.timing
    }
}

/// Times the whole call: an image policy encodes its frames inside it.
impl Policy for TimedPolicy<'_> {
    fn io(&self) -> PolicyIo {
        self.inner.io()
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let t0 = Instant::now();
        self.inner.predict_action_chunk(obs, rngs, out)?;
        self.timing.policy_s += t0.elapsed().as_secs_f64();
        self.timing.calls += 1;
        self.timing.chunks += rngs.len();
        Ok(())
    }
}
