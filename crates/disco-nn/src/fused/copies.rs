//! Convolution kernels copied once into the layout batch-1 sampling reads them in: strips of
//! 16 columns ([`super::strips`]), f32 or bf16, and a bf16 kernel's values widened to f32 for
//! every other product.
//!
//! Why: at batch 1 the U-Net's products have 16, 8 or 4 rows against kernels up to
//! `[5·1024, 1024]`. Read in place, a narrow block of columns is one 4 KiB-strided row after
//! another — a pattern the prefetchers cannot follow — and the paper preset's DDIM-10 chunk
//! took 284–288 ms; with each kernel copied once into contiguous column blocks it took
//! 185–200 ms (`results/policy.md`, then 64-column panels through gemm), and strips with a
//! software prefetch took it further (`results/performance.md`, "bf16 kernels").
//!
//! The copies live in a process-wide registry keyed by the kernel's storage. An entry holds a
//! clone of the kernel tensor, so its storage stays shared: Flex writes to shared storage by
//! copying (copy on write), so a kernel that is changed — by an optimiser step, say — gets new
//! storage and no longer matches its entry, and can never be read stale. Entries whose kernel
//! nobody else holds any more are dropped on the next lookup. Only the tape-free device uses
//! the strips (sampling); training keeps the plain path.

use std::any::Any;
use std::sync::{Arc, Mutex};

use burn::tensor::{bf16, DType, TensorData};
use burn_flex::FlexTensor;

use super::contiguous;
use super::strips::to_strips;

/// f32 kernels with fewer elements (4 MiB) are read fast enough in place; the cpu preset's
/// largest, `[5·256, 256]`, stays below this. (bf16 kernels take the strips at every size:
/// they are read through a copy either way.)
pub(super) const MIN_STRIP_KERNEL: usize = 1 << 20;

/// Which copy of a kernel an entry holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Form {
    /// Strips of [`super::strips::STRIP`] columns (f32 or bf16 bits, as the kernel).
    Strips,
    /// A bf16 kernel's values as f32, in the kernel's own layout.
    Widened,
}

struct Entry {
    source: FlexTensor,
    form: Form,
    copy: Arc<dyn Any + Send + Sync>,
}

static REGISTRY: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

fn same_storage(a: &FlexTensor, b: &FlexTensor) -> bool {
    Arc::ptr_eq(&a.data_arc(), &b.data_arc()) && a.layout() == b.layout()
}

/// `weight`'s copy in `form`, made by `make` on first use.
fn copy_of<T: Any + Send + Sync>(
    weight: &FlexTensor,
    form: Form,
    make: impl FnOnce() -> T,
) -> Arc<T> {
    let mut registry = REGISTRY.lock().unwrap_or_else(|e| e.into_inner());
    // Held only by the entry (and the temporary `data_arc` clone): the model is gone.
    registry.retain(|e| Arc::strong_count(&e.source.data_arc()) > 2);
    if let Some(entry) = registry
        .iter()
        .find(|e| e.form == form && same_storage(&e.source, weight))
    {
        return entry
            .copy
            .clone()
            .downcast()
            .expect("one type per form and dtype");
    }
    let copy = Arc::new(make());
    registry.push(Entry {
        source: weight.clone(),
        form,
        copy: copy.clone(),
    });
    copy
}

/// The f32 `weight` viewed as `[rows, cols]` (row-major) in strips ([`to_strips`]).
pub(super) fn f32_strips(weight: &FlexTensor, rows: usize, cols: usize) -> Arc<Vec<f32>> {
    copy_of(weight, Form::Strips, || {
        let kernel = contiguous(weight);
        to_strips(kernel.as_slice::<f32>().expect("contiguous"), rows, cols)
    })
}

/// The bf16 `weight` viewed as `[rows, cols]` in strips of its bits ([`to_strips`]).
pub(super) fn bf16_strips(weight: &FlexTensor, rows: usize, cols: usize) -> Arc<Vec<u16>> {
    copy_of(weight, Form::Strips, || {
        to_strips(&bf16_bits(weight), rows, cols)
    })
}

/// The bf16 `weight`'s values as an f32 tensor of its shape (exact: every bf16 is an f32).
pub(super) fn widened(weight: &FlexTensor) -> FlexTensor {
    let copy = copy_of(weight, Form::Widened, || {
        let values = bf16_bits(weight)
            .into_iter()
            .map(|b| f32::from_bits(u32::from(b) << 16))
            .collect::<Vec<_>>();
        FlexTensor::from_data(TensorData::new(values, weight.layout().shape().clone()))
    });
    (*copy).clone()
}

/// A bf16 tensor's values as raw bits, in row-major order.
fn bf16_bits(weight: &FlexTensor) -> Vec<u16> {
    assert_eq!(weight.dtype(), DType::BF16, "a bf16 kernel");
    let kernel = if weight.as_slice::<bf16>().is_some() {
        weight.clone()
    } else {
        weight.to_contiguous()
    };
    let values = kernel.as_slice::<bf16>().expect("contiguous");
    values.iter().map(|v| v.to_bits()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::strips::STRIP;

    /// A kernel whose values change gets new storage (copy on write, because the registry
    /// shares it), so the registry builds new strips instead of returning the old ones.
    #[test]
    fn a_changed_kernel_is_never_served_stale_strips() {
        let kernel = FlexTensor::from_data(TensorData::new(vec![1.0f32; 4 * 70], [4, 70]));
        let first = f32_strips(&kernel, 4, 70);
        assert!(first[..4 * STRIP].iter().all(|&v| v == 1.0));
        assert!(Arc::ptr_eq(&first, &f32_strips(&kernel, 4, 70)), "reused");
        let mut changed = kernel.clone();
        changed.storage_mut::<f32>()[0] = 5.0;
        let second = f32_strips(&changed, 4, 70);
        assert_eq!(second[0], 5.0);
        assert_eq!(first[0], 1.0);
        drop(kernel);
        drop(changed);
        // Both kernels are gone: the next lookup drops their entries.
        let other = FlexTensor::from_data(TensorData::new(vec![2.0f32; 4 * 70], [4, 70]));
        f32_strips(&other, 4, 70);
        let registry = REGISTRY.lock().unwrap();
        assert!(registry.iter().all(|e| {
            let copy = e.copy.clone().downcast::<Vec<f32>>();
            copy.map_or(true, |c| {
                !Arc::ptr_eq(&c, &first) && !Arc::ptr_eq(&c, &second)
            })
        }));
    }

    #[test]
    fn a_bf16_kernel_widens_exactly_and_strips_its_bits() {
        let values = [1.5f32, -0.375, 3.0e-3, 7.0];
        let kernel = FlexTensor::from_data(TensorData::new(
            values
                .iter()
                .map(|&v| bf16::from_f32(v))
                .collect::<Vec<_>>(),
            [2, 2],
        ));
        let wide = widened(&kernel);
        let wide = wide.as_slice::<f32>().unwrap();
        for (w, v) in wide.iter().zip(values) {
            assert_eq!(*w, bf16::from_f32(v).to_f32());
        }
        let strips = bf16_strips(&kernel, 2, 2);
        assert_eq!(strips[1], bf16::from_f32(-0.375).to_bits());
        assert_eq!(strips[STRIP], bf16::from_f32(3.0e-3).to_bits());
    }
}
