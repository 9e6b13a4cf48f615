//! `/v1/sessions/{id}/stream`: one WebSocket for a whole approach. The drone
//! sends batches and receives the session's decisions and alerts.
//!
//! Framing (docs/sessions.md): a batch is one text message, its header
//! `{"frames": N, "depth": M, "options": {...}}`, then N binary messages (the
//! frames, oldest first) and M (the depth maps, in the same order). The server
//! sends JSON text messages: `session` first (the session as `GET` answers
//! it), then `accepted` (a batch stored as a run) or `refused` (with the
//! problem a post would get: the stream stays open), and every `decision`,
//! `alert` and `closed` of the session. A message out of order, a header that
//! is not one, or a batch over `--max-body` closes the stream with 1008 or
//! 1009 and the reason.

use axum::body::Bytes;
use axum::extract::rejection::PathRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{close_code, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::response::Response;
use serde::Deserialize;
use tokio::sync::broadcast::error::RecvError;
use uuid::Uuid;

use super::events::{close, close_reason, not_a_websocket, send, subscriber};
use super::runs::{over_budget, submit, BatchOf};
use super::sessions::{closed, find, Session};
use super::{ApiError, AppState, Problem};
use crate::pipeline::decode::{EncodedBatch, MAX_FRAMES};
use crate::session::SessionStatus;

/// A batch's header on the stream.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    frames: usize,
    #[serde(default)]
    depth: usize,
    #[serde(default)]
    options: Option<serde_json::Value>,
}

/// Where the stream is in a batch.
enum Framing {
    /// Waiting for a header.
    Idle,
    /// Reading a batch's images.
    Reading {
        header: Header,
        images: Vec<Bytes>,
        bytes: usize,
    },
}

/// Why a stream is closed on the client's account: the close code and the reason.
#[derive(Debug)]
struct Broken(u16, String);

fn policy(reason: impl Into<String>) -> Broken {
    Broken(close_code::POLICY, close_reason(&reason.into()).to_string())
}

impl Framing {
    /// Takes one message of the client; answers a complete batch.
    fn take(&mut self, message: Message, max_bytes: usize) -> Result<Option<(Header, EncodedBatch)>, Broken> {
        match (std::mem::replace(self, Framing::Idle), message) {
            (Framing::Idle, Message::Text(text)) => {
                let header: Header = serde_json::from_str(text.as_str()).map_err(|e| {
                    policy(format!(
                        "a batch's header is text {{\"frames\": N, \"depth\": M, \"options\": {{...}}}}: {e}"
                    ))
                })?;
                if !(1..=MAX_FRAMES).contains(&header.frames) || header.depth > header.frames {
                    return Err(policy(format!(
                        "a batch has 1 to {MAX_FRAMES} frames and at most one depth map per frame; the header says \
                         {} frames and {} depth maps",
                        header.frames, header.depth
                    )));
                }
                *self = Framing::Reading {
                    header,
                    images: Vec::new(),
                    bytes: 0,
                };
                Ok(None)
            }
            (Framing::Idle, Message::Binary(_)) => Err(policy(
                "an image arrived before its batch's header: send the text header first",
            )),
            (Framing::Reading { header, images, .. }, Message::Text(_)) => Err(policy(format!(
                "a text message arrived while the batch awaited {} more images",
                header.frames + header.depth - images.len()
            ))),
            (
                Framing::Reading {
                    header,
                    mut images,
                    bytes,
                },
                Message::Binary(image),
            ) => {
                let bytes = bytes + image.len();
                if bytes > max_bytes {
                    return Err(Broken(
                        close_code::SIZE,
                        format!("the batch is larger than the limit of {max_bytes} bytes (--max-body)"),
                    ));
                }
                images.push(image);
                if images.len() < header.frames + header.depth {
                    *self = Framing::Reading { header, images, bytes };
                    return Ok(None);
                }
                let depth = images.split_off(header.frames);
                let batch = EncodedBatch {
                    frames: images,
                    depth,
                    hazard_mask: None,
                };
                Ok(Some((header, batch)))
            }
            // Pings are answered by the socket; pongs and closes are the caller's.
            (framing, _) => {
                *self = framing;
                Ok(None)
            }
        }
    }
}

