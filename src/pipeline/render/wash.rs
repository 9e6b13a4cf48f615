//! The hazards as people see them: safe ground left exactly as the camera saw it,
//! unsafe ground under a translucent hatched red wash with a crisp outline at its
//! boundary. Every picture for people starts from it.

use image::RgbImage;

use super::line_width;
use crate::pipeline::Mask;

/// The wash over unsafe pixels in the pictures for people.
pub const HAZARD_COLOUR: [u8; 3] = [235, 20, 20];
/// The outline at the boundary of the unsafe areas, and of the legend's swatch.
pub const HAZARD_EDGE: [u8; 3] = [255, 36, 36];
/// Weight of the wash between the hatch lines, and on them, out of 256.
const WASH_WEIGHT: u16 = 92;
const HATCH_WEIGHT: u16 = 176;

/// How the hazards of a picture are marked, from its size.
pub(super) struct HazardStyle {
    /// Width of the outline, inside the unsafe area.
    pub(super) edge: usize,
    /// The hatch: a line `stripe` pixels wide every `period` pixels, diagonal.
    pub(super) period: usize,
    pub(super) stripe: usize,
}

impl HazardStyle {
    pub(super) fn of(img: &RgbImage) -> HazardStyle {
        let period = (img.width().min(img.height()) as usize / 40).max(8);
        HazardStyle {
            edge: line_width(img) as usize,
            period,
            stripe: (period / 4).max(2),
        }
    }
}

/// Set where `mask` is set and a clear pixel lies within `thickness`
/// pixels (in x and in y): the inner rim of each unsafe area, `thickness`
/// wide. The picture's border is no boundary.
fn hazard_edge(mask: &Mask, thickness: usize) -> Vec<u8> {
    let (w, h) = (mask.width(), mask.height());
    let reach = thickness.min(w.max(h));
    let data = mask.data();
    // Per row: a clear pixel within `reach` columns, by ORs of the row's
    // clear pixels shifted by 1..=reach either way (loops that vectorise).
    let mut near = vec![0u8; w * h];
    let mut clear = vec![0u8; w];
    for (row, out) in data.chunks_exact(w).zip(near.chunks_exact_mut(w)) {
        clear.iter_mut().zip(row).for_each(|(c, &m)| *c = u8::from(m == 0));
        out.copy_from_slice(&clear);
        for d in 1..=reach.min(w - 1) {
            out[d..].iter_mut().zip(&clear[..w - d]).for_each(|(o, &c)| *o |= c);
            out[..w - d].iter_mut().zip(&clear[d..]).for_each(|(o, &c)| *o |= c);
        }
    }
    // Then per column: such a pixel within `reach` rows.
    let mut edge = vec![0u8; w * h];
    for (y, out) in edge.chunks_exact_mut(w).enumerate() {
        for near_row in near[y.saturating_sub(reach) * w..(y + reach + 1).min(h) * w].chunks_exact(w) {
            out.iter_mut().zip(near_row).for_each(|(o, &n)| *o |= n);
        }
        out.iter_mut()
            .zip(&data[y * w..(y + 1) * w])
            .for_each(|(o, &m)| *o &= u8::from(m != 0));
    }
    edge
}

/// Marks the unsafe pixels of `img` in place: the hatched wash, the outline at their rim.
pub(super) fn paint_hazards(img: &mut RgbImage, mask: &Mask, style: &HazardStyle) {
    let w = img.width() as usize;
    if w == 0 {
        return;
    }
    let edge = hazard_edge(mask, style.edge);
    // The wash's weight at each hatch phase, (x + y) mod period, laid out so
    // that row y reads its weights from offset y mod period.
    let weights: Vec<u16> = (0..w + style.period)
        .map(|k| {
            if k % style.period < style.stripe {
                HATCH_WEIGHT
            } else {
                WASH_WEIGHT
            }
        })
        .collect();
    let pixels: &mut [u8] = img;
    let rows = pixels
        .chunks_exact_mut(w * 3)
        .zip(mask.data().chunks_exact(w))
        .zip(edge.chunks_exact(w));
    for (y, ((row, mask_row), edge_row)) in rows.enumerate() {
        let weights = &weights[y % style.period..y % style.period + w];
        // Runs of unsafe pixels; clear ones are skipped untouched.
        let mut x = 0;
        while let Some(start) = mask_row[x..].iter().position(|&m| m != 0) {
            let start = x + start;
            let end = mask_row[start..].iter().position(|&m| m == 0).map_or(w, |n| start + n);
            let run = row[start * 3..end * 3]
                .chunks_exact_mut(3)
                .zip(&edge_row[start..end])
                .zip(&weights[start..end]);
            for ((px, &e), &weight) in run {
                if e != 0 {
                    px.copy_from_slice(&HAZARD_EDGE);
                } else {
                    for (p, c) in px.iter_mut().zip(HAZARD_COLOUR) {
                        *p = ((*p as u16 * (256 - weight) + c as u16 * weight + 128) >> 8) as u8;
                    }
                }
            }
            x = end;
        }
    }
}

