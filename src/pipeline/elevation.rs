//! Elevation hazards: the depth map tied to the ground the camera's pose
//! predicts, every pixel's height above that ground, and the pixels that
//! stand too high or lie too deep for a parcel.
//!
//! The fit has two parts. A global scale and offset tie relative depth to
//! the pose's ground; they are chosen among many two-pixel hypotheses as the
//! one most pixels agree with and fewest lie below (the ground is the lowest
//! large surface: roofs, decks and cars stand on it, little lies under it).
//! Then a smooth ground surface, a cubic in image coordinates, takes up what
//! the pose and a real depth model get wrong (altitude off by a tenth, pitch
//! by a few degrees, smooth distortions of the depth across the frame). It
//! is fitted by reweighted least squares that ignore what stands above the
//! current surface and narrow their tolerance step by step, so a deck is
//! bridged rather than followed. Heights are measured from that surface.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::camera::{Camera, CameraModel};
use super::linear::solve;
use super::options::{DepthConvention, ElevationParams};
use super::pose::{self, DepthScale, Pose, PoseCorrection, PosePriors, Sample, INLIER_M};
use super::{Mask, Plane};

/// About this many pixels, on a regular grid, take part in the fit.
const TARGET_SAMPLES: usize = 9_000;
/// Two-pixel hypotheses tried for the global scale, and the pixels each is scored on.
const HYPOTHESES: usize = 200;
const SCORE_SAMPLES: usize = 2_000;
/// Fewer ground pixels than this below the horizon: no fit.
const MIN_SAMPLES: usize = 200;
/// Ground farther than this many altitudes takes no part in the fit: depth
/// at such grazing angles says little about height.
const MAX_FIT_RANGE: f64 = 25.0;
/// Below this share of inliers, the frame shows no ground surface to trust.
const MIN_INLIER_FRACTION: f64 = 0.10;
/// The fitted ground may depart from the pose's by at most this share of the altitude.
const MAX_DEPARTURE: f64 = 0.25;
/// How much more of the frame the stated pose must put on the ground for the pose
/// found to be set aside.
const PREFER_POSE: f64 = 0.03;
/// A ground surface that bends less than this away from a plane is a tilt, metres.
const BEND_M: f64 = 0.1;
/// The cubic's terms: 1, x, y, x², xy, y², x³, x²y, xy², y³.
const TERMS: usize = 10;
/// Penalty on the mean square of the surface's non-constant part over the
/// whole frame, per unit of weight: where the ground is hidden (under a deck,
/// past a roof), the surface stays near the pose's instead of swinging away.
const RIDGE: f64 = 0.005;
/// Reweighting rounds after the first fit on the seed: two each for a plane,
/// a quadric and the cubic at the widest tolerance, then rounds of the cubic
/// that narrow it this much each, down to the inlier band.
const ROUNDS: usize = 11;
const NARROWING: f64 = 0.6;

/// How a run's depth was tied to the ground (`result.ground_fit`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GroundFit {
    /// How the depth values were read.
    pub convention: DepthConvention,
    /// True when the heights and elevation hazards come from this fit; false
    /// when it was too weak to trust (`reason` says why) and the step was skipped.
    pub fitted: bool,
    /// `z = scale·v + offset` (`larger-is-farther`, `millimetres`) or
    /// `1/z = scale·v + offset` (`larger-is-nearer`), `v` the depth value as posted.
    pub scale: Option<f64>,
    pub offset: Option<f64>,
    /// Share of the fitted pixels (below the horizon, with depth) within 5 cm of the ground found.
    pub inlier_fraction: Option<f64>,
    /// Root mean square height of those pixels above the ground found, metres.
    pub rmse_m: Option<f64>,
    /// The largest height of the ground found above or below the flat ground of the pose found, metres.
    pub departure_m: Option<f64>,
    /// The pose found: what was added to the stated pitch and roll, and the altitude's
    /// scale, with their standard deviations where the depth determines them.
    #[serde(default)]
    pub pose_correction: Option<PoseCorrection>,
    /// Why the fit is not trusted, when it is not.
    pub reason: Option<String>,
}

/// The ground of one frame: how depth values become z-depth, and the smooth
/// surface heights are measured from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ground {
    pub fit: GroundFit,
    depth: DepthScale,
    surface: [f64; TERMS],
}

impl Ground {
    /// True when heights may be measured from it.
    pub fn fitted(&self) -> bool {
        self.fit.fitted
    }

    /// The pose found, as a camera: `stated` with the fit's corrections added. Heights,
    /// the ground's lattice and every metre of a run are measured with it.
    pub fn corrected(&self, stated: &Camera) -> Camera {
        match &self.fit.pose_correction {
            Some(correction) => stated.corrected(correction),
            None => stated.clone(),
        }
    }
}

/// The surface's coordinates of pixel `(u, v)`: centred, divided by half the width (so both axes share a unit).
#[inline]
fn surface_xy(u: f64, v: f64, width: usize, height: usize) -> (f64, f64) {
    let half = width as f64 / 2.0;
    ((u - half) / half, (v - height as f64 / 2.0) / half)
}

#[inline]
fn terms(x: f64, y: f64) -> [f64; TERMS] {
    [
        1.0,
        x,
        y,
        x * x,
        x * y,
        y * y,
        x * x * x,
        x * x * y,
        x * y * y,
        y * y * y,
    ]
}

