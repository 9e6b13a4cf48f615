//! What a run looked with, and what that left unseen: the answer's
//! `coverage` and the warnings that say it in words. A safety answer must
//! not read "safe" where nothing was looked at.

use crate::backends::Backends;
use crate::pipeline::options::{Method, RequiredCoverage, RunOptions};
use crate::pipeline::result::{
    Coverage, DepthSource, GeometryCoverage, SemanticCoverage, SemanticSource, Warning, WarningCode,
};
use crate::runner::plan::Semantic;

/// What raised ground is, in the words of `unseen`.
const GEOMETRIC_KINDS: &str = "raised or uneven ground (steps, decks, roofs, walls)";
/// What depth gradients alone miss, in the words of `unseen`.
const RAISED_FLAT_KINDS: &str = "raised flat surfaces (deck and roof tops, car roofs): heights need a camera";
/// What objects are.
const SEMANTIC_KINDS: &str = "people, vehicles, animals and objects on the ground";

/// What the stages of one run found, for its coverage.
pub struct Looked {
    /// The gradient step ran on the decision frame's depth.
    pub geometry: bool,
    /// Heights above the ground were measured (a camera and a trusted ground fit).
    pub elevation: bool,
    /// The depth came from the client (else from the model).
    pub client_depth: bool,
    pub semantic: Option<SemanticSource>,
    pub vocabulary: Option<Vec<String>>,
    /// The prompts the detector has no class for.
    pub outside_vocabulary: Vec<String>,
    /// Agent 1 answered.
    pub vlm: bool,
    /// The motion stage compared the batch's last frames.
    pub motion: bool,
}

/// The coverage of a run.
pub fn of_run(looked: Looked) -> Coverage {
    let mut unseen = Vec::new();
    if !looked.geometry {
        unseen.push(GEOMETRIC_KINDS.to_string());
    } else if !looked.elevation {
        unseen.push(RAISED_FLAT_KINDS.to_string());
    }
    if looked.semantic.is_none() {
        unseen.push(SEMANTIC_KINDS.to_string());
    } else if !looked.outside_vocabulary.is_empty() {
        unseen.push(format!(
            "{}: not in the detector's vocabulary",
            looked.outside_vocabulary.join(", ")
        ));
    }
    Coverage {
        geometry: GeometryCoverage {
            checked: looked.geometry,
            elevation: looked.geometry && looked.elevation,
            depth: looked.geometry.then_some(if looked.client_depth {
                DepthSource::Client
            } else {
                DepthSource::Model
            }),
        },
        semantic: SemanticCoverage {
            checked: looked.semantic.is_some(),
            source: looked.semantic,
            vocabulary: looked.semantic.and(looked.vocabulary),
        },
        vlm: looked.vlm,
        motion: looked.motion,
        unseen,
    }
}

/// What the coverage leaves to say: nothing checked, a kind the options `require` not
/// looked with, semantic hazards not checked, a preference that was not used. (A missing
/// depth is said by the depth stage.)
/// `planned` is where the run's method looks for semantic hazards.
pub fn warnings(
    coverage: &Coverage,
    backends: &Backends,
    planned: Semantic,
    options: &RunOptions,
    ranked_by_agent: bool,
) -> Vec<Warning> {
    let mut warnings = Vec::new();
    if !coverage.checked_anything() {
        warnings.push(Warning::new(
            WarningCode::NothingChecked,
            "nothing was checked: there was no depth (send a depth map with each frame, or configure a depth \
             model) and no semantic hazards (configure a detector, or send a hazard mask); no zone and no pad \
             verdict are given",
        ));
    } else if !coverage.semantic.checked {
        let why = match (backends.detector.is_some(), planned) {
            (false, _) => "no detector is configured and no hazard mask was sent",
            (true, Semantic::None) => {
                "the method does not look for them; the configured detector is used by methods detector+geometry and \
                 seesay"
            }
            (true, _) => "the detector gave no answer",
        };
        warnings.push(Warning::new(
            WarningCode::SemanticUnchecked,
            format!(
                "semantic hazards were not checked ({why}): {SEMANTIC_KINDS} cannot be seen; the zones are \
                 clear only of {GEOMETRIC_KINDS}"
            ),
        ));
    }
    let missing = coverage.missing(&options.require);
    if !missing.is_empty() {
        let names: Vec<&str> = missing.iter().map(|kind| kind.name()).collect();
        let remedies: Vec<&str> = missing.iter().map(|kind| remedy(*kind)).collect();
        warnings.push(Warning::new(
            WarningCode::CoverageBelowRequired,
            format!(
                "the run did not look with {}, which its options require ({}); no zone, no candidate and no pad \
                 verdict are given",
                names.join(", "),
                remedies.join("; ")
            ),
        ));
    }
    if let Some(preference) = options.preference.as_deref().map(str::trim).filter(|p| !p.is_empty()) {
        if !ranked_by_agent {
            warnings.push(Warning::new(
                WarningCode::PreferenceIgnored,
                format!(
                    "the preference {preference:?} was not used: ranking by preference needs the VLM's agent 2 \
                     (method seesay); the zones are in the heuristic order"
                ),
            ));
        }
    }
    warnings
}

