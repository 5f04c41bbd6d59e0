//! `disco bench`'s flags, made into the benchmarks' specs.

use std::path::PathBuf;

use disco_sim::{EarlyStop, Task};

use disco_nn::{ComputeDevice, WeightPrecision};

use crate::bench::{
    GuidanceBenchSpec, ImageEncoderBenchSpec, ImagePolicyBenchSpec, PolicyBenchSpec,
    RolloutBenchSpec, RooflineBenchSpec, VisualBenchSpec,
};
use crate::policy::Preset;

/// Arguments of `disco bench policy`.
#[derive(Clone, Debug, clap::Args)]
pub struct PolicyBenchArgs {
    /// Network sizes to time.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Preset::Cpu, Preset::Paper])]
    pub preset: Vec<Preset>,
    /// Batch sizes of the DDIM-10 chunk timing.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 64])]
    pub batch: Vec<usize>,
    /// Batch size of the training-throughput timing (0 skips it).
    #[arg(long, default_value_t = 256)]
    pub train_batch: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// How the sampling network stores its convolution kernels, each timed in turn
    /// (`f32`, `bf16`: half the bytes a batch-1 chunk reads, the arithmetic in f32).
    #[arg(long, value_delimiter = ',', default_values_t = [WeightPrecision::F32])]
    pub weights: Vec<WeightPrecision>,
}

impl PolicyBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> PolicyBenchSpec {
        let a = self;
        PolicyBenchSpec {
            device,
            preset: a.preset.clone(),
            batch: a.batch.clone(),
            train_batch: a.train_batch,
            repeats: a.repeats,
            weights: a.weights.clone(),
        }
    }
}

/// Arguments of `disco bench image-encoder`.
#[derive(Clone, Debug, clap::Args)]
pub struct ImageEncoderBenchArgs {
    /// Square image sides in pixels (84: CALVIN's gripper camera; 200: its static camera).
    #[arg(long, value_delimiter = ',', default_values_t = [84, 200])]
    pub size: Vec<usize>,
    /// Batch sizes of the forward (inference) timing.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 50])]
    pub batch: Vec<usize>,
    /// Batch size of the forward + backward timing, the encoder's share of a training update
    /// (16: the reference's training batch; 0 skips it).
    #[arg(long, default_value_t = 16)]
    pub train_batch: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
}

impl ImageEncoderBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> ImageEncoderBenchSpec {
        let a = self;
        ImageEncoderBenchSpec {
            device,
            size: a.size.clone(),
            batch: a.batch.clone(),
            train_batch: a.train_batch,
            repeats: a.repeats,
        }
    }
}

/// Arguments of `disco bench rollouts`.
#[derive(Clone, Debug, clap::Args)]
pub struct RolloutBenchArgs {
    /// A trained policy run (default: freshly initialised `--preset` weights, which cost the
    /// same per call but move the robot differently).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Network size when no --policy is given.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// Parallel environment counts to time.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 8, 50])]
    pub envs: Vec<usize>,
    /// Episodes per environment in each timing.
    #[arg(long, default_value_t = 1)]
    pub episodes_per_env: u64,
    #[arg(long, default_value_t = 400)]
    pub horizon: usize,
    /// `none` runs full episodes (the steady state); `first-motion` ends them early.
    #[arg(long, default_value = "none")]
    pub early_stop: EarlyStop,
    #[arg(long, default_value = "drawer_open")]
    pub task: Task,
}

impl RolloutBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> RolloutBenchSpec {
        let a = self;
        RolloutBenchSpec {
            device,
            policy: a.policy.clone(),
            preset: a.preset,
            envs: a.envs.clone(),
            episodes_per_env: a.episodes_per_env,
            horizon: a.horizon,
            early_stop: a.early_stop,
            task: a.task,
        }
    }
}

