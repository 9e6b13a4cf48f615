use std::collections::BTreeMap;
use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use image::{GrayImage, RgbImage};
use thiserror::Error;

use super::{CpuError, CpuPool, EventSink, Stage, StageState};
use crate::backends::{Backends, CandidateForRanking, DepthView, PadAssessment, PadAssessmentRequest, RankingRequest};
use crate::pipeline::candidates::{self, Candidate};
use crate::pipeline::decode::Batch;
use crate::pipeline::hazards::{self, Detection};
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::parallel::parallel_map;
use crate::pipeline::ranking::{self, RankedZone};
use crate::pipeline::result::{ArtifactRef, PadSource, PadVerdict, Prompts, RunResult};
use crate::pipeline::{depth, flatness, render, Mask, PipelineError, Plane};

/// The prompt of the `flat-ground` baseline; its mask is the safe area.
pub const FLAT_GROUND_PROMPT: &str = "flat_ground";

/// The pictures a run may make (API.md, plus the numbered candidates the
/// ranking agent sees); the only names that reach the file system.
pub const ARTIFACT_NAMES: [&str; 10] = [
    "safety_map",
    "depth",
    "gradient_mask",
    "detector_mask",
    "detector_mask_refined",
    "overlay_initial",
    "overlay",
    "candidates_overlay",
    "ranked_overlay",
    "no_candidate_overlay",
];

/// A picture a run made, PNG-encoded.
#[derive(Debug, Clone)]
pub struct Artifact {
    /// One of API.md's artifact names (`safety_map`, `overlay`, ...).
    pub name: &'static str,
    pub png: Vec<u8>,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub result: RunResult,
    pub artifacts: Vec<Artifact>,
    /// The final unsafe mask of the decision frame (the `safety_map` picture, unencoded).
    pub safety_map: Mask,
}

