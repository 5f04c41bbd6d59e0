//! When an episode stops, and what it showed on the way: the rules every rollout shares, so
//! the rollout engine and an environment stepped from outside it (the Python package's
//! gymnasium playtable) judge a step the same way.

use disco_sim::EarlyStop;

use super::outcome::{EpisodeOutcome, FirstEvent, StopReason};
use crate::env::{EnvTask, Environment};

/// When an episode stops: at strict success (after `steps_after_success` more steps), at the
/// early-stop rule when it has not succeeded, or at the horizon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StopRule {
    /// Control steps per episode.
    pub horizon: usize,
    pub early_stop: EarlyStop,
    /// Steps kept after strict success before stopping (0: stop at success).
    pub steps_after_success: usize,
}

/// One episode's steps, first event, success and stop so far.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct EpisodeTrack {
    pub steps: usize,
    pub first_event: Option<FirstEvent>,
    /// The step strict success was first seen at (1-based).
    pub success_step: Option<usize>,
    /// Why the episode stopped; None while it runs.
    pub stop: Option<StopReason>,
}

impl EpisodeTrack {
    /// Counts the step `env` has just taken under `rule`: its first event, success and stop.
    /// Returns the event when it is the episode's first.
    pub fn record_step<E: Environment>(
        &mut self,
        env: &E,
        rule: &StopRule,
    ) -> Option<&'static str> {
        self.steps += 1;
        let mut first = None;
        if self.first_event.is_none() {
            if let Some(event) = env.event() {
                self.first_event = Some(FirstEvent {
                    event: event.into(),
                    step: self.steps,
                });
                first = Some(event);
            }
        }
        if self.success_step.is_none() && env.success() {
            self.success_step = Some(self.steps);
        }
        let stopped_early = || match rule.early_stop {
            EarlyStop::FirstMotion => env.interacted(),
            EarlyStop::None => false,
        };
        self.stop = if self
            .success_step
            .is_some_and(|s| self.steps >= s + rule.steps_after_success)
        {
            Some(StopReason::Success)
        } else if self.success_step.is_none() && stopped_early() {
            Some(StopReason::EarlyStop)
        } else if self.steps >= rule.horizon {
            Some(StopReason::Horizon)
        } else {
            None
        };
        first
    }

    /// The outcome of episode `episode` of `task` as it stands.
    pub fn outcome<T: EnvTask>(&self, episode: u64, task: T) -> EpisodeOutcome {
        let first = self.first_event.clone();
        EpisodeOutcome {
            episode,
            success: self.success_step.is_some(),
            steps_to_success: self.success_step,
            target_first: first.as_ref().is_some_and(|f| f.event == task.event()),
            first_event: first,
            steps: self.steps,
            stop: self.stop.unwrap_or(StopReason::Horizon),
        }
    }
}
