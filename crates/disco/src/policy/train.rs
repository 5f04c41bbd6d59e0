//! The policy's training loop: ε-prediction MSE with AdamW, a cosine schedule, EMA, periodic
//! checkpoints and exact resumption.
//!
//! Update `s` is a pure function of the run's seed and `s` (its windows come from
//! [`WindowOrder`], its timesteps and noise from the stream `(seed, Noise, s)`), and the
//! checkpoint holds the live weights, the EMA, the AdamW moments and both counters, so a run
//! resumed from the checkpoint of step `k` repeats exactly what the uninterrupted run did
//! after step `k` (up to the CPU kernels' own determinism).
//!
//! Each checkpoint's weights are scored on their step's batch before they are written, so a
//! checkpoint is only ever made of weights that gave a finite loss: a NaN or infinite loss
//! stops the run with [`TrainError::NonFiniteLoss`] and the checkpoints already on disk stay
//! as they are.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::Dataset;
use disco_nn::burn;
use disco_nn::{
    ConditionalUnet1D, ConditionalUnet1DConfig, EmaModel, KeyNaming, NoiseSchedule, TensorMap,
};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, Loaded, Sidecar, TrainingState, OPTIMIZER_PREFIX, UNET_PREFIX};
use super::config::{PolicyConfig, TrainConfig};
use super::data::{stream, Normalizers, Purpose, TrainingData, WindowOrder};
use super::optim::AdamW;

/// The run's metrics log, one JSON object per line ([`MetricsLine`]).
pub const METRICS_FILE: &str = "metrics.jsonl";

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

/// One line of [`METRICS_FILE`]: the mean over the updates since the previous line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// Updates completed.
    pub step: u64,
    /// Mean ε-MSE of those updates (each measured before its update).
    pub loss: f32,
    /// Learning rate of the last of them.
    pub lr: f64,
    /// Training throughput over them.
    pub samples_per_s: f64,
    /// The EMA decay the next update will use.
    pub ema_decay: f64,
}

/// Settings a resumed run may change: extending the run (the cosine schedule stretches to the
/// new length) and the peak learning rate.
#[derive(Clone, Debug, Default)]
pub struct ResumeOptions {
    pub steps: Option<u64>,
    pub lr: Option<f64>,
}

/// What a finished [`Trainer::run`] did.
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

/// A policy being trained: model, EMA and optimiser, the data, and where it is written.
pub struct Trainer {
    run_dir: PathBuf,
    dataset_root: PathBuf,
    dataset_frames: usize,
    train_episodes: Vec<usize>,
    policy: PolicyConfig,
    train: TrainConfig,
    normalizers: Normalizers,
    data: TrainingData,
    order: WindowOrder,
    schedule: NoiseSchedule,
    device: Device,
    model: ConditionalUnet1D,
    ema: EmaModel<ConditionalUnet1D>,
    optim: AdamW<ConditionalUnet1D>,
    step: u64,
    last_checkpoint: Option<PathBuf>,
    git_revision: Option<String>,
}

impl Trainer {
    /// A fresh run into `run_dir` (created if needed) on `episodes` of `dataset`, with the
    /// normalizers fitted on them. Fails if `run_dir` already has checkpoints: resume it or
    /// choose another directory. A metrics log left by a run that never checkpointed is
    /// cleared.
    pub fn new(
        dataset: &Dataset,
        episodes: Vec<usize>,
        policy: PolicyConfig,
        train: TrainConfig,
        run_dir: &Path,
    ) -> Result<Self> {
        policy.validate().map_err(anyhow::Error::msg)?;
        train.validate().map_err(anyhow::Error::msg)?;
        if let Some((step, _)) = checkpoint::list(run_dir)?.pop() {
            bail!(
                "{} already has checkpoints (up to step {step}): resume it or use another directory",
                run_dir.display()
            );
        }
        let (data, normalizers) = TrainingData::new(dataset, &episodes, &policy, None)?;
        std::fs::create_dir_all(run_dir)
            .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
        truncate_metrics(&run_dir.join(METRICS_FILE), 0)?;
        let device = Device::flex().autodiff();
        let model = init_seeded(&policy.unet, &device, train.seed);
        Ok(Self {
            order: WindowOrder::new(train.seed, data.num_windows()),
            schedule: NoiseSchedule::squaredcos_cap_v2(policy.ddim.num_train_timesteps),
            ema: train.ema.init(&model),
            optim: AdamW::new(train.optimizer.clone(), &model),
            run_dir: run_dir.to_path_buf(),
            dataset_root: dataset.root().to_path_buf(),
            dataset_frames: dataset.num_frames(),
            train_episodes: episodes,
            policy,
            train,
            normalizers,
            data,
            device,
            model,
            step: 0,
            last_checkpoint: None,
            git_revision: crate::output::git_revision(),
        })
    }

