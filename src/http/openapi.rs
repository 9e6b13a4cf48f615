//! The OpenAPI document: one struct naming every route and type.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::{
    batch_body, error, events, listing, messages, pictures, run_view, runs, service, session_stream, sessions,
};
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
        pictures::get_artifact,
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
        batch_body::CreateRunJson,
        batch_body::CreateRunMultipart,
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
        pipeline::options::RequiredCoverage,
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

/// The document as served at `/openapi.json` and printed by `seesay openapi`: utoipa's,
/// with what its schema types cannot state (a `oneOf` beside an object's properties).
pub fn document() -> serde_json::Value {
    let mut document = serde_json::to_value(ApiDoc::openapi()).unwrap_or_default();
    state_the_cameras(&mut document["components"]["schemas"]);
    let batch = &mut document["paths"]["/v1/sessions/{id}/batches"]["post"]["requestBody"]["content"];
    batch["application/json"]["schema"] = reference("CreateBatchJson");
    batch["multipart/form-data"]["schema"] = reference("CreateBatchMultipart");
    document
}

/// A run's camera has `hfov_deg` or `focal_px`, one of the two, and its pose
/// (`Camera::check`). A session's camera may leave the pose to its batches (`SharedCamera`),
/// and a batch's camera goes over its session's key by key (`BatchCamera`: any part, not
/// both lenses); the merged camera is checked when the batch comes.
fn state_the_cameras(schemas: &mut serde_json::Value) {
    use serde_json::json;
    let lens = json!([
        {"required": ["hfov_deg"], "properties": {"hfov_deg": {"type": "number"}, "focal_px": {"type": "null"}}},
        {"required": ["focal_px"], "properties": {"focal_px": {"type": "number"}, "hfov_deg": {"type": "null"}}},
    ]);
    let mut any_part = schemas["Camera"].clone();
    if let Some(object) = any_part.as_object_mut() {
        object.remove("required");
    }
    schemas["Camera"]["oneOf"] = lens.clone();
    let mut shared = any_part.clone();
    shared["oneOf"] = lens;
    shared["description"] =
        json!("The camera a session's batches share: a `Camera` whose pose may come with each batch.");
    let mut batch = any_part;
    batch["not"] = json!({
        "required": ["hfov_deg", "focal_px"],
        "properties": {"hfov_deg": {"type": "number"}, "focal_px": {"type": "number"}},
    });
    batch["description"] = json!("A batch's camera: any part of a `Camera`, over its session's key by key.");
    for (camera, schema, options, description) in [
        (
            "SharedCamera",
            shared,
            "SharedOptions",
            "The run options a session's batches share.",
        ),
        (
            "BatchCamera",
            batch,
            "BatchOptions",
            "A batch's own run options, over its session's key by key.",
        ),
    ] {
        schemas[camera] = schema;
        let mut partial = schemas["RunOptions"].clone();
        partial["properties"]["camera"] = json!({"oneOf": [reference(camera), {"type": "null"}]});
        partial["description"] = json!(description);
        schemas[options] = partial;
    }
    schemas["CreateSession"]["properties"]["options"] =
        json!({"oneOf": [reference("SharedOptions"), {"type": "null"}]});
    for (run, batch) in [
        ("CreateRunJson", "CreateBatchJson"),
        ("CreateRunMultipart", "CreateBatchMultipart"),
    ] {
        let mut body = schemas[run].clone();
        body["properties"]["options"] = json!({"oneOf": [reference("BatchOptions"), {"type": "null"}]});
        schemas[batch] = body;
    }
}

fn reference(schema: &str) -> serde_json::Value {
    serde_json::json!({ "$ref": format!("#/components/schemas/{schema}") })
}
