//! Pictures of each stage, as the VLM and the user see them.
//!
//! Two families. What the VLM agents see is what the paper describes (and
//! the prompts say): the frame tinted green where safe and red where unsafe
//! ([`safety_overlay`]), and that overlay with every candidate numbered
//! ([`candidates_overlay`]). What people look at is drawn for reading: safe
//! ground left as the camera saw it, hazards under a hatched red wash with a
//! crisp outline ([`hazard_wash`]), a legend, a caption, the ranked zones
//! with their key and the pad's verdict ([`hazard_overlay`],
//! [`ranked_overlay`], [`no_candidate_overlay`]), with a camera the
//! height above the ground in colour ([`height_picture`]), and what moved over
//! the batch ([`motion_picture`]).

mod agents;
mod heights;
mod legend;
mod motion;
mod people;
mod wash;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{GrayImage, ImageEncoder, Rgb, RgbImage};

pub use agents::{candidates_overlay, safety_overlay, SAFE_COLOUR, UNSAFE_COLOUR};
pub use heights::height_picture;
pub use motion::{motion_picture, TRACK_COLOUR};
pub use people::{
    hazard_overlay, height_overlay, keyed_hazard_overlay, no_candidate_overlay, pad_text, rank_colour, ranked_overlay,
};
pub use wash::{hazard_wash, HAZARD_COLOUR, HAZARD_EDGE};

use super::candidates::disk_row_span;
use super::Mask;

/// A mask as an 8-bit picture: 255 where set, 0 elsewhere.
pub fn mask_image(mask: &Mask) -> GrayImage {
    let data = mask.data().iter().map(|&v| if v != 0 { 255 } else { 0 }).collect();
    GrayImage::from_raw(mask.width() as u32, mask.height() as u32, data).expect("one byte per mask pixel")
}

/// Paints the ring of pixels at distance `(r - thickness, r]` from `(cx, cy)`.
///
/// Row by row, the ring is the outer disk's span less the inner disk's span
/// (`disk_row_span`, exact), so it holds the same pixels as testing each one
/// of the bounding box, without visiting the inside of the circle.
fn draw_ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, thickness: f64, colour: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let outer = r * r;
    let inner_r = (r - thickness).max(0.0);
    let inner = inner_r * inner_r;
    let y0 = ((cy - r).floor() as i64).max(0);
    let y1 = ((cy + r).ceil() as i64).min(h - 1);
    let x0 = ((cx - r).floor() as i64).max(0);
    let x1 = ((cx + r).ceil() as i64).min(w - 1);
    if x0 > x1 {
        return;
    }
    let (width, box_lo, box_hi) = (w as usize, x0 as usize, x1 as usize + 1);
    let pixels: &mut [u8] = img;
    for y in y0..=y1 {
        let dy = y as f64 - cy;
        let dy2 = dy * dy;
        let (lo, hi) = disk_row_span(cx, dy2, outer, width);
        let (lo, hi) = (lo.max(box_lo), hi.min(box_hi));
        if lo >= hi {
            continue;
        }
        let (hole_lo, hole_hi) = disk_row_span(cx, dy2, inner, width);
        let row = &mut pixels[y as usize * width * 3..(y as usize + 1) * width * 3];
        let mut paint = |a: usize, b: usize| {
            if a < b {
                row[a * 3..b * 3]
                    .chunks_exact_mut(3)
                    .for_each(|px| px.copy_from_slice(&colour.0));
            }
        };
        if hole_lo >= hole_hi {
            paint(lo, hi);
        } else {
            paint(lo, hole_lo.min(hi));
            paint(hole_hi.max(lo), hi);
        }
    }
}

/// The outline thickness for a picture: about 1/360 of its shorter side, at least 2 px.
fn line_width(img: &RgbImage) -> f64 {
    ((img.width().min(img.height()) / 360) as f64).max(2.0)
}

