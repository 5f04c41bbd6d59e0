//! Row-wise and element-wise kernels of the tape-free transformer path: LayerNorm over rows,
//! the erf GELU and softmax over rows, on plain f32 slices.
//!
//! Why not libm: burn-flex evaluates `exp` and `erf` one scalar libm call per element, which
//! took ~18 % of a DINOv2 forward (`results/performance.md`). The polynomial forms here are
//! branch-free, so the compiler vectorises every loop: `exp` is Cephes' `expf` (degree-6
//! polynomial after reducing by ln 2, ≤ 2 ulp), `erf` is Abramowitz & Stegun 7.1.26 (absolute
//! error ≤ 1.5e-7), the same form PyTorch's vectorised CPU `erf` uses. The build targets
//! baseline x86-64 (SSE2), so each kernel runs through [`vectorized`], which compiles it for
//! AVX-512 or AVX2 where the CPU has them.

use rayon::prelude::*;

/// 1.5 · 2²³: adding it to |v| < 2²² rounds v to the nearest integer, which then sits in the
/// low mantissa bits (no `round` call, which baseline x86-64 cannot vectorise).
const ROUNDING: f32 = 12_582_912.0;

/// `e^x`, for x clamped to [−87, 88] (so 2ⁿ stays a normal float: below −87 it returns
/// e^−87 ≈ 1.6e-38 rather than 0, which no sum here can tell apart).
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUNDING;
    let n = shifted - ROUNDING;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 0.166_666_65)
        * r
        + 0.5;
    let mantissa_n = shifted.to_bits() as i32 - ROUNDING.to_bits() as i32;
    let scale = f32::from_bits(((mantissa_n + 127) << 23) as u32);
    (p * r * r + r + 1.0) * scale
}

/// erf(x) by Abramowitz & Stegun 7.1.26.
#[inline(always)]
pub(super) fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152) * t + 1.421_413_8) * t - 0.284_496_74) * t
        + 0.254_829_6)
        * t;
    (1.0 - poly * exp(-a * a)).copysign(x)
}

/// `f()` compiled for AVX-512F or AVX2 + FMA when the CPU has them (checked once and cached
/// by std), for baseline x86-64 otherwise: `f` and the `#[inline(always)]` kernels it calls
/// are inlined into the feature-enabled function and vectorised there.
#[inline(always)]
pub(super) fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// `Σ f(v)`, in eight lanes (a plain `sum` is one sequential chain, which does not vectorise).
#[inline(always)]
fn sum_of(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for chunk in chunks {
        lanes.iter_mut().zip(chunk).for_each(|(l, &v)| *l += f(v));
    }
    lanes.iter().sum::<f32>() + rest.iter().map(|&v| f(v)).sum::<f32>()
}

/// The largest value, in eight lanes (a plain `fold(f32::max)` does not vectorise).
#[inline(always)]
fn max(values: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l = if v > *l { v } else { *l };
        }
    }
    lanes
        .into_iter()
        .chain(rest.iter().copied())
        .fold(f32::NEG_INFINITY, f32::max)
}

/// `Σ a ⊙ b` in eight lanes.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for ((l, x), y) in lanes.iter_mut().zip(x).zip(y) {
            *l += x * y;
        }
    }
    lanes.iter().sum::<f32>() + rest
}

/// `dy [rows, outputs] · weightᵀ` for a row-major `weight` `[inputs, outputs]` and a few rows:
/// each weight row is read once, front to back, for every row of `dy` (dot products), the
/// weight rows shared out over rayon's threads. For a handful of rows this beats a GEMM,
/// which would pack the whole transposed weight first.
pub(super) fn few_rows_times_transposed(dy: &[f32], weight: &[f32], outputs: usize) -> Vec<f32> {
    const BLOCK: usize = 64;
    let (rows, inputs) = (dy.len() / outputs, weight.len() / outputs);
    let mut transposed = vec![0.0; inputs * rows];
    transposed
        .par_chunks_mut(rows * BLOCK)
        .zip(weight.par_chunks(outputs * BLOCK))
        .for_each(|(t, w)| {
            vectorized(|| {
                for (t, w) in t.chunks_exact_mut(rows).zip(w.chunks_exact(outputs)) {
                    for (v, dy) in t.iter_mut().zip(dy.chunks_exact(outputs)) {
                        *v = dot(dy, w);
                    }
                }
            })
        });
    let mut out = vec![0.0; rows * inputs];
    for (j, column) in transposed.chunks_exact(rows).enumerate() {
        for (r, v) in column.iter().enumerate() {
            out[r * inputs + j] = *v;
        }
    }
    out
}

/// `v ← GELU(v + bias[column])` over rows of `bias.len()` values: the exact (erf) GELU,
/// `x/2 · (1 + erf(x/√2))`, DINOv2's `nn.GELU()`.
pub(super) fn bias_gelu(values: &mut [f32], bias: &[f32]) {
    vectorized(|| {
        for row in values.chunks_exact_mut(bias.len()) {
            for (v, b) in row.iter_mut().zip(bias) {
                let x = *v + b;
                *v = 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
            }
        }
    })
}

