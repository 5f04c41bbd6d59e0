//! The image-conditioned diffusion policy on tiny inputs: a play dataset with 40 px static and
//! gripper cameras (the smallest side whose ResNet map is 2 × 2, so gradients reach the trunk),
//! a few updates, checkpoints that reload and resume, and rollouts that render each observation
//! once.

use crate::tiny;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Result;
use disco::cli::GuideArgs;
use disco::env::{Environment, Playtable};
use disco::eval::{run_cell, SweepActor};
use disco::guidance::Steering;
use disco::modality::ModalityChoice;
use disco::policy::checkpoint::{self, Sidecar};
use disco::policy::stage::{run_train_policy, Observation, ScheduleOverrides, TrainPolicySpec};
use disco::policy::{DiffusionPolicy, MetricsLine, Modality, METRICS_FILE, OBS_ENCODER_PREFIX};
use disco::rollout::{run_rollouts, DiffusionActor, ObsBatch, Policy, PolicyIo, RolloutConfig};
use disco_nn::{cpu_device, keyed_tensors, ComputeDevice, TensorMap};
use disco_sim::{EarlyStop, Task};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Side of both cameras' frames.
const IMAGE: usize = 40;

/// Two short play episodes with both cameras at 40 px (episode 1 held out), written once
/// for every test of this file.
fn play_data() -> &'static Path {
    static DATA: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, path) = DATA.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let path = write_play_data(tmp.path());
        (tmp, path)
    });
    path
}

fn write_play_data(root: &Path) -> PathBuf {
    tiny::write_two_episode_play(&root.join("play"), &tiny::both_cameras(IMAGE))
}

fn train_args(data: &Path, out: &Path, steps: u64) -> TrainPolicySpec {
    TrainPolicySpec {
        device: ComputeDevice::Cpu,
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        preset: disco::policy::Preset::Cpu,
        down_dims: Vec::new(),
        n_obs_steps: 2,
        observe: Observation {
            modality: ModalityChoice::Image,
            cameras: vec!["static".into(), "gripper".into()],
        },
        resume: false,
        schedule: ScheduleOverrides {
            steps: Some(steps),
            batch_size: Some(2),
            seed: Some(4),
            checkpoint_every: Some(2),
            ..Default::default()
        },
    }
}

fn losses(run: &Path) -> Vec<f32> {
    std::fs::read_to_string(run.join(METRICS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<MetricsLine>(l).unwrap().loss)
        .collect()
}

#[test]
fn an_image_policy_trains_end_to_end_checkpoints_its_encoders_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = play_data();
    let run = tmp.path().join("run");
    let args = train_args(data, &run, 2);
    run_train_policy(args.clone()).unwrap();
    let sidecar = Sidecar::read(&checkpoint::resolve(&run).unwrap()).unwrap();
    let Modality::Image { cameras } = &sidecar.policy.modality else {
        panic!("a state policy: {:?}", sidecar.policy.modality);
    };
    let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["static", "gripper"]);
    assert_eq!(sidecar.policy.obs_features, ["observation.state"]);
    assert_eq!(sidecar.policy.unet.global_cond_dim, 2 * (64 + 64 + 8));
    let weights =
        disco_nn::TensorMap::read(run.join("checkpoints").join(&sidecar.policy_weights)).unwrap();
    for camera in ["static", "gripper"] {
        let key = format!("obs_encoder.{camera}.backbone.conv1.weight");
        assert!(weights.get(&key).is_some(), "{key} missing");
    }

    // Resumed to 4 updates: the mean loss of updates 3–4 is finite and differs from 1–2's.
    run_train_policy(TrainPolicySpec {
        resume: true,
        schedule: ScheduleOverrides {
            steps: Some(4),
            ..Default::default()
        },
        ..args.clone()
    })
    .unwrap();
    let l = losses(&run);
    assert_eq!(l.len(), 2, "{l:?}");
    assert!(l.iter().all(|v| v.is_finite()), "{l:?}");
    assert!(l.windows(2).any(|w| w[0] != w[1]), "{l:?}");
    let resumed = Sidecar::read(&checkpoint::resolve(&run).unwrap()).unwrap();
    let after =
        disco_nn::TensorMap::read(run.join("checkpoints").join(&resumed.policy_weights)).unwrap();
    let key = "obs_encoder.static.backbone.conv1.weight";
    assert_ne!(weights.get(key), after.get(key), "the trunk did not train");

    // A dataset without the camera fails in one line naming it and the feature.
    let err = run_train_policy(TrainPolicySpec {
        out: tmp.path().join("nope"),
        observe: Observation {
            cameras: vec!["static".into(), "side".into()],
            ..args.observe.clone()
        },
        ..args
    })
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("observation.images.side") && msg.contains(&data.display().to_string()),
        "{msg}"
    );
}

/// A 1-update image policy of both cameras, trained into `root/run`.
fn trained_policy(root: &Path) -> PathBuf {
    let run = root.join("run");
    run_train_policy(train_args(play_data(), &run, 1)).unwrap();
    run
}

/// Row `b`'s history of observation frames for `sample_chunks_with_images`: `n` steps of
/// proprio, and per camera `n` frames, all of value `shade + b`.
fn inputs(batch: usize, n: usize, shade: u8) -> (Vec<f32>, Vec<Vec<u8>>) {
    let lowdim = (0..batch * n * 8).map(|i| (i % 7) as f32 * 0.01).collect();
    let frame = IMAGE * IMAGE * 3;
    let images = (0..2)
        .map(|_| {
            (0..batch * n)
                .flat_map(|r| std::iter::repeat_n(shade + (r / n) as u8, frame))
                .collect()
        })
        .collect();
    (lowdim, images)
}

