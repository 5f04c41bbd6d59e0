//! The policy's training: ε-prediction MSE with AdamW, a cosine schedule, EMA, periodic
//! checkpoints and exact resumption.
//!
//! Update `s` is a pure function of the run's seed and `s` (its windows come from the epoch
//! order, its timesteps and noise from the stream `(seed, Noise, s)`), and the checkpoint
//! holds the live weights, the EMA, the AdamW moments and both counters, so a run resumed
//! from the checkpoint of step `k` repeats exactly what the uninterrupted run did after step
//! `k` (up to the CPU kernels' own determinism).
//!
//! The loop itself, the metrics log, the checkpoint files and the stop on a NaN or infinite
//! loss ([`TrainError::NonFiniteLoss`](crate::training::TrainError::NonFiniteLoss)) are every
//! pipeline's: [`crate::training`].

use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use anyhow::{bail, Context, Result};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::Dataset;
use disco_nn::burn;
use disco_nn::lora::{adapters, merge_adapters, set_adapters, with_adapters, Adapters};
use disco_nn::{
    keyed_tensors, ConditionalUnet1D, EmaModel, HostTensor, KeyNaming, KeyedModule, NoiseSchedule,
    TensorMap, WeightsError,
};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::checkpoint::{
    self, Loaded, Sidecar, TrainingState, ENCODER_OPTIMIZER_PREFIX, OPTIMIZER_PREFIX, UNET_PREFIX,
};
use super::config::{PolicyConfig, TaskCondition, TrainConfig};
use super::data::{Normalizers, Purpose, TrainingData};
use super::obs_encoder::{image_tensor, ObsEncoder, OBS_ENCODER_PREFIX};
use crate::training::{
    self, check_same_dataset, create_run_dir, stream, unix_now, EpochOrder, MetricsEntry,
    MetricsLog, ResumeOptions, RunState, Schedule, TrainSummary, Trainable,
};
use disco_nn::AdamW;

/// One line of [`METRICS_FILE`](crate::training::METRICS_FILE): the mean over the updates
/// since the previous line.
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

impl MetricsEntry for MetricsLine {
    fn step(&self) -> u64 {
        self.step
    }

    fn progress(&self) -> String {
        format!(
            "loss {:.4}  lr {:.2e}  {:.0} samples/s",
            self.loss, self.lr, self.samples_per_s
        )
    }
}

/// A policy being trained: model, EMA and optimiser, the data, and where it is written.
pub struct Trainer {
    run: RunState,
    train_episodes: Vec<usize>,
    /// The checkpoint the weights started from, if not random.
    init: Option<PathBuf>,
    policy: PolicyConfig,
    train: TrainConfig,
    normalizers: Normalizers,
    data: TrainingData,
    order: EpochOrder<Purpose>,
    schedule: NoiseSchedule,
    learner: Learner,
}

/// The weights being trained and what updates them: the live U-Net on the autodiff device,
/// and AdamW and the EMA of what trains ([`Optimised`]). Behaviour cloning ([`Trainer`]) and
/// on-policy noise matching ([`crate::noise_matching`]) differ in their loss only; both
/// checkpoint this the same way, so either run's checkpoints load as a policy and resume.
pub(crate) struct Learner {
    pub(crate) model: ConditionalUnet1D,
    optimised: Optimised,
    /// An image policy's camera encoders, trained with the U-Net.
    encoder: Option<EncoderTraining>,
    pub(crate) device: Device,
}

/// An image policy's observation encoders in training: live weights, EMA and AdamW with the
/// U-Net's settings and update counts, so that together they are one EMA and one optimiser
/// over the whole policy (the reference's `ema_model` and optimiser hold the obs encoder too).
struct EncoderTraining {
    model: ObsEncoder,
    ema: EmaModel<ObsEncoder>,
    optim: AdamW<ObsEncoder>,
}

impl EncoderTraining {
    fn fresh(model: ObsEncoder, train: &TrainConfig) -> Self {
        Self {
            ema: train.ema.init(&model),
            optim: AdamW::new(train.optimizer.clone(), &model),
            model,
        }
    }
}

