//! The pose found from the depth: corrections to the stated pitch, roll and
//! altitude that make the depth's lowest large surface a flat ground, fitted
//! jointly with the depth's scale and offset within the priors a client sets
//! on the camera.
//!
//! What the depth can tell depends on its convention. Metric z-depth gives
//! 3-D points: pitch, roll and altitude all follow from the ground plane.
//! Relative z-depth (`z = s·v + o`, `s` and `o` unknown) has no scale, so no
//! altitude, and shows the pitch only through the curvature of the ground's
//! depth along the frame: the fit says whether this frame pinned it.
//! Relative inverse depth of a flat ground (`1/z = s·v + o`) is affine in the
//! pixels at any pitch: only the roll shows.
//!
//! The fit is reweighted Gauss-Newton on heights above the ground: what stands
//! above the current ground is ignored and what lies below pulls with bounded
//! force (the ground is the lowest large surface), the tolerance narrowing
//! round by round. Each free pose parameter has a Gaussian prior of half its
//! bound. Standard deviations come from a block jackknife over a 4×4 grid of
//! the frame, so a depth that bends the ground differently across the frame
//! reads as uncertain, not as exact.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::options::DepthConvention;

/// A pixel within this of the fitted ground is on it (an inlier), metres.
pub(super) const INLIER_M: f64 = 0.05;
/// Reweighting rounds of the pose fit, and after which the tolerance narrows.
/// The first rounds weigh the seed's ground pixels alone, until the pose has settled on them.
const ROUNDS: usize = 10;
const SEEDED_ROUNDS: usize = 3;
const NARROW_FROM: usize = 5;
const NARROWING: f64 = 0.6;
/// The pose is fitted on every `THIN`-th sample of the ground fit's.
const THIN: usize = 3;
/// Blocks on a side of the jackknife's grid.
pub(super) const BLOCKS: usize = 4;
/// A correction whose standard deviation is above this is not determined by the
/// frame: the stated value is kept (degrees for pitch and roll, a fraction for altitude).
const OBSERVABLE_ATTITUDE_SD_DEG: f64 = 1.0;
const OBSERVABLE_ALTITUDE_SD: f64 = 0.03;
/// The smallest standard deviations reported: what the pixel grid and the depth's
/// quantisation leave uncertain even on exact depth (degrees, a fraction).
const MIN_ATTITUDE_SD_DEG: f64 = 0.1;
const MIN_ALTITUDE_SD: f64 = 0.005;
/// The smallest residual spread the data are weighed with, metres: exact synthetic
/// depth would otherwise make the priors meaningless and the fit stiff.
const MIN_RESIDUAL_M: f64 = 0.005;

/// How far a client lets the fit move its stated pose (`camera.attitude_prior_deg`,
/// `camera.altitude_prior`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePriors {
    /// Pitch and roll may be off by up to this, degrees.
    pub attitude_deg: f64,
    /// The altitude may be off by up to this fraction.
    pub altitude: f64,
}

/// What the ground fit found of the pose (`result.ground_fit.pose_correction`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PoseCorrection {
    /// Added to the stated `pitch_deg`: the pitch heights and metres were measured with.
    pub pitch_deg: f64,
    /// Added to the stated `roll_deg`.
    pub roll_deg: f64,
    /// The altitude found ÷ the altitude stated.
    pub altitude_scale: f64,
    /// Standard deviation of `pitch_deg`, when the depth determines it.
    pub pitch_sd_deg: Option<f64>,
    pub roll_sd_deg: Option<f64>,
    pub altitude_scale_sd: Option<f64>,
    /// The corrections the depth does not determine (kept at the stated value), each
    /// with the reason: keys `pitch_deg`, `roll_deg`, `altitude_scale`.
    pub not_observable: BTreeMap<String, String>,
}

