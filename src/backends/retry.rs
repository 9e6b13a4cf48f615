//! Retries with exponential backoff for upstream calls, honouring `Retry-After`.

use std::future::Future;
use std::time::Duration;

use reqwest::header::{HeaderMap, RETRY_AFTER};
use tokio::time::Instant;

use super::BackendError;

/// How often and how patiently an upstream call is retried.
#[derive(Debug, Clone, PartialEq)]
pub struct RetryPolicy {
    /// Tries in all, the first included (at least 1).
    pub max_tries: u32,
    /// The wait before the second try; it doubles for each further try.
    pub base_delay: Duration,
    /// The longest wait between tries, a server's `Retry-After` included.
    pub max_delay: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            max_tries: 3,
            base_delay: Duration::from_millis(500),
            max_delay: Duration::from_secs(20),
        }
    }
}

impl RetryPolicy {
    /// The wait after failed try number `tries_done` (1-based): the server's
    /// `Retry-After` when it sent one, else the exponential backoff; capped.
    pub fn delay(&self, tries_done: u32, retry_after: Option<Duration>) -> Duration {
        let backoff = self
            .base_delay
            .saturating_mul(1u32 << tries_done.saturating_sub(1).min(16));
        retry_after.unwrap_or(backoff).min(self.max_delay)
    }
}

/// What one try came to.
#[derive(Debug)]
pub enum Attempt<T> {
    /// It worked.
    Done(T),
    /// A transient failure (429, 5xx, timeout, retry code): try again.
    Retry {
        error: BackendError,
        retry_after: Option<Duration>,
    },
    /// A failure another try would not fix.
    Fail(BackendError),
}

/// The outcome of a retried call and how many tries it took.
#[derive(Debug)]
pub struct Retried<T> {
    pub result: Result<T, BackendError>,
    pub tries: u32,
}

/// Runs `attempt` until it is done, fails for good, the tries run out, or the
/// next wait would pass `deadline`; the last error is returned then.
pub async fn retry<T, F, Fut>(policy: &RetryPolicy, deadline: Option<Instant>, mut attempt: F) -> Retried<T>
where
    F: FnMut(u32) -> Fut,
    Fut: Future<Output = Attempt<T>>,
{
    let max_tries = policy.max_tries.max(1);
    let mut tries = 0;
    loop {
        tries += 1;
        match attempt(tries).await {
            Attempt::Done(value) => {
                return Retried {
                    result: Ok(value),
                    tries,
                }
            }
            Attempt::Fail(error) => {
                return Retried {
                    result: Err(error),
                    tries,
                }
            }
            Attempt::Retry { error, retry_after } => {
                if tries >= max_tries {
                    return Retried {
                        result: Err(error),
                        tries,
                    };
                }
                let wait = policy.delay(tries, retry_after);
                if deadline.is_some_and(|d| Instant::now() + wait >= d) {
                    return Retried {
                        result: Err(error),
                        tries,
                    };
                }
                tracing::debug!(tries, wait_ms = wait.as_millis() as u64, %error, "retrying upstream call");
                tokio::time::sleep(wait).await;
            }
        }
    }
}

/// The largest upstream answer read: a detector's masks of a large frame fit many times over.
pub const MAX_UPSTREAM_BODY: usize = 64 << 20;

/// Sends one request and reads its body. A success gives the body's text; a
/// transport error or a transient status (429, 5xx) gives the attempt to
/// retry, any other status a failure whose message `error_message` takes
/// from the body.
pub async fn send_for_text<T>(
    request: reqwest::RequestBuilder,
    service: &str,
    timeout: Duration,
    error_message: impl FnOnce(&str) -> String,
) -> Result<String, Attempt<T>> {
    let transport = |e| Attempt::Retry {
        error: transport_error(service, timeout, e),
        retry_after: None,
    };
    let mut response = request.send().await.map_err(transport)?;
    let status = response.status();
    let retry_after = retry_after(response.headers());
    // Read in chunks against a limit: an upstream that streams without end (broken, or
    // not the server it claims to be) must not grow the service's memory with it.
    let mut body = Vec::new();
    while let Some(chunk) = response.chunk().await.map_err(transport)? {
        if body.len() + chunk.len() > MAX_UPSTREAM_BODY {
            return Err(Attempt::Fail(BackendError::InvalidAnswer {
                service: service.to_string(),
                message: format!(
                    "the answer is larger than {} MiB; it was not read",
                    MAX_UPSTREAM_BODY >> 20
                ),
            }));
        }
        body.extend_from_slice(&chunk);
    }
    let text = String::from_utf8_lossy(&body).into_owned();
    if status.is_success() {
        return Ok(text);
    }
    let error = BackendError::Upstream {
        service: service.to_string(),
        status: status.as_u16().to_string(),
        message: error_message(&text),
    };
    Err(if is_transient(status) {
        Attempt::Retry { error, retry_after }
    } else {
        Attempt::Fail(error)
    })
}

