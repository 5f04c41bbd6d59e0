//! The `disco` crate's integration tests as one test binary, each file a module: every
//! separate binary links burn, rapier and arrow again, which on CI's clean 2-core build
//! costs more than the tests it holds.

mod common;
mod gradcheck;
mod tiny;

mod cli;
mod dynamics_training;
mod faults;
mod guidance;
mod image_policy;
mod interop;
mod pipeline;
mod point_mass;
mod policy_training;
mod report;
mod rollout;
mod rollout_policy;
mod serve;
mod sharding;
mod visual;
mod visual_pipeline;
