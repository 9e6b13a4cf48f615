//! The run queue and its workers: admission against `--queue-capacity`, a
//! fixed number of concurrent run tasks (CPU stages still limited by the
//! runner's [`CpuPool`](super::CpuPool)), and the progress events of every
//! run, kept for late subscribers and broadcast to live ones.
//!
//! The pool knows nothing of SQLite: what it must keep durable goes through
//! the [`RunJournal`] trait, which the store implements.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, watch, Notify, Semaphore};
use tokio::task::JoinSet;
use tracing::Instrument;
use utoipa::ToSchema;
use uuid::Uuid;

use super::{EventSink, RunError, RunOutput, Runner, Stage, StageState};
use crate::pipeline::decode::{decode_batch, Batch, DecodeLimits, EncodedBatch};
use crate::pipeline::options::RunOptions;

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
    /// Canceled by the client.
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

/// One progress message of a run (API.md, "Progress over WebSocket").
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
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
    Result {
        #[schema(value_type = Object)]
        run: serde_json::Value,
    },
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
#[derive(Debug, Clone, Serialize, ToSchema)]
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

/// What a run task came to.
#[derive(Debug)]
pub enum RunOutcome {
    Succeeded(Box<RunOutput>),
    Failed(RunFailure),
}

/// What the pool needs kept durable. Implemented by the store.
#[async_trait]
pub trait RunJournal: Send + Sync + 'static {
    /// Marks the run running and counts the attempt; false when the run no longer exists.
    async fn mark_running(&self, id: Uuid) -> Result<bool, String>;
    /// The stored encoded batch (after a restart, when no decoded one is in memory).
    async fn load_batch(&self, id: Uuid) -> Result<EncodedBatch, String>;
    /// Stores the outcome, its pictures and the run's events (in one commit, after the
    /// pictures are on disk); answers the run as it now reads, or None when it was deleted.
    async fn finish(
        &self,
        id: Uuid,
        outcome: &RunOutcome,
        events: &[SentEvent],
    ) -> Result<Option<serde_json::Value>, String>;
    /// Puts a run cut off by a shutdown back in the queue without counting the attempt.
    async fn requeue(&self, id: Uuid) -> Result<(), String>;
}

/// The run queue was full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueFull {
    pub capacity: usize,
}

struct ActiveRun {
    /// Every event so far, in order (the replay of a late subscriber).
    log: Vec<SentEvent>,
    live: broadcast::Sender<SentEvent>,
    progress: Progress,
    started: bool,
    canceled: bool,
    cancel: Arc<Notify>,
    done: watch::Sender<bool>,
}

/// A late subscriber's view: what happened, then what happens.
pub struct Subscription {
    pub replay: Vec<SentEvent>,
    pub live: broadcast::Receiver<SentEvent>,
}

/// The runs accepted and not finished, with their events. Its size is the admission count.
pub struct EventHub {
    capacity: usize,
    runs: Mutex<HashMap<Uuid, ActiveRun>>,
    global: broadcast::Sender<SentEvent>,
}

