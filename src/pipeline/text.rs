//! Text for the pictures people read (the operator overlays, the ROC/PR
//! plots): DejaVu Sans Bold, antialiased, its coverage blended onto the picture.
//!
//! The font is a subset of the TrueType file (printable ASCII and a few
//! signs, `assets/fonts/README.md`) compiled into the binary; nothing is read
//! at run time. Characters outside it are drawn as `?`.

use std::sync::LazyLock;

use ab_glyph::{point, Font, FontRef, Glyph, GlyphId, OutlinedGlyph, PxScale, ScaleFont};
use image::{Rgb, RgbImage};

const FONT_DATA: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-Bold-subset.ttf");

static FONT: LazyLock<FontRef<'static>> =
    LazyLock::new(|| FontRef::try_from_slice(FONT_DATA).expect("the vendored font is a valid TrueType file"));

/// A line of text laid out at one size, its pen starting at x = 0 on the baseline.
pub struct Line {
    glyphs: Vec<Glyph>,
    /// Advance width in pixels, from the pen's start to its end.
    pub width: f32,
    /// Pixels above the baseline of the font's tallest letters.
    pub ascent: f32,
    /// Pixels below the baseline of its deepest ones (positive).
    pub descent: f32,
}

impl Line {
    /// `text` laid out in a line `size` pixels high (ascent plus descent), kerned.
    pub fn new(text: &str, size: f32) -> Line {
        let font = &*FONT;
        let scale = PxScale::from(size.max(1.0));
        let scaled = font.as_scaled(scale);
        let fallback = font.glyph_id('?');
        let mut glyphs = Vec::with_capacity(text.len());
        let (mut x, mut previous): (f32, Option<GlyphId>) = (0.0, None);
        for c in text.chars().filter(|c| !c.is_control()) {
            let id = match font.glyph_id(c) {
                GlyphId(0) => fallback,
                id => id,
            };
            if let Some(previous) = previous {
                x += scaled.kern(previous, id);
            }
            glyphs.push(id.with_scale_and_position(scale, point(x, 0.0)));
            x += scaled.h_advance(id);
            previous = Some(id);
        }
        Line {
            glyphs,
            width: x,
            ascent: scaled.ascent(),
            descent: -scaled.descent(),
        }
    }

    /// Ascent plus descent: the line's height in pixels.
    pub fn height(&self) -> f32 {
        self.ascent + self.descent
    }

    fn outlines(&self, x: f32, baseline: f32) -> impl Iterator<Item = OutlinedGlyph> + '_ {
        self.glyphs.iter().filter_map(move |g| {
            let mut g = g.clone();
            g.position = point(g.position.x + x, g.position.y + baseline);
            FONT.outline_glyph(g)
        })
    }

    /// The pixels the letters cover when the pen starts at `(x, baseline)`:
    /// `(x0, y0, x1, y1)`, ends exclusive; `None` for a line without ink (blanks).
    pub fn ink_bounds(&self, x: f32, baseline: f32) -> Option<(i64, i64, i64, i64)> {
        self.outlines(x, baseline)
            .map(|o| {
                let b = o.px_bounds();
                (b.min.x as i64, b.min.y as i64, b.max.x as i64, b.max.y as i64)
            })
            .reduce(|a, b| (a.0.min(b.0), a.1.min(b.1), a.2.max(b.2), a.3.max(b.3)))
    }

    /// Draws the line in `colour`, its pen starting at `(x, baseline)`;
    /// what falls outside the picture is clipped.
    pub fn draw(&self, img: &mut RgbImage, x: f32, baseline: f32, colour: Rgb<u8>) {
        let (w, h) = (img.width() as i64, img.height() as i64);
        for outlined in self.outlines(x, baseline) {
            let b = outlined.px_bounds();
            let (ox, oy) = (b.min.x as i64, b.min.y as i64);
            outlined.draw(|gx, gy, coverage| {
                let (px, py) = (ox + gx as i64, oy + gy as i64);
                if px >= 0 && py >= 0 && px < w && py < h {
                    let pixel = img.get_pixel_mut(px as u32, py as u32);
                    blend_pixel(&mut pixel.0, colour.0, coverage);
                }
            });
        }
    }

    /// Draws the line with its top-left corner (the top of the ascent) at `(x, y)`.
    pub fn draw_at(&self, img: &mut RgbImage, x: f32, y: f32, colour: Rgb<u8>) {
        self.draw(img, x, y + self.ascent, colour);
    }
}

