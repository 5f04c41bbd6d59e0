//! `disco bench`: timings that name their configuration, batch and machine, so figures in
//! `results/` can be reproduced and compared across machines.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{LinearNormalizer, NoiseSchedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use disco_sim::{EarlyStop, Task, ACTION_DIM};

use crate::policy::{epsilon_mse, AdamW, DiffusionPolicy, Normalizers, PolicyConfig, Preset};
use crate::rollout::{run_rollouts, DiffusionActor, RolloutConfig, TimedPolicy};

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
}

/// The machine a figure was measured on: CPU model, logical CPUs, worker threads.
pub fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split_once(':'))
        .map_or("unknown CPU", |(_, m)| m.trim());
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!(
        "{model}, {cpus} logical CPUs, {} rayon threads",
        rayon::current_num_threads()
    )
}

/// Runs `disco bench policy`, printing one markdown row per cell as it is measured.
pub fn run_policy_bench(args: &PolicyBenchArgs) -> Result<()> {
    if args.repeats == 0 {
        bail!("--repeats must be at least 1");
    }
    if args.batch.contains(&0) {
        bail!("--batch sizes must be at least 1");
    }
    println!("machine: {}", machine());
    println!(
        "build: {}",
        if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
    );
    println!();
    println!("| preset | down_dims | what | batch | median | min | per sample |");
    println!("| --- | --- | --- | ---: | ---: | ---: | ---: |");
    for &preset in &args.preset {
        // The playtable's shapes: 32-D observation rows, 7-D actions.
        let config = preset.policy(32, 7);
        let dims = format!("{:?}", config.unet.down_dims);
        let policy = random_policy(&config)?;
        for &batch in &args.batch {
            let t = time_median(args.repeats, || {
                chunk_call(&policy, batch);
            });
            let what = format!("DDIM-{} chunk", config.num_inference_steps);
            println!(
                "| {preset:?} | {dims} | {what} | {batch} | {:.1} ms | {:.1} ms | {:.2} ms |",
                ms(t.0),
                ms(t.1),
                ms(t.0) / batch as f64
            );
        }
        if args.train_batch > 0 {
            let mut update = TrainingUpdate::new(&config, preset, args.train_batch);
            let t = time_median(args.repeats, || update.run());
            let per_s = args.train_batch as f64 / t.0.as_secs_f64();
            println!(
                "| {preset:?} | {dims} | training update | {} | {:.0} ms | {:.0} ms | {per_s:.0} samples/s |",
                args.train_batch,
                ms(t.0),
                ms(t.1)
            );
        }
    }
    Ok(())
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// (median, min) of `repeats` timed calls after one warm-up call.
fn time_median(repeats: usize, mut f: impl FnMut()) -> (Duration, Duration) {
    f();
    let mut times: Vec<Duration> = (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed()
        })
        .collect();
    times.sort();
    (times[times.len() / 2], times[0])
}

/// A freshly initialised policy with normalizers over [-1, 1] (timing does not depend on the
/// weights' values).
fn random_policy(config: &PolicyConfig) -> Result<DiffusionPolicy> {
    let unit = |dim: usize| {
        let rows: Vec<f32> = [-1.0f32, 1.0].iter().flat_map(|&v| vec![v; dim]).collect();
        LinearNormalizer::fit_limits(&rows, dim)
    };
    let normalizers = Normalizers {
        obs: unit(config.obs_dim()),
        action: unit(config.action_dim()),
    };
    let unet = config.unet.init(&Device::flex());
    DiffusionPolicy::new(config.clone(), normalizers, unet, 0)
}

/// One `sample_chunks` call for `batch` random observation histories.
fn chunk_call(policy: &DiffusionPolicy, batch: usize) {
    let c = policy.config();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs: Vec<f32> = (0..batch * c.n_obs_steps * c.obs_dim())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut rngs: Vec<ChaCha8Rng> = (0..batch as u64).map(ChaCha8Rng::seed_from_u64).collect();
    let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
    let chunks = policy.sample_chunks(&obs, &mut refs);
    assert!(
        chunks.values().iter().all(|v| v.is_finite()),
        "non-finite chunk"
    );
}

