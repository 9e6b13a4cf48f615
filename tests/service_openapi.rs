//! The committed OpenAPI document is the one the code generates, and the server serves it.

mod service_support;

use service_support::*;

#[test]
fn the_committed_openapi_document_matches_the_code() {
    let committed = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json")).unwrap();
    assert!(
        committed.trim() == seesay::http::openapi_json().trim(),
        "openapi/openapi.json is stale: run `cargo run -- openapi > openapi/openapi.json`"
    );
}

#[tokio::test]
async fn the_server_serves_its_document_and_the_interactive_docs() {
    let server = Server::start(&[], &[]);
    let (status, served) = get_json(&server, "/openapi.json").await;
    assert_eq!(status, 200);
    let generated: serde_json::Value = serde_json::from_str(&seesay::http::openapi_json()).unwrap();
    assert_eq!(served, generated);
    for path in [
        "/v1/runs",
        "/v1/runs/{id}",
        "/v1/runs/{id}/artifacts/{name}",
        "/v1/runs/{id}/events",
        "/v1/events",
    ] {
        assert!(served["paths"][path].is_object(), "{path} is documented");
    }
    let docs = client().get(server.url("/docs/")).send().await.unwrap();
    assert_eq!(docs.status(), 200);
    assert!(docs.text().await.unwrap().contains("swagger"));
}

#[tokio::test]
async fn readiness_lists_the_backends_and_metrics_are_prometheus_text() {
    let server = Server::start(&["--workers", "2"], &[]);
    let (status, ready) = get_json(&server, "/readyz").await;
    assert_eq!(status, 200, "{ready}");
    assert_eq!(ready["database"], "ok");
    assert_eq!(ready["workers"], 2);
    assert_eq!(ready["backends"]["vlm"], serde_json::Value::Null);
    assert_eq!(ready["default_method"], "geometry");
    let (status, health) = get_json(&server, "/healthz").await;
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(run["status"], "succeeded", "{run}");
    let metrics = metrics_text(&server).await;
    for name in [
        "seesay_http_requests_total",
        "seesay_runs_finished_total",
        "seesay_stage_duration_seconds",
        "seesay_queue_depth",
    ] {
        assert!(metrics.contains(name), "{name} in\n{metrics}");
    }
}

/// Every numeric bound the document gives an option is the one the options parser
/// enforces: the bound itself is taken, a step beyond it is refused.
#[test]
fn the_documented_option_bounds_are_the_enforced_ones() {
    let checked = each_bound(
        &[
            ("RunOptions", None),
            ("GradientParams", Some("gradient")),
            ("ElevationParams", Some("elevation")),
            ("MotionParams", Some("motion")),
        ],
        |options| seesay::pipeline::options::RunOptions::from_json(&options.to_string()).map(|_| ()),
    );
    assert!(checked >= 30, "only {checked} bounds were checked");
}

#[test]
fn the_documented_session_setting_bounds_are_the_enforced_ones() {
    let checked = each_bound(
        &[
            ("CreateSession", None),
            ("Hysteresis", Some("hysteresis")),
            ("EvidenceParams", Some("evidence")),
        ],
        |settings| {
            serde_json::from_value::<seesay::session::SessionSettings>(settings)
                .map_err(|e| e.to_string())
                .and_then(|settings| settings.check())
        },
    );
    assert!(checked >= 10, "only {checked} bounds were checked");
}

#[test]
fn the_documented_camera_bounds_are_the_enforced_ones() {
    use serde_json::{json, Value};
    let camera = |fields: Value, position: Option<Value>| {
        let mut camera = json!({"altitude_m": 4, "pitch_deg": 60, "hfov_deg": 80});
        if fields.get("focal_px").is_some() {
            camera.as_object_mut().unwrap().remove("hfov_deg"); // one of the two
        }
        for (key, value) in fields.as_object().unwrap() {
            camera[key] = value.clone();
        }
        if let Some(position) = position {
            camera["position"] = position;
        }
        seesay::pipeline::options::RunOptions::from_json(&json!({ "camera": camera }).to_string()).map(|_| ())
    };
    let checked = each_bound(&[("Camera", None)], |fields| camera(fields, None));
    let checked_position = each_bound(&[("GeoPosition", None)], |fields| {
        let mut position = json!({"lat_deg": 0, "lon_deg": 0});
        for (key, value) in fields.as_object().unwrap() {
            position[key] = value.clone();
        }
        camera(json!({}), Some(position))
    });
    assert!(
        checked >= 10 && checked_position == 8,
        "only {checked} and {checked_position} bounds were checked"
    );
}

