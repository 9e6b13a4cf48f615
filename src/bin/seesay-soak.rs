//! Soak test for `seesay serve`: for a set time, many clients post a mix of good, bad and
//! hostile batches while WebSocket subscribers follow every run's events (half of them
//! reading slowly); then it waits for every accepted run and reports throughput, the
//! answers by kind, status and problem type, the server's peak memory, and whether every
//! accepted run finished. Exits 1 when a 5xx came back, an accepted run did not finish,
//! or the server stopped answering.
//!
//! ```sh
//! cargo build --release --bins
//! target/release/seesay serve --data-dir /tmp/soak --memory-budget 1GiB &
//! target/release/seesay-soak --url http://127.0.0.1:8080 --duration 60s --server-pid $!
//! ```

mod client;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use bytes::Bytes;
use clap::Parser;
use client::{make_batch, multipart, peak_memory_kib, percentile};
use futures_util::StreamExt;
use image::{DynamicImage, GrayImage};
use tokio::io::AsyncWriteExt;

#[derive(Debug, Parser)]
#[command(name = "seesay-soak")]
struct Args {
    /// Base URL of a running `seesay serve`.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// API key, when the server needs one.
    #[arg(long, env = "SEESAY_KEY", hide_env_values = true)]
    key: Option<String>,
    /// How long the clients post.
    #[arg(long, value_parser = humantime::parse_duration, default_value = "60s")]
    duration: Duration,
    /// Clients posting at once.
    #[arg(long, default_value_t = 16)]
    clients: usize,
    /// WebSocket subscribers to every run's events (`/v1/events`); half read slowly.
    #[arg(long, default_value_t = 8)]
    subscribers: usize,
    /// Size of the good batches' frames, WxH (5 frames with depth).
    #[arg(long, default_value = "640x480", value_parser = seesay::config::parse_frame_size)]
    size: (u32, u32),
    /// Size of the hostile batches' one-colour frames, WxH (16 frames: a few kilobytes
    /// each on the wire, far more decoded).
    #[arg(long, default_value = "6000x6000", value_parser = seesay::config::parse_frame_size)]
    bomb_size: (u32, u32),
    /// How long to wait for the accepted runs once posting stops.
    #[arg(long, value_parser = humantime::parse_duration, default_value = "120s")]
    finish_timeout: Duration,
    /// The server's process id, to report its peak memory (Linux).
    #[arg(long)]
    server_pid: Option<u32>,
}

/// What a client posts, in the mix's proportions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    /// 5 frames with depth, method gradient.
    Good,
    /// The same as a JSON body with base64 images.
    GoodJson,
    /// A frame that is no image.
    NotAnImage,
    /// Options of the wrong type.
    BadOptions,
    /// Frames of two sizes.
    MixedSizes,
    /// A PNG header claiming 60000×60000.
    HeaderBomb,
    /// 16 one-colour frames of `--bomb-size`.
    SolidBomb,
    /// Half a body, then the connection closed.
    HangUp,
}

const MIX: [(Kind, u32); 8] = [
    (Kind::Good, 50),
    (Kind::GoodJson, 5),
    (Kind::NotAnImage, 8),
    (Kind::BadOptions, 8),
    (Kind::MixedSizes, 5),
    (Kind::HeaderBomb, 6),
    (Kind::SolidBomb, 12),
    (Kind::HangUp, 6),
];

/// The bodies of every kind, made once.
struct Bodies {
    good: (String, Bytes),
    good_json: Bytes,
    not_an_image: (String, Bytes),
    bad_options: (String, Bytes),
    mixed_sizes: (String, Bytes),
    header_bomb: (String, Bytes),
    solid_bomb: (String, Bytes),
}

