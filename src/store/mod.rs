//! SQLite through sqlx: runs, their events and their stored pictures.
//!
//! Layout of `--data-dir`:
//! - `seesay.db` (WAL mode, `synchronous = FULL`: a run answered 202 survives
//!   a power cut, not only a crash of the process), holding the runs, their
//!   labels and their events.
//! - `runs/<id>/inputs/{frame,depth}-<position>`: the posted images, byte for
//!   byte, written and synced before the run's row is inserted, so a stored run
//!   always has its batch. Files, not BLOBs: a 10 MiB batch through SQLite was
//!   copied four times and written twice (WAL, then checkpoint), and the
//!   checkpoint landed on an unlucky request's commit (`seesay-load`: 202 p99
//!   112 ms before, see README). The `run_inputs` table of migration 0001 held
//!   them before; [`Store::open`] moves whatever an older folder left there.
//! - `runs/<id>/<artifact>.png`: the pictures of a finished run, each written
//!   to a temporary file, synced and renamed into place before the run's row
//!   says it succeeded.
//!
//! After a run ends its context frames are dropped; the decision frame (and
//! its depth map) and every picture stay until the run is deleted. A folder
//! left without a row (the service stopped between writing a batch and
//! storing its run) is removed at the next start.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use bytes::Bytes;
use serde::Serialize;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteRow, SqliteSynchronous};
use sqlx::{QueryBuilder, Row, Sqlite, SqlitePool};
use thiserror::Error;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::domain::{Progress, RunFailure, RunStatus, SentEvent, Stage, MAX_ATTEMPTS};
use crate::pipeline::decode::EncodedBatch;
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::{ArtifactRef, RunResult};
use crate::runner::pool::{JournalError, RunJournal, RunOutcome};

pub use crate::runner::ARTIFACT_NAMES;

/// The fixed artifact name equal to `name`, if any.
pub fn artifact_name(name: &str) -> Option<&'static str> {
    ARTIFACT_NAMES.iter().copied().find(|n| *n == name)
}

/// Where a run's picture is served.
pub fn artifact_url(id: Uuid, name: &str) -> String {
    format!("/v1/runs/{id}/artifacts/{name}")
}

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("file system: {0}")]
    Io(#[from] std::io::Error),
    #[error("stored data is damaged: {0}")]
    Corrupt(String),
}

impl StoreError {
    /// True when the data folder cannot take writes (disk full, read-only, I/O failing):
    /// the service is unavailable for new runs, not broken, and recovers with the storage.
    pub fn is_storage_unavailable(&self) -> bool {
        // ENOSPC, EROFS, EDQUOT, EIO.
        let os_error = |e: &std::io::Error| matches!(e.raw_os_error(), Some(28 | 30 | 122 | 5));
        match self {
            StoreError::Io(e) => os_error(e),
            StoreError::Database(sqlx::Error::Io(e)) => os_error(e),
            StoreError::Database(sqlx::Error::Database(e)) => {
                // SQLite's primary result codes are the low byte of the extended ones:
                // IOERR 10, FULL 13, READONLY 8, CANTOPEN 14.
                let code = e.code().and_then(|c| c.parse::<i32>().ok()).unwrap_or(0);
                matches!(code & 0xff, 8 | 10 | 13 | 14)
            }
            _ => false,
        }
    }

    /// True when trying again later may succeed: storage unavailable, or the database
    /// busy or its pool timed out.
    pub fn is_transient(&self) -> bool {
        let busy = match self {
            StoreError::Database(sqlx::Error::PoolTimedOut) => true,
            StoreError::Database(sqlx::Error::Database(e)) => {
                // SQLITE_BUSY 5, SQLITE_LOCKED 6.
                let code = e.code().and_then(|c| c.parse::<i32>().ok()).unwrap_or(0);
                matches!(code & 0xff, 5 | 6)
            }
            _ => false,
        };
        busy || self.is_storage_unavailable()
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

/// A store error as the journal reports it.
fn journal(error: impl Into<StoreError>) -> JournalError {
    error.into().into()
}

/// JSON that cannot be written or read back is a bug or damage, not a passing fault.
fn journal_json(error: serde_json::Error) -> JournalError {
    JournalError::Permanent(format!("JSON: {error}"))
}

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
    /// The effective options: what the client gave, defaults filled in, `method` chosen.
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
}

/// A run about to be stored, its batch already written by [`Store::write_inputs`].
pub struct NewRun<'a> {
    pub id: Uuid,
    /// Effective options (method filled in).
    pub options: &'a RunOptions,
    pub frames: FrameInfo,
}

