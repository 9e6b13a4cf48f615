//! The DINO-X cloud API, v2 (docs/backends.md): create a detection task, poll
//! its status, decode boxes and COCO RLE masks.
//!
//! One pass is one task with every prompt joined by `.`. The whole pass
//! (encoding, create with its retries, polling) stays within `timeout`.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use image::RgbImage;
use serde_json::{json, Value};
use tokio::time::Instant;

use super::detections::{self, SentImage};
use super::retry::{self, Attempt, RetryPolicy};
use super::{images, rle, BackendError, DetectionReport, Detector};
use crate::pipeline::hazards::Detection;
use crate::secret::Secret;

/// The DINO-X cloud.
pub const DEFAULT_BASE_URL: &str = "https://api.deepdataspace.com";
/// The API code that asks the client to try again.
pub const RETRY_CODE: i64 = 202_001;
/// The reference SDK shrinks images to this long edge; boxes and masks are scaled back.
pub const MAX_IMAGE_EDGE: u32 = 1536;

/// Which model a task runs; both share the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DinoxModel {
    /// `DINO-X-1.0` on `/v2/task/dinox/detection`.
    DinoX,
    /// `GroundingDino-1.6-Pro` on `/v2/task/grounding_dino/detection`.
    GroundingDinoPro,
}

impl DinoxModel {
    fn name(self) -> &'static str {
        match self {
            DinoxModel::DinoX => "DINO-X-1.0",
            DinoxModel::GroundingDinoPro => "GroundingDino-1.6-Pro",
        }
    }

    fn path(self) -> &'static str {
        match self {
            DinoxModel::DinoX => "/v2/task/dinox/detection",
            DinoxModel::GroundingDinoPro => "/v2/task/grounding_dino/detection",
        }
    }
}

/// How to reach and drive the DINO-X API.
#[derive(Debug, Clone)]
pub struct DinoxConfig {
    pub base_url: String,
    /// Sent as the `Token` header.
    pub token: Secret,
    pub model: DinoxModel,
    /// `bbox_threshold` sent; objects scoring below it are dropped here too.
    pub bbox_threshold: f32,
    pub iou_threshold: f32,
    /// The whole pass, polling included.
    pub timeout: Duration,
    /// The wait between status polls.
    pub poll_interval: Duration,
    /// Long edge of the image sent (0: never shrink).
    pub max_image_edge: u32,
    /// Retries of the create call (retry code, 429, 5xx, timeouts).
    pub retry: RetryPolicy,
}

impl DinoxConfig {
    /// DINO-X-1.0 at `base_url` (default: the cloud) with the reference SDK's settings.
    pub fn new(base_url: Option<&str>, token: &str, bbox_threshold: f32, timeout: Duration) -> Self {
        Self {
            base_url: base_url.unwrap_or(DEFAULT_BASE_URL).trim_end_matches('/').to_string(),
            token: Secret::new(token),
            model: DinoxModel::DinoX,
            bbox_threshold,
            iou_threshold: 0.8,
            timeout,
            poll_interval: Duration::from_millis(500),
            max_image_edge: MAX_IMAGE_EDGE,
            retry: RetryPolicy::default(),
        }
    }
}

/// A DINO-X detector.
pub struct DinoxDetector {
    config: DinoxConfig,
    client: reqwest::Client,
}

const SERVICE: &str = "DINO-X";

impl DinoxDetector {
    pub fn new(config: DinoxConfig) -> Result<Self, BackendError> {
        if config.token.expose().trim().is_empty() {
            return Err(BackendError::Unavailable(
                "the DINO-X detector needs an API token: set DINOX_API_TOKEN".into(),
            ));
        }
        let client = reqwest::Client::builder()
            .build()
            .map_err(|e| BackendError::Unavailable(format!("cannot build the DINO-X HTTP client: {e}")))?;
        Ok(Self { config, client })
    }

    fn timeout_error(&self) -> BackendError {
        BackendError::Timeout {
            service: SERVICE.into(),
            seconds: self.config.timeout.as_secs_f64(),
        }
    }

    /// Time left before `deadline`, or the timeout error when none is.
    fn remaining(&self, deadline: Instant) -> Result<Duration, BackendError> {
        deadline
            .checked_duration_since(Instant::now())
            .filter(|d| !d.is_zero())
            .ok_or_else(|| self.timeout_error())
    }

