//! `disco train progress`: the progress model trained on play data's frames, binary
//! cross-entropy against the completion targets of [`super::labels`], Adam at a constant rate,
//! checkpoints with a held-out evaluation, and exact resumption (the shared loop of
//! [`crate::training`]: update `s`'s samples come from the epoch order of the seed, the
//! initial weights from the seed).
//!
//! Every frame of the training episodes is a sample: its proprio and scene, the `chunk`
//! actions recorded from it (the last repeated past the episode's end) and its targets. The
//! play data's scripted motions pass through the same states heading for different
//! objects, so the chunk is what tells the outcomes apart.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use disco_data::{Dataset, FeatureView};
use disco_nn::{burn, AdamW, AdamWConfig, ComputeDevice, Mlp, Modality, TensorMap};
use serde::{Deserialize, Serialize};

use super::labels::completion_targets;
use super::model::{
    push_input, InputDims, ProgressHeldout, ProgressModelConfig, ProgressSidecar,
    ProgressTrainingState, MODEL_PREFIX, OPTIMIZER_PREFIX, SIDECAR_FORMAT,
};
use crate::dynamics::{DynamicsNormalizers, Split, ACTION_FEATURE, PROPRIO_FEATURE, SCENE_FEATURE};
use crate::training::{
    self, check_lr, check_same_dataset, create_run_dir, unix_now, EpochOrder, MetricsEntry,
    MetricsLog, ResumeOptions, RunState, Schedule, ScheduleFields, ScheduleOverrides, TrainSummary,
    Trainable,
};

/// Frames per held-out evaluation batch.
const EVAL_ROWS: usize = 4096;
/// Steps that count as "soon" in the held-out AUC.
const AUC_WITHIN: usize = 50;

/// How the progress model trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressTrainConfig {
    pub steps: u64,
    pub batch_size: usize,
    /// Constant learning rate (Adam).
    pub lr: f64,
    /// Seeds the initial weights and the sample order.
    pub seed: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    pub log_every: u64,
}

impl Default for ProgressTrainConfig {
    /// 4,000 updates of 256 frames at 1e-3: about 3 epochs of the paper play data's 250k
    /// training frames, a minute on two cores.
    fn default() -> Self {
        Self {
            steps: 4000,
            batch_size: 256,
            lr: 1e-3,
            seed: 0,
            checkpoint_every: 1000,
            keep_checkpoints: 2,
            log_every: 100,
        }
    }
}

impl ProgressTrainConfig {
    fn schedule(&self) -> Schedule {
        Schedule {
            steps: self.steps,
            batch_size: self.batch_size,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            log_every: self.log_every,
        }
    }

    fn validate(&self) -> Result<(), String> {
        check_lr(self.lr)?;
        self.schedule().validate()
    }

    /// Adam with PyTorch's defaults (AdamW with no weight decay).
    fn optimizer() -> AdamWConfig {
        AdamWConfig::new().with_beta1(0.9).with_weight_decay(0.0)
    }
}

/// What `disco train progress` trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainProgressSpec {
    /// Play dataset (from `disco play`): trains on its split's "train" episodes, evaluates on
    /// the "heldout" ones.
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl.
    pub out: PathBuf,
    pub model: ProgressModelConfig,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    pub resume: bool,
    pub schedule: ScheduleOverrides,
    #[serde(default)]
    pub device: ComputeDevice,
}

impl TrainProgressSpec {
    /// A progress model of the default configuration on `data` into `out`.
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            data: data.into(),
            out: out.into(),
            model: ProgressModelConfig::default(),
            resume: false,
            schedule: ScheduleOverrides::default(),
            device: ComputeDevice::Cpu,
        }
    }
}

/// One line of the metrics log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressMetricsLine {
    pub step: u64,
    /// Mean cross-entropy of those updates.
    pub loss: f32,
    pub samples_per_s: f64,
}

impl MetricsEntry for ProgressMetricsLine {
    fn step(&self) -> u64 {
        self.step
    }

    fn progress(&self) -> String {
        format!("loss {:.5}  {:.0} samples/s", self.loss, self.samples_per_s)
    }
}

#[derive(Clone, Copy)]
enum Purpose {
    Shuffle = 1,
}

