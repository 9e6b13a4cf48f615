//! Ranked drop zones (METHOD.md, step 7): the heuristic ranking, and the
//! merge of a VLM's choice with it.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::candidates::Candidate;

/// Who put a zone at its rank.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ZoneSource {
    Vlm,
    Heuristic,
}

/// A drop zone as returned to the caller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RankedZone {
    /// 1 = best.
    pub rank: usize,
    /// The candidate's lattice index.
    pub index: usize,
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
    pub safe_ratio: f64,
    /// Why it is at this rank, 1-2 sentences.
    pub reason: String,
    pub source: ZoneSource,
}

/// The first `top_n` feasible candidates, each with a short reason.
pub fn heuristic_zones(ordered: &[Candidate], top_n: usize, width: usize, height: usize) -> Vec<RankedZone> {
    let _ = (ordered, top_n, width, height);
    todo!("pipeline helper")
}

/// A VLM's ranking (`(index, reason)`, best first) checked against the feasible
/// candidates: unknown or repeated indices are dropped, and missing places are
/// filled from the heuristic order (`source: heuristic`).
pub fn merge_ranking(
    chosen: &[(usize, String)],
    ordered: &[Candidate],
    top_n: usize,
    width: usize,
    height: usize,
) -> Vec<RankedZone> {
    let _ = (chosen, ordered, top_n, width, height);
    todo!("pipeline helper")
}
