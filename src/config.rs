//! The command line: one clap struct per subcommand, every flag also read
//! from `SEESAY_<FLAG>` in the environment.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::pipeline::options::{DepthConvention, RequiredCoverage};
use crate::runner::ARTIFACT_NAMES;
use crate::secret::Secret;

/// seesay: where a delivery drone can safely drop its parcel (See&Say method).
#[derive(Debug, Parser)]
#[command(name = "seesay", version, about, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Log format on stderr.
    #[arg(long, env = "SEESAY_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text, global = true)]
    pub log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP and WebSocket service.
    Serve(Box<ServeArgs>),
    /// Run one batch offline and write its result and pictures to a folder.
    Run(RunArgs),
    /// Evaluate methods on a labelled dataset and write metrics and a report.
    Eval(EvalArgs),
    /// Generate a labelled synthetic dataset.
    Synth(SynthArgs),
    /// Make one synthetic batch, run it and print what came out.
    Demo(DemoArgs),
    /// Print the OpenAPI document.
    Openapi,
}

/// Which detector finds semantic hazards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DetectorKind {
    /// The local YOLOX detector when ONNX Runtime is found (--ort-lib or ORT_DYLIB_PATH), else none.
    Auto,
    None,
    /// The local YOLOX detector through ONNX Runtime (the shipped YOLOX-nano, or --detector-model).
    Yolox,
    /// DINO-X cloud API v2 (token from DINOX_API_TOKEN).
    Dinox,
    /// Roboflow Inference server, SAM3 text-prompted masks.
    #[value(name = "roboflow-sam3")]
    RoboflowSam3,
    /// Roboflow Inference server, Grounding DINO boxes.
    #[value(name = "roboflow-gdino")]
    RoboflowGdino,
}

/// Which VLM to call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VlmKind {
    None,
    /// An OpenAI-compatible chat-completions server (OpenAI, vLLM, Ollama, llama.cpp).
    Openai,
}

/// The name of the token-limit field in a chat-completions request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TokenLimitField {
    /// OpenAI reasoning models (o3) and vLLM.
    #[value(name = "max_completion_tokens")]
    MaxCompletionTokens,
    /// Ollama and older servers.
    #[value(name = "max_tokens")]
    MaxTokens,
}

/// The models and upstream services; shared by `serve`, `run`, `eval` and `demo`.
#[derive(Debug, Clone, Args)]
pub struct BackendArgs {
    /// Depth-Anything-V2-style ONNX model (image in, relative depth out). None: depth must be given.
    #[arg(long, env = "SEESAY_DEPTH_MODEL")]
    pub depth_model: Option<PathBuf>,
    /// ONNX Runtime shared library (libonnxruntime.so, 1.31.x); also read from ORT_DYLIB_PATH.
    #[arg(long, env = "SEESAY_ORT_LIB")]
    pub ort_lib: Option<PathBuf>,
    /// Short side of the depth model's input in pixels (rounded to a multiple of 14).
    #[arg(long, env = "SEESAY_DEPTH_INPUT", default_value_t = 518)]
    pub depth_input: u32,
    /// Threads ONNX Runtime may use for one inference.
    #[arg(long, env = "SEESAY_DEPTH_THREADS", default_value_t = 1)]
    pub depth_threads: usize,

