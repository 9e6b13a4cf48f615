//! The models behind small traits: depth estimation, open-vocabulary
//! detection and the VLM agents. Each is optional; the runner falls back
//! when one is absent or fails.

#[cfg(test)]
mod answers_fuzz;
pub mod detections;
pub mod dinox;
pub mod images;
pub mod onnx_depth;
pub mod onnx_runtime;
pub mod openai;
pub mod retry;
pub mod rle;
pub mod roboflow;
pub mod yolox;

use std::sync::Arc;

use async_trait::async_trait;
use image::{GrayImage, RgbImage};
use thiserror::Error;

use crate::cpu::CpuPool;
use crate::pipeline::hazards::Detection;
use crate::pipeline::Plane;
use crate::secret::Secret;

/// What went wrong with a backend, without secrets.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum BackendError {
    /// Not configured, or its library or model could not be loaded.
    #[error("{0}")]
    Unavailable(String),
    /// The upstream did not answer in time.
    #[error("{service} did not answer within {seconds:.1} s")]
    Timeout { service: String, seconds: f64 },
    /// The upstream answered with an error status or code.
    #[error("{service} answered {status}: {message}")]
    Upstream {
        service: String,
        status: String,
        message: String,
    },
    /// The upstream answered something that is not what its protocol promises.
    #[error("{service} answered something unusable: {message}")]
    InvalidAnswer { service: String, message: String },
    /// The VLM declined to answer.
    #[error("{service} refused: {message}")]
    Refused { service: String, message: String },
    /// Local inference failed.
    #[error("{0}")]
    Inference(String),
}

/// Relative depth from one RGB frame. Blocking: call on a CPU worker.
pub trait DepthEstimator: Send + Sync {
    /// A short description for readiness and warnings (e.g. the model file's name).
    fn describe(&self) -> String;
    /// Raw relative depth (larger = nearer for Depth-Anything), at the frame's size.
    fn estimate(&self, frame: &RgbImage) -> Result<Plane, BackendError>;
}

/// Open-vocabulary detection from text prompts.
#[async_trait]
pub trait Detector: Send + Sync {
    fn describe(&self) -> String;
    /// The name of a closed vocabulary ("yolox"); `None` for an
    /// open-vocabulary detector, which looks for any prompt.
    fn closed_vocabulary(&self) -> Option<String> {
        None
    }
    /// Objects in `frame` matching any of `prompts`, in pixels of `frame`.
    async fn detect(&self, frame: Arc<RgbImage>, prompts: &[String]) -> Result<Vec<Detection>, BackendError>;
    /// [`Detector::detect`] with the problems that did not fail the pass (a mask
    /// that did not decode, retries), for the run's `warnings`. The clients of
    /// this crate implement this one; `detect` logs the warnings and drops them.
    async fn detect_reporting(
        &self,
        frame: Arc<RgbImage>,
        prompts: &[String],
    ) -> Result<DetectionReport, BackendError> {
        Ok(DetectionReport {
            detections: self.detect(frame, prompts).await?,
            ..DetectionReport::default()
        })
    }
}

/// One detection pass and the problems in it that did not fail it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DetectionReport {
    pub detections: Vec<Detection>,
    /// Human-readable, without secrets (e.g. "DINO-X: the mask of \"car\" did not decode; its box is used").
    pub warnings: Vec<String>,
    /// The prompts (trimmed) a closed-vocabulary detector has no class for: not looked for.
    pub unseen: Vec<String>,
}

impl DetectionReport {
    /// The detections, after logging the warnings.
    pub fn into_logged(self, service: &str) -> Vec<Detection> {
        for warning in &self.warnings {
            tracing::warn!(service, "{warning}");
        }
        self.detections
    }
}

/// What VLM agent 1 sees (docs/method.md, step 5).
#[derive(Debug, Clone)]
pub struct PadAssessmentRequest {
    /// RGB frames, oldest first (only the decision frame in single-frame mode).
    pub frames: Vec<Arc<RgbImage>>,
    /// The 8-bit depth views of the frames that have depth (nearer brighter), in frame
    /// order; a frame whose depth failed has none, so each view names its frame.
    pub depth_views: Vec<DepthView>,
    /// The fusion overlay of the decision frame (green safe, red unsafe).
    pub overlay: Arc<RgbImage>,
    /// The current prompt list.
    pub prompts: Vec<String>,
    /// What moved over the frames (empty when motion was not looked for or found nothing).
    pub tracks: Vec<crate::pipeline::motion::Track>,
}

