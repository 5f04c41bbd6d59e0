//! The training commands' flags (`disco train policy`, `disco distill`, and the schedule
//! every training command shares), made into the library's specs.

use std::path::PathBuf;

use disco_nn::ComputeDevice;

use crate::modality::ModalityChoice;
use crate::policy::stage::{Adapters, Condition, DistillSpec, Observation, TrainPolicySpec};
use crate::policy::{Preset, TaskConditionKind};
use crate::training::ScheduleOverrides;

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
    /// U-Net widths per level instead of the preset's, comma-separated (e.g. 32,64: a
    /// smaller network for a small world).
    #[arg(long, value_delimiter = ',', conflicts_with = "resume")]
    pub down_dims: Vec<usize>,
    /// Observation frames the policy is conditioned on (To; the reference's 2). The chunk
    /// starts at the oldest, so To − 1 + 8 executed actions must fit its 16 slots.
    #[arg(long, default_value_t = 2, conflicts_with = "resume")]
    pub n_obs_steps: usize,
    #[command(flatten)]
    pub observe: ObservationArgs,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub schedule: ScheduleArgs,
}

/// What a new policy observes (`disco train policy`, and `disco distill` from scratch); a
/// resumed run, or a student from `--init`, observes what that policy does.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ObservationArgs {
    /// What the policy observes: the state (proprio + scene), or camera images (each through
    /// its own ResNet18 encoder, trained with the U-Net) beside the proprio state.
    #[arg(long, value_enum, default_value_t = ModalityChoice::State, conflicts_with = "resume")]
    pub modality: ModalityChoice,
    /// The cameras of `--modality image`, comma-separated (static, gripper), each at the size
    /// the dataset stores it (default: static).
    #[arg(long, value_delimiter = ',', conflicts_with = "resume")]
    pub cameras: Vec<String>,
}

/// Arguments of `disco distill`.
#[derive(Clone, Debug, clap::Args)]
pub struct DistillArgs {
    /// Teacher dataset(s) from `disco collect`, comma-separated; several are merged into
    /// one (a multitask student) at RUN/data.
    #[arg(long, value_delimiter = ',', required = true)]
    pub data: Vec<PathBuf>,
    /// The student's run directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Start from this policy (the base policy: its weights, configuration and normalizers);
    /// without it the student starts from random weights of --preset.
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Network size of a student from scratch.
    #[arg(long, value_enum, default_value_t = Preset::Cpu, conflicts_with_all = ["resume", "init"])]
    pub preset: Preset,
    /// U-Net widths per level of a student from scratch, instead of the preset's.
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["resume", "init"])]
    pub down_dims: Vec<usize>,
    /// Observation frames of a student from scratch.
    #[arg(long, default_value_t = 2, conflicts_with_all = ["resume", "init"])]
    pub n_obs_steps: usize,
    /// What a student from scratch observes (the state by default).
    #[command(flatten)]
    pub observe: ObservationArgs,
    /// Continue the run in --out from its newest checkpoint, with its settings.
    #[arg(long)]
    pub resume: bool,
    /// Task conditioning (none by default).
    #[command(flatten)]
    pub condition: ConditionArgs,
    /// Train only these top-level parts of the network, the rest frozen at --init's weights
    /// (a frozen-backbone task head: final_block,final_conv); comma-separated.
    #[arg(long, value_delimiter = ',', requires = "init")]
    pub train_only: Vec<String>,
    /// Low-rank adapters on --init's frozen network instead (none by default).
    #[command(flatten)]
    pub adapters: AdapterArgs,
    /// Schedule (default: [`crate::policy::TrainConfig::student`]: 2,000 updates of 64
    /// windows).
    #[command(flatten)]
    pub schedule: ScheduleArgs,
}

