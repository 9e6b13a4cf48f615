//! The limits on what clients may hold, against the real server: the memory
//! budget (a batch that can never fit is `413` with the numbers, one that does
//! not fit while other runs hold the budget is `429` with `Retry-After`, and
//! the bytes come back when the runs end), the pixels of a batch, open
//! connections and WebSocket subscribers (`503` past the limit, room again
//! once one closes), each in `/metrics`.

mod service_support;
mod support;

use std::time::Duration;

use serde_json::{json, Value};
use service_support::*;
use support::dinox;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// A server started with `args` whose detector is a DINO-X that answers slowly (its
/// task is polled every 0.5 s), so a `detector+gradient` run holds its place and its
/// share of the budget a while; the fake DINO-X lives as long as what is returned.
async fn with_a_slow_detector(args: &[&str]) -> (Server, support::FakeServer) {
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let mut all = args.to_vec();
    all.extend(["--detector", "dinox", "--detector-url", &detector.base_url]);
    let server = Server::start(&all, &[("DINOX_API_TOKEN", "memory-test-token")]);
    (server, detector)
}

#[tokio::test]
async fn a_batch_larger_than_the_whole_budget_is_413_with_the_numbers() {
    let server = Server::start(&["--memory-budget", "8MiB"], &[]);
    // 640×360 with depth: 230 400 px × (3 + 4 + 32) bytes once decoded, more while decoding.
    let (status, headers, body) = post_batch(&server, "", &batch_parts(2, 640, 360, &gradient_options()), None).await;
    assert_problem(status, &headers, &body, 413);
    let detail = body["detail"].as_str().unwrap();
    assert!(
        detail.contains("--memory-budget") && detail.contains("8 MiB") && detail.contains("MiB of memory"),
        "{detail}"
    );
    // A batch that fits runs.
    let (status, _, run) = post_batch(&server, "?wait=30", &batch_parts(2, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded");
    let (_, ready) = get_json(&server, "/readyz").await;
    assert_eq!(ready["queue"]["in_flight"], 0);
}

#[tokio::test]
async fn a_batch_that_does_not_fit_beside_the_runs_under_way_is_429_until_they_end() {
    // The first run waits on a slow detector (a DINO-X task polled every 0.5 s), holding
    // its share of the budget: 76 800 px × 39 bytes ≈ 3 MiB of 6 MiB.
    let (server, _detector) = with_a_slow_detector(&["--memory-budget", "6MiB"]).await;
    let options = json!({"method": "detector+gradient", "radius_px": 6});
    let (status, _, first) = post_batch(&server, "", &batch_parts(1, 320, 240, &options), None).await;
    assert_eq!(status, 202, "{first}");
    let (status, headers, body) = post_batch(&server, "", &batch_parts(1, 320, 240, &options), None).await;
    assert_problem(status, &headers, &body, 429);
    assert_eq!(body["type"], "urn:seesay:problem:memory-full");
    assert!(headers.get("retry-after").is_some());
    assert!(body["detail"].as_str().unwrap().contains("free"), "{body}");
    let done = wait_until_final(&server, first["id"].as_str().unwrap(), Duration::from_secs(20)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    // The bytes came back: the same batch is accepted now.
    let (status, _, again) = post_batch(&server, "", &batch_parts(1, 320, 240, &options), None).await;
    assert_eq!(status, 202, "{again}");
    wait_until_final(&server, again["id"].as_str().unwrap(), Duration::from_secs(20)).await;
    let metrics = metrics_text(&server).await;
    assert!(metrics.contains("seesay_memory_budget_bytes 6291456"), "{metrics}");
    assert!(metrics.contains("seesay_memory_leased_bytes"), "{metrics}");
}

#[tokio::test]
async fn a_picture_drawn_while_the_budget_is_taken_is_429_until_it_frees() {
    let (server, _detector) = with_a_slow_detector(&["--memory-budget", "6MiB"]).await;
    let (status, _, drawn_later) = post_batch(
        &server,
        "?wait=30",
        &batch_parts(1, 360, 270, &gradient_options()),
        None,
    )
    .await;
    assert_eq!(drawn_later["status"], "succeeded", "{status} {drawn_later}");
    let overlay = format!("/v1/runs/{}/artifacts/overlay", drawn_later["id"].as_str().unwrap());
    // A run waiting on the slow detector holds 97 200 px × 39 bytes ≈ 3.6 MiB of 6 MiB;
    // drawing the overlay needs 97 200 px × 32 bytes ≈ 3 MiB.
    let options = json!({"method": "detector+gradient", "radius_px": 6});
    let (status, _, slow) = post_batch(&server, "", &batch_parts(1, 360, 270, &options), None).await;
    assert_eq!(status, 202, "{slow}");
    let refused = client().get(server.url(&overlay)).send().await.unwrap();
    let (status, headers) = (refused.status().as_u16(), refused.headers().clone());
    let body: serde_json::Value = refused.json().await.unwrap();
    assert_problem(status, &headers, &body, 429);
    assert_eq!(body["type"], "urn:seesay:problem:memory-full");
    assert!(
        body["detail"].as_str().unwrap().contains("drawing overlay needs"),
        "{body}"
    );
    assert!(headers.get("retry-after").is_some());
    wait_until_final(&server, slow["id"].as_str().unwrap(), Duration::from_secs(20)).await;
    let drawn = client().get(server.url(&overlay)).send().await.unwrap();
    assert_eq!(drawn.status(), 200);
    assert_eq!(drawn.headers()["content-type"], "image/png");
}

#[tokio::test]
async fn a_post_refused_before_its_body_is_read_still_gets_its_answer() {
    // The one place of the queue is held by a run waiting on a slow detector.
    let (server, _detector) = with_a_slow_detector(&["--queue-capacity", "1"]).await;
    let options = json!({"method": "detector+gradient", "radius_px": 6});
    let (status, _, first) = post_batch(&server, "", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!(status, 202, "{first}");
    // Eight posts of 24 MB at once, far more than the socket buffers: answered and closed
    // unread, their clients were reset in the middle of sending and never read the 429.
    let (content_type, body) = multipart(&[Part::png("frame", vec![7; 24 << 20])]);
    let body = bytes::Bytes::from(body);
    let posts = (0..8).map(|_| {
        let request = client()
            .post(server.url("/v1/runs"))
            .header("content-type", content_type.clone())
            .body(body.clone());
        async move {
            let answer = request.send().await.expect("the refusal reaches the client");
            assert_eq!(answer.status(), 429);
            let problem: serde_json::Value = answer.json().await.unwrap();
            assert_eq!(problem["type"], "urn:seesay:problem:queue-full", "{problem}");
        }
    });
    futures_util::future::join_all(posts).await;
    wait_until_final(&server, first["id"].as_str().unwrap(), Duration::from_secs(20)).await;
}

#[tokio::test]
async fn a_batch_of_more_pixels_than_its_limit_is_413_naming_the_flag() {
    let server = Server::start(&["--max-batch-pixels", "100000"], &[]);
    // Three 200×200 frames: 120 000 pixels.
    let (status, headers, body) = post_batch(&server, "", &batch_parts(3, 200, 200, &gradient_options()), None).await;
    assert_problem(status, &headers, &body, 413);
    let detail = body["detail"].as_str().unwrap();
    assert!(
        detail.contains("--max-batch-pixels") && detail.contains("120000"),
        "{detail}"
    );
    let (status, _, run) = post_batch(
        &server,
        "?wait=30",
        &batch_parts(2, 200, 200, &gradient_options()),
        None,
    )
    .await;
    assert_eq!(status, 200, "{run}");
}

/// What a raw connection is answered, up to its close.
async fn answer_of(mut stream: tokio::net::TcpStream) -> String {
    let mut text = Vec::new();
    tokio::time::timeout(Duration::from_secs(5), stream.read_to_end(&mut text))
        .await
        .expect("the connection was answered and closed")
        .unwrap();
    String::from_utf8_lossy(&text).into_owned()
}

#[tokio::test]
async fn connections_over_the_limit_are_answered_503_and_closed() {
    let server = Server::start(&["--max-connections", "3"], &[]);
    let address = server.base.trim_start_matches("http://").to_string();
    let mut idle = Vec::new();
    for _ in 0..3 {
        let mut stream = tokio::net::TcpStream::connect(&address).await.unwrap();
        stream.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n").await.unwrap();
        idle.push(stream);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut fourth = tokio::net::TcpStream::connect(&address).await.unwrap();
    fourth
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let answer = answer_of(fourth).await;
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(
        answer.contains("application/problem+json") && answer.contains("--max-connections"),
        "{answer}"
    );
    let body: Value = serde_json::from_str(answer.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert_eq!(body["status"], 503);
    // Once they close, there is room again.
    drop(idle);
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    let metrics = loop {
        if let Ok(response) = client().get(server.url("/metrics")).send().await {
            break response.text().await.unwrap();
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no room after the idle connections closed"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(metrics.contains("seesay_connections_refused_total"), "{metrics}");
}

#[tokio::test]
async fn websocket_subscribers_over_the_limit_are_answered_503() {
    let server = Server::start(&["--max-subscribers", "1"], &[]);
    let (first, _) = tokio_tungstenite::connect_async(server.ws_url("/v1/events"))
        .await
        .unwrap();
    match tokio_tungstenite::connect_async(server.ws_url("/v1/events")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status().as_u16(), 503);
            let body = String::from_utf8_lossy(response.body().as_deref().unwrap_or_default()).into_owned();
            assert!(body.contains("--max-subscribers"), "{body}");
        }
        other => panic!("expected a 503 answer, got {:?}", other.map(|(_, r)| r.status())),
    }
    drop(first);
    // Until the server has seen the close, a new subscriber is still refused: counted too.
    let mut refused = 1;
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    loop {
        match tokio_tungstenite::connect_async(server.ws_url("/v1/events")).await {
            Ok(_) => break,
            Err(tokio_tungstenite::tungstenite::Error::Http(response)) if response.status() == 503 => refused += 1,
            Err(other) => panic!("expected a place or a 503, got {other}"),
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the closed subscriber's place did not come back"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let metrics = metrics_text(&server).await;
    assert!(
        metrics.contains(&format!("seesay_ws_subscribers_refused_total {refused}")),
        "{refused} refused: {metrics}"
    );
}
