//! Vectorized rollouts: many environments stepped in parallel, one batched policy call per
//! control decision for every environment whose action queue has run dry.
//!
//! Physics runs in parallel across environments (rayon); the policy is called once per decision
//! step with the observation histories of exactly the environments that need a new chunk, so a
//! neural policy sees one batch instead of N single calls. Every episode owns its RNG streams
//! (reset and policy noise), derived from (seed, episode), so a cell's results do not depend on
//! how many environments run side by side. The engine is generic over the
//! [`Environment`](crate::env::Environment); the playtable is the default one.

mod actor;
mod engine;
mod episode;
mod outcome;
mod policy;
mod record;
mod select;
mod spec;
mod timed;

pub use actor::DiffusionActor;
pub use engine::{episode_reset, episode_rngs, run_rollouts, RolloutConfig};
pub use episode::{EpisodeTrack, StopRule};
pub use outcome::{CellSummary, EpisodeOutcome, FirstEvent, RecordedEpisode, StopReason};
pub use policy::{CameraFrames, ImageHistories, ObsBatch, Policy, PolicyIo};
pub use record::{write_recorded, CHUNK_FEATURE};
pub use select::ActionSelector;
pub use spec::RolloutSpec;
pub use timed::{PolicyTiming, TimedPolicy};
