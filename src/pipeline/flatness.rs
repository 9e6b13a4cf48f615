//! Geometric hazards by gradient flatness (METHOD.md, step 2).

use super::options::GradientParams;
use super::{Mask, Plane};

/// The geometric unsafe mask `U_grad = 1 - M_flat` of a normalised depth map.
pub fn geometric_hazards(normalized_depth: &Plane, params: &GradientParams) -> Mask {
    let _ = (normalized_depth, params);
    todo!("pipeline helper")
}