impl PoseCorrection {
    /// No correction: the stated pose.
    pub fn none() -> Self {
        Self {
            pitch_deg: 0.0,
            roll_deg: 0.0,
            altitude_scale: 1.0,
            pitch_sd_deg: None,
            roll_sd_deg: None,
            altitude_scale_sd: None,
            not_observable: BTreeMap::new(),
        }
    }

    /// The stated pose kept whole, each correction named with `why`.
    pub fn kept(why: &str) -> Self {
        let mut kept = Self::none();
        for key in ["pitch_deg", "roll_deg", "altitude_scale"] {
            kept.not_observable.insert(key.to_string(), why.to_string());
        }
        kept
    }

    /// True when the pitch was found, not kept.
    pub fn pitch_observed(&self) -> bool {
        !self.not_observable.contains_key("pitch_deg")
    }
}

/// Depth values to z-depth in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(super) struct DepthScale {
    pub convention: DepthConvention,
    pub scale: f64,
    pub offset: f64,
}

impl DepthScale {
    /// The z-depth of value `v`; NaN for no reading, infinity beyond any distance.
    #[inline]
    pub fn z(&self, v: f64) -> f64 {
        match self.convention {
            DepthConvention::LargerIsFarther => self.scale * v + self.offset,
            DepthConvention::LargerIsNearer => {
                let inverse = self.scale * v + self.offset;
                if inverse > 0.0 {
                    1.0 / inverse
                } else {
                    f64::INFINITY
                }
            }
            DepthConvention::Millimetres if v > 0.0 => v * 0.001,
            DepthConvention::Millimetres => f64::NAN,
        }
    }

    /// The z-depth of `v` and its derivatives by scale and offset.
    #[inline]
    fn z_and_slopes(&self, v: f64) -> (f64, f64, f64) {
        match self.convention {
            DepthConvention::LargerIsFarther => (self.scale * v + self.offset, v, 1.0),
            DepthConvention::LargerIsNearer => {
                let z = self.z(v);
                (z, -v * z * z, -z * z)
            }
            DepthConvention::Millimetres => (self.z(v), 0.0, 0.0),
        }
    }
}

/// One pixel taking part in the fit.
#[derive(Debug, Clone, Copy)]
pub(super) struct Sample {
    /// Image coordinates scaled to about [-1, 1] (the ground surface's variables).
    pub x: f64,
    pub y: f64,
    /// The pixel's camera-frame ray `(a, b, 1)`, before the roll is taken out.
    pub a: f64,
    pub b: f64,
    pub value: f64,
    /// The downward component of the pixel's ray under the stated pose.
    pub down: f64,
    /// Its cell of the jackknife's `BLOCKS × BLOCKS` grid.
    pub block: u8,
}

/// A camera pose: pitch and roll in radians, the altitude in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Pose {
    pub pitch: f64,
    pub roll: f64,
    pub altitude_m: f64,
}

impl Pose {
    /// The pose's sines and cosines, once for all the rays seen with it.
    #[inline]
    pub fn rays(&self) -> Rays {
        let (sin_pitch, cos_pitch) = self.pitch.sin_cos();
        let (sin_roll, cos_roll) = self.roll.sin_cos();
        Rays {
            sin_pitch,
            cos_pitch,
            sin_roll,
            cos_roll,
            altitude_m: self.altitude_m,
        }
    }
}

/// A [`Pose`] ready to turn rays into heights.
#[derive(Debug, Clone, Copy)]
pub(super) struct Rays {
    sin_pitch: f64,
    cos_pitch: f64,
    sin_roll: f64,
    cos_roll: f64,
    altitude_m: f64,
}

impl Rays {
    /// The downward component of the ray `(a, b, 1)`, and its slopes by pitch and roll.
    #[inline]
    fn down_and_slopes(&self, a: f64, b: f64) -> (f64, f64, f64) {
        let (sp, cp, sr, cr) = (self.sin_pitch, self.cos_pitch, self.sin_roll, self.cos_roll);
        let (a_rolled, b_rolled) = (a * cr - b * sr, a * sr + b * cr);
        (sp + cp * b_rolled, cp - sp * b_rolled, cp * a_rolled)
    }

