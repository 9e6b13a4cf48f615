//! `/v1/sessions`: open, read, list, close and delete drop sessions, and post
//! their batches. The session's stream (a WebSocket both ways) is
//! [`super::session_stream`].

use std::collections::BTreeMap;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use super::listing;
use super::runs::{accept_posted, WaitParams};
use super::{ApiError, AppState, Problem};
use crate::pipeline::options::{RunOptions, MAX_LABELS, MAX_LABEL_LEN};
use crate::session::{Alert, Decision, EvidenceParams, Hysteresis, SessionPose, SessionSettings, SessionStatus};
use crate::store::{NewSession, SessionFilter, SessionRecord, Store};

/// The body of `POST /v1/sessions`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    /// Run options every batch shares (`preference`, `method`, `camera` without or with
    /// its pose, `drop_radius_m`, ...); a batch's own options go over them. Motion is on
    /// unless these turn it off.
    #[serde(default)]
    #[schema(value_type = Option<RunOptions>)]
    pub options: Option<serde_json::Value>,
    /// Labels of the session, given to each of its batches too.
    #[serde(default)]
    #[schema(schema_with = crate::pipeline::options::labels_schema)]
    pub labels: BTreeMap<String, String>,
    /// Seconds between two rounds of the VLM agents (default 15).
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 3600.0)]
    pub vlm_interval_s: Option<f64>,
    #[serde(default)]
    pub hysteresis: Option<Hysteresis>,
    #[serde(default)]
    pub evidence: Option<EvidenceParams>,
}

/// A session as the API answers it.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Session {
    pub id: Uuid,
    pub status: SessionStatus,
    #[schema(format = DateTime)]
    pub created_at: String,
    #[schema(format = DateTime)]
    pub last_batch_at: Option<String>,
    #[schema(format = DateTime)]
    pub closed_at: Option<String>,
    /// Why it closed: `closed by the client`, `idle`.
    pub close_reason: Option<String>,
    /// Batches posted so far.
    pub batches: u64,
    /// Null until a batch was decided.
    pub decision: Option<Decision>,
    /// Latest first, the last 50.
    pub alerts: Vec<Alert>,
    /// The run options every batch shares, as posted.
    #[schema(value_type = Object)]
    pub options: serde_json::Value,
    pub labels: BTreeMap<String, String>,
    pub vlm_interval_s: f64,
    pub hysteresis: Hysteresis,
    pub evidence: EvidenceParams,
    /// The refined prompts of the last VLM round, used by the batches between rounds.
    pub prompts: Option<Vec<String>>,
    /// The pose the session believes: what its batches' ground fits found, smoothed,
    /// and added to each next batch's stated camera; null until a batch found any.
    pub pose: Option<SessionPose>,
}

impl From<SessionRecord> for Session {
    fn from(record: SessionRecord) -> Session {
        Session {
            id: record.id,
            status: record.status,
            created_at: crate::domain::timestamp(record.created_at_ms),
            last_batch_at: record.last_batch_at_ms.map(crate::domain::timestamp),
            closed_at: record.closed_at_ms.map(crate::domain::timestamp),
            close_reason: record.close_reason,
            batches: record.batches,
            decision: record.decision,
            alerts: record.alerts,
            options: record.options,
            labels: record.labels,
            vlm_interval_s: record.settings.vlm_interval_s,
            hysteresis: record.settings.hysteresis,
            evidence: record.settings.evidence,
            prompts: record.prompts,
            pose: record.pose.filter(|p| p.batches > 0),
        }
    }
}

/// A page of sessions, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct SessionList {
    pub sessions: Vec<Session>,
    /// Pass as `cursor` for the next page; null on the last one.
    pub next_cursor: Option<String>,
}

/// The query of `GET /v1/sessions` (`label` may repeat).
#[derive(Debug, IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct SessionListParams {
    /// Only sessions with this status.
    status: Option<SessionStatus>,
    /// `key:value`; repeat for several labels, every one must match.
    label: Option<Vec<super::listing::LabelFilter>>,
    /// Sessions per page, 1-500 (default 50).
    #[param(minimum = 1, maximum = 500)]
    limit: Option<u32>,
    /// `next_cursor` of the previous page.
    cursor: Option<super::listing::Cursor>,
}

fn session_id(text: &str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(text).map_err(|_| ApiError::BadRequest(format!("{text:?} is not a session id (a UUID)")))
}

fn no_session(id: Uuid) -> ApiError {
    ApiError::NotFound(format!("no session {id}"))
}

/// The stored session with the id of `path`, or a 404.
pub(super) async fn find(store: &Store, path: Result<Path<String>, PathRejection>) -> Result<SessionRecord, ApiError> {
    let id = session_id(&path?.0)?;
    store.get_session(id).await?.ok_or_else(|| no_session(id))
}

