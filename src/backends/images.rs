//! Downscaling and compact encoding of the pictures sent upstream.

use std::io::Cursor;

use base64::Engine;
use image::codecs::jpeg::JpegEncoder;
use image::imageops::FilterType;
use image::{ImageBuffer, ImageEncoder, Pixel, RgbImage};

use super::BackendError;

/// JPEG quality of photos sent to a VLM: small, and no visible loss at 1024 px.
pub const JPEG_QUALITY: u8 = 88;

/// The factor (≤ 1) that brings the long side of `width × height` to at most `long_side`.
pub fn shrink_factor(width: u32, height: u32, long_side: u32) -> f64 {
    let long = width.max(height);
    if long_side == 0 || long <= long_side {
        1.0
    } else {
        long_side as f64 / long as f64
    }
}

/// The size after shrinking by [`shrink_factor`], at least 1×1.
pub fn shrunk_size(width: u32, height: u32, long_side: u32) -> (u32, u32) {
    let f = shrink_factor(width, height, long_side);
    if f >= 1.0 {
        return (width, height);
    }
    let scale = |v: u32| ((v as f64 * f).round() as u32).clamp(1, long_side);
    (scale(width), scale(height))
}

/// `image` shrunk so its long side is at most `long_side` (a copy either way).
pub fn downscale<P: Pixel + 'static>(
    image: &ImageBuffer<P, Vec<P::Subpixel>>,
    long_side: u32,
) -> ImageBuffer<P, Vec<P::Subpixel>> {
    let (w, h) = shrunk_size(image.width(), image.height(), long_side);
    if (w, h) == image.dimensions() {
        image.clone()
    } else {
        image::imageops::resize(image, w, h, FilterType::Triangle)
    }
}

/// JPEG bytes of an RGB image at [`JPEG_QUALITY`].
pub fn jpeg_rgb(image: &RgbImage) -> Result<Vec<u8>, BackendError> {
    let mut out = Cursor::new(Vec::new());
    JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .write_image(
            image.as_raw(),
            image.width(),
            image.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| BackendError::Inference(format!("cannot encode JPEG: {e}")))?;
    Ok(out.into_inner())
}

/// Standard base64 without line breaks.
pub fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// A `data:` URL of encoded image bytes.
pub fn data_url(mime: &str, bytes: &[u8]) -> String {
    format!("data:{mime};base64,{}", base64(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_within_the_limit_keep_their_size() {
        assert_eq!(shrunk_size(1024, 768, 1024), (1024, 768));
        assert_eq!(shrink_factor(640, 480, 1536), 1.0);
    }

    #[test]
    fn the_long_side_is_brought_to_the_limit_keeping_aspect() {
        assert_eq!(shrunk_size(2048, 1024, 1024), (1024, 512));
        assert_eq!(shrunk_size(1080, 1920, 1536), (864, 1536));
        let image = RgbImage::new(300, 100);
        assert_eq!(downscale(&image, 150).dimensions(), (150, 50));
    }

    #[test]
    fn extreme_aspect_ratios_keep_at_least_one_pixel() {
        assert_eq!(shrunk_size(10_000, 2, 100), (100, 1));
    }

    #[test]
    fn data_urls_carry_the_mime_type_and_decodable_bytes() {
        let image = RgbImage::from_pixel(4, 3, image::Rgb([10, 200, 30]));
        let url = data_url("image/png", &crate::pipeline::render::encode_png(&image));
        let payload = url.strip_prefix("data:image/png;base64,").unwrap();
        let bytes = base64::engine::general_purpose::STANDARD.decode(payload).unwrap();
        assert_eq!(image::load_from_memory(&bytes).unwrap().to_rgb8(), image);
    }

    #[test]
    fn jpeg_encoding_gives_a_jpeg() {
        let bytes = jpeg_rgb(&RgbImage::new(8, 8)).unwrap();
        assert_eq!(&bytes[..2], &[0xFF, 0xD8]);
    }
}
