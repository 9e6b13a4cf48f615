//! Registration: where each frame of a batch sits on the decision frame (a hover's
//! drift), and its colours read through that shift.
//!
//! One pass over each frame's pixels sums its channels over 2×2-pixel blocks and takes
//! their luma, the finest level of a pyramid of 2-, 4- and 8-pixel blocks. Each frame is
//! registered, brightness matched (a cloud or an exposure step changes every cell alike
//! and is not motion), onto the next: the translation within ±64 px that minimises the
//! mean absolute difference of the overlap, searched on 8-pixel blocks over one row in
//! four (with a small bias to small shifts: a texture's period can fit about as well)
//! and refined on 4-pixel cells; the steps are added up to the decision frame and
//! refined against it from the 8-pixel blocks down to the 2-pixel ones (over every other
//! row). Its red, green and blue are then read over [`CELL`]-pixel cells through that
//! shift.
//!
//! Only the wide search looks at many shifts, on 1/256 of the pixels; every other step
//! looks a block around the coarser one's answer. (A 16-pixel level under it was tried:
//! its blocks round a drift by up to 8 px, and a texture's half period then fitted
//! better than the true drift.)

use image::RgbImage;

use super::CELL;
use crate::pipeline::parallel::parallel_map;

/// Pixels on a side of the blocks each frame is summed over in its one pass, the cells of
/// the registration's last step.
const BLOCK: usize = 2;
/// The pyramid's levels: blocks of 2, 4 ([`CELL`]) and 8 pixels.
const LEVELS: usize = 3;
/// The level of [`CELL`]-pixel cells, where the colours are compared.
const CELL_LEVEL: usize = 1;
/// How much a coarse shift's misfit grows per 8-pixel block it moves (see
/// [`Pair::best_shift`]).
const COARSE_BIAS: f64 = 0.05;
/// The largest drift between two frames found, in blocks of the coarsest level:
/// ±(8 × 8) = ±64 pixels.
pub const MAX_SHIFT_BLOCKS: i64 = 8;
/// Rows compared in the wide search: one in this many (a drift is found as well on a
/// quarter of the rows of 8-pixel blocks, a few thousand of them, at a quarter of the
/// cost; the finer levels, which look a block around it, see more).
const COARSE_ROW_STEP: usize = 4;
/// Rows compared on the finest level, 2-pixel cells: one in this many.
const FINE_ROW_STEP: usize = 2;

/// The frames of a batch registered onto the last one.
pub struct Registered {
    /// Each frame's translation `(dx, dy)` onto the decision frame, pixels, oldest first
    /// (the decision frame's is `(0, 0)`).
    pub shifts: Vec<(i64, i64)>,
    /// Each frame's mean red, green and blue over [`CELL`]-pixel cells read through its
    /// shift, brightness matched to the decision frame; NaN where it does not cover a cell.
    pub colours: Vec<[Vec<f32>; 3]>,
    /// The cells on a side of those grids.
    pub width: usize,
    pub height: usize,
}

/// `frames` (oldest first, the decision frame last, all of one size, two or more)
/// registered onto the decision frame.
pub fn register(frames: &[&RgbImage]) -> Registered {
    let summed = sum_frames(frames);
    let last = summed.len() - 1;
    let target_mean = summed[last].1.mean_at_cells;
    let earlier: Vec<usize> = (0..last).collect();
    // Each frame registered onto the next one (a second's drift is small, where a
    // batch's may pass a texture's period), the steps added up to the decision frame.
    let steps = parallel_map(&earlier, |&i| {
        let (fixed, moving) = (&summed[i + 1].1, &summed[i].1);
        step_in_cells(fixed, moving, gain_onto(moving.mean_at_cells, fixed.mean_at_cells))
    });
    let mut around = vec![(0i64, 0i64); frames.len()];
    for i in (0..last).rev() {
        around[i] = (around[i + 1].0 + steps[i].0, around[i + 1].1 + steps[i].1);
    }
    // The sum of the steps carries their roundings: each frame is refined against the
    // decision frame itself, then its colours read through its shift.
    let every: Vec<usize> = (0..frames.len()).collect();
    let (target, per_frame) = (&summed[last].1, &summed);
    let moved = parallel_map(&every, |&i| {
        let (channels, pyramid) = &per_frame[i];
        let gain = gain_onto(pyramid.mean_at_cells, target_mean);
        let blocks = if i == last {
            (0, 0)
        } else {
            refine_in_blocks(target, pyramid, gain, around[i])
        };
        let shift = (blocks.0 * BLOCK as i64, blocks.1 * BLOCK as i64);
        (shift, channels.moved(blocks, gain))
    });
    let cells = &target.levels[CELL_LEVEL];
    let (width, height) = (cells.width, cells.height);
    let (shifts, colours) = moved.into_iter().unzip();
    Registered {
        shifts,
        colours,
        width,
        height,
    }
}

