//! Every method preset and every fallback of `Runner::execute`, in process,
//! with the real backend clients pointed at the fake upstreams of
//! `tests/support` (DINO-X, Roboflow Inference, OpenAI chat completions) and
//! real ONNX inference on a generated model when ONNX Runtime is available.
//!
//! The scene: 5 frames of 160×96 grass with a raised grey box (16-bit depth
//! 30000 on a ground of 1000), a person the detector finds at
//! `[10, 10, 30, 40]`, and the H pad at `[60, 30, 84, 54]`.

mod support;

use std::io::Cursor;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use image::{ImageBuffer, Luma, Rgb, RgbImage};
use seesay::backends::dinox::{DinoxConfig, DinoxDetector};
use seesay::backends::onnx_depth::{OnnxDepth, OnnxDepthConfig};
use seesay::backends::openai::{OpenAiConfig, OpenAiVlm};
use seesay::backends::retry::RetryPolicy;
use seesay::backends::roboflow::{RoboflowConfig, RoboflowDetector, RoboflowModel};
use seesay::backends::{rle, BackendError, Backends, DepthEstimator};
use seesay::config::TokenLimitField;
use seesay::pipeline::decode::{decode_batch, Batch, DecodeLimits, EncodedBatch, Reads};
use seesay::pipeline::options::{Method, RunOptions, VISDRONE_PROMPTS};
use seesay::pipeline::ranking::ZoneSource;
use seesay::pipeline::result::{PadSource, WarningCode};
use seesay::pipeline::{Mask, Plane};
use seesay::runner::{CpuPool, NoEvents, RunOutput, Runner};
use serde_json::{json, Value};
use support::{dinox, openai, roboflow, FakeServer, Reply};

const W: u32 = 160;
const H: u32 = 96;
const PAD_PROMPT: &str = "landing pad with H";
/// The raised box, `[xmin, ymin, xmax, ymax]`.
const RAISED: [u32; 4] = [100, 20, 140, 50];
const PERSON: [f64; 4] = [10.0, 10.0, 30.0, 40.0];
/// The pad as DINO-X reports it, `[xmin, ymin, xmax, ymax]`.
const PAD: [f64; 4] = [60.0, 30.0, 84.0, 54.0];
/// Candidate radius when no pad is known (the frame is too small for 100 px).
const RADIUS: f64 = 12.0;

// ---------------------------------------------------------------- the scene

fn png(image: &image::DynamicImage) -> Bytes {
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png).unwrap();
    Bytes::from(out.into_inner())
}

/// Frame `i`: grass, the grey raised box, and a dark patch that walks right with `i`
/// so the frames differ (and so do their estimated depths).
fn frame(i: u32) -> RgbImage {
    RgbImage::from_fn(W, H, |x, y| {
        if (RAISED[0]..RAISED[2]).contains(&x) && (RAISED[1]..RAISED[3]).contains(&y) {
            Rgb([210, 210, 210])
        } else if (2 + 4 * i..6 + 4 * i).contains(&x) && (80..90).contains(&y) {
            Rgb([20, 20, 20])
        } else {
            Rgb([90, 140, 60])
        }
    })
}

fn depth_png() -> Bytes {
    let depth: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(W, H, |x, y| {
        let raised = (RAISED[0]..RAISED[2]).contains(&x) && (RAISED[1]..RAISED[3]).contains(&y);
        Luma([if raised { 30_000 } else { 1_000 }])
    });
    png(&image::DynamicImage::ImageLuma16(depth))
}

/// The five frames through the real decoder, with 16-bit depth maps or without.
fn batch(with_depth: bool) -> Arc<Batch> {
    let encoded = encoded(with_depth);
    Arc::new(decode_batch(&encoded, DecodeLimits::default(), &Reads::everything(5)).unwrap())
}

/// The five frames as PNG, with 16-bit depth maps or without.
fn encoded(with_depth: bool) -> EncodedBatch {
    let frames = (0..5).map(|i| png(&image::DynamicImage::ImageRgb8(frame(i)))).collect();
    let depth = if with_depth {
        (0..5).map(|_| depth_png()).collect()
    } else {
        Vec::new()
    };
    EncodedBatch {
        frames,
        depth,
        hazard_mask: None,
    }
}

fn box_mask(b: [f64; 4]) -> Mask {
    let mut m = Mask::empty(W as usize, H as usize);
    m.fill_box(b[0], b[1], b[2], b[3]);
    m
}

fn person() -> Value {
    dinox::object("person", 0.9, PERSON, rle::encode(&box_mask(PERSON)))
}

fn pad() -> Value {
    dinox::object(PAD_PROMPT, 0.8, PAD, Value::Null)
}

fn options(method: Method) -> RunOptions {
    RunOptions {
        method: Some(method),
        radius_px: RADIUS,
        ..RunOptions::default()
    }
}

// ---------------------------------------------------------------- backends

fn fast_retries() -> RetryPolicy {
    RetryPolicy {
        max_tries: 3,
        base_delay: Duration::from_millis(5),
        max_delay: Duration::from_millis(20),
    }
}

fn dinox_detector(server: &FakeServer, timeout: Duration) -> Arc<DinoxDetector> {
    let mut config = DinoxConfig::new(Some(&server.base_url), "dinox-test-token", 0.25, timeout);
    config.poll_interval = Duration::from_millis(5);
    config.retry = fast_retries();
    Arc::new(DinoxDetector::new(config).unwrap())
}

