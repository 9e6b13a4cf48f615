//! The OpenAPI document: one struct naming every route and type.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::{error, events, listing, messages, run_view, runs, service, session_stream, sessions};
use crate::pipeline;
use crate::{domain, runner, session};

/// The API of `seesay serve` (docs/api.md in machine-readable form).
#[derive(OpenApi)]
#[openapi(
    info(
        title = "seesay",
        description = "Safe drop-zone detection for package-delivery drones (See&Say method).",
        license(name = "MIT")
    ),
    paths(
        runs::create_run,
        runs::list_runs,
        runs::get_run,
        runs::delete_run,
        runs::get_artifact,
        events::run_events,
        events::all_events,
        sessions::create_session,
        sessions::list_sessions,
        sessions::get_session,
        sessions::delete_session,
        sessions::close_session,
        sessions::post_batch,
        session_stream::session_stream,
        service::healthz,
        service::readyz,
        service::metrics,
    ),
    components(schemas(
        run_view::Run,
        run_view::FrameInfo,
        runs::RunList,
        listing::LabelFilter,
        listing::Cursor,
        runs::CreateRunJson,
        runs::CreateRunMultipart,
        domain::RunStatus,
        domain::RunFailure,
        domain::Progress,
        messages::EventMessage,
        messages::LiveMessage,
        messages::SessionMessage,
        messages::StreamBatchHeader,
        runner::Stage,
        runner::StageState,
        pipeline::options::RunOptions,
        pipeline::options::GradientParams,
        pipeline::options::Method,
        pipeline::options::DepthConvention,
        pipeline::result::RunResult,
        pipeline::result::PadVerdict,
        pipeline::result::PadSource,
        pipeline::result::Prompts,
        pipeline::result::ArtifactRef,
        pipeline::candidates::Candidate,
        pipeline::ranking::RankedZone,
        pipeline::ranking::ZoneSource,
        sessions::CreateSession,
        sessions::Session,
        sessions::SessionList,
        session::SessionStatus,
        session::SessionBatch,
        session::Decision,
        session::decision::DecisionZone,
        session::decision::DecisionPad,
        session::decision::Challenger,
        session::Aim,
        session::Alert,
        session::AlertKind,
        session::alert::AlertEvidence,
        session::Hysteresis,
        session::EvidenceParams,
        session::Plane,
        error::Problem,
        service::Health,
        service::Readiness,
        service::ConfiguredBackends,
        service::QueueState,
    )),
    modifiers(&BearerKeys),
    tags(
        (name = "runs", description = "Batches in, drop zones out"),
        (name = "events", description = "Progress over WebSocket"),
        (name = "sessions", description = "A drone's approach over many batches: one decision, alerts"),
        (name = "service", description = "Health, readiness and metrics"),
    )
)]
pub struct ApiDoc;

/// `Authorization: Bearer KEY`, needed on `/v1` when `SEESAY_API_KEYS` is set.
struct BearerKeys;

impl Modify for BearerKeys {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}
