//! The `/v1/runs` routes against the real server: create, wait, read, list, delete,
//! artifacts, and every documented error.

mod service_support;

use std::time::Duration;

use base64::Engine as _;
use serde_json::{json, Value};
use service_support::*;

#[tokio::test]
async fn a_multipart_batch_with_wait_answers_the_finished_run_with_its_result() {
    let server = Server::start(&[], &[]);
    let (status, headers, run) =
        post_batch(&server, "?wait=60", &batch_parts(3, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    let id = run["id"].as_str().unwrap();
    assert_eq!(headers["location"], format!("/v1/runs/{id}"));
    assert_eq!(run["status"], "succeeded", "{run}");
    assert_eq!(run["frames"], json!({"count": 3, "width": 64, "height": 48}));
    assert_eq!(run["labels"], json!({"drone_id": "d1"}));
    assert_eq!(run["options"]["method"], "gradient");
    assert_eq!(run["options"]["eta"], 0.95);
    let result = &run["result"];
    assert_eq!(result["method"], "gradient");
    assert!(result["unsafe_fraction"].as_f64().unwrap() > 0.0);
    assert!(result["timings_ms"]["total"].as_f64().is_some());
    let artifacts = result["artifacts"].as_array().unwrap();
    assert!(artifacts.iter().any(|a| a["name"] == "safety_map"), "{result}");
    for artifact in artifacts {
        let url = artifact["url"].as_str().unwrap();
        assert_eq!(
            url,
            format!("/v1/runs/{id}/artifacts/{}", artifact["name"].as_str().unwrap())
        );
        let response = client().get(server.url(url)).send().await.unwrap();
        assert_eq!(response.status(), 200);
        assert_eq!(response.headers()["content-type"], "image/png");
        let png = response.bytes().await.unwrap();
        let picture = image::load_from_memory(&png).unwrap();
        assert_eq!((picture.width(), picture.height()), (64, 48));
    }
}

#[tokio::test]
async fn a_json_batch_is_accepted_with_202_and_a_location() {
    let server = Server::start(&[], &[]);
    let b64 = |bytes: Vec<u8>| base64::engine::general_purpose::STANDARD.encode(bytes);
    let body = json!({
        "frames": [b64(frame_png(64, 48, 0)), b64(frame_png(64, 48, 1))],
        "depth": [b64(depth_png(64, 48)), b64(depth_png(64, 48))],
        "options": {"method": "gradient", "radius_px": 6},
    });
    let response = client().post(server.url("/v1/runs")).json(&body).send().await.unwrap();
    assert_eq!(response.status(), 202);
    let location = response.headers()["location"].to_str().unwrap().to_string();
    let run: Value = response.json().await.unwrap();
    assert_eq!(location, format!("/v1/runs/{}", run["id"].as_str().unwrap()));
    assert!(matches!(run["status"].as_str(), Some("queued")), "{run}");
    let (status, fetched) = get_json(&server, &location).await;
    assert_eq!(status, 200);
    assert_eq!(fetched["id"], run["id"]);
    let finished = wait_until_final(&server, run["id"].as_str().unwrap(), Duration::from_secs(60)).await;
    assert_eq!(finished["status"], "succeeded", "{finished}");
}

#[tokio::test]
async fn without_a_method_the_run_echoes_the_method_chosen_for_it() {
    let server = Server::start(&[], &[]);
    let (status, _, run) = post_batch(
        &server,
        "?wait=60",
        &batch_parts(1, 64, 48, &json!({"radius_px": 6})),
        None,
    )
    .await;
    assert_eq!(status, 200, "{run}");
    // No backends are configured: geometry only.
    assert_eq!(run["options"]["method"], "geometry");
}

#[tokio::test]
async fn listing_filters_by_status_and_label_and_pages_with_a_cursor() {
    let server = Server::start(&[], &[]);
    let mut ids = Vec::new();
    for drone in ["a", "b", "a", "a"] {
        let options = json!({"method": "gradient", "radius_px": 6, "labels": {"drone_id": drone}});
        let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
        assert_eq!(status, 200, "{run}");
        ids.push(run["id"].as_str().unwrap().to_string());
    }
    let (_, page) = get_json(&server, "/v1/runs?label=drone_id:a&limit=2").await;
    let first: Vec<&str> = page["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(first, vec![ids[3].as_str(), ids[2].as_str()], "newest first");
    let cursor = page["next_cursor"].as_str().unwrap();
    let (_, rest) = get_json(&server, &format!("/v1/runs?label=drone_id:a&limit=2&cursor={cursor}")).await;
    let second: Vec<&str> = rest["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(second, vec![ids[0].as_str()]);
    assert_eq!(rest["next_cursor"], Value::Null);
    let (_, succeeded) = get_json(&server, "/v1/runs?status=succeeded").await;
    assert_eq!(succeeded["runs"].as_array().unwrap().len(), 4);
    let (_, failed) = get_json(&server, "/v1/runs?status=failed").await;
    assert!(failed["runs"].as_array().unwrap().is_empty());
    let (status, bad) = get_json(&server, "/v1/runs?limit=501").await;
    assert_eq!(status, 400, "{bad}");
    let (status, bad) = get_json(&server, "/v1/runs?cursor=forged").await;
    assert_eq!(status, 400, "{bad}");
}

#[tokio::test]
async fn deleting_a_run_removes_it_and_its_pictures() {
    let server = Server::start(&[], &[]);
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(2, 64, 48, &gradient_options()), None).await;
    let id = run["id"].as_str().unwrap();
    let picture = server.url(&format!("/v1/runs/{id}/artifacts/safety_map"));
    assert_eq!(client().get(&picture).send().await.unwrap().status(), 200);
    assert_eq!(delete_status(&server, &format!("/v1/runs/{id}")).await, 204);
    assert_eq!(get_json(&server, &format!("/v1/runs/{id}")).await.0, 404);
    assert_eq!(client().get(&picture).send().await.unwrap().status(), 404);
    assert!(!server.data_dir.join("runs").join(id).exists());
    assert_eq!(delete_status(&server, &format!("/v1/runs/{id}")).await, 404);
}

#[tokio::test]
async fn canceling_an_active_run_frees_its_place_in_the_queue() {
    // One place in the queue: the second run is admitted only once the first is gone.
    let server = Server::start(&["--workers", "1", "--queue-capacity", "1"], &[]);
    let (_, _, first) = post_batch(&server, "", &batch_parts(4, 640, 480, &gradient_options()), None).await;
    let id = first["id"].as_str().unwrap();
    assert_eq!(delete_status(&server, &format!("/v1/runs/{id}")).await, 204);
    assert_eq!(get_json(&server, &format!("/v1/runs/{id}")).await.0, 404);
    // Its place in the queue is free again.
    let (status, _, second) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{second}");
}

#[tokio::test]
async fn malformed_batches_are_400_with_what_was_wrong() {
    let server = Server::start(&[], &[]);
    let options = gradient_options();
    let cases: Vec<(Vec<Part>, &str)> = vec![
        (vec![Part::png("frame", b"not a picture".to_vec())], "frame"),
        (
            vec![
                Part::png("frame", frame_png(64, 48, 0)),
                Part::png("frame", frame_png(32, 48, 0)),
            ],
            "size",
        ),
        (
            vec![
                Part::png("frame", frame_png(64, 48, 0)),
                Part::png("frame", frame_png(64, 48, 1)),
                Part::png("depth", depth_png(64, 48)),
            ],
            "depth",
        ),
        (vec![Part::json("options", &options)], "frame"),
        (
            vec![
                Part::png("frame", frame_png(64, 48, 0)),
                Part::png("mask", frame_png(64, 48, 0)),
            ],
            "unknown part",
        ),
    ];
    for (parts, word) in cases {
        let (status, headers, body) = post_batch(&server, "", &parts, None).await;
        assert_problem(status, &headers, &body, 400);
        let detail = body["detail"].as_str().unwrap().to_lowercase();
        assert!(detail.contains(word), "{word}: {detail}");
    }
    let (_, list) = get_json(&server, "/v1/runs").await;
    assert!(list["runs"].as_array().unwrap().is_empty(), "nothing was stored");
}

#[tokio::test]
async fn invalid_options_are_422_naming_the_option() {
    let server = Server::start(&[], &[]);
    for (options, word) in [
        (json!({"eta": 2}), "eta"),
        (json!({"colour": "red"}), "colour"),
        (json!({"pad_bbox": [60, 10, 20, 20]}), "pad_bbox"),
    ] {
        let parts = vec![
            Part::png("frame", frame_png(64, 48, 0)),
            Part::json("options", &options),
        ];
        let (status, headers, body) = post_batch(&server, "", &parts, None).await;
        assert_problem(status, &headers, &body, 422);
        assert!(body["detail"].as_str().unwrap().contains(word), "{body}");
    }
}

#[tokio::test]
async fn unsupported_media_types_are_415() {
    let server = Server::start(&[], &[]);
    let response = client()
        .post(server.url("/v1/runs"))
        .header("content-type", "image/png")
        .body(frame_png(64, 48, 0))
        .send()
        .await
        .unwrap();
    let (status, headers) = (response.status().as_u16(), response.headers().clone());
    let body: Value = response.json().await.unwrap();
    assert_problem(status, &headers, &body, 415);
}

#[tokio::test]
async fn bodies_over_max_body_are_413_for_multipart_and_json() {
    let server = Server::start(&["--max-body", "20KiB"], &[]);
    let big = vec![Part::png("frame", vec![0u8; 64 * 1024])];
    let (status, headers, body) = post_batch(&server, "", &big, None).await;
    assert_problem(status, &headers, &body, 413);
    let response = client()
        .post(server.url("/v1/runs"))
        .header("content-type", "application/json")
        .body(format!("{{\"frames\": [\"{}\"]}}", "A".repeat(64 * 1024)))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 413);
    assert_eq!(response.headers()["content-type"], "application/problem+json");
}

#[tokio::test]
async fn unknown_runs_routes_and_methods_are_problems() {
    let server = Server::start(&[], &[]);
    for path in [
        "/v1/runs/0190b7a0-0000-7000-8000-000000000000",
        "/v1/runs/not-a-uuid",
        "/v1/runs/0190b7a0-0000-7000-8000-000000000000/artifacts/overlay",
        "/v1/nothing-here",
    ] {
        let response = client().get(server.url(path)).send().await.unwrap();
        let (status, headers) = (response.status().as_u16(), response.headers().clone());
        let body: Value = response.json().await.unwrap();
        assert_problem(status, &headers, &body, 404);
    }
    let response = client().put(server.url("/v1/runs")).send().await.unwrap();
    let (status, headers) = (response.status().as_u16(), response.headers().clone());
    let body: Value = response.json().await.unwrap();
    assert_problem(status, &headers, &body, 405);
}

#[tokio::test]
async fn artifact_names_outside_the_fixed_list_never_reach_the_disk() {
    let server = Server::start(&[], &[]);
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    let id = run["id"].as_str().unwrap();
    for name in ["..%2F..%2Fseesay.db", "seesay.db", "safety_map.png", "%2Fetc%2Fpasswd"] {
        let response = client()
            .get(server.url(&format!("/v1/runs/{id}/artifacts/{name}")))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 404, "{name}");
        let body: Value = response.json().await.unwrap();
        assert!(body["detail"].as_str().unwrap().contains("safety_map"), "{body}");
    }
}

#[tokio::test]
async fn wait_out_of_range_is_400() {
    let server = Server::start(&[], &[]);
    let (status, headers, body) =
        post_batch(&server, "?wait=121", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_problem(status, &headers, &body, 400);
}

#[tokio::test]
async fn retention_deletes_finished_runs_past_their_age() {
    let server = Server::start(&["--retention", "1s"], &[]);
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    let id = run["id"].as_str().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    // The row goes first, then the files.
    let folder = server.data_dir.join("runs").join(id);
    while get_json(&server, &format!("/v1/runs/{id}")).await.0 != 404 || folder.exists() {
        assert!(std::time::Instant::now() < deadline, "run {id} outlived its retention");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test]
async fn an_answer_says_what_it_looked_with_and_never_calls_the_unchecked_safe() {
    let server = Server::start(&[], &[]);
    // A frame and nothing else: no depth, no detector.
    let parts = vec![Part::png("frame", frame_png(64, 48, 0))];
    let (status, _, run) = post_batch(&server, "?wait=60", &parts, None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
    let result = &run["result"];
    assert_eq!(result["zones"], json!([]), "{result}");
    assert_eq!(result["candidates"], json!([]));
    assert_eq!(result["pad"]["safe"], Value::Null);
    assert_eq!(result["unsafe_fraction"], Value::Null);
    let codes: Vec<&str> = result["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["code"].as_str().unwrap())
        .collect();
    assert!(codes.contains(&"nothing_checked"), "{codes:?}");

    // Depth but no detector, and a preference without a VLM.
    let options = json!({"method": "gradient", "radius_px": 6, "preference": "close to the garage door"});
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
    let result = &run["result"];
    assert_eq!(
        result["coverage"]["geometry"],
        json!({"checked": true, "elevation": false, "depth": "client"})
    );
    assert_eq!(result["coverage"]["semantic"]["checked"], false);
    let warnings = result["warnings"].to_string();
    assert!(
        warnings.contains("semantic_unchecked") && warnings.contains("people"),
        "{warnings}"
    );
    assert!(
        warnings.contains("preference_ignored") && warnings.contains("garage door"),
        "{warnings}"
    );

    // The configuration says the same before any run.
    let (_, ready) = get_json(&server, "/readyz").await;
    let unseen = ready["coverage"]["unseen"].to_string();
    assert!(unseen.contains("people") && unseen.contains("preference"), "{ready}");
}

#[tokio::test]
async fn a_run_below_the_coverage_it_requires_answers_no_zone_and_no_pad_verdict() {
    let server = Server::start(&[], &[]);
    // Depth and a pad the client knows, but no detector: semantic hazards are not looked for.
    let looked_with_depth =
        |require: Value| json!({"method": "gradient", "radius_px": 6, "pad_bbox": [4, 4, 10, 10], "require": require});
    let (status, _, run) = post_batch(
        &server,
        "?wait=60",
        &batch_parts(1, 64, 48, &looked_with_depth(json!(["semantic"]))),
        None,
    )
    .await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
    assert_eq!(run["options"]["require"], json!(["semantic"]));
    let result = &run["result"];
    assert_eq!(
        (&result["zones"], &result["candidates"]),
        (&json!([]), &json!([])),
        "{result}"
    );
    assert_eq!(
        (&result["pad"]["safe"], &result["pad"]["source"]),
        (&Value::Null, &json!("unknown")),
        "{result}"
    );
    let below: Vec<&Value> = result["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["code"] == "coverage_below_required")
        .collect();
    assert_eq!(below.len(), 1, "{result}");
    assert!(below[0]["message"].as_str().unwrap().contains("semantic"), "{below:?}");
    assert_eq!(result["coverage"]["motion"], false);

    // Depth and motion were required and looked with: zones, and the pad judged.
    let mut options = looked_with_depth(json!(["depth", "motion"]));
    options["motion"] = json!({"enabled": true, "frames": 3});
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(3, 64, 48, &options), None).await;
    let result = &run["result"];
    assert_eq!(result["coverage"]["motion"], true, "{result}");
    assert!(!result["zones"].as_array().unwrap().is_empty(), "{result}");
    assert_eq!(result["pad"]["source"], "geometry", "{result}");
    assert!(
        !result["warnings"].to_string().contains("coverage_below_required"),
        "{result}"
    );
}

#[tokio::test]
async fn a_require_of_unknown_kinds_or_not_a_list_is_422_naming_it() {
    let server = Server::start(&[], &[]);
    for (require, words) in [
        // The known kinds are listed.
        (json!(["colour"]), &["require", "colour", "depth", "motion"][..]),
        (json!("depth"), &["require", "sequence"]),
        (json!([1]), &["require", "integer"]),
        (json!(["vlm", "vlm"]), &["require", "twice"]),
    ] {
        let parts = batch_parts(1, 64, 48, &json!({ "require": require }));
        let (status, headers, body) = post_batch(&server, "", &parts, None).await;
        assert_problem(status, &headers, &body, 422);
        let detail = body["detail"].as_str().unwrap();
        assert!(words.iter().all(|w| detail.contains(w)), "{require}: {detail}");
    }
}

#[tokio::test]
async fn a_null_options_part_means_the_defaults_as_in_a_json_batch() {
    let server = Server::start(&[], &[]);
    let mut parts = batch_parts(1, 64, 48, &gradient_options());
    *parts.last_mut().unwrap() = Part::json("options", &Value::Null);
    let (status, _, run) = post_batch(&server, "?wait=60", &parts, None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["options"]["eta"], 0.95, "{run}");
}
