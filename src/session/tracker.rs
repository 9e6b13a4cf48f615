//! One session's state from batch to batch: its decision, the evidence of its
//! recent batches and the origin of its plane. The service's keeper and the
//! evaluator's session mode both feed it the runs of a session's batches.

use uuid::Uuid;

use super::decision::{decide, Decision, DecisionPad, Observation, Step};
use super::evidence::{Evidence, Sighting};
use super::pose::SessionPose;
use super::view::View;
use super::SessionSettings;
use crate::pipeline::buffers::Mask;
use crate::pipeline::camera::GeoPosition;
use crate::pipeline::options::RunOptions;
use crate::pipeline::result::RunResult;

/// A session's decision and what it remembers.
#[derive(Debug, Clone)]
pub struct Tracker {
    pub settings: SessionSettings,
    pub decision: Option<Decision>,
    pub evidence: Evidence,
    /// The position of the first batch that carried one: the origin of the ground plane.
    pub origin: Option<GeoPosition>,
    /// The last VLM round's pad verdict.
    pub vlm_pad: Option<DecisionPad>,
    /// The pose its batches found: the next batch's stated camera is corrected by it.
    pub pose: SessionPose,
}

impl Tracker {
    pub fn new(settings: SessionSettings) -> Tracker {
        Tracker {
            settings,
            decision: None,
            evidence: Evidence::new(settings.evidence),
            origin: None,
            vlm_pad: None,
            pose: SessionPose::default(),
        }
    }

    /// Where a batch with `options` and frames of `width × height` lies on the plane.
    pub fn view(&self, options: &RunOptions, width: usize, height: usize) -> View {
        match &options.camera {
            Some(camera) => View::camera(width, height, camera.model(width, height), self.origin),
            None => View::pixels(width, height, [0.0, 0.0]),
        }
    }

    /// The options a batch with `options` runs with: its camera seeded with the pose the
    /// session believes.
    pub fn seeded(&self, options: &RunOptions) -> RunOptions {
        let mut seeded = options.clone();
        seeded.camera = options.camera.as_ref().map(|c| self.pose.seed(c));
        seeded
    }

    /// Remembers a batch's hazards without deciding on it (taking a session up again).
    pub fn remember(&mut self, at_ms: i64, options: &RunOptions, unsafe_mask: &Mask) {
        self.take_origin(options);
        let view = self.view(options, unsafe_mask.width(), unsafe_mask.height());
        self.evidence
            .remember(Sighting::new(at_ms as f64 / 1000.0, view, unsafe_mask));
    }

    fn take_origin(&mut self, options: &RunOptions) {
        if self.origin.is_none() {
            self.origin = options.camera.as_ref().and_then(|c| c.position);
        }
    }

    /// Decides after batch `batch` (a run with `options` that answered `result`, its final
    /// unsafe mask `unsafe_mask`), arrived at `at_ms`, and remembers its hazards.
    pub fn observe(
        &mut self,
        batch: Uuid,
        at_ms: i64,
        options: &RunOptions,
        result: &RunResult,
        unsafe_mask: &Mask,
    ) -> Step {
        self.take_origin(options);
        // The frame lies where the pose its run found puts it, and the session learns that pose.
        let correction = result.ground_fit.as_ref().and_then(|f| f.pose_correction.as_ref());
        let mut ran = options.clone();
        if let (Some(camera), Some(correction)) = (&mut ran.camera, correction) {
            *camera = camera.corrected(correction);
            self.pose.learn(correction);
        }
        let view = self.view(&ran, unsafe_mask.width(), unsafe_mask.height());
        let tracks = result.motion.as_ref().map(|m| m.tracks.as_slice()).unwrap_or(&[]);
        let observation = Observation {
            batch,
            at_ms,
            view,
            unsafe_mask,
            zones: &result.zones,
            pad: &result.pad,
            tracks,
            eta: options.eta,
            vlm_pad: self.vlm_pad.as_ref(),
            answered: result.coverage.answers(&options.require),
        };
        let step = decide(
            self.decision.as_ref(),
            &self.evidence,
            &observation,
            &self.settings.hysteresis,
        );
        self.evidence
            .remember(Sighting::new(at_ms as f64 / 1000.0, view, unsafe_mask));
        self.decision = Some(step.decision.clone());
        step
    }
}
