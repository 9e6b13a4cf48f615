//! Sessions' batches in the service: what each batch runs with (the VLM
//! cadence), the decision after it, and the events that tell it.
//!
//! The keeper holds each session it has seen since the start in memory (its
//! decision and the evidence of its recent batches) and loads one it has not
//! from the journal: the stored decision, and the stored safety maps of its
//! last decided batches to remember their hazards again. What it decides is
//! made durable with the batch's run, in the run's commit ([`SessionWrite`]).
//!
//! The decision goes out the moment a batch's fast path has run; a VLM round
//! (when due) runs after it on the same batch and amends it.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use serde::Serialize;
use tokio::sync::broadcast;
use uuid::Uuid;

use super::budget::{Lease, MemoryBudget};
use super::hub::EventHub;
use super::pool::{JournalError, SessionJob};
use super::RunOutput;
use crate::pipeline::buffers::Mask;
use crate::pipeline::camera::GeoPosition;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::result::PadSource;
use crate::session::evidence::MAX_REMEMBERED;
use crate::session::{amend, Alert, AlertKind, Decision, SessionBatch, SessionPose, SessionSettings, Step, Tracker};

/// Alerts a session keeps, latest first.
pub const MAX_ALERTS: usize = 50;
/// Messages a session's stream holds for a subscriber that reads behind.
const STREAM_RING: usize = 64;

/// What a batch's run stores about its session, in the run's commit.
#[derive(Debug, Clone)]
pub struct SessionWrite {
    pub batch: SessionBatch,
    /// The decision after this batch.
    pub decision: Decision,
    /// The session's alerts, latest first, capped.
    pub alerts: Vec<Alert>,
    pub prompts: Option<Vec<String>>,
    pub vlm_at_ms: Option<i64>,
    pub origin: Option<GeoPosition>,
    /// The pose the session believes after this batch.
    pub pose: SessionPose,
}

/// A session as the journal keeps it, to take it up again.
pub struct StoredSession {
    pub settings: SessionSettings,
    pub decision: Option<Decision>,
    pub decided_batch: u64,
    pub alerts: Vec<Alert>,
    pub prompts: Option<Vec<String>>,
    pub vlm_at_ms: Option<i64>,
    pub origin: Option<GeoPosition>,
    pub pose: SessionPose,
    /// Its last decided batches, oldest first, with their final unsafe masks.
    pub recent: Vec<RecentBatch>,
}

/// A decided batch, to remember its hazards.
pub struct RecentBatch {
    pub at_ms: i64,
    pub options: RunOptions,
    pub unsafe_mask: Mask,
}

/// What the keeper needs of the store.
#[async_trait]
pub trait SessionJournal: Send + Sync + 'static {
    /// The session, with its last `recent` decided batches; None when it does not exist.
    async fn load_session(&self, id: Uuid, recent: usize) -> Result<Option<StoredSession>, JournalError>;
}

/// What one batch of a session runs: its fast path, and then, when a VLM round is due,
/// the session's method with the VLM agents.
pub struct BatchPlan {
    pub fast: RunOptions,
    pub full: Option<RunOptions>,
}

/// A session in memory.
struct Live {
    tracker: Tracker,
    decided_batch: u64,
    alerts: VecDeque<Alert>,
    prompts: Option<Vec<String>>,
    /// When the last VLM round started (one at a time, at most every `vlm_interval_s`).
    vlm_started_ms: Option<i64>,
    vlm_at_ms: Option<i64>,
    /// The fast path of the last batch raised an alert (other than a better zone): the
    /// next VLM round is due at once.
    threatened: bool,
    /// The evidence's bytes of the memory budget.
    lease: Option<Lease>,
}

impl Live {
    fn write(&self, batch: SessionBatch) -> Option<SessionWrite> {
        Some(SessionWrite {
            batch,
            decision: self.tracker.decision.clone()?,
            alerts: self.alerts.iter().cloned().collect(),
            prompts: self.prompts.clone(),
            vlm_at_ms: self.vlm_at_ms,
            origin: self.tracker.origin,
            pose: self.tracker.pose,
        })
    }
}

/// The VLM-free method a session's batches run between VLM rounds.
fn fast_method(method: Method) -> Method {
    match method {
        Method::Seesay => Method::DetectorGeometry,
        Method::VlmBoxes => Method::Geometry,
        other => other,
    }
}

/// A `decision` event.
#[derive(Serialize)]
struct DecisionEvent<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    session: Uuid,
    batch: Uuid,
    /// The batch's number in its session.
    number: u64,
    decision: &'a Decision,
    changed: bool,
    /// True when the VLM agents amended the fast decision of this batch.
    amended: bool,
    /// From the batch received (its last byte) to this decision sent, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    latency_ms: Option<f64>,
    /// The batch's run in process (its `timings_ms.total`), ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    run_ms: Option<f64>,
}

/// How long a decision took.
#[derive(Default)]
struct Timing {
    latency_ms: Option<f64>,
    run_ms: Option<f64>,
}

