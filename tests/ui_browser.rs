//! `/ui` in a real browser: headless Chromium driven over WebDriver (Debian's
//! `chromium` and `chromium-driver`, `tests/browser`) against the real server with real
//! runs. The list fills live, a run opens with its picture and zones, a session shows its
//! decision, a key is asked for when keys are on. Screenshots go to
//! `target/tmp/ui-screenshots/` (the README's pictures are copies of them).
//!
//! `SEESAY_CHROMEDRIVER` names chromedriver; without it the tests skip, unless
//! `SEESAY_REQUIRE_BROWSER=1` (as `tests/run` sets), which makes them fail.

mod service_support;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use seesay::eval::synth::generate_batch;
use seesay::pipeline::options::DepthConvention;
use serde_json::{json, Value};
use service_support::*;

const W: usize = 640;
const H: usize = 360;
/// How long the page may take to show what the API already answers.
const PATIENCE: Duration = Duration::from_secs(15);

/// Chromium under chromedriver, both ended when dropped.
struct Browser {
    client: Client,
    driver: Child,
}

impl Browser {
    async fn start() -> Option<Browser> {
        let Ok(chromedriver) = std::env::var("SEESAY_CHROMEDRIVER") else {
            assert_ne!(
                std::env::var("SEESAY_REQUIRE_BROWSER").as_deref(),
                Ok("1"),
                "SEESAY_REQUIRE_BROWSER=1 but SEESAY_CHROMEDRIVER is not set (see tests/run)"
            );
            eprintln!("SEESAY_CHROMEDRIVER is not set: skipped");
            return None;
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let driver = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "chromedriver did not listen on {port}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let mut capabilities = serde_json::Map::new();
        capabilities.insert(
            "goog:chromeOptions".into(),
            json!({"args": [
                "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1000", "--hide-scrollbars",
            ]}),
        );
        let mut builder = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new());
        builder.capabilities(capabilities);
        // chromedriver listens a moment before it answers; on a busy machine it may reset the first tries.
        let mut tries = 0;
        let client = loop {
            match builder.connect(&format!("http://127.0.0.1:{port}")).await {
                Ok(client) => break client,
                Err(error) if tries < 20 => {
                    tries += 1;
                    eprintln!("chromedriver not ready ({error}); again");
                    tokio::time::sleep(Duration::from_millis(250)).await;
                }
                Err(error) => panic!("no Chromium session: {error}"),
            }
        };
        Some(Browser { client, driver })
    }

    /// Runs a script in the page and answers its value.
    async fn eval(&self, script: &str) -> Value {
        self.client.execute(script, vec![]).await.unwrap()
    }

