//! The REST and WebSocket API of docs/api.md: a thin layer over the runner and the store.

mod app;
mod auth;
mod batch_body;
mod error;
mod events;
mod listen;
mod listing;
mod messages;
mod openapi;
mod pictures;
mod relay;
mod run_view;
mod runs;
mod service;
mod session_stream;
mod sessions;
mod ui;

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request};
use axum::http::{header, HeaderValue, Method};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{get, post};
use axum::Router;
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use tokio::sync::watch;
use tower_http::cors::CorsLayer;
use tower_http::trace::TraceLayer;

pub use app::App;
pub use error::{ApiError, Problem};

use crate::config::ServeArgs;
use crate::pipeline::decode::DecodeLimits;
use crate::runner::hub::EventHub;
use crate::runner::pool::Pool;
use crate::runner::Runner;
use crate::store::Store;

/// What every handler shares.
#[derive(Clone)]
struct AppState(Arc<Shared>);

use crate::runner::budget::MemoryBudget;

struct Shared {
    store: Store,
    pool: Arc<Pool>,
    runner: Arc<Runner>,
    limits: DecodeLimits,
    /// The longest a request body may take to arrive.
    body_read_timeout: Duration,
    /// The largest request body (`--max-body`), named in a 413.
    max_body: usize,
    /// One posted batch decodes at a time: each already spreads over every core, and
    /// more at once only crowd out the runs (`seesay-load`, docs/performance.md).
    decoding: tokio::sync::Semaphore,
    /// `--memory-budget`: the bytes posted bodies and runs under way may hold.
    budget: MemoryBudget,
    /// `--max-subscribers`: a WebSocket subscriber holds a permit while it is open.
    subscribers: Arc<tokio::sync::Semaphore>,
    max_subscribers: usize,
    keys: auth::ApiKeys,
    metrics: PrometheusHandle,
    /// Turns true when the service begins to shut down.
    shutdown: watch::Receiver<bool>,
}

impl std::ops::Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl Shared {
    fn hub(&self) -> &Arc<EventHub> {
        self.pool.hub()
    }

    fn shutting_down(&self) -> bool {
        *self.shutdown.borrow()
    }
}

/// `seesay serve`: runs the service on `--bind` until SIGTERM or Ctrl-C.
pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let app = App::build(&args).await?;
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .with_context(|| format!("binding {}", args.bind))?;
    // Tests and scripts read this line to find the port of `--bind 127.0.0.1:0`.
    println!("listening on {}", listener.local_addr()?);
    app.serve(listener, shutdown_signal()).await
}

/// The OpenAPI document, as pretty JSON.
pub fn openapi_json() -> String {
    serde_json::to_string_pretty(&openapi::document()).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// The whole API: `/v1` behind the keys, service routes open, problem+json for everything else.
fn router(state: AppState, max_body: usize, cors_origins: Option<&str>) -> anyhow::Result<Router> {
    let v1 = Router::new()
        .route("/v1/runs", get(runs::list_runs).post(runs::create_run))
        .route("/v1/runs/{id}", get(runs::get_run).delete(runs::delete_run))
        .route("/v1/runs/{id}/artifacts/{name}", get(pictures::get_artifact))
        .route("/v1/runs/{id}/events", get(events::run_events))
        .route("/v1/events", get(events::all_events))
        .route(
            "/v1/sessions",
            get(sessions::list_sessions).post(sessions::create_session),
        )
        .route(
            "/v1/sessions/{id}",
            get(sessions::get_session).delete(sessions::delete_session),
        )
        .route("/v1/sessions/{id}/close", post(sessions::close_session))
        .route("/v1/sessions/{id}/batches", post(sessions::post_batch))
        .route("/v1/sessions/{id}/stream", get(session_stream::session_stream))
        .route_layer(middleware::from_fn_with_state(state.clone(), auth::require_key));
    let swagger: Router<AppState> = utoipa_swagger_ui::SwaggerUi::new("/docs")
        .external_url_unchecked("/openapi.json", openapi::document())
        .into();
    let mut app = Router::new()
        .merge(v1)
        .route("/healthz", get(service::healthz))
        .route("/readyz", get(service::readyz))
        .route("/metrics", get(service::metrics))
        .merge(swagger)
        .merge(ui::routes())
        .fallback(service::not_found)
        .method_not_allowed_fallback(service::method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body))
        .layer(middleware::from_fn(track_http))
        .layer(TraceLayer::new_for_http().make_span_with(|request: &Request| {
            // The path only: a query may hold an access token.
            tracing::info_span!("http", method = %request.method(), path = %request.uri().path())
        }));
    if let Some(origins) = cors_origins {
        app = app.layer(cors(origins)?);
    }
    Ok(app.with_state(state))
}

fn cors(origins: &str) -> anyhow::Result<CorsLayer> {
    let origins = origins
        .split(',')
        .map(str::trim)
        .filter(|o| !o.is_empty())
        .map(|o| HeaderValue::from_str(o).with_context(|| format!("CORS origin {o:?}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(CorsLayer::new()
        .allow_origin(origins)
        .allow_methods([Method::GET, Method::POST, Method::DELETE])
        .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE])
        .expose_headers([header::LOCATION, header::RETRY_AFTER]))
}

/// Counts requests by route and status, and times them.
async fn track_http(request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let method = request.method().to_string();
    let started = Instant::now();
    let response = next.run(request).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!("seesay_http_requests_total", "method" => method.clone(), "route" => route.clone(), "status" => status)
        .increment(1);
    metrics::histogram!("seesay_http_request_duration_seconds", "method" => method, "route" => route)
        .record(started.elapsed().as_secs_f64());
    response
}

/// The process-wide Prometheus recorder (installed once, also when `serve` runs twice in one process).
fn prometheus() -> anyhow::Result<PrometheusHandle> {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    if let Some(handle) = HANDLE.get() {
        return Ok(handle.clone());
    }
    let buckets = [
        0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
    ];
    let handle = PrometheusBuilder::new()
        .set_buckets(&buckets)?
        .install_recorder()
        .context("installing the metrics recorder")?;
    Ok(HANDLE.get_or_init(|| handle).clone())
}

async fn retention(store: Store, age: Duration, mut shutdown: watch::Receiver<bool>) {
    let every = (age / 10).clamp(Duration::from_secs(1), Duration::from_secs(3600));
    loop {
        match store.delete_older_than(age).await {
            Ok(0) => {}
            Ok(deleted) => tracing::info!(deleted, "deleted runs past the retention"),
            Err(error) => tracing::error!(%error, "retention sweep failed"),
        }
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = crate::runner::pool::stopped(&mut shutdown) => return,
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
