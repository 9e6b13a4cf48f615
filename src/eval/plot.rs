//! ROC and PR curve pictures drawn with the `image` crate alone: one panel
//! per η, axes with ticks, one line per method, a legend of swatches, and a
//! 5×7 bitmap font of our own for the labels (upper case, digits, `.+-=&()/:`).

use image::{Rgb, RgbImage};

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

/// Rows of each glyph, 5 bits each, the high bit on the left.
const GLYPHS: [(char, [u8; 7]); 47] = [
    ('A', [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11]),
    ('B', [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E]),
    ('C', [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E]),
    ('D', [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E]),
    ('E', [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F]),
    ('F', [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10]),
    ('G', [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F]),
    ('H', [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11]),
    ('I', [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E]),
    ('J', [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C]),
    ('K', [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11]),
    ('L', [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F]),
    ('M', [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11]),
    ('N', [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11]),
    ('O', [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E]),
    ('P', [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10]),
    ('Q', [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D]),
    ('R', [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11]),
    ('S', [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E]),
    ('T', [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04]),
    ('U', [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E]),
    ('V', [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04]),
    ('W', [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A]),
    ('X', [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11]),
    ('Y', [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04]),
    ('Z', [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F]),
    ('0', [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E]),
    ('1', [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E]),
    ('2', [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F]),
    ('3', [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E]),
    ('4', [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02]),
    ('5', [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E]),
    ('6', [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E]),
    ('7', [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08]),
    ('8', [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E]),
    ('9', [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C]),
    ('.', [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C]),
    ('+', [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00]),
    ('-', [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00]),
    ('=', [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00]),
    ('&', [0x0C, 0x12, 0x14, 0x08, 0x15, 0x12, 0x0D]),
    ('(', [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02]),
    (')', [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08]),
    ('/', [0x01, 0x02, 0x02, 0x04, 0x08, 0x08, 0x10]),
    (':', [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00]),
    (' ', [0x00; 7]),
    ('_', [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F]),
];

/// Width in pixels of `text` drawn at `scale`.
fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 6 * scale
}

fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, colour: Rgb<u8>) {
    for y in y0.max(0)..(y0 + h).min(img.height() as i64) {
        for x in x0.max(0)..(x0 + w).min(img.width() as i64) {
            img.put_pixel(x as u32, y as u32, colour);
        }
    }
}

/// Draws `text` (lower case shown as upper case; unknown characters as blanks).
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, colour: Rgb<u8>) {
    let s = scale as i64;
    for (k, ch) in text.chars().enumerate() {
        let ch = ch.to_ascii_uppercase();
        let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch) else {
            continue;
        };
        let gx = x + k as i64 * 6 * s;
        for (r, bits) in rows.iter().enumerate() {
            for c in 0..5 {
                if bits & (0x10 >> c) != 0 {
                    fill_rect(img, gx + c * s, y + r as i64 * s, s, s, colour);
                }
            }
        }
    }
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

/// One panel of curves.
pub struct Panel {
    pub title: String,
    /// `(method name, points in [0, 1]²)` per line.
    pub lines: Vec<(String, Vec<(f64, f64)>)>,
}

/// What kind of curve the panels show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CurveKind {
    Roc,
    PrecisionRecall,
}