    /// The downward component of the ray `(a, b, 1)`.
    #[inline]
    pub fn down(&self, a: f64, b: f64) -> f64 {
        self.down_and_slopes(a, b).0
    }
}

/// How much a sample weighs on the ground at residual height `r` over it, with
/// tolerance `tolerance`: blind to what stands more than the tolerance above, full
/// weight near and below, bounded pull from far below.
#[inline]
pub(super) fn ground_weight(r: f64, tolerance: f64) -> f64 {
    if r >= 0.0 {
        let q = r / tolerance;
        if q < 1.0 {
            (1.0 - q * q).powi(2)
        } else {
            0.0
        }
    } else if -r < tolerance {
        1.0
    } else {
        tolerance / -r
    }
}

/// The parameters of the fit, in order: depth scale, depth offset, pitch, roll, log altitude.
const PARAMS: usize = 5;
const SCALE: usize = 0;
const OFFSET: usize = 1;
const PITCH: usize = 2;
const ROLL: usize = 3;
const ALTITUDE: usize = 4;

/// What the pose fit found.
#[derive(Debug, Clone)]
pub(super) struct PoseFit {
    pub depth: DepthScale,
    pub pose: Pose,
    pub correction: PoseCorrection,
    /// The samples within the inlier band of the ground found.
    pub on_ground: Vec<bool>,
    /// Why the pose found is outside the priors, when it is.
    pub outside_priors: Option<String>,
}

