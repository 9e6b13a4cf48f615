//! The service in this test's own process: `App` built from the same flags as
//! `seesay serve`, served on a listener the test binds, stopped by a future the
//! test resolves. (The binary-level tests cover signals, restarts and kills.)

mod service_support;

use std::time::Duration;

use clap::Parser;
use seesay::config::{Cli, Command};
use seesay::http::App;
use serde_json::json;
use service_support::{batch_parts, multipart};

#[tokio::test]
async fn the_app_serves_a_run_on_a_given_listener_and_stops_when_told() {
    let data = tempfile::tempdir().unwrap();
    let cli = Cli::try_parse_from(
        ["seesay", "serve", "--workers", "1", "--data-dir"]
            .map(String::from)
            .into_iter()
            .chain([data.path().display().to_string()]),
    )
    .unwrap();
    let Command::Serve(args) = cli.command else {
        panic!("serve parses as serve")
    };
    let app = App::build(&args).await.unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = tokio::spawn(app.serve(listener, async move {
        let _ = stopped.await;
    }));

    let (content_type, body) = multipart(&batch_parts(2, 64, 48, &json!({"method": "gradient", "radius_px": 6})));
    let response = reqwest::Client::new()
        .post(format!("{base}/v1/runs?wait=30"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let run: serde_json::Value = response.json().await.unwrap();
    assert_eq!(run["status"], "succeeded", "{run}");
    assert!(data.path().join("seesay.db").exists());

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(30), served)
        .await
        .expect("the app stops once told")
        .unwrap()
        .unwrap();
    assert!(
        reqwest::get(format!("{base}/healthz")).await.is_err(),
        "nothing listens any more"
    );
}
