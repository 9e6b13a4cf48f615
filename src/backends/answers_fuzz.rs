//! Property tests of every reader of an upstream's answer (DINO-X, Roboflow SAM3 and
//! Grounding DINO, OpenAI-compatible VLMs): whatever JSON comes back, no panic, no
//! detection outside the frame, and no more masks, warnings or text than the bounds in
//! [`super::detections`] and [`super::openai`].

use std::sync::LazyLock;
use std::time::Duration;

use proptest::prelude::*;
use serde_json::{json, Map, Value};

use super::detections::{self, SentImage, MAX_MASKS, MAX_OBJECT_WARNINGS};
use super::roboflow::{RoboflowConfig, RoboflowDetector, RoboflowModel};
use super::{dinox, openai, DetectionReport};

/// The keys the real protocols use, so random answers reach past the first lookup.
const KEYS: &[&str] = &[
    "objects",
    "category",
    "score",
    "bbox",
    "mask",
    "size",
    "counts",
    "prompt_results",
    "prompt_index",
    "predictions",
    "confidence",
    "masks",
    "class",
    "class_id",
    "x",
    "y",
    "width",
    "height",
    "image",
    "choices",
    "message",
    "content",
    "refusal",
    "finish_reason",
    "landing_pad_safe",
    "reasoning",
    "future_prediction",
    "updated_prompt_list",
    "ranked",
    "index",
    "reason",
    "boxes",
    "label",
    "xmin",
    "ymin",
    "xmax",
    "ymax",
];

const FRAME: (u32, u32) = (64, 48);

fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        (-1.0e3f64..1.0e3).prop_map(Value::from),
        any::<f64>().prop_map(|f| serde_json::Number::from_f64(f).map_or(Value::Null, Value::Number)),
        (0u64..80).prop_map(Value::from),
    ]
}

/// Any JSON, its object keys mostly the protocols' own.
fn any_json() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        number(),
        "[0-9a-zA-Z_ .\\[\\]`]{0,12}".prop_map(Value::String),
    ];
    leaf.prop_recursive(5, 96, 8, |inner| {
        let key = prop_oneof![4 => proptest::sample::select(KEYS).prop_map(str::to_string), 1 => "[a-z]{1,6}"];
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
            proptest::collection::vec((key, inner), 0..8)
                .prop_map(|pairs| Value::Object(pairs.into_iter().collect::<Map<_, _>>())),
        ]
    })
}

/// An RLE object, right or wrong: sizes around the frame's, counts of any kind.
fn rle() -> impl Strategy<Value = Value> {
    (
        0u64..100,
        0u64..100,
        prop_oneof![
            "[0-o]{0,16}".prop_map(Value::String),
            proptest::collection::vec(-2i64..3000, 0..12).prop_map(|c| json!(c)),
        ],
    )
        .prop_map(|(h, w, counts)| json!({"size": [h, w], "counts": counts}))
}

fn dinox_object() -> impl Strategy<Value = Value> {
    (
        "[a-z ]{0,8}",
        proptest::option::of(number()),
        proptest::collection::vec(number(), 0..6),
        proptest::option::of(rle()),
    )
        .prop_map(|(category, score, bbox, mask)| {
            let mut object = json!({"category": category, "bbox": bbox});
            if let Some(score) = score {
                object["score"] = score;
            }
            if let Some(mask) = mask {
                object["mask"] = mask;
            }
            object
        })
}

fn sent() -> SentImage {
    SentImage {
        png: Vec::new(),
        width: FRAME.0 / 2,
        height: FRAME.1 / 2,
        scale_x: 2.0,
        scale_y: 2.0,
    }
}

/// A detector of `model` (built once: its HTTP client is slow to make, and unused).
fn roboflow(model: RoboflowModel) -> &'static RoboflowDetector {
    static DETECTORS: LazyLock<[RoboflowDetector; 2]> = LazyLock::new(|| {
        [RoboflowModel::Sam3, RoboflowModel::GroundingDino].map(|model| {
            RoboflowDetector::new(RoboflowConfig::new(
                model,
                Some("http://127.0.0.1:9"),
                0.3,
                Duration::from_secs(1),
            ))
            .unwrap()
        })
    });
    &DETECTORS[usize::from(model == RoboflowModel::GroundingDino)]
}

