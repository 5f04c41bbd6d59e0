//! `disco train dynamics`: the command-line face of [`DynamicsTrainer`].

use std::path::PathBuf;

use anyhow::{Context, Result};
use disco_data::Dataset;

use super::{preset_model, preset_training, DynamicsTrainer, Split};
use crate::policy::Preset;
use crate::training::ResumeOptions;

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
    /// Total optimiser updates (default: the preset's). With --resume: extends the run.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Samples per update (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Learning rate (default 1e-4, constant).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the initial weights, sample order, noise augmentation and dropout.
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Checkpoint (and held-out evaluation) every N updates (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub checkpoint_every: Option<u64>,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
}

/// Runs `disco train dynamics`.
pub fn run_train_dynamics(args: TrainDynamicsArgs) -> Result<()> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let mut trainer = if args.resume {
        let options = ResumeOptions {
            steps: args.steps,
            lr: args.lr,
        };
        DynamicsTrainer::resume(&dataset, &args.out, options)?
    } else {
        let split = Split::read(&args.data)?;
        let model = preset_model(args.preset);
        let mut train = preset_training(args.preset);
        if let Some(v) = args.steps {
            train.steps = v;
        }
        if let Some(v) = args.batch_size {
            train.batch_size = v;
        }
        if let Some(v) = args.lr {
            train.lr = v;
        }
        if let Some(v) = args.seed {
            train.seed = v;
        }
        if let Some(v) = args.checkpoint_every {
            train.checkpoint_every = v;
        }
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
            (a.preset, a.steps, a.batch_size),
            (Preset::Paper, Some(50), Some(4))
        );
        let a = parse(&["--resume", "--steps", "80", "--lr", "1e-5"]).unwrap();
        assert!(a.resume && a.steps == Some(80) && a.lr == Some(1e-5));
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