    /// Detector of semantic hazards.
    #[arg(long, env = "SEESAY_DETECTOR", value_enum, default_value_t = DetectorKind::Auto)]
    pub detector: DetectorKind,
    /// A raw YOLOX ONNX export for --detector yolox (default: the shipped YOLOX-nano, 416×416, COCO).
    #[arg(long, env = "SEESAY_DETECTOR_MODEL")]
    pub detector_model: Option<PathBuf>,
    /// The class names of --detector-model, one a line in output order (default: the 80 COCO classes).
    #[arg(long, env = "SEESAY_DETECTOR_CLASSES")]
    pub detector_classes: Option<PathBuf>,
    /// Threads ONNX Runtime may use for one YOLOX inference.
    #[arg(long, env = "SEESAY_DETECTOR_THREADS", default_value_t = 1)]
    pub detector_threads: usize,
    /// YOLOX: also look at overlapping square tiles of this many frame pixels (small objects); 0: the whole frame only.
    #[arg(long, env = "SEESAY_DETECTOR_TILE", default_value_t = 0)]
    pub detector_tile: u32,
    /// YOLOX: a box overlapping a better box of its class by more than this IoU is dropped.
    #[arg(long, env = "SEESAY_DETECTOR_NMS_IOU", default_value_t = 0.45)]
    pub detector_nms_iou: f64,
    /// Base URL of the detector (default: the DINO-X cloud, or a Roboflow server on 127.0.0.1:9001).
    #[arg(long, env = "SEESAY_DETECTOR_URL")]
    pub detector_url: Option<String>,
    /// Longest wait for one detection pass, polling included (e.g. 60s).
    #[arg(long, env = "SEESAY_DETECTOR_TIMEOUT", value_parser = humantime::parse_duration, default_value = "60s")]
    pub detector_timeout: Duration,
    /// Detections scoring below this are ignored.
    #[arg(long, env = "SEESAY_DETECTOR_THRESHOLD", default_value_t = 0.25)]
    pub detector_threshold: f32,
    /// The prompt that finds the landing pad.
    #[arg(long, env = "SEESAY_PAD_PROMPT", default_value = "landing pad with H")]
    pub pad_prompt: String,
    /// DINO-X API token.
    #[arg(
        long = "dinox-api-token",
        env = "DINOX_API_TOKEN",
        hide_env_values = true,
        hide = true
    )]
    pub dinox_api_token: Option<Secret>,
    /// Roboflow API key (sent as api_key).
    #[arg(
        long = "roboflow-api-key",
        env = "ROBOFLOW_API_KEY",
        hide_env_values = true,
        hide = true
    )]
    pub roboflow_api_key: Option<Secret>,

    /// Vision-language model for the two agents.
    #[arg(long, env = "SEESAY_VLM", value_enum, default_value_t = VlmKind::None)]
    pub vlm: VlmKind,
    /// Base URL of the OpenAI-compatible server.
    #[arg(long, env = "SEESAY_VLM_URL", default_value = "https://api.openai.com/v1")]
    pub vlm_url: String,
    /// Model name.
    #[arg(long, env = "SEESAY_VLM_MODEL", default_value = "o3")]
    pub vlm_model: String,
    /// Longest wait for one VLM answer (e.g. 60s).
    #[arg(long, env = "SEESAY_VLM_TIMEOUT", value_parser = humantime::parse_duration, default_value = "60s")]
    pub vlm_timeout: Duration,
    /// Name of the token-limit field sent.
    #[arg(long, env = "SEESAY_VLM_TOKEN_FIELD", value_enum, default_value_t = TokenLimitField::MaxCompletionTokens)]
    pub vlm_token_field: TokenLimitField,
    /// Token limit of one answer.
    #[arg(long, env = "SEESAY_VLM_MAX_TOKENS", default_value_t = 8192)]
    pub vlm_max_tokens: u32,
    /// Temperature to send; none for reasoning models (o3 only allows 1).
    #[arg(long, env = "SEESAY_VLM_TEMPERATURE")]
    pub vlm_temperature: Option<f32>,
    /// Reasoning effort for o-series models (minimal, low, medium, high); none: not sent.
    #[arg(long, env = "SEESAY_VLM_REASONING_EFFORT")]
    pub vlm_reasoning_effort: Option<String>,
    /// Long side, in pixels, of the images sent to the VLM.
    #[arg(long, env = "SEESAY_VLM_IMAGE_SIZE", default_value_t = 1024)]
    pub vlm_image_size: u32,
    /// OpenAI API key.
    #[arg(long = "openai-api-key", env = "OPENAI_API_KEY", hide_env_values = true, hide = true)]
    pub openai_api_key: Option<Secret>,
}