#[inline]
fn surface_at(c: &[f64; TERMS], x: f64, y: f64) -> f64 {
    terms(x, y).iter().zip(c).map(|(t, k)| t * k).sum()
}

/// Ties `raw` (the decision frame's depth as posted) to the ground seen by
/// `camera`, correcting its pose within `priors`. Heights are then measured with
/// the camera [`Ground::corrected`] gives.
pub fn fit_ground(raw: &Plane, convention: DepthConvention, camera: &CameraModel, priors: PosePriors) -> Ground {
    let altitude = camera.altitude_m;
    let weak = |reason: String, depth: Option<DepthScale>| Ground {
        fit: GroundFit {
            convention,
            fitted: false,
            scale: depth.map(|d| d.scale),
            offset: depth.map(|d| d.offset),
            inlier_fraction: None,
            rmse_m: None,
            departure_m: None,
            pose_correction: None,
            reason: Some(reason),
        },
        depth: depth.unwrap_or(DepthScale {
            convention,
            scale: 0.0,
            offset: 0.0,
        }),
        surface: [0.0; TERMS],
    };
    let samples = samples(raw, convention, camera);
    if samples.len() < MIN_SAMPLES {
        return weak(
            format!(
                "only {} of the sampled pixels show ground with depth below the horizon (at least {MIN_SAMPLES} are \
                 needed): the camera looks too far up, or the depth has no readings",
                samples.len()
            ),
            None,
        );
    }
    // Metric depth needs no scale, but the same search finds which pixels lie on the lowest
    // large surface, and the pose fit starts from them.
    let relative = match convention {
        DepthConvention::Millimetres => DepthConvention::LargerIsFarther,
        other => other,
    };
    let Some(found) = global_scale(&samples, relative, altitude) else {
        return weak(
            format!(
                "no scale ties this depth to the ground the camera's pose predicts with values growing {}: \
                 check depth_convention and the camera",
                if convention.larger_is_farther() {
                    "away from the camera"
                } else {
                    "towards the camera"
                }
            ),
            None,
        );
    };
    let seed = found.depth_in(convention);
    let stated = Pose {
        pitch: camera.pitch_rad(),
        roll: camera.roll_rad(),
        altitude_m: altitude,
    };
    let posed = pose::fit_pose(&samples, seed, &found.on_ground, stated, priors, found.offset_free);
    // Two readings of the frame: the pose found with the ground flat under it, or the
    // stated pose with a ground the depth bends (a depth model's distortion can pass for a
    // tilt). The pose found is kept unless the stated one puts clearly more of the frame
    // on a trusted ground.
    let with_pose = surfaced(
        &samples,
        posed.depth,
        posed.pose,
        &posed.on_ground,
        posed.outside_priors.clone(),
    );
    // Where the ground is flat under the pose found, nothing is left for a bend to explain.
    let bent = with_pose.reason.is_some() || with_pose.departure_m > BEND_M;
    let with_stated = bent.then(|| surfaced(&samples, found.depth_in(convention), stated, &found.on_ground, None));
    let stated_better = with_stated.as_ref().is_some_and(|with_stated| {
        // A pose beyond the priors is a weak fit, unless what the stated pose leaves is a
        // bend of the ground rather than a tilt.
        let tilt_beyond_priors = posed.outside_priors.is_some() && bending(&samples, &with_stated.surface) < BEND_M;
        with_stated.reason.is_none()
            && !tilt_beyond_priors
            && (with_pose.reason.is_some() || with_stated.inlier_fraction > with_pose.inlier_fraction + PREFER_POSE)
    });
    let (chosen, correction) = match with_stated.filter(|_| stated_better) {
        Some(with_stated) => {
            let why = format!(
            "the depth bends the ground beyond a tilt: {:.0}% of the frame lies on the ground with the stated pose, \
             {:.0}% with the pose found, so the stated pose was kept",
            with_stated.inlier_fraction * 100.0,
            with_pose.inlier_fraction * 100.0
        );
            (with_stated, PoseCorrection::kept(&why))
        }
        None => (with_pose, posed.correction),
    };
    let fit = GroundFit {
        convention,
        fitted: chosen.reason.is_none(),
        scale: Some(chosen.depth.scale),
        offset: Some(chosen.depth.offset),
        inlier_fraction: Some(chosen.inlier_fraction),
        rmse_m: chosen.rmse_m,
        departure_m: Some(chosen.departure_m),
        // A weak fit measures nothing with the pose it found: the stated one stands.
        pose_correction: chosen.reason.is_none().then_some(correction),
        reason: chosen.reason,
    };
    Ground {
        fit,
        depth: chosen.depth,
        surface: chosen.surface,
    }
}

/// How far `surface` bends away from its best plane over `samples`, metres: a tilt of
/// the ground bends it little, a depth model's distortion a lot.
fn bending(samples: &[Sample], surface: &[f64; TERMS]) -> f64 {
    let curved = |s: &Sample| surface_at(surface, s.x, s.y) - surface[0] - surface[1] * s.x - surface[2] * s.y;
    // The best plane through the curved part, by least squares.
    let mut system = [[0.0; 3]; 3];
    let mut rhs = [0.0; 3];
    for s in samples {
        let phi = [1.0, s.x, s.y];
        let c = curved(s);
        for i in 0..3 {
            rhs[i] += phi[i] * c;
            for k in 0..3 {
                system[i][k] += phi[i] * phi[k];
            }
        }
    }
    let Some(plane) = solve(system, rhs) else {
        return 0.0;
    };
    samples
        .iter()
        .map(|s| (curved(s) - plane[0] - plane[1] * s.x - plane[2] * s.y).abs())
        .fold(0.0, f64::max)
}

