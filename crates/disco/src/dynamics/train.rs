//! The dynamics model's training loop: MSE on the predicted end-of-segment observation (the
//! normalised scene, or the cached DINOv2 patch tokens of an image model), Adam at a constant
//! rate, the reference's noise augmentation, dropout, periodic checkpoints with a held-out
//! evaluation, and exact resumption.
//!
//! Update `s` is a pure function of the run's seed and `s`: its samples come from the epoch
//! order, its noise augmentation from the stream `(seed, Noise, s)`, its dropout masks from
//! `(seed, Dropout, s)`; the initial weights from the seed. The checkpoint holds the weights,
//! the Adam moments and the step, so a resumed run repeats what the uninterrupted run did (up
//! to the compute device's kernels' own determinism). The noise probability ramps over the
//! run's total length, so extending a run on resume stretches the ramp.
//!
//! The loop, the metrics log, the checkpoint files and the stop on a NaN or infinite loss
//! ([`TrainError::NonFiniteLoss`](crate::training::TrainError::NonFiniteLoss)) are the
//! policy's too: [`crate::training`].

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::Dataset;
use disco_nn::burn;
use disco_nn::{
    DropoutMasks, DynamicsModel, DynamicsModelConfig, Modality, NoiseSchedule, TensorMap,
};
use rand::Rng;
use rand_distr::{Distribution, Geometric, StandardNormal};
use serde::{Deserialize, Serialize};

use super::checkpoint::{
    self, DynamicsSidecar, DynamicsTrainingState, MODEL_PREFIX, OPTIMIZER_PREFIX,
};
use super::config::DynamicsTrainConfig;
use super::data::{DynamicsData, DynamicsNormalizers, HostBatch, Purpose, Split};
use super::eval::{evaluate, HeldoutReport};
use crate::training::{
    self, check_same_dataset, create_run_dir, stream, unix_now, EpochOrder, MetricsEntry,
    MetricsLog, ResumeOptions, RunState, Schedule, TrainSummary, Trainable,
};
use crate::visual::{camera_size, EncoderRecord, PatchEncoder, TokenCache, STATIC_CAMERA};
use disco_nn::AdamW;

/// The final held-out evaluation of a run, beside its checkpoints.
pub const HELDOUT_FILE: &str = "heldout.json";

/// One line of the metrics log: the mean over the updates since the previous line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsMetricsLine {
    /// Updates completed.
    pub step: u64,
    /// Mean end-state MSE of those updates (each measured before its update, with dropout and
    /// noise augmentation).
    pub loss: f32,
    pub lr: f64,
    /// The noise-augmentation probability of the last of them.
    pub noise_prob: f64,
    pub samples_per_s: f64,
}

impl MetricsEntry for DynamicsMetricsLine {
    fn step(&self) -> u64 {
        self.step
    }

    fn progress(&self) -> String {
        format!(
            "loss {:.5}  noise p {:.2}  {:.0} samples/s",
            self.loss, self.noise_prob, self.samples_per_s
        )
    }
}

/// What a finished [`DynamicsTrainer::run`] did.
#[derive(Clone, Debug)]
pub struct DynamicsTrainSummary {
    /// The loop's account, as the policy's: steps, losses, throughput, final checkpoint.
    pub run: TrainSummary,
    /// The final weights on the held-out episodes (none when the split holds none out).
    pub heldout: Option<HeldoutReport>,
}

/// A dynamics model being trained: model and optimiser, the data, and where it is written.
pub struct DynamicsTrainer {
    run: RunState,
    split: Split,
    model_config: DynamicsModelConfig,
    train: DynamicsTrainConfig,
    normalizers: DynamicsNormalizers,
    data: DynamicsData,
    heldout: Option<DynamicsData>,
    order: EpochOrder<Purpose>,
    schedule: NoiseSchedule,
    device: Device,
    model: DynamicsModel,
    optim: AdamW<DynamicsModel>,
    last_heldout: Option<HeldoutReport>,
    /// The encoder behind an image model's tokens (recorded in every checkpoint).
    encoder: Option<EncoderRecord>,
}