/// Each row of `cols` values replaced by `softmax(scale · row)`.
pub(super) fn softmax_rows(values: &mut [f32], cols: usize, scale: f32) {
    vectorized(|| {
        for row in values.chunks_exact_mut(cols) {
            let max = max(row);
            row.iter_mut().for_each(|v| *v = exp((*v - max) * scale));
            let inv = 1.0 / sum_of(row, |v| v);
            row.iter_mut().for_each(|v| *v *= inv);
        }
    })
}

/// Writes `row − mean(row)` into `centred` and returns `1/√(variance + ε)` (the biased
/// variance): the statistics LayerNorm's forward and backward share.
#[inline(always)]
fn centre(row: &[f32], epsilon: f32, centred: &mut [f32]) -> f32 {
    let n = row.len() as f32;
    let mean = sum_of(row, |v| v) / n;
    centred.iter_mut().zip(row).for_each(|(c, v)| *c = v - mean);
    1.0 / (sum_of(centred, |d| d * d) / n + epsilon).sqrt()
}

/// `out` = LayerNorm of each row of `x` (`gamma.len()` values), with the biased variance and
/// `epsilon` inside the root, as `torch.nn.LayerNorm`.
pub(super) fn layer_norm_rows(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    epsilon: f32,
    out: &mut [f32],
) {
    let width = gamma.len();
    assert!(
        x.len() == out.len() && x.len().is_multiple_of(width) && beta.len() == width,
        "layer norm shapes"
    );
    vectorized(|| {
        for (row, out) in x.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
            let inv = centre(row, epsilon, out);
            for ((o, g), b) in out.iter_mut().zip(gamma).zip(beta) {
                *o = *o * inv * g + b;
            }
        }
    })
}