impl crate::training::Purpose for Purpose {
    /// Its own, so the progress model draws independently of the other models of a seed.
    const DOMAIN: [u8; 8] = *b"progress";
    const SHUFFLE: Self = Purpose::Shuffle;

    fn id(self) -> u64 {
        self as u64
    }
}

/// The samples of some episodes: raw frames and actions, each frame's episode end, targets.
struct ProgressData {
    dims: InputDims,
    proprio: Vec<f32>,
    scene: Vec<f32>,
    actions: Vec<f32>,
    /// Per sample (a frame of the arrays above), the end of its episode there.
    episode_end: Vec<usize>,
    /// `samples × tasks`.
    targets: Vec<f32>,
    tasks: usize,
}

impl ProgressData {
    fn load(dataset: &Dataset, episodes: &[usize], config: &ProgressModelConfig) -> Result<Self> {
        let proprio_view = dataset.require_f32(PROPRIO_FEATURE)?;
        let scene_view = dataset.require_f32(SCENE_FEATURE)?;
        let action_view = dataset.require_f32(ACTION_FEATURE)?;
        let dims = InputDims {
            proprio: proprio_view.dim(),
            scene: scene_view.dim(),
            action: action_view.dim(),
        };
        if dims.scene != disco_sim::SCENE_DIM {
            bail!(
                "{}: {} is {}-D; the progress model's targets read the playtable's {}-D scene",
                dataset.root().display(),
                SCENE_FEATURE,
                dims.scene,
                disco_sim::SCENE_DIM
            );
        }
        let mut data = Self {
            dims,
            proprio: Vec::new(),
            scene: Vec::new(),
            actions: Vec::new(),
            episode_end: Vec::new(),
            targets: Vec::new(),
            tasks: config.tasks.len(),
        };
        for &e in episodes {
            let Some(info) = dataset.episodes().get(e) else {
                bail!(
                    "{}: episode {e} does not exist ({} episodes)",
                    dataset.root().display(),
                    dataset.num_episodes()
                );
            };
            let frames = info.frames();
            let start = data.episode_end.len();
            data.proprio.extend_from_slice(rows(&proprio_view, &frames));
            data.scene.extend_from_slice(rows(&scene_view, &frames));
            data.actions.extend_from_slice(rows(&action_view, &frames));
            let end = start + frames.len();
            data.episode_end
                .extend(std::iter::repeat_n(end, frames.len()));
            completion_targets(
                rows(&scene_view, &frames),
                &config.tasks,
                config.discount,
                config.horizon,
                &mut data.targets,
            );
        }
        Ok(data)
    }

    fn len(&self) -> usize {
        self.episode_end.len()
    }

    /// The input rows and targets of samples `ids`.
    fn fill(
        &self,
        ids: &[usize],
        normalizers: &DynamicsNormalizers,
        chunk: usize,
        inputs: &mut Vec<f32>,
        targets: &mut Vec<f32>,
    ) {
        let InputDims {
            proprio: p,
            scene: s,
            action: a,
        } = self.dims;
        inputs.clear();
        targets.clear();
        for &i in ids {
            let end = (i + chunk).min(self.episode_end[i]);
            push_input(
                normalizers,
                &self.proprio[i * p..(i + 1) * p],
                &self.scene[i * s..(i + 1) * s],
                &self.actions[i * a..end * a],
                chunk,
                inputs,
            );
            targets.extend_from_slice(&self.targets[i * self.tasks..(i + 1) * self.tasks]);
        }
    }
}

/// The values of `frames` in `view`.
fn rows<'a>(view: &FeatureView<'a, f32>, frames: &std::ops::Range<usize>) -> &'a [f32] {
    &view.values[frames.start * view.dim()..frames.end * view.dim()]
}

/// Binary cross-entropy of `logits` against soft `targets`, averaged: the numerically stable
/// `max(z, 0) − z·y + ln(1 + e^{−|z|})`.
fn cross_entropy(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    let stable = logits.clone().abs().neg().exp().log1p();
    (logits.clone().clamp_min(0.0) - logits * targets + stable).mean()
}

