use thiserror::Error;

/// Everything that can be wrong with the input of a run, in words a caller can act on.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PipelineError {
    /// Bytes that do not decode as an image of a supported kind.
    #[error("{what} is not a decodable PNG, JPEG or WebP image: {reason}")]
    Undecodable { what: String, reason: String },
    /// An image larger than the configured limit.
    #[error("{what} has {width}x{height} pixels, more than the limit of {limit} pixels")]
    TooLarge {
        what: String,
        width: u32,
        height: u32,
        limit: u64,
    },
    /// A batch whose frames hold more pixels together than the configured limit.
    #[error("the batch's {frames} frames of {width}x{height} hold {pixels} pixels, more than the limit of {limit} pixels a batch (--max-batch-pixels); send fewer or smaller frames")]
    BatchTooLarge {
        frames: usize,
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
    },
    /// Images of one batch with different sizes.
    #[error("{what} is {width}x{height}, but {expected_what} is {expected_width}x{expected_height}; all images of a batch must have one size")]
    SizeMismatch {
        what: String,
        width: u32,
        height: u32,
        expected_what: String,
        expected_width: u32,
        expected_height: u32,
    },
    /// A count that is out of range or does not match another.
    #[error("{0}")]
    Count(String),
    /// A depth map that is not grayscale.
    #[error("{what} must be an 8- or 16-bit grayscale PNG, but it is {found}")]
    NotGrayscale { what: String, found: String },
    /// Run options that are not valid.
    #[error("{0}")]
    InvalidOptions(String),
}
