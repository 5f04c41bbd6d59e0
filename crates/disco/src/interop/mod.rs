//! Policies in other projects' formats: LeRobot's `DiffusionPolicy` directories
//! ([`lerobot`]).

pub mod lerobot;

pub use lerobot::{export_lerobot, LEROBOT_MODEL_PREFIX};
