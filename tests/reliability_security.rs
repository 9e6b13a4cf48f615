//! Security against the real server: API keys (401 that says nothing about which keys
//! exist), CORS closed by default, upstream keys that never leave the Authorization and
//! Token headers (logs, database, pictures, answers and prompts are searched for them),
//! artifact paths that cannot leave the run's folder, and no client-given URL fetched.

mod service_support;
mod support;

use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde_json::{json, Value};
use service_support::*;
use support::{dinox, openai, Reply};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

async fn post(base: &str, query: &str, parts: &[Part], key: Option<&str>) -> (u16, Value) {
    let (content_type, body) = multipart(parts);
    let mut request = client()
        .post(format!("{base}/v1/runs{query}"))
        .header("content-type", content_type)
        .body(body);
    if let Some(key) = key {
        request = request.bearer_auth(key);
    }
    let response = request.send().await.unwrap();
    let status = response.status().as_u16();
    let text = response.text().await.unwrap();
    (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

/// Every file under `dir`, with its bytes.
fn files_under(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(files_under(&path));
        } else if let Ok(bytes) = std::fs::read(&path) {
            out.push((path.display().to_string(), bytes));
        }
    }
    out
}

fn contains(haystack: &[u8], needle: &str) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle.as_bytes())
}

#[tokio::test]
async fn without_the_right_key_every_v1_route_is_401_and_says_nothing_about_the_keys() {
    let keys = "fleet-key-7f3a9c1e,dash-key-b20d44aa";
    let server = Server::start(&[], &[("SEESAY_API_KEYS", keys)]);
    let http = client();
    let routes = [
        ("GET", "/v1/runs".to_string()),
        ("POST", "/v1/runs".to_string()),
        ("GET", "/v1/runs/0190a000-0000-7000-8000-000000000000".to_string()),
        ("DELETE", "/v1/runs/0190a000-0000-7000-8000-000000000000".to_string()),
        (
            "GET",
            "/v1/runs/0190a000-0000-7000-8000-000000000000/artifacts/safety_map".to_string(),
        ),
    ];
    let presented: [(&str, Option<String>); 7] = [
        ("no key", None),
        ("a wrong key", Some("Bearer not-a-key".into())),
        ("a prefix of a key", Some("Bearer fleet-key-7f3a".into())),
        ("a key with a suffix", Some("Bearer fleet-key-7f3a9c1e0".into())),
        ("both keys at once", Some(format!("Bearer {keys}"))),
        ("a key as Basic", Some("Basic fleet-key-7f3a9c1e".into())),
        ("an empty bearer", Some("Bearer ".into())),
    ];
    let mut answers = std::collections::BTreeSet::new();
    let mut tried = 0;
    for (method, path) in &routes {
        for (what, authorization) in &presented {
            let mut request = http.request(method.parse().unwrap(), server.url(path));
            if let Some(value) = authorization {
                request = request.header("authorization", value);
            }
            let response = request.send().await.unwrap();
            let status = response.status().as_u16();
            assert_eq!(status, 401, "{method} {path} with {what}");
            assert_eq!(response.headers()["content-type"], "application/problem+json");
            assert_eq!(response.headers()["www-authenticate"], "Bearer");
            let body = response.text().await.unwrap();
            for secret in ["fleet", "dash", "7f3a", "b20d", "2 keys", "keys configured"] {
                assert!(!body.contains(secret), "{what}: {body}");
            }
            answers.insert(body);
            tried += 1;
        }
    }
    assert_eq!(answers.len(), 1, "every refusal reads the same: {answers:?}");
    // access_token counts for WebSocket upgrades only.
    let response = http
        .get(server.url("/v1/runs?access_token=fleet-key-7f3a9c1e"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 401);
    tried += 1;
    // The right key opens, and the service routes stay open.
    let response = http
        .get(server.url("/v1/runs"))
        .bearer_auth("dash-key-b20d44aa")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    assert_eq!(http.get(server.url("/healthz")).send().await.unwrap().status(), 200);
    // CORS is closed: no origin is allowed, a preflight gets no allow header.
    let response = http
        .request(reqwest::Method::OPTIONS, server.url("/v1/runs"))
        .header("origin", "https://evil.example")
        .header("access-control-request-method", "POST")
        .send()
        .await
        .unwrap();
    assert!(response.headers().get("access-control-allow-origin").is_none());
    let response = http
        .get(server.url("/healthz"))
        .header("origin", "https://evil.example")
        .send()
        .await
        .unwrap();
    assert!(response.headers().get("access-control-allow-origin").is_none());
    println!("keys: {tried} refusals tried, {tried} held, all with one wording");
}

#[tokio::test]
async fn cors_allows_only_the_configured_origins() {
    let server = Server::start(&["--cors-origins", "https://dash.example"], &[]);
    let preflight = |origin: &'static str| {
        client()
            .request(reqwest::Method::OPTIONS, server.url("/v1/runs"))
            .header("origin", origin)
            .header("access-control-request-method", "POST")
            .send()
    };
    let allowed = preflight("https://dash.example").await.unwrap();
    assert_eq!(allowed.headers()["access-control-allow-origin"], "https://dash.example");
    let other = preflight("https://evil.example").await.unwrap();
    assert!(other.headers().get("access-control-allow-origin").is_none());
    let prefix = preflight("https://dash.example.evil.example").await.unwrap();
    assert!(prefix.headers().get("access-control-allow-origin").is_none());
}