/// Each frame's channel sums and luma pyramid, a frame a core. (Splitting frames into
/// bands of rows to share five frames evenly between two cores cost more in joining
/// the bands than it saved.)
fn sum_frames(frames: &[&RgbImage]) -> Vec<(Channels, Pyramid)> {
    parallel_map(frames, |frame| {
        let (channels, luma) = Channels::of_frame(frame);
        (channels, Pyramid::of(luma))
    })
}

/// The gain that brings a frame of mean `from` to the brightness of one of mean `onto`
/// (1 for a black frame, where a gain means nothing).
fn gain_onto(from: f32, onto: f32) -> f32 {
    if from > 1.0 {
        onto / from
    } else {
        1.0
    }
}

/// Where `moving` sits on `fixed`, in [`CELL`]-pixel cells: searched wide on the
/// coarsest level, then a block around it on each finer one down to the cells.
fn step_in_cells(fixed: &Pyramid, moving: &Pyramid, gain: f32) -> (i64, i64) {
    let coarsest = LEVELS - 1;
    let pair = |level: usize| Pair {
        fixed: &fixed.levels[level],
        moving: &moving.levels[level],
        gain,
    };
    let mut shift = pair(coarsest).best_shift((0, 0), MAX_SHIFT_BLOCKS, COARSE_BIAS, COARSE_ROW_STEP);
    for level in (CELL_LEVEL..coarsest).rev() {
        shift = pair(level).best_shift((2 * shift.0, 2 * shift.1), 1, 0.0, 1);
    }
    shift
}

/// Where `frame` sits on the decision frame `target`, in [`BLOCK`]-pixel blocks, from
/// `around` (cells): a block around it on the 8-pixel blocks (the summed steps carry up
/// to 2 px of rounding each), then a cell or block around that on each finer level.
fn refine_in_blocks(target: &Pyramid, frame: &Pyramid, gain: f32, around: (i64, i64)) -> (i64, i64) {
    let pair = |level: usize| Pair {
        fixed: &target.levels[level],
        moving: &frame.levels[level],
        gain,
    };
    let coarse = (around.0.div_euclid(2), around.1.div_euclid(2));
    let mut shift = pair(CELL_LEVEL + 1).best_shift(coarse, 1, 0.0, 1);
    for level in (0..=CELL_LEVEL).rev() {
        let row_step = if level == 0 { FINE_ROW_STEP } else { 1 };
        shift = pair(level).best_shift((2 * shift.0, 2 * shift.1), 1, 0.0, row_step);
    }
    shift
}

/// Rec. 601 luma, as the grey of the gradient stage: what frames are registered on.
/// (Moving is measured on the colour channels: a red shirt on a lawn differs in colour
/// far more than in grey.)
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

