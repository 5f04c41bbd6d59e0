//! Host-side resampling with PyTorch's exact index and weight rules: the bicubic resize of the
//! position embedding (torch-hub DINOv2's `interpolate_pos_encoding`) and the bilinear resize of
//! input images (torchvision's `Resize` on a float tensor, which is `F.interpolate` bilinear).
//!
//! burn has an `interpolate` op, but it maps output pixels with the size ratio `in / out`;
//! DINOv2 passes a *scale factor* with a 0.1 offset, so PyTorch's source coordinates are
//! `(i + 0.5) · M / (g + 0.1) − 0.5`, not `(i + 0.5) · M / g − 0.5`. Both run once per input
//! size or per image on small arrays, so doing them here, in `f64`, costs nothing and keeps
//! the semantics in one readable place.

/// DINOv2's `interpolate_offset`: the scale factor passed to `F.interpolate` is
/// `(g + 0.1) / M` rather than `g / M`. It is a historical kludge of DINO (facebookresearch/dino
/// issue 8: `floor(M · g / M)` could round down to `g − 1`), kept by DINOv2 for backward
/// compatibility, and since PyTorch derives the source coordinates from the scale factor it
/// changes every interpolated value; the pretrained features were computed with it.
pub const INTERPOLATE_OFFSET: f64 = 0.1;

/// The cubic convolution coefficient PyTorch's bicubic uses (`A = −0.75`, as OpenCV; PIL
/// uses −0.5).
const CUBIC_A: f64 = -0.75;

/// PyTorch's `cubic_convolution1`, for `|x| ≤ 1`.
fn cubic1(x: f64) -> f64 {
    ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0
}

/// PyTorch's `cubic_convolution2`, for `1 < |x| < 2`.
fn cubic2(x: f64) -> f64 {
    ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A
}

/// The four taps (clamped source indices) and weights of output index `i` along an axis of
/// `in_size` inputs, bicubic with `align_corners=False` and the given `scale_factor`
/// (output/input), as `upsample_bicubic2d` on the CPU: source coordinate
/// `(i + 0.5) / scale_factor − 0.5` (no clamping at 0 for cubic), index `min(⌊x⌋, in − 1)`,
/// fraction clamped to `[0, 1]`, taps `index − 1 … index + 2` clamped to the border.
fn bicubic_taps(i: usize, in_size: usize, scale_factor: f64) -> [(usize, f64); 4] {
    let real = (1.0 / scale_factor) * (i as f64 + 0.5) - 0.5;
    let last = in_size as isize - 1;
    let index = (real.floor() as isize).min(last);
    let t = (real - index as f64).clamp(0.0, 1.0);
    let weights = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
    let mut taps = [(0, 0.0); 4];
    for (j, (tap, w)) in taps.iter_mut().zip(weights).enumerate() {
        *tap = ((index - 1 + j as isize).clamp(0, last) as usize, w);
    }
    taps
}

/// Bicubic resize of a channels-last grid `[in_h, in_w, C]` to `[out_h, out_w, C]` with
/// PyTorch's `F.interpolate(mode="bicubic", align_corners=False, antialias=False,
/// scale_factor=(scale_h, scale_w))` semantics (see [`bicubic_taps`]). The output size is the
/// caller's; PyTorch's is `⌊in · scale⌋`.
pub(crate) fn bicubic_resize(
    src: &[f32],
    (in_h, in_w): (usize, usize),
    (out_h, out_w): (usize, usize),
    (scale_h, scale_w): (f64, f64),
    channels: usize,
) -> Vec<f32> {
    assert_eq!(
        src.len(),
        in_h * in_w * channels,
        "bicubic_resize: input size"
    );
    let rows: Vec<_> = (0..out_h).map(|y| bicubic_taps(y, in_h, scale_h)).collect();
    let cols: Vec<_> = (0..out_w).map(|x| bicubic_taps(x, in_w, scale_w)).collect();
    let mut out = Vec::with_capacity(out_h * out_w * channels);
    let mut acc = vec![0.0f64; channels];
    for row in &rows {
        for col in &cols {
            acc.iter_mut().for_each(|a| *a = 0.0);
            for &(sy, wy) in row {
                for &(sx, wx) in col {
                    let w = wy * wx;
                    let base = (sy * in_w + sx) * channels;
                    for (a, &v) in acc.iter_mut().zip(&src[base..base + channels]) {
                        *a += w * f64::from(v);
                    }
                }
            }
            out.extend(acc.iter().map(|&a| a as f32));
        }
    }
    out
}

