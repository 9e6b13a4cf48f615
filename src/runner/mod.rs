//! One run from start to end: a method resolved into a [`plan`], then the
//! [`stages`] of the method in order, their events, timings and warnings;
//! admission, the event fan-out, the dispatch of queued runs and the decisions
//! of sessions after their batches.

pub mod admission;
pub mod budget;
pub mod coverage;
pub mod events;
mod execute;
pub mod hub;
pub mod offline;
pub mod plan;
pub mod pool;
pub mod sessions;
pub mod stages;
mod state;

pub use crate::cpu::{CpuError, CpuPool};
pub use events::{EventSink, NoEvents, Stage, StageState};
pub use execute::{Artifact, RunError, RunOutput, Runner, ARTIFACT_NAMES};
