//! The Roboflow Inference clients (SAM3 masks, Grounding DINO boxes) against
//! a fake server: requests as Roboflow Inference takes them, decoding, faults.

mod support;

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use seesay::backends::retry::RetryPolicy;
use seesay::backends::roboflow::{RoboflowConfig, RoboflowDetector, RoboflowModel};
use seesay::backends::{rle, BackendError, Detector};
use seesay::pipeline::Mask;
use serde_json::json;
use support::{roboflow, FakeServer, Reply};

fn config(server: &FakeServer, model: RoboflowModel) -> RoboflowConfig {
    let mut c = RoboflowConfig::new(model, Some(&server.base_url), 0.5, Duration::from_secs(5));
    c.retry = RetryPolicy {
        max_tries: 3,
        base_delay: Duration::from_millis(10),
        max_delay: Duration::from_millis(100),
    };
    c
}

fn prompts() -> Vec<String> {
    ["grass", "Person", "landing pad with H"].map(String::from).to_vec()
}

fn block(width: usize, height: usize, bbox: [f64; 4]) -> Mask {
    let mut m = Mask::empty(width, height);
    m.fill_box(bbox[0], bbox[1], bbox[2], bbox[3]);
    m
}

#[tokio::test]
async fn sam3_sends_one_prompt_entry_per_prompt_and_rle_format() {
    let server = roboflow::server(vec![roboflow::sam3_answer(vec![])], vec![]).await;
    let detector = RoboflowDetector::new(config(&server, RoboflowModel::Sam3)).unwrap();
    detector
        .detect(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    let sent = &server.requests_to(roboflow::SAM3_PATH)[0];
    assert_eq!(sent.method, "POST");
    assert!(sent.query_param("api_key").is_none(), "no key configured, none sent");
    let body = &sent.json;
    let fields: BTreeSet<&str> = body.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        fields,
        BTreeSet::from(["image", "prompts", "output_prob_thresh", "format"])
    );
    assert_eq!(
        body["prompts"],
        json!([
            {"type": "text", "text": "grass"},
            {"type": "text", "text": "Person"},
            {"type": "text", "text": "landing pad with H"},
        ])
    );
    assert_eq!(body["format"], "rle");
    assert_eq!(body["output_prob_thresh"], 0.5);
    assert_eq!(body["image"]["type"], "base64");
    let image = support::decode_base64_image(body["image"]["value"].as_str().unwrap());
    assert_eq!(image.to_rgb8(), support::frame(40, 30));
}