impl DynamicsTrainer {
    /// A fresh run of a state-modality model into `run_dir` (created if needed) on
    /// `split.train` of `dataset`, with the normalizers fitted on those episodes, evaluating on
    /// `split.heldout`. Fails if `run_dir` already has checkpoints: resume it or choose another
    /// directory.
    pub fn new(
        dataset: &Dataset,
        split: Split,
        model_config: DynamicsModelConfig,
        train: DynamicsTrainConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self> {
        Self::create(dataset, split, model_config, train, run_dir, None, device)
    }

    /// [`new`](Self::new) for an image-modality model: it trains on `encoder`'s patch tokens of
    /// the dataset's static camera, taken from the dataset's [`TokenCache`] (built first if
    /// there is none, resuming an interrupted build).
    pub fn new_image(
        dataset: &Dataset,
        split: Split,
        model_config: DynamicsModelConfig,
        train: DynamicsTrainConfig,
        run_dir: &Path,
        encoder: &PatchEncoder,
        device: &Device,
    ) -> Result<Self> {
        Self::create(
            dataset,
            split,
            model_config,
            train,
            run_dir,
            Some(encoder),
            device,
        )
    }

    fn create(
        dataset: &Dataset,
        split: Split,
        model_config: DynamicsModelConfig,
        train: DynamicsTrainConfig,
        run_dir: &Path,
        encoder: Option<&PatchEncoder>,
        device: &Device,
    ) -> Result<Self> {
        model_config.validate().map_err(anyhow::Error::msg)?;
        train.validate().map_err(anyhow::Error::msg)?;
        training::checkpoint::ensure_none(run_dir)?;
        let modality = model_config.tokens.modality;
        let (cache, encoder) = match (modality, encoder) {
            (Modality::State, None) => (None, None),
            (Modality::Image { .. }, Some(encoder)) => {
                let record = image_record(dataset, encoder)?;
                let cache = TokenCache::open_or_build(dataset, STATIC_CAMERA, encoder)?;
                (Some(Arc::new(cache)), Some(record))
            }
            (Modality::State, Some(_)) => {
                bail!("a state-modality dynamics model takes no image encoder")
            }
            (Modality::Image { .. }, None) => {
                bail!("an image-modality dynamics model needs its DINOv2 encoder (--dinov2)")
            }
        };
        let normalizers = DynamicsNormalizers::fit(dataset, &split.train, modality)?;
        let (data, heldout) = load_data(dataset, &split, &normalizers, &model_config, cache)?;
        create_run_dir::<DynamicsMetricsLine>(run_dir)?;
        let device = device.clone().autodiff();
        let model = model_config.init(&device, train.seed);
        Ok(Self {
            order: EpochOrder::new(train.seed, data.len()),
            schedule: NoiseSchedule::squaredcos_cap_v2(train.noise.num_train_timesteps),
            optim: AdamW::new(train.optimizer.clone(), &model),
            split,
            model_config,
            train,
            normalizers,
            data,
            heldout,
            device,
            model,
            run: RunState::fresh(run_dir, dataset),
            last_heldout: None,
            encoder,
        })
    }

    /// Continues the run in `run_dir` from its newest checkpoint, on the same episodes of
    /// `dataset` (which must have the frame count recorded there) with the checkpoint's
    /// settings and normalizers, except what `options` changes (a longer run, another rate).
    /// Metrics logged after that checkpoint are dropped from the log. An image model reads the
    /// dataset's token cache, rebuilding it if it is gone with the recorded DINOv2 weights, or
    /// with `dinov2` when given (which must be the same weights, e.g. moved).
    pub fn resume(
        dataset: &Dataset,
        run_dir: &Path,
        options: ResumeOptions,
        dinov2: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let sidecar_file = training::checkpoint::resolve(run_dir)?;
        let (sidecar, weights) = training::checkpoint::read_weights(&sidecar_file)?;
        let DynamicsSidecar {
            step,
            model: model_config,
            normalizer: normalizers,
            training,
            heldout: last_heldout,
            encoder,
            ..
        } = sidecar;
        let mut train = training.config;
        options.apply(&mut train.steps, &mut train.lr);
        train.validate().map_err(anyhow::Error::msg)?;
        model_config.validate().map_err(anyhow::Error::msg)?;
        check_same_dataset(dataset, &training.dataset, training.dataset_frames)?;
        let split = Split {
            train: training.train_episodes,
            heldout: training.heldout_episodes,
        };
        let cache = match &encoder {
            None => None,
            Some(record) => {
                let cache = match TokenCache::open(dataset, &record.camera, &record.fingerprint)? {
                    Some(cache) => cache,
                    None => {
                        let encoder =
                            PatchEncoder::from_record(record, dinov2, &sidecar_file, device)?;
                        TokenCache::open_or_build(dataset, &record.camera, &encoder)?
                    }
                };
                Some(Arc::new(cache))
            }
        };
        let (data, heldout) = load_data(dataset, &split, &normalizers, &model_config, cache)?;
        let context = || format!("resuming from {}", sidecar_file.display());
        let device = device.clone().autodiff();
        let model = DynamicsModel::from_tensors(&model_config, &weights, MODEL_PREFIX, &device)
            .with_context(context)?;
        let moments = TensorMap::read(sidecar_file.with_file_name(&training.optimizer))?;
        let optim = AdamW::from_tensors(
            train.optimizer.clone(),
            &model,
            &moments,
            OPTIMIZER_PREFIX,
            training.optimizer_steps,
        )
        .with_context(context)?;
        MetricsLog::<DynamicsMetricsLine>::truncate(run_dir, step)?;
        Ok(Self {
            order: EpochOrder::new(train.seed, data.len()),
            schedule: NoiseSchedule::squaredcos_cap_v2(train.noise.num_train_timesteps),
            optim,
            split,
            model_config,
            train,
            normalizers,
            data,
            heldout,
            device,
            model,
            run: RunState::resumed(run_dir, dataset, step, sidecar_file),
            last_heldout,
            encoder,
        })
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.run.step
    }

    pub fn train_config(&self) -> &DynamicsTrainConfig {
        &self.train
    }

    pub fn model_config(&self) -> &DynamicsModelConfig {
        &self.model_config
    }

    pub fn normalizers(&self) -> &DynamicsNormalizers {
        &self.normalizers
    }

    /// Training samples (frames of the training episodes).
    pub fn num_samples(&self) -> usize {
        self.data.len()
    }

    /// Trains up to the configured number of steps, logging metrics and writing checkpoints
    /// (each with a held-out evaluation), with a progress bar on a terminal; the final
    /// evaluation also goes to [`HELDOUT_FILE`] in the run directory.
    pub fn run(&mut self) -> Result<DynamicsTrainSummary> {
        let run = training::run(self)?;
        if let Some(report) = &self.last_heldout {
            crate::output::write_file_atomic(
                &self.run.dir.join(HELDOUT_FILE),
                &serde_json::to_vec_pretty(report)?,
            )?;
        }
        Ok(DynamicsTrainSummary {
            run,
            heldout: self.last_heldout.clone(),
        })
    }

    /// The noise augmentation of update `s`: each sample, with probability `prob`, gets its
    /// chunk replaced by `add_noise(chunk, ε, k)`, `k ~ Geometric(p)` clipped. Draws, per
    /// sample in order: the coin, then (if noised) `k` and the chunk's ε.
    fn augment(&self, s: u64, prob: f64, batch: &mut HostBatch) {
        if prob <= 0.0 {
            return;
        }
        let noise = &self.train.noise;
        let geometric = Geometric::new(noise.geometric_p).expect("validated probability");
        let n = self.model_config.tokens.horizon * self.model_config.tokens.action_dim;
        let mut rng = stream(self.train.seed, Purpose::Noise, s);
        let (mut rows, mut ks, mut clean, mut eps) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for i in 0..batch.actions.len() / n {
            if rng.random::<f64>() < prob {
                let k = geometric.sample(&mut rng).min(noise.max_timestep as u64) as usize;
                rows.push(i);
                ks.push(k);
                clean.extend_from_slice(&batch.actions[i * n..(i + 1) * n]);
                eps.extend((0..n).map(|_| rng.sample::<f32, _>(StandardNormal)));
            }
        }
        if rows.is_empty() {
            return;
        }
        let (h, a) = (
            self.model_config.tokens.horizon,
            self.model_config.tokens.action_dim,
        );
        // On the host on purpose: the noisy chunks replace rows of the host batch, which
        // `loss` then uploads once with the rest of it.
        let host = Device::flex();
        let shape = [rows.len(), h, a];
        let noisy: Vec<f32> = self
            .schedule
            .add_noise(
                Tensor::<3>::from_data(TensorData::new(clean, shape), &host),
                Tensor::<3>::from_data(TensorData::new(eps, shape), &host),
                &ks,
            )
            .into_data()
            .try_into_vec_as()
            .expect("f32 chunk");
        for (j, &i) in rows.iter().enumerate() {
            batch.actions[i * n..(i + 1) * n].copy_from_slice(&noisy[j * n..(j + 1) * n]);
        }
    }

    /// Evaluates the current weights on the held-out episodes (none when there are none).
    pub fn evaluate_heldout(&self) -> Result<Option<HeldoutReport>> {
        let Some(data) = self.heldout.as_ref() else {
            return Ok(None);
        };
        let device = self.device.clone().inner();
        evaluate(&self.model.valid(), data, &self.split.heldout, &device).map(Some)
    }
}

impl Trainable for DynamicsTrainer {
    type Line = DynamicsMetricsLine;
    type Buffers = StepBuffers;