/// The pose and depth scale that make the most of `samples` a flat ground,
/// starting from the stated pose and the depth scale `seed` found under it (with
/// the samples it put on the ground, `seed_ground`). `offset_free`: the depth's
/// offset is taken as 0 (seen from straight above, flat ground tells none).
pub(super) fn fit_pose(
    samples: &[Sample],
    seed: DepthScale,
    seed_ground: &[bool],
    stated: Pose,
    priors: PosePriors,
    offset_free: bool,
) -> PoseFit {
    let relative = seed.convention != DepthConvention::Millimetres;
    let mut free = [relative, relative && !offset_free, true, true, !relative];
    let mut not_observable = BTreeMap::new();
    if relative {
        not_observable.insert(
            "altitude_scale".to_string(),
            "relative depth has no scale: its scale takes up the altitude's".to_string(),
        );
    }
    if seed.convention == DepthConvention::LargerIsNearer {
        free[PITCH] = false;
        not_observable.insert(
            "pitch_deg".to_string(),
            "relative inverse depth of a flat ground is affine in the pixels at any pitch: only the roll shows"
                .to_string(),
        );
    }
    // A third of the samples pins the pose as well as all of them, at a third of the work.
    let thin: Vec<Sample> = samples.iter().step_by(THIN).copied().collect();
    let thin_ground: Vec<bool> = seed_ground.iter().step_by(THIN).copied().collect();
    let seed_ground = thin_ground.as_slice();
    let solver = Solver {
        samples: &thin,
        stated,
        priors,
    };
    let mut found = solver.solve(seed, seed_ground, free);
    let mut spread = solver.spread(&found, free);
    // A correction the frame does not pin is kept at the stated value, and the rest fitted again.
    let limits = [
        (PITCH, "pitch_deg", OBSERVABLE_ATTITUDE_SD_DEG.to_radians()),
        (ROLL, "roll_deg", OBSERVABLE_ATTITUDE_SD_DEG.to_radians()),
        (ALTITUDE, "altitude_scale", OBSERVABLE_ALTITUDE_SD),
    ];
    let mut refit = false;
    for (index, key, limit) in limits {
        if free[index] && spread[index] > limit {
            free[index] = false;
            refit = true;
            let sd = match index {
                ALTITUDE => format!("{:.3}", spread[index]),
                _ => format!("{:.1}°", spread[index].to_degrees()),
            };
            not_observable.insert(
                key.to_string(),
                format!("this frame's depth does not pin it (standard deviation {sd}): the stated value was kept"),
            );
        }
    }
    if refit {
        found = solver.solve(seed, seed_ground, free);
        spread = solver.spread(&found, free);
    }
    let delta_pitch = found.pose.pitch - stated.pitch;
    let delta_roll = found.pose.roll - stated.roll;
    let altitude_scale = found.pose.altitude_m / stated.altitude_m;
    // A tenth of a degree and a percent over the bounds are within the fit's own precision.
    let bound = (priors.attitude_deg + 0.1).to_radians();
    let outside_priors = if delta_pitch.abs() > bound || delta_roll.abs() > bound {
        Some(format!(
            "the ground the depth shows is tilted {:.1}° in pitch and {:.1}° in roll from the stated pose, beyond \
             the camera's attitude_prior_deg of {}°",
            delta_pitch.to_degrees(),
            delta_roll.to_degrees(),
            priors.attitude_deg
        ))
    } else if (altitude_scale - 1.0).abs() > priors.altitude + 0.01 {
        Some(format!(
            "the ground the depth shows lies {:.2} m below the camera, {:.0}% off the stated {} m, beyond the \
             camera's altitude_prior of {}: the frame may show no ground (all roof)",
            found.pose.altitude_m,
            (altitude_scale - 1.0).abs() * 100.0,
            stated.altitude_m,
            priors.altitude
        ))
    } else {
        None
    };
    let sd = |index: usize, unit: f64| free[index].then(|| spread[index] * unit);
    PoseFit {
        depth: found.depth,
        pose: found.pose,
        correction: PoseCorrection {
            pitch_deg: delta_pitch.to_degrees(),
            roll_deg: delta_roll.to_degrees(),
            altitude_scale,
            pitch_sd_deg: sd(PITCH, 1f64.to_degrees()),
            roll_sd_deg: sd(ROLL, 1f64.to_degrees()),
            // The fit's parameter is the altitude's logarithm.
            altitude_scale_sd: sd(ALTITUDE, altitude_scale),
            not_observable,
        },
        on_ground: Solver::on_ground(samples, &found),
        outside_priors,
    }
}

/// The rounds of one solve: the first tolerance, how many rounds, how many of them
/// weigh the seed's ground alone.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    tolerance: f64,
    rounds: usize,
    seeded: usize,
}

/// A quadrant's fit again, from the whole frame's solution: a few rounds at the
/// inlier band settle it.
const REFIT: Schedule = Schedule {
    tolerance: 2.0 * INLIER_M,
    rounds: 3,
    seeded: 0,
};

/// One solution of the fit.
struct Found {
    depth: DepthScale,
    pose: Pose,
    on_ground: Vec<bool>,
    /// The last round's tolerance and residual spread.
    tolerance: f64,
    sigma: f64,
}

struct Solver<'a> {
    samples: &'a [Sample],
    stated: Pose,
    priors: PosePriors,
}

/// The normal equations of one pass: `Σ w·J·Jᵀ`, `Σ w·J·r`, per block too.
#[derive(Clone, Copy, Default)]
struct Normal {
    matrix: [[f64; PARAMS]; PARAMS],
    gradient: [f64; PARAMS],
    weight: f64,
    squares: f64,
}

impl Normal {
    #[inline]
    fn add(&mut self, w: f64, r: f64, j: &[f64; PARAMS]) {
        for (row, &ji) in self.matrix.iter_mut().zip(j) {
            let wj = w * ji;
            for (cell, &jk) in row.iter_mut().zip(j) {
                *cell += wj * jk;
            }
        }
        for (g, &ji) in self.gradient.iter_mut().zip(j) {
            *g += w * ji * r;
        }
        self.weight += w;
        self.squares += w * r * r;
    }
}

