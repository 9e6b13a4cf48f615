//! Events across replicas that share one database: every event this service publishes
//! goes to the others through Postgres (`NOTIFY`), and theirs come in here (`LISTEN`),
//! so a subscriber sees a run's events whichever replica runs it.
//!
//! A message is `<replica> <kind> <body>`: kind `e` is an event and `t` a run's last
//! one, the body its JSON; an event too large for a notification (a `result` with many
//! zones) goes as kind `r`, its body `<run id> <seq>`, and the receiver reads how the
//! run ended from its row. A replica ignores its own messages.

use std::sync::Arc;

use futures_util::FutureExt as _;
use tokio::sync::{mpsc, watch};
use uuid::Uuid;

use super::events::final_event;
use super::AppState;
use crate::domain::SentEvent;
use crate::runner::pool::stopped;
use crate::store::MAX_REPLICA_MESSAGE;

/// The most events relayed in one commit.
const RELAYED_AT_ONCE: usize = 64;

/// How long the first event of a burst waits for the rest before they are relayed.
const RELAY_LINGER: std::time::Duration = std::time::Duration::from_millis(5);

/// Starts relaying this service's events to the other replicas and theirs to its
/// subscribers, until `shutdown`.
pub(super) async fn start(state: &AppState, shutdown: watch::Receiver<bool>) -> anyhow::Result<()> {
    let Some(mut messages) = state.store.replica_messages().await? else {
        return Ok(());
    };
    let (outbox, mut outgoing) = mpsc::unbounded_channel::<SentEvent>();
    state.hub().relay_to(outbox);
    let sender = state.clone();
    tokio::spawn(async move {
        // One sender, so the others get this replica's events in the order they happened;
        // what piled up while it sent goes in the next commit together.
        let mut events = Vec::new();
        while outgoing.recv_many(&mut events, RELAYED_AT_ONCE).await > 0 {
            // A run's events come in bursts (a stage ends, the next starts): a moment's
            // wait sends a burst in one commit, not one commit an event.
            tokio::time::sleep(RELAY_LINGER).await;
            while events.len() < RELAYED_AT_ONCE
                && outgoing
                    .recv_many(&mut events, RELAYED_AT_ONCE)
                    .now_or_never()
                    .is_some_and(|n| n > 0)
            {}
            let messages: Vec<String> = events.drain(..).map(|e| encode(sender.store.replica(), &e)).collect();
            if let Err(error) = sender.store.notify_replicas(&messages).await {
                tracing::warn!(%error, events = messages.len(), "could not relay events to the other replicas");
            }
        }
    });
    let receiver = state.clone();
    let mut shutdown = shutdown;
    tokio::spawn(async move {
        loop {
            let message = tokio::select! {
                message = messages.next() => message,
                _ = stopped(&mut shutdown) => return,
            };
            match message {
                Ok(message) => receive(&receiver, &message).await,
                Err(error) => {
                    tracing::warn!(%error, "the other replicas' events could not be read; listening again");
                    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                }
            }
        }
    });
    Ok(())
}

fn encode(replica: &str, event: &SentEvent) -> String {
    let kind = if event.terminal { 't' } else { 'e' };
    let message = format!("{replica} {kind} {}", event.json);
    if message.len() <= MAX_REPLICA_MESSAGE {
        message
    } else {
        format!("{replica} r {} {}", event.run_id, event.seq)
    }
}

/// A message of another replica, as the event it carries, for this service's subscribers.
async fn receive(state: &AppState, message: &str) {
    let mut fields = message.splitn(3, ' ');
    let (Some(replica), Some(kind), Some(body)) = (fields.next(), fields.next(), fields.next()) else {
        tracing::warn!("an unreadable message between replicas was dropped");
        return;
    };
    if replica == state.store.replica() {
        return;
    }
    let event = match kind {
        "e" | "t" => event_of(body, kind == "t"),
        "r" => ended_run(state, body).await,
        _ => None,
    };
    match event {
        Some(event) => state.hub().relayed(event),
        None => tracing::warn!(kind, "an unreadable message between replicas was dropped"),
    }
}

/// The event whose JSON (an `EventMessage`) is `json`.
fn event_of(json: &str, terminal: bool) -> Option<SentEvent> {
    #[derive(serde::Deserialize)]
    struct Head {
        run_id: Uuid,
        seq: u64,
    }
    let head: Head = serde_json::from_str(json).ok()?;
    Some(SentEvent {
        run_id: head.run_id,
        seq: head.seq,
        json: Arc::from(json),
        terminal,
    })
}

/// The last event of the run `<id> <seq>` names, read from its row.
async fn ended_run(state: &AppState, body: &str) -> Option<SentEvent> {
    let (id, seq) = body.split_once(' ')?;
    let (id, seq) = (Uuid::parse_str(id).ok()?, seq.parse().ok()?);
    let run = state.store.get_run(id).await.ok()??;
    let event = final_event(run).ok()??;
    Some(SentEvent::new(id, seq, event))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{RunEvent, RunStatus};

    #[test]
    fn an_event_travels_whole_and_a_long_one_as_its_run() {
        let id = Uuid::now_v7();
        let status = SentEvent::new(
            id,
            2,
            RunEvent::Status {
                status: RunStatus::Running,
            },
        );
        let message = encode("replica-a", &status);
        let (replica, rest) = message.split_once(' ').unwrap();
        assert_eq!(replica, "replica-a");
        let (kind, json) = rest.split_once(' ').unwrap();
        let back = event_of(json, kind == "t").unwrap();
        assert_eq!((back.run_id, back.seq, back.terminal), (id, 2, false));
        assert_eq!(back.json, status.json);
        let long = SentEvent {
            json: format!("{{\"pad\":\"{}\"}}", "x".repeat(MAX_REPLICA_MESSAGE)).into(),
            terminal: true,
            ..status
        };
        assert_eq!(encode("replica-a", &long), format!("replica-a r {id} 2"));
        assert!(event_of("not json", false).is_none());
    }
}
