//! Depth-Anything-V2-style depth estimation through ONNX Runtime
//! ([`super::onnx_runtime`]): docs/method.md step 1.

use std::path::PathBuf;
use std::sync::Mutex;

use image::imageops::FilterType;
use image::RgbImage;
use ort::session::Session;
use ort::value::{Tensor, TensorElementType};

use super::onnx_runtime::{self, describe_type, ModelBytes};
use super::{BackendError, DepthEstimator};
use crate::pipeline::Plane;

/// Depth-Anything's patch size: both input sides are multiples of it.
pub const PATCH: u32 = 14;
/// The longest input side computed (a multiple of 14): bounds the tensor of a
/// very elongated frame, whose aspect is then not kept.
pub const MAX_INPUT_SIDE: u32 = 2044;
/// ImageNet statistics the Depth-Anything family was trained with.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Where the model and the runtime are, and how to run them.
#[derive(Debug, Clone)]
pub struct OnnxDepthConfig {
    pub model_path: PathBuf,
    /// The ONNX Runtime library; `None`: `ORT_DYLIB_PATH`.
    pub library: Option<PathBuf>,
    /// Short side of the model input (rounded to a multiple of 14), unless the model fixes it.
    pub input_short_side: u32,
    /// Intra-op threads of one inference.
    pub threads: usize,
}

/// The nearest multiple of [`PATCH`], at least one patch.
pub fn round_to_patch(v: f64) -> u32 {
    ((v / PATCH as f64).round() as u32).max(1) * PATCH
}

/// The model input `(width, height)` for a frame: short side `short_side`
/// rounded to a multiple of 14, long side scaled alike, keeping the aspect;
/// a spatial size the model fixes wins. No computed side exceeds [`MAX_INPUT_SIDE`].
pub fn input_size(frame: (u32, u32), short_side: u32, fixed: (Option<u32>, Option<u32>)) -> (u32, u32) {
    let (w, h) = (frame.0.max(1) as f64, frame.1.max(1) as f64);
    let short = round_to_patch(short_side.min(MAX_INPUT_SIDE) as f64) as f64;
    let scale = short / w.min(h);
    let side = |v: f64| round_to_patch(v * scale).min(MAX_INPUT_SIDE);
    let width = fixed.0.unwrap_or_else(|| side(w));
    let height = fixed.1.unwrap_or_else(|| side(h));
    (width, height)
}

/// Bilinear resampling with pixel centres aligned (`align_corners = false`).
pub fn resize_bilinear(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
    let axis = |d: usize, s: usize| -> Vec<(usize, usize, f32)> {
        (0..d)
            .map(|i| {
                let x = ((i as f64 + 0.5) * s as f64 / d as f64 - 0.5).clamp(0.0, (s - 1) as f64);
                let x0 = x.floor() as usize;
                let x1 = (x0 + 1).min(s - 1);
                (x0, x1, (x - x0 as f64) as f32)
            })
            .collect()
    };
    let xs = axis(dw, sw);
    let ys = axis(dh, sh);
    let mut out = Vec::with_capacity(dw * dh);
    for &(y0, y1, fy) in &ys {
        let (r0, r1) = (&src[y0 * sw..(y0 + 1) * sw], &src[y1 * sw..(y1 + 1) * sw]);
        for &(x0, x1, fx) in &xs {
            let top = r0[x0] + (r0[x1] - r0[x0]) * fx;
            let bottom = r1[x0] + (r1[x1] - r1[x0]) * fx;
            out.push(top + (bottom - top) * fy);
        }
    }
    out
}

/// A spatial dimension: fixed when positive, free when -1.
fn fixed_dim(d: i64) -> Option<u32> {
    (d > 0).then_some(d as u32)
}

/// A Depth-Anything-style ONNX model.
pub struct OnnxDepth {
    session: Mutex<Session>,
    fixed: (Option<u32>, Option<u32>),
    input_short_side: u32,
    description: String,
}

impl OnnxDepth {
    /// Loads the runtime (once) and the model, refusing a model of the wrong shape.
    pub fn load(config: &OnnxDepthConfig) -> Result<Self, BackendError> {
        let model = &config.model_path;
        let name = model
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !model.is_file() {
            return Err(BackendError::Unavailable(format!(
                "the depth model {} does not exist",
                model.display()
            )));
        }
        let rt = onnx_runtime::runtime(config.library.as_deref())?;
        let what = format!("the depth model {}", model.display());
        let session = onnx_runtime::session(rt, ModelBytes::File(model), config.threads, &what)?;
        let fixed = check_signature(&session)
            .map_err(|why| BackendError::Unavailable(format!("the depth model {name} {why}")))?;
        let description = format!("{name} on ONNX Runtime {}", rt.version);
        Ok(Self {
            session: Mutex::new(session),
            fixed,
            input_short_side: config.input_short_side,
            description,
        })
    }
}

