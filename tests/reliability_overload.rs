//! Overload against the real server: one worker, a queue of three, dozens of posts at once.
//! The excess gets 429 with `Retry-After`, nothing is a 5xx, every accepted run succeeds and
//! none is lost. The test prints the figures of tests/RELIABILITY.md: posts, accepted,
//! rejected, lost, the server's peak resident memory and the p99 latency of the answers.

mod service_support;
mod support;

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use service_support::*;
use support::dinox;

const CAPACITY: usize = 3;

/// The pid of the server using `data_dir` (its command line names the folder).
fn server_pid(server: &Server) -> u32 {
    let wanted = server.data_dir.to_string_lossy().to_string();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        if args.iter().any(|a| a == "serve") && args.contains(&wanted) {
            return pid;
        }
    }
    panic!("no server process for {wanted}");
}

/// A field of /proc/PID/status in KiB (VmHWM: peak resident set).
fn status_kib(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|rest| rest.trim_start_matches(':').split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{field} in /proc/{pid}/status"))
}

struct Answer {
    status: u16,
    retry_after: Option<String>,
    content_type: String,
    body: Value,
    latency: Duration,
}

/// Posts `count` batches at once; answers each post's outcome.
async fn post_at_once(server: &Server, count: usize, parts: impl Fn() -> Vec<Part>) -> Vec<Answer> {
    let bodies: Vec<(String, Vec<u8>)> = (0..count).map(|_| multipart(&parts())).collect();
    let http = client();
    let posts = bodies.into_iter().map(|(content_type, body)| {
        let request = http
            .post(server.url("/v1/runs"))
            .header("content-type", content_type)
            .body(body);
        tokio::spawn(async move {
            let started = Instant::now();
            let response = request.send().await.unwrap();
            let status = response.status().as_u16();
            let header = |name: &str| {
                response
                    .headers()
                    .get(name)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string)
            };
            let retry_after = header("retry-after");
            let content_type = header("content-type").unwrap_or_default();
            let text = response.text().await.unwrap();
            Answer {
                status,
                retry_after,
                content_type,
                body: serde_json::from_str(&text).unwrap_or(Value::String(text)),
                latency: started.elapsed(),
            }
        })
    });
    let mut answers = Vec::new();
    for post in posts.collect::<Vec<_>>() {
        answers.push(post.await.unwrap());
    }
    answers
}

fn p99(answers: &[Answer]) -> Duration {
    let mut latencies: Vec<Duration> = answers.iter().map(|a| a.latency).collect();
    latencies.sort();
    let index = ((latencies.len() as f64 * 0.99).ceil() as usize).clamp(1, latencies.len()) - 1;
    latencies[index]
}

/// Checks every answer is 202 or a 429 problem with `Retry-After`; answers the accepted ids.
fn accepted_ids(answers: &[Answer]) -> Vec<String> {
    let mut ids = Vec::new();
    for answer in answers {
        assert!(answer.status < 500, "a {}: {}", answer.status, answer.body);
        match answer.status {
            202 => ids.push(answer.body["id"].as_str().unwrap().to_string()),
            429 => {
                assert_eq!(answer.content_type, "application/problem+json");
                let after: u64 = answer.retry_after.as_deref().expect("Retry-After").parse().unwrap();
                assert!(after >= 1);
                let detail = answer.body["detail"].as_str().unwrap();
                assert!(detail.contains("queue is full"), "{detail}");
            }
            other => panic!("a {other}: {}", answer.body),
        }
    }
    ids
}

