//! `seesay serve` on its defaults picks its detector: the shipped YOLOX when
//! ONNX Runtime is found (said in `/readyz` and in each run's warnings, with
//! the prompts it cannot see), none when it is not (said at start with the
//! command that fetches it).

mod service_support;
mod support;

use std::time::Duration;

use seesay::eval::synth::generate_batch;
use seesay::pipeline::options::DepthConvention;
use serde_json::{json, Value};
use service_support::*;

fn codes(run: &Value) -> Vec<String> {
    run["result"]["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["code"].as_str().unwrap().to_string())
        .collect()
}

fn messages(run: &Value) -> String {
    run["result"]["warnings"].to_string()
}

#[tokio::test]
async fn with_onnx_runtime_the_defaults_detect_with_the_shipped_yolox() {
    if support::onnx::runtime_library().is_none() {
        return;
    }
    let server = Server::start(&[], &[("SEESAY_DETECTOR", "auto")]);
    let (status, ready) = get_json(&server, "/readyz").await;
    assert_eq!(status, 200);
    let detector = ready["backends"]["detector"].as_str().unwrap_or_default();
    assert!(
        detector.starts_with("YOLOX") && detector.contains("yolox_nano.onnx"),
        "{ready}"
    );
    assert_eq!(ready["default_method"], "detector+geometry");

    // The default prompts (VisDrone-10), no pad box: the tricycle and the pad are named.
    let batch = generate_batch(1, 1, 1280, 720, 5, DepthConvention::LargerIsNearer);
    let (status, _, run) = post_batch(&server, "?wait=60", &synthetic_parts(&batch, &json!({})), None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["result"]["method"], "detector+geometry");
    let found = codes(&run);
    assert!(found.contains(&"closed_vocabulary".into()), "{found:?}");
    let text = messages(&run);
    assert!(text.contains("yolox_nano.onnx"), "{text}");
    assert!(
        text.contains("'awning-tricycle' is not in the yolox vocabulary"),
        "{text}"
    );
    assert!(text.contains("no landing pad") && text.contains("pad_bbox"), "{text}");
    let coverage = &run["result"]["coverage"];
    assert_eq!(coverage["semantic"]["source"], "detector");
    let vocabulary = coverage["semantic"]["vocabulary"].as_array().unwrap();
    assert!(vocabulary.contains(&json!("person")) && !vocabulary.contains(&json!("awning-tricycle")));
    assert!(coverage["unseen"].to_string().contains("awning-tricycle"), "{coverage}");
    assert_eq!(run["result"]["pad"]["source"], "unknown");

    // A ball in view is a hazard of the detector's map.
    let options = json!({"prompts": ["ball"], "pad_bbox": batch.scene.pad_bbox});
    let (status, _, run) = post_batch(&server, "?wait=60", &synthetic_parts(&batch, &options), None).await;
    assert_eq!(status, 200, "{run}");
    assert!(
        !codes(&run).contains(&"outside_vocabulary".into()),
        "{}",
        messages(&run)
    );
    let id = run["id"].as_str().unwrap();
    let mask = client()
        .get(server.url(&format!("/v1/runs/{id}/artifacts/detector_mask")))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let mask = image::load_from_memory(&mask).unwrap().to_luma8();
    let ball_pixels = mask
        .pixels()
        .zip(batch.gt_unsafe.pixels())
        .filter(|(m, truth)| m[0] > 127 && truth[0] == 255)
        .count();
    assert!(ball_pixels > 100, "{ball_pixels} detected pixels on the ground truth");
}

#[tokio::test]
async fn without_onnx_runtime_the_defaults_run_without_a_detector_and_say_how_to_fetch_it() {
    let mut server = Server::start_logged(&[], &[("SEESAY_DETECTOR", "auto"), ("ORT_DYLIB_PATH", "")]);
    let (status, ready) = get_json(&server, "/readyz").await;
    assert_eq!(status, 200);
    assert!(ready["backends"]["detector"].is_null(), "{ready}");
    assert_eq!(ready["default_method"], "geometry");
    let batch = generate_batch(1, 1, 320, 180, 3, DepthConvention::LargerIsNearer);
    let (status, _, run) = post_batch(&server, "?wait=60", &synthetic_parts(&batch, &json!({})), None).await;
    assert_eq!(status, 200, "{run}");
    assert!(codes(&run).contains(&"semantic_unchecked".into()), "{}", messages(&run));
    let _ = wait_until_final(&server, run["id"].as_str().unwrap(), Duration::from_secs(5)).await;
    let log = server.stop_and_read_log();
    assert!(
        log.contains("tests/fetch-onnxruntime") && log.contains("ORT_DYLIB_PATH"),
        "{log}"
    );
}