impl Solver<'_> {
    /// The height over the flat ground of `pose` of sample `s` and its slopes by the parameters.
    #[inline]
    fn residual(s: &Sample, depth: &DepthScale, pose: &Rays) -> Option<(f64, [f64; PARAMS])> {
        let (z, z_by_scale, z_by_offset) = depth.z_and_slopes(s.value);
        let (down, down_by_pitch, down_by_roll) = pose.down_and_slopes(s.a, s.b);
        if !z.is_finite() || down <= 0.0 {
            return None;
        }
        let h = pose.altitude_m - z * down;
        Some((
            h,
            [
                -down * z_by_scale,
                -down * z_by_offset,
                -z * down_by_pitch,
                -z * down_by_roll,
                pose.altitude_m,
            ],
        ))
    }

    /// `pose` brought within half as much again as the priors' bounds: a search that
    /// goes past them has found no pose the priors allow (and far past them, relative
    /// depth has degenerate fits, such as every pixel at one depth).
    fn bounded(&self, pose: Pose) -> Pose {
        let attitude = 1.5 * self.priors.attitude_deg.max(0.5).to_radians();
        let altitude = 1.5 * self.priors.altitude.max(0.01);
        let stated = self.stated;
        Pose {
            pitch: pose.pitch.clamp(stated.pitch - attitude, stated.pitch + attitude),
            roll: pose.roll.clamp(stated.roll - attitude, stated.roll + attitude),
            altitude_m: pose.altitude_m.clamp(
                stated.altitude_m * (1.0 - altitude).max(0.05),
                stated.altitude_m * (1.0 + altitude),
            ),
        }
    }

    /// The prior's precision of each parameter (none on the depth's scale and offset).
    fn prior_precision(&self) -> [f64; PARAMS] {
        let attitude = (self.priors.attitude_deg.to_radians() / 2.0).max(1e-4);
        let altitude = ((1.0 + self.priors.altitude).ln() / 2.0).max(1e-4);
        [0.0, 0.0, attitude.powi(-2), attitude.powi(-2), altitude.powi(-2)]
    }

    /// The prior's pull: how far each pose parameter is from the stated pose.
    fn departure(&self, pose: &Pose) -> [f64; PARAMS] {
        [
            0.0,
            0.0,
            pose.pitch - self.stated.pitch,
            pose.roll - self.stated.roll,
            (pose.altitude_m / self.stated.altitude_m).ln(),
        ]
    }

    /// The weighted squares and the prior's penalty of `depth`, `pose` under `weights`
    /// (the weights of the round, one per sample, 0 for those left out).
    fn cost(&self, depth: &DepthScale, pose: &Pose, weights: &[f64], variance: f64) -> f64 {
        let rays = pose.rays();
        let data: f64 = self
            .samples
            .iter()
            .zip(weights)
            .filter(|(_, &w)| w > 0.0)
            .map(|(s, &w)| match Self::residual(s, depth, &rays) {
                Some((r, _)) => w * r * r,
                None => w * variance * 100.0,
            })
            .sum();
        let precision = self.prior_precision();
        let departure = self.departure(pose);
        data / variance + (0..PARAMS).map(|i| precision[i] * departure[i].powi(2)).sum::<f64>()
    }

    /// Reweighted Levenberg-Marquardt from the stated pose and the seed's depth scale:
    /// each round weighs the samples by their height over the current ground, then takes
    /// the damped Gauss-Newton step that lowers the cost under those weights.
    fn solve(&self, seed: DepthScale, seed_ground: &[bool], free: [bool; PARAMS]) -> Found {
        let schedule = Schedule {
            tolerance: (0.04 * self.stated.altitude_m).max(0.1),
            rounds: ROUNDS,
            seeded: SEEDED_ROUNDS,
        };
        self.solve_from(seed, self.stated, seed_ground, free, None, schedule)
    }

    /// [`Solver::solve`] from `start`, leaving out the samples of quadrant `skip`.
    fn solve_from(
        &self,
        seed: DepthScale,
        start: Pose,
        seed_ground: &[bool],
        free: [bool; PARAMS],
        skip: Option<u8>,
        schedule: Schedule,
    ) -> Found {
        let mut depth = seed;
        let mut pose = start;
        let mut tolerance = schedule.tolerance;
        let mut sigma = tolerance;
        let mut damping = 1e-3;
        let precision = self.prior_precision();
        let mut weights = vec![0.0; self.samples.len()];
        for round in 0..schedule.rounds {
            let mut normal = Normal::default();
            let rays = pose.rays();
            for ((s, &seeded), weight) in self.samples.iter().zip(seed_ground).zip(weights.iter_mut()) {
                *weight = 0.0;
                if skip == Some(quadrant(s.block)) {
                    continue;
                }
                let Some((r, j)) = Self::residual(s, &depth, &rays) else {
                    continue;
                };
                let w = if round < schedule.seeded {
                    f64::from(u8::from(seeded))
                } else {
                    ground_weight(r, tolerance)
                };
                if w > 0.0 {
                    *weight = w;
                    normal.add(w, r, &j);
                }
            }
            if normal.weight == 0.0 {
                break;
            }
            sigma = (normal.squares / normal.weight).sqrt().max(MIN_RESIDUAL_M);
            let variance = sigma * sigma;
            let departure = self.departure(&pose);
            let system = system_of(&normal.matrix, variance, &precision, free);
            let mut rhs = [0.0; PARAMS];
            for i in (0..PARAMS).filter(|&i| free[i]) {
                rhs[i] = -normal.gradient[i] / variance - precision[i] * departure[i];
            }
            let before = self.cost(&depth, &pose, &weights, variance);
            for _ in 0..8 {
                let mut damped = system;
                for (i, row) in damped.iter_mut().enumerate() {
                    row[i] *= 1.0 + damping;
                }
                let Some(step) = solve_scaled(damped, rhs) else {
                    break;
                };
                let (next_depth, next_pose) = apply(depth, pose, &step);
                let next_pose = self.bounded(next_pose);
                let valid = !free[SCALE] || next_depth.scale > 0.0;
                if valid && self.cost(&next_depth, &next_pose, &weights, variance) <= before {
                    (depth, pose) = (next_depth, next_pose);
                    damping = (damping / 10.0).max(1e-6);
                    break;
                }
                damping *= 10.0;
            }
            if round >= NARROW_FROM.min(schedule.seeded + 2) {
                tolerance = (tolerance * NARROWING).max(INLIER_M);
            }
        }
        let mut found = Found {
            depth,
            pose,
            on_ground: Vec::new(),
            tolerance,
            sigma,
        };
        found.on_ground = Self::on_ground(self.samples, &found);
        found
    }

    /// Which of `samples` lie within the last round's tolerance of the ground `found`.
    fn on_ground(samples: &[Sample], found: &Found) -> Vec<bool> {
        let rays = found.pose.rays();
        samples
            .iter()
            .map(|s| Self::residual(s, &found.depth, &rays).is_some_and(|(r, _)| r.abs() <= found.tolerance))
            .collect()
    }

    /// Standard deviation of each parameter of `found`: the larger of the block
    /// jackknife's and the least-squares one, at the last round's weights.
    fn spread(&self, found: &Found, free: [bool; PARAMS]) -> [f64; PARAMS] {
        let mut blocks = [Normal::default(); BLOCKS * BLOCKS];
        let mut total = Normal::default();
        let rays = found.pose.rays();
        for s in self.samples {
            let Some((r, j)) = Self::residual(s, &found.depth, &rays) else {
                continue;
            };
            let w = ground_weight(r, found.tolerance);
            if w > 0.0 {
                blocks[usize::from(s.block)].add(w, r, &j);
                total.add(w, r, &j);
            }
        }
        let variance = found.sigma * found.sigma;
        let precision = self.prior_precision();
        // The system without block `skip` (none: all), with the prior.
        let system_without = |skip: Option<&Normal>| {
            let mut matrix = total.matrix;
            if let Some(block) = skip {
                for (row, block_row) in matrix.iter_mut().zip(&block.matrix) {
                    for (cell, b) in row.iter_mut().zip(block_row) {
                        *cell -= b;
                    }
                }
            }
            system_of(&matrix, variance, &precision, free)
        };
        let mut out = [f64::INFINITY; PARAMS];
        let Some(covariance) = invert(system_without(None)) else {
            return out;
        };
        // One Gauss-Newton step from the whole frame's solution with a block left out.
        let mut estimates = Vec::with_capacity(blocks.len());
        for block in blocks.iter().filter(|b| b.weight > 0.0) {
            let mut rhs = [0.0; PARAMS];
            for i in (0..PARAMS).filter(|&i| free[i]) {
                rhs[i] = block.gradient[i] / variance;
            }
            if let Some(step) = solve_scaled(system_without(Some(block)), rhs) {
                estimates.push(step);
            }
        }
        // The fit again without each quadrant in turn, from the whole frame's solution: a
        // depth that bends the ground (not a tilt) gives each quadrant another pose.
        let quadrants: Vec<[f64; PARAMS]> = (0..4u8)
            .filter_map(|q| {
                let kept = self.samples.iter().filter(|s| quadrant(s.block) != q).count();
                (kept * 2 >= self.samples.len()).then(|| {
                    let again = self.solve_from(found.depth, found.pose, &found.on_ground, free, Some(q), REFIT);
                    let step = |a: f64, b: f64| a - b;
                    [
                        step(again.depth.scale, found.depth.scale),
                        step(again.depth.offset, found.depth.offset),
                        step(again.pose.pitch, found.pose.pitch),
                        step(again.pose.roll, found.pose.roll),
                        (again.pose.altitude_m / found.pose.altitude_m).ln(),
                    ]
                })
            })
            .collect();
        let jackknife_sd = |estimates: &[[f64; PARAMS]], i: usize, least: f64| {
            let n = estimates.len() as f64;
            if n >= least {
                let mean = estimates.iter().map(|e| e[i]).sum::<f64>() / n;
                ((n - 1.0) / n * estimates.iter().map(|e| (e[i] - mean).powi(2)).sum::<f64>()).sqrt()
            } else {
                f64::INFINITY
            }
        };
        for i in 0..PARAMS {
            let analytic = covariance[i][i].max(0.0).sqrt();
            let jackknife = jackknife_sd(&estimates, i, 4.0).max(jackknife_sd(&quadrants, i, 3.0));
            let floor = match i {
                PITCH | ROLL => MIN_ATTITUDE_SD_DEG.to_radians(),
                ALTITUDE => MIN_ALTITUDE_SD,
                _ => 0.0,
            };
            out[i] = analytic.max(jackknife).max(floor);
        }
        out
    }
}

