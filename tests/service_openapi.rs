//! The committed OpenAPI document is the one the code generates, and the server serves it.

mod service_support;

use service_support::*;

#[test]
fn the_committed_openapi_document_matches_the_code() {
    let committed = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json")).unwrap();
    assert!(
        committed.trim() == seesay::http::openapi_json().trim(),
        "openapi/openapi.json is stale: run `cargo run -- openapi > openapi/openapi.json`"
    );
}

#[tokio::test]
async fn the_server_serves_its_document_and_the_interactive_docs() {
    let server = Server::start(&[], &[]);
    let (status, served) = get_json(&server, "/openapi.json").await;
    assert_eq!(status, 200);
    let generated: serde_json::Value = serde_json::from_str(&seesay::http::openapi_json()).unwrap();
    assert_eq!(served, generated);
    for path in [
        "/v1/runs",
        "/v1/runs/{id}",
        "/v1/runs/{id}/artifacts/{name}",
        "/v1/runs/{id}/events",
        "/v1/events",
    ] {
        assert!(served["paths"][path].is_object(), "{path} is documented");
    }
    let docs = client().get(server.url("/docs/")).send().await.unwrap();
    assert_eq!(docs.status(), 200);
    assert!(docs.text().await.unwrap().contains("swagger"));
}

#[tokio::test]
async fn readiness_lists_the_backends_and_metrics_are_prometheus_text() {
    let server = Server::start(&["--workers", "2"], &[]);
    let (status, ready) = get_json(&server, "/readyz").await;
    assert_eq!(status, 200, "{ready}");
    assert_eq!(ready["database"], "ok");
    assert_eq!(ready["workers"], 2);
    assert_eq!(ready["backends"]["vlm"], serde_json::Value::Null);
    assert_eq!(ready["default_method"], "geometry");
    let (status, health) = get_json(&server, "/healthz").await;
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(run["status"], "succeeded", "{run}");
    let metrics = metrics_text(&server).await;
    for name in [
        "seesay_http_requests_total",
        "seesay_runs_finished_total",
        "seesay_stage_duration_seconds",
        "seesay_queue_depth",
    ] {
        assert!(metrics.contains(name), "{name} in\n{metrics}");
    }
}
