//! Bad input against the real server: every malformed request gets the right 4xx as
//! `application/problem+json` with a detail naming the problem, never a 5xx; afterwards the
//! server is alive and a run made before is intact.
//!
//! The cases are one table, each row named; the test prints how many were tried and held.

mod service_support;

use std::time::Duration;

use serde_json::{json, Value};
use service_support::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const W: u32 = 64;
const H: u32 = 48;

/// What a case sends.
enum Send {
    /// `POST /v1/runs{query}` with these multipart parts.
    Multipart { query: &'static str, parts: Vec<Part> },
    /// `POST /v1/runs` with this content type (none: no header) and body.
    Body {
        content_type: Option<&'static str>,
        body: Vec<u8>,
    },
    /// A request line and body sent byte for byte over TCP (no client-side URL
    /// normalisation, so `..`, `%2F` and `%00` reach the server as written).
    /// `{run}` is replaced by the id of the good run.
    Raw {
        method: &'static str,
        target: String,
        body: Vec<u8>,
    },
}

/// One bad request and the answer it must get.
struct Case {
    name: &'static str,
    send: Send,
    status: u16,
    /// Words the problem's detail must contain (case-insensitive).
    detail: &'static str,
}

fn frame() -> Part {
    Part::png("frame", frame_png(W, H, 0))
}

fn options_text(text: &str) -> Part {
    Part {
        name: "options",
        content_type: "application/json",
        bytes: text.as_bytes().to_vec(),
    }
}

fn with_options(options: Value) -> Send {
    Send::Multipart {
        query: "",
        parts: vec![frame(), Part::json("options", &options)],
    }
}

fn with_options_text(text: &str) -> Send {
    Send::Multipart {
        query: "",
        parts: vec![frame(), options_text(text)],
    }
}

fn get(target: impl Into<String>) -> Send {
    Send::Raw {
        method: "GET",
        target: target.into(),
        body: Vec::new(),
    }
}

fn json_body(value: Value) -> Send {
    Send::Body {
        content_type: Some("application/json"),
        body: value.to_string().into_bytes(),
    }
}

fn b64(bytes: &[u8]) -> String {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn push_chunk(png: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    png.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut chunk = kind.to_vec();
    chunk.extend_from_slice(data);
    png.extend_from_slice(&chunk);
    png.extend_from_slice(&crc32fast::hash(&chunk).to_be_bytes());
}

/// A small PNG whose header claims `width × height` RGB pixels (an empty image data chunk).
fn png_header_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    push_chunk(&mut png, b"IHDR", &ihdr);
    push_chunk(&mut png, b"IDAT", &[]);
    push_chunk(&mut png, b"IEND", &[]);
    png
}

/// An 8-bit RGB image as PNG: colour, so not a valid depth map.
fn rgb_png(width: u32, height: u32) -> Vec<u8> {
    frame_png(width, height, 3)
}

fn cases() -> Vec<Case> {
    let mut truncated = frame_png(W, H, 0);
    truncated.truncate(truncated.len() / 2);
    let labels: serde_json::Map<String, Value> = (0..300).map(|i| (format!("k{i}"), json!("v"))).collect();
    let multipart = |query: &'static str, parts: Vec<Part>| Send::Multipart { query, parts };
    vec![
        // --- the batch ---
        Case {
            name: "no frame part",
            send: multipart("", vec![Part::json("options", &json!({}))]),
            status: 400,
            detail: "1 to 16 frames, got 0",
        },
        Case {
            name: "no parts at all",
            send: multipart("", vec![]),
            status: 400,
            detail: "frames, got 0",
        },
        Case {
            name: "bytes that are no image",
            send: multipart("", vec![Part::png("frame", b"hello, not a picture".to_vec())]),
            status: 400,
            detail: "frame 1 is not a decodable",
        },
        Case {
            name: "truncated PNG",
            send: multipart("", vec![Part::png("frame", truncated)]),
            status: 400,
            detail: "frame 1 is not a decodable",
        },
        Case {
            name: "PNG header claiming 60000x60000",
            send: multipart("", vec![Part::png("frame", png_header_claiming(60_000, 60_000))]),
            status: 400,
            detail: "60000x60000 pixels, more than the limit",
        },
        Case {
            name: "PNG header just over --max-frame-pixels",
            send: multipart("", vec![Part::png("frame", png_header_claiming(1001, 1000))]),
            status: 400,
            detail: "more than the limit of 1000000",
        },
        Case {
            name: "PNG header claiming 0x0",
            send: multipart("", vec![Part::png("frame", png_header_claiming(0, 0))]),
            status: 400,
            detail: "frame 1",
        },
        Case {
            name: "empty frame part",
            send: multipart("", vec![Part::png("frame", Vec::new())]),
            status: 400,
            detail: "frame 1 is not a decodable",
        },
        Case {
            name: "17 frames",
            send: multipart("", (0..17).map(|_| frame()).collect()),
            status: 400,
            detail: "1 to 16 frames, got 17",
        },
        Case {
            name: "frames of different sizes",
            send: multipart("", vec![frame(), Part::png("frame", frame_png(W + 2, H, 0))]),
            status: 400,
            detail: "frame 2 is 66x48, but frame 1 is 64x48",
        },
        Case {
            name: "second frame no image",
            send: multipart("", vec![frame(), Part::png("frame", vec![0xFF; 40])]),
            status: 400,
            detail: "frame 2",
        },
        Case {
            name: "depth of the wrong size",
            send: multipart("", vec![frame(), Part::png("depth", depth_png(W, H + 1))]),
            status: 400,
            detail: "depth 1 is 64x49, but frame 1 is 64x48",
        },
        Case {
            name: "fewer depth maps than frames",
            send: multipart("", vec![frame(), frame(), Part::png("depth", depth_png(W, H))]),
            status: 400,
            detail: "got 1 depth maps for 2 frames",
        },
        Case {
            name: "more depth maps than frames",
            send: multipart(
                "",
                vec![
                    frame(),
                    Part::png("depth", depth_png(W, H)),
                    Part::png("depth", depth_png(W, H)),
                ],
            ),
            status: 400,
            detail: "got 2 depth maps for 1 frames",
        },
        Case {
            name: "depth in colour",
            send: multipart("", vec![frame(), Part::png("depth", rgb_png(W, H))]),
            status: 400,
            detail: "depth 1 must be an 8- or 16-bit grayscale PNG",
        },
        Case {
            name: "depth that is no image",
            send: multipart("", vec![frame(), Part::png("depth", b"0,1,2,3".to_vec())]),
            status: 400,
            detail: "depth 1 is not a decodable",
        },
        Case {
            name: "empty depth part",
            send: multipart("", vec![frame(), Part::png("depth", Vec::new())]),
            status: 400,
            detail: "depth 1",
        },
        Case {
            name: "unknown multipart part",
            send: multipart("", vec![frame(), Part::png("thumbnail", frame_png(8, 8, 0))]),
            status: 400,
            detail: "unknown part \"thumbnail\"",
        },
        Case {
            name: "a URL part",
            send: multipart(
                "",
                vec![
                    frame(),
                    Part {
                        name: "frame_url",
                        content_type: "text/plain",
                        bytes: b"http://127.0.0.1:9/x.png".to_vec(),
                    },
                ],
            ),
            status: 400,
            detail: "unknown part \"frame_url\"",
        },
        Case {
            name: "options part twice",
            send: multipart(
                "",
                vec![
                    frame(),
                    Part::json("options", &json!({})),
                    Part::json("options", &json!({})),
                ],
            ),
            status: 400,
            detail: "options part may appear only once",
        },
        // --- the options ---
        Case {
            name: "options not JSON",
            send: with_options_text("eta=0.5"),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "options an array",
            send: with_options(json!([0.5])),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "options a string",
            send: with_options(json!("gradient")),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "options empty part",
            send: with_options_text(""),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "eta out of range",
            send: with_options(json!({"eta": 1.5})),
            status: 422,
            detail: "eta must be in (0, 1]",
        },
        Case {
            name: "eta NaN (not JSON)",
            send: with_options_text(r#"{"eta": NaN}"#),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "eta infinite (1e400)",
            send: with_options_text(r#"{"eta": 1e400}"#),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "radius_px huge",
            send: with_options(json!({"radius_px": 1e300})),
            status: 422,
            detail: "radius_px",
        },
        Case {
            name: "top_k over u64",
            send: with_options_text(r#"{"top_k": 99999999999999999999999}"#),
            status: 422,
            detail: "top_k",
        },
        Case {
            name: "top_k negative",
            send: with_options(json!({"top_k": -1})),
            status: 422,
            detail: "top_k",
        },
        Case {
            name: "top_n above 100",
            send: with_options(json!({"top_n": 101})),
            status: 422,
            detail: "top_n must be from 1 to 100, got 101",
        },
        Case {
            name: "eta a string",
            send: with_options(json!({"eta": "high"})),
            status: 422,
            detail: "eta",
        },
        Case {
            name: "unknown key",
            send: with_options(json!({"etaa": 0.9})),
            status: 422,
            detail: "etaa",
        },
        Case {
            name: "unknown gradient key",
            send: with_options(json!({"gradient": {"sigmaa": 1}})),
            status: 422,
            detail: "sigmaa",
        },
        Case {
            name: "unknown method",
            send: with_options(json!({"method": "magic"})),
            status: 422,
            detail: "magic",
        },
        Case {
            name: "even gradient window",
            send: with_options(json!({"gradient": {"window": 4}})),
            status: 422,
            detail: "gradient.window",
        },
        Case {
            name: "gradient sigma zero",
            send: with_options(json!({"gradient": {"sigma": 0}})),
            status: 422,
            detail: "gradient.sigma",
        },
        Case {
            name: "vlm_samples 0",
            send: with_options(json!({"vlm_samples": 0})),
            status: 422,
            detail: "vlm_samples",
        },
        Case {
            name: "refine_rounds 6",
            send: with_options(json!({"refine_rounds": 6})),
            status: 422,
            detail: "refine_rounds",
        },
        Case {
            name: "preference of a megabyte",
            send: with_options(json!({"preference": "x".repeat(1 << 20)})),
            status: 422,
            detail: "preference is 1048576 characters long",
        },
        Case {
            name: "300 labels",
            send: with_options(json!({"labels": labels})),
            status: 422,
            detail: "at most 16 pairs, got 300",
        },
        Case {
            name: "label key with a colon",
            send: with_options(json!({"labels": {"a:b": "c"}})),
            status: 422,
            detail: "label keys",
        },
        Case {
            name: "label value not a string",
            send: with_options(json!({"labels": {"drone_id": 7}})),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "no prompts",
            send: with_options(json!({"prompts": []})),
            status: 422,
            detail: "prompts must hold 1 to",
        },
        Case {
            name: "pad box outside the frame",
            send: with_options(json!({"pad_bbox": [50, 10, 30, 20]})),
            status: 422,
            detail: "pad_bbox [50.0, 10.0, 30.0, 20.0] reaches outside the 64x48 frame",
        },
        Case {
            name: "pad box negative",
            send: with_options(json!({"pad_bbox": [-1, 0, 5, 5]})),
            status: 422,
            detail: "pad_bbox",
        },
        Case {
            name: "pad box under a pixel (its lattice would have 10^11 circles)",
            send: with_options(json!({"pad_bbox": [0, 0, 0.001, 0.001]})),
            status: 422,
            detail: "pad_bbox must be [x, y, w, h] in pixels with x, y >= 0 and w, h >= 1",
        },
        Case {
            name: "pad box of three numbers",
            send: with_options(json!({"pad_bbox": [1, 2, 3]})),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "unknown depth convention",
            send: with_options(json!({"depth_convention": "sideways"})),
            status: 422,
            detail: "sideways",
        },
        Case {
            name: "a URL as an option",
            send: with_options(json!({"frame_url": "http://127.0.0.1:9/frame.png"})),
            status: 422,
            detail: "frame_url",
        },
        // --- the query of POST ---
        Case {
            name: "wait over 120",
            send: multipart("?wait=121", vec![frame()]),
            status: 400,
            detail: "wait must be from 0 to 120 seconds, got 121",
        },
        Case {
            name: "wait negative",
            send: multipart("?wait=-1", vec![frame()]),
            status: 400,
            detail: "wait",
        },
        Case {
            name: "wait not a number",
            send: multipart("?wait=soon", vec![frame()]),
            status: 400,
            detail: "wait",
        },
        Case {
            name: "wait huge",
            send: multipart("?wait=99999999999999999999999", vec![frame()]),
            status: 400,
            detail: "wait",
        },
        Case {
            name: "unknown query parameter on POST",
            send: multipart("?callback=http://127.0.0.1:9/", vec![frame()]),
            status: 400,
            detail: "callback",
        },
        // --- the body's form ---
        Case {
            name: "text/plain body",
            send: Send::Body {
                content_type: Some("text/plain"),
                body: b"frame".to_vec(),
            },
            status: 415,
            detail: "Content-Type text/plain is not supported",
        },
        Case {
            name: "image/png body",
            send: Send::Body {
                content_type: Some("image/png"),
                body: frame_png(W, H, 0),
            },
            status: 415,
            detail: "image/png is not supported",
        },
        Case {
            name: "no content type",
            send: Send::Body {
                content_type: None,
                body: frame_png(W, H, 0),
            },
            status: 415,
            detail: "no Content-Type",
        },
        Case {
            name: "form-urlencoded body",
            send: Send::Body {
                content_type: Some("application/x-www-form-urlencoded"),
                body: b"frame=1".to_vec(),
            },
            status: 415,
            detail: "application/x-www-form-urlencoded",
        },
        Case {
            name: "multipart without boundary",
            send: Send::Body {
                content_type: Some("multipart/form-data"),
                body: b"--x\r\n\r\n--x--".to_vec(),
            },
            status: 400,
            detail: "boundary",
        },
        Case {
            name: "multipart with a foreign boundary",
            send: Send::Body {
                content_type: Some("multipart/form-data; boundary=abc"),
                body: b"--xyz\r\nnonsense".to_vec(),
            },
            status: 400,
            detail: "multipart",
        },
        Case {
            name: "multipart cut off in a part",
            send: Send::Body {
                content_type: Some("multipart/form-data; boundary=abc"),
                body: b"--abc\r\nContent-Disposition: form-data; name=\"frame\"\r\n\r\n\x89PNG".to_vec(),
            },
            status: 400,
            detail: "field \"frame\" received with incomplete data",
        },
        Case {
            name: "body over --max-body",
            send: multipart("", vec![Part::png("frame", vec![7; 3 << 20])]),
            status: 413,
            detail: "larger than the limit of 2 MiB (--max-body)",
        },
        Case {
            name: "JSON body that is no JSON",
            send: Send::Body {
                content_type: Some("application/json"),
                body: b"{frames: [".to_vec(),
            },
            status: 400,
            detail: "the JSON body is not a batch",
        },
        Case {
            name: "JSON without frames",
            send: json_body(json!({"options": {}})),
            status: 400,
            detail: "frames",
        },
        Case {
            name: "JSON with bad base64",
            send: json_body(json!({"frames": ["not base64!"]})),
            status: 400,
            detail: "frames[0] is not base64",
        },
        Case {
            name: "JSON with bad base64 depth",
            send: json_body(json!({"frames": [b64(&frame_png(W, H, 0))], "depth": ["%%%"]})),
            status: 400,
            detail: "depth[0] is not base64",
        },
        Case {
            name: "JSON frames not strings",
            send: json_body(json!({"frames": [1, 2]})),
            status: 400,
            detail: "the JSON body is not a batch",
        },
        Case {
            name: "JSON base64 of text",
            send: json_body(json!({"frames": [b64(b"plain text")]})),
            status: 400,
            detail: "frame 1 is not a decodable",
        },
        Case {
            name: "JSON empty frame list",
            send: json_body(json!({"frames": []})),
            status: 400,
            detail: "frames, got 0",
        },
        Case {
            name: "JSON unknown field",
            send: json_body(json!({"frames": [], "frame_urls": ["http://127.0.0.1:9/"]})),
            status: 400,
            detail: "frame_urls",
        },
        Case {
            name: "JSON invalid options",
            send: json_body(json!({"frames": [b64(&frame_png(W, H, 0))], "options": {"eta": 0}})),
            status: 422,
            detail: "eta must be in (0, 1]",
        },
        Case {
            name: "JSON options not an object",
            send: json_body(json!({"frames": [b64(&frame_png(W, H, 0))], "options": 5})),
            status: 422,
            detail: "options are not valid",
        },
        Case {
            name: "JSON depth count mismatch",
            send: json_body(
                json!({"frames": [b64(&frame_png(W, H, 0))], "depth": [b64(&depth_png(W, H)), b64(&depth_png(W, H))]}),
            ),
            status: 400,
            detail: "got 2 depth maps for 1 frames",
        },
        Case {
            name: "multipart/mixed body",
            send: Send::Body {
                content_type: Some("multipart/mixed; boundary=abc"),
                body: b"--abc--".to_vec(),
            },
            status: 415,
            detail: "multipart/mixed",
        },
        Case {
            name: "JSON body over --max-body",
            send: json_body(json!({"frames": ["A".repeat(3 << 20)]})),
            status: 413,
            detail: "larger than the limit of 2 MiB (--max-body)",
        },
        Case {
            name: "10000 tiny frame parts",
            send: multipart("", (0..10_000).map(|_| Part::png("frame", vec![1])).collect()),
            status: 400,
            detail: "1 to 16 frames, got 10000",
        },
        // --- listing ---
        Case {
            name: "limit negative",
            send: get("/v1/runs?limit=-1"),
            status: 400,
            detail: "limit must be from 1 to 500, got \"-1\"",
        },
        Case {
            name: "limit zero",
            send: get("/v1/runs?limit=0"),
            status: 400,
            detail: "limit must be from 1 to 500",
        },
        Case {
            name: "limit huge",
            send: get("/v1/runs?limit=18446744073709551616"),
            status: 400,
            detail: "limit must be from 1 to 500",
        },
        Case {
            name: "limit not a number",
            send: get("/v1/runs?limit=ten"),
            status: 400,
            detail: "limit must be from 1 to 500, got \"ten\"",
        },
        Case {
            name: "unknown status",
            send: get("/v1/runs?status=done"),
            status: 400,
            detail: "status \"done\" is unknown",
        },
        Case {
            name: "label without a colon",
            send: get("/v1/runs?label=drone_id"),
            status: 400,
            detail: "label \"drone_id\" must be key:value",
        },
        Case {
            name: "bad cursor",
            send: get("/v1/runs?cursor=bm9wZQ"),
            status: 400,
            detail: "cursor is not one this service gave out",
        },
        Case {
            name: "cursor not base64",
            send: get("/v1/runs?cursor=%27%3B--"),
            status: 400,
            detail: "cursor",
        },
        Case {
            name: "unknown list parameter",
            send: get("/v1/runs?sort=asc"),
            status: 400,
            detail: "unknown query parameter \"sort\"",
        },
        Case {
            name: "bad percent-encoding in query",
            send: get("/v1/runs?status=%ZZ"),
            status: 400,
            detail: "status",
        },
        // --- run ids and artifact names ---
        Case {
            name: "run id no UUID",
            send: get("/v1/runs/12345"),
            status: 404,
            detail: "there is no run \"12345\" (run ids are UUIDs)",
        },
        Case {
            name: "run id with quotes and SQL",
            send: get("/v1/runs/'%20OR%201=1--"),
            status: 404,
            detail: "run ids are UUIDs",
        },
        Case {
            name: "unknown run UUID",
            send: get("/v1/runs/0190a000-0000-7000-8000-000000000000"),
            status: 404,
            detail: "there is no run 0190a000-0000-7000-8000-000000000000",
        },
        Case {
            name: "delete with no UUID",
            send: Send::Raw {
                method: "DELETE",
                target: "/v1/runs/abc".into(),
                body: Vec::new(),
            },
            status: 404,
            detail: "run ids are UUIDs",
        },
        Case {
            name: "delete unknown run",
            send: Send::Raw {
                method: "DELETE",
                target: "/v1/runs/0190a000-0000-7000-8000-000000000001".into(),
                body: Vec::new(),
            },
            status: 404,
            detail: "there is no run",
        },
        Case {
            name: "artifact of a run id no UUID",
            send: get("/v1/runs/..%2F..%2Fseesay.db/artifacts/safety_map"),
            status: 404,
            detail: "run ids are UUIDs",
        },
        Case {
            name: "unknown artifact name",
            send: get("/v1/runs/{run}/artifacts/thumbnail"),
            status: 404,
            detail: "there is no artifact called \"thumbnail\"",
        },
        Case {
            name: "artifact name with ..",
            send: get("/v1/runs/{run}/artifacts/..%2F..%2Fseesay.db"),
            status: 404,
            detail: "there is no artifact called \"../../seesay.db\"",
        },
        Case {
            name: "artifact name %2e%2e",
            send: get("/v1/runs/{run}/artifacts/%2e%2e"),
            status: 404,
            detail: "there is no artifact called \"..\"",
        },
        Case {
            name: "artifact path with raw ../",
            send: get("/v1/runs/{run}/artifacts/../../../seesay.db"),
            status: 404,
            detail: "",
        },
        Case {
            name: "artifact name with NUL",
            send: get("/v1/runs/{run}/artifacts/safety_map%00.png"),
            status: 404,
            detail: "there is no artifact called",
        },
        Case {
            name: "artifact name with a slash",
            send: get("/v1/runs/{run}/artifacts/safety_map%2F..%2F..%2F..%2Fseesay.db"),
            status: 404,
            detail: "there is no artifact",
        },
        Case {
            name: "artifact name with .png",
            send: get("/v1/runs/{run}/artifacts/safety_map.png"),
            status: 404,
            detail: "safety_map.png",
        },
        Case {
            name: "artifact the run did not make",
            send: get("/v1/runs/{run}/artifacts/detector_mask"),
            status: 404,
            detail: "has no detector_mask",
        },
        // --- WebSocket routes without an upgrade ---
        Case {
            name: "run events of a run id no UUID",
            send: get("/v1/runs/nope/events"),
            status: 404,
            detail: "run ids are UUIDs",
        },
        Case {
            name: "run events without an upgrade",
            send: get("/v1/runs/{run}/events"),
            status: 426,
            detail: "WebSocket",
        },
        Case {
            name: "all events without an upgrade",
            send: get("/v1/events"),
            status: 426,
            detail: "WebSocket",
        },
        // --- routes and methods ---
        Case {
            name: "unknown route",
            send: get("/v1/nothing"),
            status: 404,
            detail: "there is no route GET /v1/nothing",
        },
        Case {
            name: "unknown version",
            send: get("/v2/runs"),
            status: 404,
            detail: "there is no route",
        },
        Case {
            name: "PUT on /v1/runs",
            send: Send::Raw {
                method: "PUT",
                target: "/v1/runs".into(),
                body: b"{}".to_vec(),
            },
            status: 405,
            detail: "PUT is not allowed",
        },
        Case {
            name: "PATCH on a run",
            send: Send::Raw {
                method: "PATCH",
                target: "/v1/runs/{run}".into(),
                body: b"{}".to_vec(),
            },
            status: 405,
            detail: "PATCH is not allowed",
        },
        Case {
            name: "POST on an artifact",
            send: Send::Raw {
                method: "POST",
                target: "/v1/runs/{run}/artifacts/safety_map".into(),
                body: Vec::new(),
            },
            status: 405,
            detail: "POST is not allowed",
        },
        Case {
            name: "DELETE on /healthz",
            send: Send::Raw {
                method: "DELETE",
                target: "/healthz".into(),
                body: Vec::new(),
            },
            status: 405,
            detail: "DELETE is not allowed",
        },
    ]
}

/// An answer: status, content type, body.
struct Answer {
    status: u16,
    content_type: String,
    body: Value,
}

async fn send(server: &Server, send: Send, run: &str) -> Answer {
    let (method, target, headers, body) = match send {
        Send::Multipart { query, parts } => {
            let (content_type, body) = multipart(&parts);
            (
                "POST",
                format!("/v1/runs{query}"),
                vec![("content-type", content_type)],
                body,
            )
        }
        Send::Body { content_type, body } => (
            "POST",
            "/v1/runs".to_string(),
            content_type
                .map(|c| ("content-type", c.to_string()))
                .into_iter()
                .collect(),
            body,
        ),
        Send::Raw { method, target, body } => (method, target.replace("{run}", run), Vec::new(), body),
    };
    raw_request(server, method, &target, &headers, &body).await
}

/// Sends one HTTP/1.1 request as written and reads the answer to the end.
async fn raw_request(server: &Server, method: &str, target: &str, headers: &[(&str, String)], body: &[u8]) -> Answer {
    let address = server.base.trim_start_matches("http://");
    let mut stream = tokio::net::TcpStream::connect(address).await.unwrap();
    let mut request = format!("{method} {target} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n");
    for (name, value) in headers {
        request.push_str(&format!("{name}: {value}\r\n"));
    }
    request.push_str(&format!("Content-Length: {}\r\n\r\n", body.len()));
    let mut bytes = request.into_bytes();
    bytes.extend_from_slice(body);
    // A server may answer (413) and close before it has read the whole body.
    let _ = stream.write_all(&bytes).await;
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer).await;
    let split = answer.windows(4).position(|w| w == b"\r\n\r\n").unwrap_or_else(|| {
        panic!(
            "no HTTP answer to {method} {target}: {:?}",
            String::from_utf8_lossy(&answer)
        )
    });
    let head = String::from_utf8_lossy(&answer[..split]).to_string();
    let mut body = answer[split + 4..].to_vec();
    let mut lines = head.lines();
    let status: u16 = lines.next().unwrap().split(' ').nth(1).unwrap().parse().unwrap();
    let mut content_type = String::new();
    let mut chunked = false;
    for line in lines {
        let (name, value) = line.split_once(':').unwrap();
        match name.trim().to_ascii_lowercase().as_str() {
            "content-type" => content_type = value.trim().to_string(),
            "transfer-encoding" => chunked = value.trim().eq_ignore_ascii_case("chunked"),
            _ => {}
        }
    }
    if chunked {
        body = dechunk(&body);
    }
    let text = String::from_utf8_lossy(&body).to_string();
    Answer {
        status,
        content_type,
        body: serde_json::from_str(&text).unwrap_or(Value::String(text)),
    }
}

fn dechunk(mut bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(end) = bytes.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let size = usize::from_str_radix(std::str::from_utf8(&bytes[..end]).unwrap().trim(), 16).unwrap_or(0);
        if size == 0 {
            return out;
        }
        out.extend_from_slice(&bytes[end + 2..end + 2 + size]);
        bytes = &bytes[end + 2 + size + 2..];
    }
}

/// Checks one answer; `Err` says what was wrong.
fn check(status: u16, words: &str, answer: &Answer) -> Result<(), String> {
    if answer.status != status {
        return Err(format!("status {} instead of {status}: {}", answer.status, answer.body));
    }
    if answer.content_type != "application/problem+json" {
        return Err(format!("content type {:?}: {}", answer.content_type, answer.body));
    }
    if answer.body["status"] != status
        || answer.body["type"].as_str().is_none()
        || answer.body["title"].as_str().is_none()
    {
        return Err(format!("not a problem document: {}", answer.body));
    }
    let detail = answer.body["detail"].as_str().unwrap_or("");
    if detail.is_empty() || !detail.to_lowercase().contains(&words.to_lowercase()) {
        return Err(format!("detail {detail:?} does not name {words:?}"));
    }
    Ok(())
}

#[tokio::test]
async fn every_bad_request_gets_a_named_4xx_and_the_service_stays_whole() {
    let server = Server::start(
        &["--workers", "1", "--max-frame-pixels", "1000000", "--max-body", "2MiB"],
        &[],
    );
    // A good run first: it must come out of all this untouched.
    let (status, _, good) = post_batch(&server, "?wait=60", &batch_parts(2, W, H, &gradient_options()), None).await;
    assert_eq!(status, 200, "{good}");
    assert_eq!(good["status"], "succeeded", "{good}");
    let id = good["id"].as_str().unwrap().to_string();
    let artifact = format!("/v1/runs/{id}/artifacts/safety_map");
    let safety_map = client()
        .get(server.url(&artifact))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert!(safety_map.starts_with(b"\x89PNG"));

    let cases = cases();
    let tried = cases.len();
    let mut failures = Vec::new();
    for case in cases {
        let Case {
            name,
            send: request,
            status,
            detail,
        } = case;
        let answer = send(&server, request, &id).await;
        if answer.status >= 500 {
            failures.push(format!("{name}: a {} ({})", answer.status, answer.body));
        } else if let Err(why) = check(status, detail, &answer) {
            failures.push(format!("{name}: {why}"));
        }
    }
    println!("bad input: {tried} cases tried, {} held", tried - failures.len());
    assert!(tried >= 40, "at least 40 distinct bad requests");
    assert!(
        failures.is_empty(),
        "{} of {tried} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );

    // SQL in a label filter is data, not SQL: no match, and the table is still there.
    let (status, list) = get_json(
        &server,
        "/v1/runs?label=drone_id:%27%20OR%201%3D1%3B%20DROP%20TABLE%20runs%3B--",
    )
    .await;
    assert_eq!(status, 200, "{list}");
    assert_eq!(list["runs"].as_array().unwrap().len(), 0, "{list}");
    let (status, list) = get_json(&server, "/v1/runs?label=drone_id%22%3A%22d1").await;
    assert_eq!(status, 200, "{list}");
    assert_eq!(list["runs"].as_array().unwrap().len(), 0, "{list}");

    // Alive, the good run intact, its picture the same, the listing whole, nothing else stored.
    let (status, health) = get_json(&server, "/healthz").await;
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let (status, again) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert_eq!(status, 200);
    assert_eq!(again, good, "the good run reads as it did");
    let picture = client().get(server.url(&artifact)).send().await.unwrap();
    assert_eq!(picture.status(), 200);
    assert_eq!(picture.bytes().await.unwrap(), safety_map);
    let (status, list) = get_json(&server, "/v1/runs?label=drone_id:d1").await;
    assert_eq!(status, 200, "{list}");
    let runs = list["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1, "no bad request made a run: {list}");
    assert_eq!(runs[0]["id"], good["id"]);
    // Refused batches were written while they decoded; none may stay on disk.
    let folders: Vec<String> = std::fs::read_dir(server.data_dir.join("runs"))
        .unwrap()
        .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(folders, vec![id.clone()], "only the good run has a folder");
    let (_, ready) = get_json(&server, "/readyz").await;
    assert_eq!(ready["queue"]["in_flight"], 0, "{ready}");
    wait_until_final(&server, &id, Duration::from_secs(5)).await;
}

/// The peak resident memory (VmHWM, KiB) of the server using `server.data_dir`.
fn peak_rss_kib(server: &Server) -> u64 {
    let wanted = server.data_dir.to_string_lossy().to_string();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        if args.iter().any(|a| a == "serve") && args.contains(&wanted) {
            let status = std::fs::read_to_string(entry.path().join("status")).unwrap();
            return status
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.split_whitespace().next())
                .and_then(|n| n.parse().ok())
                .unwrap();
        }
    }
    panic!("no server process for {wanted}");
}

#[tokio::test]
async fn the_default_pixel_limit_refuses_a_huge_header_before_allocating() {
    // No --max-frame-pixels: the safe default (40 M pixels) applies.
    let server = Server::start(&["--workers", "1"], &[]);
    let before = peak_rss_kib(&server);
    for _ in 0..5 {
        let parts = vec![Part::png("frame", png_header_claiming(60_000, 60_000))];
        let (status, headers, body) = post_batch(&server, "", &parts, None).await;
        assert_problem(status, &headers, &body, 400);
        let detail = body["detail"].as_str().unwrap();
        assert!(
            detail.contains("60000x60000 pixels, more than the limit of 40000000"),
            "{detail}"
        );
    }
    let after = peak_rss_kib(&server);
    // 60000 × 60000 RGB would be 10.8 GB; the peak grows by far less than one such row block.
    assert!(
        after < before + 64 * 1024,
        "peak RSS went from {before} KiB to {after} KiB"
    );
    println!("huge header: 5 refused at the default limit, peak RSS {before} -> {after} KiB");
}

#[tokio::test]
async fn the_smallest_pad_box_runs_in_bounded_time_and_memory() {
    // A 1×1 pad gives a radius under a pixel: the lattice is taken at 1 px, and only
    // top_k of its ~800 000 circles are held.
    let server = Server::start(&["--workers", "1"], &[]);
    let options = json!({"method": "gradient", "pad_bbox": [0, 0, 1, 1]});
    let (status, _, run) = post_batch(&server, "?wait=60", &batch_parts(1, 1920, 1080, &options), None).await;
    assert_eq!((status, run["status"].as_str()), (200, Some("succeeded")), "{run}");
    assert_eq!(run["result"]["radius_px"], 1.0, "{run}");
    assert!(
        run["result"]["warnings"].to_string().contains("candidate radius"),
        "{run}"
    );
    let peak = peak_rss_kib(&server);
    assert!(peak < 500 * 1024, "peak RSS {peak} KiB");
    println!("1x1 pad box at 1920x1080: succeeded, peak RSS {peak} KiB");
}