#[tokio::test]
async fn sam3_masks_map_back_to_their_prompt_by_index() {
    let person = block(40, 30, [5.0, 6.0, 12.0, 20.0]);
    let pad = block(40, 30, [20.0, 10.0, 30.0, 20.0]);
    let answer = roboflow::sam3_answer(vec![
        (1, vec![roboflow::sam3_prediction(rle::encode(&person), 0.91)]),
        (
            2,
            vec![
                roboflow::sam3_prediction(rle::encode(&pad), 0.8),
                roboflow::sam3_prediction(rle::encode(&pad), 0.2),
            ],
        ),
        (0, vec![]),
    ]);
    let server = roboflow::server(vec![answer], vec![]).await;
    let found = RoboflowDetector::new(config(&server, RoboflowModel::Sam3))
        .unwrap()
        .detect(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    assert_eq!(found.len(), 2, "the 0.2 prediction is below the threshold");
    assert_eq!(found[0].label, "person");
    assert!((found[0].score - 0.91).abs() < 1e-6);
    assert_eq!(found[0].bbox, [5.0, 6.0, 12.0, 20.0], "the box of the mask");
    assert_eq!(found[0].mask.as_ref(), Some(&person));
    assert_eq!(found[1].label, "landing pad with h");
}

#[tokio::test]
async fn sam3_reports_masks_that_do_not_decode_and_unknown_prompt_indices() {
    let answer = roboflow::sam3_answer(vec![
        (
            0,
            vec![roboflow::sam3_prediction(
                json!({"size": [30, 40], "counts": "04"}),
                0.9,
            )],
        ),
        (7, vec![]),
    ]);
    let server = roboflow::server(vec![answer], vec![]).await;
    let report = RoboflowDetector::new(config(&server, RoboflowModel::Sam3))
        .unwrap()
        .detect_reporting(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    assert!(report.detections.is_empty());
    assert_eq!(report.warnings.len(), 2, "{:?}", report.warnings);
}

#[tokio::test]
async fn the_api_key_goes_in_the_query_string() {
    let server = roboflow::server(vec![roboflow::sam3_answer(vec![])], vec![]).await;
    let mut cfg = config(&server, RoboflowModel::Sam3);
    cfg.api_key = Some("rf-key-123".into());
    let detector = RoboflowDetector::new(cfg).unwrap();
    detector
        .detect(Arc::new(support::frame(8, 8)), &prompts())
        .await
        .unwrap();
    let sent = &server.requests()[0];
    assert_eq!(sent.query_param("api_key").as_deref(), Some("rf-key-123"));
    assert!(!sent.json.to_string().contains("rf-key-123"));
    assert!(!detector.describe().contains("rf-key-123"));
}

#[tokio::test]
async fn gdino_sends_the_prompts_as_text_and_thresholds() {
    let server = roboflow::server(vec![], vec![roboflow::gdino_answer(40, 30, vec![])]).await;
    RoboflowDetector::new(config(&server, RoboflowModel::GroundingDino))
        .unwrap()
        .detect(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    let body = &server.requests_to(roboflow::GDINO_PATH)[0].json;
    let fields: BTreeSet<&str> = body.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        fields,
        BTreeSet::from(["image", "text", "box_threshold", "text_threshold"])
    );
    assert_eq!(body["text"], json!(["grass", "Person", "landing pad with H"]));
    assert_eq!(body["box_threshold"], 0.5);
    assert_eq!(body["image"]["type"], "base64");
}

#[tokio::test]
async fn gdino_centre_boxes_become_corner_boxes_without_masks() {
    let answer = roboflow::gdino_answer(
        40,
        30,
        vec![
            roboflow::gdino_prediction((10.0, 15.0), (8.0, 10.0), 0.8, "Person", 1),
            roboflow::gdino_prediction((30.0, 5.0), (4.0, 4.0), 0.7, "", 2),
            roboflow::gdino_prediction((1.0, 1.0), (2.0, 2.0), 0.3, "grass", 0),
        ],
    );
    let server = roboflow::server(vec![], vec![answer]).await;
    let found = RoboflowDetector::new(config(&server, RoboflowModel::GroundingDino))
        .unwrap()
        .detect(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    assert_eq!(found.len(), 2);
    assert_eq!(found[0].label, "person");
    assert_eq!(found[0].bbox, [6.0, 10.0, 14.0, 20.0]);
    assert!(found[0].mask.is_none());
    assert_eq!(
        found[1].label, "landing pad with h",
        "an empty class falls back to class_id"
    );
    assert_eq!(found[1].bbox, [28.0, 3.0, 32.0, 7.0]);
}

#[tokio::test]
async fn gdino_boxes_follow_the_size_the_server_saw() {
    let answer = roboflow::gdino_answer(
        20,
        15,
        vec![roboflow::gdino_prediction((5.0, 5.0), (4.0, 4.0), 0.9, "person", 1)],
    );
    let server = roboflow::server(vec![], vec![answer]).await;
    let found = RoboflowDetector::new(config(&server, RoboflowModel::GroundingDino))
        .unwrap()
        .detect(Arc::new(support::frame(40, 30)), &prompts())
        .await
        .unwrap();
    assert_eq!(found[0].bbox, [6.0, 6.0, 14.0, 14.0]);
}

#[tokio::test]
async fn server_errors_are_retried_then_reported() {
    let server = roboflow::server(vec![Reply::status(503)], vec![]).await;
    let err = RoboflowDetector::new(config(&server, RoboflowModel::Sam3))
        .unwrap()
        .detect(Arc::new(support::frame(8, 8)), &prompts())
        .await
        .unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, .. } if status == "503"),
        "{err}"
    );
    assert_eq!(server.requests().len(), 3);
}

#[tokio::test]
async fn a_server_error_then_an_answer_succeeds_with_a_warning() {
    let server = roboflow::server(vec![], vec![Reply::status(500), roboflow::gdino_answer(8, 8, vec![])]).await;
    let report = RoboflowDetector::new(config(&server, RoboflowModel::GroundingDino))
        .unwrap()
        .detect_reporting(Arc::new(support::frame(8, 8)), &prompts())
        .await
        .unwrap();
    assert!(report.detections.is_empty());
    assert!(report.warnings[0].contains("try 2"), "{:?}", report.warnings);
}

#[tokio::test]
async fn garbage_is_an_invalid_answer() {
    let server = roboflow::server(
        vec![Reply::Raw("[1, 2]".into())],
        vec![Reply::Raw("{\"time\": 1}".into())],
    )
    .await;
    for model in [RoboflowModel::Sam3, RoboflowModel::GroundingDino] {
        let err = RoboflowDetector::new(config(&server, model))
            .unwrap()
            .detect(Arc::new(support::frame(8, 8)), &prompts())
            .await
            .unwrap_err();
        assert!(matches!(err, BackendError::InvalidAnswer { .. }), "{err}");
    }
}

#[tokio::test]
async fn a_hanging_server_times_out_within_the_pass_timeout() {
    let server = roboflow::server(vec![Reply::Hang], vec![]).await;
    let mut cfg = config(&server, RoboflowModel::Sam3);
    cfg.timeout = Duration::from_millis(300);
    let err = RoboflowDetector::new(cfg)
        .unwrap()
        .detect(Arc::new(support::frame(8, 8)), &prompts())
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::Timeout { .. }), "{err}");
}
