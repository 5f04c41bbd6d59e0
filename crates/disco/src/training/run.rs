//! The loop both pipelines train with and what surrounds it: the run's state and provenance,
//! what a fresh run and a resumed one may find in the run directory, what resuming may
//! change, when the run stops early, and which episodes of a play dataset it trains on.

use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use burn::tensor::Tensor;
use disco_data::Dataset;
use disco_nn::{burn, TensorMap};

use super::checkpoint::{self, CheckpointSidecar};
use super::metrics::{MetricsEntry, MetricsLog};

/// Why training stopped early (other failures are plain I/O or data errors).
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The loss became NaN or infinite; nothing was written for this step.
    #[error(
        "training diverged: the loss is {loss} at step {step}; {}",
        match last_checkpoint {
            Some(p) => format!("the last good checkpoint is {}", p.display()),
            None => "no checkpoint was written yet".to_string(),
        }
    )]
    NonFiniteLoss {
        step: u64,
        loss: f32,
        last_checkpoint: Option<PathBuf>,
    },
}

/// Settings a resumed run may change: extending the run (whatever the pipeline spreads over
/// the run's length, a cosine schedule or a noise ramp, stretches to the new length) and the
/// (peak) learning rate.
#[derive(Clone, Debug, Default)]
pub struct ResumeOptions {
    pub steps: Option<u64>,
    pub lr: Option<f64>,
}

impl ResumeOptions {
    /// Overrides a checkpoint's run length and learning rate with those given.
    pub fn apply(&self, steps: &mut u64, lr: &mut f64) {
        if let Some(v) = self.steps {
            *steps = v;
        }
        if let Some(v) = self.lr {
            *lr = v;
        }
    }
}

/// The part of a training configuration that the shared loop follows: how long, how big a
/// batch, how often it checkpoints and logs, and how many checkpoints it keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Schedule {
    /// Optimiser updates in the whole run.
    pub steps: u64,
    /// Training items per update.
    pub batch_size: usize,
    /// A checkpoint every this many updates (and always at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (the newest).
    pub keep_checkpoints: usize,
    /// A metrics line every this many updates (and always at the end).
    pub log_every: u64,
}

/// The file that marks a run directory as a noise-matching run (`disco match-noise`'s spec),
/// named here, below both trainers, so that behaviour cloning refuses to resume such a run
/// without depending on the noise-matching module.
pub const NOISE_MATCHING_SPEC_FILE: &str = "noise_matching.json";

/// Whether `run_dir` holds a noise-matching run (so `disco distill --resume` can refuse it).
pub fn is_noise_matching_run(run_dir: &Path) -> bool {
    run_dir.join(NOISE_MATCHING_SPEC_FILE).exists()
}

/// Checks an optimiser's learning rate: finite and positive (0 would train nothing and a
/// negative one ascends the loss, both while looking like a run that succeeded).
pub(crate) fn check_lr(lr: f64) -> Result<(), String> {
    if lr.is_finite() && lr > 0.0 {
        Ok(())
    } else {
        Err(format!("lr {lr} must be positive"))
    }
}

impl Schedule {
    /// Checks the settings that would otherwise fail deep inside a run.
    pub fn validate(&self) -> Result<(), String> {
        if self.steps == 0 || self.batch_size == 0 {
            return Err("steps and batch_size must be positive".into());
        }
        if self.checkpoint_every == 0 || self.log_every == 0 {
            return Err("checkpoint_every and log_every must be positive".into());
        }
        if self.keep_checkpoints == 0 {
            return Err("keep_checkpoints must be at least 1".into());
        }
        Ok(())
    }
}

/// What a finished training run did.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// The step the run started from (0 unless resumed).
    pub start_step: u64,
    pub steps: u64,
    /// Loss of the first update of this run and of the final weights.
    pub first_loss: f32,
    pub final_loss: f32,
    pub samples_per_s: f64,
    /// The final checkpoint's sidecar.
    pub checkpoint: PathBuf,
}

/// A trainer's run besides its model: the directory it writes to, the provenance each of its
/// checkpoints records, and how far it has got.
pub(crate) struct RunState {
    pub(crate) dir: PathBuf,
    /// The dataset trained on (as given to this process) and its frame count.
    pub(crate) dataset: PathBuf,
    pub(crate) dataset_frames: usize,
    /// `git describe` of the tree that trains, when known.
    pub(crate) git_revision: Option<String>,
    /// Updates done so far.
    pub(crate) step: u64,
    /// The newest checkpoint written or resumed from (what a NaN stop points to).
    pub(crate) last_checkpoint: Option<PathBuf>,
}

impl RunState {
    /// A fresh run of `dataset` into `dir`.
    pub(crate) fn fresh(dir: &Path, dataset: &Dataset) -> Self {
        Self {
            dir: dir.to_path_buf(),
            dataset: dataset.root().to_path_buf(),
            dataset_frames: dataset.num_frames(),
            git_revision: crate::output::git_revision(),
            step: 0,
            last_checkpoint: None,
        }
    }

    /// The run in `dir` resumed on `dataset` from its checkpoint `sidecar_file` of `step`.
    pub(crate) fn resumed(dir: &Path, dataset: &Dataset, step: u64, sidecar_file: PathBuf) -> Self {
        Self {
            step,
            last_checkpoint: Some(sidecar_file),
            ..Self::fresh(dir, dataset)
        }
    }