    fn schedule(&self) -> Schedule {
        self.train.schedule()
    }

    fn run_state(&self) -> &RunState {
        &self.run
    }

    /// The end-state MSE of the current weights on update `s`'s batch (on the autodiff tape,
    /// with dropout and noise augmentation).
    ///
    /// # Panics
    /// If the token cache can no longer be read (the trait's loss cannot fail; the cache was
    /// checked when it was opened).
    fn loss(&mut self, s: u64, buffers: &mut StepBuffers) -> Tensor<1> {
        let layout = &self.model_config.tokens;
        let (b, h, a) = (self.train.batch_size, layout.horizon, layout.action_dim);
        let (p, o) = (layout.proprio_dim, layout.prediction_dim());
        self.order.batch(s, b, &mut buffers.ids);
        if let Err(e) = self.data.fill(&buffers.ids, &mut buffers.batch) {
            panic!("{e:#}");
        }
        let noise_prob = self.train.noise.prob_at(s, self.train.steps);
        self.augment(s, noise_prob, &mut buffers.batch);

        let d = &self.device;
        let batch = &buffers.batch;
        let tensor2 =
            |v: &[f32], w: usize| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [b, w]), d);
        let actions = Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), d);
        let mut masks = stream(self.train.seed, Purpose::Dropout, s);
        let predicted = self.model.predict(
            batch.observation_input(layout, d),
            tensor2(&batch.proprio, p),
            actions,
            &mut DropoutMasks::sampled(&mut masks),
        );
        (predicted - tensor2(&batch.target, o)).square().mean()
    }

    /// Writes the checkpoint of the current step (`loss`: these weights on this step's batch),
    /// with its held-out evaluation, and prunes old ones.
    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        let heldout = self.evaluate_heldout()?;
        let sidecar = DynamicsSidecar {
            format: checkpoint::SIDECAR_FORMAT.to_string(),
            step: self.run.step,
            weights: String::new(),
            model: self.model_config.clone(),
            normalizer: self.normalizers.clone(),
            training: DynamicsTrainingState {
                optimizer: String::new(),
                config: self.train.clone(),
                loss,
                optimizer_steps: self.optim.steps(),
                dataset: self.run.dataset.clone(),
                dataset_frames: self.run.dataset_frames,
                train_episodes: self.split.train.clone(),
                heldout_episodes: self.split.heldout.clone(),
            },
            heldout: heldout.clone(),
            encoder: self.encoder.clone(),
            git_revision: self.run.git_revision.clone(),
            created_unix_s: unix_now(),
        };
        let weights = self.model.to_tensors(MODEL_PREFIX);
        let moments = self.optim.to_tensors(OPTIMIZER_PREFIX);
        self.run
            .save(sidecar, [&weights, &moments], self.train.keep_checkpoints)?;
        self.last_heldout = heldout;
        Ok(())
    }

    /// Adam at the constant rate.
    fn update(&mut self, s: u64, loss: Tensor<1>) {
        let grads = loss.backward();
        self.model = self.optim.step(self.model.clone(), &grads, self.train.lr);
        self.run.step = s + 1;
    }

    fn metrics_line(&self, s: u64, loss: f32, samples_per_s: f64) -> DynamicsMetricsLine {
        DynamicsMetricsLine {
            step: s + 1,
            loss,
            lr: self.train.lr,
            noise_prob: self.train.noise.prob_at(s, self.train.steps),
            samples_per_s,
        }
    }
}

