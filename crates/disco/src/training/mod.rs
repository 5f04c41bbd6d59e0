//! What the diffusion policy's and the dynamics model's training pipelines share: the run
//! directory and the loop that fills it, not the models, losses or data.
//!
//! Both train in a run directory `RUN/` holding `checkpoints/` ([`checkpoint`]) and
//! [`METRICS_FILE`], and both resume exactly: update `s` is a pure function of the run's seed
//! and `s` — its items come from an epoch order, its other draws from random streams keyed on
//! the seed, a purpose and `s` — and a checkpoint holds every counter the updates depend on.
//!
//! The pieces here are the ones whose behaviour must be the same in both: checkpoint file
//! names and atomic writes, log truncation on resume, the NaN stop, the loop's checkpoint and
//! log cadence, the key layout of the random streams. Each pipeline keeps what only looks
//! alike: its sidecar and metrics line (different fields), its configuration, its loss and
//! update (AdamW on a cosine schedule with an EMA, or Adam at a constant rate), and its
//! random-stream purposes.

pub mod checkpoint;
mod metrics;
mod rng;
mod run;
mod schedule;

pub use metrics::METRICS_FILE;
pub(crate) use metrics::{MetricsEntry, MetricsLog};
pub(crate) use rng::{stream, EpochOrder, Purpose};
pub(crate) use run::{
    check_lr, check_same_dataset, create_run_dir, run, unix_now, RunState, Trainable,
};
pub use run::{
    is_noise_matching_run, ResumeOptions, Schedule, TrainError, TrainSummary,
    NOISE_MATCHING_SPEC_FILE,
};
pub use schedule::{ScheduleFields, ScheduleOverrides};
