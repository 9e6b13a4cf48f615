use std::sync::Arc;

use thiserror::Error;

use super::{CpuPool, EventSink};
use crate::backends::Backends;
use crate::pipeline::decode::Batch;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::result::RunResult;
use crate::pipeline::PipelineError;

/// A picture a run made, PNG-encoded.
#[derive(Debug, Clone)]
pub struct Artifact {
    /// One of API.md's artifact names (`safety_map`, `overlay`, ...).
    pub name: &'static str,
    pub png: Vec<u8>,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub result: RunResult,
    pub artifacts: Vec<Artifact>,
}

#[derive(Debug, Error)]
pub enum RunError {
    /// The batch or options cannot be run (a client error).
    #[error(transparent)]
    Invalid(#[from] PipelineError),
    /// Something broke inside (a bug, not the client's fault).
    #[error("{0}")]
    Internal(String),
}

/// How runs are executed in this process: its backends and CPU workers.
pub struct Runner {
    pub backends: Backends,
    pub cpu: CpuPool,
    /// The prompt that finds the landing pad.
    pub pad_prompt: String,
}

impl Runner {
    /// The best method the configured backends allow.
    pub fn default_method(&self) -> Method {
        match (&self.backends.detector, &self.backends.vlm) {
            (Some(_), Some(_)) => Method::Seesay,
            (Some(_), None) => Method::DetectorGradient,
            _ => Method::Gradient,
        }
    }

    /// Runs one decoded batch through every stage the method needs.
    /// `decode_ms` is the wall time the caller spent decoding it.
    pub async fn execute(
        &self,
        batch: Arc<Batch>,
        decode_ms: f64,
        options: &RunOptions,
        events: &dyn EventSink,
    ) -> Result<RunOutput, RunError> {
        let _ = (batch, decode_ms, options, events);
        todo!("runner")
    }
}
