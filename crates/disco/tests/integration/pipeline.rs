//! `disco pipeline` end to end on CI's tiny configuration: every stage writes what the layout
//! promises, a rerun redoes nothing, and another configuration is refused in the same place.

use disco_nn::{cpu_device, ComputeDevice};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use disco::eval::EvalCell;
use disco::pipeline::{run_pipeline, PipelineConfig, PipelineSpec, CONFIG_FILE};
use disco::teacher::TeacherSummary;

fn ci_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/ci.toml")
}

/// CI's configuration without its noise-matching students and with a fixed guidance scale
/// (calibration, tested elsewhere, would dominate a test that guides many policies), plus
/// `teacher_extra` lines in `[teacher]`.
fn fixed_scale_ci_config(teacher_extra: &str) -> String {
    fixed_scale(
        &std::fs::read_to_string(ci_config()).unwrap(),
        teacher_extra,
    )
}

/// The configuration `text` (CI's layout of tables) without its noise-matching students and
/// with guidance scale 300, plus `teacher_extra` lines in `[teacher]`.
pub(crate) fn fixed_scale(text: &str, teacher_extra: &str) -> String {
    let text = text.split("[noise_matching]").next().unwrap().to_string()
        + "[eval]"
        + text.split("[eval]").nth(1).unwrap();
    text.replace(
        "[teacher]\n",
        &format!("[teacher]\n{teacher_extra}scale = 300.0\n"),
    )
}

/// Every file under `dir` with its modification time, but the pipeline's log of runs
/// ([`disco::pipeline::STAGE_TIMES_FILE`]), which every run appends to.
pub(crate) fn mtimes(dir: &Path) -> Vec<(PathBuf, SystemTime)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if !p.ends_with(disco::pipeline::STAGE_TIMES_FILE) {
                let t = std::fs::metadata(&p).unwrap().modified().unwrap();
                out.push((p, t));
            }
        }
    }
    out.sort();
    out
}

/// Runs `args` again and checks that it finds everything done: no file under its directory
/// is added or rewritten but the report's.
fn rerun_writes_only_the_report(args: &PipelineSpec) {
    let out = &args.out;
    let before = mtimes(out);
    run_pipeline(args).unwrap();
    let after = mtimes(out);
    let changed: Vec<_> = before
        .iter()
        .zip(&after)
        .filter(|(a, b)| a != b && !a.0.starts_with(out.join("report")))
        .map(|(a, _)| a.0.clone())
        .collect();
    assert_eq!(before.len(), after.len());
    assert!(changed.is_empty(), "rewritten on rerun: {changed:?}");
}

