//! `/v1/runs`: create (admit, store, queue), read, list, delete.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use super::batch_body::{read_batch, refused_unread, CreateRunJson, CreateRunMultipart};
use super::listing;
use super::run_view::Run;
use super::{ApiError, AppState, Problem};
use crate::domain::RunStatus;
use crate::pipeline::decode::{batch_cost, check_counts, Batch, EncodedBatch};
use crate::pipeline::options::RunOptions;
use crate::pipeline::PipelineError;
use crate::runner::admission::{Permit, QueueFull};
use crate::runner::budget::{Lease, OverBudget};
use crate::runner::pool::{Job, SessionJob};
use crate::runner::stages::decode::{decode, Decoded};
use crate::store::{FrameInfo, NewRun, RunFilter, SessionRecord};

/// The longest `?wait=`, in seconds.
pub const MAX_WAIT_S: u64 = 120;
/// What a full queue tells a client to wait before retrying.
const RETRY_AFTER_S: u64 = 1;

/// `?wait=` of `POST /v1/runs` and `GET /v1/runs/{id}`.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct WaitParams {
    /// Hold the answer until the run ends or this many seconds (0-120) have passed.
    #[param(minimum = 0, maximum = 120)]
    pub wait: Option<u64>,
}

/// The query of `GET /v1/runs` (`label` may repeat).
#[derive(Debug, IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct ListParams {
    /// Only runs with this status.
    status: Option<RunStatus>,
    /// `key:value`; repeat for several labels, every one must match.
    label: Option<Vec<super::listing::LabelFilter>>,
    /// Runs per page, 1-500 (default 50).
    #[param(minimum = 1, maximum = 500)]
    limit: Option<u32>,
    /// `next_cursor` of the previous page.
    cursor: Option<super::listing::Cursor>,
    /// Only the batches of this session: its history, each run with the decision after it.
    session: Option<Uuid>,
}

/// A page of runs, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct RunList {
    pub runs: Vec<Run>,
    /// Pass as `cursor` for the next page; null on the last one.
    pub next_cursor: Option<String>,
}

/// Create a run from one batch.
#[utoipa::path(
    post,
    path = "/v1/runs",
    tag = "runs",
    params(WaitParams),
    request_body(content(
        (CreateRunMultipart = "multipart/form-data"),
        (CreateRunJson = "application/json"),
    )),
    responses(
        (status = 202, description = "Accepted and stored; `Location` names the run", body = Run,
            headers(("Location" = String, description = "/v1/runs/{id}"))),
        (status = 200, description = "Finished within `?wait=`", body = Run),
        (status = 400, description = "Malformed batch", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "Body not sent within --body-read-timeout", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body larger than --max-body, or a batch needing more memory than --memory-budget", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Neither multipart nor JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid options", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full, or the memory budget taken by the runs under way", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
    ),
    security((), ("bearer" = []))
)]
pub async fn create_run(
    State(state): State<AppState>,
    query: Result<Query<WaitParams>, QueryRejection>,
    request: Request,
) -> Result<Response, ApiError> {
    accept_posted(&state, query, request, None).await
}

/// Whose batch a post is: a run's (its options its own), or a session's (its options
/// merged over the session's).
pub(super) enum BatchOf<'a> {
    Run,
    Session(&'a SessionRecord),
}

impl BatchOf<'_> {
    /// The batch's effective options, from the options it was posted with.
    pub(super) fn options(&self, posted: Option<serde_json::Value>) -> Result<RunOptions, ApiError> {
        match self {
            BatchOf::Run => Ok(posted.map(RunOptions::from_value).transpose()?.unwrap_or_default()),
            BatchOf::Session(session) => {
                let options = crate::session::batch_options(&session.options, &session.labels, posted.as_ref());
                if let Some(camera) = options.get("camera").and_then(|c| c.as_object()) {
                    let missing: Vec<&str> = ["altitude_m", "pitch_deg"]
                        .into_iter()
                        .filter(|key| !camera.contains_key(*key))
                        .collect();
                    if !missing.is_empty() {
                        return Err(ApiError::InvalidOptions(format!(
                            "the session's camera has no pose: each batch sends camera.{} in its options \
                             (and camera.yaw_deg and camera.position when it knows them)",
                            missing.join(" and camera.")
                        )));
                    }
                }
                Ok(RunOptions::from_value(options)?)
            }
        }
    }

    fn session(&self) -> Option<Uuid> {
        match self {
            BatchOf::Run => None,
            BatchOf::Session(session) => Some(session.id),
        }
    }
}

