//! Property tests of what a client sends, against the real `seesay serve`: multipart
//! bodies (parts, names, types, framing, images right and wrong, options JSON) and JSON
//! batches. Every answer is a 2xx or a named 4xx problem (never a 5xx, never a hang),
//! and the service is whole afterwards: healthy, nothing left in flight, every run it
//! accepted ended.

mod service_support;

use std::time::Duration;

use base64::Engine;
use proptest::prelude::*;
use proptest::test_runner::TestRunner;
use serde_json::{json, Value};
use service_support::{depth_png, frame_png, Server};

/// The server the cases go to, with a runtime to talk to it from the property tests.
struct Target {
    server: Server,
    runtime: tokio::runtime::Runtime,
    client: reqwest::Client,
}

const BOUNDARY: &str = "fuzz-boundary-19c4";

/// A part's content.
#[derive(Debug, Clone)]
enum Content {
    Frame,
    Depth,
    Mutated(Vec<u8>, usize, u8),
    Bytes(Vec<u8>),
    Options(Value),
    Text(String),
}

impl Content {
    fn bytes(&self) -> Vec<u8> {
        match self {
            Content::Frame => frame_png(24, 16, 0),
            Content::Depth => depth_png(24, 16),
            Content::Mutated(base, at, byte) => {
                let mut bytes = base.clone();
                let at = at % bytes.len();
                bytes[at] = *byte;
                bytes
            }
            Content::Bytes(bytes) => bytes.clone(),
            Content::Options(value) => value.to_string().into_bytes(),
            Content::Text(text) => text.clone().into_bytes(),
        }
    }
}

/// An options value: mostly the real keys, with values of every type.
fn options() -> impl Strategy<Value = Value> {
    let key = proptest::sample::select(vec![
        "method",
        "eta",
        "radius_px",
        "top_k",
        "top_n",
        "prompts",
        "preference",
        "labels",
        "pad_bbox",
        "gradient",
        "depth_convention",
        "camera",
        "drop_radius_m",
        "refine_rounds",
        "elevation",
        "require",
        "unknown",
    ]);
    let value = prop_oneof![
        Just(json!(null)),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        (-10.0f64..2000.0).prop_map(Value::from),
        proptest::sample::select(vec!["gradient", "geometry", "seesay", "detector", "x", ""]).prop_map(Value::from),
        Just(json!([0, 0, 10, 10])),
        Just(json!(["person", "car"])),
        Just(json!(["depth", "semantic"])),
        Just(json!({"sigma": 1.0, "window": 4})),
        Just(json!({"altitude_m": 5.0, "fx": 20.0})),
        Just(json!({"drone": "d1"})),
    ];
    proptest::collection::vec((key, value), 0..5)
        .prop_map(|pairs| Value::Object(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()))
}

fn content() -> impl Strategy<Value = Content> {
    prop_oneof![
        4 => Just(Content::Frame),
        2 => Just(Content::Depth),
        3 => (prop_oneof![Just(frame_png(24, 16, 1)), Just(depth_png(24, 16))], any::<usize>(), any::<u8>())
            .prop_map(|(base, at, byte)| Content::Mutated(base, at, byte)),
        1 => proptest::collection::vec(any::<u8>(), 0..64).prop_map(Content::Bytes),
        3 => options().prop_map(Content::Options),
        1 => "\\PC{0,40}".prop_map(Content::Text),
    ]
}

/// A part: a name (real ones mostly), a content type, and its content.
fn part() -> impl Strategy<Value = (String, Option<&'static str>, Content)> {
    (
        prop_oneof![
            6 => proptest::sample::select(vec!["frame", "depth", "options"]).prop_map(str::to_string),
            1 => "[a-z\"\\\\; ]{0,8}",
        ],
        proptest::option::of(proptest::sample::select(vec![
            "image/png",
            "application/json",
            "text/plain",
            "",
        ])),
        content(),
    )
}

