//! `disco train dynamics`: the command-line face of [`DynamicsTrainer`].

use std::path::PathBuf;

use anyhow::{Context, Result};
use disco_data::Dataset;

use super::{preset_model, preset_training, DynamicsTrainer, Split};
use crate::policy::Preset;
use crate::training::{ScheduleArgs, ScheduleFields};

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

/// Runs `disco train dynamics`.
pub fn run_train_dynamics(args: TrainDynamicsArgs) -> Result<()> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let mut trainer = if args.resume {
        DynamicsTrainer::resume(&dataset, &args.out, args.schedule.resume_options())?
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
        DynamicsTrainer::new(&dataset, split, model, train, &args.out)?
    };
    let (start, total) = (trainer.step(), trainer.train_config().steps);
    let m = trainer.model_config();
    println!(
        "training the dynamics model ({} layers, width {}, {} heads) on {} ({} frames) for steps {start}..{total} (batch {}) into {}",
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
    println!(
        "step {}: loss {:.5} (first {:.5}), {:.0} samples/s; checkpoint {}",
        s.steps,
        s.final_loss,
        s.first_loss,
        s.samples_per_s,
        s.checkpoint.display()
    );
    match &summary.heldout {
        Some(report) => println!(
            "held-out end-state MSE (normalised) over {} frames of episodes {:?}:\n{}",
            report.frames,
            report.episodes,
            report.table()
        ),
        None => println!("the split holds no episodes out: no held-out evaluation"),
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
    }

    fn parse(extra: &[&str]) -> Result<TrainDynamicsArgs, clap::Error> {
        let base = ["disco", "--data", "d", "--out", "r"];
        Cli::try_parse_from(base.iter().chain(extra)).map(|c| c.args)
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
