//! Candidate drop zones (docs/method.md, step 6): circles on a hexagonal lattice,
//! their safe ratio, the feasibility filter and the heuristic order.

use std::cmp::Ordering;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::ground_candidates::GroundFigures;
use super::Mask;

/// The candidate radius when no pad is found.
pub const DEFAULT_RADIUS_PX: f64 = 100.0;

/// One lattice circle and how safe its disk is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Candidate {
    /// The circle's place in the lattice's enumeration (row by row).
    pub index: usize,
    /// Centre and radius in pixels of the decision frame.
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
    /// Safe pixels of the disk over its area, in [0, 1].
    pub safe_ratio: f64,
    /// Number of integer pixels in the disk.
    pub area_px: usize,
    /// Where the disk lies on the ground (with a camera): `cx, cy` are the image point of
    /// its centre and `r` its projected radius across the image there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<GroundFigures>,
}

/// The smallest and largest candidate radius, whatever sets it (`radius_px`,
/// a client's pad box or a detected one): below 1 px a circle holds a pixel
/// or none, and the lattice of a large frame would count in the billions.
pub const MIN_RADIUS_PX: f64 = 1.0;
pub const MAX_RADIUS_PX: f64 = 10_000.0;

/// `r = ½·sqrt(w² + h²)` of the pad box `[x, y, w, h]`.
pub fn radius_from_pad(pad_bbox: [f64; 4]) -> f64 {
    0.5 * (pad_bbox[2] * pad_bbox[2] + pad_bbox[3] * pad_bbox[3]).sqrt()
}

/// The candidate radius of a run: from the pad box when there is one, else
/// `default_px`, brought into [`MIN_RADIUS_PX`, `MAX_RADIUS_PX`]. The second
/// value is the unbounded radius when it had to be brought in.
pub fn candidate_radius(pad_bbox: Option<[f64; 4]>, default_px: f64) -> (f64, Option<f64>) {
    let wanted = pad_bbox.map(radius_from_pad).unwrap_or(default_px);
    if !wanted.is_finite() {
        return (default_px.clamp(MIN_RADIUS_PX, MAX_RADIUS_PX), Some(wanted));
    }
    let bounded = wanted.clamp(MIN_RADIUS_PX, MAX_RADIUS_PX);
    (bounded, (bounded != wanted).then_some(wanted))
}

/// The centres of the lattice circles of radius `r` wholly inside a
/// `width × height` frame, in enumeration order (row by row):
/// `cx = r + 2r·i (+ r on odd rows j)`, `cy = r + √3·r·j`, kept iff
/// `cx - r >= 0`, `cx + r <= W - 1`, `cy - r >= 0`, `cy + r <= H - 1`.
pub fn lattice_centres(width: usize, height: usize, r: f64) -> Vec<(f64, f64)> {
    lattice(width, height, r).collect()
}

/// [`lattice_centres`] one at a time, so that a small radius on a large frame
/// costs time in proportion to the circles but no memory.
pub fn lattice(width: usize, height: usize, r: f64) -> impl Iterator<Item = (f64, f64)> {
    let usable = r.is_finite() && r > 0.0 && width > 0 && height > 0;
    let (right, bottom) = (width.saturating_sub(1) as f64, height.saturating_sub(1) as f64);
    let row_step = 3f64.sqrt() * r;
    (0usize..)
        .map(move |j| (j, r + row_step * j as f64))
        .take_while(move |&(_, cy)| usable && cy + r <= bottom)
        .flat_map(move |(j, cy)| {
            let shift = if j % 2 == 1 { r } else { 0.0 };
            (0usize..)
                .map(move |i| r + 2.0 * r * i as f64 + shift)
                .take_while(move |&cx| cx + r <= right)
                .filter(move |&cx| cx - r >= 0.0 && cy - r >= 0.0)
                .map(move |cx| (cx, cy))
        })
}

