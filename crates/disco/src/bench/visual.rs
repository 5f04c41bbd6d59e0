//! `disco bench visual`: what the image modality costs DynaGuide. Per policy call: rendering the
//! static camera, encoding it with DINOv2 (once per observation), and the guided chunk with a
//! patch-token dynamics model; and the rollout throughput with the static camera rendered at
//! every call or not.
//!
//! Every network is freshly initialised (DINOv2 too, unless `--dinov2` names real weights): the
//! cost does not depend on the weights' values.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::ComputeDevice;
use disco_nn::{Dinov2Config, Dinov2Naming, LinearNormalizer, TokenLayout};
use disco_sim::render::{Camera, CameraKind, Renderer};
use disco_sim::{rng_for, sample_reset, EarlyStop, PlayTable, Task, ACTION_DIM, PROPRIO_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use super::{batch_rngs, build_profile, ms, print_machine, random_policy, sync, time_median};
use crate::dynamics::{preset_model, DynamicsNormalizers, TrainedDynamics};
use crate::env::{CameraView, Environment, Playtable};
use crate::guidance::{DynaGuide, DynaGuideConfig, GoalTargets, ResetStates};
use crate::policy::{DiffusionPolicy, Preset};
use crate::rollout::{
    run_rollouts, DiffusionActor, ObsBatch, Policy, PolicyIo, RolloutConfig, TimedPolicy,
};
use crate::visual::{PatchEncoder, STATIC_CAMERA};

/// What `disco bench` measures (VisualBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct VisualBenchSpec {
    /// DINOv2 ViT-S/14 weights (default: random ones in a temporary file).
    pub dinov2: Option<PathBuf>,
    /// Sizes of the patch-token dynamics model (cpu: width 128 with a 384 → 128 projection;
    /// paper: the reference's width 384, no projection).
    pub preset: Vec<Preset>,
    /// Batch sizes (environments per policy call).
    pub batch: Vec<usize>,
    /// DDIM updates per timestep M of the guided chunks.
    pub repeats: Vec<usize>,
    /// Side of the static camera's frames (CALVIN's 200).
    pub image_size: usize,
    /// Positive goal targets (the reference's 20 examples per behaviour).
    pub targets: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    pub timing_repeats: usize,
    /// Environments of the rollout-throughput timing (0 skips it).
    pub rollout_envs: usize,
    /// Control steps per episode of the rollout-throughput timing.
    pub rollout_horizon: usize,
    /// The task whose resets the states come from.
    pub task: Task,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

impl VisualBenchSpec {
    /// Rejects empty or zero sizes before anything is built.
    pub fn validate(&self) -> Result<()> {
        super::batch_and_repeats(&self.batch, &self.repeats)?;
        if self.image_size == 0 || self.targets == 0 || self.timing_repeats == 0 {
            bail!("--image-size, --targets and --timing-repeats must be at least 1");
        }
        if self.rollout_envs > 0 && self.rollout_horizon == 0 {
            bail!("--rollout-horizon must be at least 1");
        }
        Ok(())
    }
}

/// Random ViT-S/14 weights in a temporary file, removed when dropped.
struct TempWeights(PathBuf);

impl TempWeights {
    fn write() -> Result<Self> {
        let path = std::env::temp_dir().join(format!(
            "disco-bench-dinov2-{}.safetensors",
            std::process::id()
        ));
        // On the host on purpose: the weights only go to the file.
        Dinov2Config::vit_small()
            .init(&Device::flex(), 0)
            .to_tensors(Dinov2Naming::TorchHub)
            .write(&path, None)
            .with_context(|| format!("writing random DINOv2 weights to {}", path.display()))?;
        Ok(Self(path))
    }
}

impl Drop for TempWeights {
    fn drop(&mut self) {
        std::fs::remove_file(&self.0).ok();
    }
}

/// A normalizer that maps [−1, 1] to itself.
fn unit(dim: usize) -> LinearNormalizer {
    let rows: Vec<f32> = [-1.0f32, 1.0].iter().flat_map(|&v| vec![v; dim]).collect();
    LinearNormalizer::fit_limits(&rows, dim)
}

/// An untrained patch-token dynamics model of `preset` with `weights`' encoder, and the guide
/// it makes for `policy` towards `targets` random goal predictions.
fn image_guide(
    preset: Preset,
    weights: &Path,
    image_size: usize,
    targets: usize,
    device: &Device,
    policy: &DiffusionPolicy,
) -> Result<DynaGuide> {
    let encoder = PatchEncoder::load(weights, device)?;
    let record = encoder.record(STATIC_CAMERA, image_size);
    let layout = TokenLayout::playtable_image(encoder.patches(), encoder.width());
    let config = preset_model(preset).with_tokens(layout);
    let normalizers = DynamicsNormalizers {
        proprio: unit(PROPRIO_DIM),
        scene: None,
        action: unit(ACTION_DIM),
    };
    let dim = config.tokens.prediction_dim();
    let dynamics =
        TrainedDynamics::untrained(&config, normalizers, Some((encoder, record)), device)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let positives = (0..targets * dim)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    let targets = GoalTargets::new(dim, positives, Vec::new())?;
    let config = DynaGuideConfig {
        repeats: 1,
        ..DynaGuideConfig::default()
    };
    DynaGuide::new(dynamics, &policy.normalizers().action, targets, config)
}

/// One batch size's timings (median, min) with one dynamics model.
struct Times {
    preset: Preset,
    batch: usize,
    render: (Duration, Duration),
    encode: (Duration, Duration),
    unguided: (Duration, Duration),
    /// Per M: setting the states (embedding the cached tokens) and the guided chunk.
    guided: Vec<(usize, (Duration, Duration))>,
    dyn_forward_backward: (Duration, Duration),
}

/// Renders `envs`' static cameras into `rgb` in parallel, one renderer per environment, as
/// the rollout engine does.
fn render_all(envs: &[PlayTable], renderers: &mut [Renderer], camera: &Camera, rgb: &mut [u8]) {
    let frame = camera.width * camera.height * 3;
    rgb.par_chunks_mut(frame)
        .zip(renderers.par_iter_mut())
        .zip(envs.par_iter())
        .for_each(|((out, r), env)| r.render_rgb(env, camera, out));
}

fn time_batch(
    args: &VisualBenchSpec,
    preset: Preset,
    policy: &DiffusionPolicy,
    guide: &mut DynaGuide,
    batch: usize,
) -> Result<Times> {
    let n = args.timing_repeats;
    let size = args.image_size;
    let c = policy.config();
    let states = ResetStates::sample_for(args.task, 0, batch, c.n_obs_steps, Some(size), &[]);
    let envs: Vec<PlayTable> = (0..batch as u64)
        .map(|i| PlayTable::new(&sample_reset(Some(args.task), &mut rng_for(0, i))))
        .collect();
    let camera = Camera::static_calvin(size, size);
    let mut renderers: Vec<Renderer> = (0..batch).map(|_| Renderer::new()).collect();
    let mut rgb = vec![0u8; batch * size * size * 3];
    let render = time_median(n, || render_all(&envs, &mut renderers, &camera, &mut rgb));
    assert_eq!(rgb, states.static_rgb, "the same frames as the resets'");

    let encoder = guide.dynamics().encoder().expect("an image guide");
    let frames: Vec<&[u8]> = rgb.chunks_exact(size * size * 3).collect();
    let mut patches = None;
    let encode = time_median(n, || {
        // The tokens stay on the compute device, where the guide takes them.
        let tokens = encoder.encode(&frames, size, size);
        sync(&tokens.device());
        patches = Some(tokens);
    });
    let patches = patches.expect("encoded");

    let unguided = time_median(n, || {
        let mut rngs = batch_rngs(batch);
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        let chunks = policy.sample_chunks(&states.obs, &mut refs);
        assert!(chunks.values().iter().all(|v| v.is_finite()));
    });
    let targets = guide.targets().clone();
    let base = *guide.config();
    let mut guided = Vec::new();
    for &m in &args.repeats {
        guide.retarget(targets.clone(), DynaGuideConfig { repeats: m, ..base })?;
        let mut failed = None;
        let t = time_median(n, || {
            if let Err(e) = guide.set_image_states(&states.proprio, patches.clone()) {
                failed = Some(e);
                return;
            }
            let mut rngs = batch_rngs(batch);
            let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
            let chunks = policy.sample_chunks_guided(&states.obs, &mut refs, guide);
            assert!(chunks.values().iter().all(|v| v.is_finite()));
        });
        if let Some(e) = failed {
            return Err(e);
        }
        guided.push((m, t));
    }
    guide.retarget(targets, base)?;

    // One guided denoising call's dynamics part: forward, score and backward at a standard
    // normal chunk (the first DDIM step's input; the cost does not depend on it).
    let shape = [batch, c.horizon, c.action_dim()];
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let noise: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    let x = Tensor::<3>::from_data(TensorData::new(noise, shape), policy.device());
    let dyn_forward_backward = time_median(n, || {
        let (scores, grad) = guide.score_and_gradient(&x);
        std::hint::black_box((scores, grad.into_data()));
    });
    Ok(Times {
        preset,
        batch,
        render,
        encode,
        unguided,
        guided,
        dyn_forward_backward,
    })
}

/// Runs `disco bench visual`, printing markdown tables.
pub fn run_visual_bench(args: &VisualBenchSpec) -> Result<()> {
    args.validate()?;
    let temp = match &args.dinov2 {
        Some(_) => None,
        None => Some(TempWeights::write()?),
    };
    let weights = args
        .dinov2
        .clone()
        .unwrap_or_else(|| temp.as_ref().expect("written").0.clone());
    let device = args.device.device()?;
    let policy = random_policy(
        &Preset::Cpu.policy(Playtable::SPEC.obs_dim(), ACTION_DIM),
        &device,
    )?;
    let c = policy.config().clone();
    print_machine(args.device, &device);
    crate::say!("build: {}", build_profile());
    crate::say!(
        "policy: random cpu-preset weights, down_dims {:?}, {} obs frames, DDIM-{}; DINOv2 ViT-S/14 at 224 px ({}); static camera {s}×{s}; {} goal targets; states: {} resets",
        c.unet.down_dims,
        c.n_obs_steps,
        c.num_inference_steps,
        match &args.dinov2 {
            Some(p) => p.display().to_string(),
            None => "random weights".into(),
        },
        args.targets,
        args.task,
        s = args.image_size,
    );
    crate::say!(
        "median (min) of {} timed calls after one warm-up\n",
        args.timing_repeats
    );
    let mut all = Vec::new();
    for &preset in &args.preset {
        let mut guide = image_guide(
            preset,
            &weights,
            args.image_size,
            args.targets,
            &device,
            &policy,
        )?;
        let m = guide.dynamics().config().clone();
        crate::say!(
            "dynamics {preset:?}: width {}, {} layers, {} heads, feed-forward {}, {} tokens ({} parameters)",
            m.width,
            m.layers,
            m.heads,
            m.feed_forward,
            m.tokens.num_tokens(),
            disco_nn::burn::module::Module::num_params(guide.dynamics().model())
        );
        for &batch in &args.batch {
            all.push(time_batch(args, preset, &policy, &mut guide, batch)?);
        }
    }
    crate::say!("{}", step_tables(&all, c.num_inference_steps).trim_end());
    if args.rollout_envs > 0 {
        crate::say!("");
        rollout_table(args, policy)?;
    }
    Ok(())
}

/// The per-call parts and the per-chunk totals, with what the reference's per-call encoding
/// would add.
fn step_tables(all: &[Times], steps: usize) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let cell = |t: (Duration, Duration)| format!("{:.1} ms ({:.1})", ms(t.0), ms(t.1));
    let _ = writeln!(s, "\nOne policy call's parts (median (min))\n");
    let _ = writeln!(
        s,
        "| dynamics | batch | render static camera | DINOv2 encode (once per call) | dynamics fwd+bwd (one denoising call) | unguided DDIM-{steps} chunk |"
    );
    let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: |");
    for r in all {
        let _ = writeln!(
            s,
            "| {:?} | {} | {} | {} | {} | {} |",
            r.preset,
            r.batch,
            cell(r.render),
            cell(r.encode),
            cell(r.dyn_forward_backward),
            cell(r.unguided)
        );
    }
    let _ = writeln!(
        s,
        "\nGuided chunk per policy call, DINOv2 shown apart (medians; ms per call, per env in brackets)\n"
    );
    let _ = writeln!(
        s,
        "| dynamics | batch | M | guided DDIM (tokens cached) | + encode once = total | encode at every one of the 10·M calls (the reference) | saved |"
    );
    let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in all {
        let b = r.batch as f64;
        let e = ms(r.encode.0);
        for &(m, t) in &r.guided {
            let g = ms(t.0);
            let ours = g + e;
            let reference = g + (steps * m) as f64 * e;
            let _ = writeln!(
                s,
                "| {:?} | {} | {m} | {g:.0} ({:.0}) | {ours:.0} ({:.0}) | {reference:.0} ({:.0}) | {:.1}× |",
                r.preset,
                r.batch,
                g / b,
                ours / b,
                reference / b,
                reference / ours
            );
        }
    }
    s
}

