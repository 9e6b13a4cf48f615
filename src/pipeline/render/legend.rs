//! The legend and caption of the pictures for people: a key of swatches and words in
//! the corner that covers least of what matters, and a line along the bottom saying
//! the method and what it could not see; text sized from the picture.

use image::{Rgb, RgbImage};

use super::draw_ring;
use super::wash::{paint_hazards, HazardStyle};
use crate::pipeline::text::{fitted_line, shade_rect, Line, Rect};
use crate::pipeline::Mask;

/// The legend's and caption's text.
pub(super) const TEXT_COLOUR: Rgb<u8> = Rgb([240, 240, 240]);

/// Sizes of the text of a picture, from its shorter side: legible at
/// 1280×720 (a 28 px line) and growing with the frame.
pub(super) struct TextSizes {
    /// Line height of the legend, the caption and the pad label.
    pub(super) text: f32,
    /// Padding around text and between legend rows.
    pub(super) pad: i64,
    /// Line height of the rank numbers and of "no safe zone".
    pub(super) big: f32,
}

impl TextSizes {
    pub(super) fn of(img: &RgbImage) -> TextSizes {
        let short = img.width().min(img.height()) as f32;
        let text = (short / 26.0).max(11.0);
        TextSizes {
            text,
            pad: (text * 0.3).round().max(2.0) as i64,
            big: (short / 9.0).max(16.0),
        }
    }
}

/// What a legend row shows left of its words.
pub(super) enum Swatch {
    /// A patch of ground marked unsafe.
    Hazard,
    /// A patch of ground left as it is.
    Clear,
    /// A zone's ring.
    Ring(Rgb<u8>),
    /// A flat patch of one colour (the height map's scale).
    Colour(Rgb<u8>),
    /// Words only.
    None,
}

pub(super) struct LegendRow {
    pub(super) swatch: Swatch,
    pub(super) text: String,
    pub(super) colour: Rgb<u8>,
}

impl LegendRow {
    pub(super) fn new(swatch: Swatch, text: impl Into<String>) -> LegendRow {
        LegendRow {
            swatch,
            text: text.into(),
            colour: TEXT_COLOUR,
        }
    }
}

/// The neutral ground of the legend's swatches.
const SWATCH_GROUND: Rgb<u8> = Rgb([150, 150, 150]);

pub(super) fn stroke_rect(img: &mut RgbImage, rect: Rect, width: i64, colour: Rgb<u8>) {
    let w = width.max(1);
    for side in [
        Rect::at(rect.x0, rect.y0, rect.width(), w),
        Rect::at(rect.x0, rect.y1 - w, rect.width(), w),
        Rect::at(rect.x0, rect.y0, w, rect.height()),
        Rect::at(rect.x1 - w, rect.y0, w, rect.height()),
    ] {
        shade_rect(img, side, colour, 256);
    }
}

fn draw_swatch(img: &mut RgbImage, swatch: &Swatch, rect: Rect, style: &HazardStyle) {
    let line = (rect.height() / 8).max(2);
    match swatch {
        Swatch::Hazard | Swatch::Clear => {
            let (w, h) = (rect.width().max(0) as u32, rect.height().max(0) as u32);
            let mut tile = RgbImage::from_pixel(w, h, SWATCH_GROUND);
            if matches!(swatch, Swatch::Hazard) {
                // A patch of unsafe ground inside clear ground, so its rim shows.
                let mut mask = Mask::empty(w as usize, h as usize);
                for y in 1..(h as usize).saturating_sub(1) {
                    for x in 1..(w as usize).saturating_sub(1) {
                        mask.set(x, y, true);
                    }
                }
                let tile_style = HazardStyle {
                    edge: line as usize,
                    ..*style
                };
                paint_hazards(&mut tile, &mask, &tile_style);
            } else {
                stroke_rect(&mut tile, Rect::at(0, 0, w as i64, h as i64), 1, TEXT_COLOUR);
            }
            image::imageops::replace(img, &tile, rect.x0, rect.y0);
        }
        Swatch::Ring(colour) => {
            let (cx, cy) = ((rect.x0 + rect.x1) as f64 / 2.0, (rect.y0 + rect.y1) as f64 / 2.0);
            let r = rect.height() as f64 / 2.0;
            draw_ring(img, cx, cy, r, (line + 1) as f64, *colour);
        }
        Swatch::Colour(colour) => {
            shade_rect(img, rect, *colour, 256);
            stroke_rect(img, rect, 1, TEXT_COLOUR);
        }
        Swatch::None => {}
    }
}

