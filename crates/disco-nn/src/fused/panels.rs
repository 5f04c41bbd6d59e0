//! Large convolution kernels copied once into column panels, for the few-row products of
//! batch-1 sampling.
//!
//! Why: at batch 1 the U-Net's products have 16, 8 or 4 rows against kernels up to
//! `[5·1024, 1024]`. gemm then walks the kernel 64 columns at a time, one 4 KiB-strided row
//! after another — a pattern the prefetchers cannot follow — and the paper preset's DDIM-10
//! chunk took 284–288 ms. With each kernel copied once into panels of 64 columns, every panel
//! `[K·C_in, 64]` contiguous and read front to back by one gemm call (the panels shared out
//! over the threads), the chunk takes 185–200 ms (`results/policy.md`).
//!
//! The copies live in a process-wide registry keyed by the kernel's storage. An entry holds a
//! clone of the kernel tensor, so its storage stays shared: Flex writes to shared storage by
//! copying (copy on write), so a kernel that is changed — by an optimiser step, say — gets new
//! storage and no longer matches its entry, and can never be read stale. Entries whose kernel
//! nobody else holds any more are dropped on the next lookup. Only the tape-free device uses
//! the registry (sampling); training keeps the plain path.

use std::sync::{Arc, Mutex};

use burn_flex::FlexTensor;

use super::contiguous;

/// Columns per panel: the AVX-512 micro-kernel's 64 rows of the transposed product.
pub(super) const PANEL: usize = 64;

/// Kernels with fewer elements (4 MiB) are read fast enough in place; the cpu preset's
/// largest, `[5·256, 256]`, stays below this.
pub(super) const MIN_PANEL_KERNEL: usize = 1 << 20;

struct Entry {
    source: FlexTensor,
    rows: usize,
    cols: usize,
    panels: Arc<Vec<f32>>,
}

static REGISTRY: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

fn same_storage(a: &FlexTensor, b: &FlexTensor) -> bool {
    Arc::ptr_eq(&a.data_arc(), &b.data_arc()) && a.layout() == b.layout()
}

/// `weight` viewed as `[rows, cols]` (row-major) in panels of [`PANEL`] columns — panel `p`
/// holds columns `p·PANEL ..` as a contiguous `[rows, width]` block — made on first use.
pub(super) fn panels(weight: &FlexTensor, rows: usize, cols: usize) -> Arc<Vec<f32>> {
    let mut registry = REGISTRY.lock().unwrap_or_else(|e| e.into_inner());
    // Held only by the entry (and the temporary `data_arc` clone): the model is gone.
    registry.retain(|e| Arc::strong_count(&e.source.data_arc()) > 2);
    if let Some(entry) = registry
        .iter()
        .find(|e| (e.rows, e.cols) == (rows, cols) && same_storage(&e.source, weight))
    {
        return entry.panels.clone();
    }
    let kernel = contiguous(weight);
    let w = kernel.as_slice::<f32>().expect("contiguous");
    assert_eq!(w.len(), rows * cols, "kernel size");
    let panels = Arc::new(to_panels(w, rows, cols));
    registry.push(Entry {
        source: weight.clone(),
        rows,
        cols,
        panels: panels.clone(),
    });
    panels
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
        assert!(registry
            .iter()
            .all(|e| !Arc::ptr_eq(&e.panels, &first) && !Arc::ptr_eq(&e.panels, &second)));
    }
}
