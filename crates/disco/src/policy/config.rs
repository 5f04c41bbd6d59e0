//! What a policy is (architecture, horizons, sampler) and how it is trained, with the `cpu` and
//! `paper` presets. Both configurations are burn `Config`s: builders (`with_*`) and serde, so a
//! checkpoint's sidecar stores them verbatim and a resumed run continues with exactly them.

use burn::config::Config;
use disco_data::{ACTION, OBS_ENV_STATE, OBS_STATE};
use disco_nn::burn;
use disco_nn::lora::LoraConfig;
use disco_nn::{ConditionalUnet1DConfig, DdimConfig, EmaConfig, ImageEncoderConfig};
use serde::{Deserialize, Serialize};

use crate::training::Schedule;
use disco_nn::AdamWConfig;

/// The playtable's observation row: proprio (8) then scene state (24).
pub const OBS_FEATURES: [&str; 2] = [OBS_STATE, OBS_ENV_STATE];
/// The feature a playtable policy predicts.
pub const ACTION_FEATURE: &str = ACTION;

/// A low-dimensional diffusion policy (the reference's `DiffusionUnetLowdimPolicy` with
/// `obs_as_global_cond`): the last `n_obs_steps` observation rows, normalised and flattened
/// time-major, condition a U-Net that denoises a chunk of `horizon` actions.
///
/// Chunk slot `k` is the action at time `t − (n_obs_steps − 1) + k`, where `t` is the time of
/// the newest observation: slot `n_obs_steps − 1` is "now" (the reference's
/// `oa_step_convention`), slot 0 is `t − 1` for two observation steps.
#[derive(Config, Debug, PartialEq)]
pub struct PolicyConfig {
    /// The noise-prediction network: `input_dim` is the action dimension and
    /// `global_cond_dim` is `n_obs_steps ×` the observation dimension.
    pub unet: ConditionalUnet1DConfig,
    /// Dataset features concatenated, in this order, into one observation row
    /// (proprio then the 24-D scene state for the playtable).
    #[config(default = "OBS_FEATURES.map(String::from).to_vec()")]
    pub obs_features: Vec<String>,
    /// The dataset feature the policy predicts.
    #[config(default = "ACTION_FEATURE.to_string()")]
    pub action_feature: String,
    /// Observation frames in the condition (To).
    #[config(default = 2)]
    pub n_obs_steps: usize,
    /// Actions per predicted chunk (Tp).
    #[config(default = 16)]
    pub horizon: usize,
    /// Actions executed per chunk by default (Ta), from the "now" slot on. It also sets the
    /// training windows' end padding (`Ta − 1`), as in the reference. DynaGuide's guided path
    /// executes 14 instead (slots 1..15): pass that to [`super::ActionChunks::executed`].
    #[config(default = 8)]
    pub n_action_steps: usize,
    /// DDIM steps per sampled chunk.
    #[config(default = 10)]
    pub num_inference_steps: usize,
    /// The noise schedule and DDIM settings (shared by training's forward process).
    #[config(default = "DdimConfig::new()")]
    pub ddim: DdimConfig,
    /// Extra global conditioning on the task (issue 8's conditioning controls): appended to
    /// the normalised observation history, inside `unet.global_cond_dim`. None for the base
    /// and for ordinary students.
    #[config(default = "None")]
    pub task_condition: Option<TaskCondition>,
    /// Low-rank adapters on every convolution of `unet` ([`disco_nn::lora`]), trained on a
    /// frozen trunk (`disco distill --adapters`): the checkpoint holds them beside the trunk's
    /// weights (`….lora_a`, `….lora_b`) and a loaded policy samples with them folded in. None
    /// for a plain network.
    #[config(default = "None")]
    pub adapters: Option<LoraConfig>,
    /// What one observation step is made of: the low-dim row of `obs_features` alone
    /// (`state`, what every checkpoint before the image modality holds), or camera images,
    /// each through its own encoder, beside it.
    #[config(default = "Modality::State")]
    pub modality: Modality,
}

