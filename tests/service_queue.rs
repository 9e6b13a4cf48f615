//! Admission, shutdown and recovery against the real server: 429 on a full queue, runs
//! that survive SIGKILL and SIGTERM, nothing lost.

mod service_support;
mod support;

use std::time::Duration;

use serde_json::Value;
use service_support::*;

#[tokio::test]
async fn a_full_queue_answers_429_with_retry_after() {
    let server = Server::start(&["--workers", "1", "--queue-capacity", "1"], &[]);
    // Big enough that it is still under way when the next request comes.
    let (status, _, first) = post_batch(&server, "", &batch_parts(6, 640, 480, &gradient_options()), None).await;
    assert_eq!(status, 202, "{first}");
    let (status, headers, body) = post_batch(&server, "", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_problem(status, &headers, &body, 429);
    let retry_after: u64 = headers["retry-after"].to_str().unwrap().parse().unwrap();
    assert!(retry_after >= 1);
    let (_, ready) = get_json(&server, "/readyz").await;
    assert_eq!(ready["queue"]["capacity"], 1);
    // Once the first run ends, its place is free.
    wait_until_final(&server, first["id"].as_str().unwrap(), Duration::from_secs(120)).await;
    let (status, _, second) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{second}");
}

/// A DINO-X that answers slowly (its task is polled every 0.5 s): the runs of
/// [`post_many`] wait on it, so they are still under way when a test stops the server,
/// however fast the machine. The same fake serves the server after its restart.
async fn slow_detector() -> support::FakeServer {
    support::dinox::server(
        vec![support::dinox::task_created()],
        vec![support::dinox::success(vec![])],
    )
    .await
}

/// `args` with the runs' detector the slow one.
fn with_detector<'a>(args: &[&'a str], detector: &'a support::FakeServer) -> Vec<&'a str> {
    let mut all = args.to_vec();
    all.extend(["--detector", "dinox", "--detector-url", &detector.base_url]);
    all
}

const TOKEN: [(&str, &str); 1] = [("DINOX_API_TOKEN", "queue-test-token")];

async fn post_many(server: &Server, count: usize) -> Vec<String> {
    let options = serde_json::json!({"method": "detector+gradient", "radius_px": 6});
    let mut ids = Vec::new();
    for _ in 0..count {
        let (status, _, run) = post_batch(server, "", &batch_parts(3, 320, 240, &options), None).await;
        assert_eq!(status, 202, "{run}");
        ids.push(run["id"].as_str().unwrap().to_string());
    }
    ids
}

async fn unfinished(server: &Server) -> usize {
    let (_, list) = get_json(server, "/v1/runs?limit=500").await;
    let runs = list["runs"].as_array().unwrap();
    runs.iter()
        .filter(|r| matches!(r["status"].as_str(), Some("queued" | "running")))
        .count()
}

async fn assert_all_succeed(server: &Server, ids: &[String]) {
    for id in ids {
        let run = wait_until_final(server, id, Duration::from_secs(120)).await;
        assert_eq!(run["status"], "succeeded", "{run}");
    }
    let (_, list) = get_json(server, "/v1/runs?limit=500").await;
    assert_eq!(
        list["runs"].as_array().unwrap().len(),
        ids.len(),
        "none lost, none doubled"
    );
}

#[tokio::test]
async fn runs_accepted_before_a_sigkill_finish_after_the_restart() {
    let data = tempfile::tempdir().unwrap();
    let detector = slow_detector().await;
    let args = with_detector(&["--workers", "1"], &detector);
    let mut server = Server::start_in(data.path(), &args, &TOKEN);
    let ids = post_many(&server, 6).await;
    assert!(
        unfinished(&server).await > 0,
        "some runs are still under way at the kill"
    );
    server.kill();
    let server = Server::start_in(data.path(), &args, &TOKEN);
    assert_all_succeed(&server, &ids).await;
    // A replayed run's history is that of the attempt that finished.
    let (_, run) = get_json(&server, &format!("/v1/runs/{}", ids[5])).await;
    assert!(run["attempts"].as_u64().unwrap() >= 1, "{run}");
}