fn check_labels(labels: &BTreeMap<String, String>) -> Result<(), ApiError> {
    if labels.len() > MAX_LABELS {
        return Err(ApiError::InvalidOptions(format!(
            "a session may carry at most {MAX_LABELS} labels, got {}",
            labels.len()
        )));
    }
    if let Some((key, _)) = labels
        .iter()
        .find(|(k, v)| k.is_empty() || k.chars().count() > MAX_LABEL_LEN || v.chars().count() > MAX_LABEL_LEN)
    {
        return Err(ApiError::InvalidOptions(format!(
            "label {key:?}: keys must be 1-{MAX_LABEL_LEN} characters and values at most {MAX_LABEL_LEN}"
        )));
    }
    Ok(())
}

/// Open a session.
#[utoipa::path(
    post,
    path = "/v1/sessions",
    tag = "sessions",
    request_body(content = CreateSession, content_type = "application/json"),
    responses(
        (status = 201, description = "Opened; `Location` names it", body = Session,
            headers(("Location" = String, description = "/v1/sessions/{id}"))),
        (status = 400, description = "Not a session (malformed JSON, unknown keys)", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid options or settings", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn create_session(State(state): State<AppState>, body: Bytes) -> Result<Response, ApiError> {
    if state.shutting_down() {
        return Err(ApiError::NotReady(
            "the service is shutting down; retry on another instance".into(),
        ));
    }
    let request: CreateSession = super::batch_body::from_json_object(&body).map_err(|e| {
        ApiError::BadRequest(format!(
            "the body is not a session ({{\"options\": {{...}}, \"labels\": {{...}}, \"vlm_interval_s\": 15, \
             \"hysteresis\": {{...}}, \"evidence\": {{...}}}}): {e}"
        ))
    })?;
    let options = request.options.unwrap_or_else(|| serde_json::json!({}));
    if !options.is_object() {
        return Err(ApiError::InvalidOptions("options must be a JSON object".into()));
    }
    check_labels(&request.labels)?;
    RunOptions::from_value(crate::session::options_to_check(&options, &request.labels))?;
    let settings = SessionSettings {
        vlm_interval_s: request.vlm_interval_s.unwrap_or(crate::session::DEFAULT_VLM_INTERVAL_S),
        hysteresis: request.hysteresis.unwrap_or_default(),
        evidence: request.evidence.unwrap_or_default(),
    };
    settings.check().map_err(ApiError::InvalidOptions)?;
    let id = Uuid::now_v7();
    let record = state
        .store
        .insert_session(NewSession {
            id,
            options: &options,
            settings: &settings,
            labels: &request.labels,
        })
        .await?;
    metrics::counter!("seesay_sessions_opened_total").increment(1);
    tracing::info!(session = %id, "session opened");
    let mut headers = HeaderMap::new();
    headers.insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/sessions/{id}")).map_err(|e| ApiError::Internal(e.to_string()))?,
    );
    Ok((StatusCode::CREATED, headers, Json(Session::from(record))).into_response())
}

/// Read a session: its decision, alerts and settings.
#[utoipa::path(
    get,
    path = "/v1/sessions/{id}",
    tag = "sessions",
    params(("id" = Uuid, Path, description = "The session's id")),
    responses(
        (status = 200, description = "The session", body = Session),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such session", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_session(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<Session>, ApiError> {
    Ok(Json(Session::from(find(&state.store, path).await?)))
}