fn vlm_client(server: &FakeServer, timeout: Duration) -> Arc<OpenAiVlm> {
    Arc::new(
        OpenAiVlm::new(OpenAiConfig {
            base_url: openai::base_url(server),
            model: "gpt-4o".into(),
            api_key: Some("sk-test".into()),
            timeout,
            token_field: TokenLimitField::MaxTokens,
            max_tokens: 2000,
            temperature: None,
            reasoning_effort: None,
            image_long_side: 160,
            pad_prompt: PAD_PROMPT.into(),
            retry: fast_retries(),
        })
        .unwrap(),
    )
}

fn runner(backends: Backends) -> Runner {
    Runner::new(backends, CpuPool::new(2), PAD_PROMPT.into())
}

const GENEROUS: Duration = Duration::from_secs(10);

/// DINO-X answering each pass's poll from `passes`, in order.
async fn dinox_server(passes: Vec<Reply>) -> FakeServer {
    dinox::server(vec![dinox::task_created()], passes).await
}

async fn run(runner: &Runner, batch: Arc<Batch>, options: &RunOptions) -> RunOutput {
    runner
        .execute(batch, 0.0, options, &NoEvents)
        .await
        .expect("the run succeeds")
}

/// The prompt texts DINO-X received, one per pass.
fn dinox_prompts(server: &FakeServer) -> Vec<String> {
    server
        .requests_to(dinox::CREATE_PATH)
        .iter()
        .map(|r| r.json["prompt"]["text"].as_str().unwrap().to_string())
        .collect()
}

fn visdrone_and_pad() -> String {
    let mut all: Vec<&str> = VISDRONE_PROMPTS.to_vec();
    all.push(PAD_PROMPT);
    all.join(".")
}

fn assessment(safe: bool, prompts: &[&str]) -> Reply {
    openai::content(json!({
        "landing_pad_safe": safe,
        "reasoning": "The person stands left of the pad; the grey box is raised.",
        "future_prediction": "The person walks away; the pad stays free.",
        "updated_prompt_list": prompts,
    }))
}

fn ranking(entries: &[(i64, &str)]) -> Reply {
    let ranked: Vec<Value> = entries.iter().map(|(i, r)| json!({"index": i, "reason": r})).collect();
    openai::content(json!({ "ranked": ranked }))
}

fn warned(out: &RunOutput, needle: &str) -> bool {
    out.result.warnings.iter().any(|w| w.message.contains(needle))
}

fn assert_warned(out: &RunOutput, needle: &str) {
    assert!(
        warned(out, needle),
        "no warning containing {needle:?} in {:#?}",
        out.result.warnings
    );
}

fn assert_heuristic_zones(out: &RunOutput) {
    let zones = &out.result.zones;
    assert!(!zones.is_empty(), "no zones");
    assert!(zones.iter().all(|z| z.source == ZoneSource::Heuristic), "{zones:#?}");
    let order: Vec<usize> = out
        .result
        .candidates
        .iter()
        .take(zones.len())
        .map(|c| c.index)
        .collect();
    assert_eq!(zones.iter().map(|z| z.index).collect::<Vec<_>>(), order);
}

fn pad_radius() -> f64 {
    let (w, h) = (PAD[2] - PAD[0], PAD[3] - PAD[1]);
    0.5 * (w * w + h * h).sqrt()
}

/// Candidates at the pad's radius that lie wholly on open grass (no box,
/// no person): the ones agent 2 is told to pick in these tests.
fn grass_candidates(out: &RunOutput) -> Vec<usize> {
    out.result
        .candidates
        .iter()
        .filter(|c| c.safe_ratio == 1.0)
        .map(|c| c.index)
        .collect()
}

// ---------------------------------------------------------------- See&Say, happy path

/// The full method with fake upstreams answering well; agent 2 picks `picks`.
struct Seesay {
    detector: FakeServer,
    vlm: FakeServer,
    out: RunOutput,
}

async fn seesay_run(vlm_replies: Vec<Reply>, options: &RunOptions) -> Seesay {
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::success(vec![person()]),
    ])
    .await;
    let vlm = openai::server(vlm_replies).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), options).await;
    Seesay { detector, vlm, out }
}

#[tokio::test]
async fn seesay_carries_the_refined_prompts_verdict_and_ranking_into_the_result() {
    // Two grass circles at the pad's radius: the first run finds them.
    let probe = seesay_run(
        vec![assessment(true, &["person", "grey raised box"]), ranking(&[])],
        &options(Method::Seesay),
    )
    .await;
    let grass = grass_candidates(&probe.out);
    assert!(grass.len() >= 3, "{:#?}", probe.out.result.candidates);
    let (first, second) = (grass[2], grass[0]);

    let s = seesay_run(
        vec![
            assessment(true, &["person", "grey raised box"]),
            ranking(&[
                (first as i64, "Open grass, far from the person."),
                (second as i64, "Also open grass."),
                (grass[1] as i64, "Grass as well."),
            ]),
        ],
        &options(Method::Seesay),
    )
    .await;
    let r = &s.out.result;
    assert_eq!(r.method, Method::Seesay);
    // Without a camera the only thing it could not do is measure heights.
    let codes: Vec<WarningCode> = r.warnings.iter().map(|w| w.code).collect();
    assert_eq!(codes, [WarningCode::NoCamera], "{:#?}", r.warnings);
    assert_eq!(r.prompts.initial, VISDRONE_PROMPTS.map(String::from).to_vec());
    assert_eq!(
        r.prompts.refined,
        Some(vec!["person".to_string(), "grey raised box".to_string()])
    );
    // First pass: the initial list plus the pad prompt; second: exactly agent 1's list.
    assert_eq!(
        dinox_prompts(&s.detector),
        vec![visdrone_and_pad(), "person.grey raised box".to_string()]
    );
    assert_eq!(r.pad.safe, Some(true));
    assert_eq!(r.pad.source, PadSource::Vlm);
    assert_eq!(r.pad.confidence, Some(1.0));
    assert_eq!(r.pad.bbox, Some([60.0, 30.0, 24.0, 24.0]));
    assert!((r.radius_px - pad_radius()).abs() < 1e-9, "{}", r.radius_px);
    assert!(r.candidates.iter().all(|c| (c.r - pad_radius()).abs() < 1e-9));
    assert_eq!(
        r.scene_description.as_deref(),
        Some("The person stands left of the pad; the grey box is raised.")
    );
    assert_eq!(
        r.future_prediction.as_deref(),
        Some("The person walks away; the pad stays free.")
    );
    let zones: Vec<(usize, &str, ZoneSource)> =
        r.zones.iter().map(|z| (z.index, z.reason.as_str(), z.source)).collect();
    assert_eq!(
        zones,
        vec![
            (first, "Open grass, far from the person.", ZoneSource::Vlm),
            (second, "Also open grass.", ZoneSource::Vlm),
            (grass[1], "Grass as well.", ZoneSource::Vlm),
        ]
    );
    assert_eq!(s.vlm.requests().len(), 2, "agent 1, then agent 2");
    // The person is unsafe in the final map, the pad is not (agent 1 did not list it).
    assert!(s.out.safety_map.get(20, 25));
    assert!(!s.out.safety_map.get(72, 42));
}

