//! Progress over WebSocket: one run's events (replay, then live), or every run's live events.

use std::time::Duration;

use axum::extract::rejection::PathRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::response::Response;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::broadcast::Receiver;
use uuid::Uuid;

use super::runs::{no_run, run_id};
use super::{ApiError, AppState, Problem};
use crate::domain::{RunEvent, RunStatus, SentEvent};
use crate::runner::hub::HeldEvent;
use crate::store::RunRecord;

/// How often a subscriber of a run under way on another replica reads its row again: the
/// relayed events are lost while a replica's connection to the database is (its ending
/// is in the row all the same).
const ELSEWHERE_CHECK: Duration = Duration::from_secs(2);

/// How long one message may take to reach a subscriber. One that reads slower is
/// disconnected: it would hold its place and the events it has not read for good.
const SEND_TIMEOUT: Duration = Duration::from_secs(30);

/// A run's events over WebSocket: what happened, then live, closing after `result` or `error`.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/events",
    tag = "events",
    params(("id" = Uuid, Path, description = "The run's id"), ("access_token" = Option<String>, Query, description = "An API key, for WebSocket clients that cannot set the Authorization header")),
    responses(
        (status = 101, description = "WebSocket only: the run's events, one JSON `EventMessage` (in `components`) per text message, closing after `result` or `error`"),
        (status = 426, description = "Not a WebSocket handshake: this route speaks WebSocket only", body = Problem, content_type = "application/problem+json",
            headers(("Upgrade" = String, description = "websocket"))),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "--max-subscribers WebSocket subscribers are open", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run (or the id is not a UUID)", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn run_events(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let id = run_id(&path?.0)?;
    if state.hub().done(id).is_none() && state.store.get_run(id).await?.is_none() {
        return Err(no_run(id));
    }
    let upgrade = upgrade.map_err(not_a_websocket)?;
    let subscriber = subscriber(&state)?;
    Ok(upgrade.on_upgrade(move |socket| async move {
        let _subscriber = subscriber;
        follow_run(state, id, socket).await
    }))
}

/// Every run's live events over WebSocket, for dashboards.
#[utoipa::path(
    get,
    path = "/v1/events",
    tag = "events",
    params(("access_token" = Option<String>, Query, description = "An API key, for WebSocket clients that cannot set the Authorization header")),
    responses(
        (status = 101, description = "WebSocket only: one JSON `LiveMessage` (in `components`) per text message"),
        (status = 426, description = "Not a WebSocket handshake: this route speaks WebSocket only", body = Problem, content_type = "application/problem+json",
            headers(("Upgrade" = String, description = "websocket"))),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "--max-subscribers WebSocket subscribers are open", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn all_events(
    State(state): State<AppState>,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let upgrade = upgrade.map_err(not_a_websocket)?;
    let subscriber = subscriber(&state)?;
    Ok(upgrade.on_upgrade(move |socket| async move {
        let _subscriber = subscriber;
        follow_all(state, socket).await
    }))
}

/// A subscriber's place under `--max-subscribers`, held while its socket is open.
pub(super) struct Subscriber {
    _place: tokio::sync::OwnedSemaphorePermit,
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        metrics::gauge!("seesay_ws_subscribers").decrement(1.0);
    }
}

pub(super) fn subscriber(state: &AppState) -> Result<Subscriber, ApiError> {
    let permit = state.subscribers.clone().try_acquire_owned().map_err(|_| {
        metrics::counter!("seesay_ws_subscribers_refused_total").increment(1);
        ApiError::AtLimit(format!(
            "the service holds its limit of {} WebSocket subscribers (--max-subscribers); retry later",
            state.max_subscribers
        ))
    })?;
    metrics::gauge!("seesay_ws_subscribers").increment(1.0);
    Ok(Subscriber { _place: permit })
}

/// The events of a run from `after` on: from the hub while it is active, else from the store
/// with the final event rebuilt from the run.
async fn history(state: &AppState, id: Uuid) -> Result<(Vec<SentEvent>, Option<Receiver<HeldEvent>>), ApiError> {
    if let Some(subscription) = state.hub().subscribe(id) {
        return Ok((subscription.replay, Some(subscription.live)));
    }
    // Under way on another replica: its events come relayed. Subscribed before the row is
    // read, so that an ending between the two is not missed.
    let elsewhere = state.store.is_shared().then(|| state.hub().subscribe_elsewhere(id));
    let mut events = state.store.events(id).await?;
    let Some(run) = state.store.get_run(id).await? else {
        return Ok((events, None));
    };
    let next = events.last().map(|e| e.seq).unwrap_or(0) + 1;
    match final_event(run)? {
        Some(last) => {
            events.push(SentEvent::new(id, next, last));
            Ok((events, None))
        }
        None => Ok((events, elsewhere)),
    }
}

