//! Small encoded images for the decoders' tests: real PNG, JPEG and WebP, and
//! headers that claim sizes their data does not have.

use bytes::Bytes;
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::codecs::webp::WebPEncoder;
use image::{ExtendedColorType, ImageEncoder};

pub fn png(width: u32, height: u32, colour: ExtendedColorType, data: &[u8]) -> Bytes {
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(data, width, height, colour)
        .unwrap();
    Bytes::from(out)
}

pub fn rgb_png(width: u32, height: u32) -> Bytes {
    png(
        width,
        height,
        ExtendedColorType::Rgb8,
        &vec![90; (width * height * 3) as usize],
    )
}

pub fn gray_png(width: u32, height: u32, value: u8) -> Bytes {
    png(
        width,
        height,
        ExtendedColorType::L8,
        &vec![value; (width * height) as usize],
    )
}

fn push_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    let mut chunk = kind.to_vec();
    chunk.extend_from_slice(data);
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&crc32fast::hash(&chunk).to_be_bytes());
}

/// A PNG claiming `width × height` 8-bit RGB pixels, with an empty image data chunk.
pub fn png_header_only(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut header = width.to_be_bytes().to_vec();
    header.extend_from_slice(&height.to_be_bytes());
    header.extend_from_slice(&[8, 2, 0, 0, 0]);
    push_chunk(&mut out, b"IHDR", &header);
    push_chunk(&mut out, b"IDAT", &[]);
    push_chunk(&mut out, b"IEND", &[]);
    out
}

pub fn jpeg(width: u32, height: u32) -> Vec<u8> {
    let data: Vec<u8> = (0..width * height * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut out = Vec::new();
    JpegEncoder::new(&mut out)
        .write_image(&data, width, height, ExtendedColorType::Rgb8)
        .unwrap();
    out
}

pub fn webp(width: u32, height: u32) -> Vec<u8> {
    let data: Vec<u8> = (0..width * height * 3).map(|i| (i * 5 % 253) as u8).collect();
    let mut out = Vec::new();
    WebPEncoder::new_lossless(&mut out)
        .write_image(&data, width, height, ExtendedColorType::Rgb8)
        .unwrap();
    out
}

pub fn depth16_png(width: u32, height: u32) -> Vec<u8> {
    let samples: Vec<u8> = (0..width * height)
        .flat_map(|i| ((i * 977) as u16).to_ne_bytes())
        .collect();
    png(width, height, ExtendedColorType::L16, &samples).to_vec()
}

/// A small real JPEG whose frame header (SOF0) is changed to claim `width × height`.
pub fn jpeg_header_only(width: u16, height: u16) -> Vec<u8> {
    let mut out = jpeg(16, 12);
    let sof = out.windows(2).position(|w| w == [0xff, 0xc0]).unwrap();
    out[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
    out
}

/// A lossless WebP whose header claims `width × height` (at most 16384 a side).
pub fn webp_header_only(width: u32, height: u32) -> Vec<u8> {
    let bits = (width - 1) | (height - 1) << 14;
    let mut chunk = vec![0x2f];
    chunk.extend_from_slice(&bits.to_le_bytes());
    chunk.extend_from_slice(&[0; 8]);
    let mut out = b"RIFF".to_vec();
    out.extend_from_slice(&(4 + 8 + chunk.len() as u32).to_le_bytes());
    out.extend_from_slice(b"WEBPVP8L");
    out.extend_from_slice(&(chunk.len() as u32).to_le_bytes());
    out.extend_from_slice(&chunk);
    out
}
