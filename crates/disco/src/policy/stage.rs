//! The policy's training stages as typed jobs: a base policy on play data
//! ([`TrainPolicySpec`], `disco train policy`) and a student on teacher data
//! ([`DistillSpec`], `disco distill`), each run by [`Trainer`]. Their flags are
//! [`crate::cli::TrainPolicyArgs`] and [`crate::cli::DistillArgs`].

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use disco_data::{Dataset, OBS_STATE};
use disco_nn::lora::LoraConfig;
use disco_nn::ComputeDevice;
use disco_nn::ImageEncoderConfig;
use serde::{Deserialize, Serialize};

use super::data::feature_rows;
use super::{
    checkpoint, feature_dim, read_train_episodes, Modality, PolicyCamera, Preset, TaskCondition,
    TaskConditionKind, TrainConfig, Trainer, ACTION_FEATURE, OBS_FEATURES,
};
use crate::modality::ModalityChoice;
use crate::training::ScheduleFields;
pub use crate::training::ScheduleOverrides;

/// `train` with the schedule's changes applied.
fn with_schedule(args: &ScheduleOverrides, mut train: TrainConfig) -> TrainConfig {
    args.apply(ScheduleFields {
        steps: &mut train.steps,
        batch_size: &mut train.batch_size,
        lr: &mut train.lr,
        seed: &mut train.seed,
        checkpoint_every: &mut train.checkpoint_every,
    });
    train
}

/// What `disco train policy` trains: a base policy on a play dataset's training episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainPolicySpec {
    /// Play dataset (from `disco play`); trains on the episodes its split marks "train".
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl.
    pub out: PathBuf,
    /// Network size and default schedule.
    pub preset: Preset,
    /// U-Net widths per level instead of the preset's (empty: the preset's).
    #[serde(default)]
    pub down_dims: Vec<usize>,
    /// Observation frames the policy is conditioned on (To; the reference's 2). The chunk
    /// starts at the oldest, so To − 1 + 8 executed actions must fit its 16 slots.
    pub n_obs_steps: usize,
    pub observe: Observation,
    /// Continue the run in `out` from its newest checkpoint, with its settings.
    pub resume: bool,
    pub schedule: ScheduleOverrides,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    #[serde(default)]
    pub device: ComputeDevice,
}

impl TrainPolicySpec {
    /// A base policy on `data` into `out` with every other setting at `disco train policy`'s
    /// default (the cpu preset, two observation frames, the state); callers set what differs
    /// with struct update syntax.
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            data: data.into(),
            out: out.into(),
            preset: Preset::Cpu,
            down_dims: Vec::new(),
            n_obs_steps: 2,
            observe: Observation::default(),
            resume: false,
            schedule: ScheduleOverrides::default(),
            device: ComputeDevice::Cpu,
        }
    }
}

/// What a new policy observes (`disco train policy`, and `disco distill` from scratch); a
/// resumed run, or a student from `init`, observes what that policy does.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// What the policy observes: the state (proprio + scene), or camera images (each through
    /// its own ResNet18 encoder, trained with the U-Net) beside the proprio state.
    pub modality: ModalityChoice,
    /// The cameras of the image modality (static, gripper), each at the size
    /// the dataset stores it (default: static).
    pub cameras: Vec<String>,
}

impl Observation {
    /// Whether anything other than the default (the state) was asked for.
    fn is_default(&self) -> bool {
        self.modality == ModalityChoice::State && self.cameras.is_empty()
    }

    /// The modality these ask a fresh policy on `dataset` to observe (an image policy without
    /// cameras sees [`policy_cameras`]'s default).
    fn modality(&self, dataset: &Dataset) -> Result<Modality> {
        match self.modality {
            ModalityChoice::State if !self.cameras.is_empty() => {
                bail!("--cameras needs --modality image")
            }
            ModalityChoice::State => Ok(Modality::State),
            ModalityChoice::Image => image_modality(dataset, &policy_cameras(&self.cameras)),
        }
    }
}

/// The cameras an image policy asked for `named` cameras observes: those, or the static one
/// when none are named (`--cameras`, a pipeline's `base.cameras`).
pub fn policy_cameras(named: &[String]) -> Vec<&str> {
    if named.is_empty() {
        vec!["static"]
    } else {
        named.iter().map(String::as_str).collect()
    }
}

