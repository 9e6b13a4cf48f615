//! The sessions' rows: a session, its labels, its latest decision, the decided batches
//! it is rebuilt from, and the ids of its runs.

use std::time::Duration;

use uuid::Uuid;

use super::{json_column, now_ms, parse_id, Database, Engine, Listing, RunRow};
use crate::session::SessionStatus;
use crate::store::model::{DecidedBatch, NewSession, SessionFilter, SessionPage, SessionRecord, StoreError};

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
    pose: Option<String>,
}

macro_rules! session_columns {
    () => {
        "seq, id, status, created_at_ms, last_batch_at_ms, closed_at_ms, close_reason, batches, options, \
         settings, decision, decided_batch, alerts, prompts, vlm_at_ms, origin, pose"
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
            pose: json_column(self.pose, || format!("pose of session {id}"))?,
        })
    }
}

impl Database {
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
            session: None,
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
}
