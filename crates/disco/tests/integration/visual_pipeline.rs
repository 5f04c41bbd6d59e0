//! The visual modality through `disco collect` and `disco pipeline`: an image base policy's
//! teacher dataset stores its cameras' frames (each one the render of the replayed recorded
//! state), a replay that leaves the recording fails naming the episode and frame, students
//! train on it from the base or from scratch in the base's modality, and a tiny visual
//! pipeline runs every stage. Cameras are 40 px, the smallest side the ResNet takes.

use crate::tiny;
use disco_nn::ComputeDevice;

use std::path::{Path, PathBuf};

use disco::env::CameraView;
use disco::modality::ModalityChoice;
use disco::pipeline::{run_pipeline, PipelineConfig, PipelineSpec, CONFIG_FILE};
use disco::policy::checkpoint::{self, Sidecar};
use disco::policy::stage::{
    run_distill, run_train_policy, DistillSpec, Observation, ScheduleOverrides, TrainPolicySpec,
};
use disco::policy::Modality;
use disco::recording::PlayCamera;
use disco::rollout::{
    episode_reset, write_recorded, EpisodeOutcome, RecordedEpisode, RolloutConfig, RolloutSpec,
    StopReason,
};
use disco::teacher::{run_collect, CollectSpec, Selection, TeacherSummary};
use disco_data::{Dataset, ACTION};
use disco_sim::render::{Camera, Renderer};
use disco_sim::{PlayTable, Task, ACTION_DIM, PROPRIO_DIM, SCENE_DIM};

/// Side of both cameras' frames.
const IMAGE: usize = 40;
const CAMERAS: [&str; 2] = ["static", "gripper"];

fn schedule(steps: u64) -> ScheduleOverrides {
    ScheduleOverrides {
        steps: Some(steps),
        batch_size: Some(2),
        seed: Some(4),
        checkpoint_every: Some(steps),
        ..Default::default()
    }
}

/// An image policy (both cameras, one update) on two short play episodes.
fn image_policy(root: &Path) -> PathBuf {
    let play = tiny::write_two_episode_play(&root.join("play"), &tiny::both_cameras(IMAGE));
    let run = root.join("base");
    run_train_policy(TrainPolicySpec {
        device: ComputeDevice::Cpu,
        data: play,
        out: run.clone(),
        preset: disco::policy::Preset::Cpu,
        down_dims: Vec::new(),
        n_obs_steps: 2,
        observe: Observation {
            modality: ModalityChoice::Image,
            cameras: CAMERAS.map(String::from).to_vec(),
        },
        resume: false,
        schedule: schedule(1),
    })
    .unwrap();
    run
}

/// The camera names and frame sides a policy run observes.
fn observed(run: &Path) -> Vec<(String, usize)> {
    let sidecar = Sidecar::read(&checkpoint::resolve(run).unwrap()).unwrap();
    let Modality::Image { cameras } = sidecar.policy.modality else {
        panic!("{}: a state policy", run.display());
    };
    cameras
        .iter()
        .map(|c| (c.name.clone(), c.encoder.height))
        .collect()
}

/// Checks that `data` stores both cameras at [`IMAGE`] px and that every frame of each
/// episode equals the render of the state reached by replaying the stored actions from the
/// reset of that episode of the cell (`task`, `seed`); `episodes[i]` is dataset episode i's
/// rollout episode.
fn assert_frames_are_replayed_renders(data: &Dataset, task: Task, seed: u64, episodes: &[u64]) {
    for camera in CAMERAS {
        let feature = data
            .spec()
            .feature(&format!("observation.images.{camera}"))
            .unwrap_or_else(|| panic!("no {camera} frames"));
        assert_eq!(feature.dim, IMAGE * IMAGE * 3);
    }
    assert_eq!(data.num_episodes(), episodes.len());
    let actions = data.f32_feature(ACTION).unwrap();
    let mut renderer = Renderer::new();
    for (info, &episode) in data.episodes().iter().zip(episodes) {
        let mut env = PlayTable::new(&episode_reset(task, seed, episode));
        for frame in info.frames() {
            for camera in CAMERAS {
                let view = match camera {
                    "static" => Camera::static_calvin(IMAGE, IMAGE),
                    _ => Camera::gripper(&env, IMAGE, IMAGE),
                };
                let stored = data
                    .image(&format!("observation.images.{camera}"), frame)
                    .unwrap();
                assert!(
                    stored.rgb == renderer.render(&env, &view).rgb,
                    "episode {episode}, frame {frame}: the {camera} frame is not the replayed state's"
                );
            }
            let action: [f32; ACTION_DIM] = actions.row(frame).try_into().unwrap();
            env.step(&action).unwrap();
        }
    }
}

