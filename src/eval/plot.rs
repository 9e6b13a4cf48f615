//! ROC and PR curve pictures drawn with the `image` crate: one panel per η,
//! axes with ticks, one line per method, and a legend of swatches naming each
//! method with its curve's area (ROC-AUC or AP); text in the pictures' font
//! (`pipeline::text`).

use image::{Rgb, RgbImage};

use crate::pipeline::text::Line;

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([20, 20, 20]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const CHANCE: Rgb<u8> = Rgb([170, 170, 170]);

/// Line colours, one per method in order.
pub const PALETTE: [Rgb<u8>; 6] = [
    Rgb([31, 119, 180]),
    Rgb([214, 39, 40]),
    Rgb([44, 160, 44]),
    Rgb([255, 127, 14]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
];

fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, colour: Rgb<u8>) {
    for y in y0.max(0)..(y0 + h).min(img.height() as i64) {
        for x in x0.max(0)..(x0 + w).min(img.width() as i64) {
            img.put_pixel(x as u32, y as u32, colour);
        }
    }
}

/// Line heights of the plots' text, in pixels.
const TITLE_SIZE: f32 = 24.0;
const LABEL_SIZE: f32 = 19.0;
const TICK_SIZE: f32 = 16.0;
const LEGEND_SIZE: f32 = 17.0;

/// Draws `text` with its top-left corner at `(x, y)`.
fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, size: f32, colour: Rgb<u8>) {
    Line::new(text, size).draw_at(img, x as f32, y as f32, colour);
}

/// Width in pixels of `text` at `size`.
fn text_width(text: &str, size: f32) -> i64 {
    Line::new(text, size).width.ceil() as i64
}

/// Draws `text` turned a quarter left (read bottom to top), centred on
/// `cy`, its top (the left of the turned letters) at `x`.
fn draw_text_up(img: &mut RgbImage, x: i64, cy: i64, text: &str, size: f32, colour: Rgb<u8>) {
    let line = Line::new(text, size);
    let (w, h) = (line.width.ceil() as u32, line.height().ceil() as u32);
    let mut flat = RgbImage::from_pixel(w.max(1), h.max(1), WHITE);
    line.draw_at(&mut flat, 0.0, 0.0, colour);
    let turned = image::imageops::rotate270(&flat);
    image::imageops::replace(img, &turned, x, cy - w as i64 / 2);
}

/// A line `width` pixels thick from `(x0, y0)` to `(x1, y1)`; `dash` > 0 draws dashes of that length.
fn draw_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), width: i64, colour: Rgb<u8>, dash: usize) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=steps {
        if dash > 0 && (i / dash) % 2 == 1 {
            continue;
        }
        let t = i as f64 / steps as f64;
        let x = (a.0 + (b.0 - a.0) * t).round() as i64;
        let y = (a.1 + (b.1 - a.1) * t).round() as i64;
        fill_rect(img, x - width / 2, y - width / 2, width, width, colour);
    }
}

/// One method's curve in a panel.
pub struct Curve {
    pub method: String,
    /// Points in [0, 1]²; empty when the curve is undefined.
    pub points: Vec<(f64, f64)>,
    /// The area the legend shows: ROC-AUC for ROC curves, AP for PR curves
    /// (of the same pooled scores); `None` when undefined.
    pub area: Option<f64>,
}

/// One panel of curves.
pub struct Panel {
    pub title: String,
    pub curves: Vec<Curve>,
}

/// What kind of curve the panels show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CurveKind {
    Roc,
    PrecisionRecall,
}

const PANEL_W: u32 = 600;
const PANEL_H: u32 = 500;
const MARGIN_L: i64 = 84;
const MARGIN_R: i64 = 24;
const MARGIN_T: i64 = 48;
const MARGIN_B: i64 = 72;

/// "gradient" and "AUC 0.873", "AP 0.912", "AUC n/a" or "no curve".
fn legend_entry(curve: &Curve, kind: CurveKind) -> (String, String) {
    let name = match kind {
        CurveKind::Roc => "AUC",
        CurveKind::PrecisionRecall => "AP",
    };
    let value = match (curve.points.is_empty(), curve.area) {
        (true, _) => "no curve".to_string(),
        (false, Some(area)) => format!("{name} {area:.3}"),
        (false, None) => format!("{name} n/a"),
    };
    (curve.method.clone(), value)
}