/// A grid of block means of one weighting of the channels.
#[derive(Debug, Clone, PartialEq)]
struct Grid {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

/// The luma of a frame over blocks of 2, 4 and 8 pixels.
#[derive(Debug, Clone, PartialEq)]
struct Pyramid {
    levels: [Grid; LEVELS],
    /// The mean of its [`CELL`]-pixel level, that brightness is matched on.
    mean_at_cells: f32,
}

impl Pyramid {
    /// The pyramid over `finest` (2-pixel blocks).
    fn of(finest: Grid) -> Pyramid {
        let mut levels = vec![finest];
        for _ in 1..LEVELS {
            let next = levels.last().expect("the finest level").coarser(2);
            levels.push(next);
        }
        let mean_at_cells = levels[CELL_LEVEL].mean();
        Pyramid {
            levels: levels.try_into().expect("one grid a level"),
            mean_at_cells,
        }
    }
}

/// The channel sums of `BLOCK × BLOCK` pixel blocks of a frame (at most 4 × 255: they
/// fit 16 bits): the one pass over its pixels, from which the luma it is registered on
/// and the colours it is compared on are both read.
#[derive(Debug, Clone, PartialEq)]
struct Channels {
    width: usize,
    height: usize,
    sums: [Vec<u16>; 3],
}

impl Channels {
    /// The sums of `frame`'s blocks, and their mean luma.
    fn of_frame(frame: &RgbImage) -> (Channels, Grid) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { Channels::of_frame_avx2(frame) };
        }
        Channels::of_frame_portable(frame)
    }

    /// The same loop compiled for AVX2 (integer sums: the same results).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn of_frame_avx2(frame: &RgbImage) -> (Channels, Grid) {
        Channels::of_frame_portable(frame)
    }

    #[inline(always)]
    fn of_frame_portable(frame: &RgbImage) -> (Channels, Grid) {
        let row_bytes = frame.width() as usize * 3;
        let width = frame.width() as usize / BLOCK;
        let raw = frame.as_raw();
        let height = frame.height() as usize / BLOCK;
        let mut sums = [
            vec![0u16; width * height],
            vec![0u16; width * height],
            vec![0u16; width * height],
        ];
        let mut luma = vec![0f32; width * height];
        let weights = LUMA.map(|w| w / (BLOCK * BLOCK) as f32);
        let [reds, greens, blues] = &mut sums;
        let rows_out = reds
            .chunks_exact_mut(width.max(1))
            .zip(greens.chunks_exact_mut(width.max(1)))
            .zip(blues.chunks_exact_mut(width.max(1)))
            .zip(luma.chunks_exact_mut(width.max(1)));
        // A block row's two pixel rows added first, byte by byte (in vector lanes), then
        // each block's two columns of that, channel by channel, then their luma.
        let mut columns = vec![0u16; width * 6];
        for (by, (((red, green), blue), grey)) in rows_out.enumerate() {
            let top = &raw[2 * by * row_bytes..][..width * 6];
            let bottom = &raw[(2 * by + 1) * row_bytes..][..width * 6];
            for ((sum, t), b) in columns.iter_mut().zip(top).zip(bottom) {
                *sum = *t as u16 + *b as u16;
            }
            let (pairs, _) = columns.as_chunks::<6>();
            for (pair, ((r, g), bl)) in pairs
                .iter()
                .zip(red.iter_mut().zip(green.iter_mut()).zip(blue.iter_mut()))
            {
                (*r, *g, *bl) = (pair[0] + pair[3], pair[1] + pair[4], pair[2] + pair[5]);
            }
            for (y, ((r, g), b)) in grey.iter_mut().zip(red.iter().zip(green.iter()).zip(blue.iter())) {
                *y = weights[0] * *r as f32 + weights[1] * *g as f32 + weights[2] * *b as f32;
            }
        }
        let luma = Grid {
            width,
            height,
            data: luma,
        };
        (Channels { width, height, sums }, luma)
    }

    /// The mean of each channel over [`CELL`]-pixel cells (2 × 2 of these blocks), moved
    /// by `(dx, dy)` blocks (the cell at `x` reads the blocks at `x − dx`), times `gain`;
    /// NaN where the moved blocks do not cover a whole cell.
    fn moved(&self, shift: (i64, i64), gain: f32) -> [Vec<f32>; 3] {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.moved_avx2(shift, gain) };
        }
        self.moved_portable(shift, gain)
    }

    /// The same loops compiled for AVX2: the same sums and products.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn moved_avx2(&self, shift: (i64, i64), gain: f32) -> [Vec<f32>; 3] {
        self.moved_portable(shift, gain)
    }

    #[inline(always)]
    fn moved_portable(&self, (dx, dy): (i64, i64), gain: f32) -> [Vec<f32>; 3] {
        const FACTOR: usize = CELL / BLOCK;
        let (gw, gh) = (self.width / FACTOR, self.height / FACTOR);
        let scale = gain / (CELL * CELL) as f32;
        // The cells whose moved blocks lie inside, along one axis.
        let inside = |cells: usize, blocks: usize, d: i64| {
            let first = (d.max(0) as usize).div_ceil(FACTOR);
            let end = ((blocks as i64 + d) / FACTOR as i64).clamp(0, cells as i64) as usize;
            first..end.max(first)
        };
        let (xs, ys) = (inside(gw, self.width, dx), inside(gh, self.height, dy));
        self.sums.each_ref().map(|sums| {
            let mut out = vec![f32::NAN; gw * gh];
            let mut pair_rows = vec![0u16; self.width];
            for cy in ys.clone() {
                let y0 = ((cy * FACTOR) as i64 - dy) as usize;
                let (upper, lower) = (
                    &sums[y0 * self.width..][..self.width],
                    &sums[(y0 + 1) * self.width..][..self.width],
                );
                pair_rows
                    .iter_mut()
                    .zip(upper.iter().zip(lower))
                    .for_each(|(total, (u, l))| *total = u + l);
                let x0 = ((xs.start * FACTOR) as i64 - dx) as usize;
                let (pairs, _) = pair_rows[x0..x0 + xs.len() * FACTOR].as_chunks::<FACTOR>();
                let cells = &mut out[cy * gw + xs.start..cy * gw + xs.end];
                for (cell, pair) in cells.iter_mut().zip(pairs) {
                    *cell = (pair[0] + pair[1]) as f32 * scale;
                }
            }
            out
        })
    }
}