/// What AdamW and the EMA hold: the whole network (parts `TrainConfig::trainable` leaves out
/// just get no gradient), or, when adapters train on a frozen trunk, the adapters alone — the
/// trunk's average would be the trunk and its moments zero, so holding them would only cost
/// memory, time and checkpoint size.
// One per training run, so the variants' size difference (three U-Nets against three
// adapter sets) costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
enum Optimised {
    Network {
        ema: EmaModel<ConditionalUnet1D>,
        optim: AdamW<ConditionalUnet1D>,
    },
    Adapters {
        ema: EmaModel<Adapters>,
        optim: AdamW<Adapters>,
    },
}

/// The update counts a checkpoint records, where a resumed optimiser and EMA go on from.
#[derive(Clone, Copy)]
struct UpdateCounts {
    optimizer: u64,
    ema: u64,
}

/// AdamW and the EMA over the parameters of `averaged` (the checkpoint's averages), resumed:
/// the moments saved under `prefix` in the checkpoint's training state, the counts it records.
fn resume_optimised<M: Module + KeyedModule>(
    train: &TrainConfig,
    averaged: &M,
    train_weights: &TensorMap,
    prefix: &str,
    counts: UpdateCounts,
) -> Result<(AdamW<M>, EmaModel<M>), WeightsError> {
    let optim = AdamW::from_tensors(
        train.optimizer.clone(),
        averaged,
        train_weights,
        prefix,
        counts.optimizer,
    )?;
    Ok((
        optim,
        EmaModel::resume(train.ema.clone(), averaged, counts.ema),
    ))
}

impl Learner {
    /// `model` (on the autodiff device) with a fresh EMA and optimiser: with fresh adapters
    /// of `train.adapters` on its frozen weights (drawn from `train.seed`), or with the parts
    /// `train.trainable` leaves out frozen; an image policy's `encoder` trains beside it.
    pub(crate) fn fresh(
        model: ConditionalUnet1D,
        encoder: Option<ObsEncoder>,
        train: &TrainConfig,
    ) -> Self {
        let device = model.devices()[0].clone();
        let (model, optimised) = match &train.adapters {
            Some(config) => {
                let model = with_adapters(model, config, train.seed);
                let trained = adapters(&model);
                let optimised = Optimised::Adapters {
                    ema: train.ema.init(&trained),
                    optim: AdamW::new(train.optimizer.clone(), &trained),
                };
                (model, optimised)
            }
            None => {
                let model = freeze_except(model, train.trainable.as_deref());
                let optimised = Optimised::Network {
                    ema: train.ema.init(&model),
                    optim: AdamW::new(train.optimizer.clone(), &model),
                };
                (model, optimised)
            }
        };
        Self {
            model,
            optimised,
            encoder: encoder.map(|e| EncoderTraining::fresh(e, train)),
            device,
        }
    }

    /// The EMA weights of the policy checkpoint `init` as live weights on the autodiff device,
    /// with its sidecar, whose policy becomes the new run's: where a student fine-tuned from
    /// the base policy starts. With a `condition` the policy becomes conditioned on it and the
    /// network takes the wider conditioning with zero weights on the new inputs, so it starts
    /// as `init` computes. An adapted `init` starts with its adapters folded in (the function
    /// it computes, as a plain network); with `train.adapters` the run's own adapters go on
    /// top.
    pub(crate) fn init_from(
        init: &Path,
        train: &TrainConfig,
        condition: Option<TaskCondition>,
        device: &Device,
    ) -> Result<(Self, Sidecar)> {
        let Loaded {
            mut sidecar,
            mut policy_weights,
        } = checkpoint::read_policy(init)?;
        if let Some(c) = condition {
            if sidecar.policy.task_condition.is_some() {
                bail!("{} is task-conditioned already", init.display());
            }
            widen_conditioning(&mut policy_weights, c.width());
            sidecar.policy = sidecar.policy.conditioned_on(c);
        }
        let device = device.clone().autodiff();
        let context = || format!("starting from {}", init.display());
        let model = checkpoint::network(
            &sidecar.policy,
            &policy_weights,
            &sidecar.unet_prefix,
            sidecar.key_naming,
            &device,
        )
        .with_context(context)?;
        let encoder = checkpoint::obs_encoder(&sidecar.policy, &policy_weights, &device)
            .with_context(context)?;
        let model = match sidecar.policy.adapters.take() {
            Some(_) => thaw(merge_adapters(model)),
            None => model,
        };
        sidecar.policy.adapters = train.adapters.clone();
        Ok((Self::fresh(model, encoder, train), sidecar))
    }

