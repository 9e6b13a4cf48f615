//! The rows: runs, their labels and their events, and the sessions, through sqlx in
//! SQLite (a file in the data folder, the embedded default) or Postgres (one database
//! for every replica, `--database-url`). Both engines run the same SQL: it is written
//! with `$N` placeholders, which both take, and with nothing either lacks, and the
//! migrations (`migrations/sqlite`, `migrations/postgres`) give the same columns the
//! same values (milliseconds as 64-bit integers, JSON as text). Nothing here touches
//! the bytes of a batch or a picture ([`super::blobs`]).

use std::collections::HashSet;
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Encode, PgPool, QueryBuilder, SqlitePool, Type};
use uuid::Uuid;

use super::model::{
    DecidedBatch, FrameInfo, NewRun, NewSession, QueuedRun, Recovery, RunFilter, RunPage, RunRecord, SessionFilter,
    SessionPage, SessionRecord, StoreError,
};
use crate::domain::{RunFailure, RunStatus, SentEvent, MAX_ATTEMPTS};
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::RunResult;
use crate::runner::pool::Claim;
use crate::runner::sessions::SessionWrite;
use crate::session::{SessionBatch, SessionStatus};

/// The database of runs and sessions, as one service (a replica) uses it.
#[derive(Clone)]
pub struct Database {
    engine: Engine,
    /// This service's name in the leases it holds (new at every start).
    owner: Arc<str>,
    /// How long a claim on a running run holds unless renewed, ms.
    lease_ms: i64,
}

/// How long a claim on a running run holds unless renewed, unless told otherwise.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(10);

/// What came of writing a run's ending.
pub enum Finished {
    /// Written; the run as it now reads.
    Stored(Box<RunRecord>),
    /// There is no such run any more (deleted while it ran).
    Gone,
    /// The run is no longer this service's: its lease expired and another replica took it
    /// up, whose ending is the one that counts.
    NotHeld,
}

/// Which engine holds the rows.
#[derive(Clone)]
enum Engine {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Evaluates `$body` with `$pool` bound to the pool of whichever engine `$database` is:
/// one text of each query, type-checked (and bound) once per engine.
macro_rules! with_pool {
    ($database:expr, $pool:ident => $body:expr) => {
        match &$database.engine {
            Engine::Sqlite($pool) => $body,
            Engine::Postgres($pool) => $body,
        }
    };
}

/// How a run ended, as its row records it.
pub enum Ending<'a> {
    /// With this result (its artifacts named) and these stored pictures.
    Succeeded {
        result: &'a RunResult,
        pictures: &'a [&'static str],
    },
    /// With this failure.
    Failed(&'a RunFailure),
}

/// A row of `runs`, as [`run_columns`] selects it.
#[derive(sqlx::FromRow)]
struct RunRow {
    seq: i64,
    id: String,
    status: String,
    created_at_ms: i64,
    started_at_ms: Option<i64>,
    finished_at_ms: Option<i64>,
    attempts: i64,
    options: String,
    frame_count: i64,
    width: i64,
    height: i64,
    result: Option<String>,
    error_code: Option<String>,
    error_message: Option<String>,
    session_id: Option<String>,
    session_batch: Option<i64>,
    decision: Option<String>,
}

/// The columns of a [`RunRow`] (a macro: sqlx takes only literal SQL).
macro_rules! run_columns {
    () => {
        "seq, id, status, created_at_ms, started_at_ms, finished_at_ms, attempts, options, \
         frame_count, width, height, result, error_code, error_message, session_id, session_batch, decision"
    };
}
const SELECT_RUN: &str = concat!("SELECT ", run_columns!(), " FROM runs WHERE id = $1");

impl RunRow {
    fn into_record(self) -> Result<RunRecord, StoreError> {
        let id = self.id;
        let uuid = Uuid::from_str(&id).map_err(|e| StoreError::Corrupt(format!("run id {id:?}: {e}")))?;
        let status = stored_status(&self.status)
            .ok_or_else(|| StoreError::Corrupt(format!("run {id} has status {:?}", self.status)))?;
        let options: RunOptions = serde_json::from_str(&self.options)
            .map_err(|e| StoreError::Corrupt(format!("options of run {id}: {e}")))?;
        let result = self
            .result
            .map(|text| serde_json::from_str::<RunResult>(&text))
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("result of run {id}: {e}")))?;
        let error = self.error_code.map(|code| RunFailure {
            code,
            message: self.error_message.unwrap_or_default(),
        });
        let session = match (self.session_id, self.session_batch) {
            (Some(session), Some(number)) => Some(SessionBatch {
                session: parse_id(&session)?,
                number: number as u64,
            }),
            _ => None,
        };
        let decision = json_column(self.decision, || format!("decision after run {id}"))?;
        Ok(RunRecord {
            id: uuid,
            status,
            created_at_ms: self.created_at_ms,
            started_at_ms: self.started_at_ms,
            finished_at_ms: self.finished_at_ms,
            options,
            frames: FrameInfo {
                count: self.frame_count as u32,
                width: self.width as u32,
                height: self.height as u32,
            },
            attempts: self.attempts as u32,
            result,
            error,
            session,
            decision,
        })
    }
}

fn parse_id(text: &str) -> Result<Uuid, StoreError> {
    Uuid::from_str(text).map_err(|e| StoreError::Corrupt(format!("id {text:?}: {e}")))
}

/// A nullable JSON column, read as `T`; `what` names it in the error.
fn json_column<T: serde::de::DeserializeOwned>(
    text: Option<String>,
    what: impl FnOnce() -> String,
) -> Result<Option<T>, StoreError> {
    text.map(|text| serde_json::from_str(&text))
        .transpose()
        .map_err(|e| StoreError::Corrupt(format!("{}: {e}", what())))
}

/// A row of `sessions`, as [`session_columns`] selects it.
#[derive(sqlx::FromRow)]
struct SessionRow {
    seq: i64,
    id: String,
    status: String,
    created_at_ms: i64,
    last_batch_at_ms: Option<i64>,
    closed_at_ms: Option<i64>,
    close_reason: Option<String>,
    batches: i64,
    options: String,
    settings: String,
    decision: Option<String>,
    decided_batch: i64,
    alerts: String,
    prompts: Option<String>,
    vlm_at_ms: Option<i64>,
    origin: Option<String>,
}

macro_rules! session_columns {
    () => {
        "seq, id, status, created_at_ms, last_batch_at_ms, closed_at_ms, close_reason, batches, options, \
         settings, decision, decided_batch, alerts, prompts, vlm_at_ms, origin"
    };
}
const SELECT_SESSION: &str = concat!("SELECT ", session_columns!(), " FROM sessions WHERE id = $1");

impl SessionRow {
    fn into_record(self, labels: Vec<(String, String)>) -> Result<SessionRecord, StoreError> {
        let id = parse_id(&self.id)?;
        let corrupt = |what: &str, e: serde_json::Error| StoreError::Corrupt(format!("{what} of session {id}: {e}"));
        Ok(SessionRecord {
            id,
            status: SessionStatus::parse(&self.status)
                .ok_or_else(|| StoreError::Corrupt(format!("session {id} has status {:?}", self.status)))?,
            created_at_ms: self.created_at_ms,
            last_batch_at_ms: self.last_batch_at_ms,
            closed_at_ms: self.closed_at_ms,
            close_reason: self.close_reason,
            batches: self.batches as u64,
            options: serde_json::from_str(&self.options).map_err(|e| corrupt("options", e))?,
            settings: serde_json::from_str(&self.settings).map_err(|e| corrupt("settings", e))?,
            labels: labels.into_iter().collect(),
            decision: json_column(self.decision, || format!("decision of session {id}"))?,
            decided_batch: self.decided_batch as u64,
            alerts: serde_json::from_str(&self.alerts).map_err(|e| corrupt("alerts", e))?,
            prompts: json_column(self.prompts, || format!("prompts of session {id}"))?,
            vlm_at_ms: self.vlm_at_ms,
            origin: json_column(self.origin, || format!("origin of session {id}"))?,
        })
    }
}