/// A policy that asks the rollout for the static camera's frames at every call and ignores
/// them: what rendering adds to a rollout, without an encoder.
struct Rendering<'a> {
    inner: &'a mut dyn Policy,
    size: usize,
}

impl Policy for Rendering<'_> {
    fn io(&self) -> PolicyIo {
        PolicyIo {
            current_view: Some(CameraView::of(CameraKind::Static, self.size)),
            ..self.inner.io()
        }
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        std::hint::black_box(obs.current.map(|f| f.rgb));
        self.inner.predict_action_chunk(obs, rngs, out)
    }
}

/// Full episodes of the unguided policy on `rollout_envs` environments, with and without the
/// static camera rendered at every policy call.
fn rollout_table(args: &VisualBenchSpec, policy: DiffusionPolicy) -> Result<()> {
    let mut actor = DiffusionActor::new(policy, &Playtable::SPEC)?;
    crate::say!(
        "Rollout throughput: {} environments × 1 episode of {} steps, {} (no early stop), unguided policy executing {} actions per call\n",
        args.rollout_envs, args.rollout_horizon, args.task, actor.executed_steps
    );
    crate::say!("| static camera | env steps | wall | env steps/s | episodes/min | policy calls | policy share | rendering + physics + rest |");
    crate::say!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for render in [false, true] {
        let mut cfg = RolloutConfig::new(args.task, args.rollout_envs as u64, 0);
        cfg.horizon = args.rollout_horizon;
        cfg.early_stop = EarlyStop::None;
        cfg.parallel_envs = args.rollout_envs;
        let mut timed = TimedPolicy::new(&mut actor);
        let t0 = Instant::now();
        let outcomes = if render {
            let mut rendering = Rendering {
                inner: &mut timed,
                size: args.image_size,
            };
            run_rollouts(&mut rendering, &cfg, |_| {})?.0
        } else {
            run_rollouts(&mut timed, &cfg, |_| {})?.0
        };
        let wall = t0.elapsed().as_secs_f64();
        let timing = timed.timing();
        let steps: usize = outcomes.iter().map(|o| o.steps).sum();
        let share = timing.policy_s / wall;
        crate::say!(
            "| {} | {steps} | {wall:.1} s | {:.0} | {:.1} | {} | {:.0} % | {:.0} % |",
            if render {
                format!("{s}×{s} at every call", s = args.image_size)
            } else {
                "off".into()
            },
            steps as f64 / wall,
            outcomes.len() as f64 * 60.0 / wall,
            timing.calls,
            100.0 * share,
            100.0 * (1.0 - share)
        );
    }
    Ok(())
}