#[test]
fn an_image_teacher_stores_its_cameras_frames_and_students_train_on_them() {
    let tmp = tempfile::tempdir().unwrap();
    let base = image_policy(tmp.path());
    let (task, seed) = (Task::DoorLeft, 5);
    let teacher = tmp.path().join("teacher");
    let summary = run_collect(&CollectSpec {
        seed,
        rollouts: RolloutSpec::new(3, 16, 3).unwrap(),
        selection: Selection::Progress,
        top_k: Some(2),
        after_success: 16,
        ..CollectSpec::new(&base, task, &teacher)
    })
    .unwrap();
    assert_eq!(summary.kept, 2);
    let data = Dataset::open(&teacher).unwrap();
    assert_eq!(data.num_frames(), summary.kept_frames);
    let kept: Vec<u64> = summary.episodes.iter().map(|k| k.episode).collect();
    assert_frames_are_replayed_renders(&data, task, seed, &kept);

    // A student from the base observes what the base does, on these frames (the pipeline
    // test below trains one from scratch in the base's modality).
    let from_base = DistillSpec {
        init: Some(base.clone()),
        schedule: schedule(1),
        ..DistillSpec::new(vec![teacher.clone()], tmp.path().join("from-base"))
    };
    run_distill(from_base.clone()).unwrap();
    assert_eq!(observed(&tmp.path().join("from-base")), observed(&base));

    // `disco distill --modality image --cameras …` is for a student from scratch: with
    // --init it is refused rather than ignored.
    let err = run_distill(DistillSpec {
        out: tmp.path().join("refused"),
        observe: Observation {
            modality: ModalityChoice::Image,
            cameras: CAMERAS.map(String::from).to_vec(),
        },
        ..from_base
    })
    .unwrap_err();
    assert!(err.to_string().contains("student from scratch"), "{err}");
    assert!(!tmp.path().join("refused").exists());
}

#[test]
fn recorded_rollouts_replay_to_their_frames_or_fail_naming_the_episode_and_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = RolloutConfig::new(Task::DoorLeft, 1, 7);
    // Episode 3 of the cell, recorded by hand: two steps of one action from its reset.
    let mut env = PlayTable::new(&episode_reset(cfg.task, cfg.seed, 3));
    let mut rec = RecordedEpisode::new(3, PROPRIO_DIM + SCENE_DIM, ACTION_DIM);
    let action = [0.5, -0.3, 0.2, 0.0, 0.0, 0.1, 1.0];
    for _ in 0..2 {
        let s = env.snapshot();
        rec.obs.extend_from_slice(&s.proprio.0);
        rec.obs.extend_from_slice(&s.scene.0);
        rec.action.extend_from_slice(&action);
        rec.chunk.push(0);
        env.step(&action).unwrap();
    }
    let outcome = EpisodeOutcome {
        episode: 3,
        success: false,
        steps_to_success: None,
        first_event: None,
        target_first: false,
        steps: 2,
        stop: StopReason::Horizon,
    };
    let write = |name: &str, rec: &RecordedEpisode, cameras: &[PlayCamera]| {
        let views: Vec<CameraView> = cameras.iter().map(|&c| c.into()).collect();
        write_recorded(
            &tmp.path().join(name),
            &cfg,
            &views,
            std::slice::from_ref(rec),
            std::slice::from_ref(&outcome),
            false,
        )
    };
    // Without cameras (a state policy's rollouts): the state, action and chunk columns only.
    write("state", &rec, &[]).unwrap();
    let state = Dataset::open(tmp.path().join("state")).unwrap();
    let names: Vec<&str> = state
        .spec()
        .features
        .iter()
        .map(|f| f.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "observation.state",
            "observation.environment_state",
            "action",
            "rollout.chunk"
        ]
    );
    write("images", &rec, &tiny::both_cameras(IMAGE)).unwrap();
    let images = Dataset::open(tmp.path().join("images")).unwrap();
    assert_frames_are_replayed_renders(&images, cfg.task, cfg.seed, &[3]);

    let mut moved = rec.clone();
    moved.obs[PROPRIO_DIM + SCENE_DIM + PROPRIO_DIM] += 1e-3;
    let err = write("moved", &moved, &tiny::both_cameras(IMAGE)).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("recorded episode 3 of door_left") && msg.contains("frame 1"),
        "{msg}"
    );
}

