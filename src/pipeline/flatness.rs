//! Geometric hazards by gradient flatness (docs/method.md, step 2).
//!
//! The steps, each public so tests can pin them down: [`gaussian_smooth`],
//! [`gradient_magnitude`] (or the fused [`sub_threshold_mask`]),
//! [`flat_by_window`], [`open`] then [`close`], and
//! [`remove_small_flat_components`]. [`geometric_hazards`] chains them on
//! bit-packed masks without converting in between.

use super::bits::{self, BitMask};
use super::options::GradientParams;
use super::{Mask, Plane};

/// The sampled Gaussian of standard deviation `sigma`, radius `round(4σ)`
/// (9 taps at σ = 1), normalised to sum 1.
pub fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let radius = if sigma.is_finite() && sigma > 0.0 {
        (4.0 * sigma as f64 + 0.5).floor() as usize
    } else {
        0
    };
    if radius == 0 {
        return vec![1.0];
    }
    let s = sigma as f64;
    let raw: Vec<f64> = (0..=2 * radius)
        .map(|i| {
            let x = i as f64 - radius as f64;
            (-x * x / (2.0 * s * s)).exp()
        })
        .collect();
    let sum: f64 = raw.iter().sum();
    raw.iter().map(|w| (w / sum) as f32).collect()
}

/// The index that `i` reads under the reflect-101 border (`dcb|abcd|cba`) of a
/// line of `n` pixels.
pub fn reflect101(i: isize, n: usize) -> usize {
    if n <= 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let m = i.rem_euclid(period);
    if m >= n as isize {
        (period - m) as usize
    } else {
        m as usize
    }
}

/// Gaussian smoothing with the reflect-101 border (docs/method.md, exact conventions),
/// separable: rows, then columns, each tap sum in kernel order.
pub fn gaussian_smooth(plane: &Plane, sigma: f32) -> Plane {
    let (w, h) = (plane.width, plane.height);
    let kernel = gaussian_kernel(sigma);
    let radius = kernel.len() / 2;
    let mut horizontal = Plane::filled(w, h, 0.0);
    if w == 0 || h == 0 {
        return horizontal;
    }
    // Each row is copied once into a padded line, so the inner loop runs over
    // plain slices with no border test; sums run over the taps in order.
    let mut padded = vec![0.0f32; w + 2 * radius];
    let tap_offsets: Vec<usize> = (0..kernel.len()).collect();
    for (src, dst) in plane.data.chunks_exact(w).zip(horizontal.data.chunks_exact_mut(w)) {
        // Only the 2·radius border entries need the reflect index.
        padded[radius..radius + w].copy_from_slice(src);
        for j in (0..radius).chain(radius + w..w + 2 * radius) {
            padded[j] = src[reflect101(j as isize - radius as isize, w)];
        }
        weighted_sum(&kernel, &tap_offsets, &padded, dst, None);
    }
    let mut out = Plane::filled(w, h, 0.0);
    let mut row_offsets = vec![0usize; kernel.len()];
    for (y, dst) in out.data.chunks_exact_mut(w).enumerate() {
        for (k, off) in row_offsets.iter_mut().enumerate() {
            *off = reflect101(y as isize + k as isize - radius as isize, h) * w;
        }
        weighted_sum(&kernel, &row_offsets, &horizontal.data, dst, None);
    }
    out
}

/// `dst[x] = scale · Σ_k kernel[k] · buf[offsets[k] + x]`, the taps summed in
/// order from 0. Sixteen outputs are accumulated in registers at a time, so
/// each tap costs one load per pixel and the result is stored once.
#[inline(always)]
fn weighted_sum(kernel: &[f32], offsets: &[usize], buf: &[f32], dst: &mut [f32], scale: Option<f32>) {
    const LANES: usize = 16;
    let len = dst.len();
    let mut x = 0;
    while x + LANES <= len {
        let mut acc = [0.0f32; LANES];
        for (&wk, &off) in kernel.iter().zip(offsets) {
            let src: &[f32; LANES] = buf[off + x..off + x + LANES].try_into().expect("a full chunk");
            for i in 0..LANES {
                acc[i] += wk * src[i];
            }
        }
        if let Some(scale) = scale {
            for a in acc.iter_mut() {
                *a *= scale;
            }
        }
        dst[x..x + LANES].copy_from_slice(&acc);
        x += LANES;
    }
    for (i, o) in dst.iter_mut().enumerate().skip(x) {
        let mut acc = 0.0f32;
        for (&wk, &off) in kernel.iter().zip(offsets) {
            acc += wk * buf[off + i];
        }
        *o = match scale {
            Some(scale) => acc * scale,
            None => acc,
        };
    }
}

