//! One run from start to end: the stages of METHOD.md in order, their
//! events and timings, and the fallbacks when a backend is absent or fails;
//! admission, the event fan-out and the dispatch of queued runs.

pub mod admission;
mod cpu;
pub mod events;
mod execute;
pub mod hub;
pub mod offline;
pub mod pool;

pub use cpu::{CpuError, CpuPool};
pub use events::{EventSink, NoEvents, Stage, StageState};
pub use execute::{Artifact, RunError, RunOutput, Runner, ARTIFACT_NAMES};