/// A batch that is good but for what chance changes: 1 to 4 frames, their depth maps or
/// none, options good or not, a part swapped for anything.
fn near_batch() -> impl Strategy<Value = Vec<(String, Option<&'static str>, Content)>> {
    let good_options = proptest::sample::select(vec![
        json!({"method": "gradient", "radius_px": 4}),
        json!({"method": "geometry", "radius_px": 4, "top_k": 3}),
        json!({"method": "gradient", "radius_px": 4, "labels": {"drone": "d7"}, "prompts": ["person"]}),
    ]);
    (
        1usize..5,
        any::<bool>(),
        prop_oneof![3 => good_options, 1 => options()],
        proptest::option::of((any::<usize>(), part())),
    )
        .prop_map(|(frames, with_depth, options, swap)| {
            let mut parts: Vec<_> = (0..frames)
                .map(|_| ("frame".to_string(), Some("image/png"), Content::Frame))
                .collect();
            if with_depth {
                parts.extend((0..frames).map(|_| ("depth".to_string(), Some("image/png"), Content::Depth)));
            }
            parts.push((
                "options".to_string(),
                Some("application/json"),
                Content::Options(options),
            ));
            if let Some((at, part)) = swap {
                let at = at % parts.len();
                parts[at] = part;
            }
            parts
        })
}

/// How the multipart framing is spoiled, if at all.
#[derive(Debug, Clone, Copy)]
enum Framing {
    Whole,
    NoClosingBoundary,
    OtherBoundaryInHeader,
    CutAt(usize),
    NoPartHeaders,
}

fn framing() -> impl Strategy<Value = Framing> {
    prop_oneof![
        6 => Just(Framing::Whole),
        1 => Just(Framing::NoClosingBoundary),
        1 => Just(Framing::OtherBoundaryInHeader),
        1 => any::<usize>().prop_map(Framing::CutAt),
        1 => Just(Framing::NoPartHeaders),
    ]
}

