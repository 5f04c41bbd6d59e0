//! Few-row products (batch-1 sampling: 16, 8 or 4 rows) against a kernel copied into strips
//! of 16 columns, stored f32 or bf16.
//!
//! Why: at batch 1 the U-Net's products do little arithmetic per weight, so a chunk's time is
//! the time to read its kernels (the paper U-Net reads 265 MB of f32 ten times a chunk;
//! `results/performance.md`). Each strip `[kc, 16]` is contiguous, read front to back with a
//! software prefetch ahead of it, the strips shared out over rayon's threads; one 512-bit
//! register of f32 accumulators per row.
//!
//! Stored as bf16 ([`crate::WeightPrecision::Bf16`]) the kernels are half the bytes. Each
//! weight is widened to f32 in a register (a 16-bit shift: bf16 is the top half of an f32) and
//! multiplied and accumulated in f32 with the activations as they are, so the weights'
//! rounding is the only one. The CPU's bf16 dot-product instructions (`vdpbf16ps`) would also
//! round the activations to bf16, for arithmetic this product does not run short of.

use rayon::prelude::*;

use super::gemm;

/// Columns per strip: one 512-bit register of f32 accumulators per row.
pub(super) const STRIP: usize = 16;

/// How far ahead of the k loop the strip is prefetched (16 KiB). The hardware prefetchers
/// alone left the 4-row bf16 products (the 1024-channel level) reading ~18 GB/s from memory;
/// 1, 4, 16, 32 and 64 KiB ahead gave 22, 31, 39, 41 and 40 GB/s (2 threads, ten
/// `[5·1024, 1024]` kernels in turn, so none stays in cache).
const PREFETCH_BYTES: usize = 16 << 10;

/// A kernel value as a strip stores it: f32, or bf16 as its bits.
pub(super) trait StripValue: Copy + Default + Send + Sync + 'static {
    /// bf16 bits (widened by a shift) rather than f32.
    const BF16: bool;
    /// The value as f32 (exact).
    fn widen(self) -> f32;
}

impl StripValue for f32 {
    const BF16: bool = false;
    fn widen(self) -> f32 {
        self
    }
}

impl StripValue for u16 {
    const BF16: bool = true;
    fn widen(self) -> f32 {
        f32::from_bits(u32::from(self) << 16)
    }
}

/// Row-major `[rows, cols]` → `cols.div_ceil(STRIP)` strips `[rows, STRIP]`, the last one's
/// missing columns zero.
pub(super) fn to_strips<W: StripValue>(w: &[W], rows: usize, cols: usize) -> Vec<W> {
    assert_eq!(w.len(), rows * cols, "kernel size");
    let strips = cols.div_ceil(STRIP);
    let mut out = vec![W::default(); strips * rows * STRIP];
    for (s, strip) in out.chunks_exact_mut(rows * STRIP).enumerate() {
        let (start, width) = (s * STRIP, STRIP.min(cols - s * STRIP));
        for (r, dst) in strip.chunks_exact_mut(STRIP).enumerate() {
            dst[..width].copy_from_slice(&w[r * cols + start..r * cols + start + width]);
        }
    }
    out
}

/// `lhs [rows, kc] · W + bias` (row-major, `[rows, c_out]`) with `W` `[kc, c_out]` as
/// strips ([`to_strips`]).
///
/// # Panics
/// If `rows` exceeds [`super::conv`]'s few-row bound of 16 or a size disagrees.
pub(super) fn few_row_product<W: StripValue>(
    lhs: &[f32],
    rows: usize,
    kc: usize,
    c_out: usize,
    bias: &[f32],
    strips: &[W],
) -> Vec<f32> {
    assert!(rows <= 16, "few-row strip product of {rows} rows");
    assert!(
        lhs.len() == rows * kc
            && bias.len() == c_out
            && strips.len() == c_out.div_ceil(STRIP) * kc * STRIP,
        "few-row strip product operand sizes"
    );
    gemm::count_flops(2 * rows * kc * c_out);
    let lhs_t = k_major(lhs, rows, kc);
    let blocks: Vec<[[f32; STRIP]; 16]> = strips
        .par_chunks_exact(kc * STRIP)
        .map(|strip| strip_product(&lhs_t, rows, strip))
        .collect();
    let mut y = Vec::with_capacity(rows * c_out);
    for r in 0..rows {
        for (s, block) in blocks.iter().enumerate() {
            let (start, width) = (s * STRIP, STRIP.min(c_out - s * STRIP));
            let row = &block[r][..width];
            y.extend(
                row.iter()
                    .zip(&bias[start..start + width])
                    .map(|(v, b)| v + b),
            );
        }
    }
    y
}

