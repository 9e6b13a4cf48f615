//! Dispatch: hands queued runs to a fixed number of run tasks (CPU stages
//! still limited by the runner's [`CpuPool`](super::CpuPool)), and ends each
//! run, however it ends, by storing its outcome and closing its hub entry.
//!
//! Admission is [`super::admission`], the event fan-out [`super::hub`]. The
//! pool knows nothing of SQLite: what it must keep durable goes through the
//! [`RunJournal`] trait, which the store implements.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::time::{Duration, Instant};

use async_trait::async_trait;
use futures_util::FutureExt as _;
use thiserror::Error;
use tokio::sync::{mpsc, watch, Semaphore};
use tokio::task::JoinSet;
use tracing::Instrument;
use uuid::Uuid;

use super::admission::{Admission, Permit};
use super::budget::{Lease, MemoryBudget};
use super::hub::EventHub;
use super::sessions::{SessionJournal, SessionKeeper, SessionWrite};
use super::{EventSink, RunError, RunOutput, Runner, Stage, StageState};
use crate::domain::{RunEvent, RunFailure, RunStatus, SentEvent};
use crate::pipeline::decode::{batch_cost, Batch, DecodeLimits, EncodedBatch};
use crate::pipeline::options::RunOptions;
use crate::session::SessionBatch;

/// What a run task came to.
#[derive(Debug)]
pub enum RunOutcome {
    Succeeded(Box<RunOutput>),
    Failed(RunFailure),
}

/// Why the journal could not do what was asked.
#[derive(Debug, Error)]
pub enum JournalError {
    /// Storage cannot take it now (disk full, read-only, I/O failing, busy): worth trying again.
    #[error("{0}")]
    Unavailable(String),
    /// Trying again cannot help (damaged data, a bug).
    #[error("{0}")]
    Permanent(String),
}

/// What came of claiming a queued run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Claim {
    /// It is this service's to run: marked running, the attempt counted, the lease held.
    Claimed,
    /// Another replica claimed it first (or it ended already).
    Elsewhere,
    /// There is no such run (deleted).
    Gone,
}

/// What came of storing a run's outcome.
#[derive(Debug)]
pub enum Stored {
    /// Stored; the run as the API shows it now.
    Run(serde_json::Value),
    /// The run was deleted while it ran.
    Gone,
    /// Another replica holds the run now (this one's lease expired): its outcome counts.
    NotHeld,
}

/// What the pool needs kept durable. Implemented by the store.
#[async_trait]
pub trait RunJournal: Send + Sync + 'static {
    /// Claims the queued run: marks it running, counts the attempt, takes its lease.
    async fn mark_running(&self, id: Uuid) -> Result<Claim, JournalError>;
    /// The stored encoded batch (after a restart, when no decoded one is in memory).
    async fn load_batch(&self, id: Uuid) -> Result<EncodedBatch, JournalError>;
    /// Stores the outcome, its pictures and the run's events, and the decision of its
    /// session after it (in one commit, after the pictures are on disk), while this
    /// service holds the run's lease.
    async fn finish(
        &self,
        id: Uuid,
        outcome: &RunOutcome,
        events: &[SentEvent],
        session: Option<&SessionWrite>,
    ) -> Result<Stored, JournalError>;
    /// Puts a run cut off by a shutdown back in the queue without counting the attempt.
    async fn requeue(&self, id: Uuid) -> Result<(), JournalError>;
}

/// The queue that replicas share (runs in Postgres): runs are claimed from it, the
/// leases of running runs renewed, and the runs of a replica that died taken back.
#[async_trait]
pub trait SharedQueue: Send + Sync + 'static {
    /// Claims the oldest queued run accepted before `accepted_before_ms` that is not one
    /// of `here` (the runs this service has already), as a job ready to run.
    async fn claim_next(&self, accepted_before_ms: i64, here: &[Uuid]) -> Result<Option<Job>, JournalError>;
    /// Renews the leases of the runs this service runs.
    async fn renew_leases(&self) -> Result<(), JournalError>;
    /// Queues again the runs whose lease expired (failing those interrupted too often);
    /// answers how many were queued.
    async fn expire_leases(&self) -> Result<usize, JournalError>;
    /// Gives back a claim this service will not run (the run is queued again, the
    /// attempt not counted).
    async fn release(&self, id: Uuid) -> Result<(), JournalError>;
}

