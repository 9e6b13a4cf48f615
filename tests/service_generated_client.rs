//! A client generated from the API document by a standard generator
//! (openapi-python-client, from PyPI: `tests/fetch-openapi-python-client`) takes the
//! document without a warning and drives a real server: create, wait, get, list and
//! fetch a picture (`tests/generated_client/drive.py`). Skipped without
//! `SEESAY_OPENAPI_PYTHON_CLIENT` unless `SEESAY_REQUIRE_OPENAPI_PYTHON_CLIENT=1`.

mod service_support;

use std::path::{Path, PathBuf};
use std::process::Command;

use service_support::*;

const SCRIPTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/generated_client");

fn generator() -> Option<PathBuf> {
    let Ok(generator) = std::env::var("SEESAY_OPENAPI_PYTHON_CLIENT") else {
        assert!(
            std::env::var("SEESAY_REQUIRE_OPENAPI_PYTHON_CLIENT").is_err(),
            "SEESAY_REQUIRE_OPENAPI_PYTHON_CLIENT is set but SEESAY_OPENAPI_PYTHON_CLIENT is not \
             (bash tests/fetch-openapi-python-client)"
        );
        eprintln!(
            "skipped: no client generator (SEESAY_OPENAPI_PYTHON_CLIENT; bash tests/fetch-openapi-python-client)"
        );
        return None;
    };
    Some(PathBuf::from(generator))
}

#[tokio::test]
async fn a_generated_client_creates_waits_gets_lists_and_fetches_a_picture() {
    let Some(generator) = generator() else { return };
    let temp = tempfile::tempdir().unwrap();
    let document = temp.path().join("openapi.json");
    std::fs::write(&document, seesay::http::openapi_json()).unwrap();
    let client = temp.path().join("client");
    let generated = Command::new(&generator)
        .args(["generate", "--meta", "none", "--fail-on-warning"])
        .arg("--path")
        .arg(&document)
        .arg("--config")
        .arg(Path::new(SCRIPTS).join("config.yaml"))
        .arg("--output-path")
        .arg(client.join("seesay_client"))
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&generated.stdout),
        String::from_utf8_lossy(&generated.stderr)
    );
    assert!(generated.status.success(), "the generator failed:\n{said}");
    assert!(
        !said.to_lowercase().contains("warning"),
        "the generator warned:\n{said}"
    );

    let images = temp.path().join("images");
    std::fs::create_dir(&images).unwrap();
    for i in 0..2 {
        std::fs::write(images.join(format!("frame_{i}.png")), frame_png(64, 48, i)).unwrap();
        std::fs::write(images.join(format!("depth_{i}.png")), depth_png(64, 48)).unwrap();
    }
    let server = Server::start(&[], &[]);
    // The generator's environment has the generated client's dependencies (httpx, attrs).
    let python = generator.with_file_name("python");
    let base = server.base.clone();
    let drove = tokio::task::spawn_blocking(move || {
        Command::new(python)
            .arg(Path::new(SCRIPTS).join("drive.py"))
            .arg(base)
            .arg(&images)
            .env("PYTHONPATH", &client)
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        drove.status.success(),
        "the generated client failed:\n{}{}",
        String::from_utf8_lossy(&drove.stdout),
        String::from_utf8_lossy(&drove.stderr)
    );
    eprint!("{}", String::from_utf8_lossy(&drove.stdout));
}
