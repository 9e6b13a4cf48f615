//! The run's domain: where a run is in its life, why it failed, how far it
//! has come, and the events it sends. Runner, store and HTTP speak these
//! types; none of them owns them.

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

/// The stages of a run, in order (docs/api.md, "Progress over WebSocket").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Decode,
    Depth,
    Gradient,
    Elevation,
    Detect,
    Refine,
    DetectRefined,
    Motion,
    Fuse,
    Zones,
    Rank,
    Render,
}

impl Stage {
    pub const ALL: [Stage; 12] = [
        Stage::Decode,
        Stage::Depth,
        Stage::Gradient,
        Stage::Elevation,
        Stage::Detect,
        Stage::Refine,
        Stage::DetectRefined,
        Stage::Motion,
        Stage::Fuse,
        Stage::Zones,
        Stage::Rank,
        Stage::Render,
    ];

    /// The name used in events and `timings_ms`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::Depth => "depth",
            Stage::Gradient => "gradient",
            Stage::Elevation => "elevation",
            Stage::Detect => "detect",
            Stage::Refine => "refine",
            Stage::DetectRefined => "detect_refined",
            Stage::Motion => "motion",
            Stage::Fuse => "fuse",
            Stage::Zones => "zones",
            Stage::Rank => "rank",
            Stage::Render => "render",
        }
    }

    /// Share of the run done when this stage has finished (for progress bars).
    pub fn progress_after(self) -> f64 {
        let position = Stage::ALL.iter().position(|s| *s == self).unwrap_or(0);
        (position + 1) as f64 / Stage::ALL.len() as f64
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StageState {
    Started,
    Finished,
}

/// How many times a run may be started before an interruption fails it for good.
pub const MAX_ATTEMPTS: u32 = 3;

/// Where a run is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    /// Accepted and stored, waiting for a run task.
    Queued,
    /// A run task is executing it.
    Running,
    /// Finished with a result.
    Succeeded,
    /// Finished with an error.
    Failed,
    /// Canceled by the client. Never stored: a canceled run is deleted; seen in events
    /// (the `canceled` error) and accepted as a filter.
    Canceled,
}

impl RunStatus {
    pub const ALL: [RunStatus; 5] = [
        RunStatus::Queued,
        RunStatus::Running,
        RunStatus::Succeeded,
        RunStatus::Failed,
        RunStatus::Canceled,
    ];

    /// The name used in JSON, in the database and in `?status=`.
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Queued => "queued",
            RunStatus::Running => "running",
            RunStatus::Succeeded => "succeeded",
            RunStatus::Failed => "failed",
            RunStatus::Canceled => "canceled",
        }
    }

    pub fn parse(name: &str) -> Option<RunStatus> {
        RunStatus::ALL.into_iter().find(|s| s.as_str() == name)
    }

    /// True once the run has ended and will not change any more.
    pub fn is_final(self) -> bool {
        matches!(self, RunStatus::Succeeded | RunStatus::Failed | RunStatus::Canceled)
    }
}

/// Why a run failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunFailure {
    /// A stable code: `invalid_batch`, `internal`, `interrupted`, `storage`.
    pub code: String,
    /// What went wrong, in words.
    pub message: String,
}

impl RunFailure {
    pub fn new(code: &str, message: impl Into<String>) -> Self {
        Self {
            code: code.to_string(),
            message: message.into(),
        }
    }
}

/// One progress message of a run (docs/api.md, "Progress over WebSocket"); the API
/// document states the messages in `http::messages`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum RunEvent {
    /// The run changed status (`queued`, `running`).
    Status { status: RunStatus },
    /// A stage started or finished.
    Stage {
        stage: Stage,
        state: StageState,
        /// The stage's wall time when finished, 0 when started.
        elapsed_ms: f64,
        /// The run's share done, in [0, 1].
        progress: f64,
    },
    /// Last message of a run that succeeded: the run as `GET /v1/runs/{id}` answers it.
    Result { run: serde_json::Value },
    /// Last message of a run that failed or was canceled.
    Error { code: String, message: String },
}

impl RunEvent {
    /// The final event: nothing follows it.
    pub fn is_terminal(&self) -> bool {
        matches!(self, RunEvent::Result { .. } | RunEvent::Error { .. })
    }

    /// The error event of a canceled run.
    pub fn canceled() -> Self {
        RunEvent::Error {
            code: "canceled".into(),
            message: "the run was canceled".into(),
        }
    }
}

/// A message as it goes over the wire: the event with its run and its place in the run's history.
#[derive(Debug, Clone, Serialize)]
pub struct EventMessage {
    pub run_id: Uuid,
    /// 1 for a run's first event, then counting up without gaps.
    pub seq: u64,
    #[serde(flatten)]
    pub event: RunEvent,
}

/// An event ready to send: its JSON text and where it belongs.
#[derive(Debug, Clone)]
pub struct SentEvent {
    pub run_id: Uuid,
    pub seq: u64,
    pub json: Arc<str>,
    /// True for `result` and `error`, the last event of a run.
    pub terminal: bool,
}

impl SentEvent {
    pub fn new(run_id: Uuid, seq: u64, event: RunEvent) -> Self {
        let terminal = event.is_terminal();
        let json = serde_json::to_string(&EventMessage { run_id, seq, event }).unwrap_or_else(|e| {
            // Serialising plain data cannot fail; say so in the stream if it ever does.
            format!(r#"{{"run_id":"{run_id}","seq":{seq},"type":"error","code":"internal","message":"{e}"}}"#)
        });
        Self {
            run_id,
            seq,
            json: json.into(),
            terminal,
        }
    }
}

/// How far a run has come.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Progress {
    /// The stage running or last finished; null before the first.
    pub stage: Option<Stage>,
    /// Share done, in [0, 1].
    pub fraction: f64,
}

/// A time in milliseconds since the Unix epoch as RFC 3339 UTC with milliseconds,
/// as every timestamp of the API reads.
pub fn timestamp(ms: i64) -> String {
    let format =
        time::macros::format_description!("[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z");
    time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ms) * 1_000_000)
        .ok()
        .and_then(|t| t.format(&format).ok())
        .unwrap_or_else(|| ms.to_string())
}