/// How long a queued run is left to the replica that accepted it (which has it decoded)
/// before another replica with a free slot claims it.
const LEFT_TO_ITS_REPLICA_MS: i64 = 500;

/// Resolves once `shutdown` turns true (or its sender is gone).
pub async fn stopped(shutdown: &mut watch::Receiver<bool>) {
    // The guard `wait_for` returns is not Send: drop it here, not in the caller's future.
    let _ = shutdown.wait_for(|stop| *stop).await.map(|_| ());
}

/// A run waiting for a run task.
pub struct Job {
    pub id: Uuid,
    /// The effective options (method filled in).
    pub options: RunOptions,
    /// The batch decoded at admission with its decode time; None after a restart.
    pub decoded: Option<(Arc<Batch>, f64)>,
    /// The session it is a batch of.
    pub session: Option<SessionJob>,
    /// Claimed already (from the shared queue): it runs without claiming it again.
    pub claimed: bool,
}

/// A run's place in its session, and when its batch arrived (ms since the epoch).
#[derive(Debug, Clone, Copy)]
pub struct SessionJob {
    pub batch: SessionBatch,
    pub at_ms: i64,
    /// When the service had the whole batch (none after a restart): its decision's latency.
    pub received: Option<Instant>,
}

/// The worker pool: hands queued runs to a fixed number of run tasks.
pub struct Pool {
    admission: Admission,
    hub: Arc<EventHub>,
    sessions: Option<Arc<SessionKeeper>>,
    queue: mpsc::UnboundedSender<Job>,
    run_slots: usize,
}

struct Context {
    hub: Arc<EventHub>,
    sessions: Option<Arc<SessionKeeper>>,
    runner: Arc<Runner>,
    journal: Arc<dyn RunJournal>,
    limits: DecodeLimits,
    budget: Option<MemoryBudget>,
    shutdown: watch::Receiver<bool>,
}

/// How the pool is set up.
#[derive(Clone)]
pub struct PoolConfig {
    /// Runs accepted and not finished (`--queue-capacity`).
    pub queue_capacity: usize,
    /// Runs executing at once; CPU stages are further limited by the runner's CPU pool.
    pub run_slots: usize,
    /// Limits for decoding stored batches after a restart.
    pub limits: DecodeLimits,
    /// How long running runs may finish after shutdown begins.
    pub shutdown_grace: Duration,
    /// What the events held for subscribers, the runs queued again after a restart and
    /// the sessions' evidence lease their bytes from (none: not counted).
    pub budget: Option<MemoryBudget>,
    /// Where sessions are kept (none: runs only).
    pub sessions: Option<Arc<dyn SessionJournal>>,
}

impl Pool {
    /// Starts the dispatcher. It stops taking runs when `shutdown` turns true, lets running
    /// runs finish within the grace period and puts the others back in the queue; the
    /// returned handle resolves then.
    pub fn start(
        runner: Arc<Runner>,
        journal: Arc<dyn RunJournal>,
        config: PoolConfig,
        shutdown: watch::Receiver<bool>,
    ) -> (Arc<Pool>, tokio::task::JoinHandle<()>) {
        let (queue, jobs) = mpsc::unbounded_channel();
        let run_slots = config.run_slots.max(1);
        let hub = Arc::new(EventHub::new(config.budget.clone()));
        let sessions = config
            .sessions
            .map(|journal| Arc::new(SessionKeeper::new(journal, hub.clone(), config.budget.clone())));
        let context = Arc::new(Context {
            hub: hub.clone(),
            sessions: sessions.clone(),
            runner,
            journal,
            limits: config.limits,
            budget: config.budget,
            shutdown: shutdown.clone(),
        });
        let handle = tokio::spawn(dispatch(context, jobs, run_slots, config.shutdown_grace, shutdown));
        let pool = Pool {
            admission: Admission::new(config.queue_capacity),
            hub,
            sessions,
            queue,
            run_slots,
        };
        (Arc::new(pool), handle)
    }

