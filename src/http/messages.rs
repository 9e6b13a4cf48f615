//! The WebSocket messages as the API document states them. Each message is a whole
//! object (its `type` a one-value enum) in a `oneOf` with a discriminator on `type`, the
//! shape client generators take: the wire types flatten an internally tagged enum
//! (`EventMessage` over `RunEvent`), which a document can only state as an `allOf` of a
//! `oneOf`, and generators refuse that. Only the document reads these types; the messages
//! are written by [`crate::domain::SentEvent`], the session keeper and the session stream,
//! and `tests/service_openapi.rs` checks real ones against these schemas.
#![allow(dead_code, clippy::large_enum_variant)] // never built: the messages are written by the wire types

use serde::Serialize;
use utoipa::ToSchema;
use uuid::Uuid;

use super::run_view::Run;
use super::sessions::Session;
use super::Problem;
use crate::domain::{RunStatus, Stage, StageState};
use crate::session::decision::AlertEvidence;
use crate::session::{AlertKind, Decision};

/// A one-value enum: the `type` of one message.
macro_rules! tag {
    ($name:ident, $variant:ident) => {
        #[derive(Serialize, ToSchema)]
        #[serde(rename_all = "snake_case")]
        enum $name {
            $variant,
        }
    };
}

tag!(StatusTag, Status);
tag!(StageTag, Stage);
tag!(ResultTag, Result);
tag!(ErrorTag, Error);
tag!(DecisionTag, Decision);
tag!(AlertTag, Alert);
tag!(ClosedTag, Closed);
tag!(LaggedTag, Lagged);
tag!(SessionTag, Session);
tag!(AcceptedTag, Accepted);
tag!(RefusedTag, Refused);

/// A run changed status (`queued`, `running`).
#[derive(Serialize, ToSchema)]
pub struct StatusEvent {
    run_id: Uuid,
    /// 1 for a run's first event, then counting up without gaps.
    #[schema(minimum = 1)]
    seq: u64,
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: StatusTag,
    status: RunStatus,
}

/// A stage of a run started or finished.
#[derive(Serialize, ToSchema)]
pub struct StageEvent {
    run_id: Uuid,
    #[schema(minimum = 1)]
    seq: u64,
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: StageTag,
    stage: Stage,
    state: StageState,
    /// The stage's wall time when finished, 0 when started.
    #[schema(minimum = 0.0)]
    elapsed_ms: f64,
    /// The run's share done.
    #[schema(minimum = 0.0, maximum = 1.0)]
    progress: f64,
}

/// Last message of a run that succeeded: the run as `GET /v1/runs/{id}` answers it.
#[derive(Serialize, ToSchema)]
pub struct ResultEvent {
    run_id: Uuid,
    #[schema(minimum = 1)]
    seq: u64,
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: ResultTag,
    run: Run,
}

/// Last message of a run that failed (`code` as the run's `error.code`) or was canceled
/// (`canceled`).
#[derive(Serialize, ToSchema)]
pub struct ErrorEvent {
    run_id: Uuid,
    #[schema(minimum = 1)]
    seq: u64,
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: ErrorTag,
    code: String,
    message: String,
}

/// A session's decision after one of its batches (or the VLM agents amending it).
#[derive(Serialize, ToSchema)]
pub struct DecisionEvent {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: DecisionTag,
    session: Uuid,
    /// The batch's run.
    batch: Uuid,
    /// The batch's number in its session.
    number: u64,
    decision: Decision,
    changed: bool,
    /// True when the VLM agents amended the fast decision of this batch.
    amended: bool,
    /// From the batch received (its last byte) to this decision sent, ms.
    #[schema(minimum = 0.0)]
    latency_ms: Option<f64>,
    /// The batch's run in process (its `timings_ms.total`), ms.
    #[schema(minimum = 0.0)]
    run_ms: Option<f64>,
}

/// Something the drone of a session must know now.
#[derive(Serialize, ToSchema)]
pub struct AlertEvent {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: AlertTag,
    session: Uuid,
    #[serde(rename = "kind")]
    alert: AlertKind,
    /// The run (batch) that raised it.
    batch: Uuid,
    /// RFC 3339.
    #[schema(format = DateTime)]
    at: String,
    detail: String,
    evidence: AlertEvidence,
}

