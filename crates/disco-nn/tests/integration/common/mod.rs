//! Shared helpers: the reference fixtures in `tests/fixtures/` and small tensor utilities.

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
use safetensors::tensor::{Dtype, SafeTensors};

/// `tests/fixtures/<name>` inside this crate: every file a test reads is committed with the
/// crate (`tests/fixtures/README.md` says where each comes from and how to regenerate it).
pub fn fixture_path(name: &str) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    assert!(
        path.is_file(),
        "missing test fixture {} (it is committed with the crate; see tests/fixtures/README.md)",
        path.display()
    );
    path
}

/// A fixture tensor as (shape, f32 values); I64 tensors are converted (they are small ints).
pub fn fixture(file: &str, key: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(fixture_path(file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(key).unwrap();
    let data = match view.dtype() {
        Dtype::F32 => view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        Dtype::I64 => view
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
            .collect(),
        other => panic!("fixture {key}: unexpected dtype {other:?}"),
    };
    (view.shape().to_vec(), data)
}

pub fn tensor<const D: usize>(shape: &[usize], data: Vec<f32>, device: &Device) -> Tensor<D> {
    let dims: [usize; D] = shape.try_into().unwrap();
    Tensor::from_data(TensorData::new(data, dims), device)
}

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec_as::<f32>().unwrap()
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Deterministic pseudo-random values in [-1, 1) (no RNG dependency needed for tests).
pub fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}
