//! `disco train dynamics`'s flags, made into a [`TrainDynamicsSpec`].

use std::path::PathBuf;

use super::train::ScheduleArgs;
use disco_nn::ComputeDevice;

use crate::dynamics::{DynamicsModality, TrainDynamicsSpec};
use crate::modality::ModalityChoice;
use crate::policy::Preset;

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

/// The observation modality of `disco train dynamics`.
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

impl TrainDynamicsArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> TrainDynamicsSpec {
        let a = self;
        TrainDynamicsSpec {
            device,
            data: a.data.clone(),
            out: a.out.clone(),
            preset: a.preset,
            resume: a.resume,
            schedule: (&a.schedule).into(),
        }
    }
}

impl From<&ModalityArgs> for DynamicsModality {
    fn from(a: &ModalityArgs) -> Self {
        DynamicsModality {
            modality: a.modality,
            dinov2: a.dinov2.clone(),
        }
    }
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

    /// The library's constructor holds the command line's defaults.
    #[test]
    fn the_specs_constructor_is_the_flags_defaults() {
        let spec = parse(&[]).unwrap().spec(ComputeDevice::Cpu);
        assert_eq!(spec, TrainDynamicsSpec::new("d", "r"));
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