/// List sessions, newest first.
#[utoipa::path(
    get,
    path = "/v1/sessions",
    tag = "sessions",
    params(SessionListParams),
    responses(
        (status = 200, description = "A page of sessions", body = SessionList),
        (status = 400, description = "A bad filter, limit or cursor", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn list_sessions(
    State(state): State<AppState>,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Json<SessionList>, ApiError> {
    let filter = parse_list_query(&query?.0)?;
    let page = state.store.list_sessions(&filter).await?;
    Ok(Json(SessionList {
        sessions: page.sessions.into_iter().map(Session::from).collect(),
        next_cursor: page.next.map(listing::encode_cursor),
    }))
}

fn parse_list_query(pairs: &[(String, String)]) -> Result<SessionFilter, ApiError> {
    let query = listing::parse(pairs, SessionStatus::parse, "active or closed", &[])?;
    Ok(SessionFilter {
        status: query.status,
        labels: query.labels,
        before: query.before,
        limit: query.limit,
    })
}

/// Close a session: it takes no more batches; its decision and runs stay.
#[utoipa::path(
    post,
    path = "/v1/sessions/{id}/close",
    tag = "sessions",
    params(("id" = Uuid, Path, description = "The session's id")),
    responses(
        (status = 200, description = "Closed (or closed already)", body = Session),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such session", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn close_session(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
) -> Result<Json<Session>, ApiError> {
    let session = find(&state.store, path).await?;
    close(&state, session.id, "closed by the client").await?;
    let closed = state
        .store
        .get_session(session.id)
        .await?
        .ok_or_else(|| no_session(session.id))?;
    Ok(Json(Session::from(closed)))
}

/// Closes a session if it is active, and tells its followers.
pub(super) async fn close(state: &AppState, id: Uuid, reason: &str) -> Result<(), ApiError> {
    if state.store.close_session(id, reason).await? {
        metrics::counter!("seesay_sessions_closed_total").increment(1);
        tracing::info!(session = %id, reason, "session closed");
        if let Some(keeper) = state.pool.sessions() {
            keeper.close(id, reason);
        }
    }
    Ok(())
}

/// Delete a session and its runs (batches under way are canceled).
#[utoipa::path(
    delete,
    path = "/v1/sessions/{id}",
    tag = "sessions",
    params(("id" = Uuid, Path, description = "The session's id")),
    responses(
        (status = 204, description = "Deleted with its runs"),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such session", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn delete_session(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
) -> Result<StatusCode, ApiError> {
    let session = find(&state.store, path).await?;
    // Closed first: no batch can join while its runs go.
    close(&state, session.id, "deleted").await?;
    for run in state.store.session_runs(session.id).await? {
        state.hub().cancel(run);
    }
    if !state.store.delete_session(session.id).await? {
        return Err(no_session(session.id));
    }
    tracing::info!(session = %session.id, "session deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// Post a batch into a session: the body of `POST /v1/runs`, its options over the
/// session's (a batch brings its pose: `camera.altitude_m`, `pitch_deg`, `yaw_deg`,
/// `position`).
#[utoipa::path(
    post,
    path = "/v1/sessions/{id}/batches",
    tag = "sessions",
    params(("id" = Uuid, Path, description = "The session's id"), WaitParams),
    request_body(content(
        (super::batch_body::CreateRunMultipart = "multipart/form-data"),
        (super::batch_body::CreateRunJson = "application/json"),
    )),
    responses(
        (status = 202, description = "Accepted and stored as a run of the session; `Location` names the run", body = super::run_view::Run,
            headers(("Location" = String, description = "/v1/runs/{id}"))),
        (status = 200, description = "Decided within `?wait=`: the run with the session's `decision` after it", body = super::run_view::Run),
        (status = 400, description = "Malformed batch", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such session", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session is closed", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than --max-body, or a batch needing more memory than --memory-budget", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither multipart nor JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid options (with the session's merged in)", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full, or the memory budget taken by the runs under way", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
    ),
    security((), ("bearer" = []))
)]
pub async fn post_batch(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
    query: Result<Query<WaitParams>, QueryRejection>,
    request: Request,
) -> Result<Response, ApiError> {
    let session = find(&state.store, path).await?;
    if session.status == SessionStatus::Closed {
        return Err(closed(&session));
    }
    accept_posted(&state, query, request, Some(&session)).await
}

pub(super) fn closed(session: &SessionRecord) -> ApiError {
    ApiError::Conflict(format!(
        "session {} is closed ({}): it takes no more batches; open a new session",
        session.id,
        session.close_reason.as_deref().unwrap_or("closed")
    ))
}

/// Closes the sessions left without a batch for `idle`, until shutdown.
pub(super) async fn close_idle(state: AppState, idle: Duration) {
    let mut shutdown = state.shutdown.clone();
    let every = (idle / 10).clamp(Duration::from_secs(1), Duration::from_secs(30));
    loop {
        let sweep = async {
            for id in state.store.idle_sessions(idle).await? {
                if let Err(error) = close(&state, id, "idle").await {
                    tracing::warn!(session = %id, %error, "could not close an idle session");
                }
            }
            Ok::<_, crate::store::StoreError>(())
        };
        // One replica at a time.
        match state.store.exclusively("close idle sessions", sweep).await {
            Ok(None | Some(Ok(()))) => {}
            Ok(Some(Err(error))) | Err(error) => tracing::error!(%error, "the idle-session sweep failed"),
        }
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = crate::runner::pool::stopped(&mut shutdown) => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_filters_parse_and_unknown_ones_are_refused() {
        let pairs = |list: &[(&str, &str)]| {
            list.iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect::<Vec<_>>()
        };
        let filter = parse_list_query(&pairs(&[("status", "active"), ("label", "drone:d1"), ("limit", "5")])).unwrap();
        assert_eq!(filter.status, Some(SessionStatus::Active));
        assert_eq!(filter.labels, vec![("drone".to_string(), "d1".to_string())]);
        assert_eq!(filter.limit, 5);
        for bad in [
            ("status", "queued"),
            ("limit", "0"),
            ("label", "nocolon"),
            ("sort", "x"),
        ] {
            assert!(parse_list_query(&pairs(&[bad])).is_err(), "{bad:?}");
        }
    }
}
