//! DynaGuide on tiny trained models: the score's preferences, the gradient against finite
//! differences, batching, the scale-0 equivalence with the unguided sampler, and guided
//! `disco eval` cells.

use crate::gradcheck;

use crate::tiny;

use std::path::{Path, PathBuf};

use disco::cli::GuideArgs;
use disco::dynamics::TrainedDynamics;
use disco::env::{Environment, Playtable};
use disco::eval::{run_eval, EvalCell, EvalSpec, Shown};
use disco::goals::load_goal_examples;
use disco::guidance::{
    DynaGuide, DynaGuideConfig, GoalTargets, GuidedActor, GUIDED_EXECUTED_STEPS,
};
use disco::play_data::{write_play_dataset, PlayArgs};
use disco::policy::{DiffusionPolicy, Guidance, PolicyConfig, TrainConfig, Trainer};
use disco::rollout::RolloutSpec;
use disco_data::Dataset;
use disco_nn::burn::module::Module;
use disco_nn::burn::tensor::{Device, Tensor, TensorData};
use disco_nn::{cpu_device, ComputeDevice, ConditionalUnet1DConfig};
use disco_sim::play::PlayConfig;
use disco_sim::{EarlyStop, Task, PROPRIO_DIM, SCENE_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// A two-episode play dataset (episode 1 held out, its segments the goal examples), a
/// two-update policy and a three-update dynamics model, both trained on episode 0 (so the
/// action map between them is the identity).
struct Fixture {
    tmp: tempfile::TempDir,
    data_dir: PathBuf,
    data: Dataset,
    policy_run: PathBuf,
    dynamics_run: PathBuf,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("play");
    let config = PlayConfig {
        skills_per_episode: 4,
        ..PlayConfig::default()
    };
    let args = PlayArgs {
        out: data_dir.clone(),
        episodes: 2,
        seed: 1,
        heldout: 0.5,
        goal_examples: 1,
        overwrite: false,
        config,
    };
    write_play_dataset(&args).unwrap();
    let data = Dataset::open(&data_dir).unwrap();

    let unet = ConditionalUnet1DConfig::new(7, 64)
        .with_down_dims(vec![16, 32])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3)
        .with_cond_predict_scale(true);
    let policy_run = tmp.path().join("policy");
    let train = TrainConfig::new()
        .with_steps(2)
        .with_batch_size(4)
        .with_seed(1);
    Trainer::new(
        &data,
        vec![0],
        PolicyConfig::new(unet),
        train,
        &policy_run,
        &cpu_device(),
    )
    .unwrap()
    .run()
    .unwrap();

    let dynamics_run = tiny::train_dynamics(&data, &tmp.path().join("dynamics"));
    Fixture {
        tmp,
        data_dir,
        data,
        policy_run,
        dynamics_run,
    }
}

/// Frame rows of a feature, concatenated.
fn rows(data: &Dataset, feature: &str, frames: &[usize]) -> Vec<f32> {
    let view = data.f32_feature(feature).unwrap();
    frames.iter().flat_map(|&f| view.row(f).to_vec()).collect()
}

/// Policy observation histories (frames `f − 1`, `f`) for each frame `f`.
fn histories(data: &Dataset, frames: &[usize]) -> Vec<f32> {
    let mut obs = Vec::new();
    for &f in frames {
        for g in [f - 1, f] {
            obs.extend(rows(data, "observation.state", &[g]));
            obs.extend(rows(data, "observation.environment_state", &[g]));
        }
    }
    obs
}

/// A task the fixture's play data has goal examples of.
fn example_task(f: &Fixture) -> Task {
    let (examples, _, _) = load_goal_examples(&f.data_dir).unwrap();
    examples
        .labels
        .iter()
        .find_map(|l| l.label.parse().ok())
        .expect("a goal label that is a task")
}

/// Two full 16-step episodes per cell on two environments: the evaluation the tests run.
fn small_eval(policy: PathBuf, task: Vec<Task>, seed: u64, out: PathBuf) -> EvalSpec {
    EvalSpec {
        early_stops: vec![EarlyStop::None],
        seeds: vec![seed],
        rollouts: RolloutSpec::new(2, 16, 2).unwrap(),
        ..EvalSpec::new(policy, task, out)
    }
}

/// DynaGuide through `dynamics` towards `examples`, the other settings as `with` gives them.
fn dynaguide(dynamics: &Path, examples: &Path, with: GuideArgs) -> disco::guidance::Steering {
    GuideArgs {
        guide: Some(dynamics.to_path_buf()),
        examples: Some(examples.to_path_buf()),
        ..with
    }
    .steering()
    .unwrap()
}

fn random_chunks(batch: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..batch * 16 * 7)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

fn chunk_tensor(values: &[f32], batch: usize) -> Tensor<3> {
    Tensor::from_data(
        TensorData::new(values.to_vec(), [batch, 16, 7]),
        &Device::flex(),
    )
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_into_vec_as().unwrap()
}

/// Targets that are the model's predictions at a few frames with random chunks: positives at
/// frames 10, 20, 30, negatives at 40, 50.
fn prediction_targets(dynamics: &TrainedDynamics, data: &Dataset) -> GoalTargets {
    let predict = |frames: &[usize], seed: u64| {
        let mut a = random_chunks(frames.len(), seed);
        // Dataset units: scale the unit noise into the action range the normalizer saw.
        dynamics.normalizers().action.unnormalize_in_place(&mut a);
        dynamics
            .predict(
                &rows(data, "observation.state", frames),
                &rows(data, "observation.environment_state", frames),
                &a,
            )
            .unwrap()
    };
    GoalTargets::new(24, predict(&[10, 20, 30], 1), predict(&[40, 50], 2)).unwrap()
}

