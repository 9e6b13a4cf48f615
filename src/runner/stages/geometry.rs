//! Steps 2-3: geometric hazards from the decision frame's depth (gradient
//! flatness).

use std::sync::Arc;

use crate::pipeline::options::GradientParams;
use crate::pipeline::{flatness, Mask, Plane};
use crate::runner::{RunError, Runner};

/// The unsafe mask of the gradient step.
pub async fn hazards(runner: &Runner, depth: Arc<Plane>, params: GradientParams) -> Result<Arc<Mask>, RunError> {
    runner
        .cpu(move || Arc::new(flatness::geometric_hazards(&depth, &params)))
        .await
}