/// `dx` of LayerNorm over rows of `x` (the forward's input, whose statistics are recomputed:
/// one pass, cheaper than storing them) for the output gradient `dy`:
/// `rstd · (g − mean(g) − x̂ · mean(g ⊙ x̂))` with `g = dy ⊙ γ`.
pub(super) fn layer_norm_backward_rows(
    x: &[f32],
    dy: &[f32],
    gamma: &[f32],
    epsilon: f32,
    dx: &mut [f32],
) {
    let width = gamma.len();
    assert!(
        x.len() == dy.len() && x.len() == dx.len() && x.len().is_multiple_of(width),
        "layer norm backward shapes"
    );
    vectorized(|| {
        for ((row, dy), dx) in x
            .chunks_exact(width)
            .zip(dy.chunks_exact(width))
            .zip(dx.chunks_exact_mut(width))
        {
            let n = width as f32;
            let rstd = centre(row, epsilon, dx);
            // dx holds x − mean; x̂ = (x − mean)·rstd.
            let (mut g_sum, mut gx_sum) = (0.0f32, 0.0f32);
            let mut lanes = [[0.0f32; 2]; 8];
            for (i, ((d, dy), g)) in dx.iter().zip(dy).zip(gamma).enumerate() {
                let g = dy * g;
                lanes[i % 8][0] += g;
                lanes[i % 8][1] += g * d * rstd;
            }
            for [a, b] in lanes {
                g_sum += a;
                gx_sum += b;
            }
            let (g_mean, gx_mean) = (g_sum / n, gx_sum / n);
            for ((d, dy), g) in dx.iter_mut().zip(dy).zip(gamma) {
                let x_hat = *d * rstd;
                *d = rstd * (dy * g - g_mean - x_hat * gx_mean);
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf by its Taylor series (|x| ≤ 3) or erfc's asymptotic series to x⁻⁶ (relative error
    /// ~1e-3 of erfc(3) ≈ 2e-5), in f64.
    fn erf_f64(x: f64) -> f64 {
        if x.abs() > 3.0 {
            let s = 1.0 / (2.0 * x * x);
            let series = 1.0 - s + 3.0 * s * s - 15.0 * s * s * s;
            let erfc = (-x * x).exp() / (x.abs() * std::f64::consts::PI.sqrt()) * series;
            return x.signum() * (1.0 - erfc);
        }
        let (mut term, mut sum) = (x, x);
        for n in 1..200 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm_over_its_range() {
        for i in -8700..8800 {
            let x = i as f32 * 0.01 + 0.003;
            let (got, want) = (exp(x), (x as f64).exp());
            let err = ((got as f64 - want) / want).abs();
            assert!(
                err < 2.5e-7,
                "exp({x}) = {got}, libm {want}: relative error {err}"
            );
        }
        assert!(exp(-1000.0) < 1e-37 && exp(-1000.0) >= 0.0);
    }

    #[test]
    fn erf_is_within_abramowitz_stegun_error() {
        for i in -600..=600 {
            let x = i as f32 * 0.01;
            let err = (erf(x) as f64 - erf_f64(x as f64)).abs();
            // 1.5e-7 of the formula plus f32 rounding of 1 − poly·e^(−x²) near x = 0.2.
            assert!(
                err < 5e-7,
                "erf({x}) = {}, want {}",
                erf(x),
                erf_f64(x as f64)
            );
        }
        assert_eq!(erf(0.0), 0.0);
    }

    #[test]
    fn gelu_adds_the_bias_per_column() {
        let mut v = vec![0.0, 1.0, -2.0, 3.0];
        bias_gelu(&mut v, &[1.0, -1.0]);
        let gelu = |x: f64| 0.5 * x * (1.0 + erf_f64(x / 2f64.sqrt()));
        for (got, x) in v.iter().zip([1.0, 0.0, -1.0, 2.0]) {
            assert!((*got as f64 - gelu(x)).abs() < 1e-6, "gelu({x}) = {got}");
        }
    }

    #[test]
    fn softmax_rows_sum_to_one_and_follow_the_scale() {
        let cols = 11;
        let mut v: Vec<f32> = (0..3 * cols)
            .map(|i| (i as f32 * 0.7).sin() * 40.0)
            .collect();
        let input = v.clone();
        softmax_rows(&mut v, cols, 0.125);
        for (row, x) in v.chunks(cols).zip(input.chunks(cols)) {
            let m = x.iter().fold(f64::MIN, |m, &a| m.max(a as f64));
            let z: f64 = x.iter().map(|&a| ((a as f64 - m) * 0.125).exp()).sum();
            for (p, a) in row.iter().zip(x) {
                let want = ((*a as f64 - m) * 0.125).exp() / z;
                assert!((*p as f64 - want).abs() < 1e-6, "{p} vs {want}");
            }
        }
    }

    #[test]
    fn layer_norm_backward_matches_finite_differences() {
        let gamma = [1.0f32, 2.0, 0.5, -1.0, 3.0, 0.7];
        let x: Vec<f32> = (0..12)
            .map(|i| ((i * 7) % 5) as f32 * 0.3 - 0.4 + i as f32 * 0.05)
            .collect();
        let dy: Vec<f32> = (0..12).map(|i| (i as f32 * 0.9).cos()).collect();
        let mut dx = vec![0.0; 12];
        layer_norm_backward_rows(&x, &dy, &gamma, 1e-5, &mut dx);
        // L = Σ dy ⊙ LN(x), differentiated numerically in f64.
        let loss = |x: &[f64]| -> f64 {
            x.chunks(6)
                .zip(dy.chunks(6))
                .map(|(row, dy)| {
                    let mean = row.iter().sum::<f64>() / 6.0;
                    let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 6.0;
                    row.iter()
                        .zip(dy)
                        .zip(&gamma)
                        .map(|((v, d), g)| (v - mean) / (var + 1e-5).sqrt() * *g as f64 * *d as f64)
                        .sum::<f64>()
                })
                .sum()
        };
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        for i in 0..12 {
            let (mut up, mut down) = (x64.clone(), x64.clone());
            up[i] += 1e-6;
            down[i] -= 1e-6;
            let numeric = (loss(&up) - loss(&down)) / 2e-6;
            assert!(
                (dx[i] as f64 - numeric).abs() < 1e-3,
                "dx[{i}] = {} vs {numeric}",
                dx[i]
            );
        }
    }

    #[test]
    fn few_rows_times_transposed_is_the_product() {
        let (rows, inputs, outputs) = (3, 130, 21);
        let dy: Vec<f32> = (0..rows * outputs)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let w: Vec<f32> = (0..inputs * outputs)
            .map(|i| (i as f32 * 0.11).cos())
            .collect();
        let got = few_rows_times_transposed(&dy, &w, outputs);
        for r in 0..rows {
            for j in 0..inputs {
                let want: f64 = (0..outputs)
                    .map(|o| dy[r * outputs + o] as f64 * w[j * outputs + o] as f64)
                    .sum();
                assert!((got[r * inputs + j] as f64 - want).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn layer_norm_matches_the_definition() {
        let (gamma, beta) = ([1.0, 2.0, 0.5, -1.0, 3.0], [0.0, 0.1, -0.2, 0.3, 0.0]);
        let x: Vec<f32> = (0..10).map(|i| 100.0 + (i * i) as f32 * 0.37).collect();
        let mut out = vec![0.0; 10];
        layer_norm_rows(&x, &gamma, &beta, 1e-6, &mut out);
        for (row, o) in x.chunks(5).zip(out.chunks(5)) {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / 5.0;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / 5.0;
            for c in 0..5 {
                let want =
                    (row[c] as f64 - mean) / (var + 1e-6).sqrt() * gamma[c] as f64 + beta[c] as f64;
                assert!((o[c] as f64 - want).abs() < 1e-4, "{} vs {want}", o[c]);
            }
        }
    }
}