/// Arguments of `disco bench guidance`.
#[derive(Clone, Debug, clap::Args)]
pub struct GuidanceBenchArgs {
    /// Policy run directory (its newest checkpoint) or checkpoint sidecar.
    #[arg(long)]
    pub policy: PathBuf,
    /// Dynamics run directory (its newest checkpoint) or checkpoint sidecar.
    #[arg(long)]
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file.
    #[arg(long)]
    pub examples: PathBuf,
    /// The task steered towards (its goal examples, the reference's preset scale and α).
    #[arg(long, default_value = "door_left")]
    pub task: Task,
    /// Batch sizes (environments per policy call).
    #[arg(long, value_delimiter = ',', default_values_t = [1, 50])]
    pub batch: Vec<usize>,
    /// DDIM updates per timestep M of the guided chunks.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 4])]
    pub repeats: Vec<usize>,
    /// The other articulated behaviours' goals as negative targets (as the quick pipeline's
    /// teacher).
    #[arg(long)]
    pub other_negatives: bool,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub timing_repeats: usize,
    /// Seed of the reset states the batch starts from.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl GuidanceBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> GuidanceBenchSpec {
        let a = self;
        GuidanceBenchSpec {
            device,
            policy: a.policy.clone(),
            guide: a.guide.clone(),
            examples: a.examples.clone(),
            task: a.task,
            batch: a.batch.clone(),
            repeats: a.repeats.clone(),
            other_negatives: a.other_negatives,
            timing_repeats: a.timing_repeats,
            seed: a.seed,
        }
    }
}

/// Arguments of `disco bench image-policy`.
#[derive(Clone, Debug, clap::Args)]
pub struct ImagePolicyBenchArgs {
    /// Side of the static camera's square frames, the policy's only camera.
    #[arg(long, default_value_t = 84)]
    pub size: usize,
    /// Batch sizes of the training-update timing (16: the reference's).
    #[arg(long, value_delimiter = ',', default_values_t = [16, 64])]
    pub train_batch: Vec<usize>,
    /// Environments in the timed policy call (0 skips it).
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
}

impl ImagePolicyBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> ImagePolicyBenchSpec {
        let a = self;
        ImagePolicyBenchSpec {
            device,
            size: a.size,
            train_batch: a.train_batch.clone(),
            envs: a.envs,
            repeats: a.repeats,
        }
    }
}

/// Arguments of `disco bench roofline`.
#[derive(Clone, Debug, clap::Args)]
pub struct RooflineBenchArgs {
    /// Timed repetitions per network (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Only the networks whose id contains one of these, comma-separated (`unet-cpu,resnet`).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Also write the figures as JSON, for `scripts/bench_table.py`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl RooflineBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> RooflineBenchSpec {
        RooflineBenchSpec {
            repeats: self.repeats,
            only: self.only.clone(),
            out: self.out.clone(),
            device,
        }
    }
}

/// Arguments of `disco bench visual`.
#[derive(Clone, Debug, clap::Args)]
pub struct VisualBenchArgs {
    /// DINOv2 ViT-S/14 weights (default: random ones in a temporary file).
    #[arg(long)]
    pub dinov2: Option<PathBuf>,
    /// Sizes of the patch-token dynamics model (cpu: width 128 with a 384 → 128 projection;
    /// paper: the reference's width 384, no projection).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Preset::Cpu, Preset::Paper])]
    pub preset: Vec<Preset>,
    /// Batch sizes (environments per policy call).
    #[arg(long, value_delimiter = ',', default_values_t = [1, 8])]
    pub batch: Vec<usize>,
    /// DDIM updates per timestep M of the guided chunks.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 4])]
    pub repeats: Vec<usize>,
    /// Side of the static camera's frames (CALVIN's 200).
    #[arg(long, default_value_t = 200)]
    pub image_size: usize,
    /// Positive goal targets (the reference's 20 examples per behaviour).
    #[arg(long, default_value_t = 20)]
    pub targets: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub timing_repeats: usize,
    /// Environments of the rollout-throughput timing (0 skips it).
    #[arg(long, default_value_t = 8)]
    pub rollout_envs: usize,
    /// Control steps per episode of the rollout-throughput timing.
    #[arg(long, default_value_t = 400)]
    pub rollout_horizon: usize,
    /// The task whose resets the states come from.
    #[arg(long, default_value = "door_left")]
    pub task: Task,
}

