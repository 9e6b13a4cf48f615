//! The DINO-X v2 client against a fake API: the create and poll requests of
//! DINO-X's v2 protocol, decoding of boxes and COCO RLE masks, and every fault path.

mod support;

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use seesay::backends::dinox::{DinoxConfig, DinoxDetector};
use seesay::backends::retry::RetryPolicy;
use seesay::backends::{rle, BackendError, Detector};
use seesay::pipeline::Mask;
use serde_json::{json, Value};
use support::{dinox, FakeServer, Reply};

const TOKEN: &str = "dinox-test-token";

fn config(server: &FakeServer) -> DinoxConfig {
    let mut c = DinoxConfig::new(Some(&server.base_url), TOKEN, 0.25, Duration::from_secs(5));
    c.poll_interval = Duration::from_millis(10);
    c.retry = RetryPolicy {
        max_tries: 3,
        base_delay: Duration::from_millis(10),
        max_delay: Duration::from_millis(200),
    };
    c
}

fn prompts() -> Vec<String> {
    ["person", "car", "landing pad with H"].map(String::from).to_vec()
}

fn person_mask(width: usize, height: usize) -> Mask {
    let mut m = Mask::empty(width, height);
    m.fill_box(2.0, 3.0, 6.0, 9.0);
    m
}

#[tokio::test]
async fn create_and_poll_send_what_upstreams_md_says() {
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let detector = DinoxDetector::new(config(&server)).unwrap();
    detector
        .detect(Arc::new(support::frame(64, 48)), &prompts())
        .await
        .unwrap();

    let create = &server.requests_to(dinox::CREATE_PATH)[0];
    assert_eq!(create.method, "POST");
    assert_eq!(create.header("token"), Some(TOKEN), "Token header, no Bearer");
    assert!(create.header("authorization").is_none());
    assert_eq!(create.header("content-type"), Some("application/json"));
    let key = create.header("idempotency-key").unwrap();
    assert!(uuid::Uuid::parse_str(key).is_ok(), "{key}");
    let body = &create.json;
    let fields: BTreeSet<&str> = body.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        fields,
        BTreeSet::from([
            "model",
            "image",
            "prompt",
            "targets",
            "bbox_threshold",
            "iou_threshold",
            "mask_format"
        ])
    );
    assert_eq!(body["model"], "DINO-X-1.0");
    assert_eq!(
        body["prompt"],
        json!({"type": "text", "text": "person.car.landing pad with H"})
    );
    assert_eq!(body["targets"], json!(["bbox", "mask"]));
    assert_eq!(body["mask_format"], "coco_rle");
    assert!((body["bbox_threshold"].as_f64().unwrap() - 0.25).abs() < 1e-6);
    assert!((body["iou_threshold"].as_f64().unwrap() - 0.8).abs() < 1e-6);
    let (mime, image) = support::decode_data_url(body["image"].as_str().unwrap());
    assert_eq!(mime, "image/png");
    assert_eq!(image.to_rgb8(), support::frame(64, 48), "sent losslessly at full size");

    let poll = &server.requests_to(dinox::POLL_PATH)[0];
    assert_eq!(poll.method, "GET");
    assert_eq!(poll.path, format!("/v2/task_status/{}", dinox::TASK_UUID));
    assert_eq!(poll.header("token"), Some(TOKEN));
}

#[tokio::test]
async fn a_task_that_succeeds_after_polls_gives_decoded_detections() {
    let objects = vec![
        dinox::object("Person ", 0.9, [2.0, 3.0, 6.0, 9.0], rle::encode(&person_mask(16, 12))),
        dinox::object("car", 0.6, [8.0, 1.0, 15.0, 5.0], Value::Null),
        dinox::object("car", 0.1, [0.0, 0.0, 1.0, 1.0], Value::Null),
    ];
    let polls = vec![
        dinox::status("waiting"),
        dinox::status("running"),
        dinox::status("running"),
        dinox::success(objects),
    ];
    let server = dinox::server(vec![dinox::task_created()], polls).await;
    let detector = DinoxDetector::new(config(&server)).unwrap();
    let found = detector
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap();

    assert_eq!(server.requests_to(dinox::POLL_PATH).len(), 4);
    assert_eq!(found.len(), 2, "the 0.1 score is below the threshold");
    assert_eq!(found[0].label, "person");
    assert_eq!(found[0].bbox, [2.0, 3.0, 6.0, 9.0]);
    assert_eq!(found[0].mask.as_ref(), Some(&person_mask(16, 12)));
    assert_eq!(found[1].label, "car");
    assert!(found[1].mask.is_none(), "no mask: the box counts");
}

