//! Fake upstream servers on 127.0.0.1 that speak the real protocols of
//! the upstreams (DINO-X, Roboflow Inference, OpenAI chat completions), and
//! tiny ONNX models written byte by byte. Use from an integration test with
//! `mod support;`.
//!
//! A server answers each route from a script of [`Reply`]s, in order, the
//! last one repeating, and records every request it receives.
#![allow(dead_code)]

pub mod dinox;
pub mod onnx;
pub mod openai;
pub mod roboflow;

use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Bytes;
use axum::http::{HeaderMap, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Router;
use serde_json::Value;

/// One answer of a fake server.
#[derive(Debug, Clone)]
pub enum Reply {
    /// 200 with this JSON body.
    Json(Value),
    /// This status, an optional `Retry-After`, and a body.
    Status {
        code: u16,
        retry_after: Option<String>,
        body: String,
    },
    /// 200 with this body as `application/json`, whatever it holds.
    Raw(String),
    /// Never answers.
    Hang,
}

impl Reply {
    /// A status with a small JSON error body.
    pub fn status(code: u16) -> Self {
        Reply::Status {
            code,
            retry_after: None,
            body: format!(r#"{{"error": {{"message": "fake upstream says {code}"}}}}"#),
        }
    }

    /// 429 Too Many Requests with `Retry-After: seconds`.
    pub fn too_many_requests(retry_after: &str) -> Self {
        Reply::Status {
            code: 429,
            retry_after: Some(retry_after.to_string()),
            body: r#"{"error": {"message": "slow down"}}"#.to_string(),
        }
    }
}

/// What a fake server received.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub method: Method,
    pub path: String,
    pub query: Option<String>,
    pub headers: HeaderMap,
    /// The body as JSON (`Null` when it was not JSON).
    pub json: Value,
    pub at: Instant,
}

impl Recorded {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }

    /// The value of query parameter `name`.
    pub fn query_param(&self, name: &str) -> Option<String> {
        self.query.as_deref()?.split('&').find_map(|pair| {
            let (k, v) = pair.split_once('=')?;
            (k == name).then(|| v.to_string())
        })
    }
}

struct State {
    /// Path prefix → replies left (the last one repeats).
    scripts: Vec<(String, Vec<Reply>)>,
    requests: Vec<Recorded>,
}

/// A fake upstream listening on 127.0.0.1 until dropped.
pub struct FakeServer {
    /// `http://127.0.0.1:PORT`, no trailing slash.
    pub base_url: String,
    state: Arc<Mutex<State>>,
    task: tokio::task::JoinHandle<()>,
}

impl FakeServer {
    /// Serves `scripts`: each request goes to the first route whose path prefix matches.
    pub async fn start(scripts: Vec<(&str, Vec<Reply>)>) -> Self {
        let state = Arc::new(Mutex::new(State {
            scripts: scripts.into_iter().map(|(p, r)| (p.to_string(), r)).collect(),
            requests: Vec::new(),
        }));
        let handler_state = state.clone();
        let app = Router::new().fallback(move |method: Method, uri: Uri, headers: HeaderMap, body: Bytes| {
            let state = handler_state.clone();
            async move { answer(state, method, uri, headers, body).await }
        });
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let task = tokio::spawn(async move {
            axum::serve(listener, app).await.unwrap();
        });
        FakeServer {
            base_url: format!("http://{address}"),
            state,
            task,
        }
    }

    /// Every request received so far, oldest first.
    pub fn requests(&self) -> Vec<Recorded> {
        self.state.lock().unwrap().requests.clone()
    }

    /// The requests received on paths starting with `prefix`.
    pub fn requests_to(&self, prefix: &str) -> Vec<Recorded> {
        self.requests()
            .into_iter()
            .filter(|r| r.path.starts_with(prefix))
            .collect()
    }
}

impl Drop for FakeServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn answer(state: Arc<Mutex<State>>, method: Method, uri: Uri, headers: HeaderMap, body: Bytes) -> Response {
    let reply = {
        let mut state = state.lock().unwrap();
        state.requests.push(Recorded {
            method,
            path: uri.path().to_string(),
            query: uri.query().map(str::to_string),
            headers,
            json: serde_json::from_slice(&body).unwrap_or(Value::Null),
            at: Instant::now(),
        });
        let path = uri.path();
        state
            .scripts
            .iter_mut()
            .find(|(prefix, _)| path.starts_with(prefix.as_str()))
            .map(|(_, replies)| {
                if replies.len() > 1 {
                    replies.remove(0)
                } else {
                    replies[0].clone()
                }
            })
    };
    match reply {
        None => (StatusCode::NOT_FOUND, "no such route on the fake server").into_response(),
        Some(Reply::Json(value)) => axum::Json(value).into_response(),
        Some(Reply::Raw(text)) => ([("content-type", "application/json")], text).into_response(),
        Some(Reply::Status {
            code,
            retry_after,
            body,
        }) => {
            let mut headers = HeaderMap::new();
            headers.insert("content-type", "application/json".parse().unwrap());
            if let Some(after) = retry_after {
                headers.insert("retry-after", after.parse().unwrap());
            }
            (StatusCode::from_u16(code).unwrap(), headers, body).into_response()
        }
        Some(Reply::Hang) => {
            std::future::pending::<()>().await;
            unreachable!("a pending future never completes")
        }
    }
}

/// Decodes a `data:<mime>;base64,<payload>` URL into its mime type and image.
pub fn decode_data_url(url: &str) -> (String, image::DynamicImage) {
    use base64::Engine;
    let rest = url.strip_prefix("data:").expect("a data URL");
    let (mime, payload) = rest.split_once(";base64,").expect("a base64 data URL");
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(payload)
        .expect("valid base64");
    (mime.to_string(), image::load_from_memory(&bytes).expect("an image"))
}

/// Decodes raw base64 image bytes.
pub fn decode_base64_image(payload: &str) -> image::DynamicImage {
    use base64::Engine;
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(payload)
        .expect("valid base64");
    image::load_from_memory(&bytes).expect("an image")
}

/// A test frame: a horizontal colour ramp, so downscaling is visible.
pub fn frame(width: u32, height: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 255 / width.max(1)) as u8, (y * 255 / height.max(1)) as u8, 128])
    })
}