#[tokio::test]
async fn an_unsafe_pad_listed_by_agent_1_becomes_a_hazard_of_the_refined_pass() {
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::success(vec![person(), pad()]),
    ])
    .await;
    let vlm = openai::server(vec![assessment(false, &["person", PAD_PROMPT]), ranking(&[])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    assert_eq!(out.result.pad.safe, Some(false));
    assert_eq!(out.result.pad.source, PadSource::Vlm);
    assert_eq!(out.result.pad.bbox, Some([60.0, 30.0, 24.0, 24.0]));
    assert_eq!(dinox_prompts(&detector)[1], format!("person.{PAD_PROMPT}"));
    assert!(out.safety_map.get(72, 42), "the listed pad is unsafe");
}

#[tokio::test]
async fn two_refine_rounds_ask_agent_1_twice_with_the_previous_list() {
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::success(vec![person()]),
        dinox::success(vec![person()]),
    ])
    .await;
    let vlm = openai::server(vec![
        assessment(true, &["person", "grey raised box"]),
        assessment(true, &["person"]),
        ranking(&[]),
    ])
    .await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let opts = RunOptions {
        refine_rounds: 2,
        ..options(Method::Seesay)
    };
    let out = run(&r, batch(true), &opts).await;
    let chats = vlm.requests();
    assert_eq!(chats.len(), 3, "agent 1 twice, then agent 2");
    let prompt_text = |i: usize| {
        chats[i].json["messages"][1]["content"][0]["text"]
            .as_str()
            .unwrap()
            .to_string()
    };
    assert!(
        prompt_text(0).contains(r#""person","pedestrian""#),
        "{}",
        prompt_text(0)
    );
    // The previous round's list, then (motion being on by default for seesay) the dark
    // patch walking right, as figures.
    let second = prompt_text(1);
    let mut lines = second.lines();
    assert_eq!(
        lines.next(),
        Some(r#"Current prompt list: ["person","grey raised box"]"#)
    );
    assert_eq!(
        lines.next(),
        Some("Moving objects tracked over the frames (pixels of the most recent frame):"),
        "{second}"
    );
    assert!(lines.next().is_some_and(|l| l.starts_with("- object 1: ")), "{second}");
    assert_eq!(
        dinox_prompts(&detector),
        vec![
            visdrone_and_pad(),
            "person.grey raised box".to_string(),
            "person".to_string()
        ]
    );
    assert_eq!(out.result.prompts.refined, Some(vec!["person".to_string()]));
}

#[tokio::test]
async fn three_vlm_samples_take_the_majority_verdict_with_its_agreement() {
    let s = seesay_run(
        vec![
            assessment(false, &["person"]),
            assessment(true, &["person"]),
            assessment(false, &["person", PAD_PROMPT]),
            ranking(&[]),
        ],
        &RunOptions {
            vlm_samples: 3,
            ..options(Method::Seesay)
        },
    )
    .await;
    let pad = &s.out.result.pad;
    assert_eq!(pad.safe, Some(false));
    assert_eq!(pad.source, PadSource::Vlm);
    let confidence = pad.confidence.unwrap();
    assert!((confidence - 2.0 / 3.0).abs() < 1e-9, "{confidence}");
    assert_eq!(s.vlm.requests().len(), 4, "three samples of agent 1, one ranking");
}

#[tokio::test]
async fn a_failing_vlm_sample_is_a_warning_and_the_others_decide() {
    let s = seesay_run(
        vec![
            Reply::status(400),
            assessment(true, &["person"]),
            assessment(true, &["person"]),
            ranking(&[]),
        ],
        &RunOptions {
            vlm_samples: 3,
            ..options(Method::Seesay)
        },
    )
    .await;
    let pad = &s.out.result.pad;
    assert_eq!(
        (pad.safe, pad.source, pad.confidence),
        (Some(true), PadSource::Vlm, Some(1.0))
    );
    assert_warned(&s.out, "1 of 3 pad assessment samples failed");
    assert_eq!(s.out.result.prompts.refined, Some(vec!["person".to_string()]));
}

#[tokio::test]
async fn an_empty_refined_list_clears_the_semantic_hazards_without_a_second_pass() {
    let s = seesay_run(vec![assessment(true, &[]), ranking(&[])], &options(Method::Seesay)).await;
    assert_eq!(s.out.result.prompts.refined, Some(Vec::new()));
    assert_eq!(dinox_prompts(&s.detector).len(), 1, "nothing left to detect");
    assert!(!s.out.safety_map.get(20, 25), "agent 1 judged the person no hazard");
    assert!(
        s.out.safety_map.get(RAISED[0] as usize, 35),
        "the gradient still counts"
    );
}

#[tokio::test]
async fn a_single_frame_batch_sends_three_images_and_may_leave_the_pad_unknown() {
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::success(vec![person()]),
    ])
    .await;
    let vlm = openai::server(vec![
        openai::content(json!({
            "landing_pad_safe": null,
            "reasoning": "No pad is visible.",
            "future_prediction": "Unclear from one image.",
            "updated_prompt_list": ["person"],
        })),
        ranking(&[]),
    ])
    .await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let full = encoded(true);
    let last = EncodedBatch {
        frames: vec![full.frames[4].clone()],
        depth: vec![full.depth[4].clone()],
        hazard_mask: None,
    };
    let single = Arc::new(decode_batch(&last, DecodeLimits::default(), &Reads::everything(1)).unwrap());
    let out = run(&r, single, &options(Method::Seesay)).await;
    let pad = &out.result.pad;
    assert_eq!(
        (pad.safe, pad.source, pad.confidence),
        (None, PadSource::Vlm, Some(1.0))
    );
    let chat = &vlm.requests()[0].json;
    let images = chat["messages"][1]["content"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["type"] == "image_url")
        .count();
    assert_eq!(images, 3, "the frame, its depth, the overlay");
    assert_eq!(
        chat["response_format"]["json_schema"]["schema"]["properties"]["landing_pad_safe"]["type"],
        json!(["boolean", "null"])
    );
}

