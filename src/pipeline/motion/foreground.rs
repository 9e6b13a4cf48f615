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
    let background: Vec<Vec<f32>> = (0..3)
        .map(|c| {
            let frames_channel: Vec<&[f32]> = colours.iter().map(|r| r[c].as_slice()).collect();
            median_across_frames(&frames_channel)
        })
        .collect();
    parallel_map(colours, |values| {
        // How far each cell is from the background: its most changed channel (0 where a
        // frame does not cover it: NaN is no maximum).
        let mut distance = vec![0f32; gw * gh];
        for (values, background) in values.iter().zip(&background) {
            for ((d, v), b) in distance.iter_mut().zip(values).zip(background) {
                *d = d.max((v - b).abs());
            }
        }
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
    if width < 2 || height < 2 {
        return vec![false; width * height];
    }
    // Where a wholly moving 2 × 2 block has its top left cell (none on the last row and
    // column), then every cell of such a block: row slices, no index checked per cell.
    let mut core = vec![false; width * height];
    for y in 0..height - 1 {
        let (row, below) = (
            &foreground[y * width..][..width],
            &foreground[(y + 1) * width..][..width],
        );
        let out = &mut core[y * width..][..width - 1];
        for (x, c) in out.iter_mut().enumerate() {
            *c = row[x] & row[x + 1] & below[x] & below[x + 1];
        }
    }
    let mut opened = core.clone();
    for y in 0..height {
        let out = &mut opened[y * width..][..width];
        let row = &core[y * width..][..width];
        for x in 1..width {
            out[x] |= row[x - 1];
        }
        if y > 0 {
            let above = &core[(y - 1) * width..][..width];
            out[0] |= above[0];
            for x in 1..width {
                out[x] |= above[x] | above[x - 1];
            }
        }
    }
    opened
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

/// Each cell's median over `frames` (each a grid of one channel), NaN where a frame does
/// not cover it. The frames are sorted cell by cell with an odd-even transposition network
/// (compare and exchange neighbouring frames, as many rounds as frames), each exchange a
/// pass of `min` and `max` over every cell at once: vector operations where a sort per
/// cell is a branch per value.
fn median_across_frames(frames: &[&[f32]]) -> Vec<f32> {
    let Some(first) = frames.first() else {
        return Vec::new();
    };
    let n = frames.len();
    let mut sorted: Vec<Vec<f32>> = frames.iter().map(|f| f.to_vec()).collect();
    for round in 0..n {
        for i in (round % 2..n - 1).step_by(2) {
            let (low, high) = sorted.split_at_mut(i + 1);
            for (a, b) in low[i].iter_mut().zip(high[0].iter_mut()) {
                // A NaN drops out of min and max here; its cell is NaN below.
                (*a, *b) = (a.min(*b), a.max(*b));
            }
        }
    }
    (0..first.len())
        .map(|i| {
            if frames.iter().any(|f| f[i].is_nan()) {
                f32::NAN
            } else if n % 2 == 1 {
                sorted[n / 2][i]
            } else {
                (sorted[n / 2 - 1][i] + sorted[n / 2][i]) / 2.0
            }
        })
        .collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The opening as its definition reads: a cell stays when one of the four 2 × 2
    /// blocks it belongs to is wholly set.
    fn opened_reference(foreground: &[bool], width: usize, height: usize) -> Vec<bool> {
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

    #[test]
    fn the_opening_drops_lines_one_cell_thick_and_keeps_blocks() {
        // A 2 × 2 block, and a line one cell thick below it.
        let (w, h) = (6, 5);
        let mut cells = vec![false; w * h];
        for &(x, y) in &[(1, 1), (2, 1), (1, 2), (2, 2)] {
            cells[y * w + x] = true;
        }
        for x in 0..w {
            cells[4 * w + x] = true;
        }
        let open = opened(&cells, w, h);
        assert_eq!(open.iter().filter(|c| **c).count(), 4);
        assert!(open[w + 1] && open[2 * w + 2] && !open[4 * w]);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]

        #[test]
        fn the_opening_is_its_definition_cell_for_cell(
            width in 1usize..24,
            height in 1usize..24,
            seed in proptest::prelude::any::<u64>(),
        ) {
            let mut state = seed | 1;
            let cells: Vec<bool> = (0..width * height)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    state % 3 != 0
                })
                .collect();
            proptest::prop_assert_eq!(opened(&cells, width, height), opened_reference(&cells, width, height));
        }

        #[test]
        fn the_median_across_frames_is_each_cells_median(
            frames in proptest::collection::vec(
                proptest::collection::vec(proptest::prop_oneof![8 => 0f32..255.0, 1 => proptest::strategy::Just(f32::NAN)], 40),
                1..9,
            ),
        ) {
            let grids: Vec<&[f32]> = frames.iter().map(|f| f.as_slice()).collect();
            let found = median_across_frames(&grids);
            for (i, value) in found.iter().enumerate() {
                let mut column: Vec<f32> = frames.iter().map(|f| f[i]).collect();
                if column.iter().any(|v| v.is_nan()) {
                    proptest::prop_assert!(value.is_nan());
                } else {
                    proptest::prop_assert_eq!(Some(*value), median(&mut column));
                }
            }
        }
    }
}