/// The last event of a run that has ended, as its row tells it; None while it is under way.
pub(super) fn final_event(run: RunRecord) -> Result<Option<RunEvent>, ApiError> {
    Ok(match run.status {
        RunStatus::Succeeded => Some(RunEvent::Result {
            run: super::run_view::json(run).map_err(|e| ApiError::Internal(e.to_string()))?,
        }),
        RunStatus::Failed => {
            let error = run
                .error
                .unwrap_or_else(|| crate::domain::RunFailure::new("internal", "failed"));
            Some(RunEvent::Error {
                code: error.code,
                message: error.message,
            })
        }
        // Not read back from the store, which deletes a canceled run; answered as its event all the same.
        RunStatus::Canceled => Some(RunEvent::canceled()),
        RunStatus::Queued | RunStatus::Running => None,
    })
}

async fn follow_run(state: AppState, id: Uuid, mut socket: WebSocket) {
    let mut shutdown = state.shutdown.clone();
    let mut sent = 0u64;
    let (replay, mut live) = match history(&state, id).await {
        Ok(found) => found,
        Err(error) => {
            tracing::error!(%error, run_id = %id, "could not read a run's events");
            close(&mut socket, close_code::ERROR, "the events could not be read").await;
            return;
        }
    };
    // Returns true once the final event went out.
    macro_rules! send_new {
        ($events:expr) => {{
            let mut ended = false;
            for event in $events {
                if event.seq <= sent {
                    continue;
                }
                if !send(&mut socket, &event.json).await {
                    return;
                }
                sent = event.seq;
                if event.terminal {
                    ended = true;
                    break;
                }
            }
            ended
        }};
    }
    // Reads the history again (and a new live receiver), sending what was not sent.
    macro_rules! catch_up {
        () => {{
            let Ok((events, next_live)) = history(&state, id).await else {
                close(&mut socket, close_code::ERROR, "the events could not be read").await;
                return;
            };
            live = next_live;
            if send_new!(events) {
                close(&mut socket, close_code::NORMAL, "the run has ended").await;
                return;
            }
        }};
    }
    if send_new!(replay) {
        close(&mut socket, close_code::NORMAL, "the run has ended").await;
        return;
    }
    loop {
        let Some(receiver) = live.as_mut() else {
            // Neither active nor ended: stopped by a shutdown; it resumes at the next start.
            close(
                &mut socket,
                close_code::AWAY,
                "the run resumes after the service restarts",
            )
            .await;
            return;
        };
        tokio::select! {
            received = receiver.recv() => match received {
                Ok(event) => {
                    if send_new!([event]) {
                        close(&mut socket, close_code::NORMAL, "the run has ended").await;
                        return;
                    }
                }
                // Fell behind, or the run left the hub: catch up from the history, skipping what was sent.
                Err(RecvError::Lagged(_)) | Err(RecvError::Closed) => catch_up!(),
            },
            // Under way elsewhere: the row again, now and then.
            _ = tokio::time::sleep(ELSEWHERE_CHECK), if state.store.is_shared() => catch_up!(),
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
            _ = crate::runner::pool::stopped(&mut shutdown) => {
                close(&mut socket, close_code::AWAY, "the service is shutting down").await;
                return;
            }
        }
    }
}

async fn follow_all(state: AppState, mut socket: WebSocket) {
    let mut shutdown = state.shutdown.clone();
    let mut live = state.hub().subscribe_all();
    loop {
        tokio::select! {
            received = live.recv() => match received {
                Ok(event) => {
                    if !send(&mut socket, &event.json).await {
                        return;
                    }
                }
                Err(RecvError::Lagged(missed)) => {
                    if !send(&mut socket, &format!(r#"{{"type":"lagged","missed":{missed}}}"#)).await {
                        return;
                    }
                }
                Err(RecvError::Closed) => return,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
            _ = crate::runner::pool::stopped(&mut shutdown) => {
                close(&mut socket, close_code::AWAY, "the service is shutting down").await;
                return;
            }
        }
    }
}

/// Sends one text message; false when the subscriber is gone or reads too slowly.
pub(super) async fn send(socket: &mut WebSocket, text: &str) -> bool {
    let sending = socket.send(Message::Text(Utf8Bytes::from(text)));
    match tokio::time::timeout(SEND_TIMEOUT, sending).await {
        Ok(sent) => sent.is_ok(),
        Err(_) => {
            metrics::counter!("seesay_ws_slow_subscribers_closed_total").increment(1);
            false
        }
    }
}

/// The most bytes a close frame's reason may hold (a control frame carries 125, the code 2).
pub(super) const MAX_CLOSE_REASON: usize = 123;

/// `reason` cut to what a close frame holds, at a character's boundary.
pub(super) fn close_reason(reason: &str) -> &str {
    let mut end = reason.len().min(MAX_CLOSE_REASON);
    while !reason.is_char_boundary(end) {
        end -= 1;
    }
    &reason[..end]
}

pub(super) fn not_a_websocket(rejection: WebSocketUpgradeRejection) -> ApiError {
    ApiError::UpgradeRequired(format!(
        "this route speaks WebSocket only: connect with a WebSocket client ({})",
        rejection.body_text()
    ))
}

pub(super) async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: close_reason(reason).into(),
    };
    let _ = socket.send(Message::Close(Some(frame))).await;
}
