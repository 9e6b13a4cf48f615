//! The event fan-out of the runs under way: each run's history, kept for
//! late subscribers, and its live events, broadcast to the current ones;
//! cancellation and the "done" signal that `?wait=` and `DELETE` wait on.
//!
//! An entry opens when a stored run is queued and closes when it has ended;
//! it holds the run's [`Permit`], so closing gives its queue place back.
//!
//! The events held (histories, and the rings that slow subscribers read behind) count
//! against the memory budget for as long as anything holds them.
//!
//! Replicas sharing one database relay their events to each other (the `http` layer
//! carries them through Postgres): every event published here also goes to the
//! [`EventHub::relay_to`] outbox, and the events of runs under way elsewhere come in
//! through [`EventHub::relayed`], to every run's subscribers and to those of that run.

use std::collections::HashMap;
use std::ops::Deref;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::{broadcast, mpsc, watch, Notify};
use uuid::Uuid;

use super::admission::Permit;
use super::budget::{Lease, MemoryBudget};
use crate::domain::{Progress, RunEvent, SentEvent};

/// Events the ring of every run's events keeps for its subscribers.
const GLOBAL_RING: usize = 4096;
/// Events the ring of one run keeps for its subscribers.
const RUN_RING: usize = 256;
/// What an event holds beside its JSON text (the struct, the ring's slot, the lease).
const EVENT_OVERHEAD_BYTES: usize = 128;

/// An event as the hub holds it: its bytes are leased from the memory budget until the
/// last ring, history or subscriber lets go of it.
#[derive(Debug, Clone)]
pub struct HeldEvent {
    event: SentEvent,
    _bytes: Option<Arc<Lease>>,
}

impl Deref for HeldEvent {
    type Target = SentEvent;

    fn deref(&self) -> &SentEvent {
        &self.event
    }
}

struct ActiveRun {
    /// Every event so far, in order (the replay of a late subscriber).
    log: Vec<HeldEvent>,
    live: broadcast::Sender<HeldEvent>,
    progress: Progress,
    started: bool,
    canceled: bool,
    cancel: Arc<Notify>,
    done: watch::Sender<bool>,
    /// Its place in the queue, given back when the entry closes.
    _permit: Permit,
}

/// A late subscriber's view: what happened, then what happens.
pub struct Subscription {
    pub replay: Vec<SentEvent>,
    pub live: broadcast::Receiver<HeldEvent>,
}

/// The runs queued or running, with their events.
pub struct EventHub {
    runs: Mutex<HashMap<Uuid, ActiveRun>>,
    global: broadcast::Sender<HeldEvent>,
    /// Where the events' bytes are leased from (none: not counted).
    budget: Option<MemoryBudget>,
    /// Where this service's events go for the other replicas (none: alone).
    outbox: Mutex<Option<mpsc::UnboundedSender<SentEvent>>>,
    /// The subscribers of runs under way on other replicas, by run.
    elsewhere: Mutex<HashMap<Uuid, broadcast::Sender<HeldEvent>>>,
}