    async fn create_once(&self, body: &Value, idempotency_key: &str, deadline: Instant) -> Attempt<String> {
        let left = match self.remaining(deadline) {
            Ok(d) => d,
            Err(e) => return Attempt::Fail(e),
        };
        let url = format!("{}{}", self.config.base_url, self.config.model.path());
        let sent = self
            .client
            .post(url)
            .timeout(left)
            .header("Token", self.config.token.expose())
            .header("Idempotency-Key", idempotency_key)
            .json(body)
            .send()
            .await;
        let (status, retry_after, answer) = match read(sent, left).await {
            Ok(x) => x,
            Err(error) => {
                return Attempt::Retry {
                    error,
                    retry_after: None,
                }
            }
        };
        if !status.is_success() {
            let error = upstream(status.as_u16().to_string(), message_of(&answer));
            return if retry::is_transient(status) {
                Attempt::Retry { error, retry_after }
            } else {
                Attempt::Fail(error)
            };
        }
        let answer = match json_of(&answer) {
            Ok(v) => v,
            Err(e) => return Attempt::Fail(e),
        };
        match answer.get("code").and_then(Value::as_i64) {
            Some(0) => match answer.pointer("/data/task_uuid").and_then(Value::as_str) {
                Some(uuid) if !uuid.is_empty() => Attempt::Done(uuid.to_string()),
                _ => Attempt::Fail(invalid("the task was created without a task_uuid")),
            },
            Some(RETRY_CODE) => Attempt::Retry {
                error: upstream(format!("code {RETRY_CODE}"), message_of(&answer.to_string())),
                retry_after,
            },
            Some(code) => Attempt::Fail(upstream(format!("code {code}"), message_of(&answer.to_string()))),
            None => Attempt::Fail(invalid("the answer has no code")),
        }
    }

    /// Polls until the task succeeds or fails, or the deadline passes.
    async fn poll(&self, task_uuid: &str, deadline: Instant) -> Result<Value, BackendError> {
        let url = format!("{}/v2/task_status/{task_uuid}", self.config.base_url);
        loop {
            let left = self.remaining(deadline)?;
            tokio::time::sleep(self.config.poll_interval.min(left)).await;
            let left = self.remaining(deadline)?;
            let sent = self
                .client
                .get(&url)
                .timeout(left)
                .header("Token", self.config.token.expose())
                .send()
                .await;
            let (status, answer) = match read(sent, left).await {
                Ok((status, _, answer)) => (status, answer),
                // A lost poll is not a lost task: poll again until the deadline.
                Err(error) => {
                    tracing::debug!(%error, "DINO-X poll failed; polling again");
                    continue;
                }
            };
            if retry::is_transient(status) {
                tracing::debug!(status = status.as_u16(), "DINO-X poll answered an error; polling again");
                continue;
            }
            if !status.is_success() {
                return Err(upstream(status.as_u16().to_string(), message_of(&answer)));
            }
            let answer = json_of(&answer)?;
            match answer.get("code").and_then(Value::as_i64) {
                Some(0) => {}
                Some(RETRY_CODE) => continue,
                Some(code) => return Err(upstream(format!("code {code}"), message_of(&answer.to_string()))),
                None => return Err(invalid("the status answer has no code")),
            }
            match answer.pointer("/data/status").and_then(Value::as_str) {
                Some("success") => return Ok(answer["data"]["result"].clone()),
                Some("failed") => {
                    let error = answer
                        .pointer("/data/error")
                        .and_then(Value::as_str)
                        .filter(|e| !e.trim().is_empty())
                        .unwrap_or("the task failed without a message");
                    return Err(upstream("failed".into(), retry::excerpt(error, 300)));
                }
                Some("waiting") | Some("running") => {}
                Some(other) => return Err(invalid(&format!("unknown task status {other:?}"))),
                None => return Err(invalid("the status answer has no data.status")),
            }
        }
    }
}

async fn read(
    sent: Result<reqwest::Response, reqwest::Error>,
    timeout: Duration,
) -> Result<(reqwest::StatusCode, Option<Duration>, String), BackendError> {
    let response = sent.map_err(|e| retry::transport_error(SERVICE, timeout, e))?;
    let status = response.status();
    let retry_after = retry::retry_after(response.headers());
    let text = response
        .text()
        .await
        .map_err(|e| retry::transport_error(SERVICE, timeout, e))?;
    Ok((status, retry_after, text))
}