/// Every accepted run succeeds, and the listing holds exactly those runs: none lost or doubled.
async fn assert_none_lost(server: &Server, ids: &[String], timeout: Duration) {
    for id in ids {
        let run = wait_until_final(server, id, timeout).await;
        assert_eq!(run["status"], "succeeded", "{run}");
    }
    let (_, list) = get_json(server, "/v1/runs?limit=500").await;
    let mut listed: Vec<String> = list["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap().to_string())
        .collect();
    let mut expected = ids.to_vec();
    listed.sort();
    expected.sort();
    assert_eq!(listed, expected, "the stored runs are exactly the accepted ones");
}

fn report(label: &str, server: &Server, answers: &[Answer], accepted: usize) {
    let pid = server_pid(server);
    println!(
        "overload ({label}): posts {}, accepted {accepted}, rejected {}, lost 0, peak RSS {:.1} MiB, p99 answer {:.0} ms",
        answers.len(),
        answers.len() - accepted,
        status_kib(pid, "VmHWM") as f64 / 1024.0,
        p99(answers).as_secs_f64() * 1000.0,
    );
}

#[tokio::test]
async fn forty_posts_at_once_on_a_queue_of_three_lose_nothing() {
    let capacity = CAPACITY.to_string();
    let server = Server::start(&["--workers", "1", "--queue-capacity", &capacity], &[]);
    let options = json!({"method": "gradient", "radius_px": 6});
    let answers = post_at_once(&server, 40, || batch_parts(3, 256, 192, &options)).await;
    let ids = accepted_ids(&answers);
    assert!(!ids.is_empty(), "some posts are accepted");
    assert!(
        ids.len() < answers.len(),
        "a queue of {CAPACITY} cannot take 40 runs at once"
    );
    assert_none_lost(&server, &ids, Duration::from_secs(120)).await;
    report("CPU, 3 frames 256x192", &server, &answers, ids.len());
    // A full queue is not a broken one: once it drains, posts are accepted again.
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
}

#[tokio::test]
async fn the_limit_on_runs_in_flight_holds_while_runs_wait_on_a_slow_detector() {
    // Each detection pass creates a task and polls it after the client's 500 ms interval:
    // the runs sit waiting on the upstream, not on the CPU.
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let capacity = CAPACITY.to_string();
    let server = Server::start(
        &[
            "--workers",
            "1",
            "--queue-capacity",
            &capacity,
            "--detector",
            "dinox",
            "--detector-url",
            &detector.base_url,
            "--detector-timeout",
            "10s",
        ],
        &[("DINOX_API_TOKEN", "overload-test-token")],
    );
    let options = json!({"method": "detector", "radius_px": 6});
    let started = Instant::now();
    let answers = post_at_once(&server, 24, || batch_parts(1, 64, 48, &options)).await;
    let ids = accepted_ids(&answers);
    assert!(
        !ids.is_empty() && ids.len() <= CAPACITY,
        "at most {CAPACITY} of 24 accepted: {}",
        ids.len()
    );
    // While they wait on the detector the queue stays full.
    let (_, ready) = get_json(&server, "/readyz").await;
    assert!(
        ready["queue"]["in_flight"].as_u64().unwrap() <= CAPACITY as u64,
        "{ready}"
    );
    let (status, headers, body) = post_batch(&server, "", &batch_parts(1, 64, 48, &options), None).await;
    if status == 429 {
        assert_problem(status, &headers, &body, 429);
    } else {
        assert_eq!(status, 202, "{body}");
    }
    let mut all = ids.clone();
    if status == 202 {
        all.push(body["id"].as_str().unwrap().to_string());
    }
    // Within the detector's timeout (10 s per pass), not only eventually.
    assert_none_lost(&server, &all, Duration::from_secs(30)).await;
    println!(
        "slow detector: {} runs finished {:.1} s after the posts",
        all.len(),
        started.elapsed().as_secs_f64()
    );
    for id in &all {
        let (_, run) = get_json(&server, &format!("/v1/runs/{id}")).await;
        assert_eq!(run["result"]["warnings"], json!([]), "{run}");
    }
    assert!(
        !detector.requests_to(dinox::CREATE_PATH).is_empty(),
        "the runs used the detector"
    );
    report("slow DINO-X", &server, &answers, ids.len());
}

#[tokio::test]
async fn hundreds_of_half_sent_requests_do_not_stop_the_service() {
    use tokio::io::AsyncWriteExt;
    let server = Server::start(&["--workers", "1"], &[]);
    let address = server.base.trim_start_matches("http://").to_string();
    // Slow clients: a request line and part of a header, then nothing.
    let mut idle = Vec::new();
    for i in 0..300 {
        let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
        let partial = if i % 2 == 0 {
            "GET /v1/runs HTTP/1.1\r\nHost: x\r\nX-Slow: ".to_string()
        } else {
            // A body announced and never sent.
            "POST /v1/runs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n{\"frames\": [".to_string()
        };
        stream.write_all(partial.as_bytes()).await.unwrap();
        idle.push(stream);
    }
    let (status, health) = get_json(&server, "/healthz").await;
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let options = json!({"method": "gradient", "radius_px": 6});
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
    println!(
        "slow clients: {} half-sent requests held open, the service answered; peak RSS {:.1} MiB",
        idle.len(),
        status_kib(server_pid(&server), "VmHWM") as f64 / 1024.0
    );
}

#[tokio::test]
async fn a_client_that_never_finishes_its_headers_is_disconnected() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start(&["--header-read-timeout", "300ms"], &[]);
    let address = server.base.trim_start_matches("http://").to_string();
    let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
    stream
        .write_all(b"GET /v1/runs HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        .await
        .unwrap();
    // The server closes the connection (after a 408 at most); a bound keeps a failure from hanging.
    let mut answer = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(20), stream.read_to_end(&mut answer)).await;
    assert!(read.is_ok(), "the half-sent request was still held open after 20 s");
    let text = String::from_utf8_lossy(&answer);
    assert!(answer.is_empty() || text.starts_with("HTTP/1.1 408"), "{text}");
    let (status, _) = get_json(&server, "/healthz").await;
    assert_eq!(status, 200);
}

