//! The service on Postgres (`--database-url`) against the real server and a real
//! Postgres (`tests/postgres`): runs, sessions and their decisions in Postgres rows,
//! nothing lost across a SIGKILL, and a clear refusal of a database it cannot use.

mod service_support;

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use serde_json::{json, Value};
use service_support::*;
use sqlx::Connection as _;

async fn count(url: &str, table: &str) -> i64 {
    let mut connection = sqlx::PgConnection::connect(url).await.unwrap();
    sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
        .fetch_one(&mut connection)
        .await
        .unwrap()
}

#[tokio::test]
async fn runs_and_sessions_are_postgres_rows_and_survive_a_sigkill() {
    let Some(url) = postgres_database().await else { return };
    let data = tempfile::tempdir().unwrap();
    let args = ["--workers", "1", "--database-url", &url];
    let mut server = Server::start_in(data.path(), &args, &[]);
    let mut labelled = gradient_options();
    labelled["labels"] = json!({"drone_id": "d9"});
    let mut ids = Vec::new();
    for options in [&labelled, &gradient_options(), &gradient_options(), &gradient_options()] {
        let (status, _, run) = post_batch(&server, "", &batch_parts(3, 320, 240, options), None).await;
        assert_eq!(status, 202, "{run}");
        ids.push(run["id"].as_str().unwrap().to_string());
    }
    server.kill();
    assert!(
        !data.path().join("seesay.db").exists(),
        "the rows are in Postgres, not in a file"
    );
    assert_eq!(count(&url, "runs").await, 4, "accepted runs are committed before 202");

    let server = Server::start_in(data.path(), &args, &[]);
    for id in &ids {
        let run = wait_until_final(&server, id, Duration::from_secs(120)).await;
        assert_eq!(run["status"], "succeeded", "{run}");
    }
    let (_, labelled) = get_json(&server, "/v1/runs?label=drone_id:d9").await;
    let labelled: Vec<_> = labelled["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].clone())
        .collect();
    assert_eq!(labelled, [Value::from(ids[0].as_str())]);
    let (_, page) = get_json(&server, "/v1/runs?limit=3").await;
    assert_eq!(page["runs"].as_array().unwrap().len(), 3);
    let (_, rest) = get_json(
        &server,
        &format!("/v1/runs?limit=3&cursor={}", page["next_cursor"].as_str().unwrap()),
    )
    .await;
    assert_eq!(rest["runs"].as_array().unwrap().len(), 1, "none lost, none doubled");

    // A session's batches and its decision, in the same rows.
    let response = client()
        .post(server.url("/v1/sessions"))
        .json(&json!({"options": {"method": "gradient", "radius_px": 8}}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    let session: Value = response.json().await.unwrap();
    let session = session["id"].as_str().unwrap();
    let (content_type, body) = multipart(&batch_parts(3, 320, 240, &json!({})));
    let response = client()
        .post(server.url(&format!("/v1/sessions/{session}/batches?wait=60")))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let run: Value = response.json().await.unwrap();
    assert_eq!(run["session"]["number"], 1, "{run}");
    let (_, stored) = get_json(&server, &format!("/v1/sessions/{session}")).await;
    assert_eq!(stored["batches"], 1, "{stored}");
    assert_eq!(stored["decision"]["batch"], run["id"], "{stored}");
    assert_eq!(count(&url, "sessions").await, 1);
    assert_eq!(delete_status(&server, &format!("/v1/sessions/{session}")).await, 204);
    assert_eq!(count(&url, "runs").await, 4, "the session's run went with it");
}

#[tokio::test]
async fn a_database_it_cannot_use_stops_the_start_with_a_message_that_keeps_the_password() {
    let data = tempfile::tempdir().unwrap();
    for url in [
        "postgres://seesay:hunter2@127.0.0.1:1/seesay",
        "mysql://seesay:hunter2@db/seesay",
    ] {
        let output = Command::new(env!("CARGO_BIN_EXE_seesay"))
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data.path())
            .args(["--database-url", url])
            .env("SEESAY_DETECTOR", "none")
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{url}: {stderr}");
        assert!(stderr.contains("database"), "{url}: {stderr}");
        assert!(!stderr.contains("hunter2"), "{url}: {stderr}");
    }
}

/// A Postgres cluster of the test's own (`tests/postgres`), since it is stopped and
/// started again; removed when dropped.
struct OwnCluster {
    dir: PathBuf,
    server: String,
}

impl OwnCluster {
    /// None where the tests have no Postgres (`SEESAY_TEST_POSTGRES` unset).
    async fn start() -> Option<OwnCluster> {
        postgres_database().await?;
        let dir = std::env::temp_dir().join(format!("seesay-own-postgres-{}", uuid::Uuid::new_v4().simple()));
        let output = Command::new("bash")
            .arg("tests/postgres")
            .arg("start")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        let server = String::from_utf8(output.stdout).unwrap().trim().to_string();
        Some(OwnCluster { dir, server })
    }

    fn run(&self, command: &str) {
        let status = Command::new("bash")
            .arg("tests/postgres")
            .arg(command)
            .arg(&self.dir)
            .status()
            .unwrap();
        assert!(status.success(), "tests/postgres {command}");
    }
}

impl Drop for OwnCluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg("tests/postgres")
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

#[tokio::test]
async fn while_postgres_is_away_posts_are_503_and_the_service_takes_up_again_when_it_is_back() {
    let Some(cluster) = OwnCluster::start().await else {
        return;
    };
    let url = format!("{}/postgres", cluster.server);
    let server = Server::start(&["--database-url", &url], &[]);
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");

    cluster.run("halt");
    let (status, headers, problem) = post_batch(&server, "", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_problem(status, &headers, &problem, 503);
    assert!(problem["detail"].as_str().unwrap().contains("nothing was"), "{problem}");
    let (status, _) = get_json(&server, &format!("/v1/runs/{}", run["id"].as_str().unwrap())).await;
    assert_eq!(status, 503, "a read answers that the storage is away, not 500");

    cluster.run("resume");
    let (status, _, again) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!((status, again["status"].as_str()), (200, Some("succeeded")), "{again}");
    let (_, page) = get_json(&server, "/v1/runs").await;
    assert_eq!(
        page["runs"].as_array().unwrap().len(),
        2,
        "the refused post stored nothing"
    );
}
