//! The two See&Say agents and the plain-VLM baseline on an OpenAI-compatible
//! chat-completions server (OpenAI, vLLM, Ollama, llama.cpp): docs/backends.md.
//!
//! Every answer is asked for as strict JSON schema and validated here, since
//! several servers answer 200 with unconstrained text.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use image::{GrayImage, RgbImage};
use serde::Deserialize;
use serde_json::{json, Value};

use super::images;
use super::retry::{self, Attempt, RetryPolicy};
use super::{BackendError, PadAssessment, PadAssessmentRequest, RankingRequest, UnsafeBox, Vlm};
use crate::config::{BackendArgs, TokenLimitField};
use crate::pipeline::motion::Track;
use crate::pipeline::options::{MAX_PROMPTS, MAX_PROMPT_LEN};
use crate::pipeline::render;
use crate::secret::Secret;

/// How to reach and drive the chat-completions server.
#[derive(Debug, Clone)]
pub struct OpenAiConfig {
    /// Base URL, e.g. `https://api.openai.com/v1`; `/chat/completions` is appended.
    pub base_url: String,
    pub model: String,
    /// Sent as `Authorization: Bearer`; local servers may need none.
    pub api_key: Option<Secret>,
    /// Longest wait for one try.
    pub timeout: Duration,
    pub token_field: TokenLimitField,
    pub max_tokens: u32,
    /// Sent only when set, and never to reasoning models (they allow only 1).
    pub temperature: Option<f32>,
    /// `low`, `medium` or `high`; sent only when set.
    pub reasoning_effort: Option<String>,
    /// Long side of the images sent, in pixels.
    pub image_long_side: u32,
    /// The detector prompt that finds the landing pad; agent 1 lists it when the pad is unsafe.
    pub pad_prompt: String,
    pub retry: RetryPolicy,
}

impl OpenAiConfig {
    /// The settings the command line gives.
    pub fn from_args(args: &BackendArgs) -> Self {
        Self {
            base_url: args.vlm_url.clone(),
            model: args.vlm_model.clone(),
            api_key: Secret::non_empty(args.openai_api_key.as_ref()),
            timeout: args.vlm_timeout,
            token_field: args.vlm_token_field,
            max_tokens: args.vlm_max_tokens,
            temperature: args.vlm_temperature,
            reasoning_effort: args.vlm_reasoning_effort.clone(),
            image_long_side: args.vlm_image_size,
            pad_prompt: args.pad_prompt.clone(),
            retry: RetryPolicy::default(),
        }
    }
}

/// Whether `model` is an OpenAI reasoning model: `o` followed by a digit
/// (`o1`, `o3`, `o4-mini`) or the `gpt-5` family, after any `provider/` prefix.
/// They take instructions as a `developer` message and allow no temperature.
pub fn is_reasoning_model(model: &str) -> bool {
    let name = model.rsplit('/').next().unwrap_or(model).trim().to_ascii_lowercase();
    let mut chars = name.chars();
    (chars.next() == Some('o') && chars.next().is_some_and(|c| c.is_ascii_digit())) || name.starts_with("gpt-5")
}

/// The role of the instructions message for `model`.
pub fn instructions_role(model: &str) -> &'static str {
    if is_reasoning_model(model) {
        "developer"
    } else {
        "system"
    }
}

/// A VLM behind an OpenAI-compatible chat-completions endpoint.
pub struct OpenAiVlm {
    config: OpenAiConfig,
    endpoint: String,
    client: reqwest::Client,
    service: String,
}

/// One picture of a request, with the caption that tells the model what it is.
enum Picture {
    Photo(String, Arc<RgbImage>),
    Depth(String, Arc<GrayImage>),
}