#[test]
fn pipeline_runs_every_stage_once_and_refuses_another_configuration() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let args = PipelineSpec::new(PipelineConfig::load(&ci_config()).unwrap(), out.clone());
    let report = run_pipeline(&args).unwrap().expect("a report");
    assert!(out.join(CONFIG_FILE).exists());
    let teacher = TeacherSummary::read(&out.join("teacher/drawer_open/seed0"))
        .unwrap()
        .expect("a finished teacher");
    assert_eq!((teacher.collected, teacher.kept), (3, 2));
    assert!(teacher.rollouts.guidance.is_some());
    // The progress model trained as a stage and chose each of the teacher's chunks of two.
    let ranking = teacher.settings.ranking.as_ref().expect("a ranked teacher");
    assert_eq!(ranking.candidates, 2);
    assert!(ranking.progress_model.starts_with(out.join("progress")));
    let stats = teacher.rollouts.chunk_ranking.expect("ranking statistics");
    assert!(
        stats.decisions > 0 && stats.mean_chosen >= stats.mean_candidate,
        "{stats:?}"
    );
    // Base, base + DynaGuide and both students, under both early-stop rules, one seed.
    let labels: Vec<(String, String)> = report
        .rows
        .iter()
        .map(|r| (r.label.clone(), r.early_stop.clone()))
        .collect();
    for label in ["base", "base+dynaguide", "student", "student-nm"] {
        for rule in ["first-motion", "none"] {
            assert!(
                labels.contains(&(label.to_string(), rule.to_string())),
                "{label} {rule}: {labels:?}"
            );
        }
    }
    let student = EvalCell::read(
        &out.join("eval/student/drawer_open_seed0/drawer_open__none__seed1000.json"),
    )
    .unwrap();
    assert!(student.guidance.is_none(), "the student runs unguided");
    assert!(student.policy_timing.is_some_and(|t| t.chunks > 0));
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    assert!(md.contains("## Deployment cost"), "{md}");
    assert!(student
        .policy
        .starts_with(out.join("student/drawer_open/seed0")));
    let matched = EvalCell::read(
        &out.join("eval/student-nm/drawer_open_seed0/drawer_open__none__seed1000.json"),
    )
    .unwrap();
    assert!(matched.guidance.is_none() && matched.policy_step == 2);
    assert!(report.markdown.exists());

    // A rerun finds everything done and writes nothing but the report.
    rerun_writes_only_the_report(&args);

    // Another configuration in the same directory is refused.
    let other = tmp.path().join("other.toml");
    let text = std::fs::read_to_string(ci_config()).unwrap() + "\n";
    std::fs::write(&other, text.replace("episodes = 3", "episodes = 4")).unwrap();
    let err = run_pipeline(&PipelineSpec {
        config: PipelineConfig::load(&other).unwrap(),
        ..args.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("another configuration"), "{err}");

    // Adding a seed extends the directory: seed 1 runs, seed 0's teacher is not redone.
    let more = tmp.path().join("more.toml");
    let text = std::fs::read_to_string(ci_config()).unwrap();
    std::fs::write(&more, text.replace("seeds = [0]", "seeds = [0, 1]")).unwrap();
    let teacher0 = out.join("teacher/drawer_open/seed0/meta/disco_teacher.json");
    let before = std::fs::metadata(&teacher0).unwrap().modified().unwrap();
    run_pipeline(&PipelineSpec {
        config: PipelineConfig::load(&more).unwrap(),
        ..args
    })
    .unwrap();
    assert_eq!(
        std::fs::metadata(&teacher0).unwrap().modified().unwrap(),
        before
    );
    assert!(out
        .join("eval/student/drawer_open_seed1/drawer_open__none__seed1001.json")
        .exists());
    let stored = PipelineConfig::load(&out.join(CONFIG_FILE)).unwrap();
    assert_eq!(
        stored.seeds,
        [0, 1],
        "the directory now holds the extended configuration"
    );
}

#[test]
fn a_second_round_steers_the_first_rounds_student_and_reports_its_own_student() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("two-rounds.toml");
    std::fs::write(&config, fixed_scale_ci_config("rounds = 2\n")).unwrap();
    let out = tmp.path().join("run");
    let report = run_pipeline(&PipelineSpec::new(
        PipelineConfig::load(&config).unwrap(),
        out.clone(),
    ))
    .unwrap()
    .expect("a report");
    let round1 =
        disco::policy::checkpoint::resolve(&out.join("student/drawer_open/seed0")).unwrap();
    let teacher = TeacherSummary::read(&out.join("teacher-r2/drawer_open/seed0"))
        .unwrap()
        .expect("a finished round-2 teacher");
    assert_eq!(
        teacher.settings.policy, round1,
        "round 2 steers round 1's student"
    );
    let cell = EvalCell::read(
        &out.join("eval/student-r2/drawer_open_seed0/drawer_open__none__seed1000.json"),
    )
    .unwrap();
    assert!(cell
        .policy
        .starts_with(out.join("student-r2/drawer_open/seed0")));
    assert!(cell.guidance.is_none());
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    assert!(md.contains("student-r2"), "{md}");
    // One round is the default and is not written out, so older directories still match.
    let stored = std::fs::read_to_string(out.join(CONFIG_FILE)).unwrap();
    assert!(stored.contains("rounds = 2"), "{stored}");
    assert!(!PipelineConfig::default().to_toml().contains("rounds = 1"));
}

