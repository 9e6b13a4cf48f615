//! Pictures on demand: a run stores what its pictures are made of, a picture is
//! drawn when first fetched and kept, answers are tagged and immutable, a
//! conditional GET is 304, and `--eager-artifacts` draws chosen ones at the end.

mod service_support;

use std::path::Path;
use std::time::{Duration, Instant};

use service_support::*;

async fn finished_run(server: &Server) -> String {
    let (status, _, run) = post_batch(server, "?wait=60", &batch_parts(5, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded", "{run}");
    run["id"].as_str().unwrap().to_string()
}

fn picture_file(server: &Server, id: &str, name: &str) -> std::path::PathBuf {
    server.data_dir.join("runs").join(id).join(format!("{name}.png"))
}

/// Waits for a file the service writes after answering.
fn appears(path: &Path) -> bool {
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(10) {
        if path.exists() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[tokio::test]
async fn a_picture_is_drawn_when_first_fetched_then_kept_tagged_and_immutable() {
    let server = Server::start(&[], &[]);
    let id = finished_run(&server).await;
    let (_, run) = get_json(&server, &format!("/v1/runs/{id}")).await;
    let names: Vec<&str> = run["result"]["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"overlay") && names.contains(&"ranked_overlay"),
        "{names:?}"
    );
    // Only the masks were drawn by the run; the rest waits for a client.
    assert!(picture_file(&server, &id, "safety_map").exists());
    assert!(!picture_file(&server, &id, "overlay").exists());
    assert!(!picture_file(&server, &id, "candidates_overlay").exists());

    let url = server.url(&format!("/v1/runs/{id}/artifacts/overlay"));
    let first = client().get(&url).send().await.unwrap();
    assert_eq!(first.status(), 200);
    let headers = first.headers().clone();
    assert_eq!(headers["content-type"], "image/png");
    assert!(
        headers["cache-control"].to_str().unwrap().contains("immutable"),
        "{headers:?}"
    );
    let etag = headers["etag"].to_str().unwrap().to_string();
    let png = first.bytes().await.unwrap();
    let picture = image::load_from_memory(&png).unwrap();
    assert_eq!((picture.width(), picture.height()), (64, 48));
    assert!(
        appears(&picture_file(&server, &id, "overlay")),
        "a drawn picture is kept"
    );

    let again = client().get(&url).send().await.unwrap();
    assert_eq!(again.headers()["etag"].to_str().unwrap(), etag);
    assert_eq!(again.bytes().await.unwrap(), png, "the kept picture is the one drawn");

    let unchanged = client().get(&url).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(unchanged.status(), 304);
    assert_eq!(unchanged.headers()["etag"].to_str().unwrap(), etag);
    assert!(unchanged.bytes().await.unwrap().is_empty());
    let other = client()
        .get(&url)
        .header("if-none-match", "\"someone-else\"")
        .send()
        .await
        .unwrap();
    assert_eq!(other.status(), 200, "another tag is not this picture");

    // Every listed picture can be fetched, and a picture the run does not have is a 404.
    for name in &names {
        let response = client()
            .get(server.url(&format!("/v1/runs/{id}/artifacts/{name}")))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200, "{name}");
    }
    let missing = client()
        .get(server.url(&format!("/v1/runs/{id}/artifacts/detector_mask")))
        .send()
        .await
        .unwrap();
    assert_eq!(missing.status(), 404);
}

#[tokio::test]
async fn eager_pictures_are_drawn_at_the_runs_end() {
    let server = Server::start(&["--eager-artifacts", "overlay,ranked_overlay"], &[]);
    let id = finished_run(&server).await;
    assert!(picture_file(&server, &id, "overlay").exists());
    assert!(picture_file(&server, &id, "ranked_overlay").exists());
    assert!(!picture_file(&server, &id, "candidates_overlay").exists());
}

#[tokio::test]
async fn a_run_that_reads_only_depth_leaves_the_frame_to_its_pictures() {
    let server = Server::start(&[], &[]);
    // The decision frame's header is sound and its pixel data cut short: a gradient run
    // with posted depth never decodes it, so it is accepted and runs.
    let mut parts = batch_parts(5, 64, 48, &gradient_options());
    let whole = frame_png(64, 48, 4);
    parts[4] = Part::png("frame", whole[..whole.len() * 2 / 3].to_vec());
    let (status, _, run) = post_batch(&server, "?wait=60", &parts, None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded", "{run}");
    let id = run["id"].as_str().unwrap();
    let fetch = |name: &str| {
        client()
            .get(server.url(&format!("/v1/runs/{id}/artifacts/{name}")))
            .send()
    };
    assert_eq!(fetch("safety_map").await.unwrap().status(), 200);
    assert_eq!(
        fetch("depth").await.unwrap().status(),
        200,
        "the depth view needs no frame"
    );
    // A picture over the frame says the posted frame is broken: the client's data, not a 500.
    let overlay = fetch("overlay").await.unwrap();
    assert_eq!(overlay.status(), 422);
    let problem: serde_json::Value = overlay.json().await.unwrap();
    assert_eq!(problem["type"], "urn:seesay:problem:undecodable-input", "{problem}");
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("the posted decision frame"),
        "{problem}"
    );
}

#[test]
fn an_unknown_eager_picture_is_refused_at_start() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["serve", "--bind", "127.0.0.1:0", "--eager-artifacts", "overlay,sketch"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("\"sketch\" is not a picture"), "{stderr}");
}