impl OpenAiVlm {
    /// A client for `config`; fails only if the HTTP client cannot be built.
    pub fn new(config: OpenAiConfig) -> Result<Self, BackendError> {
        let client = reqwest::Client::builder()
            .build()
            .map_err(|e| BackendError::Unavailable(format!("cannot build the VLM's HTTP client: {e}")))?;
        let endpoint = format!("{}/chat/completions", config.base_url.trim_end_matches('/'));
        let service = format!("VLM {}", config.model);
        Ok(Self {
            config,
            endpoint,
            client,
            service,
        })
    }

    /// The request body for one call (no key: that goes in a header).
    fn body(&self, instructions: &str, user_content: Vec<Value>, schema_name: &str, schema: Value) -> Value {
        let c = &self.config;
        let mut body = json!({
            "model": c.model,
            "messages": [
                {"role": instructions_role(&c.model), "content": instructions},
                {"role": "user", "content": user_content},
            ],
            "response_format": {
                "type": "json_schema",
                "json_schema": {"name": schema_name, "strict": true, "schema": schema},
            },
        });
        let field = match c.token_field {
            TokenLimitField::MaxCompletionTokens => "max_completion_tokens",
            TokenLimitField::MaxTokens => "max_tokens",
        };
        body[field] = json!(c.max_tokens);
        if let Some(t) = c.temperature.filter(|_| !is_reasoning_model(&c.model)) {
            body["temperature"] = json!(t);
        }
        if let Some(effort) = &c.reasoning_effort {
            body["reasoning_effort"] = json!(effort);
        }
        body
    }

    /// Text then, for each picture, its caption and the picture as a data URL.
    async fn user_content(&self, text: String, pictures: Vec<Picture>) -> Result<Vec<Value>, BackendError> {
        let long_side = self.config.image_long_side;
        // Resizing and encoding is CPU work: keep it off the async workers.
        let encoded = tokio::task::spawn_blocking(move || -> Result<Vec<(String, String)>, BackendError> {
            pictures
                .into_iter()
                .map(|picture| match picture {
                    Picture::Photo(caption, image) => {
                        let small = images::downscale(&image, long_side);
                        Ok((caption, images::data_url("image/jpeg", &images::jpeg_rgb(&small)?)))
                    }
                    Picture::Depth(caption, image) => {
                        let small = images::downscale(&image, long_side);
                        Ok((caption, images::data_url("image/png", &render::encode_png(&small))))
                    }
                })
                .collect()
        })
        .await
        .map_err(|e| BackendError::Inference(format!("image encoding stopped: {e}")))??;
        let mut content = vec![json!({"type": "text", "text": text})];
        for (caption, url) in encoded {
            content.push(json!({"type": "text", "text": caption}));
            content.push(json!({"type": "image_url", "image_url": {"url": url, "detail": "high"}}));
        }
        Ok(content)
    }

    /// Posts `body` with retries and returns the validated JSON content.
    async fn complete(&self, body: &Value) -> Result<Value, BackendError> {
        let outcome = retry::retry(&self.config.retry, None, |_| self.try_once(body)).await;
        if outcome.tries > 1 {
            tracing::info!(service = %self.service, tries = outcome.tries, ok = outcome.result.is_ok(), "VLM call retried");
        }
        outcome.result
    }

    async fn try_once(&self, body: &Value) -> Attempt<Value> {
        let mut request = self.client.post(&self.endpoint).timeout(self.config.timeout).json(body);
        if let Some(key) = &self.config.api_key {
            request = request.bearer_auth(key.expose());
        }
        let text = match retry::send_for_text(request, &self.service, self.config.timeout, error_message).await {
            Ok(text) => text,
            Err(attempt) => return attempt,
        };
        match parse_completion(&self.service, &text) {
            Ok(v) => Attempt::Done(v),
            Err(e) => Attempt::Fail(e),
        }
    }

    fn invalid(&self, message: impl Into<String>) -> BackendError {
        BackendError::InvalidAnswer {
            service: self.service.clone(),
            message: message.into(),
        }
    }
}

