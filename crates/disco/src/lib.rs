//! DiSCo — Distilled Steering via Consolidation.
//!
//! The method crate: where the simulator (`disco-sim`), the datasets (`disco-data`) and the
//! networks (`disco-nn`) meet. The `disco` binary is a thin command-line layer over it.

pub mod bench;
pub mod continual;
pub mod digest;
pub mod dynamics;
pub mod eval;
pub mod goals;
pub mod guidance;
pub mod modality;
pub mod noise_matching;
pub mod output;
pub mod pipeline;
pub mod play_data;
pub mod policy;
pub mod progress;
pub mod report;
pub mod rollout;
pub mod teacher;
pub mod training;
pub mod visual;
