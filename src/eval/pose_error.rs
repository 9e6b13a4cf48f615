//! The pose a run is told, made wrong on purpose (`seesay eval --pose-error`),
//! and how well the run found the true one: its zones against where they truly
//! are, its corrections and their standard deviations against the errors made.

use std::str::FromStr;

use serde::Serialize;

use crate::pipeline::camera::{Camera, CameraModel};
use crate::pipeline::result::{RunResult, WarningCode};

/// An error added to the true pose of every batch before a run is told it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseError {
    /// The stated altitude ÷ the true one.
    pub altitude_scale: f64,
    /// Added to the true pitch and roll, degrees.
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

impl FromStr for PoseError {
    type Err = String;

    /// `altitude=1.15,pitch=4,roll=-2`; each key optional.
    fn from_str(text: &str) -> Result<Self, String> {
        let mut error = PoseError {
            altitude_scale: 1.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        };
        for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("{part:?} is not KEY=VALUE (keys: altitude, pitch, roll)"))?;
            let value: f64 = value
                .trim()
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| format!("{key}: {value:?} is not a number"))?;
            match key.trim() {
                "altitude" if value > 0.0 => error.altitude_scale = value,
                "altitude" => return Err(format!("altitude is a factor > 0, got {value}")),
                "pitch" => error.pitch_deg = value,
                "roll" => error.roll_deg = value,
                other => return Err(format!("unknown key {other:?} (keys: altitude, pitch, roll)")),
            }
        }
        Ok(error)
    }
}

impl PoseError {
    /// What a run is told of a camera whose true pose is `truth`.
    pub fn stated(&self, truth: &Camera) -> Camera {
        Camera {
            altitude_m: truth.altitude_m * self.altitude_scale,
            pitch_deg: (truth.pitch_deg + self.pitch_deg).clamp(1.0, 90.0),
            roll_deg: (truth.roll_deg + self.roll_deg).clamp(-45.0, 45.0),
            ..truth.clone()
        }
    }
}

/// How one run found the pose of one batch.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseFigures {
    /// Each zone's ground centre against where its pixel truly is, metres (the true point
    /// scaled by the run's altitude ÷ the true one: relative depth has no scale).
    pub zone_errors_m: Vec<f64>,
    /// The ground fit was weak.
    pub weak: bool,
    /// The run warned that the pitch was not found.
    pub uncertain: bool,
    /// `(found − true, sd)` of each correction the run reported: pitch and roll in
    /// degrees, the altitude's scale as a fraction.
    pub pitch: Option<(f64, Option<f64>)>,
    pub roll: Option<(f64, Option<f64>)>,
    pub altitude: Option<(f64, Option<f64>)>,
}

impl PoseFigures {
    /// The figures of `result`, a run told `stated` of a frame truly seen by `truth`.
    pub fn of_run(result: &RunResult, stated: &Camera, truth: &Camera, (width, height): (usize, usize)) -> Self {
        let correction = result.ground_fit.as_ref().and_then(|f| f.pose_correction.clone());
        let scale = run_altitude_m(result, stated) / truth.altitude_m;
        let true_model = truth.model(width, height);
        let zone_errors_m = result
            .zones
            .iter()
            .filter_map(|z| {
                let claimed = z.ground.as_ref()?;
                let at = true_model.ground_point(z.cx, z.cy)?;
                Some((claimed.right_m - at.right_m * scale).hypot(claimed.forward_m - at.forward_m * scale))
            })
            .collect();
        let against = |found: f64, sd: Option<f64>, truth: f64| Some((found - truth, sd));
        Self {
            zone_errors_m,
            weak: result.warnings.iter().any(|w| w.code == WarningCode::GroundFitWeak),
            uncertain: result.warnings.iter().any(|w| w.code == WarningCode::PoseUncertain),
            pitch: correction
                .as_ref()
                .filter(|c| c.pitch_observed())
                .and_then(|c| against(c.pitch_deg, c.pitch_sd_deg, truth.pitch_deg - stated.pitch_deg)),
            roll: correction
                .as_ref()
                .filter(|c| !c.not_observable.contains_key("roll_deg"))
                .and_then(|c| against(c.roll_deg, c.roll_sd_deg, truth.roll_deg - stated.roll_deg)),
            altitude: correction
                .as_ref()
                .filter(|c| !c.not_observable.contains_key("altitude_scale"))
                .and_then(|c| {
                    against(
                        c.altitude_scale,
                        c.altitude_scale_sd,
                        truth.altitude_m / stated.altitude_m,
                    )
                }),
        }
    }
}