    pub fn admission(&self) -> &Admission {
        &self.admission
    }

    pub fn hub(&self) -> &Arc<EventHub> {
        &self.hub
    }

    /// The sessions' keeper (when the pool keeps sessions).
    pub fn sessions(&self) -> Option<&Arc<SessionKeeper>> {
        self.sessions.as_ref()
    }

    pub fn run_slots(&self) -> usize {
        self.run_slots
    }

    /// Takes runs from the queue replicas share whenever this service has a free run slot,
    /// and keeps the leases of its running runs, until `shutdown`.
    pub fn share(self: &Arc<Pool>, queue: Arc<dyn SharedQueue>, lease: Duration, shutdown: watch::Receiver<bool>) {
        tokio::spawn(take_from_the_shared_queue(self.clone(), queue, lease, shutdown));
    }

    /// Queues a stored run; its place, `permit`, is held until the run has ended. False
    /// (the job dropped) when the run is queued or running here already: one job runs it.
    pub fn enqueue(&self, permit: Permit, job: Job) -> bool {
        let id = job.id;
        if !self.hub.open(id, permit) {
            tracing::info!(run_id = %id, "queued here already");
            return false;
        }
        self.hub.publish(
            id,
            RunEvent::Status {
                status: RunStatus::Queued,
            },
        );
        if self.queue.send(job).is_err() {
            // The dispatcher has stopped (shutting down): the run stays queued in the
            // store and runs after the next start.
            tracing::info!(run_id = %id, "queued while shutting down; it runs after the next start");
            self.hub.close(id);
        }
        true
    }
}

async fn dispatch(
    context: Arc<Context>,
    mut jobs: mpsc::UnboundedReceiver<Job>,
    run_slots: usize,
    grace: Duration,
    mut shutdown: watch::Receiver<bool>,
) {
    let slots = Arc::new(Semaphore::new(run_slots));
    let mut tasks = JoinSet::new();
    loop {
        while tasks.try_join_next().is_some() {}
        let permit = tokio::select! {
            permit = slots.clone().acquire_owned() => permit,
            _ = stopped(&mut shutdown) => break,
        };
        let Ok(permit) = permit else { break };
        let job = tokio::select! {
            job = jobs.recv() => job,
            _ = stopped(&mut shutdown) => break,
        };
        let Some(job) = job else { break };
        let context = context.clone();
        tasks.spawn(async move {
            let id = job.id;
            // A panic anywhere in the run ends the run, not the pool, and not silently.
            if let Err(panic) = AssertUnwindSafe(run_job(&context, job)).catch_unwind().await {
                let text = crate::cpu::panic_message(panic);
                tracing::error!(run_id = %id, panic = %text, "the run task panicked");
                if context.hub.is_active(id) {
                    let failure = RunFailure::new("internal", format!("the run stopped on an internal error: {text}"));
                    finish(&context, id, RunOutcome::Failed(failure), None).await;
                }
            }
            drop(permit);
        });
    }
    jobs.close();
    let running = tasks.len();
    if running > 0 {
        tracing::info!(running, grace_s = grace.as_secs_f64(), "letting running runs finish");
    }
    let finished = tokio::time::timeout(grace, async { while tasks.join_next().await.is_some() {} }).await;
    if finished.is_err() {
        tasks.abort_all();
        while tasks.join_next().await.is_some() {}
        for id in context.hub.running() {
            match context.journal.requeue(id).await {
                Ok(()) => tracing::info!(run_id = %id, "cut off by shutdown; queued again"),
                Err(error) => tracing::error!(run_id = %id, %error, "could not queue a cut-off run again"),
            }
        }
    }
}

