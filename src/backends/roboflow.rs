//! A self-hosted Roboflow Inference server (docs/backends.md): SAM3
//! text-prompted masks (`roboflow-sam3`) or Grounding DINO boxes
//! (`roboflow-gdino`).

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

/// Where a Roboflow Inference server listens by default.
pub const DEFAULT_BASE_URL: &str = "http://127.0.0.1:9001";

/// Which model of the server answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoboflowModel {
    /// `POST /sam3/concept_segment`: one mask per object.
    Sam3,
    /// `POST /grounding_dino/infer`: boxes only.
    GroundingDino,
}

impl RoboflowModel {
    fn path(self) -> &'static str {
        match self {
            RoboflowModel::Sam3 => "/sam3/concept_segment",
            RoboflowModel::GroundingDino => "/grounding_dino/infer",
        }
    }

    fn service(self) -> &'static str {
        match self {
            RoboflowModel::Sam3 => "Roboflow SAM3",
            RoboflowModel::GroundingDino => "Roboflow Grounding DINO",
        }
    }
}

/// How to reach the server.
#[derive(Debug, Clone)]
pub struct RoboflowConfig {
    pub base_url: String,
    /// Sent as the `api_key` query parameter when set.
    pub api_key: Option<Secret>,
    pub model: RoboflowModel,
    /// Score threshold sent (`output_prob_thresh`, `box_threshold`, `text_threshold`) and applied here.
    pub threshold: f32,
    /// The whole pass, retries included.
    pub timeout: Duration,
    /// Long edge of the image sent (0: never shrink).
    pub max_image_edge: u32,
    pub retry: RetryPolicy,
}

impl RoboflowConfig {
    /// `model` at `base_url` (default: `127.0.0.1:9001`).
    pub fn new(model: RoboflowModel, base_url: Option<&str>, threshold: f32, timeout: Duration) -> Self {
        Self {
            base_url: base_url.unwrap_or(DEFAULT_BASE_URL).trim_end_matches('/').to_string(),
            api_key: None,
            model,
            threshold,
            timeout,
            max_image_edge: 0,
            retry: RetryPolicy::default(),
        }
    }
}

/// A detector on a Roboflow Inference server.
pub struct RoboflowDetector {
    config: RoboflowConfig,
    /// The model's route, with `api_key` when one is set.
    endpoint: reqwest::Url,
    client: reqwest::Client,
}

impl RoboflowDetector {
    pub fn new(config: RoboflowConfig) -> Result<Self, BackendError> {
        let client = reqwest::Client::builder()
            .build()
            .map_err(|e| BackendError::Unavailable(format!("cannot build the Roboflow HTTP client: {e}")))?;
        let mut endpoint =
            reqwest::Url::parse(&format!("{}{}", config.base_url, config.model.path())).map_err(|e| {
                BackendError::Unavailable(format!("the Roboflow URL {:?} is not a URL: {e}", config.base_url))
            })?;
        if let Some(key) = &config.api_key {
            endpoint.query_pairs_mut().append_pair("api_key", key.expose());
        }
        Ok(Self {
            config,
            endpoint,
            client,
        })
    }