    /// Continues the run in `run_dir` from its newest checkpoint, on the same episodes of
    /// `dataset` (which must have the frame count recorded there) with the checkpoint's
    /// settings and normalizers, except what `options` changes. Metrics logged after that
    /// checkpoint are dropped from the log.
    pub fn resume(dataset: &Dataset, run_dir: &Path, options: ResumeOptions) -> Result<Self> {
        let sidecar_file = checkpoint::resolve(run_dir)?;
        let Loaded {
            sidecar,
            policy_weights,
        } = checkpoint::read_policy(&sidecar_file)?;
        let Sidecar {
            step,
            unet_prefix,
            key_naming,
            policy,
            normalizer,
            training,
            ..
        } = sidecar;
        let mut train = training.config;
        if let Some(steps) = options.steps {
            train.steps = steps;
        }
        if let Some(lr) = options.lr {
            train.lr = lr;
        }
        train.validate().map_err(anyhow::Error::msg)?;
        if dataset.num_frames() != training.dataset_frames {
            bail!(
                "{} has {} frames, but the run was trained on {} with {}",
                dataset.root().display(),
                dataset.num_frames(),
                training.dataset.display(),
                training.dataset_frames
            );
        }
        let (data, normalizers) =
            TrainingData::new(dataset, &training.train_episodes, &policy, Some(normalizer))?;
        let train_file = sidecar_file.with_file_name(&training.weights);
        let train_weights = TensorMap::read(&train_file)?;
        let context = || format!("resuming from {}", sidecar_file.display());
        let device = Device::flex().autodiff();
        let load = |map: &TensorMap, prefix: &str, naming: KeyNaming, device: &Device| {
            ConditionalUnet1D::from_tensors(&policy.unet, map, prefix, naming, device)
        };
        let model = load(&train_weights, UNET_PREFIX, KeyNaming::Original, &device)
            .with_context(context)?;
        let averaged = load(
            &policy_weights,
            &unet_prefix,
            key_naming,
            &device.clone().inner(),
        )
        .with_context(context)?;
        let optim = AdamW::from_tensors(
            train.optimizer.clone(),
            &averaged,
            &train_weights,
            OPTIMIZER_PREFIX,
            training.optimizer_steps,
        )
        .with_context(context)?;
        truncate_metrics(&run_dir.join(METRICS_FILE), step)?;
        Ok(Self {
            order: WindowOrder::new(train.seed, data.num_windows()),
            schedule: NoiseSchedule::squaredcos_cap_v2(policy.ddim.num_train_timesteps),
            ema: EmaModel::resume(train.ema.clone(), &averaged, training.ema_updates),
            optim,
            run_dir: run_dir.to_path_buf(),
            dataset_root: dataset.root().to_path_buf(),
            dataset_frames: dataset.num_frames(),
            train_episodes: training.train_episodes,
            policy,
            train,
            normalizers,
            data,
            device,
            model,
            step,
            last_checkpoint: Some(sidecar_file),
            git_revision: crate::output::git_revision(),
        })
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    pub fn train_config(&self) -> &TrainConfig {
        &self.train
    }

    pub fn policy_config(&self) -> &PolicyConfig {
        &self.policy
    }

    /// Trains up to the configured number of steps, logging metrics and writing checkpoints,
    /// with a progress bar on a terminal.
    pub fn run(&mut self) -> Result<TrainSummary> {
        let (start, total) = (self.step, self.train.steps);
        if start >= total {
            bail!("the run is already at step {start} of {total}: give more steps to extend it");
        }
        let mut metrics = OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.run_dir.join(METRICS_FILE))
            .with_context(|| format!("opening the metrics log in {}", self.run_dir.display()))?;
        let pb = crate::progress::bar(total, "steps");
        pb.set_position(start);
        let batch_size = self.train.batch_size;
        let mut batch = Batch::default();
        let (t0, mut window_start, mut window_losses) =
            (Instant::now(), Instant::now(), Vec::new());
        let mut first_loss = None;
        loop {
            let s = self.step;
            let loss = self.loss(s, &mut batch);
            let value: f32 = loss.clone().into_scalar();
            if !value.is_finite() {
                pb.abandon();
                return Err(TrainError::NonFiniteLoss {
                    step: s,
                    loss: value,
                    last_checkpoint: self.last_checkpoint.clone(),
                }
                .into());
            }
            if s == total || (s > start && s.is_multiple_of(self.train.checkpoint_every)) {
                self.checkpoint(value)?;
            }
            if s == total {
                pb.finish_and_clear();
                let checkpoint = self.last_checkpoint.clone().expect("just written");
                return Ok(TrainSummary {
                    start_step: start,
                    steps: total,
                    first_loss: first_loss.unwrap_or(value),
                    final_loss: value,
                    samples_per_s: ((total - start) as usize * batch_size) as f64
                        / t0.elapsed().as_secs_f64(),
                    checkpoint,
                });
            }
            first_loss.get_or_insert(value);
            let lr = self.train.lr_at(s);
            let grads = loss.backward();
            self.model = self.optim.step(self.model.clone(), &grads, lr);
            self.ema.step(&self.model);
            self.step = s + 1;
            window_losses.push(value);

            if self.step.is_multiple_of(self.train.log_every) || self.step == total {
                let samples = window_losses.len() * batch_size;
                let line = MetricsLine {
                    step: self.step,
                    loss: window_losses.iter().sum::<f32>() / window_losses.len() as f32,
                    lr,
                    samples_per_s: samples as f64 / window_start.elapsed().as_secs_f64(),
                    ema_decay: self.ema.decay(),
                };
                serde_json::to_writer(&mut metrics, &line)?;
                writeln!(metrics)?;
                pb.set_message(format!(
                    "loss {:.4}  lr {:.2e}  {:.0} samples/s",
                    line.loss, line.lr, line.samples_per_s
                ));
                window_losses.clear();
                window_start = Instant::now();
            }
            pb.set_position(self.step);
        }
    }