/// How `disco distill` conditions the student on its task (issue 8's controls).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ConditionArgs {
    /// Condition the student on its task: a one-hot task ID, or an embedding of the task's
    /// goal examples (goal-demo: needs --init and --examples).
    #[arg(long, value_enum, conflicts_with = "resume")]
    pub task_condition: Option<TaskConditionKind>,
    /// The tasks the condition knows, comma-separated (default: the data's).
    #[arg(long, value_delimiter = ',', requires = "task_condition")]
    pub condition_tasks: Vec<String>,
    /// The shuffled-condition control: every episode trains with a random task's vector.
    #[arg(long, requires = "task_condition")]
    pub shuffled_condition: bool,
    /// Goal examples for --task-condition goal-demo: a play dataset directory or its
    /// goal_examples.json.
    #[arg(long, requires = "task_condition")]
    pub examples: Option<PathBuf>,
    /// The probability that a training sample's condition is zeroed (no task), so the student
    /// also learns the unconditioned prediction: what `disco eval --shown none` shows it and
    /// what `--goal-guidance` extrapolates away from (0.1–0.2 is usual).
    #[arg(long, requires = "task_condition")]
    pub condition_dropout: Option<f32>,
}

/// How `disco distill` trains per-task low-rank adapters on a frozen network (issue 8).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct AdapterArgs {
    /// Train rank-RANK adapters ΔW = (α/r)·B·A on every convolution of --init's network, all
    /// of its own weights frozen; the checkpoint carries them and loads as an adapted policy.
    #[arg(
        long = "adapters",
        value_name = "RANK",
        requires = "init",
        conflicts_with_all = ["train_only", "resume"]
    )]
    pub rank: Option<usize>,
    /// The adapters' α (default: the rank, a scale α/r of 1).
    #[arg(long = "adapter-alpha", value_name = "ALPHA", requires = "rank")]
    pub alpha: Option<f64>,
}

/// Schedule flags of a training run (each `None` keeps the preset's value); with `--resume`
/// only `--steps` and `--lr` may change.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ScheduleArgs {
    /// Total optimiser updates (default: the preset's). With --resume: extends the run.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Training items per update (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default 1e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the initial weights, item order and noise.
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Checkpoint every N updates (default: the preset's).
    #[arg(long, conflicts_with = "resume")]
    pub checkpoint_every: Option<u64>,
}

impl From<&ScheduleArgs> for ScheduleOverrides {
    fn from(a: &ScheduleArgs) -> Self {
        ScheduleOverrides {
            steps: a.steps,
            batch_size: a.batch_size,
            lr: a.lr,
            seed: a.seed,
            checkpoint_every: a.checkpoint_every,
        }
    }
}

impl From<&ObservationArgs> for Observation {
    fn from(a: &ObservationArgs) -> Self {
        Observation {
            modality: a.modality,
            cameras: a.cameras.clone(),
        }
    }
}

impl TrainPolicyArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> TrainPolicySpec {
        let a = self;
        TrainPolicySpec {
            device,
            data: a.data.clone(),
            out: a.out.clone(),
            preset: a.preset,
            down_dims: a.down_dims.clone(),
            n_obs_steps: a.n_obs_steps,
            observe: (&a.observe).into(),
            resume: a.resume,
            schedule: (&a.schedule).into(),
        }
    }
}