/// The training data and, when the split holds episodes out, the held-out data: state
/// samples, or image samples from `cache`.
fn load_data(
    dataset: &Dataset,
    split: &Split,
    normalizers: &DynamicsNormalizers,
    model: &DynamicsModelConfig,
    cache: Option<Arc<TokenCache>>,
) -> Result<(DynamicsData, Option<DynamicsData>)> {
    let samples = |episodes: &[usize]| match &cache {
        None => DynamicsData::new(dataset, episodes, normalizers, &model.tokens),
        Some(cache) => {
            DynamicsData::with_tokens(dataset, episodes, normalizers, &model.tokens, cache.clone())
        }
    };
    let data = samples(&split.train)?;
    let heldout = if split.heldout.is_empty() {
        None
    } else {
        Some(samples(&split.heldout)?)
    };
    Ok((data, heldout))
}

/// What an image model's checkpoints record about `encoder`, with the dataset's static camera
/// (which must be square: rollouts render it at this side).
fn image_record(dataset: &Dataset, encoder: &PatchEncoder) -> Result<EncoderRecord> {
    let (height, width) = camera_size(dataset, STATIC_CAMERA)?;
    if height != width {
        bail!(
            "{}: {STATIC_CAMERA} is {width}×{height}; rollouts render square frames",
            dataset.root().display()
        );
    }
    Ok(encoder.record(STATIC_CAMERA, height))
}

/// Host buffers of one update, reused.
#[derive(Default)]
pub(crate) struct StepBuffers {
    ids: Vec<usize>,
    batch: HostBatch,
}
