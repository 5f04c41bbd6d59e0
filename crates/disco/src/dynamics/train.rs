//! The dynamics model's training loop: MSE on the predicted end-of-segment scene, Adam at a
//! constant rate, the reference's noise augmentation, dropout, periodic checkpoints with a
//! held-out evaluation, and exact resumption.
//!
//! Update `s` is a pure function of the run's seed and `s`: its samples come from
//! [`SampleOrder`], its noise augmentation from the stream `(seed, Noise, s)`, its dropout
//! masks from `(seed, Dropout, s)`; the initial weights from the seed. The checkpoint holds the
//! weights, the Adam moments and the step, so a resumed run repeats what the uninterrupted run
//! did (up to the CPU kernels' own determinism). The noise probability ramps over the run's
//! total length, so extending a run on resume stretches the ramp.
//!
//! Each checkpoint's weights are scored on their step's batch before they are written, so a
//! NaN or infinite loss stops the run with [`TrainError::NonFiniteLoss`] and leaves the
//! checkpoints on disk as they were.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::Dataset;
use disco_nn::burn;
use disco_nn::{DynamicsModel, DynamicsModelConfig, NoiseSchedule, TensorMap};
use rand::Rng;
use rand_distr::{Distribution, Geometric, StandardNormal};
use serde::{Deserialize, Serialize};

use super::checkpoint::{
    self, DynamicsSidecar, DynamicsTrainingState, MODEL_PREFIX, OPTIMIZER_PREFIX,
};
use super::config::DynamicsTrainConfig;
use super::data::{
    stream, DynamicsData, DynamicsNormalizers, HostBatch, Purpose, SampleOrder, Split,
};
use super::eval::{evaluate, HeldoutReport};
use crate::policy::checkpoint::{list, resolve};
use crate::policy::{AdamW, ResumeOptions, TrainError, METRICS_FILE};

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

/// What a finished [`DynamicsTrainer::run`] did.
#[derive(Clone, Debug)]
pub struct DynamicsTrainSummary {
    /// The step the run started from (0 unless resumed).
    pub start_step: u64,
    pub steps: u64,
    /// Loss of the first update of this run and of the final weights.
    pub first_loss: f32,
    pub final_loss: f32,
    pub samples_per_s: f64,
    /// The final checkpoint's sidecar.
    pub checkpoint: PathBuf,
    /// The final weights on the held-out episodes (none when the split holds none out).
    pub heldout: Option<HeldoutReport>,
}

/// A dynamics model being trained: model and optimiser, the data, and where it is written.
pub struct DynamicsTrainer {
    run_dir: PathBuf,
    dataset_root: PathBuf,
    dataset_frames: usize,
    split: Split,
    model_config: DynamicsModelConfig,
    train: DynamicsTrainConfig,
    normalizers: DynamicsNormalizers,
    data: DynamicsData,
    heldout: Option<DynamicsData>,
    order: SampleOrder,
    schedule: NoiseSchedule,
    device: Device,
    model: DynamicsModel,
    optim: AdamW<DynamicsModel>,
    step: u64,
    last_checkpoint: Option<PathBuf>,
    last_heldout: Option<HeldoutReport>,
    git_revision: Option<String>,
}

impl DynamicsTrainer {
    /// A fresh run into `run_dir` (created if needed) on `split.train` of `dataset`, with the
    /// normalizers fitted on those episodes, evaluating on `split.heldout`. Fails if `run_dir`
    /// already has checkpoints: resume it or choose another directory.
    pub fn new(
        dataset: &Dataset,
        split: Split,
        model_config: DynamicsModelConfig,
        train: DynamicsTrainConfig,
        run_dir: &Path,
    ) -> Result<Self> {
        model_config.validate().map_err(anyhow::Error::msg)?;
        train.validate().map_err(anyhow::Error::msg)?;
        if let Some((step, _)) = list(run_dir)?.pop() {
            bail!(
                "{} already has checkpoints (up to step {step}): resume it or use another directory",
                run_dir.display()
            );
        }
        let normalizers = DynamicsNormalizers::fit(dataset, &split.train)?;
        let (data, heldout) = load_data(dataset, &split, &normalizers, &model_config)?;
        std::fs::create_dir_all(run_dir)
            .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
        truncate_metrics(&run_dir.join(METRICS_FILE), 0)?;
        let device = Device::flex().autodiff();
        let model = model_config.init(&device, train.seed);
        Ok(Self {
            order: SampleOrder::new(train.seed, data.len()),
            schedule: NoiseSchedule::squaredcos_cap_v2(train.noise.num_train_timesteps),
            optim: AdamW::new(train.optimizer.clone(), &model),
            run_dir: run_dir.to_path_buf(),
            dataset_root: dataset.root().to_path_buf(),
            dataset_frames: dataset.num_frames(),
            split,
            model_config,
            train,
            normalizers,
            data,
            heldout,
            device,
            model,
            step: 0,
            last_checkpoint: None,
            last_heldout: None,
            git_revision: crate::output::git_revision(),
        })
    }