/// The `error.message` of an OpenAI error body, or an excerpt of the body.
fn error_message(body: &str) -> String {
    serde_json::from_str::<Value>(body)
        .ok()
        .and_then(|v| v.pointer("/error/message").and_then(Value::as_str).map(str::to_string))
        .map(|m| retry::excerpt(&m, 300))
        .unwrap_or_else(|| retry::excerpt(body.trim(), 300))
}

/// Reads a chat-completions answer down to the JSON object in its content.
pub fn parse_completion(service: &str, body: &str) -> Result<Value, BackendError> {
    let invalid = |message: String| BackendError::InvalidAnswer {
        service: service.to_string(),
        message,
    };
    let answer: Value = serde_json::from_str(body).map_err(|e| invalid(format!("the answer is not JSON ({e})")))?;
    let choice = answer
        .pointer("/choices/0")
        .ok_or_else(|| invalid("the answer has no choices".into()))?;
    let message = choice.get("message").unwrap_or(&Value::Null);
    if let Some(refusal) = message
        .get("refusal")
        .and_then(Value::as_str)
        .filter(|r| !r.trim().is_empty())
    {
        return Err(BackendError::Refused {
            service: service.to_string(),
            message: retry::excerpt(refusal, 300),
        });
    }
    let finish_reason = choice.get("finish_reason").and_then(Value::as_str).unwrap_or("");
    let content = message.get("content").and_then(Value::as_str).unwrap_or("").trim();
    if content.is_empty() {
        return Err(invalid(if finish_reason == "length" {
            "the token limit ran out before any answer (finish_reason length); raise --vlm-max-tokens".into()
        } else {
            format!("the answer is empty (finish_reason {finish_reason:?})")
        }));
    }
    // Some local servers wrap JSON in a Markdown fence despite the schema.
    let unfenced = content
        .strip_prefix("```json")
        .or_else(|| content.strip_prefix("```"))
        .and_then(|c| c.strip_suffix("```"))
        .unwrap_or(content)
        .trim();
    let parsed: Value = serde_json::from_str(unfenced).map_err(|e| {
        let cut = if finish_reason == "length" {
            " (cut off: finish_reason length)"
        } else {
            ""
        };
        invalid(format!(
            "the content is not JSON{cut}: {e}: {}",
            retry::excerpt(content, 120)
        ))
    })?;
    if !parsed.is_object() {
        return Err(invalid("the content is JSON but not an object".into()));
    }
    Ok(parsed)
}

/// Agent 1's answer as the schema promises it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PadAssessmentAnswer {
    landing_pad_safe: Option<bool>,
    reasoning: String,
    future_prediction: String,
    updated_prompt_list: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RankingAnswer {
    ranked: Vec<RankedAnswer>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RankedAnswer {
    index: i64,
    reason: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct UnsafeBoxesAnswer {
    boxes: Vec<UnsafeBoxAnswer>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct UnsafeBoxAnswer {
    label: String,
    xmin: f64,
    ymin: f64,
    xmax: f64,
    ymax: f64,
}

/// The strict schema of agent 1's answer; the verdict may be null only in single-frame mode.
pub fn pad_assessment_schema(single_frame: bool) -> Value {
    let verdict = if single_frame {
        json!({"type": ["boolean", "null"]})
    } else {
        json!({"type": "boolean"})
    };
    json!({
        "type": "object",
        "properties": {
            "landing_pad_safe": verdict,
            "reasoning": {"type": "string"},
            "future_prediction": {"type": "string"},
            "updated_prompt_list": {"type": "array", "items": {"type": "string"}},
        },
        "required": ["landing_pad_safe", "reasoning", "future_prediction", "updated_prompt_list"],
        "additionalProperties": false,
    })
}

/// The strict schema of agent 2's answer.
pub fn ranking_schema() -> Value {
    json!({
        "type": "object",
        "properties": {
            "ranked": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"index": {"type": "integer"}, "reason": {"type": "string"}},
                    "required": ["index", "reason"],
                    "additionalProperties": false,
                },
            },
        },
        "required": ["ranked"],
        "additionalProperties": false,
    })
}

