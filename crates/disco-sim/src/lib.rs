//! The DiSCo playtable: a CALVIN-like tabletop (scene D) simulated with rapier3d.
//!
//! No machine-learning code lives here; the `disco` crate is where policies meet the simulator.

pub mod events;
pub mod layout;
pub mod reset;
pub mod state;
pub mod task;

pub use layout::{Block, ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
pub use state::{BlockPose, Contacts, Proprio, ResetState, SceneObs, Snapshot};
