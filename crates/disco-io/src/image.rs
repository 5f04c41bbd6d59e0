//! The 8-bit RGB image and its PNG encoding (the `png` crate, the one encoder of the tree).
//!
//! Rendered frames, dataset camera columns and report charts are all [`RgbImage`]s (or
//! [`ImageView`]s of someone else's buffer) and all become PNG through [`encode_png`]. The
//! compression is the caller's: dataset frames use [`PngCompression::Fast`] (a fraction of a
//! millisecond per 200 × 200 frame, well below rendering it), single files the encoder's
//! default.

use std::path::Path;

use crate::{write_atomic, IoError};

/// An 8-bit RGB image, row-major from the top-left pixel (`rgb[(y * width + x) * 3 + c]`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// A borrowed 8-bit RGB image (row-major, 3 bytes per pixel), e.g. a renderer's frame buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageView<'a> {
    pub width: usize,
    pub height: usize,
    pub rgb: &'a [u8],
}

impl<'a> ImageView<'a> {
    pub fn new(width: usize, height: usize, rgb: &'a [u8]) -> Self {
        ImageView { width, height, rgb }
    }
}

/// How hard [`encode_png`] compresses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PngCompression {
    /// The `png` crate's default settings (balanced DEFLATE, adaptive filtering).
    #[default]
    Default,
    /// `png::Compression::Fast`: fdeflate's PNG-tuned fast mode, for frames written by the
    /// thousand.
    Fast,
}

/// A PNG that could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct PngError(pub String);

impl RgbImage {
    /// A black image.
    pub fn new(width: usize, height: usize) -> RgbImage {
        RgbImage {
            width,
            height,
            rgb: vec![0; width * height * 3],
        }
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// A borrowed view.
    pub fn view(&self) -> ImageView<'_> {
        ImageView::new(self.width, self.height, &self.rgb)
    }

    /// The PNG encoding of the image.
    pub fn to_png(&self, compression: PngCompression) -> Result<Vec<u8>, PngError> {
        let mut out = Vec::new();
        encode_png(self.view(), compression, &mut out)?;
        Ok(out)
    }

    /// Decodes a PNG of any colour type and bit depth to 8-bit RGB (alpha dropped, gray
    /// replicated), as PIL's `convert("RGB")` would.
    pub fn from_png(bytes: &[u8]) -> Result<RgbImage, PngError> {
        let err = |e: png::DecodingError| PngError(e.to_string());
        let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
        dec.set_transformations(png::Transformations::normalize_to_color8());
        let mut reader = dec.read_info().map_err(err)?;
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| PngError("image too large".into()))?;
        let mut buf = vec![0u8; size];
        let info = reader.next_frame(&mut buf).map_err(err)?;
        let (w, h) = (info.width as usize, info.height as usize);
        let channels = match info.color_type {
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Indexed => {
                return Err(PngError("indexed colour left unexpanded".into()))
            }
        };
        let mut rgb = Vec::with_capacity(w * h * 3);
        for row in buf.chunks(info.line_size).take(h) {
            for px in row[..w * channels].chunks_exact(channels) {
                match channels {
                    3 | 4 => rgb.extend_from_slice(&px[..3]),
                    _ => rgb.extend_from_slice(&[px[0]; 3]),
                }
            }
        }
        Ok(RgbImage {
            width: w,
            height: h,
            rgb,
        })
    }

    /// Writes the image to `path` as a PNG (the encoder's default compression), atomically
    /// ([`write_atomic`]): a reader never sees a half-written file.
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<(), IoError> {
        let path = path.as_ref();
        let png = self.to_png(PngCompression::Default).map_err(|e| {
            IoError::new(
                path,
                std::io::Error::new(std::io::ErrorKind::InvalidInput, e),
            )
        })?;
        write_atomic(path, &png)
    }
}

/// Appends the PNG encoding of `img` (8-bit RGB) to `out`.
pub fn encode_png(
    img: ImageView<'_>,
    compression: PngCompression,
    out: &mut Vec<u8>,
) -> Result<(), PngError> {
    let err = |e: png::EncodingError| PngError(e.to_string());
    let mut enc = png::Encoder::new(&mut *out, img.width as u32, img.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    match compression {
        // Nothing set: the encoder's defaults, byte for byte.
        PngCompression::Default => {}
        PngCompression::Fast => enc.set_compression(png::Compression::Fast),
    }
    let mut w = enc.write_header().map_err(err)?;
    w.write_image_data(img.rgb).map_err(err)?;
    w.finish().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for (i, v) in img.rgb.iter_mut().enumerate() {
            *v = (i * 37 % 251) as u8;
        }
        img
    }

    #[test]
    fn png_round_trips_at_both_compressions() {
        let img = pattern(7, 5);
        for c in [PngCompression::Default, PngCompression::Fast] {
            let png = img.to_png(c).unwrap();
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
            assert_eq!(RgbImage::from_png(&png).unwrap(), img);
        }
    }

    #[test]
    fn saved_png_decodes_to_the_same_pixels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frame.png");
        let img = pattern(4, 3);
        img.save_png(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes, img.to_png(PngCompression::Default).unwrap());
        assert_eq!(RgbImage::from_png(&bytes).unwrap(), img);
        let i = (2 * 4 + 1) * 3;
        assert_eq!(
            img.pixel(1, 2),
            [img.rgb[i], img.rgb[i + 1], img.rgb[i + 2]]
        );
    }

    #[test]
    fn gray_and_alpha_decode_to_rgb() {
        let mut bytes = Vec::new();
        let mut enc = png::Encoder::new(&mut bytes, 2, 1);
        enc.set_color(png::ColorType::GrayscaleAlpha);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&[10, 255, 200, 0])
            .unwrap();
        let img = RgbImage::from_png(&bytes).unwrap();
        assert_eq!(img.rgb, [10, 10, 10, 200, 200, 200]);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(RgbImage::from_png(b"not a png").is_err());
        let short = ImageView::new(2, 2, &[0; 3]);
        assert!(encode_png(short, PngCompression::Default, &mut Vec::new()).is_err());
        let dir = tempfile::tempdir().unwrap();
        let bad = RgbImage {
            width: 2,
            height: 2,
            rgb: vec![0; 3],
        };
        let path = dir.path().join("bad.png");
        let err = bad.save_png(&path).unwrap_err();
        assert!(err.to_string().contains("bad.png"), "{err}");
        assert!(!path.exists());
    }
}