/// Which runs to list.
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    pub status: Option<RunStatus>,
    /// Every pair must match.
    pub labels: Vec<(String, String)>,
    /// Only runs older than this position (from a cursor).
    pub before: Option<i64>,
    pub limit: u32,
}

/// One page of runs, newest first.
pub struct RunPage {
    pub runs: Vec<Run>,
    /// The position to continue from, when there are more.
    pub next: Option<i64>,
}

/// What was found at start.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Runs to queue again, oldest first, with their effective options.
    pub queued: Vec<(Uuid, RunOptions)>,
    /// Runs failed because they were interrupted too often.
    pub failed: Vec<Uuid>,
    /// Folders of batches whose run was never stored, removed.
    pub orphans_removed: usize,
}

/// The database and the picture folder.
#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
    runs_dir: PathBuf,
}

/// The columns a [`Run`] is read from (a macro: sqlx takes only literal SQL).
macro_rules! run_columns {
    () => {
        "seq, id, status, created_at_ms, started_at_ms, finished_at_ms, attempts, options, \
         frame_count, width, height, result, error_code, error_message"
    };
}
const RUN_COLUMNS: &str = run_columns!();
const SELECT_RUN: &str = concat!("SELECT ", run_columns!(), " FROM runs WHERE id = ?");

impl Store {
    /// Opens (creating if needed) the database in `data_dir` and applies the migrations.
    pub async fn open(data_dir: &Path) -> Result<Store, StoreError> {
        let runs_dir = data_dir.join("runs");
        tokio::fs::create_dir_all(&runs_dir).await?;
        let options = SqliteConnectOptions::new()
            .filename(data_dir.join("seesay.db"))
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            // Rows are small now that the images are files: 4 KiB pages, not the 64 KiB
            // that suited BLOBs, so a status update writes 4 KiB to the WAL, not 64.
            // (A data folder made with 64 KiB pages keeps them; both work.)
            .page_size(4096)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await?;
        sqlx::migrate!().run(&pool).await?;
        let store = Store { pool, runs_dir };
        store.move_inputs_out_of_the_database().await?;
        Ok(store)
    }

