//! The image-conditioned diffusion policy on tiny inputs: a play dataset with 40 px static and
//! gripper cameras (the smallest side whose ResNet map is 2 × 2, so gradients reach the trunk),
//! a few updates, checkpoints that reload and resume, and rollouts that render each observation
//! once.

use std::path::{Path, PathBuf};

use disco::play_data::{write_play_dataset_with_cameras, CameraKind, PlayArgs, PlayCamera};
use disco::policy::checkpoint::{self, Sidecar};
use disco::policy::cli::{run_train_policy, ModalityChoice, ScheduleArgs, TrainPolicyArgs};
use disco::policy::{MetricsLine, Modality, METRICS_FILE};
use disco_sim::play::PlayConfig;

/// Side of both cameras' frames.
const IMAGE: usize = 40;

/// Two short play episodes with both cameras at 40 px; episode 1 held out.
fn play_data(root: &Path) -> PathBuf {
    let out = root.join("play");
    let args = PlayArgs {
        out: out.clone(),
        episodes: 2,
        seed: 3,
        heldout: 0.5,
        goal_examples: 1,
        overwrite: false,
        config: PlayConfig {
            skills_per_episode: 2,
            ..PlayConfig::default()
        },
    };
    let cameras =
        [CameraKind::Static, CameraKind::Gripper].map(|kind| PlayCamera { kind, size: IMAGE });
    write_play_dataset_with_cameras(&args, &cameras).unwrap();
    out
}

fn train_args(data: &Path, out: &Path, steps: u64) -> TrainPolicyArgs {
    TrainPolicyArgs {
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        preset: disco::policy::Preset::Cpu,
        n_obs_steps: 2,
        modality: ModalityChoice::Image,
        cameras: vec!["static".into(), "gripper".into()],
        resume: false,
        schedule: ScheduleArgs {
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
    let data = play_data(tmp.path());
    let run = tmp.path().join("run");
    let args = train_args(&data, &run, 2);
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
    run_train_policy(TrainPolicyArgs {
        resume: true,
        schedule: ScheduleArgs {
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
    let err = run_train_policy(TrainPolicyArgs {
        out: tmp.path().join("nope"),
        cameras: vec!["static".into(), "side".into()],
        ..args
    })
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("observation.images.side") && msg.contains(&data.display().to_string()),
        "{msg}"
    );
}