/// The strict schema of the plain-VLM baseline's answer (coordinates as fractions).
pub fn unsafe_boxes_schema() -> Value {
    let coordinate = json!({"type": "number"});
    json!({
        "type": "object",
        "properties": {
            "boxes": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "label": {"type": "string"},
                        "xmin": coordinate, "ymin": coordinate, "xmax": coordinate, "ymax": coordinate,
                    },
                    "required": ["label", "xmin", "ymin", "xmax", "ymax"],
                    "additionalProperties": false,
                },
            },
        },
        "required": ["boxes"],
        "additionalProperties": false,
    })
}

/// Agent 1's instructions (docs/method.md, step 5) for `frames` RGB frames.
pub fn pad_assessment_instructions(frames: usize, pad_prompt: &str) -> String {
    let rules = format!(
        "Rules for updated_prompt_list:\n\
         - It is the complete list for the most recent scene and replaces the current list: \
         drop every entry that is safe to drop onto, keep the hazards that are still there, add the new ones.\n\
         - Include \"{pad_prompt}\" when the landing pad is unsafe, and leave it out when the pad is safe.\n\
         - Streets, roads and rooftops are always unsafe.\n\
         - Bushes and grass are safe when they are flat and nothing lies or stands on them.\n\
         - Anything that moves is unsafe, and so is any static thing whose surface is not flat.\n\
         - People get a plain prompt such as \"person\", with no further detail.\n\
         - Be specific for roads, stairs, decks and objects that could be mistaken for something else: \
         name the colour or material (\"black asphalt road\", \"white stairs\", \"grey wooden deck\").\n\
         - Avoid ambiguous prompts that would also match safe ground.\n\
         - Each entry is a short, concrete, detectable text prompt, for example \"person\", \
         \"black asphalt road\", \"white soccer ball\", \"tree\", \"white stairs\", \"brown rooftop\"."
    );
    if frames <= 1 {
        format!(
            "You are the safety officer of a delivery drone hovering a few metres above a drop site. \
             You judge whether the primary landing pad (the pad marked with a large H) is safe for dropping \
             a parcel now, and you keep the list of text prompts an open-vocabulary detector uses to find \
             everything that is unsafe to drop onto.\n\n\
             You get one RGB image from the drone's downward camera, its depth image (brighter is nearer to \
             the camera), and an overlay of the same image where green marks what a detector and a flatness \
             check currently judge safe and red what they judge unsafe. There are no earlier frames: do not \
             infer motion.\n\n\
             Answer with one JSON object with exactly these keys:\n\
             - landing_pad_safe: true when the H pad is safe for the drop, false when an object is visibly \
             inside the pad, null when you cannot find the pad in the image.\n\
             - reasoning: why, using what you see and the depth image (raised or uneven things), including the \
             reason each hazardous prompt in updated_prompt_list was chosen.\n\
             - future_prediction: whether the scene is likely to stay safe or become unsafe, as far as one \
             image can tell.\n\
             - updated_prompt_list: the unsafe objects and surfaces in the image as detectable text prompts.\n\n\
             {rules}"
        )
    } else {
        format!(
            "You are the safety officer of a delivery drone hovering a few metres above a drop site. \
             You judge whether the primary landing pad (the pad marked with a large H) is safe for dropping \
             a parcel now, and you keep the list of text prompts an open-vocabulary detector uses to find \
             everything that is unsafe to drop onto.\n\n\
             You get {frames} RGB frames from the drone's downward camera, oldest first and about a second \
             apart (the last one is the current scene), then their {frames} depth images in the same order \
             (brighter is nearer to the camera), then an overlay of the last frame where green marks what a \
             detector and a flatness check currently judge safe and red what they judge unsafe.\n\n\
             Answer with one JSON object with exactly these keys:\n\
             - landing_pad_safe: true when the H pad is safe for the drop now, false when it is not. Judge \
             from the last frame and use the earlier ones to see motion: the pad is unsafe when objects are \
             on it, or when something moving will be on it shortly.\n\
             - reasoning: why, using the temporal cues (what moved and where to) and the depth cues (what is \
             raised or uneven), including the reason each hazardous prompt in updated_prompt_list was chosen.\n\
             - future_prediction: whether the scene will stay safe or become unsafe in the next seconds, and why.\n\
             - updated_prompt_list: the unsafe objects and surfaces in the most recent scene as detectable \
             text prompts.\n\n\
             {rules}"
        )
    }
}

