//! Step 5: VLM agent 1 judges the pad and refines the prompt list, and the
//! detector runs again with the refined list (`B_det_ref`), for as many
//! rounds as the options ask.

use std::collections::BTreeMap;
use std::sync::Arc;

use image::RgbImage;

use super::semantic::{detect, lists_pad, or_optional, split_pad};
use super::{decision_frame, fusing};
use crate::backends::{DepthView, PadAssessment, PadAssessmentRequest};
use crate::pipeline::decode::Batch;
use crate::pipeline::hazards;
use crate::pipeline::motion::Track;
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::WarningCode;
use crate::pipeline::{depth, render, Mask, Plane};
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// What the rounds of refinement left.
pub struct Refined {
    /// `B_det_ref` with the client's hazards, once a round got that far.
    pub unsafe_mask: Option<Arc<Mask>>,
    /// The prompt list of the last round agent 1 answered.
    pub prompts: Option<Vec<String>>,
    /// The prompts of the last refined detection that answered (empty: nothing left to detect).
    pub vocabulary: Option<Vec<String>>,
    /// The prompts of that detection outside the detector's vocabulary.
    pub outside_vocabulary: Vec<String>,
    /// Agent 1's last verdict and the share of samples agreeing with it.
    pub assessment: Option<(PadAssessment, f64)>,
    pub pad_bbox: Option<[f64; 4]>,
}

/// What the refinement starts from.
pub struct RefineInput<'a> {
    pub batch: &'a Arc<Batch>,
    pub depth: &'a BTreeMap<usize, Arc<Plane>>,
    pub prompts: Vec<String>,
    pub pad_bbox: Option<[f64; 4]>,
    pub gradient_unsafe: Option<Arc<Mask>>,
    pub client_hazards: Option<Arc<Mask>>,
    /// The fusion agent 1 sees first.
    pub initial_unsafe: Arc<Mask>,
    /// What moved over the batch, told to agent 1 as figures.
    pub tracks: Vec<Track>,
}

/// Runs `rounds` rounds of agent 1 and refined detection. A failing round ends the
/// refinement with a warning and keeps what the earlier rounds gave.
pub async fn refine(
    runner: &Runner,
    input: RefineInput<'_>,
    rounds: u32,
    options: &RunOptions,
    run: &mut RunState<'_>,
) -> Result<Refined, RunError> {
    let mut refined = Refined {
        unsafe_mask: None,
        prompts: None,
        vocabulary: None,
        outside_vocabulary: Vec::new(),
        assessment: None,
        pad_bbox: input.pad_bbox,
    };
    if rounds == 0 {
        return Ok(refined);
    }
    let decision = decision_frame(input.batch)?.clone();
    let (width, height) = (decision.width() as usize, decision.height() as usize);
    let depth_views = {
        let (maps, convention) = (input.depth.clone(), options.depth_convention);
        runner
            .cpu(move || {
                maps.iter()
                    .map(|(&frame, d)| DepthView {
                        frame,
                        image: Arc::new(depth::depth_view(d, convention)),
                    })
                    .collect::<Vec<_>>()
            })
            .await?
    };
    let mut current_unsafe = input.initial_unsafe;
    let mut prompts = input.prompts;
    for round in 1..=rounds {
        let overlay = overlay(runner, &decision, &current_unsafe).await?;
        let request = PadAssessmentRequest {
            frames: input.batch.decoded_frames(),
            depth_views: depth_views.clone(),
            overlay,
            prompts: prompts.clone(),
            tracks: input.tracks.clone(),
        };
        let answer = run
            .timed(Stage::Refine, assess_pad(runner, &request, options.vlm_samples))
            .await;
        let (answer, agreement) = match answer {
            Ok((answer, agreement, failed_samples)) => {
                if let Some(failed) = failed_samples {
                    run.warn(
                        WarningCode::VlmSamplesFailed,
                        format!("refinement round {round}: {failed}"),
                    );
                }
                (answer, agreement)
            }
            Err(warning) => {
                run.warn(
                    WarningCode::RefineFailed,
                    format!("refinement round {round}: {warning}"),
                );
                break;
            }
        };
        prompts = answer.updated_prompt_list.clone();
        refined.prompts = Some(prompts.clone());
        refined.assessment = Some((answer, agreement));
        let client = input.client_hazards.clone();
        let mut looked_for = prompts.clone();
        let mut outside_vocabulary = Vec::new();
        let mask = if prompts.is_empty() {
            // Nothing left to detect: the refined semantic map is empty.
            runner
                .cpu(move || Arc::new(or_optional(Mask::empty(width, height), client.as_deref())))
                .await?
        } else {
            // The pad is looked for again when the first pass did not find it.
            let mut pass_prompts = prompts.clone();
            if refined.pad_bbox.is_none() && !lists_pad(&runner.pad_prompt, &prompts) {
                pass_prompts.push(runner.pad_prompt.clone());
            }
            match detect(runner, Stage::DetectRefined, &decision, &pass_prompts, run).await {
                Ok(detected) => {
                    looked_for = detected.looked_for(&prompts);
                    outside_vocabulary = detected.outside_vocabulary;
                    // The pad stays a hazard when agent 1 listed it.
                    let (pad, hazards) = if lists_pad(&runner.pad_prompt, &prompts) {
                        (None, detected.detections)
                    } else {
                        split_pad(&runner.pad_prompt, detected.detections)
                    };
                    refined.pad_bbox = refined.pad_bbox.or(pad);
                    runner
                        .cpu(move || {
                            let mask = hazards::detector_mask(&hazards, width, height);
                            Arc::new(or_optional(mask, client.as_deref()))
                        })
                        .await?
                }
                Err(warning) => {
                    run.warn(
                        WarningCode::DetectorFailed,
                        format!("refinement round {round}: {warning}; kept the earlier hazard map"),
                    );
                    break;
                }
            }
        };
        current_unsafe = runner
            .cpu(fusing(input.gradient_unsafe.clone(), Some(mask.clone()), width, height))
            .await?;
        refined.unsafe_mask = Some(mask);
        refined.vocabulary = Some(looked_for);
        refined.outside_vocabulary = outside_vocabulary;
    }
    Ok(refined)
}