    /// Writes `sidecar`'s checkpoint (see [`checkpoint::write`]), deletes all but the newest
    /// `keep` and makes it the last checkpoint.
    pub(crate) fn save<S: CheckpointSidecar>(
        &mut self,
        sidecar: S,
        tensors: [&TensorMap; 2],
        keep: usize,
    ) -> Result<()> {
        let path = checkpoint::write(&self.dir, sidecar, tensors)?;
        tracing::info!(step = self.step, path = %path.display(), "checkpoint");
        checkpoint::prune::<S>(&self.dir, keep)?;
        self.last_checkpoint = Some(path);
        Ok(())
    }
}

/// Now, in seconds since the Unix epoch (a sidecar's `created_unix_s`).
pub(crate) fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// A model being trained, one update at a time, as [`run`] drives it.
pub(crate) trait Trainable {
    /// One line of the run's metrics log.
    type Line: MetricsEntry;
    /// Host buffers of one update, made once per [`run`] and reused across its updates.
    type Buffers: Default;
    /// The loop's part of the (possibly resumed) run's configuration.
    fn schedule(&self) -> Schedule;
    /// Where the run is written and how far it has got.
    fn run_state(&self) -> &RunState;
    /// The loss of the current weights on update `s`'s batch, on the autodiff tape.
    fn loss(&mut self, s: u64, buffers: &mut Self::Buffers) -> Tensor<1>;
    /// Writes the checkpoint of the current step (`loss`: these weights on this step's batch)
    /// with [`RunState::save`].
    fn checkpoint(&mut self, loss: f32) -> Result<()>;
    /// Applies update `s` with the gradients of `loss` and counts it (the run state's step is
    /// `s + 1` after).
    fn update(&mut self, s: u64, loss: Tensor<1>);
    /// The metrics line of the updates up to and including update `s`: `loss` is their mean
    /// (each measured before its update), `samples_per_s` their throughput.
    fn metrics_line(&self, s: u64, loss: f32, samples_per_s: f64) -> Self::Line;
}

/// Trains `model` up to its schedule's number of steps, logging metrics and writing
/// checkpoints, with a progress bar on a terminal.
///
/// Each checkpoint's weights are scored on their step's batch before they are written, so a
/// checkpoint is only ever made of weights that gave a finite loss: a NaN or infinite loss
/// stops the run with [`TrainError::NonFiniteLoss`] and the checkpoints already on disk stay
/// as they are. The final weights are scored and checkpointed without a further update.
pub(crate) fn run<T: Trainable>(model: &mut T) -> Result<TrainSummary> {
    let schedule = model.schedule();
    let (start, total) = (model.run_state().step, schedule.steps);
    if start >= total {
        bail!("the run is already at step {start} of {total}: give more steps to extend it");
    }
    let mut metrics = MetricsLog::<T::Line>::open(&model.run_state().dir)?;
    let pb = crate::progress::Progress::new(total, "steps");
    pb.set_position(start);
    let mut buffers = T::Buffers::default();
    let (t0, mut window_start, mut window_losses) = (Instant::now(), Instant::now(), Vec::new());
    let mut first_loss = None;
    loop {
        let s = model.run_state().step;
        let loss = model.loss(s, &mut buffers);
        let value: f32 = loss.clone().into_scalar();
        if !value.is_finite() {
            return Err(TrainError::NonFiniteLoss {
                step: s,
                loss: value,
                last_checkpoint: model.run_state().last_checkpoint.clone(),
            }
            .into());
        }
        if s == total || (s > start && s.is_multiple_of(schedule.checkpoint_every)) {
            model.checkpoint(value)?;
        }
        if s == total {
            let checkpoint = model.run_state().last_checkpoint.clone();
            return Ok(TrainSummary {
                start_step: start,
                steps: total,
                first_loss: first_loss.unwrap_or(value),
                final_loss: value,
                samples_per_s: ((total - start) as usize * schedule.batch_size) as f64
                    / t0.elapsed().as_secs_f64(),
                checkpoint: checkpoint.expect("just written"),
            });
        }
        first_loss.get_or_insert(value);
        model.update(s, loss);
        window_losses.push(value);

        let done = model.run_state().step;
        if done.is_multiple_of(schedule.log_every) || done == total {
            let samples = window_losses.len() * schedule.batch_size;
            let line = model.metrics_line(
                s,
                window_losses.iter().sum::<f32>() / window_losses.len() as f32,
                samples as f64 / window_start.elapsed().as_secs_f64(),
            );
            metrics.append(&line)?;
            pb.set_message(&line.progress());
            window_losses.clear();
            window_start = Instant::now();
        }
        pb.set_position(done);
    }
}

/// Prepares `run_dir` for a fresh run: creates it if needed and clears a metrics log left by
/// a run that never checkpointed (call [`super::checkpoint::ensure_none`] first).
pub(crate) fn create_run_dir<L: MetricsEntry>(run_dir: &Path) -> Result<()> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
    MetricsLog::<L>::truncate(run_dir, 0)
}

/// Fails unless `dataset` has the frame count a checkpoint recorded for the dataset it was
/// trained on (at `recorded`): a resumed run must see the same frames.
pub(crate) fn check_same_dataset(
    dataset: &Dataset,
    recorded: &Path,
    recorded_frames: usize,
) -> Result<()> {
    if dataset.num_frames() != recorded_frames {
        bail!(
            "{} has {} frames, but the run was trained on {} with {}",
            dataset.root().display(),
            dataset.num_frames(),
            recorded.display(),
            recorded_frames
        );
    }
    Ok(())
}