    fn service(&self) -> &'static str {
        self.config.model.service()
    }

    fn invalid(&self, message: String) -> BackendError {
        BackendError::InvalidAnswer {
            service: self.service().into(),
            message,
        }
    }

    /// The request body for `prompts` and the base64 image.
    pub fn body(&self, image_base64: String, prompts: &[String]) -> Value {
        let image = json!({"type": "base64", "value": image_base64});
        let t = self.config.threshold;
        match self.config.model {
            RoboflowModel::Sam3 => json!({
                "image": image,
                "prompts": prompts.iter().map(|p| json!({"type": "text", "text": p})).collect::<Vec<_>>(),
                "output_prob_thresh": t,
                "format": "rle",
            }),
            RoboflowModel::GroundingDino => json!({
                "image": image,
                "text": prompts,
                "box_threshold": t,
                "text_threshold": t,
            }),
        }
    }

    async fn post_once(&self, body: &Value, deadline: Instant) -> Attempt<Value> {
        let service = self.service();
        let Some(left) = deadline.checked_duration_since(Instant::now()).filter(|d| !d.is_zero()) else {
            return Attempt::Fail(BackendError::Timeout {
                service: service.into(),
                seconds: self.config.timeout.as_secs_f64(),
            });
        };
        let request = self.client.post(self.endpoint.clone()).timeout(left).json(body);
        let excerpt = |text: &str| retry::excerpt(text.trim(), 300);
        let text = match retry::send_for_text(request, service, self.config.timeout, excerpt).await {
            Ok(text) => text,
            Err(attempt) => return attempt,
        };
        match serde_json::from_str::<Value>(&text) {
            Ok(v) if v.is_object() => Attempt::Done(v),
            _ => Attempt::Fail(self.invalid(format!(
                "the answer is not a JSON object: {}",
                retry::excerpt(&text, 120)
            ))),
        }
    }

    /// SAM3's `prompt_results` as detections in frame pixels.
    pub fn decode_sam3(
        &self,
        answer: &Value,
        prompts: &[String],
        width: u32,
        height: u32,
    ) -> Result<DetectionReport, BackendError> {
        let results = answer
            .get("prompt_results")
            .and_then(Value::as_array)
            .ok_or_else(|| self.invalid("the answer has no prompt_results".into()))?;
        let mut gathered = detections::Gathered::default();
        let max_mask_pixels = detections::max_mask_pixels(width, height);
        for result in results {
            let index = result.get("prompt_index").and_then(Value::as_u64).map(|i| i as usize);
            let Some(prompt) = index.and_then(|i| prompts.get(i)) else {
                gathered.warn(format!(
                    "{}: a result names no prompt sent ({:?}); skipped",
                    self.service(),
                    index
                ));
                continue;
            };
            let label = detections::label(prompt);
            for prediction in result
                .get("predictions")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                let score = prediction.get("confidence").and_then(Value::as_f64).unwrap_or(1.0) as f32;
                if score < self.config.threshold {
                    continue;
                }
                let masks: Vec<&Value> = match prediction.get("masks") {
                    Some(Value::Array(list)) => list.iter().collect(),
                    Some(one) => vec![one],
                    None => Vec::new(),
                };
                for rle_object in masks {
                    // SAM3 gives no box beside a mask: past the masks kept, the box of its runs.
                    if !gathered.has_room_for_a_mask() {
                        match rle::bounding_box(rle_object, max_mask_pixels) {
                            Ok(Some(runs)) => {
                                let (mask_width, mask_height) = runs.mask_size;
                                let scale_x = width as f64 / mask_width as f64;
                                let scale_y = height as f64 / mask_height as f64;
                                if let Some(bbox) = detections::frame_box(runs.bbox, scale_x, scale_y, width, height) {
                                    gathered.push(Detection {
                                        label: label.clone(),
                                        score,
                                        bbox,
                                        mask: None,
                                    });
                                }
                            }
                            Ok(None) => {}
                            Err(e) => gathered.warn(format!(
                                "{}: a mask of {label:?} does not decode ({e}); skipped",
                                self.service()
                            )),
                        }
                        continue;
                    }
                    let mask = match rle::decode(rle_object, max_mask_pixels) {
                        Ok(m) => detections::resize_mask(&m, width as usize, height as usize),
                        Err(e) => {
                            gathered.warn(format!(
                                "{}: a mask of {label:?} does not decode ({e}); skipped",
                                self.service()
                            ));
                            continue;
                        }
                    };
                    if let Some(bbox) = detections::mask_box(&mask) {
                        gathered.push(Detection {
                            label: label.clone(),
                            score,
                            bbox,
                            mask: Some(mask),
                        });
                    }
                }
            }
        }
        Ok(gathered.finish(self.service()))
    }

    /// Grounding DINO's centre-format boxes as `xyxy` detections in frame pixels.
    pub fn decode_gdino(
        &self,
        answer: &Value,
        prompts: &[String],
        sent: &SentImage,
        width: u32,
        height: u32,
    ) -> Result<DetectionReport, BackendError> {
        let predictions = answer
            .get("predictions")
            .and_then(Value::as_array)
            .ok_or_else(|| self.invalid("the answer has no predictions".into()))?;
        // Boxes are in pixels of the image the server saw: it says its size.
        let seen = |key: &str, fallback: u32| {
            answer
                .pointer(&format!("/image/{key}"))
                .and_then(Value::as_f64)
                .filter(|v| *v > 0.0)
                .unwrap_or(fallback as f64)
        };
        let (scale_x, scale_y) = (
            width as f64 / seen("width", sent.width),
            height as f64 / seen("height", sent.height),
        );
        let mut gathered = detections::Gathered::default();
        for (i, p) in predictions.iter().enumerate() {
            let number = |k: &str| p.get(k).and_then(Value::as_f64);
            let score = number("confidence").unwrap_or(1.0) as f32;
            if score < self.config.threshold {
                continue;
            }
            let label = match (
                p.get("class").and_then(Value::as_str),
                p.get("class_id").and_then(Value::as_u64),
            ) {
                (Some(class), _) if !class.trim().is_empty() => detections::label(class),
                (_, Some(id)) if (id as usize) < prompts.len() => detections::label(&prompts[id as usize]),
                _ => {
                    gathered.warn(format!("{}: prediction {i} has no class; skipped", self.service()));
                    continue;
                }
            };
            let bbox = match (number("x"), number("y"), number("width"), number("height")) {
                (Some(x), Some(y), Some(w), Some(h)) => detections::frame_box(
                    [x - w / 2.0, y - h / 2.0, x + w / 2.0, y + h / 2.0],
                    scale_x,
                    scale_y,
                    width,
                    height,
                ),
                _ => None,
            };
            match bbox {
                Some(bbox) => gathered.push(Detection {
                    label,
                    score,
                    bbox,
                    mask: None,
                }),
                None => gathered.warn(format!(
                    "{}: prediction {i} ({label:?}) has no usable box; skipped",
                    self.service()
                )),
            }
        }
        Ok(gathered.finish(self.service()))
    }
}