fn multipart_body(parts: &[(String, Option<&'static str>, Content)], framing: Framing) -> (String, Vec<u8>) {
    let mut body = Vec::new();
    for (name, content_type, content) in parts {
        body.extend_from_slice(format!("--{BOUNDARY}\r\n").as_bytes());
        if !matches!(framing, Framing::NoPartHeaders) {
            body.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"f\"\r\n").as_bytes(),
            );
            if let Some(content_type) = content_type {
                body.extend_from_slice(format!("Content-Type: {content_type}\r\n").as_bytes());
            }
        }
        body.extend_from_slice(b"\r\n");
        body.extend_from_slice(&content.bytes());
        body.extend_from_slice(b"\r\n");
    }
    if !matches!(framing, Framing::NoClosingBoundary) {
        body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    }
    if let Framing::CutAt(at) = framing {
        body.truncate(at % (body.len() + 1));
    }
    let boundary = match framing {
        Framing::OtherBoundaryInHeader => "not-the-boundary",
        _ => BOUNDARY,
    };
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// Posts and checks the answer: 202, or a 4xx problem+json naming what was wrong.
fn post_and_check(target: &Target, content_type: &str, body: Vec<u8>) -> Result<u16, TestCaseError> {
    let (status, problem_json, text) = target.runtime.block_on(async {
        let response = target
            .client
            .post(target.server.url("/v1/runs"))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .expect("the service answers every request");
        let status = response.status().as_u16();
        let problem_json = response
            .headers()
            .get("content-type")
            .is_some_and(|v| v == "application/problem+json");
        (status, problem_json, response.text().await.unwrap_or_default())
    });
    prop_assert!(status == 202 || (400..500).contains(&status), "{status}: {text}");
    if status != 202 {
        prop_assert!(problem_json, "{status} without problem+json: {text}");
        let problem: Value = serde_json::from_str(&text).unwrap_or_default();
        prop_assert!(problem["detail"].as_str().is_some_and(|d| !d.is_empty()), "{text}");
        prop_assert_eq!(problem["status"].as_u64(), Some(status as u64));
    }
    Ok(status)
}

fn json_body(frames: &[Content], depth: &[Content], options: Option<Value>, spoil: usize) -> Vec<u8> {
    let encode = |list: &[Content]| -> Vec<Value> {
        list.iter()
            .map(|c| match c {
                Content::Text(text) => Value::from(text.as_str()),
                other => Value::from(base64::engine::general_purpose::STANDARD.encode(other.bytes())),
            })
            .collect()
    };
    let mut batch = json!({"frames": encode(frames), "depth": encode(depth)});
    if let Some(options) = options {
        batch["options"] = options;
    }
    match spoil {
        0 => batch.to_string().into_bytes(),
        1 => {
            let text = batch.to_string();
            text.as_bytes()[..text.len() / 2].to_vec()
        }
        2 => json!([batch]).to_string().into_bytes(),
        _ => {
            batch["frames"] = json!(7);
            batch.to_string().into_bytes()
        }
    }
}

/// `cases` cases; a failing one is printed, not kept in a file beside the test.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Multipart and JSON bodies of every kind, one server for all: each is answered 202
/// or a named 4xx, and afterwards the service is whole and every accepted run ended.
#[test]
fn fuzzed_batches_are_answered_by_name_and_leave_the_service_whole() {
    let target = Target {
        server: Server::start(
            &[
                "--workers",
                "1",
                "--queue-capacity",
                "64",
                "--max-body",
                "1MiB",
                "--max-frame-pixels",
                "20000",
            ],
            &[],
        ),
        runtime: tokio::runtime::Runtime::new().unwrap(),
        client: reqwest::Client::builder()
            .timeout(Duration::from_secs(20))
            .build()
            .unwrap(),
    };
    let statuses = std::cell::RefCell::new(std::collections::BTreeMap::<u16, usize>::new());
    let mut runner = TestRunner::new(config(200));
    runner
        .run(
            &(
                prop_oneof![proptest::collection::vec(part(), 0..7), near_batch()],
                framing(),
            ),
            |(parts, framing)| {
                let (content_type, body) = multipart_body(&parts, framing);
                let status = post_and_check(&target, &content_type, body)?;
                *statuses.borrow_mut().entry(status).or_default() += 1;
                Ok(())
            },
        )
        .unwrap();
    let mut runner = TestRunner::new(config(120));
    let batches = (
        proptest::collection::vec(content(), 0..4),
        proptest::collection::vec(content(), 0..3),
        proptest::option::of(options()),
        0usize..4,
    );
    runner
        .run(&batches, |(frames, depth, options, spoil)| {
            let body = json_body(&frames, &depth, options, spoil);
            let status = post_and_check(&target, "application/json", body)?;
            *statuses.borrow_mut().entry(status).or_default() += 1;
            Ok(())
        })
        .unwrap();
    let statuses = statuses.into_inner();
    println!("answers by status: {statuses:?}");
    assert!(
        statuses.get(&202).is_some_and(|n| *n > 0),
        "some cases were good batches: {statuses:?}"
    );

    target.runtime.block_on(async {
        let get = |path: &str| {
            let request = target.client.get(target.server.url(path));
            async move { request.send().await.unwrap().json::<Value>().await.unwrap() }
        };
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        loop {
            let ready = get("/readyz").await;
            if ready["queue"]["in_flight"] == 0 {
                break;
            }
            assert!(std::time::Instant::now() < deadline, "runs still in flight: {ready}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let runs = get("/v1/runs?limit=200").await;
        let listed = runs["runs"].as_array().unwrap();
        assert_eq!(listed.len(), statuses[&202].min(200), "every accepted run is stored");
        for run in listed {
            assert!(
                matches!(run["status"].as_str(), Some("succeeded" | "failed")),
                "every accepted run ended: {run}"
            );
        }
        let health = target.client.get(target.server.url("/healthz")).send().await.unwrap();
        assert_eq!(health.status(), 200);
    });
}
