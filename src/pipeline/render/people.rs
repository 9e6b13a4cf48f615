//! What people look at, drawn for reading over the hazard wash
//! ([`super::hazard_wash`]): a legend, a caption, the ranked zones with their key
//! and the pad's verdict.

use image::{Rgb, RgbImage};

use super::legend::{draw_caption, draw_legend, hazard_rows, stroke_rect, LegendRow, Swatch, TextSizes, TEXT_COLOUR};
use super::wash::HAZARD_EDGE;
use super::{draw_ring, line_width};
use crate::pipeline::ranking::{RankedZone, ZoneSource};
use crate::pipeline::result::{PadSource, PadVerdict};
use crate::pipeline::text::{boxed, centred_badge, fitted_line, shade_rect, Line, Rect};

/// Colours of ranks 1, 2, 3, ... in the ranked overlay (repeating): yellow,
/// cyan, blue, white, violet, cream; none of them near the unsafe red or the
/// pad's verdict colours.
const RANK_COLOURS: [[u8; 3]; 6] = [
    [255, 214, 0],
    [0, 214, 255],
    [80, 130, 255],
    [250, 250, 250],
    [196, 150, 255],
    [255, 236, 140],
];

/// Colours of the pad box by verdict: safe, unsafe, unknown.
const PAD_SAFE: Rgb<u8> = Rgb([90, 232, 90]);
const PAD_UNSAFE: Rgb<u8> = Rgb([255, 84, 84]);
const PAD_UNKNOWN: Rgb<u8> = Rgb([160, 160, 160]);
/// The outlines that keep coloured lines apart from any background.
const DARK: Rgb<u8> = Rgb([15, 15, 15]);

/// The colour of rank `rank` (1 = best) in the ranked overlay.
pub fn rank_colour(rank: usize) -> Rgb<u8> {
    Rgb(RANK_COLOURS[rank.saturating_sub(1) % RANK_COLOURS.len()])
}

/// "pad: safe (VLM, 80% agree)", "pad: unsafe (geometry)", "pad: unknown (not judged)".
pub fn pad_text(pad: &PadVerdict) -> String {
    let verdict = match pad.safe {
        Some(true) => "safe",
        Some(false) => "unsafe",
        None => "unknown",
    };
    let source = match (pad.source, pad.confidence) {
        (PadSource::Vlm, Some(share)) => format!("VLM, {:.0}% agree", share * 100.0),
        (PadSource::Vlm, None) => "VLM".to_string(),
        (PadSource::Geometry, _) => "geometry".to_string(),
        (PadSource::Motion, _) => "motion".to_string(),
        (PadSource::Unknown, _) => "not judged".to_string(),
    };
    format!("pad: {verdict} ({source})")
}

fn pad_colour(pad: &PadVerdict) -> Rgb<u8> {
    match pad.safe {
        Some(true) => PAD_SAFE,
        Some(false) => PAD_UNSAFE,
        None => PAD_UNKNOWN,
    }
}

/// The pad's box and its verdict, placed: the box, and the label above it
/// (below it at the top of the picture).
struct PadMark {
    bbox: Rect,
    label: Line,
    label_at: Rect,
}

fn place_pad(img: &RgbImage, pad: &PadVerdict, sizes: &TextSizes) -> Option<PadMark> {
    let [x, y, w, h] = pad.bbox?;
    if ![x, y, w, h].iter().all(|v| v.is_finite()) || w <= 0.0 || h <= 0.0 {
        return None;
    }
    let bbox = Rect {
        x0: x.round() as i64,
        y0: y.round() as i64,
        x1: (x + w).round() as i64,
        y1: (y + h).round() as i64,
    };
    let label = Line::new(&pad_text(pad), sizes.text);
    let (label_w, label_h) = (
        label.width.ceil() as i64 + 2 * sizes.pad,
        label.height().ceil() as i64 + 2 * sizes.pad,
    );
    let gap = 2 * line_width(img) as i64 + 4;
    let above = bbox.y0 - gap - label_h;
    let label_y = if above >= 0 { above } else { bbox.y1 + gap };
    let label_at = Rect::at(bbox.x0, label_y, label_w, label_h).moved_inside(img.width(), img.height());
    Some(PadMark { bbox, label, label_at })
}

