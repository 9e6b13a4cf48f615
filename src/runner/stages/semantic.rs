//! Step 4: semantic hazards of the decision frame, from the source the plan
//! names (the detector, flat ground, or the VLM's own boxes), with the
//! client's hazard mask OR-ed in; the detector also finds the pad.

use std::sync::Arc;

use image::RgbImage;

use super::decision_frame;
use crate::backends::detections::label;
use crate::pipeline::decode::Batch;
use crate::pipeline::hazards::{self, Detection};
use crate::pipeline::result::{SemanticSource, WarningCode};
use crate::pipeline::Mask;
use crate::runner::plan::Semantic;
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// The prompt of the `flat-ground` baseline; its mask is the safe area.
pub const FLAT_GROUND_PROMPT: &str = "flat_ground";

/// The most detections one pass keeps (the best-scoring): each costs a pass over its box,
/// and an upstream is not to decide how much CPU a run takes.
pub const MAX_DETECTIONS: usize = 1000;

/// What the semantic stage found.
pub struct SemanticHazards {
    /// `B_det` with the client's hazards; None when no semantic source ran.
    pub unsafe_mask: Option<Arc<Mask>>,
    /// The pad box `[x, y, w, h]`, the client's or the best detected one.
    pub pad_bbox: Option<[f64; 4]>,
    /// What found them; None when no source answered.
    pub source: Option<SemanticSource>,
    /// The prompts the detector answered (detector sources only).
    pub vocabulary: Option<Vec<String>>,
    /// The prompts it has no class for (a closed vocabulary).
    pub outside_vocabulary: Vec<String>,
}

/// One detection pass that answered.
pub struct Detected {
    pub detections: Vec<Detection>,
    /// The hazard prompts the detector has no class for (the pad's is said apart).
    pub outside_vocabulary: Vec<String>,
}

impl Detected {
    /// `prompts` without those outside the vocabulary: what the pass looked for.
    pub fn looked_for(&self, prompts: &[String]) -> Vec<String> {
        prompts
            .iter()
            .filter(|p| !self.outside_vocabulary.iter().any(|o| o == p.trim()))
            .cloned()
            .collect()
    }
}

/// The run's semantic hazards from `source`. `prompts` are the initial ones; the pad
/// prompt is added when the pad box is not known yet.
pub async fn hazards(
    runner: &Runner,
    source: Semantic,
    batch: &Batch,
    prompts: &[String],
    pad_bbox: Option<[f64; 4]>,
    client_hazards: Option<Arc<Mask>>,
    run: &mut RunState<'_>,
) -> Result<SemanticHazards, RunError> {
    let (width, height) = (batch.width(), batch.height());
    let mut found = SemanticHazards {
        unsafe_mask: client_hazards.clone(),
        pad_bbox,
        source: client_hazards.is_some().then_some(SemanticSource::ClientMask),
        vocabulary: None,
        outside_vocabulary: Vec::new(),
    };
    match source {
        Semantic::None => {}
        Semantic::Detector => {
            let mut pass_prompts = prompts.to_vec();
            if pad_bbox.is_none() {
                pass_prompts.push(runner.pad_prompt.clone());
            }
            match detect(runner, Stage::Detect, decision_frame(batch)?, &pass_prompts, run).await {
                Ok(detected) => {
                    found.vocabulary = Some(detected.looked_for(prompts));
                    found.outside_vocabulary = detected.outside_vocabulary;
                    let (pad, hazards) = split_pad(&runner.pad_prompt, detected.detections);
                    found.pad_bbox = pad_bbox.or(pad);
                    found.source = Some(SemanticSource::Detector);
                    found.unsafe_mask = Some(
                        runner
                            .cpu(move || {
                                let mask = hazards::detector_mask(&hazards, width, height);
                                Arc::new(or_optional(mask, client_hazards.as_deref()))
                            })
                            .await?,
                    );
                }
                Err(warning) => run.warn(WarningCode::DetectorFailed, warning),
            }
        }
        Semantic::FlatGround => {
            let prompts = [FLAT_GROUND_PROMPT.to_string()];
            match detect(runner, Stage::Detect, decision_frame(batch)?, &prompts, run).await {
                Ok(Detected {
                    detections,
                    outside_vocabulary,
                }) => {
                    found.source = Some(SemanticSource::FlatGround);
                    found.vocabulary = Some(prompts.to_vec());
                    found.outside_vocabulary = outside_vocabulary;
                    found.unsafe_mask = Some(
                        runner
                            .cpu(move || {
                                let safe = hazards::detector_mask(&detections, width, height);
                                Arc::new(or_optional(safe.inverted(), client_hazards.as_deref()))
                            })
                            .await?,
                    );
                }
                Err(warning) => {
                    // No flat ground known means no safe area known: all unsafe (pessimistic).
                    run.warn(
                        WarningCode::DetectorFailed,
                        format!("{warning}; flat-ground knows no safe area without it, so the whole frame is unsafe"),
                    );
                    found.unsafe_mask = Some(Arc::new(Mask::full(width, height)));
                }
            }
        }
        Semantic::VlmBoxes => {
            let vlm = runner.backends.vlm.clone().expect("the plan checked the VLM");
            match run
                .timed(Stage::Detect, vlm.unsafe_boxes(decision_frame(batch)?.clone()))
                .await
            {
                Ok(mut boxes) => {
                    if boxes.len() > MAX_DETECTIONS {
                        run.warn(
                            WarningCode::DetectorPartial,
                            format!(
                                "the VLM drew {} unsafe boxes; the first {MAX_DETECTIONS} were used",
                                boxes.len()
                            ),
                        );
                        boxes.truncate(MAX_DETECTIONS);
                    }
                    found.source = Some(SemanticSource::VlmBoxes);
                    found.unsafe_mask = Some(
                        runner
                            .cpu(move || {
                                let mut mask = Mask::empty(width, height);
                                for b in &boxes {
                                    mask.fill_box(b.bbox[0], b.bbox[1], b.bbox[2], b.bbox[3]);
                                }
                                Arc::new(or_optional(mask, client_hazards.as_deref()))
                            })
                            .await?,
                    );
                }
                Err(error) => run.warn(
                    WarningCode::VlmBoxesFailed,
                    format!("the VLM's unsafe boxes failed ({error}); none were used"),
                ),
            }
        }
    }
    Ok(found)
}

