//! A method resolved once into what its run does: which depth it needs,
//! which hazard sources run, whether agent 1 refines and how zones are
//! ranked. The stages follow the plan; none of them asks "which method?".

use crate::backends::Backends;
use crate::pipeline::decode::Reads;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::result::{Warning, WarningCode};

/// Where the semantic hazards come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Semantic {
    /// None: only geometry (and a client's hazard mask) count.
    None,
    /// The detector with the run's prompts and the pad prompt.
    Detector,
    /// The detector finds flat ground; everything else is unsafe.
    FlatGround,
    /// The VLM draws unsafe boxes itself.
    VlmBoxes,
}

/// What one run does, stage by stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    /// The method that runs (the one asked for, or what the backends allow).
    pub method: Method,
    /// The frames whose depth is needed (agent 1 sees every frame's).
    pub depth_frames: Vec<usize>,
    /// Whether the gradient step looks for geometric hazards.
    pub geometry: bool,
    /// Whether heights above the ground join them (with a camera).
    pub elevation: bool,
    pub semantic: Semantic,
    /// Rounds of agent 1 and refined detection; 0 without the agents.
    pub refine_rounds: u32,
    /// Whether agent 2 ranks the zones (else the heuristic order).
    pub agent_ranking: bool,
    /// How many of the last frames motion compares; 0: no motion (disabled, or one frame).
    pub motion_frames: usize,
    /// How many of the last frames a VLM or motion looks at (0: none; whether the
    /// decision frame is looked at otherwise is [`Plan::reads`]'s to say).
    pub frames_read: usize,
}

impl Plan {
    /// The best method the configured backends allow.
    pub fn default_method(backends: &Backends) -> Method {
        match (&backends.detector, &backends.vlm) {
            (Some(_), Some(_)) => Method::Seesay,
            (Some(_), None) => Method::DetectorGeometry,
            _ => Method::Geometry,
        }
    }

    /// The plan of a run of `frame_count` frames with these options, and a warning when
    /// the method asked for needs a backend that is not configured.
    pub fn resolve(options: &RunOptions, backends: &Backends, frame_count: usize) -> (Plan, Option<Warning>) {
        let asked = options.method.unwrap_or_else(|| Plan::default_method(backends));
        let (method, fallback) = runnable(asked, backends);
        (Plan::of(method, options, frame_count), fallback)
    }

    /// How many of a batch's last frames (with their depth maps) are stored for its run:
    /// those a run of `method` could read whatever backends it finds when it runs (a
    /// restart may find a VLM the first process lacked; a fallback reads less than the
    /// method it replaces), and at least the decision frame, which its pictures are drawn
    /// from. The frames before them are checked from their headers and not kept: no run
    /// of this method would read them.
    pub fn stored_frames(method: Method, options: &RunOptions, frame_count: usize) -> usize {
        Plan::of(method, options, frame_count)
            .frames_read
            .clamp(1, frame_count.max(1))
    }

    /// The plan of `method` with every backend it needs.
    fn of(method: Method, options: &RunOptions, frame_count: usize) -> Plan {
        let agents = method == Method::Seesay;
        let geometry = matches!(
            method,
            Method::Gradient | Method::DetectorGradient | Method::Seesay | Method::Geometry | Method::DetectorGeometry
        );
        let depth_frames = match (geometry || agents, agents) {
            (false, _) => Vec::new(),
            (true, true) => (0..frame_count).collect(),
            // The decision frame's (none of a batch without frames, which decoding refuses).
            (true, false) => frame_count.checked_sub(1).into_iter().collect(),
        };
        let semantic = match method {
            Method::Detector | Method::DetectorGradient | Method::DetectorGeometry | Method::Seesay => {
                Semantic::Detector
            }
            Method::FlatGround => Semantic::FlatGround,
            Method::VlmBoxes => Semantic::VlmBoxes,
            Method::Gradient | Method::Geometry => Semantic::None,
        };
        let refine_rounds = if agents { options.refine_rounds } else { 0 };
        let looks_for_motion = options
            .motion
            .looks_for_motion(method.looks_for_motion_by_default(), frame_count);
        let motion_frames = match options.motion.frames.min(frame_count) {
            n if looks_for_motion && n >= 2 => n,
            _ => 0,
        };
        // A VLM sees every frame; motion the last few.
        let frames_read = if refine_rounds > 0 || agents {
            frame_count
        } else {
            motion_frames
        };
        Plan {
            method,
            depth_frames,
            geometry,
            elevation: method.measures_elevation() && options.elevation.enabled,
            semantic,
            refine_rounds,
            agent_ranking: agents,
            motion_frames,
            frames_read,
        }
    }
}