/// `lhs [rows, kc]` transposed to `[kc, rows]`: each step of the k loop reads its `rows`
/// activations side by side.
fn k_major(lhs: &[f32], rows: usize, kc: usize) -> Vec<f32> {
    let mut lhs_t = vec![0.0f32; kc * rows];
    for (r, row) in lhs.chunks_exact(kc).enumerate() {
        for (k, &v) in row.iter().enumerate() {
            lhs_t[k * rows + r] = v;
        }
    }
    lhs_t
}

/// One strip's `[rows, STRIP]` block of the product: AVX-512F where the CPU has it, portable
/// code otherwise. Each row count has its own instance, so the accumulators are a fixed set
/// kept in registers.
fn strip_product<W: StripValue>(lhs_t: &[f32], rows: usize, strip: &[W]) -> [[f32; STRIP]; 16] {
    let mut out = [[0.0f32; STRIP]; 16];
    macro_rules! by_rows {
        ($kernel:ident) => {
            seq_rows!($kernel; 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16)
        };
    }
    macro_rules! seq_rows {
        ($kernel:ident; $($r:literal)*) => {
            match rows {
                $($r => out[..$r].copy_from_slice(&$kernel::<$r, W>(lhs_t, strip)),)*
                _ => unreachable!("rows checked ≤ 16"),
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        unsafe { by_rows!(strip_rows_avx512) };
        return out;
    }
    by_rows!(strip_rows);
    out
}

/// `Σ_k lhs_t[k, r] · widen(strip[k, :])` for `R` rows, in 16 f32 lanes (one zmm register a
/// row: the weights loaded — bf16 widened by a shift —, the activation broadcast, one fused
/// multiply-add).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn strip_rows_avx512<const R: usize, W: StripValue>(
    lhs_t: &[f32],
    strip: &[W],
) -> [[f32; STRIP]; R] {
    use std::arch::x86_64::*;
    let kc = strip.len() / STRIP;
    assert!(lhs_t.len() >= kc * R, "activations for every k");
    let mut acc = [_mm512_setzero_ps(); R];
    for k in 0..kc {
        // SAFETY: k < kc, so the 16 weights at k·STRIP lie in `strip` and the R
        // activations at k·R in `lhs_t` (asserted above).
        let (values, a) = unsafe { (strip.as_ptr().add(k * STRIP), lhs_t.as_ptr().add(k * R)) };
        // A prefetch hint never faults, in bounds or not.
        _mm_prefetch::<_MM_HINT_T0>(values.cast::<i8>().wrapping_add(PREFETCH_BYTES));
        let w = if W::BF16 {
            // SAFETY: 16 bf16 values at `values` (see above).
            let bits = unsafe { _mm256_loadu_si256(values.cast()) };
            _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(bits)))
        } else {
            // SAFETY: 16 f32 values at `values` (see above).
            unsafe { _mm512_loadu_ps(values.cast()) }
        };
        for (r, acc) in acc.iter_mut().enumerate() {
            // SAFETY: r < R (see above).
            *acc = _mm512_fmadd_ps(_mm512_set1_ps(unsafe { *a.add(r) }), w, *acc);
        }
    }
    let mut out = [[0.0f32; STRIP]; R];
    for (out, acc) in out.iter_mut().zip(acc) {
        // SAFETY: `out` holds STRIP = 16 f32.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), acc) };
    }
    out
}

