//! A row-major matrix product on the `gemm` crate, with operands given by strides so
//! transposed views need no copy.

/// burn Flex's threshold for a multi-threaded GEMM (m·n·k ≥ 192³), kept so the fused ops
/// split work as burn's matmul does.
const PARALLEL_GEMM_OPS: usize = 192 * 192 * 192;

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

/// `dst [m, n] (row-major) = lhs [m, k] · rhs [k, n]`, added to `dst`'s contents when
/// `accumulate`.
pub(super) fn matmul(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    lhs: Strided,
    rhs: Strided,
    accumulate: bool,
) {
    assert_eq!(dst.len(), m * n, "matmul destination size");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    assert!(
        lhs.fits(m, k) && rhs.fits(k, n),
        "matmul operand out of bounds"
    );
    let parallelism = if m.saturating_mul(n).saturating_mul(k) >= PARALLEL_GEMM_OPS {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every index the product reads lies inside its slice (`fits`), `dst` holds m·n
    // values written with row stride n, and no operand aliases `dst` (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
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
        let mut dst = vec![1.0; m * n];
        matmul(
            &mut dst,
            m,
            n,
            k,
            Strided::new(&a, 1, m as isize),
            Strided::new(&b, n as isize, 1),
            true,
        );
        let expected = naive(m, n, k, |i, l| a[l * m + i], |l, j| b[l * n + j]);
        for (got, want) in dst.iter().zip(&expected) {
            assert!((got - (want + 1.0)).abs() < 1e-4, "{got} vs {want} + 1");
        }
        matmul(
            &mut dst,
            m,
            n,
            k,
            Strided::new(&a, 1, m as isize),
            Strided::new(&b, n as isize, 1),
            false,
        );
        for (got, want) in dst.iter().zip(&expected) {
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }
}