/// The status a row holds. The table admits `canceled` (migration 0001), but the store
/// never writes it: a canceled run is deleted, so a row that says so is damaged.
fn stored_status(name: &str) -> Option<RunStatus> {
    RunStatus::parse(name).filter(|status| *status != RunStatus::Canceled)
}

impl Database {
    /// Opens (creating if needed) the SQLite file at `path` and applies its migrations.
    pub async fn open_sqlite(path: &Path) -> Result<Database, StoreError> {
        let options = SqliteConnectOptions::new()
            .filename(path)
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
        sqlx::migrate!("migrations/sqlite").run(&pool).await?;
        Ok(Database::new(Engine::Sqlite(pool)))
    }

    /// Connects to the Postgres database `url` names and applies its migrations (sqlx
    /// holds an advisory lock while it does, so replicas starting together apply them once).
    pub async fn connect_postgres(url: &str) -> Result<Database, StoreError> {
        // The URL may hold a password: no message here repeats it.
        if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err(StoreError::DatabaseUrl("it is not a postgres:// URL".into()));
        }
        let options = PgConnectOptions::from_str(url).map_err(|e| StoreError::DatabaseUrl(e.to_string()))?;
        let pool = PgPoolOptions::new()
            .max_connections(16)
            // A database out of reach answers 503 within this, not a client's patience later.
            .acquire_timeout(Duration::from_secs(5))
            .connect_with(options)
            .await?;
        sqlx::migrate!("migrations/postgres").run(&pool).await?;
        Ok(Database::new(Engine::Postgres(pool)))
    }

    fn new(engine: Engine) -> Database {
        Database {
            engine,
            owner: Uuid::new_v4().to_string().into(),
            lease_ms: DEFAULT_LEASE.as_millis() as i64,
        }
    }

    /// The same database with claims on running runs that hold `lease` unless renewed.
    pub fn with_lease(mut self, lease: Duration) -> Database {
        self.lease_ms = lease.as_millis().max(1) as i64;
        self
    }

    /// True when other replicas may share the rows (Postgres): runs are claimed from
    /// the rows, leases renewed, and jobs that must run once take a lock.
    pub fn is_shared(&self) -> bool {
        matches!(self.engine, Engine::Postgres(_))
    }

    /// The SQLite pool, for tests that write rows no code path writes any more.
    #[cfg(test)]
    pub fn sqlite_pool(&self) -> &SqlitePool {
        match &self.engine {
            Engine::Sqlite(pool) => pool,
            Engine::Postgres(_) => panic!("this test reads SQLite's own tables"),
        }
    }

    /// Checks the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        with_pool!(self, pool => {
            sqlx::query("SELECT 1").execute(pool).await?;
        });
        Ok(())
    }

    /// The runs whose batch an older data folder holds in SQLite's `run_inputs`
    /// (Postgres never held batches: it came after they became files).
    pub async fn runs_with_inputs_inside(&self) -> Result<Vec<Uuid>, StoreError> {
        let Engine::Sqlite(pool) = &self.engine else {
            return Ok(Vec::new());
        };
        let ids: Vec<String> = sqlx::query_scalar("SELECT DISTINCT run_id FROM run_inputs")
            .fetch_all(pool)
            .await?;
        ids.iter().map(|id| parse_id(id)).collect()
    }

    /// The images of run `id` in `run_inputs`: kind ("frame" or "depth"), position, bytes.
    pub async fn inputs_inside(&self, id: Uuid) -> Result<Vec<(String, usize, Bytes)>, StoreError> {
        let Engine::Sqlite(pool) = &self.engine else {
            return Ok(Vec::new());
        };
        let rows: Vec<(String, i64, Vec<u8>)> =
            sqlx::query_as("SELECT kind, position, bytes FROM run_inputs WHERE run_id = $1")
                .bind(id.to_string())
                .fetch_all(pool)
                .await?;
        Ok(rows
            .into_iter()
            .map(|(kind, position, bytes)| (kind, position as usize, Bytes::from(bytes)))
            .collect())
    }

    /// Empties `run_inputs` of run `id`, once its images are stored elsewhere.
    pub async fn drop_inputs_inside(&self, id: Uuid) -> Result<(), StoreError> {
        let Engine::Sqlite(pool) = &self.engine else {
            return Ok(());
        };
        sqlx::query("DELETE FROM run_inputs WHERE run_id = $1")
            .bind(id.to_string())
            .execute(pool)
            .await?;
        Ok(())
    }

    /// Stores a new queued run.
    pub async fn insert_run(&self, new: NewRun<'_>) -> Result<RunRecord, StoreError> {
        let options = serde_json::to_string(new.options)?;
        let id = new.id.to_string();
        let now = now_ms();
        let session = with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            // A session's batch takes the next number of an active session, in this commit.
            let session = match new.session {
                None => None,
                Some(session) => {
                    let number: Option<i64> = sqlx::query_scalar(
                        "UPDATE sessions SET batches = batches + 1, last_batch_at_ms = $1 \
                         WHERE id = $2 AND status = 'active' RETURNING batches",
                    )
                    .bind(now)
                    .bind(session.to_string())
                    .fetch_optional(&mut *tx)
                    .await?;
                    let number = number.ok_or(StoreError::SessionClosed(session))?;
                    Some(SessionBatch {
                        session,
                        number: number as u64,
                    })
                }
            };
            sqlx::query(
                "INSERT INTO runs (id, status, created_at_ms, options, frame_count, width, height, session_id, \
                 session_batch) VALUES ($1, 'queued', $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(&id)
            .bind(now)
            .bind(&options)
            .bind(i64::from(new.frames.count))
            .bind(i64::from(new.frames.width))
            .bind(i64::from(new.frames.height))
            .bind(session.map(|s| s.session.to_string()))
            .bind(session.map(|s| s.number as i64))
            .execute(&mut *tx)
            .await?;
            for (key, value) in &new.options.labels {
                sqlx::query("INSERT INTO run_labels (run_id, key, value) VALUES ($1, $2, $3)")
                    .bind(&id)
                    .bind(key)
                    .bind(value)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
            session
        });
        Ok(RunRecord {
            id: new.id,
            status: RunStatus::Queued,
            created_at_ms: now,
            started_at_ms: None,
            finished_at_ms: None,
            options: new.options.clone(),
            frames: new.frames,
            attempts: 0,
            result: None,
            error: None,
            session,
            decision: None,
        })
    }

    /// The run with this id.
    pub async fn get_run(&self, id: Uuid) -> Result<Option<RunRecord>, StoreError> {
        let row: Option<RunRow> = with_pool!(self, pool => {
            sqlx::query_as(SELECT_RUN).bind(id.to_string()).fetch_optional(pool).await?
        });
        row.map(RunRow::into_record).transpose()
    }

    /// A page of runs, newest first.
    pub async fn list_runs(&self, filter: &RunFilter) -> Result<RunPage, StoreError> {
        let listing = Listing {
            select: concat!("SELECT ", run_columns!(), " FROM runs WHERE 1 = 1"),
            labels: "SELECT 1 FROM run_labels l WHERE l.run_id = runs.id",
            status: filter.status.map(RunStatus::as_str),
            pairs: &filter.labels,
            before: filter.before,
            limit: filter.limit,
        };
        let rows: Vec<RunRow> = with_pool!(self, pool => listing.query().build_query_as().fetch_all(pool).await?);
        let (rows, next) = listing.page(rows, |row| row.seq);
        let runs = rows.into_iter().map(RunRow::into_record).collect::<Result<_, _>>()?;
        Ok(RunPage { runs, next })
    }

    /// Deletes a run's rows (labels and events go with it); false when there was none.
    pub async fn delete_run(&self, id: Uuid) -> Result<bool, StoreError> {
        let deleted = with_pool!(self, pool => {
            sqlx::query("DELETE FROM runs WHERE id = $1")
                .bind(id.to_string())
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(deleted > 0)
    }

    /// The stored events of a run's last attempt (without the final one), in order.
    pub async fn events(&self, id: Uuid) -> Result<Vec<SentEvent>, StoreError> {
        let rows: Vec<(i64, String)> = with_pool!(self, pool => {
            sqlx::query_as("SELECT seq, body FROM events WHERE run_id = $1 ORDER BY seq")
                .bind(id.to_string())
                .fetch_all(pool)
                .await?
        });
        Ok(rows
            .into_iter()
            .map(|(seq, body)| SentEvent {
                run_id: id,
                seq: seq as u64,
                json: body.into(),
                terminal: false,
            })
            .collect())
    }

    /// At start: queued runs stay queued, interrupted runs are queued again, and a run
    /// interrupted for the third time fails. Leaves `orphans_removed` to the caller.
    /// Shared (Postgres): only the runs whose lease expired count as interrupted; the
    /// others are other replicas' (or queued, claimed from the rows as slots free up).
    pub async fn recover(&self) -> Result<Recovery, StoreError> {
        if self.is_shared() {
            return self.expire_leases().await;
        }
        let mut recovery = Recovery::default();
        with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            let rows: Vec<RunRow> = sqlx::query_as(concat!(
                "SELECT ",
                run_columns!(),
                " FROM runs WHERE status IN ('queued', 'running') ORDER BY seq"
            ))
            .fetch_all(&mut *tx)
            .await?;
            for row in rows {
                let run = row.into_record()?;
                let id = run.id.to_string();
                if run.status == RunStatus::Running && run.attempts >= MAX_ATTEMPTS {
                    let message = format!(
                        "the run was interrupted {} times (the service stopped while it ran); \
                         it is not retried again",
                        run.attempts
                    );
                    sqlx::query(
                        "UPDATE runs SET status = 'failed', error_code = 'interrupted', error_message = $1, \
                         finished_at_ms = $2 WHERE id = $3",
                    )
                    .bind(message)
                    .bind(now_ms())
                    .bind(&id)
                    .execute(&mut *tx)
                    .await?;
                    recovery.failed.push(run.id);
                    continue;
                }
                sqlx::query("UPDATE runs SET status = 'queued', started_at_ms = NULL WHERE id = $1")
                    .bind(&id)
                    .execute(&mut *tx)
                    .await?;
                // The interrupted attempt's events would contradict the new attempt's.
                sqlx::query("DELETE FROM events WHERE run_id = $1")
                    .bind(&id)
                    .execute(&mut *tx)
                    .await?;
                recovery.queued.push(QueuedRun {
                    id: run.id,
                    options: run.options,
                    session: run.session,
                    created_at_ms: run.created_at_ms,
                });
            }
            tx.commit().await?;
        });
        Ok(recovery)
    }

    /// The ids of every stored run, as text.
    pub async fn run_ids(&self) -> Result<HashSet<String>, StoreError> {
        let ids: Vec<String> =
            with_pool!(self, pool => sqlx::query_scalar("SELECT id FROM runs").fetch_all(pool).await?);
        Ok(ids.into_iter().collect())
    }

    /// The finished runs created before `age` ago.
    pub async fn finished_before(&self, age: Duration) -> Result<Vec<Uuid>, StoreError> {
        let cutoff = now_ms() - age.as_millis() as i64;
        // No `canceled`: never stored.
        let ids: Vec<String> = with_pool!(self, pool => {
            sqlx::query_scalar("SELECT id FROM runs WHERE created_at_ms < $1 AND status IN ('succeeded', 'failed')")
                .bind(cutoff)
                .fetch_all(pool)
                .await?
        });
        Ok(ids.iter().filter_map(|id| Uuid::parse_str(id).ok()).collect())
    }

    /// Claims a queued run: marks it running, counts the attempt and takes its lease.
    pub async fn mark_running(&self, id: Uuid) -> Result<Claim, StoreError> {
        let now = now_ms();
        let key = id.to_string();
        let (updated, exists) = with_pool!(self, pool => {
            let updated = sqlx::query(
                "UPDATE runs SET status = 'running', started_at_ms = $1, attempts = attempts + 1, \
                 lease_owner = $2, lease_expires_at_ms = $3 WHERE id = $4 AND status = 'queued'",
            )
            .bind(now)
            .bind(self.owner.as_ref())
            .bind(now + self.lease_ms)
            .bind(&key)
            .execute(pool)
            .await?
            .rows_affected();
            let exists = if updated == 0 {
                sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM runs WHERE id = $1")
                    .bind(&key)
                    .fetch_one(pool)
                    .await?
                    > 0
            } else {
                true
            };
            (updated, exists)
        });
        Ok(match (updated > 0, exists) {
            (true, _) => Claim::Claimed,
            (false, true) => Claim::Elsewhere,
            (false, false) => Claim::Gone,
        })
    }

    /// Claims the oldest queued run created before `created_before_ms` that is none of
    /// `here` (skipping rows another replica is claiming this instant), as
    /// [`Database::mark_running`] would; None when there is none, and always on SQLite,
    /// whose one service has every queued run in its own queue.
    pub async fn claim_next(&self, created_before_ms: i64, here: &[Uuid]) -> Result<Option<QueuedRun>, StoreError> {
        let Engine::Postgres(pool) = &self.engine else {
            return Ok(None);
        };
        let now = now_ms();
        let here: Vec<String> = here.iter().map(Uuid::to_string).collect();
        let row: Option<RunRow> = sqlx::query_as(concat!(
            "UPDATE runs SET status = 'running', started_at_ms = $1, attempts = attempts + 1, \
             lease_owner = $2, lease_expires_at_ms = $3 WHERE id = (SELECT id FROM runs \
             WHERE status = 'queued' AND created_at_ms < $4 AND NOT (id = ANY($5)) \
             ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING ",
            run_columns!()
        ))
        .bind(now)
        .bind(self.owner.as_ref())
        .bind(now + self.lease_ms)
        .bind(created_before_ms)
        .bind(&here)
        .fetch_optional(pool)
        .await?;
        let Some(run) = row.map(RunRow::into_record).transpose()? else {
            return Ok(None);
        };
        Ok(Some(QueuedRun {
            id: run.id,
            options: run.options,
            session: run.session,
            created_at_ms: run.created_at_ms,
        }))
    }

    /// Renews the leases of every run this service runs; answers how many.
    pub async fn renew_leases(&self) -> Result<u64, StoreError> {
        Ok(with_pool!(self, pool => {
            sqlx::query("UPDATE runs SET lease_expires_at_ms = $1 WHERE lease_owner = $2 AND status = 'running'")
                .bind(now_ms() + self.lease_ms)
                .bind(self.owner.as_ref())
                .execute(pool)
                .await?
                .rows_affected()
        }))
    }

    /// Takes back the runs whose lease expired (their replica died or lost the database):
    /// queued again, or failed when that was their third attempt, as at a restart.
    pub async fn expire_leases(&self) -> Result<Recovery, StoreError> {
        let now = now_ms();
        let message = format!(
            "the run was interrupted {MAX_ATTEMPTS} times (the replica running it stopped or lost the \
             database); it is not retried again"
        );
        let (failed, queued): (Vec<String>, Vec<String>) = with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            let failed = sqlx::query_scalar(
                "UPDATE runs SET status = 'failed', error_code = 'interrupted', error_message = $1, \
                 finished_at_ms = $2, lease_owner = NULL WHERE status = 'running' AND lease_expires_at_ms < $2 \
                 AND attempts >= $3 RETURNING id",
            )
            .bind(&message)
            .bind(now)
            .bind(i64::from(MAX_ATTEMPTS))
            .fetch_all(&mut *tx)
            .await?;
            let queued = sqlx::query_scalar(
                "UPDATE runs SET status = 'queued', started_at_ms = NULL, lease_owner = NULL \
                 WHERE status = 'running' AND lease_expires_at_ms < $1 RETURNING id",
            )
            .bind(now)
            .fetch_all(&mut *tx)
            .await?;
            tx.commit().await?;
            (failed, queued)
        });
        let mut recovery = Recovery::default();
        for id in failed {
            recovery.failed.push(parse_id(&id)?);
        }
        for id in queued {
            if let Some(run) = self.get_run(parse_id(&id)?).await? {
                recovery.queued.push(QueuedRun {
                    id: run.id,
                    options: run.options,
                    session: run.session,
                    created_at_ms: run.created_at_ms,
                });
            }
        }
        Ok(recovery)
    }

    /// This service's name among the replicas.
    pub fn owner(&self) -> &str {
        &self.owner
    }

    /// Sends `messages`, in order, to every replica listening
    /// ([`Database::replica_messages`]), this one included; nothing on SQLite.
    pub async fn notify_replicas(&self, messages: &[String]) -> Result<(), StoreError> {
        let Engine::Postgres(pool) = &self.engine else {
            return Ok(());
        };
        // One commit for them all, not waiting for its WAL to reach the disk: a message
        // lost to a crash of Postgres is a missed progress event, never a lost run.
        let mut tx = pool.begin().await?;
        sqlx::query("SET LOCAL synchronous_commit TO OFF")
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "SELECT pg_notify($1, message) FROM unnest($2::text[]) WITH ORDINALITY AS m(message, n) ORDER BY n",
        )
        .bind(REPLICAS_CHANNEL)
        .bind(messages)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// The messages replicas send ([`Database::notify_replicas`]) from now on; None on SQLite.
    pub async fn replica_messages(&self) -> Result<Option<ReplicaMessages>, StoreError> {
        let Engine::Postgres(pool) = &self.engine else {
            return Ok(None);
        };
        let mut listener = sqlx::postgres::PgListener::connect_with(pool).await?;
        listener.listen(REPLICAS_CHANNEL).await?;
        Ok(Some(ReplicaMessages(listener)))
    }

    /// Runs accepted and not finished, by every replica.
    pub async fn unfinished_runs(&self) -> Result<u64, StoreError> {
        let count: i64 = with_pool!(self, pool => {
            sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status IN ('queued', 'running')")
                .fetch_one(pool)
                .await?
        });
        Ok(count as u64)
    }

    /// Takes the lock of the job named `job` for as long as the answer is held, when no
    /// other replica holds it (a Postgres advisory lock, let go with the connection if
    /// this service dies); None when another does. One service alone (SQLite) always
    /// gets it.
    pub async fn job_lock(&self, job: &str) -> Result<Option<JobLock>, StoreError> {
        let Engine::Postgres(pool) = &self.engine else {
            return Ok(Some(JobLock { connection: None }));
        };
        let mut connection = pool.acquire().await?;
        let locked: bool = sqlx::query_scalar("SELECT pg_try_advisory_lock(hashtext($1))")
            .bind(job)
            .fetch_one(&mut *connection)
            .await?;
        Ok(locked.then(|| JobLock {
            connection: Some((connection, job.to_string())),
        }))
    }

    /// Records how a running run ended and replaces its events by `events` (less the
    /// final one), and writes its session's decision, in one commit, when this service
    /// holds the run's lease: the ending is written once, by the holder, even if a replica
    /// whose lease expired wakes up later.
    pub async fn finish(
        &self,
        id: Uuid,
        ending: Ending<'_>,
        events: &[SentEvent],
        session: Option<&SessionWrite>,
    ) -> Result<Finished, StoreError> {
        let key = id.to_string();
        let (status, result, failure, pictures) = match ending {
            Ending::Succeeded { result, pictures } => (
                RunStatus::Succeeded,
                Some(serde_json::to_string(result)?),
                None,
                pictures,
            ),
            Ending::Failed(failure) => (RunStatus::Failed, None, Some(failure), &[][..]),
        };
        let pictures = serde_json::to_string(pictures)?;
        let decision = session.map(DecisionColumns::of).transpose()?;
        let row: Option<RunRow> = with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            let updated = sqlx::query(
                "UPDATE runs SET status = $1, finished_at_ms = $2, result = $3, error_code = $4, \
                 error_message = $5, artifacts = $6, lease_owner = NULL \
                 WHERE id = $7 AND status = 'running' AND lease_owner = $8",
            )
            .bind(status.as_str())
            .bind(now_ms())
            .bind(result)
            .bind(failure.map(|f| f.code.clone()))
            .bind(failure.map(|f| f.message.clone()))
            .bind(pictures)
            .bind(&key)
            .bind(self.owner.as_ref())
            .execute(&mut *tx)
            .await?;
            if updated.rows_affected() == 0 {
                None
            } else {
                sqlx::query("DELETE FROM events WHERE run_id = $1")
                    .bind(&key)
                    .execute(&mut *tx)
                    .await?;
                // A statement for many rows: the round trips, not the rows, cost on Postgres.
                let kept: Vec<&SentEvent> = events.iter().filter(|e| !e.terminal).collect();
                for rows in kept.chunks(EVENT_ROWS_AT_ONCE) {
                    let mut insert = QueryBuilder::new("INSERT INTO events (run_id, seq, body) ");
                    insert.push_values(rows, |mut row, event| {
                        row.push_bind(key.clone())
                            .push_bind(event.seq as i64)
                            .push_bind(event.json.to_string());
                    });
                    insert.build().execute(&mut *tx).await?;
                }
                if let Some(write) = &decision {
                    // On the run, and on the session unless a later batch decided already.
                    sqlx::query("UPDATE runs SET decision = $1 WHERE id = $2")
                        .bind(&write.decision)
                        .bind(&key)
                        .execute(&mut *tx)
                        .await?;
                    sqlx::query(
                        "UPDATE sessions SET decision = $1, decided_batch = $2, alerts = $3, prompts = $4, \
                         vlm_at_ms = $5, origin = COALESCE(origin, $6) WHERE id = $7 AND decided_batch <= $2",
                    )
                    .bind(&write.decision)
                    .bind(write.batch)
                    .bind(&write.alerts)
                    .bind(&write.prompts)
                    .bind(write.vlm_at_ms)
                    .bind(&write.origin)
                    .bind(&write.session)
                    .execute(&mut *tx)
                    .await?;
                }
                let row: RunRow = sqlx::query_as(SELECT_RUN).bind(&key).fetch_one(&mut *tx).await?;
                tx.commit().await?;
                Some(row)
            }
        });
        match row {
            Some(row) => Ok(Finished::Stored(Box::new(row.into_record()?))),
            None if self.get_run(id).await?.is_some() => Ok(Finished::NotHeld),
            None => Ok(Finished::Gone),
        }
    }

    /// Stores a new active session.
    pub async fn insert_session(&self, new: NewSession<'_>) -> Result<SessionRecord, StoreError> {
        let id = new.id.to_string();
        let options = serde_json::to_string(new.options)?;
        let settings = serde_json::to_string(new.settings)?;
        with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            sqlx::query(
                "INSERT INTO sessions (id, status, created_at_ms, options, settings) \
                 VALUES ($1, 'active', $2, $3, $4)",
            )
            .bind(&id)
            .bind(now_ms())
            .bind(&options)
            .bind(&settings)
            .execute(&mut *tx)
            .await?;
            for (key, value) in new.labels {
                sqlx::query("INSERT INTO session_labels (session_id, key, value) VALUES ($1, $2, $3)")
                    .bind(&id)
                    .bind(key)
                    .bind(value)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
        });
        self.get_session(new.id)
            .await?
            .ok_or_else(|| StoreError::Corrupt(format!("session {id} vanished as it was stored")))
    }

    /// The session with this id.
    pub async fn get_session(&self, id: Uuid) -> Result<Option<SessionRecord>, StoreError> {
        let row: Option<SessionRow> = with_pool!(self, pool => {
            sqlx::query_as(SELECT_SESSION).bind(id.to_string()).fetch_optional(pool).await?
        });
        match row {
            None => Ok(None),
            Some(row) => {
                let labels = self.session_labels(&row.id).await?;
                row.into_record(labels).map(Some)
            }
        }
    }

    async fn session_labels(&self, id: &str) -> Result<Vec<(String, String)>, StoreError> {
        Ok(with_pool!(self, pool => {
            sqlx::query_as("SELECT key, value FROM session_labels WHERE session_id = $1 ORDER BY key")
                .bind(id)
                .fetch_all(pool)
                .await?
        }))
    }

    /// A page of sessions, newest first.
    pub async fn list_sessions(&self, filter: &SessionFilter) -> Result<SessionPage, StoreError> {
        let listing = Listing {
            select: concat!("SELECT ", session_columns!(), " FROM sessions WHERE 1 = 1"),
            labels: "SELECT 1 FROM session_labels l WHERE l.session_id = sessions.id",
            status: filter.status.map(SessionStatus::as_str),
            pairs: &filter.labels,
            before: filter.before,
            limit: filter.limit,
        };
        let rows: Vec<SessionRow> = with_pool!(self, pool => listing.query().build_query_as().fetch_all(pool).await?);
        let (rows, next) = listing.page(rows, |row| row.seq);
        let mut sessions = Vec::with_capacity(rows.len());
        for row in rows {
            let labels = self.session_labels(&row.id).await?;
            sessions.push(row.into_record(labels)?);
        }
        Ok(SessionPage { sessions, next })
    }

    /// Closes an active session; false when it was not active.
    pub async fn close_session(&self, id: Uuid, reason: &str) -> Result<bool, StoreError> {
        let updated = with_pool!(self, pool => {
            sqlx::query(
                "UPDATE sessions SET status = 'closed', closed_at_ms = $1, close_reason = $2 \
                 WHERE id = $3 AND status = 'active'",
            )
            .bind(now_ms())
            .bind(reason)
            .bind(id.to_string())
            .execute(pool)
            .await?
            .rows_affected()
        });
        Ok(updated > 0)
    }

    /// The active sessions whose last batch (or creation, without one) is older than `idle`.
    pub async fn idle_sessions(&self, idle: Duration) -> Result<Vec<Uuid>, StoreError> {
        let cutoff = now_ms() - idle.as_millis() as i64;
        let ids: Vec<String> = with_pool!(self, pool => {
            sqlx::query_scalar(
                "SELECT id FROM sessions WHERE status = 'active' AND COALESCE(last_batch_at_ms, created_at_ms) < $1",
            )
            .bind(cutoff)
            .fetch_all(pool)
            .await?
        });
        ids.iter().map(|id| parse_id(id)).collect()
    }

    /// The ids of a session's runs.
    pub async fn session_runs(&self, id: Uuid) -> Result<Vec<Uuid>, StoreError> {
        let ids: Vec<String> = with_pool!(self, pool => {
            sqlx::query_scalar("SELECT id FROM runs WHERE session_id = $1 ORDER BY seq")
                .bind(id.to_string())
                .fetch_all(pool)
                .await?
        });
        ids.iter().map(|id| parse_id(id)).collect()
    }

    /// Deletes a session's row and its runs' rows in one commit; false when there was none.
    pub async fn delete_session(&self, id: Uuid) -> Result<bool, StoreError> {
        let key = id.to_string();
        let deleted = with_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            sqlx::query("DELETE FROM runs WHERE session_id = $1")
                .bind(&key)
                .execute(&mut *tx)
                .await?;
            let deleted = sqlx::query("DELETE FROM sessions WHERE id = $1")
                .bind(&key)
                .execute(&mut *tx)
                .await?
                .rows_affected();
            tx.commit().await?;
            deleted
        });
        Ok(deleted > 0)
    }

    /// The last `limit` succeeded batches a session decided on, oldest first.
    pub async fn decided_batches(&self, id: Uuid, limit: usize) -> Result<Vec<DecidedBatch>, StoreError> {
        let rows: Vec<RunRow> = with_pool!(self, pool => {
            sqlx::query_as(concat!(
                "SELECT * FROM (SELECT ",
                run_columns!(),
                " FROM runs WHERE session_id = $1 AND status = 'succeeded' AND decision IS NOT NULL \
                 ORDER BY session_batch DESC LIMIT $2) AS recent ORDER BY session_batch"
            ))
            .bind(id.to_string())
            .bind(limit as i64)
            .fetch_all(pool)
            .await?
        });
        rows.into_iter()
            .map(|row| {
                let run = row.into_record()?;
                Ok(DecidedBatch {
                    id: run.id,
                    number: run.session.map_or(0, |s| s.number),
                    created_at_ms: run.created_at_ms,
                    options: run.options,
                    frames: run.frames,
                })
            })
            .collect()
    }

    /// Puts a run this service runs back in the queue without counting the attempt.
    pub async fn requeue(&self, id: Uuid) -> Result<(), StoreError> {
        with_pool!(self, pool => {
            sqlx::query(
                "UPDATE runs SET status = 'queued', started_at_ms = NULL, lease_owner = NULL, \
                 attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END \
                 WHERE id = $1 AND status = 'running' AND lease_owner = $2",
            )
            .bind(id.to_string())
            .bind(self.owner.as_ref())
            .execute(pool)
            .await?;
        });
        Ok(())
    }
}