/// The observation modality of a policy. A sidecar without the field (every checkpoint from
/// before the image modality) reads as `state`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Modality {
    /// The normalised low-dim row of `obs_features` (the reference's lowdim policy).
    #[default]
    State,
    /// The reference's hybrid image policy (robomimic's obs encoder): per step, each camera's
    /// image through its own [`disco_nn::ImageEncoder`], trained from scratch with the U-Net,
    /// then the normalised low-dim row of `obs_features` (the proprio state by default),
    /// concatenated in that order (cameras as listed, low-dim last).
    Image { cameras: Vec<PolicyCamera> },
}

/// One camera an image policy observes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyCamera {
    /// Its name (`static`, `gripper`): the key of its encoder's weights,
    /// `obs_encoder.<name>.*`, and the camera a rollout renders.
    pub name: String,
    /// The dataset's image feature (`observation.images.<name>`).
    pub feature: String,
    /// Its encoder, at the dataset's image size.
    pub encoder: ImageEncoderConfig,
}

/// [`Modality`] as stored, read through an `Option` so that a missing field is `state`
/// (serde hands a missing field to `deserialize_option` as none, and fails for other types).
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
enum StoredModality {
    State,
    Image { cameras: Vec<PolicyCamera> },
}

impl<'de> Deserialize<'de> for Modality {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(match Option::<StoredModality>::deserialize(d)? {
            None | Some(StoredModality::State) => Modality::State,
            Some(StoredModality::Image { cameras }) => Modality::Image { cameras },
        })
    }
}

impl Modality {
    /// The cameras observed (none for `state`).
    pub fn cameras(&self) -> &[PolicyCamera] {
        match self {
            Modality::State => &[],
            Modality::Image { cameras } => cameras,
        }
    }

    /// Width of the image features of one observation step (0 for `state`).
    pub fn image_dim(&self) -> usize {
        self.cameras().iter().map(|c| c.encoder.feature_dim).sum()
    }
}

/// What a task-conditioned student is told about its task: one vector per task, appended to
/// the observation history in training (each episode its task's, or for the shuffled control
/// a random task's) and in sampling (the task being evaluated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskCondition {
    pub kind: TaskConditionKind,
    /// The tasks and their vectors, all equally wide.
    pub tasks: Vec<String>,
    pub vectors: Vec<Vec<f32>>,
    /// Training paired every episode with a task drawn at random for that episode (fixed per
    /// episode, independent of its task): the control that shows what the condition carries.
    pub shuffled: bool,
    /// Per training sample, the probability that its condition is replaced by zeros (no
    /// task), so the policy also learns the unconditioned prediction: what
    /// [`DiffusionPolicy::set_no_task`](super::DiffusionPolicy::set_no_task) shows it and
    /// what goal guidance extrapolates away from. 0 (and absent in older checkpoints): every
    /// sample keeps its condition.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dropout: f32,
}

fn is_zero(p: &f32) -> bool {
    *p == 0.0
}

/// Where a [`TaskCondition`]'s vectors come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskConditionKind {
    /// A one-hot task ID.
    TaskId,
    /// An embedding of the task's goal examples (the guidance demos): the mean final scene
    /// state of its goal segments, in the policy's normalised units.
    GoalDemo,
}

impl TaskCondition {
    /// One-hot vectors for `tasks`.
    pub fn task_id(tasks: Vec<String>, shuffled: bool) -> Self {
        let n = tasks.len();
        let vectors = (0..n)
            .map(|i| (0..n).map(|j| f32::from(u8::from(i == j))).collect())
            .collect();
        TaskCondition {
            kind: TaskConditionKind::TaskId,
            tasks,
            vectors,
            shuffled,
            dropout: 0.0,
        }
    }