/// The gradient magnitudes of one row of `g` (already scaled to depth
/// levels), given the rows above and below it.
///
/// `gy` is `(down - up) / 2` inside and `down - up` when `one_sided` (the
/// first or last row, where `up` or `down` is the row itself); `gx` likewise
/// along the row. The inner loop runs over zipped slices so it vectorises.
#[inline(always)]
fn gradient_row(up: &[f32], row: &[f32], down: &[f32], one_sided: bool, out: &mut [f32]) {
    let w = row.len();
    let gy_at = |x: usize| {
        if one_sided {
            down[x] - up[x]
        } else {
            (down[x] - up[x]) * 0.5
        }
    };
    if w == 1 {
        let gy = gy_at(0);
        out[0] = (0.0 * 0.0 + gy * gy).sqrt();
        return;
    }
    let gx = row[1] - row[0];
    let gy = gy_at(0);
    out[0] = (gx * gx + gy * gy).sqrt();
    let gx = row[w - 1] - row[w - 2];
    let gy = gy_at(w - 1);
    out[w - 1] = (gx * gx + gy * gy).sqrt();
    let vertical_scale = if one_sided { 1.0 } else { 0.5 };
    let inner = out[1..w - 1]
        .iter_mut()
        .zip(row[2..].iter().zip(&row[..w - 2]))
        .zip(down[1..w - 1].iter().zip(&up[1..w - 1]));
    for ((o, (&right, &left)), (&below, &above)) in inner {
        // Multiplying by 1.0 is exact, so one loop serves both cases.
        let gx = (right - left) * 0.5;
        let gy = (below - above) * vertical_scale;
        *o = (gx * gx + gy * gy).sqrt();
    }
}

/// Rows `(up, down, one_sided)` around row `y` of a plane of `h` rows, each
/// found through `row(i)`.
#[inline(always)]
fn neighbours<'a>(y: usize, h: usize, row: impl Fn(usize) -> &'a [f32]) -> (&'a [f32], &'a [f32], bool) {
    if h == 1 {
        (row(0), row(0), true)
    } else if y == 0 {
        (row(0), row(1), true)
    } else if y == h - 1 {
        (row(h - 2), row(h - 1), true)
    } else {
        (row(y - 1), row(y + 1), false)
    }
}

fn gradient_magnitude_of_scaled(g: &Plane) -> Plane {
    let (w, h) = (g.width, g.height);
    let mut out = Plane::filled(w, h, 0.0);
    if w == 0 {
        return out;
    }
    for (y, dst) in out.data.chunks_exact_mut(w).enumerate() {
        let (up, down, one_sided) = neighbours(y, h, |i| &g.data[i * w..(i + 1) * w]);
        gradient_row(up, &g.data[y * w..(y + 1) * w], down, one_sided, dst);
    }
    out
}

/// `sqrt(gx² + gy²)` of `depth_levels × plane`: central differences inside,
/// one-sided `f[1] - f[0]`, `f[n-1] - f[n-2]` at the border (0 along an axis
/// of a single pixel).
pub fn gradient_magnitude(plane: &Plane, depth_levels: f32) -> Plane {
    let scaled = Plane {
        width: plane.width,
        height: plane.height,
        data: plane.data.iter().map(|&v| depth_levels * v).collect(),
    };
    gradient_magnitude_of_scaled(&scaled)
}

/// 0/1 bytes: magnitude strictly below `tau_g`.
#[inline(always)]
fn threshold_row(magnitudes: &[f32], tau_g: f32, out: &mut [u8]) {
    for (o, &m) in out.iter_mut().zip(magnitudes) {
        *o = (m < tau_g) as u8;
    }
}

/// 1 where the gradient magnitude of `depth_levels × smoothed` is strictly
/// below `tau_g`.
pub fn sub_threshold_mask(smoothed: &Plane, depth_levels: f32, tau_g: f32) -> Mask {
    let magnitudes = gradient_magnitude(smoothed, depth_levels);
    let mut out = Mask::empty(smoothed.width, smoothed.height);
    threshold_row(&magnitudes.data, tau_g, out.data_mut());
    out
}

/// For each count of in-image window pixels `n` (index), the fewest
/// sub-threshold pixels that make the fraction `>= gamma`.
fn min_counts(window: usize, gamma: f32) -> Vec<u32> {
    (0..=window * window)
        .map(|n| {
            (0..=n as u32)
                .find(|&c| n > 0 && c as f32 / n as f32 >= gamma)
                .unwrap_or(n as u32 + 1)
        })
        .collect()
}

/// The window rule, fed one sub-threshold row at a time and giving flat rows
/// (0/1 bytes) as soon as every row of their window has arrived: flat where
/// the sub-threshold pixels of the `window × window` window, clipped at the
/// border, are at least `gamma` of the window's pixels inside the image.
struct WindowRule {
    width: usize,
    height: usize,
    half: usize,
    window: usize,
    thresholds: Vec<u32>,
    /// Column sums of the rows now in the window.
    columns: Vec<u16>,
    counts: Vec<u16>,
    flat: Vec<u8>,
    /// The last `2·half + 2` rows pushed, by row index modulo that.
    ring: Vec<u8>,
    pushed: usize,
    removed: usize,
    emitted: usize,
}