/// The picture's caption: one line on a dark strip along the bottom.
/// Returns the strip's height (0 without a caption).
pub(super) fn draw_caption(img: &mut RgbImage, caption: &str, sizes: &TextSizes) -> i64 {
    if caption.trim().is_empty() {
        return 0;
    }
    let (w, h) = (img.width() as i64, img.height() as i64);
    let line = fitted_line(caption.trim(), sizes.text, (w - 2 * sizes.pad) as f32);
    let strip_h = sizes.text.ceil() as i64 + 2 * sizes.pad;
    shade_rect(img, Rect::at(0, h - strip_h, w, strip_h), Rgb([0, 0, 0]), 180);
    // Vertically centred in the strip whatever size the line was fitted to.
    let top = (h - strip_h) as f32 + (strip_h as f32 - line.height()) / 2.0;
    line.draw_at(img, sizes.pad as f32, top, TEXT_COLOUR);
    strip_h
}

/// Draws the legend in the corner where it covers least of `avoid` (top
/// left on ties), above a bottom strip `bottom` pixels high; returns its box.
pub(super) fn draw_legend(
    img: &mut RgbImage,
    rows: &[LegendRow],
    avoid: &[Rect],
    bottom: i64,
    sizes: &TextSizes,
) -> Rect {
    let style = HazardStyle::of(img);
    let (w, h) = (img.width() as i64, img.height() as i64);
    let pad = sizes.pad;
    let lines: Vec<Line> = rows.iter().map(|r| Line::new(&r.text, sizes.text)).collect();
    let row_h = sizes.text.ceil() as i64 + pad;
    let swatch = (sizes.text * 0.8).round() as i64;
    let widest = lines.iter().map(|l| l.width.ceil() as i64).max().unwrap_or(0);
    let (legend_w, legend_h) = (3 * pad + swatch + widest, pad + rows.len() as i64 * row_h);
    let margin = pad;
    let corners = [
        (margin, margin),
        (w - legend_w - margin, margin),
        (margin, h - bottom - legend_h - margin),
        (w - legend_w - margin, h - bottom - legend_h - margin),
    ];
    let cost = |&(x, y): &(i64, i64)| -> i64 {
        let rect = Rect::at(x, y, legend_w, legend_h);
        avoid.iter().map(|a| rect.overlap(a)).sum()
    };
    let (x, y) = corners.iter().copied().min_by_key(|c| cost(c)).expect("four corners");
    let rect = Rect::at(x, y, legend_w, legend_h).moved_inside(img.width(), img.height());
    shade_rect(img, rect, Rgb([0, 0, 0]), 175);
    for (i, (row, line)) in rows.iter().zip(&lines).enumerate() {
        let top = rect.y0 + pad + i as i64 * row_h;
        let text_top = top + (sizes.text.ceil() as i64 - line.height().round() as i64) / 2;
        let swatch_top = top + (sizes.text.ceil() as i64 - swatch) / 2;
        draw_swatch(
            img,
            &row.swatch,
            Rect::at(rect.x0 + pad, swatch_top, swatch, swatch),
            &style,
        );
        line.draw_at(img, (rect.x0 + 2 * pad + swatch) as f32, text_top as f32, row.colour);
    }
    rect
}

/// The legend rows every picture for people has.
pub(super) fn hazard_rows() -> Vec<LegendRow> {
    vec![
        LegendRow::new(Swatch::Hazard, "unsafe: hazard found"),
        LegendRow::new(Swatch::Clear, "clear: no hazard seen"),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_grows_with_the_frame_and_reads_at_720p() {
        let at = |w, h| TextSizes::of(&RgbImage::new(w, h));
        let (hd, full_hd) = (at(1280, 720), at(1920, 1080));
        assert!(hd.text >= 26.0 && hd.big >= 70.0, "{} {}", hd.text, hd.big);
        assert!(full_hd.text > 1.4 * hd.text && full_hd.big > 1.4 * hd.big);
        // The rank digits are about 1/14 of the shorter side tall.
        let line = Line::new("1", hd.big);
        let (_, y0, _, y1) = line.ink_bounds(0.0, 100.0).unwrap();
        assert!(y1 - y0 >= 48, "{} px", y1 - y0);
    }
}
