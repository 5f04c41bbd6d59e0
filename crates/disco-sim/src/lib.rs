//! The DiSCo playtable: a CALVIN-like tabletop (scene D) simulated with rapier3d.
//!
//! No machine-learning code lives here; the `disco` crate is where policies meet the simulator.
//!
//! - [`env::PlayTable`]: one environment — relative actions in, CALVIN observations out.
//! - [`scene`], [`geometry`], [`robot`]: the rapier world, table D's dimensions, the gripper.
//! - [`task`], [`events`], [`reset`]: success predicates, DynaGuide's first events and early
//!   stop, seeded initial conditions.
//! - [`skills`], [`play`]: scripted waypoint controllers and undirected play episodes.
//! - [`render`]: CPU ray-cast camera images.

pub mod env;
pub mod events;
pub mod geometry;
pub mod layout;
pub mod play;
pub mod render;
pub mod reset;
pub mod robot;
pub mod scene;
pub mod skills;
pub mod state;
pub mod task;

pub use env::{PlayTable, SimError};
pub use events::{detect, early_stop, EarlyStop, Event, FirstEvent, FirstEventTracker};
pub use layout::{scene_natural_ranges, Block, ACTION_DIM, PROPRIO_DIM, SCENE_DIM};
pub use reset::{rng_for, sample_reset};
pub use state::{BlockPose, Contacts, Proprio, ResetState, SceneObs, Snapshot};
pub use task::{Side, Task};
