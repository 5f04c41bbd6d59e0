//! DiSCo — Distilled Steering via Consolidation.
//!
//! The method crate: where the simulator (`disco-sim`), the datasets (`disco-data`) and the
//! networks (`disco-nn`) meet. The `disco` binary is a thin command-line layer over it.
//!
//! ```text
//! disco (binary)   main.rs: the command enum, tracing subscriber (report lines to stdout),
//!                  exit codes
//!   └─ disco       cli: every command's flags (clap) made into a typed spec
//!                  stages, each a function of its spec: play_data · policy · dynamics ·
//!                  guidance · rollout · eval · teacher · noise_matching · pipeline ·
//!                  continual · report · bench
//!                  over env::Environment (the playtable is one) and rollout::Policy
//!        ├─ disco-sim    the playtable: physics, tasks, resets, skills, rendering
//!        ├─ disco-data   LeRobot v3 datasets, splits, goal examples
//!        ├─ disco-nn     burn networks, DDPM/DDIM, normalizer, EMA, AdamW
//!        └─ disco-io     atomic writes, RGB images, PNG
//! ```
//!
//! The library path on a tiny dataset: play data, a behaviour-cloned policy, a batch of seeded
//! rollouts. (DynaGuide steers the same rollouts through [`guidance::GuidedActor`]; the
//! teacher, the student and the whole pipeline are [`teacher`], [`policy::Trainer`] and
//! [`pipeline`].) Stages report what they wrote as `tracing` events with the target
//! [`progress::OUT`]; a program sees them only through a subscriber of its own.
//!
//! ```
//! use disco::env::{Environment, Playtable};
//! use disco::play_data::{write_play_dataset, PlayArgs};
//! use disco::policy::{DiffusionPolicy, PolicyConfig, TrainConfig, Trainer};
//! use disco::rollout::{run_rollouts, CellSummary, DiffusionActor, RolloutConfig};
//! use disco_data::Dataset;
//! use disco_nn::ConditionalUnet1DConfig;
//! use disco_sim::play::PlayConfig;
//! use disco_sim::{EarlyStop, Task, ACTION_DIM};
//!
//! # fn main() -> anyhow::Result<()> {
//! let tmp = tempfile::tempdir()?;
//! // Two episodes of scripted play, one held out for goal examples.
//! let play = PlayArgs {
//!     out: tmp.path().join("play"),
//!     episodes: 2,
//!     seed: 1,
//!     heldout: 0.5,
//!     goal_examples: 1,
//!     overwrite: false,
//!     config: PlayConfig { skills_per_episode: 2, ..PlayConfig::default() },
//! };
//! write_play_dataset(&play)?;
//! let data = Dataset::open(&play.out)?;
//!
//! // A small U-Net trained for two updates on the first episode (two observation frames of
//! // the 32-wide state).
//! let unet = ConditionalUnet1DConfig::new(ACTION_DIM, 2 * 32)
//!     .with_down_dims(vec![16, 32])
//!     .with_diffusion_step_embed_dim(32)
//!     .with_kernel_size(3);
//! let run = tmp.path().join("policy");
//! let train = TrainConfig::new().with_steps(2).with_batch_size(4);
//! let cpu = disco_nn::cpu_device();
//! Trainer::new(&data, vec![0], PolicyConfig::new(unet), train, &run, &cpu)?.run()?;
//!
//! // Four seeded drawer_open episodes, two environments side by side.
//! let mut actor = DiffusionActor::new(DiffusionPolicy::load(&run, &cpu)?, &Playtable::SPEC)?;
//! let mut cell = RolloutConfig::new(Task::DrawerOpen, 4, 0);
//! cell.horizon = 16;
//! cell.early_stop = EarlyStop::None;
//! cell.parallel_envs = 2;
//! let (outcomes, _) = run_rollouts(&mut actor, &cell, |_| {})?;
//! let summary = CellSummary::from_outcomes(&outcomes);
//! assert_eq!(summary.episodes, 4);
//! assert!((0.0..=1.0).contains(&summary.strict_success));
//! # Ok(())
//! # }
//! ```

#[cfg(feature = "bench")]
pub mod bench;
pub mod cli;
pub mod continual;
pub mod deploy;
pub mod digest;
pub mod dynamics;
pub mod env;
pub mod eval;
pub mod goals;
pub mod guidance;
pub mod interop;
pub mod modality;
pub mod noise_matching;
pub mod output;
pub mod pipeline;
pub mod play_data;
pub mod policy;
pub mod progress;
pub mod progress_model;
pub mod recording;
pub mod report;
pub mod rollout;
pub mod serve;
pub mod shard;
pub mod spec;
pub mod teacher;
pub mod training;
pub mod visual;
