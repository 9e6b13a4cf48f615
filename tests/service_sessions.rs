//! Drop sessions over HTTP and WebSocket against the real server: one decision kept
//! over batches, an alert the batch a hazard enters the chosen zone, the stream that
//! takes batches and answers decisions (and closes on bad framing), closing, deleting,
//! and a decision that survives a restart.

mod service_support;
mod support;

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use image::{ImageBuffer, Luma};
use serde_json::{json, Value};
use service_support::*;
use support::{dinox, openai};
use tokio_tungstenite::tungstenite::Message;

const W: u32 = 160;
const H: u32 = 120;

/// Flat ground, with a raised block of side `side` centred at `block` when given.
fn depth(block: Option<(f64, f64)>, side: f64) -> Vec<u8> {
    let image: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(W, H, |x, y| {
        let raised =
            block.is_some_and(|(cx, cy)| (x as f64 - cx).abs() <= side / 2.0 && (y as f64 - cy).abs() <= side / 2.0);
        Luma([if raised { 40_000 } else { 10_000 }])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma16(image)
        .write_to(&mut out, image::ImageFormat::Png)
        .unwrap();
    out.into_inner()
}

/// Three still frames with their depth maps and `options`.
fn batch(block: Option<(f64, f64)>, options: &Value) -> Vec<Part> {
    let mut parts: Vec<Part> = (0..3).map(|_| Part::png("frame", frame_png(W, H, 0))).collect();
    parts.extend((0..3).map(|_| Part::png("depth", depth(block, 14.0))));
    parts.push(Part::json("options", options));
    parts
}

async fn post(server: &Server, path: &str, parts: &[Part]) -> (u16, Value) {
    let (content_type, body) = multipart(parts);
    let response = client()
        .post(server.url(path))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    let status = response.status().as_u16();
    let text = response.text().await.unwrap();
    (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

async fn post_json(server: &Server, path: &str, body: &Value) -> (u16, reqwest::header::HeaderMap, Value) {
    let response = client().post(server.url(path)).json(body).send().await.unwrap();
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    let text = response.text().await.unwrap();
    (
        status,
        headers,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

/// The kinds of a session's alerts, latest first.
fn alert_kinds(session: &Value) -> Vec<&str> {
    session["alerts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["kind"].as_str().unwrap())
        .collect()
}

async fn open(server: &Server) -> String {
    let (status, headers, session) = post_json(
        server,
        "/v1/sessions",
        &json!({"options": {"method": "gradient", "radius_px": 8}, "labels": {"drone": "d1"}}),
    )
    .await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap().to_string();
    assert_eq!(headers["location"], format!("/v1/sessions/{id}"));
    assert_eq!(
        (session["status"].as_str(), session["batches"].as_u64()),
        (Some("active"), Some(0))
    );
    id
}

/// Posts a batch into the session and waits for its decision.
async fn decided(server: &Server, session: &str, block: Option<(f64, f64)>) -> Value {
    let (status, run) = post(
        server,
        &format!("/v1/sessions/{session}/batches?wait=30"),
        &batch(block, &json!({})),
    )
    .await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded", "{run}");
    assert_eq!(run["session"]["session"], session);
    run
}

#[tokio::test]
async fn a_session_keeps_its_zone_and_alerts_the_batch_a_hazard_enters_it() {
    let server = Server::start(&[], &[]);
    let id = open(&server).await;
    let first = decided(&server, &id, None).await;
    let decision = &first["decision"];
    assert_eq!(decision["reason"], "the session's first batch", "{decision}");
    assert_eq!(decision["aim"], "zone");
    // Batches share the session's options, with motion on and its labels.
    assert_eq!(first["options"]["method"], "gradient");
    assert_eq!(first["options"]["motion"]["enabled"], true);
    assert_eq!(first["labels"]["drone"], "d1");
    let zone = decision["zone"].clone();
    for n in 2..=3 {
        let run = decided(&server, &id, None).await;
        assert_eq!(run["session"]["number"], n);
        assert_eq!(run["decision"]["held_batches"], n, "{}", run["decision"]);
        assert_eq!(run["decision"]["zone"]["at"], zone["at"]);
    }
    // A raised block appears in the chosen zone: the same batch moves the zone and says why.
    let centre = (zone["cx"].as_f64().unwrap(), zone["cy"].as_f64().unwrap());
    let hit = decided(&server, &id, Some(centre)).await;
    assert_eq!(hit["decision"]["held_batches"], 1, "{}", hit["decision"]);
    assert_ne!(hit["decision"]["zone"]["at"], zone["at"]);
    let (status, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!(status, 200);
    assert_eq!(session["batches"], 4);
    let kinds = alert_kinds(&session);
    assert_eq!(
        kinds,
        vec!["zone_changed", "zone_compromised"],
        "latest first: {session}"
    );
    assert_eq!(session["alerts"][1]["batch"], hit["id"]);
    assert_eq!(session["decision"], hit["decision"]);

    // Its history: the runs of its batches, newest first, each with the decision after it.
    let (status, history) = get_json(&server, &format!("/v1/runs?session={id}&limit=2")).await;
    assert_eq!(status, 200, "{history}");
    let numbers: Vec<_> = history["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["session"]["number"].clone())
        .collect();
    assert_eq!(numbers, [json!(4), json!(3)]);
    assert_eq!(history["runs"][0]["decision"], hit["decision"]);
    let cursor = history["next_cursor"].as_str().unwrap();
    let (_, rest) = get_json(&server, &format!("/v1/runs?session={id}&cursor={cursor}")).await;
    assert_eq!(rest["runs"].as_array().unwrap().len(), 2, "{rest}");
    let (status, refused) = get_json(&server, "/v1/runs?session=yesterday").await;
    assert_eq!(status, 400);
    assert!(refused["detail"].as_str().unwrap().contains("session"), "{refused}");

    let (status, page) = get_json(&server, "/v1/sessions?status=active&label=drone:d1").await;
    assert_eq!(status, 200);
    assert_eq!(page["sessions"].as_array().unwrap().len(), 1);
    let (_, none) = get_json(&server, "/v1/sessions?label=drone:d2").await;
    assert!(none["sessions"].as_array().unwrap().is_empty());

    // Closed: no more batches; deleted: gone with its runs.
    let (status, _, closed) = post_json(&server, &format!("/v1/sessions/{id}/close"), &json!({})).await;
    assert_eq!((status, closed["status"].as_str()), (200, Some("closed")));
    let (status, refused) = post(&server, &format!("/v1/sessions/{id}/batches"), &batch(None, &json!({}))).await;
    assert_eq!(status, 409, "{refused}");
    assert!(refused["detail"].as_str().unwrap().contains("closed"));
    assert_eq!(delete_status(&server, &format!("/v1/sessions/{id}")).await, 204);
    assert_eq!(get_json(&server, &format!("/v1/sessions/{id}")).await.0, 404);
    let run = first["id"].as_str().unwrap();
    assert_eq!(get_json(&server, &format!("/v1/runs/{run}")).await.0, 404);
}

#[tokio::test]
async fn bad_sessions_are_refused_by_name() {
    let server = Server::start(&[], &[]);
    for (body, status, words) in [
        (
            json!({"hysteresis": {"switch_batches": 0}}),
            422,
            "hysteresis.switch_batches",
        ),
        (json!({"evidence": {"half_life_s": -1}}), 422, "evidence.half_life_s"),
        (json!({"options": {"eta": 3}}), 422, "eta"),
        (json!({"options": {"camera": {"hfov_deg": 400}}}), 422, "camera"),
        (json!({"vlm_interval_s": 1e9}), 422, "vlm_interval_s"),
        (
            json!({"options": {"require": ["colour"]}}),
            422,
            "require: unknown variant `colour`",
        ),
        (json!({"colour": "red"}), 400, "colour"),
    ] {
        let (got, headers, problem) = post_json(&server, "/v1/sessions", &body).await;
        assert_problem(got, &headers, &problem, status);
        assert!(problem["detail"].as_str().unwrap().contains(words), "{body}: {problem}");
    }
    // A session's camera may leave the pose to its batches; a batch without it is told so.
    let (status, _, session) = post_json(
        &server,
        "/v1/sessions",
        &json!({"options": {"camera": {"hfov_deg": 70}}}),
    )
    .await;
    assert_eq!(status, 201);
    let path = format!("/v1/sessions/{}/batches", session["id"].as_str().unwrap());
    let (status, problem) = post(&server, &path, &batch(None, &json!({"camera": {"altitude_m": 4}}))).await;
    assert_eq!(status, 422, "{problem}");
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains("camera.pitch_deg") && !detail.contains("altitude_m"),
        "{detail}"
    );
    let missing = uuid::Uuid::now_v7();
    assert_eq!(get_json(&server, &format!("/v1/sessions/{missing}")).await.0, 404);
    assert_eq!(get_json(&server, "/v1/sessions/not-a-uuid").await.0, 400);
}

#[tokio::test]
async fn a_batch_below_the_coverage_required_leaves_the_session_without_a_zone() {
    let server = Server::start(&[], &[]);
    // No detector: semantic hazards are never looked for.
    let (status, _, session) = post_json(
        &server,
        "/v1/sessions",
        &json!({"options": {"method": "gradient", "radius_px": 8, "require": ["semantic"]}}),
    )
    .await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap();
    let first = decided(&server, id, None).await;
    assert_eq!(first["options"]["require"], json!(["semantic"]));
    assert_eq!(first["result"]["zones"], json!([]), "{first}");
    assert_eq!(first["decision"]["zone"], Value::Null, "{}", first["decision"]);
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!(alert_kinds(&session), vec!["no_zone"], "{session}");

    // A zone held is dropped the batch its run looks without what it must.
    let id = open(&server).await;
    assert!(decided(&server, &id, None).await["decision"]["zone"].is_object());
    let (status, below) = post(
        &server,
        &format!("/v1/sessions/{id}/batches?wait=30"),
        &batch(None, &json!({"require": ["semantic"]})),
    )
    .await;
    assert_eq!(status, 200, "{below}");
    assert_eq!(below["decision"]["zone"], Value::Null, "{}", below["decision"]);
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!(alert_kinds(&session), vec!["no_zone"], "{session}");
}

/// The next JSON text message of a stream.
async fn next_json<S>(stream: &mut S) -> Value
where
    S: futures_util::Stream<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    loop {
        let message = tokio::time::timeout(Duration::from_secs(30), stream.next())
            .await
            .expect("a message in time")
            .expect("the stream is open")
            .unwrap();
        if let Message::Text(text) = message {
            return serde_json::from_str(text.as_str()).unwrap();
        }
    }
}

#[tokio::test]
async fn the_stream_takes_batches_and_answers_decisions() {
    let server = Server::start(&[], &[]);
    let id = open(&server).await;
    let (mut all, _) = tokio_tungstenite::connect_async(server.ws_url("/v1/events"))
        .await
        .unwrap();
    let (mut stream, _) = tokio_tungstenite::connect_async(server.ws_url(&format!("/v1/sessions/{id}/stream")))
        .await
        .unwrap();
    let hello = next_json(&mut stream).await;
    assert_eq!(
        (hello["type"].as_str(), hello["session"]["id"].as_str()),
        (Some("session"), Some(id.as_str()))
    );
    for number in 1..=2 {
        let header = json!({"frames": 2, "depth": 2, "options": {"labels": {"leg": "approach"}}});
        stream.send(Message::Text(header.to_string().into())).await.unwrap();
        for image in [
            frame_png(W, H, 0),
            frame_png(W, H, 0),
            depth(None, 0.0),
            depth(None, 0.0),
        ] {
            stream.send(Message::Binary(image.into())).await.unwrap();
        }
        let accepted = next_json(&mut stream).await;
        assert_eq!(
            (accepted["type"].as_str(), accepted["number"].as_u64()),
            (Some("accepted"), Some(number))
        );
        let decision = next_json(&mut stream).await;
        assert_eq!(decision["type"], "decision", "{decision}");
        assert_eq!(decision["batch"], accepted["batch"]);
        assert_eq!(decision["changed"], number == 1);
        assert_eq!(decision["decision"]["held_batches"], number);
    }
    // The same decisions reach the events of every run.
    let mut seen = 0;
    while seen < 2 {
        let event = next_json(&mut all).await;
        if event["type"] == "decision" {
            assert_eq!(event["session"], id.as_str());
            seen += 1;
        }
    }
    // A batch that does not decode is refused on the stream, which stays open.
    stream
        .send(Message::Text(json!({"frames": 1}).to_string().into()))
        .await
        .unwrap();
    stream
        .send(Message::Binary(b"not an image".to_vec().into()))
        .await
        .unwrap();
    let refused = next_json(&mut stream).await;
    assert_eq!(
        (refused["type"].as_str(), refused["problem"]["status"].as_u64()),
        (Some("refused"), Some(400))
    );
    // An image before its header breaks the framing: a policy close with the reason.
    stream.send(Message::Binary(vec![1, 2, 3].into())).await.unwrap();
    let close = loop {
        match stream.next().await {
            Some(Ok(Message::Close(frame))) => break frame.expect("a close frame"),
            Some(Ok(_)) => continue,
            other => panic!("expected a close, got {other:?}"),
        }
    };
    assert_eq!(u16::from(close.code), 1008);
    assert!(close.reason.contains("before its batch's header"), "{}", close.reason);
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!(session["batches"], 2);
}

#[tokio::test]
async fn a_session_and_its_decision_survive_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let id;
    let zone;
    {
        let server = Server::start_in(dir.path(), &[], &[]);
        id = open(&server).await;
        zone = decided(&server, &id, None).await["decision"]["zone"].clone();
    }
    let server = Server::start_in(dir.path(), &[], &[]);
    let (status, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!((status, session["status"].as_str()), (200, Some("active")));
    let next = decided(&server, &id, None).await;
    assert_eq!(next["session"]["number"], 2);
    assert_eq!(next["decision"]["held_batches"], 2, "{}", next["decision"]);
    assert_eq!(next["decision"]["zone"]["at"], zone["at"]);
}

#[tokio::test]
async fn an_idle_session_closes() {
    let server = Server::start(&["--session-idle", "1s"], &[]);
    let id = open(&server).await;
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
        if session["status"] == "closed" {
            assert_eq!(session["close_reason"], "idle");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{session}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test]
async fn the_vlm_runs_at_the_sessions_cadence_and_amends_the_fast_decision() {
    let detector = dinox::server(vec![dinox::task_created()], vec![dinox::success(Vec::new())]).await;
    let assessment = json!({
        "landing_pad_safe": false,
        "reasoning": "A child is running towards the pad.",
        "future_prediction": "The child reaches the pad.",
        "updated_prompt_list": ["person", "child"],
    });
    let vlm = openai::server(vec![openai::content(assessment)]).await;
    let vlm_url = openai::base_url(&vlm);
    let server = Server::start(
        &[
            "--vlm",
            "openai",
            "--vlm-url",
            &vlm_url,
            "--detector",
            "dinox",
            "--detector-url",
            &detector.base_url,
        ],
        &[("OPENAI_API_KEY", "sk-session"), ("DINOX_API_TOKEN", "tok")],
    );
    let (status, _, session) = post_json(
        &server,
        "/v1/sessions",
        &json!({"options": {"method": "seesay", "radius_px": 8, "refine_rounds": 1, "pad_bbox": [60, 40, 30, 30]}, "vlm_interval_s": 3600}),
    )
    .await;
    assert_eq!(status, 201, "{session}");
    let id = session["id"].as_str().unwrap();
    // The first batch: a VLM round is due. Its run is the method's, the decision amended.
    let first = decided(&server, id, None).await;
    assert_eq!(first["result"]["method"], "seesay", "{}", first["result"]["warnings"]);
    let decision = &first["decision"];
    assert_eq!(decision["pad"]["source"], "vlm", "{decision}");
    assert_eq!(decision["pad"]["safe"], false);
    assert!(decision["vlm_at"].is_string(), "{decision}");
    let asked = vlm.requests().len();
    assert!(asked >= 1);
    // The next batch, within the interval: no VLM, the refined prompts, and the VLM's
    // unsafe verdict stands.
    let second = decided(&server, id, None).await;
    assert_eq!(second["result"]["method"], "detector+geometry");
    assert_eq!(vlm.requests().len(), asked, "no VLM call between rounds");
    assert_eq!(second["result"]["prompts"]["initial"], json!(["person", "child"]));
    assert_eq!(second["decision"]["pad"]["source"], "vlm");
    assert_eq!(second["decision"]["aim"], "zone");
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert_eq!(session["prompts"], json!(["person", "child"]));
    let kinds = alert_kinds(&session);
    assert!(kinds.contains(&"pad_unsafe"), "{kinds:?}");
}

/// Metric depth (millimetres) of flat ground seen from `altitude` m at `pitch_deg`
/// through an 80° lens, with a raised block in the middle.
fn metric_ground(altitude: f64, pitch_deg: f64) -> Vec<u8> {
    let focal = W as f64 / (2.0 * 40f64.to_radians().tan());
    let (cx, cy) = ((W as f64 - 1.0) / 2.0, (H as f64 - 1.0) / 2.0);
    let (sin, cos) = pitch_deg.to_radians().sin_cos();
    let image: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(W, H, |x, y| {
        let down = sin + (y as f64 - cy) / focal * cos;
        let raised = (x as f64 - cx).abs() < 12.0 && (y as f64 - cy).abs() < 12.0;
        let z = (altitude - if raised { 0.5 } else { 0.0 }) / down;
        Luma([(z * 1000.0).round().clamp(0.0, 65_535.0) as u16])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma16(image)
        .write_to(&mut out, image::ImageFormat::Png)
        .unwrap();
    out.into_inner()
}

#[tokio::test]
async fn a_session_learns_its_pose_and_keeps_it_over_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    // The gimbal says 64°, the camera looks down at 60°.
    let options = json!({
        "method": "geometry",
        "depth_convention": "millimetres",
        "camera": {"altitude_m": 4.0, "pitch_deg": 64.0, "hfov_deg": 80.0},
    });
    let parts = || -> Vec<Part> {
        let mut parts: Vec<Part> = (0..3).map(|_| Part::png("frame", frame_png(W, H, 0))).collect();
        parts.extend((0..3).map(|_| Part::png("depth", metric_ground(4.0, 60.0))));
        parts
    };
    let believed = |session: &Value| session["pose"]["pitch_deg"].as_f64();
    let id;
    {
        let server = Server::start_in(dir.path(), &[], &[]);
        let (status, _, session) = post_json(&server, "/v1/sessions", &json!({ "options": options })).await;
        assert_eq!(status, 201, "{session}");
        assert!(session["pose"].is_null(), "no batch yet: {session}");
        id = session["id"].as_str().unwrap().to_string();
        for number in 1..=3 {
            let (status, run) = post(&server, &format!("/v1/sessions/{id}/batches?wait=30"), &parts()).await;
            assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
            let found = &run["result"]["ground_fit"]["pose_correction"];
            if number > 1 {
                // Seeded with what the session believes: little is left to find.
                assert!(
                    found["pitch_deg"].as_f64().unwrap().abs() < 0.5,
                    "batch {number}: {found}"
                );
            }
        }
        let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
        let pitch = believed(&session).unwrap_or(f64::NAN);
        assert!((pitch + 4.0).abs() < 1.0, "{}", session["pose"]);
        assert!(session["pose"]["pitch_sd_deg"].as_f64().is_some() && session["pose"]["batches"] == 3);
    }
    let server = Server::start_in(dir.path(), &[], &[]);
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    assert!(
        (believed(&session).unwrap_or(f64::NAN) + 4.0).abs() < 1.0,
        "{}",
        session["pose"]
    );
    let (status, run) = post(&server, &format!("/v1/sessions/{id}/batches?wait=30"), &parts()).await;
    assert_eq!(status, 200, "{run}");
    let found = &run["result"]["ground_fit"]["pose_correction"]["pitch_deg"];
    assert!(found.as_f64().unwrap().abs() < 0.5, "after the restart: {found}");
}
