//! What a run reports while it works.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The stages of a run, in order (API.md, "Progress over WebSocket").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Decode,
    Depth,
    Gradient,
    Detect,
    Refine,
    DetectRefined,
    Fuse,
    Zones,
    Rank,
    Render,
}

impl Stage {
    pub const ALL: [Stage; 10] = [
        Stage::Decode,
        Stage::Depth,
        Stage::Gradient,
        Stage::Detect,
        Stage::Refine,
        Stage::DetectRefined,
        Stage::Fuse,
        Stage::Zones,
        Stage::Rank,
        Stage::Render,
    ];

    /// The name used in events and `timings_ms`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::Depth => "depth",
            Stage::Gradient => "gradient",
            Stage::Detect => "detect",
            Stage::Refine => "refine",
            Stage::DetectRefined => "detect_refined",
            Stage::Fuse => "fuse",
            Stage::Zones => "zones",
            Stage::Rank => "rank",
            Stage::Render => "render",
        }
    }

    /// Share of the run done when this stage has finished (for progress bars).
    pub fn progress_after(self) -> f64 {
        let position = Stage::ALL.iter().position(|s| *s == self).unwrap_or(0);
        (position + 1) as f64 / Stage::ALL.len() as f64
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StageState {
    Started,
    Finished,
}

/// Receives a run's stage events as they happen. Must not block.
pub trait EventSink: Send + Sync {
    /// `elapsed_ms` is the stage's wall time when finished, 0 when started;
    /// `progress` the run's share done, in [0, 1].
    fn stage(&self, stage: Stage, state: StageState, elapsed_ms: f64, progress: f64);
}

/// An event sink that drops everything (offline runs).
pub struct NoEvents;

impl EventSink for NoEvents {
    fn stage(&self, _: Stage, _: StageState, _: f64, _: f64) {}
}
