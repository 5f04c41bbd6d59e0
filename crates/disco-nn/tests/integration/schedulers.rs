//! Noise schedule and DDPM/DDIM against the reference values and diffusers' trajectory.

use crate::common;

use burn::tensor::Device;
use common::*;
use disco_nn::{DdimConfig, DdpmConfig, NoiseSchedule};

/// The two comma-separated lists of `tests/fixtures/schedule_values.txt`, in file order.
fn reference_lists() -> (Vec<f32>, Vec<f32>) {
    let text = std::fs::read_to_string(fixture_path("schedule_values.txt")).unwrap();
    let lists: Vec<Vec<f32>> = text
        .lines()
        .filter(|l| !l.trim_end().ends_with(':'))
        .map(|l| l.split(',').map(|v| v.trim().parse().unwrap()).collect())
        .collect();
    assert_eq!(lists.len(), 2);
    (lists[0].clone(), lists[1].clone())
}

#[test]
fn betas_and_alphas_cumprod_match_reference_bit_for_bit() {
    let (betas, acp) = reference_lists();
    let s = NoiseSchedule::squaredcos_cap_v2(100);
    assert_eq!(betas.len(), 100);
    // %.8e has 9 significant digits, which round-trips f32 exactly.
    assert_eq!(s.betas(), &betas[..]);
    assert_eq!(s.alphas_cumprod(), &acp[..]);
    assert_eq!(s.betas()[99], 0.999);
    assert_eq!(s.alphas()[0], 1.0 - betas[0]);
}