/// The disk's pixels on row `y`: the integer `x` in `[0, width)` with
/// `(x - cx)² + dy² <= r²`, as `[x0, x1)` (empty when `x0 >= x1`).
///
/// Found from the square root and then corrected by the exact test, so it
/// holds the same pixels as testing each one.
#[inline]
pub fn disk_row_span(cx: f64, dy2: f64, r2: f64, width: usize) -> (usize, usize) {
    let inside = |x: i64| {
        let dx = x as f64 - cx;
        dx * dx + dy2 <= r2
    };
    let centre = cx.round().clamp(0.0, (width as f64 - 1.0).max(0.0)) as i64;
    if width == 0 || !inside(centre) {
        return (0, 0);
    }
    let half = (r2 - dy2).max(0.0).sqrt();
    let (max_x, mut lo, mut hi) = (width as i64 - 1, (cx - half).ceil() as i64, (cx + half).floor() as i64);
    lo = lo.clamp(0, centre);
    hi = hi.clamp(centre, max_x);
    while lo > 0 && inside(lo - 1) {
        lo -= 1;
    }
    while lo < centre && !inside(lo) {
        lo += 1;
    }
    while hi < max_x && inside(hi + 1) {
        hi += 1;
    }
    while hi > centre && !inside(hi) {
        hi -= 1;
    }
    (lo as usize, hi as usize + 1)
}

/// `(area, unsafe pixels)` of the disk of centre `(cx, cy)` and radius `r`, clipped to the mask.
fn disk_counts(unsafe_mask: &Mask, cx: f64, cy: f64, r: f64) -> (usize, usize) {
    let (w, h) = (unsafe_mask.width(), unsafe_mask.height());
    if w == 0 || h == 0 {
        return (0, 0);
    }
    let r2 = r * r;
    let y_lo = ((cy - r).floor() - 1.0).max(0.0) as usize;
    let y_hi = ((cy + r).ceil() + 1.0).min((h - 1) as f64) as usize;
    let (mut area, mut unsafe_px) = (0usize, 0usize);
    for y in y_lo..=y_hi {
        let dy = y as f64 - cy;
        let (x0, x1) = disk_row_span(cx, dy * dy, r2, w);
        if x0 < x1 {
            area += x1 - x0;
            // Masks hold 0/1, so the span's sum is its unsafe count; summing
            // bytes in u32 lanes lets the compiler vectorise it.
            let row = &unsafe_mask.data()[y * w + x0..y * w + x1];
            unsafe_px += row.iter().map(|&v| (v != 0) as u32).sum::<u32>() as usize;
        }
    }
    (area, unsafe_px)
}

/// Share of safe pixels of the disk of centre `(cx, cy)` and radius `r` (clipped to the mask).
pub fn circle_safe_ratio(unsafe_mask: &Mask, cx: f64, cy: f64, r: f64) -> Option<f64> {
    let (area, unsafe_px) = disk_counts(unsafe_mask, cx, cy, r);
    (area > 0).then(|| (area - unsafe_px) as f64 / area as f64)
}

/// Every lattice circle wholly inside a `width × height` frame, scored against `unsafe_mask`.
pub fn score_lattice(unsafe_mask: &Mask, r: f64) -> Vec<Candidate> {
    scored_lattice(unsafe_mask, r).collect()
}

/// [`score_lattice`] one circle at a time.
fn scored_lattice(unsafe_mask: &Mask, r: f64) -> impl Iterator<Item = Candidate> + '_ {
    lattice(unsafe_mask.width(), unsafe_mask.height(), r)
        .enumerate()
        .map(move |(index, (cx, cy))| {
            let (area_px, unsafe_px) = disk_counts(unsafe_mask, cx, cy, r);
            let safe_ratio = if area_px == 0 {
                0.0
            } else {
                (area_px - unsafe_px) as f64 / area_px as f64
            };
            Candidate {
                index,
                cx,
                cy,
                r,
                safe_ratio,
                area_px,
                ground: None,
            }
        })
}

/// Distance of a candidate's centre from the frame centre `((W-1)/2, (H-1)/2)`.
pub fn centre_distance(candidate: &Candidate, width: usize, height: usize) -> f64 {
    let dx = candidate.cx - (width as f64 - 1.0) / 2.0;
    let dy = candidate.cy - (height as f64 - 1.0) / 2.0;
    (dx * dx + dy * dy).sqrt()
}

