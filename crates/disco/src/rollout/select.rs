//! LeRobot's `select_action` over any [`Policy`]: one action per environment per call, for a
//! caller that steps its own environments (a robot, a gymnasium loop, a policy server).
//!
//! A [`Policy`] answers for histories and returns the actions to execute; this keeps, per
//! environment, what LeRobot's policies keep inside themselves: the last `obs_horizon`
//! observations (the first one after a reset fills every slot, as the reference does) and the
//! queue of actions still to execute. When some rows' queues are empty, one batched
//! [`Policy::predict_action_chunk`] refills exactly those rows. Driven with the same
//! observations and noise streams, it gives the actions the rollout engine gives.

use anyhow::{ensure, Result};
use rand_chacha::ChaCha8Rng;

use super::policy::{ObsBatch, Policy, PolicyIo};

/// A [`Policy`] stepped one observation at a time (see the module documentation).
pub struct ActionSelector<P> {
    policy: P,
    io: PolicyIo,
    obs_dim: usize,
    action_dim: usize,
    rows: Vec<Row>,
}

/// One environment's history, action queue and noise stream.
struct Row {
    /// The last `obs_horizon` frames, oldest first; empty right after a reset.
    history: Vec<f32>,
    /// Actions still to execute, `action_dim` values each, from `next` on.
    queue: Vec<f32>,
    next: usize,
    rng: ChaCha8Rng,
    episode: u64,
}

impl Row {
    /// Episode `episode`'s row before its first observation.
    fn new(rng: ChaCha8Rng, episode: u64) -> Self {
        Self {
            history: Vec::new(),
            queue: Vec::new(),
            next: 0,
            rng,
            episode,
        }
    }
}

impl<P: Policy> ActionSelector<P> {
    /// `policy` for observations of `obs_dim` values and actions of `action_dim`. A policy
    /// that observes cameras needs the rollout engine, which renders them: refused here.
    pub fn new(policy: P, obs_dim: usize, action_dim: usize) -> Result<Self> {
        let io = policy.io();
        ensure!(
            io.cameras.is_empty() && io.current_view.is_none(),
            "select_action takes low-dim observations; a policy that observes cameras runs through the rollout engine"
        );
        ensure!(
            io.obs_horizon >= 1 && io.executed_steps >= 1,
            "policy must observe >= 1 frame and execute >= 1 action"
        );
        Ok(Self {
            policy,
            io,
            obs_dim,
            action_dim,
            rows: Vec::new(),
        })
    }

    /// Starts a new episode in every row, one row per noise stream of `rngs`: histories and
    /// queues are emptied, row `i` draws its chunks' noise from `rngs[i]`, and its episode
    /// number (what [`ObsBatch::episodes`] reports) is `first_episode + i`.
    pub fn reset(&mut self, rngs: Vec<ChaCha8Rng>, first_episode: u64) {
        self.rows = rngs
            .into_iter()
            .zip(first_episode..)
            .map(|(rng, episode)| Row::new(rng, episode))
            .collect();
    }

    /// Starts a new episode in row `row` alone (a vector environment's autoreset): its
    /// history and queue are emptied and it draws from `rng` as episode `episode`; the other
    /// rows go on as they were.
    pub fn reset_row(&mut self, row: usize, rng: ChaCha8Rng, episode: u64) -> Result<()> {
        let rows = self.rows.len();
        let r = self
            .rows
            .get_mut(row)
            .ok_or_else(|| anyhow::anyhow!("row {row} is out of range for {rows} rows"))?;
        *r = Row::new(rng, episode);
        Ok(())
    }

    /// The action each row executes now, given each row's current observation (`obs`: one
    /// frame of `obs_dim` values per row, row after row); appends `action_dim` values per row
    /// to `out`. Rows whose queue ran dry are refilled by one batched policy call.
    pub fn select_action(&mut self, obs: &[f32], out: &mut Vec<f32>) -> Result<()> {
        ensure!(
            !self.rows.is_empty() && obs.len() == self.rows.len() * self.obs_dim,
            "select_action got {} values for {} rows of {} (call reset first)",
            obs.len(),
            self.rows.len(),
            self.obs_dim
        );
        let (horizon, d) = (self.io.obs_horizon, self.obs_dim);
        for (row, frame) in self.rows.iter_mut().zip(obs.chunks_exact(d)) {
            if row.history.is_empty() {
                row.history = frame.repeat(horizon);
            } else {
                row.history.copy_within(d.., 0);
                let newest = row.history.len() - d;
                row.history[newest..].copy_from_slice(frame);
            }
        }
        let needy: Vec<usize> = (0..self.rows.len())
            .filter(|&i| self.rows[i].next >= self.rows[i].queue.len())
            .collect();
        if !needy.is_empty() {
            self.refill(&needy)?;
        }
        for row in &mut self.rows {
            out.extend_from_slice(&row.queue[row.next..row.next + self.action_dim]);
            row.next += self.action_dim;
        }
        Ok(())
    }

    /// One batched call for the rows `needy`, their queues replaced by its actions.
    fn refill(&mut self, needy: &[usize]) -> Result<()> {
        let frames: Vec<f32> = needy
            .iter()
            .flat_map(|&i| self.rows[i].history.iter().copied())
            .collect();
        let episodes: Vec<u64> = needy.iter().map(|&i| self.rows[i].episode).collect();
        let batch = ObsBatch::state(&frames, self.io.obs_horizon, self.obs_dim, &episodes);
        let mut rngs: Vec<&mut ChaCha8Rng> = self
            .rows
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| needy.contains(i))
            .map(|(_, r)| &mut r.rng)
            .collect();
        let mut actions = Vec::new();
        self.policy
            .predict_action_chunk(&batch, &mut rngs, &mut actions)?;
        let per_row = self.io.executed_steps * self.action_dim;
        ensure!(
            actions.len() == needy.len() * per_row,
            "policy returned {} values for {} rows × {} actions",
            actions.len(),
            needy.len(),
            self.io.executed_steps
        );
        for (&i, chunk) in needy.iter().zip(actions.chunks_exact(per_row)) {
            let row = &mut self.rows[i];
            row.queue.clear();
            row.queue.extend_from_slice(chunk);
            row.next = 0;
        }
        Ok(())
    }

    /// One chunk per row for the observation histories `histories` (`rows × obs_horizon ×
    /// obs_dim` values, oldest frame first, one history per row of the last reset), each from
    /// its row's noise stream; appends the executed actions of every row to `out`. The rows'
    /// own histories and queues are left as they are (LeRobot's `predict_action_chunk`).
    pub fn predict_action_chunk(&mut self, histories: &[f32], out: &mut Vec<f32>) -> Result<()> {
        let per_row = self.io.obs_horizon * self.obs_dim;
        ensure!(
            !self.rows.is_empty() && histories.len() == self.rows.len() * per_row,
            "predict_action_chunk got {} values for {} rows of {} frames × {} (call reset first)",
            histories.len(),
            self.rows.len(),
            self.io.obs_horizon,
            self.obs_dim
        );
        let episodes: Vec<u64> = self.rows.iter().map(|r| r.episode).collect();
        let batch = ObsBatch::state(histories, self.io.obs_horizon, self.obs_dim, &episodes);
        let mut rngs: Vec<&mut ChaCha8Rng> = self.rows.iter_mut().map(|r| &mut r.rng).collect();
        self.policy.predict_action_chunk(&batch, &mut rngs, out)
    }

    /// The policy being stepped.
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// The policy being stepped, to change what it steers towards between episodes.
    pub fn policy_mut(&mut self) -> &mut P {
        &mut self.policy
    }
}
