//! Winograd F(2×2, 3×3): a 3×3 stride-1 convolution with padding 1 on channels-last
//! `[B, H, W, C]` computed with 16 products per 2×2 output tile instead of 36 — 2.25× fewer
//! multiplications — for the tape-free forward (sampling and inference).
//!
//! Why: in the ResNet trunk's forward the im2col GEMM already runs near the machine's
//! matrix-product rate, and 83 % of the trunk's FLOPs are these convolutions
//! (`results/performance.md`); only fewer FLOPs make it faster. Lavin & Gray (2016): each
//! 4×4 input tile `d` and 3×3 kernel `g` give the 2×2 output `Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A`; over
//! channels the element-wise product becomes 16 matrix products
//! `V[e] [tiles, C_in] · U[e] [C_in, C_out]`, one per position `e` of the 4×4 transform.
//!
//! Training keeps the im2col path (its backward is written for it): the two agree to f32
//! rounding, not bit for bit.

use rayon::prelude::*;

use super::gemm::{matmul, Strided, Threads};

/// Transform positions per tile (4 × 4).
const POSITIONS: usize = 16;

/// `U = G g Gᵀ` for every (input, output) channel pair of `kernel` `[3, 3, C_in, C_out]`,
/// as 16 matrices `[C_in, C_out]` (position-major), `G = [[1, 0, 0], [½, ½, ½], [½, −½, ½],
/// [0, 0, 1]]`.
fn kernel_transform(kernel: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    let pair = c_in * c_out;
    let tap = |ky: usize, kx: usize, p: usize| kernel[(ky * 3 + kx) * pair + p];
    let mut u = vec![0.0f32; POSITIONS * pair];
    for p in 0..pair {
        // G g (4 × 3, a column per kernel column), then (G g) Gᵀ (4 × 4).
        let column = |kx: usize| {
            let (a, b, c) = (tap(0, kx, p), tap(1, kx, p), tap(2, kx, p));
            [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c]
        };
        let columns = [column(0), column(1), column(2)];
        let gg: [[f32; 3]; 4] = std::array::from_fn(|i| std::array::from_fn(|kx| columns[kx][i]));
        for (i, row) in gg.iter().enumerate() {
            let [a, b, c] = *row;
            let out = [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
            for (j, v) in out.into_iter().enumerate() {
                u[(i * 4 + j) * pair + p] = v;
            }
        }
    }
    u
}

/// The tile grid of one image: `⌈H/2⌉ × ⌈W/2⌉` tiles of 2 × 2 outputs.
#[derive(Clone, Copy)]
struct Tiles {
    h: usize,
    w: usize,
    rows: usize,
    cols: usize,
}

impl Tiles {
    fn new(h: usize, w: usize) -> Self {
        Self {
            h,
            w,
            rows: h.div_ceil(2),
            cols: w.div_ceil(2),
        }
    }

    fn per_image(&self) -> usize {
        self.rows * self.cols
    }
}

/// `V = Bᵀ d B` of every tile of `images` (each `[H, W, C]`), as 16 matrices
/// `[tiles, C]` (position-major), `Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0],
/// [0, 1, 0, −1]]`; the tile at (ty, tx) reads rows 2ty − 1 … 2ty + 2 (zeros outside).
fn input_transform(images: &[f32], count: usize, tiles: Tiles, c: usize) -> Vec<f32> {
    let n = count * tiles.per_image();
    let mut v = vec![0.0f32; POSITIONS * n * c];
    let (h, w) = (tiles.h as isize, tiles.w as isize);
    let mut d = vec![0.0f32; POSITIONS * c];
    let mut t = vec![0.0f32; POSITIONS * c];
    for b in 0..count {
        let image = &images[b * tiles.h * tiles.w * c..(b + 1) * tiles.h * tiles.w * c];
        for ty in 0..tiles.rows {
            for tx in 0..tiles.cols {
                // d[i][j]: the C values at (2ty − 1 + i, 2tx − 1 + j), zeros outside.
                for i in 0..4 {
                    for j in 0..4 {
                        let (y, x) = (
                            2 * ty as isize - 1 + i as isize,
                            2 * tx as isize - 1 + j as isize,
                        );
                        let dst = &mut d[(i * 4 + j) * c..(i * 4 + j + 1) * c];
                        if (0..h).contains(&y) && (0..w).contains(&x) {
                            let at = (y as usize * tiles.w + x as usize) * c;
                            dst.copy_from_slice(&image[at..at + c]);
                        } else {
                            dst.fill(0.0);
                        }
                    }
                }
                // t = Bᵀ d (down each column), then V = t B (along each row).
                for j in 0..4 {
                    combine(&d, &mut t, |i| i * 4 + j, c, BT);
                }
                for k in 0..4 {
                    combine(&t, &mut d, |j| k * 4 + j, c, BT);
                }
                let tile = (b * tiles.rows + ty) * tiles.cols + tx;
                for e in 0..POSITIONS {
                    v[(e * n + tile) * c..(e * n + tile + 1) * c]
                        .copy_from_slice(&d[e * c..(e + 1) * c]);
                }
            }
        }
    }
    v
}

/// `Bᵀ`, the input transform's rows.
const BT: [[f32; 4]; 4] = [
    [1.0, 0.0, -1.0, 0.0],
    [0.0, 1.0, 1.0, 0.0],
    [0.0, -1.0, 1.0, 0.0],
    [0.0, 1.0, 0.0, -1.0],
];

/// `Aᵀ`, the output transform's rows.
const AT: [[f32; 4]; 2] = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, -1.0, -1.0]];