impl Bodies {
    fn new(args: &Args) -> Bodies {
        use base64::Engine;
        let (width, height) = args.size;
        let batch = make_batch(5, width, height);
        let gradient = r#"{"method": "gradient"}"#;
        let good = multipart(&batch, gradient);
        let base64 = |list: &[Bytes]| -> Vec<String> {
            list.iter()
                .map(|b| base64::engine::general_purpose::STANDARD.encode(b))
                .collect()
        };
        let good_json = serde_json::json!({
            "frames": base64(&batch.frames), "depth": base64(&batch.depth), "options": {"method": "gradient"}
        });
        let mut not_an_image = batch.clone();
        not_an_image.frames[2] = Bytes::from_static(b"these bytes are no image");
        let mut mixed_sizes = batch.clone();
        mixed_sizes.frames[0] = make_batch(1, width / 2, height / 2).frames.remove(0);
        let mut header_bomb = batch.clone();
        header_bomb.frames[4] = png_claiming(60_000, 60_000);
        let (bomb_width, bomb_height) = args.bomb_size;
        let solid = png(&DynamicImage::ImageLuma8(GrayImage::new(bomb_width, bomb_height)));
        let solid_bomb = seesay::pipeline::decode::EncodedBatch {
            frames: vec![solid; 16],
            depth: Vec::new(),
            hazard_mask: None,
        };
        Bodies {
            good,
            good_json: Bytes::from(good_json.to_string()),
            not_an_image: multipart(&not_an_image, gradient),
            bad_options: multipart(&batch, r#"{"method": "gradient", "top_k": "many"}"#),
            mixed_sizes: multipart(&mixed_sizes, gradient),
            header_bomb: multipart(&header_bomb, gradient),
            solid_bomb: multipart(&solid_bomb, gradient),
        }
    }
}

fn png(image: &DynamicImage) -> Bytes {
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("PNG encoding of an in-memory image");
    Bytes::from(out.into_inner())
}

/// A PNG of a real 1×1 image whose header is changed to claim `width × height`.
fn png_claiming(width: u32, height: u32) -> Bytes {
    let mut bytes = png(&DynamicImage::ImageLuma8(GrayImage::new(1, 1))).to_vec();
    // The IHDR chunk follows the 8-byte signature: length, type, then width and height.
    bytes[16..20].copy_from_slice(&width.to_be_bytes());
    bytes[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32fast::hash(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    Bytes::from(bytes)
}

/// What came back, by kind and answer ("202", "429 memory-full", "transport error", ...).
#[derive(Default)]
struct Tally {
    answers: BTreeMap<(Kind, String), u64>,
    accepted: Vec<String>,
    accept_ms: Vec<f64>,
    server_errors: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let bodies = Arc::new(Bodies::new(&args));
    println!(
        "mix: {}; good batch {:.1} MiB, hostile batch {:.1} MiB on the wire",
        MIX.iter()
            .map(|(k, w)| format!("{k:?} {w}%"))
            .collect::<Vec<_>>()
            .join(", "),
        bodies.good.1.len() as f64 / 1048576.0,
        bodies.solid_bomb.1.len() as f64 / 1048576.0,
    );
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .context("building the HTTP client")?;
    health(&http, &args)
        .await
        .context("the server is not answering before the soak")?;

    let resident = Arc::new(AtomicU64::new(0));
    let sampler = args
        .server_pid
        .map(|pid| tokio::spawn(sample_resident(pid, resident.clone())));
    let received = Arc::new(AtomicU64::new(0));
    let subscribers: Vec<_> = (0..args.subscribers)
        .map(|i| {
            tokio::spawn(subscribe(
                args.url.clone(),
                args.key.clone(),
                i % 2 == 1,
                received.clone(),
            ))
        })
        .collect();

    let tally = Arc::new(Mutex::new(Tally::default()));
    let started = Instant::now();
    let deadline = started + args.duration;
    let clients: Vec<_> = (0..args.clients)
        .map(|client| {
            let (http, bodies, tally, args_url, key) = (
                http.clone(),
                bodies.clone(),
                tally.clone(),
                args.url.clone(),
                args.key.clone(),
            );
            tokio::spawn(async move {
                let mut state = 0x9e37_79b9_7f4a_7c15u64 ^ (client as u64 + 1);
                while Instant::now() < deadline {
                    let kind = pick(&mut state);
                    let sent = Instant::now();
                    let answer = post(&http, &args_url, key.as_deref(), &bodies, kind).await;
                    let mut tally = tally.lock().unwrap();
                    if let Answer::Accepted(id) = &answer {
                        tally.accepted.push(id.clone());
                        tally.accept_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                    }
                    if matches!(&answer, Answer::Status(s, _) if *s >= 500) {
                        tally.server_errors += 1;
                    }
                    *tally.answers.entry((kind, answer.describe())).or_default() += 1;
                }
            })
        })
        .collect();
    for client in clients {
        client.await?;
    }
    let posted_for = started.elapsed();
    let tally = std::mem::take(&mut *tally.lock().unwrap());
    let posts: u64 = tally.answers.values().sum();

    let finished = wait_for_runs(&http, &args, &tally.accepted).await;
    let healthy = health(&http, &args).await.is_ok();
    // The server's own count: it also answers the clients that hung up.
    let answered_5xx = server_errors_answered(&http, &args).await;
    for subscriber in &subscribers {
        subscriber.abort();
    }
    if let Some(sampler) = sampler {
        sampler.abort();
    }

    println!(
        "\nposted {posts} requests in {:.1} s with {} clients: {:.1} requests/s, {} accepted ({:.1}/s)",
        posted_for.as_secs_f64(),
        args.clients,
        posts as f64 / posted_for.as_secs_f64(),
        tally.accepted.len(),
        tally.accepted.len() as f64 / posted_for.as_secs_f64()
    );
    println!(
        "202 answered in p50 {:.0} ms, p99 {:.0} ms",
        percentile(&tally.accept_ms, 0.5),
        percentile(&tally.accept_ms, 0.99)
    );
    println!("\n| kind | answer | count |\n|---|---|---|");
    for ((kind, answer), count) in &tally.answers {
        println!("| {kind:?} | {answer} | {count} |");
    }
    println!(
        "\naccepted runs: {} succeeded, {} failed, {} not finished within {:?}",
        finished.succeeded,
        finished.failed,
        finished.unfinished.len(),
        args.finish_timeout
    );
    println!(
        "WebSocket: {} subscribers ({} reading slowly) got {} messages",
        args.subscribers,
        args.subscribers / 2,
        received.load(Ordering::Relaxed)
    );
    if let Some(pid) = args.server_pid {
        println!(
            "server resident memory: peak {:.0} MiB (VmHWM), highest sampled {:.0} MiB",
            peak_memory_kib(pid).unwrap_or(0) as f64 / 1024.0,
            resident.load(Ordering::Relaxed) as f64 / 1024.0
        );
    }
    println!("server answered 5xx (its /metrics): {answered_5xx}");
    println!("server healthy afterwards: {healthy}");
    if tally.server_errors > 0 || answered_5xx > 0 || !finished.unfinished.is_empty() || !healthy {
        bail!(
            "the soak failed: {} answers 5xx ({answered_5xx} by the server's count), {} accepted runs \
             unfinished ({:?}), healthy {healthy}",
            tally.server_errors,
            finished.unfinished.len(),
            finished.unfinished.iter().take(5).collect::<Vec<_>>()
        );
    }
    Ok(())
}

/// A kind drawn from the mix (xorshift: the same sequence for the same client).
fn pick(state: &mut u64) -> Kind {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    let mut roll = (*state % 100) as u32;
    for (kind, weight) in MIX {
        if roll < weight {
            return kind;
        }
        roll -= weight;
    }
    Kind::Good
}

enum Answer {
    Accepted(String),
    /// Any other status, with the problem's type when it is problem+json.
    Status(u16, Option<String>),
    HungUp,
    Transport(String),
}

impl Answer {
    fn describe(&self) -> String {
        match self {
            Answer::Accepted(_) => "202".into(),
            Answer::Status(status, Some(problem)) => format!("{status} {problem}"),
            Answer::Status(status, None) => format!("{status} (not problem+json)"),
            Answer::HungUp => "client hung up".into(),
            Answer::Transport(error) => format!("transport error: {error}"),
        }
    }
}

async fn post(http: &reqwest::Client, url: &str, key: Option<&str>, bodies: &Bodies, kind: Kind) -> Answer {
    let (content_type, body) = match kind {
        Kind::Good => bodies.good.clone(),
        Kind::GoodJson => ("application/json".to_string(), bodies.good_json.clone()),
        Kind::NotAnImage => bodies.not_an_image.clone(),
        Kind::BadOptions => bodies.bad_options.clone(),
        Kind::MixedSizes => bodies.mixed_sizes.clone(),
        Kind::HeaderBomb => bodies.header_bomb.clone(),
        Kind::SolidBomb => bodies.solid_bomb.clone(),
        Kind::HangUp => return hang_up(url, key, &bodies.good).await,
    };
    let mut request = http
        .post(format!("{url}/v1/runs"))
        .header("content-type", content_type)
        .body(body);
    if let Some(key) = key {
        request = request.bearer_auth(key);
    }
    let response = match request.send().await {
        Ok(response) => response,
        Err(error) => return Answer::Transport(error.without_url().to_string()),
    };
    let status = response.status().as_u16();
    let problem = response
        .headers()
        .get("content-type")
        .is_some_and(|v| v == "application/problem+json");
    let body: serde_json::Value = response.json().await.unwrap_or_default();
    if status == 202 {
        if let Some(id) = body["id"].as_str() {
            return Answer::Accepted(id.to_string());
        }
    }
    let kind = body["type"]
        .as_str()
        .and_then(|t| t.rsplit(':').next())
        .map(str::to_string);
    Answer::Status(status, kind.filter(|_| problem))
}

/// Sends the headers and half of a good body, then closes the connection.
async fn hang_up(url: &str, key: Option<&str>, (content_type, body): &(String, Bytes)) -> Answer {
    let address = url.trim_start_matches("http://").trim_end_matches('/');
    let Ok(mut stream) = tokio::net::TcpStream::connect(address).await else {
        return Answer::Transport("cannot connect".into());
    };
    let auth = key
        .map(|k| format!("Authorization: Bearer {k}\r\n"))
        .unwrap_or_default();
    let head = format!(
        "POST /v1/runs HTTP/1.1\r\nHost: {address}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n{auth}\r\n",
        body.len()
    );
    let _ = stream.write_all(head.as_bytes()).await;
    let _ = stream.write_all(&body[..body.len() / 2]).await;
    drop(stream);
    Answer::HungUp
}

/// Follows `/v1/events` until aborted, reading each message at once or every 0.5 s.
async fn subscribe(url: String, key: Option<String>, slow: bool, received: Arc<AtomicU64>) {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    loop {
        let Ok(mut request) = format!("{}/v1/events", url.replacen("http", "ws", 1)).into_client_request() else {
            return;
        };
        if let Some(key) = &key {
            if let Ok(value) = format!("Bearer {key}").parse() {
                request.headers_mut().insert("authorization", value);
            }
        }
        if let Ok((mut socket, _)) = tokio_tungstenite::connect_async(request).await {
            while let Some(Ok(_)) = socket.next().await {
                received.fetch_add(1, Ordering::Relaxed);
                if slow {
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }
        // Closed (or refused at the subscriber limit): connect again a little later.
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The highest resident memory (VmRSS, KiB) seen every 100 ms.
async fn sample_resident(pid: u32, highest: Arc<AtomicU64>) {
    loop {
        if let Some(kib) = std::fs::read_to_string(format!("/proc/{pid}/status"))
            .ok()
            .and_then(|s| {
                let line = s.lines().find(|l| l.starts_with("VmRSS:"))?.to_string();
                line.split_whitespace().nth(1)?.parse::<u64>().ok()
            })
        {
            highest.fetch_max(kib, Ordering::Relaxed);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[derive(Default)]
struct Finished {
    succeeded: u64,
    failed: u64,
    unfinished: Vec<String>,
}

/// Reads every accepted run until it has ended or `--finish-timeout` has passed.
async fn wait_for_runs(http: &reqwest::Client, args: &Args, ids: &[String]) -> Finished {
    let deadline = Instant::now() + args.finish_timeout;
    let mut finished = Finished::default();
    for id in ids {
        loop {
            let mut request = http.get(format!("{}/v1/runs/{id}", args.url));
            if let Some(key) = &args.key {
                request = request.bearer_auth(key);
            }
            let run: serde_json::Value = match request.send().await {
                Ok(response) => response.json().await.unwrap_or_default(),
                Err(_) => serde_json::Value::Null,
            };
            match run["status"].as_str() {
                Some("succeeded") => finished.succeeded += 1,
                Some("failed" | "canceled") => finished.failed += 1,
                _ if Instant::now() < deadline => {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
                _ => finished.unfinished.push(id.clone()),
            }
            break;
        }
    }
    finished
}

/// The requests `/metrics` says were answered 5xx (`seesay_http_requests_total`).
async fn server_errors_answered(http: &reqwest::Client, args: &Args) -> u64 {
    let mut request = http.get(format!("{}/metrics", args.url));
    if let Some(key) = &args.key {
        request = request.bearer_auth(key);
    }
    let Ok(response) = request.send().await else {
        return 0;
    };
    let text = response.text().await.unwrap_or_default();
    text.lines()
        .filter(|l| l.starts_with("seesay_http_requests_total{") && l.contains("status=\"5"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum::<f64>() as u64
}

async fn health(http: &reqwest::Client, args: &Args) -> anyhow::Result<()> {
    let status = http.get(format!("{}/healthz", args.url)).send().await?.status();
    if !status.is_success() {
        bail!("/healthz answered {status}");
    }
    Ok(())
}