fn guide_for(f: &Fixture, config: DynaGuideConfig) -> (DiffusionPolicy, DynaGuide) {
    let policy = DiffusionPolicy::load(&f.policy_run, &cpu_device()).unwrap();
    let dynamics = TrainedDynamics::load(&f.dynamics_run, &cpu_device()).unwrap();
    let targets = prediction_targets(&dynamics, &f.data);
    let guide = DynaGuide::new(dynamics, &policy.normalizers().action, targets, config).unwrap();
    assert!(
        guide.action_map().is_identity(),
        "same data, same split: the identity"
    );
    (policy, guide)
}

#[test]
fn the_score_prefers_the_target_the_prediction_equals() {
    let z1: Vec<f32> = (0..24).map(|i| 0.1 * i as f32).collect();
    let z2: Vec<f32> = (0..24).map(|i| 1.0 - 0.05 * i as f32).collect();
    let both: Vec<f32> = [z1.clone(), z2.clone()].concat();
    for alpha in [1.0, 30.0] {
        let only_z1 = GoalTargets::new(24, z1.clone(), Vec::new()).unwrap();
        let g = only_z1.score(&both, alpha);
        assert_eq!(g.len(), 2);
        assert!(g[0] > g[1], "α {alpha}: {g:?}");
        // ẑ = z_1 is at distance 0: G = log 1 = 0 exactly, and finite (the clamp).
        assert!(g[0].abs() < 1e-5, "{g:?}");
        // The un-squared Euclidean distance, divided by α.
        let d: f32 = z1
            .iter()
            .zip(&z2)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt();
        assert!(
            (g[1] + d / alpha).abs() < 1e-4 * (1.0 + d / alpha),
            "{} vs {}",
            g[1],
            -d / alpha
        );

        // With z_2 as a negative, G changes sign between the two.
        let contrast = GoalTargets::new(24, z1.clone(), z2.clone()).unwrap();
        let g = contrast.score(&both, alpha);
        assert!(g[0] > 0.0 && g[1] < 0.0, "{g:?}");
        assert!((g[0] + g[1]).abs() < 1e-4, "antisymmetric: {g:?}");
    }
    // Two positives: LSE of both, so ẑ at either target scores above a point far from both.
    let two = GoalTargets::new(24, both.clone(), Vec::new()).unwrap();
    let far: Vec<f32> = vec![5.0; 24];
    let g = two.score(&[z1.clone(), z2, far].concat(), 2.0);
    assert!(g[0] > g[2] && g[1] > g[2], "{g:?}");
    assert!(GoalTargets::new(24, Vec::new(), Vec::new()).is_err());
    assert!(GoalTargets::new(24, vec![0.0; 23], Vec::new()).is_err());
}

#[test]
fn presets_follow_the_reference_table() {
    let d = DynaGuideConfig::default();
    assert_eq!((d.scale, d.alpha, d.repeats), (1.5, 30.0, 4));
    for (task, scale, alpha) in [
        (Task::SwitchOn, 1.5, 30.0),
        (Task::SwitchOff, 1.5, 30.0),
        (Task::DrawerOpen, 1.0, 40.0),
        (Task::DrawerClose, 1.0, 40.0),
        (Task::ButtonOn, 1.0, 30.0),
        (Task::ButtonOff, 1.0, 30.0),
        (Task::DoorLeft, 1.5, 30.0),
        (Task::DoorRight, 2.0, 15.0),
        ("red_lift".parse().unwrap(), 2.0, 30.0),
    ] {
        let p = DynaGuideConfig::preset(task);
        assert_eq!((p.scale, p.alpha, p.repeats), (scale, alpha, 4), "{task:?}");
    }
    assert!(DynaGuideConfig { repeats: 0, ..d }.validate().is_err());
    assert!(DynaGuideConfig { alpha: 0.0, ..d }.validate().is_err());
}

/// ∇_a G against central differences of G itself, along the gradient and along random
/// directions, the error measured relative to |∇G|.
///
/// f32 tolerance: the model computes in f32, so G carries rounding noise of roughly 1e-7 of
/// its magnitude, and the difference quotient divides that noise by 2h. Measured on this model
/// (α = 2, |∇G| ≈ 1.3e-2): the error is 3e-5 … 4e-4 for every h from 1e-2 to 1e-1, erratic
/// rather than shrinking as h², i.e. rounding-dominated; at h = 3e-3 it reaches 2e-3. So
/// h = 2e-2 and the 1e-3 bound, which an actual gradient bug (a wrong sign, scale or missing
/// term) exceeds by orders of magnitude.
#[test]
fn gradient_matches_central_finite_differences() {
    let f = fixture();
    let config = DynaGuideConfig {
        scale: 1.0,
        alpha: 2.0,
        repeats: 1,
    };
    let (_, mut guide) = guide_for(&f, config);
    let frames = [15, 35];
    guide
        .set_states(
            &rows(&f.data, "observation.state", &frames),
            &rows(&f.data, "observation.environment_state", &frames),
        )
        .unwrap();
    let x = random_chunks(2, 7);
    let (g0, grad) = guide.score_and_gradient(&chunk_tensor(&x, 2));
    let grad = values(grad);
    assert!(grad.iter().all(|v| v.is_finite()) && grad.iter().any(|v| *v != 0.0));
    let total = |v: &[f32]| -> f64 {
        guide
            .score_and_gradient(&chunk_tensor(v, 2))
            .0
            .iter()
            .map(|&g| g as f64)
            .sum()
    };
    assert!((total(&x) - g0.iter().map(|&g| g as f64).sum::<f64>()).abs() < 1e-6);

    let random = (0..3).map(|seed| random_chunks(2, 100 + seed)).collect();
    gradcheck::assert_matches_central_differences(&x, &grad, total, random);

    // The guidance hook is the scaled gradient.
    guide
        .retarget(
            guide.targets().clone(),
            DynaGuideConfig {
                scale: 1.5,
                ..config
            },
        )
        .unwrap();
    let scaled = values(guide.gradient(&chunk_tensor(&x, 2), 50));
    for (s, g) in scaled.iter().zip(&grad) {
        assert!((s - 1.5 * g).abs() <= 1e-6 * (1.0 + g.abs()));
    }
}