    /// The ε-MSE of the current weights on update `s`'s batch (on the autodiff tape).
    fn loss(&mut self, s: u64, batch: &mut Batch) -> Tensor<1> {
        let (b, h, a) = (
            self.train.batch_size,
            self.policy.horizon,
            self.policy.action_dim(),
        );
        self.order.batch(s, b, &mut batch.windows);
        self.data.batch(
            &batch.windows,
            &mut batch.frames,
            &mut batch.cond,
            &mut batch.actions,
        );
        let mut rng = stream(self.train.seed, Purpose::Noise, s);
        let n_train = self.schedule.num_train_timesteps();
        let timesteps: Vec<usize> = (0..b).map(|_| rng.random_range(0..n_train)).collect();
        batch.noise.clear();
        batch
            .noise
            .extend((0..b * h * a).map(|_| rng.sample::<f32, _>(StandardNormal)));

        let d = &self.device;
        let actions = Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), d);
        let noise = Tensor::<3>::from_data(TensorData::new(batch.noise.clone(), [b, h, a]), d);
        let cond_dim = batch.cond.len() / b;
        let cond = Tensor::<2>::from_data(TensorData::new(batch.cond.clone(), [b, cond_dim]), d);
        epsilon_mse(&self.model, &self.schedule, actions, noise, cond, &timesteps)
    }

    /// Writes the checkpoint of the current step (`loss`: these weights on this step's batch)
    /// and prunes old ones.
    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        let sidecar = Sidecar {
            format: checkpoint::SIDECAR_FORMAT.to_string(),
            step: self.step,
            policy_weights: String::new(),
            unet_prefix: UNET_PREFIX.to_string(),
            key_naming: KeyNaming::Original,
            policy: self.policy.clone(),
            normalizer: self.normalizers.clone(),
            training: TrainingState {
                weights: String::new(),
                config: self.train.clone(),
                loss,
                ema_updates: self.ema.optimization_step(),
                optimizer_steps: self.optim.steps(),
                dataset: self.dataset_root.clone(),
                dataset_frames: self.dataset_frames,
                train_episodes: self.train_episodes.clone(),
            },
            git_revision: self.git_revision.clone(),
            created_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        };
        let policy_weights = self.ema.model().to_tensors(UNET_PREFIX);
        let mut train_weights = self.model.to_tensors(UNET_PREFIX);
        train_weights.extend(self.optim.to_tensors(OPTIMIZER_PREFIX));
        let path = checkpoint::write(&self.run_dir, sidecar, &policy_weights, &train_weights)?;
        tracing::info!(step = self.step, path = %path.display(), "checkpoint");
        checkpoint::prune(&self.run_dir, self.train.keep_checkpoints)?;
        self.last_checkpoint = Some(path);
        Ok(())
    }
}

