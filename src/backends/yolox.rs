//! A local detector: YOLOX through ONNX Runtime ([`super::onnx_runtime`]),
//! on the CPU workers. The shipped model (`models/yolox_nano/`, 80 COCO
//! classes, Apache-2.0) is compiled into the binary; `--detector-model`
//! takes another raw YOLOX export (any input size that is a multiple of 32,
//! any class list with `--detector-classes`).
//!
//! A closed vocabulary: the run's prompts map onto the model's classes
//! ([`vocabulary`]), and a prompt that maps to none is reported in the pass
//! (`DetectionReport::unseen`). There is no pad class.

pub mod decode;
pub mod letterbox;
pub mod tiles;
pub mod vocabulary;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use image::RgbImage;
use ort::session::Session;
use ort::value::{Tensor, TensorElementType};

use self::decode::Candidate;
use self::letterbox::{letterbox, Region};
use self::vocabulary::Vocabulary;
use super::onnx_runtime::{self, describe_type, ModelBytes};
use super::{BackendError, DetectionReport, Detector};
use crate::cpu::CpuPool;
use crate::pipeline::hazards::Detection;

/// The shipped model: YOLOX-nano, 416×416, COCO (see `models/yolox_nano/README.md`).
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/yolox_nano/yolox_nano.onnx");
/// Its file name, for descriptions.
pub const SHIPPED_MODEL_NAME: &str = "yolox_nano.onnx";

/// What to load and how to run it.
#[derive(Debug, Clone)]
pub struct YoloxConfig {
    /// A YOLOX export; `None`: the shipped model.
    pub model_path: Option<PathBuf>,
    /// Its class names, one a line, in output order; `None`: the 80 COCO classes.
    pub classes_path: Option<PathBuf>,
    /// The ONNX Runtime library; `None`: `ORT_DYLIB_PATH`.
    pub library: Option<PathBuf>,
    /// Intra-op threads of one inference.
    pub threads: usize,
    /// Boxes scoring (objectness × class) below this are dropped.
    pub threshold: f32,
    /// IoU above which a box of the same class is suppressed.
    pub nms_iou: f64,
    /// Side of the square tiles looked at besides the whole frame, in frame pixels; 0: none.
    pub tile: u32,
}

/// The loaded model, shared with the CPU workers.
struct Model {
    session: Mutex<Session>,
    /// Input `(width, height)`.
    input: (u32, u32),
    /// Values per output row: 5 + classes.
    columns: usize,
    vocabulary: Vocabulary,
    threshold: f32,
    nms_iou: f64,
    tile: u32,
}

/// YOLOX behind the [`Detector`] trait.
pub struct YoloxDetector {
    model: Arc<Model>,
    cpu: CpuPool,
    description: String,
}

impl YoloxDetector {
    /// Loads the runtime (once) and the model, refusing a model of the wrong shape or a
    /// class list of another length; one inference on a grey input proves it runs.
    pub fn load(config: &YoloxConfig, cpu: CpuPool) -> Result<Self, BackendError> {
        let (name, bytes) = match &config.model_path {
            None => (
                format!("{SHIPPED_MODEL_NAME} (shipped)"),
                ModelBytes::Embedded(SHIPPED_MODEL),
            ),
            Some(path) => {
                if !path.is_file() {
                    return Err(BackendError::Unavailable(format!(
                        "the detector model {} does not exist",
                        path.display()
                    )));
                }
                (path.display().to_string(), ModelBytes::File(path))
            }
        };
        let vocabulary = match &config.classes_path {
            None => Vocabulary::coco(),
            Some(path) => Vocabulary::from_file(path)?,
        };
        let rt = onnx_runtime::runtime(config.library.as_deref())?;
        let what = format!("the detector model {name}");
        let session = onnx_runtime::session(rt, bytes, config.threads, &what)?;
        let unusable = |why: String| BackendError::Unavailable(format!("{what} {why}"));
        let input = check_signature(&session, vocabulary.len()).map_err(unusable)?;
        let model = Model {
            session: Mutex::new(session),
            input,
            columns: 5 + vocabulary.len(),
            vocabulary,
            threshold: config.threshold,
            nms_iou: config.nms_iou,
            tile: config.tile,
        };
        let grey = vec![letterbox::PAD_VALUE; 3 * (input.0 * input.1) as usize];
        model.infer(grey).map_err(|e| unusable(format!("does not run: {e}")))?;
        let classes = if config.classes_path.is_none() {
            "80 COCO classes".to_string()
        } else {
            format!("{} classes", model.vocabulary.len())
        };
        let tiles = match config.tile {
            0 => "no tiles".to_string(),
            side => format!("tiles of {side} px"),
        };
        let description = format!(
            "YOLOX {name}, {}×{} input, {classes}, {tiles}, on ONNX Runtime {}",
            input.0, input.1, rt.version
        );
        Ok(Self {
            model: Arc::new(model),
            cpu,
            description,
        })
    }

