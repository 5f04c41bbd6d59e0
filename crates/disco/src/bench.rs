//! `disco bench`: timings that name their configuration, batch and machine, so figures in
//! `results/` can be reproduced and compared across machines.

mod image_policy;
mod roofline;
mod serve;
mod visual;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{rgb_to_unit, AdamW, ImageEncoderConfig, LinearNormalizer, NoiseSchedule};
use disco_nn::{ComputeDevice, WeightPrecision};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use disco_sim::{EarlyStop, Task, ACTION_DIM};

use crate::dynamics::TrainedDynamics;
use crate::env::{Environment, Playtable};
use crate::goals::load_goal_examples;
use crate::guidance::{
    other_behaviours, DynaGuide, DynaGuideConfig, GoalTargets, GuidedActor, ResetStates,
    DEFAULT_MAX_EXAMPLES,
};
use crate::policy::{epsilon_mse, DiffusionPolicy, Normalizers, PolicyConfig, Preset};
use crate::rollout::{run_rollouts, DiffusionActor, RolloutConfig, TimedPolicy};

pub use image_policy::{run_image_policy_bench, ImagePolicyBenchSpec};
pub use roofline::{run_roofline_bench, RooflineBenchSpec};
pub use serve::{run_serve_bench, ClientMode, ServeBenchSpec, ServeLoad};
pub use visual::{run_visual_bench, VisualBenchSpec};

/// What `disco bench` measures (PolicyBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyBenchSpec {
    /// Network sizes to time.
    pub preset: Vec<Preset>,
    /// Batch sizes of the DDIM-10 chunk timing.
    pub batch: Vec<usize>,
    /// Batch size of the training-throughput timing (0 skips it).
    pub train_batch: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    pub repeats: usize,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
    /// How the sampling network stores its convolution kernels, each timed in turn.
    pub weights: Vec<WeightPrecision>,
}

/// Every bench's first lines, so a pasted table keeps where it was measured: the machine
/// and the compute device.
fn print_machine(device: ComputeDevice, resolved: &Device) {
    crate::say!("machine: {}", crate::output::machine());
    crate::say!("device: {}", device.label(resolved));
}

/// The cargo profile this binary was built with (timings from a debug build mean little).
fn build_profile() -> &'static str {
    if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    }
}

/// Runs `disco bench policy`, printing one markdown row per cell as it is measured.
pub fn run_policy_bench(args: &PolicyBenchSpec) -> Result<()> {
    if args.repeats == 0 {
        bail!("--repeats must be at least 1");
    }
    if args.batch.contains(&0) {
        bail!("--batch sizes must be at least 1");
    }
    let device = args.device.device()?;
    print_machine(args.device, &device);
    crate::say!("build: {}", build_profile());
    crate::say!("");
    crate::say!("| preset | down_dims | what | batch | median | min | per sample |");
    crate::say!("| --- | --- | --- | ---: | ---: | ---: | ---: |");
    for &preset in &args.preset {
        // The playtable's shapes: 32-D observation rows, 7-D actions.
        let config = preset.policy(32, 7);
        let dims = format!("{:?}", config.unet.down_dims);
        let mut policy = random_policy(&config, &device)?;
        for &weights in &args.weights {
            policy.set_weight_precision(weights)?;
            for &batch in &args.batch {
                let t = time_median(args.repeats, || {
                    chunk_call(&policy, batch);
                });
                let what = format!(
                    "DDIM-{} chunk, {weights} kernels",
                    config.num_inference_steps
                );
                crate::say!(
                    "| {preset:?} | {dims} | {what} | {batch} | {:.1} ms | {:.1} ms | {:.2} ms |",
                    ms(t.0),
                    ms(t.1),
                    ms(t.0) / batch as f64
                );
            }
        }
        if args.train_batch > 0 {
            let mut update = TrainingUpdate::new(&config, preset, args.train_batch, &device);
            let t = time_median(args.repeats, || update.run());
            let per_s = args.train_batch as f64 / t.0.as_secs_f64();
            crate::say!(
                "| {preset:?} | {dims} | training update | {} | {:.0} ms | {:.0} ms | {per_s:.0} samples/s |",
                args.train_batch,
                ms(t.0),
                ms(t.1)
            );
        }
    }
    Ok(())
}