/// The image modality for `cameras` of `dataset`: each camera's encoder at the size the
/// dataset stores its frames. Fails naming the dataset and the feature for a camera it lacks.
pub fn image_modality<S: AsRef<str>>(dataset: &Dataset, cameras: &[S]) -> Result<Modality> {
    let cameras = cameras
        .iter()
        .map(|name| {
            let name = name.as_ref();
            let feature = format!("observation.images.{name}");
            let size = dataset
                .spec()
                .feature(&feature)
                .and_then(|f| f.image_size())
                .with_context(|| {
                    format!(
                        "{}: no image feature `{feature}` for camera {name:?} (record it with `disco play --camera {name}`)",
                        dataset.root().display()
                    )
                })?;
            Ok(PolicyCamera {
                name: name.to_string(),
                feature,
                encoder: ImageEncoderConfig::new(size.height, size.width),
            })
        })
        .collect::<Result<_>>()?;
    Ok(Modality::Image { cameras })
}

/// A fresh policy of `preset` for `dataset`'s layout, conditioned on `n_obs_steps` frames of
/// `modality` (an image policy sees the proprio state beside its cameras).
fn fresh_policy(
    dataset: &Dataset,
    preset: Preset,
    down_dims: &[usize],
    n_obs_steps: usize,
    modality: Modality,
) -> Result<super::PolicyConfig> {
    let action_dim = feature_dim(dataset, &[ACTION_FEATURE])?;
    let policy = match modality {
        Modality::State => {
            let obs_dim = feature_dim(dataset, &OBS_FEATURES)?;
            preset.policy_with_history(obs_dim, action_dim, n_obs_steps)
        }
        image => {
            let lowdim = feature_dim(dataset, &[OBS_STATE])?;
            let features = vec![OBS_STATE.to_string()];
            preset.policy_with_modality(features, lowdim, action_dim, n_obs_steps, image)
        }
    };
    let mut policy = policy;
    if !down_dims.is_empty() {
        policy.unet.down_dims = down_dims.to_vec();
    }
    policy.validate().map_err(|e| {
        anyhow::anyhow!("--n-obs-steps {n_obs_steps}, --down-dims {down_dims:?}: {e}")
    })?;
    Ok(policy)
}

fn open(path: &Path) -> Result<Dataset> {
    Dataset::open(path).with_context(|| format!("cannot open the dataset {}", path.display()))
}

/// Runs `disco train policy`.
pub fn run_train_policy(args: TrainPolicySpec) -> Result<()> {
    let dataset = open(&args.data)?;
    let device = args.device.device()?;
    let trainer = if args.resume {
        Trainer::resume(&dataset, &args.out, args.schedule.resume_options(), &device)?
    } else {
        let episodes = read_train_episodes(&args.data)?;
        let modality = args.observe.modality(&dataset)?;
        let policy = fresh_policy(
            &dataset,
            args.preset,
            &args.down_dims,
            args.n_obs_steps,
            modality,
        )?;
        let train = with_schedule(&args.schedule, args.preset.training());
        Trainer::new(&dataset, episodes, policy, train, &args.out, &device)?
    };
    train(trainer, &args.data, &args.out)
}

/// What `disco distill` trains: a student, by ordinary diffusion BC on teacher data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DistillSpec {
    /// Teacher dataset(s) from `disco collect`; several are merged into
    /// one (a multitask student) at RUN/data.
    pub data: Vec<PathBuf>,
    /// The student's run directory.
    pub out: PathBuf,
    /// Start from this policy (the base policy: its weights, configuration and normalizers);
    /// without it the student starts from random weights of `preset`.
    pub init: Option<PathBuf>,
    /// Network size of a student from scratch.
    pub preset: Preset,
    /// U-Net widths per level of a student from scratch instead of the preset's (empty: the
    /// preset's).
    #[serde(default)]
    pub down_dims: Vec<usize>,
    /// Observation frames of a student from scratch.
    pub n_obs_steps: usize,
    /// What a student from scratch observes (the state by default).
    pub observe: Observation,
    /// Continue the run in `out` from its newest checkpoint, with its settings.
    pub resume: bool,
    /// Task conditioning (none by default).
    pub condition: Condition,
    /// Train only these top-level parts of the network, the rest frozen at `init`'s weights
    /// (a frozen-backbone task head: final_block, final_conv).
    pub train_only: Vec<String>,
    /// Low-rank adapters on `init`'s frozen network instead (none by default).
    pub adapters: Adapters,
    /// Schedule (default: [`TrainConfig::student`]: 2,000 updates of 64 windows).
    pub schedule: ScheduleOverrides,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    #[serde(default)]
    pub device: ComputeDevice,
}

