//! Step 7: the zones, ranked by agent 2 by the user's preference when the
//! plan says so, else in the heuristic order; the overlay agent 2 sees is
//! drawn here only when agent 2 runs, timed with the stage that needs it.

use std::sync::Arc;

use image::RgbImage;

use super::decision_frame;
use crate::backends::{CandidateForRanking, RankingRequest, Vlm};
use crate::pipeline::candidates::Candidate;
use crate::pipeline::decode::Batch;
use crate::pipeline::options::RunOptions;
use crate::pipeline::ranking::{self, RankedZone};
use crate::pipeline::result::WarningCode;
use crate::pipeline::{render, Mask};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// The ranked zones.
pub struct Ranked {
    pub zones: Vec<RankedZone>,
}

/// Ranks `feasible` (agent 2 when `by_agent`, else the heuristic order).
pub async fn rank(
    runner: &Runner,
    batch: &Arc<Batch>,
    final_unsafe: &Arc<Mask>,
    feasible: &[Candidate],
    by_agent: bool,
    options: &RunOptions,
    run: &mut RunState<'_>,
) -> Result<Ranked, RunError> {
    let (width, height) = (batch.width(), batch.height());
    let vlm = match &runner.backends.vlm {
        Some(vlm) if by_agent && !feasible.is_empty() => vlm,
        _ => {
            let zones = run
                .timed(Stage::Rank, async {
                    ranking::heuristic_zones(feasible, options.top_n, width, height)
                })
                .await;
            return Ok(Ranked { zones });
        }
    };
    let draw = {
        let (decision, final_unsafe, feasible) =
            (decision_frame(batch)?.clone(), final_unsafe.clone(), feasible.to_vec());
        move || {
            Arc::new(render::candidates_overlay(
                &render::safety_overlay(&decision, &final_unsafe),
                &feasible,
            ))
        }
    };
    let (ranked, warning) = run
        .timed(Stage::Rank, async {
            let candidates_overlay = runner.cpu(draw).await?;
            let (zones, warning) =
                by_agent_or_heuristic(vlm.as_ref(), batch, feasible, &candidates_overlay, options).await;
            let ranked = Ranked { zones };
            Ok::<_, RunError>((ranked, warning))
        })
        .await?;
    if let Some(warning) = warning {
        run.warn(WarningCode::RankingFallback, warning);
    }
    Ok(ranked)
}

/// Agent 2's order when it answers; the heuristic order fills in with a warning
/// when it fails or gives fewer valid zones than asked.
async fn by_agent_or_heuristic(
    vlm: &dyn Vlm,
    batch: &Arc<Batch>,
    feasible: &[Candidate],
    candidates_overlay: &Arc<RgbImage>,
    options: &RunOptions,
) -> (Vec<RankedZone>, Option<String>) {
    let (width, height) = (batch.width(), batch.height());
    let heuristic = || ranking::heuristic_zones(feasible, options.top_n, width, height);
    let request = RankingRequest {
        frames: batch.decoded_frames(),
        candidates_overlay: candidates_overlay.clone(),
        candidates: feasible
            .iter()
            .map(|c| CandidateForRanking {
                index: c.index,
                cx_norm: c.cx / width as f64,
                cy_norm: c.cy / height as f64,
                r_norm_w: c.r / width as f64,
                r_norm_h: c.r / height as f64,
                safe_ratio: c.safe_ratio,
                ground: c.ground.clone(),
            })
            .collect(),
        preference: options.preference.clone(),
        top_n: options.top_n,
    };
    match vlm.rank_zones(&request).await {
        Ok(chosen) => {
            let zones = ranking::merge_ranking(&chosen, feasible, options.top_n, width, height);
            let from_vlm = zones.iter().filter(|z| z.source == ranking::ZoneSource::Vlm).count();
            let warning = (from_vlm < zones.len()).then(|| {
                format!(
                    "the VLM ranked {from_vlm} valid zones of {}; the rest come from the heuristic order",
                    zones.len()
                )
            });
            (zones, warning)
        }
        Err(error) => (
            heuristic(),
            Some(format!(
                "the VLM's ranking failed ({error}); zones are in the heuristic order"
            )),
        ),
    }
}