impl WindowRule {
    fn new(width: usize, height: usize, window: usize, gamma: f32) -> Self {
        let half = window / 2;
        Self {
            width,
            height,
            half,
            window,
            thresholds: min_counts(window, gamma),
            columns: vec![0; width],
            counts: vec![0; width],
            flat: vec![0; width],
            ring: vec![0; (2 * half + 2) * width],
            pushed: 0,
            removed: 0,
            emitted: 0,
        }
    }

    fn slot(&self, row: usize) -> std::ops::Range<usize> {
        let s = row % (2 * self.half + 2);
        s * self.width..(s + 1) * self.width
    }

    /// Adds the next sub-threshold row and hands out every flat row now complete.
    #[inline(always)]
    fn push(&mut self, row: &[u8], mut emit: impl FnMut(usize, &[u8])) {
        let slot = self.slot(self.pushed);
        self.ring[slot].copy_from_slice(row);
        for (c, &v) in self.columns.iter_mut().zip(row) {
            *c += v as u16;
        }
        self.pushed += 1;
        while self.emitted < self.height && self.pushed > (self.emitted + self.half).min(self.height - 1) {
            let y = self.emitted;
            while self.removed + self.half < y {
                let slot = self.slot(self.removed);
                for (c, &v) in self.columns.iter_mut().zip(&self.ring[slot]) {
                    *c -= v as u16;
                }
                self.removed += 1;
            }
            self.flat_row(y);
            emit(y, &self.flat);
            self.emitted += 1;
        }
    }

    #[inline(always)]
    fn flat_row(&mut self, y: usize) {
        let (w, h, half) = (self.width, self.height, self.half);
        let rows_in = (y + half).min(h - 1) - y.saturating_sub(half) + 1;
        // Window sums over the columns, summed shift by shift (clipped).
        let (columns, counts) = (&self.columns, &mut self.counts);
        counts.copy_from_slice(columns);
        for d in 1..=half.min(w - 1) {
            for (c, &v) in counts[..w - d].iter_mut().zip(&columns[d..]) {
                *c += v;
            }
            for (c, &v) in counts[d..].iter_mut().zip(&columns[..w - d]) {
                *c += v;
            }
        }
        let inner_threshold = self.thresholds[rows_in * self.window.min(w)] as u16;
        for (o, &c) in self.flat.iter_mut().zip(counts.iter()) {
            *o = (c >= inner_threshold) as u8;
        }
        // Near the left and right borders fewer columns lie inside.
        for x in (0..half.min(w)).chain(w.saturating_sub(half).max(half.min(w))..w) {
            let cols_in = (x + half).min(w - 1) - x.saturating_sub(half) + 1;
            self.flat[x] = (counts[x] as u32 >= self.thresholds[rows_in * cols_in]) as u8;
        }
    }
}

/// Gaussian smoothing, gradient, threshold and window rule in one streaming
/// sweep down the image: only a few rows are alive at once, so nothing but
/// the input and the flat rows handed to `emit` touches main memory.
fn stream_flat_rows(depth: &Plane, params: &GradientParams, emit: &mut dyn FnMut(usize, &[u8])) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { stream_flat_rows_avx2(depth, params, emit) };
    }
    stream_flat_rows_portable(depth, params, emit)
}

/// The same code compiled for AVX2: twice the lanes. No FMA is enabled, so
/// every sum rounds exactly as in the portable build.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn stream_flat_rows_avx2(depth: &Plane, params: &GradientParams, emit: &mut dyn FnMut(usize, &[u8])) {
    stream_flat_rows_portable(depth, params, emit)
}