fn upstream(status: String, message: String) -> BackendError {
    BackendError::Upstream {
        service: SERVICE.into(),
        status,
        message,
    }
}

fn invalid(message: &str) -> BackendError {
    BackendError::InvalidAnswer {
        service: SERVICE.into(),
        message: message.into(),
    }
}

fn json_of(text: &str) -> Result<Value, BackendError> {
    serde_json::from_str(text).map_err(|_| invalid(&format!("the answer is not JSON: {}", retry::excerpt(text, 120))))
}

/// The `msg` of an API answer, or an excerpt of the body.
fn message_of(text: &str) -> String {
    serde_json::from_str::<Value>(text)
        .ok()
        .and_then(|v| v.get("msg").and_then(Value::as_str).map(str::to_string))
        .map(|m| retry::excerpt(&m, 300))
        .unwrap_or_else(|| retry::excerpt(text.trim(), 300))
}

/// The create body DINO-X's v2 API takes.
pub fn create_body(
    model: DinoxModel,
    image_data_url: &str,
    prompt_text: &str,
    bbox_threshold: f32,
    iou_threshold: f32,
) -> Value {
    json!({
        "model": model.name(),
        "image": image_data_url,
        "prompt": {"type": "text", "text": prompt_text},
        "targets": ["bbox", "mask"],
        "bbox_threshold": bbox_threshold,
        "iou_threshold": iou_threshold,
        "mask_format": "coco_rle",
    })
}

/// Categories joined by `.` (dots inside a prompt would split it: they become spaces).
pub fn prompt_text(prompts: &[String]) -> String {
    prompts
        .iter()
        .map(|p| p.replace('.', " ").split_whitespace().collect::<Vec<_>>().join(" "))
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join(".")
}

/// A task's `result.objects` as detections in frame pixels, with warnings.
pub fn decode_objects(
    result: &Value,
    sent: &SentImage,
    frame_width: u32,
    frame_height: u32,
    threshold: f32,
) -> Result<DetectionReport, BackendError> {
    let objects = result
        .get("objects")
        .and_then(Value::as_array)
        .ok_or_else(|| invalid("the result has no objects list"))?;
    let mut gathered = detections::Gathered::default();
    let max_mask_pixels = detections::max_mask_pixels(frame_width, frame_height);
    for (i, object) in objects.iter().enumerate() {
        let Some(category) = object.get("category").and_then(Value::as_str) else {
            gathered.warn(format!("{SERVICE}: object {i} has no category; skipped"));
            continue;
        };
        let label = detections::label(category);
        let score = object.get("score").and_then(Value::as_f64).unwrap_or(1.0) as f32;
        if score < threshold {
            continue;
        }
        let bbox = object
            .get("bbox")
            .and_then(Value::as_array)
            .filter(|b| b.len() == 4)
            .and_then(|b| {
                let v: Vec<f64> = b.iter().filter_map(Value::as_f64).collect();
                (v.len() == 4).then(|| [v[0], v[1], v[2], v[3]])
            })
            .and_then(|b| detections::frame_box(b, sent.scale_x, sent.scale_y, frame_width, frame_height));
        let Some(bbox) = bbox else {
            gathered.warn(format!("{SERVICE}: object {i} ({label:?}) has no usable bbox; skipped"));
            continue;
        };
        let mask = match object.get("mask") {
            None | Some(Value::Null) => None,
            Some(_) if !gathered.has_room_for_a_mask() => None,
            Some(rle_object) => match rle::decode(rle_object, max_mask_pixels) {
                Ok(mask) => Some(detections::resize_mask(
                    &mask,
                    frame_width as usize,
                    frame_height as usize,
                )),
                Err(e) => {
                    gathered.warn(format!(
                        "{SERVICE}: the mask of {label:?} (object {i}) does not decode ({e}); its box is used"
                    ));
                    None
                }
            },
        };
        gathered.push(Detection {
            label,
            score,
            bbox,
            mask,
        });
    }
    Ok(gathered.finish(SERVICE))
}

#[async_trait]
impl Detector for DinoxDetector {
    fn describe(&self) -> String {
        format!("{SERVICE} ({}) at {}", self.config.model.name(), self.config.base_url)
    }

    async fn detect(&self, frame: Arc<RgbImage>, prompts: &[String]) -> Result<Vec<Detection>, BackendError> {
        Ok(self.detect_reporting(frame, prompts).await?.into_logged(SERVICE))
    }