/// [`strip_rows_avx512`] in portable code, for CPUs without AVX-512F.
#[inline(always)]
fn strip_rows<const R: usize, W: StripValue>(lhs_t: &[f32], strip: &[W]) -> [[f32; STRIP]; R] {
    let mut acc = [[0.0f32; STRIP]; R];
    for (values, a) in strip.chunks_exact(STRIP).zip(lhs_t.chunks_exact(R)) {
        let w: [f32; STRIP] = std::array::from_fn(|j| values[j].widen());
        for (acc, &a) in acc.iter_mut().zip(a) {
            for (acc, w) in acc.iter_mut().zip(w) {
                *acc += a * w;
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bf16_bits(v: f32) -> u16 {
        burn::tensor::bf16::from_f32(v).to_bits()
    }

    fn portable_strip<W: StripValue>(lhs_t: &[f32], rows: usize, strip: &[W]) -> Vec<[f32; STRIP]> {
        macro_rules! call {
            ($($r:literal)*) => {
                match rows {
                    $($r => strip_rows::<$r, W>(lhs_t, strip).to_vec(),)*
                    _ => unreachable!(),
                }
            };
        }
        call!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16)
    }

    /// The product (every row count in `rows`) and the portable kernel (its first strip)
    /// against the f64 product of the stored values, which widen exactly: only the f32
    /// accumulation differs.
    fn assert_matches_f64<W: StripValue>(w: &[W], kc: usize, c_out: usize, rows: &[usize]) {
        let strips = to_strips(w, kc, c_out);
        let bias: Vec<f32> = (0..c_out).map(|j| j as f32 * 0.01).collect();
        for &rows in rows {
            let lhs: Vec<f32> = (0..rows * kc)
                .map(|i| (i * 104_729 % 997) as f32 / 498.5 - 1.0)
                .collect();
            let y = few_row_product(&lhs, rows, kc, c_out, &bias, &strips);
            let portable = portable_strip(&k_major(&lhs, rows, kc), rows, &strips[..kc * STRIP]);
            for r in 0..rows {
                for j in 0..c_out {
                    let want = f64::from(bias[j])
                        + (0..kc)
                            .map(|k| {
                                f64::from(lhs[r * kc + k]) * f64::from(w[k * c_out + j].widen())
                            })
                            .sum::<f64>();
                    let got = f64::from(y[r * c_out + j]);
                    assert!(
                        (got - want).abs() < 1e-5,
                        "rows {rows} [{r}, {j}]: {got} vs {want}"
                    );
                    if j < STRIP {
                        let portable = f64::from(portable[r][j] + bias[j]);
                        assert!((portable - want).abs() < 1e-5, "portable [{r}, {j}]");
                    }
                }
            }
        }
    }

    #[test]
    fn f32_product_equals_f64() {
        let (kc, c_out) = (29, 35);
        let w: Vec<f32> = (0..kc * c_out)
            .map(|i| (i * 31 % 101) as f32 / 50.0 - 1.0)
            .collect();
        assert_matches_f64(&w, kc, c_out, &[1, 4, 8, 16]);
    }

    /// Every row count the dispatch has, on rounded weights.
    #[test]
    fn bf16_product_equals_f64_of_the_rounded_weights() {
        let (kc, c_out) = (37, 41);
        let bits: Vec<u16> = (0..kc * c_out)
            .map(|i| bf16_bits(((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 0.3))
            .collect();
        let rows: Vec<usize> = (1..=16).collect();
        assert_matches_f64(&bits, kc, c_out, &rows);
    }

    #[test]
    fn strips_hold_column_blocks_zero_padded() {
        let (rows, cols) = (3, 20);
        let w: Vec<u16> = (0..rows * cols).map(|i| i as u16).collect();
        let s = to_strips(&w, rows, cols);
        assert_eq!(s.len(), 2 * rows * STRIP);
        // Strip 0, row 1: columns 0..16 of row 1.
        assert_eq!(s[STRIP], 20);
        assert_eq!(s[2 * STRIP - 1], 35);
        // Strip 1, row 0: columns 16..20, then zeros.
        let strip1 = &s[rows * STRIP..];
        assert_eq!(&strip1[..5], &[16, 17, 18, 19, 0]);
        assert!(strip1[4..STRIP].iter().all(|&v| v == 0));
    }
}
