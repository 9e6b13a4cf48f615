//! Elevation hazards, with a camera: the decision frame's depth tied to the
//! ground the pose predicts, heights above it, and what stands too high or
//! lies too deep. A weak fit is said and skipped; the sky stays unsafe.

use std::sync::Arc;

use crate::pipeline::camera::Camera;
use crate::pipeline::elevation::{self, Ground, GroundFit};
use crate::pipeline::options::{DepthConvention, ElevationParams};
use crate::pipeline::pose::PoseCorrection;
use crate::pipeline::result::WarningCode;
use crate::pipeline::{Mask, Plane};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// What the elevation step found.
pub struct Elevation {
    /// Elevation hazards and the pixels at or above the horizon (only those when the fit is weak).
    pub unsafe_mask: Arc<Mask>,
    /// What heights above the ground are measured from; none when the fit is weak.
    pub heights: Option<HeightSource>,
    pub fit: GroundFit,
    /// The camera with the pose found (the stated one when the fit is weak): every metre
    /// of the run is measured with it.
    pub camera: Camera,
}

/// The depth and the ground that give every pixel's height: the `height_map`
/// picture measures them again when it is drawn, so the run never stores one.
#[derive(Clone)]
pub struct HeightSource {
    pub raw: Arc<Plane>,
    pub camera: Camera,
    pub ground: Ground,
    pub params: ElevationParams,
}

impl HeightSource {
    /// Height above the ground per pixel, metres.
    pub fn heights(&self) -> Plane {
        elevation::height_map(
            &self.raw,
            &self.camera.model(self.raw.width, self.raw.height),
            &self.ground,
        )
    }
}

/// The elevation step on the decision frame's depth `raw`, read in `convention`.
pub async fn hazards(
    runner: &Runner,
    raw: Arc<Plane>,
    convention: DepthConvention,
    camera: Camera,
    params: ElevationParams,
    run: &mut RunState<'_>,
) -> Result<Elevation, RunError> {
    let size = (raw.width, raw.height);
    let work = move || {
        let stated = camera.model(raw.width, raw.height);
        let ground = elevation::fit_ground(&raw, convention, &stated, camera.priors());
        if ground.fitted() {
            let corrected = ground.corrected(&camera);
            let model = corrected.model(raw.width, raw.height);
            let unsafe_mask = elevation::elevation_hazards(&raw, &model, &ground, &params);
            Elevation {
                unsafe_mask: Arc::new(unsafe_mask),
                fit: ground.fit.clone(),
                camera: corrected.clone(),
                heights: Some(HeightSource {
                    raw,
                    camera: corrected,
                    ground,
                    params,
                }),
            }
        } else {
            Elevation {
                unsafe_mask: Arc::new(elevation::sky_mask(&stated, raw.width, raw.height)),
                heights: None,
                fit: ground.fit,
                camera,
            }
        }
    };
    let found = run.timed(Stage::Elevation, runner.cpu(work)).await?;
    if let Some(reason) = &found.fit.reason {
        run.warn(
            WarningCode::GroundFitWeak,
            format!("elevation hazards were skipped: {reason}; only depth gradients judged the ground"),
        );
    }
    if let Some(uncertain) = found
        .fit
        .pose_correction
        .as_ref()
        .and_then(|c| pose_uncertain(&found.camera, c, size))
    {
        run.warn(WarningCode::PoseUncertain, uncertain);
    }
    Ok(found)
}

/// What a pitch the depth could not pin means for the answer's metres: how far the
/// ground point at the frame's centre and at its bottom moves with the pitch at the
/// bounds of the camera's prior.
fn pose_uncertain(camera: &Camera, correction: &PoseCorrection, (width, height): (usize, usize)) -> Option<String> {
    let reason = correction.not_observable.get("pitch_deg")?;
    let stated = camera.model(width, height);
    let bound = camera.priors().attitude_deg;
    let moved = |u: f64, v: f64| -> Option<f64> {
        let at = stated.ground_point(u, v)?;
        [-bound, bound]
            .iter()
            .filter_map(|delta| {
                let tilted = Camera {
                    pitch_deg: camera.pitch_deg + delta,
                    ..camera.clone()
                };
                let p = tilted.model(width, height).ground_point(u, v)?;
                Some((p.right_m - at.right_m).hypot(p.forward_m - at.forward_m))
            })
            .reduce(f64::max)
    };
    let centre = moved(stated.cx, stated.cy);
    let bottom = moved(stated.cx, height as f64 - 1.0);
    let how_far = match (bottom, centre) {
        (Some(bottom), Some(centre)) => {
            format!("by up to {bottom:.2} m at the bottom of the frame and {centre:.2} m at its centre")
        }
        (Some(bottom), None) => format!("by up to {bottom:.2} m at the bottom of the frame, more beyond"),
        _ => "by metres".to_string(),
    };
    Some(format!(
        "the pitch was not found from the depth ({reason}); with the stated pitch off by the camera's \
         attitude_prior_deg of {bound}°, a zone's ground position may be off {how_far}"
    ))
}