impl Grid {
    /// The mean of `factor × factor` blocks.
    fn coarser(&self, factor: usize) -> Grid {
        let (w, h) = ((self.width / factor).max(1), (self.height / factor).max(1));
        let mut data = vec![0f32; w * h];
        let span = factor.min(self.width);
        for y in 0..(h * factor).min(self.height) {
            let out = &mut data[(y / factor) * w..(y / factor) * w + w];
            let row = &self.data[y * self.width..(y + 1) * self.width];
            for (out, block) in out.iter_mut().zip(row.chunks_exact(span)) {
                *out += block.iter().sum::<f32>();
            }
        }
        let area = (factor.min(self.width) * factor.min(self.height)) as f32;
        data.iter_mut().for_each(|v| *v /= area);
        Grid {
            width: w,
            height: h,
            data,
        }
    }

    fn mean(&self) -> f32 {
        self.data.iter().sum::<f32>() / self.data.len() as f32
    }
}

/// One level of two frames' pyramids, `moving` brightness matched by `gain`, to find
/// where it sits on `fixed`.
struct Pair<'a> {
    fixed: &'a Grid,
    moving: &'a Grid,
    gain: f32,
}

impl Pair<'_> {
    /// The mean absolute difference of `moving` shifted by `shift` against `fixed` on
    /// their overlap, over one row in `row_step`; None when the overlap is under half
    /// the grid.
    fn misfit(&self, (dx, dy): (i64, i64), row_step: usize) -> Option<f64> {
        let (fixed, moving) = (self.fixed, self.moving);
        // The overlap as a rectangle of `fixed`: rows and columns whose `(x − dx, y − dy)`
        // lies in `moving`; its rows are slices of both, summed without a branch.
        let range = |size: usize, other: usize, d: i64| {
            let start = d.max(0) as usize;
            let end = ((other as i64 + d).min(size as i64)).max(0) as usize;
            start..end.max(start)
        };
        let (xs, ys) = (
            range(fixed.width, moving.width, dx),
            range(fixed.height, moving.height, dy),
        );
        if 2 * xs.len() * ys.len() < fixed.data.len() {
            return None;
        }
        let (mut sum, mut rows) = (0f64, 0usize);
        for y in ys.step_by(row_step) {
            let row = &fixed.data[y * fixed.width + xs.start..y * fixed.width + xs.end];
            let from = (y as i64 - dy) as usize * moving.width + (xs.start as i64 - dx) as usize;
            let other = &moving.data[from..from + row.len()];
            sum += abs_difference_sum(row, other, self.gain) as f64;
            rows += 1;
        }
        Some(sum / (rows * xs.len()) as f64)
    }

    /// The shift within `±radius` of `around` that fits best (ties: the smallest shift),
    /// each shift's misfit raised by `bias` per block it moves: on coarse blocks a
    /// texture's period can fit about as well as the true small drift, and a hover
    /// drifts little.
    fn best_shift(&self, around: (i64, i64), radius: i64, bias: f64, row_step: usize) -> (i64, i64) {
        let mut best = (f64::INFINITY, around);
        for dy in around.1 - radius..=around.1 + radius {
            for dx in around.0 - radius..=around.0 + radius {
                if let Some(cost) = self.misfit((dx, dy), row_step) {
                    let cost = cost * (1.0 + bias * (dx.abs() + dy.abs()) as f64);
                    let closer = dx.abs() + dy.abs() < best.1 .0.abs() + best.1 .1.abs();
                    if cost < best.0 - 1e-9 || ((cost - best.0).abs() <= 1e-9 && closer) {
                        best = (cost, (dx, dy));
                    }
                }
            }
        }
        best.1
    }
}

