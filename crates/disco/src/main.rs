//! The `disco` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use disco::play_data::{write_play_dataset, PlayArgs};
use disco_nn::ComputeDevice;
use disco_sim::play::PlayConfig;
use disco_sim::render::{CameraKind, Renderer};
use disco_sim::reset::{rng_for, sample_reset};
use disco_sim::task::Task;
use tracing_subscriber::layer::SubscriberExt as _;
use tracing_subscriber::util::SubscriberInitExt as _;
use tracing_subscriber::Layer as _;

#[derive(Parser)]
#[command(
    name = "disco",
    version,
    about = "DiSCo: steer diffusion policies with DynaGuide, then make the steering permanent"
)]
struct Cli {
    /// Where the networks compute: `cpu` (burn's Flex backend), or `cuda` / `cuda:N` (GPU N) in a
    /// build with `--features cuda`. The simulator, rendering and data stay on the CPU.
    #[arg(long, global = true, env = "DISCO_DEVICE", default_value = "cpu")]
    device: ComputeDevice,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate undirected scripted play data (LeRobot v3 dataset + goal examples).
    Play {
        /// Output dataset directory.
        #[arg(long)]
        out: PathBuf,
        /// Number of play episodes (7 skill attempts each by default).
        #[arg(long, default_value_t = PlayArgs::new("").episodes)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Fraction of episodes held out for goal examples.
        #[arg(long, default_value_t = PlayArgs::new("").heldout)]
        heldout: f64,
        /// Goal examples (success segments) per behaviour, from the held-out episodes.
        #[arg(long, default_value_t = PlayArgs::new("").goal_examples)]
        goal_examples: usize,
        /// Skill attempts per episode.
        #[arg(long, default_value_t = PlayConfig::default().skills_per_episode)]
        skills_per_episode: usize,
        /// Probability of a free motion before each skill attempt.
        #[arg(long, default_value_t = PlayConfig::default().free_motion_prob)]
        free_motion_prob: f64,
        /// Fraction of attempts that push or pull part way and stop.
        #[arg(long, default_value_t = PlayConfig::default().partial_fraction)]
        partial_fraction: f64,
        /// Fraction of attempts abandoned before contact.
        #[arg(long, default_value_t = PlayConfig::default().abandon_fraction)]
        abandon_fraction: f64,
        /// Replace an existing dataset at --out.
        #[arg(long)]
        overwrite: bool,
        /// Cameras rendered at every frame, stored as `observation.images.<camera>` (PNG image
        /// features): `static`, `gripper` or `static,gripper`; `CAMERA:N` renders that one at
        /// N×N. Default: none (state-only data).
        #[arg(long, value_delimiter = ',', value_parser = disco::recording::parse_camera_request)]
        camera: Vec<disco::recording::CameraRequest>,
        /// Side N (N×N pixels) of every --camera without its own `:N` [default: static 200,
        /// gripper 84, as CALVIN].
        #[arg(long, value_parser = disco::recording::parse_image_size)]
        image_size: Option<usize>,
    },
    /// Train a model.
    Train {
        #[command(subcommand)]
        what: TrainCommand,
    },
    /// Roll out a trained policy, optionally steered by DynaGuide (--guide): one JSON per
    /// (task, early-stop rule, seed) cell.
    Eval {
        #[command(flatten)]
        args: disco::cli::EvalArgs,
        /// This shard's cells only: `i/n` takes the i-th, (i+n)-th, … cell of the sweep
        /// (task-major, then early-stop rule, then seed); `disco report` over --out merges
        /// the shards.
        #[arg(long)]
        shard: Option<disco::shard::Shard>,
    },
    /// Everything end to end: play data, base policy, dynamics model, teachers, students,
    /// evaluation and the report (default: the built-in quick configuration).
    Pipeline(disco::cli::PipelineArgs),
    /// Train a student policy on teacher data (diffusion BC; several datasets are merged),
    /// from the base policy (--init) or from scratch.
    Distill(disco::cli::DistillArgs),
    /// On-policy noise matching (Phase 1.1): the student (from the base) acts, and the
    /// DynaGuide teacher's ε' at every noisy chunk its sampler visits is its regression target.
    MatchNoise(disco::cli::MatchNoiseArgs),
    /// Continual consolidation on a finished pipeline: every ordering of its tasks fine-tuned
    /// one after another (sequential, or with balanced replay), the final checkpoints
    /// evaluated on every task, unguided and with DynaGuide reapplied.
    Continual(disco::cli::ContinualArgs),
    /// Merged consolidation on a finished pipeline: a student per set of tasks (every pair,
    /// all) on their merged teachers, and the transfer matrix of every student on every task.
    Multitask(disco::cli::MultitaskArgs),
    /// DynaGuide as a teacher: full-episode guided rollouts of one task, the completion-quality
    /// ones kept as a dataset for the student.
    Collect(disco::cli::CollectArgs),
    /// Check the guidance score without a policy: per behaviour and segment phase, the AUC
    /// of G at held-out chunks of that behaviour against all others.
    GuidanceAuc(disco::cli::GuidanceAucArgs),
    /// Check the guidance score at fixed states: from sampled resets, does G against a
    /// behaviour's goals prefer that behaviour's scripted chunk over the other feasible ones?
    GuidanceChoice(disco::cli::GuidanceChoiceArgs),
    /// Turn evaluation cells (JSON files or directories of them) into a markdown report and
    /// PNG bar charts, mean ± std over seeds.
    Report(disco::cli::ReportArgs),
    /// A continual run's cells by where each task came in its ordering (1st trained … last,
    /// every earlier task, every cell): the forgetting curve, mean ± std over orderings.
    Forgetting(disco::cli::ForgettingArgs),
    /// Serve a policy over gRPC (disco.serve.v1) to robots and other clients: batched across
    /// clients, with health, metrics, bearer tokens and TLS.
    Serve(disco::cli::ServeArgs),
    /// Write a policy in another project's format (`disco export lerobot RUN OUT`).
    Export {
        #[command(subcommand)]
        what: disco::cli::ExportCommand,
    },
    /// Time the policy and the rollouts (figures for results/).
    #[cfg(feature = "bench")]
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Render one camera frame of a seeded reset to PNG.
    Render {
        /// Seed of the random reset to render.
        #[arg(long, default_value_t = 0)]
        reset_seed: u64,
        /// Make the reset feasible for this task (e.g. drawer_open); random otherwise.
        #[arg(long)]
        task: Option<Task>,
        #[arg(long, default_value_t = CameraKind::Static, value_parser = camera_kind())]
        camera: CameraKind,
        /// Image width and height in pixels.
        #[arg(long, default_value_t = 128)]
        size: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum TrainCommand {
    /// The diffusion policy: proprio + scene state (or, with --modality image, camera images
    /// beside the proprio state) -> 16-step action chunks.
    Policy(disco::cli::TrainPolicyArgs),
    /// DynaGuide's latent dynamics model h(s, a): the end-of-segment scene state (or, with
    /// --modality image, the static camera's DINOv2 patch tokens) from the current ones and an
    /// action chunk.
    Dynamics {
        #[command(flatten)]
        args: disco::cli::TrainDynamicsArgs,
        #[command(flatten)]
        modality: disco::cli::ModalityArgs,
    },
    /// The progress model: current state + the next actions -> how soon each task completes
    /// (γ^steps), learned from play data; ranks a teacher's candidate chunks (`disco collect
    /// --progress-model`).
    Progress(disco::cli::TrainProgressArgs),
}

#[cfg(feature = "bench")]
#[derive(Subcommand)]
enum BenchCommand {
    /// DDIM-10 chunk latency per batch size and training throughput, per preset.
    Policy(disco::cli::bench::PolicyBenchArgs),
    /// Rollout throughput for 1, 8, 50 parallel environments; policy vs physics time.
    Rollouts(disco::cli::bench::RolloutBenchArgs),
    /// DynaGuide's latency per action chunk (M = 1, 4) against the unguided sampler, and the
    /// guided chunk's parts: U-Net, dynamics forward, backward.
    Guidance(disco::cli::bench::GuidanceBenchArgs),
    /// The policy's image encoder (ResNet18 + SpatialSoftmax): ms per image for 84 and 200 px
    /// at batch 1 and 50, and forward + backward at the training batch.
    ImageEncoder(disco::cli::bench::ImageEncoderBenchArgs),
    /// DynaGuide on the static camera: rendering, the DINOv2 encoding (once per call) and the
    /// guided chunk with a patch-token dynamics model at batch 1 and 8, M = 1 and 4; rollout
    /// throughput with rendering on and off.
    Visual(disco::cli::bench::VisualBenchArgs),
    /// The image-conditioned policy (static camera + proprio): ms per training update at
    /// batch 16 and 64, and one policy call for 8 environments.
    ImagePolicy(disco::cli::bench::ImagePolicyBenchArgs),
    /// N clients at a fixed control rate against a running `disco serve`: chunk latency
    /// p50 / p99, achieved rate, batch sizes.
    Serve(disco::cli::bench::ServeBenchArgs),
    /// The machine's memory read bandwidth and GEMM rate, and every network (U-Net, ResNet18
    /// encoder, DINOv2, dynamics transformer) as a fraction of its floor; `--out` writes the
    /// JSON that scripts/bench_table.py sets beside PyTorch's.
    Roofline(disco::cli::bench::RooflineBenchArgs),
}

/// Runs one `disco bench` command.
#[cfg(feature = "bench")]
fn run_bench(what: BenchCommand, device: ComputeDevice) -> Result<()> {
    use disco::bench;
    match what {
        BenchCommand::Policy(args) => bench::run_policy_bench(&args.spec(device)),
        BenchCommand::Rollouts(args) => bench::run_rollout_bench(&args.spec(device)),
        BenchCommand::Guidance(args) => bench::run_guidance_bench(&args.spec(device)),
        BenchCommand::ImageEncoder(args) => bench::run_image_encoder_bench(&args.spec(device)),
        BenchCommand::Visual(args) => bench::run_visual_bench(&args.spec(device)),
        BenchCommand::ImagePolicy(args) => bench::run_image_policy_bench(&args.spec(device)),
        BenchCommand::Roofline(args) => bench::run_roofline_bench(&args.spec(device)),
        BenchCommand::Serve(args) => {
            let runs = bench::run_serve_bench(&args.spec()?)?;
            if let Some(out) = &args.out {
                let json = serde_json::to_string_pretty(&runs)? + "\n";
                disco_io::write_atomic(out, json.as_bytes())?;
            }
            Ok(())
        }
    }
}

/// `render --camera`: the simulator's [`CameraKind`], each value with its help line.
fn camera_kind() -> impl clap::builder::TypedValueParser<Value = CameraKind> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new([
        PossibleValue::new(CameraKind::Static.name()).help("CALVIN's static camera"),
        PossibleValue::new(CameraKind::Gripper.name()).help("The camera on the gripper"),
    ])
    .map(|name| {
        name.parse::<CameraKind>()
            .expect("one of the possible values")
    })
}

fn run(cli: Cli) -> Result<()> {
    // Checked before any work; every spec of the command carries it to its stage.
    let device = cli.device;
    device.device()?;
    match cli.command {
        Command::Play {
            out,
            episodes,
            seed,
            heldout,
            goal_examples,
            skills_per_episode,
            free_motion_prob,
            partial_fraction,
            abandon_fraction,
            overwrite,
            camera,
            image_size,
        } => {
            let cameras = disco::recording::resolve_cameras(&camera, image_size)?;
            let config = PlayConfig {
                skills_per_episode,
                free_motion_prob,
                partial_fraction,
                abandon_fraction,
            };
            let t0 = std::time::Instant::now();
            let args = PlayArgs {
                out,
                episodes,
                seed,
                heldout,
                goal_examples,
                overwrite,
                config,
            };
            let s = if cameras.is_empty() {
                write_play_dataset(&args)?
            } else {
                disco::play_data::write_play_dataset_with_cameras(&args, &cameras)?
            };
            let segments: usize = s.label_counts.iter().map(|(_, n)| n).sum();
            disco::say!(
                "wrote {}: {} episodes, {} frames, {} segments in {:.1}s",
                s.dataset.path.display(),
                s.dataset.total_episodes,
                s.dataset.total_frames,
                segments,
                t0.elapsed().as_secs_f64()
            );
            if !cameras.is_empty() {
                let cams: Vec<String> = cameras
                    .iter()
                    .map(|c| format!("{} {}×{}", c.kind.feature(), c.size, c.size))
                    .collect();
                disco::say!("camera images: {}", cams.join(", "));
            }
            let counts: Vec<String> = s
                .label_counts
                .iter()
                .map(|(l, n)| format!("{l} {n}"))
                .collect();
            disco::say!("segments per behaviour: {}", counts.join(", "));
            disco::say!(
                "goal examples ({} per behaviour, from {} held-out episodes): {}",
                goal_examples,
                s.heldout_episodes,
                s.goal_labels.join(", ")
            );
            if !s.goal_labels_skipped.is_empty() {
                let skipped: Vec<String> = s
                    .goal_labels_skipped
                    .iter()
                    .map(|(l, n)| format!("{l} ({n})"))
                    .collect();
                disco::say!(
                    "no goal examples for (too few held-out segments): {}",
                    skipped.join(", ")
                );
            }
        }
        Command::Train {
            what: TrainCommand::Policy(args),
        } => disco::policy::stage::run_train_policy(args.spec(device))?,
        Command::Train {
            what: TrainCommand::Dynamics { args, modality },
        } => disco::dynamics::run_train_dynamics_with(args.spec(device), &(&modality).into())?,
        Command::Train {
            what: TrainCommand::Progress(args),
        } => {
            disco::progress_model::run_train_progress(&args.spec(device))?;
        }
        Command::Eval { args, shard } => {
            disco::eval::run_eval_shard(&args.spec(device)?, shard)?;
        }
        Command::Pipeline(args) if args.print_config => {
            disco::say!("{}", disco::pipeline::checked_toml(&args.config()?)?);
        }
        Command::Pipeline(args) => {
            disco::pipeline::run_pipeline(&args.spec(device)?)?;
        }
        Command::Distill(args) => disco::policy::stage::run_distill(args.spec(device))?,
        Command::Continual(args) => {
            disco::continual::run_continual(&args.spec(device))?;
        }
        Command::Multitask(args) => {
            disco::continual::run_multitask(&args.spec(device))?;
        }
        Command::MatchNoise(args) => {
            let checkpoint = disco::noise_matching::run_match_noise(&args.spec(device)?)?;
            disco::say!("student: {}", checkpoint.display());
        }
        Command::Collect(args) => {
            disco::teacher::run_collect(&args.spec(device)?)?;
        }
        Command::GuidanceAuc(args) => {
            disco::guidance::discrimination::run_guidance_auc(&args.spec(device))?
        }
        Command::GuidanceChoice(args) => {
            disco::guidance::choice::run_guidance_choice(&args.spec(device))?
        }
        Command::Report(args) => {
            let report = disco::report::run_report(&(&args).into())?;
            disco::say!(
                "wrote {} ({} rows)",
                args.out.join(disco::report::MARKDOWN_FILE).display(),
                report.rows.len()
            );
        }
        Command::Serve(args) => disco::serve::run_serve(&args.spec()?, &device.device()?)?,
        Command::Export {
            what: disco::cli::ExportCommand::Lerobot(args),
        } => {
            let out = disco::interop::export_lerobot(&args.run, &args.out, args.state_dim)?;
            disco::say!(
                "wrote the LeRobot DiffusionPolicy directory {}",
                out.display()
            );
        }
        Command::Forgetting(args) => {
            let report = disco::report::run_forgetting(&(&args).into())?;
            disco::say!("wrote {}", report.markdown.display());
        }
        #[cfg(feature = "bench")]
        Command::Bench { what } => run_bench(what, device)?,
        Command::Render {
            reset_seed,
            task,
            camera,
            size,
            out,
        } => {
            disco::output::check_writable_file(&out)?;
            let reset = sample_reset(task, &mut rng_for(reset_seed, 0));
            let env = disco_sim::env::PlayTable::new(&reset);
            let cam = camera.camera(&env, size);
            let img = Renderer::new().render(&env, &cam);
            img.save_png(&out)
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
            disco::say!("wrote {} ({size}x{size})", out.display());
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    // Report lines to stdout; progress spans as bars on stderr; diagnostics (`RUST_LOG`) to
    // stderr around the bars, never the report lines twice.
    let bars = tracing_indicatif::IndicatifLayer::new();
    let diagnostics = tracing_subscriber::fmt::layer()
        .with_writer(bars.get_stderr_writer())
        .with_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_filter(tracing_subscriber::filter::filter_fn(|meta| {
            meta.target() != disco::progress::OUT && meta.target() != disco::progress::PROGRESS
        }));
    let bars = bars.with_filter(tracing_subscriber::filter::filter_fn(|meta| {
        meta.target() == disco::progress::PROGRESS
    }));
    tracing_subscriber::registry()
        .with(disco::progress::ReportLines::layer())
        .with(bars)
        .with(diagnostics)
        .init();
    let cli = Cli::parse();
    // The whole command runs on a rayon worker: every GEMM and fused op of the network splits
    // its work with rayon, and called from the main thread each of those hand-offs puts the
    // caller to sleep and wakes it again (kernel scheduling was ~20 % of a batch-32 DDIM
    // chunk; on a worker, nested parallelism is work-stealing instead). Batch 32 chunk:
    // 312 → 158 ms on this 2-core machine (`results/policy.md`).
    match rayon::ThreadPoolBuilder::new()
        .build()
        .expect("rayon pool")
        .install(|| run(cli))
    {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
