//! Registration: where each frame of a batch sits on the decision frame (a hover's
//! drift), and its colours read through that shift.
//!
//! Each frame is summed once over 2×2-pixel blocks per channel; it is registered on
//! their luma, brightness matched first (a cloud or an exposure step changes every
//! cell alike and is not motion): onto the next frame, the translation within ±64 px
//! that minimises the mean absolute difference of the overlap, searched on 8-pixel
//! blocks (with a small bias to small shifts: a texture's period can fit about as well)
//! and refined on 4- and 2-pixel cells; the steps are added up to the decision frame and
//! refined once more against it. Its red, green and blue are then read over
//! [`CELL`]-pixel cells through that shift.

use image::RgbImage;

use super::CELL;
use crate::pipeline::parallel::parallel_map;

/// How much a coarse shift's misfit grows per block it moves (see [`best_shift`]).
const COARSE_BIAS: f64 = 0.05;
/// Pixels on a side of the cells of the registration's last step.
const FINE: usize = 2;
/// How many cells a block of the coarse level of the registration has on a side.
const COARSE: usize = 2;
/// The largest drift between two frames found, in blocks of the coarse level:
/// ±(8 × 2 × 4) = ±64 pixels.
pub const MAX_SHIFT_CELLS: i64 = 8;

/// The frames of a batch registered onto the last one.
pub(super) struct Registered {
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
pub(super) fn register(frames: &[&RgbImage]) -> Registered {
    // Every step is per frame, pair of frames or channel: spread over the cores.
    let per_frame: Vec<(Channels, Grid, Grid)> = parallel_map(frames, |frame| {
        let channels = Channels::of_frame(frame);
        let fine = channels.luma();
        let grid = fine.coarser(CELL / FINE);
        (channels, fine, grid)
    });
    let channels: Vec<&Channels> = per_frame.iter().map(|(c, _, _)| c).collect();
    let fine: Vec<&Grid> = per_frame.iter().map(|(_, f, _)| f).collect();
    let grids: Vec<&Grid> = per_frame.iter().map(|(_, _, g)| g).collect();
    let target = grids.last().expect("two frames or more");
    let target_mean = target.mean();
    let gain_onto = |from: &Grid, onto_mean: f32| {
        if from.mean() > 1.0 {
            onto_mean / from.mean()
        } else {
            1.0
        }
    };
    let scaled = |g: &Grid, gain: f32| Grid {
        data: g.data.iter().map(|v| v * gain).collect(),
        ..g.clone()
    };
    let earlier: Vec<usize> = (0..frames.len() - 1).collect();
    // Each frame registered onto the next one (a second's drift is small, where a
    // batch's may pass a texture's period), the shifts added up to the decision frame.
    let steps = parallel_map(&earlier, |&i| {
        let gain = gain_onto(grids[i], grids[i + 1].mean());
        register_px(
            grids[i + 1],
            &scaled(grids[i], gain),
            fine[i + 1],
            &scaled(fine[i], gain),
        )
    });
    let mut summed = vec![(0i64, 0i64); frames.len()];
    for i in (0..frames.len() - 1).rev() {
        summed[i] = (summed[i + 1].0 + steps[i].0, summed[i + 1].1 + steps[i].1);
    }
    // The sum of the steps carries their roundings: each is refined against the decision
    // frame itself.
    let per_px = FINE as i64;
    let mut shifts = parallel_map(&earlier, |&i| {
        let around = (summed[i].0 / per_px, summed[i].1 / per_px);
        let gain = gain_onto(grids[i], target_mean);
        let (fx, fy) = best_shift(fine[frames.len() - 1], &scaled(fine[i], gain), around, 1, 0.0);
        (fx * per_px, fy * per_px)
    });
    shifts.push((0, 0));
    // Its colour channels read through that shift, brightness matched to the decision frame.
    let every: Vec<usize> = (0..frames.len()).collect();
    let colours: Vec<[Vec<f32>; 3]> = parallel_map(&every, |&i| {
        let (dx, dy) = shifts[i];
        channels[i].moved(
            CELL / FINE,
            (dx / per_px, dy / per_px),
            gain_onto(grids[i], target_mean),
        )
    });
    Registered {
        shifts,
        colours,
        width: target.width,
        height: target.height,
    }
}

/// Rec. 601 luma, as the grey of the gradient stage: what frames are registered on.
/// (Moving is measured on the colour channels: a red shirt on a lawn differs in colour
/// far more than in grey.)
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

/// A grid of cell means of one weighting of the channels.
#[derive(Debug, Clone)]
struct Grid {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

/// The channel sums of `FINE × FINE` pixel blocks of a frame: the one pass over its
/// pixels, from which the luma it is registered on and the colours it is compared on
/// are both read.
#[derive(Debug, Clone)]
struct Channels {
    width: usize,
    height: usize,
    sums: [Vec<f32>; 3],
}

impl Channels {
    fn of_frame(frame: &RgbImage) -> Channels {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let (gw, gh) = (w / FINE, h / FINE);
        let mut sums = [vec![0f32; gw * gh], vec![0f32; gw * gh], vec![0f32; gw * gh]];
        let raw = frame.as_raw();
        // A block's rows side by side, so each of its sums is written once.
        let mut block_rows = vec![0u32; gw * 3];
        for by in 0..gh {
            block_rows.fill(0);
            for y in by * FINE..(by + 1) * FINE {
                let row = &raw[y * w * 3..y * w * 3 + gw * FINE * 3];
                for (totals, block) in block_rows.chunks_exact_mut(3).zip(row.chunks_exact(3 * FINE)) {
                    let [r, g, b] = channel_sums(block);
                    totals[0] += r;
                    totals[1] += g;
                    totals[2] += b;
                }
            }
            for (x, totals) in block_rows.chunks_exact(3).enumerate() {
                for (sum, total) in sums.iter_mut().zip(totals) {
                    sum[by * gw + x] = *total as f32;
                }
            }
        }
        Channels {
            width: gw,
            height: gh,
            sums,
        }
    }