/// The altitude a run told `stated` measured its metres with: the stated one, scaled by
/// what its ground fit found.
pub fn run_altitude_m(result: &RunResult, stated: &Camera) -> f64 {
    let correction = result.ground_fit.as_ref().and_then(|f| f.pose_correction.as_ref());
    stated.altitude_m * correction.map_or(1.0, |c| c.altitude_scale)
}

/// The true footprint of a zone for the ground truth: the disk at where its pixel truly
/// is, its radius scaled as the run's metres are (see [`PoseFigures::zone_errors_m`]).
pub fn true_disk(
    truth: &CameraModel,
    cx: f64,
    cy: f64,
    radius_m: f64,
    run_altitude_m: f64,
) -> Option<(crate::pipeline::camera::GroundPoint, f64)> {
    let at = truth.ground_point(cx, cy)?;
    Some((at, radius_m * truth.altitude_m / run_altitude_m))
}

/// The pose figures of a method over every batch (`metrics.json`'s `pose`).
#[derive(Debug, Clone, Serialize)]
pub struct PoseSummary {
    /// The error every run was told.
    pub error: PoseError,
    pub batches: usize,
    pub weak_fits: usize,
    pub pose_uncertain: usize,
    /// Zones with a ground position, the mean and largest distance from where they truly are.
    pub zones: usize,
    pub zone_error_mean_m: Option<f64>,
    pub zone_error_max_m: Option<f64>,
    /// Per correction: how many runs found it, the mean and largest |found − true|, and
    /// the share of those with a standard deviation whose error lies within two of them.
    pub pitch: Option<CorrectionSummary>,
    pub roll: Option<CorrectionSummary>,
    pub altitude_scale: Option<CorrectionSummary>,
}

/// How one correction was found over the batches.
#[derive(Debug, Clone, Serialize)]
pub struct CorrectionSummary {
    pub found: usize,
    pub error_mean: f64,
    pub error_max: f64,
    pub within_two_sd: Option<f64>,
    pub sd_mean: Option<f64>,
}

fn correction_summary(values: impl Iterator<Item = (f64, Option<f64>)>) -> Option<CorrectionSummary> {
    let values: Vec<(f64, Option<f64>)> = values.collect();
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let with_sd: Vec<(f64, f64)> = values.iter().filter_map(|&(e, sd)| Some((e, sd?))).collect();
    Some(CorrectionSummary {
        found: values.len(),
        error_mean: values.iter().map(|(e, _)| e.abs()).sum::<f64>() / n,
        error_max: values.iter().map(|(e, _)| e.abs()).fold(0.0, f64::max),
        within_two_sd: (!with_sd.is_empty())
            .then(|| with_sd.iter().filter(|(e, sd)| e.abs() <= 2.0 * sd).count() as f64 / with_sd.len() as f64),
        sd_mean: (!with_sd.is_empty()).then(|| with_sd.iter().map(|(_, sd)| sd).sum::<f64>() / with_sd.len() as f64),
    })
}

impl PoseSummary {
    pub fn of(error: PoseError, frames: &[&PoseFigures]) -> Self {
        let errors: Vec<f64> = frames.iter().flat_map(|f| f.zone_errors_m.iter().copied()).collect();
        Self {
            error,
            batches: frames.len(),
            weak_fits: frames.iter().filter(|f| f.weak).count(),
            pose_uncertain: frames.iter().filter(|f| f.uncertain).count(),
            zones: errors.len(),
            zone_error_mean_m: (!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64),
            zone_error_max_m: errors.iter().copied().reduce(f64::max),
            pitch: correction_summary(frames.iter().filter_map(|f| f.pitch)),
            roll: correction_summary(frames.iter().filter_map(|f| f.roll)),
            altitude_scale: correction_summary(frames.iter().filter_map(|f| f.altitude)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_errors_parse_by_key_and_refuse_the_rest() {
        let e: PoseError = "altitude=1.15, pitch=4,roll=-2".parse().unwrap();
        assert_eq!((e.altitude_scale, e.pitch_deg, e.roll_deg), (1.15, 4.0, -2.0));
        assert_eq!("pitch=5".parse::<PoseError>().unwrap().altitude_scale, 1.0);
        assert!("yaw=3".parse::<PoseError>().unwrap_err().contains("unknown key"));
        assert!("altitude=0".parse::<PoseError>().is_err());
        assert!("pitch".parse::<PoseError>().is_err());
    }

    #[test]
    fn two_standard_deviations_are_counted_where_given() {
        let s = correction_summary([(1.0, Some(1.0)), (3.0, Some(1.0)), (0.5, None)].into_iter()).unwrap();
        assert_eq!(s.found, 3);
        assert_eq!(s.within_two_sd, Some(0.5));
        assert_eq!(s.error_max, 3.0);
    }
}