/// `text` laid out at `size`, shrunk (down to 3/4 of it) to fit `max_width`
/// pixels, then cut with "…" where it still does not fit.
pub fn fitted_line(text: &str, size: f32, max_width: f32) -> Line {
    let line = Line::new(text, size);
    if line.width <= max_width {
        return line;
    }
    let smaller = (size * max_width / line.width).max(size * 0.75);
    let line = Line::new(text, smaller);
    if line.width <= max_width {
        return line;
    }
    let chars: Vec<char> = text.chars().collect();
    // The longest prefix that fits with the ellipsis, found by bisection.
    let (mut lo, mut hi) = (0, chars.len());
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        let candidate: String = chars[..mid].iter().collect::<String>() + "…";
        if Line::new(&candidate, smaller).width <= max_width {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    let cut: String = chars[..lo].iter().collect::<String>();
    Line::new(&(cut.trim_end().to_string() + "…"), smaller)
}

/// `px` moved towards `colour` by `alpha` (0 = unchanged, 1 = `colour`).
fn blend_pixel(px: &mut [u8; 3], colour: [u8; 3], alpha: f32) {
    let a = alpha.clamp(0.0, 1.0);
    for (p, c) in px.iter_mut().zip(colour) {
        *p = (*p as f32 + (c as f32 - *p as f32) * a).round() as u8;
    }
}

/// A rectangle of pixels: `x0..x1` × `y0..y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x0: i64,
    pub y0: i64,
    pub x1: i64,
    pub y1: i64,
}

impl Rect {
    /// The rectangle `w` × `h` with its top-left corner at `(x, y)`.
    pub fn at(x: i64, y: i64, w: i64, h: i64) -> Rect {
        Rect {
            x0: x,
            y0: y,
            x1: x + w,
            y1: y + h,
        }
    }

    pub fn width(&self) -> i64 {
        self.x1 - self.x0
    }

    pub fn height(&self) -> i64 {
        self.y1 - self.y0
    }

    /// Pixels shared with `other`.
    pub fn overlap(&self, other: &Rect) -> i64 {
        let w = (self.x1.min(other.x1) - self.x0.max(other.x0)).max(0);
        let h = (self.y1.min(other.y1) - self.y0.max(other.y0)).max(0);
        w * h
    }

    /// The same size, moved to lie inside a `width` × `height` picture where it fits.
    pub fn moved_inside(&self, width: u32, height: u32) -> Rect {
        // Pulled back from the right or bottom edge, then from the left or top one.
        let shift = |lo: i64, hi: i64, size: i64| {
            let d = (size - hi).min(0);
            if lo + d < 0 {
                -lo
            } else {
                d
            }
        };
        let dx = shift(self.x0, self.x1, width as i64);
        let dy = shift(self.y0, self.y1, height as i64);
        Rect {
            x0: self.x0 + dx,
            y0: self.y0 + dy,
            x1: self.x1 + dx,
            y1: self.y1 + dy,
        }
    }
}

/// The pixels of `rect` inside the picture moved towards `colour` by `weight`/256.
pub fn shade_rect(img: &mut RgbImage, rect: Rect, colour: Rgb<u8>, weight: u16) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (xa, xb) = (rect.x0.clamp(0, w), rect.x1.clamp(0, w));
    let (ya, yb) = (rect.y0.clamp(0, h), rect.y1.clamp(0, h));
    if xa >= xb || ya >= yb {
        return;
    }
    let weight = weight.min(256);
    let keep = 256 - weight;
    let tint = colour.0.map(|c| c as u16 * weight);
    let width = w as usize;
    let pixels: &mut [u8] = img;
    for y in ya as usize..yb as usize {
        let row = &mut pixels[(y * width + xa as usize) * 3..(y * width + xb as usize) * 3];
        for px in row.chunks_exact_mut(3) {
            for (p, t) in px.iter_mut().zip(tint) {
                *p = ((*p as u16 * keep + t + 128) >> 8) as u8;
            }
        }
    }
}

/// Dark backing of the labels: black at this weight out of 256.
pub const BACKING_WEIGHT: u16 = 170;

