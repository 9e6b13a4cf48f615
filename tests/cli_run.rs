//! `seesay run` on real PNG files: the result, the pictures and the error cases.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};

const W: u32 = 320;
const H: u32 = 200;

/// A yard: a depth ramp (larger = nearer) with a raised deck in the top-left corner.
fn depth_map() -> ImageBuffer<Luma<u16>, Vec<u16>> {
    ImageBuffer::from_fn(W, H, |x, y| {
        let ground = 20_000 + y as u16 * 10;
        if x < 100 && y < 80 {
            Luma([ground + 15_000])
        } else {
            Luma([ground])
        }
    })
}

fn frame(shade: u8) -> RgbImage {
    RgbImage::from_fn(W, H, |x, y| Rgb([40 + shade, 120 + (x % 7) as u8, 30 + (y % 5) as u8]))
}

fn write_batch(dir: &Path, frames: usize) -> (Vec<PathBuf>, Vec<PathBuf>) {
    let mut frame_paths = Vec::new();
    let mut depth_paths = Vec::new();
    for i in 0..frames {
        let f = dir.join(format!("frame_{i}.png"));
        frame(i as u8 * 10).save(&f).unwrap();
        let d = dir.join(format!("depth_{i}.png"));
        depth_map().save(&d).unwrap();
        frame_paths.push(f);
        depth_paths.push(d);
    }
    (frame_paths, depth_paths)
}

fn seesay(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(args)
        .env_remove("SEESAY_DEPTH_MODEL")
        .env("SEESAY_DETECTOR", "none")
        .output()
        .unwrap()
}

fn run_args<'a>(frames: &'a [PathBuf], depth: &'a [PathBuf], out: &'a Path) -> Vec<String> {
    let mut args = vec!["run".to_string()];
    for f in frames {
        args.extend(["--frame".into(), f.display().to_string()]);
    }
    for d in depth {
        args.extend(["--depth".into(), d.display().to_string()]);
    }
    args.extend(["--out".into(), out.display().to_string()]);
    args
}

fn as_strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

#[test]
fn a_five_frame_batch_gives_a_result_and_every_picture() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 5);
    let out = dir.path().join("out");
    let mut args = run_args(&frames, &depth, &out);
    args.extend(["--options".into(), r#"{"radius_px": 30, "top_n": 2}"#.into()]);
    let output = seesay(&as_strs(&args));
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));

    let result: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    assert_eq!(result["method"], "geometry");
    assert_eq!(result["radius_px"], 30.0);
    assert_eq!(result["zones"].as_array().unwrap().len(), 2);
    assert_eq!(result["pad"]["source"], "unknown");
    let unsafe_fraction = result["unsafe_fraction"].as_f64().unwrap();
    assert!(unsafe_fraction > 0.0 && unsafe_fraction < 0.5, "{unsafe_fraction}");
    for zone in result["zones"].as_array().unwrap() {
        assert!(zone["safe_ratio"].as_f64().unwrap() >= 0.95);
        // The deck's edge is unsafe: no zone may sit on it.
        let (cx, cy) = (zone["cx"].as_f64().unwrap(), zone["cy"].as_f64().unwrap());
        assert!(
            !(cx - 30.0 < 100.0 && cy - 30.0 < 80.0 && cx + 30.0 > 100.0),
            "zone on the deck edge: {zone}"
        );
    }
    for stage in [
        "decode", "depth", "gradient", "fuse", "zones", "rank", "render", "total",
    ] {
        assert!(result["timings_ms"][stage].as_f64().is_some(), "no timing for {stage}");
    }
    for name in [
        "safety_map",
        "depth",
        "gradient_mask",
        "overlay_initial",
        "overlay",
        "candidates_overlay",
        "ranked_overlay",
    ] {
        let picture = image::open(out.join(format!("{name}.png"))).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((picture.width(), picture.height()), (W, H), "{name}");
    }
    let safety_map = image::open(out.join("safety_map.png")).unwrap().to_luma8();
    assert!(safety_map.pixels().all(|p| p.0[0] == 0 || p.0[0] == 255));
    // The deck's step edge is unsafe in the safety map.
    assert_eq!(safety_map.get_pixel(100, 40).0[0], 255);
}

#[test]
fn without_depth_or_a_detector_nothing_is_checked_and_nothing_is_called_safe() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, _) = write_batch(dir.path(), 1);
    let out = dir.path().join("out");
    let output = seesay(&as_strs(&run_args(&frames, &[], &out)));
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let result: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    let warnings = result["warnings"].to_string();
    assert!(warnings.contains("no depth"), "{warnings}");
    assert!(warnings.contains("nothing_checked"), "{warnings}");
    assert_eq!(result["unsafe_fraction"], serde_json::Value::Null);
    assert_eq!(result["zones"], serde_json::json!([]));
    assert_eq!(result["candidates"], serde_json::json!([]));
    assert_eq!(result["pad"]["safe"], serde_json::Value::Null);
    assert_eq!(result["coverage"]["geometry"]["checked"], false);
    assert_eq!(result["coverage"]["semantic"]["checked"], false);
}

