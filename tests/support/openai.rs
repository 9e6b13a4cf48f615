//! Replies of an OpenAI-compatible `POST /chat/completions`.

use serde_json::{json, Value};

use super::{FakeServer, Reply};

/// The route prefix the VLM client posts to (base URL `<server>/v1`).
pub const PATH: &str = "/v1/chat/completions";

/// A server answering the chat-completions route from `replies`.
pub async fn server(replies: Vec<Reply>) -> FakeServer {
    FakeServer::start(vec![(PATH, replies)]).await
}

/// The base URL a client is configured with.
pub fn base_url(server: &FakeServer) -> String {
    format!("{}/v1", server.base_url)
}

fn completion(message: Value, finish_reason: &str) -> Value {
    json!({
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "created": 1_700_000_000,
        "model": "fake",
        "choices": [{"index": 0, "message": message, "finish_reason": finish_reason}],
        "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15},
    })
}

/// An answer whose content is `content` serialised as a JSON string.
pub fn content(content: Value) -> Reply {
    text(&content.to_string())
}

/// An answer whose content is this text.
pub fn text(text: &str) -> Reply {
    Reply::Json(completion(
        json!({"role": "assistant", "content": text, "refusal": null}),
        "stop",
    ))
}

/// A refusal.
pub fn refusal(why: &str) -> Reply {
    Reply::Json(completion(
        json!({"role": "assistant", "content": null, "refusal": why}),
        "stop",
    ))
}

/// The token budget ran out before any content.
pub fn length_exhausted() -> Reply {
    Reply::Json(completion(json!({"role": "assistant", "content": ""}), "length"))
}
