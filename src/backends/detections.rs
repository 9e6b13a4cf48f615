//! What the detector clients share: prompt text, labels, and bringing boxes
//! and masks from the image sent back to the frame.

use image::RgbImage;

use super::{images, BackendError, Detection, DetectionReport};
use crate::pipeline::Mask;

/// A prompt as a detector label: trimmed and lower-cased.
pub fn label(text: &str) -> String {
    text.trim().to_lowercase()
}

/// The prompts worth sending: trimmed, non-empty, without case-insensitive repeats.
pub fn clean_prompts(prompts: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for p in prompts {
        let p = p.trim();
        if !p.is_empty() && !out.iter().any(|o| label(o) == label(p)) {
            out.push(p.to_string());
        }
    }
    out
}

/// The image as sent upstream and how to map its pixels back to the frame.
pub struct SentImage {
    /// PNG bytes of the (possibly shrunk) frame.
    pub png: Vec<u8>,
    pub width: u32,
    pub height: u32,
    /// Frame pixels per sent pixel, horizontally and vertically (1 when not shrunk).
    pub scale_x: f64,
    pub scale_y: f64,
}

/// Shrinks `frame` to a long edge of at most `max_edge` (0: never) and encodes it as PNG.
/// CPU work: runs on a blocking thread.
pub async fn prepare_image(frame: std::sync::Arc<RgbImage>, max_edge: u32) -> Result<SentImage, BackendError> {
    tokio::task::spawn_blocking(move || {
        let sent = images::downscale(&frame, max_edge);
        Ok(SentImage {
            png: crate::pipeline::render::encode_png(&sent),
            width: sent.width(),
            height: sent.height(),
            scale_x: frame.width() as f64 / sent.width() as f64,
            scale_y: frame.height() as f64 / sent.height() as f64,
        })
    })
    .await
    .map_err(|e| BackendError::Inference(format!("image encoding stopped: {e}")))?
}

/// The most detections of one answer that keep a mask (each is as large as the frame);
/// the others keep their box. (How many detections a run keeps is the semantic stage's
/// bound: boxes are small.)
pub const MAX_MASKS: usize = 32;
/// The most warnings about single objects one answer adds; the rest are counted.
pub const MAX_OBJECT_WARNINGS: usize = 8;
/// The largest mask read from an answer, in frame pixels: masks come at the size of
/// the image sent, which is at most the frame's.
pub const MASK_PIXELS_PER_FRAME_PIXEL: usize = 4;

/// One answer's detections, gathered within the bounds above: an upstream that answers
/// a million masked objects (its body may be 64 MiB) costs boxes and a warning, not
/// gigabytes of masks.
#[derive(Debug, Default)]
pub struct Gathered {
    report: DetectionReport,
    masks: usize,
    masks_as_boxes: usize,
    warnings_over: usize,
}

impl Gathered {
    /// Whether another mask may be kept; when not, it is counted as kept as its box.
    pub fn has_room_for_a_mask(&mut self) -> bool {
        let room = self.masks < MAX_MASKS;
        if !room {
            self.masks_as_boxes += 1;
        }
        room
    }

    pub fn push(&mut self, detection: Detection) {
        self.masks += usize::from(detection.mask.is_some());
        self.report.detections.push(detection);
    }

    pub fn warn(&mut self, warning: String) {
        if self.report.warnings.len() < MAX_OBJECT_WARNINGS {
            self.report.warnings.push(warning);
        } else {
            self.warnings_over += 1;
        }
    }

    /// The report, with what did not fit said once.
    pub fn finish(mut self, service: &str) -> DetectionReport {
        if self.warnings_over > 0 {
            self.report.warnings.push(format!(
                "{service}: {} more objects had problems like these",
                self.warnings_over
            ));
        }
        if self.masks_as_boxes > 0 {
            self.report.warnings.push(format!(
                "{service}: {} masks beyond the {MAX_MASKS} a detection pass keeps were taken as their boxes",
                self.masks_as_boxes
            ));
        }
        self.report
    }
}

