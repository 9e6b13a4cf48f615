//! The `result` object of a run (docs/api.md), shared by CLI, server and evaluator.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::candidates::Candidate;
use super::elevation::GroundFit;
use super::ground_candidates::PadGround;
use super::motion::MotionReport;
use super::options::{Method, RequiredCoverage};
use super::ranking::RankedZone;

/// Who decided the pad verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PadSource {
    /// VLM agent 1 (majority over `vlm_samples`).
    Vlm,
    /// Hazards covering the pad box in the final safety map.
    Geometry,
    /// A moving object is predicted to reach the pad within the motion horizon.
    Motion,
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
    /// Where the pad lies on the ground (with a camera and a pad box).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<PadGround>,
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
    /// Share of the decision frame's pixels that are unsafe in the final map; null when
    /// no hazard source ran (nothing was measured).
    pub unsafe_fraction: Option<f64>,
    /// Radius of the candidate circles, in pixels (with a camera: of a ground disk seen at
    /// the principal point).
    pub radius_px: f64,
    /// Radius of the candidate disks on the ground, metres (with a camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_radius_m: Option<f64>,
    /// How the depth was tied to the ground (with a camera and depth, for the methods that
    /// measure elevation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_fit: Option<GroundFit>,
    /// Feasible circles (safe ratio >= eta) in heuristic order, at most `top_k`.
    pub candidates: Vec<Candidate>,
    /// Ranked drop zones, at most `top_n`; empty when nothing is feasible.
    pub zones: Vec<RankedZone>,
    pub artifacts: Vec<ArtifactRef>,
    /// What moved over the batch's last frames, where it is going, and the drift
    /// (absent when motion was not looked for: disabled, or a batch of one frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<MotionReport>,
    /// Wall time of each stage that ran, and `total`, in milliseconds.
    pub timings_ms: BTreeMap<String, f64>,
    /// Which hazard sources this run looked with, and what that left unseen.
    pub coverage: Coverage,
    /// Backends that failed or were absent, and what was used instead.
    pub warnings: Vec<Warning>,
}

/// What a run looked with. A hazard the run had no source for is not in its
/// safety map: `unseen` says which kinds, and the zones are safe only from what was seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Coverage {
    /// Raised or uneven ground (steps, decks, roofs), from depth.
    pub geometry: GeometryCoverage,
    /// Objects on the ground (people, vehicles, animals, balls, hoses), from a detector,
    /// the VLM or the client's hazard mask.
    pub semantic: SemanticCoverage,
    /// Whether VLM agent 1 answered (pad verdict, refined hazard list).
    pub vlm: bool,
    /// Whether motion was looked for over the batch's last frames (false in runs stored
    /// before it was recorded).
    #[serde(default)]
    #[schema(required = true)]
    pub motion: bool,
    /// The kinds of hazard this run could not see, in words; empty when it saw all kinds.
    pub unseen: Vec<String>,
}

impl Coverage {
    /// True when at least one hazard source ran.
    pub fn checked_anything(&self) -> bool {
        self.geometry.checked || self.semantic.checked
    }

    /// The kinds of `required` this run did not look with, in the order asked.
    pub fn missing(&self, required: &[RequiredCoverage]) -> Vec<RequiredCoverage> {
        required
            .iter()
            .copied()
            .filter(|kind| !self.looked_with(*kind))
            .collect()
    }

    /// True when the run may answer zones and a pad verdict: it looked with something, and
    /// with every kind `required`.
    pub fn answers(&self, required: &[RequiredCoverage]) -> bool {
        self.checked_anything() && self.missing(required).is_empty()
    }

    fn looked_with(&self, kind: RequiredCoverage) -> bool {
        match kind {
            RequiredCoverage::Depth => self.geometry.checked,
            RequiredCoverage::Elevation => self.geometry.elevation,
            RequiredCoverage::Semantic => self.semantic.checked,
            RequiredCoverage::Vlm => self.vlm,
            RequiredCoverage::Motion => self.motion,
        }
    }
}

/// Geometric hazards: looked for or not, and on whose depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GeometryCoverage {
    pub checked: bool,
    /// Heights above the ground were measured too (a camera and a trusted ground fit),
    /// else only depth gradients.
    pub elevation: bool,
    /// `client` (depth maps posted with the frames) or `model` (the depth model); null when not checked.
    pub depth: Option<DepthSource>,
}

/// Where a run's depth came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DepthSource {
    Client,
    Model,
}

