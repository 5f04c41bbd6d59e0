//! The rollout engine: metrics semantics, early stop, batching independence, recording.

use anyhow::Result;
use disco::env::{Environment, Playtable};
use disco::rollout::{
    run_rollouts, ActionSelector, CellSummary, ObsBatch, Policy, PolicyIo, RolloutConfig,
    StopReason,
};
use disco_sim::{EarlyStop, Event, Task, ACTION_DIM};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Pushes the door handle left with a proportional controller on the observed tool position
/// and door state: approach beside the handle, then sweep left.
struct DoorPusher {
    calls: usize,
    batch_sizes: Vec<usize>,
}

impl Policy for DoorPusher {
    fn io(&self) -> PolicyIo {
        PolicyIo::state(2, 4)
    }
    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        self.calls += 1;
        self.batch_sizes.push(rngs.len());
        for now in obs.newest() {
            let (tcp, door) = ([now[0], now[1], now[2]], now[8]);
            let handle_x = 0.04 - door;
            let beside = [handle_x + 0.045, 0.03, 0.555];
            let goal = if (tcp[0] - beside[0]).abs() < 0.01 && (tcp[1] - beside[1]).abs() < 0.01
                || tcp[1] > 0.0
            {
                [handle_x - 0.1, 0.03, 0.555]
            } else if tcp[1] < -0.05 {
                [beside[0], -0.06, 0.565]
            } else {
                beside
            };
            for _ in 0..4 {
                let mut a = [0.0; ACTION_DIM];
                for i in 0..3 {
                    a[i] = ((goal[i] - tcp[i]) / 0.02).clamp(-0.5, 0.5);
                }
                a[6] = -1.0;
                out.extend_from_slice(&a);
            }
        }
        Ok(())
    }
}

/// Random actions from each row's own noise stream.
struct Random;

impl Policy for Random {
    fn io(&self) -> PolicyIo {
        PolicyIo::state(1, 8)
    }
    fn predict_action_chunk(
        &mut self,
        _obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        for rng in rngs.iter_mut() {
            out.extend((0..8 * ACTION_DIM).map(|_| rng.random_range(-1.0f32..1.0)));
        }
        Ok(())
    }
}

#[test]
fn early_stop_cuts_strict_success_but_keeps_target_first() {
    let mut cfg = RolloutConfig::new(Task::DoorLeft, 4, 11);
    cfg.horizon = 150;
    cfg.parallel_envs = 4;
    let mut policy = DoorPusher {
        calls: 0,
        batch_sizes: vec![],
    };
    let (stopped, _) = run_rollouts(&mut policy, &cfg, |_| {}).unwrap();
    // One batched call per decision: all four environments in the first call.
    assert_eq!(policy.batch_sizes[0], 4);
    for o in &stopped {
        assert_eq!(
            o.first_event.as_ref().map(|f| f.event.as_ref()),
            Some(Event::DoorLeft.name()),
            "{o:?}"
        );
        assert!(o.target_first);
        assert_eq!(o.stop, StopReason::EarlyStop, "{o:?}");
        assert!(
            !o.success,
            "the midpoint (0.14) comes before success (Δ 0.15): {o:?}"
        );
    }
    cfg.early_stop = EarlyStop::None;
    let (full, _) = run_rollouts(
        &mut DoorPusher {
            calls: 0,
            batch_sizes: vec![],
        },
        &cfg,
        |_| {},
    )
    .unwrap();
    for o in &full {
        assert!(o.success && o.stop == StopReason::Success, "{o:?}");
        assert_eq!(o.steps, o.steps_to_success.unwrap());
    }
    let s = CellSummary::from_outcomes(&full);
    assert_eq!((s.strict_success, s.target_first_motion), (1.0, 1.0));
    assert_eq!(s.first_events.get("door_left"), Some(&1.0));
}

#[test]
fn results_do_not_depend_on_how_many_environments_run_together() {
    let mut cfg = RolloutConfig::new(Task::DrawerOpen, 6, 3);
    cfg.horizon = 40;
    cfg.early_stop = EarlyStop::None;
    cfg.parallel_envs = 1;
    let (one, _) = run_rollouts(&mut Random, &cfg, |_| {}).unwrap();
    cfg.parallel_envs = 4;
    let (four, _) = run_rollouts(&mut Random, &cfg, |_| {}).unwrap();
    assert_eq!(one, four);
    assert!(one
        .iter()
        .all(|o| o.steps == 40 && o.stop == StopReason::Horizon));
}