/// `seesay serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "SEESAY_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Folder of the SQLite file and the stored pictures.
    #[arg(long, env = "SEESAY_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Keep the runs and sessions in this Postgres database, postgres://user:password@host/db
    /// (shared by every replica), instead of the SQLite file in --data-dir.
    #[arg(long, env = "SEESAY_DATABASE_URL")]
    pub database_url: Option<Secret>,
    /// With --database-url: how long a replica's claim on a run holds unless renewed (it
    /// renews three times a lease); a replica that dies has its runs re-run elsewhere after it.
    #[arg(long, env = "SEESAY_RUN_LEASE", value_parser = humantime::parse_duration, default_value = "10s")]
    pub run_lease: Duration,
    /// Keep the posted images and the pictures in an object store, s3://bucket/prefix
    /// (region, credentials and endpoint from the AWS_* variables), instead of --data-dir.
    #[arg(long, env = "SEESAY_BLOB_STORE")]
    pub blob_store: Option<String>,
    /// CPU workers (default: the number of cores).
    #[arg(long, env = "SEESAY_WORKERS")]
    pub workers: Option<usize>,
    /// The most runs accepted and not yet finished; one more is answered 429.
    #[arg(long, env = "SEESAY_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Largest request body in bytes (suffixes KiB, MiB, GiB allowed).
    #[arg(long, env = "SEESAY_MAX_BODY", value_parser = parse_size, default_value = "64MiB")]
    pub max_body: usize,
    /// The most pixels one frame may have.
    #[arg(long, env = "SEESAY_MAX_FRAME_PIXELS", default_value_t = 40_000_000)]
    pub max_frame_pixels: u64,
    /// The most pixels the frames of one batch may have together.
    #[arg(long, env = "SEESAY_MAX_BATCH_PIXELS", default_value_t = crate::pipeline::decode::DEFAULT_MAX_BATCH_PIXELS)]
    pub max_batch_pixels: u64,
    /// Memory the posted bodies and the runs under way may hold (e.g. 1GiB); default a
    /// quarter of the machine's or the cgroup's memory, at least 256MiB.
    #[arg(long, env = "SEESAY_MEMORY_BUDGET", value_parser = parse_size)]
    pub memory_budget: Option<usize>,
    /// Comma-separated API keys; none: the API is open.
    #[arg(long, env = "SEESAY_API_KEYS", hide_env_values = true)]
    pub api_keys: Option<Secret>,
    /// Delete runs older than this (e.g. 7d); none: keep all.
    #[arg(long, env = "SEESAY_RETENTION", value_parser = humantime::parse_duration)]
    pub retention: Option<Duration>,
    /// Close a session left this long without a batch (e.g. 10m).
    #[arg(long, env = "SEESAY_SESSION_IDLE", value_parser = humantime::parse_duration, default_value = "10m")]
    pub session_idle: Duration,
    /// How long running stages may finish after SIGTERM or Ctrl-C.
    #[arg(long, env = "SEESAY_SHUTDOWN_GRACE", value_parser = humantime::parse_duration, default_value = "10s")]
    pub shutdown_grace: Duration,
    /// The most client connections open at once; one more is answered 503 and closed.
    #[arg(long, env = "SEESAY_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// The most WebSocket subscribers at once; one more upgrade is answered 503.
    #[arg(long, env = "SEESAY_MAX_SUBSCRIBERS", default_value_t = 256)]
    pub max_subscribers: usize,
    /// A client that has not sent its request headers within this is disconnected.
    #[arg(long, env = "SEESAY_HEADER_READ_TIMEOUT", value_parser = humantime::parse_duration, default_value = "30s")]
    pub header_read_timeout: Duration,
    /// A client that has not sent a whole request body within this is answered 408 and its
    /// body dropped (a trickled upload would hold a connection and its memory for ever).
    #[arg(long, env = "SEESAY_BODY_READ_TIMEOUT", value_parser = humantime::parse_duration, default_value = "60s")]
    pub body_read_timeout: Duration,
    /// Comma-separated origins allowed by CORS; none: CORS closed.
    #[arg(long, env = "SEESAY_CORS_ORIGINS")]
    pub cors_origins: Option<String>,
    /// Comma-separated pictures drawn at every run's end (e.g. `overlay,ranked_overlay`,
    /// or `all`); the others are drawn when first fetched. The masks always are.
    #[arg(long, env = "SEESAY_EAGER_ARTIFACTS", value_parser = parse_artifact_names, default_value = "")]
    pub eager_artifacts: EagerArtifacts,
    #[command(flatten)]
    pub backends: BackendArgs,
}

