//! Motion within the batch: the last frames compared on a CPU worker.

use crate::pipeline::camera::CameraModel;
use crate::pipeline::decode::Batch;
use crate::pipeline::motion::{find_motion, Motion, MotionParams};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// What moved over the last `frames` frames of `batch`; None when motion is not looked
/// for (`frames` 0) or they were not decoded. No track reaches a pad yet
/// ([`Motion::judge_pad`], once the pad is known).
pub async fn find(
    runner: &Runner,
    batch: &Batch,
    frames: usize,
    params: MotionParams,
    camera: Option<CameraModel>,
    run: &mut RunState<'_>,
) -> Result<Option<Motion>, RunError> {
    let recent: Option<Vec<_>> = batch.frames[batch.frames.len().saturating_sub(frames)..]
        .iter()
        .cloned()
        .collect();
    let Some(recent) = recent.filter(|r| frames >= 2 && r.len() == frames) else {
        return Ok(None);
    };
    let found = runner.cpu(move || {
        let refs: Vec<_> = recent.iter().map(|f| f.as_ref()).collect();
        find_motion(&refs, &params, camera.as_ref())
    });
    Ok(Some(run.timed(Stage::Motion, found).await?))
}