impl Plan {
    /// The images of a batch this plan reads: every frame when a VLM sees them, the last
    /// few when motion compares them, the decision frame when a stage looks at it (a
    /// detector, a depth model for a batch posted without depth, `frame_pictures` drawn
    /// at the run's end), else no frame; the depth maps it uses. A method that reads
    /// the client's depth alone decodes one depth map: its pictures decode the stored
    /// frame when they are drawn.
    pub fn reads(&self, depth_posted: bool, frame_pictures: bool) -> Reads {
        let looks_at_decision_frame =
            self.semantic != Semantic::None || (!depth_posted && !self.depth_frames.is_empty()) || frame_pictures;
        Reads {
            recent_frames: self.frames_read.max(usize::from(looks_at_decision_frame)),
            motion_frames: self.motion_frames,
            depth_of: self.depth_frames.clone(),
        }
    }
}

/// The method that can run for `asked` with these backends, and a warning when it fell back.
fn runnable(asked: Method, backends: &Backends) -> (Method, Option<Warning>) {
    let detector = backends.detector.is_some();
    let vlm = backends.vlm.is_some();
    let fallback = |to: Method, missing: &str| {
        let message = format!("method {asked} needs {missing}, which is not configured; ran {to} instead");
        (to, Some(Warning::new(WarningCode::MethodFallback, message)))
    };
    match asked {
        // Each falls back to the method that looks with what is left: the paper's baselines to
        // its gradient step, the others to geometry.
        Method::Seesay if !detector => fallback(Method::Geometry, "a detector"),
        Method::Seesay if !vlm => fallback(Method::DetectorGeometry, "a VLM"),
        Method::DetectorGeometry if !detector => fallback(Method::Geometry, "a detector"),
        Method::Detector | Method::DetectorGradient | Method::FlatGround if !detector => {
            fallback(Method::Gradient, "a detector")
        }
        Method::VlmBoxes if !vlm => fallback(Method::Gradient, "a VLM"),
        _ => (asked, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(method: Method, frames: usize) -> (Plan, Option<Warning>) {
        let options = RunOptions {
            method: Some(method),
            ..RunOptions::default()
        };
        Plan::resolve(&options, &Backends::default(), frames)
    }

    #[test]
    fn the_gradient_method_needs_the_decision_frames_depth_only() {
        let (plan, fallback) = plan(Method::Gradient, 5);
        assert_eq!(fallback, None);
        assert_eq!(plan.depth_frames, vec![4]);
        assert!(plan.geometry);
        assert_eq!(
            (plan.semantic, plan.refine_rounds, plan.agent_ranking),
            (Semantic::None, 0, false)
        );
    }

    #[test]
    fn the_decision_frame_is_decoded_only_when_a_stage_looks_at_it() {
        let (gradient, _) = plan(Method::Gradient, 5);
        assert_eq!(gradient.reads(true, false).recent_frames, 0, "the client's depth alone");
        assert_eq!(gradient.reads(false, false).recent_frames, 1, "a depth model sees it");
        assert_eq!(gradient.reads(true, true).recent_frames, 1, "pictures drawn at the end");
        let with_detector = Plan {
            semantic: Semantic::Detector,
            ..gradient.clone()
        };
        assert_eq!(with_detector.reads(true, false).recent_frames, 1, "a detector sees it");
        let moving = RunOptions {
            method: Some(Method::Gradient),
            motion: crate::pipeline::motion::MotionParams {
                enabled: Some(true),
                ..Default::default()
            },
            ..RunOptions::default()
        };
        let (motion, _) = Plan::resolve(&moving, &Backends::default(), 5);
        assert_eq!(motion.reads(true, false).recent_frames, motion.motion_frames);
        assert!(motion.motion_frames >= 2);
    }

    #[test]
    fn a_batch_keeps_the_frames_its_method_could_read_with_every_backend() {
        let options = RunOptions::default();
        assert_eq!(Plan::stored_frames(Method::Gradient, &options, 5), 1);
        // Motion is on by default beyond the paper: its frames are kept.
        assert_eq!(Plan::stored_frames(Method::DetectorGeometry, &options, 5), 5);
        let still = RunOptions {
            motion: crate::pipeline::motion::MotionParams {
                enabled: Some(false),
                ..Default::default()
            },
            ..RunOptions::default()
        };
        assert_eq!(Plan::stored_frames(Method::DetectorGeometry, &still, 5), 1);
        // Seesay falls back without its backends, but a restart may find them.
        assert_eq!(Plan::stored_frames(Method::Seesay, &options, 5), 5);
        let moving = RunOptions {
            motion: crate::pipeline::motion::MotionParams {
                enabled: Some(true),
                frames: 3,
                ..Default::default()
            },
            ..RunOptions::default()
        };
        assert_eq!(Plan::stored_frames(Method::Gradient, &moving, 5), 3);
        assert_eq!(Plan::stored_frames(Method::Gradient, &moving, 1), 1);
        // Whatever the backends, a run reads no frame before the ones kept.
        for method in [Method::Seesay, Method::VlmBoxes, Method::FlatGround, Method::Geometry] {
            let asked = RunOptions {
                method: Some(method),
                ..moving.clone()
            };
            let (plan, _) = Plan::resolve(&asked, &Backends::default(), 5);
            let reads = plan.reads(false, true);
            let kept = Plan::stored_frames(method, &asked, 5);
            assert!(reads.recent_frames <= kept, "{method}");
            assert!(reads.depth_of.iter().all(|&i| i >= 5 - kept), "{method}");
        }
    }

    #[test]
    fn motion_is_on_by_default_beyond_the_paper_in_batches_of_three_frames_or_more() {
        for method in Method::ALL {
            let beyond = method.looks_for_motion_by_default();
            let expected = if beyond { 5 } else { 0 };
            assert_eq!(plan(method, 5).0.motion_frames, expected, "{method}");
            assert_eq!(plan(method, 3).0.motion_frames, if beyond { 3 } else { 0 }, "{method}");
            assert_eq!(plan(method, 2).0.motion_frames, 0, "{method}: two frames");
            assert_eq!(plan(method, 1).0.motion_frames, 0, "{method}: one frame");
        }
        assert!(!Method::Gradient.looks_for_motion_by_default());
        assert!(Method::Geometry.looks_for_motion_by_default());
    }

    #[test]
    fn an_explicit_motion_choice_holds_for_every_method() {
        let with = |enabled: bool, method: Method, frames: usize| {
            let options = RunOptions {
                method: Some(method),
                motion: crate::pipeline::motion::MotionParams {
                    enabled: Some(enabled),
                    ..Default::default()
                },
                ..RunOptions::default()
            };
            Plan::resolve(&options, &Backends::default(), frames).0.motion_frames
        };
        for method in Method::ALL {
            assert_eq!(with(false, method, 5), 0, "{method}");
            assert_eq!(with(true, method, 5), 5, "{method}");
            assert_eq!(with(true, method, 2), 2, "{method}: asked for, two frames do");
            assert_eq!(with(true, method, 1), 0, "{method}: one frame has no motion");
        }
    }

    #[test]
    fn a_fallback_keeps_the_motion_default_of_the_method_asked_for() {
        // The effective options decide motion from the method asked for; the method
        // that runs in its place must decide alike.
        for method in Method::ALL {
            let (ran, _) = runnable(method, &Backends::default());
            assert_eq!(
                ran.looks_for_motion_by_default(),
                method.looks_for_motion_by_default(),
                "{method} ran {ran}"
            );
            let effective = RunOptions {
                method: Some(method),
                ..RunOptions::default()
            }
            .effective(Method::Geometry, 5);
            let (plan, _) = Plan::resolve(&effective, &Backends::default(), 5);
            assert_eq!(
                plan.motion_frames > 0,
                effective.motion.enabled == Some(true),
                "{method}"
            );
        }
    }

    #[test]
    fn seesay_without_backends_runs_geometry_and_says_why() {
        let (plan, fallback) = plan(Method::Seesay, 5);
        assert_eq!(plan.method, Method::Geometry);
        assert!(plan.elevation);
        assert_eq!(plan.depth_frames, vec![4], "no agent sees the other frames");
        let fallback = fallback.unwrap();
        assert_eq!(fallback.code, WarningCode::MethodFallback);
        assert!(fallback.message.contains("needs a detector"), "{}", fallback.message);
    }

    #[test]
    fn without_backends_the_default_is_the_geometry_method() {
        assert_eq!(Plan::default_method(&Backends::default()), Method::Geometry);
    }

    #[test]
    fn the_papers_baselines_keep_the_gradient_step_alone() {
        for method in [Method::Gradient, Method::DetectorGradient] {
            assert!(!plan(method, 5).0.elevation, "{method}");
        }
        let options = RunOptions {
            method: Some(Method::Geometry),
            elevation: crate::pipeline::options::ElevationParams {
                enabled: false,
                ..Default::default()
            },
            ..RunOptions::default()
        };
        assert!(!Plan::resolve(&options, &Backends::default(), 5).0.elevation);
    }
}