#[inline(always)]
fn stream_flat_rows_portable(depth: &Plane, params: &GradientParams, mut emit: &mut dyn FnMut(usize, &[u8])) {
    let (w, h) = (depth.width, depth.height);
    if w == 0 || h == 0 {
        return;
    }
    let kernel = gaussian_kernel(params.sigma);
    let radius = kernel.len() / 2;
    let ring_rows = 2 * radius + 1;
    // Horizontally smoothed rows, by row index modulo `ring_rows`: the rows a
    // vertical window needs, reflected ones included, lie within
    // [y - radius, y + radius], so they never share a slot.
    let mut horizontal = vec![0.0f32; ring_rows * w];
    let mut padded = vec![0.0f32; w + 2 * radius];
    let tap_offsets: Vec<usize> = (0..kernel.len()).collect();
    let mut row_offsets = vec![0usize; kernel.len()];
    // Scaled smoothed rows y-1, y, y+1 by index modulo 3.
    let mut scaled = vec![0.0f32; 3 * w];
    let mut magnitudes = vec![0.0f32; w];
    let mut sub = vec![0u8; w];
    let mut rule = WindowRule::new(w, h, params.window, params.gamma);
    let mut horizontal_done = 0;
    let (levels, tau) = (params.depth_levels, params.tau_g);
    // Plain loops, no closures: a closure would be compiled apart from this
    // function and miss its target features.
    for y in 0..=h {
        if y < h {
            while horizontal_done <= (y + radius).min(h - 1) {
                let src = &depth.data[horizontal_done * w..(horizontal_done + 1) * w];
                padded[radius..radius + w].copy_from_slice(src);
                for j in (0..radius).chain(radius + w..w + 2 * radius) {
                    padded[j] = src[reflect101(j as isize - radius as isize, w)];
                }
                let s = horizontal_done % ring_rows;
                weighted_sum(
                    &kernel,
                    &tap_offsets,
                    &padded,
                    &mut horizontal[s * w..(s + 1) * w],
                    None,
                );
                horizontal_done += 1;
            }
            for (k, off) in row_offsets.iter_mut().enumerate() {
                *off = (reflect101(y as isize + k as isize - radius as isize, h) % ring_rows) * w;
            }
            let dst = &mut scaled[(y % 3) * w..(y % 3 + 1) * w];
            weighted_sum(&kernel, &row_offsets, &horizontal, dst, Some(levels));
        }
        // Row y - 1 has both its neighbours now (the last row has no row below).
        if y >= 1 {
            let g = y - 1;
            let (up, down, one_sided) = neighbours(g, h, |i| &scaled[(i % 3) * w..(i % 3 + 1) * w]);
            let row = &scaled[(g % 3) * w..(g % 3 + 1) * w];
            gradient_row(up, row, down, one_sided, &mut magnitudes);
            threshold_row(&magnitudes, tau, &mut sub);
            rule.push(&sub, &mut emit);
        }
    }
}

/// The flat mask of a sub-threshold mask by the clipped window rule.
pub fn flat_by_window(sub_threshold: &Mask, window: usize, gamma: f32) -> Mask {
    let (w, h) = (sub_threshold.width(), sub_threshold.height());
    let mut out = Mask::empty(w, h);
    if w == 0 || h == 0 {
        return out;
    }
    let mut rule = WindowRule::new(w, h, window, gamma);
    for row in sub_threshold.data().chunks_exact(w) {
        rule.push(row, |y, flat| out.data_mut()[y * w..(y + 1) * w].copy_from_slice(flat));
    }
    out
}

/// Erosion by a `k × k` square; pixels outside the image count as flat.
pub fn erode(mask: &Mask, k: usize) -> Mask {
    bits::erode(&BitMask::from_mask(mask), k).to_mask(false)
}

/// Dilation by a `k × k` square; pixels outside the image count as not flat.
pub fn dilate(mask: &Mask, k: usize) -> Mask {
    bits::dilate(&BitMask::from_mask(mask), k).to_mask(false)
}

/// Opening (erosion, then dilation) by a `k × k` square.
pub fn open(mask: &Mask, k: usize) -> Mask {
    let bits = BitMask::from_mask(mask);
    bits::dilate(&bits::erode(&bits, k), k).to_mask(false)
}

/// Closing (dilation, then erosion) by a `k × k` square.
pub fn close(mask: &Mask, k: usize) -> Mask {
    let bits = BitMask::from_mask(mask);
    bits::erode(&bits::dilate(&bits, k), k).to_mask(false)
}

/// Clears the 8-connected flat components with fewer than `min_area`
/// pixels; a component of exactly `min_area` is kept. Unsafe (clear) pixels
/// are never changed to flat.
pub fn remove_small_flat_components(flat: &Mask, min_area: usize) -> Mask {
    bits::remove_small_components(&BitMask::from_mask(flat), min_area).to_mask(false)
}

/// `M_flat` (1 = flat) of a normalised depth map.
pub fn flat_mask(normalized_depth: &Plane, params: &GradientParams) -> Mask {
    flat_bits(normalized_depth, params).to_mask(false)
}

fn flat_bits(normalized_depth: &Plane, params: &GradientParams) -> BitMask {
    let (w, h) = (normalized_depth.width, normalized_depth.height);
    let mut flat = BitMask::empty(w, h);
    let stride = flat.stride;
    stream_flat_rows(normalized_depth, params, &mut |y, row| {
        BitMask::pack_row(row, &mut flat.words[y * stride..(y + 1) * stride])
    });
    let k = params.morph_kernel;
    let opened = bits::dilate(&bits::erode(&flat, k), k);
    let closed = bits::erode(&bits::dilate(&opened, k), k);
    bits::remove_small_components(&closed, params.min_flat_area(w, h))
}