/// The frame as people see it: safe pixels exactly as the camera saw them,
/// unsafe ones under a translucent hatched red wash, outlined in red at
/// their boundary. A mask of another size than the frame marks nothing.
pub fn hazard_wash(frame: &RgbImage, unsafe_mask: &Mask) -> RgbImage {
    let mut out = frame.clone();
    if (unsafe_mask.width(), unsafe_mask.height()) == (frame.width() as usize, frame.height() as usize) {
        paint_hazards(&mut out, unsafe_mask, &HazardStyle::of(frame));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// The rim by testing every pixel's neighbourhood.
    fn reference_edge(mask: &Mask, thickness: usize) -> Vec<u8> {
        let (w, h) = (mask.width() as i64, mask.height() as i64);
        let reach = thickness as i64;
        let mut out = vec![0u8; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                if !mask.get(x as usize, y as usize) {
                    continue;
                }
                let near_clear = (y - reach..=y + reach).any(|yy| {
                    (x - reach..=x + reach)
                        .any(|xx| xx >= 0 && yy >= 0 && xx < w && yy < h && !mask.get(xx as usize, yy as usize))
                });
                out[(y * w + x) as usize] = u8::from(near_clear);
            }
        }
        out
    }

    #[test]
    fn the_hazard_rim_is_the_unsafe_pixels_near_a_clear_one() {
        let mut seed = 0x6564_6765_u64;
        for case in 0..60 {
            let (w, h) = (1 + case % 13, 1 + (case * 7) % 11);
            let mut mask = Mask::empty(w, h);
            for y in 0..h {
                for x in 0..w {
                    seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    mask.set(x, y, (seed >> 60) < 11);
                }
            }
            for thickness in 1..=4 {
                assert_eq!(
                    hazard_edge(&mask, thickness),
                    reference_edge(&mask, thickness),
                    "{w}x{h} thickness {thickness}"
                );
            }
        }
    }

    #[test]
    fn the_wash_marks_hazards_and_leaves_safe_ground_as_it_is() {
        let frame = RgbImage::from_fn(200, 100, |x, y| Rgb([(x % 256) as u8, (y * 2) as u8, 60]));
        let mut mask = Mask::empty(200, 100);
        // A hazard touching the picture's left border.
        mask.fill_box(0.0, 20.0, 80.0, 70.0);
        let out = hazard_wash(&frame, &mask);
        for (x, y, p) in out.enumerate_pixels() {
            if !mask.get(x as usize, y as usize) {
                assert_eq!(p, frame.get_pixel(x, y), "safe pixel ({x}, {y}) changed");
            }
        }
        let edge = line_width(&frame) as u32;
        // The rim: solid red on the hazard's side of its boundary, not at the picture's border.
        let (x0, y0, x1, y1) = (0, 20, 80, 70);
        for y in y0..y1 {
            assert_eq!(*out.get_pixel(x1 - 1, y), Rgb(HAZARD_EDGE));
            assert_eq!(*out.get_pixel(x1 - edge, y), Rgb(HAZARD_EDGE));
            if y >= y0 + edge && y < y1 - edge {
                assert_ne!(*out.get_pixel(x0, y), Rgb(HAZARD_EDGE), "row {y}");
                assert_ne!(*out.get_pixel(x1 - edge - 1, y), Rgb(HAZARD_EDGE), "row {y}");
            }
        }
        for x in 0..x1 {
            assert_eq!(*out.get_pixel(x, y0), Rgb(HAZARD_EDGE));
            assert_eq!(*out.get_pixel(x, y1 - 1), Rgb(HAZARD_EDGE));
        }
        // Inside: redder than the frame, yet the frame still shows through.
        for (x, y) in [(20, 40), (40, 45), (60, 50)] {
            let (before, after) = (frame.get_pixel(x, y), out.get_pixel(x, y));
            assert!(
                after[0] > before[0] && after[2] < before[2],
                "({x}, {y}) {before:?} -> {after:?}"
            );
            assert!(after[1] > 0 || before[1] == 0);
        }
        // Hatched: two weights of wash inside the hazard.
        let row: Vec<Rgb<u8>> = (10..60)
            .map(|x| {
                let (f, o) = (frame.get_pixel(x, 45), out.get_pixel(x, 45));
                Rgb([o[0].saturating_sub(f[0]), 0, 0])
            })
            .collect();
        let (lo, hi) = (
            row.iter().map(|p| p[0]).min().unwrap(),
            row.iter().map(|p| p[0]).max().unwrap(),
        );
        assert!(hi > lo + 40, "hatch contrast {lo}..{hi}");
        // A mask of another size marks nothing.
        assert_eq!(hazard_wash(&frame, &Mask::full(10, 10)), frame);
    }
}