/// `Retry-After` as delay-seconds or an HTTP date.
pub fn retry_after(headers: &HeaderMap) -> Option<Duration> {
    let text = headers.get(RETRY_AFTER)?.to_str().ok()?.trim();
    if let Ok(seconds) = text.parse::<f64>() {
        return (seconds.is_finite() && seconds >= 0.0).then(|| Duration::from_secs_f64(seconds.min(86_400.0)));
    }
    let when = time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc2822).ok()?;
    let seconds = (when - time::OffsetDateTime::now_utc()).as_seconds_f64();
    Some(Duration::from_secs_f64(seconds.clamp(0.0, 86_400.0)))
}

/// Whether an HTTP status is worth another try.
pub fn is_transient(status: reqwest::StatusCode) -> bool {
    status == reqwest::StatusCode::TOO_MANY_REQUESTS || status.is_server_error()
}

/// A transport error as a backend error, without the URL (it may carry a key).
pub fn transport_error(service: &str, timeout: Duration, error: reqwest::Error) -> BackendError {
    if error.is_timeout() {
        BackendError::Timeout {
            service: service.to_string(),
            seconds: timeout.as_secs_f64(),
        }
    } else {
        let kind = if error.is_connect() {
            "no connection"
        } else if error.is_decode() || error.is_body() {
            "a broken body"
        } else {
            "a transport error"
        };
        BackendError::Upstream {
            service: service.to_string(),
            status: kind.to_string(),
            message: error.without_url().to_string(),
        }
    }
}

/// At most `limit` characters of an upstream's text, for error messages.
pub fn excerpt(text: &str, limit: usize) -> String {
    let mut out: String = text.chars().take(limit).collect();
    if text.chars().count() > limit {
        out.push('…');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use reqwest::header::HeaderValue;

    fn headers(value: &str) -> HeaderMap {
        let mut map = HeaderMap::new();
        map.insert(RETRY_AFTER, HeaderValue::from_str(value).unwrap());
        map
    }

    #[test]
    fn backoff_doubles_from_the_base_delay() {
        let policy = RetryPolicy::default();
        assert_eq!(policy.delay(1, None), Duration::from_millis(500));
        assert_eq!(policy.delay(2, None), Duration::from_millis(1000));
        assert_eq!(policy.delay(3, None), Duration::from_millis(2000));
    }

    #[test]
    fn retry_after_wins_over_backoff_but_is_capped() {
        let policy = RetryPolicy::default();
        assert_eq!(policy.delay(1, Some(Duration::from_secs(3))), Duration::from_secs(3));
        assert_eq!(policy.delay(1, Some(Duration::from_secs(600))), Duration::from_secs(20));
    }

    #[test]
    fn retry_after_reads_seconds() {
        assert_eq!(retry_after(&headers("2")), Some(Duration::from_secs(2)));
        assert_eq!(retry_after(&headers("0.5")), Some(Duration::from_millis(500)));
        assert_eq!(retry_after(&headers("-1")), None);
        assert_eq!(retry_after(&headers("soon")), None);
        assert_eq!(retry_after(&HeaderMap::new()), None);
    }

    #[test]
    fn retry_after_reads_a_past_http_date_as_no_wait() {
        assert_eq!(
            retry_after(&headers("Sun, 06 Nov 1994 08:49:37 GMT")),
            Some(Duration::ZERO)
        );
    }

    #[tokio::test]
    async fn retry_stops_after_max_tries_with_the_last_error() {
        let policy = RetryPolicy {
            max_tries: 3,
            base_delay: Duration::from_millis(1),
            max_delay: Duration::from_millis(5),
        };
        let outcome: Retried<()> = retry(&policy, None, |n| async move {
            Attempt::Retry {
                error: BackendError::Inference(format!("try {n}")),
                retry_after: None,
            }
        })
        .await;
        assert_eq!(outcome.tries, 3);
        assert_eq!(outcome.result, Err(BackendError::Inference("try 3".into())));
    }

    #[tokio::test]
    async fn retry_does_not_repeat_a_final_failure() {
        let outcome: Retried<()> = retry(&RetryPolicy::default(), None, |_| async {
            Attempt::Fail(BackendError::Inference("no".into()))
        })
        .await;
        assert_eq!(outcome.tries, 1);
    }

    #[tokio::test]
    async fn retry_gives_up_when_the_wait_would_pass_the_deadline() {
        let deadline = Instant::now() + Duration::from_millis(50);
        let outcome: Retried<()> = retry(&RetryPolicy::default(), Some(deadline), |_| async {
            Attempt::Retry {
                error: BackendError::Inference("busy".into()),
                retry_after: Some(Duration::from_secs(5)),
            }
        })
        .await;
        assert_eq!(outcome.tries, 1);
    }
}
