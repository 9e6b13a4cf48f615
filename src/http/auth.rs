//! API keys: `Authorization: Bearer KEY` on every `/v1` route, compared in constant time.

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use super::{ApiError, AppState};

/// The configured keys; none means the API is open.
#[derive(Clone, Default)]
pub struct ApiKeys(Vec<Vec<u8>>);

impl ApiKeys {
    /// Parses `SEESAY_API_KEYS`: comma-separated, blanks ignored.
    pub fn parse(list: Option<&str>) -> Self {
        ApiKeys(
            list.unwrap_or_default()
                .split(',')
                .map(str::trim)
                .filter(|k| !k.is_empty())
                .map(|k| k.as_bytes().to_vec())
                .collect(),
        )
    }

    pub fn count(&self) -> usize {
        self.0.len()
    }

    /// True when `candidate` is one of the keys. Every key is compared, each in constant
    /// time, so the answer's timing says nothing about how close a guess was.
    pub fn accepts(&self, candidate: &[u8]) -> bool {
        let mut found = subtle::Choice::from(0);
        for key in &self.0 {
            found |= key.as_slice().ct_eq(candidate);
        }
        found.into()
    }
}

impl std::fmt::Debug for ApiKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the keys themselves.
        write!(f, "ApiKeys({} configured)", self.0.len())
    }
}

/// The key of a request: the bearer token, or `access_token` of a WebSocket upgrade.
fn presented_key(request: &Request) -> Option<String> {
    if let Some(value) = request.headers().get(header::AUTHORIZATION) {
        let value = value.to_str().ok()?;
        let (scheme, token) = value.split_once(' ')?;
        return scheme.eq_ignore_ascii_case("bearer").then(|| token.trim().to_string());
    }
    let upgrade = request
        .headers()
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"));
    if !upgrade {
        return None;
    }
    let pairs = axum::extract::Query::<Vec<(String, String)>>::try_from_uri(request.uri()).ok()?;
    pairs.0.into_iter().find(|(k, _)| k == "access_token").map(|(_, v)| v)
}

/// Middleware of the `/v1` routes.
pub async fn require_key(State(state): State<AppState>, request: Request, next: Next) -> Response {
    if state.keys.count() == 0 {
        return next.run(request).await;
    }
    match presented_key(&request) {
        Some(key) if state.keys.accepts(key.as_bytes()) => next.run(request).await,
        _ => ApiError::Unauthorized.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_split_on_commas_and_blanks_dropped() {
        let keys = ApiKeys::parse(Some(" alpha, ,beta "));
        assert_eq!(keys.count(), 2);
        assert!(keys.accepts(b"alpha") && keys.accepts(b"beta"));
        assert!(!keys.accepts(b"alph") && !keys.accepts(b""));
    }

    #[test]
    fn debug_output_never_shows_a_key() {
        let keys = ApiKeys::parse(Some("s3cret"));
        assert!(!format!("{keys:?}").contains("s3cret"));
    }

    #[test]
    fn access_token_counts_only_for_websocket_upgrades() {
        let plain = Request::builder()
            .uri("/v1/runs?access_token=k")
            .body(axum::body::Body::empty())
            .unwrap();
        assert_eq!(presented_key(&plain), None);
        let upgrade = Request::builder()
            .uri("/v1/events?access_token=k")
            .header(header::UPGRADE, "websocket")
            .body(axum::body::Body::empty())
            .unwrap();
        assert_eq!(presented_key(&upgrade).as_deref(), Some("k"));
    }
}
