//! What one rollout episode produced, and the per-cell summary the research reports.

use std::borrow::Cow;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The horizon was reached.
    Horizon,
    /// DynaGuide's first-motion early stop fired.
    EarlyStop,
    /// Full-episode mode stops at strict success (nothing more can be learned from the rest).
    Success,
}

impl StopReason {
    /// The reason as cells spell it (`horizon`, `early_stop`, `success`).
    pub fn name(&self) -> &'static str {
        match self {
            StopReason::Horizon => "horizon",
            StopReason::EarlyStop => "early_stop",
            StopReason::Success => "success",
        }
    }
}

/// The first event of an episode ([`crate::env::Environment::event`]) and the step it
/// appeared at.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FirstEvent {
    /// The event's name (`drawer_open`, `red_block`, …).
    pub event: Cow<'static, str>,
    /// 1-based: the event was first seen after this many steps.
    pub step: usize,
}

/// The outcome of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub episode: u64,
    /// CALVIN strict success: the task predicate held at some step (before any early stop).
    pub success: bool,
    /// Control steps until the predicate first held.
    pub steps_to_success: Option<usize>,
    /// DynaGuide's first event (which object moved first) and its step.
    pub first_event: Option<FirstEvent>,
    /// The first event is the task's own ("target first").
    pub target_first: bool,
    pub steps: usize,
    pub stop: StopReason,
}

/// A recorded episode: the observation frame before each action, the action, and which policy
/// chunk (counted within the episode) it came from.
#[derive(Clone, Debug, Default)]
pub struct RecordedEpisode {
    pub episode: u64,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// One frame per step, `obs_dim` values each.
    pub obs: Vec<f32>,
    /// One action per step, `action_dim` values each.
    pub action: Vec<f32>,
    pub chunk: Vec<u32>,
    /// Step index (into the steps above) after which each event was first detected.
    pub events: Vec<(usize, &'static str)>,
}

impl RecordedEpisode {
    /// An empty record of `episode` in an environment of these widths.
    pub fn new(episode: u64, obs_dim: usize, action_dim: usize) -> Self {
        Self {
            episode,
            obs_dim,
            action_dim,
            ..Self::default()
        }
    }

    /// Steps recorded.
    pub fn len(&self) -> usize {
        self.chunk.len()
    }

    pub fn is_empty(&self) -> bool {
        self.chunk.is_empty()
    }

    /// The observation frame before step `t`.
    pub fn frame(&self, t: usize) -> &[f32] {
        &self.obs[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    /// The action of step `t`.
    pub fn action(&self, t: usize) -> &[f32] {
        &self.action[t * self.action_dim..(t + 1) * self.action_dim]
    }

    /// The first `steps` steps.
    pub fn truncated(&self, steps: usize) -> Self {
        Self {
            episode: self.episode,
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            obs: self.obs[..steps * self.obs_dim].to_vec(),
            action: self.action[..steps * self.action_dim].to_vec(),
            chunk: self.chunk[..steps].to_vec(),
            events: self
                .events
                .iter()
                .filter(|(t, _)| *t < steps)
                .copied()
                .collect(),
        }
    }
}

/// Success rates and the first-event distribution of one evaluation cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellSummary {
    pub episodes: usize,
    pub strict_success: f64,
    pub target_first_motion: f64,
    /// Fraction of episodes whose first event was each label ("none" when nothing moved).
    pub first_events: BTreeMap<String, f64>,
    /// Mean steps to success over successful episodes.
    pub mean_steps_to_success: Option<f64>,
}

impl CellSummary {
    pub fn from_outcomes(outcomes: &[EpisodeOutcome]) -> CellSummary {
        let n = outcomes.len().max(1) as f64;
        let mut first_events = BTreeMap::new();
        for o in outcomes {
            let key = o
                .first_event
                .as_ref()
                .map_or("none".to_string(), |f| f.event.to_string());
            *first_events.entry(key).or_insert(0.0) += 1.0 / n;
        }
        let steps: Vec<f64> = outcomes
            .iter()
            .filter_map(|o| o.steps_to_success)
            .map(|s| s as f64)
            .collect();
        CellSummary {
            episodes: outcomes.len(),
            strict_success: outcomes.iter().filter(|o| o.success).count() as f64 / n,
            target_first_motion: outcomes.iter().filter(|o| o.target_first).count() as f64 / n,
            first_events,
            mean_steps_to_success: (!steps.is_empty())
                .then(|| steps.iter().sum::<f64>() / steps.len() as f64),
        }
    }
}