/// The largest mask an answer about a `width × height` frame may hold.
pub fn max_mask_pixels(width: u32, height: u32) -> usize {
    (width as usize * height as usize).saturating_mul(MASK_PIXELS_PER_FRAME_PIXEL)
}

/// A box `[xmin, ymin, xmax, ymax]` scaled to the frame and clipped to it; `None` when not a box.
pub fn frame_box(bbox: [f64; 4], scale_x: f64, scale_y: f64, width: u32, height: u32) -> Option<[f64; 4]> {
    if bbox.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let (w, h) = (width as f64, height as f64);
    let b = [
        (bbox[0] * scale_x).clamp(0.0, w),
        (bbox[1] * scale_y).clamp(0.0, h),
        (bbox[2] * scale_x).clamp(0.0, w),
        (bbox[3] * scale_y).clamp(0.0, h),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

/// `mask` resized (nearest neighbour, pixel centres) to `width × height`.
pub fn resize_mask(mask: &Mask, width: usize, height: usize) -> Mask {
    if (mask.width(), mask.height()) == (width, height) {
        return mask.clone();
    }
    let mut out = Mask::empty(width, height);
    if mask.width() == 0 || mask.height() == 0 {
        return out;
    }
    let source_x: Vec<usize> = (0..width)
        .map(|x| (((x as f64 + 0.5) * mask.width() as f64 / width as f64) as usize).min(mask.width() - 1))
        .collect();
    for y in 0..height {
        let sy = (((y as f64 + 0.5) * mask.height() as f64 / height as f64) as usize).min(mask.height() - 1);
        let row = &mask.data()[sy * mask.width()..(sy + 1) * mask.width()];
        for (x, &sx) in source_x.iter().enumerate() {
            out.data_mut()[y * width + x] = row[sx];
        }
    }
    out
}

/// The bounding box `[xmin, ymin, xmax, ymax]` of the set pixels (pixel edges), if any.
pub fn mask_box(mask: &Mask) -> Option<[f64; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for y in 0..mask.height() {
        for x in 0..mask.width() {
            if mask.data()[y * mask.width() + x] != 0 {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x + 1);
                y1 = y1.max(y + 1);
            }
        }
    }
    (x0 != usize::MAX).then_some([x0 as f64, y0 as f64, x1 as f64, y1 as f64])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_are_trimmed_and_lower_cased() {
        assert_eq!(label("  Landing Pad with H "), "landing pad with h");
    }

    #[test]
    fn prompts_drop_empties_and_case_repeats() {
        let p = [" car", "Car", "", "person"].map(String::from);
        assert_eq!(clean_prompts(&p), vec!["car", "person"]);
    }

    #[test]
    fn boxes_scale_back_and_clip_to_the_frame() {
        assert_eq!(
            frame_box([10.0, 5.0, 20.0, 600.0], 2.0, 2.0, 100, 100),
            Some([20.0, 10.0, 40.0, 100.0])
        );
        assert_eq!(frame_box([5.0, 5.0, 5.0, 9.0], 1.0, 1.0, 100, 100), None);
        assert_eq!(frame_box([f64::NAN, 0.0, 1.0, 1.0], 1.0, 1.0, 100, 100), None);
    }

    #[test]
    fn masks_scale_up_by_nearest_neighbour() {
        let mut small = Mask::empty(2, 2);
        small.set(1, 0, true);
        let big = resize_mask(&small, 4, 4);
        let set: Vec<(usize, usize)> = (0..4)
            .flat_map(|y| (0..4).map(move |x| (x, y)))
            .filter(|&(x, y)| big.get(x, y))
            .collect();
        assert_eq!(set, vec![(2, 0), (3, 0), (2, 1), (3, 1)]);
    }

    #[test]
    fn the_box_of_a_mask_covers_its_pixels() {
        let mut mask = Mask::empty(5, 4);
        mask.set(1, 2, true);
        mask.set(3, 1, true);
        assert_eq!(mask_box(&mask), Some([1.0, 1.0, 4.0, 3.0]));
        assert_eq!(mask_box(&Mask::empty(3, 3)), None);
    }
}
