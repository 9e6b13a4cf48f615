//! Foreground: what differs from the batch's background in each registered frame.
//!
//! The background is the per-cell median of the registered frames, channel by channel;
//! a cell of a frame is foreground when its most changed channel differs from it by
//! more than `max(FLOOR, K × the frame's median difference)`, so noise, texture and
//! misregistration raise the bar instead of passing it. Foreground cells make objects:
//! 8-connected components of at least [`MIN_OBJECT_CELLS`] cells, after an opening that
//! drops lines one cell thick (the edges a registration a pixel off lights up).

use super::registration::Registered;
use crate::pipeline::parallel::parallel_map;

/// The smallest difference from the background that counts, grey levels (0-255).
const FLOOR: f32 = 18.0;
/// How many times a frame's median difference a cell must differ by.
const K: f32 = 4.0;
/// The smallest object, in cells (a person of ~0.5 m at 4 m: a few hundred pixels).
pub const MIN_OBJECT_CELLS: usize = 6;

/// The objects of each registered frame, in frame order.
pub(super) fn objects_per_frame(registered: &Registered) -> Vec<Vec<Object>> {
    let (gw, gh) = (registered.width, registered.height);
    let colours = &registered.colours;
    // Cells every frame covers; the background is their median, channel by channel.
    let background: Vec<Vec<f32>> = parallel_map(&[0, 1, 2], |&c| {
        let frames_channel: Vec<&[f32]> = colours.iter().map(|r| r[c].as_slice()).collect();
        let mut column = vec![0f32; frames_channel.len()];
        (0..gw * gh)
            .map(|i| {
                let mut covered = true;
                for (v, values) in column.iter_mut().zip(&frames_channel) {
                    *v = values[i];
                    covered &= !v.is_nan();
                }
                if covered {
                    median(&mut column).unwrap_or(f32::NAN)
                } else {
                    f32::NAN
                }
            })
            .collect()
    });
    parallel_map(colours, |values| {
        // How far each cell is from the background: its most changed channel (0 where a
        // frame does not cover it: NaN is no maximum).
        let distance: Vec<f32> = (0..gw * gh)
            .map(|i| {
                (0..3)
                    .map(|c| (values[c][i] - background[c][i]).abs())
                    .fold(0f32, f32::max)
            })
            .collect();
        let typical = median(&mut distance.clone()).unwrap_or(0.0);
        let threshold = FLOOR.max(K * typical);
        let foreground: Vec<bool> = distance.iter().map(|d| *d > threshold).collect();
        objects(&opened(&foreground, gw, gh), gw, gh)
    })
}

/// A foreground component of one frame.
#[derive(Debug, Clone)]
pub(super) struct Object {
    /// Its cells `(x, y)`.
    pub cells: Vec<(usize, usize)>,
    /// The mean of its cells' centres, in cells.
    pub centroid: (f64, f64),
    /// `(x0, y0, x1, y1)` in cells, ends exclusive.
    pub bbox: (usize, usize, usize, usize),
}

/// `foreground` opened by a 2 × 2 square: only cells of some wholly moving 2 × 2 block
/// stay. A registration off by a pixel lights the edges of sharp still things (a pad's
/// border, paving joints) as lines one cell thick; whatever really moves is thicker.
fn opened(foreground: &[bool], width: usize, height: usize) -> Vec<bool> {
    let at = |x: usize, y: usize| foreground[y * width + x];
    let core = |x: usize, y: usize| {
        x + 1 < width && y + 1 < height && at(x, y) && at(x + 1, y) && at(x, y + 1) && at(x + 1, y + 1)
    };
    (0..width * height)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            core(x, y)
                || (x > 0 && core(x - 1, y))
                || (y > 0 && core(x, y - 1))
                || (x > 0 && y > 0 && core(x - 1, y - 1))
        })
        .collect()
}

/// 8-connected components of `foreground` (a grid of bools) of at least the smallest size.
fn objects(foreground: &[bool], width: usize, height: usize) -> Vec<Object> {
    let mut seen = vec![false; foreground.len()];
    let mut found = Vec::new();
    for start in 0..foreground.len() {
        if !foreground[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        let mut stack = vec![start];
        let mut cells = Vec::new();
        while let Some(i) = stack.pop() {
            let (x, y) = (i % width, i / width);
            cells.push((x, y));
            for ny in y.saturating_sub(1)..=(y + 1).min(height - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(width - 1) {
                    let j = ny * width + nx;
                    if foreground[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if cells.len() >= MIN_OBJECT_CELLS {
            let n = cells.len() as f64;
            let cx = cells.iter().map(|c| c.0 as f64 + 0.5).sum::<f64>() / n;
            let cy = cells.iter().map(|c| c.1 as f64 + 0.5).sum::<f64>() / n;
            let bbox = cells.iter().fold((usize::MAX, usize::MAX, 0, 0), |b, &(x, y)| {
                (b.0.min(x), b.1.min(y), b.2.max(x + 1), b.3.max(y + 1))
            });
            found.push(Object {
                cells,
                centroid: (cx, cy),
                bbox,
            });
        }
    }
    found
}

/// The per-cell median of values (NaN: not covered, skipped).
fn median(values: &mut [f32]) -> Option<f32> {
    let mut n = 0;
    for i in 0..values.len() {
        if !values[i].is_nan() {
            values[n] = values[i];
            n += 1;
        }
    }
    let covered = &mut values[..n];
    if covered.is_empty() {
        return None;
    }
    if n <= 16 {
        // A cell's few frames: an insertion sort, without the partition's overhead.
        for i in 1..n {
            let mut j = i;
            while j > 0 && covered[j - 1] > covered[j] {
                covered.swap(j - 1, j);
                j -= 1;
            }
        }
        return Some(if n % 2 == 1 {
            covered[n / 2]
        } else {
            (covered[n / 2 - 1] + covered[n / 2]) / 2.0
        });
    }
    let (below, middle, _) = covered.select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let middle = *middle;
    Some(if n % 2 == 1 {
        middle
    } else {
        let below_middle = below.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (below_middle + middle) / 2.0
    })
}