/// A visual pipeline at the smallest scale: 40 px cameras, two play episodes, one update
/// per training stage, a state dynamics model (no DINOv2 weights needed), students from
/// scratch (the pipeline's own modality wiring; the test above trains one from the base).
const TINY_VISUAL: &str = r#"
tasks = ["door_left"]
seeds = [0]

[play]
# Seed 10: two short episodes (1,162 frames), the held-out one with a door_left segment.
episodes = 2
seed = 10
heldout = 0.5
goal_examples = 1
cameras = ["static:40", "gripper:40"]

[base]
modality = "image"
cameras = ["static", "gripper"]
steps = 1
batch_size = 2
n_obs_steps = 2
checkpoint_every = 1

[dynamics]
steps = 1
batch_size = 4
checkpoint_every = 1

[teacher]
episodes = 2
select = "progress"
top_k = 1
after_success = 16
scale = 1.0
repeats = 1

[student]
steps = 1
batch_size = 2
from_base = false
checkpoint_every = 1

[eval]
episodes = 2
horizon = 16
parallel_envs = 2
early_stop = ["none"]
"#;

#[test]
fn a_tiny_visual_pipeline_runs_every_stage_in_the_image_modality() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("visual.toml");
    std::fs::write(&config, TINY_VISUAL).unwrap();
    let out = tmp.path().join("run");
    let args = PipelineSpec::new(PipelineConfig::load(&config).unwrap(), out.clone());
    let report = run_pipeline(&args).unwrap().expect("a report");
    assert!(report.markdown.exists());
    let stored = std::fs::read_to_string(out.join(CONFIG_FILE)).unwrap();
    assert!(stored.contains("modality = \"image\""), "{stored}");

    let teacher_dir = out.join("teacher/door_left/seed0");
    let teacher = TeacherSummary::read(&teacher_dir).unwrap().unwrap();
    assert!(teacher.rollouts.guidance.is_some(), "a guided teacher");
    let kept: Vec<u64> = teacher.episodes.iter().map(|k| k.episode).collect();
    let data = Dataset::open(&teacher_dir).unwrap();
    assert_frames_are_replayed_renders(&data, Task::DoorLeft, 0, &kept);

    let base = observed(&out.join("base"));
    assert_eq!(
        base,
        CAMERAS.map(|c| (c.to_string(), IMAGE)),
        "the base observes both cameras"
    );
    assert_eq!(observed(&out.join("student/door_left/seed0")), base);
    let labels: Vec<&str> = report.rows.iter().map(|r| r.label.as_str()).collect();
    for label in ["base", "base+dynaguide", "student"] {
        assert!(labels.contains(&label), "{label}: {labels:?}");
    }
    // A rerun finds every stage done; each run records its stages' wall times.
    run_pipeline(&args).unwrap();
    let times = std::fs::read_to_string(out.join(disco::pipeline::STAGE_TIMES_FILE)).unwrap();
    let stages: Vec<String> = times
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            assert!(v["seconds"].as_f64().unwrap() >= 0.0, "{l}");
            v["stage"].as_str().unwrap().to_string()
        })
        .collect();
    for stage in [
        "play data",
        "base policy",
        "dynamics model",
        "evaluation",
        "report",
    ] {
        let runs = stages.iter().filter(|s| *s == stage).count();
        assert_eq!(runs, 2, "{stage} once per run: {stages:?}");
    }
}

#[test]
fn a_visual_pipeline_without_its_dinov2_weights_stops_before_any_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = tmp.path().join("weights/dinov2_vits14.safetensors");
    let text = TINY_VISUAL.replace(
        "[dynamics]\n",
        &format!("[dynamics]\nmodality = \"image\"\ndinov2 = {weights:?}\n"),
    );
    let config = tmp.path().join("visual.toml");
    std::fs::write(&config, text).unwrap();
    let out = tmp.path().join("run");
    let err = run_pipeline(&PipelineSpec::new(
        PipelineConfig::load(&config).unwrap(),
        out.clone(),
    ))
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains(&format!(
            "DINOv2 weights not found at {}",
            weights.display()
        )) && msg.contains("put it there"),
        "{msg}"
    );
    assert!(!out.exists(), "nothing is written");
}
