//! The OpenAI-compatible VLM client against a fake chat-completions server:
//! what it sends, what it decodes, and every fault path.

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use image::{GrayImage, RgbImage};
use seesay::backends::openai::{OpenAiConfig, OpenAiVlm};
use seesay::backends::retry::RetryPolicy;
use seesay::backends::{BackendError, CandidateForRanking, DepthView, PadAssessmentRequest, RankingRequest, Vlm};
use seesay::config::TokenLimitField;
use seesay::pipeline::motion::Track;
use serde_json::{json, Value};
use support::{openai, Reply};

const KEY: &str = "sk-test-secret-key-0123";

fn config(server: &support::FakeServer, model: &str) -> OpenAiConfig {
    config_at(openai::base_url(server), model)
}

fn config_at(base_url: String, model: &str) -> OpenAiConfig {
    OpenAiConfig {
        base_url,
        model: model.to_string(),
        api_key: Some(KEY.into()),
        timeout: Duration::from_secs(5),
        token_field: TokenLimitField::MaxCompletionTokens,
        max_tokens: 4096,
        temperature: None,
        reasoning_effort: None,
        image_long_side: 64,
        pad_prompt: "landing pad with H".to_string(),
        retry: RetryPolicy {
            max_tries: 3,
            base_delay: Duration::from_millis(10),
            max_delay: Duration::from_secs(2),
        },
    }
}

fn pad_request(frames: usize) -> PadAssessmentRequest {
    PadAssessmentRequest {
        frames: (0..frames).map(|_| Arc::new(support::frame(160, 90))).collect(),
        depth_views: (0..frames)
            .map(|frame| DepthView {
                frame,
                image: Arc::new(GrayImage::from_pixel(160, 90, image::Luma([90]))),
            })
            .collect(),
        overlay: Arc::new(RgbImage::from_pixel(160, 90, image::Rgb([0, 200, 0]))),
        prompts: vec!["person".to_string(), "car".to_string()],
        tracks: Vec::new(),
    }
}

/// The text part just before each image.
fn captions(body: &Value) -> Vec<String> {
    let parts = user_parts(body);
    parts
        .windows(2)
        .filter(|pair| pair[1]["type"] == "image_url")
        .map(|pair| pair[0]["text"].as_str().unwrap_or("").to_string())
        .collect()
}