#[async_trait]
impl Detector for RoboflowDetector {
    fn describe(&self) -> String {
        format!("{} at {}", self.service(), self.config.base_url)
    }

    async fn detect(&self, frame: Arc<RgbImage>, prompts: &[String]) -> Result<Vec<Detection>, BackendError> {
        Ok(self.detect_reporting(frame, prompts).await?.into_logged(self.service()))
    }

    async fn detect_reporting(
        &self,
        frame: Arc<RgbImage>,
        prompts: &[String],
    ) -> Result<DetectionReport, BackendError> {
        let deadline = Instant::now() + self.config.timeout;
        let prompts = detections::clean_prompts(prompts);
        if prompts.is_empty() {
            return Ok(DetectionReport::default());
        }
        let (width, height) = frame.dimensions();
        let sent = detections::prepare_image(frame, self.config.max_image_edge).await?;
        let body = self.body(images::base64(&sent.png), &prompts);
        let outcome = retry::retry(&self.config.retry, Some(deadline), |_| self.post_once(&body, deadline)).await;
        let answer = outcome.result?;
        let mut report = match self.config.model {
            RoboflowModel::Sam3 => self.decode_sam3(&answer, &prompts, width, height)?,
            RoboflowModel::GroundingDino => self.decode_gdino(&answer, &prompts, &sent, width, height)?,
        };
        if outcome.tries > 1 {
            report
                .warnings
                .insert(0, format!("{}: answered on try {}", self.service(), outcome.tries));
        }
        Ok(report)
    }
}