async fn take_from_the_shared_queue(
    pool: Arc<Pool>,
    queue: Arc<dyn SharedQueue>,
    lease: Duration,
    mut shutdown: watch::Receiver<bool>,
) {
    // Renewed three times a lease: a renewal may fail twice before the lease runs out.
    let renew_every = lease / 3;
    let tick = (lease / 10).clamp(Duration::from_millis(50), Duration::from_millis(500));
    let mut renewed = Instant::now();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(tick) => {}
            _ = stopped(&mut shutdown) => return,
        }
        if renewed.elapsed() >= renew_every {
            if let Err(error) = queue.renew_leases().await {
                tracing::warn!(%error, "could not renew the leases of the running runs");
            }
            match queue.expire_leases().await {
                Ok(0) => {}
                Ok(runs) => tracing::info!(runs, "queued again: their replica stopped renewing their lease"),
                Err(error) => tracing::warn!(%error, "could not take back runs whose lease expired"),
            }
            renewed = Instant::now();
        }
        while pool.admission.in_flight() < pool.run_slots && !*shutdown.borrow() {
            let here = pool.hub.active();
            match queue.claim_next(now_ms() - LEFT_TO_ITS_REPLICA_MS, &here).await {
                Ok(Some(job)) => {
                    let id = job.id;
                    tracing::info!(run_id = %id, "claimed from the shared queue");
                    let permit = pool.admission.reserve_recovered();
                    if !pool.enqueue(permit, job) {
                        // Its post queued it here in the meantime: that job runs it.
                        if let Err(error) = queue.release(id).await {
                            tracing::warn!(run_id = %id, %error, "could not give back a claim; it runs when its lease expires");
                        }
                    }
                }
                Ok(None) => break,
                Err(error) => {
                    tracing::warn!(%error, "could not claim a run from the shared queue");
                    break;
                }
            }
        }
    }
}

/// Aborts a task when dropped, so that a canceled or cut-off run stops its stages.
struct AbortOnDrop(tokio::task::AbortHandle);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

async fn run_job(context: &Context, job: Job) {
    let id = job.id;
    let span = tracing::info_span!("run", run_id = %id);
    async move {
        let Some(cancel) = context.hub.start(id) else {
            return;
        };
        let claim = if job.claimed {
            Ok(Claim::Claimed)
        } else {
            context.journal.mark_running(id).await
        };
        match claim {
            Ok(Claim::Claimed) => {}
            Ok(Claim::Gone) => {
                context.hub.publish(id, RunEvent::canceled());
                context.hub.close(id);
                return;
            }
            Ok(Claim::Elsewhere) => {
                // Another replica had a free slot first; its events reach subscribers here
                // from the rows.
                tracing::info!("claimed by another replica");
                context.hub.close(id);
                return;
            }
            Err(error) => {
                tracing::error!(%error, "could not mark the run running");
                finish(
                    context,
                    id,
                    RunOutcome::Failed(RunFailure::new("storage", error.to_string())),
                    None,
                )
                .await;
                return;
            }
        }
        context.hub.publish(
            id,
            RunEvent::Status {
                status: RunStatus::Running,
            },
        );
        tracing::info!("run started");
        let started = Instant::now();
        let outcome = tokio::select! {
            outcome = execute(context, job) => Some(outcome),
            _ = cancel.notified() => None,
        };
        let seconds = started.elapsed().as_secs_f64();
        metrics::histogram!("seesay_run_duration_seconds").record(seconds);
        match outcome {
            Some((outcome, session)) => finish(context, id, outcome, session).await,
            None => {
                // The client deleted the run: its stored data is gone already.
                tracing::info!("run canceled");
                metrics::counter!("seesay_runs_finished_total", "status" => "canceled").increment(1);
                context.hub.publish(id, RunEvent::canceled());
                context.hub.close(id);
            }
        }
    }
    .instrument(span)
    .await
}

