//! Large convolution kernels copied once into column panels, for the few-row products of
//! batch-1 sampling, and bf16 kernels' copies.
//!
//! Why: at batch 1 the U-Net's products have 16, 8 or 4 rows against kernels up to
//! `[5·1024, 1024]`. gemm then walks the kernel 64 columns at a time, one 4 KiB-strided row
//! after another — a pattern the prefetchers cannot follow — and the paper preset's DDIM-10
//! chunk took 284–288 ms. With each kernel copied once into panels of 64 columns, every panel
//! `[K·C_in, 64]` contiguous and read front to back by one gemm call (the panels shared out
//! over the threads), the chunk takes 185–200 ms (`results/policy.md`).
//!
//! The same registry keeps a bf16 kernel's copies ([`crate::WeightPrecision::Bf16`]): its
//! strips for few-row products ([`super::bf16`]) and, for every other product, its values
//! widened to f32.
//!
//! The copies live in a process-wide registry keyed by the kernel's storage. An entry holds a
//! clone of the kernel tensor, so its storage stays shared: Flex writes to shared storage by
//! copying (copy on write), so a kernel that is changed — by an optimiser step, say — gets new
//! storage and no longer matches its entry, and can never be read stale. Entries whose kernel
//! nobody else holds any more are dropped on the next lookup. Only the tape-free device uses
//! the panels (sampling); training keeps the plain path.

use std::any::Any;
use std::sync::{Arc, Mutex};

use burn::tensor::{DType, TensorData};
use burn_flex::FlexTensor;

use super::{bf16, contiguous};

/// Columns per panel: the AVX-512 micro-kernel's 64 rows of the transposed product.
pub(super) const PANEL: usize = 64;

/// Kernels with fewer elements (4 MiB) are read fast enough in place; the cpu preset's
/// largest, `[5·256, 256]`, stays below this.
pub(super) const MIN_PANEL_KERNEL: usize = 1 << 20;

/// Which copy of a kernel an entry holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Form {
    /// f32 panels of [`PANEL`] columns.
    Panels,
    /// bf16 strips of [`bf16::STRIP`] columns.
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
        return entry.copy.clone().downcast().expect("one type per form");
    }
    let copy = Arc::new(make());
    registry.push(Entry {
        source: weight.clone(),
        form,
        copy: copy.clone(),
    });
    copy
}

/// The f32 `weight` viewed as `[rows, cols]` (row-major) in panels of [`PANEL`] columns —
/// panel `p` holds columns `p·PANEL ..` as a contiguous `[rows, width]` block.
pub(super) fn panels(weight: &FlexTensor, rows: usize, cols: usize) -> Arc<Vec<f32>> {
    copy_of(weight, Form::Panels, || {
        let kernel = contiguous(weight);
        let w = kernel.as_slice::<f32>().expect("contiguous");
        assert_eq!(w.len(), rows * cols, "kernel size");
        to_panels(w, rows, cols)
    })
}

/// The bf16 `weight` viewed as `[rows, cols]` in strips ([`bf16::to_strips`]).
pub(super) fn strips(weight: &FlexTensor, rows: usize, cols: usize) -> Arc<Vec<u16>> {
    copy_of(weight, Form::Strips, || {
        bf16::to_strips(&bf16_bits(weight), rows, cols)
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
    let kernel = if weight.as_slice::<burn::tensor::bf16>().is_some() {
        weight.clone()
    } else {
        weight.to_contiguous()
    };
    let values = kernel.as_slice::<burn::tensor::bf16>().expect("contiguous");
    values.iter().map(|v| v.to_bits()).collect()
}

/// Row-major `[rows, cols]` → consecutive `[rows, width]` panels.
fn to_panels(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(w.len());
    for start in (0..cols).step_by(PANEL) {
        let width = PANEL.min(cols - start);
        for r in 0..rows {
            out.extend_from_slice(&w[r * cols + start..r * cols + start + width]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn panels_hold_column_blocks_in_order() {
        let (rows, cols) = (3, 70);
        let w: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
        let p = to_panels(&w, rows, cols);
        // Panel 0: columns 0..64 of each row; panel 1: columns 64..70.
        assert_eq!(&p[..3], &[0.0, 1.0, 2.0]);
        assert_eq!(p[64], 70.0);
        assert_eq!(
            &p[3 * 64..3 * 64 + 6],
            &[64.0, 65.0, 66.0, 67.0, 68.0, 69.0]
        );
        assert_eq!(p[3 * 64 + 6], 134.0);
        assert_eq!(p.len(), w.len());
    }

    /// A kernel whose values change gets new storage (copy on write, because the registry
    /// shares it), so the registry builds new panels instead of returning the old ones.
    #[test]
    fn a_changed_kernel_is_never_served_stale_panels() {
        let kernel = FlexTensor::from_data(TensorData::new(vec![1.0f32; 4 * 70], [4, 70]));
        let first = panels(&kernel, 4, 70);
        assert!(first.iter().all(|&v| v == 1.0));
        assert!(Arc::ptr_eq(&first, &panels(&kernel, 4, 70)), "reused");
        let mut changed = kernel.clone();
        changed.storage_mut::<f32>()[0] = 5.0;
        let second = panels(&changed, 4, 70);
        assert_eq!(second[0], 5.0);
        assert_eq!(first[0], 1.0);
        drop(kernel);
        drop(changed);
        // Both kernels are gone: the next lookup drops their entries.
        let other = FlexTensor::from_data(TensorData::new(vec![2.0f32; 4 * 70], [4, 70]));
        panels(&other, 4, 70);
        let registry = REGISTRY.lock().unwrap();
        assert!(registry.iter().all(|e| {
            let copy = e.copy.clone().downcast::<Vec<f32>>();
            copy.map_or(true, |c| {
                !Arc::ptr_eq(&c, &first) && !Arc::ptr_eq(&c, &second)
            })
        }));
    }
}
