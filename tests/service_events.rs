//! Progress over WebSocket against the real server: replay of a finished run, replay
//! followed by live events without gaps, and the global stream.

mod service_support;

use std::time::Duration;

use futures_util::StreamExt;
use serde_json::Value;
use service_support::*;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Reads text messages until the server closes; answers them and the close code.
async fn read_until_close(socket: &mut Socket) -> (Vec<Value>, Option<CloseCode>) {
    let mut events = Vec::new();
    loop {
        let message = tokio::time::timeout(Duration::from_secs(60), socket.next())
            .await
            .expect("the server sends or closes within a minute");
        match message {
            Some(Ok(Message::Text(text))) => events.push(serde_json::from_str(&text).unwrap()),
            Some(Ok(Message::Close(frame))) => return (events, frame.map(|f| f.code)),
            Some(Ok(_)) => {}
            None | Some(Err(_)) => return (events, None),
        }
    }
}

fn assert_complete_history(events: &[Value], id: &str) {
    let seqs: Vec<u64> = events.iter().map(|e| e["seq"].as_u64().unwrap()).collect();
    let expected: Vec<u64> = (1..=events.len() as u64).collect();
    assert_eq!(seqs, expected, "no gaps, no duplicates: {events:?}");
    assert!(events.iter().all(|e| e["run_id"] == id));
    assert_eq!(events[0]["type"], "status");
    assert_eq!(events[0]["status"], "queued");
    assert!(events.iter().any(|e| e["type"] == "status" && e["status"] == "running"));
    let stages: Vec<&Value> = events.iter().filter(|e| e["type"] == "stage").collect();
    assert!(stages
        .iter()
        .any(|e| e["stage"] == "gradient" && e["state"] == "finished"));
    for stage in &stages {
        assert!(stage["elapsed_ms"].as_f64().is_some() && stage["progress"].as_f64().is_some());
    }
    let last = events.last().unwrap();
    assert_eq!(last["type"], "result", "{last}");
    assert_eq!(last["run"]["status"], "succeeded");
    assert_eq!(last["run"]["id"], id);
}

#[tokio::test]
async fn a_finished_run_replays_every_event_and_closes_normally() {
    let server = Server::start(&[], &[]);
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(2, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    let id = run["id"].as_str().unwrap();
    let (mut socket, _) = tokio_tungstenite::connect_async(server.ws_url(&format!("/v1/runs/{id}/events")))
        .await
        .unwrap();
    let (events, close) = read_until_close(&mut socket).await;
    assert_complete_history(&events, id);
    assert_eq!(close, Some(CloseCode::Normal));
}

#[tokio::test]
async fn a_subscriber_during_the_run_gets_the_replay_then_live_events_without_gaps() {
    let server = Server::start(&["--workers", "1"], &[]);
    let (status, _, run) = post_batch(&server, "", &batch_parts(4, 480, 360, &gradient_options()), None).await;
    assert_eq!(status, 202, "{run}");
    let id = run["id"].as_str().unwrap();
    let (mut socket, _) = tokio_tungstenite::connect_async(server.ws_url(&format!("/v1/runs/{id}/events")))
        .await
        .unwrap();
    let (events, close) = read_until_close(&mut socket).await;
    assert_complete_history(&events, id);
    assert_eq!(close, Some(CloseCode::Normal));
}

#[tokio::test]
async fn the_global_stream_carries_the_events_of_every_run() {
    let server = Server::start(&[], &[]);
    let (mut socket, _) = tokio_tungstenite::connect_async(server.ws_url("/v1/events"))
        .await
        .unwrap();
    let mut ids = Vec::new();
    for _ in 0..2 {
        let (status, _, run) = post_batch(&server, "", &batch_parts(1, 64, 48, &gradient_options()), None).await;
        assert_eq!(status, 202, "{run}");
        ids.push(run["id"].as_str().unwrap().to_string());
    }
    let mut finished = Vec::new();
    while finished.len() < ids.len() {
        let message = tokio::time::timeout(Duration::from_secs(60), socket.next())
            .await
            .unwrap();
        let Some(Ok(Message::Text(text))) = message else {
            continue;
        };
        let event: Value = serde_json::from_str(&text).unwrap();
        if event["type"] == "result" {
            finished.push(event["run_id"].as_str().unwrap().to_string());
        }
    }
    finished.sort();
    ids.sort();
    assert_eq!(finished, ids);
}

#[tokio::test]
async fn events_of_an_unknown_run_are_404_and_a_plain_get_is_426() {
    let server = Server::start(&[], &[]);
    let (status, body) = get_json(&server, "/v1/runs/0190b7a0-0000-7000-8000-000000000000/events").await;
    assert_eq!(status, 404, "{body}");
    let plain = client().get(server.url("/v1/events")).send().await.unwrap();
    assert_eq!(plain.status(), 426);
    assert_eq!(plain.headers()["upgrade"], "websocket");
    let body: serde_json::Value = plain.json().await.unwrap();
    assert!(
        body["detail"].as_str().unwrap().to_lowercase().contains("websocket"),
        "{body}"
    );
}
