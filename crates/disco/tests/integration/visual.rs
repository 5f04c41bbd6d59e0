//! The image modality on tiny inputs: a play dataset with a 28 × 28 static camera, a tiny
//! DINOv2 (depth 2, width 32, 3 × 3 patches at 42 px) with random weights in a temporary
//! safetensors file, the token cache (built once, reused, resumed, refused when stale), an
//! image dynamics model and its guidance gradient, and a guided evaluation cell that renders
//! and encodes each observation once.

use crate::gradcheck;

use crate::tiny;

use std::path::{Path, PathBuf};

use disco::cli::GuideArgs;
use disco::dynamics::{
    run_train_dynamics_with, DynamicsModality, DynamicsTrainer, TrainDynamicsSpec, TrainedDynamics,
};
use disco::eval::SweepActor;
use disco::eval::{run_cell, run_eval, EvalCell, EvalSpec};
use disco::goals::load_goal_examples;
use disco::guidance::{
    calibrated_scale, DynaGuide, DynaGuideConfig, GoalTargets, GuidedActor, CALIBRATION_STATES,
};
use disco::modality::ModalityChoice;
use disco::play_data::{write_play_dataset_with_cameras, PlayArgs};
use disco::recording::{CameraKind, PlayCamera};
use disco::rollout::{RolloutConfig, RolloutSpec};
use disco::visual::{PatchEncoder, TokenCache, STATIC_CAMERA};
use disco_data::Dataset;
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{
    cpu_device, ComputeDevice, Dinov2Config, Dinov2Naming, DynamicsModelConfig, TensorMap,
    TokenLayout,
};
use disco_sim::play::PlayConfig;
use disco_sim::{EarlyStop, Task};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Side of the dataset's static camera frames.
const IMAGE: usize = 28;

/// Depth 2, width 32, 2 heads, MLP 64 at 42 px (3 × 3 patches of 14) from a pretrained grid
/// of 4: the shape of `disco_nn`'s DINOv2 tests, small enough to encode 900 frames in a blink.
fn tiny_dinov2() -> Dinov2Config {
    Dinov2Config::new()
        .with_depth(2)
        .with_width(32)
        .with_heads(2)
        .with_mlp(64)
        .with_pretrained_grid(4)
        .with_image_size(42)
}

/// Random tiny DINOv2 weights (from `seed`) written as a torch-hub safetensors file.
fn write_dinov2(path: &Path, seed: u64) {
    tiny_dinov2()
        .init(&Device::flex(), seed)
        .to_tensors(Dinov2Naming::TorchHub)
        .write(path, None)
        .unwrap();
}

struct Fixture {
    tmp: tempfile::TempDir,
    data_dir: PathBuf,
    dinov2: PathBuf,
}

impl Fixture {
    fn data(&self) -> Dataset {
        Dataset::open(&self.data_dir).unwrap()
    }

    fn encoder(&self) -> PatchEncoder {
        PatchEncoder::load_with(&self.dinov2, &tiny_dinov2(), &cpu_device()).unwrap()
    }
}

/// Two play episodes (900 frames; episode 1 held out, its door_left segment a goal example)
/// with the static camera at 28 px, and tiny DINOv2 weights.
fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let args = PlayArgs {
        out: data_dir.clone(),
        episodes: 2,
        seed: 1,
        heldout: 0.5,
        goal_examples: 1,
        overwrite: false,
        config: PlayConfig {
            skills_per_episode: 3,
            ..PlayConfig::default()
        },
    };
    let camera = PlayCamera {
        kind: CameraKind::Static,
        size: IMAGE,
    };
    write_play_dataset_with_cameras(&args, &[camera]).unwrap();
    let dinov2 = tmp.path().join("dinov2_tiny.safetensors");
    write_dinov2(&dinov2, 1);
    Fixture {
        tmp,
        data_dir,
        dinov2,
    }
}

/// An image model narrower (16) than the patches (32), so the projection is exercised.
fn tiny_image_model(encoder: &PatchEncoder) -> DynamicsModelConfig {
    DynamicsModelConfig::cpu()
        .with_width(16)
        .with_layers(2)
        .with_heads(2)
        .with_feed_forward(32)
        .with_tokens(TokenLayout::playtable_image(
            encoder.patches(),
            encoder.width(),
        ))
}

