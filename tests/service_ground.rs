//! Runs with a camera over HTTP: heights above the ground, zones in metres,
//! the pad on the ground, the height map picture, and a bad camera refused by key.

mod service_support;

use seesay::eval::synth::{generate_batch, SyntheticBatch};
use seesay::pipeline::camera::{Camera, GroundPoint};
use seesay::pipeline::candidates::circle_safe_ratio;
use seesay::pipeline::ground_candidates::ground_disk_safe_ratio;
use seesay::pipeline::options::DepthConvention;
use seesay::pipeline::Mask;
use serde_json::{json, Value};
use service_support::*;

const W: usize = 640;
const H: usize = 360;

fn truth(batch: &SyntheticBatch) -> Mask {
    Mask::from_vec(W, H, batch.gt_unsafe.as_raw().clone())
}

#[tokio::test]
async fn a_run_with_a_camera_answers_in_metres_on_the_ground() {
    let server = Server::start(&[], &[]);
    let batch = generate_batch(21, 4, W, H, 2, DepthConvention::LargerIsFarther);
    let camera = batch.scene.camera.clone();
    let options = json!({
        "camera": camera,
        "depth_convention": "larger-is-farther",
        "drop_radius_m": 0.4,
        "pad_bbox": batch.scene.pad_bbox,
        "top_n": 5,
    });
    let (status, _, run) = post_batch(&server, "?wait=60", &synthetic_parts(&batch, &options), None).await;
    assert_eq!(status, 200, "{run}");
    let result = &run["result"];
    assert_eq!(result["method"], "geometry", "the default without backends");
    assert_eq!(result["ground_fit"]["fitted"], true, "{}", result["ground_fit"]);
    assert_eq!(result["coverage"]["geometry"]["elevation"], true);
    assert_eq!(result["drop_radius_m"], 0.4);

    let model = camera.model(W, H);
    let zones = result["zones"].as_array().unwrap();
    assert!(!zones.is_empty(), "{result}");
    let truth = truth(&batch);
    let mut truly_safe = 0;
    for zone in zones {
        let g = &zone["ground"];
        let (cx, cy) = (zone["cx"].as_f64().unwrap(), zone["cy"].as_f64().unwrap());
        let below = model.ground_point(cx, cy).unwrap();
        let (right, forward) = (g["right_m"].as_f64().unwrap(), g["forward_m"].as_f64().unwrap());
        assert!(
            (below.right_m - right).hypot(below.forward_m - forward) < 0.02,
            "the zone's centre is where its pixel's ray meets the ground: {zone}"
        );
        assert_eq!(g["radius_m"], 0.4);
        assert!(
            g["pad_distance_m"].as_f64().is_some() && g["clearance_m"].as_f64().is_some(),
            "{g}"
        );
        let centre = GroundPoint {
            right_m: right,
            forward_m: forward,
        };
        let ratio = ground_disk_safe_ratio(&truth, &model, centre, 0.4).unwrap();
        truly_safe += usize::from(ratio >= 0.95);
    }
    assert!(
        truly_safe as f64 >= 0.9 * zones.len() as f64,
        "{truly_safe} of {} zones truly safe",
        zones.len()
    );
    let pad = &result["pad"]["ground"];
    let size = pad["size_m"].as_f64().unwrap();
    assert!((0.6..1.4).contains(&size), "the synthetic pad is 0.8-1.2 m wide: {pad}");
    assert_eq!(result["pad"]["safe"], batch.scene.pad_safe, "{}", result["pad"]);

    let names: Vec<&str> = result["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"height_map"), "{names:?}");
    let id = run["id"].as_str().unwrap();
    let picture = client()
        .get(format!("{}/v1/runs/{id}/artifacts/height_map", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(picture.status(), 200);
    let bytes = picture.bytes().await.unwrap();
    let image = image::load_from_memory(&bytes).unwrap();
    assert_eq!((image.width() as usize, image.height() as usize), (W, H));
}

#[tokio::test]
async fn an_unsafe_pad_is_unsafe_in_the_final_map_and_no_zone_overlaps_it() {
    let server = Server::start(&[], &[]);
    // The first scene of seed 7 whose pad is occupied (a person or a ball on it).
    let batch = (0..40)
        .map(|i| generate_batch(7, i, W, H, 2, DepthConvention::LargerIsNearer))
        .find(|b| !b.scene.pad_safe)
        .expect("some scene has an occupied pad");
    let options = json!({"camera": batch.scene.camera, "pad_bbox": batch.scene.pad_bbox, "top_n": 10});
    let (status, _, run) = post_batch(&server, "?wait=60", &synthetic_parts(&batch, &options), None).await;
    assert_eq!(status, 200, "{run}");
    let result = &run["result"];
    assert_eq!(result["pad"]["safe"], false, "{}", result["pad"]);
    let [x, y, w, h] = batch.scene.pad_bbox;
    let mut pad = Mask::empty(W, H);
    pad.fill_box(x, y, x + w, y + h);
    for zone in result["zones"].as_array().unwrap() {
        let (cx, cy, r) = (
            zone["cx"].as_f64().unwrap(),
            zone["cy"].as_f64().unwrap(),
            zone["r"].as_f64().unwrap(),
        );
        let on_pad = 1.0 - circle_safe_ratio(&pad, cx, cy, r).unwrap();
        assert!(on_pad < 0.05, "zone {zone} lies on the unsafe pad");
    }
}

#[tokio::test]
async fn without_a_camera_the_run_says_what_to_send_and_a_bad_camera_is_refused_by_key() {
    let server = Server::start(&[], &[]);
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &json!({})), None).await;
    assert_eq!(status, 200, "{run}");
    let warnings = run["result"]["warnings"].to_string();
    assert!(
        warnings.contains("no_camera") && warnings.contains("pitch_deg"),
        "{warnings}"
    );
    assert_eq!(run["result"]["ground_fit"], Value::Null);

    for (camera, key) in [
        (
            json!({"altitude_m": 4, "pitch_deg": 120, "hfov_deg": 80}),
            "camera.pitch_deg",
        ),
        (json!({"altitude_m": 4, "pitch_deg": 60}), "hfov_deg or focal_px"),
        (
            json!({"altitude_m": 4, "pitch_deg": 60, "hfov_deg": 80, "zoom": 2}),
            "zoom",
        ),
    ] {
        let (status, headers, body) =
            post_batch(&server, "", &batch_parts(1, 64, 48, &json!({ "camera": camera })), None).await;
        assert_problem(status, &headers, &body, 422);
        assert!(body["detail"].as_str().unwrap().contains(key), "{body}");
    }
    let camera: Camera = serde_json::from_value(json!({"altitude_m": 4, "pitch_deg": 60, "hfov_deg": 80})).unwrap();
    assert!(camera.check().is_ok());
}