/// Waits until `device` has run all the work queued on it (a no-op on the CPU, which runs each
/// operation as it is called).
fn sync(device: &Device) {
    device
        .sync()
        .unwrap_or_else(|e| panic!("the device failed to run the timed work: {e}"));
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
fn random_policy(config: &PolicyConfig, device: &Device) -> Result<DiffusionPolicy> {
    let normalizers = unit_normalizers(config.obs_dim(), config.action_dim());
    let unet = config.unet.init(device);
    DiffusionPolicy::new(config.clone(), normalizers, unet, 0)
}

/// Normalizers that map [-1, 1] to itself, for `obs` and `action` dimensions.
fn unit_normalizers(obs: usize, action: usize) -> Normalizers {
    let unit = |dim: usize| {
        let rows: Vec<f32> = [-1.0f32, 1.0].iter().flat_map(|&v| vec![v; dim]).collect();
        LinearNormalizer::fit_limits(&rows, dim)
    };
    Normalizers {
        obs: unit(obs),
        action: unit(action),
    }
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
    fn new(config: &PolicyConfig, preset: Preset, batch: usize, device: &Device) -> Self {
        let train = preset.training();
        let device = device.clone().autodiff();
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
        // A GPU queues the update and returns; the timing is of the update done.
        sync(&self.device);
    }
}

/// What `disco bench` measures (ImageEncoderBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageEncoderBenchSpec {
    /// Square image sides in pixels (84: CALVIN's gripper camera; 200: its static camera).
    pub size: Vec<usize>,
    /// Batch sizes of the forward (inference) timing.
    pub batch: Vec<usize>,
    /// Batch size of the forward + backward timing, the encoder's share of a training update
    /// (16: the reference's training batch; 0 skips it).
    pub train_batch: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    pub repeats: usize,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// Runs `disco bench image-encoder`: milliseconds per image of the policy's ResNet18 +
/// SpatialSoftmax encoder (freshly initialised: the cost does not depend on the weights), per
/// image size and batch, printing one markdown row per cell as it is measured.
pub fn run_image_encoder_bench(args: &ImageEncoderBenchSpec) -> Result<()> {
    if args.repeats == 0 {
        bail!("--repeats must be at least 1");
    }
    if args.batch.contains(&0) || args.size.contains(&0) {
        bail!("--batch and --size must be at least 1");
    }
    let resolved = args.device.device()?;
    print_machine(args.device, &resolved);
    crate::say!("build: {}", build_profile());
    crate::say!("");
    crate::say!("| image | keypoint grid | what | batch | median | min | per image |");
    crate::say!("| --- | --- | --- | ---: | ---: | ---: | ---: |");
    for &side in &args.size {
        let config = ImageEncoderConfig::new(side, side);
        let [gh, gw] = config.feature_map_size();
        let row = |what: &str, batch: usize, t: (Duration, Duration)| {
            crate::say!(
                "| {side}×{side} | {gh}×{gw} | {what} | {batch} | {:.1} ms | {:.1} ms | {:.2} ms |",
                ms(t.0),
                ms(t.1),
                ms(t.0) / batch as f64
            );
        };
        let device = resolved.clone();
        let encoder = config.init(&device);
        for &batch in &args.batch {
            let images = random_images(batch, side, &device);
            let t = time_median(args.repeats, || {
                let features = encoder.forward(images.clone());
                assert_eq!(features.dims(), [batch, config.feature_dim]);
                let _ = features.into_data();
            });
            row("forward", batch, t);
        }
        if args.train_batch > 0 {
            let device = resolved.clone().autodiff();
            let encoder = config.init(&device);
            let images = random_images(args.train_batch, side, &device);
            let t = time_median(args.repeats, || {
                let _ = encoder.forward(images.clone()).sum().backward();
                sync(&device);
            });
            row("forward + backward", args.train_batch, t);
        }
    }
    Ok(())
}

/// `batch` seeded random RGB images `side × side`, as the encoder's [0, 1] input.
fn random_images(batch: usize, side: usize, device: &Device) -> Tensor<4> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let images: Vec<Vec<u8>> = (0..batch)
        .map(|_| (0..side * side * 3).map(|_| rng.random()).collect())
        .collect();
    let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
    rgb_to_unit(&refs, side, side, device)
}

/// What `disco bench` measures (RolloutBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutBenchSpec {
    /// A trained policy run (default: freshly initialised `--preset` weights, which cost the
    /// same per call but move the robot differently).
    pub policy: Option<PathBuf>,
    /// Network size when no --policy is given.
    pub preset: Preset,
    /// Parallel environment counts to time.
    pub envs: Vec<usize>,
    /// Episodes per environment in each timing.
    pub episodes_per_env: u64,
    pub horizon: usize,
    /// `none` runs full episodes (the steady state); `first-motion` ends them early.
    pub early_stop: EarlyStop,
    pub task: Task,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// Runs `disco bench rollouts`: environment steps per second and the policy's share of the