    /// The mean luma of each block.
    fn luma(&self) -> Grid {
        let area = (FINE * FINE) as f32;
        let [r, g, b] = &self.sums;
        let data = r
            .iter()
            .zip(g)
            .zip(b)
            .map(|((r, g), b)| (LUMA[0] * r + LUMA[1] * g + LUMA[2] * b) / area)
            .collect();
        Grid {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// The mean of each channel over blocks of `factor × factor` of these blocks, moved
    /// by `(dx, dy)` blocks (the cell at `x` reads the blocks at `x − dx`), times `gain`;
    /// NaN where the moved blocks do not cover a whole cell.
    fn moved(&self, factor: usize, (dx, dy): (i64, i64), gain: f32) -> [Vec<f32>; 3] {
        let (gw, gh) = (self.width / factor, self.height / factor);
        let scale = gain / (factor * factor * FINE * FINE) as f32;
        // The cells whose moved blocks lie inside, along one axis.
        let inside = |cells: usize, blocks: usize, d: i64| {
            let first = (d.max(0) as usize).div_ceil(factor);
            let end = ((blocks as i64 + d) / factor as i64).clamp(0, cells as i64) as usize;
            first..end.max(first)
        };
        let (xs, ys) = (inside(gw, self.width, dx), inside(gh, self.height, dy));
        self.sums.each_ref().map(|sums| {
            let mut out = vec![f32::NAN; gw * gh];
            let mut row_sums = vec![0f32; self.width];
            for cy in ys.clone() {
                let y0 = (cy * factor) as i64 - dy;
                row_sums.fill(0.0);
                for y in y0 as usize..y0 as usize + factor {
                    let row = &sums[y * self.width..(y + 1) * self.width];
                    row_sums.iter_mut().zip(row).for_each(|(total, v)| *total += v);
                }
                for cx in xs.clone() {
                    let x0 = ((cx * factor) as i64 - dx) as usize;
                    out[cy * gw + cx] = row_sums[x0..x0 + factor].iter().sum::<f32>() * scale;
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

/// The mean absolute difference of `moving` shifted by `shift` against `fixed` on their
/// overlap; None when the overlap is under half the grid.
fn misfit(fixed: &Grid, moving: &Grid, (dx, dy): (i64, i64)) -> Option<f64> {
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
    let n = xs.len() * ys.len();
    if 2 * n < fixed.data.len() {
        return None;
    }
    let mut sum = 0f64;
    for y in ys {
        let row = &fixed.data[y * fixed.width + xs.start..y * fixed.width + xs.end];
        let from = (y as i64 - dy) as usize * moving.width + (xs.start as i64 - dx) as usize;
        let other = &moving.data[from..from + row.len()];
        sum += abs_difference_sum(row, other) as f64;
    }
    Some(sum / n as f64)
}

/// The sum of `|a − b|` in eight lanes: a single running sum is one long chain of
/// additions the compiler may not reorder, eight are vector operations.
fn abs_difference_sum(a: &[f32], b: &[f32]) -> f32 {
    let (a_lanes, b_lanes) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_lanes
        .remainder()
        .iter()
        .zip(b_lanes.remainder())
        .map(|(x, y)| (x - y).abs())
        .sum();
    let mut lanes = [0f32; 8];
    for (x, y) in a_lanes.zip(b_lanes) {
        for i in 0..8 {
            lanes[i] += (x[i] - y[i]).abs();
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// The sums of the red, green and blue bytes of interleaved RGB pixels.
fn channel_sums(pixels: &[u8]) -> [u32; 3] {
    pixels.chunks_exact(3).fold([0u32; 3], |s, px| {
        [s[0] + px[0] as u32, s[1] + px[1] as u32, s[2] + px[2] as u32]
    })
}

/// The shift within `±radius` of `around` that fits best (ties: the smallest shift),
/// each shift's misfit raised by `bias` per cell it moves: on coarse blocks a texture's
/// period can fit about as well as the true small drift, and a hover drifts little.
fn best_shift(fixed: &Grid, moving: &Grid, around: (i64, i64), radius: i64, bias: f64) -> (i64, i64) {
    let mut best = (f64::INFINITY, around);
    for dy in around.1 - radius..=around.1 + radius {
        for dx in around.0 - radius..=around.0 + radius {
            if let Some(cost) = misfit(fixed, moving, (dx, dy)) {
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

/// Where `frame` sits on `decision`, in pixels: coarse to fine, the last step on 2 px
/// cells (`decision_fine`, `frame_fine`), so what is left is a pixel at most.
fn register_px(decision: &Grid, frame: &Grid, decision_fine: &Grid, frame_fine: &Grid) -> (i64, i64) {
    let (cx, cy) = register_cells(decision, frame);
    let per_cell = (CELL / FINE) as i64;
    let (fx, fy) = best_shift(decision_fine, frame_fine, (cx * per_cell, cy * per_cell), 1, 0.0);
    (fx * FINE as i64, fy * FINE as i64)
}

/// Where `frame` sits on `decision`, in cells: coarse to fine.
fn register_cells(decision: &Grid, frame: &Grid) -> (i64, i64) {
    let coarse = best_shift(
        &decision.coarser(COARSE),
        &frame.coarser(COARSE),
        (0, 0),
        MAX_SHIFT_CELLS,
        COARSE_BIAS,
    );
    best_shift(
        decision,
        frame,
        (coarse.0 * COARSE as i64, coarse.1 * COARSE as i64),
        2,
        0.0,
    )
}
