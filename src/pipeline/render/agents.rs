//! What the VLM agents see, as the paper describes it and the prompts say:
//! the frame tinted green where safe and red where unsafe, and that overlay
//! with every candidate circle outlined and numbered by its index.

use image::{Rgb, RgbImage};

use super::{draw_ring, line_width};
use crate::pipeline::candidates::Candidate;
use crate::pipeline::font::{draw_label, label_scale};
use crate::pipeline::Mask;

/// Tint of safe pixels in the overlays.
pub const SAFE_COLOUR: [u8; 3] = [0, 200, 0];
/// Tint of unsafe pixels in the overlays.
pub const UNSAFE_COLOUR: [u8; 3] = [220, 0, 0];
/// Weight of the tint, out of 256 (the frame keeps the rest).
const TINT_WEIGHT: u16 = 115;

/// Outline colour of the candidate circles.
const CANDIDATE_COLOUR: Rgb<u8> = Rgb([255, 255, 255]);

/// The frame with safe pixels tinted green and unsafe ones red, translucent.
///
/// A mask of another size than the frame tints nothing beyond the pixels they share.
pub fn safety_overlay(frame: &RgbImage, unsafe_mask: &Mask) -> RgbImage {
    let mut out = frame.clone();
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    if (unsafe_mask.width(), unsafe_mask.height()) != (w, h) {
        return out;
    }
    let keep = 256 - TINT_WEIGHT;
    let blend = |c: u8, t: u8| ((c as u16 * keep + t as u16 * TINT_WEIGHT) >> 8) as u8;
    for (px, &m) in out.as_mut().chunks_exact_mut(3).zip(unsafe_mask.data()) {
        let tint = if m != 0 { UNSAFE_COLOUR } else { SAFE_COLOUR };
        px[0] = blend(px[0], tint[0]);
        px[1] = blend(px[1], tint[1]);
        px[2] = blend(px[2], tint[2]);
    }
    out
}

/// The overlay with every candidate circle drawn and numbered by its index.
pub fn candidates_overlay(overlay: &RgbImage, candidates: &[Candidate]) -> RgbImage {
    let mut out = overlay.clone();
    let (thickness, scale) = (line_width(&out), label_scale(out.width(), out.height()));
    for c in candidates {
        draw_ring(&mut out, c.cx, c.cy, c.r, thickness, CANDIDATE_COLOUR);
    }
    for c in candidates {
        draw_label(&mut out, &c.index.to_string(), c.cx, c.cy, scale, CANDIDATE_COLOUR);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_tints_safe_green_and_unsafe_red() {
        let frame = RgbImage::from_pixel(2, 1, Rgb([100, 100, 100]));
        let out = safety_overlay(&frame, &Mask::from_vec(2, 1, vec![0, 1]));
        let (safe, unsafe_px) = (out.get_pixel(0, 0), out.get_pixel(1, 0));
        assert!(safe[1] > safe[0] && safe[1] > safe[2], "{safe:?}");
        assert!(
            unsafe_px[0] > unsafe_px[1] && unsafe_px[0] > unsafe_px[2],
            "{unsafe_px:?}"
        );
        // Translucent: the frame still shows through.
        assert!(safe[0] > 0 && unsafe_px[1] > 0);
    }

    fn candidate(index: usize, cx: f64, cy: f64) -> Candidate {
        Candidate {
            index,
            cx,
            cy,
            r: 100.0,
            safe_ratio: 1.0,
            area_px: 31417,
            ground: None,
        }
    }

    #[test]
    fn candidate_circles_are_outlined_and_labelled() {
        let base = RgbImage::from_pixel(1280, 720, Rgb([0, 90, 0]));
        let out = candidates_overlay(&base, &[candidate(12, 300.0, 300.0)]);
        // The outline passes through (300, 201) and (399, 300).
        assert_eq!(*out.get_pixel(300, 201), CANDIDATE_COLOUR);
        assert_eq!(*out.get_pixel(399, 300), CANDIDATE_COLOUR);
        // Inside, away from the label, the overlay is unchanged.
        assert_eq!(*out.get_pixel(250, 250), Rgb([0, 90, 0]));
        // The label's dark box sits on the centre.
        assert_eq!(*out.get_pixel(300, 300 - 10), Rgb([20, 20, 20]));
    }
}