/// Agent 2's instructions (docs/method.md, step 7).
pub fn ranking_instructions(frames: usize) -> String {
    format!(
        "You choose where a delivery drone drops its parcel. A safety analysis has already found candidate \
         drop zones: circles that are mostly free of hazards.\n\n\
         You get {frames} RGB frame(s) from the drone's downward camera, oldest first (the last is the current \
         scene), then the final safety overlay of the last frame (green safe, red unsafe) with every candidate \
         circle drawn and labelled with its index. The text gives the candidates as JSON: index; cx_norm and \
         cy_norm, the centre as fractions of the image width and height from the top-left corner; r_norm_w \
         and r_norm_h, the radius as fractions of the width and height; safe_ratio, the fraction of the \
         circle judged safe; with the drone's camera known, ground: the centre in metres to the right_m and \
         forward_m of the point below the drone, its distance_m from there, radius_m, clearance_m to the \
         nearest hazard, pad_distance_m to the pad and north_m/east_m when known. It also gives the user's \
         preference and top_n.\n\n\
         Rank the candidates for the drop, best first. Where the user's preference and the safe ratio \
         conflict, the preference comes first; between candidates that serve the preference equally, the \
         higher safe_ratio wins. Give at most top_n entries, only indices from the list, each once, each \
         with a reason of one or two sentences. Answer with one JSON object: \
         {{\"ranked\": [{{\"index\": <candidate index>, \"reason\": \"...\"}}]}}."
    )
}

/// The plain-VLM baseline's instructions.
pub fn unsafe_boxes_instructions() -> &'static str {
    "You look at an image from a delivery drone's downward camera and mark every zone where a parcel must not \
     be dropped: people, animals, vehicles, roads, rooftops, stairs, decks, water, trees, raised or uneven \
     surfaces, and any object lying on the ground. Give one box per zone with a short label. Coordinates are \
     fractions of the image size: xmin and xmax of the width, ymin and ymax of the height, 0 at the left or top \
     edge and 1 at the right or bottom edge. Answer with one JSON object: \
     {\"boxes\": [{\"label\": \"...\", \"xmin\": 0.1, \"ymin\": 0.2, \"xmax\": 0.3, \"ymax\": 0.4}]}; an empty \
     list when nothing is unsafe."
}

/// Trimmed, without empties and case-insensitive repeats, in the model's order.
///
/// Held to the bounds a client's `prompts` have (at most `MAX_PROMPTS` of at most
/// `MAX_PROMPT_LEN` bytes): the list goes to the detector as it is.
pub fn normalise_prompts(prompts: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for p in prompts {
        let p = p.trim();
        if out.len() == MAX_PROMPTS {
            break;
        }
        if !p.is_empty() && p.len() <= MAX_PROMPT_LEN && !out.iter().any(|o| o.to_lowercase() == p.to_lowercase()) {
            out.push(p.to_string());
        }
    }
    out
}

#[async_trait]
impl Vlm for OpenAiVlm {
    fn describe(&self) -> String {
        format!("{} at {}", self.service, self.config.base_url)
    }

