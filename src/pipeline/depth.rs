//! Depth normalisation (METHOD.md, step 1) and its 8-bit view.

use image::GrayImage;

use super::options::DepthConvention;
use super::Plane;

/// ε of the min-max normalisation.
pub const NORMALISATION_EPSILON: f32 = 1e-6;

/// `D̂ = (D - min D) / (max D - min D + ε)`, so `D̂ ∈ [0, 1]`.
pub fn normalize(raw: &Plane) -> Plane {
    let _ = raw;
    todo!("pipeline helper")
}

/// The 8-bit picture of a normalised depth map, nearer brighter.
pub fn depth_view(normalized: &Plane, convention: DepthConvention) -> GrayImage {
    let _ = (normalized, convention);
    todo!("pipeline helper")
}
