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

use super::model::{FrameInfo, NewRun, Recovery, RunFilter, RunPage, RunRecord, StoreError};
use crate::domain::{RunFailure, RunStatus, SentEvent, MAX_ATTEMPTS};
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::RunResult;
use crate::runner::pool::Claim;
use crate::runner::sessions::SessionWrite;
use crate::session::SessionBatch;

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

// After the macros above, which it uses.
mod replicas;
mod sessions;

pub use replicas::{ReplicaMessages, MAX_REPLICA_MESSAGE};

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
            session: filter.session.map(|id| id.to_string()),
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
                recovery.queued.push(run.into());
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
                         vlm_at_ms = $5, origin = COALESCE(origin, $6), pose = $8 WHERE id = $7 AND decided_batch <= $2",
                    )
                    .bind(&write.decision)
                    .bind(write.batch)
                    .bind(&write.alerts)
                    .bind(&write.prompts)
                    .bind(write.vlm_at_ms)
                    .bind(&write.origin)
                    .bind(&write.session)
                    .bind(&write.pose)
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

/// A session's decision after a batch, as the columns it is written to.
struct DecisionColumns {
    session: String,
    batch: i64,
    decision: String,
    alerts: String,
    prompts: Option<String>,
    vlm_at_ms: Option<i64>,
    origin: Option<String>,
    pose: String,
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
            pose: serde_json::to_string(&write.pose)?,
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
    /// Runs only: the batches of this session.
    session: Option<String>,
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
        if let Some(session) = &self.session {
            query.push(" AND session_id = ").push_bind(session.clone());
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

#[cfg(test)]
mod tests;
