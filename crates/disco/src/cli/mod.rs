//! The command line's flags, each command's made into the library's typed spec
//! (args → spec → call → print): the only place `clap` appears in the library. The stages
//! take the specs, so code (tests, the Python package, a policy server) calls them with no
//! command line at all.

#[cfg(feature = "bench")]
pub mod bench;
pub mod collect;
pub mod continual;
pub mod dynamics;
pub mod eval;
pub mod export;
pub mod forgetting;
pub mod guidance_auc;
pub mod guidance_choice;
pub mod guide;
pub mod match_noise;
pub mod multitask;
pub mod pipeline;
pub mod progress;
pub mod report;
pub mod serve;
pub mod train;
mod values;

pub use collect::CollectArgs;
pub use continual::ContinualArgs;
pub use dynamics::{ModalityArgs, TrainDynamicsArgs};
pub use eval::EvalArgs;
pub use export::{ExportCommand, ExportLerobotArgs};
pub use forgetting::ForgettingArgs;
pub use guidance_auc::GuidanceAucArgs;
pub use guidance_choice::GuidanceChoiceArgs;
pub use guide::{GuideArgs, GuideEncoderArgs};
pub use match_noise::MatchNoiseArgs;
pub use multitask::MultitaskArgs;
pub use pipeline::PipelineArgs;
pub use progress::TrainProgressArgs;
pub use report::ReportArgs;
pub use serve::ServeArgs;
pub use train::{
    AdapterArgs, ConditionArgs, DistillArgs, ObservationArgs, ScheduleArgs, TrainPolicyArgs,
};

/// The rollout flags every rolling-out command takes, as a [`crate::rollout::RolloutSpec`], a
/// bad value named by its flag.
fn rollout_spec(
    episodes: u64,
    horizon: usize,
    parallel_envs: usize,
    executed_steps: Option<usize>,
) -> anyhow::Result<crate::rollout::RolloutSpec> {
    crate::rollout::RolloutSpec::new(episodes, horizon, parallel_envs)
        .and_then(|r| r.with_executed_steps(executed_steps))
        .map_err(|e| e.as_flag())
}