/// The ground surface under one reading of the frame, and how well it fits.
struct Surfaced {
    depth: DepthScale,
    surface: [f64; TERMS],
    inlier_fraction: f64,
    rmse_m: Option<f64>,
    departure_m: f64,
    /// Why this reading is not to be trusted, when it is not.
    reason: Option<String>,
}

/// The smooth ground under `samples` seen with `pose` and `depth`, seeded by the
/// samples on `seeds`; `outside_priors` says the pose went past the priors.
fn surfaced(
    samples: &[Sample],
    depth: DepthScale,
    pose: Pose,
    seeds: &[bool],
    outside_priors: Option<String>,
) -> Surfaced {
    let rays = pose.rays();
    let samples: Vec<Sample> = samples
        .iter()
        .map(|s| Sample {
            down: rays.down(s.a, s.b),
            ..*s
        })
        .collect();
    let altitude = pose.altitude_m;
    let heights: Vec<f64> = samples.iter().map(|s| altitude - depth.z(s.value) * s.down).collect();
    let surface = fit_surface(&samples, &heights, altitude, seeds);
    let mut inliers = 0usize;
    let mut square_sum = 0.0;
    let mut departure: f64 = 0.0;
    for (s, h) in samples.iter().zip(&heights) {
        let ground = surface_at(&surface, s.x, s.y);
        departure = departure.max(ground.abs());
        let r = h - ground;
        if r.abs() <= INLIER_M {
            inliers += 1;
            square_sum += r * r;
        }
    }
    let inlier_fraction = inliers as f64 / samples.len() as f64;
    let reason = if inlier_fraction < MIN_INLIER_FRACTION {
        Some(format!(
            "only {:.0}% of the pixels below the horizon lie on one smooth ground surface (at least {:.0}% are \
             needed): the frame shows too little ground, the depth is too noisy, or depth_convention does not \
             match the map",
            inlier_fraction * 100.0,
            MIN_INLIER_FRACTION * 100.0
        ))
    } else if outside_priors.is_some() {
        outside_priors
    } else if departure > MAX_DEPARTURE * altitude {
        Some(format!(
            "the lowest large surface lies up to {departure:.2} m off the flat ground of the pose (more than \
             {:.0}% of the {altitude:.2} m altitude): the depth does not match the pose or depth_convention, or the \
             frame shows no ground (all roof)",
            MAX_DEPARTURE * 100.0
        ))
    } else {
        None
    };
    Surfaced {
        depth,
        surface,
        inlier_fraction,
        rmse_m: (inliers > 0).then(|| (square_sum / inliers as f64).sqrt()),
        departure_m: departure,
        reason,
    }
}

/// The pixels of the fit: a regular grid, below the horizon within range, with a depth reading.
fn samples(raw: &Plane, convention: DepthConvention, camera: &CameraModel) -> Vec<Sample> {
    let (width, height) = (raw.width, raw.height);
    let stride = ((width * height) as f64 / TARGET_SAMPLES as f64).sqrt().ceil().max(1.0) as usize;
    let mut out = Vec::with_capacity(TARGET_SAMPLES * 2);
    for v in (stride / 2..height).step_by(stride) {
        for u in (stride / 2..width).step_by(stride) {
            let value = raw.data[v * width + u] as f64;
            if !value.is_finite() || (convention == DepthConvention::Millimetres && value <= 0.0) {
                continue;
            }
            let down = camera.ray_down(u as f64, v as f64);
            if down < 1.0 / MAX_FIT_RANGE {
                continue;
            }
            let (x, y) = surface_xy(u as f64, v as f64, width, height);
            let (a, b) = camera.ray_unrolled(u as f64, v as f64);
            let block = (u * pose::BLOCKS / width) * pose::BLOCKS + v * pose::BLOCKS / height;
            out.push(Sample {
                x,
                y,
                a,
                b,
                value,
                down,
                block: block as u8,
            });
        }
    }
    out
}

/// A small deterministic generator (xorshift64*): the same frame always gets the same fit.
struct Xorshift(u64);

impl Xorshift {
    fn below(&mut self, n: usize) -> usize {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 33) as usize % n
    }
}

/// What the global search found: the scale, and which samples lie on the ground it gives.
struct GlobalScale {
    depth: DepthScale,
    on_ground: Vec<bool>,
    /// The offset was taken as 0 (see [`global_scale`]).
    offset_free: bool,
}

impl GlobalScale {
    /// The depth scale in `convention`: metric depth keeps its own.
    fn depth_in(&self, convention: DepthConvention) -> DepthScale {
        match convention {
            DepthConvention::Millimetres => DepthScale {
                convention,
                scale: 0.001,
                offset: 0.0,
            },
            _ => self.depth,
        }
    }
}