    /// Continues the run in `run_dir` from its newest checkpoint, on the same episodes of
    /// `dataset` (which must have the frame count recorded there) with the checkpoint's
    /// settings and normalizers, except what `options` changes (a longer run, another rate).
    /// Metrics logged after that checkpoint are dropped from the log.
    pub fn resume(dataset: &Dataset, run_dir: &Path, options: ResumeOptions) -> Result<Self> {
        let sidecar_file = resolve(run_dir)?;
        let (sidecar, weights) = checkpoint::read_weights(&sidecar_file)?;
        let DynamicsSidecar {
            step,
            model: model_config,
            normalizer: normalizers,
            training,
            heldout: last_heldout,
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
        model_config.validate().map_err(anyhow::Error::msg)?;
        if dataset.num_frames() != training.dataset_frames {
            bail!(
                "{} has {} frames, but the run was trained on {} with {}",
                dataset.root().display(),
                dataset.num_frames(),
                training.dataset.display(),
                training.dataset_frames
            );
        }
        let split = Split {
            train: training.train_episodes,
            heldout: training.heldout_episodes,
        };
        let (data, heldout) = load_data(dataset, &split, &normalizers, &model_config)?;
        let context = || format!("resuming from {}", sidecar_file.display());
        let device = Device::flex().autodiff();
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
        truncate_metrics(&run_dir.join(METRICS_FILE), step)?;
        Ok(Self {
            order: SampleOrder::new(train.seed, data.len()),
            schedule: NoiseSchedule::squaredcos_cap_v2(train.noise.num_train_timesteps),
            optim,
            run_dir: run_dir.to_path_buf(),
            dataset_root: dataset.root().to_path_buf(),
            dataset_frames: dataset.num_frames(),
            split,
            model_config,
            train,
            normalizers,
            data,
            heldout,
            device,
            model,
            step,
            last_checkpoint: Some(sidecar_file),
            last_heldout,
            git_revision: crate::output::git_revision(),
        })
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.step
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
        let mut buffers = StepBuffers::default();
        let (t0, mut window_start, mut window_losses) =
            (Instant::now(), Instant::now(), Vec::new());
        let mut first_loss = None;
        loop {
            let s = self.step;
            let (loss, noise_prob) = self.loss(s, &mut buffers);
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
                if let Some(report) = &self.last_heldout {
                    crate::output::write_file_atomic(
                        &self.run_dir.join(HELDOUT_FILE),
                        &serde_json::to_vec_pretty(report)?,
                    )?;
                }
                return Ok(DynamicsTrainSummary {
                    start_step: start,
                    steps: total,
                    first_loss: first_loss.unwrap_or(value),
                    final_loss: value,
                    samples_per_s: ((total - start) as usize * batch_size) as f64
                        / t0.elapsed().as_secs_f64(),
                    checkpoint: self.last_checkpoint.clone().expect("just written"),
                    heldout: self.last_heldout.clone(),
                });
            }
            first_loss.get_or_insert(value);
            let grads = loss.backward();
            self.model = self.optim.step(self.model.clone(), &grads, self.train.lr);
            self.step = s + 1;
            window_losses.push(value);

            if self.step.is_multiple_of(self.train.log_every) || self.step == total {
                let samples = window_losses.len() * batch_size;
                let line = DynamicsMetricsLine {
                    step: self.step,
                    loss: window_losses.iter().sum::<f32>() / window_losses.len() as f32,
                    lr: self.train.lr,
                    noise_prob,
                    samples_per_s: samples as f64 / window_start.elapsed().as_secs_f64(),
                };
                serde_json::to_writer(&mut metrics, &line)?;
                writeln!(metrics)?;
                pb.set_message(format!(
                    "loss {:.5}  noise p {:.2}  {:.0} samples/s",
                    line.loss, line.noise_prob, line.samples_per_s
                ));
                window_losses.clear();
                window_start = Instant::now();
            }
            pb.set_position(self.step);
        }
    }