    async fn detect_reporting(
        &self,
        frame: Arc<RgbImage>,
        prompts: &[String],
    ) -> Result<DetectionReport, BackendError> {
        let deadline = Instant::now() + self.config.timeout;
        let text = prompt_text(&detections::clean_prompts(prompts));
        if text.is_empty() {
            return Ok(DetectionReport::default());
        }
        let (frame_width, frame_height) = frame.dimensions();
        let sent = detections::prepare_image(frame, self.config.max_image_edge).await?;
        let body = create_body(
            self.config.model,
            &images::data_url("image/png", &sent.png),
            &text,
            self.config.bbox_threshold,
            self.config.iou_threshold,
        );
        // One key for the pass: a create retried after a timeout must not start a second task.
        let idempotency_key = uuid::Uuid::new_v4().to_string();
        let created = retry::retry(&self.config.retry, Some(deadline), |_| {
            self.create_once(&body, &idempotency_key, deadline)
        })
        .await;
        let task_uuid = created.result?;
        let mut warnings = Vec::new();
        if created.tries > 1 {
            warnings.push(format!("{SERVICE}: the task was created on try {}", created.tries));
        }
        let result = self.poll(&task_uuid, deadline).await?;
        let mut report = decode_objects(&result, &sent, frame_width, frame_height, self.config.bbox_threshold)?;
        warnings.append(&mut report.warnings);
        report.warnings = warnings;
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Mask;

    fn sent(scale: f64) -> SentImage {
        SentImage {
            png: Vec::new(),
            width: 10,
            height: 10,
            scale_x: scale,
            scale_y: scale,
        }
    }

    #[test]
    fn prompts_are_joined_with_dots_and_lose_their_own() {
        let p = ["person", "car", "landing pad with H", "st. john's sign"].map(String::from);
        assert_eq!(prompt_text(&p), "person.car.landing pad with H.st john's sign");
    }

    #[test]
    fn the_create_body_asks_for_boxes_and_coco_rle_masks() {
        let body = create_body(DinoxModel::DinoX, "data:image/png;base64,AA", "a.b", 0.25, 0.8);
        assert_eq!(body["model"], "DINO-X-1.0");
        assert_eq!(body["targets"], json!(["bbox", "mask"]));
        assert_eq!(body["mask_format"], "coco_rle");
        assert_eq!(body["prompt"], json!({"type": "text", "text": "a.b"}));
    }

    #[test]
    fn objects_scale_back_to_the_frame() {
        let mut mask = Mask::empty(10, 10);
        mask.fill_box(0.0, 0.0, 5.0, 5.0);
        let result = json!({"objects": [
            {"category": " Person ", "score": 0.9, "bbox": [0, 0, 5, 5], "mask": rle::encode(&mask)},
        ]});
        let report = decode_objects(&result, &sent(2.0), 20, 20, 0.25).unwrap();
        let d = &report.detections[0];
        assert_eq!(d.label, "person");
        assert_eq!(d.bbox, [0.0, 0.0, 10.0, 10.0]);
        let m = d.mask.as_ref().unwrap();
        assert_eq!((m.width(), m.height(), m.count()), (20, 20, 100));
    }

    #[test]
    fn an_undecodable_mask_keeps_the_box_and_warns() {
        let result = json!({"objects": [
            {"category": "car", "score": 0.9, "bbox": [1, 1, 4, 4], "mask": {"size": [10, 10], "counts": "231O3"}},
        ]});
        let report = decode_objects(&result, &sent(1.0), 10, 10, 0.25).unwrap();
        assert_eq!(report.detections.len(), 1);
        assert!(report.detections[0].mask.is_none());
        assert!(report.warnings[0].contains("does not decode"), "{:?}", report.warnings);
    }

    #[test]
    fn objects_below_the_threshold_are_dropped() {
        let result = json!({"objects": [{"category": "car", "score": 0.1, "bbox": [1, 1, 4, 4], "mask": null}]});
        assert!(decode_objects(&result, &sent(1.0), 10, 10, 0.25)
            .unwrap()
            .detections
            .is_empty());
    }

    #[test]
    fn a_result_without_objects_is_invalid() {
        assert!(matches!(
            decode_objects(&json!({}), &sent(1.0), 10, 10, 0.25),
            Err(BackendError::InvalidAnswer { .. })
        ));
    }
}