/// A session's stream over WebSocket: batches in, decisions and alerts out.
#[utoipa::path(
    get,
    path = "/v1/sessions/{id}/stream",
    tag = "sessions",
    params(("id" = Uuid, Path, description = "The session's id"), ("access_token" = Option<String>, Query, description = "An API key, for WebSocket clients that cannot set the Authorization header")),
    responses(
        (status = 101, description = "WebSocket only: in, a `StreamBatchHeader` (in `components`) as text and its images as binary messages; out, one JSON `SessionMessage` per text message"),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 426, description = "Not a WebSocket handshake: this route speaks WebSocket only", body = Problem, content_type = "application/problem+json",
            headers(("Upgrade" = String, description = "websocket"))),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such session", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "--max-subscribers WebSocket subscribers are open", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn session_stream(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let session = find(&state.store, path).await?;
    let upgrade = upgrade.map_err(not_a_websocket)?;
    let subscriber = subscriber(&state)?;
    let max = state.max_body;
    Ok(upgrade
        .max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| async move {
            let _subscriber = subscriber;
            follow(state, session.id, socket).await
        }))
}

async fn follow(state: AppState, id: Uuid, mut socket: WebSocket) {
    let Some(keeper) = state.pool.sessions().cloned() else {
        close(&mut socket, close_code::ERROR, "this service keeps no sessions").await;
        return;
    };
    // Subscribed before the session is read: nothing decided between falls through.
    let mut events = keeper.subscribe(id);
    let hello = match state.store.get_session(id).await {
        Ok(Some(session)) => serde_json::json!({"type": "session", "session": Session::from(session)}),
        Ok(None) => {
            close(&mut socket, close_code::NORMAL, "the session was deleted").await;
            return;
        }
        Err(error) => {
            tracing::error!(%error, session = %id, "could not read a session for its stream");
            close(&mut socket, close_code::ERROR, "the session could not be read").await;
            return;
        }
    };
    if !send(&mut socket, &hello.to_string()).await {
        return;
    }
    let mut shutdown = state.shutdown.clone();
    let mut framing = Framing::Idle;
    loop {
        tokio::select! {
            event = events.recv() => match event {
                Ok(json) => {
                    if !send(&mut socket, &json).await {
                        return;
                    }
                    if json.starts_with(r#"{"type":"closed""#) {
                        close(&mut socket, close_code::NORMAL, "the session is closed").await;
                        return;
                    }
                }
                Err(RecvError::Lagged(missed)) => {
                    if !send(&mut socket, &format!(r#"{{"type":"lagged","missed":{missed}}}"#)).await {
                        return;
                    }
                }
                Err(RecvError::Closed) => events = keeper.subscribe(id),
            },
            incoming = socket.recv() => {
                let message = match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(message)) => message,
                };
                match framing.take(message, state.max_body) {
                    Ok(None) => {}
                    Ok(Some((header, batch))) => {
                        if !answer_batch(&state, id, header, batch, &mut socket).await {
                            return;
                        }
                    }
                    Err(Broken(code, reason)) => {
                        metrics::counter!("seesay_session_stream_broken_total").increment(1);
                        close(&mut socket, code, &reason).await;
                        return;
                    }
                }
            },
            _ = crate::runner::pool::stopped(&mut shutdown) => {
                close(&mut socket, close_code::AWAY, "the service is shutting down").await;
                return;
            }
        }
    }
}

/// Admits a batch read from the stream and says so; false when the stream is done.
async fn answer_batch(state: &AppState, id: Uuid, header: Header, batch: EncodedBatch, socket: &mut WebSocket) -> bool {
    let received = std::time::Instant::now();
    let session = match state.store.get_session(id).await {
        Ok(Some(session)) => session,
        Ok(None) => {
            close(socket, close_code::NORMAL, "the session was deleted").await;
            return false;
        }
        Err(error) => return refuse(socket, error.into()).await,
    };
    if session.status == SessionStatus::Closed {
        let _ = send(socket, &refused_json(&closed(&session))).await;
        close(socket, close_code::NORMAL, "the session is closed").await;
        return false;
    }
    let held: usize = batch.frames.iter().chain(&batch.depth).map(Bytes::len).sum();
    // What a post holds while it reads its body (the bytes, and their parts): the same.
    let lease = match state.budget.try_lease(2 * held as u64) {
        Ok(lease) => lease,
        Err(over) => return refuse(socket, over_budget(over, "its images")).await,
    };
    let admitted = async {
        let options = BatchOf::Session(&session).options(header.options)?;
        submit(state, lease, batch, options, Some((id, received))).await
    };
    match admitted.await {
        Ok(run) => {
            let number = run.session.map_or(0, |s| s.number);
            let accepted = serde_json::json!({"type": "accepted", "batch": run.id, "number": number});
            send(socket, &accepted.to_string()).await
        }
        Err(error) => refuse(socket, error).await,
    }
}

