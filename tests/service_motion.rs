//! Motion within a batch over HTTP: a walker heading for the pad makes the pad unsafe
//! with `pad.source` `motion`, and `result.motion` says where it is going; a still batch
//! has no track; on the defaults, motion runs for the methods beyond the paper, and the
//! paper's baselines judge each frame on its own, exactly as they did before.

mod service_support;

use image::{ImageBuffer, Luma, Rgb, RgbImage};
use serde_json::{json, Value};
use service_support::*;

const SIZE: (u32, u32) = (240, 160);

/// A lawn-like frame with a red walker whose top left corner is at `x`.
fn frame(walker_x: Option<u32>) -> Vec<u8> {
    let (w, h) = SIZE;
    let image: RgbImage = ImageBuffer::from_fn(w, h, |x, y| {
        if let Some(wx) = walker_x {
            if (wx..wx + 16).contains(&x) && (60..90).contains(&y) {
                return Rgb([220, 30, 40]);
            }
        }
        let g = 120.0 + 30.0 * (x as f64 / 11.0).sin() * (y as f64 / 15.0).cos();
        Rgb([(g * 0.5) as u8, g as u8, (g * 0.4) as u8])
    });
    encode(image::DynamicImage::ImageRgb8(image))
}

/// Flat ground: the same depth everywhere.
fn flat_depth() -> Vec<u8> {
    let image: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_pixel(SIZE.0, SIZE.1, Luma([20_000]));
    encode(image::DynamicImage::ImageLuma16(image))
}

fn encode(image: image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// The finished run of a batch whose walker stands at each of `walker` (None: nobody).
async fn post(server: &Server, walker: &[Option<u32>], options: Value) -> Value {
    let mut parts: Vec<Part> = walker.iter().map(|x| Part::png("frame", frame(*x))).collect();
    parts.extend(walker.iter().map(|_| Part::png("depth", flat_depth())));
    parts.push(Part::json("options", &options));
    let (status, _, run) = post_batch(server, "?wait=30", &parts, None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded", "{run}");
    run
}

async fn run(server: &Server, walker: [Option<u32>; 3], options: Value) -> Value {
    post(server, &walker, options).await["result"].clone()
}

/// A result without what differs from one run of a batch to the next: its timings and
/// the run's id in its pictures' addresses (their names stay).
fn without_timings(result: &Value) -> Value {
    let mut result = result.clone();
    let object = result.as_object_mut().unwrap();
    object.remove("timings_ms");
    let artifacts = object.remove("artifacts").unwrap();
    let names: Vec<Value> = artifacts
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].clone())
        .collect();
    object.insert("artifact_names".into(), Value::Array(names));
    result
}

/// Where the run's picture `name` is fetched, if the run has it.
fn artifact_url(result: &Value, name: &str) -> Option<String> {
    result["artifacts"]
        .as_array()?
        .iter()
        .find(|a| a["name"] == name)
        .map(|a| a["url"].as_str().unwrap().to_string())
}