/// The fusion overlay agent 1 sees, drawn on a CPU worker.
async fn overlay(
    runner: &Runner,
    decision: &Arc<RgbImage>,
    unsafe_mask: &Arc<Mask>,
) -> Result<Arc<RgbImage>, RunError> {
    let (decision, unsafe_mask) = (decision.clone(), unsafe_mask.clone());
    runner
        .cpu(move || Arc::new(render::safety_overlay(&decision, &unsafe_mask)))
        .await
}

/// Agent 1, asked `samples` times at once; the majority verdict wins.
/// Returns the first answer agreeing with the majority, the share of the
/// answers agreeing, and a warning when some samples failed.
async fn assess_pad(
    runner: &Runner,
    request: &PadAssessmentRequest,
    samples: u32,
) -> Result<(PadAssessment, f64, Option<String>), String> {
    let vlm = runner.backends.vlm.as_ref().ok_or("no VLM is configured")?;
    let asks = (0..samples.max(1)).map(|_| vlm.assess_pad(request));
    let answers = futures_util::future::join_all(asks).await;
    let mut good = Vec::new();
    let mut errors = Vec::new();
    for answer in answers {
        match answer {
            Ok(a) => good.push(a),
            Err(e) => errors.push(e.to_string()),
        }
    }
    if good.is_empty() {
        return Err(format!(
            "the VLM's pad assessment failed ({}); kept the initial prompts, and the pad is judged by geometry \
             where its box is known",
            errors.join("; ")
        ));
    }
    let count = |v: Option<bool>| good.iter().filter(|a| a.landing_pad_safe == v).count();
    // Ties go to "unsafe", then to "unknown": the pessimistic choice.
    let mut majority = Some(false);
    for verdict in [None, Some(true)] {
        if count(verdict) > count(majority) {
            majority = verdict;
        }
    }
    let agreement = count(majority) as f64 / good.len() as f64;
    let failed_samples = (!errors.is_empty()).then(|| {
        format!(
            "{} of {} pad assessment samples failed ({}); the verdict is the majority of the others",
            errors.len(),
            errors.len() + good.len(),
            errors.join("; ")
        )
    });
    let chosen = good
        .into_iter()
        .find(|a| a.landing_pad_safe == majority)
        .expect("majority has a member");
    Ok((chosen, agreement, failed_samples))
}
