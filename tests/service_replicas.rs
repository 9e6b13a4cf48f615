//! Replicas on one Postgres (and one shared folder for the batches) against the real
//! server: one queue, runs posted to any finish once, a replica killed with SIGKILL
//! loses none (its runs are claimed again once their lease expires), a WebSocket on one
//! replica sees the runs another finishes, and the queue capacity counts every replica.

mod service_support;
mod support;

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::StreamExt;
use serde_json::{json, Value};
use service_support::*;
use sqlx::Connection as _;
use support::dinox;

/// Every run id whose `result` event came over the socket.
fn results_seen(
    mut socket: tokio_tungstenite::WebSocketStream<
        impl tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
    >,
) -> Arc<Mutex<HashSet<String>>> {
    let seen = Arc::new(Mutex::new(HashSet::new()));
    let into = seen.clone();
    tokio::spawn(async move {
        while let Some(Ok(message)) = socket.next().await {
            let Ok(text) = message.into_text() else { continue };
            let Ok(event) = serde_json::from_str::<Value>(&text) else {
                continue;
            };
            if event["type"] == "result" {
                into.lock()
                    .unwrap()
                    .insert(event["run_id"].as_str().unwrap_or_default().to_string());
            }
        }
    });
    seen
}

async fn post(server: &Server, query: &str) -> String {
    let (status, _, run) = post_batch(server, query, &batch_parts(3, 320, 240, &gradient_options()), None).await;
    assert!(status == 200 || status == 202, "{status}: {run}");
    run["id"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn three_replicas_lose_no_run_when_one_is_killed_and_each_sees_the_others_results() {
    let Some(url) = postgres_database().await else { return };
    let shared = tempfile::tempdir().unwrap();
    let args = ["--workers", "1", "--database-url", &url, "--run-lease", "1s"];
    let mut a = Server::start_in(shared.path(), &args, &[]);
    let b = Server::start_in(shared.path(), &args, &[]);
    let c = Server::start_in(shared.path(), &args, &[]);
    let (socket, _) = tokio_tungstenite::connect_async(b.ws_url("/v1/events")).await.unwrap();
    let seen_on_b = results_seen(socket);

    // Posted to A one at a time with `wait`: A claims each at once and finishes it.
    let mut by_a = Vec::new();
    for _ in 0..5 {
        by_a.push(post(&a, "?wait=60").await);
    }
    // Then 35 more at once, round-robin, without waiting; A is killed with its share under way.
    let replicas = [&a, &b, &c];
    let posts = (0..35).map(|n| post(replicas[n % 3], ""));
    let mut ids = by_a.clone();
    ids.extend(futures_util::future::join_all(posts).await);
    let mut connection = sqlx::PgConnection::connect(&url).await.unwrap();
    let under_way: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status IN ('queued', 'running')")
        .fetch_one(&mut connection)
        .await
        .unwrap();
    a.kill();
    assert!(under_way > 0, "runs are under way at the kill");

    for (n, id) in ids.iter().enumerate() {
        let run = wait_until_final(if n % 2 == 0 { &b } else { &c }, id, Duration::from_secs(180)).await;
        assert_eq!(run["status"], "succeeded", "{run}");
    }
    let rows: Vec<(String, String, i64)> = sqlx::query_as("SELECT id, status, attempts FROM runs")
        .fetch_all(&mut connection)
        .await
        .unwrap();
    assert_eq!(rows.len(), 40, "none lost, none doubled");
    assert!(rows.iter().all(|(_, status, _)| status == "succeeded"), "{rows:?}");
    let retried = rows.iter().filter(|(_, _, attempts)| *attempts > 1).count();
    assert!(
        rows.iter().all(|(_, _, attempts)| (1..=2).contains(attempts)),
        "{rows:?}"
    );
    eprintln!("{under_way} runs under way at the kill; {retried} of 40 were run again after it");

    // B's subscriber saw what A finished before it died.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let seen = seen_on_b.lock().unwrap().clone();
    for id in &by_a {
        assert!(seen.contains(id), "B's /v1/events did not show A's run {id}");
    }
    // And B answers `wait` on a run that A had accepted, and its events.
    let (status, run) = get_json(&b, &format!("/v1/runs/{}?wait=5", ids[5])).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
}

#[tokio::test]
async fn the_queue_capacity_counts_the_runs_of_every_replica() {
    let Some(url) = postgres_database().await else { return };
    // Runs wait on a DINO-X that answers slowly, so they hold their places a while.
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let shared = tempfile::tempdir().unwrap();
    let args = [
        "--database-url",
        &url,
        "--queue-capacity",
        "2",
        "--detector",
        "dinox",
        "--detector-url",
        &detector.base_url,
    ];
    let env = [("DINOX_API_TOKEN", "replica-test-token")];
    let a = Server::start_in(shared.path(), &args, &env);
    let b = Server::start_in(shared.path(), &args, &env);
    let options = json!({"method": "detector+gradient", "radius_px": 6});
    let mut accepted = Vec::new();
    for _ in 0..2 {
        let (status, _, run) = post_batch(&a, "", &batch_parts(1, 64, 48, &options), None).await;
        assert_eq!(status, 202, "{run}");
        accepted.push(run["id"].as_str().unwrap().to_string());
    }
    // B holds no run itself, but the queue the two share is full.
    let (status, headers, body) = post_batch(&b, "", &batch_parts(1, 64, 48, &options), None).await;
    assert_problem(status, &headers, &body, 429);
    for id in &accepted {
        assert_eq!(
            wait_until_final(&b, id, Duration::from_secs(60)).await["status"],
            "succeeded"
        );
    }
    let (status, _, run) = post_batch(&b, "?wait=30", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
}