impl DistillArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> DistillSpec {
        let a = self;
        let c = &a.condition;
        DistillSpec {
            device,
            data: a.data.clone(),
            out: a.out.clone(),
            init: a.init.clone(),
            preset: a.preset,
            down_dims: a.down_dims.clone(),
            n_obs_steps: a.n_obs_steps,
            observe: (&a.observe).into(),
            resume: a.resume,
            condition: Condition {
                task_condition: c.task_condition,
                condition_tasks: c.condition_tasks.clone(),
                shuffled_condition: c.shuffled_condition,
                examples: c.examples.clone(),
                dropout: c.condition_dropout.unwrap_or(0.0),
            },
            train_only: a.train_only.clone(),
            adapters: Adapters {
                rank: a.adapters.rank,
                alpha: a.adapters.alpha,
            },
            schedule: (&a.schedule).into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;
    use disco_nn::lora::LoraConfig;

    use super::*;
    use crate::policy::TrainConfig;

    #[derive(Parser)]
    struct TrainCli {
        #[command(flatten)]
        args: TrainPolicyArgs,
    }

    #[derive(Parser)]
    struct DistillCli {
        #[command(flatten)]
        args: DistillArgs,
    }

    fn parse(extra: &[&str]) -> Result<TrainPolicyArgs, clap::Error> {
        let base = ["disco", "--data", "d", "--out", "r"];
        TrainCli::try_parse_from(base.iter().chain(extra)).map(|c| c.args)
    }

    /// The library's constructors hold the command line's defaults (what Python and the
    /// policy server start from).
    #[test]
    fn the_specs_constructors_are_the_flags_defaults() {
        let cpu = ComputeDevice::Cpu;
        assert_eq!(
            parse(&[]).unwrap().spec(cpu),
            TrainPolicySpec::new("d", "r")
        );
        let distill = DistillCli::try_parse_from(["disco", "--data", "t", "--out", "s"]).unwrap();
        assert_eq!(
            distill.args.spec(cpu),
            DistillSpec::new(vec!["t".into()], "s".into())
        );
    }

    #[test]
    fn down_dims_size_a_fresh_network_only() {
        let a = parse(&["--down-dims", "32,64"]).unwrap();
        assert_eq!(a.spec(ComputeDevice::Cpu).down_dims, vec![32, 64]);
        let err = parse(&["--resume", "--down-dims", "32,64"]).unwrap_err();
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
        for flag in [["--batch-size", "4"], ["--seed", "1"], ["--preset", "cpu"]] {
            let err = parse(&[&["--resume"], &flag[..]].concat()).unwrap_err();
            assert_eq!(
                err.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{flag:?}"
            );
        }
    }

    #[test]
    fn distill_merges_data_lists_and_an_init_fixes_the_architecture() {
        let parse = |extra: &[&str]| {
            let base = ["disco", "--out", "s"];
            DistillCli::try_parse_from(base.iter().chain(extra)).map(|c| c.args)
        };
        let a = parse(&["--data", "t1,t2", "--init", "base", "--steps", "30"]).unwrap();
        assert_eq!(a.data, vec![PathBuf::from("t1"), PathBuf::from("t2")]);
        assert_eq!(ScheduleOverrides::from(&a.schedule).steps, Some(30));
        for flags in [
            &["--init", "b", "--preset", "paper"][..],
            &["--init", "b", "--n-obs-steps", "8"],
            &["--init", "b", "--resume"],
        ] {
            let err = parse(&[&["--data", "t"], flags].concat()).unwrap_err();
            assert_eq!(
                err.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{flags:?}"
            );
        }
        assert!(parse(&["--init", "b"]).is_err(), "--data is required");
        // `DistillSpec::new` is the command line with only --data and --out.
        assert_eq!(
            parse(&["--data", "t"]).unwrap().spec(ComputeDevice::Cpu),
            DistillSpec::new(vec!["t".into()], "s".into())
        );
    }

    #[test]
    fn adapters_need_an_init_and_exclude_train_only_and_resume() {
        let parse = |extra: &[&str]| {
            let base = ["disco", "--out", "s", "--data", "t"];
            DistillCli::try_parse_from(base.iter().chain(extra)).map(|c| c.args)
        };
        let adapters = |flags: &[&str]| parse(flags).unwrap().spec(ComputeDevice::Cpu).adapters;
        let a = adapters(&["--init", "b", "--adapters", "8"]);
        assert_eq!(a.config(), Some(LoraConfig::new(8)));
        assert_eq!(a.config().unwrap().alpha, 8.0);
        let a = adapters(&["--init", "b", "--adapters", "4", "--adapter-alpha", "16"]);
        assert_eq!(a.config().unwrap().scale(), 4.0);
        assert_eq!(
            Adapters::of(&LoraConfig::new(4).with_alpha(16.0)).config(),
            a.config()
        );
        assert_eq!(adapters(&["--init", "b"]).config(), None);
        for (flags, kind) in [
            (
                &["--adapters", "8"][..],
                clap::error::ErrorKind::MissingRequiredArgument,
            ),
            (
                &["--init", "b", "--adapter-alpha", "2"],
                clap::error::ErrorKind::MissingRequiredArgument,
            ),
            (
                &[
                    "--init",
                    "b",
                    "--adapters",
                    "8",
                    "--train-only",
                    "final_conv",
                ],
                clap::error::ErrorKind::ArgumentConflict,
            ),
            (
                &["--adapters", "8", "--resume"],
                clap::error::ErrorKind::ArgumentConflict,
            ),
        ] {
            assert_eq!(parse(flags).unwrap_err().kind(), kind, "{flags:?}");
        }
        // A rank of 0 parses but does not validate.
        let train = TrainConfig::student()
            .with_adapters(adapters(&["--init", "b", "--adapters", "0"]).config());
        assert!(train.validate().unwrap_err().contains("rank"));
    }
}
