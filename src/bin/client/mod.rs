//! What the client tools (`seesay-load`, `seesay-soak`) share: the batch they post, its
//! multipart body, and figures of the server's process from /proc.

use bytes::Bytes;
use image::{DynamicImage, ImageBuffer, Luma, Rgb, RgbImage};
use seesay::pipeline::decode::EncodedBatch;

/// The `q` quantile (nearest rank) of `values`; NaN when there are none.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let rank = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[rank]
}

/// The most resident memory the process has had (VmHWM), in KiB.
pub fn peak_memory_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Frames with texture and a dark square; depth with flat ground and a raised box.
pub fn make_batch(frames: usize, width: u32, height: u32) -> EncodedBatch {
    let png = |image: DynamicImage| {
        let mut out = std::io::Cursor::new(Vec::new());
        image
            .write_to(&mut out, image::ImageFormat::Png)
            .expect("PNG encoding of an in-memory image");
        Bytes::from(out.into_inner())
    };
    let frame = |shift: u32| {
        let image: RgbImage = ImageBuffer::from_fn(width, height, |x, y| {
            let noise = ((x.wrapping_mul(31) ^ y.wrapping_mul(17)).wrapping_add(shift * 7) % 23) as u8;
            Rgb([
                ((x * 200) / width) as u8 + noise,
                ((y * 200) / height) as u8 + noise,
                90 + noise,
            ])
        });
        png(DynamicImage::ImageRgb8(image))
    };
    let depth: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(width, height, |x, y| {
        let raised = x > width / 2 && x < 3 * width / 4 && y > height / 2 && y < 3 * height / 4;
        Luma([if raised { 40_000 } else { 10_000 + (y * 8) as u16 }])
    });
    let depth = png(DynamicImage::ImageLuma16(depth));
    EncodedBatch {
        frames: (0..frames).map(|i| frame(i as u32)).collect(),
        depth: vec![depth; frames],
        hazard_mask: None,
    }
}

/// The batch as a multipart body with these options: (content type, bytes).
pub fn multipart(batch: &EncodedBatch, options: &str) -> (String, Bytes) {
    let boundary = "seesay-load-7c1e9";
    let mut body = Vec::new();
    let parts = batch
        .frames
        .iter()
        .map(|b| ("frame", b))
        .chain(batch.depth.iter().map(|b| ("depth", b)));
    for (i, (name, bytes)) in parts.enumerate() {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}{i}.png\"\r\n\
                 Content-Type: image/png\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"options\"\r\nContent-Type: application/json\r\n\r\n\
             {options}\r\n--{boundary}--\r\n"
        )
        .as_bytes(),
    );
    (format!("multipart/form-data; boundary={boundary}"), Bytes::from(body))
}