/// Three updates of batch 4 on episode 0, held-out episode 1, into `run`.
fn train_image_model(f: &Fixture, encoder: &PatchEncoder, run: &Path) {
    let model = tiny_image_model(encoder);
    let (split, training) = (tiny::two_episode_split(), tiny::dynamics_training());
    DynamicsTrainer::new_image(
        &f.data(),
        split,
        model,
        training,
        run,
        encoder,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();
}

fn rgb_of(data: &Dataset, frames: &[usize]) -> Vec<Vec<u8>> {
    frames
        .iter()
        .map(|&f| data.image(STATIC_CAMERA, f).unwrap().rgb)
        .collect()
}

fn rows(data: &Dataset, feature: &str, frames: &[usize]) -> Vec<f32> {
    let view = data.f32_feature(feature).unwrap();
    frames.iter().flat_map(|&f| view.row(f).to_vec()).collect()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec_as().unwrap()
}

/// A minimal safetensors file of one f16 tensor: what the cache's parts are.
fn write_f16_safetensors(
    path: &Path,
    metadata: &serde_json::Value,
    shape: [usize; 3],
    data: &[u8],
) {
    let header = serde_json::json!({
        "__metadata__": metadata,
        "tokens": { "dtype": "F16", "shape": shape, "data_offsets": [0, data.len()] },
    });
    let mut json = serde_json::to_vec(&header).unwrap();
    json.resize(json.len().div_ceil(8) * 8, b' ');
    let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
    bytes.extend(json);
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).unwrap();
}

/// The metadata and data section of a cache file.
fn read_f16_safetensors(path: &Path) -> (serde_json::Value, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header["__metadata__"].clone(), bytes[8 + n..].to_vec())
}

