//! What the store keeps, whatever keeps it: a run's record, what goes in and
//! comes out of the store, and its errors. Plain types; the SQL is in
//! [`super::sqlite`], the bytes behind [`super::blobs`].

use std::collections::BTreeMap;

use uuid::Uuid;

use crate::domain::{RunFailure, RunStatus};
use crate::pipeline::camera::GeoPosition;
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::RunResult;
use crate::runner::pool::JournalError;
use crate::session::{Alert, Decision, SessionBatch, SessionPose, SessionSettings, SessionStatus};

pub use crate::runner::ARTIFACT_NAMES;

/// The fixed artifact name equal to `name`, if any.
pub fn artifact_name(name: &str) -> Option<&'static str> {
    ARTIFACT_NAMES.iter().copied().find(|n| *n == name)
}

/// Where a run's picture is served. Part of the record: a stored result names its
/// pictures by these URLs (they are in the rows already written).
pub fn artifact_url(id: Uuid, name: &str) -> String {
    format!("/v1/runs/{id}/artifacts/{name}")
}

/// Why the store could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("file system: {0}")]
    Io(#[from] std::io::Error),
    #[error("stored data is damaged: {0}")]
    Corrupt(String),
    /// `--database-url` names no database this service can use.
    #[error("--database-url: {0}")]
    DatabaseUrl(String),
    /// `--blob-store` names no object store this service can use.
    #[error("{0}")]
    BlobStore(String),
    /// A batch for a session that is closed (or gone).
    #[error("session {0} is closed: it takes no more batches; open a new session")]
    SessionClosed(Uuid),
    /// A value that could not be written as JSON: a bug, not a passing fault.
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
}

impl StoreError {
    /// True when the storage cannot take writes (disk full, read-only, I/O failing, the
    /// database server out of reach or out of room): the service is unavailable for new
    /// runs, not broken, and recovers with the storage.
    pub fn is_storage_unavailable(&self) -> bool {
        // ENOSPC, EROFS, EDQUOT, EIO; ECONNREFUSED, ECONNRESET, EPIPE, ETIMEDOUT (a
        // database server gone); an object store that failed.
        let os_error = |e: &std::io::Error| {
            matches!(e.raw_os_error(), Some(28 | 30 | 122 | 5 | 111 | 104 | 32 | 110))
                || e.get_ref()
                    .is_some_and(|inner| inner.is::<super::objects::ObjectStoreFailed>())
        };
        match self {
            StoreError::Io(e) => os_error(e),
            StoreError::Database(sqlx::Error::Io(e)) => os_error(e),
            StoreError::Database(sqlx::Error::Database(e)) => match engine_code(e.as_ref()) {
                // SQLite's primary result codes are the low byte of the extended ones:
                // IOERR 10, FULL 13, READONLY 8, CANTOPEN 14.
                EngineCode::Sqlite(code) => matches!(code & 0xff, 8 | 10 | 13 | 14),
                // SQLSTATE class 53, insufficient resources (disk full, out of memory,
                // too many connections); 57P01-03, the server shutting down or starting.
                EngineCode::Postgres(state) => state.starts_with("53") || state.starts_with("57P"),
            },
            _ => false,
        }
    }

    /// True when trying again later may succeed: storage unavailable, or the database
    /// busy (a lock, a serialization conflict, a deadlock) or its pool timed out.
    pub fn is_transient(&self) -> bool {
        let busy = match self {
            StoreError::Database(sqlx::Error::PoolTimedOut) => true,
            StoreError::Database(sqlx::Error::Database(e)) => match engine_code(e.as_ref()) {
                // SQLITE_BUSY 5, SQLITE_LOCKED 6.
                EngineCode::Sqlite(code) => matches!(code & 0xff, 5 | 6),
                // 40001 serialization failure, 40P01 deadlock, 55P03 lock not available.
                EngineCode::Postgres(state) => matches!(state.as_str(), "40001" | "40P01" | "55P03"),
            },
            _ => false,
        };
        busy || self.is_storage_unavailable()
    }
}

/// A database error's code in its engine's terms.
enum EngineCode {
    /// SQLite's extended result code.
    Sqlite(i32),
    /// Postgres' SQLSTATE.
    Postgres(String),
}

fn engine_code(error: &dyn sqlx::error::DatabaseError) -> EngineCode {
    let code = error.code().unwrap_or_default();
    if error.try_downcast_ref::<sqlx::postgres::PgDatabaseError>().is_some() {
        EngineCode::Postgres(code.into_owned())
    } else {
        EngineCode::Sqlite(code.parse().unwrap_or(0))
    }
}

impl From<StoreError> for JournalError {
    fn from(error: StoreError) -> Self {
        if error.is_transient() {
            JournalError::Unavailable(error.to_string())
        } else {
            JournalError::Permanent(error.to_string())
        }
    }
}

