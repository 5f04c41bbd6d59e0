//! The DiSCo playtable: a CALVIN-like tabletop (scene D) simulated with rapier3d.
//!
//! No machine-learning code lives here; the `disco` crate is where policies meet the simulator.

pub mod env;
pub mod events;
pub mod layout;
pub mod render;
pub mod reset;
pub mod state;
pub mod task;

pub use events::{detect, early_stop, EarlyStop, Event, FirstEvent, FirstEventTracker};
pub use layout::{Block, ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
pub use reset::{rng_for, sample_reset};
pub use state::{BlockPose, Contacts, Proprio, ResetState, SceneObs, Snapshot};
pub use task::{Side, Task};
pub mod geometry;
pub mod robot;
pub mod play;
pub mod scene;
pub mod skills;
