//! Mish, `x · tanh(softplus(x))`, with one exponential instead of three transcendentals.
//!
//! burn's `mish` evaluates `log1p`, `expm1` and `tanh` per element through scalar libm calls;
//! in a profile of the U-Net's DDIM sampling they were about a quarter of the time. Since
//! `tanh(ln(1 + eˣ)) = n / (n + 2)` with `n = eˣ(eˣ + 2)`, one exponential suffices. Above
//! x = 20 the ratio is 1 to f32 precision, so the exponent is clamped there to keep `n` finite;
//! for very negative x, `n / (n + 2) ≈ eˣ` has no cancellation.

use burn::tensor::Tensor;

/// Above this argument Mish is the identity to f32 precision; the exponential is clamped here
/// so `n = eˣ(eˣ + 2)` stays finite.
pub(crate) const MISH_CLAMP: f32 = 20.0;

/// Mish of every element (differentiable: plain tensor ops).
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(MISH_CLAMP).exp();
    let n = e.clone() * e.add_scalar(2.0);
    x * n.clone() / n.add_scalar(2.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn equals_burns_mish_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        let xs: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.075).collect(); // -30 … 30
        let n = xs.len();
        let x = Tensor::<1>::from_data(TensorData::new(xs, [n]), &device).require_grad();
        let ours = mish(x.clone());
        let reference = burn::tensor::activation::mish(x.clone());
        let (a, b) = (
            ours.clone().into_data().try_into_vec_as::<f32>().unwrap(),
            reference
                .clone()
                .into_data()
                .try_into_vec_as::<f32>()
                .unwrap(),
        );
        for (i, (p, q)) in a.iter().zip(&b).enumerate() {
            assert!(
                (p - q).abs() <= 2e-6 * (1.0 + q.abs()),
                "x #{i}: {p} vs {q}"
            );
        }
        let (ga, gb) = (ours.sum().backward(), reference.sum().backward());
        let ga = x
            .grad(&ga)
            .unwrap()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        let gb = x
            .grad(&gb)
            .unwrap()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        for (i, (p, q)) in ga.iter().zip(&gb).enumerate() {
            assert!(
                (p - q).abs() <= 1e-5 * (1.0 + q.abs()),
                "gradient at x #{i}: {p} vs {q}"
            );
        }
    }
}
