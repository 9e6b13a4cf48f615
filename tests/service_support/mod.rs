//! Shared by the service tests: start the real `seesay serve` binary on a free port with
//! its own data folder, make small batches, and speak HTTP and WebSocket to it.
#![allow(dead_code)] // each test crate uses a different part of this module

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::{ImageBuffer, Luma, Rgb, RgbImage};
use serde_json::Value;

/// A new empty database on the test Postgres server (`SEESAY_TEST_POSTGRES`, as
/// `tests/postgres start` prints it), as a URL for `--database-url`; None when no server
/// is given, unless `SEESAY_REQUIRE_POSTGRES=1` (then the test fails).
pub async fn postgres_database() -> Option<String> {
    use sqlx::Connection as _;
    let Ok(server) = std::env::var("SEESAY_TEST_POSTGRES") else {
        assert_ne!(
            std::env::var("SEESAY_REQUIRE_POSTGRES").as_deref(),
            Ok("1"),
            "SEESAY_REQUIRE_POSTGRES=1 but SEESAY_TEST_POSTGRES is not set (see tests/run)"
        );
        eprintln!("SEESAY_TEST_POSTGRES is not set: skipped");
        return None;
    };
    let name = format!("seesay_{}", uuid::Uuid::new_v4().simple());
    let mut admin = sqlx::PgConnection::connect(&format!("{server}/postgres"))
        .await
        .unwrap();
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&mut admin)
        .await
        .unwrap();
    Some(format!("{server}/{name}"))
}

/// A running `seesay serve`, killed when dropped.
pub struct Server {
    child: Child,
    pub base: String,
    pub data_dir: PathBuf,
    _temp: Option<tempfile::TempDir>,
    /// Everything it wrote to stdout and stderr, when started with [`Server::start_logged`].
    log: Option<Arc<Mutex<String>>>,
}

impl Server {
    /// Starts a server with a fresh temporary data folder.
    pub fn start(args: &[&str], env: &[(&str, &str)]) -> Server {
        let temp = tempfile::tempdir().unwrap();
        let mut server = Server::start_in(temp.path(), args, env);
        server._temp = Some(temp);
        server
    }

    /// Starts a server on an existing data folder (to test restarts).
    pub fn start_in(data_dir: &Path, args: &[&str], env: &[(&str, &str)]) -> Server {
        Server::spawn(data_dir, args, env, false)
    }

    /// Starts a server with a fresh data folder that logs everything (`RUST_LOG=trace`),
    /// its stdout and stderr kept for [`Server::stop_and_read_log`].
    pub fn start_logged(args: &[&str], env: &[(&str, &str)]) -> Server {
        let temp = tempfile::tempdir().unwrap();
        let mut server = Server::spawn(temp.path(), args, env, true);
        server._temp = Some(temp);
        server
    }