#[tokio::test]
async fn a_walker_heading_for_the_pad_makes_it_unsafe_by_motion() {
    let server = Server::start(&[], &[]);
    // 20 px a second to the right; the pad is 60 px ahead of where the walker is now.
    let paper_options = json!({"method": "gradient", "radius_px": 10, "pad_bbox": [130, 60, 30, 30]});
    let mut options = paper_options.clone();
    options["motion"] = json!({"enabled": true});
    let result = run(&server, [Some(30), Some(50), Some(70)], options.clone()).await;
    let motion = &result["motion"];
    assert_eq!(motion["frames"], 3, "{motion}");
    let tracks = motion["tracks"].as_array().unwrap();
    assert_eq!(tracks.len(), 1, "{motion}");
    let track = &tracks[0];
    assert!(
        (track["velocity_px_s"][0].as_f64().unwrap() - 20.0).abs() <= 4.0,
        "{track}"
    );
    assert_eq!(track["reaches_pad"], true, "{track}");
    assert_eq!(result["pad"]["source"], "motion", "{}", result["pad"]);
    assert_eq!(result["pad"]["safe"], false);
    assert!(result["timings_ms"]["motion"].as_f64().is_some());
    // The `motion` picture draws the track on the decision frame, in the track's colour.
    let url = artifact_url(&result, "motion").expect("a run that looked for motion has its picture");
    let picture = client().get(server.url(&url)).send().await.unwrap();
    assert_eq!(picture.status(), 200);
    let picture = image::load_from_memory(&picture.bytes().await.unwrap())
        .unwrap()
        .to_rgb8();
    assert_eq!(picture.dimensions(), SIZE);
    assert!(
        picture.pixels().any(|p| *p == seesay::pipeline::render::TRACK_COLOUR),
        "the track is drawn"
    );

    // The same batch on the defaults (no motion): the pad is free now, and nothing says
    // otherwise.
    let paper = run(&server, [Some(30), Some(50), Some(70)], paper_options).await;
    assert!(paper.get("motion").is_none(), "{paper}");
    assert_eq!(artifact_url(&paper, "motion"), None, "no motion, no picture of it");
    assert_eq!(paper["pad"]["source"], "geometry");
    assert_eq!(paper["pad"]["safe"], true);

    // Nobody walking: motion looked and found nothing.
    let still = run(&server, [None, None, None], options).await;
    assert_eq!(still["motion"]["tracks"], json!([]), "{}", still["motion"]);
    assert_eq!(still["pad"]["safe"], true);
}

#[tokio::test]
async fn on_the_defaults_a_walker_onto_the_pad_makes_it_unsafe_beyond_the_paper_only() {
    let server = Server::start(&[], &[]);
    // Five frames, no motion key: the walker goes 20 px a second to the right and is
    // 44 px short of the pad's box in the decision frame.
    let walker = [Some(10), Some(30), Some(50), Some(70), Some(90)];
    let options = |method: &str| json!({"method": method, "radius_px": 10, "pad_bbox": [150, 60, 30, 30]});
    let geometry = post(&server, &walker, options("geometry")).await;
    assert_eq!(
        geometry["options"]["motion"]["enabled"], true,
        "the effective options say so"
    );
    let result = &geometry["result"];
    assert_eq!(result["motion"]["frames"], 5, "{}", result["motion"]);
    let tracks = result["motion"]["tracks"].as_array().unwrap();
    assert_eq!(tracks.len(), 1, "{}", result["motion"]);
    assert_eq!(tracks[0]["reaches_pad"], true, "{}", tracks[0]);
    assert_eq!(result["pad"]["safe"], false, "{}", result["pad"]);
    assert_eq!(result["pad"]["source"], "motion");

    // The paper's baseline on the same batch: no motion looked for, and its result is
    // the one it gave when motion was off by default.
    let paper = post(&server, &walker, options("gradient")).await;
    assert_eq!(paper["options"]["motion"]["enabled"], false);
    let mut asked_off = options("gradient");
    asked_off["motion"] = json!({"enabled": false});
    let before = post(&server, &walker, asked_off).await;
    assert!(paper["result"].get("motion").is_none(), "{}", paper["result"]);
    assert_eq!(paper["result"]["pad"]["safe"], true);
    assert_eq!(without_timings(&paper["result"]), without_timings(&before["result"]));
    assert_eq!(paper["options"], before["options"]);

    // Asked for, a baseline looks for motion too; asked not to, geometry does not.
    let mut asked_on = options("gradient");
    asked_on["motion"] = json!({"enabled": true});
    let baseline_with_motion = post(&server, &walker, asked_on).await;
    assert_eq!(baseline_with_motion["result"]["pad"]["source"], "motion");
    let mut geometry_off = options("geometry");
    geometry_off["motion"] = json!({"enabled": false});
    let still = post(&server, &walker, geometry_off).await;
    assert!(still["result"].get("motion").is_none());
    assert_eq!(still["result"]["pad"]["safe"], true);
}

#[tokio::test]
async fn motion_options_out_of_range_are_refused_by_name() {
    let server = Server::start(&[], &[]);
    let parts = batch_parts(2, 64, 48, &json!({"method": "gradient", "motion": {"frames": 40}}));
    let (status, headers, body) = post_batch(&server, "", &parts, None).await;
    assert_problem(status, &headers, &body, 422);
    assert!(body["detail"].as_str().unwrap().contains("motion.frames"), "{body}");
}