#[test]
fn recording_keeps_every_step_with_its_chunk() {
    let mut cfg = RolloutConfig::new(Task::DoorLeft, 2, 5);
    cfg.horizon = 30;
    cfg.early_stop = EarlyStop::None;
    cfg.record = true;
    let mut seen = 0;
    let (outcomes, recorded) = run_rollouts(
        &mut DoorPusher {
            calls: 0,
            batch_sizes: vec![],
        },
        &cfg,
        |_| seen += 1,
    )
    .unwrap();
    assert_eq!(seen, 2, "progress called once per episode");
    for (o, r) in outcomes.iter().zip(&recorded) {
        assert_eq!(o.episode, r.episode);
        assert_eq!(r.len(), o.steps);
        assert_eq!(r.action.len(), o.steps * ACTION_DIM);
        assert_eq!(r.obs.len(), o.steps * r.obs_dim);
        // Four actions per chunk, counted from 0.
        assert_eq!(
            r.chunk,
            (0..o.steps as u32).map(|t| t / 4).collect::<Vec<_>>()
        );
    }
}

/// Steps `episodes` playtable episodes of `cfg` by hand through an [`ActionSelector`] (each
/// row its episode's reset and policy-noise streams, as the engine derives them) and checks
/// every action against the engine's recording of the same episodes.
fn select_action_replays_the_engine(policy: impl Policy + Clone, cfg: &RolloutConfig) {
    let (outcomes, recorded) = run_rollouts(&mut policy.clone(), cfg, |_| {}).unwrap();
    let d = Playtable::SPEC.obs_dim();
    let episodes = cfg.episodes;
    let mut selector = ActionSelector::new(policy, d, ACTION_DIM).unwrap();
    let rngs = (0..episodes)
        .map(|e| disco_sim::rng_for(cfg.seed, 2 * e + 1))
        .collect();
    selector.reset(rngs, 0);
    let mut envs: Vec<Playtable> = (0..episodes)
        .map(|e| Playtable::reset(cfg.task, &mut disco_sim::rng_for(cfg.seed, 2 * e)))
        .collect();
    let steps = outcomes.iter().map(|o| o.steps).min().unwrap();
    let (mut obs, mut actions) = (vec![0.0; episodes as usize * d], Vec::new());
    for t in 0..steps {
        for (env, frame) in envs.iter().zip(obs.chunks_exact_mut(d)) {
            env.observe(frame);
        }
        actions.clear();
        selector.select_action(&obs, &mut actions).unwrap();
        for ((env, action), rec) in envs
            .iter_mut()
            .zip(actions.chunks_exact(ACTION_DIM))
            .zip(&recorded)
        {
            assert_eq!(action, rec.action(t), "episode {} step {t}", rec.episode);
            env.step(action).unwrap();
        }
    }
}

#[derive(Clone)]
struct Seeded;

impl Policy for Seeded {
    fn io(&self) -> PolicyIo {
        PolicyIo::state(2, 5)
    }
    /// Each row's actions: its noise plus its newest tool position (history-dependent).
    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        for (rng, now) in rngs.iter_mut().zip(obs.newest()) {
            out.extend((0..5 * ACTION_DIM).map(|i| rng.random_range(-0.5f32..0.5) + now[i % 3]));
        }
        Ok(())
    }
}

#[test]
fn select_action_steps_a_policy_as_the_rollout_engine_does() {
    let mut cfg = RolloutConfig::new(Task::DrawerOpen, 3, 4);
    cfg.horizon = 23;
    cfg.early_stop = EarlyStop::None;
    cfg.record = true;
    select_action_replays_the_engine(Seeded, &cfg);
    let mut selector = ActionSelector::new(Seeded, 32, ACTION_DIM).unwrap();
    let err = selector
        .select_action(&[0.0; 32], &mut Vec::new())
        .unwrap_err();
    assert!(err.to_string().contains("call reset first"), "{err}");
}

#[test]
fn reset_row_restarts_one_row_as_a_fresh_selector_would() {
    let frame = |t: usize| {
        (0..32)
            .map(|i| (t * 32 + i) as f32 * 0.01)
            .collect::<Vec<f32>>()
    };
    let rng = |e: u64| disco_sim::rng_for(9, 2 * e + 1);
    // Two rows run 3 steps; row 1 then restarts as episode 5 and runs 7 more beside row 0.
    let mut pair = ActionSelector::new(Seeded, 32, ACTION_DIM).unwrap();
    pair.reset(vec![rng(0), rng(1)], 0);
    let mut out = Vec::new();
    for t in 0..3 {
        pair.select_action(&[frame(t), frame(t + 50)].concat(), &mut out)
            .unwrap();
    }
    pair.reset_row(1, rng(5), 5).unwrap();
    let mut alone = ActionSelector::new(Seeded, 32, ACTION_DIM).unwrap();
    alone.reset(vec![rng(5)], 5);
    for t in 3..10 {
        out.clear();
        pair.select_action(&[frame(t), frame(t + 90)].concat(), &mut out)
            .unwrap();
        let mut single = Vec::new();
        alone.select_action(&frame(t + 90), &mut single).unwrap();
        assert_eq!(&out[ACTION_DIM..], &single[..], "step {t}");
    }
    let err = pair.reset_row(2, rng(6), 6).unwrap_err();
    assert!(
        err.to_string().contains("row 2 is out of range for 2 rows"),
        "{err}"
    );
}