    async fn assess_pad(&self, request: &PadAssessmentRequest) -> Result<PadAssessment, BackendError> {
        let n = request.frames.len();
        if n == 0 {
            return Err(BackendError::Inference("agent 1 needs at least one frame".into()));
        }
        let mut pictures = Vec::with_capacity(2 * n + 1);
        for (i, frame) in request.frames.iter().enumerate() {
            pictures.push(Picture::Photo(frame_caption("RGB frame", i, n), frame.clone()));
        }
        for view in &request.depth_views {
            pictures.push(Picture::Depth(
                frame_caption("Depth image of RGB frame", view.frame, n),
                view.image.clone(),
            ));
        }
        pictures.push(Picture::Photo(
            "Safety overlay of the most recent frame (green safe, red unsafe):".into(),
            request.overlay.clone(),
        ));
        let prompts = serde_json::to_string(&request.prompts).unwrap_or_else(|_| "[]".into());
        let mut text = format!("Current prompt list: {prompts}");
        if let Some(tracks) = tracks_text(&request.tracks) {
            text = format!("{text}\n{tracks}");
        }
        let content = self.user_content(text, pictures).await?;
        let instructions = pad_assessment_instructions(n, &self.config.pad_prompt);
        let body = self.body(
            &instructions,
            content,
            "pad_assessment",
            pad_assessment_schema(request.single_frame()),
        );
        pad_assessment_from(self.complete(&body).await?).map_err(|e| self.invalid(e))
    }

    async fn rank_zones(&self, request: &RankingRequest) -> Result<Vec<(usize, String)>, BackendError> {
        let n = request.frames.len();
        let mut pictures: Vec<Picture> = request
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| Picture::Photo(frame_caption("RGB frame", i, n), f.clone()))
            .collect();
        pictures.push(Picture::Photo(
            "Final safety overlay of the most recent frame with the numbered candidates:".into(),
            request.candidates_overlay.clone(),
        ));
        let candidates = serde_json::to_string(&request.candidates).unwrap_or_else(|_| "[]".into());
        let preference = request
            .preference
            .as_deref()
            .map(str::trim)
            .filter(|p| !p.is_empty())
            .map(|p| serde_json::to_string(p).unwrap_or_default())
            .unwrap_or_else(|| "none given (rank by safe_ratio)".into());
        let text = format!(
            "Candidates: {candidates}\nUser preference: {preference}\ntop_n: {}",
            request.top_n
        );
        let content = self.user_content(text, pictures).await?;
        let body = self.body(&ranking_instructions(n), content, "zone_ranking", ranking_schema());
        let shown: Vec<usize> = request.candidates.iter().map(|c| c.index).collect();
        ranking_from(self.complete(&body).await?, &shown).map_err(|e| self.invalid(e))
    }

    async fn unsafe_boxes(&self, frame: Arc<RgbImage>) -> Result<Vec<UnsafeBox>, BackendError> {
        let (w, h) = (frame.width() as f64, frame.height() as f64);
        let pictures = vec![Picture::Photo("The image:".into(), frame)];
        let content = self
            .user_content("Mark the unsafe zones of this image.".into(), pictures)
            .await?;
        let body = self.body(
            unsafe_boxes_instructions(),
            content,
            "unsafe_boxes",
            unsafe_boxes_schema(),
        );
        let (boxes, dropped) = unsafe_boxes_from(self.complete(&body).await?, w, h).map_err(|e| self.invalid(e))?;
        if dropped > 0 {
            tracing::warn!(service = %self.service, dropped, "VLM boxes dropped: not boxes in fractions of the image");
        }
        Ok(boxes)
    }
}

/// The most characters of a reason or a prediction kept from a VLM's answer.
pub const MAX_REASON_CHARS: usize = 2_000;

/// Agent 1's answer (the content's JSON object) as a pad assessment.
pub fn pad_assessment_from(content: Value) -> Result<PadAssessment, String> {
    let answer: PadAssessmentAnswer =
        serde_json::from_value(content).map_err(|e| format!("the pad assessment does not match its schema: {e}"))?;
    Ok(PadAssessment {
        landing_pad_safe: answer.landing_pad_safe,
        reasoning: retry::excerpt(answer.reasoning.trim(), MAX_REASON_CHARS),
        future_prediction: retry::excerpt(answer.future_prediction.trim(), MAX_REASON_CHARS),
        updated_prompt_list: normalise_prompts(&answer.updated_prompt_list),
    })
}

