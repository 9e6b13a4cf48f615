//! Faults through the real server: upstreams that hang, stay `running`, fail, throttle or
//! answer garbage end in succeeded runs with warnings within the configured timeouts; a
//! process killed with SIGKILL (twice) while runs are queued and running loses none, runs
//! none twice to completion, and leaves a database that passes `PRAGMA integrity_check`.

mod service_support;
mod support;

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use service_support::*;
use sqlx::Row;
use support::{dinox, openai, FakeServer, Reply};

/// A listener that accepts connections and never reads or answers them.
struct BlackHole {
    base_url: String,
    task: tokio::task::JoinHandle<()>,
}

impl BlackHole {
    async fn start() -> BlackHole {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let task = tokio::spawn(async move {
            let mut held = Vec::new();
            while let Ok((socket, _)) = listener.accept().await {
                held.push(socket);
            }
        });
        BlackHole {
            base_url: format!("http://{address}"),
            task,
        }
    }
}

impl Drop for BlackHole {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Where the VLM and the detector of one scenario live.
enum Upstream {
    Fake(FakeServer),
    Hole(BlackHole),
    /// A port nothing listens on.
    Refused(String),
}

/// The URL of a port that was free a moment ago and that nothing listens on.
fn refused_url() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap();
    drop(listener);
    format!("http://{address}")
}

impl Upstream {
    fn base(&self) -> String {
        match self {
            Upstream::Fake(f) => f.base_url.clone(),
            Upstream::Hole(h) => h.base_url.clone(),
            Upstream::Refused(url) => url.clone(),
        }
    }
}

struct Scenario {
    name: &'static str,
    vlm: Upstream,
    detector: Upstream,
}

async fn vlm(replies: Vec<Reply>) -> Upstream {
    Upstream::Fake(openai::server(replies).await)
}

async fn detector(create: Vec<Reply>, polls: Vec<Reply>) -> Upstream {
    Upstream::Fake(dinox::server(create, polls).await)
}

async fn scenarios() -> Vec<Scenario> {
    vec![
        Scenario {
            name: "both accept the connection and never answer",
            vlm: Upstream::Hole(BlackHole::start().await),
            detector: Upstream::Hole(BlackHole::start().await),
        },
        Scenario {
            name: "both read the request and never answer",
            vlm: vlm(vec![Reply::Hang]).await,
            detector: detector(vec![Reply::Hang], vec![Reply::Hang]).await,
        },
        Scenario {
            name: "DINO-X task running forever, VLM 500",
            vlm: vlm(vec![Reply::status(500)]).await,
            detector: detector(vec![dinox::task_created()], vec![dinox::status("running")]).await,
        },
        Scenario {
            name: "429 with Retry-After from both",
            vlm: vlm(vec![Reply::too_many_requests("1")]).await,
            detector: detector(vec![Reply::too_many_requests("1")], vec![Reply::too_many_requests("1")]).await,
        },
        Scenario {
            name: "garbage from both",
            vlm: vlm(vec![Reply::Raw("{\"choices\": [{\"message\": 17}]".into())]).await,
            detector: detector(
                vec![Reply::Raw("<html>gateway</html>".into())],
                vec![Reply::Raw("[]".into())],
            )
            .await,
        },
        Scenario {
            name: "VLM refuses, DINO-X task fails",
            vlm: vlm(vec![openai::refusal("I cannot help with that")]).await,
            detector: detector(vec![dinox::task_created()], vec![dinox::failed("model overloaded")]).await,
        },
        Scenario {
            name: "VLM answers text that is no JSON, DINO-X answers 503",
            vlm: vlm(vec![openai::text("the pad looks fine to me")]).await,
            detector: detector(vec![Reply::status(503)], vec![Reply::status(503)]).await,
        },
        Scenario {
            name: "connections refused",
            vlm: Upstream::Refused(refused_url()),
            detector: Upstream::Refused(refused_url()),
        },
        Scenario {
            name: "the routes are missing (404)",
            vlm: Upstream::Fake(FakeServer::start(vec![]).await),
            detector: Upstream::Fake(FakeServer::start(vec![]).await),
        },
    ]
}

/// Runs one seesay batch against `scenario`'s upstreams; answers the run and its wall time.
async fn run_through(scenario: &Scenario) -> (Value, Duration) {
    let vlm_url = format!("{}/v1", scenario.vlm.base());
    let detector_url = scenario.detector.base();
    let server = Server::start(
        &[
            "--workers",
            "1",
            "--vlm",
            "openai",
            "--vlm-url",
            &vlm_url,
            "--vlm-timeout",
            "1s",
            "--detector",
            "dinox",
            "--detector-url",
            &detector_url,
            "--detector-timeout",
            "1s",
        ],
        &[
            ("OPENAI_API_KEY", "fault-test-key"),
            ("DINOX_API_TOKEN", "fault-test-token"),
        ],
    );
    let options = json!({"method": "seesay", "radius_px": 6, "refine_rounds": 0});
    let started = Instant::now();
    let (status, _, run) = post_batch(&server, "?wait=110", &batch_parts(2, 64, 48, &options), None).await;
    let elapsed = started.elapsed();
    assert_eq!(status, 200, "{}: the run ends within the wait: {run}", scenario.name);
    (run, elapsed)
}