impl DistillSpec {
    /// A student from scratch on `data` into `out` with every other setting at `disco
    /// distill`'s default; callers set what differs with struct update syntax.
    pub fn new(data: Vec<PathBuf>, out: PathBuf) -> Self {
        Self {
            data,
            out,
            init: None,
            preset: Preset::Cpu,
            down_dims: Vec::new(),
            n_obs_steps: 2,
            observe: Observation::default(),
            resume: false,
            condition: Condition::default(),
            train_only: Vec::new(),
            adapters: Adapters::default(),
            schedule: ScheduleOverrides::default(),
            device: ComputeDevice::Cpu,
        }
    }
}

/// How `disco distill` conditions the student on its task (issue 8's controls).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    /// Condition the student on its task: a one-hot task ID, or an embedding of the task's
    /// goal examples (goal-demo: needs `init` and `examples`).
    pub task_condition: Option<TaskConditionKind>,
    /// The tasks the condition knows (default: the data's).
    pub condition_tasks: Vec<String>,
    /// The shuffled-condition control: every episode trains with a random task's vector.
    pub shuffled_condition: bool,
    /// Goal examples for the goal-demo condition: a play dataset directory or its
    /// goal_examples.json.
    pub examples: Option<PathBuf>,
    /// The probability that a training sample's condition is zeroed (no task), so the
    /// student also learns the unconditioned prediction ([`TaskCondition::dropout`]).
    #[serde(default)]
    pub dropout: f32,
}

/// How `disco distill` trains per-task low-rank adapters on a frozen network (issue 8).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Adapters {
    /// Train rank-RANK adapters ΔW = (α/r)·B·A on every convolution of `init`'s network, all
    /// of its own weights frozen; the checkpoint carries them and loads as an adapted policy.
    pub rank: Option<usize>,
    /// The adapters' α (default: the rank, a scale α/r of 1).
    pub alpha: Option<f64>,
}

impl Adapters {
    /// Rank-`config.rank` adapters with its α, as the flags give them.
    pub fn of(config: &LoraConfig) -> Self {
        Self {
            rank: Some(config.rank),
            alpha: Some(config.alpha),
        }
    }

    /// The adapters asked for, if any.
    pub fn config(&self) -> Option<LoraConfig> {
        let config = LoraConfig::new(self.rank?);
        Some(match self.alpha {
            Some(alpha) => config.with_alpha(alpha),
            None => config,
        })
    }
}

/// The directory of the merged teacher data inside a multi-dataset student's run.
pub const MERGED_DATA_DIR: &str = "data";

/// Runs `disco distill`: ordinary diffusion BC of a student policy on teacher data.
pub fn run_distill(args: DistillSpec) -> Result<()> {
    if args.init.is_some() && !args.observe.is_default() {
        bail!(
            "--modality and --cameras are for a student from scratch: one from --init observes what that policy does"
        );
    }
    let data = match args.data.as_slice() {
        [one] => one.clone(),
        many => merged_data(many, &args.out)?,
    };
    let dataset = open(&data)?;
    let device = args.device.device()?;
    let trainer = if args.resume {
        Trainer::resume(&dataset, &args.out, args.schedule.resume_options(), &device)?
    } else {
        let episodes = read_train_episodes(&data)?;
        let mut train = with_schedule(&args.schedule, TrainConfig::student());
        if !args.train_only.is_empty() {
            train.trainable = Some(args.train_only.clone());
        }
        train.adapters = args.adapters.config();
        if args.condition.dropout > 0.0 && args.condition.task_condition.is_none() {
            bail!(
                "condition dropout {} needs a task condition (--task-condition)",
                args.condition.dropout
            );
        }
        let condition = match args.condition.task_condition {
            None => None,
            Some(kind) => Some(task_condition(&args, &dataset, kind)?),
        };
        match &args.init {
            Some(init) => Trainer::from_init(
                &dataset, episodes, init, condition, train, &args.out, &device,
            )?,
            None => {
                let modality = args.observe.modality(&dataset)?;
                let mut policy = fresh_policy(
                    &dataset,
                    args.preset,
                    &args.down_dims,
                    args.n_obs_steps,
                    modality,
                )?;
                if let Some(c) = condition {
                    policy = policy.conditioned_on(c);
                }
                Trainer::new(&dataset, episodes, policy, train, &args.out, &device)?
            }
        }
    };
    train(trainer, &data, &args.out)
}