fn draw_panel(img: &mut RgbImage, ox: i64, oy: i64, panel: &Panel, kind: CurveKind) {
    let plot_w = PANEL_W as i64 - MARGIN_L - MARGIN_R;
    let plot_h = PANEL_H as i64 - MARGIN_T - MARGIN_B;
    let (px0, py0) = (ox + MARGIN_L, oy + MARGIN_T);
    let to_px = |x: f64, y: f64| -> (f64, f64) {
        (
            px0 as f64 + x.clamp(0.0, 1.0) * plot_w as f64,
            (py0 + plot_h) as f64 - y.clamp(0.0, 1.0) * plot_h as f64,
        )
    };
    let title_x = ox + (PANEL_W as i64 - text_width(&panel.title, TITLE_SIZE)) / 2;
    draw_text(img, title_x, oy + 10, &panel.title, TITLE_SIZE, BLACK);
    for k in 0..=5 {
        let v = k as f64 / 5.0;
        let (gx, _) = to_px(v, 0.0);
        let (_, gy) = to_px(0.0, v);
        draw_line(img, (gx, py0 as f64), (gx, (py0 + plot_h) as f64), 1, GRID, 0);
        draw_line(img, (px0 as f64, gy), ((px0 + plot_w) as f64, gy), 1, GRID, 0);
        let label = format!("{v:.1}");
        let label_w = text_width(&label, TICK_SIZE);
        // Ticks and their numbers.
        draw_line(
            img,
            (gx, (py0 + plot_h) as f64),
            (gx, (py0 + plot_h + 5) as f64),
            2,
            BLACK,
            0,
        );
        draw_text(img, gx as i64 - label_w / 2, py0 + plot_h + 8, &label, TICK_SIZE, BLACK);
        draw_line(img, ((px0 - 5) as f64, gy), (px0 as f64, gy), 2, BLACK, 0);
        draw_text(
            img,
            px0 - 9 - label_w,
            gy as i64 - (TICK_SIZE / 2.0) as i64,
            &label,
            TICK_SIZE,
            BLACK,
        );
    }
    if kind == CurveKind::Roc {
        draw_line(img, to_px(0.0, 0.0), to_px(1.0, 1.0), 1, CHANCE, 6);
    }
    for (i, curve) in panel.curves.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        for w in curve.points.windows(2) {
            draw_line(img, to_px(w[0].0, w[0].1), to_px(w[1].0, w[1].1), 3, colour, 0);
        }
        if let [only] = curve.points.as_slice() {
            let (x, y) = to_px(only.0, only.1);
            fill_rect(img, x as i64 - 3, y as i64 - 3, 7, 7, colour);
        }
    }
    // The frame of the plot area.
    draw_line(img, to_px(0.0, 0.0), to_px(1.0, 0.0), 2, BLACK, 0);
    draw_line(img, to_px(0.0, 0.0), to_px(0.0, 1.0), 2, BLACK, 0);
    draw_line(img, to_px(1.0, 0.0), to_px(1.0, 1.0), 1, BLACK, 0);
    draw_line(img, to_px(0.0, 1.0), to_px(1.0, 1.0), 1, BLACK, 0);
    let (x_label, y_label) = match kind {
        CurveKind::Roc => ("false positive rate", "true positive rate"),
        CurveKind::PrecisionRecall => ("recall", "precision"),
    };
    draw_text(
        img,
        px0 + (plot_w - text_width(x_label, LABEL_SIZE)) / 2,
        py0 + plot_h + 8 + TICK_SIZE as i64 + 8,
        x_label,
        LABEL_SIZE,
        BLACK,
    );
    draw_text_up(img, ox + 8, py0 + plot_h / 2, y_label, LABEL_SIZE, BLACK);
    // Legend: bottom right for ROC (curves rise to the top left), bottom left for PR.
    let entries: Vec<(String, String)> = panel.curves.iter().map(|c| legend_entry(c, kind)).collect();
    let rows = entries.len() as i64;
    let row_h = LEGEND_SIZE as i64 + 5;
    let (swatch_w, gap, pad) = (22, 8, 8);
    let name_w = entries
        .iter()
        .map(|(n, _)| text_width(n, LEGEND_SIZE))
        .max()
        .unwrap_or(0);
    let value_w = entries
        .iter()
        .map(|(_, v)| text_width(v, LEGEND_SIZE))
        .max()
        .unwrap_or(0);
    let box_w = pad + swatch_w + gap + name_w + 2 * gap + value_w + pad;
    let box_h = rows * row_h + 2 * pad - 5;
    let bx = match kind {
        CurveKind::Roc => px0 + plot_w - box_w - 8,
        CurveKind::PrecisionRecall => px0 + 8,
    };
    let by = py0 + plot_h - box_h - 8;
    if rows > 0 {
        fill_rect(img, bx - 1, by - 1, box_w + 2, box_h + 2, CHANCE);
        fill_rect(img, bx, by, box_w, box_h, WHITE);
        for (i, (name, value)) in entries.iter().enumerate() {
            let y = by + pad + i as i64 * row_h;
            let colour = PALETTE[i % PALETTE.len()];
            fill_rect(img, bx + pad, y + LEGEND_SIZE as i64 / 2 - 2, swatch_w, 5, colour);
            let name_x = bx + pad + swatch_w + gap;
            draw_text(img, name_x, y, name, LEGEND_SIZE, BLACK);
            draw_text(img, name_x + name_w + 2 * gap, y, value, LEGEND_SIZE, BLACK);
        }
    }
}