/// Dashes of `colour` along the sides of `rect`, `width` thick (inside it),
/// `dash` long with gaps as long, from each corner.
fn dash_rect(img: &mut RgbImage, rect: Rect, width: i64, dash: i64, colour: Rgb<u8>) {
    let dash = dash.max(1);
    for x in (rect.x0..rect.x1).step_by(2 * dash as usize) {
        let len = dash.min(rect.x1 - x);
        shade_rect(img, Rect::at(x, rect.y0, len, width), colour, 256);
        shade_rect(img, Rect::at(x, rect.y1 - width, len, width), colour, 256);
    }
    for y in (rect.y0..rect.y1).step_by(2 * dash as usize) {
        let len = dash.min(rect.y1 - y);
        shade_rect(img, Rect::at(rect.x0, y, width, len), colour, 256);
        shade_rect(img, Rect::at(rect.x1 - width, y, width, len), colour, 256);
    }
}

/// The pad's box (dashed in its verdict's colour, just outside the box, on
/// a dark line) and its label.
fn draw_pad(img: &mut RgbImage, mark: &PadMark, pad: &PadVerdict, sizes: &TextSizes) {
    let t = 2 * line_width(img) as i64;
    let colour = pad_colour(pad);
    let b = mark.bbox;
    let around = |by: i64| Rect::at(b.x0 - by, b.y0 - by, b.width() + 2 * by, b.height() + 2 * by);
    stroke_rect(img, around(t + 1), t + 2, DARK);
    dash_rect(img, around(t), t, 3 * t, colour);
    boxed(img, &mark.label, mark.label_at.x0, mark.label_at.y0, sizes.pad, colour);
}

/// The legend row of a pad verdict without a box to label, in the verdict's colour.
fn pad_row(pad: &PadVerdict) -> LegendRow {
    LegendRow {
        colour: pad_colour(pad),
        ..LegendRow::new(Swatch::None, pad_text(pad))
    }
}

/// A picture of the hazards for people: `wash` ([`hazard_wash`]) with the
/// legend and `caption` (the method and what it could not see).
pub fn hazard_overlay(wash: &RgbImage, caption: &str) -> RgbImage {
    keyed_hazard_overlay(wash, caption, &[], &[])
}

/// [`hazard_overlay`] with more rows in the legend, each a ring of a colour and what
/// it marks, the legend in the corner that covers least of `avoid`.
pub fn keyed_hazard_overlay(wash: &RgbImage, caption: &str, keys: &[(Rgb<u8>, &str)], avoid: &[Rect]) -> RgbImage {
    let mut out = wash.clone();
    let sizes = TextSizes::of(&out);
    let bottom = draw_caption(&mut out, caption, &sizes);
    let mut rows = hazard_rows();
    rows.extend(
        keys.iter()
            .map(|&(colour, text)| LegendRow::new(Swatch::Ring(colour), text)),
    );
    draw_legend(&mut out, &rows, avoid, bottom, &sizes);
    out
}

/// Legend rows of the rank key: one per colour used, "1 best", "2", ...
/// (ranks sharing a colour on one row), and who ordered the zones.
fn rank_rows(zones: &[RankedZone]) -> Vec<LegendRow> {
    let n = zones.iter().map(|z| z.rank).max().unwrap_or(0);
    let mut rows: Vec<LegendRow> = (1..=n.min(RANK_COLOURS.len()))
        .map(|first| {
            let ranks: Vec<String> = (first..=n).step_by(RANK_COLOURS.len()).map(|r| r.to_string()).collect();
            let mut text = ranks.join(", ");
            if first == 1 {
                text = text.replacen('1', "1 best", 1);
            }
            LegendRow::new(Swatch::Ring(rank_colour(first)), text)
        })
        .collect();
    let by_vlm = zones.iter().filter(|z| z.source == ZoneSource::Vlm).count();
    let order = match by_vlm {
        0 => "order: heuristic",
        k if k == zones.len() => "order: VLM",
        _ => "order: VLM + heuristic",
    };
    rows.push(LegendRow::new(Swatch::None, order));
    rows
}