    /// The live weights, EMA and optimiser moments of the checkpoint at `sidecar_file`, whose
    /// sidecar and EMA weights are given; `train` is the resumed run's configuration.
    pub(crate) fn resume(
        sidecar_file: &Path,
        sidecar: &Sidecar,
        policy_weights: &TensorMap,
        train: &TrainConfig,
        device: &Device,
    ) -> Result<Self> {
        let train_file = sidecar_file.with_file_name(&sidecar.training.weights);
        let train_weights = TensorMap::read(&train_file)?;
        let context = || format!("resuming from {}", sidecar_file.display());
        if train.adapters != sidecar.policy.adapters {
            bail!(
                "{}: the run trains adapters {:?}, its policy has {:?}",
                sidecar_file.display(),
                train.adapters,
                sidecar.policy.adapters
            );
        }
        let device = device.clone().autodiff();
        let policy = &sidecar.policy;
        let model = checkpoint::network(
            policy,
            &train_weights,
            UNET_PREFIX,
            KeyNaming::Original,
            &device,
        )
        .with_context(context)?;
        // Frozen as the run started (an adapted network's trunk comes back frozen already).
        let model = freeze_except(model, train.trainable.as_deref());
        let averaged = checkpoint::network(
            policy,
            policy_weights,
            &sidecar.unet_prefix,
            sidecar.key_naming,
            &device.clone().inner(),
        )
        .with_context(context)?;
        let counts = UpdateCounts {
            optimizer: sidecar.training.optimizer_steps,
            ema: sidecar.training.ema_updates,
        };
        let encoder =
            match checkpoint::obs_encoder(policy, &train_weights, &device).with_context(context)? {
                None => None,
                Some(model) => {
                    let averaged =
                        checkpoint::obs_encoder(policy, policy_weights, &device.clone().inner())
                            .with_context(context)?
                            .expect("the same policy has the same encoders");
                    let (optim, ema) = resume_optimised(
                        train,
                        &averaged,
                        &train_weights,
                        ENCODER_OPTIMIZER_PREFIX,
                        counts,
                    )
                    .with_context(context)?;
                    Some(EncoderTraining { model, optim, ema })
                }
            };
        let optimised = match &train.adapters {
            Some(_) => {
                let (optim, ema) = resume_optimised(
                    train,
                    &adapters(&averaged),
                    &train_weights,
                    OPTIMIZER_PREFIX,
                    counts,
                )
                .with_context(context)?;
                Optimised::Adapters { optim, ema }
            }
            None => {
                let (optim, ema) =
                    resume_optimised(train, &averaged, &train_weights, OPTIMIZER_PREFIX, counts)
                        .with_context(context)?;
                Optimised::Network { optim, ema }
            }
        };
        Ok(Self {
            optimised,
            encoder,
            device,
            model,
        })
    }

    /// AdamW at rate `lr` with the gradients of `loss`, then the EMA.
    pub(crate) fn update(&mut self, loss: Tensor<1>, lr: f64) {
        let grads = loss.backward();
        if let Some(e) = &mut self.encoder {
            e.model = e.optim.step(e.model.clone(), &grads, lr);
            e.ema.step(&e.model);
        }
        match &mut self.optimised {
            Optimised::Network { ema, optim } => {
                self.model = optim.step(self.model.clone(), &grads, lr);
                ema.step(&self.model);
            }
            Optimised::Adapters { ema, optim } => {
                let trained = optim.step(adapters(&self.model), &grads, lr);
                ema.step(&trained);
                self.model = set_adapters(self.model.clone(), trained);
            }
        }
    }

