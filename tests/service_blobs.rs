//! `--blob-store s3://bucket/prefix`: the posted images and the pictures in an object
//! store, against a real S3-compatible server (moto's, from `tests/fetch-moto`; these
//! tests are skipped without it unless `SEESAY_REQUIRE_S3=1`).

mod service_support;

use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use service_support::*;

/// An S3-compatible server on a free port, stopped when dropped.
struct S3 {
    child: Child,
    endpoint: String,
}

impl S3 {
    /// None when moto is not installed and not required.
    fn start() -> Option<S3> {
        let Ok(server) = std::env::var("SEESAY_MOTO_SERVER") else {
            assert!(
                std::env::var("SEESAY_REQUIRE_S3").is_err(),
                "SEESAY_REQUIRE_S3 is set but SEESAY_MOTO_SERVER is not (bash tests/fetch-moto)"
            );
            eprintln!("skipped: no S3-compatible server (SEESAY_MOTO_SERVER; bash tests/fetch-moto)");
            return None;
        };
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(server)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("moto_server starts");
        let endpoint = format!("http://127.0.0.1:{port}");
        let started = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "moto_server did not listen"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Some(S3 { child, endpoint })
    }

    async fn create_bucket(&self, bucket: &str) {
        let response = client()
            .put(format!("{}/{bucket}", self.endpoint))
            .send()
            .await
            .unwrap();
        assert!(response.status().is_success(), "{}", response.status());
    }

    /// The keys below `prefix` in `bucket` (ListObjectsV2).
    async fn keys(&self, bucket: &str, prefix: &str) -> Vec<String> {
        let url = format!("{}/{bucket}?list-type=2&prefix={prefix}", self.endpoint);
        let text = client().get(url).send().await.unwrap().text().await.unwrap();
        text.split("<Key>")
            .skip(1)
            .filter_map(|rest| rest.split("</Key>").next())
            .map(str::to_string)
            .collect()
    }

    fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_ACCESS_KEY_ID", "seesay-test".into()),
            ("AWS_SECRET_ACCESS_KEY", "seesay-test-secret".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[tokio::test]
async fn images_and_pictures_live_in_the_object_store_and_outlive_a_restart() {
    let Some(s3) = S3::start() else { return };
    s3.create_bucket("fleet").await;
    let env = s3.env();
    let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let data = tempfile::tempdir().unwrap();
    let args = ["--blob-store", "s3://fleet/seesay"];
    let mut server = Server::start_in(data.path(), &args, &env);

    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(3, 64, 48, &gradient_options()), None).await;
    assert_eq!(status, 200, "{run}");
    assert_eq!(run["status"], "succeeded", "{run}");
    let id = run["id"].as_str().unwrap().to_string();
    let keys = s3.keys("fleet", &format!("seesay/runs/{id}/")).await;
    for key in ["inputs/frame-2", "inputs/depth-2", "safety_map.png", "pictures.json"] {
        assert!(
            keys.contains(&format!("seesay/runs/{id}/{key}")),
            "{key} not in {keys:?}"
        );
    }
    assert!(
        !keys.iter().any(|k| k.ends_with("inputs/frame-0")),
        "a context frame the method never reads is not kept: {keys:?}"
    );
    assert!(
        !data.path().join("runs").join(&id).exists(),
        "nothing of the run in the data folder"
    );

    // A picture drawn on demand reads the frame from the store and is kept there.
    let overlay = client()
        .get(server.url(&format!("/v1/runs/{id}/artifacts/overlay")))
        .send()
        .await
        .unwrap();
    assert_eq!(overlay.status(), 200);
    let png = overlay.bytes().await.unwrap();
    assert_eq!(image::load_from_memory(&png).unwrap().width(), 64);
    let kept = format!("seesay/runs/{id}/overlay.png");
    let started = Instant::now();
    while !s3.keys("fleet", &kept).await.contains(&kept) {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the drawn picture was not kept"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // Another process on the same data: the run and its pictures are all there.
    server.kill();
    let server = Server::start_in(data.path(), &args, &env);
    let (status, again) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert_eq!((status, &again["status"]), (200, &serde_json::json!("succeeded")));
    let overlay = client()
        .get(server.url(&format!("/v1/runs/{id}/artifacts/overlay")))
        .send()
        .await
        .unwrap();
    assert_eq!(overlay.bytes().await.unwrap(), png, "the kept picture");

    // Deleting the run removes its objects.
    assert_eq!(delete_status(&server, &format!("/v1/runs/{id}")).await, 204);
    assert!(s3.keys("fleet", &format!("seesay/runs/{id}/")).await.is_empty());
}

#[tokio::test]
async fn an_object_store_that_is_gone_is_a_503_and_nothing_is_stored() {
    let Some(mut s3) = S3::start() else { return };
    s3.create_bucket("fleet").await;
    let env = s3.env();
    let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let server = Server::start(&["--blob-store", "s3://fleet"], &env);
    let _ = s3.child.kill();
    let _ = s3.child.wait();
    let (status, headers, body) = post_batch(&server, "", &batch_parts(1, 64, 48, &gradient_options()), None).await;
    assert_problem(status, &headers, &body, 503);
    let (_, runs) = get_json(&server, "/v1/runs").await;
    assert_eq!(runs["runs"].as_array().unwrap().len(), 0, "{runs}");
}

#[test]
fn a_blob_store_url_it_cannot_use_is_refused_at_start() {
    let data = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["serve", "--bind", "127.0.0.1:0", "--blob-store", "gs://bucket/x"])
        .arg("--data-dir")
        .arg(data.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("gs:// is not supported"), "{stderr}");
}
