//! Physical behaviour of the playtable: determinism, joint limits, lights, friction-like joints,
//! action handling.

use disco_sim::env::{PlayTable, SimError};
use disco_sim::layout::{DOOR_RANGE, DRAWER_RANGE, SWITCH_RANGE};
use disco_sim::reset::{rng_for, sample_reset};
use disco_sim::skills::{plan, Extent};
use disco_sim::state::{BlockPose, ResetState, NEUTRAL_EULER};
use disco_sim::task::Task;
use rand::Rng;

fn base_reset() -> ResetState {
    ResetState {
        door: 0.0,
        drawer: 0.0,
        switch: 0.0,
        led: false,
        blocks: [
            BlockPose {
                pos: [0.05, -0.12, 0.46],
                yaw: 1.57,
            },
            BlockPose {
                pos: [0.23, -0.12, 0.46],
                yaw: 0.0,
            },
            BlockPose {
                pos: [-0.25, 0.10, 0.46],
                yaw: 1.57,
            },
        ],
        tcp_pos: [0.1, -0.22, 0.56],
        tcp_euler: NEUTRAL_EULER,
        gripper_open: true,
    }
}

/// Drives the target toward `goal` for `steps` control steps.
fn goto(env: &mut PlayTable, goal: [f32; 3], grip: f32, steps: usize, speed: f32) {
    for _ in 0..steps {
        let (t, _) = env.target();
        let mut a = [0.0f32; 7];
        for i in 0..3 {
            a[i] = ((goal[i] - t[i]) / 0.02).clamp(-speed, speed);
        }
        a[6] = grip;
        env.step(&a).unwrap();
    }
}

fn run_task(env: &mut PlayTable, task: Task, seed: u64) {
    let mut rng = rng_for(seed, 0);
    let mut script = plan(task, &env.snapshot(), Extent::Complete, &mut rng).expect("plannable");
    while let Some(a) = script.act(env.target(), &env.proprio(), &mut rng) {
        env.step(&a).unwrap();
    }
}

#[test]
fn same_seed_and_actions_give_bitwise_identical_states() {
    let reset = sample_reset(None, &mut rng_for(3, 0));
    let mut a = PlayTable::new(&reset);
    let mut b = PlayTable::new(&reset);
    let mut rng = rng_for(99, 0);
    for _ in 0..300 {
        let mut act = [0.0f32; 7];
        for v in act.iter_mut() {
            *v = rng.random_range(-1.0..1.0);
        }
        a.step(&act).unwrap();
        b.step(&act).unwrap();
        let (sa, sb) = (a.snapshot(), b.snapshot());
        assert_eq!(sa.scene.0.map(f32::to_bits), sb.scene.0.map(f32::to_bits));
        assert_eq!(
            sa.proprio.0.map(f32::to_bits),
            sb.proprio.0.map(f32::to_bits)
        );
        assert_eq!(sa.contacts, sb.contacts);
    }
    // A reset rebuilds the world: replaying on a reused env matches a fresh one.
    a.reset(&reset);
    let mut c = PlayTable::new(&reset);
    for _ in 0..50 {
        a.step(&[0.5, -0.3, 0.1, 0.0, 0.0, 0.2, -1.0]).unwrap();
        c.step(&[0.5, -0.3, 0.1, 0.0, 0.0, 0.2, -1.0]).unwrap();
    }
    assert_eq!(
        a.scene_obs().0.map(f32::to_bits),
        c.scene_obs().0.map(f32::to_bits)
    );
}