    /// The averaged network, the one a policy samples with (for adapters: the frozen trunk
    /// with the averaged adapters).
    pub(crate) fn ema_model(&self) -> ConditionalUnet1D {
        match &self.optimised {
            Optimised::Network { ema, .. } => ema.model().clone(),
            Optimised::Adapters { ema, .. } => {
                set_adapters(self.model.valid(), ema.model().clone())
            }
        }
    }

    /// The live observation encoders of an image policy (what its loss differentiates).
    pub(crate) fn encoder(&self) -> Option<&ObsEncoder> {
        self.encoder.as_ref().map(|e| &e.model)
    }

    /// The EMA decay the next update will use.
    pub(crate) fn ema_decay(&self) -> f64 {
        match &self.optimised {
            Optimised::Network { ema, .. } => ema.decay(),
            Optimised::Adapters { ema, .. } => ema.decay(),
        }
    }

    /// Writes the checkpoint of `run`'s current step: the EMA U-Net, the live one with the
    /// AdamW moments, and the sidecar (`loss`: these weights on this step's batch; the
    /// dataset and `train_episodes` as provenance, `init` where the weights started), keeping
    /// the newest `train.keep_checkpoints`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn save(
        &self,
        run: &mut RunState,
        policy: &PolicyConfig,
        normalizers: &Normalizers,
        train: &TrainConfig,
        loss: f32,
        train_episodes: &[usize],
        init: Option<&Path>,
    ) -> Result<()> {
        let (ema_updates, optimizer_steps, moments) = match &self.optimised {
            Optimised::Network { ema, optim } => (
                ema.optimization_step(),
                optim.steps(),
                optim.to_tensors(OPTIMIZER_PREFIX),
            ),
            Optimised::Adapters { ema, optim } => (
                ema.optimization_step(),
                optim.steps(),
                optim.to_tensors(OPTIMIZER_PREFIX),
            ),
        };
        let sidecar = Sidecar {
            format: checkpoint::SIDECAR_FORMAT.to_string(),
            step: run.step,
            policy_weights: String::new(),
            unet_prefix: UNET_PREFIX.to_string(),
            key_naming: KeyNaming::Original,
            policy: policy.clone(),
            normalizer: normalizers.clone(),
            training: TrainingState {
                weights: String::new(),
                config: train.clone(),
                loss,
                ema_updates,
                optimizer_steps,
                dataset: run.dataset.clone(),
                dataset_frames: run.dataset_frames,
                train_episodes: train_episodes.to_vec(),
                init: init.map(Path::to_path_buf),
            },
            git_revision: run.git_revision.clone(),
            created_unix_s: unix_now(),
        };
        let mut policy_weights = self.ema_model().to_tensors(UNET_PREFIX);
        let mut train_weights = self.model.to_tensors(UNET_PREFIX);
        train_weights.extend(moments);
        if let Some(e) = &self.encoder {
            policy_weights.extend(keyed_tensors(e.ema.model(), OBS_ENCODER_PREFIX));
            train_weights.extend(keyed_tensors(&e.model, OBS_ENCODER_PREFIX));
            train_weights.extend(e.optim.to_tensors(ENCODER_OPTIMIZER_PREFIX));
        }
        run.save(
            sidecar,
            [&policy_weights, &train_weights],
            train.keep_checkpoints,
        )
    }
}

/// Zeroes the last `task` values (the task condition) of each of the `rows` equal rows of
/// `cond` with probability `p`, one draw from `rng` per row.
fn drop_conditions(cond: &mut [f32], rows: usize, task: usize, p: f32, rng: &mut impl Rng) {
    let width = cond.len() / rows;
    for sample in cond.chunks_exact_mut(width) {
        if rng.random::<f32>() < p {
            sample[width - task..].fill(0.0);
        }
    }
}