/// A 2-column grid of panels.
pub fn draw_curves(panels: &[Panel], kind: CurveKind) -> RgbImage {
    let cols = 2u32;
    let rows = (panels.len() as u32).div_ceil(cols).max(1);
    let mut img = RgbImage::from_pixel(cols * PANEL_W, rows * PANEL_H, WHITE);
    for (i, panel) in panels.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        draw_panel(&mut img, (c * PANEL_W) as i64, (r * PANEL_H) as i64, panel, kind);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(method: &str, points: Vec<(f64, f64)>, area: Option<f64>) -> Curve {
        Curve {
            method: method.into(),
            points,
            area,
        }
    }

    #[test]
    fn curves_use_one_colour_per_method() {
        let panels = vec![Panel {
            title: "ROC · η = 0.95".into(),
            curves: vec![
                curve("A", vec![(0.0, 0.0), (0.0, 1.0), (1.0, 1.0)], Some(1.0)),
                curve("B", vec![(0.0, 0.0), (1.0, 1.0)], Some(0.5)),
            ],
        }];
        let img = draw_curves(&panels, CurveKind::Roc);
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(PALETTE[0]) > 100);
        assert!(count(PALETTE[1]) > 100);
        assert_eq!(count(PALETTE[2]), 0);
    }

    #[test]
    fn the_legend_names_each_curve_with_its_area() {
        let entry = |area, kind| legend_entry(&curve("gradient", vec![(0.0, 0.0), (1.0, 1.0)], area), kind);
        assert_eq!(
            entry(Some(0.8734), CurveKind::Roc),
            ("gradient".into(), "AUC 0.873".into())
        );
        assert_eq!(
            entry(Some(0.9), CurveKind::PrecisionRecall),
            ("gradient".into(), "AP 0.900".into())
        );
        assert_eq!(entry(None, CurveKind::Roc).1, "AUC n/a");
        assert_eq!(legend_entry(&curve("x", vec![], None), CurveKind::Roc).1, "no curve");
        // The value is drawn: another area changes the picture, in the legend only.
        let picture = |area| {
            draw_curves(
                &[Panel {
                    title: "PR · η = 0.90".into(),
                    curves: vec![curve("gradient", vec![(0.0, 1.0), (1.0, 0.5)], Some(area))],
                }],
                CurveKind::PrecisionRecall,
            )
        };
        let (a, b) = (picture(0.75), picture(0.25));
        let differ: Vec<(u32, u32)> = a
            .enumerate_pixels()
            .filter(|(x, y, p)| *p != b.get_pixel(*x, *y))
            .map(|(x, y, _)| (x, y))
            .collect();
        assert!(differ.len() > 20);
        // Bottom left of the plot area, where the PR legend goes.
        assert!(differ
            .iter()
            .all(|&(x, y)| (x as i64) < MARGIN_L + 400 && (y as i64) > PANEL_H as i64 / 2));
    }

    #[test]
    fn titles_and_axis_labels_are_written() {
        let img = draw_curves(
            &[Panel {
                title: "ROC · η = 0.95".into(),
                curves: vec![],
            }],
            CurveKind::Roc,
        );
        let dark_in = |x0: u32, y0: u32, x1: u32, y1: u32| {
            (x0..x1)
                .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y)[0] < 100)
                .count()
        };
        // Title above the plot, the y label turned along the left edge, the x label below.
        assert!(dark_in(150, 5, 450, MARGIN_T as u32 - 4) > 100);
        assert!(dark_in(0, 100, 40, 400) > 100);
        assert!(dark_in(150, PANEL_H - 35, 450, PANEL_H) > 100);
        // The second column has no panel: blank.
        assert_eq!(dark_in(PANEL_W, 0, 2 * PANEL_W, PANEL_H), 0);
    }
}