/// The quadrant of the frame a jackknife block lies in (blocks are numbered column-major).
fn quadrant(block: u8) -> u8 {
    let blocks = BLOCKS as u8;
    let (column, row) = (block / blocks, block % blocks);
    (column * 2 / blocks) * 2 + row * 2 / blocks
}

/// The normal system of the free parameters: the data's `matrix` over their `variance`,
/// the prior's `precision` on the diagonal; a fixed parameter's row is the identity.
fn system_of(
    matrix: &[[f64; PARAMS]; PARAMS],
    variance: f64,
    precision: &[f64; PARAMS],
    free: [bool; PARAMS],
) -> [[f64; PARAMS]; PARAMS] {
    let mut system = [[0.0; PARAMS]; PARAMS];
    for i in 0..PARAMS {
        if !free[i] {
            system[i][i] = 1.0;
            continue;
        }
        for k in (0..PARAMS).filter(|&k| free[k]) {
            system[i][k] = matrix[i][k] / variance;
        }
        system[i][i] += precision[i];
    }
    system
}

/// The depth scale and pose after `step`.
fn apply(depth: DepthScale, pose: Pose, step: &[f64; PARAMS]) -> (DepthScale, Pose) {
    (
        DepthScale {
            scale: depth.scale + step[SCALE],
            offset: depth.offset + step[OFFSET],
            ..depth
        },
        Pose {
            pitch: pose.pitch + step[PITCH],
            roll: pose.roll + step[ROLL],
            altitude_m: pose.altitude_m * step[ALTITUDE].exp(),
        },
    )
}

