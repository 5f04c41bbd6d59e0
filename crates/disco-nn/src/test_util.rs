//! Comparisons shared by the unit tests of the channels-last layers and the fused ops.

use burn::module::Param;
use burn::tensor::{Tensor, TensorData};

use crate::keys::{KeyMapper, KeyedModule, Layout};

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec_as::<f32>().unwrap()
}

/// Every element within `tolerance` of the reference, relative to `1 + |reference|`.
pub fn assert_close_to(what: &str, ours: Vec<f32>, reference: Vec<f32>, tolerance: f32) {
    assert_eq!(ours.len(), reference.len(), "{what}: sizes");
    let worst = ours
        .iter()
        .zip(&reference)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0f32, f32::max);
    assert!(worst < tolerance, "{what}: max relative difference {worst}");
}

/// [`assert_close_to`] at 1e-5, the fused and channels-last layers' bound.
pub fn assert_close(what: &str, ours: Vec<f32>, reference: Vec<f32>) {
    assert_close_to(what, ours, reference, 1e-5);
}

/// A fixed projection of `y` to a scalar, so every output element's gradient matters.
pub fn project<const D: usize>(y: Tensor<D>) -> Tensor<1> {
    let n = y.shape().num_elements();
    let w: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0).collect();
    let w = Tensor::<D>::from_data(TensorData::new(w, y.dims()), &y.device());
    (y * w).sum()
}

/// Asserts `ours` equals `reference` (at [`assert_close`]'s 1e-5) and that both send `x` the
/// same gradient through [`project`]; returns both gradient sets for the parameters' checks.
pub fn assert_same_output_and_input_gradient<const D: usize, const E: usize>(
    x: &Tensor<D>,
    ours: Tensor<E>,
    reference: Tensor<E>,
) -> (burn::tensor::Gradients, burn::tensor::Gradients) {
    assert_eq!(ours.dims(), reference.dims(), "output shapes");
    assert_close("output", values(ours.clone()), values(reference.clone()));
    let (g_ours, g_ref) = (project(ours).backward(), project(reference).backward());
    assert_close(
        "input gradient",
        values(x.grad(&g_ours).expect("our input gradient")),
        values(x.grad(&g_ref).expect("the reference's input gradient")),
    );
    (g_ours, g_ref)
}

/// Every parameter's gradient in `grads`, with its key, in key order (parameters without one
/// are left out).
pub fn keyed_gradients<M: KeyedModule + Clone>(
    module: &M,
    grads: &burn::tensor::Gradients,
) -> Vec<(String, Vec<f32>)> {
    struct Collect<'a> {
        grads: &'a burn::tensor::Gradients,
        found: Vec<(String, Vec<f32>)>,
    }
    impl KeyMapper for Collect<'_> {
        fn map<const D: usize>(
            &mut self,
            key: &str,
            _: Layout,
            param: Param<Tensor<D>>,
        ) -> Param<Tensor<D>> {
            if let Some(g) = param.val().grad(self.grads) {
                self.found.push((key.to_string(), values(g)));
            }
            param
        }
    }
    let mut collect = Collect {
        grads,
        found: Vec::new(),
    };
    let _ = module.clone().map_keys("", &mut collect);
    collect.found
}