/// The scale and offset of a relative convention: the two-pixel hypothesis
/// that most pixels agree with and fewest lie below, refined on its inliers.
fn global_scale(samples: &[Sample], convention: DepthConvention, altitude: f64) -> Option<GlobalScale> {
    // What the linear model must give at a ground pixel, and the weight that turns its
    // residual into metres of height (z-depth: down; inverse depth: altitude² / down).
    let target = |s: &Sample| match convention {
        DepthConvention::LargerIsNearer => s.down / altitude,
        _ => altitude / s.down,
    };
    let to_metres = |s: &Sample| match convention {
        DepthConvention::LargerIsNearer => altitude * altitude / s.down,
        _ => s.down,
    };
    let tolerance = (0.04 * altitude).max(0.1);
    let step = (samples.len() / SCORE_SAMPLES).max(1);
    let scoring: Vec<&Sample> = samples.iter().step_by(step).collect();
    let score = |depth: &DepthScale| -> i64 {
        scoring
            .iter()
            .map(|s| {
                let h = altitude - depth.z(s.value) * s.down;
                if h.abs() < tolerance {
                    1
                } else if h < -tolerance {
                    -3
                } else {
                    0
                }
            })
            .sum()
    };
    // Seen from (nearly) straight above, flat ground is at one depth everywhere and tells
    // no offset from scale: then the offset is taken as 0 (depth proportional to the value).
    let (lo, hi) = samples
        .iter()
        .map(target)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| (lo.min(t), hi.max(t)));
    let offset_free = hi - lo < 0.05 * hi.abs();
    let mut rng = Xorshift(0x9E37_79B9_7F4A_7C15);
    let mut best: Option<(i64, DepthScale)> = None;
    for _ in 0..HYPOTHESES {
        let (a, b) = (&samples[rng.below(samples.len())], &samples[rng.below(samples.len())]);
        let (scale, offset) = if offset_free {
            (target(a) / a.value, 0.0)
        } else {
            let dv = a.value - b.value;
            if (a.y - b.y).abs() < 0.1 || dv.abs() < 1e-12 {
                continue;
            }
            let scale = (target(a) - target(b)) / dv;
            (scale, target(a) - scale * a.value)
        };
        if !(scale > 0.0 && scale.is_finite()) {
            continue;
        }
        let depth = DepthScale {
            convention,
            scale,
            offset,
        };
        let s = score(&depth);
        if best.as_ref().is_none_or(|(b, _)| s > *b) {
            best = Some((s, depth));
        }
    }
    let (_, mut depth) = best?;
    // Least squares on the inliers, in metres of height, twice.
    for _ in 0..2 {
        let (mut sww, mut swv, mut swvv, mut swt, mut swvt) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for s in samples {
            let h = altitude - depth.z(s.value) * s.down;
            if h.abs() >= tolerance {
                continue;
            }
            let w = to_metres(s).powi(2);
            let t = target(s);
            sww += w;
            swv += w * s.value;
            swvv += w * s.value * s.value;
            swt += w * t;
            swvt += w * s.value * t;
        }
        let (scale, offset) = if offset_free {
            (swvt / swvv, 0.0)
        } else {
            let det = sww * swvv - swv * swv;
            let scale = (sww * swvt - swv * swt) / det;
            (scale, (swt - scale * swv) / sww)
        };
        if !(scale > 0.0 && scale.is_finite() && offset.is_finite()) {
            break;
        }
        depth.scale = scale;
        depth.offset = offset;
    }
    let on_ground = samples
        .iter()
        .map(|s| (altitude - depth.z(s.value) * s.down).abs() < tolerance)
        .collect();
    Some(GlobalScale {
        depth,
        on_ground,
        offset_free,
    })
}

/// The smooth ground under the heights `heights` of `samples`: least
/// squares of the cubic on the samples `on_ground` first, then reweighted
/// rounds blind to what stands more than the tolerance above the surface
/// and pulled down with bounded force by what lies below it.
fn fit_surface(samples: &[Sample], heights: &[f64], altitude: f64, on_ground: &[bool]) -> [f64; TERMS] {
    let basis: Vec<[f64; TERMS]> = samples.iter().map(|s| terms(s.x, s.y)).collect();
    // The mean of φφᵀ over every sample, whatever stands there: the surface's mean square.
    let mut gram = [[0.0; TERMS]; TERMS];
    for phi in &basis {
        for i in 1..TERMS {
            for j in 1..TERMS {
                gram[i][j] += phi[i] * phi[j] / basis.len() as f64;
            }
        }
    }
    let mut surface = [0.0; TERMS];
    let mut tolerance = (0.15 * altitude).max(0.3);
    for round in 0..=ROUNDS {
        // The early rounds only find the surface roughly: a quarter of the pixels do, and
        // the surface is first a plane, then a quadric, then the cubic, so that it cannot
        // bend towards a raised surface before it has settled on the ground.
        let stride = if round <= 4 { 4 } else { 2 };
        let active = match round {
            0..=2 => 3,
            3..=4 => 6,
            _ => TERMS,
        };
        // The upper triangle of Σ w φφᵀ, row by row.
        let mut upper = [0.0; TERMS * (TERMS + 1) / 2];
        let mut rhs = [0.0; TERMS];
        let mut total = 0.0;
        for ((phi, &h), &seed) in basis.iter().zip(heights).zip(on_ground).step_by(stride) {
            if !h.is_finite() {
                continue;
            }
            let ground: f64 = phi.iter().zip(&surface).map(|(t, k)| t * k).sum();
            let r = h - ground;
            let w = if round == 0 {
                f64::from(u8::from(seed))
            } else {
                pose::ground_weight(r, tolerance)
            };
            if w == 0.0 {
                continue;
            }
            total += w;
            let mut k = 0;
            for i in 0..TERMS {
                let wi = w * phi[i];
                rhs[i] += wi * h;
                for &pj in &phi[i..] {
                    upper[k] += wi * pj;
                    k += 1;
                }
            }
        }
        if total == 0.0 {
            break;
        }
        // The full symmetric system of the active terms, with the penalty; the others stay 0.
        let mut system = [[0.0; TERMS]; TERMS];
        for (i, row) in system.iter_mut().enumerate() {
            for (j, cell) in row.iter_mut().enumerate() {
                let (a, b) = (i.min(j), i.max(j));
                // Row a of the triangle starts after the a longer rows above it.
                let at = a * TERMS - a * (a.saturating_sub(1)) / 2 + (b - a);
                *cell = if i < active && j < active {
                    upper[at] + RIDGE * total * gram[i][j]
                } else {
                    f64::from(u8::from(i == j))
                };
            }
        }
        for r in rhs.iter_mut().skip(active) {
            *r = 0.0;
        }
        if let Some(solved) = solve(system, rhs) {
            surface = solved;
        }
        if round >= 6 {
            tolerance = (tolerance * NARROWING).max(INLIER_M);
        }
    }
    surface
}