/// Sends a whole multipart batch over a raw socket and answers the socket, unread.
async fn post_raw(address: &str, parts: &[Part]) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let (content_type, body) = multipart(parts);
    let mut stream = tokio::net::TcpStream::connect(address).await.unwrap();
    let head = format!(
        "POST /v1/runs HTTP/1.1\r\nHost: x\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(&body).await.unwrap();
    stream
}

#[tokio::test]
async fn clients_that_hang_up_while_their_batch_decodes_give_their_places_back() {
    let server = Server::start(&["--workers", "1", "--queue-capacity", "4"], &[]);
    let address = server.base.trim_start_matches("http://").to_string();
    let options = json!({"method": "gradient", "radius_px": 40});
    let parts = batch_parts(8, 1280, 720, &options);
    let started = Instant::now();
    let streams = futures_util::future::join_all((0..6).map(|_| post_raw(&address, &parts))).await;
    // Hang up (a drone's link dropping) once admission is under way: the batches decode
    // one at a time, so the later ones are still decoding.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (_, ready) = get_json(&server, "/readyz").await;
        if ready["queue"]["in_flight"].as_u64().unwrap_or(0) > 0 {
            break;
        }
        assert!(Instant::now() < deadline, "no batch was admitted: {ready}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    tokio::time::sleep(Duration::from_millis(30)).await;
    drop(streams);
    // Every place taken is given back once the batches that were admitted have run.
    let deadline = Instant::now() + Duration::from_secs(120);
    let ready = loop {
        let (_, ready) = get_json(&server, "/readyz").await;
        if ready["queue"]["in_flight"] == 0 {
            break ready;
        }
        assert!(Instant::now() < deadline, "places still taken: {ready}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let freed = started.elapsed();
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!(
        (status, run["status"].as_str()),
        (200, Some("succeeded")),
        "{run} after {ready}"
    );
    // What was admitted before the clients left was run, not lost.
    let (_, list) = get_json(&server, "/v1/runs?limit=50").await;
    let runs = list["runs"].as_array().unwrap();
    assert!(runs.len() >= 2, "the first clients' batches were stored: {list}");
    assert!(runs.iter().all(|r| r["status"] == "succeeded"), "{list}");
    println!(
        "hang-ups: 6 clients left mid-decode, {} batches run, in_flight 0 after {:.1} s",
        runs.len() - 1,
        freed.as_secs_f64()
    );
}

#[tokio::test]
async fn a_client_that_trickles_its_body_is_answered_408_at_the_body_read_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start(&["--body-read-timeout", "1s"], &[]);
    let address = server.base.trim_start_matches("http://").to_string();
    let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
    stream
        .write_all(
            b"POST /v1/runs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{",
        )
        .await
        .unwrap();
    let (mut reader, mut writer) = stream.into_split();
    // A byte every 100 ms keeps any idle timer happy; only a deadline stops it.
    let trickle = tokio::spawn(async move {
        for _ in 0..300 {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if writer.write_all(b" ").await.is_err() {
                break;
            }
        }
    });
    let mut answer = vec![0u8; 4096];
    let read = tokio::time::timeout(Duration::from_secs(20), reader.read(&mut answer)).await;
    trickle.abort();
    let n = read.expect("an answer within 20 s").unwrap_or(0);
    let text = String::from_utf8_lossy(&answer[..n]);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("--body-read-timeout"), "{text}");
    let (status, _) = get_json(&server, "/healthz").await;
    assert_eq!(status, 200);
}