#[tokio::test]
async fn upstream_keys_appear_only_in_their_headers_with_text_logs() {
    upstream_keys_appear_only_in_their_headers("text").await;
}

#[tokio::test]
async fn upstream_keys_appear_only_in_their_headers_with_json_logs() {
    upstream_keys_appear_only_in_their_headers("json").await;
}

async fn upstream_keys_appear_only_in_their_headers(log_format: &str) {
    let openai_key = format!("sk-marker-{}", uuid::Uuid::new_v4().simple());
    let dinox_token = format!("dinox-marker-{}", uuid::Uuid::new_v4().simple());
    // The VLM fails in several ways (its errors reach warnings and logs); the detector works.
    let vlm = openai::server(vec![
        Reply::status(401),
        Reply::status(500),
        openai::text("not the JSON you asked for"),
        Reply::Raw("{broken".into()),
    ])
    .await;
    let detector = dinox::server(
        vec![dinox::task_created(), Reply::status(403)],
        vec![dinox::success(vec![]), Reply::status(500)],
    )
    .await;
    let vlm_url = openai::base_url(&vlm);
    let mut server = Server::start_logged(
        &[
            "--log-format",
            log_format,
            "--workers",
            "1",
            "--vlm",
            "openai",
            "--vlm-url",
            &vlm_url,
            "--vlm-timeout",
            "2s",
            "--detector",
            "dinox",
            "--detector-url",
            &detector.base_url,
            "--detector-timeout",
            "2s",
        ],
        &[("OPENAI_API_KEY", &openai_key), ("DINOX_API_TOKEN", &dinox_token)],
    );
    let mut answers = Vec::new();
    for preference in ["near the door", "on the lawn"] {
        let options = json!({"method": "seesay", "radius_px": 6, "preference": preference});
        let (status, run) = post(&server.base, "?wait=60", &batch_parts(2, 64, 48, &options), None).await;
        assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
        answers.push(run.to_string());
        let id = run["id"].as_str().unwrap();
        for artifact in run["result"]["artifacts"].as_array().unwrap() {
            let url = server.url(artifact["url"].as_str().unwrap());
            let bytes = client().get(url).send().await.unwrap().bytes().await.unwrap();
            answers.push(String::from_utf8_lossy(&bytes).to_string());
        }
        let events = client()
            .get(server.url(&format!("/v1/runs/{id}")))
            .send()
            .await
            .unwrap();
        answers.push(events.text().await.unwrap());
    }
    // Error answers and service routes.
    let (_, bad) = post(&server.base, "", &[Part::png("frame", b"x".to_vec())], None).await;
    answers.push(bad.to_string());
    for path in ["/readyz", "/metrics", "/v1/runs", "/openapi.json"] {
        answers.push(
            client()
                .get(server.url(path))
                .send()
                .await
                .unwrap()
                .text()
                .await
                .unwrap(),
        );
    }
    let help = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["serve", "--help"])
        .env("OPENAI_API_KEY", &openai_key)
        .env("DINOX_API_TOKEN", &dinox_token)
        .output()
        .unwrap();
    answers.push(String::from_utf8_lossy(&help.stdout).to_string());
    let log = server.stop_and_read_log();
    // Its stderr is a pipe, not a terminal: plain text, no colour codes.
    assert!(
        !log.contains('\u{1b}'),
        "ANSI escape codes in a log that is not a terminal"
    );

    let mut places = 0;
    for marker in [&openai_key, &dinox_token] {
        assert!(!log.is_empty(), "the server logged something");
        assert!(!log.contains(marker.as_str()), "a key in the logs");
        places += 1;
        for (path, bytes) in files_under(&server.data_dir) {
            assert!(!contains(&bytes, marker), "a key in {path}");
        }
        places += 1;
        for answer in &answers {
            assert!(!answer.contains(marker.as_str()), "a key in an answer: {answer}");
        }
        places += 1;
    }
    // The upstreams got the keys in their headers only, never in a body (the prompts).
    let vlm_requests = vlm.requests_to(openai::PATH);
    assert!(!vlm_requests.is_empty());
    for request in &vlm_requests {
        assert_eq!(
            request.header("authorization"),
            Some(format!("Bearer {openai_key}").as_str())
        );
        let body = request.json.to_string();
        assert!(body.contains("near the door") || body.contains("on the lawn") || body.contains("image_url"));
        assert!(
            !body.contains(&openai_key) && !body.contains(&dinox_token),
            "a key in a prompt"
        );
        assert!(request.query.is_none(), "no key in a query");
    }
    let detector_requests = detector.requests();
    assert!(!detector_requests.is_empty());
    for request in &detector_requests {
        assert_eq!(request.header("token"), Some(dinox_token.as_str()));
        assert!(request.header("authorization").is_none());
        let body = request.json.to_string();
        assert!(
            !body.contains(&openai_key) && !body.contains(&dinox_token),
            "a key in a detection request"
        );
        assert!(!request.query.clone().unwrap_or_default().contains(&dinox_token));
    }
    println!(
        "upstream keys ({log_format} logs): 2 keys searched in logs, {} stored files, {} answers and {} upstream requests; found only in their headers ({places} checks)",
        files_under(&server.data_dir).len(),
        answers.len(),
        vlm_requests.len() + detector_requests.len()
    );
}