// ---------------------------------------------------------------- agent 1 faults

/// See&Say whose agent 1 answers `agent_1` (repeating); agent 2 then ranks nothing.
async fn seesay_with_failing_agent_1(agent_1: Vec<Reply>, pad_found: bool) -> (FakeServer, RunOutput) {
    let first = if pad_found {
        vec![person(), pad()]
    } else {
        vec![person()]
    };
    let detector = dinox_server(vec![dinox::success(first)]).await;
    let mut replies = agent_1;
    replies.push(ranking(&[]));
    let vlm = openai::server(replies).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    (detector, out)
}

fn assert_agent_1_fell_back(detector: &FakeServer, out: &RunOutput, why: &str) {
    let r = &out.result;
    assert_eq!(r.method, Method::Seesay);
    assert_warned(out, "refinement round 1");
    assert_warned(out, why);
    assert_eq!(r.prompts.refined, None, "prompts not refined");
    assert_eq!(r.scene_description, None);
    assert_eq!(dinox_prompts(detector).len(), 1, "no refined pass");
    assert!(out.safety_map.get(20, 25), "the initial detection still counts");
}

#[tokio::test]
async fn agent_1_answering_500_three_times_leaves_the_pad_to_geometry() {
    let (detector, out) = seesay_with_failing_agent_1(vec![Reply::status(500); 3], true).await;
    assert_agent_1_fell_back(&detector, &out, "500");
    assert_eq!(out.result.pad.source, PadSource::Geometry);
    assert_eq!(out.result.pad.safe, Some(true), "nothing covers the pad box");
    assert_eq!(out.result.pad.confidence, None);
}

#[tokio::test]
async fn agent_1_answering_429_three_times_leaves_the_pad_to_geometry() {
    let (detector, out) = seesay_with_failing_agent_1(vec![Reply::too_many_requests("0"); 3], true).await;
    assert_agent_1_fell_back(&detector, &out, "429");
    assert_eq!(out.result.pad.source, PadSource::Geometry);
}

#[tokio::test]
async fn an_agent_1_refusal_without_a_pad_box_leaves_the_pad_unknown() {
    let (detector, out) = seesay_with_failing_agent_1(vec![openai::refusal("I cannot help with that.")], false).await;
    assert_agent_1_fell_back(&detector, &out, "refused");
    assert_eq!(out.result.pad.source, PadSource::Unknown);
    assert_eq!((out.result.pad.safe, out.result.pad.bbox), (None, None));
    assert_eq!(out.result.radius_px, RADIUS, "no pad: the configured radius");
}

#[tokio::test]
async fn agent_1_cut_off_by_the_token_limit_falls_back() {
    let (detector, out) = seesay_with_failing_agent_1(vec![openai::length_exhausted()], true).await;
    assert_agent_1_fell_back(&detector, &out, "finish_reason length");
    assert_eq!(out.result.pad.source, PadSource::Geometry);
}

#[tokio::test]
async fn agent_1_answering_garbage_falls_back() {
    let (detector, out) = seesay_with_failing_agent_1(vec![openai::text("the pad looks fine to me")], true).await;
    assert_agent_1_fell_back(&detector, &out, "not JSON");
    let (detector, out) =
        seesay_with_failing_agent_1(vec![openai::content(json!({"landing_pad_safe": true}))], true).await;
    assert_agent_1_fell_back(&detector, &out, "schema");
}

// ---------------------------------------------------------------- agent 2 faults

async fn seesay_with_agent_2(agent_2: Vec<Reply>) -> RunOutput {
    let mut replies = vec![assessment(true, &["person", "grey raised box"])];
    replies.extend(agent_2);
    seesay_run(replies, &options(Method::Seesay)).await.out
}

#[tokio::test]
async fn agent_2_failing_gives_the_heuristic_order() {
    let out = seesay_with_agent_2(vec![Reply::status(503)]).await;
    assert_warned(&out, "ranking failed");
    assert_heuristic_zones(&out);
    assert_eq!(out.result.zones.len(), 3);
    assert_eq!(out.result.pad.source, PadSource::Vlm, "agent 1's answer still counts");
}

