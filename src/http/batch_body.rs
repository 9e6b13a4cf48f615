//! A posted batch's body as it comes: `multipart/form-data` (parts `frame`, `depth`,
//! `options`) or JSON with base64 images, read into an encoded batch and its options
//! (`POST /v1/runs`, a session's batches).

use std::time::Duration;

use axum::body::Bytes;
use axum::extract::multipart::{Field, MultipartError};
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::header;
use base64::Engine as _;
use serde::Deserialize;
use utoipa::ToSchema;

use super::{ApiError, AppState};
use crate::pipeline::decode::EncodedBatch;
use crate::pipeline::options::RunOptions;

/// A batch as JSON, for clients that cannot send multipart.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateRunJson {
    /// Base64 images (PNG, JPEG, WebP), oldest first; 1 to 16.
    #[schema(min_items = 1, max_items = 16)]
    pub frames: Vec<String>,
    /// Base64 8- or 16-bit grayscale PNG depth maps, none or one per frame.
    #[serde(default)]
    pub depth: Vec<String>,
    #[serde(default)]
    #[schema(value_type = Option<RunOptions>)]
    pub options: Option<serde_json::Value>,
}

/// A batch as `multipart/form-data` (for the OpenAPI document).
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct CreateRunMultipart {
    /// Repeated: 1 to 16 images, oldest first; the last is the decision frame.
    #[schema(value_type = Vec<String>, format = Binary)]
    pub frame: Vec<Vec<u8>>,
    /// Repeated, optional: one 8- or 16-bit grayscale PNG per frame.
    #[schema(value_type = Option<Vec<String>>, format = Binary)]
    pub depth: Vec<Vec<u8>>,
    /// The run options as JSON text.
    #[schema(value_type = Option<RunOptions>)]
    pub options: Option<String>,
}
/// How long a refused post's body is read (and dropped) before the answer goes out.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// `error`, for a post refused before its body was read: the body is read and dropped
/// first (within [`DRAIN_TIMEOUT`] and `--max-body`), since a connection closed with a
/// body still arriving is reset, and the client would see a broken connection instead
/// of the answer. Nothing of it is kept.
pub(super) async fn refused_unread(request: Request, error: ApiError) -> ApiError {
    use futures_util::StreamExt;
    let mut body = request.into_body().into_data_stream();
    let _ = tokio::time::timeout(DRAIN_TIMEOUT, async { while let Some(Ok(_)) = body.next().await {} }).await;
    error
}

/// Reads a multipart or JSON body into an encoded batch and its parsed options.
pub(super) async fn read_batch(
    state: &AppState,
    request: Request,
) -> Result<(EncodedBatch, Option<serde_json::Value>), ApiError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let essence = content_type.split(';').next().unwrap_or("").trim().to_string();
    match essence.as_str() {
        "multipart/form-data" => read_multipart(Multipart::from_request(request, state).await?).await,
        "application/json" => read_json(&Bytes::from_request(request, state).await?),
        "" => Err(ApiError::UnsupportedMediaType(
            "no Content-Type: send multipart/form-data (parts frame, depth, options) or application/json".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {other} is not supported: send multipart/form-data (parts frame, depth, options) \
             or application/json"
        ))),
    }
}

async fn read_multipart(mut multipart: Multipart) -> Result<(EncodedBatch, Option<serde_json::Value>), ApiError> {
    let mut batch = EncodedBatch::default();
    let mut options = None;
    while let Some(field) = multipart.next_field().await? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "frame" => batch.frames.push(read_part(field).await?),
            "depth" => batch.depth.push(read_part(field).await?),
            "options" => {
                if options.is_some() {
                    return Err(ApiError::BadRequest("the options part may appear only once".into()));
                }
                let text = field.text().await?;
                options = Some(options_json(&text)?);
            }
            other => {
                return Err(ApiError::BadRequest(format!(
                    "unknown part {other:?}: the parts are frame (repeated), depth (repeated, optional) \
                     and options (JSON, optional)"
                )))
            }
        }
    }
    // `null` options are no options, as in a JSON batch.
    Ok((batch, options.filter(|o| !o.is_null())))
}

/// A part's bytes, joined once at their final size (`Field::bytes` grows its buffer
/// chunk by chunk, copying a 2 MB image about twice; `seesay-load` profile, docs/performance.md).
async fn read_part(mut field: Field<'_>) -> Result<Bytes, MultipartError> {
    let mut chunks = Vec::new();
    while let Some(chunk) = field.chunk().await? {
        chunks.push(chunk);
    }
    Ok(match chunks.len() {
        1 => chunks.swap_remove(0),
        _ => {
            let mut joined = Vec::with_capacity(chunks.iter().map(Bytes::len).sum());
            for chunk in &chunks {
                joined.extend_from_slice(chunk);
            }
            Bytes::from(joined)
        }
    })
}

/// The options part as JSON; text that is not JSON is refused as the options parser words it.
fn options_json(text: &str) -> Result<serde_json::Value, ApiError> {
    serde_json::from_str(text).map_err(|_| match RunOptions::from_json(text) {
        Err(error) => error.into(),
        Ok(_) => ApiError::InvalidOptions("the options are not JSON".into()),
    })
}

/// A JSON object read as `T`. Only an object: serde would take a struct from an array
/// of its fields' values too, which the API document does not allow.
pub(super) fn from_json_object<T: serde::de::DeserializeOwned>(body: &[u8]) -> serde_json::Result<T> {
    let object: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(body)?;
    let mut value = serde_json::Value::Object(object);
    crate::pipeline::options::whole_numbers_as_integers(&mut value);
    serde_json::from_value(value)
}

pub(super) fn read_json(body: &[u8]) -> Result<(EncodedBatch, Option<serde_json::Value>), ApiError> {
    let request: CreateRunJson = from_json_object(body)
        .map_err(|e| ApiError::BadRequest(format!("the JSON body is not a batch ({{\"frames\": [...]}}): {e}")))?;
    let decode = |list: &[String], what: &str| -> Result<Vec<Bytes>, ApiError> {
        list.iter()
            .enumerate()
            .map(|(i, text)| {
                base64::engine::general_purpose::STANDARD
                    .decode(text.trim())
                    .map(Bytes::from)
                    .map_err(|e| ApiError::BadRequest(format!("{what}[{i}] is not base64: {e}")))
            })
            .collect()
    };
    let batch = EncodedBatch {
        frames: decode(&request.frames, "frames")?,
        depth: decode(&request.depth, "depth")?,
        hazard_mask: None,
    };
    Ok((batch, request.options))
}