/// The dynamics model computes where the run does: its weights on the compute device (Flex
/// here, where nothing selects another) without autodiff, and the gradient comes back on the
/// sample's device, off the tape.
#[test]
fn the_dynamics_model_and_its_gradient_are_on_the_compute_device() {
    let f = fixture();
    let (policy, mut guide) = guide_for(&f, DynaGuideConfig::default());
    let device = cpu_device();
    let dynamics = guide.dynamics();
    assert_eq!(dynamics.device(), &device);
    assert!(!dynamics.device().is_autodiff());
    assert_eq!(dynamics.model().devices(), vec![device.clone()]);
    assert_eq!(
        policy.device(),
        &device,
        "the policy's chunks meet the model there"
    );
    let frames = [12, 25];
    guide
        .set_states(
            &rows(&f.data, "observation.state", &frames),
            &rows(&f.data, "observation.environment_state", &frames),
        )
        .unwrap();
    let grad = guide.gradient(&chunk_tensor(&random_chunks(2, 5), 2), 90);
    assert_eq!(grad.device(), device);
    assert!(!grad.is_autodiff());
}

#[test]
fn gradient_rows_do_not_depend_on_the_rest_of_the_batch() {
    let f = fixture();
    let (_, mut guide) = guide_for(&f, DynaGuideConfig::default());
    let frames = [12, 25, 41];
    let (p, s) = (
        rows(&f.data, "observation.state", &frames),
        rows(&f.data, "observation.environment_state", &frames),
    );
    let x = random_chunks(3, 11);
    guide.set_states(&p, &s).unwrap();
    assert_eq!(guide.batch(), Some(3));
    let batched = values(guide.gradient(&chunk_tensor(&x, 3), 90));
    assert_eq!(batched.len(), 3 * 16 * 7);
    // The strength statistics are the RMS of exactly the terms handed out, then reset.
    let rms =
        (batched.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / batched.len() as f64).sqrt();
    let stats = guide.take_stats();
    assert_eq!(stats.calls, 1);
    assert!(
        (stats.gradient_rms - rms).abs() <= 1e-6 * rms,
        "{} vs {rms}",
        stats.gradient_rms
    );
    assert_eq!(guide.take_stats().calls, 0);
    let n = 16 * 7;
    for b in 0..3 {
        guide
            .set_states(
                &p[b * PROPRIO_DIM..(b + 1) * PROPRIO_DIM],
                &s[b * SCENE_DIM..(b + 1) * SCENE_DIM],
            )
            .unwrap();
        let alone = values(guide.gradient(&chunk_tensor(&x[b * n..(b + 1) * n], 1), 90));
        for (a, c) in alone.iter().zip(&batched[b * n..(b + 1) * n]) {
            assert!(
                (a - c).abs() <= 1e-5 * (1.0 + a.abs()),
                "row {b}: {a} alone, {c} in the batch"
            );
        }
    }
    // Changing another row's chunk leaves row 0's gradient alone.
    guide.set_states(&p, &s).unwrap();
    let mut y = x.clone();
    y[n..].iter_mut().for_each(|v| *v = -*v);
    let other = values(guide.gradient(&chunk_tensor(&y, 3), 90));
    for (a, c) in other[..n].iter().zip(&batched[..n]) {
        assert!((a - c).abs() <= 1e-5 * (1.0 + a.abs()));
    }
    assert_ne!(other[n..], batched[n..]);
}

#[test]
fn zero_scale_reproduces_the_unguided_sampler_bit_for_bit() {
    let f = fixture();
    let (policy, mut guide) = guide_for(
        &f,
        DynaGuideConfig {
            scale: 0.0,
            alpha: 30.0,
            repeats: 1,
        },
    );
    let frames = [9, 33];
    let obs = histories(&f.data, &frames);
    let sample = |guide: Option<&mut DynaGuide>| {
        let mut r0 = ChaCha8Rng::seed_from_u64(5);
        let mut r1 = ChaCha8Rng::seed_from_u64(6);
        let mut rngs = [&mut r0, &mut r1];
        match guide {
            None => policy.sample_chunks(&obs, &mut rngs),
            Some(g) => policy.sample_chunks_guided(&obs, &mut rngs, g),
        }
    };
    guide
        .set_states(
            &rows(&f.data, "observation.state", &frames),
            &rows(&f.data, "observation.environment_state", &frames),
        )
        .unwrap();
    let plain = sample(None);
    let guided = sample(Some(&mut guide));
    assert!(plain
        .values()
        .iter()
        .zip(guided.values())
        .all(|(a, b)| a.to_bits() == b.to_bits()));

    // A positive scale steers: the chunks differ.
    let targets = guide.targets().clone();
    guide
        .retarget(
            targets,
            DynaGuideConfig {
                scale: 50.0,
                alpha: 1.0,
                repeats: 1,
            },
        )
        .unwrap();
    assert_ne!(sample(Some(&mut guide)).values(), plain.values());
}