/// What a run needs to look with `kind`, in the words of the `coverage_below_required` warning.
fn remedy(kind: RequiredCoverage) -> &'static str {
    match kind {
        RequiredCoverage::Depth => "depth: send a depth map with each frame, or configure a depth model",
        RequiredCoverage::Elevation => {
            "elevation: send depth and the camera option, with a method that measures heights (geometry, \
             detector+geometry, seesay); a weak ground fit skips it"
        }
        RequiredCoverage::Semantic => {
            "semantic: configure a detector (methods detector+geometry, seesay), or send a hazard mask"
        }
        RequiredCoverage::Vlm => "vlm: configure a VLM and run method seesay; agent 1 must answer",
        RequiredCoverage::Motion => "motion: set motion.enabled and send at least 2 frames",
    }
}

/// One line for the pictures: the method and what the run could not see.
pub fn caption(method: Method, coverage: &Coverage) -> String {
    if coverage.unseen.is_empty() {
        format!("method {method}")
    } else {
        format!("method {method} · not checked: {}", coverage.unseen.join("; "))
    }
}

/// What the configured backends can see, for `/readyz` and the start-up log.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct ConfiguredCoverage {
    /// How geometric hazards are found: from the client's depth maps, or also from the depth model.
    pub geometry: String,
    /// How semantic hazards are found; null: only from a hazard mask a client sends.
    pub semantic: Option<String>,
    /// The VLM of the agents; null: no pad verdict by VLM, no ranking by preference.
    pub vlm: Option<String>,
    /// What runs cannot see with this configuration, in words.
    pub unseen: Vec<String>,
}

