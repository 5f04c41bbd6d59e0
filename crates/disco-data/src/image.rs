//! Camera images: 8-bit RGB frames ([`RgbImage`], disco-io's), stored as PNG in LeRobot's
//! image columns.
//!
//! LeRobot (through HF `datasets.Image()`) keeps an image feature in the parquet data files
//! as a `struct<bytes: binary, path: string>` column holding the encoded file; DiSCo writes
//! lossless PNG there (`path` null), so a frame read back has exactly the pixels written.
//! PNG is encoded with the `png` crate's fast DEFLATE setting: rendered frames (flat shading,
//! large uniform areas) compress well with it, and it costs a fraction of a millisecond
//! per 200 × 200 frame, well below rendering it.
//!
//! Statistics follow LeRobot's `compute_episode_stats` for images: per channel, over every
//! pixel of every frame, of the values scaled to [0, 1]; stored with shape `[3, 1, 1]` (so they
//! broadcast over `[C, H, W]`). LeRobot samples frames and downsamples them for this; here all
//! pixels are counted, exactly (integer sums), and `count` is the number of frames.

pub use disco_io::{ImageView, RgbImage};
use disco_io::{PngCompression, PngError};

use crate::stats::FeatureStats;

/// The size of an image feature (3 channels, RGB).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ImageSize {
    pub height: usize,
    pub width: usize,
}

impl std::fmt::Display for ImageSize {
    /// `W×H`, e.g. `200×200`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}×{}", self.width, self.height)
    }
}

/// Appends the PNG encoding of `img` to `out` (at the fast setting, see the module docs).
pub(crate) fn encode_png(img: ImageView<'_>, out: &mut Vec<u8>) -> Result<(), PngError> {
    disco_io::encode_png(img, PngCompression::Fast, out)
}

/// Decodes a PNG of any colour type and bit depth to 8-bit RGB ([`RgbImage::from_png`]).
pub(crate) fn decode_png(bytes: &[u8]) -> Result<RgbImage, PngError> {
    RgbImage::from_png(bytes)
}

/// Exact per-channel pixel sums of a set of frames, from which the [0, 1]-scaled stats follow.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct PixelSums {
    frames: u64,
    pixels: u64,
    min: [u8; 3],
    max: [u8; 3],
    sum: [u64; 3],
    sum_sq: [u64; 3],
}

impl Default for PixelSums {
    fn default() -> Self {
        PixelSums {
            frames: 0,
            pixels: 0,
            min: [u8::MAX; 3],
            max: [0; 3],
            sum: [0; 3],
            sum_sq: [0; 3],
        }
    }
}

impl PixelSums {
    /// Adds one frame of row-major RGB bytes.
    pub fn add(&mut self, rgb: &[u8]) {
        let (mut sum, mut sq) = ([0u64; 3], [0u64; 3]);
        let (mut lo, mut hi) = (self.min, self.max);
        for px in rgb.chunks_exact(3) {
            for c in 0..3 {
                let v = px[c];
                sum[c] += u64::from(v);
                sq[c] += u64::from(v) * u64::from(v);
                lo[c] = lo[c].min(v);
                hi[c] = hi[c].max(v);
            }
        }
        for c in 0..3 {
            self.sum[c] += sum[c];
            self.sum_sq[c] += sq[c];
        }
        self.min = lo;
        self.max = hi;
        self.frames += 1;
        self.pixels += (rgb.len() / 3) as u64;
    }

    /// Per-channel min/max/mean/std of the values / 255, shape `[3, 1, 1]`, count = frames.
    pub fn to_stats(&self) -> FeatureStats {
        let mut s = FeatureStats::from_fn(3, self.frames as usize, |_, _| 0.0);
        s.shape = vec![3, 1, 1];
        if self.pixels == 0 {
            return s;
        }
        let n = self.pixels as f64;
        for c in 0..3 {
            // var · n² · 255² = n·Σx² − (Σx)², exact in integers.
            let num = u128::from(self.pixels) * u128::from(self.sum_sq[c])
                - u128::from(self.sum[c]) * u128::from(self.sum[c]);
            s.min[c] = f64::from(self.min[c]) / 255.0;
            s.max[c] = f64::from(self.max[c]) / 255.0;
            s.mean[c] = self.sum[c] as f64 / (n * 255.0);
            s.std[c] = (num as f64).sqrt() / (n * 255.0);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_exactly() {
        let mut img = RgbImage::new(5, 3);
        for (i, v) in img.rgb.iter_mut().enumerate() {
            *v = (i * 37 % 256) as u8;
        }
        let mut bytes = Vec::new();
        encode_png(img.view(), &mut bytes).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(decode_png(&bytes).unwrap(), img);
        assert!(decode_png(&bytes[..bytes.len() / 2]).is_err());
        assert!(decode_png(b"not a png").is_err());
    }

    #[test]
    fn pixel_stats_are_exact() {
        // Two 1×2 frames: red channel 0, 255, 51, 51 -> mean 357/4/255 = 0.35.
        let mut s = PixelSums::default();
        s.add(&[0, 10, 7, 255, 10, 7]);
        s.add(&[51, 10, 7, 51, 10, 7]);
        let st = s.to_stats();
        assert_eq!(st.shape, vec![3, 1, 1]);
        assert_eq!(st.count, 2);
        assert_eq!(st.min, vec![0.0, 10.0 / 255.0, 7.0 / 255.0]);
        assert_eq!(st.max, vec![1.0, 10.0 / 255.0, 7.0 / 255.0]);
        assert!((st.mean[0] - 0.35).abs() < 1e-15);
        let r = [0.0, 1.0, 0.2, 0.2];
        let var = r.iter().map(|x: &f64| (x - 0.35).powi(2)).sum::<f64>() / 4.0;
        assert!((st.std[0] - var.sqrt()).abs() < 1e-15);
        assert_eq!(st.std[1], 0.0);
    }
}
