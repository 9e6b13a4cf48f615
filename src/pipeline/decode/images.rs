//! One image from its encoded bytes (a frame, a depth map, a mask), its size
//! checked against the limits from its header before any pixel is allocated.

use std::io::Cursor;

use image::{DynamicImage, ExtendedColorType, ImageDecoder, ImageFormat, ImageReader, RgbImage};

use super::DecodeLimits;
use crate::pipeline::{Mask, PipelineError, Plane};
/// The most bytes a decoder may hold per pixel (16-bit RGBA), with slack for its own tables.
pub(super) const BYTES_PER_PIXEL_BUDGET: u64 = 8;
const DECODER_SLACK_BYTES: u64 = 64 * 1024 * 1024;

fn undecodable(what: &str, reason: impl std::fmt::Display) -> PipelineError {
    PipelineError::Undecodable {
        what: what.to_string(),
        reason: reason.to_string(),
    }
}

/// A decoder for `bytes` (format sniffed from the content) whose size has
/// been checked against the limit; no pixel buffer is allocated yet.
pub(super) fn checked_decoder<'a>(
    bytes: &'a [u8],
    what: &str,
    limits: DecodeLimits,
) -> Result<(ImageFormat, impl ImageDecoder + 'a), PipelineError> {
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| undecodable(what, e))?;
    let Some(format) = reader.format() else {
        return Err(undecodable(what, "the content is not a known image format"));
    };
    let mut reader = reader;
    let mut header_limits = image::Limits::default();
    header_limits.max_alloc = Some(DECODER_SLACK_BYTES);
    reader.limits(header_limits);
    let mut decoder = reader.into_decoder().map_err(|e| undecodable(what, e))?;
    let (width, height) = decoder.dimensions();
    if width as u64 * height as u64 > limits.max_pixels {
        return Err(PipelineError::TooLarge {
            what: what.to_string(),
            width,
            height,
            limit: limits.max_pixels,
        });
    }
    if width == 0 || height == 0 {
        return Err(undecodable(what, format!("the image is {width}x{height} pixels")));
    }
    let mut pixel_limits = image::Limits::default();
    pixel_limits.max_image_width = Some(width);
    pixel_limits.max_image_height = Some(height);
    pixel_limits.max_alloc = Some(width as u64 * height as u64 * BYTES_PER_PIXEL_BUDGET + DECODER_SLACK_BYTES);
    decoder.set_limits(pixel_limits).map_err(|e| undecodable(what, e))?;
    Ok((format, decoder))
}