/// Agent 2's answer as (candidate index, reason), only of the candidates it was `shown`.
pub fn ranking_from(content: Value, shown: &[usize]) -> Result<Vec<(usize, String)>, String> {
    let answer: RankingAnswer =
        serde_json::from_value(content).map_err(|e| format!("the ranking does not match its schema: {e}"))?;
    Ok(answer
        .ranked
        .into_iter()
        .filter_map(|r| usize::try_from(r.index).ok().map(|i| (i, r.reason)))
        .filter(|(i, _)| shown.contains(i))
        .take(shown.len())
        .map(|(i, reason)| (i, retry::excerpt(reason.trim(), MAX_REASON_CHARS)))
        .collect())
}

/// The unsafe-boxes baseline's answer as boxes in the pixels of a `w × h` frame, and
/// how many were dropped (not boxes in fractions of the image).
pub fn unsafe_boxes_from(content: Value, w: f64, h: f64) -> Result<(Vec<UnsafeBox>, usize), String> {
    let answer: UnsafeBoxesAnswer =
        serde_json::from_value(content).map_err(|e| format!("the boxes do not match their schema: {e}"))?;
    let mut boxes = Vec::new();
    let mut dropped = 0;
    for b in answer.boxes {
        let coords = [b.xmin, b.ymin, b.xmax, b.ymax];
        // A little overshoot is rounding; anything else is not a fraction at all.
        if coords.iter().any(|c| !c.is_finite() || *c < -0.05 || *c > 1.05) || b.xmin >= b.xmax || b.ymin >= b.ymax {
            dropped += 1;
            continue;
        }
        let c = coords.map(|v| v.clamp(0.0, 1.0));
        boxes.push(UnsafeBox {
            label: retry::excerpt(&b.label.trim().to_lowercase(), MAX_PROMPT_LEN),
            bbox: [c[0] * w, c[1] * h, c[2] * w, c[3] * h],
        });
    }
    Ok((boxes, dropped))
}

/// The tracks of what moved over the frames, as figures agent 1 reads beside the
/// pictures: where each object is in the most recent frame, how fast it goes where,
/// and where it is predicted to be; None when nothing moved.
fn tracks_text(tracks: &[Track]) -> Option<String> {
    if tracks.is_empty() {
        return None;
    }
    let lines: Vec<String> = tracks
        .iter()
        .map(|t| {
            let [x, y] = t.positions_px.last().copied().unwrap_or([0.0, 0.0]);
            let mut line = format!(
                "- object {}: at ({x:.0}, {y:.0}) px in the most recent frame, moving {:.0} px/s heading {:.0} degrees clockwise from up",
                t.id, t.speed_px_s, t.heading_deg
            );
            if let Some(ground) = &t.ground {
                line.push_str(&format!(
                    " ({:.1} m/s on the ground, heading {:.0} degrees clockwise from the camera's forward direction)",
                    ground.speed_m_s, ground.heading_deg
                ));
            }
            if let Some([px, py]) = t.predicted_px.last() {
                line.push_str(&format!(
                    "; predicted at ({px:.0}, {py:.0}) px in {} s",
                    t.predicted_px.len()
                ));
            }
            line
        })
        .collect();
    Some(format!(
        "Moving objects tracked over the frames (pixels of the most recent frame):\n{}",
        lines.join("\n")
    ))
}