/// What every detector answer must keep to, whatever it held.
fn within_bounds(report: &DetectionReport) -> Result<(), TestCaseError> {
    let (w, h) = (FRAME.0 as f64, FRAME.1 as f64);
    prop_assert!(report.detections.iter().filter(|d| d.mask.is_some()).count() <= MAX_MASKS);
    prop_assert!(
        report.warnings.len() <= MAX_OBJECT_WARNINGS + 2,
        "{:?}",
        report.warnings
    );
    for d in &report.detections {
        let [x0, y0, x1, y1] = d.bbox;
        prop_assert!(
            0.0 <= x0 && x0 < x1 && x1 <= w && 0.0 <= y0 && y0 < y1 && y1 <= h,
            "{:?}",
            d.bbox
        );
        if let Some(mask) = &d.mask {
            prop_assert_eq!((mask.width(), mask.height()), (FRAME.0 as usize, FRAME.1 as usize));
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn dinox_results_of_any_shape_decode_within_bounds(result in any_json()) {
        if let Ok(report) = dinox::decode_objects(&result, &sent(), FRAME.0, FRAME.1, 0.3) {
            within_bounds(&report)?;
        }
    }

    #[test]
    fn dinox_objects_of_any_content_decode_within_bounds(objects in proptest::collection::vec(dinox_object(), 0..40)) {
        let report = dinox::decode_objects(&json!({"objects": objects}), &sent(), FRAME.0, FRAME.1, 0.3).unwrap();
        within_bounds(&report)?;
    }

    #[test]
    fn roboflow_answers_of_any_shape_decode_within_bounds(answer in any_json(), masks in proptest::collection::vec(rle(), 0..6)) {
        let prompts = ["person".to_string(), "car".to_string()];
        let sam3 = roboflow(RoboflowModel::Sam3);
        if let Ok(report) = sam3.decode_sam3(&answer, &prompts, FRAME.0, FRAME.1) {
            within_bounds(&report)?;
        }
        let shaped = json!({"prompt_results": [{"prompt_index": 0, "predictions": [{"confidence": 0.9, "masks": masks}]}]});
        within_bounds(&sam3.decode_sam3(&shaped, &prompts, FRAME.0, FRAME.1).unwrap())?;
        let gdino = roboflow(RoboflowModel::GroundingDino);
        if let Ok(report) = gdino.decode_gdino(&answer, &prompts, &sent(), FRAME.0, FRAME.1) {
            within_bounds(&report)?;
        }
    }

    #[test]
    fn completions_of_any_body_parse_or_fail_cleanly(body in "\\PC{0,64}", content in any_json()) {
        let _ = openai::parse_completion("VLM", &body);
        let wrapped = json!({"choices": [{"message": {"content": content.to_string()}, "finish_reason": "stop"}]});
        if let Ok(object) = openai::parse_completion("VLM", &wrapped.to_string()) {
            prop_assert!(object.is_object());
        }
    }

    #[test]
    fn agent_answers_of_any_shape_read_within_bounds(content in any_json()) {
        if let Ok(pad) = openai::pad_assessment_from(content.clone()) {
            prop_assert!(pad.reasoning.chars().count() <= openai::MAX_REASON_CHARS + 1);
            prop_assert!(pad.updated_prompt_list.len() <= crate::pipeline::options::MAX_PROMPTS);
        }
        if let Ok(ranked) = openai::ranking_from(content.clone(), &[0, 3, 7]) {
            prop_assert!(ranked.len() <= 3);
            prop_assert!(ranked.iter().all(|(i, _)| [0, 3, 7].contains(i)));
        }
        if let Ok((boxes, _)) = openai::unsafe_boxes_from(content, 64.0, 48.0) {
            for b in boxes {
                let [x0, y0, x1, y1] = b.bbox;
                prop_assert!(0.0 <= x0 && x0 <= x1 && x1 <= 64.0 && 0.0 <= y0 && y0 <= y1 && y1 <= 48.0);
            }
        }
    }
}

#[test]
fn an_answer_of_thousands_of_masked_objects_keeps_to_the_bounds() {
    let (w, h) = FRAME;
    let full = json!({"size": [h, w], "counts": [0, w * h]});
    let objects: Vec<Value> = (0..5_000)
        .map(|i| json!({"category": "person", "score": 0.9, "bbox": [i % 30, 1, 31, 20], "mask": full}))
        .chain((0..100).map(|_| json!({"score": 0.9})))
        .collect();
    let report = dinox::decode_objects(&json!({"objects": objects}), &sent(), w, h, 0.3).unwrap();
    assert_eq!(report.detections.len(), 5_000, "every object keeps its box");
    assert_eq!(report.detections.iter().filter(|d| d.mask.is_some()).count(), MAX_MASKS);
    let said = report.warnings.join("\n");
    assert_eq!(report.warnings.len(), MAX_OBJECT_WARNINGS + 2, "{said}");
    assert!(said.contains("92 more objects had problems like these"), "{said}");
    assert!(
        said.contains("4968 masks beyond the 32 a detection pass keeps were taken as their boxes"),
        "{said}"
    );

    // SAM3 gives masks only: past the 32 kept, each is the box of its runs.
    let sam3 = roboflow(RoboflowModel::Sam3);
    let corner = json!({"size": [h / 2, w / 2], "counts": [0, (w / 2) * (h / 4), (w / 2) * (h / 4)]});
    let masks = vec![corner; 1_000];
    let answer = json!({"prompt_results": [{"prompt_index": 0, "predictions": [{"confidence": 0.9, "masks": masks}]}]});
    let report = sam3.decode_sam3(&answer, &["person".to_string()], w, h).unwrap();
    assert_eq!(report.detections.len(), 1_000);
    assert_eq!(report.detections.iter().filter(|d| d.mask.is_some()).count(), MAX_MASKS);
    // Column-major, the set run is the first half of a (w/2)×(h/2) mask's columns: the
    // left half of the frame, once scaled.
    let left = [0.0, 0.0, w as f64 / 2.0, h as f64];
    assert!(
        report.detections.iter().all(|d| d.bbox == left),
        "{:?}",
        report.detections[40].bbox
    );
    assert!(
        report.warnings.iter().any(|w| w.contains("968 masks beyond the 32")),
        "{:?}",
        report.warnings
    );
}

#[test]
fn a_mask_far_larger_than_the_frame_is_not_read() {
    let (w, h) = FRAME;
    let limit = detections::max_mask_pixels(w, h);
    let side = (limit as f64).sqrt() as u64 + 2;
    let objects = json!({"objects": [{"category": "car", "score": 0.9, "bbox": [0, 0, 10, 10],
        "mask": {"size": [side, side], "counts": [0, side * side]}}]});
    let report = dinox::decode_objects(&objects, &sent(), w, h, 0.3).unwrap();
    assert_eq!(report.detections.len(), 1, "its box is used");
    assert!(report.detections[0].mask.is_none());
    assert!(report.warnings[0].contains("larger than"), "{:?}", report.warnings);
}