/// The sum of `|a − gain · b|` in eight lanes: a single running sum is one long chain of
/// additions the compiler may not reorder, eight are vector operations.
fn abs_difference_sum(a: &[f32], b: &[f32], gain: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { abs_difference_sum_avx2(a, b, gain) };
    }
    abs_difference_sum_portable(a, b, gain)
}

/// The same loop compiled for AVX2: its eight lanes are one register, same rounding.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn abs_difference_sum_avx2(a: &[f32], b: &[f32], gain: f32) -> f32 {
    abs_difference_sum_portable(a, b, gain)
}

#[inline(always)]
fn abs_difference_sum_portable(a: &[f32], b: &[f32], gain: f32) -> f32 {
    let (a_lanes, a_tail) = a.as_chunks::<8>();
    let (b_lanes, b_tail) = b.as_chunks::<8>();
    let tail: f32 = a_tail.iter().zip(b_tail).map(|(x, y)| (x - gain * y).abs()).sum();
    let mut lanes = [0f32; 8];
    for (x, y) in a_lanes.iter().zip(b_lanes) {
        for i in 0..8 {
            lanes[i] += (x[i] - gain * y[i]).abs();
        }
    }
    lanes.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::super::tests::texture;
    use super::*;

    #[test]
    fn the_pyramid_halves_the_blocks_level_by_level() {
        let frame = texture(642, 363, (0.0, 0.0));
        let (channels, luma) = Channels::of_frame(&frame);
        assert_eq!((channels.width, channels.height), (321, 181));
        // A block's sums are its four pixels'.
        let sum = |c: usize| {
            (0..2)
                .flat_map(|y| (0..2).map(move |x| (x, y)))
                .map(|(x, y)| frame.get_pixel(2 + x, 4 + y)[c] as u16)
                .sum::<u16>()
        };
        let at = 2 * channels.width + 1;
        assert_eq!([0, 1, 2].map(|c| channels.sums[c][at]), [0, 1, 2].map(sum));
        let pyramid = Pyramid::of(luma);
        let sizes: Vec<(usize, usize)> = pyramid.levels.iter().map(|g| (g.width, g.height)).collect();
        assert_eq!(sizes, vec![(321, 181), (160, 90), (80, 45)]);
        let finest = &pyramid.levels[0];
        let mean4 = (0..2)
            .flat_map(|y| (0..2).map(move |x| (x, y)))
            .map(|(x, y)| finest.data[y * finest.width + x])
            .sum::<f32>()
            / 4.0;
        assert!((pyramid.levels[1].data[0] - mean4).abs() < 1e-3);
    }

    #[test]
    fn a_drift_of_whole_pixels_is_found_to_the_block_through_the_steps() {
        // 13 px right and 7 px down a frame: between blocks at every level, and 52 px over
        // the batch, more than one step may go but within the summed steps.
        let drift: Vec<(f64, f64)> = (0..5).map(|f| (13.0 * f as f64, 7.0 * f as f64)).collect();
        let frames: Vec<RgbImage> = drift.iter().map(|&d| texture(640, 360, d)).collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let registered = register(&refs);
        let last = drift[4];
        for (found, &(dx, dy)) in registered.shifts.iter().zip(&drift) {
            // Frame `f` reads onto the decision frame through the drift between them.
            let (ex, ey) = (last.0 - dx, last.1 - dy);
            assert!(
                (found.0 as f64 - ex).abs() <= 2.0 && (found.1 as f64 - ey).abs() <= 2.0,
                "{:?}",
                registered.shifts
            );
        }
        assert_eq!((registered.width, registered.height), (160, 90));
        assert_eq!(registered.colours.len(), 5);
    }

    #[test]
    fn brightness_is_matched_before_frames_are_compared() {
        let frames: Vec<RgbImage> = [1.0, 0.8]
            .iter()
            .map(|g| {
                let mut f = texture(320, 240, (6.0, 0.0));
                f.iter_mut().for_each(|v| *v = (*v as f64 * g) as u8);
                f
            })
            .collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let registered = register(&refs);
        assert_eq!(registered.shifts, vec![(0, 0), (0, 0)]);
        // The darker decision frame's colours are what the brighter frame reads as.
        let (bright, dark) = (&registered.colours[0][1], &registered.colours[1][1]);
        let i = 40 * registered.width + 40;
        assert!((bright[i] - dark[i]).abs() <= 2.0, "{} against {}", bright[i], dark[i]);
    }
}