#[test]
fn pushing_past_a_joint_limit_does_not_exceed_it() {
    const TOL: f32 = 0.002;
    let mut env = PlayTable::new(&base_reset());
    // Door: shove the handle far beyond its left limit, recording the maximum.
    goto(&mut env, [0.09, -0.05, 0.57], -1.0, 40, 1.0);
    goto(&mut env, [0.09, 0.03, 0.555], -1.0, 20, 0.5);
    let mut max_door: f32 = 0.0;
    for _ in 0..60 {
        goto(&mut env, [-0.45, 0.03, 0.555], -1.0, 1, 0.8);
        max_door = max_door.max(env.door());
    }
    assert!(
        max_door > DOOR_RANGE.1 - 0.01,
        "door never reached its limit: {max_door}"
    );
    assert!(
        max_door <= DOOR_RANGE.1 + TOL,
        "door exceeded its limit: {max_door}"
    );

    // Drawer: grasp the handle and pull well past full extension.
    let mut env = PlayTable::new(&base_reset());
    goto(&mut env, [0.18, -0.205, 0.45], 1.0, 40, 1.0);
    goto(&mut env, [0.18, -0.205, 0.375], 1.0, 20, 0.5);
    goto(&mut env, [0.18, -0.205, 0.375], -1.0, 15, 0.5);
    let mut max_drawer: f32 = 0.0;
    for _ in 0..60 {
        goto(&mut env, [0.18, -0.45, 0.375], -1.0, 1, 0.6);
        max_drawer = max_drawer.max(env.drawer());
    }
    assert!(
        max_drawer > DRAWER_RANGE.1 - 0.01,
        "drawer never opened fully: {max_drawer}"
    );
    assert!(
        max_drawer <= DRAWER_RANGE.1 + TOL,
        "drawer exceeded its limit: {max_drawer}"
    );

    // Button: press down hard; the cap stops at 2 cm.
    let mut env = PlayTable::new(&base_reset());
    goto(&mut env, [-0.12, -0.12, 0.54], -1.0, 40, 1.0);
    let mut max_button: f32 = 0.0;
    for _ in 0..30 {
        goto(&mut env, [-0.12, -0.12, 0.40], -1.0, 1, 0.5);
        max_button = max_button.max(env.button());
    }
    assert!(
        max_button <= 0.02 + TOL,
        "button exceeded its limit: {max_button}"
    );

    // Switch: push up past the top of its rail.
    let mut env = PlayTable::new(&base_reset());
    run_task(&mut env, Task::SwitchOn, 1);
    let mut max_switch = env.switch();
    goto(&mut env, [0.30, 0.005, 0.50], -1.0, 20, 0.5);
    for _ in 0..40 {
        goto(&mut env, [0.30, 0.12, 0.70], -1.0, 1, 0.4);
        max_switch = max_switch.max(env.switch());
    }
    assert!(
        max_switch <= SWITCH_RANGE.1 + TOL,
        "switch exceeded its limit: {max_switch}"
    );
}

#[test]
fn led_toggles_once_per_press_and_bulb_follows_the_switch() {
    let mut env = PlayTable::new(&base_reset());
    assert_eq!(env.scene_obs().led(), 0.0);
    goto(&mut env, [-0.12, -0.12, 0.54], -1.0, 40, 1.0);
    goto(&mut env, [-0.12, -0.12, 0.45], -1.0, 30, 0.5);
    // Held down for 30 steps: one toggle only (edge-triggered).
    assert!(env.button() > 0.01);
    assert_eq!(env.scene_obs().led(), 1.0);
    goto(&mut env, [-0.12, -0.12, 0.54], -1.0, 30, 0.5);
    assert!(
        env.button() < 0.005,
        "button springs back, at {}",
        env.button()
    );
    assert_eq!(env.scene_obs().led(), 1.0);
    goto(&mut env, [-0.12, -0.12, 0.45], -1.0, 30, 0.5);
    assert_eq!(env.scene_obs().led(), 0.0, "second press turns the LED off");

    let mut env = PlayTable::new(&base_reset());
    assert_eq!(env.scene_obs().bulb(), 0.0);
    run_task(&mut env, Task::SwitchOn, 2);
    let s = env.scene_obs();
    assert!(
        s.switch() > 0.044 && s.bulb() == 1.0,
        "switch {} bulb {}",
        s.switch(),
        s.bulb()
    );
    run_task(&mut env, Task::SwitchOff, 3);
    let s = env.scene_obs();
    assert!(
        s.switch() < 0.044 && s.bulb() == 0.0,
        "switch {} bulb {}",
        s.switch(),
        s.bulb()
    );
}

