//! Motion within the batch: the last frames compared on a CPU worker.

use std::sync::Arc;

use crate::pipeline::camera::CameraModel;
use crate::pipeline::decode::Batch;
use crate::pipeline::motion::{find_motion, Motion, MotionParams};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// What moved over the last `frames` frames of `batch`; None when motion is not looked
/// for (`frames` 0) or they were not decoded. `pad_bbox` is `[x, y, w, h]`.
pub async fn find(
    runner: &Runner,
    batch: &Batch,
    frames: usize,
    params: MotionParams,
    camera: Option<CameraModel>,
    pad_bbox: Option<[f64; 4]>,
    run: &mut RunState<'_>,
) -> Result<Option<Arc<Motion>>, RunError> {
    let recent: Option<Vec<_>> = batch.frames[batch.frames.len().saturating_sub(frames)..]
        .iter()
        .cloned()
        .collect();
    let Some(recent) = recent.filter(|r| frames >= 2 && r.len() == frames) else {
        return Ok(None);
    };
    let pad_box = pad_bbox.map(|[x, y, w, h]| [x, y, x + w, y + h]);
    let found = runner.cpu(move || {
        let refs: Vec<_> = recent.iter().map(|f| f.as_ref()).collect();
        Arc::new(find_motion(&refs, &params, camera.as_ref(), pad_box))
    });
    Ok(Some(run.timed(Stage::Motion, found).await?))
}
