//! Step 1: the depth of the frames the plan needs, min-max normalised; a
//! client's maps win over the model.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::pipeline::decode::Batch;
use crate::pipeline::result::{Warning, WarningCode};
use crate::pipeline::{depth, Plane};
use crate::runner::Runner;

/// The normalised depth maps of the frames asked for, by frame.
pub struct DepthMaps {
    pub maps: BTreeMap<usize, Arc<Plane>>,
    /// The decision frame's map, when it has one (shared with the gradient stage and pictures).
    pub decision: Option<Arc<Plane>>,
}

/// The depth of `frames`, with the warnings: a frame whose depth failed is left out, and
/// a missing decision-frame depth is named when `frames` is not empty.
pub async fn estimate(runner: &Runner, batch: &Arc<Batch>, frames: &[usize]) -> (DepthMaps, Vec<Warning>) {
    let mut maps = BTreeMap::new();
    let mut warnings = Vec::new();
    let mut warn = |code, message: String| warnings.push(Warning::new(code, message));
    let model = runner.backends.depth.clone();
    if batch.depth.is_some() || model.is_some() {
        for &i in frames {
            let (batch, model) = (batch.clone(), model.clone());
            let work = move || match (&batch.depth, model) {
                (Some(given), _) => Ok(depth::normalize(&given[i])),
                (None, Some(model)) => model.estimate(&batch.frames[i]).map(|raw| depth::normalize(&raw)),
                (None, None) => unreachable!("checked above"),
            };
            match runner.cpu(work).await {
                Ok(Ok(map)) => {
                    maps.insert(i, Arc::new(map));
                }
                Ok(Err(error)) => warn(
                    WarningCode::DepthFailed,
                    format!("depth estimation of frame {i} failed ({error})"),
                ),
                Err(error) => warn(WarningCode::DepthFailed, format!("depth of frame {i} failed ({error})")),
            }
        }
    }
    let decision = maps.get(&(batch.frames.len() - 1)).cloned();
    if !frames.is_empty() && decision.is_none() {
        let message = if batch.depth.is_none() && model.is_none() {
            "no depth for the decision frame (none given and no depth model configured): \
             geometric hazards were skipped, only semantic hazards count"
        } else {
            "no depth for the decision frame: geometric hazards were skipped, only semantic hazards count"
        };
        warn(WarningCode::NoDepth, message.to_string());
    }
    (DepthMaps { maps, decision }, warnings)
}
