//! The method on an environment that is not the playtable: a 2-D point mass that must reach
//! one of two goals. Play data (scripted reaches to either goal) → a base policy that goes to
//! either → a dynamics model → DynaGuide steering the base to goal 0 as a full-episode teacher
//! → a student trained (from scratch, on the teacher's strict successes) that reaches goal 0
//! unguided far more often than the base. Measured here: base 0.25, teacher 0.575 (23 of 40
//! kept), student 0.70 strict success over 40 seeded episodes. Every stage runs through the library API, so the engine,
//! evaluation, guidance and recording are proven not to be playtable-bound.

use std::path::Path;

use anyhow::{ensure, Result};
use disco::dynamics::{DynamicsTrainConfig, DynamicsTrainer, Split, TrainedDynamics};
use disco::env::{CameraView, EnvSpec, EnvTask, Environment, ObsFeature};
use disco::guidance::{
    DynaGuide, DynaGuideConfig, GoalTargets, GuidedActor, GUIDED_EXECUTED_STEPS,
};
use disco::policy::{DiffusionPolicy, PolicyConfig, TrainConfig, Trainer};
use disco::rollout::{
    run_rollouts, write_recorded, CellSummary, DiffusionActor, Policy, RolloutConfig,
};
use disco_data::{
    Dataset, DatasetSpec, DatasetWriter, EpisodeBuffer, EpisodeSplit, FeatureSpec, GoalExamples,
    WriteOptions, ACTION, OBS_ENV_STATE, OBS_STATE,
};
use disco_nn::{
    cpu_device, ConditionalUnet1DConfig, DynamicsModelConfig, SceneEntity, TokenLayout,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// The goals, one per task, left and right of the start.
const GOALS: [[f32; 2]; 2] = [[0.6, 0.0], [-0.6, 0.0]];
const NAMES: [&str; 2] = ["goal_0", "goal_1"];
/// A goal is reached within this distance.
const REACHED: f32 = 0.1;
/// Distance moved per step at full speed.
const SPEED: f32 = 0.05;

/// Reach goal `.0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Reach(usize);

impl EnvTask for Reach {
    type Env = PointMass;

    fn name(&self) -> &'static str {
        NAMES[self.0]
    }

    fn event(&self) -> &'static str {
        NAMES[self.0]
    }
}

/// A point in the plane moved by velocity commands clipped to [-1, 1] per axis.
struct PointMass {
    pos: [f32; 2],
    task: Reach,
}

impl PointMass {
    fn nearest_reached(&self) -> Option<usize> {
        GOALS.iter().position(|g| distance(&self.pos, g) < REACHED)
    }
}

fn distance(a: &[f32; 2], b: &[f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

impl Environment for PointMass {
    type Task = Reach;
    type Renderer = ();

    const SPEC: EnvSpec = EnvSpec {
        name: "the point mass",
        features: &[
            ObsFeature {
                name: OBS_STATE,
                dim: 2,
            },
            ObsFeature {
                name: OBS_ENV_STATE,
                dim: 2,
            },
        ],
        action_dim: 2,
        cameras: &[],
    };

    fn reset(task: Reach, rng: &mut ChaCha8Rng) -> Self {
        let pos = [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1)];
        PointMass { pos, task }
    }

    fn step(&mut self, action: &[f32]) -> Result<()> {
        ensure!(
            action.len() == 2 && action.iter().all(|a| a.is_finite()),
            "bad action {action:?}"
        );
        for (p, a) in self.pos.iter_mut().zip(action) {
            *p += SPEED * a.clamp(-1.0, 1.0);
        }
        Ok(())
    }

    fn observe(&self, frame: &mut [f32]) {
        frame[..2].copy_from_slice(&self.pos);
        frame[2..].copy_from_slice(&self.pos);
    }

    fn success(&self) -> bool {
        distance(&self.pos, &GOALS[self.task.0]) < REACHED
    }

    fn interacted(&self) -> bool {
        self.nearest_reached().is_some()
    }

    fn event(&self) -> Option<&'static str> {
        self.nearest_reached().map(|g| NAMES[g])
    }

    fn dataset_spec() -> DatasetSpec {
        DatasetSpec::new(10)
            .with_robot_type("point_mass")
            .with_feature(FeatureSpec::float32(OBS_STATE, 2))
            .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 2))
            .with_feature(FeatureSpec::float32(ACTION, 2))
            .with_segment_labels(NAMES.iter().map(|n| n.to_string()).chain(["other".into()]))
    }

    fn render(&self, _: CameraView, _: &mut (), _: &mut [u8]) {
        unreachable!("the point mass has no cameras")
    }
}

