//! Step 1: the depth of the frames the plan needs, min-max normalised; a
//! client's maps win over the model.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::pipeline::decode::Batch;
use crate::pipeline::options::DepthConvention;
use crate::pipeline::result::{Warning, WarningCode};
use crate::pipeline::{depth, Plane};
use crate::runner::Runner;

/// The normalised depth maps of the frames asked for, by frame.
pub struct DepthMaps {
    pub maps: BTreeMap<usize, Arc<Plane>>,
    /// The decision frame's map, when it has one (shared with the gradient stage and pictures).
    pub decision: Option<Arc<Plane>>,
    /// The decision frame's depth as given or estimated, before normalising, when asked for
    /// (the ground fit reads the values themselves), and how its values are read.
    pub decision_raw: Option<(Arc<Plane>, DepthConvention)>,
}

/// The depth of `frames`, with the warnings: a frame whose depth failed is left out, and
/// a missing decision-frame depth is named when `frames` is not empty. With `keep_raw`,
/// the decision frame's values before normalising are kept too: a client's in
/// `convention`, the model's as Depth-Anything gives them (larger is nearer).
pub async fn estimate(
    runner: &Runner,
    batch: &Arc<Batch>,
    frames: &[usize],
    keep_raw: bool,
    convention: DepthConvention,
) -> (DepthMaps, Vec<Warning>) {
    let decision_frame = batch.frame_count() - 1;
    let mut decision_raw = None;
    let mut maps = BTreeMap::new();
    let mut warnings = Vec::new();
    let mut warn = |code, message: String| warnings.push(Warning::new(code, message));
    let model = runner.backends.depth.clone();
    if batch.depth.is_some() || model.is_some() {
        for &i in frames {
            let (batch, model) = (batch.clone(), model.clone());
            let keep = keep_raw && i == decision_frame;
            // The plan decoded what it reads; "not read" would be a bug, said as a failure.
            let work = move || -> Result<_, String> {
                match (&batch.depth, model) {
                    (Some(_), _) => {
                        let given = batch.depth_of(i).ok_or("its depth map was not read")?;
                        let raw = keep.then(|| (Arc::new(given.clone()), convention));
                        Ok((depth::normalize(given), raw))
                    }
                    (None, Some(model)) => {
                        let frame = batch.frames[i].as_ref().ok_or("the frame was not read")?;
                        let raw = model.estimate(frame).map_err(|e| e.to_string())?;
                        let map = depth::normalize(&raw);
                        Ok((map, keep.then(|| (Arc::new(raw), DepthConvention::LargerIsNearer))))
                    }
                    (None, None) => unreachable!("checked above"),
                }
            };
            match runner.cpu(work).await {
                Ok(Ok((map, raw))) => {
                    maps.insert(i, Arc::new(map));
                    if raw.is_some() {
                        decision_raw = raw;
                    }
                }
                Ok(Err(error)) => warn(
                    WarningCode::DepthFailed,
                    format!("depth estimation of frame {i} failed ({error})"),
                ),
                Err(error) => warn(WarningCode::DepthFailed, format!("depth of frame {i} failed ({error})")),
            }
        }
    }
    let decision = maps.get(&decision_frame).cloned();
    if !frames.is_empty() && decision.is_none() {
        let message = if batch.depth.is_none() && model.is_none() {
            "no depth for the decision frame (none given and no depth model configured): \
             geometric hazards were skipped, only semantic hazards count"
        } else {
            "no depth for the decision frame: geometric hazards were skipped, only semantic hazards count"
        };
        warn(WarningCode::NoDepth, message.to_string());
    }
    (
        DepthMaps {
            maps,
            decision,
            decision_raw,
        },
        warnings,
    )
}
