//! `disco bench image-policy`: what the image-conditioned policy costs, freshly initialised
//! (the cost does not depend on the weights): one training update (encoder and U-Net forward,
//! backward, AdamW and EMA over both) per batch size, and one policy call (encoding every
//! history frame, then DDIM) for a batch of environments.

use anyhow::{bail, Result};
use disco_data::OBS_STATE;
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::ComputeDevice;
use disco_nn::{ImageEncoderConfig, NoiseSchedule};
use disco_sim::{ACTION_DIM, PROPRIO_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{build_profile, ms, print_machine, sync, time_median, unit_normalizers};
use crate::policy::{
    epsilon_mse, image_tensor, push_unit_chw, DiffusionPolicy, Learner, Modality, ObsEncoder,
    PolicyCamera, PolicyConfig, Preset, TrainConfig,
};
use crate::recording::CameraKind;

/// What `disco bench` measures (ImagePolicyBenchSpec).
#[derive(Clone, Debug, PartialEq)]
pub struct ImagePolicyBenchSpec {
    /// Side of the static camera's square frames, the policy's only camera.
    pub size: usize,
    /// Batch sizes of the training-update timing (16: the reference's).
    pub train_batch: Vec<usize>,
    /// Environments in the timed policy call (0 skips it).
    pub envs: usize,
    /// Timed repetitions per cell (after one untimed warm-up); the median is reported.
    pub repeats: usize,
    /// Where the networks compute (`cpu`, `cuda:N`; the command line's `--device`).
    pub device: ComputeDevice,
}

/// Runs `disco bench image-policy`, printing one markdown row per cell as it is measured.
pub fn run_image_policy_bench(args: &ImagePolicyBenchSpec) -> Result<()> {
    if args.repeats == 0 || args.size == 0 || args.train_batch.contains(&0) {
        bail!("--repeats, --size and --train-batch must be at least 1");
    }
    let s = args.size;
    let camera = PolicyCamera {
        name: CameraKind::Static.name().to_string(),
        feature: CameraKind::Static.feature().to_string(),
        encoder: ImageEncoderConfig::new(s, s),
    };
    let modality = Modality::Image {
        cameras: vec![camera],
    };
    let features = vec![OBS_STATE.to_string()];
    let config = Preset::Cpu.policy_with_modality(features, PROPRIO_DIM, ACTION_DIM, 2, modality);
    let device = args.device.device()?;
    print_machine(args.device, &device);
    crate::say!(
        "build: {}; policy: cpu preset, To 2, static camera {s}×{s} + proprio",
        build_profile()
    );
    crate::say!("");
    crate::say!("| what | batch | median | min |");
    crate::say!("| --- | ---: | ---: | ---: |");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for &batch in &args.train_batch {
        let t = time_median(
            args.repeats,
            training_update(&config, batch, &mut rng, &device),
        );
        crate::say!(
            "| training update (forward, backward, AdamW, EMA) | {batch} | {:.0} ms | {:.0} ms |",
            ms(t.0),
            ms(t.1)
        );
    }
    if args.envs > 0 {
        let policy = random_image_policy(&config, &device)?;
        let frames = random_frames(&mut rng, args.envs * config.n_obs_steps, s);
        let lowdim = vec![0.0; args.envs * config.n_obs_steps * PROPRIO_DIM];
        let mut rngs: Vec<ChaCha8Rng> = (0..args.envs as u64)
            .map(ChaCha8Rng::seed_from_u64)
            .collect();
        let t = time_median(args.repeats, || {
            let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
            let chunks = policy.sample_chunks_with_images(&lowdim, &[&frames], &mut refs, None);
            assert_eq!(chunks.batch(), args.envs);
        });
        crate::say!(
            "| policy call (encode {} frames, DDIM {}) | {} envs | {:.0} ms | {:.0} ms |",
            args.envs * config.n_obs_steps,
            config.num_inference_steps,
            args.envs,
            ms(t.0),
            ms(t.1)
        );
    }
    Ok(())
}

/// One update of a fresh image policy on a random batch of `batch` windows, as a closure.
fn training_update<'a>(
    config: &'a PolicyConfig,
    batch: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> impl FnMut() + 'a {
    let device = device.clone().autodiff();
    let train = TrainConfig::new();
    let encoder = ObsEncoder::init(config.modality.cameras(), &device);
    let mut learner = Learner::fresh(config.unet.init(&device), Some(encoder), &train);
    let (h, a, to) = (config.horizon, ACTION_DIM, config.n_obs_steps);
    let side = config.modality.cameras()[0].encoder.height;
    let rows = batch * to;
    let frames = random_frames(rng, rows, side);
    let mut values = Vec::with_capacity(frames.len());
    for frame in frames.chunks_exact(side * side * 3) {
        push_unit_chw(frame, &mut values);
    }
    let images = image_tensor(values, side, side, &device);
    let normal = |rng: &mut ChaCha8Rng, n: usize| -> Vec<f32> {
        (0..n).map(|_| rng.sample(StandardNormal)).collect()
    };
    let lowdim = Tensor::<2>::from_data(
        TensorData::new(normal(rng, rows * PROPRIO_DIM), [rows, PROPRIO_DIM]),
        &device,
    );
    let actions = Tensor::<3>::from_data(
        TensorData::new(normal(rng, batch * h * a), [batch, h, a]),
        &device,
    );
    let noise = Tensor::<3>::from_data(
        TensorData::new(normal(rng, batch * h * a), [batch, h, a]),
        &device,
    );
    let schedule = NoiseSchedule::squaredcos_cap_v2(config.ddim.num_train_timesteps);
    let timesteps: Vec<usize> = (0..batch)
        .map(|_| rng.random_range(0..schedule.num_train_timesteps()))
        .collect();
    move || {
        let encoder = learner.encoder().expect("an image policy");
        let cond = encoder.condition(vec![images.clone()], lowdim.clone(), batch);
        let loss = epsilon_mse(
            &learner.model,
            &schedule,
            actions.clone(),
            noise.clone(),
            cond,
            &timesteps,
        );
        learner.update(loss, 1e-4);
        sync(&device);
    }
}

/// A freshly initialised image policy with normalizers over [-1, 1].
fn random_image_policy(config: &PolicyConfig, device: &Device) -> Result<DiffusionPolicy> {
    let device = device.clone();
    let unet = config.unet.init(&device);
    let encoder = ObsEncoder::init(config.modality.cameras(), &device);
    let normalizers = unit_normalizers(config.lowdim_dim(), config.action_dim());
    DiffusionPolicy::build(config.clone(), normalizers, unet, Some(encoder), 0)
}

/// `n` seeded random RGB frames `side × side`, back to back.
fn random_frames(rng: &mut ChaCha8Rng, n: usize, side: usize) -> Vec<u8> {
    (0..n * side * side * 3).map(|_| rng.random()).collect()
}