#[tokio::test]
async fn sigterm_lets_the_service_stop_cleanly_and_queued_runs_resume() {
    let data = tempfile::tempdir().unwrap();
    let detector = slow_detector().await;
    let args = with_detector(&["--workers", "1", "--shutdown-grace", "200ms"], &detector);
    let mut server = Server::start_in(data.path(), &args, &TOKEN);
    let ids = post_many(&server, 5).await;
    assert!(
        unfinished(&server).await > 0,
        "some runs are still under way at the signal"
    );
    assert!(server.terminate(), "exit status 0 after SIGTERM");
    let server = Server::start_in(data.path(), &args, &TOKEN);
    assert_all_succeed(&server, &ids).await;
    let (_, run) = get_json(&server, &format!("/v1/runs/{}", ids[4])).await;
    assert_eq!(
        run["attempts"],
        Value::from(1),
        "a run cut off by a shutdown is not counted as interrupted"
    );
}

#[tokio::test]
async fn a_delete_that_fails_leaves_the_running_run_to_finish() {
    use sqlx::Connection as _;
    // The run waits on a detection task that runs for ~15 s (30 polls 500 ms apart).
    let mut polls: Vec<support::Reply> = (0..30).map(|_| support::dinox::status("running")).collect();
    polls.push(support::dinox::success(vec![]));
    let detector = support::dinox::server(vec![support::dinox::task_created()], polls).await;
    let server = Server::start(
        &[
            "--detector",
            "dinox",
            "--detector-url",
            &detector.base_url,
            "--detector-timeout",
            "60s",
        ],
        &[("DINOX_API_TOKEN", "delete-test-token")],
    );
    let options = serde_json::json!({"method": "detector", "radius_px": 6});
    let (status, _, run) = post_batch(&server, "", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!(status, 202, "{run}");
    let id = run["id"].as_str().unwrap().to_string();
    while get_json(&server, &format!("/v1/runs/{id}")).await.1["status"] != "running" {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Another writer holds the database: the delete cannot happen, and must change nothing.
    let db = sqlx::sqlite::SqliteConnectOptions::new().filename(server.data_dir.join("seesay.db"));
    let mut holder = sqlx::SqliteConnection::connect_with(&db).await.unwrap();
    sqlx::query("BEGIN IMMEDIATE").execute(&mut holder).await.unwrap();
    let response = client()
        .delete(server.url(&format!("/v1/runs/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 503, "{}", response.text().await.unwrap());
    sqlx::query("ROLLBACK").execute(&mut holder).await.unwrap();
    drop(holder);
    // Not canceled behind the client's back: it runs to its end and stays readable.
    let finished = wait_until_final(&server, &id, Duration::from_secs(60)).await;
    assert_eq!(finished["status"], "succeeded", "{finished}");
    assert_eq!(delete_status(&server, &format!("/v1/runs/{id}")).await, 204);
}

#[tokio::test]
async fn a_get_with_wait_follows_a_run_to_its_end_in_one_request() {
    // The run waits on a detection task for about a second (two polls 500 ms apart).
    let polls = vec![
        support::dinox::status("running"),
        support::dinox::status("running"),
        support::dinox::success(vec![]),
    ];
    let detector = support::dinox::server(vec![support::dinox::task_created()], polls).await;
    let server = Server::start(
        &["--detector", "dinox", "--detector-url", &detector.base_url],
        &[("DINOX_API_TOKEN", "wait-test-token")],
    );
    let options = serde_json::json!({"method": "detector", "radius_px": 6});
    let (status, _, run) = post_batch(&server, "", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!(status, 202, "{run}");
    let id = run["id"].as_str().unwrap();
    let (status, now) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert_eq!(status, 200);
    assert_ne!(now["status"], "succeeded", "still under way without a wait: {now}");
    let (status, ended) = get_json(&server, &format!("/v1/runs/{id}?wait=60")).await;
    assert_eq!(status, 200);
    assert_eq!(ended["status"], "succeeded", "{ended}");
    // A wait over a finished run answers at once; out of range it is refused.
    assert_eq!(
        get_json(&server, &format!("/v1/runs/{id}?wait=60")).await.1["status"],
        "succeeded"
    );
    let (status, problem) = get_json(&server, &format!("/v1/runs/{id}?wait=121")).await;
    assert_eq!(status, 400, "{problem}");
    assert!(
        problem["detail"].as_str().unwrap().contains("wait must be"),
        "{problem}"
    );
}