/// A session closed: nothing follows on its stream.
#[derive(Serialize, ToSchema)]
pub struct ClosedEvent {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: ClosedTag,
    session: Uuid,
    /// `closed by the client`, `idle`, `deleted`.
    reason: String,
}

/// The subscriber read too slowly and missed this many messages.
#[derive(Serialize, ToSchema)]
pub struct LaggedEvent {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: LaggedTag,
    missed: u64,
}

/// First message of a session's stream: the session as `GET /v1/sessions/{id}` answers it.
#[derive(Serialize, ToSchema)]
pub struct SessionGreeting {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: SessionTag,
    session: Session,
}

/// A batch sent on the stream was stored as a run.
#[derive(Serialize, ToSchema)]
pub struct BatchAccepted {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: AcceptedTag,
    /// The batch's run.
    batch: Uuid,
    /// The batch's number in its session.
    number: u64,
}

/// A batch sent on the stream was refused, with the problem a post would get; the
/// stream stays open.
#[derive(Serialize, ToSchema)]
pub struct BatchRefused {
    #[serde(rename = "type")]
    #[schema(inline)]
    kind: RefusedTag,
    problem: Problem,
    /// Seconds to wait before sending it again, when the queue or the memory is full.
    #[serde(skip_serializing_if = "Option::is_none")]
    retry_after_s: Option<u64>,
}

/// One message of `GET /v1/runs/{id}/events`.
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
#[schema(discriminator(property_name = "type", mapping(
    ("status" = "#/components/schemas/StatusEvent"),
    ("stage" = "#/components/schemas/StageEvent"),
    ("result" = "#/components/schemas/ResultEvent"),
    ("error" = "#/components/schemas/ErrorEvent"),
)))]
pub enum EventMessage {
    Status(StatusEvent),
    Stage(StageEvent),
    Result(ResultEvent),
    Error(ErrorEvent),
}

/// One message of `GET /v1/events`: every run's events, and the sessions' decisions,
/// alerts and closings.
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
#[schema(discriminator(property_name = "type", mapping(
    ("status" = "#/components/schemas/StatusEvent"),
    ("stage" = "#/components/schemas/StageEvent"),
    ("result" = "#/components/schemas/ResultEvent"),
    ("error" = "#/components/schemas/ErrorEvent"),
    ("decision" = "#/components/schemas/DecisionEvent"),
    ("alert" = "#/components/schemas/AlertEvent"),
    ("closed" = "#/components/schemas/ClosedEvent"),
    ("lagged" = "#/components/schemas/LaggedEvent"),
)))]
pub enum LiveMessage {
    Status(StatusEvent),
    Stage(StageEvent),
    Result(ResultEvent),
    Error(ErrorEvent),
    Decision(DecisionEvent),
    Alert(AlertEvent),
    Closed(ClosedEvent),
    Lagged(LaggedEvent),
}

/// One message the server sends on `GET /v1/sessions/{id}/stream`.
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
#[schema(discriminator(property_name = "type", mapping(
    ("session" = "#/components/schemas/SessionGreeting"),
    ("accepted" = "#/components/schemas/BatchAccepted"),
    ("refused" = "#/components/schemas/BatchRefused"),
    ("decision" = "#/components/schemas/DecisionEvent"),
    ("alert" = "#/components/schemas/AlertEvent"),
    ("closed" = "#/components/schemas/ClosedEvent"),
    ("lagged" = "#/components/schemas/LaggedEvent"),
)))]
pub enum SessionMessage {
    Session(SessionGreeting),
    Accepted(BatchAccepted),
    Refused(BatchRefused),
    Decision(DecisionEvent),
    Alert(AlertEvent),
    Closed(ClosedEvent),
    Lagged(LaggedEvent),
}

/// The header of a batch a client sends on a session's stream (a text message), followed
/// by `frames` binary messages (the frames, oldest first) and `depth` (their depth maps).
#[derive(Serialize, ToSchema)]
pub struct StreamBatchHeader {
    #[schema(minimum = 1, maximum = 16)]
    frames: u32,
    /// At most one per frame.
    #[schema(minimum = 0, maximum = 16)]
    depth: Option<u32>,
    /// The batch's own options, over the session's.
    #[schema(value_type = Option<crate::pipeline::options::RunOptions>)]
    options: Option<serde_json::Value>,
}
