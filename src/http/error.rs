//! The one error type of the API and its mapping to `application/problem+json`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::pipeline::PipelineError;
use crate::store::StoreError;

/// Every way a request can fail, each with what the caller can do about it.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The request is malformed (not an image, sizes differ, a bad parameter).
    #[error("{0}")]
    BadRequest(String),
    /// No key, or a key that is not configured.
    #[error(
        "this route needs an API key: send `Authorization: Bearer KEY` (WebSocket clients may use ?access_token=KEY)"
    )]
    Unauthorized,
    #[error("{0}")]
    NotFound(String),
    /// The resource is not in a state that takes the request (a closed session).
    #[error("{0}")]
    Conflict(String),
    #[error("{method} is not allowed here")]
    MethodNotAllowed { method: String },
    #[error("{0}")]
    RequestTimeout(String),
    #[error("{0}")]
    PayloadTooLarge(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// A plain request to a route that speaks WebSocket only.
    #[error("{0}")]
    UpgradeRequired(String),
    /// The options are not valid.
    #[error("{0}")]
    InvalidOptions(String),
    /// An image a run was posted with does not decode now that a picture is drawn from
    /// it (a run that did not look at it checked only its header).
    #[error("{0}")]
    Undecodable(String),
    #[error("the run queue is full ({capacity} runs accepted and not finished); retry after {retry_after_s} s")]
    QueueFull { capacity: usize, retry_after_s: u64 },
    /// The memory budget is taken by the runs under way (`detail` says how much).
    #[error("{detail}; retry after {retry_after_s} s")]
    MemoryFull { detail: String, retry_after_s: u64 },
    #[error("{0}")]
    NotReady(String),
    /// A limit on connections or subscribers is reached (`detail` names the flag).
    #[error("{0}")]
    AtLimit(String),
    /// A bug or a broken disk: logged in full, answered in general terms.
    #[error("{0}")]
    Internal(String),
}

/// An error as RFC 9457 problem details.
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    /// A URI naming the kind of problem, e.g. `urn:seesay:problem:queue-full`.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    /// What was wrong with the request, in words a caller can act on.
    pub detail: String,
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::MethodNotAllowed { .. } => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::UpgradeRequired(_) => StatusCode::UPGRADE_REQUIRED,
            ApiError::InvalidOptions(_) | ApiError::Undecodable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::QueueFull { .. } | ApiError::MemoryFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::NotReady(_) | ApiError::AtLimit(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn slug(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Unauthorized => "unauthorized",
            ApiError::NotFound(_) => "not-found",
            ApiError::Conflict(_) => "conflict",
            ApiError::MethodNotAllowed { .. } => "method-not-allowed",
            ApiError::RequestTimeout(_) => "request-timeout",
            ApiError::PayloadTooLarge(_) => "payload-too-large",
            ApiError::UnsupportedMediaType(_) => "unsupported-media-type",
            ApiError::UpgradeRequired(_) => "upgrade-required",
            ApiError::InvalidOptions(_) => "invalid-options",
            ApiError::Undecodable(_) => "undecodable-input",
            ApiError::QueueFull { .. } => "queue-full",
            ApiError::MemoryFull { .. } => "memory-full",
            ApiError::NotReady(_) => "not-ready",
            ApiError::AtLimit(_) => "at-limit",
            ApiError::Internal(_) => "internal",
        }
    }

    /// The problem document answered for this error.
    pub fn problem(&self) -> Problem {
        let status = self.status();
        let detail = match self {
            ApiError::Internal(_) => "the service failed to handle the request; it has been logged".to_string(),
            other => other.to_string(),
        };
        Problem {
            kind: format!("urn:seesay:problem:{}", self.slug()),
            title: status.canonical_reason().unwrap_or("error").to_string(),
            status: status.as_u16(),
            detail,
        }
    }

    /// Maps one of axum's extractor rejections, keeping its status and its words.
    pub fn from_rejection(status: StatusCode, text: String) -> Self {
        match status {
            StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge(format!(
                "the request body is larger than the limit (--max-body): {text}"
            )),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType(text),
            StatusCode::UNPROCESSABLE_ENTITY => ApiError::InvalidOptions(text),
            // axum says 500 when the body stops short: the client hung up or broke its framing.
            status if status.is_server_error() => ApiError::BadRequest(format!(
                "the request body could not be read to its end (the connection closed, or its framing broke): {text}"
            )),
            _ => ApiError::BadRequest(text),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Internal(message) = &self {
            tracing::error!(%message, "internal error");
        }
        let problem = self.problem();
        let body = serde_json::to_vec(&problem).unwrap_or_default();
        let mut response = (self.status(), body).into_response();
        let headers = response.headers_mut();
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        match &self {
            ApiError::QueueFull { retry_after_s, .. } | ApiError::MemoryFull { retry_after_s, .. } => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_s));
            }
            ApiError::AtLimit(_) => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(1u64));
            }
            ApiError::Unauthorized => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            // RFC 9110 §15.5.22: a 426 names the protocol to switch to.
            ApiError::UpgradeRequired(_) => {
                headers.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
            }
            _ => {}
        }
        response
    }
}