/// torch-hub DINOv2's `interpolate_pos_encoding` on the host: `pos_embed` is the pretrained
/// `[1 + M², W]` table (CLS row first, then the `M × M` patch grid row-major); returns the
/// `[1 + grid_h · grid_w, W]` table for a `grid_h × grid_w` patch grid. The CLS row is kept as
/// is; the grid is resized bicubically with scale factors `((grid_h + 0.1)/M, (grid_w + 0.1)/M)`
/// ([`INTERPOLATE_OFFSET`]). When the grid already is `M × M`, the table is returned unchanged
/// (DINOv2 skips the interpolation there; with the offset it would not be the identity).
///
/// # Panics
/// If the table is not `1 + M²` rows of `width`, or if PyTorch's output size
/// `⌊M · (g + 0.1)/M⌋` would not be `g` (which the offset exists to prevent).
pub fn interpolate_pos_embed(
    pos_embed: &[f32],
    width: usize,
    grid_h: usize,
    grid_w: usize,
) -> Vec<f32> {
    assert!(
        width > 0 && pos_embed.len().is_multiple_of(width),
        "interpolate_pos_embed: {} values are not rows of {width}",
        pos_embed.len()
    );
    let n = pos_embed.len() / width - 1;
    let m = n.isqrt();
    assert_eq!(
        m * m,
        n,
        "interpolate_pos_embed: {n} patch positions are not a square grid"
    );
    if grid_h == m && grid_w == m {
        return pos_embed.to_vec();
    }
    let scale = |g: usize| {
        let s = (g as f64 + INTERPOLATE_OFFSET) / m as f64;
        assert_eq!(
            (m as f64 * s).floor() as usize,
            g,
            "interpolate_pos_embed: PyTorch's output size for grid {g} from {m}"
        );
        s
    };
    let grid = bicubic_resize(
        &pos_embed[width..],
        (m, m),
        (grid_h, grid_w),
        (scale(grid_h), scale(grid_w)),
        width,
    );
    let mut out = Vec::with_capacity(width + grid.len());
    out.extend_from_slice(&pos_embed[..width]);
    out.extend(grid);
    out
}

/// The two taps and weights of output index `i` along an axis, bilinear with
/// `align_corners=False` from a size (PyTorch's `upsample_bilinear2d`): source
/// `max((i + 0.5) · in/out − 0.5, 0)`, taps `⌊x⌋` and its right neighbour (the same index at the
/// border).
fn bilinear_taps(i: usize, in_size: usize, out_size: usize) -> [(usize, f64); 2] {
    let scale = in_size as f64 / out_size as f64;
    let real = (scale * (i as f64 + 0.5) - 0.5).max(0.0);
    let i0 = (real.floor() as usize).min(in_size - 1);
    let i1 = (i0 + 1).min(in_size - 1);
    let l1 = real - i0 as f64;
    [(i0, 1.0 - l1), (i1, l1)]
}

/// Bilinear resize of a channels-last `[in_h, in_w, C]` image of `u8` to `[out_h, out_w, C]`
/// floats on the 0–255 scale, PyTorch's `F.interpolate(mode="bilinear", align_corners=False)`
/// from a size. (torchvision's `Resize` adds `antialias=True`, which for an upsample such as the
/// reference's 200 → 224 gives the same weights; a downsample would differ.)
pub fn resize_bilinear(
    image: &[u8],
    (in_h, in_w): (usize, usize),
    (out_h, out_w): (usize, usize),
    channels: usize,
) -> Vec<f32> {
    assert_eq!(
        image.len(),
        in_h * in_w * channels,
        "resize_bilinear: {} bytes for {in_h}×{in_w}×{channels}",
        image.len()
    );
    let rows: Vec<_> = (0..out_h).map(|y| bilinear_taps(y, in_h, out_h)).collect();
    let cols: Vec<_> = (0..out_w).map(|x| bilinear_taps(x, in_w, out_w)).collect();
    let mut out = Vec::with_capacity(out_h * out_w * channels);
    for row in &rows {
        for col in &cols {
            for c in 0..channels {
                let mut v = 0.0f64;
                for &(sy, wy) in row {
                    for &(sx, wx) in col {
                        v += wy * wx * f64::from(image[(sy * in_w + sx) * channels + c]);
                    }
                }
                out.push(v as f32);
            }
        }
    }
    out
}
