//! `disco train dynamics`: the command-line face of [`DynamicsTrainer`].

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use disco_data::Dataset;
use disco_nn::TokenLayout;

use super::{preset_model, preset_training, DynamicsTrainer, Split};
use crate::modality::ModalityChoice;
use crate::policy::Preset;
use crate::training::{ScheduleArgs, ScheduleFields};
use crate::visual::PatchEncoder;

/// Arguments of `disco train dynamics`.
#[derive(Clone, Debug, clap::Args)]
pub struct TrainDynamicsArgs {
    /// Play dataset (from `disco play`); trains on the episodes its split marks "train" and
    /// evaluates on the "heldout" ones.
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl, heldout.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Model size and default schedule.
    #[arg(long, value_enum, default_value_t = Preset::Cpu, conflicts_with = "resume")]
    pub preset: Preset,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub schedule: ScheduleArgs,
}

/// The observation modality of `disco train dynamics`. It sits beside [`TrainDynamicsArgs`]
/// rather than in it so that callers building those arguments in code (the pipeline's state
/// stage) keep training state models unchanged.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ModalityArgs {
    /// What the model reads: the scene state, or the static camera's DINOv2 patch tokens
    /// (encoded once into a cache beside the dataset, built on first use).
    #[arg(long, value_enum, default_value_t = ModalityChoice::State, conflicts_with = "resume")]
    pub modality: ModalityChoice,
    /// DINOv2 ViT-S/14 weights (a local safetensors file, torch-hub `dinov2_vits14` or Hugging
    /// Face `facebook/dinov2-small` naming) for `--modality image`; with `--resume`, only if
    /// the file the checkpoint records has moved.
    #[arg(long)]
    pub dinov2: Option<PathBuf>,
}

/// Runs `disco train dynamics` for a state model.
pub fn run_train_dynamics(args: TrainDynamicsArgs) -> Result<()> {
    run_train_dynamics_with(args, &ModalityArgs::default())
}

/// Runs `disco train dynamics` in the modality `modality` chooses.
pub fn run_train_dynamics_with(args: TrainDynamicsArgs, modality: &ModalityArgs) -> Result<()> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let dinov2 = modality.dinov2.as_deref();
    let mut trainer = if args.resume {
        DynamicsTrainer::resume(&dataset, &args.out, args.schedule.resume_options(), dinov2)?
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
                DynamicsTrainer::new(&dataset, split, model, train, &args.out)?
            }
            (ModalityChoice::State, Some(_)) => {
                bail!("--dinov2 is for --modality image (a state model reads no images)")
            }
            (ModalityChoice::Image, None) => bail!(
                "--modality image needs --dinov2 WEIGHTS.safetensors (DINOv2 ViT-S/14, torch-hub or Hugging Face naming)"
            ),
            (ModalityChoice::Image, Some(weights)) => {
                let encoder = PatchEncoder::load(weights)?;
                let layout = TokenLayout::playtable_image(encoder.patches(), encoder.width());
                let model = model.with_tokens(layout);
                DynamicsTrainer::new_image(&dataset, split, model, train, &args.out, &encoder)?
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

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainDynamicsArgs,
        #[command(flatten)]
        modality: ModalityArgs,
    }

    fn parse_both(extra: &[&str]) -> Result<(TrainDynamicsArgs, ModalityArgs), clap::Error> {
        let base = ["disco", "--data", "d", "--out", "r"];
        Cli::try_parse_from(base.iter().chain(extra)).map(|c| (c.args, c.modality))
    }

    fn parse(extra: &[&str]) -> Result<TrainDynamicsArgs, clap::Error> {
        parse_both(extra).map(|(a, _)| a)
    }

    #[test]
    fn the_modality_is_chosen_beside_the_schedule_and_fixed_on_resume() {
        let (_, m) = parse_both(&[]).unwrap();
        assert_eq!((m.modality, m.dinov2), (ModalityChoice::State, None));
        let (_, m) = parse_both(&["--modality", "image", "--dinov2", "w.safetensors"]).unwrap();
        assert_eq!(m.modality, ModalityChoice::Image);
        assert_eq!(m.dinov2.unwrap(), PathBuf::from("w.safetensors"));
        let (a, m) = parse_both(&["--resume", "--dinov2", "moved.safetensors"]).unwrap();
        assert!(a.resume && m.dinov2.is_some());
        let err = parse_both(&["--resume", "--modality", "image"]).unwrap_err();
        assert_eq!(err.kind(), clap::error::ErrorKind::ArgumentConflict);
    }

    #[test]
    fn resume_takes_only_the_schedule_flags() {
        let a = parse(&["--preset", "paper", "--steps", "50", "--batch-size", "4"]).unwrap();
        assert_eq!(
            (a.preset, a.schedule.steps, a.schedule.batch_size),
            (Preset::Paper, Some(50), Some(4))
        );
        let a = parse(&["--resume", "--steps", "80", "--lr", "1e-5"]).unwrap();
        assert!(a.resume && a.schedule.steps == Some(80) && a.schedule.lr == Some(1e-5));
        for flag in [
            ["--batch-size", "4"],
            ["--seed", "1"],
            ["--preset", "cpu"],
            ["--checkpoint-every", "3"],
        ] {
            let err = parse(&[&["--resume"], &flag[..]].concat()).unwrap_err();
            assert_eq!(
                err.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{flag:?}"
            );
        }
    }
}
