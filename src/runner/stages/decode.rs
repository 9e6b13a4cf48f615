//! Step 0: the posted images decoded into a checked batch, timed, so every
//! caller (admission, a restart, the CLI, the evaluator) reports the same
//! `decode` figure.

use std::sync::Arc;
use std::time::Instant;

use crate::pipeline::decode::{decode_batch, Batch, DecodeLimits, EncodedBatch, Reads};
use crate::pipeline::PipelineError;

/// A decoded batch and the wall time its decode took.
#[derive(Debug, Clone)]
pub struct Decoded {
    pub batch: Arc<Batch>,
    pub decode_ms: f64,
}

/// Decodes and checks `encoded`, decoding the images in `reads` (the others are
/// checked from their headers). Blocking, and spread over every core: call it where
/// blocking is allowed (a CPU worker, `spawn_blocking`, a plain thread).
pub fn decode(encoded: &EncodedBatch, limits: DecodeLimits, reads: &Reads) -> Result<Decoded, PipelineError> {
    let started = Instant::now();
    let batch = decode_batch(encoded, limits, reads)?;
    Ok(Decoded {
        batch: Arc::new(batch),
        decode_ms: started.elapsed().as_secs_f64() * 1000.0,
    })
}