/// Play: `episodes` scripted reaches, episode `e` to goal `e % 2` with noisy proportional
/// commands, then hovering there; each episode is one segment labelled with its goal. The
/// last `heldout` episodes are held out and give one goal example per goal.
fn write_play(dir: &Path, episodes: usize, heldout: usize) -> Dataset {
    let spec = PointMass::dataset_spec();
    let mut writer =
        DatasetWriter::create_with(dir, spec.clone(), WriteOptions { overwrite: false }).unwrap();
    let mut rng = disco_sim::rng_for(7, 0);
    for e in 0..episodes {
        let goal = GOALS[e % 2];
        let mut env = PointMass::reset(Reach(e % 2), &mut rng);
        let mut buf = EpisodeBuffer::with_capacity(&spec, "play", 30);
        buf.begin_segment(NAMES[e % 2]).unwrap();
        for _ in 0..30 {
            let action: Vec<f32> = (0..2)
                .map(|i| {
                    let noise: f32 = rng.sample(StandardNormal);
                    ((goal[i] - env.pos[i]) / SPEED + 0.3 * noise).clamp(-1.0, 1.0)
                })
                .collect();
            buf.push_frame(&[&env.pos, &env.pos, &action]).unwrap();
            env.step(&action).unwrap();
        }
        writer.add_episode(&buf).unwrap();
    }
    writer.finish().unwrap();
    let split = EpisodeSplit {
        train: (0..episodes - heldout).collect(),
        heldout: (episodes - heldout..episodes).collect(),
    };
    split.write(dir).unwrap();
    let data = Dataset::open(dir).unwrap();
    GoalExamples::select(&data, &split.heldout, &NAMES, 1, 0)
        .unwrap()
        .save_in(dir)
        .unwrap();
    data
}

/// The base and the student: a small U-Net over two frames of the 4-D observation.
fn policy_config() -> PolicyConfig {
    let unet = ConditionalUnet1DConfig::new(2, 2 * 4)
        .with_down_dims(vec![32, 64])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3);
    PolicyConfig::new(unet)
}

fn train_policy(data: &Dataset, episodes: Vec<usize>, run: &Path) -> DiffusionPolicy {
    let train = TrainConfig::new()
        .with_steps(500)
        .with_batch_size(32)
        .with_lr(1e-3)
        .with_warmup_steps(20)
        .with_checkpoint_every(500);
    Trainer::new(data, episodes, policy_config(), train, run, &cpu_device())
        .unwrap()
        .run()
        .unwrap();
    DiffusionPolicy::load(run, &cpu_device()).unwrap()
}

/// `episodes` of reaching goal 0 (no early stop, 60 steps), recorded.
fn reach_goal_0(policy: &mut dyn Policy, episodes: u64) -> (RolloutConfig<Reach>, CellSummary) {
    let mut cfg = RolloutConfig::new(Reach(0), episodes, 11);
    cfg.horizon = 60;
    cfg.early_stop = disco_sim::EarlyStop::None;
    cfg.parallel_envs = 20;
    let (outcomes, _) = run_rollouts(policy, &cfg, |_| {}).unwrap();
    (cfg, CellSummary::from_outcomes(&outcomes))
}