    /// Width of every vector (0 without tasks).
    pub fn width(&self) -> usize {
        self.vectors.first().map_or(0, Vec::len)
    }

    /// The vector of `task`, if it is one of the condition's tasks.
    pub fn vector(&self, task: &str) -> Option<&[f32]> {
        let i = self.tasks.iter().position(|t| t == task)?;
        Some(&self.vectors[i])
    }

    /// The index of `task` in [`tasks`](Self::tasks).
    pub fn index(&self, task: &str) -> Option<usize> {
        self.tasks.iter().position(|t| t == task)
    }

    fn validate(&self) -> Result<(), String> {
        let w = self.width();
        if self.tasks.is_empty() || self.tasks.len() != self.vectors.len() || w == 0 {
            return Err("task_condition needs one non-empty vector per task".into());
        }
        if self.vectors.iter().any(|v| v.len() != w) {
            return Err("task_condition's vectors differ in width".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!(
                "task_condition's dropout {} must be in [0, 1)",
                self.dropout
            ));
        }
        Ok(())
    }
}

impl PolicyConfig {
    /// Width of one observation step's feature (images' features, then the low-dim row).
    pub fn obs_dim(&self) -> usize {
        (self.unet.global_cond_dim - self.condition_dim()) / self.n_obs_steps.max(1)
    }

    /// Width of one step's low-dim row (`obs_features`, what the obs normalizer covers): the
    /// whole step for a state policy.
    pub fn lowdim_dim(&self) -> usize {
        self.obs_dim().saturating_sub(self.modality.image_dim())
    }

    /// Width of the task condition appended to the observation history (0 without one).
    pub fn condition_dim(&self) -> usize {
        self.task_condition.as_ref().map_or(0, TaskCondition::width)
    }

    /// This policy with `condition` appended to its global conditioning.
    pub fn conditioned_on(mut self, condition: TaskCondition) -> Self {
        self.unet.global_cond_dim += condition.width() - self.condition_dim();
        self.task_condition = Some(condition);
        self
    }

    /// Width of one action.
    pub fn action_dim(&self) -> usize {
        self.unet.input_dim
    }

    /// `n` actions executed per chunk, checked to fit in the chunk from its now slot (the
    /// command line's `--executed-steps`, Python's `n_action_steps`).
    pub fn checked_executed_steps(&self, n: usize) -> Result<usize, String> {
        if n == 0 || self.now_slot() + n > self.horizon {
            return Err(format!(
                "--executed-steps {n}: the chunk has {} steps from the now slot {}",
                self.horizon - self.now_slot(),
                self.now_slot()
            ));
        }
        Ok(n)
    }

    /// The chunk slot of the current time step (`n_obs_steps − 1`).
    pub fn now_slot(&self) -> usize {
        self.n_obs_steps - 1
    }

