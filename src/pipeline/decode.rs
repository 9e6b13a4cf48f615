//! Frames, depth maps and hazard masks from encoded bytes, with size limits
//! checked before any pixel buffer is allocated.

use bytes::Bytes;
use image::RgbImage;

use super::{Mask, PipelineError, Plane};

/// The most frames in one batch (API.md).
pub const MAX_FRAMES: usize = 16;

/// Limits on what a decoder may allocate.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    /// The most pixels one image may have (API.md default 40 M).
    pub max_pixels: u64,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self { max_pixels: 40_000_000 }
    }
}

/// A batch as it arrives: encoded images, oldest frame first.
#[derive(Debug, Clone, Default)]
pub struct EncodedBatch {
    pub frames: Vec<Bytes>,
    /// Empty, or one depth map per frame.
    pub depth: Vec<Bytes>,
    /// An optional precomputed semantic hazard mask of the decision frame (255 = unsafe).
    pub hazard_mask: Option<Bytes>,
}

/// A decoded, checked batch: all images share one size.
#[derive(Debug, Clone)]
pub struct Batch {
    /// RGB frames, oldest first; the last is the decision frame.
    pub frames: Vec<RgbImage>,
    /// Raw (not normalised) depth per frame, when the client gave it.
    pub depth: Option<Vec<Plane>>,
    /// Semantic hazards of the decision frame given by the client (1 = unsafe).
    pub hazard_mask: Option<Mask>,
}

impl Batch {
    pub fn width(&self) -> usize {
        self.frames[0].width() as usize
    }
    pub fn height(&self) -> usize {
        self.frames[0].height() as usize
    }
    pub fn decision_frame(&self) -> &RgbImage {
        self.frames.last().expect("a batch has at least one frame")
    }
}

/// Decodes one RGB frame (PNG, JPEG or WebP; alpha and gray are converted).
pub fn decode_frame(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<RgbImage, PipelineError> {
    let _ = (bytes, what, limits);
    todo!("pipeline helper")
}

/// Decodes a depth map: an 8- or 16-bit grayscale PNG, values as they are.
pub fn decode_depth(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<Plane, PipelineError> {
    let _ = (bytes, what, limits);
    todo!("pipeline helper")
}

/// Decodes a binary mask PNG: a pixel is set when its gray value is `>= 128`.
pub fn decode_mask(bytes: &[u8], what: &str, limits: DecodeLimits) -> Result<Mask, PipelineError> {
    let _ = (bytes, what, limits);
    todo!("pipeline helper")
}

/// Decodes and checks a whole batch: 1 to 16 frames of one size, depth maps
/// (none or one per frame) and the hazard mask of that same size.
pub fn decode_batch(input: &EncodedBatch, limits: DecodeLimits) -> Result<Batch, PipelineError> {
    let _ = (input, limits);
    todo!("pipeline helper")
}