    fn spawn(data_dir: &Path, args: &[&str], env: &[(&str, &str)], logged: bool) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_seesay"));
        command
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(args)
            .env_remove("SEESAY_API_KEYS")
            // No local detector unless a test asks (`SEESAY_DETECTOR` in `env`): with
            // ORT_DYLIB_PATH set the default would load YOLOX into every server.
            .env("SEESAY_DETECTOR", "none")
            .env("RUST_LOG", if logged { "trace" } else { "warn" })
            .stdout(Stdio::piped())
            .stderr(if logged { Stdio::piped() } else { Stdio::inherit() });
        for (key, value) in env {
            command.env(key, value);
        }
        let mut child = command.spawn().expect("seesay starts");
        let log = logged.then(|| Arc::new(Mutex::new(String::new())));
        let stdout = child.stdout.take().unwrap();
        let (sender, receiver) = std::sync::mpsc::channel();
        let out_log = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(address) = line.strip_prefix("listening on ") {
                    let _ = sender.send(address.trim().to_string());
                }
                if let Some(log) = &out_log {
                    log.lock().unwrap().push_str(&(line + "\n"));
                }
            }
        });
        if let (Some(log), Some(mut stderr)) = (log.clone(), child.stderr.take()) {
            std::thread::spawn(move || {
                let mut buffer = [0u8; 8192];
                while let Ok(n) = stderr.read(&mut buffer) {
                    if n == 0 {
                        break;
                    }
                    log.lock().unwrap().push_str(&String::from_utf8_lossy(&buffer[..n]));
                }
            });
        }
        let address = receiver
            .recv_timeout(Duration::from_secs(30))
            .expect("the server prints `listening on ADDRESS`");
        Server {
            child,
            base: format!("http://{address}"),
            data_dir: data_dir.to_path_buf(),
            _temp: None,
            log,
        }
    }

    /// Kills the server and answers all it logged (see [`Server::start_logged`]).
    pub fn stop_and_read_log(&mut self) -> String {
        self.kill();
        // Let the reader threads take the last bytes.
        std::thread::sleep(Duration::from_millis(100));
        let log = self.log.as_ref().expect("the server was started with start_logged");
        let text = log.lock().unwrap().clone();
        text
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("{}{path}", self.base.replacen("http://", "ws://", 1))
    }

    /// SIGKILL: the process dies at once, without any cleanup.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then waits for the process to exit; answers whether it exited successfully.
    pub fn terminate(&mut self) -> bool {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.success();
            }
            assert!(Instant::now() < deadline, "the server did not stop after SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An RGB frame with a gradient and a dark square, as PNG.
pub fn frame_png(width: u32, height: u32, shift: u32) -> Vec<u8> {
    let image: RgbImage = ImageBuffer::from_fn(width, height, |x, y| {
        let dark = x > width / 4 && x < width / 2 && y > height / 4 && y < height / 2;
        if dark {
            Rgb([20, 20, 20])
        } else {
            Rgb([((x + shift) * 255 / width) as u8, (y * 255 / height) as u8, 128])
        }
    });
    encode(image::DynamicImage::ImageRgb8(image))
}

/// A 16-bit depth map: flat ground with a raised box (nearer = larger), as PNG.
pub fn depth_png(width: u32, height: u32) -> Vec<u8> {
    let image: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(width, height, |x, y| {
        let raised = x > width / 2 && x < 3 * width / 4 && y > height / 2 && y < 3 * height / 4;
        Luma([if raised { 40_000 } else { 10_000 }])
    });
    encode(image::DynamicImage::ImageLuma16(image))
}

fn encode(image: image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// One part of a multipart body.
pub struct Part {
    pub name: &'static str,
    pub content_type: &'static str,
    pub bytes: Vec<u8>,
}

impl Part {
    pub fn png(name: &'static str, bytes: Vec<u8>) -> Part {
        Part {
            name,
            content_type: "image/png",
            bytes,
        }
    }
    pub fn json(name: &'static str, value: &Value) -> Part {
        Part {
            name,
            content_type: "application/json",
            bytes: value.to_string().into_bytes(),
        }
    }
}

/// A multipart/form-data body: (content type, bytes).
pub fn multipart(parts: &[Part]) -> (String, Vec<u8>) {
    let boundary = "seesay-test-boundary-7d2f";
    let mut body = Vec::new();
    for (i, part) in parts.iter().enumerate() {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        body.extend_from_slice(
            format!(
                "Content-Disposition: form-data; name=\"{}\"; filename=\"{}{i}\"\r\nContent-Type: {}\r\n\r\n",
                part.name, part.name, part.content_type
            )
            .as_bytes(),
        );
        body.extend_from_slice(&part.bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// The parts of a batch of `frames` frames of `width × height` with depth and the given options.
pub fn batch_parts(frames: usize, width: u32, height: u32, options: &Value) -> Vec<Part> {
    let mut parts: Vec<Part> = (0..frames)
        .map(|i| Part::png("frame", frame_png(width, height, i as u32)))
        .collect();
    parts.extend((0..frames).map(|_| Part::png("depth", depth_png(width, height))));
    parts.push(Part::json("options", options));
    parts
}

/// The parts of a synthetic yard's batch (its frames and depth maps as PNG) with the given options.
pub fn synthetic_parts(batch: &seesay::eval::synth::SyntheticBatch, options: &Value) -> Vec<Part> {
    let png = |image: image::DynamicImage| {
        let mut out = std::io::Cursor::new(Vec::new());
        image.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let mut parts: Vec<Part> = batch
        .frames
        .iter()
        .map(|f| Part::png("frame", png(image::DynamicImage::ImageRgb8(f.clone()))))
        .collect();
    parts.extend(
        batch
            .depth
            .iter()
            .map(|d| Part::png("depth", png(image::DynamicImage::ImageLuma16(d.clone())))),
    );
    parts.push(Part::json("options", options));
    parts
}

/// The server's `/metrics`, as Prometheus text.
pub async fn metrics_text(server: &Server) -> String {
    let response = client().get(server.url("/metrics")).send().await.unwrap();
    response.text().await.unwrap()
}

pub fn gradient_options() -> Value {
    serde_json::json!({"method": "gradient", "radius_px": 6, "labels": {"drone_id": "d1"}})
}

pub fn client() -> reqwest::Client {
    reqwest::Client::new()
}

/// Posts a multipart batch; answers (status, headers, body as JSON).
pub async fn post_batch(
    server: &Server,
    query: &str,
    parts: &[Part],
    key: Option<&str>,
) -> (u16, reqwest::header::HeaderMap, Value) {
    let (content_type, body) = multipart(parts);
    let mut request = client()
        .post(server.url(&format!("/v1/runs{query}")))
        .header("content-type", content_type)
        .body(body);
    if let Some(key) = key {
        request = request.bearer_auth(key);
    }
    let response = request.send().await.unwrap();
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    let text = response.text().await.unwrap();
    let json = serde_json::from_str(&text).unwrap_or(Value::String(text));
    (status, headers, json)
}

/// GET as JSON: (status, body).
pub async fn get_json(server: &Server, path: &str) -> (u16, Value) {
    let response = client().get(server.url(path)).send().await.unwrap();
    let status = response.status().as_u16();
    let text = response.text().await.unwrap();
    (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

/// Sends `DELETE path`; answers the status.
pub async fn delete_status(server: &Server, path: &str) -> u16 {
    client()
        .delete(server.url(path))
        .send()
        .await
        .unwrap()
        .status()
        .as_u16()
}

/// Polls a run until it has ended; panics after `timeout`.
pub async fn wait_until_final(server: &Server, id: &str, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let (status, run) = get_json(server, &format!("/v1/runs/{id}")).await;
        assert_eq!(status, 200, "{run}");
        if matches!(run["status"].as_str(), Some("succeeded" | "failed" | "canceled")) {
            return run;
        }
        assert!(Instant::now() < deadline, "run {id} did not end in time: {run}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Asserts a problem+json answer with this status.
pub fn assert_problem(status: u16, headers: &reqwest::header::HeaderMap, body: &Value, expected: u16) {
    assert_eq!(status, expected, "{body}");
    assert_eq!(headers["content-type"], "application/problem+json");
    assert_eq!(body["status"], expected);
    assert!(body["type"].as_str().is_some() && body["title"].as_str().is_some());
    assert!(!body["detail"].as_str().unwrap_or("").is_empty(), "{body}");
}
