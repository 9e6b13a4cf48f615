//! Elevation hazards, with a camera: the decision frame's depth tied to the
//! ground the pose predicts, heights above it, and what stands too high or
//! lies too deep. A weak fit is said and skipped; the sky stays unsafe.

use std::sync::Arc;

use crate::pipeline::camera::CameraModel;
use crate::pipeline::elevation::{self, GroundFit};
use crate::pipeline::options::{DepthConvention, ElevationParams};
use crate::pipeline::result::WarningCode;
use crate::pipeline::{Mask, Plane};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// What the elevation step found.
pub struct Elevation {
    /// Elevation hazards and the pixels at or above the horizon (only those when the fit is weak).
    pub unsafe_mask: Arc<Mask>,
    /// Height above the ground per pixel, metres; none when the fit is weak.
    pub heights: Option<Arc<Plane>>,
    pub fit: GroundFit,
}

/// The elevation step on the decision frame's depth `raw`, read in `convention`.
pub async fn hazards(
    runner: &Runner,
    raw: Arc<Plane>,
    convention: DepthConvention,
    camera: CameraModel,
    params: ElevationParams,
    run: &mut RunState<'_>,
) -> Result<Elevation, RunError> {
    let work = move || {
        let ground = elevation::fit_ground(&raw, convention, &camera);
        if ground.fitted() {
            let heights = elevation::height_map(&raw, &camera, &ground);
            let unsafe_mask = elevation::elevation_hazards(&heights, &params);
            Elevation {
                unsafe_mask: Arc::new(unsafe_mask),
                heights: Some(Arc::new(heights)),
                fit: ground.fit,
            }
        } else {
            Elevation {
                unsafe_mask: Arc::new(elevation::sky_mask(&camera, raw.width, raw.height)),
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