/// The most event rows one statement writes (three values each, well under SQLite's
/// 32 766 variables).
const EVENT_ROWS_AT_ONCE: usize = 500;

/// The Postgres channel of the replicas' messages.
const REPLICAS_CHANNEL: &str = "seesay_replicas";

/// The most bytes of one message between replicas (a notification carries under 8000).
pub const MAX_REPLICA_MESSAGE: usize = 7900;

/// Messages from the replicas, in the order they were sent.
pub struct ReplicaMessages(sqlx::postgres::PgListener);

impl ReplicaMessages {
    /// The next message. A lost connection is opened again; what was sent meanwhile is
    /// lost (the rows still say how every run ended).
    pub async fn next(&mut self) -> Result<String, StoreError> {
        Ok(self.0.recv().await?.payload().to_string())
    }
}

/// The lock of a job that must run on one replica at a time (see [`Database::job_lock`]).
pub struct JobLock {
    /// The connection holding the advisory lock, and the job's name; none on SQLite.
    connection: Option<(sqlx::pool::PoolConnection<sqlx::Postgres>, String)>,
}

impl JobLock {
    /// Lets the lock go.
    pub async fn release(mut self) {
        if let Some((mut connection, job)) = self.connection.take() {
            let unlocked = sqlx::query("SELECT pg_advisory_unlock(hashtext($1))")
                .bind(&job)
                .execute(&mut *connection)
                .await;
            if unlocked.is_err() {
                // Closing the connection lets the lock go too.
                drop(connection.detach());
            }
        }
    }
}