/// An `alert` event.
#[derive(Serialize)]
struct AlertEvent<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    session: Uuid,
    #[serde(flatten)]
    alert: &'a Alert,
}

/// The sessions under way, and their events.
pub struct SessionKeeper {
    journal: Arc<dyn SessionJournal>,
    hub: Arc<EventHub>,
    budget: Option<MemoryBudget>,
    live: Mutex<HashMap<Uuid, Arc<tokio::sync::Mutex<Option<Live>>>>>,
    streams: Mutex<HashMap<Uuid, broadcast::Sender<Arc<str>>>>,
}

impl SessionKeeper {
    pub fn new(journal: Arc<dyn SessionJournal>, hub: Arc<EventHub>, budget: Option<MemoryBudget>) -> Self {
        Self {
            journal,
            hub,
            budget,
            live: Mutex::new(HashMap::new()),
            streams: Mutex::new(HashMap::new()),
        }
    }

    fn entry(&self, id: Uuid) -> Arc<tokio::sync::Mutex<Option<Live>>> {
        self.live
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(id)
            .or_default()
            .clone()
    }

    /// The session in memory, loaded from the journal first when needed.
    async fn with_live<T>(&self, id: Uuid, work: impl FnOnce(&mut Live) -> T) -> Result<Option<T>, JournalError> {
        let entry = self.entry(id);
        let mut slot = entry.lock().await;
        if slot.is_none() {
            let Some(stored) = self.journal.load_session(id, MAX_REMEMBERED).await? else {
                return Ok(None);
            };
            let mut tracker = Tracker::new(stored.settings);
            tracker.origin = stored.origin;
            tracker.pose = stored.pose;
            for batch in &stored.recent {
                tracker.remember(batch.at_ms, &batch.options, &batch.unsafe_mask);
            }
            tracker.vlm_pad = stored
                .decision
                .as_ref()
                .map(|d| d.pad.clone())
                .filter(|pad| pad.source == PadSource::Vlm);
            tracker.decision = stored.decision;
            let lease = self
                .budget
                .as_ref()
                .map(|b| b.lease_anyway(tracker.evidence.bytes() as u64));
            *slot = Some(Live {
                tracker,
                decided_batch: stored.decided_batch,
                alerts: stored.alerts.into(),
                prompts: stored.prompts,
                vlm_started_ms: stored.vlm_at_ms,
                vlm_at_ms: stored.vlm_at_ms,
                threatened: false,
                lease,
            });
        }
        Ok(slot.as_mut().map(work))
    }

    /// What a batch of session `id` with `options` (the session's merged with the batch's)
    /// runs, at `now_ms`.
    pub async fn plan(&self, id: Uuid, options: &RunOptions, now_ms: i64) -> BatchPlan {
        let planned = self
            .with_live(id, |live| {
                let mut fast = live.tracker.seeded(options);
                if fast.prompts.is_none() {
                    fast.prompts = live.prompts.clone();
                }
                let method = options.method.unwrap_or(Method::Seesay);
                if fast_method(method) == method {
                    return BatchPlan { fast, full: None };
                }
                let interval_ms = (live.tracker.settings.vlm_interval_s * 1000.0) as i64;
                let due = live.threatened || live.vlm_started_ms.is_none_or(|t| now_ms - t >= interval_ms);
                let full = due.then(|| {
                    live.vlm_started_ms = Some(now_ms);
                    live.threatened = false;
                    fast.clone()
                });
                fast.method = Some(fast_method(method));
                BatchPlan { fast, full }
            })
            .await;
        match planned {
            Ok(Some(plan)) => plan,
            Ok(None) => BatchPlan {
                fast: options.clone(),
                full: None,
            },
            Err(error) => {
                tracing::warn!(session = %id, %error, "could not read the session; the batch runs as posted");
                BatchPlan {
                    fast: options.clone(),
                    full: None,
                }
            }
        }
    }