/// One detection pass as `stage`; the pass's own warnings join the run's, and a
/// closed-vocabulary detector's are said: which detector it is, and each prompt
/// (the pad's apart) it cannot see. Err is the warning to give: the pass found
/// nothing usable.
pub async fn detect(
    runner: &Runner,
    stage: Stage,
    frame: &Arc<RgbImage>,
    prompts: &[String],
    run: &mut RunState<'_>,
) -> Result<Detected, String> {
    let detector = runner.backends.detector.clone().ok_or("no detector is configured")?;
    let report = run
        .timed(stage, detector.detect_reporting(frame.clone(), prompts))
        .await
        .map_err(|e| format!("the detector failed ({e}); its hazards are missing from this pass"))?;
    for warning in report.warnings {
        run.warn(WarningCode::DetectorPartial, warning);
    }
    let mut outside_vocabulary = Vec::new();
    if let Some(vocabulary) = detector.closed_vocabulary() {
        run.warn_once(
            WarningCode::ClosedVocabulary,
            format!(
                "semantic hazards came from the local detector ({}): it sees only its classes, and from above \
                 it misses some people; an open-vocabulary detector (--detector dinox) sees more",
                detector.describe()
            ),
        );
        for prompt in report.unseen {
            if label(&prompt) == label(&runner.pad_prompt) {
                run.warn_once(
                    WarningCode::OutsideVocabulary,
                    format!(
                        "the {vocabulary} vocabulary has no landing pad ({prompt:?}): the pad is unknown unless the \
                         options give pad_bbox"
                    ),
                );
            } else {
                run.warn_once(
                    WarningCode::OutsideVocabulary,
                    format!("'{prompt}' is not in the {vocabulary} vocabulary: it was not looked for"),
                );
                outside_vocabulary.push(prompt);
            }
        }
    }
    let mut detections = report.detections;
    if detections.len() > MAX_DETECTIONS {
        run.warn(
            WarningCode::DetectorPartial,
            format!(
                "the detector found {} objects; the {MAX_DETECTIONS} best-scoring were used",
                detections.len()
            ),
        );
        detections.sort_by(|a, b| b.score.total_cmp(&a.score));
        detections.truncate(MAX_DETECTIONS);
    }
    Ok(Detected {
        detections,
        outside_vocabulary,
    })
}

/// Separates the pad from the hazards: the best-scoring pad box `[x, y, w, h]`.
pub fn split_pad(pad_prompt: &str, detections: Vec<Detection>) -> (Option<[f64; 4]>, Vec<Detection>) {
    let pad_label = label(pad_prompt);
    let (pads, hazards): (Vec<Detection>, Vec<Detection>) = detections.into_iter().partition(|d| d.label == pad_label);
    let best = pads.into_iter().max_by(|a, b| a.score.total_cmp(&b.score));
    (
        best.map(|d| [d.bbox[0], d.bbox[1], d.bbox[2] - d.bbox[0], d.bbox[3] - d.bbox[1]]),
        hazards,
    )
}

/// Whether `prompts` name the pad (the VLM lists it when it is unsafe).
pub fn lists_pad(pad_prompt: &str, prompts: &[String]) -> bool {
    let pad_label = label(pad_prompt);
    prompts.iter().any(|p| label(p) == pad_label)
}

/// `mask ∨ other` when there is another.
pub fn or_optional(mask: Mask, other: Option<&Mask>) -> Mask {
    match other {
        Some(other) => mask.or(other),
        None => mask,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detection(label: &str, score: f32) -> Detection {
        Detection {
            label: label.into(),
            score,
            bbox: [1.0, 2.0, 11.0, 22.0],
            mask: None,
        }
    }

    #[test]
    fn the_best_scoring_pad_is_taken_out_of_the_hazards_as_x_y_w_h() {
        let found = vec![detection("person", 0.9), detection("pad", 0.4), detection("pad", 0.7)];
        let (pad, hazards) = split_pad(" Pad ", found);
        assert_eq!(pad, Some([1.0, 2.0, 10.0, 20.0]));
        assert_eq!(hazards.len(), 1);
    }
}