    /// One detection pass on the calling thread (the [`Detector`] runs it on a CPU worker).
    pub fn detect_blocking(&self, frame: &RgbImage, prompts: &[String]) -> Result<DetectionReport, BackendError> {
        self.model.detect(frame, prompts)
    }

    /// The model's input `(width, height)`.
    pub fn input_size(&self) -> (u32, u32) {
        self.model.input
    }

    /// One inference of a letterboxed input tensor: the raw output rows (the bench times it).
    pub fn infer(&self, tensor: Vec<f32>) -> Result<Vec<f32>, BackendError> {
        self.model.infer(tensor)
    }
}

/// Checks for one float32 input `[1, 3, H, W]` with H and W fixed multiples of 32 and a
/// float32 output `[1, rows, 5 + classes]` (dimensions the model leaves free are checked
/// on the first inference); returns `(W, H)`.
fn check_signature(session: &Session, classes: usize) -> Result<(u32, u32), String> {
    let expected = format!(
        "expected one float32 input [1, 3, H, W] (H and W fixed multiples of 32) and a float32 output \
         [1, rows, {}] (raw YOLOX: x, y, w, h, objectness, {classes} class scores)",
        5 + classes
    );
    let (inputs, outputs) = (session.inputs(), session.outputs());
    if inputs.len() != 1 || outputs.is_empty() {
        return Err(format!(
            "has {} inputs and {} outputs; {expected}",
            inputs.len(),
            outputs.len()
        ));
    }
    let (input, output) = (&inputs[0], &outputs[0]);
    let found = || {
        format!(
            "has input {:?} {} and output {:?} {}; {expected}",
            input.name(),
            describe_type(input.dtype()),
            output.name(),
            describe_type(output.dtype()),
        )
    };
    let input_shape = input
        .dtype()
        .tensor_shape()
        .filter(|_| input.dtype().tensor_type() == Some(TensorElementType::Float32))
        .map(|s| s.iter().copied().collect::<Vec<i64>>())
        .ok_or_else(found)?;
    let size = match input_shape.as_slice() {
        [n, 3, h, w] if (*n == 1 || *n < 0) && *h > 0 && *w > 0 && h % 32 == 0 && w % 32 == 0 => (*w as u32, *h as u32),
        _ => return Err(found()),
    };
    let output_shape = output
        .dtype()
        .tensor_shape()
        .filter(|_| output.dtype().tensor_type() == Some(TensorElementType::Float32))
        .map(|s| s.iter().copied().collect::<Vec<i64>>())
        .ok_or_else(found)?;
    let rows = decode::grid_rows(size) as i64;
    let fits = |d: i64, want: i64| d < 0 || d == want;
    match output_shape.as_slice() {
        [n, r, c] if fits(*n, 1) && fits(*r, rows) && fits(*c, 5 + classes as i64) => Ok(size),
        [_, _, c] if *c > 5 && *c != 5 + classes as i64 => Err(format!(
            "gives {} class scores a row, but the class list has {classes} names (give the model's own \
             list with --detector-classes)",
            c - 5
        )),
        _ => Err(found()),
    }
}