/// Semantic hazards: looked for or not, by what, with which words.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SemanticCoverage {
    pub checked: bool,
    /// Null when not checked.
    pub source: Option<SemanticSource>,
    /// The prompts of the last detection pass that answered (detector sources only).
    pub vocabulary: Option<Vec<String>>,
}

/// What found a run's semantic hazards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SemanticSource {
    /// The open-vocabulary detector with the run's prompts.
    Detector,
    /// The detector's flat ground, everything else unsafe.
    FlatGround,
    /// The VLM's own unsafe boxes.
    VlmBoxes,
    /// Only the hazard mask the client sent.
    ClientMask,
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
    /// No semantic source ran: people, vehicles and objects on the ground cannot be seen.
    SemanticUnchecked,
    /// No hazard source ran at all: no zones and no pad verdict are given.
    NothingChecked,
    /// The run did not look with a kind its `require` option names (the message names
    /// them): no zones, no candidates and no pad verdict are given.
    CoverageBelowRequired,
    /// The run's `preference` was not used (ranking by preference needs agent 2).
    PreferenceIgnored,
    /// Elevation hazards need the `camera` option: only depth gradients judged the ground.
    NoCamera,
    /// The depth could not be tied to the ground with confidence: elevation hazards were skipped.
    GroundFitWeak,
    /// The depth could not pin the camera's pitch: the message says how far the
    /// answer's metres may be off at the bounds of `camera.attitude_prior_deg`.
    PoseUncertain,
    /// An option that needs `camera` (`drop_radius_m`) was given without one and not used.
    CameraOptionIgnored,
    /// The semantic hazards came from a closed-vocabulary detector (the local YOLOX): it
    /// sees only its classes. The message names the detector.
    ClosedVocabulary,
    /// A prompt (or the pad) is not in the detector's closed vocabulary: it was not looked for.
    OutsideVocabulary,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run that looked with geometry (`elevation` too, when asked), semantic, the VLM
    /// and motion as given.
    fn coverage(geometry: bool, elevation: bool, semantic: bool, vlm: bool, motion: bool) -> Coverage {
        Coverage {
            geometry: GeometryCoverage {
                checked: geometry,
                elevation,
                depth: geometry.then_some(DepthSource::Client),
            },
            semantic: SemanticCoverage {
                checked: semantic,
                source: semantic.then_some(SemanticSource::Detector),
                vocabulary: None,
            },
            vlm,
            motion,
            unseen: Vec::new(),
        }
    }

    #[test]
    fn each_required_kind_is_met_by_its_own_coverage_and_missing_without_it() {
        let everything = coverage(true, true, true, true, true);
        for kind in RequiredCoverage::ALL {
            assert!(everything.missing(&[kind]).is_empty(), "{kind}");
            let without = match kind {
                // No heights without depth either.
                RequiredCoverage::Depth => coverage(false, false, true, true, true),
                RequiredCoverage::Elevation => coverage(true, false, true, true, true),
                RequiredCoverage::Semantic => coverage(true, true, false, true, true),
                RequiredCoverage::Vlm => coverage(true, true, true, false, true),
                RequiredCoverage::Motion => coverage(true, true, true, true, false),
            };
            assert_eq!(without.missing(&[kind]), [kind]);
            assert!(!without.answers(&[kind]) && without.answers(&[]), "{kind}");
        }
    }

    #[test]
    fn the_missing_kinds_come_in_the_order_asked() {
        let gradient_only = coverage(true, false, false, false, false);
        let asked = [
            RequiredCoverage::Vlm,
            RequiredCoverage::Depth,
            RequiredCoverage::Semantic,
        ];
        assert_eq!(
            gradient_only.missing(&asked),
            [RequiredCoverage::Vlm, RequiredCoverage::Semantic]
        );
    }

    #[test]
    fn a_run_that_checked_nothing_never_answers_whatever_it_requires() {
        let nothing = coverage(false, false, false, true, true);
        assert!(!nothing.answers(&[]));
        assert!(!nothing.answers(&[RequiredCoverage::Vlm]));
    }

    #[test]
    fn a_result_stored_before_motion_was_recorded_reads_as_not_looked_for() {
        let mut stored = serde_json::to_value(coverage(true, false, false, false, true)).unwrap();
        stored.as_object_mut().unwrap().remove("motion");
        let read: Coverage = serde_json::from_value(stored).unwrap();
        assert!(!read.motion);
    }
}