/// The box of a zone's circle.
fn zone_box(z: &RankedZone) -> Rect {
    Rect {
        x0: (z.cx - z.r).floor() as i64,
        y0: (z.cy - z.r).floor() as i64,
        x1: (z.cx + z.r).ceil() as i64,
        y1: (z.cy + z.r).ceil() as i64,
    }
}

/// The ranked zones for people: `wash` ([`hazard_wash`]) with each zone's
/// circle in its rank's colour and its rank in large numbers, the pad's box
/// and verdict, a legend with the rank key, and `caption`.
pub fn ranked_overlay(wash: &RgbImage, zones: &[RankedZone], pad: &PadVerdict, caption: &str) -> RgbImage {
    zones_over(wash, zones, pad, caption, hazard_rows())
}

/// The height map for people: `coloured` (heights in colour) with the zones, the pad,
/// a legend of the colour scale `scale` (colour, words) and `caption`.
pub fn height_overlay(
    coloured: &RgbImage,
    scale: &[(Rgb<u8>, String)],
    zones: &[RankedZone],
    pad: &PadVerdict,
    caption: &str,
) -> RgbImage {
    let rows = scale
        .iter()
        .map(|(colour, text)| LegendRow::new(Swatch::Colour(*colour), text.clone()))
        .collect();
    zones_over(coloured, zones, pad, caption, rows)
}

/// `picture` with each zone's ring and rank, the pad, and a legend of `rows` and the rank key.
fn zones_over(
    picture: &RgbImage,
    zones: &[RankedZone],
    pad: &PadVerdict,
    caption: &str,
    mut rows: Vec<LegendRow>,
) -> RgbImage {
    let mut out = picture.clone();
    let sizes = TextSizes::of(&out);
    let t = 2.0 * line_width(&out);
    // Worst first, so the best zone's ring and number are on top where circles touch.
    for z in zones.iter().rev() {
        draw_ring(&mut out, z.cx, z.cy, z.r + 1.0, t + 2.0, DARK);
        draw_ring(&mut out, z.cx, z.cy, z.r, t, rank_colour(z.rank));
    }
    let mut avoid: Vec<Rect> = zones.iter().map(zone_box).collect();
    for z in zones.iter().rev() {
        let label = Line::new(&z.rank.to_string(), sizes.big);
        avoid.push(centred_badge(
            &mut out,
            &label,
            z.cx,
            z.cy,
            sizes.pad,
            rank_colour(z.rank),
        ));
    }
    let mark = place_pad(&out, pad, &sizes);
    if let Some(mark) = &mark {
        avoid.extend([mark.bbox, mark.label_at]);
    }
    if !zones.is_empty() {
        rows.extend(rank_rows(zones));
    }
    finish_with_pad(&mut out, rows, &avoid, mark.as_ref(), pad, caption, &sizes);
    out
}

/// The picture when no zone is safe: `wash` ([`hazard_wash`]) with "no safe
/// zone" written across its middle (above or below the pad where it would
/// cover it), the pad's box and verdict, the legend and `caption`.
pub fn no_candidate_overlay(wash: &RgbImage, pad: &PadVerdict, caption: &str) -> RgbImage {
    let mut out = wash.clone();
    let sizes = TextSizes::of(&out);
    let (w, h) = (out.width() as f64, out.height() as f64);
    let words = fitted_line("no safe zone", sizes.big, (w * 0.9) as f32);
    let mark = place_pad(&out, pad, &sizes);
    let mut avoid = Vec::new();
    if let Some(mark) = &mark {
        avoid.extend([mark.bbox, mark.label_at]);
    }
    // The middle, else the upper or lower quarter: the first clear of the pad.
    let banner_pad = 2 * sizes.pad;
    let banner_at = |cy: f64| -> Rect {
        let (x0, y0, x1, y1) = words.ink_bounds(0.0, 0.0).unwrap_or((0, 0, 0, 0));
        let (bw, bh) = (x1 - x0 + 2 * banner_pad, y1 - y0 + 2 * banner_pad);
        Rect::at((w / 2.0) as i64 - bw / 2, cy as i64 - bh / 2, bw, bh)
    };
    let cover = |cy: f64| -> i64 { avoid.iter().map(|a| banner_at(cy).overlap(a)).sum() };
    let cy = [h / 2.0, h / 4.0, h * 3.0 / 4.0]
        .into_iter()
        .min_by_key(|&cy| cover(cy))
        .expect("three places");
    let banner = centred_badge(&mut out, &words, w / 2.0, cy, banner_pad, TEXT_COLOUR);
    let edge = line_width(&out) as i64;
    stroke_rect(&mut out, banner, edge, Rgb(HAZARD_EDGE));
    avoid.push(banner);
    finish_with_pad(&mut out, hazard_rows(), &avoid, mark.as_ref(), pad, caption, &sizes);
    out
}

