//! The DynaGuide score on tensors, differentiable in the prediction.

use burn::tensor::Tensor;
use disco_nn::burn;

/// Squared distances are clamped to at least this before the square root: `‖·‖` has no
/// derivative at 0, and a prediction that hits a target exactly would otherwise make the
/// guidance gradient NaN. Below the clamp the distance's gradient is 0, the subgradient at the
/// minimum. (1e-12 is far below any distance between two f32 predictions that differ at all.)
pub const MIN_SQUARED_DISTANCE: f32 = 1e-12;

/// `G` per row of `z_hat` (`[B, S]` predictions, flattened): `LSE_i(−‖z_i⁺ − ẑ‖₂/α)` over
/// the rows of `positives` (`[N, S]`), minus the same over `negatives` when given.
///
/// Un-squared Euclidean distances over the whole flattened prediction, as the reference's
/// `torch.cdist(p=2)`; no α prefactor and no annealing. Rows are independent: row `b` of the
/// result depends on row `b` of `z_hat` only. The targets must be on `z_hat`'s device.
pub fn score(
    z_hat: Tensor<2>,
    positives: Tensor<2>,
    negatives: Option<Tensor<2>>,
    alpha: f32,
) -> Tensor<1> {
    let g = soft_nearest(z_hat.clone(), positives, alpha);
    match negatives {
        Some(n) => g - soft_nearest(z_hat, n, alpha),
        None => g,
    }
}

/// `LSE_i(−‖z_i − ẑ_b‖/α)` per row `b`: `[B]`.
fn soft_nearest(z_hat: Tensor<2>, targets: Tensor<2>, alpha: f32) -> Tensor<1> {
    let diff = z_hat.unsqueeze_dim::<3>(1) - targets.unsqueeze_dim::<3>(0); // [B, N, S]
    let d = diff
        .square()
        .sum_dim(2)
        .clamp_min(MIN_SQUARED_DISTANCE)
        .sqrt()
        .squeeze_dim::<2>(2); // [B, N]
    log_sum_exp(d.div_scalar(-alpha))
}

/// `log Σ_i exp(x_bi)` per row, shifted by the row maximum so it cannot overflow. The shift
/// is detached: it cancels exactly in the value, so it needs no gradient path.
fn log_sum_exp(x: Tensor<2>) -> Tensor<1> {
    let m = x.clone().max_dim(1).detach(); // [B, 1]
    ((x - m.clone()).exp().sum_dim(1).log() + m).squeeze_dim::<1>(1)
}
