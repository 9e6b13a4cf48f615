//! The local detector, `cargo bench --bench detector` (needs `ORT_DYLIB_PATH`):
//! one 416×416 YOLOX-nano inference through `ort` side by side with Python's
//! onnxruntime on the same model, threads and input (`benches/yolox_onnxruntime.py`,
//! run with `$PYTHON`, default `python3`; skipped with a note when it has no
//! onnxruntime), in alternating rounds so both see the same machine; the
//! letterbox and the decode with suppression against the inference; and whole
//! detection passes of a 1920×1080 frame without and with tiles.
//!
//! Medians of `RUNS` timed runs after 5 warm-up runs, best round shown.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use seesay::backends::yolox::decode::{candidates, suppress, DEFAULT_NMS_IOU};
use seesay::backends::yolox::letterbox::{letterbox, Region};
use seesay::backends::yolox::vocabulary::Vocabulary;
use seesay::backends::yolox::{YoloxConfig, YoloxDetector};
use seesay::cpu::CpuPool;
use seesay::eval::synth::generate_batch;
use seesay::pipeline::options::DepthConvention;

const RUNS: usize = 60;
const ROUNDS: usize = 3;
const THREADS: usize = 1;

/// The median of `runs` timed calls of `work` after 5 warm-up calls, in milliseconds.
fn median_ms(runs: usize, mut work: impl FnMut()) -> f64 {
    for _ in 0..5 {
        work();
    }
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            work();
            start.elapsed().as_secs_f64() * 1000.0
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn detector(tile: u32) -> YoloxDetector {
    let config = YoloxConfig {
        model_path: None,
        classes_path: None,
        library: None,
        threads: THREADS,
        threshold: 0.25,
        nms_iou: DEFAULT_NMS_IOU,
        tile,
    };
    YoloxDetector::load(&config, CpuPool::new(1)).expect("ORT_DYLIB_PATH names ONNX Runtime 1.31")
}

/// Python's median for the tensor at `path`, or why there is none.
fn python_median(model: &Path, path: &Path, input: (u32, u32)) -> Result<(f64, String), String> {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/yolox_onnxruntime.py");
    let out = Command::new(&python)
        .arg(script)
        .arg(model)
        .arg(path)
        .args([
            input.1.to_string(),
            input.0.to_string(),
            THREADS.to_string(),
            RUNS.to_string(),
        ])
        .output()
        .map_err(|e| format!("cannot start {python}: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "{python} could not run it (pip install onnxruntime==1.31.1 numpy): {}",
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        ));
    }
    let answer: serde_json::Value = serde_json::from_slice(&out.stdout).map_err(|e| e.to_string())?;
    Ok((
        answer["median_ms"].as_f64().unwrap_or(f64::NAN),
        answer["version"].as_str().unwrap_or("?").to_string(),
    ))
}