impl Trainer {
    /// A fresh run into `run_dir` (created if needed) on `episodes` of `dataset`, with the
    /// normalizers fitted on them. Fails if `run_dir` already has checkpoints: resume it or
    /// choose another directory. A metrics log left by a run that never checkpointed is
    /// cleared. The run computes on `device`.
    pub fn new(
        dataset: &Dataset,
        episodes: Vec<usize>,
        policy: PolicyConfig,
        train: TrainConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self> {
        policy.validate().map_err(anyhow::Error::msg)?;
        train.validate().map_err(anyhow::Error::msg)?;
        if train.trainable.is_some() || train.adapters.is_some() {
            bail!("a network from random weights trains every part: freezing needs --init");
        }
        training::checkpoint::ensure_none(run_dir)?;
        let (data, normalizers) = TrainingData::new(dataset, &episodes, &policy, None)?;
        create_run_dir::<MetricsLine>(run_dir)?;
        let device = device.clone().autodiff();
        let (model, encoder) = init_seeded(&policy, &device, train.seed);
        let learner = Learner::fresh(model, encoder, &train);
        Ok(Self::fresh(
            dataset,
            episodes,
            policy,
            train,
            run_dir,
            (data, normalizers),
            learner,
            None,
        ))
    }

    /// A fresh run into `run_dir` that starts from the policy checkpoint `init` (a run
    /// directory or sidecar): its EMA weights, its configuration and its normalizers, which are
    /// not refitted (the weights were trained on inputs scaled by them). How a student is
    /// fine-tuned from the base policy on teacher data; `train` sets the schedule and
    /// optimiser, the optimiser and EMA start afresh.
    pub fn from_init(
        dataset: &Dataset,
        episodes: Vec<usize>,
        init: &Path,
        condition: Option<TaskCondition>,
        train: TrainConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self> {
        train.validate().map_err(anyhow::Error::msg)?;
        training::checkpoint::ensure_none(run_dir)?;
        let init = checkpoint::resolve(init)?;
        let (learner, sidecar) = Learner::init_from(&init, &train, condition, device)?;
        let policy = sidecar.policy;
        let (data, normalizers) =
            TrainingData::new(dataset, &episodes, &policy, Some(sidecar.normalizer))
                .with_context(|| format!("starting from {}", init.display()))?;
        create_run_dir::<MetricsLine>(run_dir)?;
        Ok(Self::fresh(
            dataset,
            episodes,
            policy,
            train,
            run_dir,
            (data, normalizers),
            learner,
            Some(init),
        ))
    }

    /// The state of a run at step 0 with `learner`'s weights.
    #[allow(clippy::too_many_arguments)]
    fn fresh(
        dataset: &Dataset,
        episodes: Vec<usize>,
        policy: PolicyConfig,
        train: TrainConfig,
        run_dir: &Path,
        (data, normalizers): (TrainingData, Normalizers),
        learner: Learner,
        init: Option<PathBuf>,
    ) -> Self {
        Self {
            order: EpochOrder::new(train.seed, data.num_windows()),
            schedule: NoiseSchedule::squaredcos_cap_v2(policy.ddim.num_train_timesteps),
            train_episodes: episodes,
            policy,
            train,
            normalizers,
            data,
            learner,
            init,
            run: RunState::fresh(run_dir, dataset),
        }
    }

    /// Continues the run in `run_dir` from its newest checkpoint, on the same episodes of
    /// `dataset` (which must have the frame count recorded there) with the checkpoint's
    /// settings and normalizers, except what `options` changes. Metrics logged after that
    /// checkpoint are dropped from the log.
    pub fn resume(
        dataset: &Dataset,
        run_dir: &Path,
        options: ResumeOptions,
        device: &Device,
    ) -> Result<Self> {
        if crate::training::is_noise_matching_run(run_dir) {
            bail!(
                "{} is a noise-matching run: resume it with `disco match-noise --out {0} --resume`",
                run_dir.display()
            );
        }
        let sidecar_file = checkpoint::resolve(run_dir)?;
        let Loaded {
            sidecar,
            policy_weights,
        } = checkpoint::read_policy(&sidecar_file)?;
        let mut train = sidecar.training.config.clone();
        options.apply(&mut train.steps, &mut train.lr);
        train.validate().map_err(anyhow::Error::msg)?;
        let training = &sidecar.training;
        check_same_dataset(dataset, &training.dataset, training.dataset_frames)?;
        let learner = Learner::resume(&sidecar_file, &sidecar, &policy_weights, &train, device)?;
        let Sidecar {
            step,
            policy,
            normalizer,
            training,
            ..
        } = sidecar;
        let (data, normalizers) =
            TrainingData::new(dataset, &training.train_episodes, &policy, Some(normalizer))?;
        MetricsLog::<MetricsLine>::truncate(run_dir, step)?;
        Ok(Self {
            order: EpochOrder::new(train.seed, data.num_windows()),
            schedule: NoiseSchedule::squaredcos_cap_v2(policy.ddim.num_train_timesteps),
            train_episodes: training.train_episodes,
            init: training.init,
            policy,
            train,
            normalizers,
            data,
            learner,
            run: RunState::resumed(run_dir, dataset, step, sidecar_file),
        })
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.run.step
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
        training::run(self)
    }
}

impl Trainable for Trainer {
    type Line = MetricsLine;
    type Buffers = Batch;

    fn schedule(&self) -> Schedule {
        self.train.schedule()
    }

    fn run_state(&self) -> &RunState {
        &self.run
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
        // Drawn after the noise, and only when dropping, so runs without dropout keep their
        // streams.
        if let Some(c) = self
            .policy
            .task_condition
            .as_ref()
            .filter(|c| c.dropout > 0.0)
        {
            drop_conditions(&mut batch.cond, b, c.width(), c.dropout, &mut rng);
        }

        let d = &self.learner.device;
        let actions = Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), d);
        let noise = Tensor::<3>::from_data(TensorData::new(batch.noise.clone(), [b, h, a]), d);
        let cond = match self.learner.encoder() {
            None => {
                let cond_dim = batch.cond.len() / b;
                Tensor::<2>::from_data(TensorData::new(batch.cond.clone(), [b, cond_dim]), d)
            }
            Some(encoder) => {
                let sizes = self.data.images(&batch.frames, &mut batch.images);
                let images = sizes
                    .iter()
                    .zip(&batch.images)
                    .map(|(&(ih, iw), values)| image_tensor(values.clone(), ih, iw, d))
                    .collect();
                let rows = b * self.policy.n_obs_steps;
                let lowdim = TensorData::new(batch.cond.clone(), [rows, batch.cond.len() / rows]);
                encoder.condition(images, Tensor::<2>::from_data(lowdim, d), b)
            }
        };
        epsilon_mse(
            &self.learner.model,
            &self.schedule,
            actions,
            noise,
            cond,
            &timesteps,
        )
    }

