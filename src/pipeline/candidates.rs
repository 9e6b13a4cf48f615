//! Candidate drop zones (METHOD.md, step 6): circles on a hexagonal lattice,
//! their safe ratio, the feasibility filter and the heuristic order.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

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
}

/// `r = ½·sqrt(w² + h²)` of the pad box `[x, y, w, h]`.
pub fn radius_from_pad(pad_bbox: [f64; 4]) -> f64 {
    0.5 * (pad_bbox[2] * pad_bbox[2] + pad_bbox[3] * pad_bbox[3]).sqrt()
}

/// Every lattice circle wholly inside a `width × height` frame, scored against `unsafe_mask`.
pub fn score_lattice(unsafe_mask: &Mask, r: f64) -> Vec<Candidate> {
    let _ = (unsafe_mask, r);
    todo!("pipeline helper")
}

/// The feasible candidates (`safe_ratio >= eta`) in the heuristic order, at most `top_k`.
pub fn feasible_in_order(scored: &[Candidate], eta: f64, top_k: usize, width: usize, height: usize) -> Vec<Candidate> {
    let _ = (scored, eta, top_k, width, height);
    todo!("pipeline helper")
}