/// Height above the ground of every pixel, metres: NaN at and above the
/// horizon and where the depth has no reading.
pub fn height_map(raw: &Plane, camera: &CameraModel, ground: &Ground) -> Plane {
    let mut out = Vec::with_capacity(raw.width * raw.height);
    each_height_row(raw, camera, ground, |heights| out.extend_from_slice(heights));
    Plane::from_vec(raw.width, raw.height, out)
}

/// The elevation hazards of the ground under `raw`: too high, too deep, or no
/// height (sky, no reading). The same as thresholding [`height_map`], in one
/// pass that never stores a height.
pub fn elevation_hazards(raw: &Plane, camera: &CameraModel, ground: &Ground, params: &ElevationParams) -> Mask {
    let (high, deep) = (params.max_height_m as f32, -(params.max_depth_m as f32));
    let mut out = Vec::with_capacity(raw.width * raw.height);
    // `&`, not `&&`: no branch, so the comparison vectorises (NaN fails both).
    each_height_row(raw, camera, ground, |heights| {
        out.extend(heights.iter().map(|&h| u8::from(!((h <= high) & (h >= deep)))))
    });
    Mask::from_vec(raw.width, raw.height, out)
}

/// Calls `row(heights)` with the heights of every row of `raw`, top to bottom (NaN for no height).
fn each_height_row(raw: &Plane, camera: &CameraModel, ground: &Ground, row: impl FnMut(&[f32])) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { each_height_avx2(raw, camera, ground, row) };
    }
    each_height_portable(raw, camera, ground, row)
}

/// The same loops compiled for AVX2: four pixels at a time, the same arithmetic.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn each_height_avx2(raw: &Plane, camera: &CameraModel, ground: &Ground, row: impl FnMut(&[f32])) {
    each_height_portable(raw, camera, ground, row)
}

#[inline(always)]
fn each_height_portable(raw: &Plane, camera: &CameraModel, ground: &Ground, row: impl FnMut(&[f32])) {
    let DepthScale { scale, offset, .. } = ground.depth;
    // One loop per convention, so the pixel loop has no branch on it.
    match ground.depth.convention {
        DepthConvention::LargerIsFarther => heights_with(raw, camera, ground, row, move |v| scale * v + offset),
        DepthConvention::LargerIsNearer => heights_with(raw, camera, ground, row, move |v| {
            let inverse = scale * v + offset;
            if inverse > 0.0 {
                1.0 / inverse
            } else {
                f64::INFINITY
            }
        }),
        DepthConvention::Millimetres => {
            heights_with(raw, camera, ground, row, |v| if v > 0.0 { v * 0.001 } else { f64::NAN })
        }
    }
}

#[inline(always)]
fn heights_with(
    raw: &Plane,
    camera: &CameraModel,
    ground: &Ground,
    mut visit: impl FnMut(&[f32]),
    z_of: impl Fn(f64) -> f64 + Copy,
) {
    let (width, height) = (raw.width, raw.height);
    let c = ground.surface;
    let altitude = camera.altitude_m;
    // One row at a time in a buffer that stays in cache: the loop below vectorises
    // into it, and the caller keeps or thresholds it in a second tight loop.
    let mut out_row = vec![0f32; width];
    for (v, row) in raw.data.chunks_exact(width.max(1)).take(height).enumerate() {
        let (x0, y) = surface_xy(0.0, v as f64, width, height);
        let x_step = surface_xy(1.0, v as f64, width, height).0 - x0;
        // The cubic along this row, in x alone: Horner's form per pixel.
        let k0 = c[0] + c[2] * y + c[5] * y * y + c[9] * y * y * y;
        let k1 = c[1] + c[4] * y + c[8] * y * y;
        let k2 = c[3] + c[7] * y;
        let k3 = c[6];
        // The ray's downward component and x are linear along the row.
        let down0 = camera.ray_down(0.0, v as f64);
        let down_step = camera.ray_down(1.0, v as f64) - down0;
        for (u, (o, &value)) in out_row.iter_mut().zip(row).enumerate() {
            let down = down0 + down_step * u as f64;
            let x = x0 + x_step * u as f64;
            let surface = k0 + x * (k1 + x * (k2 + x * k3));
            let h = (altitude - z_of(value as f64) * down - surface) as f32;
            *o = if down > 0.0 { h } else { f32::NAN };
        }
        visit(&out_row);
    }
}