/// The depth view of one frame of a [`PadAssessmentRequest`].
#[derive(Debug, Clone)]
pub struct DepthView {
    /// The frame's position in `frames`.
    pub frame: usize,
    pub image: Arc<GrayImage>,
}

impl PadAssessmentRequest {
    pub fn single_frame(&self) -> bool {
        self.frames.len() == 1
    }
}

/// VLM agent 1's answer, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct PadAssessment {
    pub landing_pad_safe: Option<bool>,
    pub reasoning: String,
    pub future_prediction: String,
    pub updated_prompt_list: Vec<String>,
}

/// A candidate as agent 2 sees it: coordinates normalised by the frame size.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CandidateForRanking {
    pub index: usize,
    pub cx_norm: f64,
    pub cy_norm: f64,
    pub r_norm_w: f64,
    pub r_norm_h: f64,
    pub safe_ratio: f64,
    /// Metric figures, with a camera: distances from below the drone, to the nearest
    /// hazard and to the pad, in metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ground: Option<crate::pipeline::ground_candidates::GroundFigures>,
}

/// What VLM agent 2 sees (docs/method.md, step 7).
#[derive(Debug, Clone)]
pub struct RankingRequest {
    pub frames: Vec<Arc<RgbImage>>,
    /// The final overlay with every candidate drawn and numbered.
    pub candidates_overlay: Arc<RgbImage>,
    pub candidates: Vec<CandidateForRanking>,
    pub preference: Option<String>,
    pub top_n: usize,
}

/// An unsafe box from the plain-VLM baseline, `[xmin, ymin, xmax, ymax]` in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct UnsafeBox {
    pub label: String,
    pub bbox: [f64; 4],
}

/// A vision-language model playing the agents of See&Say.
#[async_trait]
pub trait Vlm: Send + Sync {
    fn describe(&self) -> String;
    /// Agent 1: pad verdict and refined prompt list.
    async fn assess_pad(&self, request: &PadAssessmentRequest) -> Result<PadAssessment, BackendError>;
    /// Agent 2: `(index, reason)` best first; may be invalid or short, the caller checks.
    async fn rank_zones(&self, request: &RankingRequest) -> Result<Vec<(usize, String)>, BackendError>;
    /// The plain-VLM baseline: boxes of unsafe zones in the decision frame.
    async fn unsafe_boxes(&self, frame: Arc<RgbImage>) -> Result<Vec<UnsafeBox>, BackendError>;
}

/// The backends a process has configured; any may be absent.
#[derive(Clone, Default)]
pub struct Backends {
    pub depth: Option<Arc<dyn DepthEstimator>>,
    pub detector: Option<Arc<dyn Detector>>,
    pub vlm: Option<Arc<dyn Vlm>>,
}

