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
    pub warnings: Vec<Warning>,
}

/// Something a run could not do as asked, and what it did instead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Warning {
    /// Stable: clients may branch on it.
    pub code: WarningCode,
    /// What happened, in words (may change between versions).
    pub message: String,
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl Warning {
    pub fn new(code: WarningCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }
}

/// The kinds of [`Warning`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum WarningCode {
    /// The method asked for needs a backend that is not configured; another method ran.
    MethodFallback,
    /// No depth for the decision frame: geometric hazards were not looked for.
    NoDepth,
    /// The depth of one frame failed; that frame has none.
    DepthFailed,
    /// A detection pass failed; its hazards are missing.
    DetectorFailed,
    /// A detection pass gave only part of its answer (objects or masks skipped).
    DetectorPartial,
    /// The VLM's unsafe boxes (`vlm-boxes` method) failed.
    VlmBoxesFailed,
    /// Agent 1's pad assessment failed; the earlier hazard map and prompts were kept.
    RefineFailed,
    /// Some of agent 1's samples failed; the others decided.
    VlmSamplesFailed,
    /// Agent 2's ranking failed or was short; the heuristic order filled in.
    RankingFallback,
    /// The candidate radius from the pad box was out of bounds and was brought in.
    RadiusBounded,
}