#[tokio::test]
async fn agent_2_answering_out_of_schema_gives_the_heuristic_order() {
    let out = seesay_with_agent_2(vec![openai::content(json!({"ranking": [1, 2]}))]).await;
    assert_warned(&out, "ranking failed");
    assert_heuristic_zones(&out);
}

#[tokio::test]
async fn invalid_and_repeated_indices_of_agent_2_are_replaced_from_the_heuristic_order() {
    let probe = seesay_with_agent_2(vec![ranking(&[])]).await;
    let chosen = grass_candidates(&probe)[1];
    let out = seesay_with_agent_2(vec![ranking(&[
        (9999, "Not a candidate."),
        (-3, "Negative."),
        (chosen as i64, "Open grass."),
        (chosen as i64, "Open grass again."),
    ])])
    .await;
    let zones = &out.result.zones;
    assert_eq!(zones.len(), 3);
    assert_eq!(
        (zones[0].index, zones[0].reason.as_str(), zones[0].source),
        (chosen, "Open grass.", ZoneSource::Vlm)
    );
    let heuristic: Vec<usize> = out
        .result
        .candidates
        .iter()
        .map(|c| c.index)
        .filter(|&i| i != chosen)
        .take(2)
        .collect();
    assert_eq!(zones[1..].iter().map(|z| z.index).collect::<Vec<_>>(), heuristic);
    assert!(zones[1..].iter().all(|z| z.source == ZoneSource::Heuristic));
    assert_warned(&out, "the VLM ranked 1 valid zones of 3");
}

#[tokio::test]
async fn a_short_ranking_is_filled_from_the_heuristic_order() {
    let probe = seesay_with_agent_2(vec![ranking(&[])]).await;
    let grass = grass_candidates(&probe);
    let out = seesay_with_agent_2(vec![ranking(&[
        (grass[1] as i64, "Best."),
        (grass[0] as i64, "Second."),
    ])])
    .await;
    let sources: Vec<ZoneSource> = out.result.zones.iter().map(|z| z.source).collect();
    assert_eq!(sources, vec![ZoneSource::Vlm, ZoneSource::Vlm, ZoneSource::Heuristic]);
    assert_eq!(out.result.zones[0].index, grass[1]);
    assert_warned(&out, "the VLM ranked 2 valid zones of 3");
}

// ---------------------------------------------------------------- detector faults