fn decode_checked(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<DynamicImage, PipelineError> {
    let (_, decoder) = checked_decoder(bytes, what, limits)?;
    DynamicImage::from_decoder(decoder).map_err(|e| undecodable(what, e))
}

/// Decodes one RGB frame (PNG, JPEG or WebP; alpha and gray are converted).
///
/// The format is found from the content, not a name. Alpha is dropped (not
/// composited); 16-bit channels are scaled to 8 bits.
pub fn decode_frame(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<RgbImage, PipelineError> {
    Ok(decode_checked(bytes, what, limits)?.into_rgb8())
}

/// Decodes a depth map: an 8- or 16-bit grayscale PNG, values as they are.
///
/// Anything else is refused with [`PipelineError::NotGrayscale`]: an RGB or
/// gray-alpha PNG, and depth in JPEG or WebP (lossy, 8-bit colour). Taking
/// the luminance of a colour picture would silently turn a colour-mapped
/// depth visualisation into wrong depth, so it is not done. Gray PNGs of 1,
/// 2 or 4 bits are read as their 8-bit expansion.
pub fn decode_depth(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<Plane, PipelineError> {
    let decoder = depth_decoder(bytes, what, limits)?;
    let (width, height) = decoder.dimensions();
    let data: Vec<f32> = match DynamicImage::from_decoder(decoder).map_err(|e| undecodable(what, e))? {
        DynamicImage::ImageLuma8(img) => img.into_raw().into_iter().map(f32::from).collect(),
        DynamicImage::ImageLuma16(img) => img.into_raw().into_iter().map(f32::from).collect(),
        other => {
            return Err(PipelineError::NotGrayscale {
                what: what.to_string(),
                found: format!("a PNG decoded as {:?}", other.color()),
            })
        }
    };
    Ok(Plane::from_vec(width as usize, height as usize, data))
}

/// A depth map's decoder, its header checked: a grayscale PNG within the limits.
pub(super) fn depth_decoder<'a>(
    bytes: &'a [u8],
    what: &str,
    limits: DecodeLimits,
) -> Result<impl ImageDecoder + 'a, PipelineError> {
    let (format, decoder) = checked_decoder(bytes, what, limits)?;
    let not_gray = |found: String| PipelineError::NotGrayscale {
        what: what.to_string(),
        found,
    };
    if format != ImageFormat::Png {
        return Err(not_gray(format!("a {format:?} image")));
    }
    let original = decoder.original_color_type();
    let gray = matches!(
        original,
        ExtendedColorType::L1
            | ExtendedColorType::L2
            | ExtendedColorType::L4
            | ExtendedColorType::L8
            | ExtendedColorType::L16
    );
    if !gray {
        return Err(not_gray(format!("a PNG of colour type {original:?}")));
    }
    Ok(decoder)
}

/// Decodes a binary mask PNG: a pixel is set when its gray value is `>= 128`.
///
/// Colour masks are read by their luminance and 16-bit ones scaled to 8
/// bits first; alpha is ignored.
pub fn decode_mask(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<Mask, PipelineError> {
    let gray = decode_checked(bytes, what, limits)?.into_luma8();
    let (width, height) = (gray.width() as usize, gray.height() as usize);
    let data = gray.into_raw().into_iter().map(|v| (v >= 128) as u8).collect();
    Ok(Mask::from_vec(width, height, data))
}

#[cfg(test)]
mod tests {
    use super::super::test_images::*;
    use super::*;
    use image::codecs::jpeg::JpegEncoder;
    use image::ImageEncoder;

    fn limits() -> DecodeLimits {
        DecodeLimits::default()
    }

    #[test]
    fn frames_decode_from_png_jpeg_and_webp_by_content() {
        for bytes in [rgb_png(8, 6).to_vec(), jpeg(8, 6), webp(8, 6)] {
            let frame = decode_frame(&bytes, "frame 1", limits()).unwrap();
            assert_eq!(frame.dimensions(), (8, 6));
        }
    }

    #[test]
    fn gray_and_alpha_frames_become_rgb() {
        let rgba = png(2, 1, ExtendedColorType::Rgba8, &[10, 20, 30, 0, 40, 50, 60, 255]);
        assert_eq!(
            decode_frame(&rgba, "frame 1", limits()).unwrap().as_raw(),
            &vec![10, 20, 30, 40, 50, 60]
        );
        let gray = gray_png(1, 1, 77);
        assert_eq!(
            decode_frame(&gray, "frame 1", limits()).unwrap().as_raw(),
            &vec![77, 77, 77]
        );
    }

    #[test]
    fn bytes_that_are_no_image_are_refused_by_name() {
        let err = decode_frame(b"hello, world", "frame 2", limits()).unwrap_err();
        assert!(matches!(err, PipelineError::Undecodable { .. }));
        assert!(err.to_string().contains("frame 2"), "{err}");
        let mut truncated = rgb_png(20, 20).to_vec();
        truncated.truncate(truncated.len() / 2);
        assert!(matches!(
            decode_frame(&truncated, "frame 1", limits()),
            Err(PipelineError::Undecodable { .. })
        ));
    }

    #[test]
    fn a_huge_header_is_refused_before_any_pixel_is_allocated() {
        let bytes = png_header_only(60_000, 60_000);
        let err = decode_frame(&bytes, "frame 1", limits()).unwrap_err();
        assert_eq!(
            err,
            PipelineError::TooLarge {
                what: "frame 1".into(),
                width: 60_000,
                height: 60_000,
                limit: 40_000_000
            }
        );
        let tight = DecodeLimits {
            max_pixels: 99,
            ..DecodeLimits::default()
        };
        assert!(matches!(
            decode_depth(&gray_png(10, 10, 0), "depth 1", tight),
            Err(PipelineError::TooLarge { .. })
        ));
        assert!(decode_depth(&gray_png(9, 11, 0), "depth 1", tight).is_ok());
    }

    #[test]
    fn depth_keeps_8_and_16_bit_values() {
        let d8 = decode_depth(&png(2, 1, ExtendedColorType::L8, &[3, 250]), "depth 1", limits()).unwrap();
        assert_eq!(d8.data, vec![3.0, 250.0]);
        // 16-bit PNG samples are big-endian in the file; the encoder takes native order.
        let samples: Vec<u8> = [1000u16, 65535].iter().flat_map(|v| v.to_ne_bytes()).collect();
        let d16 = decode_depth(&png(2, 1, ExtendedColorType::L16, &samples), "depth 1", limits()).unwrap();
        assert_eq!(d16.data, vec![1000.0, 65535.0]);
    }

    #[test]
    fn colour_or_lossy_depth_is_refused_as_not_grayscale() {
        let err = decode_depth(&rgb_png(4, 4), "depth 3", limits()).unwrap_err();
        assert!(matches!(err, PipelineError::NotGrayscale { .. }), "{err}");
        assert!(err.to_string().contains("depth 3"), "{err}");
        let la = png(1, 1, ExtendedColorType::La8, &[1, 2]);
        assert!(matches!(
            decode_depth(&la, "depth 1", limits()),
            Err(PipelineError::NotGrayscale { .. })
        ));
        let mut jpeg = Vec::new();
        JpegEncoder::new(&mut jpeg)
            .write_image(&[9; 16], 4, 4, ExtendedColorType::L8)
            .unwrap();
        assert!(matches!(
            decode_depth(&jpeg, "depth 1", limits()),
            Err(PipelineError::NotGrayscale { .. })
        ));
    }

    #[test]
    fn mask_pixels_are_set_from_128() {
        let m = decode_mask(
            &png(4, 1, ExtendedColorType::L8, &[0, 127, 128, 255]),
            "hazard mask",
            limits(),
        )
        .unwrap();
        assert_eq!(m.data(), vec![0, 0, 1, 1]);
    }
}