/// The caption, the legend (`rows`, and the pad's verdict as a row when it has no box
/// to label) where it covers least of `avoid`, and last, so nothing covers it, the pad.
fn finish_with_pad(
    img: &mut RgbImage,
    mut rows: Vec<LegendRow>,
    avoid: &[Rect],
    mark: Option<&PadMark>,
    pad: &PadVerdict,
    caption: &str,
    sizes: &TextSizes,
) {
    let bottom = draw_caption(img, caption, sizes);
    if mark.is_none() {
        rows.push(pad_row(pad));
    }
    draw_legend(img, &rows, avoid, bottom, sizes);
    if let Some(mark) = mark {
        draw_pad(img, mark, pad, sizes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::render::{HAZARD_COLOUR, UNSAFE_COLOUR};

    fn zone(rank: usize, cx: f64, cy: f64) -> RankedZone {
        RankedZone {
            rank,
            index: rank,
            cx,
            cy,
            r: 100.0,
            safe_ratio: 1.0,
            reason: String::new(),
            source: ZoneSource::Heuristic,
            ground: None,
        }
    }

    fn pad(safe: Option<bool>, source: PadSource, bbox: Option<[f64; 4]>) -> PadVerdict {
        PadVerdict {
            safe,
            source,
            bbox,
            confidence: None,
            ground: None,
        }
    }

    fn distance(a: [u8; 3], b: [u8; 3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(&x, y)| (x as f64 - y as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn ranked_zones_get_distinct_colours() {
        let base = RgbImage::from_pixel(1280, 720, Rgb([0, 0, 0]));
        let zones: Vec<RankedZone> = [(1, 300.0), (2, 600.0), (3, 900.0)]
            .iter()
            .map(|&(rank, cx)| zone(rank, cx, 300.0))
            .collect();
        let out = ranked_overlay(&base, &zones, &pad(None, PadSource::Unknown, None), "");
        // The top of each ring, the ring's own colour.
        let colours: Vec<Rgb<u8>> = zones.iter().map(|z| *out.get_pixel(z.cx as u32, 201)).collect();
        assert_eq!(colours, vec![rank_colour(1), rank_colour(2), rank_colour(3)]);
        assert!(colours[0] != colours[1] && colours[1] != colours[2] && colours[0] != colours[2]);
        // Inside a ring, away from its number, the picture is unchanged.
        assert_eq!(*out.get_pixel(250, 250), Rgb([0, 0, 0]));
        // The number sits on a dark box at the centre, in the rank's colour.
        let centre = (260..340).flat_map(|x| (260..340).map(move |y| (x, y)));
        assert!(centre.clone().any(|(x, y)| *out.get_pixel(x, y) == rank_colour(1)));
    }

    /// Hue in degrees (0 = red) and saturation (0 to 1) of a colour.
    fn hue_saturation(c: [u8; 3]) -> (f64, f64) {
        let [r, g, b] = c.map(|v| v as f64 / 255.0);
        let (max, min) = (r.max(g).max(b), r.min(g).min(b));
        let chroma = max - min;
        if chroma == 0.0 {
            return (0.0, 0.0);
        }
        let hue = if max == r {
            60.0 * ((g - b) / chroma).rem_euclid(6.0)
        } else if max == g {
            60.0 * ((b - r) / chroma + 2.0)
        } else {
            60.0 * ((r - g) / chroma + 4.0)
        };
        (hue, chroma / max)
    }

    #[test]
    fn rank_colours_are_far_from_the_unsafe_red_and_from_each_other() {
        for (i, a) in RANK_COLOURS.iter().enumerate() {
            for red in [HAZARD_COLOUR, HAZARD_EDGE, UNSAFE_COLOUR, PAD_UNSAFE.0] {
                assert!(distance(*a, red) > 150.0, "rank {} {a:?} near {red:?}", i + 1);
            }
            // Not a red, orange, pink or magenta: a hue from yellow round to violet, or none (white).
            let (hue, saturation) = hue_saturation(*a);
            assert!(
                saturation < 0.1 || (45.0..=285.0).contains(&hue),
                "rank {} {a:?}: hue {hue:.0}°",
                i + 1
            );
            for b in RANK_COLOURS[i + 1..].iter().chain([&PAD_SAFE.0, &PAD_UNKNOWN.0]) {
                assert!(distance(*a, *b) > 90.0, "{a:?} near {b:?}");
            }
        }
        assert_eq!(rank_colour(1), rank_colour(1 + RANK_COLOURS.len()));
        // The palette of the old ranked overlay failed this: orange and magenta.
        assert!(hue_saturation([255, 140, 0]).0 < 45.0 && hue_saturation([255, 64, 255]).0 > 285.0);
    }

    fn changed_in(a: &RgbImage, b: &RgbImage, rect: Rect) -> usize {
        a.enumerate_pixels()
            .filter(|(x, y, p)| {
                let (x, y) = (*x as i64, *y as i64);
                x >= rect.x0 && x < rect.x1 && y >= rect.y0 && y < rect.y1 && *p != b.get_pixel(x as u32, y as u32)
            })
            .count()
    }

    #[test]
    fn the_hazard_overlay_has_a_legend_and_a_caption_and_leaves_the_rest() {
        let wash = RgbImage::from_pixel(1280, 720, Rgb([120, 160, 90]));
        let out = hazard_overlay(&wash, "method gradient · not checked: people (no detector)");
        let sizes = TextSizes::of(&wash);
        let strip = sizes.text.ceil() as i64 + 2 * sizes.pad;
        // The caption: along the bottom, dark, with light letters.
        let caption = Rect::at(0, 720 - strip, 1280, strip);
        assert!(changed_in(&out, &wash, caption) as i64 > 1280 * strip * 9 / 10);
        assert!((0..600).any(|x| out.get_pixel(x, (720 - strip / 2) as u32)[0] > 200));
        // The legend: top left, dark.
        assert!(out.get_pixel(12, 12)[0] < 60);
        // The middle of the picture is untouched.
        assert_eq!(changed_in(&out, &wash, Rect::at(300, 200, 700, 300)), 0);
        // The legend's hazard swatch shows the rim colour.
        assert!(out.pixels().any(|p| *p == Rgb(HAZARD_EDGE)));
    }

    #[test]
    fn the_pad_box_is_drawn_in_its_verdict_colour_with_its_label() {
        let wash = RgbImage::from_pixel(1280, 720, Rgb([100, 100, 100]));
        let bbox = [600.0, 400.0, 120.0, 80.0];
        for (safe, colour) in [(Some(true), PAD_SAFE), (Some(false), PAD_UNSAFE), (None, PAD_UNKNOWN)] {
            let verdict = pad(safe, PadSource::Geometry, Some(bbox));
            let out = ranked_overlay(&wash, &[zone(1, 200.0, 200.0)], &verdict, "");
            let t = 2 * line_width(&wash) as u32;
            // Just outside the box's edges, dashed from each corner: a dash, then dark.
            let corner = (600 - t, 400 - t);
            assert_eq!(*out.get_pixel(corner.0 + 1, corner.1), colour);
            assert_eq!(*out.get_pixel(corner.0 + 4 * t, 400 - 1), DARK);
            assert_eq!(*out.get_pixel(corner.0 + 6 * t, 400 - 1), colour);
            assert_eq!(*out.get_pixel(600 - 1, corner.1 + 1), colour);
            assert_eq!(*out.get_pixel(600 - 1, corner.1 + 4 * t), DARK);
            // The label above it, in the same colour on a dark box.
            let label = Rect::at(600, 300, 400, 100 - t as i64 - 2);
            assert!(changed_in(&out, &wash, label) > 1000);
            assert!(out.pixels().filter(|p| **p == colour).count() > (120 + 80) * t as usize);
            // Inside the box: the ground as it was.
            assert_eq!(*out.get_pixel(660, 440), Rgb([100, 100, 100]));
            let unboxed = ranked_overlay(
                &wash,
                &[zone(1, 200.0, 200.0)],
                &pad(safe, PadSource::Unknown, None),
                "",
            );
            assert_eq!(*unboxed.get_pixel(corner.0 + 1, corner.1), Rgb([100, 100, 100]));
        }
    }

    #[test]
    fn pad_verdicts_are_worded_with_their_source() {
        assert_eq!(
            pad_text(&pad(Some(true), PadSource::Geometry, None)),
            "pad: safe (geometry)"
        );
        let vlm = PadVerdict {
            confidence: Some(0.8),
            ..pad(Some(false), PadSource::Vlm, None)
        };
        assert_eq!(pad_text(&vlm), "pad: unsafe (VLM, 80% agree)");
        assert_eq!(
            pad_text(&pad(None, PadSource::Unknown, None)),
            "pad: unknown (not judged)"
        );
    }

    #[test]
    fn the_rank_key_names_the_best_and_the_order() {
        let zones: Vec<RankedZone> = (1..=3).map(|r| zone(r, 100.0 * r as f64, 100.0)).collect();
        let texts: Vec<String> = rank_rows(&zones).into_iter().map(|r| r.text).collect();
        assert_eq!(texts, ["1 best", "2", "3", "order: heuristic"]);
        let many: Vec<RankedZone> = (1..=8)
            .map(|r| RankedZone {
                source: ZoneSource::Vlm,
                ..zone(r, 0.0, 0.0)
            })
            .collect();
        let texts: Vec<String> = rank_rows(&many).into_iter().map(|r| r.text).collect();
        assert_eq!(texts, ["1 best, 7", "2, 8", "3", "4", "5", "6", "order: VLM"]);
    }

    #[test]
    fn no_candidate_overlay_says_no_safe_zone_across_the_middle() {
        let wash = RgbImage::from_pixel(1280, 720, Rgb([90, 110, 70]));
        let out = no_candidate_overlay(&wash, &pad(None, PadSource::Unknown, None), "method gradient");
        let sizes = TextSizes::of(&wash);
        let words = Line::new("no safe zone", sizes.big);
        let (x0, y0, x1, y1) = words.ink_bounds(0.0, 0.0).unwrap();
        let (ink_w, ink_h) = (x1 - x0, y1 - y0);
        let ink = Rect::at(640 - ink_w / 2, 360 - ink_h / 2, ink_w, ink_h);
        // Light letters on a dark box, the width of the words.
        let light = |x: i64| (ink.y0..ink.y1).any(|y| out.get_pixel(x as u32, y as u32)[0] > 200);
        assert!(light(ink.x0 + 2) && light(ink.x1 - 3));
        assert!((ink.x0..ink.x1).filter(|&x| light(x)).count() as i64 > ink_w / 2);
        assert!(out.get_pixel(640, (ink.y0 - 3) as u32)[0] < 60);
        // The same picture with other words differs there.
        let mut other = wash.clone();
        centred_badge(
            &mut other,
            &Line::new("no safe zone", sizes.big),
            640.0,
            360.0,
            2 * sizes.pad,
            TEXT_COLOUR,
        );
        assert_eq!(
            changed_in(&out, &other, ink),
            0,
            "the words are \"no safe zone\", centred"
        );
        // Legend (top left) and caption (bottom) are there too.
        assert!(out.get_pixel(12, 12)[0] < 60 && out.get_pixel(5, 715)[0] < 60);
    }
}