#[test]
fn articulated_parts_stay_where_they_are_pushed() {
    let mut env = PlayTable::new(&base_reset());
    let mut rng = rng_for(5, 0);
    let mut script = plan(
        Task::DoorLeft,
        &env.snapshot(),
        Extent::Partial(0.5),
        &mut rng,
    )
    .unwrap();
    while let Some(a) = script.act(env.target(), &env.proprio(), &mut rng) {
        env.step(&a).unwrap();
    }
    let door = env.door();
    assert!(
        door > 0.08 && door < 0.2,
        "half push moved the door to {door}"
    );
    goto(&mut env, [0.2, -0.25, 0.58], 1.0, 60, 1.0);
    assert!(
        (env.door() - door).abs() < 1e-3,
        "door drifted from {door} to {}",
        env.door()
    );
}

#[test]
fn actions_are_clipped_and_non_finite_actions_rejected() {
    let mut a = PlayTable::new(&base_reset());
    let mut b = PlayTable::new(&base_reset());
    for _ in 0..10 {
        a.step(&[5.0, -3.0, 0.0, 0.0, 0.0, 9.0, 0.3]).unwrap();
        b.step(&[1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 1.0]).unwrap();
    }
    assert_eq!(
        a.scene_obs().0.map(f32::to_bits),
        b.scene_obs().0.map(f32::to_bits)
    );
    assert_eq!(
        a.proprio().0.map(f32::to_bits),
        b.proprio().0.map(f32::to_bits)
    );
    let before = a.proprio();
    let err = a
        .step(&[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 1.0])
        .unwrap_err();
    assert!(matches!(err, SimError::NonFiniteAction { index: 1, .. }));
    assert!(err.to_string().contains("index 1"));
    assert_eq!(
        a.proprio(),
        before,
        "a rejected action leaves the state untouched"
    );
}

#[test]
fn relative_actions_move_the_tool_by_calvins_scaling() {
    let mut env = PlayTable::new(&base_reset());
    let p0 = env.proprio().tcp_pos();
    for _ in 0..10 {
        env.step(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    // Ten steps of 0.5 × 0.02 m: the target is exactly 0.1 m away, the tool within 5 mm.
    assert!((env.target().0[0] - p0[0] - 0.1).abs() < 1e-5);
    for _ in 0..10 {
        env.step(&[0.0; 7].map(|_| 0.0)).unwrap();
    }
    let p1 = env.proprio().tcp_pos();
    assert!(
        (p1[0] - p0[0] - 0.1).abs() < 0.005,
        "moved {}",
        p1[0] - p0[0]
    );
    // Yaw: 0.05 rad per unit.
    let yaw0 = env.proprio().tcp_euler()[2];
    for _ in 0..10 {
        env.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]).unwrap();
    }
    for _ in 0..10 {
        env.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    let dyaw = env.proprio().tcp_euler()[2] - yaw0;
    assert!((dyaw - 0.5).abs() < 0.02, "yawed {dyaw}");
}

#[test]
fn tool_roll_is_continuous_across_pi() {
    // Roll the tool from just below π to just above it: the observation must pass through π
    // smoothly instead of jumping to −π (PyBullet's convention, deliberately not kept).
    let mut reset = base_reset();
    reset.tcp_euler = [3.0, NEUTRAL_EULER[1], NEUTRAL_EULER[2]];
    let mut env = PlayTable::new(&reset);
    let mut rolls = vec![env.proprio().0[3]];
    for _ in 0..20 {
        env.step(&[0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0]).unwrap();
        rolls.push(env.proprio().0[3]);
    }
    assert!(
        rolls[0] < std::f32::consts::PI && *rolls.last().unwrap() > std::f32::consts::PI + 0.1,
        "{rolls:?}"
    );
    for w in rolls.windows(2) {
        assert!((w[1] - w[0]).abs() < 0.2, "roll jumped: {rolls:?}");
    }
}