#[test]
fn the_whole_method_runs_on_a_point_mass_and_the_student_beats_its_base() {
    let tmp = tempfile::tempdir().unwrap();
    let data = write_play(&tmp.path().join("play"), 40, 8);
    let base = train_policy(&data, (0..32).collect(), &tmp.path().join("base"));

    // The base goes to either goal.
    let mut actor = DiffusionActor::new(base, &PointMass::SPEC).unwrap();
    actor.executed_steps = GUIDED_EXECUTED_STEPS;
    let (_, base_cell) = reach_goal_0(&mut actor, 40);

    // The dynamics model predicts where a chunk leads: the end of its segment.
    let tokens = TokenLayout {
        entities: vec![SceneEntity::new("mass", 2)],
        proprio_dim: 2,
        action_dim: 2,
        ..TokenLayout::playtable()
    };
    let model = DynamicsModelConfig::cpu()
        .with_width(32)
        .with_layers(2)
        .with_heads(2)
        .with_feed_forward(64)
        .with_tokens(tokens);
    let split = Split {
        train: (0..32).collect(),
        heldout: (32..40).collect(),
    };
    let train = DynamicsTrainConfig::new()
        .with_steps(300)
        .with_batch_size(64)
        .with_checkpoint_every(300);
    let dyn_run = tmp.path().join("dynamics");
    DynamicsTrainer::new(&data, split, model, train, &dyn_run, &cpu_device())
        .unwrap()
        .run()
        .unwrap();
    let dynamics = TrainedDynamics::load(&dyn_run, &cpu_device()).unwrap();

    // DynaGuide toward goal 0's example, as a full-episode teacher.
    let examples = GoalExamples::load_from(data.root()).unwrap();
    let targets =
        GoalTargets::from_examples(&dynamics, &data, &examples, NAMES[0], &[], 1).unwrap();
    let base = actor.policy;
    let guide = DynaGuide::new(
        dynamics,
        &base.normalizers().action,
        targets,
        DynaGuideConfig::default(),
    )
    .unwrap();
    let mut teacher = GuidedActor::new(base, guide, &PointMass::SPEC).unwrap();
    let mut cfg = RolloutConfig::new(Reach(0), 40, 3);
    cfg.horizon = 60;
    cfg.early_stop = disco_sim::EarlyStop::None;
    cfg.parallel_envs = 20;
    cfg.record = true;
    let (outcomes, recorded) = run_rollouts(&mut teacher, &cfg, |_| {}).unwrap();
    let teacher_cell = CellSummary::from_outcomes(&outcomes);
    let kept: Vec<_> = recorded
        .into_iter()
        .filter(|r| outcomes[r.episode as usize].success)
        .collect();

    // The student learns the teacher's successes and runs with no guidance.
    let teacher_dir = tmp.path().join("teacher");
    write_recorded(&teacher_dir, &cfg, &[], &kept, &outcomes, false).unwrap();
    let teacher_data = Dataset::open(&teacher_dir).unwrap();
    assert_eq!(
        teacher_data.spec().robot_type.as_deref(),
        Some("point_mass")
    );
    let student = train_policy(
        &teacher_data,
        (0..kept.len()).collect(),
        &tmp.path().join("student"),
    );
    let mut student = DiffusionActor::new(student, &PointMass::SPEC).unwrap();
    student.executed_steps = GUIDED_EXECUTED_STEPS;
    let (_, student_cell) = reach_goal_0(&mut student, 40);

    let report = format!(
        "strict success on goal_0: base {:.3} (first events {:?}), teacher {:.3} ({} kept), student {:.3}",
        base_cell.strict_success,
        base_cell.first_events,
        teacher_cell.strict_success,
        kept.len(),
        student_cell.strict_success
    );
    eprintln!("{report}");
    assert!(
        teacher_cell.strict_success > base_cell.strict_success + 0.2,
        "{report}"
    );
    assert!(
        student_cell.strict_success > base_cell.strict_success + 0.2,
        "{report}"
    );
}