#[tokio::test]
async fn a_shrunk_image_gets_its_boxes_and_masks_scaled_back() {
    // The frame is 100×80; with a 50 px edge limit the API sees 50×40.
    let sent_mask = person_mask(50, 40);
    let objects = vec![dinox::object(
        "person",
        0.9,
        [2.0, 3.0, 6.0, 9.0],
        rle::encode(&sent_mask),
    )];
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::success(objects)]).await;
    let mut cfg = config(&server);
    cfg.max_image_edge = 50;
    let found = DinoxDetector::new(cfg)
        .unwrap()
        .detect(Arc::new(support::frame(100, 80)), &prompts())
        .await
        .unwrap();
    let body = &server.requests_to(dinox::CREATE_PATH)[0].json;
    let (_, image) = support::decode_data_url(body["image"].as_str().unwrap());
    assert_eq!((image.width(), image.height()), (50, 40));
    assert_eq!(found[0].bbox, [4.0, 6.0, 12.0, 18.0]);
    let mask = found[0].mask.as_ref().unwrap();
    assert_eq!((mask.width(), mask.height()), (100, 80));
    let mut expected = Mask::empty(100, 80);
    expected.fill_box(4.0, 6.0, 12.0, 18.0);
    assert_eq!(mask, &expected);
}

#[tokio::test]
async fn an_undecodable_mask_keeps_its_box_and_is_reported() {
    let bad = json!({"size": [12, 16], "counts": "231O3"});
    let objects = vec![dinox::object("car", 0.9, [1.0, 1.0, 5.0, 5.0], bad)];
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::success(objects)]).await;
    let report = DinoxDetector::new(config(&server))
        .unwrap()
        .detect_reporting(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap();
    assert_eq!(report.detections.len(), 1);
    assert!(report.detections[0].mask.is_none());
    assert_eq!(report.detections[0].bbox, [1.0, 1.0, 5.0, 5.0]);
    assert_eq!(report.warnings.len(), 1);
    assert!(report.warnings[0].contains("\"car\""), "{:?}", report.warnings);
}

#[tokio::test]
async fn the_retry_code_retries_the_create_with_the_same_idempotency_key() {
    let create = vec![dinox::code(202001, "server busy"), dinox::task_created()];
    let server = dinox::server(create, vec![dinox::success(vec![])]).await;
    let report = DinoxDetector::new(config(&server))
        .unwrap()
        .detect_reporting(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap();
    let creates = server.requests_to(dinox::CREATE_PATH);
    assert_eq!(creates.len(), 2);
    assert_eq!(
        creates[0].header("idempotency-key"),
        creates[1].header("idempotency-key")
    );
    assert!(
        report.warnings.iter().any(|w| w.contains("try 2")),
        "{:?}",
        report.warnings
    );
}

#[tokio::test]
async fn each_pass_uses_a_fresh_idempotency_key() {
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let detector = DinoxDetector::new(config(&server)).unwrap();
    for _ in 0..2 {
        detector
            .detect(Arc::new(support::frame(16, 12)), &prompts())
            .await
            .unwrap();
    }
    let creates = server.requests_to(dinox::CREATE_PATH);
    assert_ne!(
        creates[0].header("idempotency-key"),
        creates[1].header("idempotency-key")
    );
}

#[tokio::test]
async fn server_errors_on_create_are_retried_three_times() {
    let server = dinox::server(vec![Reply::status(500)], vec![dinox::success(vec![])]).await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, .. } if status == "500"),
        "{err}"
    );
    assert_eq!(server.requests_to(dinox::CREATE_PATH).len(), 3);
    assert!(server.requests_to(dinox::POLL_PATH).is_empty());
}