/// Solves `a·x = b` with the system scaled to a unit diagonal first (the depth's scale
/// and the angles differ by orders of magnitude).
fn solve_scaled(a: [[f64; PARAMS]; PARAMS], b: [f64; PARAMS]) -> Option<[f64; PARAMS]> {
    let d: Vec<f64> = (0..PARAMS).map(|i| a[i][i].abs().sqrt().max(1e-300)).collect();
    let mut scaled = a;
    let mut rhs = b;
    for i in 0..PARAMS {
        for k in 0..PARAMS {
            scaled[i][k] /= d[i] * d[k];
        }
        rhs[i] /= d[i];
    }
    let x = super::linear::solve(scaled, rhs)?;
    let mut out = [0.0; PARAMS];
    for i in 0..PARAMS {
        out[i] = x[i] / d[i];
    }
    Some(out)
}

/// The inverse of a symmetric positive system, by columns.
fn invert(a: [[f64; PARAMS]; PARAMS]) -> Option<[[f64; PARAMS]; PARAMS]> {
    let mut out = [[0.0; PARAMS]; PARAMS];
    for col in 0..PARAMS {
        let mut unit = [0.0; PARAMS];
        unit[col] = 1.0;
        let x = solve_scaled(a, unit)?;
        for (row, value) in out.iter_mut().zip(x) {
            row[col] = value;
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ground_weight_is_blind_above_and_bounded_below() {
        assert_eq!(ground_weight(0.0, 0.1), 1.0);
        assert!(ground_weight(0.05, 0.1) > 0.0 && ground_weight(0.05, 0.1) < 1.0);
        assert_eq!(ground_weight(0.2, 0.1), 0.0);
        assert_eq!(ground_weight(-0.05, 0.1), 1.0);
        assert!((ground_weight(-1.0, 0.1) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn each_quadrant_holds_four_blocks() {
        let mut counts = [0; 4];
        for block in 0..(BLOCKS * BLOCKS) as u8 {
            counts[usize::from(quadrant(block))] += 1;
        }
        assert_eq!(counts, [4; 4]);
        // Column-major: block 1 is below block 0, in the same (top-left) quadrant.
        assert_eq!((quadrant(0), quadrant(1), quadrant(2), quadrant(8)), (0, 0, 1, 2));
    }

    #[test]
    fn a_fixed_parameter_keeps_an_identity_row_and_no_prior() {
        let matrix = [[2.0; PARAMS]; PARAMS];
        let precision = [0.0, 0.0, 5.0, 5.0, 5.0];
        let free = [true, true, true, false, false];
        let system = system_of(&matrix, 2.0, &precision, free);
        assert_eq!(system[0], [1.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(system[2][2], 6.0);
        assert_eq!(system[3], [0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(system[4][4], 1.0);
    }

    #[test]
    fn a_kept_pose_names_every_correction() {
        let kept = PoseCorrection::kept("why");
        assert_eq!(kept.not_observable.len(), 3);
        assert!(!kept.pitch_observed());
        assert_eq!((kept.pitch_deg, kept.altitude_scale), (0.0, 1.0));
    }
}