impl EventHub {
    pub fn new(capacity: usize) -> Self {
        let hub = Self {
            capacity: capacity.max(1),
            runs: Mutex::new(HashMap::new()),
            global: broadcast::channel(4096).0,
        };
        hub.update_gauges();
        hub
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<Uuid, ActiveRun>> {
        // A panic while holding the lock leaves plain data behind: keep going.
        self.runs.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Runs accepted and not finished.
    pub fn in_flight(&self) -> usize {
        self.lock().len()
    }

    /// Takes a place in the queue for a run about to be stored.
    pub fn try_reserve(&self, id: Uuid) -> Result<(), QueueFull> {
        let mut runs = self.lock();
        if runs.len() >= self.capacity {
            return Err(QueueFull {
                capacity: self.capacity,
            });
        }
        runs.insert(id, ActiveRun::new());
        drop(runs);
        self.update_gauges();
        Ok(())
    }

    /// Takes a place regardless of capacity (runs recovered at start were accepted before).
    pub fn reserve_recovered(&self, id: Uuid) {
        self.lock().insert(id, ActiveRun::new());
        self.update_gauges();
    }

    /// Gives back a reservation whose run was never stored.
    pub fn abandon(&self, id: Uuid) {
        self.lock().remove(&id);
        self.update_gauges();
    }

    /// Appends an event to a run's history and sends it to live subscribers.
    pub fn publish(&self, id: Uuid, event: RunEvent) -> Option<SentEvent> {
        let mut runs = self.lock();
        let run = runs.get_mut(&id)?;
        if let RunEvent::Stage { stage, progress, .. } = &event {
            run.progress = Progress {
                stage: Some(*stage),
                fraction: *progress,
            };
        }
        let sent = SentEvent::new(id, run.log.len() as u64 + 1, event);
        run.log.push(sent.clone());
        // No receivers is fine: nobody is watching.
        let _ = run.live.send(sent.clone());
        let _ = self.global.send(sent.clone());
        Some(sent)
    }

    /// The history and a live receiver, taken together so that nothing falls between them.
    pub fn subscribe(&self, id: Uuid) -> Option<Subscription> {
        let runs = self.lock();
        let run = runs.get(&id)?;
        Some(Subscription {
            replay: run.log.clone(),
            live: run.live.subscribe(),
        })
    }

    /// Live events of every run.
    pub fn subscribe_all(&self) -> broadcast::Receiver<SentEvent> {
        self.global.subscribe()
    }

    /// The events so far (what the journal stores at the end).
    pub fn history(&self, id: Uuid) -> Vec<SentEvent> {
        self.lock().get(&id).map(|r| r.log.clone()).unwrap_or_default()
    }

    /// Progress of an active run.
    pub fn progress(&self, id: Uuid) -> Option<Progress> {
        self.lock().get(&id).map(|r| r.progress)
    }

    /// Resolves to true when the run has ended; None when it is not active.
    pub fn done(&self, id: Uuid) -> Option<watch::Receiver<bool>> {
        self.lock().get(&id).map(|r| r.done.subscribe())
    }

    /// Marks a run started; None when it was canceled or removed before.
    fn start(&self, id: Uuid) -> Option<Arc<Notify>> {
        let mut runs = self.lock();
        let run = runs.get_mut(&id)?;
        if run.canceled {
            return None;
        }
        run.started = true;
        let cancel = run.cancel.clone();
        drop(runs);
        self.update_gauges();
        Some(cancel)
    }

    /// Cancels an active run. A queued one ends here; a running one is told to stop.
    /// False when the run is not active.
    pub fn cancel(&self, id: Uuid) -> bool {
        let mut runs = self.lock();
        let Some(run) = runs.get_mut(&id) else {
            return false;
        };
        if run.canceled {
            return true;
        }
        run.canceled = true;
        if run.started {
            run.cancel.notify_one();
            return true;
        }
        drop(runs);
        self.publish(id, RunEvent::canceled());
        self.close(id);
        true
    }

    /// Removes a finished run; its waiters wake up.
    fn close(&self, id: Uuid) {
        if let Some(run) = self.lock().remove(&id) {
            let _ = run.done.send(true);
        }
        self.update_gauges();
    }

    /// Active runs that have been started.
    fn running(&self) -> Vec<Uuid> {
        self.lock()
            .iter()
            .filter(|(_, r)| r.started && !r.canceled)
            .map(|(id, _)| *id)
            .collect()
    }

    fn update_gauges(&self) {
        let runs = self.lock();
        let running = runs.values().filter(|r| r.started).count();
        metrics::gauge!("seesay_queue_depth").set((runs.len() - running) as f64);
        metrics::gauge!("seesay_runs_running").set(running as f64);
    }
}

impl ActiveRun {
    fn new() -> Self {
        Self {
            log: Vec::new(),
            live: broadcast::channel(256).0,
            progress: Progress {
                stage: None,
                fraction: 0.0,
            },
            started: false,
            canceled: false,
            cancel: Arc::new(Notify::new()),
            done: watch::channel(false).0,
        }
    }
}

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
}

/// The worker pool: hands queued runs to a fixed number of run tasks.
pub struct Pool {
    hub: Arc<EventHub>,
    queue: mpsc::UnboundedSender<Job>,
    run_slots: usize,
}

struct Context {
    hub: Arc<EventHub>,
    runner: Arc<Runner>,
    journal: Arc<dyn RunJournal>,
    limits: DecodeLimits,
    shutdown: watch::Receiver<bool>,
}

/// How the pool is set up.
#[derive(Debug, Clone, Copy)]
pub struct PoolConfig {
    /// Runs executing at once; CPU stages are further limited by the runner's CPU pool.
    pub run_slots: usize,
    /// Limits for decoding stored batches after a restart.
    pub limits: DecodeLimits,
    /// How long running runs may finish after shutdown begins.
    pub shutdown_grace: Duration,
}

impl Pool {
    /// Starts the dispatcher. It stops taking runs when `shutdown` turns true, lets running
    /// runs finish within the grace period and puts the others back in the queue; the
    /// returned handle resolves then.
    pub fn start(
        hub: Arc<EventHub>,
        runner: Arc<Runner>,
        journal: Arc<dyn RunJournal>,
        config: PoolConfig,
        shutdown: watch::Receiver<bool>,
    ) -> (Arc<Pool>, tokio::task::JoinHandle<()>) {
        let (queue, jobs) = mpsc::unbounded_channel();
        let run_slots = config.run_slots.max(1);
        let context = Arc::new(Context {
            hub: hub.clone(),
            runner,
            journal,
            limits: config.limits,
            shutdown: shutdown.clone(),
        });
        let handle = tokio::spawn(dispatch(context, jobs, run_slots, config.shutdown_grace, shutdown));
        (Arc::new(Pool { hub, queue, run_slots }), handle)
    }