/// The diffusion objective: the mean squared error of `model`'s ε prediction for the clean
/// `actions` `[B, horizon, action_dim]` noised with `noise` at `timesteps` (one per row),
/// conditioned on `cond` `[B, cond_dim]`.
pub fn epsilon_mse(
    model: &ConditionalUnet1D,
    schedule: &NoiseSchedule,
    actions: Tensor<3>,
    noise: Tensor<3>,
    cond: Tensor<2>,
    timesteps: &[usize],
) -> Tensor<1> {
    let t: Vec<f32> = timesteps.iter().map(|&t| t as f32).collect();
    let t = Tensor::<1>::from_data(TensorData::new(t, [timesteps.len()]), &cond.device());
    let noisy = schedule.add_noise(actions, noise.clone(), timesteps);
    (model.forward(noisy, t, Some(cond)) - noise).square().mean()
}

/// Host buffers of one batch, reused across updates.
#[derive(Default)]
struct Batch {
    windows: Vec<usize>,
    frames: Vec<usize>,
    cond: Vec<f32>,
    actions: Vec<f32>,
    noise: Vec<f32>,
}

/// A freshly initialised U-Net whose weights depend only on `seed`.
///
/// burn draws initial weights from a process-wide generator, lazily on first use; seeding it
/// and materialising every parameter under one lock keeps concurrent initialisations (tests
/// run in threads) from interleaving their draws.
fn init_seeded(config: &ConditionalUnet1DConfig, device: &Device, seed: u64) -> ConditionalUnet1D {
    static DEVICE_RNG: Mutex<()> = Mutex::new(());
    struct Materialize;
    impl ModuleVisitor for Materialize {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    let _guard = DEVICE_RNG.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    let model = config.init(device);
    model.visit(&mut Materialize);
    model
}

/// Drops the lines of a metrics log past `step` (the part a resumed run redoes); atomic.
fn truncate_metrics(path: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(()); // no log yet
    };
    let mut kept = String::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let entry: MetricsLine = serde_json::from_str(line)
            .with_context(|| format!("{}: bad line {line:?}", path.display()))?;
        if entry.step <= step {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    crate::output::write_file_atomic(path, kept.as_bytes())
}