fn sample(policy: &DiffusionPolicy, lowdim: &[f32], images: &[Vec<u8>]) -> Vec<f32> {
    let mut rngs: Vec<ChaCha8Rng> = (0..2).map(ChaCha8Rng::seed_from_u64).collect();
    let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
    let images: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
    policy
        .sample_chunks_with_images(lowdim, &images, &mut refs, None)
        .values()
        .to_vec()
}

#[test]
fn a_loaded_image_policy_has_the_saved_weights_and_samples_the_same_chunks() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained_policy(tmp.path());
    let sidecar_file = checkpoint::resolve(&run).unwrap();
    let sidecar = Sidecar::read(&sidecar_file).unwrap();
    let on_disk = TensorMap::read(sidecar_file.with_file_name(&sidecar.policy_weights)).unwrap();
    let policy = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    let mut loaded = policy.unet().to_tensors("model.");
    loaded.extend(keyed_tensors(
        policy.obs_encoder().unwrap(),
        OBS_ENCODER_PREFIX,
    ));
    assert_eq!(loaded, on_disk, "EMA U-Net and encoders bit for bit");

    let (lowdim, images) = inputs(2, 2, 40);
    let chunks = sample(&policy, &lowdim, &images);
    let again = DiffusionPolicy::load(&run, &cpu_device()).unwrap();
    assert_eq!(sample(&again, &lowdim, &images), chunks);
    let (_, brighter) = inputs(2, 2, 200);
    assert_ne!(
        sample(&policy, &lowdim, &brighter),
        chunks,
        "the chunks depend on the images"
    );
}

/// `inner`, recording the rows and renders of every call's camera histories.
struct Counting {
    inner: DiffusionActor,
    calls: Vec<(usize, usize)>,
}

impl Policy for Counting {
    fn io(&self) -> PolicyIo {
        Policy::io(&self.inner)
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let rows = obs.images.rgb[0].len() / (2 * IMAGE * IMAGE * 3);
        self.calls.push((rows, obs.images.renders));
        self.inner.predict_action_chunk(obs, rngs, out)
    }
}

#[test]
fn image_policy_rollouts_render_each_observation_once_and_eval_runs_them() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained_policy(tmp.path());
    let mut cfg = RolloutConfig::new(Task::DoorLeft, 2, 0);
    cfg.horizon = 16;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 2;

    let actor = DiffusionActor::of_any_modality(
        DiffusionPolicy::load(&run, &cpu_device()).unwrap(),
        &Playtable::SPEC,
    )
    .unwrap();
    let cameras: Vec<&str> = actor.io().cameras.iter().map(|c| c.kind().name()).collect();
    assert_eq!(cameras, ["static", "gripper"]);
    let mut counting = Counting {
        inner: actor,
        calls: Vec::new(),
    };
    let (outcomes, _) = run_rollouts(&mut counting, &cfg, |_| {}).unwrap();
    assert!(outcomes.iter().all(|o| o.steps == 16), "{outcomes:?}");
    // Step 0: the reset frame, rendered once for both history slots; step 8: steps 7 and 8.
    // Steps 15 and 16 feed no call and are not rendered.
    assert_eq!(counting.calls, [(2, 2), (2, 4)]);
    let err = DiffusionActor::new(
        DiffusionPolicy::load(&run, &cpu_device()).unwrap(),
        &Playtable::SPEC,
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("image policy"), "{err}");

    // `disco eval --policy RUN` takes the image policy as it takes a state one.
    let mut sweep = SweepActor::load(
        &run,
        &Steering::None,
        &[Task::DoorLeft],
        None,
        &cpu_device(),
    )
    .unwrap();
    let (cell, _) = run_cell(&mut sweep, &cfg, "image", None, None).unwrap();
    let timing = cell.policy_timing.unwrap();
    assert_eq!((timing.calls, timing.chunks), (2, 4));
    assert!(cell.outcomes.iter().all(|o| o.steps == 16));
}

#[test]
fn dynaguide_steers_an_image_policy_through_its_camera_histories() {
    use disco::goals::load_goal_examples;

    let tmp = tempfile::tempdir().unwrap();
    let run = trained_policy(tmp.path());
    let data = disco_data::Dataset::open(play_data()).unwrap();
    let dynamics = tiny::train_dynamics(&data, &tmp.path().join("dynamics"));
    let (examples, _, _) = load_goal_examples(play_data()).unwrap();
    let task: Task = examples
        .labels
        .iter()
        .find_map(|l| l.label.parse().ok())
        .expect("a goal label that is a task");
    let guide = GuideArgs {
        guide: Some(dynamics),
        examples: Some(play_data().to_path_buf()),
        target_rms: Some(0.1),
        repeats: Some(1),
        ..GuideArgs::default()
    };
    // Calibration samples from the cameras' reset frames, so it runs through the image path.
    let mut sweep = SweepActor::load(
        &run,
        &guide.steering().unwrap(),
        &[task],
        None,
        &cpu_device(),
    )
    .unwrap();
    assert_eq!(sweep.default_label(), "run+dynaguide");
    let record = sweep.retarget(task).unwrap().expect("a guided sweep");
    assert!(record.scale.is_finite() && record.scale > 0.0, "{record:?}");
    assert_eq!(record.target_rms, Some(0.1));

    let mut cfg = RolloutConfig::new(task, 2, 0);
    cfg.horizon = 16;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 2;
    let (cell, _) = run_cell(&mut sweep, &cfg, "image+dynaguide", Some(record), None).unwrap();
    let stats = cell
        .guidance_stats
        .expect("the cell records the guidance strength");
    assert!(stats.gradient_rms > 0.0, "{stats:?}");
    // 14 guided actions a call: two calls cover the 16 steps.
    let timing = cell.policy_timing.unwrap();
    assert_eq!((timing.calls, timing.chunks), (2, 4));
}
