//! `GET /v1/runs/{id}/artifacts/{name}`: a run's pictures, drawn from what it stored when
//! first fetched, then kept; answered with a tag that never changes.

use axum::body::Bytes;
use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use uuid::Uuid;

use super::runs::{byte_size, no_run, over_budget, run_id};
use super::{ApiError, AppState, Problem};
use crate::domain::RunStatus;
use crate::runner::budget::OverBudget;
use crate::runner::stages::pictures::{PictureError, StoredImages};
use crate::store::{artifact_name, FrameInfo, Ingredients, ARTIFACT_NAMES};

/// What drawing a picture holds a pixel at most: the decision frame and its depth as
/// decoded, the masks, the picture and its PNG (no more than a run's share of a pixel,
/// so a picture of a run that fitted fits).
const PICTURE_BYTES_PER_PIXEL: u64 = 32;

/// A stored picture of a run, as PNG.
#[utoipa::path(
    get,
    path = "/v1/runs/{id}/artifacts/{name}",
    tag = "runs",
    params(
        ("id" = Uuid, Path, description = "The run's id"),
        ("name" = String, Path, description = "safety_map, depth, gradient_mask, detector_mask, \
            detector_mask_refined, height_map, overlay_initial, overlay, motion, candidates_overlay, ranked_overlay or \
            no_candidate_overlay"),
    ),
    responses(
        (status = 200, description = "The picture (drawn when first fetched, then kept); `ETag` and \
            `Cache-Control: immutable`", content_type = "image/png"),
        (status = 304, description = "The picture has not changed (`If-None-Match` names its `ETag`)"),
        (status = 400, description = "The id is not a UUID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such run, name, or picture of this run", body = Problem,
            content_type = "application/problem+json"),
        (status = 422, description = "The decision frame or depth map the run was posted with does not decode \
            (a run that did not look at it checked only its header)", body = Problem,
            content_type = "application/problem+json"),
        (status = 429, description = "Drawing the picture does not fit in the memory budget now", body = Problem,
            content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
        (status = 503, description = "Drawing the picture needs more than the whole memory budget", body = Problem,
            content_type = "application/problem+json"),
    ),
    security((), ("bearer" = []))
)]
pub async fn get_artifact(
    State(state): State<AppState>,
    path: Result<Path<(String, String)>, PathRejection>,
    request_headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (id, name) = path?.0;
    let id = run_id(&id)?;
    let name = artifact_name(&name).ok_or_else(|| {
        ApiError::NotFound(format!(
            "there is no artifact called {name:?}; the names are {}",
            ARTIFACT_NAMES.join(", ")
        ))
    })?;
    // A run's picture never changes once it exists: its tag is the run and the name.
    let etag = format!("\"{}-{name}\"", id.simple());
    if let Some(png) = state.store.artifact(id, name).await? {
        return Ok(picture(png, &etag, &request_headers));
    }
    let run = state.store.get_run(id).await?.ok_or_else(|| no_run(id))?;
    let made: Vec<String> = run
        .result
        .map(|r| r.artifacts.into_iter().map(|a| a.name).collect())
        .unwrap_or_default();
    if run.status == RunStatus::Succeeded && made.iter().any(|m| m == name) {
        if let Some(png) = draw_picture(&state, id, &run.frames, name).await? {
            return Ok(picture(png, &etag, &request_headers));
        }
    }
    Err(ApiError::NotFound(if run.status == RunStatus::Succeeded {
        format!("run {id} has no {name}; it has {}", made.join(", "))
    } else {
        format!("run {id} is {}; pictures exist once it succeeded", run.status.as_str())
    }))
}

/// Draws picture `name` of the finished run `id` from what it stored, and keeps it;
/// None when the run stored nothing to draw it from. Drawing holds its share of the
/// memory budget, like a run.
async fn draw_picture(
    state: &AppState,
    id: Uuid,
    frames: &FrameInfo,
    name: &'static str,
) -> Result<Option<Bytes>, ApiError> {
    let need = frames.width as u64 * frames.height as u64 * PICTURE_BYTES_PER_PIXEL;
    let _lease = state.budget.try_lease(need).map_err(|over| match over {
        OverBudget::NeverFits { need, total } => ApiError::AtLimit(format!(
            "drawing {name} needs {} of memory, more than the whole memory budget of {} (--memory-budget)",
            byte_size(need as usize),
            byte_size(total as usize)
        )),
        not_now => over_budget(not_now, &format!("drawing {name}")),
    })?;
    let Some(ingredients) = state.store.picture_ingredients(id, frames.count as usize, name).await? else {
        return Ok(None);
    };
    let limits = state.limits;
    let drawn = state
        .runner
        .cpu
        .run(move || {
            let Ingredients {
                recipe,
                frame,
                depth,
                masks,
            } = ingredients;
            let images = StoredImages {
                decision_frame: &frame,
                decision_depth: depth.as_deref(),
                masks: &masks,
            };
            recipe.load(images, limits, name).map(|pictures| pictures.draw(name))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("drawing {name} of run {id} stopped: {e}")))?
        .map_err(|e| match e {
            PictureError::Posted(e) => ApiError::Undecodable(format!("{name} of run {id} cannot be drawn: {e}")),
            PictureError::Stored(e) => {
                ApiError::Internal(format!("the stored pictures of run {id} cannot be read: {e}"))
            }
        })?;
    let Some(png) = drawn.map(Bytes::from) else {
        return Ok(None);
    };
    // Kept for the next fetch, after this answer (the write is synced); a failure to
    // keep it costs only a redraw then.
    let (store, kept) = (state.store.clone(), png.clone());
    tokio::spawn(async move {
        if let Err(error) = store.put_artifact(id, name, kept).await {
            tracing::warn!(run_id = %id, name, %error, "could not keep a drawn picture");
        }
    });
    Ok(Some(png))
}

/// A picture's answer: 304 when the client holds this `etag`, else the PNG, both
/// cacheable for good (a deleted run's URL answers 404).
fn picture(png: Bytes, etag: &str, request_headers: &HeaderMap) -> Response {
    let held = request_headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|tag| {
            let tag = tag.trim();
            tag == "*" || tag.trim_start_matches("W/") == etag
        });
    let headers = [
        (header::ETAG, etag.to_string()),
        (
            header::CACHE_CONTROL,
            "private, max-age=31536000, immutable".to_string(),
        ),
    ];
    if held {
        return (StatusCode::NOT_MODIFIED, headers).into_response();
    }
    (headers, [(header::CONTENT_TYPE, "image/png")], png).into_response()
}