/// Runs a job, and decides its session after it: the decision goes out once the fast
/// path has run, and a VLM round (when due) amends it.
async fn execute(context: &Context, job: Job) -> (RunOutcome, Option<SessionWrite>) {
    // A run queued again after a restart was admitted before it: it holds its share anyway.
    let mut _recovered_share = None;
    let (batch, decode_ms) = match job.decoded {
        Some(decoded) => decoded,
        None => match decode_stored(context, job.id, &job.options).await {
            Ok((decoded, share)) => {
                _recovered_share = share;
                decoded
            }
            Err(failure) => return (RunOutcome::Failed(failure), None),
        },
    };
    let id = job.id;
    let (Some(session), Some(keeper)) = (job.session, &context.sessions) else {
        return (run_once(context, id, batch, decode_ms, job.options).await, None);
    };
    let plan = keeper.plan(session.batch.session, &job.options, now_ms()).await;
    let fast = run_once(context, id, batch.clone(), decode_ms, plan.fast.clone()).await;
    let RunOutcome::Succeeded(output) = &fast else {
        return (fast, None);
    };
    let decided = keeper.decide(session, id, &plan.fast, output).await;
    let Some(full) = plan.full else {
        return (fast, decided);
    };
    match run_once(context, id, batch, decode_ms, full).await {
        RunOutcome::Succeeded(output) => {
            let amended = keeper.amend(session.batch, id, now_ms(), &output).await;
            (RunOutcome::Succeeded(output), amended.or(decided))
        }
        // The fast path's answer stands.
        RunOutcome::Failed(failure) => {
            tracing::warn!(code = %failure.code, message = %failure.message, "the VLM round of a session batch failed");
            (fast, decided)
        }
    }
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// One execution of the method on a decoded batch.
async fn run_once(context: &Context, id: Uuid, batch: Arc<Batch>, decode_ms: f64, options: RunOptions) -> RunOutcome {
    let runner = context.runner.clone();
    let sink = HubSink {
        hub: context.hub.clone(),
        id,
    };
    // Its own task: a panic inside a stage fails this run, not the pool.
    let task = tokio::spawn(async move { runner.execute(batch, decode_ms, &options, &sink).await });
    let _abort = AbortOnDrop(task.abort_handle());
    match task.await {
        Ok(Ok(output)) => RunOutcome::Succeeded(Box::new(output)),
        Ok(Err(RunError::Invalid(error))) => RunOutcome::Failed(RunFailure::new("invalid_batch", error.to_string())),
        Ok(Err(error)) => RunOutcome::Failed(RunFailure::new("internal", error.to_string())),
        Err(error) => {
            let message = if error.is_panic() {
                let text = crate::cpu::panic_message(error.into_panic());
                format!("the run stopped on an internal error: {text}")
            } else {
                "the run was stopped".to_string()
            };
            RunOutcome::Failed(RunFailure::new("internal", message))
        }
    }
}

/// The stored batch of run `id`, decoded, and the share of the budget it holds.
async fn decode_stored(
    context: &Context,
    id: Uuid,
    options: &RunOptions,
) -> Result<((Arc<Batch>, f64), Option<Lease>), RunFailure> {
    let encoded = context
        .journal
        .load_batch(id)
        .await
        .map_err(|e| RunFailure::new("storage", e.to_string()))?;
    let reads = context
        .runner
        .reads(options, encoded.frames.len().max(1), !encoded.depth.is_empty());
    let (decoding, running) = batch_cost(&encoded, context.limits, &reads).map_or((0, 0), |c| (c.decoding, c.running));
    let mut share = context.budget.as_ref().map(|budget| budget.lease_anyway(decoding));
    let decoded = context.runner.decode(encoded, context.limits, options).await;
    if let Some(share) = &mut share {
        share.shrink_to(running);
    }
    match decoded {
        Ok(decoded) => Ok(((decoded.batch, decoded.decode_ms), share)),
        Err(RunError::Invalid(error)) => Err(RunFailure::new("invalid_batch", error.to_string())),
        Err(error) => Err(RunFailure::new("internal", error.to_string())),
    }
}

async fn finish(context: &Context, id: Uuid, outcome: RunOutcome, session: Option<SessionWrite>) {
    let history = context.hub.history(id);
    let terminal = match store_outcome(context, id, &outcome, &history, session.as_ref()).await {
        Ok(Stored::Run(run)) => match &outcome {
            RunOutcome::Succeeded(_) => {
                tracing::info!("run succeeded");
                metrics::counter!("seesay_runs_finished_total", "status" => "succeeded").increment(1);
                RunEvent::Result { run }
            }
            RunOutcome::Failed(failure) => {
                tracing::warn!(code = %failure.code, message = %failure.message, "run failed");
                metrics::counter!("seesay_runs_finished_total", "status" => "failed").increment(1);
                RunEvent::Error {
                    code: failure.code.clone(),
                    message: failure.message.clone(),
                }
            }
        },
        Ok(Stored::Gone) => RunEvent::canceled(),
        Ok(Stored::NotHeld) => {
            tracing::warn!("the run's lease expired while it ran and another replica took it up; its outcome counts");
            context.hub.close(id);
            return;
        }
        Err(error) => {
            tracing::error!(%error, "could not store the outcome; the run is retried after a restart");
            RunEvent::Error {
                code: "storage".into(),
                message: format!("the outcome could not be stored: {error}"),
            }
        }
    };
    context.hub.publish(id, terminal);
    context.hub.close(id);
}

/// Stores a run's outcome. While storage is unavailable (a full disk, say) it tries again
/// with a growing pause, so the run ends once storage works again instead of reading
/// `running` until a restart; a permanent error or a shutdown stops the tries (the run is
/// then re-run at the next start).
async fn store_outcome(
    context: &Context,
    id: Uuid,
    outcome: &RunOutcome,
    history: &[SentEvent],
    session: Option<&SessionWrite>,
) -> Result<Stored, JournalError> {
    let mut pause = Duration::from_millis(250);
    let mut shutdown = context.shutdown.clone();
    loop {
        match context.journal.finish(id, outcome, history, session).await {
            Err(JournalError::Unavailable(error)) if !*shutdown.borrow() => {
                tracing::warn!(%error, retry_in_ms = pause.as_millis() as u64, "could not store the outcome; trying again");
                tokio::select! {
                    _ = tokio::time::sleep(pause) => {}
                    _ = stopped(&mut shutdown) => return Err(JournalError::Unavailable(error)),
                }
                pause = (pause * 2).min(Duration::from_secs(5));
            }
            other => return other,
        }
    }
}

/// Turns the runner's stage reports into events and metrics.
struct HubSink {
    hub: Arc<EventHub>,
    id: Uuid,
}

impl EventSink for HubSink {
    fn stage(&self, stage: Stage, state: StageState, elapsed_ms: f64, progress: f64) {
        if state == StageState::Finished {
            metrics::histogram!("seesay_stage_duration_seconds", "stage" => stage.name()).record(elapsed_ms / 1000.0);
        }
        self.hub.publish(
            self.id,
            RunEvent::Stage {
                stage,
                state,
                elapsed_ms,
                progress,
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Mutex;

    use super::*;
    use crate::backends::Backends;
    use crate::runner::CpuPool;

    /// A journal whose `mark_running` panics, or whose `finish` fails for good.
    #[derive(Default)]
    struct FaultyJournal {
        panic_on_start: bool,
        finished: Mutex<Vec<(Uuid, String)>>,
        finish_calls: Mutex<usize>,
    }

    #[async_trait]
    impl RunJournal for FaultyJournal {
        async fn mark_running(&self, _: Uuid) -> Result<Claim, JournalError> {
            if self.panic_on_start {
                panic!("the journal broke");
            }
            Ok(Claim::Claimed)
        }
        async fn load_batch(&self, _: Uuid) -> Result<EncodedBatch, JournalError> {
            Err(JournalError::Permanent("no batch here".into()))
        }
        async fn finish(
            &self,
            id: Uuid,
            outcome: &RunOutcome,
            _: &[SentEvent],
            _: Option<&SessionWrite>,
        ) -> Result<Stored, JournalError> {
            *self.finish_calls.lock().unwrap() += 1;
            if self.panic_on_start {
                let RunOutcome::Failed(failure) = outcome else {
                    panic!("expected a failure")
                };
                self.finished.lock().unwrap().push((id, failure.message.clone()));
                return Ok(Stored::Run(serde_json::json!({"id": id})));
            }
            Err(JournalError::Permanent("the database file is damaged".into()))
        }
        async fn requeue(&self, _: Uuid) -> Result<(), JournalError> {
            Ok(())
        }
    }

    fn runner() -> Arc<Runner> {
        Arc::new(Runner::new(Backends::default(), CpuPool::new(1), "landing pad".into()))
    }

    fn config() -> PoolConfig {
        PoolConfig {
            queue_capacity: 2,
            run_slots: 1,
            limits: DecodeLimits {
                max_pixels: 1_000_000,
                ..DecodeLimits::default()
            },
            shutdown_grace: Duration::from_secs(1),
            budget: None,
            sessions: None,
        }
    }

    async fn ended(pool: &Pool, id: Uuid) {
        if let Some(mut done) = pool.hub().done(id) {
            tokio::time::timeout(Duration::from_secs(10), done.wait_for(|d| *d))
                .await
                .expect("the run ends")
                .unwrap();
        }
    }

    #[tokio::test]
    async fn a_panic_outside_the_stages_fails_the_run_and_frees_its_place() {
        let journal = Arc::new(FaultyJournal {
            panic_on_start: true,
            ..Default::default()
        });
        let (_stop, shutdown) = watch::channel(false);
        let (pool, _dispatcher) = Pool::start(runner(), journal.clone(), config(), shutdown);
        let id = Uuid::new_v4();
        let permit = pool.admission().try_reserve().unwrap();
        let mut events = pool.hub().subscribe_all();
        pool.enqueue(
            permit,
            Job {
                id,
                options: RunOptions::default(),
                decoded: None,
                session: None,
                claimed: false,
            },
        );
        ended(&pool, id).await;
        assert_eq!(pool.admission().in_flight(), 0);
        let finished = journal.finished.lock().unwrap().clone();
        assert_eq!(finished.len(), 1, "{finished:?}");
        assert!(finished[0].1.contains("the journal broke"), "{finished:?}");
        let last = std::iter::from_fn(|| events.try_recv().ok()).last().unwrap();
        assert!(last.terminal && last.json.contains("internal"), "{}", last.json);
    }

    #[tokio::test]
    async fn a_permanent_storage_error_is_not_retried() {
        let journal = Arc::new(FaultyJournal::default());
        let (_stop, shutdown) = watch::channel(false);
        let (pool, _dispatcher) = Pool::start(runner(), journal.clone(), config(), shutdown);
        let id = Uuid::new_v4();
        pool.enqueue(
            pool.admission().try_reserve().unwrap(),
            Job {
                id,
                options: RunOptions::default(),
                decoded: None,
                session: None,
                claimed: false,
            },
        );
        ended(&pool, id).await;
        assert_eq!(*journal.finish_calls.lock().unwrap(), 1);
        assert_eq!(pool.admission().in_flight(), 0);
    }
}
