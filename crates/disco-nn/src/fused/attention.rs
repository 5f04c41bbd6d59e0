//! Multi-head scaled dot-product attention over a fused `qkv` buffer `[images · tokens, 3W]`
//! (columns q, k, v, each head-major, as PyTorch's `in_proj` and DINOv2's `qkv`), on host
//! buffers: each (image, head) pair's two products on one of rayon's threads, the pairs side
//! by side. The backward gives the gradient with respect to `qkv` from the saved
//! probabilities.

use rayon::prelude::*;

use super::gemm::{matmul, Strided, Threads};
use super::pointwise::softmax_rows;

/// The shape of one attention call.
#[derive(Clone, Copy, Debug)]
pub(super) struct Heads {
    pub(super) tokens: usize,
    pub(super) width: usize,
    pub(super) heads: usize,
}

impl Heads {
    fn head_width(self) -> usize {
        self.width / self.heads
    }

    fn images(self, qkv: &[f32]) -> usize {
        qkv.len() / (self.tokens * 3 * self.width)
    }

    /// Where `part` (0 q, 1 k, 2 v) of `head` of `image` starts in `qkv`.
    fn at(self, image: usize, head: usize, part: usize) -> usize {
        image * self.tokens * 3 * self.width + part * self.width + head * self.head_width()
    }

    /// Copies `values` `[tokens, d_h]` of one (image, head) job into `out` (`columns` wide)
    /// at the columns of the head's `part`.
    fn scatter(self, out: &mut [f32], job: usize, values: &[f32], columns: usize, part: usize) {
        let (t, dh) = (self.tokens, self.head_width());
        let (image, head) = (job / self.heads, job % self.heads);
        let offset = part * self.width + head * dh;
        let rows = out[image * t * columns..(image + 1) * t * columns].chunks_exact_mut(columns);
        for (row, head_row) in rows.zip(values.chunks_exact(dh)) {
            row[offset..offset + dh].copy_from_slice(head_row);
        }
    }
}

/// `softmax(q kᵀ / √d_h) v` per head, heads side by side: `[images · tokens, W]`, and each
/// job's probabilities `[tokens, tokens]` (job = image · heads + head) when `keep`.
pub(super) fn forward(qkv: &[f32], shape: Heads, keep: bool) -> (Vec<f32>, Vec<Vec<f32>>) {
    let (t, dh) = (shape.tokens, shape.head_width());
    let stride = 3 * shape.width as isize;
    let scale = (dh as f32).powf(-0.5);
    let jobs = shape.images(qkv) * shape.heads;
    let (context, probs): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (0..jobs)
        .into_par_iter()
        .map(|job| {
            let (image, head) = (job / shape.heads, job % shape.heads);
            let part = |p: usize| &qkv[shape.at(image, head, p)..];
            let mut p = matmul(
                t,
                t,
                dh,
                Strided::new(part(0), stride, 1),
                Strided::new(part(1), 1, stride),
                Threads::One,
            );
            softmax_rows(&mut p, t, scale);
            let c = matmul(
                t,
                dh,
                t,
                Strided::new(&p, t as isize, 1),
                Strided::new(part(2), stride, 1),
                Threads::One,
            );
            (c, if keep { p } else { Vec::new() })
        })
        .unzip();
    let mut out = vec![0.0; jobs * t * dh];
    for (job, c) in context.iter().enumerate() {
        shape.scatter(&mut out, job, c, shape.width, 0);
    }
    (out, probs)
}

/// The gradient with respect to `qkv` of the context gradient `d_context` `[images · tokens,
/// W]`, from the forward's `qkv` and kept probabilities.
pub(super) fn backward(
    qkv: &[f32],
    probs: &[Vec<f32>],
    d_context: &[f32],
    shape: Heads,
) -> Vec<f32> {
    let (t, dh, w) = (shape.tokens, shape.head_width(), shape.width);
    let stride = 3 * w as isize;
    let scale = (dh as f32).powf(-0.5);
    let jobs = shape.images(qkv) * shape.heads;
    assert_eq!(
        probs.len(),
        jobs,
        "attention backward: the probabilities of every head"
    );
    let grads: Vec<[Vec<f32>; 3]> = (0..jobs)
        .into_par_iter()
        .map(|job| {
            let (image, head) = (job / shape.heads, job % shape.heads);
            let part = |p: usize| &qkv[shape.at(image, head, p)..];
            let p = &probs[job];
            let dc = Strided::new(&d_context[image * t * w + head * dh..], w as isize, 1);
            // dP = dC vᵀ, dV = Pᵀ dC.
            let mut ds = matmul(t, t, dh, dc, Strided::new(part(2), 1, stride), Threads::One);
            let dv = matmul(t, dh, t, Strided::new(p, 1, t as isize), dc, Threads::One);
            // Through the softmax of scale · q kᵀ: dS = scale · P ⊙ (dP − rowsum(dP ⊙ P)).
            for (ds, p) in ds.chunks_exact_mut(t).zip(p.chunks_exact(t)) {
                let dot: f32 = ds.iter().zip(p).map(|(d, p)| d * p).sum();
                ds.iter_mut()
                    .zip(p)
                    .for_each(|(d, p)| *d = scale * p * (*d - dot));
            }
            let ds_view = Strided::new(&ds, t as isize, 1);
            let dq = matmul(
                t,
                dh,
                t,
                ds_view,
                Strided::new(part(1), stride, 1),
                Threads::One,
            );
            let ds_t = Strided::new(&ds, 1, t as isize);
            let dk = matmul(
                t,
                dh,
                t,
                ds_t,
                Strided::new(part(0), stride, 1),
                Threads::One,
            );
            [dq, dk, dv]
        })
        .collect();
    let mut dqkv = vec![0.0; qkv.len()];
    for (job, parts) in grads.iter().enumerate() {
        for (part, values) in parts.iter().enumerate() {
            shape.scatter(&mut dqkv, job, values, 3 * w, part);
        }
    }
    dqkv
}
