//! The deterministic heart of See&Say: every step of docs/method.md that needs no
//! model, as pure functions over image buffers. No I/O, no async, no HTTP.

pub(crate) mod bits;
pub mod buffers;
pub mod camera;
pub mod candidates;
pub mod decode;
pub mod depth;
pub mod elevation;
mod error;
pub mod flatness;
pub mod font;
pub mod ground_candidates;
pub mod hazards;
pub mod linear;
pub mod motion;
pub mod options;
pub mod parallel;
pub mod pose;
pub mod ranking;
pub mod render;
pub mod result;
pub mod text;

pub use buffers::{Mask, Plane};
pub use error::PipelineError;
