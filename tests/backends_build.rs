//! `backends::build`: what the flags ask for is built, or a clear error says
//! why it cannot be; nothing asked for loads nothing.

mod support;

use clap::Parser;
use seesay::backends::{onnx_runtime, BackendError, Backends};
use seesay::config::BackendArgs;
use seesay::cpu::CpuPool;

#[derive(Parser)]
struct Flags {
    #[command(flatten)]
    backends: BackendArgs,
}

/// The flags, with `--detector none` unless they name one: the default (`auto`) would
/// load ONNX Runtime into this process when `ORT_DYLIB_PATH` is set, and these tests
/// check when it is not loaded (tests/backends_yolox.rs tests `auto`).
fn args(flags: &[&str]) -> BackendArgs {
    let mut argv = vec!["seesay"];
    if !flags.contains(&"--detector") {
        argv.extend_from_slice(&["--detector", "none"]);
    }
    argv.extend_from_slice(flags);
    Flags::try_parse_from(argv).unwrap().backends
}

fn build(args: &BackendArgs) -> Result<Backends, BackendError> {
    seesay::backends::build(args, &CpuPool::new(1))
}

fn unavailable(result: Result<Backends, BackendError>) -> String {
    match result {
        Err(BackendError::Unavailable(message)) => message,
        Err(other) => panic!("expected Unavailable, got {other}"),
        Ok(_) => panic!("expected an error"),
    }
}

#[test]
fn nothing_asked_for_builds_nothing_and_loads_no_runtime() {
    let backends = build(&args(&["--ort-lib", "/nonexistent/libonnxruntime.so"])).unwrap();
    assert!(backends.depth.is_none() && backends.detector.is_none() && backends.vlm.is_none());
    assert!(onnx_runtime::loaded_runtime().is_none());
}

#[test]
fn a_missing_depth_model_is_a_clear_error() {
    let message = unavailable(build(&args(&["--depth-model", "/nonexistent/dav2_small.onnx"])));
    assert!(
        message.contains("/nonexistent/dav2_small.onnx") && message.contains("does not exist"),
        "{message}"
    );
}

#[test]
fn a_depth_model_without_its_runtime_library_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("mean.onnx");
    std::fs::write(&model, support::onnx::mean_depth_model()).unwrap();
    let message = unavailable(build(&args(&[
        "--depth-model",
        model.to_str().unwrap(),
        "--ort-lib",
        "/nonexistent/libonnxruntime.so.1.31.1",
    ])));
    assert!(
        message.contains("ONNX Runtime library") && message.contains("does not exist"),
        "{message}"
    );
    assert!(onnx_runtime::loaded_runtime().is_none());
}

#[test]
fn dinox_without_a_token_is_refused() {
    let message = unavailable(build(&args(&["--detector", "dinox", "--dinox-api-token", " "])));
    assert!(message.contains("DINOX_API_TOKEN"), "{message}");
}

#[test]
fn dinox_with_a_token_talks_to_the_cloud_by_default() {
    let backends = build(&args(&["--detector", "dinox", "--dinox-api-token", "tok-123"])).unwrap();
    let description = backends.detector.unwrap().describe();
    assert!(description.contains("api.deepdataspace.com"), "{description}");
    assert!(!description.contains("tok-123"));
}

#[test]
fn roboflow_detectors_default_to_a_local_server() {
    for kind in ["roboflow-sam3", "roboflow-gdino"] {
        let backends = build(&args(&["--detector", kind, "--roboflow-api-key", "rf-secret"])).unwrap();
        let description = backends.detector.unwrap().describe();
        assert!(description.contains("http://127.0.0.1:9001"), "{description}");
        assert!(!description.contains("rf-secret"));
    }
}

#[test]
fn a_detector_url_that_is_not_a_url_is_refused() {
    let message = unavailable(build(&args(&[
        "--detector",
        "roboflow-sam3",
        "--detector-url",
        "localhost:9001",
    ])));
    assert!(message.contains("--detector-url"), "{message}");
}

#[test]
fn openai_itself_needs_a_key_but_local_servers_do_not() {
    let message = unavailable(build(&args(&["--vlm", "openai", "--openai-api-key", ""])));
    assert!(message.contains("OPENAI_API_KEY"), "{message}");
    let local = build(&args(&[
        "--vlm",
        "openai",
        "--vlm-url",
        "http://127.0.0.1:11434/v1",
        "--openai-api-key",
        "",
    ]));
    assert!(local.unwrap().vlm.is_some());
}

#[test]
fn an_unknown_reasoning_effort_is_refused() {
    let message = unavailable(build(&args(&[
        "--vlm",
        "openai",
        "--openai-api-key",
        "sk-x",
        "--vlm-reasoning-effort",
        "extreme",
    ])));
    assert!(message.contains("extreme"), "{message}");
}