/// The geometric unsafe mask `U_grad = 1 - M_flat` of a normalised depth map.
pub fn geometric_hazards(normalized_depth: &Plane, params: &GradientParams) -> Mask {
    flat_bits(normalized_depth, params).to_mask(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    // ---- Straightforward reference implementations, pixel by pixel ----

    fn reference_smooth(plane: &Plane, sigma: f32) -> Plane {
        let k = gaussian_kernel(sigma);
        let r = (k.len() / 2) as isize;
        let (w, h) = (plane.width, plane.height);
        let mut tmp = Plane::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0f32;
                for (i, &wk) in k.iter().enumerate() {
                    acc += wk * plane.get(reflect101(x as isize + i as isize - r, w), y);
                }
                tmp.data[y * w + x] = acc;
            }
        }
        let mut out = Plane::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0f32;
                for (i, &wk) in k.iter().enumerate() {
                    acc += wk * tmp.get(x, reflect101(y as isize + i as isize - r, h));
                }
                out.data[y * w + x] = acc;
            }
        }
        out
    }

    fn reference_derivative(f: impl Fn(usize) -> f32, i: usize, n: usize) -> f32 {
        if n == 1 {
            0.0
        } else if i == 0 {
            f(1) - f(0)
        } else if i == n - 1 {
            f(n - 1) - f(n - 2)
        } else {
            (f(i + 1) - f(i - 1)) / 2.0
        }
    }

    fn reference_gradient(plane: &Plane, levels: f32) -> Plane {
        let (w, h) = (plane.width, plane.height);
        let g = |x: usize, y: usize| levels * plane.get(x, y);
        let mut out = Plane::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let gx = reference_derivative(|i| g(i, y), x, w);
                let gy = reference_derivative(|j| g(x, j), y, h);
                out.data[y * w + x] = (gx * gx + gy * gy).sqrt();
            }
        }
        out
    }

    fn reference_window(sub: &Mask, window: usize, gamma: f32) -> Mask {
        let (w, h) = (sub.width(), sub.height());
        let half = (window / 2) as isize;
        let mut out = Mask::empty(w, h);
        for y in 0..h as isize {
            for x in 0..w as isize {
                let (mut count, mut n) = (0u32, 0u32);
                for yy in y - half..=y + half {
                    for xx in x - half..=x + half {
                        if (0..w as isize).contains(&xx) && (0..h as isize).contains(&yy) {
                            n += 1;
                            count += sub.get(xx as usize, yy as usize) as u32;
                        }
                    }
                }
                out.set(x as usize, y as usize, count as f32 / n as f32 >= gamma);
            }
        }
        out
    }

    /// Erosion (`all`) or dilation (`any`) over the in-image pixels of the window.
    fn reference_morph(mask: &Mask, k: usize, erosion: bool) -> Mask {
        let (w, h) = (mask.width(), mask.height());
        let half = (k / 2) as isize;
        let mut out = Mask::empty(w, h);
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut values = Vec::new();
                for yy in y - half..=y + half {
                    for xx in x - half..=x + half {
                        if (0..w as isize).contains(&xx) && (0..h as isize).contains(&yy) {
                            values.push(mask.get(xx as usize, yy as usize));
                        }
                    }
                }
                let v = if erosion {
                    values.iter().all(|&v| v)
                } else {
                    values.iter().any(|&v| v)
                };
                out.set(x as usize, y as usize, v);
            }
        }
        out
    }

    fn reference_components(mask: &Mask, min_area: usize) -> Mask {
        let (w, h) = (mask.width(), mask.height());
        let mut out = mask.clone();
        let mut seen = vec![false; w * h];
        for start in 0..w * h {
            if mask.data()[start] == 0 || seen[start] {
                continue;
            }
            let mut stack = vec![start];
            let mut members = Vec::new();
            seen[start] = true;
            while let Some(p) = stack.pop() {
                members.push(p);
                let (x, y) = ((p % w) as isize, (p / w) as isize);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (nx, ny) = (x + dx, y + dy);
                        if (0..w as isize).contains(&nx) && (0..h as isize).contains(&ny) {
                            let q = ny as usize * w + nx as usize;
                            if mask.data()[q] != 0 && !seen[q] {
                                seen[q] = true;
                                stack.push(q);
                            }
                        }
                    }
                }
            }
            if members.len() < min_area {
                for p in members {
                    out.data_mut()[p] = 0;
                }
            }
        }
        out
    }

    fn reference_hazards(depth: &Plane, p: &GradientParams) -> Mask {
        let smoothed = reference_smooth(depth, p.sigma);
        let grad = reference_gradient(&smoothed, p.depth_levels);
        let sub = Mask::from_vec(
            depth.width,
            depth.height,
            grad.data.iter().map(|&g| (g < p.tau_g) as u8).collect(),
        );
        let flat = reference_window(&sub, p.window, p.gamma);
        let k = p.morph_kernel;
        let opened = reference_morph(&reference_morph(&flat, k, true), k, false);
        let closed = reference_morph(&reference_morph(&opened, k, false), k, true);
        reference_components(&closed, p.min_flat_area(depth.width, depth.height)).inverted()
    }

    // ---- Seeded random inputs ----

    fn lcg(seed: &mut u64) -> u64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        *seed >> 33
    }

    fn random_mask(w: usize, h: usize, percent: u64, seed: &mut u64) -> Mask {
        Mask::from_vec(w, h, (0..w * h).map(|_| (lcg(seed) % 100 < percent) as u8).collect())
    }

    /// Blocky random depth: flat patches, steps and a little noise, so every
    /// stage sees both flat and unsafe regions.
    fn random_depth(w: usize, h: usize, seed: &mut u64) -> Plane {
        let block = 1 + (lcg(seed) % 6) as usize;
        let levels: Vec<f32> = (0..(w / block + 1) * (h / block + 1))
            .map(|_| (lcg(seed) % 4) as f32 * 0.02)
            .collect();
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let noise = (lcg(seed) % 100) as f32 * 1e-5;
                levels[(y / block) * (w / block + 1) + x / block] + noise
            })
            .collect();
        Plane::from_vec(w, h, data)
    }

    const SIZES: [(usize, usize); 10] = [
        (1, 1),
        (1, 7),
        (9, 1),
        (2, 3),
        (5, 5),
        (17, 11),
        (63, 9),
        (64, 12),
        (65, 13),
        (130, 21),
    ];

    // ---- Gaussian ----

    #[test]
    fn gaussian_kernel_at_sigma_one_has_nine_taps_summing_to_one() {
        let k = gaussian_kernel(1.0);
        assert_eq!(k.len(), 9);
        let sum: f32 = k.iter().sum();
        assert!((sum - 1.0).abs() < 1e-6, "{sum}");
        // exp(-x²/2) normalised: the centre is 1 / Σ exp(-x²/2) for x in -4..=4.
        let norm: f64 = (-4..=4).map(|x: i32| (-(x * x) as f64 / 2.0).exp()).sum();
        assert!((k[4] as f64 - 1.0 / norm).abs() < 1e-7);
        assert_eq!(k[0], k[8]);
        assert!(k[0] < k[1] && k[3] < k[4]);
    }

    #[test]
    fn gaussian_radius_is_four_sigma_rounded() {
        assert_eq!(gaussian_kernel(0.5).len(), 5);
        assert_eq!(gaussian_kernel(1.5).len(), 13);
        assert_eq!(gaussian_kernel(0.1).len(), 1);
    }

    #[test]
    fn reflect101_mirrors_without_repeating_the_edge() {
        // dcb|abcd|cba
        let got: Vec<usize> = (-3..7).map(|i| reflect101(i, 4)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 1, 2, 3, 2, 1, 0]);
        assert_eq!(reflect101(-5, 1), 0);
        // Kernels wider than the line bounce back and forth.
        assert_eq!(reflect101(-4, 3), 0);
        assert_eq!(reflect101(5, 3), 1);
    }

    #[test]
    fn gaussian_border_uses_reflect101() {
        // One row, so the vertical pass only multiplies by the kernel's sum.
        let k = gaussian_kernel(1.0);
        let column_sum: f32 = k.iter().sum();
        let smooth_impulse = |at: usize| {
            let mut row = vec![0.0f32; 12];
            row[at] = 1.0;
            gaussian_smooth(&Plane::from_vec(12, 1, row), 1.0).data
        };
        let close = |a: f32, b: f32| (a - b).abs() < 1e-7;
        // dcb|abcd: the edge pixel is not repeated, so an impulse at x = 0 reaches x = 0 once...
        assert!(close(smooth_impulse(0)[0], k[4] * column_sum));
        // ...and an impulse at x = 1 reaches x = 0 twice: from x = 1 and its mirror x = -1.
        assert!(close(smooth_impulse(1)[0], (k[3] + k[5]) * column_sum));
        assert!(close(smooth_impulse(2)[0], (k[2] + k[6]) * column_sum));
    }

    #[test]
    fn gaussian_keeps_a_constant_plane_constant() {
        let out = gaussian_smooth(&Plane::filled(7, 5, 0.25), 1.0);
        assert!(out.data.iter().all(|&v| (v - 0.25).abs() < 1e-6));
    }

    #[test]
    fn fast_gaussian_equals_the_reference_bit_for_bit() {
        let mut seed = 1;
        for &(w, h) in &SIZES {
            for sigma in [0.5f32, 1.0, 2.0] {
                let plane = random_depth(w, h, &mut seed);
                assert_eq!(
                    gaussian_smooth(&plane, sigma),
                    reference_smooth(&plane, sigma),
                    "{w}x{h} σ={sigma}"
                );
            }
        }
    }

    // ---- Gradient ----

    #[test]
    fn step_edge_gives_half_step_central_differences_and_full_step_at_the_border() {
        // Columns 0..2 at 0, columns 2..4 at 1: x = 1 and x = 2 straddle the step.
        let plane = Plane::from_vec(4, 1, vec![0.0, 0.0, 1.0, 1.0]);
        let g = gradient_magnitude(&plane, 255.0);
        assert_eq!(g.data, vec![0.0, 127.5, 127.5, 0.0]);
        let plane = Plane::from_vec(2, 1, vec![0.0, 1.0]);
        assert_eq!(gradient_magnitude(&plane, 255.0).data, vec![255.0, 255.0]);
    }

    #[test]
    fn gradient_combines_both_axes() {
        // f = 3x + 4y (before scaling by 1): magnitude 5 everywhere.
        let data = (0..9).map(|i| (3 * (i % 3) + 4 * (i / 3)) as f32).collect();
        let g = gradient_magnitude(&Plane::from_vec(3, 3, data), 1.0);
        assert!(g.data.iter().all(|&v| v == 5.0), "{:?}", g.data);
    }

    #[test]
    fn ramp_just_below_tau_is_flat_and_just_above_is_not() {
        // A ramp of slope s levels a pixel has gradient s everywhere.
        let ramp = |slope: f32| Plane::from_vec(6, 3, (0..18).map(|i| (i % 6) as f32 * slope / 255.0).collect());
        let below = sub_threshold_mask(&ramp(0.99), 255.0, 1.0);
        assert!(below.data().iter().all(|&v| v == 1));
        let above = sub_threshold_mask(&ramp(1.01), 255.0, 1.0);
        assert!(above.data().iter().all(|&v| v == 0));
        // Exactly τ_g is not below it.
        let exact = Plane::from_vec(3, 1, vec![0.0, 1.0, 2.0]);
        assert_eq!(sub_threshold_mask(&exact, 1.0, 1.0).data(), vec![0, 0, 0]);
    }

    #[test]
    fn fused_threshold_equals_the_reference_gradient() {
        let mut seed = 2;
        for &(w, h) in &SIZES {
            let plane = gaussian_smooth(&random_depth(w, h, &mut seed), 1.0);
            let reference = reference_gradient(&plane, 255.0);
            assert_eq!(gradient_magnitude(&plane, 255.0), reference, "{w}x{h}");
            for tau in [0.5f32, 1.0, 3.0] {
                let expected: Vec<u8> = reference.data.iter().map(|&g| (g < tau) as u8).collect();
                assert_eq!(
                    sub_threshold_mask(&plane, 255.0, tau).data(),
                    expected,
                    "{w}x{h} τ={tau}"
                );
            }
        }
    }

    // ---- Window rule ----

    #[test]
    fn window_fraction_counts_only_pixels_inside_the_image() {
        // One sub-threshold pixel at the corner of a 4×4 image, γ = 0.25.
        let mut sub = Mask::empty(4, 4);
        sub.set(0, 0, true);
        let flat = flat_by_window(&sub, 3, 0.25);
        // Corner (0,0) and its neighbours: (0,0) window has 4 pixels -> 1/4 flat;
        // (1,0) has 6 pixels -> 1/6 not; (1,1) has 9 -> 1/9 not.
        assert!(flat.get(0, 0));
        assert!(!flat.get(1, 0) && !flat.get(0, 1) && !flat.get(1, 1));
        // γ = 1/6 makes the edge neighbours flat but not (1,1).
        let flat = flat_by_window(&sub, 3, 1.0 / 6.0);
        assert!(flat.get(1, 0) && flat.get(0, 1) && !flat.get(1, 1));
    }

    #[test]
    fn window_fraction_of_exactly_gamma_is_flat() {
        // 5×5 window inside, 10 of 25 sub-threshold: exactly 0.4.
        let mut sub = Mask::empty(5, 5);
        for i in 0..10 {
            sub.data_mut()[i] = 1;
        }
        let flat = flat_by_window(&sub, 5, 0.4);
        assert!(flat.get(2, 2));
        // An edge pixel (2, 0): window rows 0..=2, 15 pixels, 10 set: 2/3.
        assert!(flat.get(2, 0));
        // A bottom corner (4,4): 9 pixels, rows 2..=4: none set.
        assert!(!flat.get(4, 4));
    }

    #[test]
    fn fast_window_rule_equals_the_reference() {
        let mut seed = 3;
        for &(w, h) in &SIZES {
            for window in [1, 3, 5, 9] {
                for (percent, gamma) in [(30, 0.4f32), (50, 0.5), (70, 0.9), (10, 0.0), (90, 1.0)] {
                    let sub = random_mask(w, h, percent, &mut seed);
                    assert_eq!(
                        flat_by_window(&sub, window, gamma),
                        reference_window(&sub, window, gamma),
                        "{w}x{h} w={window} γ={gamma}"
                    );
                }
            }
        }
    }

    // ---- Morphology ----

    #[test]
    fn opening_with_5x5_removes_a_4_pixel_island() {
        let mut flat = Mask::empty(12, 12);
        for (x, y) in [(5, 5), (6, 5), (5, 6), (6, 6)] {
            flat.set(x, y, true);
        }
        assert_eq!(open(&flat, 5).count(), 0);
    }

    #[test]
    fn closing_with_5x5_fills_a_4_pixel_hole() {
        let mut flat = Mask::full(12, 12);
        for (x, y) in [(5, 5), (6, 5), (5, 6), (6, 6)] {
            flat.set(x, y, false);
        }
        assert_eq!(close(&flat, 5), Mask::full(12, 12));
    }

    #[test]
    fn erosion_treats_outside_as_flat_and_dilation_as_not_flat() {
        // A full mask stays full under erosion even at the border.
        assert_eq!(erode(&Mask::full(7, 4), 5), Mask::full(7, 4));
        // An empty mask stays empty under dilation.
        assert_eq!(dilate(&Mask::empty(7, 4), 5), Mask::empty(7, 4));
        // A flat 5×5 block in the corner survives opening.
        let mut flat = Mask::empty(10, 10);
        for y in 0..5 {
            for x in 0..5 {
                flat.set(x, y, true);
            }
        }
        assert_eq!(open(&flat, 5), flat);
    }

    #[test]
    fn bit_morphology_equals_the_reference() {
        let mut seed = 4;
        for &(w, h) in SIZES.iter().chain(&[(200, 7), (129, 3)]) {
            for k in [1, 3, 5, 7, 67] {
                for percent in [20, 60, 95] {
                    let m = random_mask(w, h, percent, &mut seed);
                    assert_eq!(erode(&m, k), reference_morph(&m, k, true), "erode {w}x{h} k={k}");
                    assert_eq!(dilate(&m, k), reference_morph(&m, k, false), "dilate {w}x{h} k={k}");
                }
            }
        }
    }

    // ---- Components ----

    #[test]
    fn a_component_of_exactly_the_minimum_area_is_kept_and_one_less_removed() {
        let mut flat = Mask::empty(10, 4);
        // 4 pixels, diagonally connected (8-connectivity).
        for (x, y) in [(0, 0), (1, 1), (2, 2), (3, 3)] {
            flat.set(x, y, true);
        }
        // 3 pixels in a row.
        for x in 6..9 {
            flat.set(x, 0, true);
        }
        let kept = remove_small_flat_components(&flat, 4);
        assert_eq!(kept.count(), 4);
        assert!(kept.get(3, 3) && !kept.get(6, 0));
        assert_eq!(remove_small_flat_components(&flat, 3), flat);
    }

    #[test]
    fn small_unsafe_components_are_never_removed() {
        let mut flat = Mask::full(8, 8);
        flat.set(3, 3, false);
        assert_eq!(remove_small_flat_components(&flat, 10), flat);
    }

    #[test]
    fn run_labelling_equals_flood_fill() {
        let mut seed = 5;
        for &(w, h) in SIZES.iter().chain(&[(200, 40), (64, 64), (128, 5)]) {
            for percent in [30, 45, 60, 80] {
                for min_area in [2, 5, 20] {
                    let m = random_mask(w, h, percent, &mut seed);
                    assert_eq!(
                        remove_small_flat_components(&m, min_area),
                        reference_components(&m, min_area),
                        "{w}x{h} {percent}% min {min_area}"
                    );
                }
            }
        }
    }

    // ---- The whole step ----

    #[test]
    fn flat_ground_is_safe_and_a_raised_box_edge_is_unsafe() {
        let (w, h) = (60, 40);
        let mut depth = Plane::filled(w, h, 0.2);
        for y in 8..32 {
            for x in 15..45 {
                depth.data[y * w + x] = 0.8;
            }
        }
        let unsafe_mask = geometric_hazards(&depth, &GradientParams::default());
        assert!(!unsafe_mask.get(3, 3), "flat ground");
        assert!(unsafe_mask.get(15, 20) && unsafe_mask.get(30, 8), "box edges");
        assert!(!unsafe_mask.get(30, 20), "the flat top of the box");
        assert_eq!(unsafe_mask, reference_hazards(&depth, &GradientParams::default()));
    }

    #[test]
    fn geometric_hazards_equal_the_reference_chain() {
        let mut seed = 6;
        for &(w, h) in SIZES.iter().chain(&[(150, 90)]) {
            for params in [
                GradientParams::default(),
                GradientParams {
                    min_flat_area_px: Some(12),
                    ..GradientParams::default()
                },
                GradientParams {
                    sigma: 0.6,
                    tau_g: 2.0,
                    window: 5,
                    gamma: 0.7,
                    morph_kernel: 3,
                    min_flat_area_px: Some(30),
                    ..GradientParams::default()
                },
            ] {
                let depth = random_depth(w, h, &mut seed);
                assert_eq!(
                    geometric_hazards(&depth, &params),
                    reference_hazards(&depth, &params),
                    "{w}x{h}"
                );
                assert_eq!(
                    flat_mask(&depth, &params),
                    geometric_hazards(&depth, &params).inverted()
                );
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn geometric_hazards_match_the_reference_on_random_scenes(
            w in 1usize..80, h in 1usize..40, seed in any::<u64>(), min_area in 0usize..40,
        ) {
            let mut seed = seed;
            let depth = random_depth(w, h, &mut seed);
            let params = GradientParams { min_flat_area_px: Some(min_area), ..GradientParams::default() };
            prop_assert_eq!(geometric_hazards(&depth, &params), reference_hazards(&depth, &params));
        }
    }
}