impl VisualBenchArgs {
    /// The spec these flags ask for, computing on `device` (the command line's `--device`).
    pub fn spec(&self, device: ComputeDevice) -> VisualBenchSpec {
        let a = self;
        VisualBenchSpec {
            device,
            dinov2: a.dinov2.clone(),
            preset: a.preset.clone(),
            batch: a.batch.clone(),
            repeats: a.repeats.clone(),
            image_size: a.image_size,
            targets: a.targets,
            timing_repeats: a.timing_repeats,
            rollout_envs: a.rollout_envs,
            rollout_horizon: a.rollout_horizon,
            task: a.task,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: GuidanceBenchArgs,
    }

    fn parse(extra: &[&str]) -> GuidanceBenchSpec {
        let base = ["bench", "--policy", "p", "--guide", "g", "--examples", "e"];
        let cli = Cli::try_parse_from(base.iter().chain(extra)).unwrap();
        cli.args.spec(ComputeDevice::Cpu)
    }

    #[test]
    fn guidance_bench_arguments_parse_and_reject_zero_batches() {
        let a = parse(&[]);
        assert_eq!((&a.batch[..], &a.repeats[..]), (&[1, 50][..], &[1, 4][..]));
        assert_eq!((a.task, a.timing_repeats), (Task::DoorLeft, 5));
        let a = parse(&["--batch", "2,8", "--repeats", "4", "--task", "drawer_open"]);
        assert_eq!((&a.batch[..], &a.repeats[..]), (&[2, 8][..], &[4][..]));
        assert!(a.validate().is_ok());
        let err = parse(&["--batch", "1,0"]).validate().unwrap_err();
        assert!(err.to_string().contains("--batch"), "{err}");
        let err = parse(&["--repeats", "0"]).validate().unwrap_err();
        assert!(err.to_string().contains("--repeats"), "{err}");
    }

    #[derive(Parser)]
    struct VisualCli {
        #[command(flatten)]
        args: VisualBenchArgs,
    }

    #[test]
    fn visual_bench_arguments_default_to_the_brief_and_reject_zeros() {
        let parse = |args: &[&str]| {
            VisualCli::try_parse_from(args)
                .unwrap()
                .args
                .spec(ComputeDevice::Cpu)
        };
        let a = parse(&["bench"]);
        assert_eq!((&a.batch[..], &a.repeats[..]), (&[1, 8][..], &[1, 4][..]));
        assert_eq!((a.image_size, a.targets, a.rollout_envs), (200, 20, 8));
        assert!(a.validate().is_ok());
        let a = parse(&["bench", "--batch", "0"]);
        assert!(a.validate().unwrap_err().to_string().contains("--batch"));
    }
}

/// Arguments of `disco bench serve`.
#[derive(Clone, Debug, clap::Args)]
pub struct ServeBenchArgs {
    /// The running `disco serve` to load (`host:port`).
    #[arg(long)]
    pub addr: String,
    /// Client counts, comma-separated; each is one run.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
    pub clients: Vec<usize>,
    /// Control steps per second of each client.
    #[arg(long, default_value_t = 30.0)]
    pub hz: f64,
    /// Seconds per run.
    #[arg(long, default_value_t = 8.0)]
    pub seconds: f64,
    /// A file holding the server's bearer token.
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
    /// How each client steps: `sync` waits for a chunk when its queue runs dry
    /// (`disco.RemotePolicy`); `async` asks ahead and keeps executing (`disco.RobotClient`).
    #[arg(long, value_enum, default_value = "async")]
    pub client: crate::bench::ClientMode,
    /// With `--client async`: ask for the next chunk when at most this fraction of a chunk
    /// is queued (LeRobot's chunk_size_threshold; 1: as soon as a chunk starts).
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f64,
    /// Also write the runs' figures here (JSON).
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

impl ServeBenchArgs {
    pub fn spec(&self) -> anyhow::Result<crate::bench::ServeBenchSpec> {
        if !(self.hz > 0.0 && self.seconds > 0.0) || self.clients.contains(&0) {
            anyhow::bail!("--hz, --seconds and every --clients count must be above 0");
        }
        if !(0.0..=1.0).contains(&self.threshold) {
            anyhow::bail!("--threshold {} must be between 0 and 1", self.threshold);
        }
        let token = match &self.token_file {
            Some(path) => Some(
                std::fs::read_to_string(path)
                    .map_err(|e| anyhow::anyhow!("{}: {e} (--token-file)", path.display()))?
                    .trim()
                    .to_string(),
            ),
            None => None,
        };
        Ok(crate::bench::ServeBenchSpec {
            addr: self.addr.clone(),
            clients: self.clients.clone(),
            hz: self.hz,
            seconds: self.seconds,
            token,
            mode: self.client,
            threshold: self.threshold,
        })
    }
}