    /// Writes the checkpoint of the current step (`loss`: these weights on this step's batch)
    /// and prunes old ones.
    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        self.learner.save(
            &mut self.run,
            &self.policy,
            &self.normalizers,
            &self.train,
            loss,
            &self.train_episodes,
            self.init.as_deref(),
        )
    }

    /// AdamW at the cosine schedule's rate for update `s`, then the EMA.
    fn update(&mut self, s: u64, loss: Tensor<1>) {
        self.learner.update(loss, self.train.lr_at(s));
        self.run.step = s + 1;
    }

    fn metrics_line(&self, s: u64, loss: f32, samples_per_s: f64) -> MetricsLine {
        MetricsLine {
            step: s + 1,
            loss,
            lr: self.train.lr_at(s),
            samples_per_s,
            ema_decay: self.learner.ema_decay(),
        }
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
    (model.forward(noisy, t, Some(cond)) - noise)
        .square()
        .mean()
}

/// Host buffers of one batch, reused across updates.
#[derive(Default)]
pub(crate) struct Batch {
    windows: Vec<usize>,
    frames: Vec<usize>,
    cond: Vec<f32>,
    /// An image policy's camera frames, one buffer per camera.
    images: Vec<Vec<f32>>,
    actions: Vec<f32>,
    noise: Vec<f32>,
}

/// The U-Net's top-level parts, as [`TrainConfig::trainable`] names them.
pub const UNET_PARTS: [&str; 6] = [
    "step_encoder",
    "down",
    "mid",
    "up",
    "final_block",
    "final_conv",
];

