//! A row-major matrix product on the `gemm` crate, with operands given by strides so
//! transposed views need no copy.

use std::sync::atomic::{AtomicU64, Ordering};

/// The running count behind [`counted_flops`].
static FLOPS: AtomicU64 = AtomicU64::new(0);

/// Floating-point operations (2·m·n·k per product) of every product the fused ops computed
/// since the process started: how `disco bench roofline` counts the FLOPs of a network built
/// on them (one relaxed add per product, nothing next to the product).
pub fn counted_flops() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// Adds one product's `flops` to [`counted_flops`] (also for products computed without gemm).
pub(super) fn count_flops(flops: usize) {
    FLOPS.fetch_add(flops as u64, Ordering::Relaxed);
}

/// burn Flex's threshold for a multi-threaded GEMM (m·n·k ≥ 192³), kept so the fused ops
/// split work as burn's matmul does.
const PARALLEL_GEMM_OPS: usize = 192 * 192 * 192;

/// Who computes one product.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Threads {
    /// rayon's threads share it when it is large enough (burn's rule, [`PARALLEL_GEMM_OPS`]).
    Shared,
    /// The calling thread alone: the caller already runs independent products side by side.
    One,
}

/// A matrix operand: storage and the strides between rows and between columns.
#[derive(Clone, Copy)]
pub(super) struct Strided<'a> {
    data: &'a [f32],
    row_stride: isize,
    col_stride: isize,
}

impl<'a> Strided<'a> {
    pub(super) fn new(data: &'a [f32], row_stride: isize, col_stride: isize) -> Self {
        Self {
            data,
            row_stride,
            col_stride,
        }
    }

    /// Whether an `rows × cols` matrix with these strides lies inside the storage.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        let last = (rows - 1) as isize * self.row_stride + (cols - 1) as isize * self.col_stride;
        self.row_stride >= 0 && self.col_stride >= 0 && (last as usize) < self.data.len()
    }
}

/// `lhs [m, k] · rhs [k, n]` as a new row-major `[m, n]` buffer.
pub(super) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    lhs: Strided,
    rhs: Strided,
    threads: Threads,
) -> Vec<f32> {
    let len = m * n;
    if k == 0 {
        return vec![0.0; len];
    }
    let mut out: Vec<f32> = Vec::with_capacity(len);
    // SAFETY: with `read_dst` false gemm writes all m·n destination values and reads none,
    // so the buffer needs no zero-fill before `set_len`.
    unsafe {
        product(out.as_mut_ptr(), [m, n, k], lhs, rhs, false, threads);
        out.set_len(len);
    }
    out
}

/// `dst [m, n] (row-major) += lhs [m, k] · rhs [k, n]`.
pub(super) fn matmul_add(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    lhs: Strided,
    rhs: Strided,
    threads: Threads,
) {
    assert_eq!(dst.len(), m * n, "matmul destination size");
    if k == 0 {
        return;
    }
    // SAFETY: `dst` holds m·n initialised values and is borrowed mutably (no aliasing).
    unsafe { product(dst.as_mut_ptr(), [m, n, k], lhs, rhs, true, threads) }
}

/// `dst := [dst +] lhs · rhs` on gemm, `dst` row-major with row stride n.
///
/// # Safety
/// `dst` must be valid for m·n writes (and reads when `read_dst`) and alias neither operand.
unsafe fn product(
    dst: *mut f32,
    [m, n, k]: [usize; 3],
    lhs: Strided,
    rhs: Strided,
    read_dst: bool,
    threads: Threads,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        lhs.fits(m, k) && rhs.fits(k, n),
        "matmul operand out of bounds"
    );
    count_flops(2 * m * n * k);
    let parallelism = if threads == Threads::Shared
        && m.saturating_mul(n).saturating_mul(k) >= PARALLEL_GEMM_OPS
    {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every index the product reads lies inside its operand's slice (`fits`); `dst`
    // as the caller guarantees.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            read_dst,
            lhs.data.as_ptr(),
            lhs.col_stride,
            lhs.row_stride,
            rhs.data.as_ptr(),
            rhs.col_stride,
            rhs.row_stride,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain triple loop.
    fn naive(
        m: usize,
        n: usize,
        k: usize,
        a: impl Fn(usize, usize) -> f32,
        b: impl Fn(usize, usize) -> f32,
    ) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k).map(|l| a(i, l) * b(l, j)).sum();
            }
        }
        out
    }

    #[test]
    fn strided_operands_and_accumulation() {
        let (m, n, k) = (5, 3, 4);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 3.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.25).collect();
        // a stored transposed ([k, m] row-major), b row-major.
        let (lhs, rhs) = (
            Strided::new(&a, 1, m as isize),
            Strided::new(&b, n as isize, 1),
        );
        let expected = naive(m, n, k, |i, l| a[l * m + i], |l, j| b[l * n + j]);
        for threads in [Threads::Shared, Threads::One] {
            for (got, want) in matmul(m, n, k, lhs, rhs, threads).iter().zip(&expected) {
                assert!((got - want).abs() < 1e-4, "{got} vs {want}");
            }
            let mut dst = vec![1.0; m * n];
            matmul_add(&mut dst, m, n, k, lhs, rhs, threads);
            for (got, want) in dst.iter().zip(&expected) {
                assert!((got - (want + 1.0)).abs() < 1e-4, "{got} vs {want} + 1");
            }
        }
    }
}