#[test]
fn a_task_without_goal_examples_stops_the_pipeline_before_any_training() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("few.toml");
    let text = std::fs::read_to_string(ci_config()).unwrap();
    // Two held-out episodes cannot give 5 goal segments of one behaviour.
    std::fs::write(
        &config,
        text.replace("goal_examples = 1", "goal_examples = 5"),
    )
    .unwrap();
    let out = tmp.path().join("run");
    let err = run_pipeline(&PipelineSpec::new(
        PipelineConfig::load(&config).unwrap(),
        out.clone(),
    ))
    .unwrap_err();
    let err = format!("{err:#}");
    assert!(
        err.contains("no goal examples for drawer_open") && err.contains("play.goal_examples"),
        "{err}"
    );
    assert!(out.join("play").exists() && !out.join("base").exists());
}

/// `[goal_student]` end to end on two tasks: one goal-conditioned student per seed on both
/// teachers, its merge, a student with button_on held out; every task evaluated for each, the
/// conditioned one also shown no goal and the other task's goal; a rerun redoes nothing.
#[test]
fn goal_students_train_on_every_teacher_and_are_evaluated_with_their_controls() {
    use disco::eval::Shown;
    use disco::policy::{DiffusionPolicy, TaskConditionKind};
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("goals.toml");
    let text = fixed_scale_ci_config("")
        .replace(
            "tasks = [\"drawer_open\"]",
            "tasks = [\"drawer_open\", \"button_on\"]",
        )
        .replace(
            "[eval]",
            "[goal_student]\nheldout = [\"button_on\"]\n\n[eval]",
        );
    std::fs::write(&config, text).unwrap();
    let out = tmp.path().join("run");
    let config = PipelineConfig::load(&config).unwrap();

    // Sharded, the goal students wait for every shard's teachers.
    let err = run_pipeline(&PipelineSpec {
        stage: Some(disco::pipeline::Stage::Goals),
        ..PipelineSpec::new(config.clone(), out.clone())
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("teacher/drawer_open/seed0") && err.contains("every shard"),
        "{err}"
    );

    let args = PipelineSpec::new(config, out.clone());
    let report = run_pipeline(&args).unwrap().expect("a report");
    let load =
        |run: &str| DiffusionPolicy::load(out.join(run).join("seed0"), &cpu_device()).unwrap();
    // The student's two updates per task, 2 × 2; held out, 2 × 1.
    let (goal, merged, heldout) = (
        load("goal-student"),
        load("merged-student"),
        load("goal-student-without-button_on"),
    );
    assert_eq!((goal.step(), merged.step(), heldout.step()), (4, 4, 2));
    assert!(merged.config().task_condition.is_none());
    for policy in [&goal, &heldout] {
        let c = policy
            .config()
            .task_condition
            .as_ref()
            .expect("goal-conditioned");
        assert_eq!(c.kind, TaskConditionKind::GoalDemo);
        assert_eq!(
            c.tasks,
            ["drawer_open", "button_on"],
            "held out, button_on's goal is known"
        );
    }
    let cells = out.join("eval/goal-student/seed0");
    let shuffled =
        EvalCell::read(&cells.join("drawer_open__none__seed1000__shown-button_on.json")).unwrap();
    assert_eq!(shuffled.label, "goal-student+shuffled-goal");
    assert_eq!(
        shuffled.shown.as_ref().map(|s| s.condition),
        Some(Shown::Task(disco_sim::Task::ButtonOn))
    );
    for file in [
        "button_on__first-motion__seed1000__shown-drawer_open.json",
        "button_on__none__seed1000__shown-none.json",
        "drawer_open__none__seed1000.json",
    ] {
        assert!(cells.join(file).exists(), "{file}");
    }
    assert!(out
        .join("eval/goal-student-without-button_on/seed0/button_on__none__seed1000.json")
        .exists());
    let labels: Vec<&str> = report.rows.iter().map(|r| r.label.as_str()).collect();
    for label in [
        "goal-student",
        "goal-student+no-goal",
        "goal-student+shuffled-goal",
        "merged-student",
        "goal-student-without-button_on",
    ] {
        assert!(labels.contains(&label), "{label}: {labels:?}");
    }
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    assert!(md.contains("## Shown another task's condition"), "{md}");
    assert!(md.contains("goal-student strict (none)"), "{md}");

    rerun_writes_only_the_report(&args);

    // Continual with goals: the first stage its own, from the base, goal-conditioned on both
    // tasks; the second inherits the condition; every cell shows its task's goal.
    use disco::continual::{run_continual, ContinualSpec, Method};
    let continual = ContinualSpec {
        device: ComputeDevice::Cpu,
        pipeline: out.clone(),
        seed: 0,
        tasks: Vec::new(),
        method: vec![Method::Sequential],
        orderings: Some(1),
        balanced: false,
        shard: None,
        episodes: 2,
        unguided_only: true,
        goal_condition: true,
        out: None,
    };
    run_continual(&continual).unwrap();
    let dir = out.join("continual/seed0-goal");
    let first = DiffusionPolicy::load(dir.join("first/drawer_open"), &cpu_device()).unwrap();
    let last = DiffusionPolicy::load(
        dir.join("sequential/runs/drawer_open+button_on"),
        &cpu_device(),
    )
    .unwrap();
    for policy in [&first, &last] {
        let c = policy
            .config()
            .task_condition
            .as_ref()
            .expect("goal-conditioned");
        assert_eq!((c.kind, c.tasks.len()), (TaskConditionKind::GoalDemo, 2));
    }
    let cell = EvalCell::read(
        &dir.join("sequential/eval/drawer_open+button_on/unguided/button_on__none__seed2000.json"),
    )
    .unwrap();
    assert_eq!(cell.label, "goal-sequential");
    let err = run_continual(&ContinualSpec {
        method: vec![Method::Heads],
        ..continual
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("--goal-condition is for sequential and replay"),
        "{err}"
    );
}

#[test]
fn continual_trains_every_ordering_once_per_prefix_and_evaluates_the_final_checkpoints() {
    use disco::continual::{run_continual, ContinualSpec, Method};

    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("two.toml");
    let text = fixed_scale_ci_config("").replace(
        r#"tasks = ["drawer_open"]"#,
        r#"tasks = ["drawer_open", "button_on"]"#,
    );
    std::fs::write(&config, text).unwrap();
    let pipeline = tmp.path().join("run");
    run_pipeline(&PipelineSpec::new(
        PipelineConfig::load(&config).unwrap(),
        pipeline.clone(),
    ))
    .unwrap();
    let args = ContinualSpec {
        device: ComputeDevice::Cpu,
        pipeline: pipeline.clone(),
        seed: 0,
        tasks: Vec::new(),
        method: vec![
            Method::Sequential,
            Method::Replay,
            Method::Heads,
            Method::Adapters,
        ],
        orderings: None,
        balanced: false,
        shard: None,
        episodes: 2,
        unguided_only: false,
        goal_condition: false,
        out: None,
    };
    let report = run_continual(&args).unwrap();
    let out = pipeline.join("continual/seed0");
    // A first stage is the pipeline's student of its task; the second starts from it.
    for method in ["sequential", "replay"] {
        for (first, run) in [
            ("drawer_open", "drawer_open+button_on"),
            ("button_on", "button_on+drawer_open"),
        ] {
            assert!(!out.join(method).join("runs").join(first).exists());
            let file = disco::policy::checkpoint::resolve(&out.join(method).join("runs").join(run))
                .unwrap();
            assert!(file.ends_with("step-00000002.json"), "{}", file.display());
            let s = disco::policy::checkpoint::Sidecar::read(&file).unwrap();
            let init = s.training.init.expect(run);
            assert!(
                init.starts_with(pipeline.join("student").join(first).join("seed0")),
                "{method} {run}: {}",
                init.display()
            );
        }
    }
    // Heads: one per task, only the final block and convolution trained, each playing its task.
    for task in ["drawer_open", "button_on"] {
        let head = out.join("heads/runs").join(task);
        let s = disco::policy::checkpoint::Sidecar::read(
            &disco::policy::checkpoint::resolve(&head).unwrap(),
        )
        .unwrap();
        assert_eq!(
            s.training.config.trainable,
            Some(vec!["final_block".to_string(), "final_conv".to_string()])
        );
        let cell = EvalCell::read(&out.join(format!(
            "heads/eval/button_on+drawer_open/unguided/{task}__none__seed2001.json"
        )))
        .unwrap();
        assert!(cell.policy.starts_with(&head));
    }
    // Adapters: one rank-8 set per task on the frozen base (its weights unchanged beside
    // them), each playing its task.
    let base = disco::policy::checkpoint::resolve(&pipeline.join("base")).unwrap();
    let trunk = disco_nn::TensorMap::read(
        base.with_file_name(
            disco::policy::checkpoint::Sidecar::read(&base)
                .unwrap()
                .policy_weights,
        ),
    )
    .unwrap();
    for task in ["drawer_open", "button_on"] {
        let run = out.join("adapters/runs").join(task);
        let file = disco::policy::checkpoint::resolve(&run).unwrap();
        let s = disco::policy::checkpoint::Sidecar::read(&file).unwrap();
        let lora = Some(disco_nn::lora::LoraConfig::new(8));
        assert_eq!(
            (&s.policy.adapters, &s.training.config.adapters),
            (&lora, &lora)
        );
        assert_eq!(s.training.init.as_ref(), Some(&base));
        let weights = disco_nn::TensorMap::read(file.with_file_name(&s.policy_weights)).unwrap();
        for (key, t) in trunk.iter() {
            assert_eq!(weights.get(key), Some(t), "{task}: {key}");
        }
        assert!(weights.keys().any(|k| k.ends_with(".lora_b")));
        let cell = EvalCell::read(&out.join(format!(
            "adapters/eval/button_on+drawer_open/unguided/{task}__none__seed2001.json"
        )))
        .unwrap();
        assert!(cell.policy.starts_with(&run));
    }
    // Replay's second stage merges its own teacher with the first task's.
    let replayed = out.join("replay/runs/drawer_open+button_on/data");
    let one = disco_data::Dataset::open(pipeline.join("teacher/button_on/seed0")).unwrap();
    let merged = disco_data::Dataset::open(&replayed).unwrap();
    assert!(merged.num_frames() > one.num_frames());
    assert!(!out
        .join("sequential/runs/drawer_open+button_on/data")
        .exists());
    // Ordering 1 (button_on first) at seed 2001, on both tasks, unguided and guided.
    let cell =
        EvalCell::read(&out.join(
            "sequential/eval/button_on+drawer_open/dynaguide/drawer_open__none__seed2001.json",
        ))
        .unwrap();
    assert!(cell.guidance.is_some() && cell.label == "sequential+dynaguide");
    assert!(cell
        .policy
        .starts_with(out.join("sequential/runs/button_on+drawer_open")));
    let md = std::fs::read_to_string(&report).unwrap();
    assert!(md.contains("replay+dynaguide"), "{md}");
    assert!(md.contains("adapters+dynaguide"), "{md}");
    let by_position = std::fs::read_to_string(report.with_file_name("forgetting.md")).unwrap();
    assert!(by_position.contains("| 2nd (last) |"), "{by_position}");
    assert!(
        by_position.contains("Orderings per label:"),
        "{by_position}"
    );

    // A rerun trains and evaluates nothing again; a shard takes only its group's orderings.
    let before = mtimes(&out.join("sequential"));
    run_continual(&ContinualSpec {
        shard: Some("1/2".parse().unwrap()),
        ..args.clone()
    })
    .unwrap();
    assert_eq!(mtimes(&out.join("sequential")), before);
    // On a fresh machine with only the cells kept, an ordering whose cells are all there is
    // not trained again; one with a cell missing is, and only that cell is rolled out.
    let sequential = ContinualSpec {
        method: vec![Method::Sequential],
        ..args.clone()
    };
    let cells = mtimes(&out.join("sequential/eval"));
    std::fs::remove_dir_all(out.join("sequential/runs")).unwrap();
    run_continual(&sequential).unwrap();
    assert!(!out.join("sequential/runs").exists());
    assert_eq!(mtimes(&out.join("sequential/eval")), cells);
    let lost =
        out.join("sequential/eval/button_on+drawer_open/dynaguide/button_on__none__seed2001.json");
    std::fs::remove_file(&lost).unwrap();
    run_continual(&sequential).unwrap();
    assert!(out
        .join("sequential/runs/button_on+drawer_open/checkpoints/step-00000002.json")
        .exists());
    assert!(!out.join("sequential/runs/drawer_open+button_on").exists());
    let after = mtimes(&out.join("sequential/eval"));
    assert_eq!(after.len(), cells.len());
    for ((path, then), (_, now)) in cells.iter().zip(&after) {
        assert_eq!(then == now, path != &lost, "{}", path.display());
    }
    let err = run_continual(&ContinualSpec {
        shard: Some("0/3".parse().unwrap()),
        ..args
    })
    .unwrap_err();
    assert!(err.to_string().contains("at most 2 shards"), "{err}");
    // A shard needs the students its orderings start from, and only those.
    let student = pipeline.join("student/button_on/seed0");
    let away = tmp.path().join("button_on-student");
    std::fs::rename(&student, &away).unwrap();
    let shard = |s: &str| {
        run_continual(&ContinualSpec {
            shard: Some(s.parse().unwrap()),
            ..sequential.clone()
        })
    };
    let err = shard("1/2").unwrap_err().to_string();
    assert!(
        err.contains("student of button_on is not finished"),
        "{err}"
    );
    shard("0/2").unwrap();
    std::fs::rename(&away, &student).unwrap();

    // The merged student of both tasks, for twice the student's updates, and the transfer
    // matrix: it and each single-task student on both tasks.
    let md = disco::continual::run_multitask(&disco::continual::MultitaskSpec {
        device: ComputeDevice::Cpu,
        pipeline: pipeline.clone(),
        seed: vec![0],
        tasks: Vec::new(),
        episodes: 2,
        task_condition: vec![disco::policy::TaskConditionKind::TaskId],
        no_shuffled_controls: false,
        whole_set_only: false,
        shard: None,
        out: None,
    })
    .unwrap()
    .expect("an unsharded run's report");
    let mt = pipeline.join("multitask/seed0");
    for run in [
        "drawer_open+button_on@task-id",
        "drawer_open+button_on@task-id-shuffled",
    ] {
        let policy =
            disco::policy::DiffusionPolicy::load(mt.join("runs").join(run), &cpu_device()).unwrap();
        let c = policy.config().task_condition.clone().expect(run);
        assert_eq!((c.tasks.len(), c.shuffled), (2, run.ends_with("shuffled")));
    }
    assert!(mt
        .join("runs/drawer_open+button_on/checkpoints/step-00000004.json")
        .exists());
    for set in [
        "drawer_open",
        "button_on",
        "drawer_open+button_on",
        "drawer_open+button_on@task-id",
    ] {
        for task in ["drawer_open", "button_on"] {
            let cell = mt.join(format!("eval/{set}/{task}__none__seed1000.json"));
            assert_eq!(EvalCell::read(&cell).unwrap().label, set);
        }
    }
    assert!(std::fs::read_to_string(&md)
        .unwrap()
        .contains("drawer_open+button_on"));
    let matrix = md.with_file_name("matrix_strict_none.png");
    assert!(std::fs::read(&matrix).unwrap().starts_with(b"\x89PNG"));
}
