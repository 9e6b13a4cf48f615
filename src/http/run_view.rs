//! A run as the API answers it, made from the store's record. Here rather than in
//! the store so that the API's shape (times as text, progress, the JSON and its
//! schema) changes without touching what is stored.

use std::collections::BTreeMap;

use serde::Serialize;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::domain::{Progress, RunFailure, RunStatus, Stage};
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::RunResult;
use crate::session::{Decision, SessionBatch};
use crate::store::{self, RunRecord};

/// The size of a run's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct FrameInfo {
    pub count: u32,
    pub width: u32,
    pub height: u32,
}

/// A run as the API answers it.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Run {
    pub id: Uuid,
    pub status: RunStatus,
    /// RFC 3339, UTC.
    #[schema(format = DateTime)]
    pub created_at: String,
    #[schema(format = DateTime)]
    pub started_at: Option<String>,
    #[schema(format = DateTime)]
    pub finished_at: Option<String>,
    pub labels: BTreeMap<String, String>,
    /// The effective options: what the client gave, defaults filled in, `method` chosen
    /// and `motion.enabled` decided.
    pub options: RunOptions,
    pub frames: FrameInfo,
    pub progress: Progress,
    /// How many times a worker started the run (restarts re-run interrupted runs).
    pub attempts: u32,
    /// Once the run succeeded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<RunResult>,
    /// Once the run failed or was canceled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<RunFailure>,
    /// The session this run is a batch of, and its number there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub session: Option<SessionBatch>,
    /// The session's decision after this batch, once made.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decision: Option<Decision>,
}

impl From<RunRecord> for Run {
    /// The run as stored; an active run's live progress is the caller's to add.
    fn from(record: RunRecord) -> Run {
        let store::FrameInfo { count, width, height } = record.frames;
        let progress = match record.status {
            RunStatus::Succeeded => Progress {
                stage: Some(Stage::Render),
                fraction: 1.0,
            },
            _ => Progress {
                stage: None,
                fraction: 0.0,
            },
        };
        Run {
            id: record.id,
            status: record.status,
            created_at: crate::domain::timestamp(record.created_at_ms),
            started_at: record.started_at_ms.map(crate::domain::timestamp),
            finished_at: record.finished_at_ms.map(crate::domain::timestamp),
            labels: record.options.labels.clone(),
            options: record.options,
            frames: FrameInfo { count, width, height },
            progress,
            attempts: record.attempts,
            result: record.result,
            error: record.error,
            session: record.session,
            decision: record.decision,
        }
    }
}

/// A finished run as its `result` event carries it: as `GET /v1/runs/{id}` answers it.
/// Handed to the store's journal ([`store::Store::journal`]) for the worker pool.
pub fn json(record: RunRecord) -> serde_json::Result<serde_json::Value> {
    serde_json::to_value(Run::from(record))
}