/// The pixels at and above the horizon: never ground, never a zone.
pub fn sky_mask(camera: &CameraModel, width: usize, height: usize) -> Mask {
    let mut data = Vec::with_capacity(width * height);
    for v in 0..height {
        for u in 0..width {
            data.push(u8::from(camera.ray_down(u as f64, v as f64) <= 0.0));
        }
    }
    Mask::from_vec(width, height, data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::camera::Camera;

    const W: usize = 320;
    const H: usize = 180;

    fn camera(altitude_m: f64, pitch_deg: f64) -> Camera {
        Camera {
            altitude_m,
            pitch_deg,
            hfov_deg: Some(80.0),
            focal_px: None,
            principal_px: None,
            roll_deg: 0.0,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
    }

    /// A scene: flat ground and horizontal boxes `(x0, y0, x1, y1, height_m)` in pixels,
    /// as the z-depth each pixel sees, times a smooth `distortion(u, v)`.
    fn z_depth(
        cam: &CameraModel,
        boxes: &[(usize, usize, usize, usize, f64)],
        distortion: impl Fn(f64, f64) -> f64,
    ) -> Vec<f64> {
        let mut z = Vec::with_capacity(W * H);
        for v in 0..H {
            for u in 0..W {
                let down = cam.ray_down(u as f64, v as f64);
                let lift = boxes
                    .iter()
                    .find(|b| (b.0..b.2).contains(&u) && (b.1..b.3).contains(&v))
                    .map_or(0.0, |b| b.4);
                let depth = if down > 0.0 {
                    (cam.altitude_m - lift) / down
                } else {
                    1e4
                };
                z.push(depth * distortion(u as f64, v as f64));
            }
        }
        z
    }

    /// Relative depth with an offset, except seen from straight above (where no offset can be told).
    fn encode(z: &[f64], convention: DepthConvention, offset: bool) -> Plane {
        let offset = f64::from(u8::from(offset));
        let data = z
            .iter()
            .map(|&z| match convention {
                DepthConvention::LargerIsFarther => (3.0 * z + 2.0 * offset) as f32,
                DepthConvention::LargerIsNearer => (0.5 / z + 0.01 * offset) as f32,
                DepthConvention::Millimetres => (z * 1000.0).round().min(65535.0) as f32,
            })
            .collect();
        Plane::from_vec(W, H, data)
    }

    /// The ground, heights and elevation hazards of `z` as posted in `convention`, seen
    /// by a camera `told`; the one-pass hazards are checked against thresholded heights.
    fn heights_of(z: &[f64], convention: DepthConvention, told: &Camera) -> (Ground, Plane, Mask) {
        let model = told.model(W, H);
        let raw = encode(z, convention, told.pitch_deg < 85.0);
        let ground = fit_ground(&raw, convention, &model, told.priors());
        let model = ground.corrected(told).model(W, H);
        let heights = height_map(&raw, &model, &ground);
        let params = ElevationParams::default();
        let mask = elevation_hazards(&raw, &model, &ground, &params);
        let (high, deep) = (params.max_height_m as f32, -(params.max_depth_m as f32));
        let thresholded: Vec<u8> = heights
            .data
            .iter()
            .map(|&h| u8::from(h.is_nan() || h > high || h < deep))
            .collect();
        assert!(
            mask.data() == thresholded.as_slice(),
            "one pass and thresholded heights differ"
        );
        (ground, heights, mask)
    }

    fn at(p: &Plane, u: usize, v: usize) -> f64 {
        p.data[v * W + u] as f64
    }

    const BOX: (usize, usize, usize, usize, f64) = (120, 80, 200, 140, 0.5);

    #[test]
    fn a_nadir_camera_measures_a_box_of_known_height_in_every_convention() {
        let cam = camera(4.0, 90.0);
        let z = z_depth(&cam.model(W, H), &[BOX], |_, _| 1.0);
        for convention in [
            DepthConvention::LargerIsFarther,
            DepthConvention::LargerIsNearer,
            DepthConvention::Millimetres,
        ] {
            let (ground, heights, _) = heights_of(&z, convention, &cam);
            assert!(ground.fitted(), "{convention:?}: {:?}", ground.fit);
            assert!(
                (at(&heights, 160, 110) - 0.5).abs() < 0.01,
                "{convention:?} box {}",
                at(&heights, 160, 110)
            );
            assert!(
                at(&heights, 40, 30).abs() < 0.01,
                "{convention:?} lawn {}",
                at(&heights, 40, 30)
            );
            assert!(ground.fit.inlier_fraction.unwrap() > 0.8, "{:?}", ground.fit);
        }
    }

    #[test]
    fn an_oblique_camera_measures_the_same_box() {
        let cam = camera(3.5, 55.0);
        let z = z_depth(&cam.model(W, H), &[BOX], |_, _| 1.0);
        for convention in [DepthConvention::LargerIsFarther, DepthConvention::LargerIsNearer] {
            let (ground, heights, _) = heights_of(&z, convention, &cam);
            assert!(ground.fitted(), "{:?}", ground.fit);
            assert!(
                (at(&heights, 160, 110) - 0.5).abs() < 0.02,
                "{}",
                at(&heights, 160, 110)
            );
            assert!(at(&heights, 300, 170).abs() < 0.01);
            // z = 3v + 2 exactly: the fit finds the depth's own scale.
            if convention == DepthConvention::LargerIsFarther {
                assert!((ground.fit.scale.unwrap() - 1.0 / 3.0).abs() < 1e-3, "{:?}", ground.fit);
            }
        }
    }

    fn hazard_share(mask: &Mask, inside: impl Fn(usize, usize) -> bool, want: bool) -> f64 {
        let (mut n, mut hits) = (0usize, 0usize);
        for v in 0..H {
            for u in 0..W {
                if inside(u, v) == want {
                    n += 1;
                    hits += mask.data()[v * W + u] as usize;
                }
            }
        }
        hits as f64 / n as f64
    }

    fn in_box(u: usize, v: usize) -> bool {
        (BOX.0..BOX.2).contains(&u) && (BOX.1..BOX.3).contains(&v)
    }

    #[test]
    fn pose_errors_within_the_autopilots_bounds_leave_the_lawn_safe() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[BOX], |_, _| 1.0);
        for (altitude, pitch) in [(4.4, 63.0), (3.6, 57.0), (4.4, 57.0), (3.6, 63.0)] {
            let told = camera(altitude, pitch);
            for convention in [
                DepthConvention::LargerIsFarther,
                DepthConvention::LargerIsNearer,
                DepthConvention::Millimetres,
            ] {
                let (ground, _, mask) = heights_of(&z, convention, &told);
                assert!(ground.fitted(), "{altitude} {pitch} {convention:?}: {:?}", ground.fit);
                let lawn = hazard_share(&mask, in_box, false);
                let raised = hazard_share(&mask, in_box, true);
                assert!(lawn < 0.01, "{altitude} {pitch} {convention:?}: lawn {lawn}");
                assert!(raised > 0.99, "{altitude} {pitch} {convention:?}: box {raised}");
            }
        }
    }

    /// `truth` with its pitch and roll changed by the given degrees and its altitude scaled.
    fn off(truth: &Camera, pitch_deg: f64, roll_deg: f64, altitude: f64) -> Camera {
        Camera {
            pitch_deg: truth.pitch_deg + pitch_deg,
            roll_deg: truth.roll_deg + roll_deg,
            altitude_m: truth.altitude_m * altitude,
            ..truth.clone()
        }
    }

    fn correction(ground: &Ground) -> &PoseCorrection {
        ground.fit.pose_correction.as_ref().expect("a pose correction")
    }

    #[test]
    fn metric_depth_finds_pitch_roll_and_altitude() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[BOX], |_, _| 1.0);
        for (pitch, roll, altitude) in [(5.0, 0.0, 1.0), (-5.0, 0.0, 1.0), (0.0, 3.0, 1.0), (4.0, -2.0, 1.2)] {
            let told = off(&truth, pitch, roll, altitude);
            let (ground, _, mask) = heights_of(&z, DepthConvention::Millimetres, &told);
            assert!(ground.fitted(), "{pitch} {roll} {altitude}: {:?}", ground.fit);
            let c = correction(&ground);
            assert!((c.pitch_deg + pitch).abs() < 0.2, "{pitch}: {c:?}");
            assert!((c.roll_deg + roll).abs() < 0.2, "{roll}: {c:?}");
            assert!((c.altitude_scale * altitude - 1.0).abs() < 0.01, "{altitude}: {c:?}");
            assert!(c.not_observable.is_empty(), "{c:?}");
            assert!(c.pitch_sd_deg.is_some() && c.roll_sd_deg.is_some() && c.altitude_scale_sd.is_some());
            assert!(hazard_share(&mask, in_box, false) < 0.01 && hazard_share(&mask, in_box, true) > 0.99);
        }
    }

    #[test]
    fn relative_depth_finds_the_tilt_and_names_the_scale_unobservable() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[BOX], |_, _| 1.0);
        for (pitch, roll) in [(5.0, 0.0), (-5.0, 0.0), (0.0, 3.0), (4.0, -2.0)] {
            let told = off(&truth, pitch, roll, 1.15);
            let (ground, _, mask) = heights_of(&z, DepthConvention::LargerIsFarther, &told);
            assert!(ground.fitted(), "{pitch} {roll}: {:?}", ground.fit);
            let c = correction(&ground);
            assert!((c.roll_deg + roll).abs() < 0.3, "{roll}: {c:?}");
            if c.pitch_observed() {
                assert!((c.pitch_deg + pitch).abs() < 0.5, "{pitch}: {c:?}");
            }
            assert!(c.not_observable.contains_key("altitude_scale"), "{c:?}");
            assert_eq!(c.altitude_scale, 1.0);
            let (lawn, raised) = (hazard_share(&mask, in_box, false), hazard_share(&mask, in_box, true));
            assert!(lawn < 0.01 && raised > 0.99, "{pitch} {roll}: lawn {lawn} box {raised}");
        }
    }

    #[test]
    fn inverse_relative_depth_finds_the_roll_alone() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[BOX], |_, _| 1.0);
        for (pitch, roll) in [(0.0, 3.0), (5.0, -3.0), (-5.0, 0.0)] {
            let told = off(&truth, pitch, roll, 1.0);
            let (ground, _, mask) = heights_of(&z, DepthConvention::LargerIsNearer, &told);
            assert!(ground.fitted(), "{pitch} {roll}: {:?}", ground.fit);
            let c = correction(&ground);
            assert!((c.roll_deg + roll).abs() < 0.3, "{roll}: {c:?}");
            assert!(
                !c.pitch_observed() && c.pitch_deg == 0.0 && c.pitch_sd_deg.is_none(),
                "{c:?}"
            );
            assert!(c.not_observable.contains_key("altitude_scale"), "{c:?}");
            let (lawn, raised) = (hazard_share(&mask, in_box, false), hazard_share(&mask, in_box, true));
            assert!(lawn < 0.01 && raised > 0.9, "{pitch} {roll}: lawn {lawn} box {raised}");
        }
    }

    #[test]
    fn a_tilted_frame_of_only_roof_is_still_weak() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[(0, 0, W, H, 1.2)], |_, _| 1.0);
        let (ground, _, _) = heights_of(&z, DepthConvention::Millimetres, &off(&truth, 3.0, 2.0, 1.0));
        assert!(!ground.fitted(), "{:?}", ground.fit);
        assert!(
            ground.fit.reason.as_deref().unwrap().contains("all roof"),
            "{:?}",
            ground.fit
        );
    }

    #[test]
    fn a_ground_tilted_beyond_the_prior_is_weak() {
        let truth = camera(4.0, 60.0);
        let z = z_depth(&truth.model(W, H), &[BOX], |_, _| 1.0);
        let mut told = off(&truth, 0.0, 5.0, 1.0);
        told.attitude_prior_deg = Some(2.0);
        let (ground, _, _) = heights_of(&z, DepthConvention::Millimetres, &told);
        assert!(!ground.fitted(), "{:?}", ground.fit);
        assert!(
            ground.fit.reason.as_deref().unwrap().contains("attitude_prior_deg"),
            "{:?}",
            ground.fit
        );
    }

    #[test]
    fn a_smooth_distortion_of_the_depth_is_followed_as_ground() {
        let cam = camera(4.0, 60.0);
        let wave =
            |u: f64, v: f64| 1.0 + 0.1 * (u / W as f64 * std::f64::consts::PI).sin() * (v / H as f64 * 2.0 - 1.0);
        let z = z_depth(&cam.model(W, H), &[BOX], wave);
        let (ground, _, mask) = heights_of(&z, DepthConvention::LargerIsFarther, &cam);
        assert!(ground.fitted(), "{:?}", ground.fit);
        let (lawn, raised) = (hazard_share(&mask, in_box, false), hazard_share(&mask, in_box, true));
        assert!(
            lawn < 0.02 && raised > 0.95,
            "lawn {lawn}, box {raised}: {:?}",
            ground.fit
        );
    }

    #[test]
    fn the_lowest_large_surface_is_the_ground_even_when_most_of_the_frame_is_raised() {
        let cam = camera(4.0, 70.0);
        let deck = (0, 0, 230, 180, 0.6);
        let z = z_depth(&cam.model(W, H), &[deck], |_, _| 1.0);
        let (ground, heights, _) = heights_of(&z, DepthConvention::LargerIsNearer, &cam);
        assert!(ground.fitted(), "{:?}", ground.fit);
        assert!(
            (at(&heights, 100, 90) - 0.6).abs() < 0.03,
            "deck {}",
            at(&heights, 100, 90)
        );
        assert!(at(&heights, 280, 90).abs() < 0.02, "lawn {}", at(&heights, 280, 90));
    }

    #[test]
    fn a_frame_that_is_all_roof_is_a_weak_fit_with_metric_depth() {
        let cam = camera(4.0, 90.0);
        let z = z_depth(&cam.model(W, H), &[(0, 0, W, H, 1.2)], |_, _| 1.0);
        let (ground, _, _) = heights_of(&z, DepthConvention::Millimetres, &cam);
        assert!(!ground.fitted());
        assert!(
            ground.fit.reason.as_deref().unwrap().contains("all roof"),
            "{:?}",
            ground.fit
        );
    }

    #[test]
    fn depth_in_the_wrong_convention_is_a_weak_fit_that_says_so() {
        let cam = camera(4.0, 60.0);
        let z = z_depth(&cam.model(W, H), &[BOX], |_, _| 1.0);
        let raw = encode(&z, DepthConvention::LargerIsFarther, true);
        let ground = fit_ground(&raw, DepthConvention::LargerIsNearer, &cam.model(W, H), cam.priors());
        assert!(!ground.fitted());
        assert!(
            ground.fit.reason.as_deref().unwrap().contains("depth_convention"),
            "{:?}",
            ground.fit
        );
    }

    #[test]
    fn a_camera_at_the_horizon_marks_the_sky_and_fits_the_ground_below() {
        let cam = camera(3.0, 15.0);
        let model = cam.model(W, H);
        let z = z_depth(&model, &[], |_, _| 1.0);
        let (ground, heights, mask) = heights_of(&z, DepthConvention::LargerIsFarther, &cam);
        assert!(ground.fitted(), "{:?}", ground.fit);
        assert!(at(&heights, 160, 0).is_nan(), "the top row looks above the horizon");
        assert!(at(&heights, 160, 170).abs() < 0.01);
        let sky = sky_mask(&model, W, H);
        assert!(sky.data()[160] == 1 && sky.data()[170 * W + 160] == 0);
        assert_eq!(mask.data()[160], 1);
    }

    #[test]
    fn no_readings_are_no_heights() {
        let cam = camera(4.0, 90.0);
        let model = cam.model(W, H);
        let mut raw = encode(&z_depth(&model, &[], |_, _| 1.0), DepthConvention::Millimetres, false);
        raw.data[10] = 0.0;
        let ground = fit_ground(&raw, DepthConvention::Millimetres, &model, cam.priors());
        let heights = height_map(&raw, &model, &ground);
        assert!(heights.data[10].is_nan() && heights.data[11].abs() < 0.01);
    }
}