impl From<PipelineError> for ApiError {
    fn from(error: PipelineError) -> Self {
        match error {
            PipelineError::InvalidOptions(message) => ApiError::InvalidOptions(message),
            too_large @ PipelineError::BatchTooLarge { .. } => ApiError::PayloadTooLarge(too_large.to_string()),
            other => ApiError::BadRequest(other.to_string()),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(error: StoreError) -> Self {
        if let StoreError::SessionClosed(_) = error {
            return ApiError::Conflict(error.to_string());
        }
        if error.is_storage_unavailable() {
            // The full message (with paths) goes to the log; the caller learns what it can do.
            tracing::error!(%error, "storage unavailable");
            return ApiError::NotReady(
                "the service's storage cannot be written (disk full or read-only, or its database or \
                 object store out of reach); nothing was stored, retry later"
                    .into(),
            );
        }
        if error.is_transient() {
            tracing::warn!(%error, "storage busy");
            return ApiError::NotReady(
                "the service's database is busy or did not answer in time; nothing was changed, retry shortly".into(),
            );
        }
        ApiError::Internal(error.to_string())
    }
}

macro_rules! from_rejection {
    ($($rejection:ty),* $(,)?) => {
        $(impl From<$rejection> for ApiError {
            fn from(rejection: $rejection) -> Self {
                ApiError::from_rejection(rejection.status(), rejection.body_text())
            }
        })*
    };
}

from_rejection!(
    axum::extract::rejection::QueryRejection,
    axum::extract::rejection::PathRejection,
    axum::extract::rejection::BytesRejection,
    axum::extract::multipart::MultipartRejection,
    axum::extract::multipart::MultipartError,
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_body_that_stops_short_is_the_clients_fault_not_the_services() {
        let error = ApiError::from_rejection(StatusCode::INTERNAL_SERVER_ERROR, "failed to read stream".into());
        let problem = error.problem();
        assert_eq!(problem.status, 400);
        assert!(
            problem.detail.contains("could not be read to its end"),
            "{}",
            problem.detail
        );
    }

    #[test]
    fn internal_errors_do_not_leak_their_message() {
        let problem = ApiError::Internal("disk /secret/path is full".into()).problem();
        assert_eq!(problem.status, 500);
        assert!(!problem.detail.contains("/secret"));
    }

    #[test]
    fn invalid_options_are_422_and_bad_images_400() {
        let options: ApiError = PipelineError::InvalidOptions("eta must be in (0, 1]".into()).into();
        assert_eq!(options.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let image: ApiError = PipelineError::Count("no frames".into()).into();
        assert_eq!(image.status(), StatusCode::BAD_REQUEST);
    }

    #[test]
    fn a_full_disk_is_503_not_500() {
        let full = StoreError::Io(std::io::Error::from_raw_os_error(28));
        let error: ApiError = full.into();
        assert_eq!(error.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert!(error.problem().detail.contains("storage"));
        let corrupt: ApiError = StoreError::Corrupt("bad row".into()).into();
        assert_eq!(corrupt.status(), StatusCode::INTERNAL_SERVER_ERROR);
    }

    #[test]
    fn a_full_queue_answers_retry_after() {
        let response = ApiError::QueueFull {
            capacity: 1,
            retry_after_s: 2,
        }
        .into_response();
        assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(response.headers()[header::RETRY_AFTER], "2");
        assert_eq!(response.headers()[header::CONTENT_TYPE], "application/problem+json");
    }
}
