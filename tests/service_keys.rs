//! API keys against the real server: `/v1` needs one, health and metrics stay open.

mod service_support;

use serde_json::Value;
use service_support::*;

#[tokio::test]
async fn v1_routes_need_a_configured_key_and_service_routes_stay_open() {
    let server = Server::start(&[], &[("SEESAY_API_KEYS", "first-key, second-key")]);
    for key in [None, Some("wrong-key")] {
        let mut request = client().get(server.url("/v1/runs"));
        if let Some(key) = key {
            request = request.bearer_auth(key);
        }
        let response = request.send().await.unwrap();
        let (status, headers) = (response.status().as_u16(), response.headers().clone());
        let body: Value = response.json().await.unwrap();
        assert_problem(status, &headers, &body, 401);
    }
    for key in ["first-key", "second-key"] {
        let response = client()
            .get(server.url("/v1/runs"))
            .bearer_auth(key)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
    }
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 401, "{run}");
    let (status, _, run) = post_batch(
        &server,
        "?wait=60",
        &batch_parts(1, 64, 48, &gradient_options()),
        Some("first-key"),
    )
    .await;
    assert_eq!(status, 200, "{run}");
    for path in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(get_json(&server, path).await.0, 200, "{path}");
    }
}

#[tokio::test]
async fn websocket_clients_may_pass_the_key_as_access_token() {
    let server = Server::start(&[], &[("SEESAY_API_KEYS", "ws-key")]);
    let refused = tokio_tungstenite::connect_async(server.ws_url("/v1/events")).await;
    match refused {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => assert_eq!(response.status(), 401),
        other => panic!("expected 401, got {other:?}"),
    }
    let wrong = tokio_tungstenite::connect_async(server.ws_url("/v1/events?access_token=nope")).await;
    assert!(wrong.is_err());
    let (socket, response) = tokio_tungstenite::connect_async(server.ws_url("/v1/events?access_token=ws-key"))
        .await
        .unwrap();
    assert_eq!(response.status(), 101);
    drop(socket);
}

#[tokio::test]
async fn cors_is_closed_unless_origins_are_configured() {
    let preflight = |server: &Server| {
        client()
            .request(reqwest::Method::OPTIONS, server.url("/v1/runs"))
            .header("origin", "https://dashboard.example")
            .header("access-control-request-method", "POST")
            .send()
    };
    let closed = Server::start(&[], &[]);
    let response = preflight(&closed).await.unwrap();
    assert!(response.headers().get("access-control-allow-origin").is_none());
    let open = Server::start(&["--cors-origins", "https://dashboard.example"], &[]);
    let response = preflight(&open).await.unwrap();
    assert_eq!(
        response.headers()["access-control-allow-origin"],
        "https://dashboard.example"
    );
}
