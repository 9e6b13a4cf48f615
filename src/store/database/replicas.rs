//! What replicas sharing the rows (Postgres) need beside them: the shared queue's
//! claims and leases, admission across replicas, locks of the jobs that run once, and
//! messages between replicas. On SQLite, whose one service holds every run, each is
//! nothing or always granted.

use sqlx::postgres::PgListener;
use uuid::Uuid;

use super::{now_ms, parse_id, Database, Engine, RunRow};
use crate::domain::MAX_ATTEMPTS;
use crate::store::model::{QueuedRun, Recovery, StoreError};

impl Database {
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
        Ok(row.map(RunRow::into_record).transpose()?.map(QueuedRun::from))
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
        let (failed, queued): (Vec<String>, Vec<RunRow>) = with_pool!(self, pool => {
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
            let queued = sqlx::query_as(concat!(
                "UPDATE runs SET status = 'queued', started_at_ms = NULL, lease_owner = NULL \
                 WHERE status = 'running' AND lease_expires_at_ms < $1 RETURNING ",
                run_columns!()
            ))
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
        for row in queued {
            recovery.queued.push(row.into_record()?.into());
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
        let mut listener = PgListener::connect_with(pool).await?;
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
}

/// The Postgres channel of the replicas' messages.
const REPLICAS_CHANNEL: &str = "seesay_replicas";

/// The most bytes of one message between replicas (a notification carries under 8000).
pub const MAX_REPLICA_MESSAGE: usize = 7900;

/// Messages from the replicas, in the order they were sent.
pub struct ReplicaMessages(PgListener);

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