impl EventHub {
    pub fn new(budget: Option<MemoryBudget>) -> Self {
        let hub = Self {
            runs: Mutex::new(HashMap::new()),
            global: broadcast::channel(GLOBAL_RING).0,
            budget,
            outbox: Mutex::new(None),
            elsewhere: Mutex::new(HashMap::new()),
        };
        hub.update_gauges();
        hub
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<Uuid, ActiveRun>> {
        // A panic while holding the lock leaves plain data behind: keep going.
        self.runs.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Opens the entry of a stored run, which holds its place until it closes; false
    /// (and the place given back) when the run has one already: it is queued or running
    /// here once.
    pub fn open(&self, id: Uuid, permit: Permit) -> bool {
        let opened = match self.lock().entry(id) {
            std::collections::hash_map::Entry::Occupied(_) => false,
            std::collections::hash_map::Entry::Vacant(entry) => {
                entry.insert(ActiveRun::new(permit));
                true
            }
        };
        self.update_gauges();
        opened
    }

    /// True while the run is queued or running here.
    pub fn is_active(&self, id: Uuid) -> bool {
        self.lock().contains_key(&id)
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
        let held = self.held(sent.clone());
        run.log.push(held.clone());
        // No receivers is fine: nobody is watching.
        let _ = run.live.send(held.clone());
        let _ = self.global.send(held);
        drop(runs);
        self.send_out(&sent);
        Some(sent)
    }

    /// Sends every event published from now on to `outbox` too, for the other replicas.
    pub fn relay_to(&self, outbox: mpsc::UnboundedSender<SentEvent>) {
        *self.outbox.lock().unwrap_or_else(|e| e.into_inner()) = Some(outbox);
    }

    fn send_out(&self, event: &SentEvent) {
        if let Some(outbox) = &*self.outbox.lock().unwrap_or_else(|e| e.into_inner()) {
            // A relay that stopped loses the other replicas this event, not this one's run.
            let _ = outbox.send(event.clone());
        }
    }

    /// The event with its bytes leased from the budget, taken even past it: the event
    /// exists already, and new requests wait instead.
    fn held(&self, event: SentEvent) -> HeldEvent {
        let bytes = self
            .budget
            .as_ref()
            .map(|budget| Arc::new(budget.lease_anyway((event.json.len() + EVENT_OVERHEAD_BYTES) as u64)));
        HeldEvent { event, _bytes: bytes }
    }

    /// An event of another replica: to the subscribers of every run's events and of its
    /// run. A run queued here that another replica runs now is no longer this one's to
    /// run: its entry closes (its waiters read it from the store from then on).
    pub fn relayed(&self, event: SentEvent) {
        let id = event.run_id;
        let held = self.held(event);
        let _ = self.global.send(held.clone());
        let taken = {
            let runs = self.lock();
            runs.get(&id).is_some_and(|run| !run.started)
        };
        if taken {
            self.close(id);
        }
        let mut elsewhere = self.elsewhere.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(live) = elsewhere.get(&id) {
            if held.terminal || live.send(held).is_err() {
                // The run has ended, or nobody here is watching it any more.
                elsewhere.remove(&id);
            }
        }
    }

    /// Live events of a run under way on another replica, as they are relayed here.
    pub fn subscribe_elsewhere(&self, id: Uuid) -> broadcast::Receiver<HeldEvent> {
        let mut elsewhere = self.elsewhere.lock().unwrap_or_else(|e| e.into_inner());
        elsewhere.retain(|_, live| live.receiver_count() > 0);
        elsewhere
            .entry(id)
            .or_insert_with(|| broadcast::channel(RUN_RING).0)
            .subscribe()
    }

    /// Sends a message that belongs to no run's history (a session's decision or alert,
    /// about batch `run_id`) to the subscribers of every run's events.
    pub fn broadcast(&self, run_id: Uuid, json: Arc<str>) {
        let event = SentEvent {
            run_id,
            seq: 0,
            json,
            terminal: false,
        };
        self.send_out(&event);
        let _ = self.global.send(self.held(event));
    }

    /// The history and a live receiver, taken together so that nothing falls between them.
    pub fn subscribe(&self, id: Uuid) -> Option<Subscription> {
        let runs = self.lock();
        let run = runs.get(&id)?;
        Some(Subscription {
            replay: run.log.iter().map(|held| held.event.clone()).collect(),
            live: run.live.subscribe(),
        })
    }

    /// Live events of every run.
    pub fn subscribe_all(&self) -> broadcast::Receiver<HeldEvent> {
        self.global.subscribe()
    }

    /// The events so far (what the journal stores at the end).
    pub fn history(&self, id: Uuid) -> Vec<SentEvent> {
        self.lock()
            .get(&id)
            .map(|r| r.log.iter().map(|held| held.event.clone()).collect())
            .unwrap_or_default()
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
    pub(super) fn start(&self, id: Uuid) -> Option<Arc<Notify>> {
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

    /// Removes a finished run; its waiters wake up and its place is given back.
    pub(super) fn close(&self, id: Uuid) {
        let closed = self.lock().remove(&id);
        if let Some(run) = closed {
            let _ = run.done.send(true);
        }
        self.update_gauges();
    }

    /// Every active run: queued or running here.
    pub fn active(&self) -> Vec<Uuid> {
        self.lock().keys().copied().collect()
    }

    /// Active runs that have been started.
    pub(super) fn running(&self) -> Vec<Uuid> {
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
    fn new(permit: Permit) -> Self {
        Self {
            log: Vec::new(),
            live: broadcast::channel(RUN_RING).0,
            progress: Progress {
                stage: None,
                fraction: 0.0,
            },
            started: false,
            canceled: false,
            cancel: Arc::new(Notify::new()),
            done: watch::channel(false).0,
            _permit: permit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{RunStatus, Stage, StageState};
    use crate::runner::admission::Admission;

    fn stage_event(stage: Stage) -> RunEvent {
        RunEvent::Stage {
            stage,
            state: StageState::Started,
            elapsed_ms: 0.0,
            progress: 0.0,
        }
    }

    fn opened(hub: &EventHub, admission: &Admission) -> Uuid {
        let id = Uuid::new_v4();
        assert!(hub.open(id, admission.try_reserve().unwrap()));
        id
    }

    #[test]
    fn the_events_held_count_against_the_budget_until_nothing_holds_them() {
        let budget = MemoryBudget::new(1 << 20);
        let hub = EventHub::new(Some(budget.clone()));
        let admission = Admission::new(1);
        let id = opened(&hub, &admission);
        let mut subscriber = hub.subscribe_all();
        let sent = [Stage::Decode, Stage::Depth].map(|stage| hub.publish(id, stage_event(stage)).unwrap());
        let held = |event: &SentEvent| (event.json.len() + EVENT_OVERHEAD_BYTES) as u64;
        assert_eq!(budget.used(), held(&sent[0]) + held(&sent[1]));
        hub.close(id);
        assert_eq!(
            budget.used(),
            held(&sent[0]) + held(&sent[1]),
            "the ring still holds them"
        );
        let read = subscriber.try_recv().unwrap();
        assert_eq!(read.seq, 1);
        drop((hub, subscriber));
        assert_eq!(budget.used(), held(&sent[0]), "the event read is held by its reader");
        drop(read);
        assert_eq!(budget.used(), 0);
    }

    #[test]
    fn a_run_is_open_once_and_a_second_place_for_it_is_given_back() {
        let (hub, admission) = (EventHub::new(None), Admission::new(2));
        let id = opened(&hub, &admission);
        assert!(!hub.open(id, admission.try_reserve().unwrap()));
        assert_eq!(admission.in_flight(), 1);
    }

    #[test]
    fn an_event_from_another_replica_reaches_every_subscriber_and_closes_a_run_queued_here() {
        let (hub, admission) = (EventHub::new(None), Admission::new(2));
        let queued_here = opened(&hub, &admission);
        let mut all = hub.subscribe_all();
        let elsewhere = Uuid::new_v4();
        let mut one = hub.subscribe_elsewhere(elsewhere);
        let status = |id| {
            SentEvent::new(
                id,
                1,
                RunEvent::Status {
                    status: crate::domain::RunStatus::Running,
                },
            )
        };
        hub.relayed(status(elsewhere));
        assert_eq!(one.try_recv().unwrap().run_id, elsewhere);
        assert_eq!(all.try_recv().unwrap().run_id, elsewhere);
        hub.relayed(status(queued_here));
        assert!(!hub.is_active(queued_here), "another replica runs it now");
        assert_eq!(admission.in_flight(), 0);
    }

    #[test]
    fn closing_a_run_gives_its_place_back() {
        let (hub, admission) = (EventHub::new(None), Admission::new(1));
        let id = opened(&hub, &admission);
        assert!(admission.try_reserve().is_err());
        hub.close(id);
        assert!(admission.try_reserve().is_ok());
    }

    #[test]
    fn a_late_subscriber_gets_the_history_then_only_newer_events() {
        let (hub, admission) = (EventHub::new(None), Admission::new(4));
        let id = opened(&hub, &admission);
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
        let (hub, admission) = (EventHub::new(None), Admission::new(2));
        let id = opened(&hub, &admission);
        let mut sub = hub.subscribe(id).unwrap();
        assert!(hub.cancel(id));
        let last = sub.live.try_recv().unwrap();
        assert!(last.terminal && last.json.contains("canceled"));
        assert_eq!(admission.in_flight(), 0);
        assert!(hub.start(id).is_none());
    }

    #[test]
    fn stage_events_move_the_progress() {
        let (hub, admission) = (EventHub::new(None), Admission::new(1));
        let id = opened(&hub, &admission);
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