#[tokio::test]
async fn a_frame_without_depth_shifts_no_depth_caption_onto_another_frame() {
    let server = openai::server(vec![openai::content(good_assessment())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let mut request = pad_request(3);
    // The middle frame's depth failed.
    request.depth_views.remove(1);
    vlm.assess_pad(&request).await.unwrap();
    let captions = captions(&server.requests()[0].json);
    let depth: Vec<&String> = captions.iter().filter(|c| c.starts_with("Depth")).collect();
    assert_eq!(
        depth,
        [
            "Depth image of RGB frame 1 of 3:",
            "Depth image of RGB frame 3 of 3 (most recent):"
        ],
        "{captions:?}"
    );
}

#[tokio::test]
async fn what_moved_reaches_agent_1_as_figures_after_the_prompt_list() {
    let server = openai::server(vec![
        openai::content(good_assessment()),
        openai::content(good_assessment()),
    ])
    .await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let mut request = pad_request(3);
    vlm.assess_pad(&request).await.unwrap();
    request.tracks = vec![Track {
        id: 1,
        positions_px: vec![[40.0, 50.0], [60.0, 50.0], [80.0, 50.0]],
        bbox_px: [72.0, 34.0, 88.0, 66.0],
        velocity_px_s: [20.0, 0.0],
        speed_px_s: 20.0,
        heading_deg: 90.0,
        predicted_px: vec![[100.0, 50.0], [120.0, 50.0], [140.0, 50.0]],
        ground: None,
        reaches_pad: false,
    }];
    vlm.assess_pad(&request).await.unwrap();
    let texts: Vec<String> = server
        .requests()
        .iter()
        .map(|r| user_parts(&r.json)[0]["text"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(texts[0], r#"Current prompt list: ["person","car"]"#);
    assert_eq!(
        texts[1],
        "Current prompt list: [\"person\",\"car\"]\n\
         Moving objects tracked over the frames (pixels of the most recent frame):\n\
         - object 1: at (80, 50) px in the most recent frame, moving 20 px/s heading 90 degrees clockwise from up; \
         predicted at (140, 50) px in 3 s"
    );
}

fn good_assessment() -> Value {
    json!({
        "landing_pad_safe": false,
        "reasoning": "A person walks towards the pad.",
        "future_prediction": "The pad will be occupied.",
        "updated_prompt_list": ["person", "landing pad with H", " black asphalt road ", "Person"],
    })
}

fn user_parts(body: &Value) -> Vec<Value> {
    body["messages"][1]["content"].as_array().unwrap().clone()
}

fn image_urls(body: &Value) -> Vec<String> {
    user_parts(body)
        .iter()
        .filter(|p| p["type"] == "image_url")
        .map(|p| p["image_url"]["url"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn agent_one_sends_eleven_images_with_a_strict_schema_to_o3() {
    let server = openai::server(vec![openai::content(good_assessment())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    vlm.assess_pad(&pad_request(5)).await.unwrap();

    let requests = server.requests();
    assert_eq!(requests.len(), 1);
    let sent = &requests[0];
    assert_eq!(sent.path, "/v1/chat/completions");
    assert_eq!(sent.header("authorization"), Some(format!("Bearer {KEY}").as_str()));
    let body = &sent.json;
    assert_eq!(body["model"], "o3");
    assert_eq!(body["messages"][0]["role"], "developer");
    assert!(body["messages"][0]["content"].is_string(), "instructions are text only");
    assert_eq!(body["messages"][1]["role"], "user");
    assert_eq!(body["max_completion_tokens"], 4096);
    assert!(body.get("max_tokens").is_none());
    assert!(body.get("temperature").is_none(), "o3 allows no temperature");
    assert!(body.get("reasoning_effort").is_none(), "not sent unless set");
    let format = &body["response_format"];
    assert_eq!(format["type"], "json_schema");
    assert_eq!(format["json_schema"]["name"], "pad_assessment");
    assert_eq!(format["json_schema"]["strict"], true);
    let schema = &format["json_schema"]["schema"];
    assert_eq!(schema["additionalProperties"], false);
    assert_eq!(
        schema["required"],
        json!([
            "landing_pad_safe",
            "reasoning",
            "future_prediction",
            "updated_prompt_list"
        ])
    );

    let urls = image_urls(body);
    assert_eq!(urls.len(), 11, "5 frames, 5 depth views, 1 overlay");
    for url in &urls[..5] {
        let (mime, image) = support::decode_data_url(url);
        assert_eq!(mime, "image/jpeg");
        assert_eq!((image.width(), image.height()), (64, 36), "downscaled to the long side");
    }
    for url in &urls[5..10] {
        assert_eq!(support::decode_data_url(url).0, "image/png");
    }
    assert!(user_parts(body)
        .iter()
        .filter(|p| p["type"] == "image_url")
        .all(|p| p["image_url"]["detail"] == "high"));
    let text = user_parts(body)[0]["text"].as_str().unwrap().to_string();
    assert!(text.contains(r#"["person","car"]"#), "{text}");
}

#[tokio::test]
async fn agent_one_answer_decodes_with_normalised_prompts() {
    let server = openai::server(vec![openai::content(good_assessment())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let answer = vlm.assess_pad(&pad_request(5)).await.unwrap();
    assert_eq!(answer.landing_pad_safe, Some(false));
    assert_eq!(answer.reasoning, "A person walks towards the pad.");
    assert_eq!(answer.future_prediction, "The pad will be occupied.");
    assert_eq!(
        answer.updated_prompt_list,
        vec!["person", "landing pad with H", "black asphalt road"]
    );
}

#[tokio::test]
async fn no_key_reaches_the_request_body() {
    let server = openai::server(vec![openai::content(good_assessment())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    vlm.assess_pad(&pad_request(1)).await.unwrap();
    let body = server.requests()[0].json.to_string();
    assert!(!body.contains(KEY));
    assert!(!vlm.describe().contains(KEY));
}

#[tokio::test]
async fn single_frame_mode_sends_three_images_and_accepts_a_null_verdict() {
    let mut answer = good_assessment();
    answer["landing_pad_safe"] = Value::Null;
    let server = openai::server(vec![openai::content(answer)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let assessment = vlm.assess_pad(&pad_request(1)).await.unwrap();
    assert_eq!(assessment.landing_pad_safe, None);
    let body = &server.requests()[0].json;
    assert_eq!(image_urls(body).len(), 3);
    let schema = &body["response_format"]["json_schema"]["schema"];
    assert_eq!(
        schema["properties"]["landing_pad_safe"]["type"],
        json!(["boolean", "null"])
    );
    let instructions = body["messages"][0]["content"].as_str().unwrap();
    assert!(instructions.contains("do not infer motion"));
}

#[tokio::test]
async fn other_models_get_a_system_message_max_tokens_and_the_temperature_set() {
    let server = openai::server(vec![openai::content(good_assessment())]).await;
    let mut cfg = config(&server, "qwen2.5-vl-7b");
    cfg.token_field = TokenLimitField::MaxTokens;
    cfg.temperature = Some(0.2);
    cfg.reasoning_effort = Some("low".to_string());
    cfg.api_key = None;
    let vlm = OpenAiVlm::new(cfg).unwrap();
    vlm.assess_pad(&pad_request(5)).await.unwrap();
    let sent = &server.requests()[0];
    assert!(sent.header("authorization").is_none(), "no key, no header");
    let body = &sent.json;
    assert_eq!(body["messages"][0]["role"], "system");
    assert_eq!(body["max_tokens"], 4096);
    assert!(body.get("max_completion_tokens").is_none());
    assert!((body["temperature"].as_f64().unwrap() - 0.2).abs() < 1e-6);
    assert_eq!(body["reasoning_effort"], "low");
}

fn ranking_request() -> RankingRequest {
    RankingRequest {
        frames: (0..5).map(|_| Arc::new(support::frame(100, 100))).collect(),
        candidates_overlay: Arc::new(support::frame(100, 100)),
        candidates: vec![
            CandidateForRanking {
                index: 0,
                cx_norm: 0.25,
                cy_norm: 0.5,
                r_norm_w: 0.1,
                r_norm_h: 0.1,
                safe_ratio: 1.0,
                ground: None,
            },
            CandidateForRanking {
                index: 3,
                cx_norm: 0.75,
                cy_norm: 0.5,
                r_norm_w: 0.1,
                r_norm_h: 0.1,
                safe_ratio: 0.97,
                ground: None,
            },
        ],
        preference: Some("top-right corner of the scene".to_string()),
        top_n: 3,
    }
}

#[tokio::test]
async fn agent_two_sends_candidates_preference_and_top_n_and_decodes_the_ranking() {
    let answer = json!({"ranked": [
        {"index": 3, "reason": "Closest to the top right."},
        {"index": -1, "reason": "not an index"},
        {"index": 0, "reason": "Fully safe."},
    ]});
    let server = openai::server(vec![openai::content(answer)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let ranked = vlm.rank_zones(&ranking_request()).await.unwrap();
    assert_eq!(
        ranked,
        vec![
            (3, "Closest to the top right.".to_string()),
            (0, "Fully safe.".to_string())
        ]
    );
    let body = &server.requests()[0].json;
    assert_eq!(image_urls(body).len(), 6, "5 frames and the candidates overlay");
    assert_eq!(body["response_format"]["json_schema"]["name"], "zone_ranking");
    let text = user_parts(body)[0]["text"].as_str().unwrap().to_string();
    assert!(text.contains(r#""cx_norm":0.75"#), "{text}");
    assert!(text.contains("top-right corner of the scene"));
    assert!(text.contains("top_n: 3"));
}

#[tokio::test]
async fn unsafe_boxes_come_back_in_pixels_and_non_boxes_are_dropped() {
    let answer = json!({"boxes": [
        {"label": "Person", "xmin": 0.1, "ymin": 0.2, "xmax": 0.3, "ymax": 0.4},
        {"label": "car", "xmin": 120.0, "ymin": 10.0, "xmax": 180.0, "ymax": 60.0},
        {"label": "inverted", "xmin": 0.5, "ymin": 0.5, "xmax": 0.4, "ymax": 0.6},
    ]});
    let server = openai::server(vec![openai::content(answer)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let boxes = vlm.unsafe_boxes(Arc::new(support::frame(200, 100))).await.unwrap();
    assert_eq!(boxes.len(), 1);
    assert_eq!(boxes[0].label, "person");
    let expected = [20.0, 20.0, 60.0, 40.0];
    for (got, want) in boxes[0].bbox.iter().zip(expected) {
        assert!((got - want).abs() < 1e-9, "{:?}", boxes[0].bbox);
    }
    assert_eq!(image_urls(&server.requests()[0].json).len(), 1);
}

#[tokio::test]
async fn a_refusal_is_refused_without_retrying() {
    let server = openai::server(vec![openai::refusal("I cannot assist with that.")]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(
        matches!(err, BackendError::Refused { ref message, .. } if message.contains("cannot assist")),
        "{err}"
    );
    assert_eq!(server.requests().len(), 1);
}

#[tokio::test]
async fn an_exhausted_token_budget_is_an_invalid_answer() {
    let server = openai::server(vec![openai::length_exhausted()]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(
        matches!(err, BackendError::InvalidAnswer { ref message, .. } if message.contains("length")),
        "{err}"
    );
}

#[tokio::test]
async fn free_text_content_is_an_invalid_answer() {
    let server = openai::server(vec![openai::text("Sure! The pad is safe.")]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(matches!(err, BackendError::InvalidAnswer { .. }), "{err}");
}

#[tokio::test]
async fn json_that_breaks_the_schema_is_an_invalid_answer() {
    let mut answer = good_assessment();
    answer["confidence"] = json!(0.9);
    let server = openai::server(vec![openai::content(answer)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(5)).await.unwrap_err();
    assert!(
        matches!(err, BackendError::InvalidAnswer { ref message, .. } if message.contains("schema")),
        "{err}"
    );
}

#[tokio::test]
async fn a_body_that_is_not_json_is_an_invalid_answer() {
    let server = openai::server(vec![Reply::Raw("<html>gateway</html>".into())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.rank_zones(&ranking_request()).await.unwrap_err();
    assert!(matches!(err, BackendError::InvalidAnswer { .. }), "{err}");
}

#[tokio::test]
async fn too_many_requests_waits_for_retry_after_then_succeeds() {
    let server = openai::server(vec![Reply::too_many_requests("1"), openai::content(good_assessment())]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let answer = vlm.assess_pad(&pad_request(1)).await.unwrap();
    assert_eq!(answer.landing_pad_safe, Some(false));
    let requests = server.requests();
    assert_eq!(requests.len(), 2);
    let gap = requests[1].at.duration_since(requests[0].at);
    assert!(
        gap >= Duration::from_millis(900),
        "waited only {gap:?} despite Retry-After: 1"
    );
}

#[tokio::test]
async fn server_errors_are_retried_three_times_then_reported() {
    let server = openai::server(vec![Reply::status(500)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, .. } if status == "500"),
        "{err}"
    );
    assert_eq!(server.requests().len(), 3);
}

#[tokio::test]
async fn client_errors_are_not_retried() {
    let server = openai::server(vec![Reply::status(400)]).await;
    let vlm = OpenAiVlm::new(config(&server, "o3")).unwrap();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(
        matches!(err, BackendError::Upstream { ref status, ref message, .. } if status == "400" && message.contains("fake upstream says 400")),
        "{err}"
    );
    assert_eq!(server.requests().len(), 1);
}

#[tokio::test]
async fn a_server_that_never_answers_times_out_after_three_tries() {
    let server = openai::server(vec![Reply::Hang]).await;
    let mut cfg = config(&server, "o3");
    cfg.timeout = Duration::from_millis(300);
    let vlm = OpenAiVlm::new(cfg).unwrap();
    let started = Instant::now();
    let err = vlm.assess_pad(&pad_request(1)).await.unwrap_err();
    assert!(matches!(err, BackendError::Timeout { .. }), "{err}");
    assert_eq!(server.requests().len(), 3);
    // Three tries of 0.3 s and two short waits: bounded well below a hang.
    assert!(started.elapsed() < Duration::from_secs(5));
}

#[tokio::test]
async fn an_unreachable_server_is_an_upstream_error() {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    drop(listener);
    let server = openai::server(vec![]).await;
    let mut cfg = config(&server, "o3");
    cfg.base_url = format!("http://127.0.0.1:{port}/v1");
    let err = OpenAiVlm::new(cfg)
        .unwrap()
        .assess_pad(&pad_request(1))
        .await
        .unwrap_err();
    assert!(matches!(err, BackendError::Upstream { .. }), "{err}");
}

#[tokio::test]
async fn an_upstream_answer_without_end_is_cut_at_the_limit() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    // A server that answers 200 and streams a body that never ends (bounded here at 200 MiB).
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    tokio::spawn(async move {
        while let Ok((mut socket, _)) = listener.accept().await {
            tokio::spawn(async move {
                let mut request = vec![0u8; 1 << 20];
                let _ = socket.read(&mut request).await;
                let head = "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n";
                if socket.write_all(head.as_bytes()).await.is_err() {
                    return;
                }
                let chunk = format!("{:x}\r\n{}\r\n", 1 << 20, " ".repeat(1 << 20));
                for _ in 0..200 {
                    if socket.write_all(chunk.as_bytes()).await.is_err() {
                        return;
                    }
                }
            });
        }
    });
    let mut cfg = config_at(format!("http://{address}/v1"), "gpt-4o");
    cfg.timeout = Duration::from_secs(30);
    let vlm = OpenAiVlm::new(cfg).unwrap();
    let error = vlm.assess_pad(&pad_request(1)).await.unwrap_err().to_string();
    assert!(error.contains("larger than 64 MiB"), "{error}");
}
