//! The dynamics model's training stage as a typed job ([`TrainDynamicsSpec`], `disco train
//! dynamics`, flags in [`crate::cli::TrainDynamicsArgs`]), run by [`DynamicsTrainer`].

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use disco_data::{Dataset, ACTION, OBS_ENV_STATE, OBS_STATE};
use disco_nn::ComputeDevice;
use disco_nn::{SceneEntity, TokenLayout};
use serde::{Deserialize, Serialize};

use super::{preset_model, preset_training, DynamicsTrainer, Split};
use crate::modality::ModalityChoice;
use crate::policy::Preset;
use crate::training::{ScheduleFields, ScheduleOverrides};
use crate::visual::PatchEncoder;

/// What `disco train dynamics` trains: a dynamics model on a play dataset's split.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainDynamicsSpec {
    /// Play dataset (from `disco play`); trains on the episodes its split marks "train" and
    /// evaluates on the "heldout" ones.
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl, heldout.json.
    pub out: PathBuf,
    /// Model size and default schedule.
    pub preset: Preset,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    pub resume: bool,
    pub schedule: ScheduleOverrides,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    #[serde(default)]
    pub device: ComputeDevice,
}

impl TrainDynamicsSpec {
    /// A dynamics model on `data` into `out` with every other setting at `disco train
    /// dynamics`' default (the cpu preset, its schedule).
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            data: data.into(),
            out: out.into(),
            preset: Preset::Cpu,
            resume: false,
            schedule: ScheduleOverrides::default(),
            device: ComputeDevice::Cpu,
        }
    }
}

/// What the dynamics model reads, beside [`TrainDynamicsSpec`] so that a state model's spec
/// needs none of it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DynamicsModality {
    /// What the model reads: the scene state, or the static camera's DINOv2 patch tokens
    /// (encoded once into a cache beside the dataset, built on first use).
    pub modality: ModalityChoice,
    /// DINOv2 ViT-S/14 weights (a local safetensors file, torch-hub `dinov2_vits14` or Hugging
    /// Face `facebook/dinov2-small` naming) for `--modality image`; with `--resume`, only if
    /// the file the checkpoint records has moved.
    pub dinov2: Option<PathBuf>,
}

/// The state tokens for `dataset`: the playtable's (one per part and block) when it has the
/// playtable's widths, otherwise one scene token for the whole environment state: an
/// environment whose parts the model is not told (a gymnasium environment from Python).
fn state_layout(dataset: &Dataset) -> Result<TokenLayout> {
    let playtable = TokenLayout::playtable();
    let dim = |name: &str| {
        dataset
            .spec()
            .features
            .iter()
            .find(|f| f.name == name)
            .map(|f| f.dim)
            .with_context(|| format!("{} has no {name} feature", dataset.root().display()))
    };
    let (proprio, scene, action) = (dim(OBS_STATE)?, dim(OBS_ENV_STATE)?, dim(ACTION)?);
    if (proprio, scene, action)
        == (
            playtable.proprio_dim,
            playtable.scene_dim(),
            playtable.action_dim,
        )
    {
        return Ok(playtable);
    }
    Ok(TokenLayout {
        entities: vec![SceneEntity::new("scene", scene)],
        proprio_dim: proprio,
        action_dim: action,
        ..playtable
    })
}

/// Runs `disco train dynamics` for a state model.
pub fn run_train_dynamics(args: TrainDynamicsSpec) -> Result<()> {
    run_train_dynamics_with(args, &DynamicsModality::default())
}

/// Runs `disco train dynamics` in the modality `modality` chooses.
pub fn run_train_dynamics_with(args: TrainDynamicsSpec, modality: &DynamicsModality) -> Result<()> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let dinov2 = modality.dinov2.as_deref();
    let device = args.device.device()?;
    let mut trainer = if args.resume {
        let options = args.schedule.resume_options();
        DynamicsTrainer::resume(&dataset, &args.out, options, dinov2, &device)?
    } else {
        let split = Split::read(&args.data)?;
        let model = preset_model(args.preset);
        let mut train = preset_training(args.preset);
        args.schedule.apply(ScheduleFields {
            steps: &mut train.steps,
            batch_size: &mut train.batch_size,
            lr: &mut train.lr,
            seed: &mut train.seed,
            checkpoint_every: &mut train.checkpoint_every,
        });
        match (modality.modality, dinov2) {
            (ModalityChoice::State, None) => {
                let model = model.with_tokens(state_layout(&dataset)?);
                DynamicsTrainer::new(&dataset, split, model, train, &args.out, &device)?
            }
            (ModalityChoice::State, Some(_)) => {
                bail!("--dinov2 is for --modality image (a state model reads no images)")
            }
            (ModalityChoice::Image, None) => bail!(
                "--modality image needs --dinov2 WEIGHTS.safetensors (DINOv2 ViT-S/14, torch-hub or Hugging Face naming)"
            ),
            (ModalityChoice::Image, Some(weights)) => {
                let encoder = PatchEncoder::load(weights, &device)?;
                let layout = TokenLayout::playtable_image(encoder.patches(), encoder.width());
                let model = model.with_tokens(layout);
                DynamicsTrainer::new_image(
                    &dataset, split, model, train, &args.out, &encoder, &device,
                )?
            }
        }
    };
    let (start, total) = (trainer.step(), trainer.train_config().steps);
    let m = trainer.model_config();
    crate::say!(
        "training the {}-modality dynamics model ({} layers, width {}, {} heads) on {} ({} frames) for steps {start}..{total} (batch {}) into {}",
        match m.tokens.modality {
            disco_nn::Modality::State => "state",
            disco_nn::Modality::Image { .. } => "image",
        },
        m.layers,
        m.width,
        m.heads,
        args.data.display(),
        trainer.num_samples(),
        trainer.train_config().batch_size,
        args.out.display()
    );
    let summary = trainer.run()?;
    let s = &summary.run;
    crate::say!(
        "step {}: loss {:.5} (first {:.5}), {:.0} samples/s; checkpoint {}",
        s.steps,
        s.final_loss,
        s.first_loss,
        s.samples_per_s,
        s.checkpoint.display()
    );
    match &summary.heldout {
        Some(report) => crate::say!(
            "held-out end-state MSE (normalised) over {} frames of episodes {:?}:\n{}",
            report.frames,
            report.episodes,
            report.table()
        ),
        None => crate::say!("the split holds no episodes out: no held-out evaluation"),
    }
    Ok(())
}
