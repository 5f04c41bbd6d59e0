//! The central-difference check of DynaGuide's ∇_a G that the state and the image dynamics
//! models' tests share.

/// Asserts that `grad`, the analytic gradient of `total` at `x`, matches central differences
/// along the gradient itself and along each of `random` (normalised here), with h = 2e-2 in
/// f32 through the whole model and the bound 1e-3 of |∇G|. The error is relative to the
/// gradient's norm, so a direction nearly orthogonal to it is not judged on a near-zero
/// denominator.
pub fn assert_matches_central_differences(
    x: &[f32],
    grad: &[f32],
    total: impl Fn(&[f32]) -> f64,
    random: Vec<Vec<f32>>,
) {
    let unit = |v: &[f32]| -> Vec<f32> {
        let n = v.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        v.iter().map(|a| (*a as f64 / n) as f32).collect()
    };
    let norm = grad.iter().map(|g| (*g as f64).powi(2)).sum::<f64>().sqrt();
    let directions = std::iter::once(unit(grad)).chain(random.iter().map(|r| unit(r)));
    let h = 2e-2f32;
    for (k, dir) in directions.enumerate() {
        let shifted = |s: f32| -> Vec<f32> { x.iter().zip(&dir).map(|(a, d)| a + s * d).collect() };
        let fd = (total(&shifted(h)) - total(&shifted(-h))) / (2.0 * h as f64);
        let analytic: f64 = grad
            .iter()
            .zip(&dir)
            .map(|(g, d)| *g as f64 * *d as f64)
            .sum();
        let err = (fd - analytic).abs() / norm;
        eprintln!("direction {k}: finite difference {fd:.6e}, analytic {analytic:.6e}, error {err:.2e} of |∇G| = {norm:.3e}");
        assert!(err < 1e-3, "direction {k}: {fd} vs {analytic}");
    }
}
