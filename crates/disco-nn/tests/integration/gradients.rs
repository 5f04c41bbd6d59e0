//! The U-Net's gradient w.r.t. its noisy-sample input (what DynaGuide steers with) matches
//! central finite differences.

use crate::common;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use common::*;
use disco_nn::{ConditionalUnet1D, ConditionalUnet1DConfig};

const SHAPE: [usize; 3] = [2, 8, 3];

fn tiny(device: &Device) -> ConditionalUnet1D {
    device.seed(3);
    ConditionalUnet1DConfig::new(3, 5)
        .with_diffusion_step_embed_dim(8)
        .with_down_dims(vec![8, 16])
        .with_kernel_size(3)
        .with_n_groups(4)
        .with_cond_predict_scale(true)
        .init(device)
}

/// L(x) = Σ w ⊙ unet(x): a fixed random projection, so every output element matters.
fn loss(model: &ConditionalUnet1D, x: Tensor<3>, device: &Device) -> Tensor<1> {
    let n: usize = SHAPE.iter().product();
    let w = tensor::<3>(&SHAPE, pseudo_random(n, 11), device);
    let t = Tensor::<1>::from_data([10.0f32, 70.0], device);
    let g = tensor::<2>(&[2, 5], pseudo_random(10, 12), device);
    (model.forward(x, t, Some(g)) * w).sum()
}

fn check(model: &ConditionalUnet1D, grad_device: &Device) {
    let plain = Device::flex();
    let n: usize = SHAPE.iter().product();
    let x0 = pseudo_random(n, 13);
    let x = tensor::<3>(&SHAPE, x0.clone(), grad_device).require_grad();
    let grads = loss(model, x.clone(), grad_device).backward();
    let dx = values(x.grad(&grads).expect("input gradient"));

    // Finite differences on the tape-free model (f32: eps 1e-2 balances rounding and curvature).
    let eval = model.valid();
    let f = |v: Vec<f32>| values(loss(&eval, tensor::<3>(&SHAPE, v, &plain), &plain))[0] as f64;
    let eps = 1e-2f32;
    let mut worst = 0.0f64;
    for i in (0..n).step_by(5) {
        let (mut up, mut down) = (x0.clone(), x0.clone());
        up[i] += eps;
        down[i] -= eps;
        let fd = (f(up) - f(down)) / (2.0 * eps as f64);
        let err = (fd - dx[i] as f64).abs() / (1.0 + fd.abs());
        worst = worst.max(err);
    }
    // And one directional derivative along a random direction (less noisy than single entries).
    let v = pseudo_random(n, 14);
    let shifted = |s: f32| {
        x0.iter()
            .zip(&v)
            .map(|(a, b)| a + s * b)
            .collect::<Vec<_>>()
    };
    let fd = (f(shifted(eps)) - f(shifted(-eps))) / (2.0 * eps as f64);
    let analytic: f64 = dx
        .iter()
        .zip(&v)
        .map(|(g, b)| (*g as f64) * (*b as f64))
        .sum();
    let dir_err = (fd - analytic).abs() / (1.0 + analytic.abs());
    println!(
        "input gradient vs central FD: worst entry rel err {worst:e}, directional {dir_err:e}"
    );
    assert!(worst < 2e-2, "entry-wise gradient error {worst}");
    assert!(
        dir_err < 1e-2,
        "directional gradient error {dir_err} (fd {fd}, analytic {analytic})"
    );
}

#[test]
fn input_gradient_matches_finite_differences_on_an_autodiff_model() {
    let device = Device::flex().autodiff();
    check(&tiny(&device), &device);
}

#[test]
fn input_gradient_flows_through_a_tape_free_model() {
    // DynaGuide's path: constant (valid) weights, autodiff only on the input.
    let device = Device::flex().autodiff();
    let model = tiny(&device).valid();
    check(&model, &device);
}
