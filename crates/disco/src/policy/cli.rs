//! `disco train policy`: the command-line face of [`Trainer`].

use std::path::PathBuf;

use anyhow::{Context, Result};
use disco_data::Dataset;

use super::{
    feature_dim, read_train_episodes, Preset, ResumeOptions, Trainer, ACTION_FEATURE, OBS_FEATURES,
};

/// Arguments of `disco train policy`.
#[derive(Clone, Debug, clap::Args)]
pub struct TrainPolicyArgs {
    /// Play dataset (from `disco play`); trains on the episodes its split marks "train".
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory: checkpoints/, metrics.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// Network size and default schedule.
    #[arg(long, value_enum, default_value_t = Preset::Cpu, conflicts_with = "resume")]
    pub preset: Preset,
    /// Total optimiser updates (default: the preset's). With --resume: extends the run.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Windows per update.
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default 1e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the initial weights, window order and noise.
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Checkpoint every N updates (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub checkpoint_every: Option<u64>,
    /// Observation frames the policy is conditioned on (To; the reference's 2). The chunk
    /// starts at the oldest, so To − 1 + 8 executed actions must fit its 16 slots.
    #[arg(long, default_value_t = 2, conflicts_with = "resume")]
    pub n_obs_steps: usize,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
}

/// Runs `disco train policy`.
pub fn run_train_policy(args: TrainPolicyArgs) -> Result<()> {
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("cannot open the dataset {}", args.data.display()))?;
    let mut trainer = if args.resume {
        let options = ResumeOptions {
            steps: args.steps,
            lr: args.lr,
        };
        Trainer::resume(&dataset, &args.out, options)?
    } else {
        let episodes = read_train_episodes(&args.data)?;
        let obs_dim = feature_dim(&dataset, &OBS_FEATURES)?;
        let action_dim = feature_dim(&dataset, &[ACTION_FEATURE])?;
        let policy = args
            .preset
            .policy_with_history(obs_dim, action_dim, args.n_obs_steps);
        policy
            .validate()
            .map_err(|e| anyhow::anyhow!("--n-obs-steps {}: {e}", args.n_obs_steps))?;
        let mut train = args.preset.training();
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
        Trainer::new(&dataset, episodes, policy, train, &args.out)?
    };
    let (start, total) = (trainer.step(), trainer.train_config().steps);
    println!(
        "training {:?} on {} for steps {start}..{total} (batch {}) into {}",
        trainer.policy_config().unet.down_dims,
        args.data.display(),
        trainer.train_config().batch_size,
        args.out.display()
    );
    let s = trainer.run()?;
    println!(
        "step {}: loss {:.4} (first {:.4}), {:.0} samples/s; checkpoint {}",
        s.steps,
        s.final_loss,
        s.first_loss,
        s.samples_per_s,
        s.checkpoint.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: TrainPolicyArgs,
    }

    fn parse(extra: &[&str]) -> Result<TrainPolicyArgs, clap::Error> {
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
        for flag in [["--batch-size", "4"], ["--seed", "1"], ["--preset", "cpu"]] {
            let err = parse(&[&["--resume"], &flag[..]].concat()).unwrap_err();
            assert_eq!(
                err.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{flag:?}"
            );
        }
    }
}