    /// Decides after a batch's run (`options` as it ran, arrived at `at_ms`), sends the
    /// decision and its alerts, and answers what to store with the run.
    pub async fn decide(
        &self,
        job: SessionJob,
        run: Uuid,
        options: &RunOptions,
        output: &RunOutput,
    ) -> Option<SessionWrite> {
        let SessionJob { batch, at_ms, received } = job;
        let session = batch.session;
        let budget = self.budget.clone();
        let decided = self.with_live(session, |live| {
            if batch.number <= live.decided_batch {
                // Decided already (a batch that came late, or one run again after a restart).
                let decision = live.tracker.decision.clone()?;
                return Some((
                    Step {
                        decision,
                        alerts: Vec::new(),
                        changed: false,
                    },
                    live.write(batch),
                ));
            }
            // The decision carries `vlm_at` on from the one before (set when the VLM amended it).
            let step = live
                .tracker
                .observe(run, at_ms, options, &output.result, &output.safety_map);
            if let Some(budget) = &budget {
                live.lease = Some(budget.lease_anyway(live.tracker.evidence.bytes() as u64));
            }
            // A threat the fast path saw calls the VLM at once; a better zone does not.
            live.threatened = step.alerts.iter().any(|a| a.kind != AlertKind::ZoneChanged);
            for alert in &step.alerts {
                live.alerts.push_front(alert.clone());
            }
            live.alerts.truncate(MAX_ALERTS);
            live.decided_batch = batch.number;
            let write = live.write(batch);
            Some((step, write))
        });
        match decided.await {
            Ok(Some(Some((step, write)))) => {
                let latency_ms = received.map(|r| r.elapsed().as_secs_f64() * 1000.0);
                if let Some(ms) = latency_ms {
                    metrics::histogram!("seesay_session_decision_seconds").record(ms / 1000.0);
                }
                let timing = Timing {
                    latency_ms,
                    run_ms: output.result.timings_ms.get("total").copied(),
                };
                self.send(batch, run, &step, false, timing);
                write
            }
            Ok(_) => None,
            Err(error) => {
                tracing::error!(session = %session, %error, "could not read the session: the batch has no decision");
                None
            }
        }
    }

    /// Amends the decision with the VLM agents' answer for a batch decided already.
    pub async fn amend(&self, batch: SessionBatch, run: Uuid, at_ms: i64, output: &RunOutput) -> Option<SessionWrite> {
        let result = &output.result;
        let amended = self.with_live(batch.session, |live| {
            if result.coverage.vlm {
                live.vlm_at_ms = Some(at_ms);
                if let Some(refined) = &result.prompts.refined {
                    live.prompts = Some(refined.clone());
                }
            }
            let current = live.tracker.decision.as_ref()?;
            let step = amend(current, &result.pad, run, at_ms);
            if result.pad.source == PadSource::Vlm {
                live.tracker.vlm_pad = Some(step.decision.pad.clone());
            }
            for alert in &step.alerts {
                live.alerts.push_front(alert.clone());
            }
            live.alerts.truncate(MAX_ALERTS);
            live.tracker.decision = Some(step.decision.clone());
            let write = live.write(SessionBatch {
                session: batch.session,
                number: live.decided_batch,
            });
            Some((step, write))
        });
        match amended.await {
            Ok(Some(Some((step, write)))) => {
                self.send(batch, run, &step, true, Timing::default());
                write
            }
            Ok(_) => None,
            Err(error) => {
                tracing::error!(session = %batch.session, %error, "could not read the session: the VLM's answer was not applied");
                None
            }
        }
    }

    /// Sends a step's decision and alerts on the session's stream and every run's events;
    /// `amended`: the VLM's answer amending the batch's fast decision.
    fn send(&self, batch: SessionBatch, run: Uuid, step: &Step, amended: bool, timing: Timing) {
        let decision = DecisionEvent {
            kind: "decision",
            session: batch.session,
            batch: run,
            number: batch.number,
            decision: &step.decision,
            changed: step.changed,
            amended,
            latency_ms: timing.latency_ms,
            run_ms: timing.run_ms,
        };
        self.publish(batch.session, run, &decision);
        for alert in &step.alerts {
            metrics::counter!("seesay_session_alerts_total", "kind" => alert.kind.name()).increment(1);
            self.publish(
                batch.session,
                run,
                &AlertEvent {
                    kind: "alert",
                    session: batch.session,
                    alert,
                },
            );
        }
    }

    fn publish(&self, session: Uuid, run: Uuid, event: &impl Serialize) {
        let json: Arc<str> = match serde_json::to_string(event) {
            Ok(json) => json.into(),
            Err(error) => {
                tracing::error!(%error, "a session event could not be written");
                return;
            }
        };
        let mut streams = self.streams.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(stream) = streams.get(&session) {
            if stream.send(json.clone()).is_err() {
                // Nobody follows it any more.
                streams.remove(&session);
            }
        }
        drop(streams);
        self.hub.broadcast(run, json);
    }

    /// Live events of one session (its stream).
    pub fn subscribe(&self, session: Uuid) -> broadcast::Receiver<Arc<str>> {
        self.streams
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(session)
            .or_insert_with(|| broadcast::channel(STREAM_RING).0)
            .subscribe()
    }

    /// Forgets a session that closed or was deleted, telling its followers why.
    pub fn close(&self, session: Uuid, reason: &str) {
        self.live.lock().unwrap_or_else(|e| e.into_inner()).remove(&session);
        let event = serde_json::json!({"type": "closed", "session": session, "reason": reason});
        let json: Arc<str> = event.to_string().into();
        if let Some(stream) = self.streams.lock().unwrap_or_else(|e| e.into_inner()).remove(&session) {
            let _ = stream.send(json.clone());
        }
        self.hub.broadcast(session, json);
    }

    /// Sessions held in memory.
    pub fn held(&self) -> usize {
        self.live.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
}