/// `seesay run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Frames, oldest first; the last is the decision frame (`--frame a.png b.png` or the flag repeated).
    #[arg(long = "frame", required = true, num_args = 1..)]
    pub frames: Vec<PathBuf>,
    /// Depth maps, one per frame (8- or 16-bit grayscale PNG).
    #[arg(long = "depth", num_args = 1..)]
    pub depth: Vec<PathBuf>,
    /// Semantic hazard mask of the decision frame (PNG, >= 128 = unsafe), instead of a detector.
    #[arg(long, env = "SEESAY_HAZARD_MASK")]
    pub hazard_mask: Option<PathBuf>,
    /// Run options as JSON, or @file.json.
    #[arg(long, env = "SEESAY_OPTIONS")]
    pub options: Option<String>,
    /// Ways the run must look, comma-separated (depth, elevation, semantic, vlm, motion):
    /// one it did not gives no zone and no pad verdict. Replaces the options' `require`.
    #[arg(long, env = "SEESAY_REQUIRE", value_delimiter = ',', value_parser = parse_required_coverage)]
    pub require: Option<Vec<RequiredCoverage>>,
    /// Output folder for result.json and the pictures.
    #[arg(long, env = "SEESAY_OUT")]
    pub out: PathBuf,
    /// The most pixels one frame may have.
    #[arg(long, env = "SEESAY_MAX_FRAME_PIXELS", default_value_t = 40_000_000)]
    pub max_frame_pixels: u64,
    /// The most pixels the frames of one batch may have together.
    #[arg(long, env = "SEESAY_MAX_BATCH_PIXELS", default_value_t = crate::pipeline::decode::DEFAULT_MAX_BATCH_PIXELS)]
    pub max_batch_pixels: u64,
    #[command(flatten)]
    pub backends: BackendArgs,
}

/// `seesay eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Dataset folder: one folder per batch (frame_N.png, depth_N.png, gt_unsafe.png, scene.json).
    #[arg(long, env = "SEESAY_DATASET")]
    pub dataset: PathBuf,
    /// Methods, comma-separated (e.g. gradient,seesay).
    #[arg(long, env = "SEESAY_METHOD", value_delimiter = ',', required = true)]
    pub method: Vec<String>,
    /// Runs per batch for stochastic methods (VLM, detector).
    #[arg(long, env = "SEESAY_RUNS", default_value_t = 1)]
    pub runs: u32,
    /// Batches evaluated at once.
    #[arg(long, env = "SEESAY_JOBS")]
    pub jobs: Option<usize>,
    /// Run options applied to every batch (JSON or @file.json).
    #[arg(long, env = "SEESAY_OPTIONS")]
    pub options: Option<String>,
    /// Output folder.
    #[arg(long, env = "SEESAY_OUT")]
    pub out: PathBuf,
    /// The dataset holds sequences (`seesay synth --sequence`): decide each by a session,
    /// batch by batch, against independent runs.
    #[arg(long, env = "SEESAY_SESSIONS")]
    pub sessions: bool,
    /// Tell every run a wrong pose: the batch's true camera with this added, e.g.
    /// `altitude=1.15,pitch=4,roll=-2` (the altitude a factor, pitch and roll in degrees);
    /// the zones are scored where they truly are and the report says how the runs found
    /// the pose.
    #[arg(long, env = "SEESAY_POSE_ERROR")]
    pub pose_error: Option<crate::eval::pose_error::PoseError>,
    #[command(flatten)]
    pub backends: BackendArgs,
}

