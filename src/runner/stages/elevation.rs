//! Elevation hazards, with a camera: the decision frame's depth tied to the
//! ground the pose predicts, heights above it, and what stands too high or
//! lies too deep. A weak fit is said and skipped; the sky stays unsafe.

use std::sync::Arc;

use crate::pipeline::camera::Camera;
use crate::pipeline::elevation::{self, Ground, GroundFit};
use crate::pipeline::options::{DepthConvention, ElevationParams};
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
    let work = move || {
        let model = camera.model(raw.width, raw.height);
        let ground = elevation::fit_ground(&raw, convention, &model);
        if ground.fitted() {
            let unsafe_mask = elevation::elevation_hazards(&raw, &model, &ground, &params);
            Elevation {
                unsafe_mask: Arc::new(unsafe_mask),
                fit: ground.fit.clone(),
                heights: Some(HeightSource {
                    raw,
                    camera,
                    ground,
                    params,
                }),
            }
        } else {
            Elevation {
                unsafe_mask: Arc::new(elevation::sky_mask(&model, raw.width, raw.height)),
                heights: None,
                fit: ground.fit,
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
    Ok(found)
}