/// Draws `line` in `colour` on a dark translucent box, the box's top-left
/// corner at `(x, y)` and `pad` pixels around the line; returns the box.
pub fn boxed(img: &mut RgbImage, line: &Line, x: i64, y: i64, pad: i64, colour: Rgb<u8>) -> Rect {
    let rect = Rect::at(
        x,
        y,
        line.width.ceil() as i64 + 2 * pad,
        line.height().ceil() as i64 + 2 * pad,
    );
    shade_rect(img, rect, Rgb([0, 0, 0]), BACKING_WEIGHT);
    line.draw_at(img, (x + pad) as f32, (y + pad) as f32, colour);
    rect
}

/// Draws `line` centred on `(cx, cy)` by its ink (so digits sit in the
/// middle), on a dark translucent box `pad` pixels wider than the ink; returns the box.
pub fn centred_badge(img: &mut RgbImage, line: &Line, cx: f64, cy: f64, pad: i64, colour: Rgb<u8>) -> Rect {
    let Some((x0, y0, x1, y1)) = line.ink_bounds(0.0, 0.0) else {
        return Rect::at(cx as i64, cy as i64, 0, 0);
    };
    let (ink_w, ink_h) = (x1 - x0, y1 - y0);
    let left = (cx - ink_w as f64 / 2.0).round() as i64;
    let top = (cy - ink_h as f64 / 2.0).round() as i64;
    let rect = Rect::at(left - pad, top - pad, ink_w + 2 * pad, ink_h + 2 * pad);
    shade_rect(img, rect, Rgb([0, 0, 0]), BACKING_WEIGHT);
    line.draw(img, (left - x0) as f32, (top - y0) as f32, colour);
    rect
}

#[cfg(test)]
mod tests {
    use super::*;

    fn changed(a: &RgbImage, b: &RgbImage) -> Vec<(u32, u32)> {
        a.enumerate_pixels()
            .filter(|(x, y, p)| *p != b.get_pixel(*x, *y))
            .map(|(x, y, _)| (x, y))
            .collect()
    }

    #[test]
    fn the_vendored_font_has_the_characters_of_the_pictures() {
        for c in (' '..='~').chain("·×η–—…≤≥".chars()) {
            assert_ne!(FONT.glyph_id(c), GlyphId(0), "{c:?}");
        }
    }

    #[test]
    fn text_is_antialiased_and_changes_pixels_inside_its_ink_only() {
        let base = RgbImage::from_pixel(200, 60, Rgb([30, 60, 90]));
        let mut img = base.clone();
        let line = Line::new("pad: safe", 30.0);
        line.draw(&mut img, 10.0, 40.0, Rgb([255, 255, 255]));
        let (x0, y0, x1, y1) = line.ink_bounds(10.0, 40.0).unwrap();
        let changed = changed(&img, &base);
        assert!(changed.len() > 200, "{} pixels", changed.len());
        for (x, y) in &changed {
            let (x, y) = (*x as i64, *y as i64);
            assert!(x >= x0 && x < x1 && y >= y0 && y < y1, "({x}, {y}) outside the ink");
        }
        // Edges get partial coverage: some pixels lie between the two colours.
        let between = img.pixels().filter(|p| p[0] > 30 && p[0] < 255).count();
        assert!(between > 20, "{between} antialiased pixels");
        // The ink is within the line's box.
        assert!(y0 >= 40 - line.ascent.ceil() as i64 && y1 <= 40 + line.descent.ceil() as i64);
        assert!(x1 <= 10 + line.width.ceil() as i64 + 1);
    }

    #[test]
    fn a_boxed_label_changes_pixels_inside_its_box_only_and_stays_readable() {
        let base = RgbImage::from_pixel(300, 80, Rgb([250, 250, 250]));
        let mut img = base.clone();
        let line = Line::new("unsafe", 24.0);
        let rect = boxed(&mut img, &line, 20, 10, 5, Rgb([255, 255, 255]));
        for (x, y) in changed(&img, &base) {
            let (x, y) = (x as i64, y as i64);
            assert!(x >= rect.x0 && x < rect.x1 && y >= rect.y0 && y < rect.y1);
        }
        // On white the box is dark and the white letters show on it.
        assert!(img.get_pixel(rect.x0 as u32 + 1, rect.y0 as u32 + 1)[0] < 100);
        let white = (rect.x0..rect.x1)
            .flat_map(|x| (rect.y0..rect.y1).map(move |y| (x as u32, y as u32)))
            .filter(|&(x, y)| img.get_pixel(x, y)[0] > 240)
            .count();
        assert!(white > 50, "{white} white letter pixels in the box");
    }