#[tokio::test]
async fn the_first_detection_pass_failing_keeps_the_run_and_agent_1_still_refines() {
    // Create fails for good (401) on the first pass, works on the second.
    let detector = dinox::server(
        vec![Reply::status(401), dinox::task_created()],
        vec![dinox::success(vec![person()])],
    )
    .await;
    let vlm = openai::server(vec![assessment(true, &["person"]), ranking(&[])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    assert_warned(&out, "the detector failed");
    assert_warned(&out, "401");
    assert_eq!(out.result.pad.bbox, None, "the pass that looks for the pad failed");
    assert_eq!(out.result.prompts.refined, Some(vec!["person".to_string()]));
    assert!(out.safety_map.get(20, 25), "the refined pass found the person");
}

#[tokio::test]
async fn the_refined_pass_failing_keeps_the_first_hazard_map() {
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::failed("GPU out of memory"),
    ])
    .await;
    let vlm = openai::server(vec![assessment(true, &["grey raised box"]), ranking(&[])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    assert_warned(&out, "refinement round 1");
    assert_warned(&out, "GPU out of memory");
    assert_warned(&out, "kept the earlier hazard map");
    assert!(out.safety_map.get(20, 25), "the first pass's person still counts");
    assert_eq!(out.result.pad.source, PadSource::Vlm);
    assert_eq!(out.result.prompts.refined, Some(vec!["grey raised box".to_string()]));
    assert!(!out.artifacts.iter().any(|a| a.name == "detector_mask_refined"));
}

#[tokio::test]
async fn a_failed_dinox_task_is_a_warning_of_the_detector_method() {
    let detector = dinox_server(vec![dinox::failed("task crashed")]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::Detector)).await;
    assert_eq!(out.result.method, Method::Detector);
    assert_warned(&out, "task crashed");
    assert_eq!(
        out.safety_map.count(),
        0,
        "no hazards found: the detector method has no others"
    );
    assert_eq!(out.result.pad.source, PadSource::Unknown);
}

// ---------------------------------------------------------------- missing backends

#[tokio::test]
async fn seesay_without_a_vlm_runs_detector_and_geometry_with_the_pad_by_geometry() {
    let detector = dinox_server(vec![dinox::success(vec![person(), pad()])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    assert_eq!(r.default_method(), Method::DetectorGeometry);
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    assert_eq!(out.result.method, Method::DetectorGeometry);
    assert_warned(&out, "needs a VLM");
    assert_eq!(out.result.pad.source, PadSource::Geometry);
    assert_eq!(out.result.pad.safe, Some(true));
    assert_heuristic_zones(&out);
    assert!(out.safety_map.get(20, 25), "detector hazard");
    assert!(
        out.safety_map.get(RAISED[0] as usize, 35),
        "gradient hazard at the box's edge"
    );
}

#[tokio::test]
async fn seesay_without_a_detector_runs_geometry_only() {
    let vlm = openai::server(vec![ranking(&[])]).await;
    let r = runner(Backends {
        depth: None,
        detector: None,
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    assert_eq!(r.default_method(), Method::Geometry);
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    assert_eq!(out.result.method, Method::Geometry);
    assert_warned(&out, "needs a detector");
    assert!(vlm.requests().is_empty(), "geometry never asks the VLM");
    assert!(out.safety_map.get(RAISED[0] as usize, 35));
    assert!(!out.safety_map.get(20, 25), "no detector: the person is not seen");
    assert_heuristic_zones(&out);
}

#[tokio::test]
async fn without_any_depth_seesay_counts_only_semantic_hazards() {
    let s = {
        let detector = dinox_server(vec![
            dinox::success(vec![person(), pad()]),
            dinox::success(vec![person()]),
        ])
        .await;
        let vlm = openai::server(vec![assessment(true, &["person"]), ranking(&[])]).await;
        let r = runner(Backends {
            depth: None,
            detector: Some(dinox_detector(&detector, GENEROUS)),
            vlm: Some(vlm_client(&vlm, GENEROUS)),
        });
        let out = run(&r, batch(false), &options(Method::Seesay)).await;
        (vlm, out)
    };
    let (vlm, out) = s;
    assert_warned(&out, "only semantic hazards count");
    assert!(out.safety_map.get(20, 25));
    assert!(!out.safety_map.get(RAISED[0] as usize, 35), "no gradient without depth");
    assert_eq!(out.result.pad.source, PadSource::Vlm);
    assert!(!out
        .artifacts
        .iter()
        .any(|a| a.name == "gradient_mask" || a.name == "depth"));
    let images = vlm.requests()[0].json["messages"][1]["content"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["type"] == "image_url")
        .count();
    assert_eq!(images, 6, "5 frames and the overlay, no depth images");
}

// ---------------------------------------------------------------- the other presets

#[tokio::test]
async fn gradient_marks_the_raised_box_and_nothing_else() {
    let r = runner(Backends::default());
    let out = run(&r, batch(true), &options(Method::Gradient)).await;
    assert_eq!(out.result.method, Method::Gradient);
    // Geometry only: the answer says what it could not see.
    let codes: Vec<WarningCode> = out.result.warnings.iter().map(|w| w.code).collect();
    assert_eq!(codes, [WarningCode::SemanticUnchecked], "{:?}", out.result.warnings);
    assert!(out.result.coverage.geometry.checked && !out.result.coverage.semantic.checked);
    assert!(out.safety_map.get(RAISED[0] as usize, 35), "box edge");
    assert!(!out.safety_map.get(50, 70), "open grass");
    assert_eq!(out.result.pad.source, PadSource::Unknown);
    assert_heuristic_zones(&out);
}

#[tokio::test]
async fn detector_alone_ignores_depth_and_finds_the_pad() {
    let detector = dinox_server(vec![dinox::success(vec![person(), pad()])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::Detector)).await;
    assert_eq!(out.result.method, Method::Detector);
    assert_eq!(out.safety_map, box_mask(PERSON), "only the person's mask");
    assert_eq!(out.result.pad.source, PadSource::Geometry);
    assert_eq!(out.result.pad.bbox, Some([60.0, 30.0, 24.0, 24.0]));
    assert!((out.result.radius_px - pad_radius()).abs() < 1e-9);
    assert_eq!(dinox_prompts(&detector), vec![visdrone_and_pad()]);
}

#[tokio::test]
async fn detector_and_gradient_with_roboflow_sam3_or_both_hazards() {
    let sam3 = roboflow::server(
        vec![roboflow::sam3_answer(vec![
            (0, vec![roboflow::sam3_prediction(rle::encode(&box_mask(PERSON)), 0.9)]),
            (10, vec![]),
        ])],
        vec![Reply::status(404)],
    )
    .await;
    let mut config = RoboflowConfig::new(RoboflowModel::Sam3, Some(&sam3.base_url), 0.25, GENEROUS);
    config.retry = fast_retries();
    let r = runner(Backends {
        depth: None,
        detector: Some(Arc::new(RoboflowDetector::new(config).unwrap())),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::DetectorGradient)).await;
    assert_eq!(out.result.method, Method::DetectorGradient);
    assert!(out.result.warnings.is_empty(), "{:?}", out.result.warnings);
    assert!(out.safety_map.get(20, 25), "SAM3's person");
    assert!(out.safety_map.get(RAISED[0] as usize, 35), "gradient's box edge");
    assert!(!out.safety_map.get(50, 70));
    let sent = &sam3.requests_to(roboflow::SAM3_PATH)[0].json;
    assert_eq!(sent["prompts"].as_array().unwrap().len(), 11, "VisDrone-10 and the pad");
}

#[tokio::test]
async fn detector_with_roboflow_grounding_dino_fills_its_boxes() {
    let gdino = roboflow::server(
        vec![Reply::status(404)],
        vec![roboflow::gdino_answer(
            W,
            H,
            vec![
                roboflow::gdino_prediction((20.0, 25.0), (20.0, 30.0), 0.8, "person", 0),
                roboflow::gdino_prediction((72.0, 42.0), (24.0, 24.0), 0.7, PAD_PROMPT, 10),
            ],
        )],
    )
    .await;
    let mut config = RoboflowConfig::new(RoboflowModel::GroundingDino, Some(&gdino.base_url), 0.25, GENEROUS);
    config.retry = fast_retries();
    let r = runner(Backends {
        depth: None,
        detector: Some(Arc::new(RoboflowDetector::new(config).unwrap())),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::Detector)).await;
    assert_eq!(
        out.safety_map,
        box_mask(PERSON),
        "the person's box filled, the pad not a hazard"
    );
    assert_eq!(out.result.pad.bbox, Some([60.0, 30.0, 24.0, 24.0]));
    assert_eq!(out.result.pad.source, PadSource::Geometry);
    assert_eq!(out.result.pad.safe, Some(true));
}

#[tokio::test]
async fn flat_ground_takes_the_detectors_mask_as_the_safe_area() {
    let ground = [0.0, 0.0, 80.0, 96.0];
    let detector = dinox_server(vec![dinox::success(vec![dinox::object(
        "flat_ground",
        0.9,
        ground,
        rle::encode(&box_mask(ground)),
    )])])
    .await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::FlatGround)).await;
    assert_eq!(out.result.method, Method::FlatGround);
    assert_eq!(dinox_prompts(&detector), vec!["flat_ground".to_string()]);
    assert_eq!(out.safety_map, box_mask(ground).inverted(), "unsafe = not flat ground");
    assert!(!out.result.zones.is_empty());
    assert!(
        out.result.zones.iter().all(|z| z.cx + z.r <= 80.0),
        "{:#?}",
        out.result.zones
    );
}

#[tokio::test]
async fn flat_ground_with_a_failing_detector_knows_no_safe_area() {
    let detector = dinox_server(vec![dinox::failed("no GPU")]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::FlatGround)).await;
    assert_warned(&out, "no GPU");
    assert_warned(&out, "the whole frame is unsafe");
    assert_eq!(
        out.safety_map.count(),
        (W * H) as usize,
        "no flat ground found: nothing is safe"
    );
    assert!(out.result.zones.is_empty());
}

#[tokio::test]
async fn vlm_boxes_fill_the_vlms_boxes_into_the_map() {
    let vlm = openai::server(vec![openai::content(json!({"boxes": [
        {"label": "Person", "xmin": 0.0625, "ymin": 0.125, "xmax": 0.1875, "ymax": 0.5},
        {"label": "not a box", "xmin": 0.5, "ymin": 0.5, "xmax": 0.4, "ymax": 0.6},
    ]}))])
    .await;
    let r = runner(Backends {
        depth: None,
        detector: None,
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::VlmBoxes)).await;
    assert_eq!(out.result.method, Method::VlmBoxes);
    assert_eq!(out.safety_map, box_mask([10.0, 12.0, 30.0, 48.0]));
    assert_eq!(vlm.requests().len(), 1, "one call, no agents");
    assert_eq!(
        vlm.requests()[0].json["response_format"]["json_schema"]["name"],
        "unsafe_boxes"
    );
    assert_heuristic_zones(&out);
}

#[tokio::test]
async fn vlm_boxes_failing_is_a_warning() {
    let vlm = openai::server(vec![openai::refusal("no")]).await;
    let r = runner(Backends {
        depth: None,
        detector: None,
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(true), &options(Method::VlmBoxes)).await;
    assert_warned(&out, "unsafe boxes failed");
    assert_eq!(out.result.method, Method::VlmBoxes);
}

#[tokio::test]
async fn vlm_boxes_without_a_vlm_runs_gradient() {
    let r = runner(Backends::default());
    let out = run(&r, batch(true), &options(Method::VlmBoxes)).await;
    assert_eq!(out.result.method, Method::Gradient);
    assert_warned(&out, "needs a VLM");
}

// ---------------------------------------------------------------- hung upstreams

#[tokio::test]
async fn hung_upstreams_are_bounded_by_their_timeouts() {
    let short = Duration::from_millis(300);
    let detector = dinox::server(vec![Reply::Hang], vec![Reply::Hang]).await;
    let vlm = openai::server(vec![Reply::Hang]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, short)),
        vlm: Some(vlm_client(&vlm, short)),
    });
    let started = Instant::now();
    let out = run(&r, batch(true), &options(Method::Seesay)).await;
    let took = started.elapsed();
    assert_eq!(out.result.method, Method::Seesay);
    assert_warned(&out, "DINO-X did not answer within 0.3 s");
    assert_warned(&out, "did not answer within 0.3 s); kept the initial prompts");
    assert_warned(&out, "ranking failed");
    assert_heuristic_zones(&out);
    // Detector: one pass within its 0.3 s; each VLM call: 3 tries of 0.3 s.
    assert!(took < Duration::from_secs(8), "the run took {took:?}");
}

