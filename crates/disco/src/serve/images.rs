//! Camera frames from the wire: PNG, JPEG or raw RGB, decoded to row-major 8-bit RGB after
//! their size is checked from the header alone (a small PNG or JPEG cannot make the server
//! allocate a huge frame).

use disco_rpc::v1::{image::Data, Image};
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// `(height, width, rgb)` of `image`, whose sides must be at most `max_side`; an error says
/// what is wrong after the field's name (`.raw is 2000×2000; at most 1024×1024`).
pub fn decode(image: &Image, max_side: u32) -> Result<(usize, usize, Vec<u8>), String> {
    let check = |what: &str, h: u32, w: u32| {
        if h > max_side || w > max_side || h == 0 || w == 0 {
            Err(format!(".{what} is {h}×{w}; at most {max_side}×{max_side}"))
        } else {
            Ok(())
        }
    };
    match &image.data {
        None => Err(" has no data (png, jpeg or raw)".into()),
        Some(Data::Raw(raw)) => {
            check("raw", raw.height, raw.width)?;
            let want = raw.height as usize * raw.width as usize * 3;
            if raw.rgb.len() != want {
                return Err(format!(
                    ".raw.rgb has {} bytes; {}×{}×3 is {want}",
                    raw.rgb.len(),
                    raw.height,
                    raw.width
                ));
            }
            Ok((raw.height as usize, raw.width as usize, raw.rgb.clone()))
        }
        Some(Data::Png(bytes)) => {
            let (w, h) = png_size(bytes).ok_or(".png is not a PNG")?;
            check("png", h, w)?;
            let img = disco_io::RgbImage::from_png(bytes).map_err(|e| format!(".png: {e}"))?;
            Ok((img.height, img.width, img.rgb))
        }
        Some(Data::Jpeg(bytes)) => {
            let options = DecoderOptions::default()
                .jpeg_set_out_colorspace(ColorSpace::RGB)
                .set_max_width(max_side as usize)
                .set_max_height(max_side as usize);
            let mut decoder =
                zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
            decoder
                .decode_headers()
                .map_err(|e| format!(".jpeg: {e:?}"))?;
            let info = decoder.info().ok_or(".jpeg has no header")?;
            check("jpeg", info.height.into(), info.width.into())?;
            let rgb = decoder.decode().map_err(|e| format!(".jpeg: {e:?}"))?;
            Ok((info.height.into(), info.width.into(), rgb))
        }
    }
}

/// The width and height a PNG's header (IHDR) declares.
fn png_size(bytes: &[u8]) -> Option<(u32, u32)> {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if bytes.len() < 24 || &bytes[..8] != SIGNATURE || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let word = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    Some((word(16), word(20)))
}

#[cfg(test)]
mod tests {
    use disco_rpc::v1::RawImage;

    use super::*;

    fn png(data: Vec<u8>) -> Image {
        Image {
            camera: "static".into(),
            data: Some(Data::Png(data)),
        }
    }

    #[test]
    fn a_png_decodes_to_the_raw_frame_it_was_encoded_from() {
        let mut img = disco_io::RgbImage::new(5, 3);
        for (i, v) in img.rgb.iter_mut().enumerate() {
            *v = (i * 7 % 251) as u8;
        }
        let bytes = img.to_png(disco_io::PngCompression::Fast).unwrap();
        assert_eq!(png_size(&bytes), Some((5, 3)));
        assert_eq!(decode(&png(bytes), 8).unwrap(), (3, 5, img.rgb.clone()));
        let raw = Image {
            camera: "static".into(),
            data: Some(Data::Raw(RawImage {
                rgb: img.rgb.clone(),
                height: 3,
                width: 5,
            })),
        };
        assert_eq!(decode(&raw, 8).unwrap(), (3, 5, img.rgb));
    }

    #[test]
    fn sizes_are_checked_before_decoding() {
        let mut bomb = disco_io::RgbImage::new(4, 4)
            .to_png(Default::default())
            .unwrap();
        bomb[16..20].copy_from_slice(&60_000u32.to_be_bytes());
        assert_eq!(
            decode(&png(bomb), 1024).unwrap_err(),
            ".png is 4×60000; at most 1024×1024"
        );
        assert_eq!(
            decode(&png(b"GIF89a".to_vec()), 8).unwrap_err(),
            ".png is not a PNG"
        );
        let jpeg = Image {
            camera: "static".into(),
            data: Some(Data::Jpeg(vec![0xff, 0xd8, 0xff, 0xd9])),
        };
        assert!(decode(&jpeg, 8).unwrap_err().starts_with(".jpeg"));
    }
}