/// time, per parallel environment count.
pub fn run_rollout_bench(args: &RolloutBenchSpec) -> Result<()> {
    if args.envs.contains(&0) || args.episodes_per_env == 0 || args.horizon == 0 {
        bail!("--envs, --episodes-per-env and --horizon must be at least 1");
    }
    let device = args.device.device()?;
    let policy = match &args.policy {
        Some(run) => DiffusionPolicy::load(run, &device)?,
        None => random_policy(
            &args.preset.policy(Playtable::SPEC.obs_dim(), ACTION_DIM),
            &device,
        )?,
    };
    let source = args
        .policy
        .as_ref()
        .map_or(format!("random {:?} weights", args.preset), |p| {
            p.display().to_string()
        });
    print_machine(args.device, &device);
    crate::say!(
        "policy: {source}, down_dims {:?}, DDIM-{}; task {}, early stop {}, horizon {}",
        policy.config().unet.down_dims,
        policy.config().num_inference_steps,
        args.task,
        args.early_stop,
        args.horizon
    );
    crate::say!("");
    crate::say!("| envs | episodes | env steps | wall | env steps/s | episodes/min | policy calls | mean batch | policy share | physics + rest |");
    crate::say!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let mut actor = DiffusionActor::new(policy, &Playtable::SPEC)?;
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
        crate::say!(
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

/// What `disco bench` measures (GuidanceBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct GuidanceBenchSpec {
    /// Policy run directory (its newest checkpoint) or checkpoint sidecar.
    pub policy: PathBuf,
    /// Dynamics run directory (its newest checkpoint) or checkpoint sidecar.
    pub guide: PathBuf,
    /// Goal examples: a play dataset directory (its goal_examples.json) or such a file.
    pub examples: PathBuf,
    /// The task steered towards (its goal examples, the reference's preset scale and α).
    pub task: Task,
    /// Batch sizes (environments per policy call).
    pub batch: Vec<usize>,
    /// DDIM updates per timestep M of the guided chunks.
    pub repeats: Vec<usize>,
    /// The other articulated behaviours' goals as negative targets (as the quick pipeline's
    /// teacher).
    pub other_negatives: bool,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    pub timing_repeats: usize,
    /// Seed of the reset states the batch starts from.
    pub seed: u64,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

impl GuidanceBenchSpec {
    /// Rejects empty or zero batch sizes and repeat counts before anything is loaded.
    pub fn validate(&self) -> Result<()> {
        batch_and_repeats(&self.batch, &self.repeats)?;
        if self.timing_repeats == 0 {
            bail!("--timing-repeats must be at least 1");
        }
        Ok(())
    }
}

/// The guided benches' shared check: a non-empty `--batch` list and `--repeats` (M) list,
/// every entry at least 1.
fn batch_and_repeats(batch: &[usize], repeats: &[usize]) -> Result<()> {
    if batch.is_empty() || batch.contains(&0) {
        bail!("--batch sizes must be at least 1");
    }
    if repeats.is_empty() || repeats.contains(&0) {
        bail!("--repeats (M) must be at least 1");
    }
    Ok(())
}

/// One batch size's timings (median, min) of `disco bench guidance`.
struct GuidanceTimes {
    batch: usize,
    unguided: (Duration, Duration),
    /// Per M: the guided chunk.
    guided: Vec<(usize, (Duration, Duration))>,
    unet: (Duration, Duration),
    dyn_forward: (Duration, Duration),
    dyn_forward_backward: (Duration, Duration),
}

/// Runs `disco bench guidance`: DynaGuide's latency per action chunk against the unguided
/// sampler, and the guided chunk's parts (U-Net, dynamics forward, backward), each timed on
/// its own at the same batch.
pub fn run_guidance_bench(args: &GuidanceBenchSpec) -> Result<()> {
    args.validate()?;
    let device = args.device.device()?;
    let policy = DiffusionPolicy::load(&args.policy, &device)?;
    let dynamics = TrainedDynamics::load(&args.guide, &device)?;
    let (examples, dataset, _) = load_goal_examples(&args.examples)?;
    let negatives = if args.other_negatives {
        other_behaviours(args.task, &examples)
    } else {
        Vec::new()
    };
    let targets = GoalTargets::from_examples(
        &dynamics,
        &dataset,
        &examples,
        args.task.name(),
        &negatives,
        DEFAULT_MAX_EXAMPLES,
    )?;
    // The task's preset, as `disco eval --guide` with no strength options.
    let config = DynaGuideConfig::preset(args.task);
    let dyn_step = dynamics.step();
    let dyn_cfg = dynamics.config().clone();
    let guide = DynaGuide::new(dynamics, &policy.normalizers().action, targets, config)?;
    let mut actor = GuidedActor::new(policy, guide, &Playtable::SPEC)?;

    let c = actor.policy().config().clone();
    print_machine(args.device, &device);
    crate::say!(
        "policy: {} (step {}), down_dims {:?}, {} obs frames, DDIM-{}",
        args.policy.display(),
        actor.policy().step(),
        c.unet.down_dims,
        c.n_obs_steps,
        c.num_inference_steps
    );
    crate::say!(
        "guide: {} (step {dyn_step}), width {}, {} layers, {} heads, feed-forward {}; task {}, {} positive and {} negative targets, scale {}, α {}",
        args.guide.display(),
        dyn_cfg.width,
        dyn_cfg.layers,
        dyn_cfg.heads,
        dyn_cfg.feed_forward,
        args.task,
        actor.guide.targets().num_positives(),
        actor.guide.targets().num_negatives(),
        config.scale,
        config.alpha
    );
    crate::say!(
        "median (min) of {} timed calls after one warm-up; states: {} resets (seed {})",
        args.timing_repeats,
        args.task,
        args.seed
    );

    let mut all = Vec::new();
    for &batch in &args.batch {
        all.push(time_guidance(&mut actor, args, batch)?);
    }
    let steps = c.num_inference_steps;
    crate::say!("{}", guidance_tables(&all, steps).trim_end());
    Ok(())
}

/// Fresh per-row noise generators, the same for every timed call.
fn batch_rngs(batch: usize) -> Vec<ChaCha8Rng> {
    (0..batch as u64).map(ChaCha8Rng::seed_from_u64).collect()
}

fn time_guidance(
    actor: &mut GuidedActor,
    args: &GuidanceBenchSpec,
    batch: usize,
) -> Result<GuidanceTimes> {
    let n = args.timing_repeats;
    let c = actor.policy().config().clone();
    let states = ResetStates::sample(args.task, args.seed, batch, c.n_obs_steps);
    actor.guide.set_states(&states.proprio, &states.scene)?;

    let policy = actor.policy();
    let unguided = time_median(n, || {
        let mut rngs = batch_rngs(batch);
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        let chunks = policy.sample_chunks(&states.obs, &mut refs);
        assert!(chunks.values().iter().all(|v| v.is_finite()));
    });

    let targets = actor.guide.targets().clone();
    let preset = *actor.guide.config();
    let mut guided = Vec::new();
    for &m in &args.repeats {
        let config = DynaGuideConfig {
            repeats: m,
            ..preset
        };
        actor.guide.retarget(targets.clone(), config)?;
        let (policy, guide) = (&actor.base.policy, &mut actor.guide);
        let t = time_median(n, || {
            let mut rngs = batch_rngs(batch);
            let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
            let chunks = policy.sample_chunks_guided(&states.obs, &mut refs, guide);
            assert!(chunks.values().iter().all(|v| v.is_finite()));
        });
        guided.push((m, t));
    }
    actor.guide.retarget(targets, preset)?;

    // The parts of one guided denoising call, at a standard normal chunk (the first DDIM
    // step's input) and the middle train timestep (the cost depends on neither).
    let (policy, guide) = (&actor.base.policy, &actor.guide);
    let device = policy.device();
    let shape = [batch, c.horizon, c.action_dim()];
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let noise: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    let x = Tensor::<3>::from_data(TensorData::new(noise, shape), device);
    let mut cond = states.obs.clone();
    policy.normalizers().obs.normalize_in_place(&mut cond);
    let row = c.n_obs_steps * c.obs_dim();
    let cond = Tensor::<2>::from_data(TensorData::new(cond, [batch, row]), device);
    let t = c.ddim.num_train_timesteps / 2;
    let timestep = Tensor::<1>::from_data(TensorData::new(vec![t as f32], [1]), device);
    let unet = time_median(n, || {
        let eps = policy
            .unet()
            .forward(x.clone(), timestep.clone(), Some(cond.clone()));
        std::hint::black_box(eps.into_data());
    });

    // The forward half of `DynaGuide::score_and_gradient`: the chunk on the tape, through the
    // action map and the model, then the score. The tape is the dynamics model's device, as
    // the guide's.
    let dynamics = guide.dynamics();
    let tape = dynamics.device().clone().autodiff();
    let (proprio, scene) = dynamics.state_tensors(&states.proprio, &states.scene, &tape)?;
    let alpha = guide.config().alpha;
    let dyn_forward = time_median(n, || {
        let chunk = x.clone().to_device(&tape).autodiff().require_grad();
        let z_hat = dynamics.model().forward(
            scene.clone(),
            proprio.clone(),
            guide.action_map().apply(chunk),
        );
        let g = guide.targets().score_tensor(z_hat, alpha);
        std::hint::black_box(g.into_data());
    });
    let dyn_forward_backward = time_median(n, || {
        let (scores, grad) = guide.score_and_gradient(&x);
        std::hint::black_box((scores, grad.into_data()));
    });
    Ok(GuidanceTimes {
        batch,
        unguided,
        guided,
        unet,
        dyn_forward,
        dyn_forward_backward,
    })
}

/// The three markdown tables of `disco bench guidance`: latency per chunk, the parts per
/// call, and the guided chunk's time split into those parts (`steps` DDIM steps).
fn guidance_tables(all: &[GuidanceTimes], steps: usize) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "\nLatency per action chunk\n");
    let _ = writeln!(
        s,
        "| batch | sampler | U-Net calls | dynamics fwd+bwd | median | min | per sample | × unguided |"
    );
    let _ = writeln!(
        s,
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"
    );
    for r in all {
        let base = ms(r.unguided.0);
        let mut row = |what: String, calls: usize, dyn_calls: usize, t: (Duration, Duration)| {
            let _ = writeln!(
                s,
                "| {} | {what} | {calls} | {dyn_calls} | {:.1} ms | {:.1} ms | {:.2} ms | {:.2}× |",
                r.batch,
                ms(t.0),
                ms(t.1),
                ms(t.0) / r.batch as f64,
                ms(t.0) / base
            );
        };
        row(format!("unguided DDIM-{steps}"), steps, 0, r.unguided);
        for &(m, t) in &r.guided {
            row(format!("DynaGuide M = {m}"), steps * m, steps * m, t);
        }
    }
    let _ = writeln!(s, "\nOne guided denoising call's parts, per call\n");
    let _ = writeln!(s, "| batch | part | median | min |");
    let _ = writeln!(s, "| ---: | --- | ---: | ---: |");
    for r in all {
        let backward = ms(r.dyn_forward_backward.0) - ms(r.dyn_forward.0);
        for (part, (median, min)) in [
            ("U-Net ε forward (no tape)", r.unet),
            ("dynamics forward + score (tape)", r.dyn_forward),
            ("dynamics forward + backward", r.dyn_forward_backward),
        ] {
            let _ = writeln!(
                s,
                "| {} | {part} | {:.2} ms | {:.2} ms |",
                r.batch,
                ms(median),
                ms(min)
            );
        }
        let _ = writeln!(
            s,
            "| {} | backward (difference of medians) | {backward:.2} ms | |",
            r.batch
        );
    }
    let _ = writeln!(
        s,
        "\nWhere a chunk's time goes: calls × median per call, and the share of the chunk's median (other = the rest: DDIM updates, noise, guidance scaling, copies)\n"
    );
    let _ = writeln!(
        s,
        "| batch | sampler | chunk | U-Net | dynamics forward | dynamics backward | other |"
    );
    let _ = writeln!(s, "| ---: | --- | ---: | ---: | ---: | ---: | ---: |");
    for r in all {
        let (u, f) = (ms(r.unet.0), ms(r.dyn_forward.0));
        let b = ms(r.dyn_forward_backward.0) - f;
        let mut row = |what: String, chunk: f64, calls: usize, guided: bool| {
            let k = calls as f64;
            let (fk, bk) = if guided { (f * k, b * k) } else { (0.0, 0.0) };
            let other = chunk - u * k - fk - bk;
            let cell = |v: f64| format!("{v:.1} ms ({:.0} %)", 100.0 * v / chunk);
            let _ = writeln!(
                s,
                "| {} | {what} | {chunk:.1} ms | {} | {} | {} | {} |",
                r.batch,
                cell(u * k),
                cell(fk),
                cell(bk),
                cell(other)
            );
        };
        row(
            format!("unguided DDIM-{steps}"),
            ms(r.unguided.0),
            steps,
            false,
        );
        for &(m, t) in &r.guided {
            row(format!("DynaGuide M = {m}"), ms(t.0), steps * m, true);
        }
    }
    s
}
