//! Semantic hazards (METHOD.md, step 3): detections merged into `B_det`.

use super::Mask;

/// θ_d: a merged detection map is unsafe where it is at least this.
pub const DETECTION_THRESHOLD: f32 = 0.5;

/// One object found by a detector, in pixels of the decision frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// The prompt it answers, lower-cased and trimmed.
    pub label: String,
    pub score: f32,
    /// `[xmin, ymin, xmax, ymax]` in pixels.
    pub bbox: [f64; 4],
    /// Its pixels (1 = object), same size as the frame; the box counts when absent.
    pub mask: Option<Mask>,
}

/// Merges detections pixel-wise by max and binarises at θ_d: `B_det` (1 = unsafe).
pub fn detector_mask(detections: &[Detection], width: usize, height: usize) -> Mask {
    let _ = (detections, width, height);
    todo!("pipeline helper")
}