/// The condition `disco distill --task-condition` asks for: over `--condition-tasks` or the
/// data's tasks, one-hot IDs or goal-example embeddings (the mean normalised observation at
/// the final frames of each task's goal segments, in the --init policy's units).
fn task_condition(
    args: &DistillSpec,
    data: &Dataset,
    kind: TaskConditionKind,
) -> Result<TaskCondition> {
    let c = &args.condition;
    let tasks = if c.condition_tasks.is_empty() {
        data.tasks().to_vec()
    } else {
        c.condition_tasks.clone()
    };
    let shuffled = c.shuffled_condition;
    match kind {
        TaskConditionKind::TaskId => Ok(TaskCondition {
            dropout: c.dropout,
            ..TaskCondition::task_id(tasks, shuffled)
        }),
        TaskConditionKind::GoalDemo => {
            let (Some(init), Some(examples)) = (&args.init, &c.examples) else {
                bail!("--task-condition goal-demo needs --init (whose normalizers embed the goals) and --examples");
            };
            let sidecar = checkpoint::Sidecar::read(&checkpoint::resolve(init)?)?;
            let (goals, play, _) = crate::goals::load_goal_examples(examples)?;
            let (rows, dim) = feature_rows(&play, &sidecar.policy.obs_features)?;
            let mut vectors = Vec::new();
            for task in &tasks {
                let frames = goals.final_frames(task).with_context(|| {
                    format!("{}: no goal examples of {task}", examples.display())
                })?;
                let mut mean = vec![0.0f32; dim];
                for &f in &frames {
                    let mut row = rows[f * dim..(f + 1) * dim].to_vec();
                    sidecar.normalizer.obs.normalize_in_place(&mut row);
                    mean.iter_mut().zip(&row).for_each(|(m, v)| *m += v);
                }
                mean.iter_mut().for_each(|m| *m /= frames.len() as f32);
                vectors.push(mean);
            }
            Ok(TaskCondition {
                kind,
                tasks,
                vectors,
                shuffled,
                dropout: c.dropout,
            })
        }
    }
}

/// The union of the teacher datasets `sources` at `run/data`, written on the first call and
/// reused after (a resumed run checks it is the same by its frame count).
fn merged_data(sources: &[PathBuf], run: &Path) -> Result<PathBuf> {
    let dir = run.join(MERGED_DATA_DIR);
    if dir.join(disco_data::INFO_PATH).exists() {
        return Ok(dir);
    }
    let datasets = sources
        .iter()
        .map(|p| open(p))
        .collect::<Result<Vec<_>>>()?;
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let summary = disco_data::concat(&refs, &dir, disco_data::WriteOptions { overwrite: true })?;
    let all: Vec<usize> = (0..summary.total_episodes).collect();
    // Every episode of the merged teachers trains the student; none is held out.
    disco_data::EpisodeSplit {
        heldout: Vec::new(),
        train: all,
    }
    .write(&dir)?;
    Ok(dir)
}

/// Trains `trainer` to its last step, printing where it starts and how it ended.
fn train(mut trainer: Trainer, data: &Path, out: &Path) -> Result<()> {
    let (start, total) = (trainer.step(), trainer.train_config().steps);
    crate::say!(
        "training {:?} on {} for steps {start}..{total} (batch {}) into {}",
        trainer.policy_config().unet.down_dims,
        data.display(),
        trainer.train_config().batch_size,
        out.display()
    );
    let s = trainer.run()?;
    crate::say!(
        "step {}: loss {:.4} (first {:.4}), {:.0} samples/s; checkpoint {}",
        s.steps,
        s.final_loss,
        s.first_loss,
        s.samples_per_s,
        s.checkpoint.display()
    );
    Ok(())
}