#[derive(Debug, Error)]
pub enum RunError {
    /// The batch or options cannot be run (a client error).
    #[error(transparent)]
    Invalid(#[from] PipelineError),
    /// A CPU stage broke (a bug, not the client's fault).
    #[error(transparent)]
    Cpu(#[from] CpuError),
}

/// How runs are executed in this process: its backends and CPU workers.
pub struct Runner {
    pub backends: Backends,
    pub cpu: CpuPool,
    /// The prompt that finds the landing pad.
    pub pad_prompt: String,
}

impl Runner {
    pub fn new(backends: Backends, cpu: CpuPool, pad_prompt: String) -> Self {
        Self {
            backends,
            cpu,
            pad_prompt,
        }
    }

    /// The best method the configured backends allow.
    pub fn default_method(&self) -> Method {
        match (&self.backends.detector, &self.backends.vlm) {
            (Some(_), Some(_)) => Method::Seesay,
            (Some(_), None) => Method::DetectorGradient,
            _ => Method::Gradient,
        }
    }

    /// The method that can actually run for `asked` with these backends, and
    /// a warning when it had to fall back.
    fn runnable_method(&self, asked: Method) -> (Method, Option<String>) {
        let detector = self.backends.detector.is_some();
        let vlm = self.backends.vlm.is_some();
        let fallback = |to: Method, missing: &str| {
            (
                to,
                Some(format!(
                    "method {asked} needs {missing}, which is not configured; ran {to} instead"
                )),
            )
        };
        match asked {
            Method::Seesay if !detector => fallback(Method::Gradient, "a detector"),
            Method::Seesay if !vlm => fallback(Method::DetectorGradient, "a VLM"),
            Method::Detector | Method::DetectorGradient | Method::FlatGround if !detector => {
                fallback(Method::Gradient, "a detector")
            }
            Method::VlmBoxes if !vlm => fallback(Method::Gradient, "a VLM"),
            _ => (asked, None),
        }
    }

    /// Runs one decoded batch through every stage the method needs.
    /// `decode_ms` is the wall time the caller spent decoding it.
    pub async fn execute(
        &self,
        batch: Arc<Batch>,
        decode_ms: f64,
        options: &RunOptions,
        events: &dyn EventSink,
    ) -> Result<RunOutput, RunError> {
        let started = Instant::now();
        let (width, height) = (batch.width(), batch.height());
        options.validate()?;
        options.validate_for_frame(width, height)?;

        let mut run = RunState::new(events);
        events.stage(Stage::Decode, StageState::Started, 0.0, 0.0);
        run.finish(Stage::Decode, decode_ms);

        let (method, fallback) = self.runnable_method(options.method.unwrap_or_else(|| self.default_method()));
        run.warnings.extend(fallback);
        let uses_gradient = matches!(method, Method::Gradient | Method::DetectorGradient | Method::Seesay);
        let uses_agents = method == Method::Seesay;
        let decision = batch.decision_frame().clone();
        let initial_prompts = options.initial_prompts();
        let mut pad_bbox = options.pad_bbox;

        // 1. Depth: all frames when agent 1 will see them, else the decision frame only.
        let needs_depth = uses_gradient || uses_agents;
        let depth_frames: Vec<usize> = if !needs_depth {
            Vec::new()
        } else if uses_agents {
            (0..batch.frames.len()).collect()
        } else {
            vec![batch.frames.len() - 1]
        };
        let (normalized_depth, depth_warnings) = run.timed(Stage::Depth, self.depth_maps(&batch, &depth_frames)).await;
        run.warnings.extend(depth_warnings);
        let decision_depth = normalized_depth.get(&(batch.frames.len() - 1)).cloned();
        if needs_depth && decision_depth.is_none() {
            run.warnings.push(
                if batch.depth.is_none() && self.backends.depth.is_none() {
                    "no depth for the decision frame (none given and no depth model configured): \
                     geometric hazards were skipped, only semantic hazards count"
                } else {
                    "no depth for the decision frame: geometric hazards were skipped, only semantic hazards count"
                }
                .into(),
            );
        }

        // 2. Geometric hazards.
        let gradient_unsafe = match (&decision_depth, uses_gradient) {
            (Some(depth_map), true) => {
                let (depth_map, params) = (depth_map.clone(), options.gradient.clone());
                let mask = run
                    .timed(
                        Stage::Gradient,
                        self.cpu(move || flatness::geometric_hazards(&depth_map, &params)),
                    )
                    .await?;
                Some(mask)
            }
            _ => None,
        };

        // 3. Semantic hazards.
        let client_hazards = batch.hazard_mask.clone();
        let mut detector_unsafe: Option<Mask> = client_hazards.clone();
        match method {
            Method::Detector | Method::DetectorGradient | Method::Seesay => {
                let mut prompts = initial_prompts.clone();
                if pad_bbox.is_none() {
                    prompts.push(self.pad_prompt.clone());
                }
                match run.timed_detect(Stage::Detect, self, &decision, &prompts).await {
                    Ok(detections) => {
                        let (pad, hazards) = self.split_pad(detections);
                        pad_bbox = pad_bbox.or(pad);
                        let found = hazards::detector_mask(&hazards, width, height);
                        detector_unsafe = Some(or_optional(found, client_hazards.as_ref()));
                    }
                    Err(warning) => run.warnings.push(warning),
                }
            }
            Method::FlatGround => {
                let prompts = vec![FLAT_GROUND_PROMPT.to_string()];
                match run.timed_detect(Stage::Detect, self, &decision, &prompts).await {
                    Ok(detections) => {
                        let safe = hazards::detector_mask(&detections, width, height);
                        detector_unsafe = Some(or_optional(safe.inverted(), client_hazards.as_ref()));
                    }
                    Err(warning) => {
                        // No flat ground known means no safe area known: all unsafe (pessimistic).
                        run.warnings.push(format!(
                            "{warning}; flat-ground knows no safe area without it, so the whole frame is unsafe"
                        ));
                        detector_unsafe = Some(Mask::full(width, height));
                    }
                }
            }
            Method::VlmBoxes => {
                let vlm = self.backends.vlm.clone().expect("runnable_method checked the VLM");
                match run.timed(Stage::Detect, vlm.unsafe_boxes(decision.clone())).await {
                    Ok(boxes) => {
                        let mut mask = Mask::empty(width, height);
                        for b in &boxes {
                            mask.fill_box(b.bbox[0], b.bbox[1], b.bbox[2], b.bbox[3]);
                        }
                        detector_unsafe = Some(or_optional(mask, client_hazards.as_ref()));
                    }
                    Err(error) => run
                        .warnings
                        .push(format!("the VLM's unsafe boxes failed ({error}); none were used")),
                }
            }
            Method::Gradient => {}
        }

        // 4. Initial fusion, 5. agent 1 and refined detection.
        let initial_unsafe = fuse(gradient_unsafe.as_ref(), detector_unsafe.as_ref(), width, height);
        let mut current_unsafe = initial_unsafe.clone();
        let mut refined_unsafe: Option<Mask> = None;
        let mut refined_prompts: Option<Vec<String>> = None;
        let mut assessment: Option<(PadAssessment, f64)> = None;
        if uses_agents && options.refine_rounds > 0 {
            let depth_views: Vec<DepthView> = normalized_depth
                .iter()
                .map(|(&frame, d)| DepthView {
                    frame,
                    image: Arc::new(depth::depth_view(d, options.depth_convention)),
                })
                .collect();
            let frames = batch.frames.clone();
            let mut prompts = initial_prompts.clone();
            for round in 1..=options.refine_rounds {
                let answer = run
                    .timed(Stage::Refine, async {
                        let request = PadAssessmentRequest {
                            frames: frames.clone(),
                            depth_views: depth_views.clone(),
                            overlay: Arc::new(render::safety_overlay(&decision, &current_unsafe)),
                            prompts: prompts.clone(),
                        };
                        self.assess_pad(&request, options.vlm_samples).await
                    })
                    .await;
                let (answer, agreement) = match answer {
                    Ok((answer, agreement, failed_samples)) => {
                        if let Some(failed) = failed_samples {
                            run.warnings.push(format!("refinement round {round}: {failed}"));
                        }
                        (answer, agreement)
                    }
                    Err(warning) => {
                        run.warnings.push(format!("refinement round {round}: {warning}"));
                        break;
                    }
                };
                prompts = answer.updated_prompt_list.clone();
                refined_prompts = Some(prompts.clone());
                assessment = Some((answer, agreement));
                if prompts.is_empty() {
                    // Nothing left to detect: the refined semantic map is empty.
                    let mask = or_optional(Mask::empty(width, height), client_hazards.as_ref());
                    current_unsafe = fuse(gradient_unsafe.as_ref(), Some(&mask), width, height);
                    refined_unsafe = Some(mask);
                    continue;
                }
                // The pad is looked for again when the first pass did not find it.
                let mut pass_prompts = prompts.clone();
                if pad_bbox.is_none() && !self.lists_pad(&prompts) {
                    pass_prompts.push(self.pad_prompt.clone());
                }
                match run
                    .timed_detect(Stage::DetectRefined, self, &decision, &pass_prompts)
                    .await
                {
                    Ok(detections) => {
                        let (pad, hazards) = self.split_pad_keeping_listed(detections, &prompts);
                        pad_bbox = pad_bbox.or(pad);
                        let mask =
                            or_optional(hazards::detector_mask(&hazards, width, height), client_hazards.as_ref());
                        current_unsafe = fuse(gradient_unsafe.as_ref(), Some(&mask), width, height);
                        refined_unsafe = Some(mask);
                    }
                    Err(warning) => {
                        run.warnings.push(format!(
                            "refinement round {round}: {warning}; kept the earlier hazard map"
                        ));
                        break;
                    }
                }
            }
        }

        // 6. Final fusion and candidates.
        let final_unsafe = run
            .timed(Stage::Fuse, async {
                match &refined_unsafe {
                    Some(refined) => fuse(gradient_unsafe.as_ref(), Some(refined), width, height),
                    None => current_unsafe.clone(),
                }
            })
            .await;
        let (radius, unbounded) = candidates::candidate_radius(pad_bbox, options.radius_px);
        if let Some(asked) = unbounded {
            run.warnings.push(format!(
                "the pad box {pad_bbox:?} gives a candidate radius of {asked} px; used {radius} px, the nearest \
                 of [{}, {}]",
                candidates::MIN_RADIUS_PX,
                candidates::MAX_RADIUS_PX
            ));
        }
        let (eta, top_k) = (options.eta, options.top_k);
        let scored_mask = Arc::new(final_unsafe.clone());
        let feasible = run
            .timed(
                Stage::Zones,
                self.cpu(move || candidates::feasible_candidates(&scored_mask, radius, eta, top_k)),
            )
            .await?;

        let pad = pad_verdict(pad_bbox, assessment.as_ref(), &final_unsafe, eta);

        // 7. Ranking; drawing the numbered candidates agent 2 sees is part of it.
        let draw_overlays = {
            let (decision, final_unsafe, feasible) = (decision.clone(), final_unsafe.clone(), feasible.clone());
            move || {
                let final_overlay = render::safety_overlay(&decision, &final_unsafe);
                let candidates_overlay = render::candidates_overlay(&final_overlay, &feasible);
                (final_overlay, candidates_overlay)
            }
        };
        let (zones, final_overlay, candidates_overlay) = run
            .timed(Stage::Rank, async {
                let (final_overlay, candidates_overlay) = self.cpu(draw_overlays).await?;
                let zones = self
                    .rank(
                        &batch,
                        &feasible,
                        &candidates_overlay,
                        options,
                        width,
                        height,
                        uses_agents,
                    )
                    .await;
                Ok::<_, RunError>((zones, final_overlay, candidates_overlay))
            })
            .await?;
        let zones = match zones {
            Ok(zones) => zones,
            Err((warning, zones)) => {
                run.warnings.push(warning);
                zones
            }
        };

        // Pictures.
        let pictures = Pictures {
            decision: decision.clone(),
            depth: decision_depth.clone(),
            depth_convention: options.depth_convention,
            gradient_unsafe: gradient_unsafe.clone(),
            detector_unsafe: detector_unsafe.clone(),
            refined_unsafe: refined_unsafe.clone(),
            initial_unsafe,
            final_unsafe: final_unsafe.clone(),
            final_overlay,
            candidates_overlay,
            zones: zones.clone(),
        };
        let artifacts = run.timed(Stage::Render, self.cpu(move || pictures.render())).await?;

        let (scene_description, future_prediction, reasoning) = match &assessment {
            Some((a, _)) => (
                Some(a.reasoning.clone()),
                Some(a.future_prediction.clone()),
                Some(a.reasoning.clone()),
            ),
            None => (None, None, None),
        };
        run.timings
            .insert("total".into(), decode_ms + started.elapsed().as_secs_f64() * 1000.0);
        let result = RunResult {
            method,
            pad,
            scene_description,
            future_prediction,
            reasoning,
            prompts: Prompts {
                initial: initial_prompts,
                refined: refined_prompts,
            },
            unsafe_fraction: final_unsafe.fraction(),
            radius_px: radius,
            candidates: feasible,
            zones,
            artifacts: artifacts
                .iter()
                .map(|a| ArtifactRef {
                    name: a.name.to_string(),
                    url: format!("{}.png", a.name),
                })
                .collect(),
            timings_ms: run.timings,
            warnings: run.warnings,
        };
        Ok(RunOutput {
            result,
            artifacts,
            safety_map: final_unsafe,
        })
    }

    /// Runs CPU work on a worker; a panic becomes an internal error.
    async fn cpu<F, R>(&self, work: F) -> Result<R, RunError>
    where
        F: FnOnce() -> R + Send + 'static,
        R: Send + 'static,
    {
        Ok(self.cpu.run(work).await?)
    }

    /// Normalised depth of the frames asked for: given maps win over the model.
    /// A frame whose depth failed is left out, with a warning.
    /// Shared, not copied: the decision frame's map feeds the gradient stage and the pictures.
    async fn depth_maps(&self, batch: &Arc<Batch>, frames: &[usize]) -> (BTreeMap<usize, Arc<Plane>>, Vec<String>) {
        let mut maps = BTreeMap::new();
        let mut warnings = Vec::new();
        let model = self.backends.depth.clone();
        if batch.depth.is_none() && model.is_none() {
            return (maps, warnings);
        }
        for &i in frames {
            let (batch, model) = (batch.clone(), model.clone());
            let work = move || match (&batch.depth, model) {
                (Some(given), _) => Ok(depth::normalize(&given[i])),
                (None, Some(model)) => model.estimate(&batch.frames[i]).map(|raw| depth::normalize(&raw)),
                (None, None) => unreachable!("checked above"),
            };
            match self.cpu(work).await {
                Ok(Ok(map)) => {
                    maps.insert(i, Arc::new(map));
                }
                Ok(Err(error)) => warnings.push(format!("depth estimation of frame {i} failed ({error})")),
                Err(error) => warnings.push(format!("depth of frame {i} failed ({error})")),
            }
        }
        (maps, warnings)
    }

    /// One detection pass; its warnings (e.g. masks that did not decode) join the run's.
    /// Err is a warning: the pass gave nothing.
    async fn detect(
        &self,
        frame: &Arc<RgbImage>,
        prompts: &[String],
        warnings: &mut Vec<String>,
    ) -> Result<Vec<Detection>, String> {
        let detector = self.backends.detector.as_ref().ok_or("no detector is configured")?;
        let report = detector
            .detect_reporting(frame.clone(), prompts)
            .await
            .map_err(|e| format!("the detector failed ({e}); its hazards are missing from this pass"))?;
        warnings.extend(report.warnings);
        Ok(report.detections)
    }

    /// Separates the pad from the hazards: the best-scoring pad box `[x, y, w, h]`.
    fn split_pad(&self, detections: Vec<Detection>) -> (Option<[f64; 4]>, Vec<Detection>) {
        let pad_label = self.pad_prompt.trim().to_lowercase();
        let (pads, hazards): (Vec<Detection>, Vec<Detection>) =
            detections.into_iter().partition(|d| d.label == pad_label);
        let best = pads.into_iter().max_by(|a, b| a.score.total_cmp(&b.score));
        (
            best.map(|d| [d.bbox[0], d.bbox[1], d.bbox[2] - d.bbox[0], d.bbox[3] - d.bbox[1]]),
            hazards,
        )
    }

    /// Whether `prompts` name the pad (the VLM lists it when it is unsafe).
    fn lists_pad(&self, prompts: &[String]) -> bool {
        let pad_label = self.pad_prompt.trim().to_lowercase();
        prompts.iter().any(|p| p.trim().to_lowercase() == pad_label)
    }

    /// Like [`Self::split_pad`], but the pad stays a hazard when the VLM listed it.
    fn split_pad_keeping_listed(
        &self,
        detections: Vec<Detection>,
        prompts: &[String],
    ) -> (Option<[f64; 4]>, Vec<Detection>) {
        if self.lists_pad(prompts) {
            (None, detections)
        } else {
            self.split_pad(detections)
        }
    }

    /// Agent 1, asked `samples` times at once; the majority verdict wins.
    /// Returns the first answer agreeing with the majority, the share of the
    /// answers agreeing, and a warning when some samples failed.
    async fn assess_pad(
        &self,
        request: &PadAssessmentRequest,
        samples: u32,
    ) -> Result<(PadAssessment, f64, Option<String>), String> {
        let vlm = self.backends.vlm.as_ref().ok_or("no VLM is configured")?;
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

    /// Agent 2 when the method uses it, else the heuristic ranking.
    /// Err carries a warning and the heuristic ranking to use instead.
    #[allow(clippy::too_many_arguments)]
    async fn rank(
        &self,
        batch: &Arc<Batch>,
        feasible: &[Candidate],
        candidates_overlay: &RgbImage,
        options: &RunOptions,
        width: usize,
        height: usize,
        uses_agents: bool,
    ) -> Result<Vec<RankedZone>, (String, Vec<RankedZone>)> {
        let heuristic = || ranking::heuristic_zones(feasible, options.top_n, width, height);
        let vlm = match &self.backends.vlm {
            Some(vlm) if uses_agents && !feasible.is_empty() => vlm,
            _ => return Ok(heuristic()),
        };
        let request = RankingRequest {
            frames: batch.frames.clone(),
            candidates_overlay: Arc::new(candidates_overlay.clone()),
            candidates: feasible
                .iter()
                .map(|c| CandidateForRanking {
                    index: c.index,
                    cx_norm: c.cx / width as f64,
                    cy_norm: c.cy / height as f64,
                    r_norm_w: c.r / width as f64,
                    r_norm_h: c.r / height as f64,
                    safe_ratio: c.safe_ratio,
                })
                .collect(),
            preference: options.preference.clone(),
            top_n: options.top_n,
        };
        match vlm.rank_zones(&request).await {
            Ok(chosen) => {
                let zones = ranking::merge_ranking(&chosen, feasible, options.top_n, width, height);
                let from_vlm = zones.iter().filter(|z| z.source == ranking::ZoneSource::Vlm).count();
                if from_vlm < zones.len() {
                    Err((
                        format!(
                            "the VLM ranked {from_vlm} valid zones of {}; the rest come from the heuristic order",
                            zones.len()
                        ),
                        zones,
                    ))
                } else {
                    Ok(zones)
                }
            }
            Err(error) => Err((
                format!("the VLM's ranking failed ({error}); zones are in the heuristic order"),
                heuristic(),
            )),
        }
    }
}

/// `a ∨ b`, where a missing map counts as all safe.
fn fuse(a: Option<&Mask>, b: Option<&Mask>, width: usize, height: usize) -> Mask {
    match (a, b) {
        (Some(a), Some(b)) => a.or(b),
        (Some(m), None) | (None, Some(m)) => m.clone(),
        (None, None) => Mask::empty(width, height),
    }
}

fn or_optional(mask: Mask, other: Option<&Mask>) -> Mask {
    match other {
        Some(other) => mask.or(other),
        None => mask,
    }
}

/// The pad verdict: the VLM's when it answered; else geometry (the pad box is
/// safe when at least `eta` of its pixels are safe); else unknown.
fn pad_verdict(
    pad_bbox: Option<[f64; 4]>,
    assessment: Option<&(PadAssessment, f64)>,
    final_unsafe: &Mask,
    eta: f64,
) -> PadVerdict {
    if let Some((answer, agreement)) = assessment {
        return PadVerdict {
            safe: answer.landing_pad_safe,
            source: PadSource::Vlm,
            bbox: pad_bbox,
            confidence: Some(*agreement),
        };
    }
    match pad_bbox {
        Some(bbox) => {
            let safe = box_safe_ratio(final_unsafe, bbox).map(|ratio| ratio >= eta);
            PadVerdict {
                safe,
                source: PadSource::Geometry,
                bbox: Some(bbox),
                confidence: None,
            }
        }
        None => PadVerdict {
            safe: None,
            source: PadSource::Unknown,
            bbox: None,
            confidence: None,
        },
    }
}

/// Share of safe pixels inside `[x, y, w, h]` (pixel centres inside the box), if any.
fn box_safe_ratio(unsafe_mask: &Mask, [x, y, w, h]: [f64; 4]) -> Option<f64> {
    let x0 = x.ceil().max(0.0) as usize;
    let y0 = y.ceil().max(0.0) as usize;
    let x1 = ((x + w).floor() as usize).min(unsafe_mask.width.saturating_sub(1));
    let y1 = ((y + h).floor() as usize).min(unsafe_mask.height.saturating_sub(1));
    if x0 > x1 || y0 > y1 {
        return None;
    }
    let mut unsafe_count = 0usize;
    for row in y0..=y1 {
        let start = row * unsafe_mask.width;
        unsafe_count += unsafe_mask.data[start + x0..=start + x1]
            .iter()
            .map(|&v| v as usize)
            .sum::<usize>();
    }
    let total = (x1 - x0 + 1) * (y1 - y0 + 1);
    Some(1.0 - unsafe_count as f64 / total as f64)
}

/// Everything the render stage turns into PNG files.
struct Pictures {
    decision: Arc<RgbImage>,
    depth: Option<Arc<Plane>>,
    depth_convention: crate::pipeline::options::DepthConvention,
    gradient_unsafe: Option<Mask>,
    detector_unsafe: Option<Mask>,
    refined_unsafe: Option<Mask>,
    initial_unsafe: Mask,
    final_unsafe: Mask,
    final_overlay: RgbImage,
    candidates_overlay: RgbImage,
    zones: Vec<RankedZone>,
}

/// One picture before encoding.
enum Picture {
    Gray(GrayImage),
    Rgb(RgbImage),
}

impl Pictures {
    /// Draws every picture, then encodes them as PNG on every core (PNG
    /// coding is most of a run's time on photo-like frames).
    fn render(self) -> Vec<Artifact> {
        let mut pictures: Vec<(&'static str, Picture)> = Vec::new();
        let masks = [
            ("safety_map", Some(&self.final_unsafe)),
            ("gradient_mask", self.gradient_unsafe.as_ref()),
            ("detector_mask", self.detector_unsafe.as_ref()),
            ("detector_mask_refined", self.refined_unsafe.as_ref()),
        ];
        for (name, mask) in masks {
            if let Some(mask) = mask {
                pictures.push((name, Picture::Gray(render::mask_image(mask))));
            }
        }
        if let Some(d) = &self.depth {
            pictures.push(("depth", Picture::Gray(depth::depth_view(d, self.depth_convention))));
        }
        // Without a refinement the first overlay is the final one: drawn and encoded once.
        let initial_is_final = self.initial_unsafe == self.final_unsafe;
        let initial_at = pictures.len();
        if !initial_is_final {
            let initial_overlay = render::safety_overlay(&self.decision, &self.initial_unsafe);
            pictures.push(("overlay_initial", Picture::Rgb(initial_overlay)));
        }
        if self.zones.is_empty() {
            pictures.push(("no_candidate_overlay", Picture::Rgb(self.final_overlay.clone())));
        } else {
            pictures.push((
                "ranked_overlay",
                Picture::Rgb(render::ranked_overlay(&self.final_overlay, &self.zones)),
            ));
        }
        pictures.push(("overlay", Picture::Rgb(self.final_overlay)));
        pictures.push(("candidates_overlay", Picture::Rgb(self.candidates_overlay)));
        let mut artifacts = parallel_map(&pictures, |(name, picture)| Artifact {
            name,
            png: match picture {
                Picture::Gray(gray) => render::encode_png(gray),
                Picture::Rgb(rgb) => render::encode_png(rgb),
            },
        });
        if initial_is_final {
            let overlay = artifacts.iter().find(|a| a.name == "overlay").map(|a| a.png.clone());
            let png = overlay.expect("the overlay is always drawn");
            artifacts.insert(
                initial_at,
                Artifact {
                    name: "overlay_initial",
                    png,
                },
            );
        }
        artifacts
    }
}

/// Stage events and timings of one run.
struct RunState<'a> {
    events: &'a dyn EventSink,
    timings: BTreeMap<String, f64>,
    warnings: Vec<String>,
}

impl<'a> RunState<'a> {
    fn new(events: &'a dyn EventSink) -> Self {
        Self {
            events,
            timings: BTreeMap::new(),
            warnings: Vec::new(),
        }
    }

    /// Runs one stage, sending its events and adding its wall time (a stage
    /// that runs in several rounds adds up).
    async fn timed<T>(&mut self, stage: Stage, work: impl Future<Output = T>) -> T {
        let previous = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0) as f64 / Stage::ALL.len() as f64;
        self.events.stage(stage, StageState::Started, 0.0, previous);
        let started = Instant::now();
        let out = work.await;
        self.finish(stage, started.elapsed().as_secs_f64() * 1000.0);
        out
    }

    /// A detection pass as a stage; the pass's warnings join the run's.
    async fn timed_detect(
        &mut self,
        stage: Stage,
        runner: &Runner,
        frame: &Arc<RgbImage>,
        prompts: &[String],
    ) -> Result<Vec<Detection>, String> {
        let mut warnings = Vec::new();
        let found = self.timed(stage, runner.detect(frame, prompts, &mut warnings)).await;
        self.warnings.extend(warnings);
        found
    }

    fn finish(&mut self, stage: Stage, elapsed_ms: f64) {
        *self.timings.entry(stage.name().to_string()).or_insert(0.0) += elapsed_ms;
        self.events
            .stage(stage, StageState::Finished, elapsed_ms, stage.progress_after());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_picture_a_run_makes_has_a_known_name() {
        let mut mask = Mask::empty(40, 30);
        mask.fill_box(0.0, 0.0, 10.0, 10.0);
        let pictures = Pictures {
            decision: Arc::new(RgbImage::new(40, 30)),
            depth: Some(Arc::new(Plane::filled(40, 30, 0.5))),
            depth_convention: Default::default(),
            gradient_unsafe: Some(mask.clone()),
            detector_unsafe: Some(mask.clone()),
            refined_unsafe: Some(mask.clone()),
            initial_unsafe: mask.clone(),
            final_unsafe: mask.clone(),
            final_overlay: RgbImage::new(40, 30),
            candidates_overlay: RgbImage::new(40, 30),
            zones: Vec::new(),
        };
        for artifact in pictures.render() {
            assert!(ARTIFACT_NAMES.contains(&artifact.name), "{}", artifact.name);
        }
    }

    #[test]
    fn the_first_overlay_is_drawn_again_only_when_the_hazards_changed() {
        let decision = RgbImage::from_pixel(40, 30, image::Rgb([90, 120, 60]));
        let mut hazards = Mask::empty(40, 30);
        hazards.fill_box(0.0, 0.0, 10.0, 10.0);
        let pictures = |initial: Mask| Pictures {
            decision: Arc::new(decision.clone()),
            depth: None,
            depth_convention: Default::default(),
            gradient_unsafe: Some(hazards.clone()),
            detector_unsafe: None,
            refined_unsafe: None,
            initial_unsafe: initial,
            final_unsafe: hazards.clone(),
            final_overlay: render::safety_overlay(&decision, &hazards),
            candidates_overlay: RgbImage::new(40, 30),
            zones: Vec::new(),
        };
        let png = |artifacts: &[Artifact], name: &str| {
            artifacts
                .iter()
                .find(|a| a.name == name)
                .map(|a| a.png.clone())
                .unwrap()
        };
        let names = |artifacts: &[Artifact]| artifacts.iter().map(|a| a.name).collect::<Vec<_>>();
        let unchanged = pictures(hazards.clone()).render();
        assert_eq!(png(&unchanged, "overlay_initial"), png(&unchanged, "overlay"));
        let before = Mask::empty(40, 30);
        let changed = pictures(before.clone()).render();
        assert_eq!(
            png(&changed, "overlay_initial"),
            render::encode_png(&render::safety_overlay(&decision, &before))
        );
        assert_ne!(png(&changed, "overlay_initial"), png(&changed, "overlay"));
        assert_eq!(
            names(&unchanged),
            names(&changed),
            "the same pictures in the same order"
        );
    }

    #[test]
    fn a_pad_box_with_hazards_inside_is_unsafe_by_geometry() {
        let mut mask = Mask::empty(100, 100);
        mask.fill_box(10.0, 10.0, 20.0, 20.0);
        let verdict = pad_verdict(Some([5.0, 5.0, 20.0, 20.0]), None, &mask, 0.95);
        assert_eq!(verdict.safe, Some(false));
        assert_eq!(verdict.source, PadSource::Geometry);
        let verdict = pad_verdict(Some([50.0, 50.0, 20.0, 20.0]), None, &mask, 0.95);
        assert_eq!(verdict.safe, Some(true));
    }

    #[test]
    fn without_a_pad_box_or_vlm_the_pad_is_unknown() {
        let verdict = pad_verdict(None, None, &Mask::empty(10, 10), 0.95);
        assert_eq!((verdict.safe, verdict.source), (None, PadSource::Unknown));
    }

    #[test]
    fn box_safe_ratio_counts_pixel_centres_inside_the_box() {
        let mut mask = Mask::empty(10, 10);
        mask.set(2, 2, true);
        // Pixels 0..=3 × 0..=3: 16 pixels, one unsafe.
        assert_eq!(box_safe_ratio(&mask, [0.0, 0.0, 3.0, 3.0]), Some(15.0 / 16.0));
    }
}
