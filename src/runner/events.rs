//! What a run reports while it works.

pub use crate::domain::{Stage, StageState};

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
