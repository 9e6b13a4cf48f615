//! The local YOLOX detector with the shipped model, through real ONNX
//! Runtime inference: boxes equal to Python's onnxruntime's (goldens made by
//! tests/fixtures/yolox/make_goldens.py on the same synthetic frames), the
//! closed vocabulary, tiling, and the start-up checks of other models.
//!
//! Needs the library: run `tests/fetch-onnxruntime` and set `ORT_DYLIB_PATH`
//! (each test skips without it, unless `SEESAY_REQUIRE_ORT=1`).

mod support;

use std::path::PathBuf;
use std::sync::Arc;

use clap::Parser;
use image::RgbImage;
use seesay::backends::yolox::decode::{iou, DEFAULT_NMS_IOU};
use seesay::backends::yolox::vocabulary::Vocabulary;
use seesay::backends::yolox::{YoloxConfig, YoloxDetector};
use seesay::backends::{BackendError, Detector};
use seesay::cpu::CpuPool;
use seesay::eval::synth::generate_batch;
use seesay::pipeline::hazards::Detection;
use seesay::pipeline::options::DepthConvention;
use serde_json::Value;
use support::onnx;

fn config(library: PathBuf, threshold: f32, tile: u32) -> YoloxConfig {
    YoloxConfig {
        model_path: None,
        classes_path: None,
        library: Some(library),
        threads: 1,
        threshold,
        nms_iou: DEFAULT_NMS_IOU,
        tile,
    }
}

fn shipped(threshold: f32, tile: u32) -> Option<YoloxDetector> {
    let library = onnx::runtime_library()?;
    Some(YoloxDetector::load(&config(library, threshold, tile), CpuPool::new(1)).unwrap())
}