/// Tries each bound the document gives the properties of `schemas` (each set alone,
/// inside its nest), at the bound and one step past it, with `parse`: taken at the
/// bound, refused past it. Answers how many values were tried.
fn each_bound<E: std::fmt::Debug>(
    schemas: &[(&str, Option<&str>)],
    parse: impl Fn(serde_json::Value) -> Result<(), E>,
) -> usize {
    let document: serde_json::Value = serde_json::from_str(&seesay::http::openapi_json()).unwrap();
    let components = &document["components"]["schemas"];
    let mut checked = 0;
    for &(schema, nest) in schemas {
        let properties = components[schema]["properties"].as_object().unwrap();
        for (field, property) in properties {
            let bound = |key: &str| property[key].as_f64();
            let integer = property["type"] == "integer"
                || property["type"]
                    .as_array()
                    .is_some_and(|types| types.contains(&"integer".into()));
            // A step that an f32 field still tells from the bound.
            let step = |at: f64| if integer { 1.0 } else { 1e-4 * at.abs().max(1.0) };
            let mut cases = Vec::new();
            if let Some(min) = bound("minimum") {
                cases.push((min, true));
                cases.push((min - step(min), false));
            }
            if let Some(min) = bound("exclusiveMinimum") {
                cases.push((min + step(min), true));
                cases.push((min, false));
            }
            if let Some(max) = bound("maximum") {
                cases.push((max, true));
                cases.push((max + step(max), false));
            }
            if let Some(max) = bound("exclusiveMaximum") {
                cases.push((max - step(max), true));
                cases.push((max, false));
            }
            for (value, taken) in cases {
                if integer && value < 0.0 {
                    continue; // not a value of an unsigned field at all
                }
                let value = if integer {
                    serde_json::json!(value as i64)
                } else {
                    serde_json::json!(value)
                };
                let input = match nest {
                    Some(nest) => serde_json::json!({ nest: { field.as_str(): value } }),
                    None => serde_json::json!({ field.as_str(): value }),
                };
                let parsed = parse(input);
                assert_eq!(parsed.is_ok(), taken, "{schema}.{field} = {value}: {parsed:?}");
                checked += 1;
            }
        }
    }
    checked
}

/// A run's events as sent match the document's messages: each names its schema by
/// `type` through the discriminator, has every required field and none undocumented.
#[tokio::test]
async fn the_event_messages_sent_are_the_documented_ones() {
    use futures_util::StreamExt as _;
    let server = Server::start(&[], &[]);
    let (_, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_eq!(run["status"], "succeeded", "{run}");
    let id = run["id"].as_str().unwrap();
    let (mut socket, _) = tokio_tungstenite::connect_async(server.ws_url(&format!("/v1/runs/{id}/events")))
        .await
        .unwrap();
    let document: serde_json::Value = serde_json::from_str(&seesay::http::openapi_json()).unwrap();
    let schemas = &document["components"]["schemas"];
    let mut types = Vec::new();
    while let Some(Ok(message)) = socket.next().await {
        let tokio_tungstenite::tungstenite::Message::Text(text) = message else {
            continue;
        };
        let message: serde_json::Value = serde_json::from_str(&text).unwrap();
        let kind = message["type"].as_str().unwrap().to_string();
        let reference = schemas["EventMessage"]["discriminator"]["mapping"][&kind]
            .as_str()
            .unwrap_or_else(|| panic!("{kind} is not an EventMessage"));
        let schema = &schemas[reference.rsplit('/').next().unwrap()];
        assert_documented(&message, schema);
        if kind == "result" {
            assert_documented(&message["run"], &schemas["Run"]);
        }
        types.push(kind);
    }
    assert_eq!(types.first().map(String::as_str), Some("status"), "{types:?}");
    assert!(types.contains(&"stage".to_string()), "{types:?}");
    assert_eq!(types.last().map(String::as_str), Some("result"), "{types:?}");
}

/// `value` has every field `schema` requires and none it does not name.
fn assert_documented(value: &serde_json::Value, schema: &serde_json::Value) {
    let fields = value.as_object().unwrap();
    let properties = schema["properties"].as_object().unwrap();
    for field in fields.keys() {
        assert!(properties.contains_key(field), "{field} is not documented in {schema}");
    }
    for required in schema["required"].as_array().unwrap() {
        assert!(
            fields.contains_key(required.as_str().unwrap()),
            "{required} missing in {value}"
        );
    }
}

/// The documented text lengths are JSON Schema's, in characters: text of as many
/// two-byte characters as the bound is taken, one more is refused.
#[test]
fn the_documented_text_lengths_count_characters() {
    let document: serde_json::Value = serde_json::from_str(&seesay::http::openapi_json()).unwrap();
    let options = &document["components"]["schemas"]["RunOptions"]["properties"];
    let bound = |value: &serde_json::Value| value.as_u64().unwrap() as usize;
    let text = |n: usize| "é".repeat(n);
    let cases = [
        (bound(&options["preference"]["maxLength"]), "preference"),
        (bound(&options["prompts"]["items"]["maxLength"]), "prompt"),
        (bound(&options["labels"]["propertyNames"]["maxLength"]), "label key"),
        (
            bound(&options["labels"]["additionalProperties"]["maxLength"]),
            "label value",
        ),
    ];
    for (max, what) in cases {
        for (n, taken) in [(max, true), (max + 1, false)] {
            let input = match what {
                "preference" => serde_json::json!({ "preference": text(n) }),
                "prompt" => serde_json::json!({ "prompts": [text(n)] }),
                "label key" => serde_json::json!({ "labels": { text(n): "v" } }),
                _ => serde_json::json!({ "labels": { "k": text(n) } }),
            };
            let parsed = seesay::pipeline::options::RunOptions::from_json(&input.to_string());
            assert_eq!(parsed.is_ok(), taken, "{what} of {n} characters: {parsed:?}");
        }
    }
}