impl Model {
    /// The raw output of one input tensor, checked against the expected shape.
    fn infer(&self, tensor: Vec<f32>) -> Result<Vec<f32>, BackendError> {
        let (w, h) = (self.input.0 as usize, self.input.1 as usize);
        let input = Tensor::from_array(([1usize, 3, h, w], tensor))
            .map_err(|e| BackendError::Inference(format!("cannot build the detector input: {e}")))?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![input])
            .map_err(|e| BackendError::Inference(format!("detector inference failed: {e}")))?;
        let (shape, data) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(|e| BackendError::Inference(format!("the detector output is not float32: {e}")))?;
        let dims: Vec<i64> = shape.iter().copied().collect();
        let rows = decode::grid_rows(self.input) as i64;
        if dims != [1, rows, self.columns as i64] || data.len() != rows as usize * self.columns {
            return Err(BackendError::Inference(format!(
                "the detector output has shape {dims:?}, not [1, {rows}, {}]",
                self.columns
            )));
        }
        Ok(data.to_vec())
    }

    /// The candidates of one region of the frame.
    fn region_candidates(
        &self,
        frame: &RgbImage,
        region: Region,
        wanted: &[usize],
    ) -> Result<Vec<Candidate>, BackendError> {
        let mut boxed = letterbox(frame, region, self.input);
        let output = self.infer(std::mem::take(&mut boxed.tensor))?;
        Ok(decode::candidates(
            &output,
            self.columns,
            self.input,
            wanted,
            self.threshold,
            &boxed,
        ))
    }

    fn detect(&self, frame: &RgbImage, prompts: &[String]) -> Result<DetectionReport, BackendError> {
        let (width, height) = frame.dimensions();
        if width == 0 || height == 0 {
            return Err(BackendError::Inference("the frame is empty".into()));
        }
        let resolved = self.vocabulary.resolve(prompts);
        let classes: Vec<usize> = resolved.wanted.iter().map(|(class, _)| *class).collect();
        let mut found = Vec::new();
        if !classes.is_empty() {
            found = self.region_candidates(frame, Region::whole(frame), &classes)?;
            for tile in tiles::tiles(width, height, self.tile) {
                let whole = self
                    .region_candidates(frame, tile, &classes)?
                    .into_iter()
                    .filter(|c| !tiles::cut_by_inner_border(&c.bbox, tile, width, height));
                found.extend(whole);
            }
        }
        let detections = decode::suppress(found, self.nms_iou)
            .into_iter()
            .filter_map(|c| {
                let bbox = super::detections::frame_box(c.bbox, 1.0, 1.0, width, height)?;
                let label = resolved.wanted.iter().find(|(class, _)| *class == c.class)?.1.clone();
                Some(Detection {
                    label,
                    score: c.score,
                    bbox,
                    mask: None,
                })
            })
            .collect();
        Ok(DetectionReport {
            detections,
            warnings: Vec::new(),
            unseen: resolved.unseen,
        })
    }
}

#[async_trait]
impl Detector for YoloxDetector {
    fn describe(&self) -> String {
        self.description.clone()
    }

    fn closed_vocabulary(&self) -> Option<String> {
        Some("yolox".into())
    }

    async fn detect(&self, frame: Arc<RgbImage>, prompts: &[String]) -> Result<Vec<Detection>, BackendError> {
        Ok(self.detect_reporting(frame, prompts).await?.detections)
    }

    async fn detect_reporting(
        &self,
        frame: Arc<RgbImage>,
        prompts: &[String],
    ) -> Result<DetectionReport, BackendError> {
        let (model, prompts) = (self.model.clone(), prompts.to_vec());
        self.cpu
            .run(move || model.detect(&frame, &prompts))
            .await
            .map_err(|e| BackendError::Inference(format!("the detector stopped: {e}")))?
    }
}