fn frame_caption(kind: &str, i: usize, n: usize) -> String {
    if n == 1 {
        format!("{kind} (most recent):")
    } else if i + 1 == n {
        format!("{kind} {} of {n} (most recent):", i + 1)
    } else {
        format!("{kind} {} of {n}:", i + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn o_series_and_gpt5_models_are_reasoning_models() {
        for m in ["o1", "o3", "o4-mini", "O3", "openai/o3", "gpt-5-mini"] {
            assert!(is_reasoning_model(m), "{m}");
        }
        for m in ["gpt-4o", "qwen2.5-vl", "openchat", "llava:13b", "o"] {
            assert!(!is_reasoning_model(m), "{m}");
        }
        assert_eq!(instructions_role("o3"), "developer");
        assert_eq!(instructions_role("gpt-4o"), "system");
    }

    #[test]
    fn strict_schemas_require_every_property_and_forbid_others() {
        fn check(schema: &Value) {
            if let Some(props) = schema.get("properties").and_then(Value::as_object) {
                assert_eq!(schema["additionalProperties"], json!(false));
                let mut required: Vec<&str> = schema["required"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_str().unwrap())
                    .collect();
                let mut keys: Vec<&str> = props.keys().map(String::as_str).collect();
                required.sort();
                keys.sort();
                assert_eq!(required, keys);
                props.values().for_each(check);
            }
            if let Some(items) = schema.get("items") {
                check(items);
            }
        }
        for s in [
            pad_assessment_schema(true),
            pad_assessment_schema(false),
            ranking_schema(),
            unsafe_boxes_schema(),
        ] {
            check(&s);
        }
    }

    #[test]
    fn only_single_frame_mode_allows_a_null_verdict() {
        assert_eq!(
            pad_assessment_schema(true)["properties"]["landing_pad_safe"]["type"],
            json!(["boolean", "null"])
        );
        assert_eq!(
            pad_assessment_schema(false)["properties"]["landing_pad_safe"]["type"],
            json!("boolean")
        );
    }

    #[test]
    fn single_frame_instructions_forbid_motion_inference() {
        let one = pad_assessment_instructions(1, "landing pad with H");
        assert!(one.contains("do not infer motion"));
        assert!(one.contains("null"));
        let five = pad_assessment_instructions(5, "landing pad with H");
        assert!(five.contains("5 RGB frames"));
        assert!(five.contains("\"landing pad with H\""));
        assert!(!five.contains("null"));
    }

    #[test]
    fn a_refusal_is_refused() {
        let body = r#"{"choices":[{"message":{"content":null,"refusal":"I can't help"},"finish_reason":"stop"}]}"#;
        assert!(matches!(
            parse_completion("VLM", body),
            Err(BackendError::Refused { .. })
        ));
    }

    #[test]
    fn empty_content_cut_by_length_is_an_error() {
        let body = r#"{"choices":[{"message":{"content":""},"finish_reason":"length"}]}"#;
        let err = parse_completion("VLM", body).unwrap_err();
        assert!(err.to_string().contains("finish_reason length"), "{err}");
    }

    #[test]
    fn fenced_json_content_is_accepted() {
        let body = r#"{"choices":[{"message":{"content":"```json\n{\"ranked\": []}\n```"},"finish_reason":"stop"}]}"#;
        assert_eq!(parse_completion("VLM", body).unwrap(), json!({"ranked": []}));
    }

    #[test]
    fn free_text_content_is_an_invalid_answer() {
        let body = r#"{"choices":[{"message":{"content":"The pad looks fine."},"finish_reason":"stop"}]}"#;
        assert!(matches!(
            parse_completion("VLM", body),
            Err(BackendError::InvalidAnswer { .. })
        ));
        assert!(matches!(
            parse_completion("VLM", "<html>"),
            Err(BackendError::InvalidAnswer { .. })
        ));
        assert!(matches!(
            parse_completion("VLM", r#"{"choices":[]}"#),
            Err(BackendError::InvalidAnswer { .. })
        ));
    }

    #[test]
    fn prompts_are_trimmed_and_deduplicated_ignoring_case() {
        let raw = ["Person ", "person", "", "  ", "landing pad with H"].map(String::from);
        assert_eq!(normalise_prompts(&raw), vec!["Person", "landing pad with H"]);
    }
}