/// `seesay synth`.
#[derive(Debug, Clone, Args)]
pub struct SynthArgs {
    /// Output folder (one folder per batch, or per sequence).
    #[arg(long, env = "SEESAY_OUT")]
    pub out: PathBuf,
    /// Number of batches (or of sequences, with `--sequence`).
    #[arg(long, env = "SEESAY_SCENES", default_value_t = 24)]
    pub scenes: usize,
    /// Seed; the same seed gives the same files.
    #[arg(long, env = "SEESAY_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Frame size, WxH.
    #[arg(long, env = "SEESAY_SIZE", default_value = "1280x720", value_parser = parse_frame_size)]
    pub size: (u32, u32),
    /// Frames per batch.
    #[arg(long, env = "SEESAY_FRAMES", default_value_t = 5)]
    pub frames: usize,
    /// How the depth maps are written: larger-is-nearer, larger-is-farther or millimetres.
    #[arg(long, env = "SEESAY_DEPTH_CONVENTION", default_value = "larger-is-nearer", value_parser = parse_depth_convention)]
    pub depth_convention: DepthConvention,
    /// How the frames are written: png (lossless) or jpeg (quality 90, as drone cameras send them).
    #[arg(long, env = "SEESAY_FRAME_FORMAT", value_enum, default_value_t = FrameFormat::Png)]
    pub frame_format: FrameFormat,
    /// Bend the depth smoothly, as a monocular depth model does: `AMPLITUDE[:SIGMA_PX]`,
    /// the z-depth times `1 + AMPLITUDE·f`, `f` blurred noise with `|f| ≤ 1` (blur
    /// default 200 px at 1280 wide). Single batches only.
    #[arg(long, env = "SEESAY_DEPTH_DISTORTION")]
    pub depth_distortion: Option<crate::eval::synth::distortion::DepthDistortion>,
    /// Write sequences instead: `--scenes` hovers of this many batches each (a batch a
    /// second, each the last `--frames` frames), for `seesay eval --sessions`.
    #[arg(long, env = "SEESAY_SEQUENCE")]
    pub sequence: Option<usize>,
}

/// The file format of the frames `seesay synth` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FrameFormat {
    Png,
    Jpeg,
}

fn parse_depth_convention(text: &str) -> Result<DepthConvention, String> {
    serde_json::from_value(serde_json::Value::String(text.to_string()))
        .map_err(|_| format!("{text:?} is not larger-is-nearer, larger-is-farther or millimetres"))
}

fn parse_required_coverage(text: &str) -> Result<RequiredCoverage, String> {
    let known: Vec<&str> = RequiredCoverage::ALL.iter().map(|kind| kind.name()).collect();
    RequiredCoverage::parse(text.trim()).ok_or_else(|| format!("{text:?} is not one of {}", known.join(", ")))
}

/// `seesay demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Where to write the batch, result.json and the pictures (written over by each demo).
    #[arg(long, env = "SEESAY_OUT", default_value = "seesay-demo")]
    pub out: PathBuf,
    /// Seed of the synthetic batch.
    #[arg(long, env = "SEESAY_SEED", default_value_t = 7)]
    pub seed: u64,
    #[command(flatten)]
    pub backends: BackendArgs,
}

