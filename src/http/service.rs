//! Health, readiness, metrics, and the answers for unknown routes and methods.

use axum::extract::{Request, State};
use axum::http::header;
use axum::response::IntoResponse;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::{ApiError, AppState, Problem};
use crate::runner::coverage::ConfiguredCoverage;

/// `GET /healthz`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// Always `ok` when the process answers.
    pub status: &'static str,
    pub version: &'static str,
}

/// Which backends this process has configured (null when absent).
#[derive(Debug, Serialize, ToSchema)]
pub struct ConfiguredBackends {
    pub depth: Option<String>,
    pub detector: Option<String>,
    pub vlm: Option<String>,
}

/// The run queue's state.
#[derive(Debug, Serialize, ToSchema)]
pub struct QueueState {
    /// Runs accepted and not finished (queued or running).
    pub in_flight: usize,
    /// The most runs accepted and not finished; one more is answered 429.
    pub capacity: usize,
}

/// `GET /readyz`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Readiness {
    /// `ready`.
    pub status: &'static str,
    pub database: &'static str,
    /// CPU workers.
    pub workers: usize,
    /// Runs executed at once.
    pub run_slots: usize,
    pub queue: QueueState,
    pub backends: ConfiguredBackends,
    /// The method a run gets when its options name none.
    pub default_method: String,
    /// What runs can look with in this configuration, and what they cannot see.
    pub coverage: ConfiguredCoverage,
}

/// The process is alive.
#[utoipa::path(get, path = "/healthz", tag = "service",
    responses((status = 200, description = "Alive", body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
    })
}

/// The database answers and the workers take runs.
#[utoipa::path(get, path = "/readyz", tag = "service",
    responses(
        (status = 200, description = "Ready", body = Readiness),
        (status = 503, description = "Not ready (database down or shutting down)", body = Problem,
            content_type = "application/problem+json"),
    ))]
pub async fn readyz(State(state): State<AppState>) -> Result<Json<Readiness>, ApiError> {
    if state.shutting_down() {
        return Err(ApiError::NotReady("the service is shutting down".into()));
    }
    state
        .store
        .ping()
        .await
        .map_err(|e| ApiError::NotReady(format!("the database does not answer: {e}")))?;
    let backends = &state.runner.backends;
    Ok(Json(Readiness {
        status: "ready",
        database: "ok",
        workers: state.runner.cpu.workers(),
        run_slots: state.pool.run_slots(),
        queue: QueueState {
            in_flight: state.pool.admission().in_flight(),
            capacity: state.pool.admission().capacity(),
        },
        backends: ConfiguredBackends {
            depth: backends.depth.as_ref().map(|b| b.describe()),
            detector: backends.detector.as_ref().map(|b| b.describe()),
            vlm: backends.vlm.as_ref().map(|b| b.describe()),
        },
        default_method: state.runner.default_method().name().to_string(),
        coverage: ConfiguredCoverage::of(backends),
    }))
}

/// Prometheus metrics: runs by status, stage durations, queue depth, HTTP requests.
#[utoipa::path(get, path = "/metrics", tag = "service",
    responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain")))]
pub async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")],
        state.metrics.render(),
    )
}

pub async fn not_found(request: Request) -> ApiError {
    ApiError::NotFound(format!(
        "there is no route {} {}; see /docs for the API",
        request.method(),
        request.uri().path()
    ))
}

pub async fn method_not_allowed(request: Request) -> ApiError {
    ApiError::MethodNotAllowed {
        method: request.method().to_string(),
    }
}