    #[test]
    fn the_size_is_the_line_height_and_wider_text_is_wider() {
        let line = Line::new("1 best", 40.0);
        assert!((line.height() - 40.0).abs() < 0.5, "{}", line.height());
        assert!(Line::new("11", 40.0).width > Line::new("1", 40.0).width);
        assert!(Line::new("1", 80.0).width > 1.9 * Line::new("1", 40.0).width);
        // Kerning: "AV" is narrower than "A" and "V" side by side.
        let (a, v) = (Line::new("A", 40.0).width, Line::new("V", 40.0).width);
        assert!(Line::new("AV", 40.0).width < a + v);
    }

    #[test]
    fn unknown_characters_are_question_marks_and_controls_are_skipped() {
        assert_eq!(Line::new("a\u{4e2d}", 20.0).width, Line::new("a?", 20.0).width);
        assert_eq!(Line::new("a\nb", 20.0).width, Line::new("ab", 20.0).width);
        assert!(Line::new("   ", 20.0).ink_bounds(0.0, 0.0).is_none());
    }

    #[test]
    fn long_lines_are_shrunk_then_cut_to_fit() {
        let text = "method gradient · not checked: people, vehicles, objects (no detector)";
        let full = Line::new(text, 20.0);
        let fits = fitted_line(text, 20.0, full.width + 1.0);
        assert_eq!(fits.width, full.width);
        let shrunk = fitted_line(text, 20.0, full.width * 0.9);
        assert!(shrunk.width <= full.width * 0.9 && shrunk.height() < 20.0);
        let cut = fitted_line(text, 20.0, 100.0);
        assert!(cut.width <= 100.0 && cut.width > 50.0, "{}", cut.width);
        assert!(fitted_line(text, 20.0, 0.0).width <= Line::new("…", 15.0).width);
    }

    #[test]
    fn text_at_the_picture_edge_is_clipped_without_panic() {
        let mut img = RgbImage::new(10, 10);
        Line::new("12", 30.0).draw(&mut img, -8.0, 5.0, Rgb([255, 255, 0]));
        Line::new("12", 30.0).draw(&mut img, 5.0, 40.0, Rgb([255, 255, 0]));
        centred_badge(&mut img, &Line::new("3", 30.0), 0.0, 9.0, 3, Rgb([255, 255, 0]));
        boxed(&mut img, &Line::new("x", 30.0), -50, -50, 3, Rgb([255, 255, 0]));
        assert!(img.pixels().any(|p| p[0] > 0));
    }

    #[test]
    fn shading_moves_exactly_the_rectangle_towards_the_colour() {
        for rect in [
            Rect::at(2, 3, 4, 5),
            Rect::at(-3, -2, 6, 4),
            Rect::at(7, 8, 9, 9),
            Rect::at(-20, 0, 5, 5),
            Rect::at(0, 0, 0, 3),
        ] {
            let mut img = RgbImage::from_pixel(10, 10, Rgb([200, 100, 0]));
            shade_rect(&mut img, rect, Rgb([0, 0, 0]), 128);
            for (x, y, p) in img.enumerate_pixels() {
                let (x, y) = (x as i64, y as i64);
                let inside = x >= rect.x0 && x < rect.x1 && y >= rect.y0 && y < rect.y1;
                let expected = if inside { Rgb([100, 50, 0]) } else { Rgb([200, 100, 0]) };
                assert_eq!(*p, expected, "{rect:?} at ({x}, {y})");
            }
        }
    }

    #[test]
    fn rectangles_move_inside_the_picture_where_they_fit() {
        assert_eq!(Rect::at(-5, 3, 10, 10).moved_inside(100, 50), Rect::at(0, 3, 10, 10));
        assert_eq!(Rect::at(95, 45, 10, 10).moved_inside(100, 50), Rect::at(90, 40, 10, 10));
        assert_eq!(Rect::at(20, 20, 10, 10).moved_inside(100, 50), Rect::at(20, 20, 10, 10));
        assert_eq!(Rect::at(0, 0, 10, 10).overlap(&Rect::at(5, 5, 10, 10)), 25);
        assert_eq!(Rect::at(0, 0, 10, 10).overlap(&Rect::at(20, 5, 10, 10)), 0);
    }
}