impl Drop for JobLock {
    fn drop(&mut self) {
        // Not released (the job's task was dropped): close the connection, which lets
        // the lock go, rather than give the pool a connection that still holds it.
        if let Some((connection, _)) = self.connection.take() {
            drop(connection.detach());
        }
    }
}

/// A session's decision after a batch, as the columns it is written to.
struct DecisionColumns {
    session: String,
    batch: i64,
    decision: String,
    alerts: String,
    prompts: Option<String>,
    vlm_at_ms: Option<i64>,
    origin: Option<String>,
}

impl DecisionColumns {
    fn of(write: &SessionWrite) -> Result<DecisionColumns, StoreError> {
        Ok(DecisionColumns {
            session: write.batch.session.to_string(),
            batch: write.batch.number as i64,
            decision: serde_json::to_string(&write.decision)?,
            alerts: serde_json::to_string(&write.alerts)?,
            prompts: write.prompts.as_ref().map(serde_json::to_string).transpose()?,
            vlm_at_ms: write.vlm_at_ms,
            origin: write.origin.as_ref().map(serde_json::to_string).transpose()?,
        })
    }
}

/// A page of a listing, newest first: `select` (ending in a `WHERE`), narrowed by a
/// status, labels every one of which must match (`labels`: the label rows of the
/// listed row, as an `EXISTS` subquery), and a cursor.
struct Listing<'a> {
    select: &'static str,
    labels: &'static str,
    status: Option<&'static str>,
    pairs: &'a [(String, String)],
    before: Option<i64>,
    limit: u32,
}