/// A progress model being trained.
pub struct ProgressTrainer {
    run: RunState,
    split: Split,
    config: ProgressModelConfig,
    train: ProgressTrainConfig,
    normalizers: DynamicsNormalizers,
    data: ProgressData,
    heldout: Option<ProgressData>,
    order: EpochOrder<Purpose>,
    device: Device,
    net: Mlp,
    optim: AdamW<Mlp>,
    last_heldout: Option<ProgressHeldout>,
}

/// Host buffers of one update.
#[derive(Default)]
pub(crate) struct StepBuffers {
    ids: Vec<usize>,
    inputs: Vec<f32>,
    targets: Vec<f32>,
}

impl ProgressTrainer {
    /// A fresh run into `run_dir` on `split.train` of `dataset`. Fails if `run_dir` already
    /// has checkpoints: resume it or choose another directory.
    pub fn new(
        dataset: &Dataset,
        split: Split,
        config: ProgressModelConfig,
        train: ProgressTrainConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self> {
        config.validate().map_err(anyhow::Error::msg)?;
        train.validate().map_err(anyhow::Error::msg)?;
        training::checkpoint::ensure_none(run_dir)?;
        let normalizers = DynamicsNormalizers::fit(dataset, &split.train, Modality::State)?;
        let (data, heldout) = load_split(dataset, &split, &config)?;
        create_run_dir::<ProgressMetricsLine>(run_dir)?;
        let device = device.clone().autodiff();
        let net = config.mlp(data.dims).init(&device, train.seed);
        Ok(Self {
            order: EpochOrder::new(train.seed, data.len()),
            optim: AdamW::new(ProgressTrainConfig::optimizer(), &net),
            run: RunState::fresh(run_dir, dataset),
            split,
            config,
            train,
            normalizers,
            data,
            heldout,
            device,
            net,
            last_heldout: None,
        })
    }

    /// Continues the run in `run_dir` from its newest checkpoint on the same episodes of
    /// `dataset`, with its settings except what `options` changes.
    pub fn resume(
        dataset: &Dataset,
        run_dir: &Path,
        options: ResumeOptions,
        device: &Device,
    ) -> Result<Self> {
        let sidecar_file = training::checkpoint::resolve(run_dir)?;
        let (sidecar, weights) =
            training::checkpoint::read_weights::<ProgressSidecar>(&sidecar_file)?;
        let ProgressSidecar {
            step,
            model: config,
            normalizer: normalizers,
            training: state,
            heldout: last_heldout,
            dims,
            ..
        } = sidecar;
        let mut train = state.config;
        options.apply(&mut train.steps, &mut train.lr);
        train.validate().map_err(anyhow::Error::msg)?;
        check_same_dataset(dataset, &state.dataset, state.dataset_frames)?;
        let split = Split {
            train: state.train_episodes,
            heldout: state.heldout_episodes,
        };
        let (data, heldout) = load_split(dataset, &split, &config)?;
        let context = || format!("resuming from {}", sidecar_file.display());
        let device = device.clone().autodiff();
        let net = Mlp::from_tensors(&config.mlp(dims), &weights, MODEL_PREFIX, &device)
            .with_context(context)?;
        let moments = TensorMap::read(sidecar_file.with_file_name(&state.optimizer))?;
        let optim = AdamW::from_tensors(
            ProgressTrainConfig::optimizer(),
            &net,
            &moments,
            OPTIMIZER_PREFIX,
            state.optimizer_steps,
        )
        .with_context(context)?;
        MetricsLog::<ProgressMetricsLine>::truncate(run_dir, step)?;
        Ok(Self {
            order: EpochOrder::new(train.seed, data.len()),
            optim,
            run: RunState::resumed(run_dir, dataset, step, sidecar_file),
            split,
            config,
            train,
            normalizers,
            data,
            heldout,
            device,
            net,
            last_heldout,
        })
    }

    pub fn step(&self) -> u64 {
        self.run.step
    }

    pub fn train_config(&self) -> &ProgressTrainConfig {
        &self.train
    }

    pub fn num_samples(&self) -> usize {
        self.data.len()
    }

    /// Trains up to the configured number of steps.
    pub fn run(&mut self) -> Result<(TrainSummary, Option<ProgressHeldout>)> {
        let summary = training::run(self)?;
        Ok((summary, self.last_heldout.clone()))
    }

    /// The current weights on the held-out episodes (none when there are none).
    fn evaluate_heldout(&self) -> Option<ProgressHeldout> {
        let data = self.heldout.as_ref()?;
        let net = self.net.valid();
        let device = self.device.clone().inner();
        let (mut inputs, mut targets) = (Vec::new(), Vec::new());
        let mut predicted = Vec::with_capacity(data.targets.len());
        let mut loss_sum = 0.0f64;
        let ids: Vec<usize> = (0..data.len()).collect();
        for chunk in ids.chunks(EVAL_ROWS) {
            data.fill(
                chunk,
                &self.normalizers,
                self.config.chunk,
                &mut inputs,
                &mut targets,
            );
            let rows = chunk.len();
            let x = Tensor::<2>::from_data(
                TensorData::new(inputs.clone(), [rows, inputs.len() / rows]),
                &device,
            );
            let y = Tensor::<2>::from_data(
                TensorData::new(targets.clone(), [rows, data.tasks]),
                &device,
            );
            let logits = net.forward(x);
            let loss: f32 = cross_entropy(logits.clone(), y).into_scalar();
            loss_sum += f64::from(loss) * rows as f64;
            let p: Vec<f32> = burn::tensor::activation::sigmoid(logits)
                .into_data()
                .try_into_vec_as()
                .expect("f32 outputs");
            predicted.extend(p);
        }
        let soon = self.config.discount.powi(AUC_WITHIN as i32);
        let auc = (0..data.tasks)
            .map(|k| {
                let column = |v: &[f32]| -> Vec<f32> {
                    v.iter().skip(k).step_by(data.tasks).copied().collect()
                };
                let labels: Vec<bool> = column(&data.targets).iter().map(|&y| y >= soon).collect();
                auc(&column(&predicted), &labels)
            })
            .collect();
        Some(ProgressHeldout {
            frames: data.len(),
            loss: (loss_sum / data.len().max(1) as f64) as f32,
            within: AUC_WITHIN,
            auc,
        })
    }
}

/// The area under the ROC curve of `scores` for `labels` (ties count a half), absent when one
/// class is empty.
fn auc(scores: &[f32], labels: &[bool]) -> Option<f64> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let (positives, negatives) = (
        labels.iter().filter(|&&l| l).count(),
        labels.iter().filter(|&&l| !l).count(),
    );
    if positives == 0 || negatives == 0 {
        return None;
    }
    // Mann–Whitney: the positives' rank sum, ties at their mean rank.
    let mut rank_sum = 0.0f64;
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && scores[order[j + 1]] == scores[order[i]] {
            j += 1;
        }
        let mean_rank = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += (i..=j).filter(|&r| labels[order[r]]).count() as f64 * mean_rank;
        i = j + 1;
    }
    let p = positives as f64;
    Some((rank_sum - p * (p + 1.0) / 2.0) / (p * negatives as f64))
}