    /// Checks the horizons against each other and the network, so that a bad configuration
    /// fails before training instead of as a panic inside the U-Net.
    pub fn validate(&self) -> Result<(), String> {
        let levels = self.unet.down_dims.len();
        if levels == 0 {
            return Err("unet.down_dims is empty".into());
        }
        if self.n_obs_steps == 0 || self.n_action_steps == 0 || self.horizon == 0 {
            return Err("n_obs_steps, n_action_steps and horizon must be positive".into());
        }
        let factor = 1 << (levels - 1);
        if !self.horizon.is_multiple_of(factor) {
            return Err(format!(
                "horizon {} is not divisible by 2^(levels − 1) = {factor} for down_dims {:?}",
                self.horizon, self.unet.down_dims
            ));
        }
        if self.now_slot() + self.n_action_steps > self.horizon {
            return Err(format!(
                "n_obs_steps − 1 + n_action_steps = {} exceeds the horizon {}",
                self.now_slot() + self.n_action_steps,
                self.horizon
            ));
        }
        if let Some(c) = &self.task_condition {
            c.validate()?;
        }
        if let Some(a) = &self.adapters {
            a.validate()?;
        }
        if let Modality::Image { cameras } = &self.modality {
            if cameras.is_empty() {
                return Err("the image modality needs at least one camera".into());
            }
            if let Some((i, c)) = cameras
                .iter()
                .enumerate()
                .find(|(i, c)| cameras[..*i].iter().any(|d| d.name == c.name))
            {
                return Err(format!("camera {:?} is listed twice (entry {i})", c.name));
            }
            if self.task_condition.is_some() {
                return Err("task conditioning is not supported with the image modality".into());
            }
        }
        let history = self.unet.global_cond_dim.checked_sub(self.condition_dim());
        if !history.is_some_and(|h| h > 0 && h.is_multiple_of(self.n_obs_steps)) {
            return Err(format!(
                "unet.global_cond_dim {} is not n_obs_steps ({}) × an observation width + the task condition's {}",
                self.unet.global_cond_dim,
                self.n_obs_steps,
                self.condition_dim()
            ));
        }
        let n_train = self.ddim.num_train_timesteps;
        if !(1..=n_train).contains(&self.num_inference_steps) {
            return Err(format!(
                "num_inference_steps {} is outside 1..={n_train}",
                self.num_inference_steps
            ));
        }
        Ok(())
    }
}

/// How a policy is trained: the reference's lowdim settings by default (ε-MSE, AdamW
/// lr 1e-4 with betas 0.95/0.999 and weight decay 1e-6, cosine schedule after 500 warmup steps,
/// EMA with power 0.75, batch 256, seed 42).
#[derive(Config, Debug, PartialEq)]
pub struct TrainConfig {
    /// Optimiser updates in the whole run (the cosine schedule's length).
    #[config(default = 10_000)]
    pub steps: u64,
    #[config(default = 256)]
    pub batch_size: usize,
    /// Peak learning rate.
    #[config(default = 1e-4)]
    pub lr: f64,
    /// Linear warmup from 0 to `lr` over this many updates.
    #[config(default = 500)]
    pub warmup_steps: u64,
    #[config(default = "AdamWConfig::new()")]
    pub optimizer: AdamWConfig,
    #[config(default = "EmaConfig::new()")]
    pub ema: EmaConfig,
    /// Seeds the initial weights, the window order and the per-step noise.
    #[config(default = 42)]
    pub seed: u64,
    /// A checkpoint every this many updates (and always at the end).
    #[config(default = 1000)]
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (the newest); older ones are deleted.
    #[config(default = 2)]
    pub keep_checkpoints: usize,
    /// A metrics line every this many updates.
    #[config(default = 50)]
    pub log_every: u64,
    /// The network's top-level parts that train (`step_encoder`, `down`, `mid`, `up`,
    /// `final_block`, `final_conv`); the others stay frozen at their initial weights (a
    /// frozen-backbone head: `final_block,final_conv`). None: every part trains.
    #[config(default = "None")]
    pub trainable: Option<Vec<String>>,
    /// Train low-rank adapters of this shape on every convolution instead of the network's
    /// own weights, which stay frozen at the init's: AdamW and the EMA hold the adapters
    /// alone, and the policy ([`PolicyConfig::adapters`]) carries them. None: no adapters.
    #[config(default = "None")]
    pub adapters: Option<LoraConfig>,
}

impl TrainConfig {
    /// A student's fine-tuning on teacher data (`disco distill`): the reference's optimiser
    /// and EMA, a shorter run on smaller batches (a teacher dataset holds thousands of frames,
    /// not hundreds of thousands) with a short warmup.
    pub fn student() -> Self {
        TrainConfig::new()
            .with_steps(2000)
            .with_batch_size(64)
            .with_warmup_steps(100)
            .with_checkpoint_every(500)
    }

