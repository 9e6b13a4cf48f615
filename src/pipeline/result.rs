//! The `result` object of a run (API.md), shared by CLI, server and evaluator.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::candidates::Candidate;
use super::options::Method;
use super::ranking::RankedZone;

/// Who decided the pad verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PadSource {
    /// VLM agent 1 (majority over `vlm_samples`).
    Vlm,
    /// Hazards covering the pad box in the final safety map.
    Geometry,
    /// No pad box and no VLM: nothing to judge.
    Unknown,
}

/// The primary pad decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PadVerdict {
    /// Safe for the drop now; null when it cannot be judged.
    pub safe: Option<bool>,
    pub source: PadSource,
    /// The pad box `[x, y, w, h]` in pixels of the decision frame, when known.
    pub bbox: Option<[f64; 4]>,
    /// Share of VLM samples agreeing with the verdict (VLM verdicts only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f64>,
}

/// The prompt lists before and after refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Prompts {
    pub initial: Vec<String>,
    /// The list after the last refinement round; null when no refinement ran.
    pub refined: Option<Vec<String>>,
}

/// A stored picture of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArtifactRef {
    pub name: String,
    /// Where to fetch it (relative URL on the server, file name offline).
    pub url: String,
}

/// Everything a succeeded run answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunResult {
    /// The method that actually ran (after degradation for missing backends).
    pub method: Method,
    pub pad: PadVerdict,
    pub scene_description: Option<String>,
    pub future_prediction: Option<String>,
    pub reasoning: Option<String>,
    pub prompts: Prompts,
    /// Share of the decision frame's pixels that are unsafe in the final map.
    pub unsafe_fraction: f64,
    /// Radius of the candidate circles, in pixels.
    pub radius_px: f64,
    /// Feasible circles (safe ratio >= eta) in heuristic order, at most `top_k`.
    pub candidates: Vec<Candidate>,
    /// Ranked drop zones, at most `top_n`; empty when nothing is feasible.
    pub zones: Vec<RankedZone>,
    pub artifacts: Vec<ArtifactRef>,
    /// Wall time of each stage that ran, and `total`, in milliseconds.
    pub timings_ms: BTreeMap<String, f64>,
    /// Backends that failed or were absent, and what was used instead.
    pub warnings: Vec<String>,
}