fn load_split(
    dataset: &Dataset,
    split: &Split,
    config: &ProgressModelConfig,
) -> Result<(ProgressData, Option<ProgressData>)> {
    let data = ProgressData::load(dataset, &split.train, config)?;
    if data.len() == 0 {
        bail!(
            "{}: the training episodes have no frames",
            dataset.root().display()
        );
    }
    let heldout = if split.heldout.is_empty() {
        None
    } else {
        Some(ProgressData::load(dataset, &split.heldout, config)?)
    };
    Ok((data, heldout))
}

impl Trainable for ProgressTrainer {
    type Line = ProgressMetricsLine;
    type Buffers = StepBuffers;

    fn schedule(&self) -> Schedule {
        self.train.schedule()
    }

    fn run_state(&self) -> &RunState {
        &self.run
    }

    fn loss(&mut self, s: u64, buffers: &mut StepBuffers) -> Tensor<1> {
        let b = self.train.batch_size;
        self.order.batch(s, b, &mut buffers.ids);
        self.data.fill(
            &buffers.ids,
            &self.normalizers,
            self.config.chunk,
            &mut buffers.inputs,
            &mut buffers.targets,
        );
        let width = buffers.inputs.len() / b;
        let x = Tensor::<2>::from_data(
            TensorData::new(buffers.inputs.clone(), [b, width]),
            &self.device,
        );
        let y = Tensor::<2>::from_data(
            TensorData::new(buffers.targets.clone(), [b, self.data.tasks]),
            &self.device,
        );
        cross_entropy(self.net.forward(x), y)
    }