    /// The learning rate of update `step` (0-based): diffusers' `cosine` schedule,
    /// `lr·s/w` for `s < w`, then `lr·max(0, ½(1 + cos(π·(s − w)/max(1, S − w))))`, stepped
    /// every update (so the very first update has rate 0 when there is a warmup).
    pub fn lr_at(&self, step: u64) -> f64 {
        let w = self.warmup_steps;
        if step < w {
            return self.lr * step as f64 / w as f64;
        }
        let progress = (step - w) as f64 / self.steps.saturating_sub(w).max(1) as f64;
        self.lr * (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
    }

    /// The part of these settings that the shared training loop follows.
    pub fn schedule(&self) -> Schedule {
        Schedule {
            steps: self.steps,
            batch_size: self.batch_size,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            log_every: self.log_every,
        }
    }

    /// Checks the settings that would otherwise fail deep inside a run.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(parts) = &self.trainable {
            let known = super::train::UNET_PARTS;
            if parts.is_empty() {
                return Err("trainable names no part: leave it out to train every part".into());
            }
            if let Some(p) = parts.iter().find(|p| !known.contains(&p.as_str())) {
                return Err(format!("trainable part {p:?} is none of {known:?}"));
            }
        }
        if let Some(a) = &self.adapters {
            if self.trainable.is_some() {
                return Err("adapters train on a frozen network: trainable does not apply".into());
            }
            a.validate()?;
        }
        crate::training::check_lr(self.lr)?;
        self.schedule().validate()
    }
}

/// Named architecture + training settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Small networks that train on a 2-core CPU: U-Net down_dims [64, 128, 256]; dynamics
    /// transformer 3 layers × 128. Tests and the quick pipeline.
    Cpu,
    /// The reference's sizes: U-Net down_dims [256, 512, 1024]; dynamics 6 layers × 384.
    Paper,
}

impl Preset {
    /// The policy for observation rows of `obs_dim` and actions of `action_dim` (kernel 5,
    /// FiLM, step embedding 256, GroupNorm 8 in both presets, as DynaGuide's base policy).
    pub fn policy(self, obs_dim: usize, action_dim: usize) -> PolicyConfig {
        self.policy_with_history(obs_dim, action_dim, 2)
    }

    /// [`policy`](Self::policy) conditioned on the last `n_obs_steps` observations instead of
    /// the reference's 2 (the condition grows with it).
    pub fn policy_with_history(
        self,
        obs_dim: usize,
        action_dim: usize,
        n_obs_steps: usize,
    ) -> PolicyConfig {
        let down_dims = match self {
            Preset::Cpu => vec![64, 128, 256],
            Preset::Paper => vec![256, 512, 1024],
        };
        let unet = ConditionalUnet1DConfig::new(action_dim, n_obs_steps * obs_dim)
            .with_down_dims(down_dims)
            .with_kernel_size(5)
            .with_diffusion_step_embed_dim(256)
            .with_cond_predict_scale(true);
        PolicyConfig::new(unet).with_n_obs_steps(n_obs_steps)
    }

    /// [`policy_with_history`](Self::policy_with_history) observing `modality` beside the
    /// `lowdim_dim`-wide rows of `obs_features`.
    pub fn policy_with_modality(
        self,
        obs_features: Vec<String>,
        lowdim_dim: usize,
        action_dim: usize,
        n_obs_steps: usize,
        modality: Modality,
    ) -> PolicyConfig {
        let obs_dim = lowdim_dim + modality.image_dim();
        self.policy_with_history(obs_dim, action_dim, n_obs_steps)
            .with_obs_features(obs_features)
            .with_modality(modality)
    }

