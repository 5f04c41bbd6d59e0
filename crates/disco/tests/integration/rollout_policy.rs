//! A trained diffusion policy rolls out through the engine: batched, seeded, one chunk per
//! executed-steps window.

use std::path::{Path, PathBuf};

use disco::env::{Environment, Playtable};
use disco::eval::{run_eval, EvalCell, EvalSpec};
use disco::play_data::{write_play_dataset, PlayArgs};
use disco::policy::{DiffusionPolicy, PolicyConfig, TrainConfig, Trainer};
use disco::rollout::{run_rollouts, CellSummary, DiffusionActor, RolloutConfig, RolloutSpec};
use disco_data::Dataset;
use disco_nn::{cpu_device, ConditionalUnet1DConfig};
use disco_sim::play::PlayConfig;
use disco_sim::{EarlyStop, Task};

/// A two-update policy on a two-episode play dataset in `tmp`: the run directory.
/// `obs_features` trains it on a subset of the observation (a policy of the wrong shape).
fn tiny_policy(tmp: &Path, obs_dim: usize) -> PathBuf {
    let data_dir = tmp.join("play");
    if !data_dir.exists() {
        let config = PlayConfig {
            skills_per_episode: 2,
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
    }
    let data = Dataset::open(&data_dir).unwrap();
    let unet = ConditionalUnet1DConfig::new(7, 2 * obs_dim)
        .with_down_dims(vec![16, 32])
        .with_diffusion_step_embed_dim(32)
        .with_kernel_size(3)
        .with_cond_predict_scale(true);
    let run = tmp.join(format!("run-{obs_dim}"));
    let train = TrainConfig::new()
        .with_steps(2)
        .with_batch_size(4)
        .with_seed(1);
    let policy = PolicyConfig::new(unet);
    let policy = if obs_dim == 32 {
        policy
    } else {
        policy.with_obs_features(vec!["observation.state".to_string()])
    };
    Trainer::new(&data, vec![0, 1], policy, train, &run, &cpu_device())
        .unwrap()
        .run()
        .unwrap();
    run
}

#[test]
fn a_trained_policy_rolls_out_reproducibly() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_policy(tmp.path(), 32);

    let mut cfg = RolloutConfig::new(Task::DrawerOpen, 3, 9);
    cfg.horizon = 24;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 3;
    cfg.record = true;
    let mut actor = DiffusionActor::new(
        DiffusionPolicy::load(&run, &cpu_device()).unwrap(),
        &Playtable::SPEC,
    )
    .unwrap();
    assert_eq!(actor.executed_steps, 8);
    let (a, rec_a) = run_rollouts(&mut actor, &cfg, |_| {}).unwrap();
    for (o, r) in a.iter().zip(&rec_a) {
        assert_eq!(r.len(), o.steps);
        assert!(r.action.iter().all(|v| v.is_finite()));
        // 8 actions per chunk from the "now" slot.
        assert_eq!(
            r.chunk[..o.steps.min(9)]
                .iter()
                .filter(|&&c| c == 0)
                .count(),
            o.steps.min(8)
        );
    }
    cfg.parallel_envs = 1;
    let (b, rec_b) = run_rollouts(&mut actor, &cfg, |_| {}).unwrap();
    assert_eq!(a, b, "outcomes do not depend on the batch width");
    assert_eq!(rec_a[2].action, rec_b[2].action);
}

#[test]
fn a_policy_of_the_wrong_shape_fails_before_any_rollout_naming_both() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_policy(tmp.path(), 8);
    let err = DiffusionActor::new(
        DiffusionPolicy::load(&run, &cpu_device()).unwrap(),
        &Playtable::SPEC,
    )
    .err()
    .expect("8-D observations do not fit");
    let msg = err.to_string();
    assert!(
        msg.contains("8-D observations") && msg.contains("32-D observations"),
        "{msg}"
    );
}

#[test]
fn eval_writes_one_cell_per_task_rule_and_seed_and_skips_finished_cells() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tiny_policy(tmp.path(), 32);
    let out = tmp.path().join("eval");
    let mut args = EvalSpec {
        early_stops: vec![EarlyStop::None],
        seeds: vec![3],
        rollouts: RolloutSpec::new(2, 12, 2).unwrap(),
        record: Some(tmp.path().join("rollouts")),
        ..EvalSpec::new(&run, vec![Task::DrawerOpen, Task::ButtonOn], &out)
    };
    run_eval(&args).unwrap();
    let file = out.join("drawer_open__none__seed3.json");
    let cell = EvalCell::read(&file).unwrap();
    assert_eq!(
        (cell.task.as_str(), cell.seed, cell.outcomes.len()),
        ("drawer_open", 3, 2)
    );
    assert_eq!(cell.label, "run-32");
    assert_eq!(cell.summary, CellSummary::from_outcomes(&cell.outcomes));
    assert!(out.join("button_on__none__seed3.json").is_file());
    // The recorded rollouts are a dataset: 2 episodes of 12 steps, one chunk id per frame.
    let rec = Dataset::open(tmp.path().join("rollouts/drawer_open__none__seed3")).unwrap();
    assert_eq!((rec.num_episodes(), rec.num_frames()), (2, 24));
    assert!(rec.spec().feature(disco::rollout::CHUNK_FEATURE).is_some());

    // A rerun skips finished cells: the file is not rewritten.
    let written = std::fs::metadata(&file).unwrap().modified().unwrap();
    run_eval(&args).unwrap();
    assert_eq!(
        std::fs::metadata(&file).unwrap().modified().unwrap(),
        written
    );

    // Other settings on the same files must be asked for explicitly.
    args.rollouts.episodes = 3;
    args.record = None;
    let err = run_eval(&args).unwrap_err().to_string();
    assert!(
        err.contains("--overwrite") && err.contains("drawer_open__none__seed3.json"),
        "{err}"
    );

    // One .json file takes exactly one cell.
    args.out = tmp.path().join("one.json");
    assert!(run_eval(&args).unwrap_err().to_string().contains("2 cells"));
}