#[test]
fn guided_eval_records_its_settings_and_keeps_guided_and_unguided_cells_apart() {
    let f = fixture();
    // The set loads from the dataset directory or from the file itself.
    let (examples, _, file) = load_goal_examples(&f.data_dir).unwrap();
    let (again, _, file_again) = load_goal_examples(&file).unwrap();
    assert_eq!((&again, &file_again), (&examples, &file));
    assert!(load_goal_examples(Path::new("/nonexistent/goal_examples.json")).is_err());
    let task: Task = examples
        .labels
        .iter()
        .find_map(|l| l.label.parse().ok())
        .expect("a goal label that is a task");

    // The targets are the model's predictions at the examples' last frames, last action × 16.
    let dynamics = TrainedDynamics::load(&f.dynamics_run, &cpu_device()).unwrap();
    let targets =
        GoalTargets::from_examples(&dynamics, &f.data, &examples, task.name(), &[], 20).unwrap();
    let last = examples.get(task.name()).unwrap()[0].final_frame();
    let expected = dynamics
        .predict(
            &rows(&f.data, "observation.state", &[last]),
            &rows(&f.data, "observation.environment_state", &[last]),
            &rows(&f.data, "action", &[last; 16]),
        )
        .unwrap();
    assert_eq!((targets.num_positives(), targets.num_negatives()), (1, 0));
    assert_eq!(targets.positives(), expected.as_slice());
    assert!(
        GoalTargets::from_examples(&dynamics, &f.data, &examples, "no_such", &[], 20)
            .unwrap_err()
            .to_string()
            .contains("no goal examples for 'no_such'")
    );

    // The guided actor executes 14 actions per chunk by default.
    let policy = DiffusionPolicy::load(&f.policy_run, &cpu_device()).unwrap();
    let guide = DynaGuide::new(
        dynamics,
        &policy.normalizers().action,
        targets,
        DynaGuideConfig::default(),
    )
    .unwrap();
    assert_eq!(
        GuidedActor::new(policy, guide, &Playtable::SPEC)
            .unwrap()
            .base
            .executed_steps,
        GUIDED_EXECUTED_STEPS
    );

    let out = f.tmp.path().join("eval");
    let eval = small_eval(f.policy_run.clone(), vec![task], 3, out.clone());
    let two_repeats = GuideArgs {
        repeats: Some(2),
        ..GuideArgs::default()
    };
    let examples = f.data_dir.join("goal_examples.json");
    let guided = EvalSpec {
        steering: dynaguide(&f.dynamics_run, &examples, two_repeats.clone()),
        ..eval.clone()
    };
    run_eval(&guided).unwrap();
    let path = out.join(format!("{}__none__seed3.json", task.name()));
    let file = EvalCell::read(&path).unwrap();
    assert_eq!(file.label, "policy+dynaguide");
    assert_eq!(file.executed_steps, 14);
    assert_eq!(file.outcomes.len(), 2);
    let g = file
        .guidance
        .clone()
        .expect("a guided cell records its guidance");
    let preset = DynaGuideConfig::preset(task);
    assert_eq!(
        (g.method.as_str(), g.target.as_str()),
        ("dynaguide", task.name())
    );
    assert_eq!(
        (g.scale, g.alpha, g.repeats, g.num_positives),
        (preset.scale, preset.alpha, 2, 1)
    );

    // Rerunning skips the cell, also when the policy and the guide are reached through
    // symlinks (the same files); an unguided run on the same file does not take it as its own.
    let written = std::fs::metadata(&path).unwrap().modified().unwrap();
    run_eval(&guided).unwrap();
    let linked = f.tmp.path().join("linked-eval");
    std::fs::create_dir(&linked).unwrap();
    std::os::unix::fs::symlink(&f.policy_run, linked.join("policy")).unwrap();
    std::os::unix::fs::symlink(&f.dynamics_run, linked.join("dynamics")).unwrap();
    run_eval(&EvalSpec {
        policy: linked.join("policy"),
        steering: dynaguide(&linked.join("dynamics"), &examples, two_repeats),
        ..guided.clone()
    })
    .unwrap();
    assert_eq!(
        std::fs::metadata(&path).unwrap().modified().unwrap(),
        written
    );
    let err = run_eval(&eval).unwrap_err().to_string();
    assert!(
        err.contains("guidance") && err.contains("--overwrite"),
        "{err}"
    );

    // An unguided cell has no guidance record and the run's own label.
    let plain_out = f.tmp.path().join("plain.json");
    run_eval(&EvalSpec {
        out: plain_out.clone(),
        ..eval
    })
    .unwrap();
    let plain = EvalCell::read(&plain_out).unwrap();
    assert!(plain.guidance.is_none());
    assert_eq!((plain.label.as_str(), plain.executed_steps), ("policy", 8));
    assert!(!std::fs::read_to_string(&plain_out)
        .unwrap()
        .contains("\"guidance\":"));
}

