//! Depth normalisation (docs/method.md, step 1) and its 8-bit view.

use image::GrayImage;

use super::options::DepthConvention;
use super::Plane;

/// ε of the min-max normalisation.
pub const NORMALISATION_EPSILON: f32 = 1e-6;

/// `D̂ = (D - min D) / (max D - min D + ε)`, so `D̂ ∈ [0, 1]`.
///
/// Computed in `f64` and stored as `f32`. Values that are not finite (a
/// model's NaN) take no part in the minimum and maximum and map to 0.
pub fn normalize(raw: &Plane) -> Plane {
    let (min, max) = finite_range(&raw.data);
    if min > max {
        return Plane::filled(raw.width, raw.height, 0.0);
    }
    let (min, range) = (min as f64, max as f64 - min as f64 + NORMALISATION_EPSILON as f64);
    Plane::from_vec(raw.width, raw.height, normalized(&raw.data, min, range))
}

fn normalized(src: &[f32], min: f64, range: f64) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { normalized_avx2(src, min, range) };
    }
    normalized_portable(src, min, range)
}

/// The same loop compiled for AVX2: four divisions at a time, same rounding.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn normalized_avx2(src: &[f32], min: f64, range: f64) -> Vec<f32> {
    normalized_portable(src, min, range)
}

#[inline(always)]
fn normalized_portable(src: &[f32], min: f64, range: f64) -> Vec<f32> {
    // Collected rather than written into a zeroed buffer: one pass over the
    // output instead of two. Selects rather than `clamp` and branches, so the
    // loop vectorises; a NaN fails both comparisons and lands on 0, as do the
    // infinities.
    src.iter()
        .map(|&v| {
            let q = ((v as f64 - min) / range) as f32;
            let q = if q > 0.0 { q } else { 0.0 };
            let q = if q < 1.0 { q } else { 1.0 };
            if v.abs() < f32::INFINITY {
                q
            } else {
                0.0
            }
        })
        .collect()
}

/// The smallest and largest finite values (`(inf, -inf)` when there are none).
fn finite_range(values: &[f32]) -> (f32, f32) {
    // Sixteen independent lanes of compare-and-select, so the loop vectorises
    // instead of running one long dependency chain.
    const LANES: usize = 16;
    let mut lo = [f32::INFINITY; LANES];
    let mut hi = [f32::NEG_INFINITY; LANES];
    let mut chunks = values.chunks_exact(LANES);
    for chunk in &mut chunks {
        for i in 0..LANES {
            let v = chunk[i];
            let finite = v.abs() < f32::INFINITY;
            lo[i] = if finite && v < lo[i] { v } else { lo[i] };
            hi[i] = if finite && v > hi[i] { v } else { hi[i] };
        }
    }
    let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in chunks.remainder().iter().chain(&lo).chain(&hi) {
        if v.is_finite() {
            min = min.min(v);
            max = max.max(v);
        }
    }
    (min, max)
}

/// The 8-bit picture of a normalised depth map, nearer brighter: `round(255·D̂)`
/// when larger values are nearer, `round(255·(1 - D̂))` when they are farther.
pub fn depth_view(normalized: &Plane, convention: DepthConvention) -> GrayImage {
    let level = |v: f32| -> u8 {
        let v = if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 };
        let v = if convention.larger_is_farther() { 1.0 - v } else { v };
        (v * 255.0).round() as u8
    };
    let data = normalized.data.iter().map(|&v| level(v)).collect();
    GrayImage::from_raw(normalized.width as u32, normalized.height as u32, data)
        .expect("one byte per pixel of the plane")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_maps_min_to_zero_and_max_just_below_one() {
        let raw = Plane::from_vec(3, 1, vec![10.0, 20.0, 30.0]);
        let n = normalize(&raw);
        assert_eq!(n.data[0], 0.0);
        assert_eq!(n.data[1], (10.0f64 / (20.0 + 1e-6f32 as f64)) as f32);
        assert!(n.data[2] < 1.0 && n.data[2] > 0.999_999);
    }

    #[test]
    fn constant_depth_normalises_to_zero() {
        let n = normalize(&Plane::filled(4, 2, 7.5));
        assert!(n.data.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn non_finite_depth_values_map_to_zero_and_do_not_set_the_range() {
        let n = normalize(&Plane::from_vec(3, 1, vec![f32::NAN, 0.0, 2.0]));
        assert_eq!(n.data[0], 0.0);
        assert_eq!(n.data[1], 0.0);
        assert!(n.data[2] > 0.999);
    }

    #[test]
    fn depth_view_shows_nearer_brighter_for_both_conventions() {
        let n = Plane::from_vec(2, 1, vec![0.0, 1.0]);
        assert_eq!(depth_view(&n, DepthConvention::LargerIsNearer).as_raw(), &vec![0, 255]);
        assert_eq!(depth_view(&n, DepthConvention::LargerIsFarther).as_raw(), &vec![255, 0]);
    }
}