fn main() {
    let frame = generate_batch(1, 1, 1920, 1080, 5, DepthConvention::LargerIsNearer).frames[4].clone();
    // `cargo test --all-targets` runs this without `--bench`: one pass proves it works.
    if !std::env::args().any(|a| a == "--bench") {
        if std::env::var_os("ORT_DYLIB_PATH").is_some_and(|p| !p.is_empty()) {
            let prompts = ["person".to_string()];
            assert!(!detector(0)
                .detect_blocking(&frame, &prompts)
                .unwrap()
                .detections
                .is_empty());
        }
        return;
    }
    let yolox = detector(0);
    let input = yolox.input_size();
    let boxed = letterbox(&frame, Region::whole(&frame), input);

    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("yolox_nano.onnx");
    std::fs::write(&model, seesay::backends::yolox::SHIPPED_MODEL).unwrap();
    let tensor_path = dir.path().join("input.f32");
    let bytes: Vec<u8> = boxed.tensor.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&tensor_path, bytes).unwrap();

    let mut rust_best = f64::INFINITY;
    let mut python_best: Result<(f64, String), String> = Err("not run".into());
    for _ in 0..ROUNDS {
        rust_best = rust_best.min(median_ms(RUNS, || {
            yolox.infer(boxed.tensor.clone()).unwrap();
        }));
        let round = python_median(&model, &tensor_path, input);
        python_best = match (python_best, round) {
            (Ok(best), Ok(this)) => Ok(if this.0 < best.0 { this } else { best }),
            (_, round) => round,
        };
        if python_best.is_err() {
            break;
        }
    }
    println!(
        "one {}×{} YOLOX-nano inference, {THREADS} thread(s), median of {RUNS}, best of {ROUNDS} rounds:",
        input.0, input.1
    );
    println!("  {:<30}{rust_best:8.2} ms", "ort (Rust)");
    match &python_best {
        Ok((python, version)) => {
            println!("  {:<30}{python:8.2} ms", format!("onnxruntime {version} (Python)"));
            println!("  {:<30}{:8.3}", "ratio ort / Python", rust_best / python);
        }
        Err(why) => println!("  Python side skipped: {why}"),
    }

    let letterbox_ms = median_ms(RUNS, || {
        std::hint::black_box(letterbox(&frame, Region::whole(&frame), input));
    });
    let output = yolox.infer(boxed.tensor.clone()).unwrap();
    let coco = Vocabulary::coco();
    let prompts: Vec<String> = seesay::pipeline::options::VISDRONE_PROMPTS
        .iter()
        .map(|s| s.to_string())
        .collect();
    let wanted: Vec<usize> = coco.resolve(&prompts).wanted.iter().map(|(c, _)| *c).collect();
    let all: Vec<usize> = (0..coco.len()).collect();
    let decode_ms = |classes: &[usize], threshold: f32| {
        median_ms(RUNS, || {
            let found = candidates(&output, 5 + coco.len(), input, classes, threshold, &boxed);
            std::hint::black_box(suppress(found, DEFAULT_NMS_IOU));
        })
    };
    let visdrone = decode_ms(&wanted, 0.25);
    let every = decode_ms(&all, 0.01);
    println!("around it (1920×1080 frame):");
    println!(
        "  letterbox             {letterbox_ms:8.3} ms ({:.1}% of the inference)",
        100.0 * letterbox_ms / rust_best
    );
    println!(
        "  decode + NMS          {visdrone:8.3} ms (VisDrone prompts, threshold 0.25; {:.1}%)",
        100.0 * visdrone / rust_best
    );
    println!(
        "  decode + NMS          {every:8.3} ms (80 classes, threshold 0.01; {:.1}%)",
        100.0 * every / rust_best
    );

    println!(
        "a detection pass of a 1920×1080 frame (VisDrone prompts); on {YARDS} synthetic 1920×1080 yards with a ball, \
         the balls found and the people in view found (a box of IoU ≥ 0.5 with theirs), threshold 0.25:"
    );
    let yards = yards_with_a_ball();
    let people: usize = yards.iter().map(|y| y.people.len()).sum();
    for tile in [0, 832, 624, 416] {
        let tiled = detector(tile);
        let pass = median_ms(10, || {
            tiled.detect_blocking(&frame, &prompts).unwrap();
        });
        let balls = yards.iter().filter(|yard| finds_the_ball(&tiled, yard)).count();
        let found: usize = yards.iter().map(|yard| people_found(&tiled, yard)).sum();
        let tiles = seesay::backends::yolox::tiles::tiles(1920, 1080, tile).len();
        let how = if tile == 0 {
            "whole frame only".to_string()
        } else {
            format!("+ {tiles} tiles of {tile} px")
        };
        println!(
            "  {how:<22}{pass:8.2} ms   balls {balls}/{}   people {found}/{people}",
            yards.len()
        );
    }
}

/// A synthetic yard's decision frame and its truths.
struct Yard {
    frame: image::RgbImage,
    unsafe_truth: image::GrayImage,
    people: Vec<[f64; 4]>,
}

/// Yards measured for small objects.
const YARDS: usize = 12;

/// The first synthetic 1920×1080 yards (seed 11) with a ball.
fn yards_with_a_ball() -> Vec<Yard> {
    (0..200)
        .map(|index| generate_batch(11, index, 1920, 1080, 5, DepthConvention::LargerIsNearer))
        .filter(|b| b.scene.objects.iter().any(|o| o == "ball"))
        .take(YARDS)
        .map(|b| Yard {
            frame: b.frames[4].clone(),
            unsafe_truth: b.gt_unsafe,
            people: b.scene.people,
        })
        .collect()
}

/// Whether a "ball" box is centred on ground the truth calls unsafe (the ball, or
/// whatever hazard it lies on: a measure of recall, not of precision).
fn finds_the_ball(detector: &YoloxDetector, yard: &Yard) -> bool {
    let report = detector.detect_blocking(&yard.frame, &["ball".to_string()]).unwrap();
    report.detections.iter().any(|d| {
        let (cx, cy) = ((d.bbox[0] + d.bbox[2]) / 2.0, (d.bbox[1] + d.bbox[3]) / 2.0);
        yard.unsafe_truth.get_pixel(cx as u32, cy as u32)[0] == 255
    })
}

/// The people of the yard whose box a "person" box overlaps by IoU ≥ 0.5.
fn people_found(detector: &YoloxDetector, yard: &Yard) -> usize {
    let report = detector.detect_blocking(&yard.frame, &["person".to_string()]).unwrap();
    yard.people
        .iter()
        .filter(|t| {
            let truth = [t[0], t[1], t[0] + t[2], t[1] + t[3]];
            report
                .detections
                .iter()
                .any(|d| seesay::backends::yolox::decode::iou(&d.bbox, &truth) >= 0.5)
        })
        .count()
}