/// `out[(k, j)] = Σ_i rows[k][i] · src[(i, j)]` for the 4 C-vectors `src[index(i)]`, written
/// to `out` at `index(k)`: one 1-D transform down a column of C-vectors.
fn combine(
    src: &[f32],
    out: &mut [f32],
    index: impl Fn(usize) -> usize,
    c: usize,
    rows: [[f32; 4]; 4],
) {
    for (k, coeffs) in rows.iter().enumerate() {
        let dst = &mut out[index(k) * c..(index(k) + 1) * c];
        dst.fill(0.0);
        for (i, &coeff) in coeffs.iter().enumerate() {
            if coeff != 0.0 {
                let s = &src[index(i) * c..(index(i) + 1) * c];
                dst.iter_mut().zip(s).for_each(|(o, v)| *o += coeff * v);
            }
        }
    }
}

/// `Y = Aᵀ M A + bias` of every tile, from the 16 products `m` `[16][tiles, C_out]`,
/// written into `out` (the images' `[H, W, C_out]`, cropped at odd sides).
fn output_transform(
    m: &[f32],
    out: &mut [f32],
    count: usize,
    tiles: Tiles,
    c: usize,
    bias: &[f32],
) {
    let n = count * tiles.per_image();
    let mut s = vec![0.0f32; 8 * c];
    for b in 0..count {
        for ty in 0..tiles.rows {
            for tx in 0..tiles.cols {
                let tile = (b * tiles.rows + ty) * tiles.cols + tx;
                let at = |e: usize| &m[(e * n + tile) * c..(e * n + tile + 1) * c];
                // s[a][j] = Σ_i Aᵀ[a][i] m[i][j] (2 × 4 C-vectors).
                for (a, coeffs) in AT.iter().enumerate() {
                    for j in 0..4 {
                        let dst = &mut s[(a * 4 + j) * c..(a * 4 + j + 1) * c];
                        dst.fill(0.0);
                        for (i, &coeff) in coeffs.iter().enumerate() {
                            if coeff != 0.0 {
                                dst.iter_mut()
                                    .zip(at(i * 4 + j))
                                    .for_each(|(o, v)| *o += coeff * v);
                            }
                        }
                    }
                }
                for a in 0..2 {
                    for (bx, coeffs) in AT.iter().enumerate() {
                        let (y, x) = (2 * ty + a, 2 * tx + bx);
                        if y >= tiles.h || x >= tiles.w {
                            continue;
                        }
                        let base = ((b * tiles.h + y) * tiles.w + x) * c;
                        let dst = &mut out[base..base + c];
                        dst.copy_from_slice(bias);
                        for (j, &coeff) in coeffs.iter().enumerate() {
                            if coeff != 0.0 {
                                let src = &s[(a * 4 + j) * c..(a * 4 + j + 1) * c];
                                dst.iter_mut().zip(src).for_each(|(o, v)| *o += coeff * v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Tiles below which Winograd is not worth its transforms (a batch-1 map of 3 × 3 has 4).
pub(super) const MIN_TILES: usize = 64;

/// `x` `[batch, h, w, c_in]` convolved with the 3×3 `kernel` `[3, 3, c_in, c_out]` (stride 1,
/// padding 1) plus `bias`: `[batch, h, w, c_out]`, by Winograd F(2×2, 3×3). Images are
/// shared out over rayon's threads in blocks, each block's 16 products on one thread; one
/// block (a single image) shares its products instead.
pub(super) fn conv3x3(
    x: &[f32],
    [batch, h, w, c_in]: [usize; 4],
    kernel: &[f32],
    c_out: usize,
    bias: &[f32],
) -> Vec<f32> {
    let u = kernel_transform(kernel, c_in, c_out);
    let tiles = Tiles::new(h, w);
    let mut y = vec![0.0f32; batch * h * w * c_out];
    let threads = rayon::current_num_threads();
    let per_block = batch.div_ceil(threads.max(1)).max(1);
    let block = |(i, out): (usize, &mut [f32]), threads: Threads| {
        let first = i * per_block;
        let count = (batch - first).min(per_block);
        let images = &x[first * h * w * c_in..(first + count) * h * w * c_in];
        let v = input_transform(images, count, tiles, c_in);
        let n = count * tiles.per_image();
        let mut m = Vec::with_capacity(POSITIONS * n * c_out);
        for e in 0..POSITIONS {
            let lhs = Strided::new(&v[e * n * c_in..(e + 1) * n * c_in], c_in as isize, 1);
            let rhs = Strided::new(
                &u[e * c_in * c_out..(e + 1) * c_in * c_out],
                c_out as isize,
                1,
            );
            m.extend(matmul(n, c_out, c_in, lhs, rhs, threads));
        }
        output_transform(&m, out, count, tiles, c_out, bias);
    };
    let image = h * w * c_out;
    if batch >= 2 && threads >= 2 {
        y.par_chunks_mut(per_block * image)
            .enumerate()
            .for_each(|chunk| block(chunk, Threads::One));
    } else {
        block((0, &mut y), Threads::Shared);
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The 3×3, stride-1, padding-1 convolution by its definition.
    fn direct(
        x: &[f32],
        [b, h, w, ci]: [usize; 4],
        k: &[f32],
        co: usize,
        bias: &[f32],
    ) -> Vec<f32> {
        let mut y = vec![0.0f32; b * h * w * co];
        for n in 0..b {
            for oy in 0..h {
                for ox in 0..w {
                    for o in 0..co {
                        let mut acc = bias[o] as f64;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) =
                                    (oy as isize + ky as isize - 1, ox as isize + kx as isize - 1);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                for i in 0..ci {
                                    let xv = x[((n * h + iy as usize) * w + ix as usize) * ci + i];
                                    acc += f64::from(xv)
                                        * f64::from(k[((ky * 3 + kx) * ci + i) * co + o]);
                                }
                            }
                        }
                        y[((n * h + oy) * w + ox) * co + o] = acc as f32;
                    }
                }
            }
        }
        y
    }

    /// Even and odd sides, one and several images (the blocked and the shared path), against
    /// the definition summed in f64: within 1e-4 of 1 + |value|.
    #[test]
    fn winograd_equals_the_direct_convolution() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for (dims, co) in [
            ([1, 4, 4, 3], 5),
            ([2, 5, 7, 8], 6),
            ([3, 9, 6, 16], 4),
            ([1, 1, 3, 2], 3),
        ] {
            let n: usize = dims.iter().product();
            let x: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let k: Vec<f32> = (0..9 * dims[3] * co)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let bias: Vec<f32> = (0..co).map(|_| rng.random_range(-1.0..1.0)).collect();
            let got = conv3x3(&x, dims, &k, co, &bias);
            let want = direct(&x, dims, &k, co, &bias);
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() < 1e-4 * (1.0 + w.abs()),
                    "{dims:?}: {g} vs {w}"
                );
            }
        }
    }
}