/// Reads a posted batch, admits it, and answers it (waiting with `?wait=`).
pub(super) async fn accept_posted(
    state: &AppState,
    query: Result<Query<WaitParams>, QueryRejection>,
    request: Request,
    of: Option<&SessionRecord>,
) -> Result<Response, ApiError> {
    let of = of.map_or(BatchOf::Run, BatchOf::Session);
    let wait = checked_wait(query?.0)?;
    if state.shutting_down() {
        return Err(ApiError::NotReady(
            "the service is shutting down; retry on another instance".into(),
        ));
    }
    // A full queue answers before the body is read, and the body's bytes of the memory
    // budget are taken before it is: a full service holds no body. (The place itself is
    // taken once the body is in: a client that never finishes its body holds none.)
    if let Err(full) = state.pool.admission().check_room() {
        return Err(refused_unread(request, queue_full(full)).await);
    }
    // Replicas on one database: the queue capacity counts every replica's runs.
    if state.store.is_shared() {
        let capacity = state.pool.admission().capacity();
        match state.store.unfinished_runs().await {
            Ok(unfinished) if unfinished >= capacity as u64 => {
                return Err(refused_unread(request, queue_full(QueueFull { capacity })).await);
            }
            Ok(_) => {}
            Err(error) => return Err(refused_unread(request, error.into()).await),
        }
    }
    // Reading holds the body and the parts joined (or base64-decoded) from it: twice it.
    let body_bytes = 2 * request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(state.max_body as u64)
        .min(state.max_body as u64);
    let lease = match state.budget.try_lease(body_bytes) {
        Ok(lease) => lease,
        Err(over) => return Err(refused_unread(request, over_budget(over, "its request body")).await),
    };
    let timeout = state.body_read_timeout;
    let (batch, options) = tokio::time::timeout(timeout, read_batch(state, request))
        .await
        .map_err(|_| {
            ApiError::RequestTimeout(format!(
                "the request body did not arrive within {} (--body-read-timeout)",
                humantime::format_duration(timeout)
            ))
        })?
        .map_err(|error| match error {
            ApiError::PayloadTooLarge(_) => ApiError::PayloadTooLarge(format!(
                "the request body is larger than the limit of {} (--max-body); send smaller or fewer images",
                byte_size(state.max_body)
            )),
            other => other,
        })?;
    let received = Instant::now();
    let options = of.options(options)?;
    let run = submit(state, lease, batch, options, of.session().map(|id| (id, received))).await?;
    let location = format!("/v1/runs/{}", run.id);
    let run = if wait > 0 {
        wait_for(state, run, Duration::from_secs(wait)).await?
    } else {
        run
    };
    let status = if run.status.is_final() {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    let mut headers = HeaderMap::new();
    headers.insert(
        header::LOCATION,
        HeaderValue::from_str(&location).map_err(|e| ApiError::Internal(e.to_string()))?,
    );
    Ok((status, headers, Json(run)).into_response())
}

/// Admits a read batch with `lease` (the bytes its reading holds): its place in the
/// queue, its memory, its decode and storage; answers the stored run, queued. A session's
/// batch comes with its session and when the whole batch was received.
pub(super) async fn submit(
    state: &AppState,
    mut lease: Lease,
    batch: EncodedBatch,
    options: RunOptions,
    session: Option<(Uuid, Instant)>,
) -> Result<Run, ApiError> {
    let options = options.effective(state.runner.default_method(), batch.frames.len());
    let permit = state.pool.admission().try_reserve().map_err(queue_full)?;
    // What decoding and running it will hold, from the headers; a batch whose headers do
    // not read is refused by the decode, before it allocates.
    check_counts(&batch)?;
    let reads = state
        .runner
        .reads(&options, batch.frames.len(), !batch.depth.is_empty());
    let running_bytes = match batch_cost(&batch, state.limits, &reads) {
        Ok(cost) => {
            lease
                .try_grow(cost.decoding)
                .map_err(|over| over_budget(over, "decoding and running it"))?;
            cost.running
        }
        Err(too_large @ PipelineError::BatchTooLarge { .. }) => return Err(too_large.into()),
        Err(_) => 0,
    };
    let id = Uuid::now_v7();
    // Admission runs to its end in a task of its own: a client that hangs up while its
    // batch decodes leaves neither its place taken nor half-stored files behind.
    let admitting = tokio::spawn({
        let state = state.clone();
        async move { admit(&state, id, (permit, lease, running_bytes), batch, options, session).await }
    });
    admitting
        .await
        .map_err(|e| ApiError::Internal(format!("admitting the batch stopped: {e}")))?
}

/// Decodes and checks the batch, stores it and queues it with its place in the queue
/// and its lease of the memory budget, kept at the run's `running` bytes once the body
/// is stored; when the batch is refused, its files are removed and both given back.
async fn admit(
    state: &AppState,
    id: Uuid,
    (mut permit, mut lease, running): (Permit, Lease, u64),
    batch: EncodedBatch,
    options: RunOptions,
    session: Option<(Uuid, Instant)>,
) -> Result<Run, ApiError> {
    match store_decoded(state, id, &batch, &options, session.map(|(id, _)| id)).await {
        Ok((Stored { run, created_at_ms }, decoded, decode_ms)) => {
            lease.shrink_to(running);
            permit.hold(lease);
            let session = run.session.map(|batch| SessionJob {
                batch,
                at_ms: created_at_ms,
                received: session.map(|(_, received)| received),
            });
            state.pool.enqueue(
                permit,
                Job {
                    id,
                    options,
                    decoded: Some((decoded, decode_ms)),
                    session,
                    claimed: false,
                },
            );
            Ok(run)
        }
        Err(error) => {
            if let Err(cleanup) = state.store.discard_inputs(id).await {
                // Removed at the next start instead.
                tracing::warn!(run_id = %id, error = %cleanup, "could not remove a refused batch");
            }
            Err(error)
        }
    }
}

/// A run just stored, and when (ms since the epoch).
struct Stored {
    run: Run,
    created_at_ms: i64,
}

/// Writes the batch's images while they decode, then stores the run: once this
/// answers, the run is stored with its batch and known to decode. On an error
/// the images may be left for the caller to discard.
async fn store_decoded(
    state: &AppState,
    id: Uuid,
    batch: &EncodedBatch,
    options: &RunOptions,
    session: Option<Uuid>,
) -> Result<(Stored, Arc<Batch>, f64), ApiError> {
    let written = Instant::now();
    let writing = async {
        let kept = state.runner.stored_frames(options, batch.frames.len());
        let outcome = state.store.write_inputs(id, batch, kept).await;
        (outcome, written.elapsed().as_secs_f64() * 1000.0)
    };
    // Decoding is CPU work: off the async threads.
    let (encoded, limits) = (batch.clone(), state.limits);
    let reads = state.runner.reads(options, batch.frames.len(), !batch.depth.is_empty());
    let decoding = async {
        let _turn = state.decoding.acquire().await;
        tokio::task::spawn_blocking(move || decode(&encoded, limits, &reads)).await
    };
    let ((stored, write_ms), decoded) = tokio::join!(writing, decoding);
    // The client's mistakes first: a bad batch is a 400 even on a full disk.
    let Decoded { batch, decode_ms } = decoded.map_err(|e| ApiError::Internal(format!("decoding stopped: {e}")))??;
    options.validate_for_frame(batch.width(), batch.height())?;
    stored?;
    let frames = FrameInfo {
        count: batch.frames.len() as u32,
        width: batch.width() as u32,
        height: batch.height() as u32,
    };
    let record = state
        .store
        .insert_run(NewRun {
            id,
            options,
            frames,
            session,
        })
        .await?;
    let stored = Stored {
        created_at_ms: record.created_at_ms,
        run: Run::from(record),
    };
    tracing::info!(run_id = %id, frames = frames.count, width = frames.width, height = frames.height,
        decode_ms, write_ms, "run accepted");
    Ok((stored, batch, decode_ms))
}

/// The `?wait=` asked for, within its bound.
fn checked_wait(params: WaitParams) -> Result<u64, ApiError> {
    match params.wait.unwrap_or(0) {
        wait if wait > MAX_WAIT_S => Err(ApiError::BadRequest(format!(
            "wait must be from 0 to {MAX_WAIT_S} seconds, got {wait}"
        ))),
        wait => Ok(wait),
    }
}

async fn wait_for(state: &AppState, run: Run, wait: Duration) -> Result<Run, ApiError> {
    let deadline = tokio::time::Instant::now() + wait;
    let mut shutdown = state.shutdown.clone();
    if let Some(mut done) = state.hub().done(run.id) {
        tokio::select! {
            _ = tokio::time::timeout_at(deadline, done.wait_for(|d| *d)) => {}
            _ = crate::runner::pool::stopped(&mut shutdown) => {}
        }
    }
    let mut run = current(state, run.id).await?.unwrap_or(run);
    // Under way on another replica: its row, until it ends.
    while state.store.is_shared() && !run.status.is_final() && tokio::time::Instant::now() < deadline {
        tokio::select! {
            _ = tokio::time::sleep_until(deadline.min(tokio::time::Instant::now() + ELSEWHERE_POLL)) => {}
            _ = crate::runner::pool::stopped(&mut shutdown) => break,
        }
        match current(state, run.id).await? {
            Some(now) => run = now,
            None => break,
        }
    }
    Ok(run)
}

/// How often `?wait=` reads the row of a run under way on another replica.
const ELSEWHERE_POLL: Duration = Duration::from_millis(100);

/// The run as stored, with live progress while it is active.
async fn current(state: &AppState, id: Uuid) -> Result<Option<Run>, ApiError> {
    let Some(record) = state.store.get_run(id).await? else {
        return Ok(None);
    };
    let mut run = Run::from(record);
    if !run.status.is_final() {
        if let Some(progress) = state.hub().progress(id) {
            run.progress = progress;
        }
    }
    Ok(Some(run))
}

fn queue_full(full: QueueFull) -> ApiError {
    ApiError::QueueFull {
        capacity: full.capacity,
        retry_after_s: RETRY_AFTER_S,
    }
}

/// Read a run.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = Uuid, Path, description = "The run's id"), WaitParams),
    responses(
        (status = 200, description = "The run (with `?wait=`, once it ended or the wait is over)", body = Run),
        (status = 400, description = "The id is not a UUID, or `wait` is out of range", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_run(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
    query: Result<Query<WaitParams>, QueryRejection>,
) -> Result<Json<Run>, ApiError> {
    let id = run_id(&path?.0)?;
    let wait = checked_wait(query?.0)?;
    let run = current(&state, id).await?.ok_or_else(|| no_run(id))?;
    // A client following a run holds one request instead of polling.
    let run = if wait > 0 && !run.status.is_final() {
        wait_for(&state, run, Duration::from_secs(wait)).await?
    } else {
        run
    };
    Ok(Json(run))
}

/// List runs, newest first.
#[utoipa::path(
    get,
    path = "/v1/runs",
    tag = "runs",
    params(ListParams),
    responses(
        (status = 200, description = "A page of runs", body = RunList),
        (status = 400, description = "A bad filter, limit or cursor", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn list_runs(
    State(state): State<AppState>,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Json<RunList>, ApiError> {
    let filter = parse_list_query(&query?.0)?;
    let page = state.store.list_runs(&filter).await?;
    let mut runs: Vec<Run> = page.runs.into_iter().map(Run::from).collect();
    for run in runs.iter_mut().filter(|r| !r.status.is_final()) {
        if let Some(progress) = state.hub().progress(run.id) {
            run.progress = progress;
        }
    }
    Ok(Json(RunList {
        runs,
        next_cursor: page.next.map(listing::encode_cursor),
    }))
}

fn parse_list_query(pairs: &[(String, String)]) -> Result<RunFilter, ApiError> {
    let query = listing::parse(
        pairs,
        RunStatus::parse,
        "queued, running, succeeded, failed or canceled",
        &["session"],
    )?;
    let session = match query.extra.as_slice() {
        [] => None,
        [(_, id)] => Some(
            Uuid::parse_str(id)
                .map_err(|_| ApiError::BadRequest(format!("session {id:?} is not a session id (a UUID)")))?,
        ),
        _ => return Err(ApiError::BadRequest("session may be given once".into())),
    };
    Ok(RunFilter {
        status: query.status,
        labels: query.labels,
        session,
        before: query.before,
        limit: query.limit,
    })
}

/// Cancel a queued or running run and delete what is stored for it.
#[utoipa::path(
    delete,
    path = "/v1/runs/{id}",
    tag = "runs",
    params(("id" = Uuid, Path, description = "The run's id")),
    responses(
        (status = 204, description = "Canceled (if it had not ended) and deleted"),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run", body = Problem, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn delete_run(
    State(state): State<AppState>,
    path: Result<Path<String>, PathRejection>,
) -> Result<StatusCode, ApiError> {
    let id = run_id(&path?.0)?;
    // The stored run goes first: if that fails, nothing changed and the client may retry;
    // a run canceled first and then not deleted would be run again at the next start.
    let deleted = state.store.delete_run(id).await?;
    let done = state.hub().done(id);
    let was_active = state.hub().cancel(id);
    if let Some(mut done) = done {
        // A running run stops at its next await; answer once its place in the queue is free.
        let _ = tokio::time::timeout(Duration::from_secs(5), done.wait_for(|d| *d)).await;
    }
    if !(was_active || deleted) {
        return Err(no_run(id));
    }
    tracing::info!(run_id = %id, was_active, "run deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// A request the memory budget cannot take: 413 when it never could, 429 while the runs
/// under way hold the budget. `what` names what needed the bytes.
pub(super) fn over_budget(over: OverBudget, what: &str) -> ApiError {
    let size = |bytes: u64| byte_size(bytes as usize);
    match over {
        OverBudget::NeverFits { need, total } => ApiError::PayloadTooLarge(format!(
            "this batch needs {} of memory for {what}, more than the whole memory budget of {} \
             (--memory-budget); send smaller or fewer images",
            size(need),
            size(total)
        )),
        OverBudget::NotNow { need, free, total } => ApiError::MemoryFull {
            detail: format!(
                "the memory budget is taken by the runs under way: {what} needs {}, {} of {} is free \
                 (--memory-budget)",
                size(need),
                size(free),
                size(total)
            ),
            retry_after_s: RETRY_AFTER_S,
        },
    }
}

/// `64 MiB`, `1.5 MiB`, `900 bytes`.
pub(super) fn byte_size(bytes: usize) -> String {
    match bytes {
        b if b >= 1 << 20 => format!("{} MiB", trim_float(b as f64 / (1 << 20) as f64)),
        b if b >= 1 << 10 => format!("{} KiB", trim_float(b as f64 / (1 << 10) as f64)),
        b => format!("{b} bytes"),
    }
}

fn trim_float(v: f64) -> String {
    let text = format!("{v:.1}");
    text.strip_suffix(".0").map(str::to_string).unwrap_or(text)
}

/// Parses a run id from the path; anything else is an unknown run.
pub(super) fn run_id(text: &str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(text).map_err(|_| ApiError::NotFound(format!("there is no run {text:?} (run ids are UUIDs)")))
}

pub(super) fn no_run(id: Uuid) -> ApiError {
    ApiError::NotFound(format!("there is no run {id}"))
}

#[cfg(test)]
mod tests {
    use super::super::batch_body::read_json;
    use super::*;

    fn pairs(list: &[(&str, &str)]) -> Vec<(String, String)> {
        list.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn sizes_read_as_people_write_them() {
        assert_eq!(byte_size(64 << 20), "64 MiB");
        assert_eq!(byte_size(3 << 19), "1.5 MiB");
        assert_eq!(byte_size(2048), "2 KiB");
        assert_eq!(byte_size(900), "900 bytes");
    }

    #[test]
    fn list_filters_are_the_runs() {
        let filter = parse_list_query(&pairs(&[("status", "succeeded"), ("label", "drone_id:d7")])).unwrap();
        assert_eq!(filter.status, Some(RunStatus::Succeeded));
        assert_eq!(filter.labels, vec![("drone_id".to_string(), "d7".to_string())]);
        let error = parse_list_query(&pairs(&[("status", "done")])).unwrap_err().to_string();
        assert!(error.contains("queued, running"), "{error}");
    }

    #[test]
    fn json_batches_need_base64_frames() {
        let error = read_json(br#"{"frames": ["not base64!"]}"#).unwrap_err();
        assert_eq!(error.status(), StatusCode::BAD_REQUEST);
        assert!(error.to_string().contains("frames[0]"));
        let (_, options) = read_json(br#"{"frames": [], "options": {"eta": 7}}"#).unwrap();
        let error = BatchOf::Run.options(options).unwrap_err();
        assert_eq!(error.status(), StatusCode::UNPROCESSABLE_ENTITY);
    }
}