    pub fn hub(&self) -> &Arc<EventHub> {
        &self.hub
    }

    pub fn run_slots(&self) -> usize {
        self.run_slots
    }

    /// Queues a run whose place was reserved and whose batch is stored.
    pub fn enqueue(&self, job: Job) {
        let id = job.id;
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
        }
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
            run_job(context, job).await;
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

/// Aborts a task when dropped, so that a canceled or cut-off run stops its stages.
struct AbortOnDrop(tokio::task::AbortHandle);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

async fn run_job(context: Arc<Context>, job: Job) {
    let id = job.id;
    let span = tracing::info_span!("run", run_id = %id);
    async move {
        let Some(cancel) = context.hub.start(id) else {
            return;
        };
        match context.journal.mark_running(id).await {
            Ok(true) => {}
            Ok(false) => {
                context.hub.publish(id, RunEvent::canceled());
                context.hub.close(id);
                return;
            }
            Err(error) => {
                tracing::error!(%error, "could not mark the run running");
                finish(&context, id, RunOutcome::Failed(RunFailure::new("storage", error))).await;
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
            outcome = execute(&context, job) => Some(outcome),
            _ = cancel.notified() => None,
        };
        let seconds = started.elapsed().as_secs_f64();
        metrics::histogram!("seesay_run_duration_seconds").record(seconds);
        match outcome {
            Some(outcome) => finish(&context, id, outcome).await,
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

async fn execute(context: &Context, job: Job) -> RunOutcome {
    let (batch, decode_ms) = match job.decoded {
        Some(decoded) => decoded,
        None => match decode_stored(context, job.id).await {
            Ok(decoded) => decoded,
            Err(failure) => return RunOutcome::Failed(failure),
        },
    };
    let runner = context.runner.clone();
    let sink = HubSink {
        hub: context.hub.clone(),
        id: job.id,
    };
    let options = job.options;
    // Its own task: a panic inside a stage fails this run, not the pool.
    let task = tokio::spawn(async move { runner.execute(batch, decode_ms, &options, &sink).await });
    let _abort = AbortOnDrop(task.abort_handle());
    match task.await {
        Ok(Ok(output)) => RunOutcome::Succeeded(Box::new(output)),
        Ok(Err(RunError::Invalid(error))) => RunOutcome::Failed(RunFailure::new("invalid_batch", error.to_string())),
        Ok(Err(RunError::Internal(message))) => RunOutcome::Failed(RunFailure::new("internal", message)),
        Err(error) => {
            let message = if error.is_panic() {
                let text = super::cpu::panic_message(error.into_panic());
                format!("the run stopped on an internal error: {text}")
            } else {
                "the run was stopped".to_string()
            };
            RunOutcome::Failed(RunFailure::new("internal", message))
        }
    }
}

async fn decode_stored(context: &Context, id: Uuid) -> Result<(Arc<Batch>, f64), RunFailure> {
    let encoded = context
        .journal
        .load_batch(id)
        .await
        .map_err(|e| RunFailure::new("storage", e))?;
    let limits = context.limits;
    let decoded = context
        .runner
        .cpu
        .run(move || {
            let started = Instant::now();
            decode_batch(&encoded, limits).map(|batch| (Arc::new(batch), started.elapsed().as_secs_f64() * 1000.0))
        })
        .await
        .map_err(|e| RunFailure::new("internal", e))?;
    decoded.map_err(|e| RunFailure::new("invalid_batch", e.to_string()))
}

async fn finish(context: &Context, id: Uuid, outcome: RunOutcome) {
    let history = context.hub.history(id);
    let terminal = match store_outcome(context, id, &outcome, &history).await {
        Ok(Some(run)) => match &outcome {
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
        Ok(None) => RunEvent::canceled(),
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

/// Stores a run's outcome. While that fails (a full disk, say) it tries again with a growing
/// pause, so the run ends once storage works again instead of reading `running` until a
/// restart; a shutdown stops the tries (the run is then re-run at the next start).
async fn store_outcome(
    context: &Context,
    id: Uuid,
    outcome: &RunOutcome,
    history: &[SentEvent],
) -> Result<Option<serde_json::Value>, String> {
    let mut pause = Duration::from_millis(250);
    let mut shutdown = context.shutdown.clone();
    loop {
        match context.journal.finish(id, outcome, history).await {
            Err(error) if !*shutdown.borrow() => {
                tracing::warn!(%error, retry_in_ms = pause.as_millis() as u64, "could not store the outcome; trying again");
                tokio::select! {
                    _ = tokio::time::sleep(pause) => {}
                    _ = stopped(&mut shutdown) => return Err(error),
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
    use super::*;

    fn stage_event(stage: Stage) -> RunEvent {
        RunEvent::Stage {
            stage,
            state: StageState::Started,
            elapsed_ms: 0.0,
            progress: 0.0,
        }
    }

    #[test]
    fn admission_refuses_beyond_capacity_and_frees_on_close() {
        let hub = EventHub::new(1);
        let (a, b) = (Uuid::new_v4(), Uuid::new_v4());
        hub.try_reserve(a).unwrap();
        assert_eq!(hub.try_reserve(b), Err(QueueFull { capacity: 1 }));
        hub.close(a);
        assert!(hub.try_reserve(b).is_ok());
    }

    #[test]
    fn a_late_subscriber_gets_the_history_then_only_newer_events() {
        let hub = EventHub::new(4);
        let id = Uuid::new_v4();
        hub.try_reserve(id).unwrap();
        hub.publish(id, stage_event(Stage::Decode));
        hub.publish(id, stage_event(Stage::Depth));
        let mut sub = hub.subscribe(id).unwrap();
        hub.publish(id, stage_event(Stage::Gradient));
        let replayed: Vec<u64> = sub.replay.iter().map(|e| e.seq).collect();
        assert_eq!(replayed, vec![1, 2]);
        assert_eq!(sub.live.try_recv().unwrap().seq, 3);
        assert!(sub.live.try_recv().is_err());
    }

    #[test]
    fn events_carry_type_run_and_sequence_in_their_json() {
        let id = Uuid::nil();
        let sent = SentEvent::new(
            id,
            7,
            RunEvent::Status {
                status: RunStatus::Running,
            },
        );
        let json: serde_json::Value = serde_json::from_str(&sent.json).unwrap();
        assert_eq!(json["type"], "status");
        assert_eq!(json["status"], "running");
        assert_eq!(json["seq"], 7);
        assert_eq!(json["run_id"], id.to_string());
        assert!(!sent.terminal);
        assert!(SentEvent::new(id, 8, RunEvent::canceled()).terminal);
    }

    #[test]
    fn canceling_a_queued_run_ends_it_with_a_canceled_error() {
        let hub = EventHub::new(2);
        let id = Uuid::new_v4();
        hub.try_reserve(id).unwrap();
        let mut sub = hub.subscribe(id).unwrap();
        assert!(hub.cancel(id));
        let last = sub.live.try_recv().unwrap();
        assert!(last.terminal && last.json.contains("canceled"));
        assert_eq!(hub.in_flight(), 0);
        assert!(hub.start(id).is_none());
    }

    #[test]
    fn stage_events_move_the_progress() {
        let hub = EventHub::new(1);
        let id = Uuid::new_v4();
        hub.try_reserve(id).unwrap();
        hub.publish(
            id,
            RunEvent::Stage {
                stage: Stage::Fuse,
                state: StageState::Finished,
                elapsed_ms: 3.0,
                progress: 0.7,
            },
        );
        let progress = hub.progress(id).unwrap();
        assert_eq!(progress.stage, Some(Stage::Fuse));
        assert_eq!(progress.fraction, 0.7);
    }
}
