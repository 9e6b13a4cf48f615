//! Real ONNX inference through the dynamically loaded ONNX Runtime, on tiny
//! models written by `support::onnx`.
//!
//! Needs the library: run `tests/fetch-onnxruntime` and set `ORT_DYLIB_PATH`
//! to the path it prints. Without it these tests say so and pass, unless
//! `SEESAY_REQUIRE_ORT=1` (CI) makes a missing library a failure.

mod support;

use std::path::{Path, PathBuf};

use image::RgbImage;
use seesay::backends::onnx_depth::{OnnxDepth, OnnxDepthConfig, MEAN, STD};
use seesay::backends::onnx_runtime;
use seesay::backends::{BackendError, DepthEstimator};
use support::onnx;

fn write_model(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

fn config(model: PathBuf, lib: PathBuf) -> OnnxDepthConfig {
    OnnxDepthConfig {
        model_path: model,
        library: Some(lib),
        input_short_side: 28,
        threads: 1,
    }
}

/// What the mean-of-channels model gives for one colour.
fn expected_mean(rgb: [u8; 3]) -> f32 {
    (0..3).map(|c| (rgb[c] as f32 / 255.0 - MEAN[c]) / STD[c]).sum::<f32>() / 3.0
}

#[test]
fn the_mean_model_gives_the_normalised_channel_mean_at_frame_size() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "mean.onnx", &onnx::mean_depth_model());
    let depth = OnnxDepth::load(&config(model, lib)).unwrap();
    let colour = [200, 100, 50];
    let plane = depth
        .estimate(&RgbImage::from_pixel(30, 20, image::Rgb(colour)))
        .unwrap();
    assert_eq!((plane.width, plane.height), (30, 20));
    let want = expected_mean(colour);
    assert!(
        plane.data.iter().all(|v| (v - want).abs() < 1e-4),
        "want {want}, got {:?}",
        &plane.data[..4]
    );
    assert!(depth.describe().contains("mean.onnx"));
    assert!(depth.describe().contains("1.31"));
}

#[test]
fn depth_follows_the_image_left_to_right() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "mean.onnx", &onnx::mean_depth_model());
    let depth = OnnxDepth::load(&config(model, lib)).unwrap();
    let frame = RgbImage::from_fn(64, 16, |x, _| {
        let v = (x * 4) as u8;
        image::Rgb([v, v, v])
    });
    let plane = depth.estimate(&frame).unwrap();
    let row: Vec<f32> = (0..64).map(|x| plane.get(x, 8)).collect();
    assert!(row[63] > row[0] + 1.0, "{row:?}");
    assert!(row.windows(2).all(|w| w[1] >= w[0] - 0.05), "nearly monotone: {row:?}");
}

#[test]
fn a_model_with_fixed_dims_and_a_four_d_output_is_resized_back() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "fixed.onnx", &onnx::fixed_mean_depth_model(28, 42));
    let depth = OnnxDepth::load(&config(model, lib)).unwrap();
    let colour = [10, 240, 90];
    let plane = depth
        .estimate(&RgbImage::from_pixel(100, 61, image::Rgb(colour)))
        .unwrap();
    assert_eq!((plane.width, plane.height), (100, 61));
    let want = expected_mean(colour);
    assert!(plane.data.iter().all(|v| (v - want).abs() < 1e-4));
}

#[test]
fn a_model_with_a_three_channel_output_is_refused_naming_the_shapes() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "identity.onnx", &onnx::three_channel_output_model());
    let err = OnnxDepth::load(&config(model, lib)).err().unwrap();
    let BackendError::Unavailable(message) = err else {
        panic!("{err}")
    };
    assert!(message.contains("identity.onnx"), "{message}");
    assert!(message.contains("[1, 3, ?, ?]"), "{message}");
    assert!(message.contains("[1, H, W]"), "{message}");
}

#[test]
fn a_model_with_a_rank_three_input_is_refused() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "rank3.onnx", &onnx::rank3_input_model());
    let err = OnnxDepth::load(&config(model, lib)).err().unwrap();
    assert!(err.to_string().contains("[3, ?, ?]"), "{err}");
}

#[test]
fn bytes_that_are_not_a_model_are_refused() {
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "junk.onnx", b"definitely not protobuf");
    let err = OnnxDepth::load(&config(model, lib)).err().unwrap();
    assert!(
        matches!(err, BackendError::Unavailable(ref m) if m.contains("junk.onnx")),
        "{err}"
    );
}

#[test]
fn the_library_version_is_read_before_loading() {
    let Some(lib) = onnx::runtime_library() else { return };
    let version = onnx_runtime::library_version(&lib).unwrap();
    assert!(version.starts_with("1.31."), "{version}");
}

#[test]
fn a_missing_model_file_is_refused_before_loading_the_runtime() {
    let err = OnnxDepth::load(&OnnxDepthConfig {
        model_path: PathBuf::from("/nonexistent/depth_anything_v2_small.onnx"),
        library: Some(PathBuf::from("/nonexistent/libonnxruntime.so")),
        input_short_side: 518,
        threads: 1,
    })
    .err()
    .unwrap();
    assert!(
        err.to_string().contains("depth model") && err.to_string().contains("does not exist"),
        "{err}"
    );
}

#[test]
fn a_file_that_is_not_a_shared_library_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let fake = write_model(dir.path(), "libonnxruntime.so.1.31.1", b"not an ELF file");
    let err = onnx_runtime::library_version(&fake).unwrap_err();
    assert!(
        err.to_string().contains("cannot load the ONNX Runtime library"),
        "{err}"
    );
}

#[test]
fn build_loads_the_depth_model_the_flags_name() {
    use clap::Parser;
    #[derive(Parser)]
    struct Flags {
        #[command(flatten)]
        backends: seesay::config::BackendArgs,
    }
    let Some(lib) = onnx::runtime_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let model = write_model(dir.path(), "mean.onnx", &onnx::mean_depth_model());
    let flags = Flags::try_parse_from([
        "seesay",
        "--depth-model",
        model.to_str().unwrap(),
        "--ort-lib",
        lib.to_str().unwrap(),
        "--depth-input",
        "56",
        "--detector",
        "none",
    ])
    .unwrap();
    let backends = seesay::backends::build(&flags.backends, &seesay::cpu::CpuPool::new(1)).unwrap();
    let plane = backends.depth.unwrap().estimate(&RgbImage::new(20, 10)).unwrap();
    assert_eq!((plane.width, plane.height), (20, 10));
    assert!(onnx_runtime::loaded_runtime().is_some_and(|rt| rt.version.starts_with("1.31.")));
}