#[test]
fn discrimination_scores_every_heldout_segment_frame_once_per_phase() {
    use disco::guidance::discrimination::{discrimination, table, AucSettings};
    let f = fixture();
    let (examples, _, _) = load_goal_examples(&f.data_dir).unwrap();
    let dynamics = TrainedDynamics::load(&f.dynamics_run, &cpu_device()).unwrap();
    let tasks: Vec<Task> = examples
        .labels
        .iter()
        .filter_map(|l| l.label.parse().ok())
        .collect();
    assert!(!tasks.is_empty());
    let settings = AucSettings {
        tasks: tasks.clone(),
        phases: 2,
        stride: 1,
        max_examples: 20,
    };
    let results = discrimination(&dynamics, &f.data, &examples, &[1], &settings).unwrap();
    let frames: usize = f
        .data
        .segments()
        .iter()
        .filter(|s| s.episode == 1)
        .map(|s| s.len())
        .sum();
    for (r, task) in results.iter().zip(&tasks) {
        assert_eq!(r.task, task.name());
        assert_eq!(r.alpha, DynaGuideConfig::preset(*task).alpha);
        assert_eq!(r.phases.len(), 2);
        let scored: usize = r.phases.iter().map(|p| p.positives + p.negatives).sum();
        assert_eq!(scored, frames, "every frame in exactly one phase");
        let own: usize = f
            .data
            .segments()
            .iter()
            .filter(|s| s.episode == 1 && f.data.segment_labels()[s.label] == task.name())
            .map(|s| s.len())
            .sum();
        assert_eq!(r.phases.iter().map(|p| p.positives).sum::<usize>(), own);
        for p in &r.phases {
            assert!(p.auc.is_nan() || (0.0..=1.0).contains(&p.auc));
        }
    }
    assert_eq!(table(&results).lines().count(), 2 + tasks.len());
    let bad = AucSettings {
        phases: 0,
        ..settings
    };
    assert!(discrimination(&dynamics, &f.data, &examples, &[1], &bad).is_err());
}

