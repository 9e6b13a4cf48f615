//! A 5×7 bitmap font of digits for the candidate numbers of the overlay
//! agent 2 sees (`render::candidates_overlay`), which keeps its look; the
//! pictures for people use `text` (a TrueType font).
//!
//! Drawn scaled with a dark backing box, so numbers stay readable on any
//! background at 1280×720 and above.

use image::{Rgb, RgbImage};

/// Glyph width and height in font pixels.
pub const GLYPH_WIDTH: usize = 5;
pub const GLYPH_HEIGHT: usize = 7;

/// Rows of each glyph, top first; bit 4 is the leftmost column.
fn glyph(c: char) -> Option<[u8; GLYPH_HEIGHT]> {
    Some(match c {
        '0' => [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e],
        '1' => [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e],
        '2' => [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f],
        '3' => [0x1f, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0e],
        '4' => [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02],
        '5' => [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e],
        '6' => [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e],
        '7' => [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e],
        '9' => [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c],
        _ => return None,
    })
}

/// The font scale for a picture: labels about 3% of its shorter side, at
/// least 21 px tall (scale 3) so they read at 1280×720.
pub fn label_scale(width: u32, height: u32) -> usize {
    ((width.min(height) as usize) / 240).max(3)
}

/// Width and height in pixels of `text` drawn at `scale`, box included.
pub fn label_size(text: &str, scale: usize) -> (usize, usize) {
    let n = text.chars().filter(|&c| glyph(c).is_some()).count();
    let inner = if n == 0 {
        0
    } else {
        n * GLYPH_WIDTH * scale + (n - 1) * scale
    };
    (inner + 2 * scale, GLYPH_HEIGHT * scale + 2 * scale)
}

fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, w: usize, h: usize, colour: Rgb<u8>) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    let (xa, xb) = (x0.max(0), (x0 + w as i64).min(iw));
    if xa >= xb {
        return;
    }
    let pixels: &mut [u8] = img;
    // Row slices rather than `put_pixel`: no bounds check per pixel.
    for y in y0.max(0)..(y0 + h as i64).min(ih) {
        let row = (y * iw) as usize * 3;
        pixels[row + xa as usize * 3..row + xb as usize * 3]
            .chunks_exact_mut(3)
            .for_each(|px| px.copy_from_slice(&colour.0));
    }
}

/// Draws `text` centred on `(cx, cy)` in `colour` on a dark box; characters
/// without a glyph are skipped, and what falls outside the picture is clipped.
pub fn draw_label(img: &mut RgbImage, text: &str, cx: f64, cy: f64, scale: usize, colour: Rgb<u8>) {
    let scale = scale.max(1);
    let (w, h) = label_size(text, scale);
    let x0 = (cx - w as f64 / 2.0).round() as i64;
    let y0 = (cy - h as f64 / 2.0).round() as i64;
    fill_rect(img, x0, y0, w, h, Rgb([20, 20, 20]));
    let mut gx = x0 + scale as i64;
    for rows in text.chars().filter_map(glyph) {
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..GLYPH_WIDTH {
                if bits & (1 << (GLYPH_WIDTH - 1 - col)) != 0 {
                    let px = gx + (col * scale) as i64;
                    let py = y0 + ((row + 1) * scale) as i64;
                    fill_rect(img, px, py, scale, scale, colour);
                }
            }
        }
        gx += ((GLYPH_WIDTH + 1) * scale) as i64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_at_1280x720_are_at_least_21_px_tall() {
        let scale = label_scale(1280, 720);
        assert!(GLYPH_HEIGHT * scale >= 21);
    }

    #[test]
    fn every_digit_has_a_distinct_glyph() {
        let glyphs: Vec<_> = "0123456789".chars().map(|c| glyph(c).unwrap()).collect();
        for (i, a) in glyphs.iter().enumerate() {
            assert!(glyphs[i + 1..].iter().all(|b| a != b));
        }
    }

    #[test]
    fn a_label_draws_its_box_and_glyph_pixels() {
        let mut img = RgbImage::from_pixel(40, 40, Rgb([255, 255, 255]));
        draw_label(&mut img, "1", 20.0, 20.0, 2, Rgb([255, 0, 0]));
        let red = img.pixels().filter(|p| **p == Rgb([255, 0, 0])).count();
        // '1' has 10 set font pixels, each 2×2.
        assert_eq!(red, 10 * 4);
        assert!(img.pixels().any(|p| *p == Rgb([20, 20, 20])));
    }

    #[test]
    fn rectangles_paint_exactly_their_pixels_inside_the_picture() {
        for (x0, y0, w, h) in [
            (2, 3, 4, 5),
            (-3, -2, 6, 4),
            (7, 8, 9, 9),
            (-20, 0, 5, 5),
            (0, 0, 0, 3),
            (9, 9, 1, 1),
        ] {
            let mut img = RgbImage::new(10, 10);
            fill_rect(&mut img, x0, y0, w, h, Rgb([9, 8, 7]));
            for (x, y, p) in img.enumerate_pixels() {
                let (x, y) = (x as i64, y as i64);
                let inside = x >= x0 && x < x0 + w as i64 && y >= y0 && y < y0 + h as i64;
                assert_eq!(
                    *p == Rgb([9, 8, 7]),
                    inside,
                    "rect ({x0}, {y0}, {w}, {h}) at ({x}, {y})"
                );
            }
        }
    }

    #[test]
    fn labels_at_the_picture_edge_are_clipped_without_panic() {
        let mut img = RgbImage::new(10, 10);
        draw_label(&mut img, "123", -5.0, 9.0, 4, Rgb([255, 255, 0]));
        draw_label(&mut img, "x", 5.0, 5.0, 4, Rgb([255, 255, 0]));
    }
}
