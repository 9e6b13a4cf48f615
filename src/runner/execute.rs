//! A run from start to end: the plan, then its stages in the method's order.

use std::sync::Arc;
use std::time::Instant;

use thiserror::Error;

use super::coverage::{self, Looked};
use super::plan::Plan;
use super::stages::decode::{self, Decoded};
use super::stages::pictures::{drawn_over_the_frame, DepthPicture, Pictures};
use super::stages::refine::RefineInput;
use super::stages::zones::ZoneInput;
use super::stages::{self, depth, elevation, geometry, rank, refine, semantic, zones};
use super::state::RunState;
use super::{CpuError, CpuPool, EventSink, Stage};
use crate::backends::Backends;
use crate::pipeline::decode::{Batch, DecodeLimits, EncodedBatch, Reads};
use crate::pipeline::ground_candidates;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::result::{ArtifactRef, Prompts, RunResult, WarningCode};
use crate::pipeline::{Mask, PipelineError};

/// The pictures a run may make (docs/api.md, "Fetch a picture", plus the numbered candidates the
/// ranking agent sees); the only names that reach the file system.
pub const ARTIFACT_NAMES: [&str; 12] = [
    "safety_map",
    "depth",
    "height_map",
    "gradient_mask",
    "detector_mask",
    "detector_mask_refined",
    "overlay_initial",
    "overlay",
    "motion",
    "candidates_overlay",
    "ranked_overlay",
    "no_candidate_overlay",
];