#[tokio::test]
async fn other_api_codes_fail_at_once_with_the_message() {
    let server = dinox::server(vec![dinox::code(401, "invalid token")], vec![]).await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, ref message, .. } if status == "code 401" && message == "invalid token"),
        "{err}"
    );
    assert_eq!(server.requests_to(dinox::CREATE_PATH).len(), 1);
}

#[tokio::test]
async fn a_failed_task_is_an_upstream_error_with_its_message() {
    let server = dinox::server(
        vec![dinox::task_created()],
        vec![dinox::status("running"), dinox::failed("image too small")],
    )
    .await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, ref message, .. } if status == "failed" && message == "image too small"),
        "{err}"
    );
}

#[tokio::test]
async fn a_failed_task_without_a_message_still_says_it_failed() {
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::failed("")]).await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(err.to_string().contains("failed without a message"), "{err}");
}

#[tokio::test]
async fn a_task_that_runs_forever_times_out_at_the_deadline() {
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::status("running")]).await;
    let mut cfg = config(&server);
    cfg.timeout = Duration::from_millis(400);
    let started = Instant::now();
    let err = DinoxDetector::new(cfg)
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::Timeout { .. }), "{err}");
    assert!(server.requests_to(dinox::POLL_PATH).len() > 3, "it kept polling");
    assert!(started.elapsed() < Duration::from_secs(3));
}

#[tokio::test]
async fn a_create_that_hangs_times_out_at_the_deadline() {
    let server = dinox::server(vec![Reply::Hang], vec![]).await;
    let mut cfg = config(&server);
    cfg.timeout = Duration::from_millis(300);
    let err = DinoxDetector::new(cfg)
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::Timeout { .. }), "{err}");
}

#[tokio::test]
async fn garbage_answers_are_invalid_answers() {
    let server = dinox::server(vec![Reply::Raw("not json at all".into())], vec![]).await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::InvalidAnswer { .. }), "{err}");

    let server = dinox::server(
        vec![dinox::task_created()],
        vec![Reply::Raw(
            r#"{"code": 0, "data": {"status": "success", "result": {}}}"#.into(),
        )],
    )
    .await;
    let err = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::InvalidAnswer { .. }), "{err}");
}

#[tokio::test]
async fn transient_poll_errors_do_not_lose_the_task() {
    let server = dinox::server(
        vec![dinox::task_created()],
        vec![Reply::status(503), dinox::success(vec![])],
    )
    .await;
    let found = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap();
    assert!(found.is_empty());
    assert_eq!(server.requests_to(dinox::POLL_PATH).len(), 2);
}

#[tokio::test]
async fn no_prompts_means_no_request() {
    let server = dinox::server(vec![dinox::task_created()], vec![dinox::success(vec![])]).await;
    let found = DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &[" ".to_string()])
        .await
        .unwrap();
    assert!(found.is_empty());
    assert!(server.requests().is_empty());
}

#[tokio::test]
async fn a_missing_token_is_refused_at_construction() {
    let server = dinox::server(vec![], vec![]).await;
    let mut cfg = config(&server);
    cfg.token = "".into();
    let err = DinoxDetector::new(cfg).err().unwrap();
    assert!(
        matches!(err, BackendError::Unavailable(ref m) if m.contains("DINOX_API_TOKEN")),
        "{err}"
    );
}

#[tokio::test]
async fn too_many_requests_on_create_waits_for_retry_after() {
    let create = vec![Reply::too_many_requests("0.3"), dinox::task_created()];
    let server = dinox::server(create, vec![dinox::success(vec![])]).await;
    DinoxDetector::new(config(&server))
        .unwrap()
        .detect(Arc::new(support::frame(16, 12)), &prompts())
        .await
        .unwrap();
    let creates = server.requests_to(dinox::CREATE_PATH);
    assert_eq!(creates.len(), 2);
    let gap = creates[1].at.duration_since(creates[0].at);
    assert!(
        gap >= Duration::from_millis(150),
        "waited {gap:?} despite Retry-After: 0.3 (capped at 0.2 s here)"
    );
}
