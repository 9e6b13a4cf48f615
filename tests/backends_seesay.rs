//! The full See&Say method through `seesay run` against the fake DINO-X and
//! OpenAI servers, with depth from a real ONNX model when ONNX Runtime is
//! available (`ORT_DYLIB_PATH`), else from given depth maps.

mod support;

use std::path::{Path, PathBuf};

use image::{GrayImage, Luma, Rgb, RgbImage};
use seesay::backends::rle;
use seesay::pipeline::Mask;
use serde_json::{json, Value};
use support::{dinox, openai};

const W: u32 = 640;
const H: u32 = 400;

fn ort_library() -> Option<PathBuf> {
    std::env::var_os("ORT_DYLIB_PATH")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
}

fn person_mask() -> Mask {
    let mut m = Mask::empty(W as usize, H as usize);
    m.fill_box(20.0, 20.0, 80.0, 120.0);
    m
}

fn write_frames(dir: &Path, with_depth: bool) -> Vec<String> {
    let mut args = Vec::new();
    for i in 0..5 {
        let frame = dir.join(format!("frame_{i}.png"));
        RgbImage::from_pixel(W, H, Rgb([90, 140, 60])).save(&frame).unwrap();
        args.extend(["--frame".to_string(), frame.display().to_string()]);
        if with_depth {
            let depth = dir.join(format!("depth_{i}.png"));
            GrayImage::from_pixel(W, H, Luma([128])).save(&depth).unwrap();
            args.extend(["--depth".to_string(), depth.display().to_string()]);
        }
    }
    args
}

#[tokio::test]
async fn seesay_run_carries_the_agents_answers_into_the_result() {
    let objects = vec![
        dinox::object("person", 0.9, [20.0, 20.0, 80.0, 120.0], rle::encode(&person_mask())),
        dinox::object("landing pad with H", 0.8, [300.0, 180.0, 340.0, 220.0], Value::Null),
    ];
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(objects)]).await;
    let assessment = json!({
        "landing_pad_safe": true,
        "reasoning": "Nobody is near the pad.",
        "future_prediction": "The scene stays safe.",
        "updated_prompt_list": ["person", "black asphalt road"],
    });
    let ranking = json!({"ranked": [
        {"index": 38, "reason": "Closest to the pad."},
        {"index": 999, "reason": "Not a candidate."},
    ]});
    let vlm = openai::server(vec![openai::content(assessment), openai::content(ranking)]).await;

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let library = ort_library();
    let mut args = vec!["run".to_string()];
    args.extend(write_frames(dir.path(), library.is_none()));
    if let Some(lib) = &library {
        let model = dir.path().join("mean.onnx");
        std::fs::write(&model, support::onnx::mean_depth_model()).unwrap();
        args.extend(["--depth-model".into(), model.display().to_string()]);
        args.extend([
            "--ort-lib".into(),
            lib.display().to_string(),
            "--depth-input".into(),
            "56".into(),
        ]);
    } else {
        eprintln!("ORT_DYLIB_PATH is not set: depth comes from given maps instead of an ONNX model");
    }
    args.extend(["--out".into(), out.display().to_string()]);
    args.extend([
        "--detector".into(),
        "dinox".into(),
        "--detector-url".into(),
        detector.base_url.clone(),
    ]);
    args.extend([
        "--dinox-api-token".into(),
        "tok".into(),
        "--detector-timeout".into(),
        "10s".into(),
    ]);
    args.extend([
        "--vlm".into(),
        "openai".into(),
        "--vlm-url".into(),
        openai::base_url(&vlm),
    ]);
    args.extend([
        "--openai-api-key".into(),
        "sk-e2e".into(),
        "--vlm-timeout".into(),
        "10s".into(),
    ]);
    args.extend(["--options".into(), r#"{"method": "seesay"}"#.into()]);

    let output = tokio::process::Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(&args)
        .env_remove("SEESAY_DEPTH_MODEL")
        .output()
        .await
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "seesay run failed: {stderr}");
    let result: Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();

    assert_eq!(result["pad"]["safe"], true, "{result:#}");
    assert_eq!(result["pad"]["source"], "vlm");
    assert_eq!(result["future_prediction"], "The scene stays safe.");
    assert_eq!(result["reasoning"], "Nobody is near the pad.");
    assert_eq!(result["prompts"]["refined"], json!(["person", "black asphalt road"]));
    // 38 is the lattice circle nearest the frame centre (among the top_k sent to agent 2).
    assert_eq!(result["zones"][0]["index"], 38, "{:#}", result["zones"]);
    assert_eq!(result["zones"][0]["reason"], "Closest to the pad.");
    assert_eq!(result["zones"][0]["source"], "vlm");
    assert_eq!(
        result["zones"][1]["source"], "heuristic",
        "999 is dropped and the place filled"
    );

    let creates = detector.requests_to(dinox::CREATE_PATH);
    assert_eq!(creates.len(), 2, "initial and refined detection");
    let first = creates[0].json["prompt"]["text"].as_str().unwrap().to_string();
    assert!(first.ends_with(".landing pad with H"), "{first}");
    let refined = creates[1].json["prompt"]["text"].as_str().unwrap().to_string();
    assert!(refined.starts_with("person.black asphalt road"), "{refined}");

    let chats = vlm.requests();
    assert_eq!(chats.len(), 2, "agent 1 then agent 2");
    let images = |body: &Value| {
        body["messages"][1]["content"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| p["type"] == "image_url")
            .count()
    };
    assert_eq!(images(&chats[0].json), 11);
    assert_eq!(images(&chats[1].json), 6);
    assert_eq!(
        chats[0].json["response_format"]["json_schema"]["name"],
        "pad_assessment"
    );
    assert_eq!(chats[1].json["response_format"]["json_schema"]["name"], "zone_ranking");
}