#[tokio::test]
async fn every_upstream_fault_ends_in_a_succeeded_run_with_warnings() {
    let scenarios = scenarios().await;
    let tried = scenarios.len();
    let runs = futures_util::future::join_all(scenarios.iter().map(run_through)).await;
    let mut held = 0;
    for (scenario, (run, elapsed)) in scenarios.iter().zip(runs) {
        assert_eq!(run["status"], "succeeded", "{}: {run}", scenario.name);
        let warnings = run["result"]["warnings"].as_array().unwrap();
        assert!(
            !warnings.is_empty(),
            "{}: a fault leaves a warning: {run}",
            scenario.name
        );
        assert_eq!(run["result"]["pad"]["source"], "unknown", "{}: {run}", scenario.name);
        let text = run["result"]["warnings"].to_string();
        assert!(
            text.contains("DINO-X") && text.contains("VLM"),
            "{}: both faults are named: {text}",
            scenario.name
        );
        println!(
            "fault \"{}\": succeeded in {:.1} s with {} warnings, first: {}",
            scenario.name,
            elapsed.as_secs_f64(),
            warnings.len(),
            warnings[0]
        );
        held += 1;
    }
    println!("upstream faults: {tried} scenarios tried, {held} held");
}

/// Opens the database file read-only, as a separate client, while no server runs.
async fn open_db(data_dir: &Path) -> sqlx::SqlitePool {
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(data_dir.join("seesay.db"))
        .read_only(true);
    sqlx::SqlitePool::connect_with(options).await.unwrap()
}

async fn integrity_check(data_dir: &Path) -> String {
    let db = open_db(data_dir).await;
    let row = sqlx::query("PRAGMA integrity_check").fetch_one(&db).await.unwrap();
    let verdict: String = row.try_get(0).unwrap();
    db.close().await;
    verdict
}

/// Posts `count` batches at once, so that one runs while the others wait in the queue.
async fn post_many(server: &Server, count: usize) -> Vec<String> {
    let posts = (0..count).map(|i| async move {
        let options = json!({"method": "gradient", "radius_px": 6, "labels": {"n": i.to_string()}});
        let (status, _, run) = post_batch(server, "", &batch_parts(4, 640, 480, &options), None).await;
        assert_eq!(status, 202, "{run}");
        run["id"].as_str().unwrap().to_string()
    });
    futures_util::future::join_all(posts).await
}

async fn statuses(server: &Server) -> Vec<String> {
    let (_, list) = get_json(server, "/v1/runs?limit=500").await;
    list["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["status"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn two_sigkills_while_runs_are_queued_and_running_lose_none_and_keep_the_database_sound() {
    let data = tempfile::tempdir().unwrap();
    let args = ["--workers", "1"];
    let mut server = Server::start_in(data.path(), &args, &[]);
    let ids = post_many(&server, 8).await;
    let before = statuses(&server).await;
    assert!(
        before.iter().any(|s| s == "queued"),
        "some runs are queued at the first kill: {before:?}"
    );
    server.kill();
    assert_eq!(integrity_check(data.path()).await, "ok", "after the first SIGKILL");

    // The second life is killed too, while it works through the recovered queue.
    let mut server = Server::start_in(data.path(), &args, &[]);
    let deadline = Instant::now() + Duration::from_secs(60);
    let at_second_kill = loop {
        let now = statuses(&server).await;
        if now.iter().any(|s| s == "running") || Instant::now() > deadline {
            break now;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    server.kill();
    let unfinished = at_second_kill
        .iter()
        .filter(|s| *s == "queued" || *s == "running")
        .count();
    assert!(
        unfinished > 0,
        "runs are under way at the second kill: {at_second_kill:?}"
    );
    assert_eq!(integrity_check(data.path()).await, "ok", "after the second SIGKILL");

    let server = Server::start_in(data.path(), &args, &[]);
    for id in &ids {
        let run = wait_until_final(&server, id, Duration::from_secs(120)).await;
        assert_eq!(run["status"], "succeeded", "{run}");
        let attempts = run["attempts"].as_u64().unwrap();
        assert!((1..=3).contains(&attempts), "{run}");
    }
    drop(server);
    assert_eq!(integrity_check(data.path()).await, "ok", "after the runs finished");

    // Each run stored once, finished once, with one set of pictures.
    let db = open_db(data.path()).await;
    let rows = sqlx::query("SELECT id, status, finished_at_ms FROM runs")
        .fetch_all(&db)
        .await
        .unwrap();
    assert_eq!(rows.len(), ids.len(), "no run lost or doubled");
    for row in &rows {
        let status: String = row.try_get("status").unwrap();
        let finished: Option<i64> = row.try_get("finished_at_ms").unwrap();
        assert_eq!(status, "succeeded");
        assert!(finished.is_some());
    }
    db.close().await;
    let folders = std::fs::read_dir(data.path().join("runs")).unwrap().count();
    assert_eq!(folders, ids.len(), "one picture folder per run");
    for id in &ids {
        let leftovers: Vec<String> = std::fs::read_dir(data.path().join("runs").join(id))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "no half-written pictures: {leftovers:?}");
    }
    let first = before.iter().filter(|s| *s == "queued" || *s == "running").count();
    println!(
        "sigkill: {} runs, 2 kills ({first} then {unfinished} under way), 0 lost, 0 doubled, integrity_check ok 3 times",
        ids.len()
    );
}