/// One optimiser update of the training loop (ε-MSE forward, backward, AdamW, EMA) on random
/// data of the policy's shapes.
struct TrainingUpdate {
    model: disco_nn::ConditionalUnet1D,
    optim: AdamW<disco_nn::ConditionalUnet1D>,
    ema: disco_nn::EmaModel<disco_nn::ConditionalUnet1D>,
    schedule: NoiseSchedule,
    device: Device,
    batch: usize,
    shape: [usize; 3],
    cond_dim: usize,
    rng: ChaCha8Rng,
}

impl TrainingUpdate {
    fn new(config: &PolicyConfig, preset: Preset, batch: usize) -> Self {
        let train = preset.training();
        let device = Device::flex().autodiff();
        let model = config.unet.init(&device);
        Self {
            optim: AdamW::new(train.optimizer.clone(), &model),
            ema: train.ema.init(&model),
            schedule: NoiseSchedule::squaredcos_cap_v2(config.ddim.num_train_timesteps),
            model,
            device,
            batch,
            shape: [batch, config.horizon, config.action_dim()],
            cond_dim: config.n_obs_steps * config.obs_dim(),
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    fn run(&mut self) {
        let n = self.shape.iter().product();
        let mut normal = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| self.rng.sample::<f32, _>(StandardNormal))
                .collect()
        };
        let (actions, noise, cond) = (normal(n), normal(n), normal(self.batch * self.cond_dim));
        let timesteps: Vec<usize> = (0..self.batch)
            .map(|_| {
                self.rng
                    .random_range(0..self.schedule.num_train_timesteps())
            })
            .collect();
        let d = &self.device;
        let loss = epsilon_mse(
            &self.model,
            &self.schedule,
            Tensor::from_data(TensorData::new(actions, self.shape), d),
            Tensor::from_data(TensorData::new(noise, self.shape), d),
            Tensor::from_data(TensorData::new(cond, [self.batch, self.cond_dim]), d),
            &timesteps,
        );
        let grads = loss.backward();
        self.model = self.optim.step(self.model.clone(), &grads, 1e-4);
        self.ema.step(&self.model);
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

/// Runs `disco bench rollouts`: environment steps per second and the policy's share of the
/// time, per parallel environment count.
pub fn run_rollout_bench(args: &RolloutBenchArgs) -> Result<()> {
    if args.envs.contains(&0) || args.episodes_per_env == 0 || args.horizon == 0 {
        bail!("--envs, --episodes-per-env and --horizon must be at least 1");
    }
    let policy = match &args.policy {
        Some(run) => DiffusionPolicy::load(run)?,
        None => random_policy(&args.preset.policy(crate::rollout::OBS_DIM, ACTION_DIM))?,
    };
    let source = args
        .policy
        .as_ref()
        .map_or(format!("random {:?} weights", args.preset), |p| {
            p.display().to_string()
        });
    println!("machine: {}", machine());
    println!(
        "policy: {source}, down_dims {:?}, DDIM-{}; task {}, early stop {}, horizon {}",
        policy.config().unet.down_dims,
        policy.config().num_inference_steps,
        args.task,
        args.early_stop,
        args.horizon
    );
    println!();
    println!("| envs | episodes | env steps | wall | env steps/s | episodes/min | policy calls | mean batch | policy share | physics + rest |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut actor = DiffusionActor::new(policy)?;
    for &envs in &args.envs {
        let episodes = envs as u64 * args.episodes_per_env;
        let mut cfg = RolloutConfig::new(args.task, episodes, 0);
        cfg.horizon = args.horizon;
        cfg.early_stop = args.early_stop;
        cfg.parallel_envs = envs;
        let mut timed = TimedPolicy::new(&mut actor);
        let t0 = Instant::now();
        let (outcomes, _) = run_rollouts(&mut timed, &cfg, |_| {})?;
        let wall = t0.elapsed().as_secs_f64();
        let timing = timed.timing();
        let steps: usize = outcomes.iter().map(|o| o.steps).sum();
        let share = timing.policy_s / wall;
        println!(
            "| {envs} | {episodes} | {steps} | {wall:.1} s | {:.0} | {:.1} | {} | {:.1} | {:.0} % | {:.0} % |",
            steps as f64 / wall,
            episodes as f64 * 60.0 / wall,
            timing.calls,
            timing.mean_batch(),
            100.0 * share,
            100.0 * (1.0 - share)
        );
    }
    Ok(())
}