    fn checkpoint(&mut self, loss: f32) -> Result<()> {
        let heldout = self.evaluate_heldout();
        let sidecar = ProgressSidecar {
            format: SIDECAR_FORMAT.to_string(),
            step: self.run.step,
            weights: String::new(),
            model: self.config.clone(),
            dims: self.data.dims,
            normalizer: self.normalizers.clone(),
            training: ProgressTrainingState {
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
            git_revision: self.run.git_revision.clone(),
            created_unix_s: unix_now(),
        };
        let weights = self.net.to_tensors(MODEL_PREFIX);
        let moments = self.optim.to_tensors(OPTIMIZER_PREFIX);
        self.run
            .save(sidecar, [&weights, &moments], self.train.keep_checkpoints)?;
        self.last_heldout = heldout;
        Ok(())
    }

    fn update(&mut self, s: u64, loss: Tensor<1>) {
        let grads = loss.backward();
        self.net = self.optim.step(self.net.clone(), &grads, self.train.lr);
        self.run.step = s + 1;
    }

    fn metrics_line(&self, s: u64, loss: f32, samples_per_s: f64) -> ProgressMetricsLine {
        ProgressMetricsLine {
            step: s + 1,
            loss,
            samples_per_s,
        }
    }
}

/// Runs `disco train progress`; returns the final checkpoint's sidecar.
pub fn run_train_progress(args: &TrainProgressSpec) -> Result<PathBuf> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let device = args.device.device()?;
    let mut trainer = if args.resume {
        ProgressTrainer::resume(&dataset, &args.out, args.schedule.resume_options(), &device)?
    } else {
        let split = Split::read(&args.data)?;
        let mut train = ProgressTrainConfig::default();
        args.schedule.apply(ScheduleFields {
            steps: &mut train.steps,
            batch_size: &mut train.batch_size,
            lr: &mut train.lr,
            seed: &mut train.seed,
            checkpoint_every: &mut train.checkpoint_every,
        });
        ProgressTrainer::new(
            &dataset,
            split,
            args.model.clone(),
            train,
            &args.out,
            &device,
        )?
    };
    crate::say!(
        "training the progress model ({} tasks, {}-action chunks, γ {}) on {} ({} frames) for steps {}..{} (batch {}) into {}",
        trainer.config.tasks.len(),
        trainer.config.chunk,
        trainer.config.discount,
        args.data.display(),
        trainer.num_samples(),
        trainer.step(),
        trainer.train_config().steps,
        trainer.train_config().batch_size,
        args.out.display()
    );
    let (s, heldout) = trainer.run()?;
    crate::say!(
        "step {}: loss {:.5} (first {:.5}), {:.0} samples/s; checkpoint {}",
        s.steps,
        s.final_loss,
        s.first_loss,
        s.samples_per_s,
        s.checkpoint.display()
    );
    if let Some(h) = heldout {
        let aucs: Vec<String> = trainer
            .config
            .tasks
            .iter()
            .zip(&h.auc)
            .map(|(t, a)| match a {
                Some(a) => format!("{t} {a:.3}"),
                None => format!("{t} –"),
            })
            .collect();
        crate::say!(
            "held-out ({} frames): cross-entropy {:.5}; AUC of completion within {} steps: {}",
            h.frames,
            h.loss,
            h.within,
            aucs.join(", ")
        );
    }
    Ok(s.checkpoint)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_counts_ordered_pairs_and_ties_half() {
        let labels = [false, true, false, true];
        assert_eq!(auc(&[0.1, 0.9, 0.2, 0.8], &labels), Some(1.0));
        assert_eq!(auc(&[0.9, 0.1, 0.8, 0.2], &labels), Some(0.0));
        assert_eq!(auc(&[0.5; 4], &labels), Some(0.5));
        assert_eq!(auc(&[0.1, 0.2], &[true, true]), None);
    }
}