fn refused_json(error: &ApiError) -> String {
    let mut refused = serde_json::json!({"type": "refused", "problem": error.problem()});
    if let ApiError::QueueFull { retry_after_s, .. } | ApiError::MemoryFull { retry_after_s, .. } = error {
        refused["retry_after_s"] = (*retry_after_s).into();
    }
    refused.to_string()
}

/// Tells the client its batch was refused; the stream stays open.
async fn refuse(socket: &mut WebSocket, error: ApiError) -> bool {
    if let ApiError::Internal(detail) = &error {
        tracing::error!(%detail, "a streamed batch failed");
    }
    send(socket, &refused_json(&error)).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::strategy::Strategy;

    fn text(s: &str) -> Message {
        Message::Text(s.into())
    }

    fn binary(n: usize) -> Message {
        Message::Binary(Bytes::from(vec![7u8; n]))
    }

    #[test]
    fn a_header_and_its_images_make_a_batch() {
        let mut framing = Framing::Idle;
        assert!(framing
            .take(text(r#"{"frames": 2, "depth": 1}"#), 100)
            .unwrap()
            .is_none());
        assert!(framing.take(binary(10), 100).unwrap().is_none());
        assert!(framing.take(Message::Ping(Bytes::new()), 100).unwrap().is_none());
        assert!(framing.take(binary(10), 100).unwrap().is_none());
        let (header, batch) = framing.take(binary(5), 100).unwrap().unwrap();
        assert_eq!((header.frames, batch.frames.len(), batch.depth.len()), (2, 2, 1));
        assert_eq!(batch.depth[0].len(), 5);
        assert!(matches!(framing, Framing::Idle));
    }

    proptest::proptest! {
        /// Any messages, in any order: a batch with the header's counts, nothing yet, or a
        /// close with a policy or size code and a reason; never a panic.
        #[test]
        fn any_messages_frame_or_close_cleanly(
            messages in proptest::collection::vec(
                proptest::prop_oneof![
                    (0usize..4, 0usize..4, proptest::bool::ANY).prop_map(|(f, d, options)| text(&if options {
                        format!(r#"{{"frames": {f}, "depth": {d}, "options": {{"eta": 0.9}}}}"#)
                    } else {
                        format!(r#"{{"frames": {f}, "depth": {d}}}"#)
                    })),
                    ".{0,40}".prop_map(|t| text(&t)),
                    (0usize..80).prop_map(binary),
                    proptest::strategy::Just(Message::Ping(Bytes::new())),
                ],
                0..24,
            )
        ) {
            let mut framing = Framing::Idle;
            for message in messages {
                match framing.take(message, 150) {
                    Ok(Some((header, batch))) => {
                        proptest::prop_assert_eq!(batch.frames.len(), header.frames);
                        proptest::prop_assert_eq!(batch.depth.len(), header.depth);
                    }
                    Ok(None) => {}
                    Err(Broken(code, reason)) => {
                        proptest::prop_assert!(code == close_code::POLICY || code == close_code::SIZE);
                        proptest::prop_assert!(!reason.is_empty() && reason.len() <= super::super::events::MAX_CLOSE_REASON, "{}", reason);
                        break;
                    }
                }
            }
        }
    }

    #[test]
    fn bad_framing_is_a_policy_close_naming_the_fault() {
        let cases: [(&[Message], u16, &str); 6] = [
            (&[binary(3)], close_code::POLICY, "before its batch's header"),
            (&[text("not json")], close_code::POLICY, "header is text"),
            (&[text(r#"{"frames": 0}"#)], close_code::POLICY, "1 to 16 frames"),
            (
                &[text(r#"{"frames": 1, "depth": 2}"#)],
                close_code::POLICY,
                "one depth map per frame",
            ),
            (
                &[text(r#"{"frames": 2}"#), binary(1), text("{}")],
                close_code::POLICY,
                "awaited 1 more",
            ),
            (
                &[text(r#"{"frames": 2}"#), binary(60), binary(60)],
                close_code::SIZE,
                "larger than the limit",
            ),
        ];
        for (messages, code, words) in cases {
            let mut framing = Framing::Idle;
            let mut broken = None;
            for message in messages.iter().cloned() {
                if let Err(error) = framing.take(message, 100) {
                    broken = Some(error);
                    break;
                }
            }
            let Broken(got, reason) = broken.unwrap_or_else(|| panic!("{words}: not refused"));
            assert_eq!(got, code, "{reason}");
            assert!(reason.contains(words), "{reason}");
        }
    }
}