/// The decision frame of synthetic scene `scene` of the set `seed`, as `seesay synth` writes it.
fn synthetic_frame(seed: u64, scene: usize, width: usize, height: usize) -> RgbImage {
    let batch = generate_batch(seed, scene, width, height, 5, DepthConvention::LargerIsNearer);
    batch.frames.into_iter().nth(4).unwrap()
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn all_classes() -> Vec<String> {
    let coco = Vocabulary::coco();
    (0..coco.len()).map(|c| coco.name(c).to_string()).collect()
}

#[test]
fn boxes_equal_python_onnxruntime_on_the_goldens() {
    let Some(library) = onnx::runtime_library() else { return };
    let goldens: Value = serde_json::from_str(include_str!("fixtures/yolox/goldens.json")).unwrap();
    assert_eq!(goldens["nms_iou"], DEFAULT_NMS_IOU);
    for case in goldens["cases"].as_array().unwrap() {
        let number = |key: &str| case[key].as_u64().unwrap() as usize;
        let frame = synthetic_frame(
            number("seed") as u64,
            number("scene"),
            number("width"),
            number("height"),
        );
        let name = format!("{}x{} of seed {}", number("width"), number("height"), number("seed"));
        assert_eq!(
            format!("{:016x}", fnv1a(frame.as_raw())),
            case["rgb_fnv1a"].as_str().unwrap(),
            "{name}: the synthetic frame is not the one the goldens were made on"
        );
        let threshold = case["threshold"].as_f64().unwrap() as f32;
        let detector = YoloxDetector::load(&config(library.clone(), threshold, 0), CpuPool::new(1)).unwrap();
        let report = detector.detect_blocking(&frame, &all_classes()).unwrap();
        let expected = case["detections"].as_array().unwrap();
        assert!(
            !expected.is_empty(),
            "{name}: a golden case without boxes checks nothing"
        );
        assert_eq!(
            report.detections.len(),
            expected.len(),
            "{name}: {:?}",
            report.detections
        );
        for (found, golden) in report.detections.iter().zip(expected) {
            assert_eq!(found.label, golden["class"].as_str().unwrap(), "{name}");
            let score = golden["score"].as_f64().unwrap();
            assert!(
                (found.score as f64 - score).abs() < 1e-6,
                "{name}: {found:?} vs {golden}"
            );
            for (a, b) in found.bbox.iter().zip(golden["bbox"].as_array().unwrap()) {
                assert!((a - b.as_f64().unwrap()).abs() < 1e-4, "{name}: {found:?} vs {golden}");
            }
        }
        assert!(report.unseen.is_empty());
    }
}

#[test]
fn the_ball_of_a_synthetic_yard_is_found_where_the_ground_truth_is_unsafe() {
    let Some(detector) = shipped(0.25, 0) else { return };
    let batch = generate_batch(1, 1, 1280, 720, 5, DepthConvention::LargerIsNearer);
    assert!(
        batch.scene.objects.iter().any(|o| o == "ball"),
        "{:?}",
        batch.scene.objects
    );
    let report = detector
        .detect_blocking(&batch.frames[4], &["ball".to_string(), "garden hose".into()])
        .unwrap();
    assert_eq!(report.detections.len(), 1, "{:?}", report.detections);
    let ball = &report.detections[0];
    assert_eq!(ball.label, "ball");
    let (cx, cy) = ((ball.bbox[0] + ball.bbox[2]) / 2.0, (ball.bbox[1] + ball.bbox[3]) / 2.0);
    assert_eq!(batch.gt_unsafe.get_pixel(cx as u32, cy as u32)[0], 255, "{ball:?}");
    assert_eq!(report.unseen, ["garden hose"]);
}

fn xywh_iou(bbox: &[f64; 4], truth: &[f64; 4]) -> f64 {
    iou(bbox, &[truth[0], truth[1], truth[0] + truth[2], truth[1] + truth[3]])
}

#[test]
fn a_standing_person_of_a_synthetic_yard_is_found_on_its_box() {
    let Some(detector) = shipped(0.25, 0) else { return };
    let batch = generate_batch(1, 1, 1280, 720, 5, DepthConvention::LargerIsNearer);
    assert_eq!(batch.scene.people.len(), 3, "{:?}", batch.scene.people);
    let report = detector
        .detect_blocking(&batch.frames[4], &["pedestrian".to_string()])
        .unwrap();
    assert!(!report.detections.is_empty());
    for person in &report.detections {
        assert_eq!(person.label, "pedestrian");
        let best = batch
            .scene
            .people
            .iter()
            .map(|truth| xywh_iou(&person.bbox, truth))
            .fold(0.0, f64::max);
        assert!(
            best >= 0.5,
            "{person:?} overlaps no person by IoU 0.5: {:?}",
            batch.scene.people
        );
    }
}

#[test]
fn tiles_find_what_the_whole_frame_finds_without_duplicates() {
    let Some(whole) = shipped(0.25, 0) else { return };
    let tiled = shipped(0.25, 416).unwrap();
    let frame = synthetic_frame(1, 1, 1920, 1080);
    let prompts = all_classes();
    let plain = whole.detect_blocking(&frame, &prompts).unwrap().detections;
    let merged = tiled.detect_blocking(&frame, &prompts).unwrap().detections;
    assert!(!plain.is_empty());
    for d in &plain {
        assert!(
            merged.iter().any(|m| m.label == d.label && iou(&m.bbox, &d.bbox) > 0.3),
            "{d:?} lost in tiling: {merged:?}"
        );
    }
    let same_object = |a: &Detection, b: &Detection| a.label == b.label && iou(&a.bbox, &b.bbox) > DEFAULT_NMS_IOU;
    for (i, a) in merged.iter().enumerate() {
        assert!(
            !merged[i + 1..].iter().any(|b| same_object(a, b)),
            "{a:?} twice: {merged:?}"
        );
    }
}

#[tokio::test]
async fn the_detector_trait_runs_it_on_the_cpu_workers() {
    let Some(detector) = shipped(0.25, 0) else { return };
    let detector: Arc<dyn Detector> = Arc::new(detector);
    let frame = Arc::new(synthetic_frame(1, 1, 1280, 720));
    let report = detector
        .detect_reporting(frame, &["sports ball".to_string(), "landing pad with H".into()])
        .await
        .unwrap();
    assert_eq!(report.detections.len(), 1);
    assert_eq!(report.unseen, ["landing pad with H"]);
    assert_eq!(detector.closed_vocabulary().as_deref(), Some("yolox"));
    let description = detector.describe();
    assert!(
        description.contains("yolox_nano.onnx") && description.contains("80 COCO classes"),
        "{description}"
    );
}

fn unavailable(result: Result<YoloxDetector, BackendError>) -> String {
    match result {
        Err(BackendError::Unavailable(message)) => message,
        Err(other) => panic!("expected Unavailable, got {other}"),
        Ok(_) => panic!("expected an error"),
    }
}

#[test]
fn a_model_of_another_shape_is_a_start_up_error_naming_what_it_has() {
    let Some(library) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("depth.onnx");
    std::fs::write(&model, onnx::mean_depth_model()).unwrap();
    let message = unavailable(YoloxDetector::load(
        &YoloxConfig {
            model_path: Some(model),
            ..config(library, 0.25, 0)
        },
        CpuPool::new(1),
    ));
    assert!(
        message.contains("depth.onnx") && message.contains("[1, 3, ?, ?]") && message.contains("expected"),
        "{message}"
    );
}

#[test]
fn a_class_list_of_another_length_is_a_start_up_error() {
    let Some(library) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let classes = dir.path().join("voc.txt");
    std::fs::write(&classes, "person\ncar\nbicycle\n").unwrap();
    let message = unavailable(YoloxDetector::load(
        &YoloxConfig {
            classes_path: Some(classes),
            ..config(library.clone(), 0.25, 0)
        },
        CpuPool::new(1),
    ));
    assert!(
        message.contains("80 class scores") && message.contains("3 names"),
        "{message}"
    );
    let missing = unavailable(YoloxDetector::load(
        &YoloxConfig {
            model_path: Some(dir.path().join("absent.onnx")),
            ..config(library, 0.25, 0)
        },
        CpuPool::new(1),
    ));
    assert!(
        missing.contains("absent.onnx") && missing.contains("does not exist"),
        "{missing}"
    );
}

#[test]
fn an_export_of_another_input_size_and_class_list_decodes_through_inference() {
    let Some(library) = onnx::runtime_library() else { return };
    // A 64×64 input has 8² + 4² + 2² = 84 rows; two classes make 7 columns.
    let mut values = vec![0f32; 84 * 7];
    // Row 9: stride 8, cell (1, 1): centre (12, 10), 8 × 16 input pixels, class 1 at 0.8.
    values[9 * 7..10 * 7].copy_from_slice(&[0.5, 0.25, 0.0, 2f32.ln(), 1.0, 0.1, 0.8]);
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("yolox_tiny_64.onnx");
    std::fs::write(&model, onnx::constant_yolox_model(64, 64, 84, 7, &values)).unwrap();
    let classes = dir.path().join("classes.txt");
    std::fs::write(&classes, "garden hose\nsports ball\n").unwrap();
    let detector = YoloxDetector::load(
        &YoloxConfig {
            model_path: Some(model),
            classes_path: Some(classes),
            ..config(library, 0.25, 0)
        },
        CpuPool::new(1),
    )
    .unwrap();
    assert_eq!(detector.input_size(), (64, 64));
    let description = detector.describe();
    assert!(
        description.contains("64×64") && description.contains("2 classes"),
        "{description}"
    );
    // A 128×128 frame is halved into the input: boxes come back doubled.
    let frame = RgbImage::new(128, 128);
    let report = detector
        .detect_blocking(&frame, &["ball".to_string(), "hose".into(), "person".into()])
        .unwrap();
    assert_eq!(report.detections.len(), 1, "{:?}", report.detections);
    let ball = &report.detections[0];
    assert_eq!(ball.label, "ball");
    assert!((ball.score - 0.8).abs() < 1e-6);
    for (a, b) in ball.bbox.iter().zip([16.0, 4.0, 32.0, 36.0]) {
        assert!((a - b).abs() < 1e-4, "{:?}", ball.bbox);
    }
    // "hose" is not "garden hose"; this class list has no person.
    assert_eq!(report.unseen, ["hose", "person"]);
}

#[derive(Parser)]
struct Flags {
    #[command(flatten)]
    backends: seesay::config::BackendArgs,
}

fn build(flags: &[&str]) -> seesay::backends::Backends {
    let mut argv = vec!["seesay"];
    argv.extend_from_slice(flags);
    let flags = Flags::try_parse_from(argv).unwrap();
    seesay::backends::build(&flags.backends, &CpuPool::new(1)).unwrap()
}

/// (Without ONNX Runtime the default is no detector: tests/service_detector.rs starts a
/// server without it, as a fresh process must be.)
#[test]
fn the_default_detector_is_yolox_when_onnx_runtime_is_found() {
    let Some(library) = onnx::runtime_library() else { return };
    let found = build(&["--ort-lib", library.to_str().unwrap()]);
    let description = found.detector.expect("auto loads the local detector").describe();
    assert!(description.starts_with("YOLOX"), "{description}");
}

#[test]
fn detector_model_flags_belong_to_yolox() {
    let argv = ["seesay", "--detector", "none", "--detector-model", "x.onnx"];
    let flags = Flags::try_parse_from(argv).unwrap();
    let error = seesay::backends::build(&flags.backends, &CpuPool::new(1))
        .err()
        .unwrap();
    assert!(error.to_string().contains("--detector yolox"), "{error}");
}