    /// The end-state MSE of the current weights on update `s`'s batch (on the autodiff tape,
    /// with dropout and noise augmentation), and the noise probability used.
    fn loss(&mut self, s: u64, buffers: &mut StepBuffers) -> (Tensor<1>, f64) {
        let layout = &self.model_config.tokens;
        let (b, h, a) = (self.train.batch_size, layout.horizon, layout.action_dim);
        let (p, sd) = (layout.proprio_dim, layout.scene_dim());
        self.order.batch(s, b, &mut buffers.ids);
        self.data.fill(&buffers.ids, &mut buffers.batch);
        let noise_prob = self.train.noise.prob_at(s, self.train.steps);
        self.augment(s, noise_prob, &mut buffers.batch);

        let d = &self.device;
        let batch = &buffers.batch;
        let tensor2 =
            |v: &[f32], w: usize| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [b, w]), d);
        let actions = Tensor::<3>::from_data(TensorData::new(batch.actions.clone(), [b, h, a]), d);
        let mut masks = stream(self.train.seed, Purpose::Dropout, s);
        let predicted = self.model.forward_train(
            tensor2(&batch.scene, sd),
            tensor2(&batch.proprio, p),
            actions,
            &mut masks,
        );
        let loss = (predicted - tensor2(&batch.target, sd)).square().mean();
        (loss, noise_prob)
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
    pub fn evaluate_heldout(&self) -> Option<HeldoutReport> {
        let data = self.heldout.as_ref()?;
        let device = self.device.clone().inner();
        Some(evaluate(
            &self.model.valid(),
            data,
            &self.split.heldout,
            &device,
        ))
    }

    /// Writes the checkpoint of the current step (`loss`: these weights on this step's batch),
    /// with its held-out evaluation, and prunes old ones.
    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        let heldout = self.evaluate_heldout();
        let sidecar = DynamicsSidecar {
            format: checkpoint::SIDECAR_FORMAT.to_string(),
            step: self.step,
            weights: String::new(),
            model: self.model_config.clone(),
            normalizer: self.normalizers.clone(),
            training: DynamicsTrainingState {
                optimizer: String::new(),
                config: self.train.clone(),
                loss,
                optimizer_steps: self.optim.steps(),
                dataset: self.dataset_root.clone(),
                dataset_frames: self.dataset_frames,
                train_episodes: self.split.train.clone(),
                heldout_episodes: self.split.heldout.clone(),
            },
            heldout: heldout.clone(),
            git_revision: self.git_revision.clone(),
            created_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        };
        let weights = self.model.to_tensors(MODEL_PREFIX);
        let moments = self.optim.to_tensors(OPTIMIZER_PREFIX);
        let path = checkpoint::write(&self.run_dir, sidecar, &weights, &moments)?;
        tracing::info!(step = self.step, path = %path.display(), "checkpoint");
        checkpoint::prune(&self.run_dir, self.train.keep_checkpoints)?;
        self.last_checkpoint = Some(path);
        self.last_heldout = heldout;
        Ok(())
    }
}

/// The training data and, when the split holds episodes out, the held-out data.
fn load_data(
    dataset: &Dataset,
    split: &Split,
    normalizers: &DynamicsNormalizers,
    model: &DynamicsModelConfig,
) -> Result<(DynamicsData, Option<DynamicsData>)> {
    let data = DynamicsData::new(dataset, &split.train, normalizers, &model.tokens)?;
    let heldout = if split.heldout.is_empty() {
        None
    } else {
        Some(DynamicsData::new(
            dataset,
            &split.heldout,
            normalizers,
            &model.tokens,
        )?)
    };
    Ok((data, heldout))
}

/// Host buffers of one update, reused.
#[derive(Default)]
struct StepBuffers {
    ids: Vec<usize>,
    batch: HostBatch,
}

/// Drops the lines of a metrics log past `step` (the part a resumed run redoes); atomic.
fn truncate_metrics(path: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(()); // no log yet
    };
    let mut kept = String::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let entry: DynamicsMetricsLine = serde_json::from_str(line)
            .with_context(|| format!("{}: bad line {line:?}", path.display()))?;
        if entry.step <= step {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    crate::output::write_file_atomic(path, kept.as_bytes())
}
