//! Load generator for `seesay serve`: posts 5-frame 1280×720 PNG batches with depth maps and
//! method `gradient` at rising concurrency, and runs the same batch in-process through
//! `Runner::execute`, so the cost of HTTP, storage and queueing is a measured ratio.
//!
//! ```sh
//! cargo build --release --bins
//! target/release/seesay serve --data-dir /tmp/load --queue-capacity 256 &
//! target/release/seesay-load --url http://127.0.0.1:8080 --concurrency 1,2,4,8 --server-pid $!
//! ```
//!
//! With `--sessions`, each client is a drone: it opens a session and streams its batches
//! over the session's WebSocket, one after the other, and the figure is the decision
//! latency (batch sent to its `decision` received) against the same batch run in process
//! with the session's options (motion on).

mod client;

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use bytes::Bytes;
use clap::Parser;
use client::{make_batch, multipart, peak_memory_kib, percentile};
use seesay::backends::Backends;
use seesay::pipeline::decode::{DecodeLimits, EncodedBatch};
use seesay::pipeline::options::RunOptions;
use seesay::runner::{CpuPool, NoEvents, Runner};

/// Measures the service against the in-process pipeline.
#[derive(Debug, Parser)]
#[command(name = "seesay-load")]
struct Args {
    /// Base URL of a running `seesay serve`.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// API key, when the server needs one.
    #[arg(long, env = "SEESAY_KEY", hide_env_values = true)]
    key: Option<String>,
    /// Frames per batch.
    #[arg(long, default_value_t = 5)]
    frames: usize,
    /// Frame size, WxH.
    #[arg(long, default_value = "1280x720", value_parser = seesay::config::parse_frame_size)]
    size: (u32, u32),
    /// Concurrent clients, one level after the other (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    concurrency: Vec<usize>,
    /// How long each level posts batches.
    #[arg(long, value_parser = humantime::parse_duration, default_value = "15s")]
    duration: Duration,
    /// How long one client posts, unmeasured, before the first level: a fresh server
    /// first grows its heap and database, which is not its steady state.
    #[arg(long, value_parser = humantime::parse_duration, default_value = "2s")]
    warm_up: Duration,
    /// CPU workers of the in-process measure (use the server's --workers).
    #[arg(long)]
    workers: Option<usize>,
    /// Skip the in-process measure.
    #[arg(long)]
    no_in_process: bool,
    /// The server's process id, to report its peak memory (Linux).
    #[arg(long)]
    server_pid: Option<u32>,
    /// How a client learns that its run ended: the run's WebSocket, as a dashboard
    /// follows it, or `GET /v1/runs/{id}` every 20 ms.
    #[arg(long, value_enum, default_value_t = Follow::Ws)]
    follow: Follow,
    /// Drones instead of runs: each client streams its batches into a session.
    #[arg(long)]
    sessions: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Follow {
    Ws,
    Poll,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    // The in-process measure runs with the allocator as the service has it.
    seesay::allocator::tune();
    let args = Args::parse();
    let (width, height) = args.size;
    let batch = make_batch(args.frames, width, height);
    let bytes: usize = batch.frames.iter().chain(&batch.depth).map(|b| b.len()).sum();
    println!(
        "batch: {} frames of {width}x{height} with 16-bit depth, {:.1} MiB encoded, method gradient",
        args.frames,
        bytes as f64 / (1 << 20) as f64
    );
    let workers = args.workers.unwrap_or_else(|| CpuPool::per_core().workers());
    if args.sessions {
        return sessions(&args, &batch, workers).await;
    }
    // In-process before and after the levels: on a shared machine the speed drifts,
    // and the ratio is taken against their mean.
    let before = if args.no_in_process {
        None
    } else {
        Some(in_process(&batch, workers, args.duration).await?)
    };
    let (content_type, body) = multipart(&batch, r#"{"method": "gradient"}"#);
    let client = reqwest::Client::new();
    if !args.warm_up.is_zero() {
        run_level(&client, &args, 1, args.warm_up, &content_type, body.clone()).await?;
    }
    println!();
    println!(
        "| clients | accepted/s | finished/s | 429s | 202 p50 ms | 202 p99 ms | finished p50 ms | finished p99 ms \
         | server CPU ms/batch |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut best = 0.0f64;
    for &clients in &args.concurrency {
        let cpu_before = args.server_pid.and_then(cpu_seconds);
        let level = run_level(&client, &args, clients, args.duration, &content_type, body.clone()).await?;
        let cpu = match (cpu_before, args.server_pid.and_then(cpu_seconds)) {
            (Some(before), Some(after)) if !level.finish_ms.is_empty() => {
                format!("{:.0}", 1000.0 * (after - before) / level.finish_ms.len() as f64)
            }
            _ => "-".into(),
        };
        best = best.max(level.finished_per_s);
        println!(
            "| {clients} | {:.2} | {:.2} | {} | {:.1} | {:.1} | {:.0} | {:.0} | {cpu} |",
            level.accepted_per_s,
            level.finished_per_s,
            level.rejected,
            percentile(&level.accept_ms, 0.5),
            percentile(&level.accept_ms, 0.99),
            percentile(&level.finish_ms, 0.5),
            percentile(&level.finish_ms, 0.99),
        );
    }
    if let Some(pid) = args.server_pid {
        if let Some(peak) = peak_memory_kib(pid) {
            println!("\nserver peak memory (VmHWM): {:.0} MiB", peak as f64 / 1024.0);
        }
    }
    if let Some(before) = before {
        let after = in_process(&batch, workers, args.duration).await?;
        let per_s = (before.per_s + after.per_s) / 2.0;
        println!(
            "\nin-process ({workers} workers): {:.2} batches/s before the levels, {:.2} after \
             ({:.0} and {:.0} ms per batch alone; CPU {:.0} and {:.0} ms per batch)",
            before.per_s, after.per_s, before.single_ms, after.single_ms, before.cpu_ms, after.cpu_ms
        );
        println!(
            "service at its best level: {best:.2} finished/s = {:.0}% of in-process ({per_s:.2}/s)",
            100.0 * best / per_s
        );
    }
    Ok(())
}

struct InProcess {
    per_s: f64,
    single_ms: f64,
    /// CPU time of this process per batch, all threads.
    cpu_ms: f64,
}

/// A runner that does what `seesay serve` does on its defaults: it draws only the masks at
/// a run's end (the other pictures wait for a client), so it decodes a frame only when a
/// stage looks at it.
fn same_work_as_the_service(workers: usize) -> Runner {
    Runner::new(Backends::default(), CpuPool::new(workers), "landing pad with H".into()).with_eager_pictures(Vec::new())
}

/// The batch through decode and `Runner::execute`, first alone, then `workers` at a time
/// for `duration`.
async fn in_process(batch: &EncodedBatch, workers: usize, duration: Duration) -> anyhow::Result<InProcess> {
    in_process_with(batch, workers, duration, r#"{"method": "gradient"}"#).await
}

/// [`in_process`] with these options.
async fn in_process_with(
    batch: &EncodedBatch,
    workers: usize,
    duration: Duration,
    options: &str,
) -> anyhow::Result<InProcess> {
    let runner = Arc::new(same_work_as_the_service(workers));
    let options: RunOptions = RunOptions::from_json(options)?;
    let once = |runner: Arc<Runner>, batch: EncodedBatch, options: RunOptions| async move {
        let started = Instant::now();
        runner
            .run_encoded(batch, DecodeLimits::default(), &options, &NoEvents)
            .await?;
        anyhow::Ok(started.elapsed().as_secs_f64() * 1000.0)
    };
    let single_ms = once(runner.clone(), batch.clone(), options.clone()).await?;
    let cpu_before = cpu_seconds(std::process::id());
    let started = Instant::now();
    let deadline = started + duration;
    let mut tasks = tokio::task::JoinSet::new();
    let mut done = 0usize;
    while Instant::now() < deadline {
        tasks.spawn(once(runner.clone(), batch.clone(), options.clone()));
        while tasks.len() >= workers {
            tasks.join_next().await.context("a run task")???;
            done += 1;
        }
    }
    while let Some(finished) = tasks.join_next().await {
        finished??;
        done += 1;
    }
    let cpu_ms = match (cpu_before, cpu_seconds(std::process::id())) {
        (Some(before), Some(after)) => 1000.0 * (after - before) / done as f64,
        _ => f64::NAN,
    };
    Ok(InProcess {
        per_s: done as f64 / started.elapsed().as_secs_f64(),
        single_ms,
        cpu_ms,
    })
}

struct Level {
    accepted_per_s: f64,
    finished_per_s: f64,
    rejected: usize,
    accept_ms: Vec<f64>,
    finish_ms: Vec<f64>,
}

/// `clients` closed-loop clients: post, wait for the run to end, post again.
async fn run_level(
    client: &reqwest::Client,
    args: &Args,
    clients: usize,
    duration: Duration,
    content_type: &str,
    body: Bytes,
) -> anyhow::Result<Level> {
    let started = Instant::now();
    let deadline = started + duration;
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..clients {
        let client = client.clone();
        let url = args.url.clone();
        let key = args.key.clone();
        let content_type = content_type.to_string();
        let body = body.clone();
        let follow = args.follow;
        tasks.spawn(async move {
            let mut accept_ms = Vec::new();
            let mut finish_ms = Vec::new();
            let mut rejected = 0;
            while Instant::now() < deadline {
                let posted = Instant::now();
                let mut request = client
                    .post(format!("{url}/v1/runs"))
                    .header("content-type", &content_type)
                    .body(body.clone());
                if let Some(key) = &key {
                    request = request.bearer_auth(key);
                }
                let response = request.send().await?;
                match response.status().as_u16() {
                    202 | 200 => {}
                    429 => {
                        rejected += 1;
                        let wait: u64 = response
                            .headers()
                            .get("retry-after")
                            .and_then(|v| v.to_str().ok()?.parse().ok())
                            .unwrap_or(1);
                        tokio::time::sleep(Duration::from_secs(wait)).await;
                        continue;
                    }
                    status => bail!("POST answered {status}: {}", response.text().await.unwrap_or_default()),
                }
                accept_ms.push(posted.elapsed().as_secs_f64() * 1000.0);
                let run: serde_json::Value = response.json().await?;
                let id = run["id"].as_str().context("the run has an id")?;
                match follow {
                    Follow::Ws => follow_events(&url, key.as_deref(), id).await?,
                    Follow::Poll => poll(&client, &url, key.as_deref(), id).await?,
                }
                finish_ms.push(posted.elapsed().as_secs_f64() * 1000.0);
            }
            anyhow::Ok((accept_ms, finish_ms, rejected))
        });
    }
    let mut level = Level {
        accepted_per_s: 0.0,
        finished_per_s: 0.0,
        rejected: 0,
        accept_ms: Vec::new(),
        finish_ms: Vec::new(),
    };
    while let Some(done) = tasks.join_next().await {
        let (accept, finish, rejected) = done??;
        level.accept_ms.extend(accept);
        level.finish_ms.extend(finish);
        level.rejected += rejected;
    }
    let seconds = started.elapsed().as_secs_f64();
    level.accepted_per_s = level.accept_ms.len() as f64 / seconds;
    level.finished_per_s = level.finish_ms.len() as f64 / seconds;
    Ok(level)
}

/// Waits on the run's WebSocket for its last event.
async fn follow_events(url: &str, key: Option<&str>, id: &str) -> anyhow::Result<()> {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let ws_url = format!("{}/v1/runs/{id}/events", url.replacen("http", "ws", 1));
    let mut request = ws_url.into_client_request()?;
    if let Some(key) = key {
        request
            .headers_mut()
            .insert("authorization", format!("Bearer {key}").parse()?);
    }
    let (mut socket, _) = tokio_tungstenite::connect_async(request).await?;
    while let Some(message) = socket.next().await {
        let message = message?;
        let Ok(text) = message.to_text() else { continue };
        let Ok(event) = serde_json::from_str::<serde_json::Value>(text) else {
            continue;
        };
        match event["type"].as_str() {
            Some("result") => return Ok(()),
            Some("error") => bail!("run {id} ended: {event}"),
            _ => {}
        }
    }
    bail!("the events of run {id} closed before its last one")
}

/// Reads the run every 20 ms until it has ended.
async fn poll(client: &reqwest::Client, url: &str, key: Option<&str>, id: &str) -> anyhow::Result<()> {
    loop {
        let mut request = client.get(format!("{url}/v1/runs/{id}"));
        if let Some(key) = key {
            request = request.bearer_auth(key);
        }
        let run: serde_json::Value = request.send().await?.json().await?;
        match run["status"].as_str() {
            Some("succeeded") => return Ok(()),
            Some("failed" | "canceled") => bail!("run {id} ended {}", run["error"]),
            _ => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
}

/// The session figures: in process with the session's options, then each level of drones.
async fn sessions(args: &Args, batch: &EncodedBatch, workers: usize) -> anyhow::Result<()> {
    let alone = |options: &'static str| async move {
        let runner = same_work_as_the_service(workers);
        let options = RunOptions::from_json(options)?;
        let mut times = Vec::new();
        // The first runs warm the allocator and the workers up: not counted.
        for round in 0..25 {
            let started = Instant::now();
            runner
                .run_encoded(batch.clone(), DecodeLimits::default(), &options, &NoEvents)
                .await?;
            if round >= 5 {
                times.push(started.elapsed().as_secs_f64() * 1000.0);
            }
        }
        anyhow::Ok(times)
    };
    let with_motion = alone(r#"{"method": "gradient", "motion": {"enabled": true}}"#).await?;
    let without = alone(r#"{"method": "gradient"}"#).await?;
    println!(
        "in process, one batch at a time (20 runs): {:.1} ms p50, {:.1} ms p99 with motion (a session's batch); \
         {:.1} / {:.1} ms without",
        percentile(&with_motion, 0.5),
        percentile(&with_motion, 0.99),
        percentile(&without, 0.5),
        percentile(&without, 0.99)
    );
    println!(
        "\n| drones | decisions/s | received → decision p50 ms | p99 ms | its run in the service p50 ms | \
         p99 / in-process p50 | sent → decision p50 ms | p99 ms |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for &drones in &args.concurrency {
        let started = Instant::now();
        let mut tasks = tokio::task::JoinSet::new();
        for _ in 0..drones {
            let (url, key, batch, duration) = (args.url.clone(), args.key.clone(), batch.clone(), args.duration);
            tasks.spawn(async move { drone(&url, key.as_deref(), &batch, duration).await });
        }
        let mut decisions: Vec<Decided> = Vec::new();
        while let Some(done) = tasks.join_next().await {
            decisions.extend(done??);
        }
        let of = |f: fn(&Decided) -> f64| decisions.iter().map(f).collect::<Vec<f64>>();
        let (latency, run, client) = (of(|d| d.latency_ms), of(|d| d.run_ms), of(|d| d.client_ms));
        println!(
            "| {drones} | {:.2} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |",
            decisions.len() as f64 / started.elapsed().as_secs_f64(),
            percentile(&latency, 0.5),
            percentile(&latency, 0.99),
            percentile(&run, 0.5),
            percentile(&latency, 0.99) / percentile(&with_motion, 0.5),
            percentile(&client, 0.5),
            percentile(&client, 0.99),
        );
    }
    Ok(())
}

/// One batch's decision as a drone saw it.
struct Decided {
    /// Batch sent (its first byte) to decision received, at the client.
    client_ms: f64,
    /// Batch received to decision sent, as the server reports it.
    latency_ms: f64,
    /// The batch's run in the service (`timings_ms.total`).
    run_ms: f64,
}

/// One drone: opens a session, streams `batch` for `duration`, each after the decision
/// on the last; answers each batch's decision (the first, warming up, left out).
async fn drone(url: &str, key: Option<&str>, batch: &EncodedBatch, duration: Duration) -> anyhow::Result<Vec<Decided>> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Message;
    let client = reqwest::Client::new();
    let mut open = client
        .post(format!("{url}/v1/sessions"))
        .json(&serde_json::json!({"options": {"method": "gradient"}}));
    if let Some(key) = key {
        open = open.bearer_auth(key);
    }
    let session: serde_json::Value = open.send().await?.error_for_status()?.json().await?;
    let id = session["id"].as_str().context("the session has an id")?;
    let mut request = format!("{}/v1/sessions/{id}/stream", url.replacen("http", "ws", 1)).into_client_request()?;
    if let Some(key) = key {
        request
            .headers_mut()
            .insert("authorization", format!("Bearer {key}").parse()?);
    }
    let (mut socket, _) = tokio_tungstenite::connect_async(request).await?;
    let header = serde_json::json!({"frames": batch.frames.len(), "depth": batch.depth.len()}).to_string();
    let deadline = Instant::now() + duration;
    let mut decided = Vec::new();
    let mut first = true;
    while Instant::now() < deadline || first {
        let sent = Instant::now();
        socket.send(Message::Text(header.clone().into())).await?;
        for image in batch.frames.iter().chain(&batch.depth) {
            socket.send(Message::Binary(image.clone())).await?;
        }
        let event = loop {
            let message = socket.next().await.context("the stream closed")??;
            let Ok(text) = message.to_text() else { continue };
            let event: serde_json::Value = serde_json::from_str(text).unwrap_or_default();
            match event["type"].as_str() {
                Some("decision") => break event,
                Some("refused") => bail!("a batch was refused: {event}"),
                _ => {}
            }
        };
        if !first {
            decided.push(Decided {
                client_ms: sent.elapsed().as_secs_f64() * 1000.0,
                latency_ms: event["latency_ms"].as_f64().context("the decision has its latency")?,
                run_ms: event["run_ms"].as_f64().context("the decision has its run's time")?,
            });
        }
        first = false;
    }
    Ok(decided)
}

/// User and system CPU time of a process, all its threads (Linux, 100 ticks a second).
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}