/// Checks for one float input `[1, 3, H, W]` and a float output `[1, H, W]`
/// or `[1, 1, H, W]`; returns the spatial size the model fixes, if any.
fn check_signature(session: &Session) -> Result<(Option<u32>, Option<u32>), String> {
    let expected = "expected one float32 input [1, 3, H, W] and a float32 output [1, H, W] or [1, 1, H, W]";
    let inputs = session.inputs();
    let outputs = session.outputs();
    if inputs.len() != 1 || outputs.is_empty() {
        return Err(format!(
            "has {} inputs and {} outputs; {expected}",
            inputs.len(),
            outputs.len()
        ));
    }
    let (input, output) = (&inputs[0], &outputs[0]);
    let one = |d: i64| d == 1 || d < 0;
    let input_ok = input.dtype().tensor_type() == Some(TensorElementType::Float32)
        && input
            .dtype()
            .tensor_shape()
            .is_some_and(|s| s.len() == 4 && one(s[0]) && (s[1] == 3 || s[1] < 0));
    let output_ok = output.dtype().tensor_type() == Some(TensorElementType::Float32)
        && output.dtype().tensor_shape().is_some_and(|s| match s.len() {
            3 => one(s[0]),
            4 => one(s[0]) && one(s[1]),
            _ => false,
        });
    if !input_ok || !output_ok {
        return Err(format!(
            "has input {:?} {} and output {:?} {}; {expected}",
            input.name(),
            describe_type(input.dtype()),
            output.name(),
            describe_type(output.dtype()),
        ));
    }
    let shape = input.dtype().tensor_shape().map(|s| (s[3], s[2])).unwrap_or((-1, -1));
    Ok((fixed_dim(shape.0), fixed_dim(shape.1)))
}

/// RGB to `[0, 1]`, ImageNet-normalised, bicubic-resized, NCHW.
pub fn preprocess(frame: &RgbImage, width: u32, height: u32) -> Vec<f32> {
    let resized;
    let image = if frame.dimensions() == (width, height) {
        frame
    } else {
        resized = image::imageops::resize(frame, width, height, FilterType::CatmullRom);
        &resized
    };
    let plane = (width * height) as usize;
    let mut data = vec![0f32; 3 * plane];
    for (i, pixel) in image.pixels().enumerate() {
        for c in 0..3 {
            data[c * plane + i] = (pixel[c] as f32 / 255.0 - MEAN[c]) / STD[c];
        }
    }
    data
}

impl DepthEstimator for OnnxDepth {
    fn describe(&self) -> String {
        self.description.clone()
    }

    fn estimate(&self, frame: &RgbImage) -> Result<Plane, BackendError> {
        let (fw, fh) = frame.dimensions();
        if fw == 0 || fh == 0 {
            return Err(BackendError::Inference("the frame is empty".into()));
        }
        let (iw, ih) = input_size((fw, fh), self.input_short_side, self.fixed);
        let input = Tensor::from_array(([1usize, 3, ih as usize, iw as usize], preprocess(frame, iw, ih)))
            .map_err(|e| BackendError::Inference(format!("cannot build the depth input: {e}")))?;
        let (ow, oh, depth) = {
            let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
            let outputs = session
                .run(ort::inputs![input])
                .map_err(|e| BackendError::Inference(format!("depth inference failed: {e}")))?;
            let (shape, data) = outputs[0]
                .try_extract_tensor::<f32>()
                .map_err(|e| BackendError::Inference(format!("the depth output is not float32: {e}")))?;
            let dims: Vec<i64> = shape.iter().copied().collect();
            let (oh, ow) = match dims.as_slice() {
                [1, h, w] | [1, 1, h, w] => (*h as usize, *w as usize),
                other => {
                    return Err(BackendError::Inference(format!(
                        "the depth output has shape {other:?}, not [1, H, W]"
                    )))
                }
            };
            if oh == 0 || ow == 0 || data.len() != oh * ow {
                return Err(BackendError::Inference(format!(
                    "the depth output {dims:?} holds {} values",
                    data.len()
                )));
            }
            (ow, oh, data.to_vec())
        };
        if depth.iter().any(|v| !v.is_finite()) {
            return Err(BackendError::Inference(
                "the depth model produced non-finite values".into(),
            ));
        }
        let data = resize_bilinear(&depth, ow, oh, fw as usize, fh as usize);
        Ok(Plane::from_vec(fw as usize, fh as usize, data))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_input_keeps_aspect_with_sides_in_multiples_of_14() {
        assert_eq!(input_size((1920, 1080), 518, (None, None)), (924, 518));
        assert_eq!(input_size((640, 480), 518, (None, None)), (686, 518));
        assert_eq!(input_size((480, 640), 500, (None, None)), (504, 672));
    }

    #[test]
    fn a_size_the_model_fixes_wins() {
        assert_eq!(input_size((1920, 1080), 518, (Some(518), Some(518))), (518, 518));
        assert_eq!(input_size((100, 50), 28, (Some(70), None)), (70, 28));
    }

    #[test]
    fn tiny_inputs_keep_at_least_one_patch() {
        assert_eq!(input_size((10, 1), 1, (None, None)), (140, 14));
        assert_eq!(input_size((1, 1), 0, (None, None)), (14, 14));
    }

    #[test]
    fn elongated_frames_are_bounded() {
        assert_eq!(input_size((40_000, 100), 518, (None, None)), (MAX_INPUT_SIDE, 518));
    }

    #[test]
    fn preprocessing_normalises_with_imagenet_statistics_in_nchw() {
        let frame = RgbImage::from_pixel(2, 1, image::Rgb([255, 0, 128]));
        let data = preprocess(&frame, 2, 1);
        let expect = [
            (1.0 - MEAN[0]) / STD[0],
            (0.0 - MEAN[1]) / STD[1],
            (128.0 / 255.0 - MEAN[2]) / STD[2],
        ];
        for c in 0..3 {
            for i in 0..2 {
                assert!((data[c * 2 + i] - expect[c]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn bilinear_resize_keeps_constants_and_interpolates_ramps() {
        assert!(resize_bilinear(&[2.0; 4], 2, 2, 5, 3)
            .iter()
            .all(|&v| (v - 2.0).abs() < 1e-6));
        let up = resize_bilinear(&[0.0, 1.0], 2, 1, 4, 1);
        assert_eq!(up, vec![0.0, 0.25, 0.75, 1.0]);
    }
}
