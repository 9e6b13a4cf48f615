//! The memory budget against the real server: a batch that can never fit is
//! `413` with the numbers, one that does not fit while other runs hold the
//! budget is `429` with `Retry-After`, and the bytes come back when the runs
//! end, so the next post is accepted.

mod service_support;
mod support;

use std::time::Duration;

use serde_json::json;
use service_support::*;
use support::dinox;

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
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let server = Server::start(
        &[
            "--memory-budget",
            "6MiB",
            "--detector",
            "dinox",
            "--detector-url",
            &detector.base_url,
        ],
        &[("DINOX_API_TOKEN", "memory-test-token")],
    );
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
    let metrics = client()
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("seesay_memory_budget_bytes 6291456"), "{metrics}");
    assert!(metrics.contains("seesay_memory_leased_bytes"), "{metrics}");
}