#[tokio::test]
async fn a_dinox_task_that_never_finishes_is_bounded_by_the_detector_timeout() {
    let detector = dinox_server(vec![dinox::status("running")]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, Duration::from_millis(300))),
        vlm: None,
    });
    let out = run(&r, batch(true), &options(Method::DetectorGradient)).await;
    assert_warned(&out, "DINO-X did not answer within 0.3 s");
    assert!(out.safety_map.get(RAISED[0] as usize, 35), "the gradient still counts");
}

// ---------------------------------------------------------------- ONNX depth

/// The real ONNX model, noting which frames it was asked for (by their walking patch).
struct RecordingDepth {
    model: OnnxDepth,
    frames: Mutex<Vec<u32>>,
}

impl DepthEstimator for RecordingDepth {
    fn describe(&self) -> String {
        self.model.describe()
    }

    fn estimate(&self, frame: &RgbImage) -> Result<Plane, BackendError> {
        let patch_x = (0..W).find(|&x| frame.get_pixel(x, 85).0 == [20, 20, 20]).unwrap();
        self.frames.lock().unwrap().push((patch_x - 2) / 4);
        self.model.estimate(frame)
    }
}

fn onnx_depth(model: &[u8], lib: PathBuf, dir: &tempfile::TempDir) -> Result<OnnxDepth, BackendError> {
    let path = dir.path().join("depth.onnx");
    std::fs::write(&path, model).unwrap();
    OnnxDepth::load(&OnnxDepthConfig {
        model_path: path,
        library: Some(lib),
        input_short_side: 28,
        threads: 1,
    })
}

fn recording_mean_depth(lib: PathBuf, dir: &tempfile::TempDir) -> Arc<RecordingDepth> {
    Arc::new(RecordingDepth {
        model: onnx_depth(&support::onnx::mean_depth_model(), lib, dir).unwrap(),
        frames: Mutex::new(Vec::new()),
    })
}