/// Stops the gradient of every parameter outside the top-level `parts` of `model` (all train
/// when `parts` is None), so AdamW leaves them, and the EMA of them, at their initial values.
fn freeze_except(model: ConditionalUnet1D, parts: Option<&[String]>) -> ConditionalUnet1D {
    struct Freeze<'a> {
        parts: &'a [String],
        path: Vec<String>,
    }
    impl ModuleMapper for Freeze<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let top = self.path.first().map_or("", String::as_str);
            if self.parts.iter().any(|p| p == top) {
                param
            } else {
                param.set_require_grad(false)
            }
        }
    }
    match parts {
        None => model,
        Some(parts) => model.map(&mut Freeze {
            parts,
            path: Vec::new(),
        }),
    }
}

/// `model` with every parameter trainable again (an adapted network's trunk, once its
/// adapters are folded in, is a plain network to fine-tune).
fn thaw(model: ConditionalUnet1D) -> ConditionalUnet1D {
    struct Thaw;
    impl ModuleMapper for Thaw {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.set_require_grad(true)
        }
    }
    model.map(&mut Thaw)
}

/// Appends `extra` zero input columns to every FiLM conditioning layer of a U-Net's weights
/// (`…cond_encoder.1.weight`, `[out, in]`; its input is `Mish([t_emb, global_cond])` and the
/// new inputs come last): the network's output is unchanged whatever the new inputs hold.
fn widen_conditioning(weights: &mut TensorMap, extra: usize) {
    let keys: Vec<String> = weights
        .keys()
        .filter(|k| k.ends_with("cond_encoder.1.weight"))
        .map(str::to_string)
        .collect();
    for key in keys {
        let t = weights.get(&key).expect("listed").clone();
        let [out, inputs] = t.shape[..] else {
            continue;
        };
        let data = t
            .data
            .chunks_exact(inputs)
            .flat_map(|row| row.iter().copied().chain(std::iter::repeat_n(0.0, extra)))
            .collect();
        weights.insert(key, HostTensor::new(vec![out, inputs + extra], data));
    }
}

/// A freshly initialised U-Net, and an image policy's encoders, whose weights depend only on
/// `seed` (the U-Net's first, so a state policy's are what they always were).
///
/// burn draws initial weights from a process-wide generator, lazily on first use; seeding it
/// and materialising every parameter under one lock keeps concurrent initialisations (tests
/// run in threads) from interleaving their draws.
fn init_seeded(
    policy: &PolicyConfig,
    device: &Device,
    seed: u64,
) -> (ConditionalUnet1D, Option<ObsEncoder>) {
    static DEVICE_RNG: Mutex<()> = Mutex::new(());
    struct Materialize;
    impl ModuleVisitor for Materialize {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    let _guard = DEVICE_RNG.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    let model = policy.unet.init(device);
    model.visit(&mut Materialize);
    let cameras = policy.modality.cameras();
    let encoder = (!cameras.is_empty()).then(|| {
        let encoder = ObsEncoder::init(cameras, device);
        encoder.visit(&mut Materialize);
        encoder
    });
    (model, encoder)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::drop_conditions;

    #[test]
    fn condition_dropout_zeroes_whole_conditions_of_about_p_of_the_rows() {
        // 1,000 rows of 3 history values and a 2-wide condition, all ones.
        let mut cond = vec![1.0f32; 1000 * 5];
        drop_conditions(&mut cond, 1000, 2, 0.2, &mut ChaCha8Rng::seed_from_u64(0));
        let rows: Vec<&[f32]> = cond.chunks_exact(5).collect();
        assert!(
            rows.iter().all(|r| r[..3] == [1.0; 3]),
            "histories are kept"
        );
        assert!(
            rows.iter().all(|r| r[3] == r[4]),
            "a condition is dropped whole"
        );
        let dropped = rows.iter().filter(|r| r[3] == 0.0).count();
        assert!(
            (160..240).contains(&dropped),
            "{dropped} of 1000 at p = 0.2"
        );
    }
}