/// Builds the backends the flags ask for; local models compute on `cpu`. A
/// backend that was asked for and cannot be set up (missing model, wrong ONNX
/// Runtime, missing token, a URL that is not one) is an error naming what is
/// wrong. The default detector (`auto`) is the local one when ONNX Runtime is
/// found, else none, said in a warning at start. Without a local model, ONNX
/// Runtime is never loaded.
pub fn build(args: &crate::config::BackendArgs, cpu: &CpuPool) -> Result<Backends, BackendError> {
    use crate::config::{DetectorKind, VlmKind};

    let depth: Option<Arc<dyn DepthEstimator>> = match &args.depth_model {
        None => None,
        Some(model_path) => Some(Arc::new(onnx_depth::OnnxDepth::load(&onnx_depth::OnnxDepthConfig {
            model_path: model_path.clone(),
            library: args.ort_lib.clone(),
            input_short_side: args.depth_input,
            threads: args.depth_threads,
        })?)),
    };

    if args.detector != DetectorKind::None && !(0.0..=1.0).contains(&args.detector_threshold) {
        return Err(BackendError::Unavailable(format!(
            "--detector-threshold {} is not between 0 and 1",
            args.detector_threshold
        )));
    }
    let detector_url = args.detector_url.as_deref().map(str::trim).filter(|u| !u.is_empty());
    if let Some(url) = detector_url {
        check_url("--detector-url", url)?;
    }
    if !matches!(args.detector, DetectorKind::Yolox | DetectorKind::Auto)
        && (args.detector_model.is_some() || args.detector_classes.is_some())
    {
        return Err(BackendError::Unavailable(format!(
            "--detector-model and --detector-classes are for --detector yolox, not {:?}",
            args.detector
        )));
    }
    if !(0.0..=1.0).contains(&args.detector_nms_iou) {
        return Err(BackendError::Unavailable(format!(
            "--detector-nms-iou {} is not between 0 and 1",
            args.detector_nms_iou
        )));
    }
    let yolox = || {
        yolox::YoloxDetector::load(
            &yolox::YoloxConfig {
                model_path: args.detector_model.clone(),
                classes_path: args.detector_classes.clone(),
                library: args.ort_lib.clone(),
                threads: args.detector_threads,
                threshold: args.detector_threshold,
                nms_iou: args.detector_nms_iou,
                tile: args.detector_tile,
            },
            cpu.clone(),
        )
    };
    let detector: Option<Arc<dyn Detector>> = match args.detector {
        DetectorKind::None => None,
        DetectorKind::Yolox => Some(Arc::new(yolox()?)),
        DetectorKind::Auto => match onnx_runtime::library_path(args.ort_lib.as_deref()) {
            Err(_) => {
                tracing::warn!(
                    "no detector: the local one (yolox) needs ONNX Runtime, which was not found; \
                     `tests/fetch-onnxruntime` fetches it and prints the path to give as ORT_DYLIB_PATH \
                     (or --ort-lib). Without a detector, runs cannot see people, vehicles or objects"
                );
                None
            }
            Ok(_) => match yolox() {
                Ok(detector) => {
                    tracing::info!(detector = %detector.describe(), "local detector loaded");
                    Some(Arc::new(detector))
                }
                Err(e) => {
                    tracing::warn!("no detector: the local one (yolox) could not be loaded: {e}");
                    None
                }
            },
        },
        DetectorKind::Dinox => {
            let token = Secret::non_empty(args.dinox_api_token.as_ref()).ok_or_else(|| {
                BackendError::Unavailable("--detector dinox needs an API token: set DINOX_API_TOKEN".into())
            })?;
            let config = dinox::DinoxConfig::new(
                detector_url,
                token.expose(),
                args.detector_threshold,
                args.detector_timeout,
            );
            Some(Arc::new(dinox::DinoxDetector::new(config)?))
        }
        DetectorKind::RoboflowSam3 | DetectorKind::RoboflowGdino => {
            let model = if args.detector == DetectorKind::RoboflowSam3 {
                roboflow::RoboflowModel::Sam3
            } else {
                roboflow::RoboflowModel::GroundingDino
            };
            let mut config =
                roboflow::RoboflowConfig::new(model, detector_url, args.detector_threshold, args.detector_timeout);
            config.api_key = Secret::non_empty(args.roboflow_api_key.as_ref());
            Some(Arc::new(roboflow::RoboflowDetector::new(config)?))
        }
    };

    let vlm: Option<Arc<dyn Vlm>> = match args.vlm {
        VlmKind::None => None,
        VlmKind::Openai => {
            let config = openai::OpenAiConfig::from_args(args);
            let url = check_url("--vlm-url", &config.base_url)?;
            if config.api_key.is_none() && url.host_str() == Some("api.openai.com") {
                return Err(BackendError::Unavailable(
                    "--vlm openai at api.openai.com needs a key: set OPENAI_API_KEY".into(),
                ));
            }
            if let Some(effort) = &config.reasoning_effort {
                if !["minimal", "low", "medium", "high"].contains(&effort.as_str()) {
                    return Err(BackendError::Unavailable(format!(
                        "--vlm-reasoning-effort {effort:?} is not one of minimal, low, medium, high"
                    )));
                }
            }
            if config.max_tokens == 0 {
                return Err(BackendError::Unavailable("--vlm-max-tokens must be at least 1".into()));
            }
            Some(Arc::new(openai::OpenAiVlm::new(config)?))
        }
    };

    Ok(Backends { depth, detector, vlm })
}

/// An http(s) URL, or an error naming the flag.
fn check_url(flag: &str, url: &str) -> Result<reqwest::Url, BackendError> {
    match reqwest::Url::parse(url) {
        Ok(parsed) if matches!(parsed.scheme(), "http" | "https") && parsed.host_str().is_some() => Ok(parsed),
        _ => Err(BackendError::Unavailable(format!(
            "{flag} {url:?} is not an http(s) URL"
        ))),
    }
}
