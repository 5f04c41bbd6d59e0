//! Vectorized rollouts: many playtables stepped in parallel, one batched policy call per
//! control decision for every environment whose action queue has run dry.
//!
//! Physics runs in parallel across environments (rayon); the policy is called once per decision
//! step with the observation histories of exactly the environments that need a new chunk, so a
//! neural policy sees one batch instead of N single calls. Every episode owns its RNG streams
//! (reset and policy noise), derived from (seed, episode), so a cell's results do not depend on
//! how many environments run side by side.

mod actor;
mod engine;
mod outcome;
mod record;
mod timed;

pub(crate) use actor::push_executed;
pub use actor::DiffusionActor;
pub use engine::{
    episode_reset, run_rollouts, CameraFrames, ChunkPolicy, ImageHistories, ObsFrame,
    RolloutConfig, OBS_DIM,
};
pub use outcome::{CellSummary, EpisodeOutcome, RecordedEpisode, StopReason};
pub use record::{write_recorded, CHUNK_FEATURE};
pub use timed::{PolicyTiming, TimedPolicy};