    /// Waits until `script` answers `true`, failing with `what` after [`PATIENCE`].
    async fn until(&self, what: &str, script: &str) -> Duration {
        let started = Instant::now();
        loop {
            if self.eval(script).await == Value::Bool(true) {
                return started.elapsed();
            }
            if started.elapsed() > PATIENCE {
                let page = self.eval("return document.body.innerText").await;
                panic!(
                    "the page did not show {what} (`{script}`); it reads:\n{}",
                    page.as_str().unwrap_or_default()
                );
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    async fn text(&self, css: &str) -> String {
        self.client.find(Locator::Css(css)).await.unwrap().text().await.unwrap()
    }

    async fn screenshot(&self, name: &str) {
        let png = self.client.screenshot().await.unwrap();
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ui-screenshots");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("{name}.png")), png).unwrap();
    }

    /// Ends the browser session (chromedriver goes when dropped).
    async fn close(self) {
        self.client.clone().close().await.unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// A synthetic yard's batch with its camera, so that zones come in metres too.
fn yard_parts(seed: u64, index: usize, labels: &Value) -> Vec<Part> {
    let batch = generate_batch(seed, index, W, H, 3, DepthConvention::LargerIsFarther);
    let options = json!({
        "camera": batch.scene.camera,
        "depth_convention": "larger-is-farther",
        "drop_radius_m": 0.4,
        "pad_bbox": batch.scene.pad_bbox,
        "top_n": 3,
        "labels": labels,
    });
    synthetic_parts(&batch, &options)
}

/// Posts yard `index` as a run and waits for its answer.
async fn post_yard(server: &Server, index: usize, labels: &Value, key: Option<&str>) -> Value {
    let (status, _, run) = post_batch(server, "?wait=60", &yard_parts(21, index, labels), key).await;
    assert_eq!(status, 200, "{run}");
    run
}

#[tokio::test]
async fn the_list_fills_live_and_a_run_opens_with_its_picture_and_zones() {
    let Some(browser) = Browser::start().await else { return };
    let server = Server::start(&[], &[]);
    browser.client.goto(&server.url("/ui")).await.unwrap();
    browser
        .until(
            "the events WebSocket open",
            "return document.querySelector('#live.on') !== null",
        )
        .await;
    browser
        .until(
            "an empty list that says so",
            "return document.getElementById('runs').closest('.scroll').querySelector('.empty').textContent.startsWith('No runs yet')",
        )
        .await;

    // Posted while the page is open: the list learns of it over the events WebSocket.
    let run = post_yard(&server, 4, &json!({"drone_id": "d7"}), None).await;
    let id = run["id"].as_str().unwrap();
    let shown = browser
        .until(
            "the finished run in the list",
            &format!("const row = document.querySelector('tr[data-run=\"{id}\"]'); return row !== null && row.textContent.includes('succeeded')"),
        )
        .await;
    eprintln!(
        "the run showed as succeeded in the list {} ms after its answer",
        shown.as_millis()
    );
    let row = browser.text(&format!("tr[data-run=\"{id}\"]")).await;
    assert!(row.contains("drone_id:d7") && row.contains("geometry"), "{row}");
    browser.screenshot("list").await;

    // Filtered by label, the list shows, also live, only the runs that match.
    browser
        .client
        .goto(&server.url("/ui#/?label=drone_id:d7"))
        .await
        .unwrap();
    browser
        .until(
            "the filter in the form",
            "return document.getElementById('filter-label').value === 'drone_id:d7'",
        )
        .await;
    let other = post_yard(&server, 5, &json!({"drone_id": "d8"}), None).await;
    let again = post_yard(&server, 6, &json!({"drone_id": "d7"}), None).await;
    browser
        .until(
            "the second run of d7",
            &format!(
                "return document.querySelector('tr[data-run=\"{}\"]') !== null",
                again["id"].as_str().unwrap()
            ),
        )
        .await;
    let listed = browser
        .eval("return [...document.querySelectorAll('#runs tr')].map((r) => r.dataset.run)")
        .await;
    assert_eq!(listed, json!([again["id"], id]), "not d8's {}", other["id"]);

    // The run's page: its ranked overlay, its zones with their metres, the pad, the events.
    browser
        .client
        .find(Locator::Css(&format!("tr[data-run=\"{id}\"] a")))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    let zones = run["result"]["zones"].as_array().unwrap().len();
    assert!(zones > 0, "{run}");
    browser
        .until(
            "the ranked overlay",
            "const img = document.getElementById('picture'); return img !== null && img.complete && img.naturalWidth === 640",
        )
        .await;
    assert_eq!(
        browser
            .eval("return document.querySelectorAll('tr[data-zone]').length")
            .await,
        json!(zones)
    );
    let first = browser.text("tr[data-zone=\"1\"]").await;
    let distance = run["result"]["zones"][0]["ground"]["distance_m"].as_f64().unwrap();
    assert!(first.contains(&format!("{distance:.1} m")), "zone 1 in metres: {first}");
    let pad = browser.text("#pad").await;
    assert!(
        pad.contains("Judged by") && pad.contains(run["result"]["pad"]["source"].as_str().unwrap()),
        "{pad}"
    );
    browser
        .until(
            "the run's events through to its result",
            "const items = document.querySelectorAll('#events li'); return items.length > 2 && items[items.length - 1].dataset.type === 'result'",
        )
        .await;
    browser.screenshot("run").await;

    // Another picture is one click away; over it the zones are drawn by the page.
    browser
        .client
        .find(Locator::Css("button[data-artifact=\"safety_map\"]"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    browser
        .until(
            "the safety map with the zones over it",
            &format!("const img = document.getElementById('picture'); return img.alt === 'safety_map' && img.naturalWidth === 640 && document.querySelectorAll('#zones circle').length === {zones}"),
        )
        .await;

    // On a tablet held upright the run's page is one column, nothing wider than the screen.
    browser.client.set_window_size(820, 1180).await.unwrap();
    browser
        .until(
            "the page within the tablet's width",
            "return document.documentElement.scrollWidth <= window.innerWidth",
        )
        .await;
    browser.screenshot("run-tablet").await;
    browser.close().await;
}

#[tokio::test]
async fn a_session_shows_its_decision_and_alerts_as_batches_come() {
    let Some(browser) = Browser::start().await else { return };
    let server = Server::start(&[], &[]);
    let created = client()
        .post(server.url("/v1/sessions"))
        .json(&json!({"labels": {"drone_id": "d9"}}))
        .send()
        .await
        .unwrap();
    assert_eq!(created.status(), 201);
    let session: Value = created.json().await.unwrap();
    let id = session["id"].as_str().unwrap();
    browser
        .client
        .goto(&server.url(&format!("/ui#/sessions/{id}")))
        .await
        .unwrap();
    browser
        .until("the session with no decision yet", "const d = document.getElementById('decision'); return d !== null && d.textContent.includes('No batch decided yet')")
        .await;
    browser
        .until(
            "the events WebSocket open",
            "return document.querySelector('#live.on') !== null",
        )
        .await;

    for index in 0..2 {
        let (content_type, body) = multipart(&yard_parts(33, index, &json!({})));
        let answer = client()
            .post(server.url(&format!("/v1/sessions/{id}/batches?wait=60")))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(answer.status(), 200);
    }
    let (_, session) = get_json(&server, &format!("/v1/sessions/{id}")).await;
    let aim = session["decision"]["aim"].as_str().unwrap().to_string();
    browser
        .until(
            "the decision after both batches",
            &format!("const aim = document.getElementById('aim'); return aim !== null && aim.textContent === '{aim}' && document.querySelectorAll('#history tr[data-number]').length === 2"),
        )
        .await;
    let history = browser.text("#history").await;
    assert!(
        history.starts_with("#2") && history.contains("#1"),
        "newest first: {history}"
    );

    // Opened again, the page reads the history from the batches' runs.
    browser.client.refresh().await.unwrap();
    browser
        .until(
            "the history read back",
            "const rows = document.querySelectorAll('#history tr[data-number]'); return rows.length === 2 && rows[0].dataset.number === '2'",
        )
        .await;
    let batch = session["decision"]["batch"].as_str().unwrap();
    browser
        .until(
            "the picture of the decided batch, the chosen zone marked when the aim is a zone",
            &format!(
                "const img = document.querySelector('[data-batch=\"{batch}\"] #picture'); \
                 return img !== null && img.naturalWidth === 640 && \
                 (document.getElementById('aim-mark') !== null) === {}",
                aim == "zone"
            ),
        )
        .await;
    browser.screenshot("session").await;

    // The list shows the session too, with its batches.
    browser.client.goto(&server.url("/ui")).await.unwrap();
    browser
        .until(
            "the session in the list",
            &format!("const row = document.querySelector('tr[data-session=\"{id}\"]'); return row !== null && row.textContent.includes('drone_id:d9')"),
        )
        .await;
    browser.close().await;
}

#[tokio::test]
async fn a_key_is_asked_for_when_keys_are_on_and_kept_in_the_tab() {
    let Some(browser) = Browser::start().await else { return };
    let server = Server::start(&[], &[("SEESAY_API_KEYS", "ui-test-key")]);
    browser.client.goto(&server.url("/ui")).await.unwrap();
    browser
        .until("the key dialog", "return document.getElementById('key-dialog').open")
        .await;

    let enter = |key: &'static str| {
        let client = browser.client.clone();
        async move {
            let input = client.find(Locator::Css("#key-input")).await.unwrap();
            input.send_keys(key).await.unwrap();
            client
                .find(Locator::Css("#key-form button"))
                .await
                .unwrap()
                .click()
                .await
                .unwrap();
        }
    };
    enter("not-the-key").await;
    browser
        .until(
            "the refused key said so",
            "return document.getElementById('key-dialog').open && !document.getElementById('key-error').hidden",
        )
        .await;
    enter("ui-test-key").await;
    browser
        .until(
            "the list once the key is taken",
            "return document.getElementById('runs') !== null",
        )
        .await;
    browser
        .until(
            "the events WebSocket open with the key",
            "return document.querySelector('#live.on') !== null",
        )
        .await;
    assert_eq!(
        browser.eval("return sessionStorage.getItem('seesay-key')").await,
        json!("ui-test-key")
    );

    let run = post_yard(&server, 1, &json!({}), Some("ui-test-key")).await;
    browser
        .until(
            "the run posted with the key, live",
            &format!(
                "return document.querySelector('tr[data-run=\"{}\"]') !== null",
                run["id"].as_str().unwrap()
            ),
        )
        .await;

    // A reload keeps the key (the tab's storage): no dialog again.
    browser.client.refresh().await.unwrap();
    browser
        .until(
            "the list after a reload",
            "return document.getElementById('runs') !== null",
        )
        .await;
    assert_eq!(
        browser.eval("return document.getElementById('key-dialog').open").await,
        json!(false)
    );
    browser.close().await;
}