/// A picture a run made, PNG-encoded.
#[derive(Debug, Clone)]
pub struct Artifact {
    /// One of the artifact names (docs/api.md, "Fetch a picture") (`safety_map`, `overlay`, ...).
    pub name: &'static str,
    pub png: Vec<u8>,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub result: RunResult,
    /// The pictures drawn at the run's end (the eager ones, the masks, and what
    /// cannot be drawn later); `result.artifacts` names every picture the run has.
    pub artifacts: Vec<Artifact>,
    /// The files the other pictures are drawn from later, with the decision frame
    /// and depth map as posted: the recipe, and the initial hazards when they differ.
    pub recipe: Vec<(&'static str, Vec<u8>)>,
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
    /// A stage needed an image its plan did not decode (a bug in the plan).
    #[error("the run needed {0}, which its plan did not decode")]
    NotDecoded(&'static str),
}

/// How runs are executed in this process: its backends and CPU workers.
pub struct Runner {
    pub backends: Backends,
    pub cpu: CpuPool,
    /// The prompt that finds the landing pad.
    pub pad_prompt: String,
    /// The pictures drawn at a run's end; None: all of them.
    eager_pictures: Option<Vec<&'static str>>,
}

impl Runner {
    /// A runner that draws every picture at a run's end (the CLI, the evaluator).
    pub fn new(backends: Backends, cpu: CpuPool, pad_prompt: String) -> Self {
        Self {
            backends,
            cpu,
            pad_prompt,
            eager_pictures: None,
        }
    }

    /// Draws only `names` at a run's end (besides what must be: see [`Pictures::render`]);
    /// the service draws the others when they are first fetched.
    pub fn with_eager_pictures(mut self, names: Vec<&'static str>) -> Self {
        self.eager_pictures = Some(names);
        self
    }

    /// The best method the configured backends allow.
    pub fn default_method(&self) -> Method {
        Plan::default_method(&self.backends)
    }

    /// Runs CPU work on a worker; a panic becomes an error.
    pub(super) async fn cpu<F, R>(&self, work: F) -> Result<R, RunError>
    where
        F: FnOnce() -> R + Send + 'static,
        R: Send + 'static,
    {
        Ok(self.cpu.run(work).await?)
    }

    /// The images of a batch of `frame_count` frames (with depth maps or not) a run with
    /// `options` reads: the decision frame only when a stage or a picture drawn at the
    /// run's end looks at it.
    pub fn reads(&self, options: &RunOptions, frame_count: usize, depth_posted: bool) -> Reads {
        let frame_pictures = self
            .eager_pictures
            .as_ref()
            .is_none_or(|names| names.iter().any(|name| drawn_over_the_frame(name)));
        Plan::resolve(options, &self.backends, frame_count)
            .0
            .reads(depth_posted, frame_pictures)
    }

    /// How many of a batch's last frames are stored for its run (see [`Plan::stored_frames`]).
    pub fn stored_frames(&self, options: &RunOptions, frame_count: usize) -> usize {
        let method = options.method.unwrap_or_else(|| self.default_method());
        Plan::stored_frames(method, options, frame_count)
    }

    /// Decodes on a CPU worker what a run of `encoded` with `options` reads.
    pub async fn decode(
        &self,
        encoded: EncodedBatch,
        limits: DecodeLimits,
        options: &RunOptions,
    ) -> Result<Decoded, RunError> {
        let reads = self.reads(options, encoded.frames.len().max(1), !encoded.depth.is_empty());
        Ok(self.cpu(move || decode::decode(&encoded, limits, &reads)).await??)
    }

    /// Decodes `encoded`, then runs it: what a batch from outside goes through.
    pub async fn run_encoded(
        &self,
        encoded: EncodedBatch,
        limits: DecodeLimits,
        options: &RunOptions,
        events: &dyn EventSink,
    ) -> Result<RunOutput, RunError> {
        let decoded = self.decode(encoded, limits, options).await?;
        self.execute(decoded.batch, decoded.decode_ms, options, events).await
    }

    /// Runs one decoded batch through every stage its plan names.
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
        run.ran_before(Stage::Decode, decode_ms);
        let (plan, fallback) = Plan::resolve(options, &self.backends, batch.frame_count());
        run.warnings.extend(fallback);
        let decision = batch.decision_frame().cloned();
        let initial_prompts = options.initial_prompts();
        let client_hazards = batch.hazard_mask.clone().map(Arc::new);

        // 1-3. Depth and geometric hazards: gradients, and heights above the ground with a camera.
        let camera = options.camera.as_ref().map(|c| c.model(width, height));
        let measure_elevation = plan.geometry && plan.elevation;
        let (depth, depth_warnings) = run
            .timed(
                Stage::Depth,
                depth::estimate(
                    self,
                    &batch,
                    &plan.depth_frames,
                    measure_elevation && camera.is_some(),
                    options.depth_convention,
                ),
            )
            .await;
        run.warnings.extend(depth_warnings);
        let gradient_unsafe = match (&depth.decision, plan.geometry) {
            (Some(map), true) => Some(
                run.timed(
                    Stage::Gradient,
                    geometry::hazards(self, map.clone(), options.gradient.clone()),
                )
                .await?,
            ),
            _ => None,
        };
        let elevation = match (&depth.decision_raw, &options.camera) {
            (Some((raw, convention)), Some(camera)) if measure_elevation => Some(
                elevation::hazards(
                    self,
                    raw.clone(),
                    *convention,
                    camera.clone(),
                    options.elevation.clone(),
                    &mut run,
                )
                .await?,
            ),
            _ => None,
        };
        // From here on, metres are measured with the pose the ground fit found.
        let camera = elevation.as_ref().map(|e| e.camera.model(width, height)).or(camera);
        if measure_elevation && camera.is_none() && gradient_unsafe.is_some() {
            run.warn(
                WarningCode::NoCamera,
                "no camera was given, so heights above the ground were not measured: raised flat surfaces (deck \
                 and roof tops, car roofs) can pass as safe; send the camera option (altitude_m, pitch_deg, \
                 hfov_deg or focal_px)",
            );
        }
        let geometric_unsafe = match (&gradient_unsafe, &elevation) {
            (Some(gradient), Some(elevation)) => Some(
                self.cpu(stages::fusing(
                    Some(gradient.clone()),
                    Some(elevation.unsafe_mask.clone()),
                    width,
                    height,
                ))
                .await?,
            ),
            _ => gradient_unsafe.clone(),
        };

        // 4. Semantic hazards and the initial fusion.
        let semantic = semantic::hazards(
            self,
            plan.semantic,
            &batch,
            &initial_prompts,
            options.pad_bbox,
            client_hazards.clone(),
            &mut run,
        )
        .await?;
        let initial_unsafe = self
            .cpu(stages::fusing(
                geometric_unsafe.clone(),
                semantic.unsafe_mask.clone(),
                width,
                height,
            ))
            .await?;

        // 5. Motion over the last frames: what moves is unsafe where it is and where it
        // is going; agent 1 is told the tracks.
        let mut motion =
            stages::motion::find(self, &batch, plan.motion_frames, options.motion, camera, &mut run).await?;

        // 6. Agent 1 and refined detection.
        let refined = refine::refine(
            self,
            RefineInput {
                batch: &batch,
                depth: &depth.maps,
                prompts: initial_prompts.clone(),
                pad_bbox: semantic.pad_bbox,
                gradient_unsafe: geometric_unsafe.clone(),
                client_hazards,
                initial_unsafe: initial_unsafe.clone(),
                tracks: motion.as_ref().map(|m| m.tracks.clone()).unwrap_or_default(),
            },
            plan.refine_rounds,
            options,
            &mut run,
        )
        .await?;

        // What was looked at decides what may be answered.
        let coverage = coverage::of_run(Looked {
            geometry: gradient_unsafe.is_some(),
            elevation: elevation.as_ref().is_some_and(|e| e.heights.is_some()),
            client_depth: batch.depth.is_some(),
            semantic: semantic.source,
            vocabulary: refined.vocabulary.clone().or(semantic.vocabulary.clone()),
            outside_vocabulary: match refined.vocabulary {
                Some(_) => refined.outside_vocabulary.clone(),
                None => semantic.outside_vocabulary.clone(),
            },
            vlm: refined.assessment.is_some(),
            motion: motion.is_some(),
        });
        run.warnings.extend(coverage::warnings(
            &coverage,
            &self.backends,
            plan.semantic,
            options,
            plan.agent_ranking,
        ));
        let checked = coverage.checked_anything();
        // Zones and a pad verdict only from a run that looked with something, and with
        // every kind its options require.
        let answers = coverage.answers(&options.require);

        // A pad a moving object is about to reach is unsafe.
        if let Some(motion) = &mut motion {
            motion.judge_pad(refined.pad_bbox.map(|[x, y, w, h]| [x, y, x + w, y + h]));
        }
        let moving = motion.as_ref().filter(|m| !m.tracks.is_empty());

        // 7. Final fusion, the pad verdict (an unsafe pad joins the hazards), and the
        // candidates; none where the run may not answer.
        let fused = match &refined.unsafe_mask {
            Some(refined_unsafe) => {
                let fuse = stages::fusing(geometric_unsafe.clone(), Some(refined_unsafe.clone()), width, height);
                run.timed(Stage::Fuse, self.cpu(fuse)).await?
            }
            None => run.timed(Stage::Fuse, async { initial_unsafe.clone() }).await,
        };
        let pad_bbox = refined.pad_bbox.filter(|_| answers);
        let pad_ground = camera
            .zip(pad_bbox)
            .and_then(|(camera, bbox)| ground_candidates::pad_ground(&camera, bbox));
        // The pad is judged on what stands in the frame; where walkers will be is motion's say.
        let pad = zones::pad_verdict(
            pad_bbox,
            refined.assessment.as_ref().filter(|_| answers),
            moving.is_some_and(|m| m.tracks.iter().any(|t| t.reaches_pad)),
            &fused,
            options.eta,
            pad_ground.clone(),
        );
        let fused = match moving {
            Some(m) => {
                let footprint = Arc::new(m.footprint.clone());
                self.cpu(stages::fusing(Some(fused), Some(footprint), width, height))
                    .await?
            }
            None => fused,
        };
        let final_unsafe = zones::with_unsafe_pad(&fused, &pad);
        let zones = zones::feasible(
            self,
            ZoneInput {
                final_unsafe: &final_unsafe,
                pad_bbox: refined.pad_bbox,
                camera,
                pad_ground: pad_ground.as_ref(),
                top_k: if answers { options.top_k } else { 0 },
            },
            options,
            &mut run,
        )
        .await?;

        // 8. Ranking, then the pictures.
        let ranked = rank::rank(
            self,
            &batch,
            &final_unsafe,
            &zones.feasible,
            plan.agent_ranking,
            options,
            &mut run,
        )
        .await?;
        let pictures = Pictures {
            decision,
            depth: depth.decision.clone().map(|normalized| DepthPicture {
                normalized,
                posted: batch.depth.is_some(),
            }),
            depth_convention: options.depth_convention,
            heights: elevation.as_ref().and_then(|e| e.heights.clone()),
            gradient_unsafe,
            detector_unsafe: semantic.unsafe_mask,
            refined_unsafe: refined.unsafe_mask,
            initial_unsafe,
            final_unsafe: final_unsafe.clone(),
            candidates: zones.feasible.clone(),
            zones: ranked.zones.clone(),
            caption: coverage::caption(plan.method, &coverage),
            pad: pad.clone(),
            tracks: motion.as_ref().map(|m| m.tracks.clone()),
        };
        let names = pictures.names();
        let eager = self.eager_pictures.clone();
        let (artifacts, recipe) = run
            .timed(
                Stage::Render,
                self.cpu(move || {
                    let artifacts = pictures.render(|name| eager.as_ref().is_none_or(|e| e.contains(&name)));
                    (artifacts, pictures.recipe_files())
                }),
            )
            .await?;

        let (scene_description, future_prediction, reasoning) = match &refined.assessment {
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
            method: plan.method,
            pad,
            scene_description,
            future_prediction,
            reasoning,
            prompts: Prompts {
                initial: initial_prompts,
                refined: refined.prompts,
            },
            unsafe_fraction: checked.then(|| final_unsafe.fraction()),
            radius_px: zones.radius,
            drop_radius_m: zones.radius_m,
            ground_fit: elevation.map(|e| e.fit),
            motion: motion.map(|m| m.report(&options.motion)),
            candidates: zones.feasible,
            zones: ranked.zones,
            artifacts: names
                .iter()
                .map(|name| ArtifactRef {
                    name: name.to_string(),
                    url: format!("{name}.png"),
                })
                .collect(),
            timings_ms: run.timings,
            coverage,
            warnings: run.warnings,
        };
        Ok(RunOutput {
            result,
            artifacts,
            recipe,
            safety_map: Arc::unwrap_or_clone(final_unsafe),
        })
    }
}