#[test]
fn the_token_cache_is_built_once_then_reused_and_an_interrupted_build_resumes() {
    let f = fixture();
    let data = f.data();
    let n = data.num_frames();
    let built = f.encoder();
    let cache = TokenCache::open_or_build(&data, STATIC_CAMERA, &built).unwrap();
    assert_eq!(built.images_encoded(), n as u64, "every frame encoded once");
    assert_eq!((cache.frames(), cache.patches(), cache.width()), (n, 9, 32));
    let path = TokenCache::path(&f.data_dir, STATIC_CAMERA);
    assert_eq!(cache.file_path(), path);
    assert!(
        !path.with_extension("safetensors.parts").exists(),
        "parts removed"
    );

    // A valid safetensors file (the safetensors crate parses it) of one F16 tensor.
    let parsed = TensorMap::from_bytes(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(parsed.other_dtype("tokens"), Some("F16"));

    // The cached tokens are the encoder's, rounded to f16 (relative error ≤ 2⁻¹¹).
    let frames = [0, 17, n - 1];
    let rgb = rgb_of(&data, &frames);
    let refs: Vec<&[u8]> = rgb.iter().map(Vec::as_slice).collect();
    let direct = values(built.encode(&refs, IMAGE, IMAGE));
    let (mut cached, mut scratch) = (Vec::new(), Vec::new());
    for &frame in &frames {
        cache.read_frame(frame, &mut cached, &mut scratch).unwrap();
    }
    assert_eq!(cached.len(), direct.len());
    for (c, d) in cached.iter().zip(&direct) {
        assert!((c - d).abs() <= d.abs() * 4.9e-4 + 1e-7, "{c} vs {d}");
    }

    // A second run (a fresh encoder of the same weights) reads the cache: no encoding at all.
    let again = f.encoder();
    let reopened = TokenCache::open_or_build(&data, STATIC_CAMERA, &again).unwrap();
    assert_eq!(again.images_encoded(), 0, "the cache spared the encoder");
    let mut reread = Vec::new();
    for &frame in &frames {
        reopened
            .read_frame(frame, &mut reread, &mut scratch)
            .unwrap();
    }
    assert_eq!(reread, cached);

    // Interrupted after episode 0: only its part exists. The build keeps it and encodes the rest.
    let (metadata, tokens) = read_f16_safetensors(&path);
    let episode0 = data.episodes()[0].frames();
    let parts = PathBuf::from(format!("{}.parts", path.display()));
    std::fs::create_dir_all(&parts).unwrap();
    let mut part_meta = metadata.clone();
    part_meta["first_frame"] = serde_json::json!("0");
    let part_bytes = &tokens[..episode0.len() * 9 * 32 * 2];
    write_f16_safetensors(
        &parts.join("episode-000000.safetensors"),
        &part_meta,
        [episode0.len(), 9, 32],
        part_bytes,
    );
    std::fs::remove_file(&path).unwrap();
    let resumed = f.encoder();
    TokenCache::open_or_build(&data, STATIC_CAMERA, &resumed).unwrap();
    assert_eq!(
        resumed.images_encoded(),
        (n - episode0.len()) as u64,
        "episode 0 came from its part"
    );
    assert_eq!(read_f16_safetensors(&path).1, tokens, "the same cache");
}

#[test]
fn a_stale_cache_is_refused_in_one_line() {
    let f = fixture();
    let data = f.data();
    TokenCache::open_or_build(&data, STATIC_CAMERA, &f.encoder()).unwrap();
    let path = TokenCache::path(&f.data_dir, STATIC_CAMERA);

    // Other weights: refused, not rebuilt, and the encoder is never run.
    let other_weights = f.tmp.path().join("dinov2_other.safetensors");
    write_dinov2(&other_weights, 2);
    let other = PatchEncoder::load_with(&other_weights, &tiny_dinov2(), &cpu_device()).unwrap();
    let err = TokenCache::open_or_build(&data, STATIC_CAMERA, &other).unwrap_err();
    let msg = format!("{err:#}");
    assert!(!msg.contains('\n'), "{msg}");
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    assert!(
        msg.contains("is stale") && msg.contains("DINOv2 weights"),
        "{msg}"
    );
    assert!(
        msg.contains(other.fingerprint()) && msg.contains("delete it"),
        "{msg}"
    );
    assert_eq!(other.images_encoded(), 0);

    // The dataset rewritten (its statistics differ): refused as well.
    let stats = f.data_dir.join("meta/stats.json");
    let mut text = std::fs::read_to_string(&stats).unwrap();
    text.push('\n');
    std::fs::write(&stats, text).unwrap();
    let msg = format!(
        "{:#}",
        TokenCache::open(
            &Dataset::open(&f.data_dir).unwrap(),
            STATIC_CAMERA,
            f.encoder().fingerprint()
        )
        .unwrap_err()
    );
    assert!(!msg.contains('\n') && msg.contains("is stale"), "{msg}");
    assert!(msg.contains("other data"), "{msg}");

    // A dataset without the camera says how to record it.
    let plain = f.tmp.path().join("plain");
    let args = PlayArgs {
        out: plain.clone(),
        episodes: 2,
        seed: 1,
        heldout: 0.5,
        goal_examples: 1,
        overwrite: false,
        config: PlayConfig {
            skills_per_episode: 1,
            ..PlayConfig::default()
        },
    };
    disco::play_data::write_play_dataset(&args).unwrap();
    let err =
        TokenCache::open_or_build(&Dataset::open(&plain).unwrap(), STATIC_CAMERA, &f.encoder())
            .unwrap_err();
    assert!(
        format!("{err:#}").contains("disco play --camera static"),
        "{err:#}"
    );
}

#[test]
fn image_dynamics_predict_patch_tokens_and_the_guidance_gradient_matches_finite_differences() {
    let f = fixture();
    let data = f.data();
    let run = f.tmp.path().join("dynamics");
    let encoder = f.encoder();
    train_image_model(&f, &encoder, &run);
    assert_eq!(encoder.images_encoded(), data.num_frames() as u64);

    let dynamics = TrainedDynamics::load(&run, &cpu_device()).unwrap();
    let record = dynamics.encoder_record().unwrap();
    assert_eq!(
        (record.camera.as_str(), record.image_size),
        (STATIC_CAMERA, IMAGE)
    );
    assert_eq!(record.fingerprint, encoder.fingerprint());
    assert!(
        dynamics.normalizers().scene.is_none(),
        "tokens are used raw"
    );

    // Goal targets: h(cached tokens of the segment's last frame, its action × 16), [N, 9·32].
    let (examples, _, _) = load_goal_examples(&f.data_dir).unwrap();
    let targets =
        GoalTargets::from_examples(&dynamics, &data, &examples, "door_left", &[], 20).unwrap();
    assert_eq!((targets.dim(), targets.num_positives()), (9 * 32, 1));
    let last = examples.get("door_left").unwrap()[0].final_frame();
    let cache = TokenCache::open(&data, STATIC_CAMERA, encoder.fingerprint())
        .unwrap()
        .unwrap();
    let (mut tokens, mut scratch) = (Vec::new(), Vec::new());
    cache.read_frame(last, &mut tokens, &mut scratch).unwrap();
    let expected = dynamics
        .predict_from_tokens(
            &rows(&data, "observation.state", &[last]),
            &tokens,
            &rows(&data, "action", &[last; 16]),
        )
        .unwrap();
    assert_eq!(targets.positives(), expected.as_slice());
    assert!(dynamics
        .predict(&[0.0; 8], &[0.0; 24], &[0.0; 112])
        .is_err());

    // The guide's states: two dataset frames, encoded once.
    let config = DynaGuideConfig {
        scale: 1.0,
        alpha: 2.0,
        repeats: 1,
    };
    let action = dynamics.normalizers().action.clone();
    let mut guide = DynaGuide::new(dynamics, &action, targets, config).unwrap();
    let frames = [40, 300];
    let rgb = rgb_of(&data, &frames);
    let refs: Vec<&[u8]> = rgb.iter().map(Vec::as_slice).collect();
    let patches = guide
        .dynamics()
        .encoder()
        .unwrap()
        .encode(&refs, IMAGE, IMAGE);
    assert_eq!(patches.dims(), [2, 9, 32]);
    guide
        .set_image_states(&rows(&data, "observation.state", &frames), patches)
        .unwrap();
    assert!(
        guide.set_states(&[0.0; 16], &[0.0; 48]).is_err(),
        "no scene states"
    );

    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x: Vec<f32> = (0..2 * 16 * 7)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    let chunk = |v: &[f32]| {
        Tensor::<3>::from_data(TensorData::new(v.to_vec(), [2, 16, 7]), &Device::flex())
    };
    let (g0, grad) = guide.score_and_gradient(&chunk(&x));
    let grad = values(grad);
    assert_eq!(grad.len(), 2 * 16 * 7);
    assert!(grad.iter().all(|v| v.is_finite()) && grad.iter().any(|v| *v != 0.0));
    let total = |v: &[f32]| -> f64 {
        guide
            .score_and_gradient(&chunk(v))
            .0
            .iter()
            .map(|&g| g as f64)
            .sum()
    };
    assert_eq!(
        total(&x),
        g0.iter().map(|&g| g as f64).sum::<f64>(),
        "the states are reused as they are"
    );

    // Central differences along the gradient and random directions, in f32 through the whole
    // model: the same h = 2e-2 and the bound 1e-3 of |∇G| as the state model's test (f32
    // rounding of G, about 1e-7 relative, over 2h gives ~1e-5; the O(h²) truncation of a
    // smooth G is ~1e-4 here), which a wrong sign, scale or missing term exceeds by far.
    let random = (0..3)
        .map(|_| {
            (0..x.len())
                .map(|_| rng.sample::<f32, _>(StandardNormal))
                .collect()
        })
        .collect();
    gradcheck::assert_matches_central_differences(&x, &grad, total, random);
    // No denoising step re-encodes: the frames were encoded once, above.
    assert_eq!(guide.dynamics().encoder().unwrap().images_encoded(), 2);
}

/// A two-update policy on episode 0.
fn tiny_policy(f: &Fixture) -> PathBuf {
    crate::tiny::train_policy(&f.data(), &f.tmp.path().join("policy"))
}

#[test]
fn a_guided_eval_cell_with_an_image_model_renders_and_encodes_each_observation_once() {
    let f = fixture();
    let run = f.tmp.path().join("dynamics");
    train_image_model(&f, &f.encoder(), &run);
    let policy = tiny_policy(&f);
    let guide = GuideArgs {
        guide: Some(run.clone()),
        examples: Some(f.data_dir.clone()),
        repeats: Some(2),
        ..GuideArgs::default()
    };

    // 2 environments × 16 steps, 14 actions per chunk: 2 calls of 2 rows.
    let mut actor = SweepActor::load_with(
        &policy,
        &guide.steering().unwrap(),
        &[Task::DoorLeft],
        None,
        Some(&f.dinov2),
        &cpu_device(),
    )
    .unwrap();
    let record = actor.retarget(Task::DoorLeft).unwrap();
    let mut cfg = RolloutConfig::new(Task::DoorLeft, 2, 0);
    cfg.horizon = 16;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 2;
    let (cell, _) = run_cell(&mut actor, &cfg, "image", record, None).unwrap();
    let timing = cell.policy_timing.unwrap();
    assert_eq!((timing.calls, timing.chunks), (2, 4));
    assert!(cell.outcomes.iter().all(|o| o.steps == 16));
    let stats = cell.guidance_stats.unwrap();
    assert_eq!(
        stats.calls,
        2 * 10 * 2,
        "every DDIM step and repeat is guided"
    );
    assert!(stats.gradient_rms > 0.0 && stats.gradient_rms.is_finite());
    let mut guided = actor.into_guided().unwrap();
    let encoded = |a: &GuidedActor| a.guide.dynamics().encoder().unwrap().images_encoded();
    assert_eq!(
        encoded(&guided),
        4,
        "one DINOv2 encoding per observation, none per denoising step"
    );

    // --target-rms: the calibration renders and encodes its reset states once for its rounds.
    let scale = calibrated_scale(&mut guided, Task::DoorLeft, 0.1).unwrap();
    assert!(scale.is_finite() && scale > 0.0);
    assert_eq!(encoded(&guided), 4 + CALIBRATION_STATES as u64);

    // The command's path: disco eval --guide IMAGE_RUN --examples DIR --dinov2 WEIGHTS.
    let out = f.tmp.path().join("cell.json");
    let args = EvalSpec {
        early_stops: vec![EarlyStop::None],
        rollouts: RolloutSpec::new(2, 16, 2).unwrap(),
        steering: guide.steering().unwrap(),
        dinov2: Some(f.dinov2.clone()),
        ..EvalSpec::new(&policy, vec![Task::DoorLeft], &out)
    };
    run_eval(&args).unwrap();
    let written = EvalCell::read(&out).unwrap();
    assert_eq!(written.guidance.unwrap().repeats, 2);
    assert_eq!(written.outcomes, cell.outcomes, "the same rollouts");

    // Missing weights: the loader's message, naming the file and where to put it.
    let args = EvalSpec {
        out: f.tmp.path().join("other.json"),
        dinov2: Some(f.tmp.path().join("nowhere/dinov2_vits14.safetensors")),
        ..args
    };
    let msg = format!("{:#}", run_eval(&args).unwrap_err());
    assert!(
        msg.contains("DINOv2 weights not found at")
            && msg.contains("nowhere/dinov2_vits14.safetensors"),
        "{msg}"
    );
    assert!(msg.contains("put it there") && !msg.contains('\n'), "{msg}");
}

#[test]
fn train_dynamics_image_needs_the_dinov2_weights_and_names_a_missing_file() {
    let f = fixture();
    let args = TrainDynamicsSpec {
        device: ComputeDevice::Cpu,
        data: f.data_dir.clone(),
        out: f.tmp.path().join("run"),
        preset: disco::policy::Preset::Cpu,
        resume: false,
        schedule: Default::default(),
    };
    let image = |dinov2: Option<PathBuf>| DynamicsModality {
        modality: ModalityChoice::Image,
        dinov2,
    };
    let msg = format!(
        "{:#}",
        run_train_dynamics_with(args.clone(), &image(None)).unwrap_err()
    );
    assert!(msg.contains("--modality image needs --dinov2"), "{msg}");
    let missing = f.tmp.path().join("dinov2_vits14.safetensors");
    let msg = format!(
        "{:#}",
        run_train_dynamics_with(args, &image(Some(missing.clone()))).unwrap_err()
    );
    assert!(
        msg.contains(&format!(
            "DINOv2 weights not found at {}",
            missing.display()
        )),
        "{msg}"
    );
}