/// Parses `1048576`, `512KiB`, `64MiB`, `1GiB` (also KB/MB/GB as powers of 1024).
/// `--eager-artifacts`: which pictures a run draws at its end.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EagerArtifacts {
    All,
    Only(Vec<&'static str>),
}

/// Parses `--eager-artifacts`: `all`, or artifact names separated by commas (may be empty).
pub fn parse_artifact_names(text: &str) -> Result<EagerArtifacts, String> {
    if text.trim() == "all" {
        return Ok(EagerArtifacts::All);
    }
    let names = text
        .split(',')
        .map(str::trim)
        .filter(|name| !name.is_empty())
        .map(|name| {
            ARTIFACT_NAMES
                .iter()
                .find(|known| **known == name)
                .copied()
                .ok_or_else(|| format!("{name:?} is not a picture; the names are {}", ARTIFACT_NAMES.join(", ")))
        })
        .collect::<Result<_, _>>()?;
    Ok(EagerArtifacts::Only(names))
}

pub fn parse_size(text: &str) -> Result<usize, String> {
    let t = text.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (digits, unit) = t.split_at(split);
    let n: usize = digits
        .parse()
        .map_err(|_| format!("{text:?} is not a size like 64MiB"))?;
    let factor: usize = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" | "kib" => 1 << 10,
        "m" | "mb" | "mib" => 1 << 20,
        "g" | "gb" | "gib" => 1 << 30,
        other => return Err(format!("unknown size unit {other:?} (use KiB, MiB or GiB)")),
    };
    n.checked_mul(factor).ok_or_else(|| format!("{text:?} is too large"))
}

/// Parses `WxH`.
pub fn parse_frame_size(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{text:?} is not WxH"))?;
    let w: u32 = w.trim().parse().map_err(|_| format!("{text:?} is not WxH"))?;
    let h: u32 = h.trim().parse().map_err(|_| format!("{text:?} is not WxH"))?;
    if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
        return Err(format!("{text:?}: width and height must be from 16 to 8192"));
    }
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_binary_suffixes() {
        assert_eq!(parse_size("64MiB").unwrap(), 64 << 20);
        assert_eq!(parse_size("1024").unwrap(), 1024);
        assert_eq!(parse_size("2 GiB").unwrap(), 2 << 30);
        assert!(parse_size("lots").is_err());
        assert!(parse_size("3 parsecs").is_err());
    }

    #[test]
    fn frame_sizes_parse_as_w_by_h() {
        assert_eq!(parse_frame_size("640x360").unwrap(), (640, 360));
        assert!(parse_frame_size("640").is_err());
        assert!(parse_frame_size("1x1").is_err());
    }

    #[test]
    fn the_command_line_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }

    #[test]
    fn run_takes_the_kinds_it_requires_comma_separated() {
        let parse = |require: &str| {
            Cli::try_parse_from(["seesay", "run", "--frame", "f.png", "--out", "o", "--require", require]).map(|cli| {
                match cli.command {
                    Command::Run(args) => args.require,
                    _ => None,
                }
            })
        };
        assert_eq!(
            parse("elevation,semantic").unwrap(),
            Some(vec![RequiredCoverage::Elevation, RequiredCoverage::Semantic])
        );
        let refused = parse("depth,colour").unwrap_err().to_string();
        assert!(refused.contains("colour") && refused.contains("motion"), "{refused}");
    }

    #[test]
    fn the_parsed_configuration_prints_without_its_secrets() {
        let cli = Cli::try_parse_from([
            "seesay",
            "serve",
            "--api-keys",
            "key-one,key-two",
            "--dinox-api-token",
            "dinox-secret",
            "--openai-api-key",
            "sk-secret",
            "--roboflow-api-key",
            "rf-secret",
        ])
        .unwrap();
        let shown = format!("{cli:?}");
        for secret in ["key-one", "dinox-secret", "sk-secret", "rf-secret"] {
            assert!(!shown.contains(secret), "{secret} in {shown}");
        }
    }
}