impl Listing<'_> {
    /// The query, asking one row more than a page to know whether another follows.
    fn query<DB>(&self) -> QueryBuilder<DB>
    where
        DB: sqlx::Database,
        for<'t> &'static str: Encode<'t, DB> + Type<DB>,
        for<'t> String: Encode<'t, DB> + Type<DB>,
        for<'t> i64: Encode<'t, DB> + Type<DB>,
    {
        let mut query: QueryBuilder<DB> = QueryBuilder::new(self.select);
        if let Some(status) = self.status {
            query.push(" AND status = ").push_bind(status);
        }
        for (key, value) in self.pairs {
            query
                .push(format!(" AND EXISTS ({} AND l.key = ", self.labels))
                .push_bind(key.clone())
                .push(" AND l.value = ")
                .push_bind(value.clone())
                .push(")");
        }
        if let Some(before) = self.before {
            query.push(" AND seq < ").push_bind(before);
        }
        query
            .push(" ORDER BY seq DESC LIMIT ")
            .push_bind(i64::from(self.limit) + 1);
        query
    }

    /// The page's rows and, when more follow, the position of its last.
    fn page<R>(&self, mut rows: Vec<R>, seq: impl Fn(&R) -> i64) -> (Vec<R>, Option<i64>) {
        let more = rows.len() > self.limit as usize;
        rows.truncate(self.limit as usize);
        let next = if more { rows.last().map(seq) } else { None };
        (rows, next)
    }
}