    /// The training settings: the reference's, with a run length and checkpoint interval
    /// that suit each size (override with the builder or the command line).
    pub fn training(self) -> TrainConfig {
        match self {
            Preset::Cpu => TrainConfig::new()
                .with_steps(10_000)
                .with_checkpoint_every(1000),
            Preset::Paper => TrainConfig::new()
                .with_steps(100_000)
                .with_checkpoint_every(5000),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checkpoints written before condition dropout existed keep loading: a task condition
    /// without `dropout` reads as 0, and 0 is not written.
    #[test]
    fn a_condition_from_before_dropout_reads_as_none_and_bad_rates_are_refused() {
        let mut c = TaskCondition::task_id(vec!["a".into(), "b".into()], false);
        let mut json = serde_json::to_value(&c).unwrap();
        assert!(json.get("dropout").is_none(), "0 is not written");
        json.as_object_mut().unwrap().remove("dropout");
        assert_eq!(serde_json::from_value::<TaskCondition>(json).unwrap(), c);
        c.dropout = 1.0;
        assert!(c.validate().unwrap_err().contains("dropout"));
        c.dropout = 0.2;
        let back: TaskCondition =
            serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back.dropout, 0.2);
    }

    #[test]
    fn cosine_schedule_matches_diffusers() {
        let c = TrainConfig::new()
            .with_lr(1.0)
            .with_warmup_steps(10)
            .with_steps(110);
        assert_eq!(c.lr_at(0), 0.0);
        assert_eq!(c.lr_at(5), 0.5);
        assert_eq!(c.lr_at(10), 1.0);
        assert!((c.lr_at(60) - 0.5).abs() < 1e-12);
        assert!(c.lr_at(110).abs() < 1e-12);
    }

    #[test]
    fn presets_validate_and_bad_horizons_are_rejected() {
        for p in [Preset::Cpu, Preset::Paper] {
            let c = p.policy(32, 7);
            c.validate().unwrap();
            assert_eq!((c.obs_dim(), c.action_dim(), c.now_slot()), (32, 7, 1));
        }
        let c = Preset::Cpu.policy(32, 7).with_n_action_steps(16);
        assert!(c.validate().unwrap_err().contains("exceeds the horizon"));
        let c = Preset::Cpu.policy(32, 7).with_horizon(10);
        assert!(c.validate().unwrap_err().contains("not divisible"));
        // DynaGuide's 14 executed steps fit: slots 1..15 of 16.
        Preset::Cpu
            .policy(32, 7)
            .with_n_action_steps(14)
            .validate()
            .unwrap();
    }

    fn camera(name: &str) -> PolicyCamera {
        PolicyCamera {
            name: name.into(),
            feature: format!("observation.images.{name}"),
            encoder: ImageEncoderConfig::new(40, 40),
        }
    }

    #[test]
    fn image_policies_split_their_step_into_images_and_lowdim_and_state_sidecars_still_parse() {
        let modality = Modality::Image {
            cameras: vec![camera("static"), camera("gripper")],
        };
        let c = Preset::Cpu.policy_with_modality(vec![OBS_STATE.into()], 8, 7, 2, modality);
        c.validate().unwrap();
        assert_eq!((c.obs_dim(), c.lowdim_dim()), (8 + 128, 8));
        assert_eq!(c.unet.global_cond_dim, 2 * 136);
        let json = serde_json::to_value(&c).unwrap();
        assert_eq!(json["modality"]["kind"], "image");
        assert_eq!(serde_json::from_value::<PolicyConfig>(json).unwrap(), c);
        // A sidecar written before the modality existed has no such field: a state policy.
        let mut old = serde_json::to_value(Preset::Cpu.policy(32, 7)).unwrap();
        old.as_object_mut().unwrap().remove("modality");
        let old: PolicyConfig = serde_json::from_value(old).unwrap();
        assert_eq!((&old.modality, old.lowdim_dim()), (&Modality::State, 32));
        let twice = Modality::Image {
            cameras: vec![camera("static"), camera("static")],
        };
        let c = Preset::Cpu.policy_with_modality(vec![OBS_STATE.into()], 8, 7, 2, twice);
        assert!(c.validate().unwrap_err().contains("listed twice"), "{c:?}");
    }
}
