//! seesay: safe drop-zone detection for package-delivery drones.
//!
//! The layers, each depending only on the ones above it in this list:
//! - [`domain`]: the run's vocabulary (status, failure, progress, events).
//! - [`pipeline`]: pure maths on image buffers (docs/method.md, steps 1-7 without models).
//! - [`backends`]: the models behind small traits (ONNX depth, detectors, VLM).
//! - [`session`]: a drone's approach over many batches: the one decision, its evidence and alerts.
//! - [`runner`]: one run from start to end, its events, and the worker pool; sessions' batches.
//! - [`store`]: the runs' records in SQLite, their images and pictures behind a blob interface.
//! - [`http`]: the REST and WebSocket API.
//! - [`eval`]: metrics, the dataset evaluator and the synthetic scene generator.
//!
//! Beside them, [`allocator`]: mimalloc, tuned for runs that free megabytes at a time;
//! [`cpu`]: the CPU workers that every stage and local model computes on;
//! [`secret`]: tokens and keys that never show in logs.

pub mod allocator;
pub mod backends;
pub mod config;
pub mod cpu;
pub mod domain;
pub mod eval;
pub mod http;
pub mod pipeline;
pub mod runner;
pub mod secret;
pub mod session;
pub mod store;
