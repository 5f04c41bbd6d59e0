//! Policies in other projects' formats: LeRobot's `DiffusionPolicy` directories, read and
//! written ([`lerobot`]).

pub mod lerobot;

pub use lerobot::{export_lerobot, is_lerobot_dir, LEROBOT_CONFIG, LEROBOT_MODEL_PREFIX};