/// The heuristic order: safe ratio descending, area descending, distance
/// from the frame centre ascending, lower index first.
pub fn heuristic_order(a: &Candidate, b: &Candidate, width: usize, height: usize) -> Ordering {
    b.safe_ratio
        .total_cmp(&a.safe_ratio)
        .then(b.area_px.cmp(&a.area_px))
        .then(centre_distance(a, width, height).total_cmp(&centre_distance(b, width, height)))
        .then(a.index.cmp(&b.index))
}

/// The feasible candidates (`safe_ratio >= eta`) in the heuristic order, at most `top_k`.
pub fn feasible_in_order(scored: &[Candidate], eta: f64, top_k: usize, width: usize, height: usize) -> Vec<Candidate> {
    best_feasible(scored.iter().cloned(), eta, top_k, width, height)
}

/// The first `top_k` feasible circles of the lattice of radius `r` over
/// `unsafe_mask`, in the heuristic order: [`feasible_in_order`] of
/// [`score_lattice`] without holding the whole lattice (a small radius on a
/// large frame has millions of circles; this holds `top_k` of them).
pub fn feasible_candidates(unsafe_mask: &Mask, r: f64, eta: f64, top_k: usize) -> Vec<Candidate> {
    let (width, height) = (unsafe_mask.width(), unsafe_mask.height());
    best_feasible(scored_lattice(unsafe_mask, r), eta, top_k, width, height)
}