const PANEL_W: u32 = 520;
const PANEL_H: u32 = 440;
const MARGIN_L: i64 = 70;
const MARGIN_R: i64 = 20;
const MARGIN_T: i64 = 40;
const MARGIN_B: i64 = 60;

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
    let title_x = ox + (PANEL_W as i64 - text_width(&panel.title, 2) as i64) / 2;
    draw_text(img, title_x, oy + 10, &panel.title, 2, BLACK);
    for k in 0..=5 {
        let v = k as f64 / 5.0;
        let (gx, _) = to_px(v, 0.0);
        let (_, gy) = to_px(0.0, v);
        draw_line(img, (gx, py0 as f64), (gx, (py0 + plot_h) as f64), 1, GRID, 0);
        draw_line(img, (px0 as f64, gy), ((px0 + plot_w) as f64, gy), 1, GRID, 0);
        let label = format!("{v:.1}");
        // Ticks and their numbers.
        draw_line(
            img,
            (gx, (py0 + plot_h) as f64),
            (gx, (py0 + plot_h + 5) as f64),
            2,
            BLACK,
            0,
        );
        draw_text(
            img,
            gx as i64 - text_width(&label, 1) as i64 / 2,
            py0 + plot_h + 9,
            &label,
            1,
            BLACK,
        );
        draw_line(img, ((px0 - 5) as f64, gy), (px0 as f64, gy), 2, BLACK, 0);
        draw_text(
            img,
            px0 - 10 - text_width(&label, 1) as i64,
            gy as i64 - 3,
            &label,
            1,
            BLACK,
        );
    }
    if kind == CurveKind::Roc {
        draw_line(img, to_px(0.0, 0.0), to_px(1.0, 1.0), 1, CHANCE, 6);
    }
    for (i, (_, points)) in panel.lines.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        for w in points.windows(2) {
            draw_line(img, to_px(w[0].0, w[0].1), to_px(w[1].0, w[1].1), 3, colour, 0);
        }
        if let [only] = points.as_slice() {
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
        CurveKind::Roc => ("FALSE POSITIVE RATE", "TPR"),
        CurveKind::PrecisionRecall => ("RECALL", "PREC."),
    };
    draw_text(
        img,
        px0 + (plot_w - text_width(x_label, 2) as i64) / 2,
        py0 + plot_h + 26,
        x_label,
        2,
        BLACK,
    );
    draw_text(img, ox + 4, py0 - 14, y_label, 1, BLACK);
    // Legend: bottom right for ROC (curves rise to the top left), bottom left for PR.
    let rows = panel.lines.len() as i64;
    let widest = panel.lines.iter().map(|(n, _)| text_width(n, 1)).max().unwrap_or(0) as i64;
    let box_w = widest + 34;
    let box_h = rows * 14 + 8;
    let bx = match kind {
        CurveKind::Roc => px0 + plot_w - box_w - 6,
        CurveKind::PrecisionRecall => px0 + 6,
    };
    let by = py0 + plot_h - box_h - 6;
    if rows > 0 {
        fill_rect(img, bx, by, box_w, box_h, WHITE);
        for (i, (name, points)) in panel.lines.iter().enumerate() {
            let y = by + 5 + i as i64 * 14;
            fill_rect(img, bx + 5, y, 18, 8, PALETTE[i % PALETTE.len()]);
            let shown = if points.is_empty() {
                format!("{name} (NONE)")
            } else {
                name.clone()
            };
            draw_text(img, bx + 28, y, &shown, 1, BLACK);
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

    #[test]
    fn text_is_drawn_in_the_glyph_shapes() {
        let mut img = RgbImage::from_pixel(12, 7, WHITE);
        draw_text(&mut img, 0, 0, "1-", 1, BLACK);
        // '1' has its stem in column 2 on every row but the first.
        assert_eq!(*img.get_pixel(2, 3), BLACK);
        assert_eq!(*img.get_pixel(0, 3), WHITE);
        // '-' is the middle row of the second cell.
        assert_eq!(*img.get_pixel(6, 3), BLACK);
        assert_eq!(*img.get_pixel(6, 2), WHITE);
    }

    #[test]
    fn curves_use_one_colour_per_method() {
        let panels = vec![Panel {
            title: "ETA 0.95".into(),
            lines: vec![
                ("A".into(), vec![(0.0, 0.0), (0.0, 1.0), (1.0, 1.0)]),
                ("B".into(), vec![(0.0, 0.0), (1.0, 1.0)]),
            ],
        }];
        let img = draw_curves(&panels, CurveKind::Roc);
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(PALETTE[0]) > 100);
        assert!(count(PALETTE[1]) > 100);
        assert_eq!(count(PALETTE[2]), 0);
    }
}