impl ConfiguredCoverage {
    pub fn of(backends: &Backends) -> Self {
        let mut unseen = Vec::new();
        let geometry = match &backends.depth {
            Some(model) => format!(
                "from the client's depth maps, else the depth model {}",
                model.describe()
            ),
            None => {
                unseen.push(format!("{GEOMETRIC_KINDS}, in runs sent without depth maps"));
                "from the client's depth maps only (no depth model)".to_string()
            }
        };
        let semantic = backends.detector.as_ref().map(|d| d.describe());
        if semantic.is_none() {
            unseen.push(format!(
                "{SEMANTIC_KINDS}, unless a client sends a hazard mask (no detector)"
            ));
        }
        let vlm = backends.vlm.as_ref().map(|v| v.describe());
        if vlm.is_none() {
            unseen.push("a preference for the zones, and the VLM's judgement of the pad (no VLM)".to_string());
        }
        Self {
            geometry,
            semantic,
            vlm,
            unseen,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn looked(geometry: bool, semantic: Option<SemanticSource>) -> Looked {
        Looked {
            geometry,
            elevation: geometry,
            client_depth: true,
            semantic,
            vocabulary: Some(vec!["person".into()]),
            outside_vocabulary: Vec::new(),
            vlm: false,
            motion: false,
        }
    }

    #[test]
    fn prompts_outside_the_vocabulary_are_named_as_unseen() {
        let coverage = of_run(Looked {
            outside_vocabulary: vec!["garden hose".into(), "awning-tricycle".into()],
            ..looked(true, Some(SemanticSource::Detector))
        });
        assert!(coverage.semantic.checked);
        let named = coverage.unseen.iter().find(|u| u.contains("vocabulary")).unwrap();
        assert!(named.contains("garden hose, awning-tricycle"), "{named}");
    }

    #[test]
    fn a_run_that_looked_with_nothing_says_so_and_names_what_to_send() {
        let coverage = of_run(looked(false, None));
        assert!(!coverage.checked_anything());
        assert_eq!(coverage.unseen.len(), 2);
        let warnings = warnings(
            &coverage,
            &Backends::default(),
            Semantic::None,
            &RunOptions::default(),
            false,
        );
        assert_eq!(warnings.len(), 1);
        assert_eq!(warnings[0].code, WarningCode::NothingChecked);
        assert!(warnings[0].message.contains("depth map") && warnings[0].message.contains("detector"));
    }

    #[test]
    fn a_gradient_run_says_semantic_hazards_were_not_checked() {
        let coverage = of_run(looked(true, None));
        assert_eq!(coverage.geometry.depth, Some(DepthSource::Client));
        assert_eq!(
            coverage.semantic.vocabulary, None,
            "no vocabulary without a semantic source"
        );
        let codes: Vec<WarningCode> = warnings(
            &coverage,
            &Backends::default(),
            Semantic::None,
            &RunOptions::default(),
            false,
        )
        .into_iter()
        .map(|w| w.code)
        .collect();
        assert_eq!(codes, [WarningCode::SemanticUnchecked]);
    }

    #[test]
    fn a_kind_required_and_not_looked_with_is_named_with_what_gives_it() {
        let coverage = of_run(looked(true, None));
        let options = RunOptions {
            require: vec![
                RequiredCoverage::Depth,
                RequiredCoverage::Semantic,
                RequiredCoverage::Motion,
            ],
            ..RunOptions::default()
        };
        let found = warnings(&coverage, &Backends::default(), Semantic::None, &options, false);
        let below: Vec<&Warning> = found
            .iter()
            .filter(|w| w.code == WarningCode::CoverageBelowRequired)
            .collect();
        assert_eq!(below.len(), 1, "{found:?}");
        let message = &below[0].message;
        assert!(
            message.contains("did not look with semantic, motion, which"),
            "{message}"
        );
        assert!(
            message.contains("detector") && message.contains("motion.enabled"),
            "{message}"
        );
        assert!(!message.contains("depth map"), "depth was looked with: {message}");

        let met = RunOptions {
            require: vec![RequiredCoverage::Depth],
            ..RunOptions::default()
        };
        let found = warnings(&coverage, &Backends::default(), Semantic::None, &met, false);
        assert!(
            found.iter().all(|w| w.code != WarningCode::CoverageBelowRequired),
            "{found:?}"
        );
    }

    #[test]
    fn a_preference_without_agent_2_is_named() {
        let coverage = of_run(looked(true, Some(SemanticSource::Detector)));
        let options = RunOptions {
            preference: Some("close to the garage door".into()),
            ..RunOptions::default()
        };
        let found = warnings(&coverage, &Backends::default(), Semantic::Detector, &options, false);
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].code, WarningCode::PreferenceIgnored);
        assert!(found[0].message.contains("garage door"));
        assert!(warnings(&coverage, &Backends::default(), Semantic::Detector, &options, true).is_empty());
    }

    #[test]
    fn the_caption_names_the_method_and_what_was_not_seen() {
        let text = caption(Method::Gradient, &of_run(looked(true, None)));
        assert_eq!(text, format!("method gradient · not checked: {SEMANTIC_KINDS}"));
        let all_seen = of_run(looked(true, Some(SemanticSource::Detector)));
        assert_eq!(caption(Method::DetectorGradient, &all_seen), "method detector+gradient");
    }

    #[test]
    fn without_backends_the_configuration_names_everything_it_cannot_see() {
        let configured = ConfiguredCoverage::of(&Backends::default());
        assert_eq!(configured.semantic, None);
        assert_eq!(configured.unseen.len(), 3);
    }
}