#[test]
fn require_on_the_command_line_replaces_the_options_and_gates_the_zones() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 1);
    let run = |require: &str| {
        let out = dir.path().join(format!("out-{require}"));
        let mut args = run_args(&frames, &depth, &out);
        args.extend(["--options".into(), r#"{"radius_px": 30, "require": ["vlm"]}"#.into()]);
        args.extend(["--require".into(), require.into()]);
        let output = seesay(&as_strs(&args));
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(out.join("result.json")).unwrap()).unwrap()
    };
    // Depth but no camera and no detector: neither heights nor semantic hazards.
    let below = run("elevation,semantic");
    assert_eq!(below["zones"], serde_json::json!([]));
    assert_eq!(below["pad"]["safe"], serde_json::Value::Null);
    let warnings = below["warnings"].to_string();
    assert!(
        warnings.contains("coverage_below_required") && warnings.contains("elevation, semantic"),
        "{warnings}"
    );
    let met = run("depth");
    assert!(!met["zones"].as_array().unwrap().is_empty(), "{met}");

    let out = dir.path().join("refused");
    let mut args = run_args(&frames, &depth, &out);
    args.extend(["--require".into(), "colour".into()]);
    let refused = seesay(&as_strs(&args));
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("colour"));
}

#[test]
fn nothing_feasible_gives_no_zones_and_the_no_candidate_picture() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 1);
    let hazard = dir.path().join("hazard.png");
    GrayImage::from_pixel(W, H, Luma([255])).save(&hazard).unwrap();
    let out = dir.path().join("out");
    let mut args = run_args(&frames, &depth, &out);
    args.extend(["--hazard-mask".into(), hazard.display().to_string()]);
    let output = seesay(&as_strs(&args));
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let result: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    assert_eq!(result["zones"], serde_json::json!([]));
    assert_eq!(result["candidates"], serde_json::json!([]));
    assert_eq!(result["unsafe_fraction"], 1.0);
    assert!(out.join("no_candidate_overlay.png").exists());
    assert!(!out.join("ranked_overlay.png").exists());
}

fn assert_fails_with(args: &[String], expected: &str) {
    let output = seesay(&as_strs(args));
    assert!(!output.status.success(), "should fail: {args:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains(expected), "expected {expected:?} in: {stderr}");
}

#[test]
fn frames_of_different_sizes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (mut frames, _) = write_batch(dir.path(), 2);
    let small = dir.path().join("small.png");
    RgbImage::new(10, 10).save(&small).unwrap();
    frames.push(small);
    assert_fails_with(&run_args(&frames, &[], &dir.path().join("out")), "10x10");
}

#[test]
fn a_depth_map_count_other_than_the_frames_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 3);
    assert_fails_with(&run_args(&frames, &depth[..2], &dir.path().join("out")), "depth");
}

#[test]
fn a_depth_map_of_another_size_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, _) = write_batch(dir.path(), 1);
    let depth = dir.path().join("d.png");
    GrayImage::new(W + 1, H).save(&depth).unwrap();
    assert_fails_with(&run_args(&frames, &[depth], &dir.path().join("out")), "depth");
}

#[test]
fn an_rgb_depth_map_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, _) = write_batch(dir.path(), 1);
    let depth = dir.path().join("d.png");
    frame(0).save(&depth).unwrap();
    assert_fails_with(&run_args(&frames, &[depth], &dir.path().join("out")), "grayscale");
}

#[test]
fn bytes_that_are_no_image_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let bogus = dir.path().join("frame.png");
    std::fs::write(&bogus, b"this is not a picture").unwrap();
    assert_fails_with(&run_args(&[bogus], &[], &dir.path().join("out")), "frame");
}

#[test]
fn invalid_options_are_refused_with_the_option_named() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 1);
    let mut args = run_args(&frames, &depth, &dir.path().join("out"));
    args.extend(["--options".into(), r#"{"eta": 2}"#.into()]);
    assert_fails_with(&args, "eta");
}

#[test]
fn several_frames_may_follow_one_flag() {
    let dir = tempfile::tempdir().unwrap();
    let (frames, depth) = write_batch(dir.path(), 3);
    let out = dir.path().join("out");
    let mut args = vec!["run".to_string(), "--frame".into()];
    args.extend(frames.iter().map(|f| f.display().to_string()));
    args.push("--depth".into());
    args.extend(depth.iter().map(|d| d.display().to_string()));
    args.extend(["--out".into(), out.display().to_string()]);
    let output = seesay(&as_strs(&args));
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(out.join("result.json").exists());
}
