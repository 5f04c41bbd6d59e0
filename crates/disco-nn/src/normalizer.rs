//! `LinearNormalizer` in the reference's "limits" mode: per-dimension affine maps to [−1, 1].
//!
//! Fitted once on the dataset and stored with the checkpoint (serde): loading must never refit,
//! because the reference's datasets use special cases (e.g. one global scale, identity for
//! rotations) that a refit would silently replace.

use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// The reference's `range_eps`: dimensions whose range is below it count as constant.
const RANGE_EPS: f32 = 1e-4;

/// Statistics of the data the normalizer was fitted on (`input_stats` in the reference).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputStats {
    /// Per-dimension minimum.
    pub min: Vec<f32>,
    /// Per-dimension maximum.
    pub max: Vec<f32>,
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension unbiased standard deviation (0 for a single row, where torch gives NaN,
    /// which JSON cannot hold).
    pub std: Vec<f32>,
}

/// `y = x·scale + offset` per last dimension; `x = (y − offset)/scale` to undo it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearNormalizer {
    /// Per-dimension scale.
    pub scale: Vec<f32>,
    /// Per-dimension offset.
    pub offset: Vec<f32>,
    /// What it was fitted on.
    pub input_stats: InputStats,
}

impl LinearNormalizer {
    /// Fits "limits" mode on `data`, rows of `dim` values (`[N, dim]` row-major), as the
    /// reference's `_fit(mode='limits', output_min=−1, output_max=1, range_eps=1e−4)`:
    /// `scale = 2/(max − min)`, `offset = −1 − scale·min`; a dimension with range < 1e−4 gets
    /// `scale = 1`, `offset = −min`, so its minimum maps to exactly 0. Arithmetic in f32 as the
    /// reference's float32 tensors.
    ///
    /// # Panics
    /// If `data` is empty or not a whole number of rows.
    pub fn fit_limits(data: &[f32], dim: usize) -> Self {
        Self::fit(data, dim, None)
    }

    /// "Limits" mode over at least `min_range[j]` in dimension `j`: where the data's range is
    /// narrower, `[min, max]` is widened symmetrically about its midpoint to `min_range[j]`, so
    /// the data maps into a sub-interval of [−1, 1] instead of being stretched over it. A
    /// zero entry is plain "limits" for that dimension.
    ///
    /// Not in the reference (its image latents need no such floor); used for the scene state,
    /// whose near-constant dimensions (block tilt) would otherwise dominate every distance.
    ///
    /// # Panics
    /// As [`fit_limits`](Self::fit_limits), or if `min_range` is not `dim` long.
    pub fn fit_limits_with_min_range(data: &[f32], dim: usize, min_range: &[f32]) -> Self {
        assert_eq!(
            min_range.len(),
            dim,
            "fit_limits_with_min_range: {} minimum ranges for {dim} dimensions",
            min_range.len()
        );
        Self::fit(data, dim, Some(min_range))
    }

    fn fit(data: &[f32], dim: usize, min_range: Option<&[f32]>) -> Self {
        assert!(
            dim > 0 && !data.is_empty() && data.len().is_multiple_of(dim),
            "fit_limits: {} values in rows of {dim}",
            data.len()
        );
        let n = data.len() / dim;
        let column = |j: usize| data.iter().skip(j).step_by(dim).copied();
        let min: Vec<f32> = (0..dim)
            .map(|j| column(j).fold(f32::INFINITY, f32::min))
            .collect();
        let max: Vec<f32> = (0..dim)
            .map(|j| column(j).fold(f32::NEG_INFINITY, f32::max))
            .collect();
        let mean64: Vec<f64> = (0..dim)
            .map(|j| column(j).map(f64::from).sum::<f64>() / n as f64)
            .collect();
        let std = (0..dim)
            .map(|j| {
                if n < 2 {
                    return 0.0;
                }
                let ss: f64 = column(j).map(|v| (f64::from(v) - mean64[j]).powi(2)).sum();
                (ss / (n - 1) as f64).sqrt() as f32
            })
            .collect();
        let (scale, offset) = min
            .iter()
            .zip(&max)
            .enumerate()
            .map(|(j, (&lo, &hi))| {
                let floor = min_range.map_or(0.0, |r| r[j]);
                if hi - lo < floor {
                    let scale = 2.0 / floor;
                    return (scale, -scale * (lo + hi) / 2.0);
                }
                let range = hi - lo;
                if range < RANGE_EPS {
                    (1.0, -lo)
                } else {
                    let scale = 2.0 / range;
                    (scale, -1.0 - scale * lo)
                }
            })
            .unzip();
        Self {
            scale,
            offset,
            input_stats: InputStats {
                min,
                max,
                mean: mean64.iter().map(|&m| m as f32).collect(),
                std,
            },
        }
    }

    /// The dimensions that were constant in the fitted data (range below the reference's
    /// `range_eps`), with their value.
    pub fn constant_dims(&self) -> impl Iterator<Item = (usize, f32)> + '_ {
        let stats = &self.input_stats;
        (0..self.dim())
            .filter(move |&j| stats.max[j] - stats.min[j] < RANGE_EPS)
            .map(move |j| (j, stats.min[j]))
    }

    /// The feature dimension.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// Normalises a tensor whose last dimension is the feature dimension.
    pub fn normalize<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let (scale, offset) = self.broadcast::<D>(&x);
        x * scale + offset
    }

    /// Undoes [`normalize`](Self::normalize).
    pub fn unnormalize<const D: usize>(&self, y: Tensor<D>) -> Tensor<D> {
        let (scale, offset) = self.broadcast::<D>(&y);
        (y - offset) / scale
    }

    /// Normalises host rows of `dim` values in place (same f32 arithmetic as the tensor path).
    pub fn normalize_in_place(&self, rows: &mut [f32]) {
        self.check_rows(rows.len());
        for row in rows.chunks_exact_mut(self.dim()) {
            for ((v, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = *v * s + o;
            }
        }
    }

    /// Undoes [`normalize_in_place`](Self::normalize_in_place).
    pub fn unnormalize_in_place(&self, rows: &mut [f32]) {
        self.check_rows(rows.len());
        for row in rows.chunks_exact_mut(self.dim()) {
            for ((v, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = (*v - o) / s;
            }
        }
    }

    fn check_rows(&self, len: usize) {
        assert!(
            len.is_multiple_of(self.dim()),
            "LinearNormalizer: {len} values are not rows of {}",
            self.dim()
        );
    }

    /// Scale and offset shaped `[1, …, 1, dim]` on `x`'s device.
    fn broadcast<const D: usize>(&self, x: &Tensor<D>) -> (Tensor<D>, Tensor<D>) {
        let last = x.dims()[D - 1];
        assert_eq!(
            last,
            self.dim(),
            "LinearNormalizer: last dimension {last}, fitted on {}",
            self.dim()
        );
        let mut shape = [1; D];
        shape[D - 1] = last;
        let device = x.device();
        let make = |v: &[f32]| Tensor::<D>::from_data(TensorData::new(v.to_vec(), shape), &device);
        (make(&self.scale), make(&self.offset))
    }
}
