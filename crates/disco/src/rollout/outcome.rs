//! What one rollout episode produced, and the per-cell summary the research reports.

use std::collections::BTreeMap;

use disco_sim::{Event, FirstEvent, Proprio, SceneObs, ACTION_DIM};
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

/// A recorded episode: observations before each action, the action, and which policy chunk
/// (counted within the episode) it came from.
#[derive(Clone, Debug, Default)]
pub struct RecordedEpisode {
    pub episode: u64,
    pub proprio: Vec<Proprio>,
    pub scene: Vec<SceneObs>,
    pub action: Vec<[f32; ACTION_DIM]>,
    pub chunk: Vec<u32>,
    /// Step index (into the vectors above) after which each event was first detected.
    pub events: Vec<(usize, Event)>,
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
                .map_or("none".to_string(), |f| f.event.name().to_string());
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
