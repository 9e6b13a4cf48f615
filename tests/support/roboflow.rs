//! Replies of a Roboflow Inference server: SAM3 concept segmentation and Grounding DINO.

use serde_json::{json, Value};

use super::{FakeServer, Reply};

pub const SAM3_PATH: &str = "/sam3/concept_segment";
pub const GDINO_PATH: &str = "/grounding_dino/infer";

/// A server answering both routes.
pub async fn server(sam3: Vec<Reply>, gdino: Vec<Reply>) -> FakeServer {
    FakeServer::start(vec![(SAM3_PATH, sam3), (GDINO_PATH, gdino)]).await
}

/// One SAM3 prediction: a COCO RLE mask and its confidence.
pub fn sam3_prediction(rle: Value, confidence: f64) -> Value {
    json!({"masks": rle, "confidence": confidence})
}

/// A SAM3 answer: `(prompt_index, predictions)` per prompt.
pub fn sam3_answer(results: Vec<(usize, Vec<Value>)>) -> Reply {
    let results: Vec<Value> = results
        .into_iter()
        .map(|(i, p)| json!({"prompt_index": i, "echo": {"type": "text"}, "predictions": p}))
        .collect();
    Reply::Json(json!({"prompt_results": results, "time": 0.1}))
}

/// A Grounding DINO prediction: box centre, size, confidence and class.
pub fn gdino_prediction(centre: (f64, f64), size: (f64, f64), confidence: f64, class: &str, class_id: usize) -> Value {
    json!({
        "x": centre.0, "y": centre.1, "width": size.0, "height": size.1,
        "confidence": confidence, "class": class, "class_id": class_id,
        "detection_id": "fake",
    })
}

/// A Grounding DINO answer for an image of `width × height`.
pub fn gdino_answer(width: u32, height: u32, predictions: Vec<Value>) -> Reply {
    Reply::Json(json!({
        "inference_id": "fake",
        "time": 0.1,
        "image": {"width": width, "height": height},
        "predictions": predictions,
    }))
}