fn now_ms() -> i64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    now.as_millis() as i64
}

/// Every engine the tests reach, each with an empty database of its own: SQLite in a
/// temporary folder, and Postgres on the server `SEESAY_TEST_POSTGRES` names
/// (`postgres://user@host:port`, as `tests/postgres start` prints it; required where
/// `SEESAY_REQUIRE_POSTGRES=1`, skipped with a note elsewhere).
#[cfg(test)]
pub async fn test_databases() -> Vec<(&'static str, tempfile::TempDir, Database)> {
    let dir = tempfile::tempdir().unwrap();
    let sqlite = Database::open_sqlite(&dir.path().join("seesay.db")).await.unwrap();
    let mut databases = vec![("sqlite", dir, sqlite)];
    match std::env::var("SEESAY_TEST_POSTGRES") {
        Ok(server) => {
            let name = format!("seesay_{}", Uuid::new_v4().simple());
            let mut admin = <sqlx::PgConnection as sqlx::Connection>::connect(&format!("{server}/postgres"))
                .await
                .unwrap();
            sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
                .execute(&mut admin)
                .await
                .unwrap();
            let postgres = Database::connect_postgres(&format!("{server}/{name}")).await.unwrap();
            databases.push(("postgres", tempfile::tempdir().unwrap(), postgres));
        }
        Err(_) if std::env::var("SEESAY_REQUIRE_POSTGRES").is_ok_and(|v| v == "1") => {
            panic!("SEESAY_REQUIRE_POSTGRES=1 but SEESAY_TEST_POSTGRES is not set (see tests/run)")
        }
        Err(_) => eprintln!("SEESAY_TEST_POSTGRES is not set: the Postgres store is not tested"),
    }
    databases
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::{Decision, SessionSettings};
    use std::collections::BTreeMap;

    async fn insert(database: &Database, options: &RunOptions) -> Uuid {
        insert_batch(database, options, None).await.unwrap().id
    }

    async fn insert_batch(
        database: &Database,
        options: &RunOptions,
        session: Option<Uuid>,
    ) -> Result<RunRecord, StoreError> {
        database
            .insert_run(NewRun {
                id: Uuid::now_v7(),
                options,
                frames: FrameInfo {
                    count: 1,
                    width: 8,
                    height: 6,
                },
                session,
            })
            .await
    }

    fn decision(batch: Uuid, reason: &str) -> Decision {
        serde_json::from_value(serde_json::json!({
            "aim": "none", "zone": null, "pad": {"safe": null, "source": "unknown"},
            "held_batches": 1, "changed_at": "2026-12-19T00:00:00Z", "reason": reason,
            "batch": batch, "vlm_at": null
        }))
        .unwrap()
    }

    fn stored(finished: Finished) -> RunRecord {
        match finished {
            Finished::Stored(run) => *run,
            Finished::Gone => panic!("the run is gone"),
            Finished::NotHeld => panic!("the run's lease is not held"),
        }
    }

    /// The same database as another replica sees it.
    fn another_replica(database: &Database) -> Database {
        Database {
            owner: Uuid::new_v4().to_string().into(),
            ..database.clone()
        }
    }

    #[tokio::test]
    async fn replicas_claim_each_queued_run_once_and_take_back_the_runs_of_one_that_died() {
        for (engine, _dir, database) in test_databases().await {
            if !database.is_shared() {
                assert!(database.claim_next(i64::MAX, &[]).await.unwrap().is_none(), "{engine}");
                continue;
            }
            let short = database.clone().with_lease(Duration::from_millis(50));
            let other = another_replica(&database);
            let mut queued = Vec::new();
            for _ in 0..3 {
                queued.push(insert(&database, &RunOptions::default()).await);
            }
            // Oldest first, never one a replica has here, never one claimed already.
            let first = short.claim_next(i64::MAX, &[queued[0]]).await.unwrap().unwrap();
            assert_eq!(first.id, queued[1], "{engine}");
            let second = other.claim_next(i64::MAX, &[]).await.unwrap().unwrap();
            assert_eq!(second.id, queued[0], "{engine}");
            assert_eq!(
                other.mark_running(queued[1]).await.unwrap(),
                Claim::Elsewhere,
                "{engine}"
            );
            assert!(
                other.claim_next(0, &[]).await.unwrap().is_none(),
                "{engine}: none accepted that early"
            );
            // The first claimant stops renewing (it died): its run is queued again and
            // claimed by the other, whose ending alone is written.
            tokio::time::sleep(Duration::from_millis(80)).await;
            assert_eq!(other.renew_leases().await.unwrap(), 1, "{engine}");
            let taken_back = other.expire_leases().await.unwrap();
            assert_eq!(
                taken_back.queued.iter().map(|r| r.id).collect::<Vec<_>>(),
                [first.id],
                "{engine}"
            );
            let again = other.claim_next(i64::MAX, &[queued[0]]).await.unwrap().unwrap();
            assert_eq!(again.id, first.id, "{engine}");
            let failure = RunFailure::new("internal", "late");
            let late = short
                .finish(first.id, Ending::Failed(&failure), &[], None)
                .await
                .unwrap();
            assert!(
                matches!(late, Finished::NotHeld),
                "{engine}: the old holder's ending is refused"
            );
            let result = gradient_result();
            let ending = Ending::Succeeded {
                result: &result,
                pictures: &[],
            };
            let run = stored(other.finish(first.id, ending, &[], None).await.unwrap());
            assert_eq!((run.status, run.attempts), (RunStatus::Succeeded, 2), "{engine}");
            assert_eq!(database.unfinished_runs().await.unwrap(), 2, "{engine}");
        }
    }

    #[tokio::test]
    async fn a_job_lock_is_held_by_one_replica_at_a_time() {
        for (engine, _dir, database) in test_databases().await {
            let held = database.job_lock("retention").await.unwrap().expect("free");
            let other = another_replica(&database);
            if database.is_shared() {
                assert!(other.job_lock("retention").await.unwrap().is_none(), "{engine}");
                assert!(other.job_lock("orphans").await.unwrap().is_some(), "{engine}: by name");
            }
            held.release().await;
            assert!(
                other.job_lock("retention").await.unwrap().is_some(),
                "{engine}: free again"
            );
        }
    }

    /// What a gradient run that found nothing answers.
    fn gradient_result() -> RunResult {
        serde_json::from_value(serde_json::json!({
            "method": "gradient",
            "pad": {"safe": null, "source": "unknown", "bbox": null},
            "scene_description": null, "future_prediction": null, "reasoning": null,
            "prompts": {"initial": [], "refined": null},
            "unsafe_fraction": 0.0, "radius_px": 4.0, "candidates": [], "zones": [], "artifacts": [],
            "timings_ms": {"total": 1.0},
            "coverage": {
                "geometry": {"checked": true, "elevation": false, "depth": "client"},
                "semantic": {"checked": false, "source": null, "vocabulary": null},
                "vlm": false, "unseen": ["objects on the ground"]
            },
            "warnings": []
        }))
        .unwrap()
    }

    #[tokio::test]
    async fn a_run_interrupted_three_times_fails_at_the_next_start() {
        for (engine, _dir, database) in test_databases().await {
            // Shared, a run counts as interrupted once its lease has expired.
            let database = database.with_lease(Duration::from_millis(1));
            let id = insert(&database, &RunOptions::default()).await;
            for attempt in 1..=MAX_ATTEMPTS {
                assert_eq!(database.mark_running(id).await.unwrap(), Claim::Claimed);
                tokio::time::sleep(Duration::from_millis(5)).await;
                let recovery = database.recover().await.unwrap();
                if attempt < MAX_ATTEMPTS {
                    assert_eq!(recovery.queued.len(), 1, "{engine}: attempt {attempt}");
                } else {
                    assert_eq!(recovery.failed, vec![id], "{engine}");
                }
            }
            let run = database.get_run(id).await.unwrap().unwrap();
            assert_eq!(run.status, RunStatus::Failed, "{engine}");
            assert_eq!(run.error.unwrap().code, "interrupted", "{engine}");
        }
    }

    #[tokio::test]
    async fn listing_filters_by_status_and_label_and_pages_newest_first() {
        for (engine, _dir, database) in test_databases().await {
            let mut labelled = RunOptions::default();
            labelled.labels.insert("drone_id".into(), "d1".into());
            labelled.labels.insert("site".into(), "north".into());
            let mut ids = vec![insert(&database, &labelled).await];
            for _ in 0..2 {
                ids.push(insert(&database, &RunOptions::default()).await);
            }
            let page = |limit, before, labels: Vec<(&'static str, &'static str)>, status| {
                let database = database.clone();
                async move {
                    let filter = RunFilter {
                        limit,
                        before,
                        status,
                        labels: labels.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
                    };
                    database.list_runs(&filter).await.unwrap()
                }
            };
            let first = page(2, None, vec![], None).await;
            assert_eq!(
                first.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
                [ids[2], ids[1]],
                "{engine}"
            );
            let rest = page(2, first.next, vec![], None).await;
            assert_eq!(rest.runs.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]], "{engine}");
            assert!(rest.next.is_none(), "{engine}");
            let both = page(10, None, vec![("drone_id", "d1"), ("site", "north")], None).await;
            assert_eq!(both.runs.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]], "{engine}");
            assert_eq!(both.runs[0].options.labels, labelled.labels, "{engine}");
            assert!(
                page(10, None, vec![("drone_id", "d2")], None).await.runs.is_empty(),
                "{engine}"
            );
            database.mark_running(ids[1]).await.unwrap();
            let running = page(10, None, vec![], Some(RunStatus::Running)).await;
            assert_eq!(
                running.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
                [ids[1]],
                "{engine}"
            );
        }
    }

    #[tokio::test]
    async fn a_finished_run_keeps_its_result_and_events_and_a_late_finish_is_refused() {
        for (engine, _dir, database) in test_databases().await {
            let id = insert(&database, &RunOptions::default()).await;
            assert_eq!(database.mark_running(id).await.unwrap(), Claim::Claimed, "{engine}");
            let again = database.mark_running(id).await.unwrap();
            assert_eq!(again, Claim::Elsewhere, "{engine}: runs once at a time");
            let event = |seq, terminal| SentEvent {
                run_id: id,
                seq,
                json: format!("{{\"seq\":{seq}}}").into(),
                terminal,
            };
            let failure = RunFailure::new("internal", "boom");
            let events = [event(0, false), event(1, false), event(2, true)];
            let run = stored(
                database
                    .finish(id, Ending::Failed(&failure), &events, None)
                    .await
                    .unwrap(),
            );
            assert_eq!((run.status, run.attempts), (RunStatus::Failed, 1), "{engine}");
            assert_eq!(run.error.unwrap().message, "boom", "{engine}");
            let stored = database.events(id).await.unwrap();
            let stored: Vec<_> = stored.iter().map(|e| (e.seq, e.json.to_string())).collect();
            assert_eq!(
                stored,
                [(0, "{\"seq\":0}".into()), (1, "{\"seq\":1}".into())],
                "{engine}"
            );
            assert!(
                matches!(
                    database.finish(id, Ending::Failed(&failure), &[], None).await.unwrap(),
                    Finished::NotHeld
                ),
                "{engine}: only a running run is finished"
            );
            let old = Duration::from_secs(0);
            tokio::time::sleep(Duration::from_millis(2)).await;
            assert_eq!(database.finished_before(old).await.unwrap(), [id], "{engine}");
            assert!(database.delete_run(id).await.unwrap(), "{engine}");
            assert!(
                database.events(id).await.unwrap().is_empty(),
                "{engine}: events go with it"
            );
            assert!(!database.delete_run(id).await.unwrap(), "{engine}");
            assert!(database.run_ids().await.unwrap().is_empty(), "{engine}");
        }
    }

    #[tokio::test]
    async fn a_requeued_run_is_not_counted_as_an_attempt() {
        for (engine, _dir, database) in test_databases().await {
            let id = insert(&database, &RunOptions::default()).await;
            database.mark_running(id).await.unwrap();
            database.requeue(id).await.unwrap();
            let run = database.get_run(id).await.unwrap().unwrap();
            assert_eq!((run.status, run.attempts), (RunStatus::Queued, 0), "{engine}");
            assert_eq!(run.started_at_ms, None, "{engine}");
        }
    }

    #[tokio::test]
    async fn a_session_numbers_its_batches_keeps_its_latest_decision_and_takes_none_once_closed() {
        for (engine, _dir, database) in test_databases().await {
            let id = Uuid::now_v7();
            let labels = BTreeMap::from([("drone_id".to_string(), "d7".to_string())]);
            let session = database
                .insert_session(NewSession {
                    id,
                    options: &serde_json::json!({"method": "gradient"}),
                    settings: &SessionSettings::default(),
                    labels: &labels,
                })
                .await
                .unwrap();
            assert_eq!(
                (session.status, session.batches),
                (SessionStatus::Active, 0),
                "{engine}"
            );
            let mut batches = Vec::new();
            for _ in 0..3 {
                batches.push(insert_batch(&database, &RunOptions::default(), Some(id)).await.unwrap());
            }
            let numbers: Vec<_> = batches.iter().map(|b| b.session.unwrap().number).collect();
            assert_eq!(numbers, [1, 2, 3], "{engine}");
            // Batch 3 decides before batch 2: the session keeps batch 3's decision.
            for (batch, reason) in [(&batches[2], "third"), (&batches[1], "second")] {
                database.mark_running(batch.id).await.unwrap();
                let write = SessionWrite {
                    batch: batch.session.unwrap(),
                    decision: decision(batch.id, reason),
                    alerts: Vec::new(),
                    prompts: Some(vec!["person".into()]),
                    vlm_at_ms: Some(5),
                    origin: None,
                };
                let result = gradient_result();
                let ending = Ending::Succeeded {
                    result: &result,
                    pictures: &["overlay"],
                };
                let run = stored(database.finish(batch.id, ending, &[], Some(&write)).await.unwrap());
                assert_eq!(run.decision.unwrap().reason, reason, "{engine}: the run keeps its own");
            }
            let session = database.get_session(id).await.unwrap().unwrap();
            assert_eq!(session.decision.unwrap().reason, "third", "{engine}");
            assert_eq!((session.decided_batch, session.batches), (3, 3), "{engine}");
            assert_eq!(session.prompts, Some(vec!["person".to_string()]), "{engine}");
            assert_eq!(session.labels, labels, "{engine}");
            let decided = database.decided_batches(id, 1).await.unwrap();
            assert_eq!(decided.iter().map(|b| b.number).collect::<Vec<_>>(), [3], "{engine}");
            let decided = database.decided_batches(id, 12).await.unwrap();
            assert_eq!(decided.iter().map(|b| b.number).collect::<Vec<_>>(), [2, 3], "{engine}");
            let listed = database
                .list_sessions(&SessionFilter {
                    limit: 10,
                    labels: vec![("drone_id".into(), "d7".into())],
                    ..Default::default()
                })
                .await
                .unwrap();
            assert_eq!(
                listed.sessions.iter().map(|s| s.id).collect::<Vec<_>>(),
                [id],
                "{engine}"
            );
            tokio::time::sleep(Duration::from_millis(2)).await;
            assert_eq!(database.idle_sessions(Duration::ZERO).await.unwrap(), [id], "{engine}");
            assert!(database.close_session(id, "idle").await.unwrap(), "{engine}");
            assert!(!database.close_session(id, "idle").await.unwrap(), "{engine}: once");
            assert!(
                database.idle_sessions(Duration::ZERO).await.unwrap().is_empty(),
                "{engine}"
            );
            let refused = insert_batch(&database, &RunOptions::default(), Some(id)).await;
            assert!(
                matches!(refused, Err(StoreError::SessionClosed(s)) if s == id),
                "{engine}"
            );
            let runs = database.session_runs(id).await.unwrap();
            assert_eq!(runs, batches.iter().map(|b| b.id).collect::<Vec<_>>(), "{engine}");
            assert!(database.delete_session(id).await.unwrap(), "{engine}");
            assert!(
                database.get_run(runs[0]).await.unwrap().is_none(),
                "{engine}: its runs go"
            );
            assert!(database.get_session(id).await.unwrap().is_none(), "{engine}");
        }
    }

    #[tokio::test]
    async fn a_canceled_row_reads_as_damage() {
        for (engine, _dir, database) in test_databases().await {
            let id = insert(&database, &RunOptions::default()).await;
            // Only a hand-edited database holds one: the store never writes `canceled`.
            with_pool!(database, pool => {
                sqlx::query("UPDATE runs SET status = 'canceled' WHERE id = $1")
                    .bind(id.to_string())
                    .execute(pool)
                    .await
                    .unwrap();
            });
            assert!(
                matches!(database.get_run(id).await, Err(StoreError::Corrupt(_))),
                "{engine}"
            );
        }
    }

    #[tokio::test]
    async fn a_database_url_that_is_not_postgres_is_refused_without_repeating_it() {
        let error = Database::connect_postgres("mysql://user:hunter2@host/db")
            .await
            .err()
            .unwrap();
        assert!(matches!(error, StoreError::DatabaseUrl(_)));
        assert!(!error.to_string().contains("hunter2"), "{error}");
    }
}