/// The size of a run's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    pub count: u32,
    pub width: u32,
    pub height: u32,
}

/// A run as stored. How the API shows it is `http`'s business (its `Run`).
#[derive(Debug)]
pub struct RunRecord {
    pub id: Uuid,
    /// Never [`RunStatus::Canceled`]: a canceled run is deleted, not stored.
    pub status: RunStatus,
    /// Milliseconds since the Unix epoch.
    pub created_at_ms: i64,
    pub started_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    /// The effective options (method filled in); their labels are the run's.
    pub options: RunOptions,
    pub frames: FrameInfo,
    /// How many times a worker started the run (restarts re-run interrupted runs).
    pub attempts: u32,
    /// Once the run succeeded.
    pub result: Option<RunResult>,
    /// Once the run failed.
    pub error: Option<RunFailure>,
    /// The session the run is a batch of, and its place there.
    pub session: Option<SessionBatch>,
    /// The session's decision after this batch, once made.
    pub decision: Option<Decision>,
}

/// A run about to be stored, its batch already written by [`super::Store::write_inputs`].
pub struct NewRun<'a> {
    pub id: Uuid,
    /// Effective options (method filled in).
    pub options: &'a RunOptions,
    pub frames: FrameInfo,
    /// The active session it is a batch of; its number there is given at insertion.
    pub session: Option<Uuid>,
}

/// Which runs to list.
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    pub status: Option<RunStatus>,
    /// Every pair must match.
    pub labels: Vec<(String, String)>,
    /// Only the batches of this session.
    pub session: Option<Uuid>,
    /// Only runs older than this position (from a cursor).
    pub before: Option<i64>,
    pub limit: u32,
}

/// One page of runs, newest first.
pub struct RunPage {
    pub runs: Vec<RunRecord>,
    /// The position to continue from, when there are more.
    pub next: Option<i64>,
}

/// What was found at start.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Runs to queue again, oldest first.
    pub queued: Vec<QueuedRun>,
    /// Runs failed because they were interrupted too often.
    pub failed: Vec<Uuid>,
    /// Folders of batches whose run was never stored, removed.
    pub orphans_removed: usize,
}

/// A run queued again at start.
#[derive(Debug)]
pub struct QueuedRun {
    pub id: Uuid,
    /// Its effective options.
    pub options: RunOptions,
    pub session: Option<SessionBatch>,
    pub created_at_ms: i64,
}

impl From<RunRecord> for QueuedRun {
    fn from(run: RunRecord) -> Self {
        QueuedRun {
            id: run.id,
            options: run.options,
            session: run.session,
            created_at_ms: run.created_at_ms,
        }
    }
}

/// A session as stored. How the API shows it is `http`'s business.
#[derive(Debug, Clone)]
pub struct SessionRecord {
    pub id: Uuid,
    pub status: SessionStatus,
    pub created_at_ms: i64,
    pub last_batch_at_ms: Option<i64>,
    pub closed_at_ms: Option<i64>,
    pub close_reason: Option<String>,
    /// Batches posted so far.
    pub batches: u64,
    /// The run options every batch shares, as posted.
    pub options: serde_json::Value,
    pub settings: SessionSettings,
    pub labels: BTreeMap<String, String>,
    pub decision: Option<Decision>,
    /// The number of the batch that made the decision (0: none yet).
    pub decided_batch: u64,
    /// Latest first.
    pub alerts: Vec<Alert>,
    /// The refined prompts of the last VLM round.
    pub prompts: Option<Vec<String>>,
    pub vlm_at_ms: Option<i64>,
    /// The origin of the session's ground plane.
    pub origin: Option<GeoPosition>,
    /// The pose its batches found (none before this was kept).
    pub pose: Option<SessionPose>,
}

/// A session about to be stored.
pub struct NewSession<'a> {
    pub id: Uuid,
    pub options: &'a serde_json::Value,
    pub settings: &'a SessionSettings,
    pub labels: &'a BTreeMap<String, String>,
}

/// Which sessions to list.
#[derive(Debug, Clone, Default)]
pub struct SessionFilter {
    pub status: Option<SessionStatus>,
    pub labels: Vec<(String, String)>,
    pub before: Option<i64>,
    pub limit: u32,
}

/// One page of sessions, newest first.
pub struct SessionPage {
    pub sessions: Vec<SessionRecord>,
    pub next: Option<i64>,
}

/// A succeeded batch of a session, to rebuild its evidence after a restart.
#[derive(Debug)]
pub struct DecidedBatch {
    pub id: Uuid,
    pub number: u64,
    pub created_at_ms: i64,
    pub options: RunOptions,
    pub frames: FrameInfo,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_fixed_artifact_names_are_accepted() {
        assert_eq!(artifact_name("overlay"), Some("overlay"));
        assert_eq!(artifact_name("../seesay.db"), None);
        assert_eq!(artifact_name("overlay.png"), None);
    }
}