/// A raw GET, so `..` and `%2F` reach the server as written; answers (status, body).
async fn raw_get(base: &str, target: &str) -> (u16, Vec<u8>) {
    let address = base.trim_start_matches("http://");
    let mut stream = tokio::net::TcpStream::connect(address).await.unwrap();
    let request = format!("GET {target} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut answer = Vec::new();
    stream.read_to_end(&mut answer).await.unwrap();
    let text = String::from_utf8_lossy(&answer).to_string();
    let status = text.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    (status, answer)
}

#[tokio::test]
async fn artifact_paths_cannot_leave_the_run_folder() {
    let server = Server::start(&["--workers", "1"], &[]);
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    let id = run["id"].as_str().unwrap();
    // Pictures beside the run folder and above it, which a traversal would reach.
    std::fs::write(server.data_dir.join("runs").join("safety_map.png"), b"OUTSIDE-THE-RUN").unwrap();
    std::fs::write(server.data_dir.join("safety_map.png"), b"OUTSIDE-THE-RUN").unwrap();
    let targets = [
        format!("/v1/runs/{id}/artifacts/..%2Fsafety_map"),
        format!("/v1/runs/{id}/artifacts/..%2F..%2Fsafety_map"),
        format!("/v1/runs/{id}/artifacts/%2e%2e%2f%2e%2e%2fseesay.db"),
        format!("/v1/runs/{id}/artifacts/..\\..\\seesay.db"),
        format!("/v1/runs/{id}/artifacts/%2Fetc%2Fpasswd"),
        format!("/v1/runs/{id}/artifacts/safety_map%00"),
        format!("/v1/runs/{id}/artifacts/safety_map/../../../seesay.db"),
        format!("/v1/runs/{id}/../safety_map"),
        "/v1/runs/..%2F/artifacts/safety_map".to_string(),
        "/v1/runs/.%2E/artifacts/safety_map".to_string(),
        "/v1/runs/%2E%2E%2F%2E%2E/artifacts/seesay".to_string(),
        "/v1/runs/../../seesay.db".to_string(),
        "/../../../../etc/passwd".to_string(),
    ];
    for target in &targets {
        let (status, body) = raw_get(&server.base, target).await;
        assert!(status == 404 || status == 400, "{target}: {status}");
        assert!(!contains(&body, "OUTSIDE-THE-RUN"), "{target} left the run folder");
        assert!(!contains(&body, "SQLite format"), "{target} read the database");
        assert!(!contains(&body, "root:"), "{target} read /etc/passwd");
    }
    // The real picture still comes.
    let (status, body) = raw_get(&server.base, &format!("/v1/runs/{id}/artifacts/safety_map")).await;
    assert_eq!(status, 200);
    assert!(!contains(&body, "OUTSIDE-THE-RUN"));
    println!(
        "artifact paths: {} traversals tried, {} held",
        targets.len(),
        targets.len()
    );
}

/// A listener that counts the connections it gets.
async fn counting_listener() -> (String, Arc<AtomicUsize>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let count = Arc::new(AtomicUsize::new(0));
    let counter = count.clone();
    tokio::spawn(async move {
        while let Ok((_socket, _)) = listener.accept().await {
            counter.fetch_add(1, Ordering::SeqCst);
        }
    });
    (format!("http://{address}"), count)
}

#[tokio::test]
async fn no_url_a_client_gives_is_ever_fetched() {
    let (trap, connections) = counting_listener().await;
    let server = Server::start(&["--workers", "1"], &[]);
    let png_url = format!("{trap}/frame.png");
    let text = |name: &'static str, content: &str| Part {
        name,
        content_type: "text/uri-list",
        bytes: content.as_bytes().to_vec(),
    };
    let frame = || Part::png("frame", frame_png(64, 48, 0));
    let gradient = |extra: Value| {
        let mut options = json!({"method": "gradient", "radius_px": 6});
        options
            .as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        options
    };
    let cases: Vec<(&str, Vec<Part>, &str, u16)> = vec![
        ("a frame part holding a URL", vec![text("frame", &png_url)], "", 400),
        (
            "a depth part holding a URL",
            vec![frame(), text("depth", &png_url)],
            "",
            400,
        ),
        ("a frame_url part", vec![frame(), text("frame_url", &png_url)], "", 400),
        (
            "an image_url option",
            vec![frame(), Part::json("options", &gradient(json!({"image_url": png_url})))],
            "",
            422,
        ),
        (
            "a webhook option",
            vec![frame(), Part::json("options", &gradient(json!({"webhook": png_url})))],
            "",
            422,
        ),
        (
            "a depth_model option",
            vec![
                frame(),
                Part::json("options", &gradient(json!({"depth_model": png_url}))),
            ],
            "",
            422,
        ),
        ("a callback query", vec![frame()], "?callback=http://127.0.0.1:1/", 400),
        (
            "a URL as a prompt",
            vec![frame(), Part::json("options", &gradient(json!({"prompts": [png_url]})))],
            "?wait=30",
            200,
        ),
        (
            "a URL as the preference",
            vec![
                frame(),
                Part::json("options", &gradient(json!({"preference": format!("see {png_url}")}))),
            ],
            "?wait=30",
            200,
        ),
        (
            "a URL as a label",
            vec![
                frame(),
                Part::json("options", &gradient(json!({"labels": {"source": png_url}}))),
            ],
            "?wait=30",
            200,
        ),
    ];
    let tried = cases.len();
    for (what, parts, query, expected) in cases {
        let (status, _, body) = post_batch(&server, query, &parts, None).await;
        assert_eq!(status, expected, "{what}: {body}");
        if expected == 200 {
            assert_eq!(body["status"], "succeeded", "{what}: {body}");
        }
    }
    // A JSON batch whose frames are URLs instead of base64.
    let response = client()
        .post(server.url("/v1/runs"))
        .json(&json!({"frames": [png_url], "depth": [png_url]}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 400);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        connections.load(Ordering::SeqCst),
        0,
        "the server connected to a client-given URL"
    );
    println!("client URLs: {} requests carrying URLs, 0 connections made", tried + 1);
}