#[test]
fn collect_keeps_the_selected_guided_rollouts_as_a_dataset_a_student_trains_on() {
    use disco::policy::stage::{run_distill, DistillSpec, ScheduleOverrides};
    use disco::policy::{checkpoint, read_train_episodes};
    use disco::teacher::{run_collect, CollectSpec, Selection, TeacherSummary};

    let f = fixture();
    let task = example_task(&f);
    let out = f.tmp.path().join("teacher");
    let one_repeat = || GuideArgs {
        repeats: Some(1),
        ..GuideArgs::default()
    };
    let args = CollectSpec {
        seed: 2,
        rollouts: RolloutSpec::new(3, 20, 2).unwrap(),
        early_stop: EarlyStop::None,
        selection: Selection::Progress,
        top_k: Some(2),
        // Enough frames for a 16-step training window after the (early) best frame.
        after_success: 16,
        steering: dynaguide(&f.dynamics_run, &f.data_dir, one_repeat()),
        ..CollectSpec::new(f.policy_run.clone(), task, out.clone())
    };
    let summary = run_collect(&args).unwrap();
    assert_eq!((summary.collected, summary.kept), (3, 2));
    assert!(summary.rollouts.guidance.is_some());
    assert!(summary.episodes[0].best_progress >= summary.episodes[1].best_progress);
    let read = TeacherSummary::read(&out)
        .unwrap()
        .expect("a finished teacher");
    assert_eq!(
        (&read.settings, &read.episodes, &read.rollouts.outcomes),
        (
            &summary.settings,
            &summary.episodes,
            &summary.rollouts.outcomes
        )
    );
    let data = Dataset::open(&out).unwrap();
    let lengths: Vec<usize> = data.episodes().iter().map(|e| e.len()).collect();
    let kept: Vec<usize> = summary.episodes.iter().map(|k| k.frames).collect();
    assert_eq!(lengths, kept);
    assert_eq!(summary.kept_frames, data.num_frames());
    assert!(kept.iter().all(|&n| n <= 20));
    assert_eq!(read_train_episodes(&out).unwrap(), vec![0, 1]);

    // Same settings: kept as it is; other settings: refused without --overwrite.
    let written = std::fs::metadata(out.join(disco::teacher::TEACHER_FILE))
        .unwrap()
        .modified()
        .unwrap();
    run_collect(&args).unwrap();
    // Reached through symlinks (a run directory reusing another's stages), the base and the
    // guide are the same files: found done too.
    let linked = f.tmp.path().join("linked");
    std::fs::create_dir(&linked).unwrap();
    for (from, name) in [
        (&f.policy_run, "base"),
        (&f.dynamics_run, "dynamics"),
        (&f.data_dir, "play"),
    ] {
        std::os::unix::fs::symlink(from, linked.join(name)).unwrap();
    }
    run_collect(&CollectSpec {
        policy: linked.join("base"),
        steering: dynaguide(&linked.join("dynamics"), &linked.join("play"), one_repeat()),
        ..args.clone()
    })
    .unwrap();
    let again = std::fs::metadata(out.join(disco::teacher::TEACHER_FILE))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(again, written);
    let other = CollectSpec {
        top_k: Some(1),
        ..args.clone()
    };
    let err = run_collect(&other).unwrap_err().to_string();
    assert!(
        err.contains("other settings") && err.contains("--overwrite"),
        "{err}"
    );

    // A teacher that keeps nothing stops with its rates and writes nothing.
    let none_out = f.tmp.path().join("none");
    let err = run_collect(&CollectSpec {
        out: none_out.clone(),
        selection: Selection::Strict,
        top_k: None,
        ..args.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("kept none of its 3 rollouts") && err.contains("strict success 0.000"),
        "{err}"
    );
    assert!(!none_out.exists());

    // The student trains on it from the base policy.
    let student = f.tmp.path().join("student");
    run_distill(DistillSpec {
        init: Some(f.policy_run.clone()),
        schedule: ScheduleOverrides {
            steps: Some(1),
            batch_size: Some(2),
            ..Default::default()
        },
        ..DistillSpec::new(vec![out], student.clone())
    })
    .unwrap();
    let student =
        DiffusionPolicy::load(checkpoint::resolve(&student).unwrap(), &cpu_device()).unwrap();
    let base = DiffusionPolicy::load(&f.policy_run, &cpu_device()).unwrap();
    assert_eq!(student.config(), base.config());
}

#[test]
fn noise_matching_regresses_the_student_on_the_guided_teachers_epsilon_and_resumes_exactly() {
    use disco::noise_matching::{run_match_noise, MatchNoiseSpec, VisitSelection, SPEC_FILE};
    use disco::policy::stage::{run_distill, DistillSpec};

    let f = fixture();
    let task = example_task(&f);
    let args = |out: &str, rounds: u64, scale: f32| MatchNoiseSpec {
        device: ComputeDevice::Cpu,
        policy: Some(f.policy_run.clone()),
        task: Some(task),
        out: f.tmp.path().join(out),
        rounds: Some(rounds),
        episodes_per_round: 2,
        updates_per_round: 2,
        horizon: 16,
        parallel_envs: 2,
        batch_size: 4,
        lr: 1e-3,
        visits: VisitSelection::All,
        seed: 3,
        resume: false,
        steering: dynaguide(
            &f.dynamics_run,
            &f.data_dir,
            GuideArgs {
                scale: Some(scale),
                ..GuideArgs::default()
            },
        ),
    };
    let lines = |out: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(f.tmp.path().join(out).join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };

    // With no guidance the teacher's ε' is the base's own ε, and the student starts as the
    // base: round 0 (whose first update has learning rate 0 in the warmup) matches it exactly
    // up to rounding. With guidance the targets differ by √(1 − ᾱ_t)·scale·∇G.
    run_match_noise(&args("unguided", 1, 0.0)).unwrap();
    let unguided = lines("unguided");
    assert_eq!(unguided.len(), 1);
    assert!(unguided[0]["loss"].as_f64().unwrap() < 1e-9, "{unguided:?}");
    // Two environments, two 8-action chunks each in 16 steps, ten DDIM steps per chunk.
    assert_eq!(unguided[0]["round_visits"].as_u64(), Some(40));
    // Completion-aware: only successful rollouts' states, or, when none succeeded (the tiny
    // policy never does), all of them.
    run_match_noise(&MatchNoiseSpec {
        visits: VisitSelection::Successful,
        ..args("successful", 1, 0.0)
    })
    .unwrap();
    let successful = lines("successful");
    assert_eq!(successful[0]["round_strict_success"].as_f64(), Some(0.0));
    assert_eq!(successful[0]["round_visits"].as_u64(), Some(40));

    run_match_noise(&args("whole", 2, 50.0)).unwrap();
    let whole = lines("whole");
    assert_eq!(whole.len(), 2);
    assert!(whole[0]["loss"].as_f64().unwrap() > 1e-6, "{whole:?}");
    assert!(whole[0]["round_guidance_rms"].as_f64().unwrap() > 0.0);
    assert_eq!(
        whole
            .iter()
            .map(|l| l["round"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        [0, 1]
    );

    // One round, then resumed to two: the same weights as the uninterrupted run.
    run_match_noise(&args("resumed", 1, 50.0)).unwrap();
    let err = run_match_noise(&args("resumed", 1, 50.0))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("already has checkpoints") || err.contains("resume"),
        "{err}"
    );
    run_match_noise(&MatchNoiseSpec {
        policy: None,
        task: None,
        resume: true,
        steering: disco::guidance::Steering::None,
        ..args("resumed", 2, 50.0)
    })
    .unwrap();
    let final_weights = |out: &str| {
        let dir = f.tmp.path().join(out).join("checkpoints");
        disco_nn::TensorMap::read(dir.join("step-00000004.safetensors")).unwrap()
    };
    assert!(final_weights("whole") == final_weights("resumed"));
    let learned = |lines: Vec<serde_json::Value>| -> Vec<(u64, f64, u64)> {
        lines
            .iter()
            .map(|l| {
                let u = |k: &str| l[k].as_u64().unwrap();
                (u("step"), l["loss"].as_f64().unwrap(), u("round_visits"))
            })
            .collect()
    };
    assert_eq!(learned(lines("resumed")), learned(whole));
    assert!(f.tmp.path().join("resumed").join(SPEC_FILE).exists());

    // It is a policy run for evaluation, but BC does not resume it.
    let student = DiffusionPolicy::load(f.tmp.path().join("whole"), &cpu_device()).unwrap();
    assert_eq!(student.step(), 4);
    let err = run_distill(DistillSpec {
        resume: true,
        ..DistillSpec::new(vec![f.data_dir.clone()], f.tmp.path().join("whole"))
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("noise-matching run"), "{err}");
}

#[test]
fn task_conditioned_students_start_as_their_base_and_are_told_their_task() {
    use disco::policy::stage::{run_distill, Condition, DistillSpec, ScheduleOverrides};
    use disco::policy::TaskConditionKind;
    use disco::teacher::{run_collect, CollectSpec, Selection};

    let f = fixture();
    let (examples, _, _) = load_goal_examples(&f.data_dir).unwrap();
    let tasks: Vec<Task> = examples
        .labels
        .iter()
        .filter_map(|l| l.label.parse().ok())
        .take(2)
        .collect();
    assert_eq!(tasks.len(), 2, "the fixture has goal examples of two tasks");
    let teachers: Vec<PathBuf> = tasks
        .iter()
        .map(|&task| {
            let out = f.tmp.path().join(format!("teacher-{}", task.name()));
            run_collect(&CollectSpec {
                seed: 2,
                rollouts: RolloutSpec::new(2, 20, 2).unwrap(),
                selection: Selection::Progress,
                top_k: Some(1),
                after_success: 16,
                ..CollectSpec::new(f.policy_run.clone(), task, out.clone())
            })
            .unwrap();
            out
        })
        .collect();
    let distill = |name: &str, kind: TaskConditionKind| {
        let out = f.tmp.path().join(name);
        run_distill(DistillSpec {
            init: Some(f.policy_run.clone()),
            condition: Condition {
                task_condition: Some(kind),
                examples: Some(f.data_dir.clone()),
                ..Condition::default()
            },
            // One update at the warmup's rate 0: the weights stay the base's.
            schedule: ScheduleOverrides {
                steps: Some(1),
                batch_size: Some(2),
                ..Default::default()
            },
            ..DistillSpec::new(teachers.clone(), out.clone())
        })
        .unwrap();
        DiffusionPolicy::load(&out, &cpu_device()).unwrap()
    };
    let base = DiffusionPolicy::load(&f.policy_run, &cpu_device()).unwrap();
    let obs = histories(&f.data, &[5, 9]);
    let sample = |p: &DiffusionPolicy| {
        let mut rngs: Vec<ChaCha8Rng> = (0..2).map(ChaCha8Rng::seed_from_u64).collect();
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        p.sample_chunks(&obs, &mut refs).values().to_vec()
    };
    let reference = sample(&base);
    for (name, kind, width) in [
        ("task-id", TaskConditionKind::TaskId, 2),
        (
            "goal-demo",
            TaskConditionKind::GoalDemo,
            PROPRIO_DIM + SCENE_DIM,
        ),
    ] {
        let mut student = distill(name, kind);
        let c = student
            .config()
            .task_condition
            .clone()
            .expect("conditioned");
        let names: Vec<&str> = tasks.iter().map(|t| t.name()).collect();
        assert_eq!(
            (c.kind, c.tasks.clone(), c.width()),
            (kind, names.iter().map(|s| s.to_string()).collect(), width)
        );
        assert_eq!(
            student.config().unet.global_cond_dim,
            base.config().unet.global_cond_dim + width
        );
        assert_eq!(student.config().obs_dim(), base.config().obs_dim());
        // The new conditioning inputs have zero weights: each task samples as the base.
        for task in &names {
            student.set_task(task).unwrap();
            let chunks = sample(&student);
            let worst = chunks
                .iter()
                .zip(&reference)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{name} {task}: {worst}");
        }
        let err = student.set_task("door_right_sideways").unwrap_err();
        assert!(err.to_string().contains(names[0]), "{err}");
    }
    // Evaluation tells the policy its cell's task.
    let cell_dir = f.tmp.path().join("eval");
    run_eval(&small_eval(
        f.tmp.path().join("task-id"),
        tasks.clone(),
        0,
        cell_dir.clone(),
    ))
    .unwrap();
    assert_eq!(std::fs::read_dir(&cell_dir).unwrap().count(), 2);
    // The controls: the first task's cell shown the second task's goal, the second's no goal.
    let shown = vec![Shown::Task(tasks[1]), Shown::Nothing];
    let controls = run_eval(&EvalSpec {
        shown: shown.clone(),
        ..small_eval(
            f.tmp.path().join("goal-demo"),
            tasks.clone(),
            0,
            cell_dir.clone(),
        )
    })
    .unwrap();
    let shuffled = &controls[0];
    assert_eq!(shuffled.label, "goal-demo+shuffled-goal");
    let record = shuffled.shown.as_ref().expect("a shown record");
    assert_eq!(record.condition, shown[0]);
    let judged = record.success.as_ref().expect("the shown task judged");
    assert_eq!(judged.outcomes.len(), 2);
    assert!(judged.successes <= judged.feasible && judged.feasible <= 2);
    let none = &controls[1];
    assert_eq!(none.label, "goal-demo+no-goal");
    assert_eq!(
        none.shown
            .as_ref()
            .map(|r| (r.condition, r.success.is_none())),
        Some((Shown::Nothing, true))
    );
    let names: Vec<String> = std::fs::read_dir(&cell_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    for (task, shown) in tasks.iter().zip(&shown) {
        let file = format!("{}__none__seed0__shown-{shown}.json", task.name());
        assert!(names.contains(&file), "{file} in {names:?}");
    }
    // A policy without a condition cannot be shown another task; a cell its own by name.
    let err = run_eval(&EvalSpec {
        shown: vec![Shown::Nothing],
        ..small_eval(f.policy_run.clone(), tasks.clone(), 0, cell_dir.clone())
    })
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("not task-conditioned"),
        "{err:#}"
    );
    let err = run_eval(&EvalSpec {
        shown: vec![Shown::Task(tasks[0]), Shown::Own],
        ..small_eval(
            f.tmp.path().join("goal-demo"),
            tasks.clone(),
            0,
            cell_dir.clone(),
        )
    })
    .unwrap_err();
    assert!(err.to_string().contains("own task"), "{err}");

    // Condition dropout is recorded with the run and refused without a condition; a cell
    // sampled with goal guidance records its weight and never stands in for a plain one.
    let dropped = f.tmp.path().join("dropout");
    let with_dropout = |condition: Condition, out: &Path| DistillSpec {
        init: Some(f.policy_run.clone()),
        condition,
        schedule: ScheduleOverrides {
            steps: Some(2),
            batch_size: Some(2),
            ..Default::default()
        },
        ..DistillSpec::new(teachers.clone(), out.to_path_buf())
    };
    run_distill(with_dropout(
        Condition {
            task_condition: Some(TaskConditionKind::GoalDemo),
            examples: Some(f.data_dir.clone()),
            dropout: 0.5,
            ..Condition::default()
        },
        &dropped,
    ))
    .unwrap();
    let sidecar = disco::policy::checkpoint::Sidecar::read(
        &disco::policy::checkpoint::resolve(&dropped).unwrap(),
    )
    .unwrap();
    assert_eq!(sidecar.policy.task_condition.map(|c| c.dropout), Some(0.5));
    let err = run_distill(with_dropout(
        Condition {
            dropout: 0.5,
            ..Condition::default()
        },
        &f.tmp.path().join("dropout-alone"),
    ))
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("needs a task condition"),
        "{err:#}"
    );
    let guided_dir = f.tmp.path().join("eval-goal-guidance");
    let guided = run_eval(&EvalSpec {
        goal_guidance: Some(2.0),
        ..small_eval(dropped.clone(), tasks.clone(), 0, guided_dir.clone())
    })
    .unwrap();
    assert!(guided.iter().all(|c| c.goal_guidance == Some(2.0)));
    let err = run_eval(&small_eval(dropped.clone(), tasks.clone(), 0, guided_dir))
        .unwrap_err()
        .to_string();
    assert!(err.contains("goal guidance"), "{err}");

    // A frozen-backbone head: only the final block and convolution move.
    let head = f.tmp.path().join("head");
    run_distill(DistillSpec {
        init: Some(f.policy_run.clone()),
        train_only: vec!["final_block".into(), "final_conv".into()],
        schedule: ScheduleOverrides {
            steps: Some(3),
            batch_size: Some(2),
            lr: Some(10.0),
            ..Default::default()
        },
        ..DistillSpec::new(teachers.clone(), head.clone())
    })
    .unwrap();
    let weights = |p: &DiffusionPolicy| p.unet().to_tensors("");
    let (before, after) = (
        weights(&base),
        weights(&DiffusionPolicy::load(&head, &cpu_device()).unwrap()),
    );
    // (The EMA of a frozen weight w is d·w + (1 − d)·w: w up to rounding.)
    let mut moved = Vec::new();
    for (key, t) in after.iter() {
        let b = before.get(key).unwrap();
        let change = t
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
            .fold(0.0f32, f32::max);
        if change > 1e-5 {
            moved.push(format!("{key} {change:.2e}"));
        }
    }
    assert!(!moved.is_empty());
    assert!(
        moved.iter().all(|k| k.starts_with("final_conv.")),
        "{moved:?}"
    );
}

#[test]
fn a_calibrated_scale_gives_the_target_guidance_rms_at_the_tasks_resets() {
    use disco::guidance::{calibrated_scale, ResetStates, CALIBRATION_STATES};

    let f = fixture();
    let task = example_task(&f);
    let (policy, guide) = guide_for(
        &f,
        DynaGuideConfig {
            scale: 1.0,
            alpha: 30.0,
            repeats: 1,
        },
    );
    let mut actor = GuidedActor::new(policy, guide, &Playtable::SPEC).unwrap();
    let rms_at = |actor: &mut GuidedActor, scale: f32| {
        let (policy, guide) = (&actor.base.policy, &mut actor.guide);
        guide.set_scale(scale);
        let states = ResetStates::sample(task, 0, CALIBRATION_STATES, policy.config().n_obs_steps);
        guide.set_states(&states.proprio, &states.scene).unwrap();
        guide.take_stats();
        let mut rngs: Vec<ChaCha8Rng> = (0..CALIBRATION_STATES as u64)
            .map(ChaCha8Rng::seed_from_u64)
            .collect();
        let mut refs: Vec<&mut ChaCha8Rng> = rngs.iter_mut().collect();
        policy.sample_chunks_guided(&states.obs, &mut refs, guide);
        guide.take_stats().gradient_rms as f32
    };
    for target in [0.01f32, 0.1] {
        let scale = calibrated_scale(&mut actor, task, target).unwrap();
        assert_eq!(actor.guide.config().scale, scale);
        let rms = rms_at(&mut actor, scale);
        assert!(
            (rms / target - 1.0).abs() < 0.05,
            "target {target}: RMS {rms} at {scale}"
        );
    }
    let err = calibrated_scale(&mut actor, task, 0.0).unwrap_err();
    assert!(err.to_string().contains("must be positive"), "{err}");

    // Through an evaluation: the cell records the calibrated scale and its target.
    let out = f.tmp.path().join("calibrated.json");
    let calibrated = |target_rms| EvalSpec {
        steering: dynaguide(
            &f.dynamics_run,
            &f.data_dir,
            GuideArgs {
                target_rms: Some(target_rms),
                repeats: Some(1),
                ..GuideArgs::default()
            },
        ),
        ..small_eval(f.policy_run.clone(), vec![task], 0, out.clone())
    };
    run_eval(&calibrated(0.05)).unwrap();
    let g = EvalCell::read(&out).unwrap().guidance.unwrap();
    assert_eq!(g.target_rms, Some(0.05));
    assert!(g.scale > 0.0 && g.scale != DynaGuideConfig::preset(task).scale);

    // The finished cell is found without a policy or a calibration; another RMS is not it.
    let sidecar = EvalCell::read(&out).unwrap().policy;
    assert!(disco::eval::cells_done(&calibrated(0.05), &sidecar).unwrap());
    let err = disco::eval::cells_done(&calibrated(0.1), &sidecar).unwrap_err();
    assert!(err.to_string().contains("other settings"), "{err}");
    let elsewhere = EvalSpec {
        out: f.tmp.path().join("not-yet.json"),
        ..calibrated(0.05)
    };
    assert!(!disco::eval::cells_done(&elsewhere, &sidecar).unwrap());
}
