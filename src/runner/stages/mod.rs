//! The stages of a run (the paper's steps), one module each. A stage takes what the
//! run has so far and its [`RunState`](super::state::RunState), and returns
//! its output; its warnings go into the state. CPU work goes to the runner's
//! CPU pool, never onto the async threads.

pub mod decode;
pub mod depth;
pub mod elevation;
pub mod geometry;
pub mod motion;
pub mod pictures;
pub mod rank;
pub mod refine;
pub mod semantic;
pub mod zones;

use std::sync::Arc;

use image::RgbImage;

use crate::pipeline::decode::Batch;
use crate::pipeline::Mask;
use crate::runner::RunError;

/// The batch's decision frame, for a stage that looks at it (its plan decoded it).
pub fn decision_frame(batch: &Batch) -> Result<&Arc<RgbImage>, RunError> {
    batch.decision_frame().ok_or(RunError::NotDecoded("the decision frame"))
}

/// `a ∨ b`, where a missing map counts as all safe (the pessimistic fusion).
pub fn fuse(a: Option<&Mask>, b: Option<&Mask>, width: usize, height: usize) -> Mask {
    match (a, b) {
        (Some(a), Some(b)) => a.or(b),
        (Some(m), None) | (None, Some(m)) => m.clone(),
        (None, None) => Mask::empty(width, height),
    }
}

/// [`fuse`] of shared masks, as a closure for the CPU pool.
pub fn fusing(
    a: Option<Arc<Mask>>,
    b: Option<Arc<Mask>>,
    width: usize,
    height: usize,
) -> impl FnOnce() -> Arc<Mask> + Send + 'static {
    move || Arc::new(fuse(a.as_deref(), b.as_deref(), width, height))
}