    /// Data folders written before the inputs became files hold them in `run_inputs`:
    /// moves them out, a run at a time, so an upgrade loses no batch.
    async fn move_inputs_out_of_the_database(&self) -> Result<(), StoreError> {
        let ids: Vec<String> = sqlx::query_scalar("SELECT DISTINCT run_id FROM run_inputs")
            .fetch_all(&self.pool)
            .await?;
        for id in ids {
            let uuid = Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt(format!("run id {id:?}: {e}")))?;
            let rows = sqlx::query("SELECT kind, position, bytes FROM run_inputs WHERE run_id = ?")
                .bind(&id)
                .fetch_all(&self.pool)
                .await?;
            let mut files = Vec::with_capacity(rows.len());
            for row in rows {
                let kind: String = row.try_get("kind")?;
                let position: i64 = row.try_get("position")?;
                let bytes: Vec<u8> = row.try_get("bytes")?;
                files.push((input_file_name(&kind, position as usize), Bytes::from(bytes)));
            }
            self.write_files(self.inputs_dir(uuid), files).await?;
            sqlx::query("DELETE FROM run_inputs WHERE run_id = ?")
                .bind(&id)
                .execute(&self.pool)
                .await?;
        }
        Ok(())
    }

    /// Checks the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Writes a batch's images exactly as posted, each synced, into the folder of run `id`.
    /// Its run is stored after this ([`Store::insert_run`]); until then nothing lists it.
    pub async fn write_inputs(&self, id: Uuid, batch: &EncodedBatch) -> Result<(), StoreError> {
        let files = [("frame", &batch.frames), ("depth", &batch.depth)]
            .into_iter()
            .flat_map(|(kind, images)| {
                images
                    .iter()
                    .enumerate()
                    .map(move |(position, bytes)| (input_file_name(kind, position), bytes.clone()))
            })
            .collect();
        self.write_files(self.inputs_dir(id), files).await
    }

    /// Removes what [`Store::write_inputs`] wrote for a batch that was then refused.
    pub async fn discard_inputs(&self, id: Uuid) -> Result<(), StoreError> {
        self.remove_pictures(id).await
    }

    /// Stores a new queued run whose batch [`Store::write_inputs`] wrote.
    pub async fn insert_run(&self, new: NewRun<'_>) -> Result<Run, StoreError> {
        let options = serde_json::to_string(new.options).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let id = new.id.to_string();
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "INSERT INTO runs (id, status, created_at_ms, options, frame_count, width, height) \
             VALUES (?, 'queued', ?, ?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(now)
        .bind(&options)
        .bind(new.frames.count)
        .bind(new.frames.width)
        .bind(new.frames.height)
        .execute(&mut *tx)
        .await?;
        for (key, value) in &new.options.labels {
            sqlx::query("INSERT INTO run_labels (run_id, key, value) VALUES (?, ?, ?)")
                .bind(&id)
                .bind(key)
                .bind(value)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(Run {
            id: new.id,
            status: RunStatus::Queued,
            created_at: format_ms(now),
            started_at: None,
            finished_at: None,
            labels: new.options.labels.clone(),
            options: new.options.clone(),
            frames: new.frames,
            progress: Progress {
                stage: None,
                fraction: 0.0,
            },
            attempts: 0,
            result: None,
            error: None,
        })
    }

    /// The run with this id.
    pub async fn get_run(&self, id: Uuid) -> Result<Option<Run>, StoreError> {
        let row = sqlx::query(SELECT_RUN)
            .bind(id.to_string())
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(run_from_row).transpose()
    }

    /// A page of runs, newest first.
    pub async fn list_runs(&self, filter: &RunFilter) -> Result<RunPage, StoreError> {
        let mut query: QueryBuilder<Sqlite> = QueryBuilder::new(format!("SELECT {RUN_COLUMNS} FROM runs WHERE 1 = 1"));
        if let Some(status) = filter.status {
            query.push(" AND status = ").push_bind(status.as_str());
        }
        for (key, value) in &filter.labels {
            query
                .push(" AND EXISTS (SELECT 1 FROM run_labels l WHERE l.run_id = runs.id AND l.key = ")
                .push_bind(key.clone())
                .push(" AND l.value = ")
                .push_bind(value.clone())
                .push(")");
        }
        if let Some(before) = filter.before {
            query.push(" AND seq < ").push_bind(before);
        }
        query
            .push(" ORDER BY seq DESC LIMIT ")
            .push_bind(i64::from(filter.limit) + 1);
        let rows = query.build().fetch_all(&self.pool).await?;
        let mut runs = Vec::with_capacity(rows.len());
        let mut last_seq = None;
        for row in rows.iter().take(filter.limit as usize) {
            runs.push(run_from_row(row)?);
            last_seq = Some(row.try_get::<i64, _>("seq")?);
        }
        let next = if rows.len() > filter.limit as usize {
            last_seq
        } else {
            None
        };
        Ok(RunPage { runs, next })
    }

    /// Deletes a run and everything stored for it; false when there was none.
    pub async fn delete_run(&self, id: Uuid) -> Result<bool, StoreError> {
        // The row first: once it is gone the run can neither be read nor recovered, and
        // files left by a failure below are removed as an orphan folder at the next start.
        let deleted = sqlx::query("DELETE FROM runs WHERE id = ?")
            .bind(id.to_string())
            .execute(&self.pool)
            .await?
            .rows_affected()
            > 0;
        if let Err(error) = self.remove_pictures(id).await {
            tracing::warn!(run_id = %id, %error, "could not remove a deleted run's files; removed at the next start");
        }
        Ok(deleted)
    }

    async fn remove_pictures(&self, id: Uuid) -> Result<(), StoreError> {
        match tokio::fs::remove_dir_all(self.run_dir(id)).await {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e.into()),
            _ => Ok(()),
        }
    }

    /// The stored events of a run's last attempt (without the final one), in order.
    pub async fn events(&self, id: Uuid) -> Result<Vec<SentEvent>, StoreError> {
        let rows = sqlx::query("SELECT seq, body FROM events WHERE run_id = ? ORDER BY seq")
            .bind(id.to_string())
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|row| {
                Ok(SentEvent {
                    run_id: id,
                    seq: row.try_get::<i64, _>("seq")? as u64,
                    json: row.try_get::<String, _>("body")?.into(),
                    terminal: false,
                })
            })
            .collect()
    }

    /// The bytes of a stored picture, when the run has it.
    pub async fn artifact(&self, id: Uuid, name: &'static str) -> Result<Option<Vec<u8>>, StoreError> {
        match tokio::fs::read(self.run_dir(id).join(format!("{name}.png"))).await {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    /// At start: queued runs stay queued, interrupted runs are queued again, and a run
    /// interrupted for the third time fails.
    pub async fn recover(&self) -> Result<Recovery, StoreError> {
        let mut tx = self.pool.begin().await?;
        let rows = sqlx::query(
            "SELECT id, status, attempts, options FROM runs WHERE status IN ('queued', 'running') ORDER BY seq",
        )
        .fetch_all(&mut *tx)
        .await?;
        let mut recovery = Recovery::default();
        for row in rows {
            let id: String = row.try_get("id")?;
            let uuid = Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt(format!("run id {id:?}: {e}")))?;
            let status: String = row.try_get("status")?;
            let attempts: i64 = row.try_get("attempts")?;
            if status == "running" && attempts >= i64::from(MAX_ATTEMPTS) {
                let message = format!(
                    "the run was interrupted {attempts} times (the service stopped while it ran); \
                     it is not retried again"
                );
                sqlx::query(
                    "UPDATE runs SET status = 'failed', error_code = 'interrupted', error_message = ?, \
                     finished_at_ms = ? WHERE id = ?",
                )
                .bind(message)
                .bind(now_ms())
                .bind(&id)
                .execute(&mut *tx)
                .await?;
                recovery.failed.push(uuid);
                continue;
            }
            sqlx::query("UPDATE runs SET status = 'queued', started_at_ms = NULL WHERE id = ?")
                .bind(&id)
                .execute(&mut *tx)
                .await?;
            // The interrupted attempt's events would contradict the new attempt's.
            sqlx::query("DELETE FROM events WHERE run_id = ?")
                .bind(&id)
                .execute(&mut *tx)
                .await?;
            let options: String = row.try_get("options")?;
            let options: RunOptions =
                serde_json::from_str(&options).map_err(|e| StoreError::Corrupt(format!("options of run {id}: {e}")))?;
            recovery.queued.push((uuid, options));
        }
        tx.commit().await?;
        recovery.orphans_removed = self.remove_orphan_folders().await?;
        Ok(recovery)
    }

    /// Removes the folders of runs that have no row: batches written by a service that
    /// stopped before it stored their run (or refused and not yet cleaned).
    async fn remove_orphan_folders(&self) -> Result<usize, StoreError> {
        let stored: std::collections::HashSet<String> = sqlx::query_scalar("SELECT id FROM runs")
            .fetch_all(&self.pool)
            .await?
            .into_iter()
            .collect();
        let mut removed = 0;
        let mut entries = tokio::fs::read_dir(&self.runs_dir).await?;
        while let Some(entry) = entries.next_entry().await? {
            let name = entry.file_name().to_string_lossy().into_owned();
            // Only folders named by a run id are ours to judge.
            if Uuid::parse_str(&name).is_ok() && !stored.contains(&name) {
                tokio::fs::remove_dir_all(entry.path()).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Deletes finished runs created before `age` ago; answers how many.
    pub async fn delete_older_than(&self, age: Duration) -> Result<usize, StoreError> {
        let cutoff = now_ms() - age.as_millis() as i64;
        let rows = sqlx::query(
            "SELECT id FROM runs WHERE created_at_ms < ? AND status IN ('succeeded', 'failed', 'canceled')",
        )
        .bind(cutoff)
        .fetch_all(&self.pool)
        .await?;
        let mut deleted = 0;
        for row in rows {
            let id: String = row.try_get("id")?;
            if let Ok(id) = Uuid::parse_str(&id) {
                if self.delete_run(id).await? {
                    deleted += 1;
                }
            }
        }
        Ok(deleted)
    }

    fn run_dir(&self, id: Uuid) -> PathBuf {
        // The id is a parsed UUID: nothing from the client reaches the path.
        self.runs_dir.join(id.to_string())
    }

    fn inputs_dir(&self, id: Uuid) -> PathBuf {
        self.run_dir(id).join("inputs")
    }

    async fn write_files(&self, dir: PathBuf, files: Vec<(String, Bytes)>) -> Result<(), StoreError> {
        tokio::task::spawn_blocking(move || write_files_atomically(&dir, &files))
            .await
            .map_err(|e| StoreError::Io(std::io::Error::other(e.to_string())))??;
        Ok(())
    }

    /// The context frames (and their depth maps) of a run with `count` frames: all but the last.
    async fn drop_context_frames(&self, id: Uuid, count: usize) -> std::io::Result<()> {
        let dir = self.inputs_dir(id);
        for position in 0..count.saturating_sub(1) {
            for kind in ["frame", "depth"] {
                match tokio::fs::remove_file(dir.join(input_file_name(kind, position))).await {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                    _ => {}
                }
            }
        }
        Ok(())
    }
}

/// The file of the input image of `kind` ("frame" or "depth") at `position` (from 0).
fn input_file_name(kind: &str, position: usize) -> String {
    format!("{kind}-{position}")
}

/// Reads back a name of [`input_file_name`].
fn parse_input_file_name(name: &str) -> Option<(&str, usize)> {
    let (kind, position) = name.split_once('-')?;
    matches!(kind, "frame" | "depth").then_some(())?;
    Some((kind, position.parse().ok()?))
}

/// Writes each file as `.name.tmp`, syncs them and renames them into place, then syncs the folder.
fn write_files_atomically(dir: &Path, files: &[(String, Bytes)]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let temporary = |name: &str| dir.join(format!(".{name}.tmp"));
    // All written before any is synced: the disk gets the batch in one go, not file by file.
    let mut scratch = Vec::new();
    let mut written = Vec::with_capacity(files.len());
    for (name, bytes) in files {
        written.push(write_uncached(&temporary(name), bytes, &mut scratch)?);
    }
    for file in written {
        file.sync_data()?;
    }
    for (name, _) in files {
        std::fs::rename(temporary(name), dir.join(name))?;
    }
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// The alignment O_DIRECT asks of buffers, lengths and offsets (4 KiB covers 512-byte
/// and 4 KiB sectors).
const DIRECT_ALIGN: usize = 4096;

/// Writes a new file around the page cache (O_DIRECT) where the file system allows it,
/// else through it. The bytes are written once to disk and read back rarely, so caching
/// them only costs: on the development machine a buffered 10 MiB batch took 10.6 ms of
/// CPU and 46 ms at p90 to write and sync, O_DIRECT 1.2 ms and 9 ms (README).
fn write_uncached(path: &Path, bytes: &[u8], scratch: &mut Vec<u8>) -> std::io::Result<std::fs::File> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::OpenOptionsExt;
        let direct = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(libc::O_DIRECT)
            .open(path);
        match direct {
            Ok(mut file) => {
                let padded = bytes.len().div_ceil(DIRECT_ALIGN) * DIRECT_ALIGN;
                scratch.clear();
                scratch.resize(padded + DIRECT_ALIGN, 0);
                let start = scratch.as_ptr().align_offset(DIRECT_ALIGN);
                let aligned = &mut scratch[start..start + padded];
                aligned[..bytes.len()].copy_from_slice(bytes);
                aligned[bytes.len()..].fill(0);
                match file.write_all(aligned) {
                    Ok(()) => {
                        // The padding goes: the file is exactly the bytes.
                        file.set_len(bytes.len() as u64)?;
                        return Ok(file);
                    }
                    // EINVAL: the device wants another alignment; write it the plain way.
                    Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {}
                    Err(e) => return Err(e),
                }
            }
            // EINVAL: the file system has no O_DIRECT (tmpfs before Linux 6.6, ...).
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {}
            Err(e) => return Err(e),
        }
    }
    let mut file = std::fs::File::create(path)?;
    file.write_all(bytes)?;
    Ok(file)
}

#[async_trait]
impl RunJournal for Store {
    async fn mark_running(&self, id: Uuid) -> Result<bool, JournalError> {
        let updated = sqlx::query(
            "UPDATE runs SET status = 'running', started_at_ms = ?, attempts = attempts + 1 \
             WHERE id = ? AND status = 'queued'",
        )
        .bind(now_ms())
        .bind(id.to_string())
        .execute(&self.pool)
        .await
        .map_err(journal)?;
        Ok(updated.rows_affected() > 0)
    }

    async fn load_batch(&self, id: Uuid) -> Result<EncodedBatch, JournalError> {
        let dir = self.inputs_dir(id);
        let unreadable = |e: std::io::Error| {
            let message = format!("the stored batch of run {id} cannot be read: {e}");
            if StoreError::Io(e).is_transient() {
                JournalError::Unavailable(message)
            } else {
                JournalError::Permanent(message)
            }
        };
        let mut found: Vec<(String, usize, std::path::PathBuf)> = Vec::new();
        let mut entries = tokio::fs::read_dir(&dir).await.map_err(unreadable)?;
        while let Some(entry) = entries.next_entry().await.map_err(unreadable)? {
            let name = entry.file_name().to_string_lossy().into_owned();
            if let Some((kind, position)) = parse_input_file_name(&name) {
                found.push((kind.to_string(), position, entry.path()));
            }
        }
        found.sort();
        let mut batch = EncodedBatch::default();
        for (kind, _, path) in found {
            let bytes = Bytes::from(tokio::fs::read(&path).await.map_err(unreadable)?);
            match kind.as_str() {
                "frame" => batch.frames.push(bytes),
                _ => batch.depth.push(bytes),
            }
        }
        if batch.frames.is_empty() {
            return Err(JournalError::Permanent(format!(
                "the stored batch of run {id} has no frames"
            )));
        }
        Ok(batch)
    }

    async fn finish(
        &self,
        id: Uuid,
        outcome: &RunOutcome,
        events: &[SentEvent],
    ) -> Result<Option<serde_json::Value>, JournalError> {
        let key = id.to_string();
        let (status, result, failure, names) = match outcome {
            RunOutcome::Succeeded(output) => {
                let pictures: Vec<(&'static str, Bytes)> = output
                    .artifacts
                    .iter()
                    .filter_map(|a| artifact_name(a.name).map(|name| (name, Bytes::from(a.png.clone()))))
                    .collect();
                let names: Vec<&'static str> = pictures.iter().map(|(n, _)| *n).collect();
                let files = pictures
                    .into_iter()
                    .map(|(name, png)| (format!("{name}.png"), png))
                    .collect();
                self.write_files(self.run_dir(id), files).await.map_err(journal)?;
                let mut result = output.result.clone();
                result.artifacts = names
                    .iter()
                    .map(|name| ArtifactRef {
                        name: name.to_string(),
                        url: artifact_url(id, name),
                    })
                    .collect();
                let json = serde_json::to_string(&result).map_err(journal_json)?;
                (RunStatus::Succeeded, Some(json), None, names)
            }
            RunOutcome::Failed(failure) => (RunStatus::Failed, None, Some(failure.clone()), Vec::new()),
        };
        let names = serde_json::to_string(&names).map_err(journal_json)?;
        let mut tx = self.pool.begin().await.map_err(journal)?;
        let updated = sqlx::query(
            "UPDATE runs SET status = ?, finished_at_ms = ?, result = ?, error_code = ?, error_message = ?, \
             artifacts = ? WHERE id = ? AND status = 'running'",
        )
        .bind(status.as_str())
        .bind(now_ms())
        .bind(result)
        .bind(failure.as_ref().map(|f| f.code.clone()))
        .bind(failure.as_ref().map(|f| f.message.clone()))
        .bind(names)
        .bind(&key)
        .execute(&mut *tx)
        .await
        .map_err(journal)?;
        if updated.rows_affected() == 0 {
            // Deleted while it ran: drop what was just written.
            drop(tx);
            self.remove_pictures(id).await.map_err(journal)?;
            return Ok(None);
        }
        sqlx::query("DELETE FROM events WHERE run_id = ?")
            .bind(&key)
            .execute(&mut *tx)
            .await
            .map_err(journal)?;
        for event in events.iter().filter(|e| !e.terminal) {
            sqlx::query("INSERT INTO events (run_id, seq, body) VALUES (?, ?, ?)")
                .bind(&key)
                .bind(event.seq as i64)
                .bind(event.json.as_ref())
                .execute(&mut *tx)
                .await
                .map_err(journal)?;
        }
        let row = sqlx::query(SELECT_RUN)
            .bind(&key)
            .fetch_one(&mut *tx)
            .await
            .map_err(journal)?;
        tx.commit().await.map_err(journal)?;
        let run = run_from_row(&row).map_err(journal)?;
        // Context frames are no longer needed; the decision frame and its depth stay.
        // After the commit: a run that could still be retried keeps its whole batch.
        if let Err(error) = self.drop_context_frames(id, run.frames.count as usize).await {
            tracing::warn!(run_id = %id, %error, "could not drop the context frames of a finished run");
        }
        serde_json::to_value(run).map(Some).map_err(journal_json)
    }

    async fn requeue(&self, id: Uuid) -> Result<(), JournalError> {
        sqlx::query(
            "UPDATE runs SET status = 'queued', started_at_ms = NULL, attempts = MAX(attempts - 1, 0) \
             WHERE id = ? AND status = 'running'",
        )
        .bind(id.to_string())
        .execute(&self.pool)
        .await
        .map_err(journal)?;
        Ok(())
    }
}

fn run_from_row(row: &SqliteRow) -> Result<Run, StoreError> {
    let id: String = row.try_get("id")?;
    let uuid = Uuid::from_str(&id).map_err(|e| StoreError::Corrupt(format!("run id {id:?}: {e}")))?;
    let status: String = row.try_get("status")?;
    let status =
        RunStatus::parse(&status).ok_or_else(|| StoreError::Corrupt(format!("run {id} has status {status:?}")))?;
    let options: String = row.try_get("options")?;
    let options: RunOptions =
        serde_json::from_str(&options).map_err(|e| StoreError::Corrupt(format!("options of run {id}: {e}")))?;
    let result: Option<String> = row.try_get("result")?;
    let result = result
        .map(|text| serde_json::from_str::<RunResult>(&text))
        .transpose()
        .map_err(|e| StoreError::Corrupt(format!("result of run {id}: {e}")))?;
    let error_code: Option<String> = row.try_get("error_code")?;
    let error_message: Option<String> = row.try_get("error_message")?;
    let error = match (status, error_code) {
        (RunStatus::Canceled, _) => Some(RunFailure::new("canceled", "the run was canceled")),
        (_, Some(code)) => Some(RunFailure {
            code,
            message: error_message.unwrap_or_default(),
        }),
        _ => None,
    };
    let progress = match status {
        RunStatus::Succeeded => Progress {
            stage: Some(Stage::Render),
            fraction: 1.0,
        },
        _ => Progress {
            stage: None,
            fraction: 0.0,
        },
    };
    let created: i64 = row.try_get("created_at_ms")?;
    let started: Option<i64> = row.try_get("started_at_ms")?;
    let finished: Option<i64> = row.try_get("finished_at_ms")?;
    Ok(Run {
        id: uuid,
        status,
        created_at: format_ms(created),
        started_at: started.map(format_ms),
        finished_at: finished.map(format_ms),
        labels: options.labels.clone(),
        options,
        frames: FrameInfo {
            count: row.try_get::<i64, _>("frame_count")? as u32,
            width: row.try_get::<i64, _>("width")? as u32,
            height: row.try_get::<i64, _>("height")? as u32,
        },
        progress,
        attempts: row.try_get::<i64, _>("attempts")? as u32,
        result,
        error,
    })
}

fn now_ms() -> i64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    now.as_millis() as i64
}

/// Milliseconds since the epoch as RFC 3339 in UTC.
fn format_ms(ms: i64) -> String {
    let format =
        time::macros::format_description!("[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z");
    time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ms) * 1_000_000)
        .ok()
        .and_then(|t| t.format(&format).ok())
        .unwrap_or_else(|| ms.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(width: u32, height: u32) -> Bytes {
        shaded_png(width, height, 10)
    }

    fn shaded_png(width: u32, height: u32, shade: u8) -> Bytes {
        let image = image::RgbImage::from_pixel(width, height, image::Rgb([shade, 20, 30]));
        let mut out = std::io::Cursor::new(Vec::new());
        image.write_to(&mut out, image::ImageFormat::Png).unwrap();
        Bytes::from(out.into_inner())
    }

    async fn store_with_run(frames: usize) -> (tempfile::TempDir, Store, Uuid) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let batch = EncodedBatch {
            frames: (0..frames).map(|i| shaded_png(8, 6, i as u8)).collect(),
            depth: Vec::new(),
            hazard_mask: None,
        };
        let mut options = RunOptions::default();
        options.labels.insert("drone_id".into(), "d1".into());
        let id = Uuid::now_v7();
        store.write_inputs(id, &batch).await.unwrap();
        store
            .insert_run(NewRun {
                id,
                options: &options,
                frames: FrameInfo {
                    count: frames as u32,
                    width: 8,
                    height: 6,
                },
            })
            .await
            .unwrap();
        (dir, store, id)
    }

    #[tokio::test]
    async fn a_stored_batch_reads_back_byte_for_byte_in_order() {
        // 12 frames: position 10 must come after 9, not after 1.
        let (_dir, store, id) = store_with_run(12).await;
        let batch = store.load_batch(id).await.unwrap();
        let expected: Vec<Bytes> = (0..12).map(|i| shaded_png(8, 6, i)).collect();
        assert_eq!(batch.frames, expected);
        assert!(batch.depth.is_empty());
    }

    #[tokio::test]
    async fn a_batch_whose_run_was_never_stored_is_removed_at_start() {
        let (dir, store, kept) = store_with_run(2).await;
        let orphan = Uuid::now_v7();
        store
            .write_inputs(orphan, &store.load_batch(kept).await.unwrap())
            .await
            .unwrap();
        std::fs::create_dir(dir.path().join("runs/not-a-run")).unwrap();
        let recovery = store.recover().await.unwrap();
        assert_eq!(recovery.orphans_removed, 1);
        assert!(!dir.path().join(format!("runs/{orphan}")).exists());
        assert!(
            dir.path().join("runs/not-a-run").exists(),
            "only folders named by a run id are judged"
        );
        assert_eq!(store.load_batch(kept).await.unwrap().frames.len(), 2);
    }

    #[tokio::test]
    async fn batches_of_an_older_data_folder_move_out_of_the_database() {
        let (dir, store, id) = store_with_run(1).await;
        let frames = store.load_batch(id).await.unwrap().frames;
        std::fs::remove_dir_all(dir.path().join(format!("runs/{id}"))).unwrap();
        for (kind, position, bytes) in [("frame", 0, &frames[0]), ("depth", 0, &png(8, 6))] {
            sqlx::query("INSERT INTO run_inputs (run_id, kind, position, bytes) VALUES (?, ?, ?, ?)")
                .bind(id.to_string())
                .bind(kind)
                .bind(position)
                .bind(bytes.as_ref())
                .execute(&store.pool)
                .await
                .unwrap();
        }
        drop(store);
        let store = Store::open(dir.path()).await.unwrap();
        let batch = store.load_batch(id).await.unwrap();
        assert_eq!((batch.frames, batch.depth), (frames, vec![png(8, 6)]));
        let left: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM run_inputs")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert_eq!(left, 0);
    }

    #[tokio::test]
    async fn a_run_interrupted_three_times_fails_at_the_next_start() {
        let (_dir, store, id) = store_with_run(1).await;
        for attempt in 1..=MAX_ATTEMPTS {
            assert!(store.mark_running(id).await.unwrap());
            let recovery = store.recover().await.unwrap();
            if attempt < MAX_ATTEMPTS {
                assert_eq!(recovery.queued.len(), 1, "attempt {attempt}");
            } else {
                assert_eq!(recovery.failed, vec![id]);
            }
        }
        let run = store.get_run(id).await.unwrap().unwrap();
        assert_eq!(run.status, RunStatus::Failed);
        assert_eq!(run.error.unwrap().code, "interrupted");
    }

    #[tokio::test]
    async fn listing_filters_by_label_and_pages_newest_first() {
        let (_dir, store, first) = store_with_run(1).await;
        let mut ids = vec![first];
        for _ in 0..2 {
            let id = Uuid::now_v7();
            store
                .insert_run(NewRun {
                    id,
                    options: &RunOptions::default(),
                    frames: FrameInfo {
                        count: 1,
                        width: 8,
                        height: 6,
                    },
                })
                .await
                .unwrap();
            ids.push(id);
        }
        let page = store
            .list_runs(&RunFilter {
                limit: 2,
                ..Default::default()
            })
            .await
            .unwrap();
        assert_eq!(page.runs.iter().map(|r| r.id).collect::<Vec<_>>(), vec![ids[2], ids[1]]);
        let rest = store
            .list_runs(&RunFilter {
                limit: 2,
                before: page.next,
                ..Default::default()
            })
            .await
            .unwrap();
        assert_eq!(rest.runs.iter().map(|r| r.id).collect::<Vec<_>>(), vec![ids[0]]);
        assert!(rest.next.is_none());
        let labelled = store
            .list_runs(&RunFilter {
                limit: 10,
                labels: vec![("drone_id".into(), "d1".into())],
                ..Default::default()
            })
            .await
            .unwrap();
        assert_eq!(labelled.runs.len(), 1);
    }

    #[tokio::test]
    async fn a_failed_run_keeps_only_its_decision_frame() {
        let (_dir, store, id) = store_with_run(3).await;
        store.mark_running(id).await.unwrap();
        let outcome = RunOutcome::Failed(RunFailure::new("internal", "boom"));
        let run = store.finish(id, &outcome, &[]).await.unwrap().unwrap();
        assert_eq!(run["status"], "failed");
        assert_eq!(run["error"]["message"], "boom");
        let kept = store.load_batch(id).await.unwrap().frames;
        assert_eq!(kept, vec![shaded_png(8, 6, 2)], "the decision frame is the last");
    }

    #[test]
    fn files_of_any_length_are_written_exactly() {
        // Around the O_DIRECT alignment: the padding must never reach the file.
        let dir = tempfile::tempdir().unwrap();
        let lengths = [
            0,
            1,
            DIRECT_ALIGN - 1,
            DIRECT_ALIGN,
            DIRECT_ALIGN + 1,
            3 * DIRECT_ALIGN + 17,
            100_001,
        ];
        let files: Vec<(String, Bytes)> = lengths
            .iter()
            .map(|&n| {
                (
                    format!("f{n}"),
                    Bytes::from((0..n).map(|i| (i % 251) as u8 + 1).collect::<Vec<u8>>()),
                )
            })
            .collect();
        write_files_atomically(dir.path(), &files).unwrap();
        for (name, bytes) in &files {
            assert_eq!(&std::fs::read(dir.path().join(name)).unwrap(), bytes, "{name}");
        }
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn only_the_fixed_artifact_names_are_accepted() {
        assert_eq!(artifact_name("overlay"), Some("overlay"));
        assert_eq!(artifact_name("../seesay.db"), None);
        assert_eq!(artifact_name("overlay.png"), None);
    }
}