#[tokio::test]
async fn seesay_estimates_the_depth_of_all_five_frames_for_agent_1() {
    let Some(lib) = support::onnx::runtime_library() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let depth = recording_mean_depth(lib, &dir);
    let detector = dinox_server(vec![
        dinox::success(vec![person(), pad()]),
        dinox::success(vec![person()]),
    ])
    .await;
    let vlm = openai::server(vec![assessment(true, &["person"]), ranking(&[])]).await;
    let r = runner(Backends {
        depth: Some(depth.clone()),
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: Some(vlm_client(&vlm, GENEROUS)),
    });
    let out = run(&r, batch(false), &options(Method::Seesay)).await;
    assert!(!warned(&out, "depth"), "{:?}", out.result.warnings);
    let mut asked = depth.frames.lock().unwrap().clone();
    asked.sort();
    assert_eq!(asked, vec![0, 1, 2, 3, 4]);
    let images = vlm.requests()[0].json["messages"][1]["content"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["type"] == "image_url")
        .count();
    assert_eq!(images, 11, "5 frames, 5 estimated depths, the overlay");
    // The grey box is brighter than the grass, so the mean model sees it raised.
    assert!(
        out.safety_map.get(RAISED[0] as usize, 35),
        "gradient from the estimated depth"
    );
}

#[tokio::test]
async fn gradient_estimates_only_the_decision_frame() {
    let Some(lib) = support::onnx::runtime_library() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let depth = recording_mean_depth(lib, &dir);
    let r = runner(Backends {
        depth: Some(depth.clone()),
        detector: None,
        vlm: None,
    });
    let out = run(&r, batch(false), &options(Method::Gradient)).await;
    // Nothing failed; only what a geometry-only run cannot see is said.
    let codes: Vec<WarningCode> = out.result.warnings.iter().map(|w| w.code).collect();
    assert_eq!(codes, [WarningCode::SemanticUnchecked], "{:?}", out.result.warnings);
    assert_eq!(
        out.result.coverage.geometry.depth,
        Some(seesay::pipeline::result::DepthSource::Model)
    );
    assert_eq!(*depth.frames.lock().unwrap(), vec![4]);
    assert!(out.safety_map.get(RAISED[0] as usize, 35));
}

#[tokio::test]
async fn given_depth_maps_win_over_the_model() {
    let Some(lib) = support::onnx::runtime_library() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let depth = recording_mean_depth(lib, &dir);
    let r = runner(Backends {
        depth: Some(depth.clone()),
        detector: None,
        vlm: None,
    });
    run(&r, batch(true), &options(Method::Gradient)).await;
    assert!(depth.frames.lock().unwrap().is_empty());
}

/// `image [1,3,H,W] -> depth [1,H,W]` that reshapes to `[1,7,7]` at run time:
/// it loads, and fails on any input that is not 7×7.
fn reshape_failing_model() -> Vec<u8> {
    use support::onnx::{attr_int, attr_ints, model, node, tensor_info, Dim, Message, FLOAT, INT64};
    // TensorProto: dims (1), data_type (2), int64_data (7), name (8).
    let shape = Message::default()
        .int(1, 3)
        .int(2, INT64)
        .int(7, 1)
        .int(7, 7)
        .int(7, 7)
        .string(8, "shape");
    let constant = Message::default().string(1, "value").message(5, shape).int(20, 4);
    model(
        vec![
            node("Constant", &[], &["shape"], vec![constant]),
            node(
                "ReduceMean",
                &["image"],
                &["mean"],
                vec![attr_ints("axes", &[1]), attr_int("keepdims", 0)],
            ),
            node("Reshape", &["mean", "shape"], &["depth"], vec![]),
        ],
        vec![tensor_info(
            "image",
            FLOAT,
            &[Dim::Fixed(1), Dim::Fixed(3), Dim::Named("height"), Dim::Named("width")],
        )],
        vec![tensor_info(
            "depth",
            FLOAT,
            &[Dim::Fixed(1), Dim::Named("height"), Dim::Named("width")],
        )],
    )
}

#[tokio::test]
async fn a_failing_depth_model_leaves_the_semantic_hazards() {
    let Some(lib) = support::onnx::runtime_library() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let depth = onnx_depth(&reshape_failing_model(), lib, &dir).expect("the model loads");
    let detector = dinox_server(vec![dinox::success(vec![person(), pad()])]).await;
    let r = runner(Backends {
        depth: Some(Arc::new(depth)),
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let out = run(&r, batch(false), &options(Method::DetectorGradient)).await;
    assert_eq!(out.result.method, Method::DetectorGradient);
    assert_warned(&out, "depth estimation of frame 4 failed");
    assert_warned(&out, "only semantic hazards count");
    assert!(out.safety_map.get(20, 25));
    assert!(!out.safety_map.get(RAISED[0] as usize, 35));
}

#[tokio::test]
async fn a_degenerate_detected_pad_box_gives_the_smallest_radius_with_a_warning() {
    // A pad box a thousandth of a pixel wide: its lattice would have billions of circles.
    let dot = dinox::object(PAD_PROMPT, 0.8, [70.0, 40.0, 70.001, 40.001], Value::Null);
    let detector = dinox_server(vec![dinox::success(vec![person(), dot])]).await;
    let r = runner(Backends {
        depth: None,
        detector: Some(dinox_detector(&detector, GENEROUS)),
        vlm: None,
    });
    let started = Instant::now();
    let out = run(&r, batch(true), &options(Method::DetectorGradient)).await;
    assert_eq!(out.result.radius_px, seesay::pipeline::candidates::MIN_RADIUS_PX);
    assert!(out.result.candidates.len() <= RunOptions::default().top_k);
    assert_warned(&out, "candidate radius");
    println!("degenerate pad box: {:.0} ms", started.elapsed().as_secs_f64() * 1000.0);
}