#[test]
fn inference_timesteps_use_leading_spacing() {
    let ddim = |n| DdimConfig::new().init(n).timesteps().to_vec();
    assert_eq!(ddim(8), vec![84, 72, 60, 48, 36, 24, 12, 0]);
    assert_eq!(ddim(10), vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
    assert_eq!(ddim(16), (0..16).rev().map(|i| i * 6).collect::<Vec<_>>());
    assert_eq!(ddim(4), vec![75, 50, 25, 0]);
    assert_eq!(
        DdimConfig::new().with_steps_offset(1).init(4).timesteps(),
        &[76, 51, 26, 1]
    );
    let ddpm = DdpmConfig::new().init(100);
    assert_eq!(ddpm.timesteps(), &(0..100).rev().collect::<Vec<_>>()[..]);
}

#[test]
fn ddim8_reproduces_the_diffusers_trajectory() {
    let device = Device::flex();
    let (ts_shape, ts) = fixture("ddim8_io.safetensors", "timesteps");
    let (eps_shape, eps) = fixture("ddim8_io.safetensors", "eps");
    let (traj_shape, traj) = fixture("ddim8_io.safetensors", "traj");
    let (x_shape, x_t) = fixture("ddim8_io.safetensors", "x_T");
    let scheduler = DdimConfig::new().init(8);
    let ours: Vec<f32> = scheduler.timesteps().iter().map(|&t| t as f32).collect();
    assert_eq!(ours, ts, "timesteps {ts_shape:?}");
    let chunk = x_t.len();
    assert_eq!(eps_shape[0], 8);
    assert_eq!(traj_shape[0], 9);
    assert_eq!(&traj[..chunk], &x_t[..]);

    let mut x = tensor::<3>(&x_shape, x_t.clone(), &device);
    let mut worst = 0.0f32;
    for (i, &t) in scheduler.timesteps().iter().enumerate() {
        let e = tensor::<3>(&x_shape, eps[i * chunk..(i + 1) * chunk].to_vec(), &device);
        x = scheduler.step(e, t, x);
        let expected = &traj[(i + 1) * chunk..(i + 2) * chunk];
        let err = max_abs_diff(&values(x.clone()), expected);
        worst = worst.max(err);
        // Re-anchor on the reference so the per-step error is measured, not accumulated.
        x = tensor::<3>(&x_shape, expected.to_vec(), &device);
    }
    println!("DDIM-8 vs diffusers: max abs error per step {worst:e}");
    assert!(worst <= 2e-6, "DDIM step error {worst}");

    // And the whole chain without re-anchoring.
    let mut x = tensor::<3>(&x_shape, x_t, &device);
    for (i, &t) in scheduler.timesteps().iter().enumerate() {
        x = scheduler.step(
            tensor::<3>(&x_shape, eps[i * chunk..(i + 1) * chunk].to_vec(), &device),
            t,
            x,
        );
    }
    let err = max_abs_diff(&values(x), &traj[8 * chunk..]);
    println!("DDIM-8 vs diffusers: final sample max abs error {err:e}");
    assert!(err <= 1e-5, "DDIM chain error {err}");
}

#[test]
fn ddim_round_trip_on_a_known_epsilon_recovers_x0() {
    let device = Device::flex();
    let shape = [3, 16, 7];
    let n: usize = shape.iter().product();
    let x0_vals: Vec<f32> = pseudo_random(n, 1).iter().map(|v| 0.9 * v).collect();
    let eps_vals = pseudo_random(n, 2);
    for steps in [1, 4, 8, 10, 16] {
        let scheduler = DdimConfig::new().init(steps);
        let x0 = tensor::<3>(&shape, x0_vals.clone(), &device);
        let eps = tensor::<3>(&shape, eps_vals.clone(), &device);
        let t0 = scheduler.timesteps()[0];
        let mut x = scheduler
            .schedule()
            .add_noise(x0.clone(), eps.clone(), &[t0; 3]);
        for (i, &t) in scheduler.timesteps().iter().enumerate() {
            x = scheduler.step(eps.clone(), t, x);
            // Each step lands exactly on the forward process at the next timestep.
            if let Some(&next) = scheduler.timesteps().get(i + 1) {
                let expected = scheduler
                    .schedule()
                    .add_noise(x0.clone(), eps.clone(), &[next; 3]);
                let err = max_abs_diff(&values(x.clone()), &values(expected));
                assert!(err < 1e-5, "{steps} steps, t={t}: {err}");
            }
        }
        let err = max_abs_diff(&values(x), &x0_vals);
        assert!(err < 1e-5, "{steps} steps: final x0 error {err}");
    }
}

#[test]
fn ddim_direction_uses_the_unclipped_epsilon() {
    // x_t far outside the clip range: x0 is clamped, the direction term is not recomputed.
    let device = Device::flex();
    let scheduler = DdimConfig::new().init(10);
    let acp = scheduler.schedule().alphas_cumprod();
    let (x, e) = (5.0f32, 0.3f32);
    let out = scheduler.step(
        tensor::<1>(&[1], vec![e], &device),
        50,
        tensor::<1>(&[1], vec![x], &device),
    );
    let (a_t, a_prev) = (acp[50], acp[40]);
    let x0 = ((x - (1.0 - a_t).sqrt() * e) / a_t.sqrt()).clamp(-1.0, 1.0);
    assert_eq!(x0, 1.0);
    let expected = a_prev.sqrt() * x0 + (1.0 - a_prev).sqrt() * e;
    assert!((values(out)[0] - expected).abs() < 1e-6);
}

#[test]
fn ddpm_step_is_the_posterior_mean_plus_fixed_small_noise() {
    let device = Device::flex();
    let scheduler = DdpmConfig::new().init(100);
    let s = scheduler.schedule();
    let (x, e, z) = (0.4f32, -0.2f32, 0.7f32);
    let t = 37;
    let one = |v| tensor::<1>(&[1], vec![v], &device);
    let mean = values(scheduler.step(one(e), t, one(x), None))[0];
    let noisy = values(scheduler.step(one(e), t, one(x), Some(one(z))))[0];
    // Reference formulas in f64 (0.11.1 form with β_t and α_t, equal at 100 steps).
    let (a_t, a_prev) = (
        f64::from(s.alphas_cumprod()[t]),
        f64::from(s.alphas_cumprod()[t - 1]),
    );
    let beta = f64::from(s.betas()[t]);
    let x0 = ((f64::from(x) - (1.0 - a_t).sqrt() * f64::from(e)) / a_t.sqrt()).clamp(-1.0, 1.0);
    let mu = a_prev.sqrt() * beta / (1.0 - a_t) * x0
        + (1.0 - beta).sqrt() * (1.0 - a_prev) / (1.0 - a_t) * f64::from(x);
    let sigma = ((1.0 - a_prev) / (1.0 - a_t) * beta).sqrt();
    assert!((f64::from(mean) - mu).abs() < 1e-5, "{mean} vs {mu}");
    assert!((f64::from(noisy) - (mu + sigma * f64::from(z))).abs() < 1e-5);
    // The last step adds no noise and returns the clipped x0.
    let last = values(scheduler.step(one(e), 0, one(x), Some(one(z))))[0];
    let a0 = s.alphas_cumprod()[0];
    assert!((last - ((x - (1.0 - a0).sqrt() * e) / a0.sqrt())).abs() < 1e-6);
}

#[test]
fn add_noise_uses_one_timestep_per_batch_element() {
    let device = Device::flex();
    let s = NoiseSchedule::squaredcos_cap_v2(100);
    let x0 = tensor::<3>(&[2, 1, 2], vec![1.0, -1.0, 0.5, 0.25], &device);
    let eps = tensor::<3>(&[2, 1, 2], vec![0.1, 0.2, -0.3, 0.4], &device);
    let out = values(s.add_noise(x0, eps, &[0, 99]));
    let acp = s.alphas_cumprod();
    let f = |a: f32, x: f32, e: f32| a.sqrt() * x + (1.0 - a).sqrt() * e;
    let expected = [
        f(acp[0], 1.0, 0.1),
        f(acp[0], -1.0, 0.2),
        f(acp[99], 0.5, -0.3),
        f(acp[99], 0.25, 0.4),
    ];
    assert!(max_abs_diff(&out, &expected) < 1e-7);
}