/// The `top_k` first feasible candidates in the heuristic order, kept in a
/// buffer of at most `2·top_k` that is cut back whenever it fills.
fn best_feasible(
    scored: impl Iterator<Item = Candidate>,
    eta: f64,
    top_k: usize,
    width: usize,
    height: usize,
) -> Vec<Candidate> {
    let order = |a: &Candidate, b: &Candidate| heuristic_order(a, b, width, height);
    let mut kept: Vec<Candidate> = Vec::new();
    for candidate in scored.filter(|c| c.area_px > 0 && c.safe_ratio.is_finite() && c.safe_ratio >= eta) {
        kept.push(candidate);
        if kept.len() >= 2 * top_k.max(1) {
            kept.sort_by(order);
            kept.truncate(top_k);
        }
    }
    kept.sort_by(order);
    kept.truncate(top_k);
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reference_counts(mask: &Mask, cx: f64, cy: f64, r: f64) -> (usize, usize) {
        let (mut area, mut unsafe_px) = (0, 0);
        for y in 0..mask.height() {
            for x in 0..mask.width() {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                if dx * dx + dy * dy <= r * r {
                    area += 1;
                    unsafe_px += mask.get(x, y) as usize;
                }
            }
        }
        (area, unsafe_px)
    }

    fn candidate(index: usize, cx: f64, cy: f64, safe_ratio: f64, area_px: usize) -> Candidate {
        Candidate {
            index,
            cx,
            cy,
            r: 100.0,
            safe_ratio,
            area_px,
            ground: None,
        }
    }

    #[test]
    fn lattice_at_1280x720_with_r_100_has_17_circles_in_three_rows() {
        let centres = lattice_centres(1280, 720, 100.0);
        assert_eq!(centres.len(), 17);
        let row_y = 100.0 + 3f64.sqrt() * 100.0;
        let expected: Vec<(f64, f64)> = (0..6)
            .map(|i| (100.0 + 200.0 * i as f64, 100.0))
            .chain((0..5).map(|i| (200.0 + 200.0 * i as f64, row_y)))
            .chain((0..6).map(|i| (100.0 + 200.0 * i as f64, 100.0 + 2.0 * 3f64.sqrt() * 100.0)))
            .collect();
        assert_eq!(centres, expected);
        // The fourth row would reach y = 719.6 > 719.
        assert!(100.0 + 3.0 * 3f64.sqrt() * 100.0 + 100.0 > 719.0);
    }

    #[test]
    fn lattice_keeps_a_circle_touching_the_last_pixel() {
        // W = 201: cx + r = 200 = W - 1 is inside; W = 200 has no circle.
        assert_eq!(lattice_centres(201, 201, 100.0), vec![(100.0, 100.0)]);
        assert!(lattice_centres(200, 201, 100.0).is_empty());
    }

    #[test]
    fn lattice_indices_follow_enumeration_order() {
        let scored = score_lattice(&Mask::empty(1280, 720), 100.0);
        assert!(scored.iter().enumerate().all(|(i, c)| c.index == i));
        assert!(score_lattice(&Mask::empty(1280, 720), f64::NAN).is_empty());
        assert!(score_lattice(&Mask::empty(1280, 720), -3.0).is_empty());
    }

    #[test]
    fn disk_of_radius_100_on_an_integer_centre_has_31417_pixels() {
        let scored = score_lattice(&Mask::empty(1280, 720), 100.0);
        assert_eq!(scored[0].area_px, 31417);
        assert_eq!(scored[0].safe_ratio, 1.0);
        assert_eq!(reference_counts(&Mask::empty(201, 201), 100.0, 100.0, 100.0).0, 31417);
    }

    #[test]
    fn a_disk_half_covered_has_the_safe_ratio_of_its_uncovered_pixels() {
        // Unsafe on every column x > 100: the disk at (100, 100) has 100 of
        // its 201 columns unsafe; its centre column holds 201 pixels.
        let mut mask = Mask::empty(201, 201);
        for y in 0..201 {
            for x in 101..201 {
                mask.set(x, y, true);
            }
        }
        let c = &score_lattice(&mask, 100.0)[0];
        let unsafe_px = (31417 - 201) / 2;
        assert_eq!(c.safe_ratio, (31417 - unsafe_px) as f64 / 31417.0);
        assert!((c.safe_ratio - 0.5032).abs() < 1e-4);
    }

    #[test]
    fn spans_equal_pixel_tests_for_fractional_centres_and_radii() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..300 {
            let (w, h) = (1 + (next() * 60.0) as usize, 1 + (next() * 60.0) as usize);
            let mask = Mask::from_vec(w, h, (0..w * h).map(|_| (next() < 0.3) as u8).collect());
            let (cx, cy, r) = (next() * 70.0 - 5.0, next() * 70.0 - 5.0, next() * 30.0);
            assert_eq!(
                disk_counts(&mask, cx, cy, r),
                reference_counts(&mask, cx, cy, r),
                "{w}x{h} ({cx},{cy}) r={r}"
            );
        }
    }

    #[test]
    fn order_is_safe_ratio_then_area_then_centre_distance_then_index() {
        // 101×101 frame: centre (50, 50).
        let by_ratio = [candidate(0, 50.0, 50.0, 0.96, 100), candidate(1, 50.0, 50.0, 0.99, 100)];
        let by_area = [candidate(0, 50.0, 50.0, 0.99, 100), candidate(1, 50.0, 50.0, 0.99, 101)];
        let by_distance = [candidate(0, 90.0, 50.0, 0.99, 100), candidate(1, 60.0, 50.0, 0.99, 100)];
        let by_index = [candidate(3, 40.0, 50.0, 0.99, 100), candidate(2, 60.0, 50.0, 0.99, 100)];
        for pair in [by_ratio, by_area, by_distance, by_index] {
            let ordered = feasible_in_order(&pair, 0.95, 30, 101, 101);
            assert_eq!(ordered[0], pair[1]);
            assert_eq!(ordered[1], pair[0]);
        }
    }

    #[test]
    fn infeasible_candidates_are_dropped_and_top_k_kept() {
        let scored: Vec<Candidate> = (0..10)
            .map(|i| candidate(i, 50.0, 50.0, 0.9 + i as f64 * 0.01, 100))
            .collect();
        let ordered = feasible_in_order(&scored, 0.95, 3, 101, 101);
        assert_eq!(ordered.iter().map(|c| c.index).collect::<Vec<_>>(), vec![9, 8, 7]);
        // η is inclusive: 0.95 itself is feasible.
        let ordered = feasible_in_order(&scored, 0.95, 30, 101, 101);
        assert_eq!(ordered.last().unwrap().index, 5);
        assert!(feasible_in_order(&scored, 1.0, 30, 101, 101).is_empty());
    }

    #[test]
    fn radius_from_a_pad_box_is_half_its_diagonal() {
        assert_eq!(radius_from_pad([10.0, 20.0, 60.0, 80.0]), 50.0);
    }

    #[test]
    fn a_sub_pixel_pad_box_gives_the_smallest_radius_and_says_what_it_asked() {
        let (r, asked) = candidate_radius(Some([0.0, 0.0, 0.001, 0.001]), 100.0);
        assert_eq!(r, MIN_RADIUS_PX);
        assert!(asked.unwrap() < 0.001);
        assert_eq!(candidate_radius(Some([0.0, 0.0, 60.0, 80.0]), 100.0), (50.0, None));
        assert_eq!(candidate_radius(None, 100.0), (100.0, None));
        assert_eq!(candidate_radius(Some([0.0, 0.0, 1e9, 1e9]), 100.0).0, MAX_RADIUS_PX);
        assert_eq!(candidate_radius(Some([0.0, 0.0, f64::INFINITY, 1.0]), 100.0).0, 100.0);
    }

    #[test]
    fn the_smallest_radius_on_a_large_frame_keeps_only_top_k() {
        let mut mask = Mask::empty(1000, 600);
        mask.fill_box(0.0, 0.0, 400.0, 600.0);
        let feasible = feasible_candidates(&mask, MIN_RADIUS_PX, 0.95, 30);
        assert_eq!(feasible.len(), 30);
        assert!(feasible.iter().all(|c| c.safe_ratio == 1.0 && c.cx > 400.0));
    }

    proptest! {
        #[test]
        fn streaming_the_lattice_keeps_the_same_zones_as_scoring_it_whole(
            w in 1usize..120, h in 1usize..120, r in 1.0f64..20.0, percent in 0u64..100, seed in any::<u64>(),
            top_k in 1usize..40,
        ) {
            let mut state = seed | 1;
            let data = (0..w * h).map(|_| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                (state % 100 < percent) as u8
            }).collect();
            let mask = Mask::from_vec(w, h, data);
            let whole = feasible_in_order(&score_lattice(&mask, r), 0.5, top_k, w, h);
            prop_assert_eq!(feasible_candidates(&mask, r, 0.5, top_k), whole);
        }

        #[test]
        fn safe_ratio_is_in_0_1_and_feasible_zones_reach_eta(
            w in 1usize..90, h in 1usize..90, r in 1.0f64..30.0, percent in 0u64..100, seed in any::<u64>(), eta in 0.01f64..1.0,
        ) {
            let mut s = seed;
            let data = (0..w * h).map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) % 100 < percent) as u8
            }).collect();
            let mask = Mask::from_vec(w, h, data);
            let scored = score_lattice(&mask, r);
            for c in &scored {
                prop_assert!((0.0..=1.0).contains(&c.safe_ratio));
                prop_assert!(c.area_px > 0);
            }
            for c in feasible_in_order(&scored, eta, 1000, w, h) {
                prop_assert!(c.safe_ratio >= eta);
            }
        }

        #[test]
        fn more_unsafe_pixels_never_raise_a_safe_ratio(
            seed in any::<u64>(), extra in any::<u64>(),
        ) {
            let (w, h) = (64, 48);
            let mut s = seed;
            let mut rand = move || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); s >> 33 };
            let a = Mask::from_vec(w, h, (0..w * h).map(|_| (rand() % 4 == 0) as u8).collect());
            let mut t = extra;
            let b = Mask::from_vec(w, h, (0..w * h).map(|_| { t = t.wrapping_mul(6364136223846793005).wrapping_add(1); ((t >> 33) % 5 == 0) as u8 }).collect());
            let fused = a.or(&b);
            for (before, after) in score_lattice(&a, 10.0).iter().zip(score_lattice(&fused, 10.0).iter()) {
                prop_assert!(after.safe_ratio <= before.safe_ratio);
            }
        }
    }
}