/// PNG bytes of an 8-bit gray or RGB picture, with fast compression.
///
/// A fixed filter rather than the adaptive choice, which tries all five on
/// every row; timed at 1920×1080. `Up` for 8-bit pictures: on masks and on
/// overlays of a noisy photo-like frame it encodes faster than adaptive
/// (about 25%) at about the same size, and decodes fastest (`Paeth` encodes
/// fast too but doubles the decoding time of RGB pictures). `Sub` for 16-bit
/// depth maps, where `Up` would be far larger.
///
/// Encoding into memory cannot fail for a picture with pixels; a picture
/// without any (0 wide or high, which no PNG can hold) gives an empty `Vec`.
pub fn encode_png<P, C>(picture: &image::ImageBuffer<P, C>) -> Vec<u8>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    use image::EncodableLayout;
    let mut bytes = Vec::new();
    let filter = match P::COLOR_TYPE {
        image::ExtendedColorType::L16 => FilterType::Sub,
        _ => FilterType::Up,
    };
    let encoder = PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, filter);
    let (w, h) = picture.dimensions();
    let raw: &[P::Subpixel] = picture.as_raw();
    match encoder.write_image(raw.as_bytes(), w, h, P::COLOR_TYPE) {
        Ok(()) => bytes,
        Err(_) => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_pictures_are_255_where_set() {
        let img = mask_image(&Mask::from_vec(3, 1, vec![0, 1, 0]));
        assert_eq!(img.as_raw(), &vec![0, 255, 0]);
    }

    /// The ring by testing every pixel of its bounding box.
    fn reference_ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, thickness: f64, colour: Rgb<u8>) {
        let (w, h) = (img.width() as i64, img.height() as i64);
        let (outer, inner_r) = (r * r, (r - thickness).max(0.0));
        let inner = inner_r * inner_r;
        for y in ((cy - r).floor() as i64).max(0)..=((cy + r).ceil() as i64).min(h - 1) {
            for x in ((cx - r).floor() as i64).max(0)..=((cx + r).ceil() as i64).min(w - 1) {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let d = dx * dx + dy * dy;
                if d <= outer && d > inner {
                    img.put_pixel(x as u32, y as u32, colour);
                }
            }
        }
    }

    #[test]
    fn ring_spans_paint_the_same_pixels_as_testing_each_one() {
        let mut seed = 0x7269_6e67_u64;
        let mut next = |scale: f64| {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * scale
        };
        let mut cases = vec![
            (50.0, 40.0, 30.0, 2.0),
            (0.0, 0.0, 25.0, 3.0),
            (99.5, 79.5, 40.0, 4.0),
            (50.0, 40.0, 1.5, 2.0),
            (50.0, 40.0, 0.0, 2.0),
            (f64::NAN, 40.0, 10.0, 2.0),
            (50.0, 40.0, f64::INFINITY, 2.0),
        ];
        for _ in 0..200 {
            let (cx, cy, r, t) = (
                next(140.0) - 20.0,
                next(120.0) - 20.0,
                next(60.0),
                1.0 + next(6.0).floor(),
            );
            cases.push((cx, cy, r, t));
            cases.push((cx.round(), cy.round(), r.round(), t));
        }
        for (cx, cy, r, t) in cases {
            let mut fast = RgbImage::from_pixel(100, 80, Rgb([1, 2, 3]));
            let mut reference = fast.clone();
            draw_ring(&mut fast, cx, cy, r, t, Rgb([255, 255, 255]));
            reference_ring(&mut reference, cx, cy, r, t, Rgb([255, 255, 255]));
            assert!(fast == reference, "ring ({cx}, {cy}) r {r} thickness {t}");
        }
    }

    #[test]
    fn png_encoding_round_trips() {
        let img = mask_image(&Mask::from_vec(3, 2, vec![0, 1, 0, 1, 1, 0]));
        let bytes = encode_png(&img);
        let back = image::load_from_memory(&bytes).unwrap().into_luma8();
        assert_eq!(back, img);
        let rgb = RgbImage::from_pixel(5, 3, Rgb([1, 2, 3]));
        assert_eq!(image::load_from_memory(&encode_png(&rgb)).unwrap().into_rgb8(), rgb);
        assert!(encode_png(&RgbImage::new(0, 0)).is_empty());
    }
}
