//! A whole offline run of a 5-frame batch, as `seesay run` does it: PNG
//! decoding of frames and 16-bit depth maps, every stage of the `gradient`
//! method, and the pictures encoded as PNG: `cargo bench --bench run`.
//!
//! `whole_run_motion`: a synthetic yard's 5-frame 1280×720 batch (`seesay synth`:
//! noisy photo-like frames, people walking) run as the service runs it on its defaults
//! (the masks drawn at the end, the other pictures when fetched), method `geometry`,
//! decode included, with motion on (its default: the five frames decoded and compared)
//! and off (the decision frame's depth map alone decoded), frames as PNG and as JPEG.

use bytes::Bytes;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use image::{ImageBuffer, Luma, Rgb, RgbImage};
use seesay::backends::Backends;
use seesay::eval::synth::generate_batch;
use seesay::pipeline::decode::{DecodeLimits, EncodedBatch};
use seesay::pipeline::options::{DepthConvention, RunOptions};
use seesay::pipeline::render::encode_png;
use seesay::runner::stages::decode::decode;
use seesay::runner::{CpuPool, NoEvents, Runner};

/// Five frames of a yard with a raised deck and a ball, and their 16-bit depth maps.
fn batch(w: u32, h: u32) -> EncodedBatch {
    let mut frames = Vec::new();
    let mut depth = Vec::new();
    for t in 0..5u32 {
        let frame = RgbImage::from_fn(w, h, |x, y| Rgb([(40 + (x * 7 + y * 3 + t) % 30) as u8, 140, 50]));
        let depth_map: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(w, h, |x, y| {
            let ground = 20_000 + (y * 4000 / h) as u16;
            let deck = x < w / 4 && y < h / 3;
            let ball = (x as i64 - (w / 2 + t * 10) as i64).pow(2) + (y as i64 - (h / 2) as i64).pow(2) < 400;
            Luma([ground + if deck { 6000 } else { 0 } + if ball { 3000 } else { 0 }])
        });
        frames.push(Bytes::from(encode_png(&frame)));
        depth.push(Bytes::from(encode_png(&depth_map)));
    }
    EncodedBatch {
        frames,
        depth,
        hazard_mask: None,
    }
}

fn whole_run(c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let runner = Runner::new(Backends::default(), CpuPool::new(1), "landing pad with H".into());
    let options = RunOptions::default();
    let mut group = c.benchmark_group("seesay_run_5_frames");
    group.sample_size(10);
    for (w, h) in [(1280, 720), (1920, 1080)] {
        let input = batch(w, h);
        group.bench_with_input(BenchmarkId::from_parameter(format!("{w}x{h}")), &input, |b, input| {
            b.iter(|| {
                rt.block_on(async {
                    let reads = runner.reads(&options, input.frames.len(), !input.depth.is_empty());
                    let decoded = decode(input, DecodeLimits::default(), &reads).unwrap();
                    runner
                        .execute(decoded.batch, decoded.decode_ms, &options, &NoEvents)
                        .await
                        .unwrap()
                        .result
                        .zones
                        .len()
                })
            })
        });
    }
    group.finish();
}

/// A synthetic yard's batch of 5 frames at `w × h`, frames as PNG or as JPEG (quality 90,
/// as `seesay synth --frame-format jpeg` writes them), 16-bit depth as PNG.
fn yard(w: usize, h: usize, jpeg: bool) -> EncodedBatch {
    let batch = generate_batch(7, 0, w, h, 5, DepthConvention::LargerIsNearer);
    let frames = batch
        .frames
        .iter()
        .map(|frame| {
            if !jpeg {
                return Bytes::from(encode_png(frame));
            }
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
                .encode_image(frame)
                .unwrap();
            Bytes::from(out)
        })
        .collect();
    EncodedBatch {
        frames,
        depth: batch.depth.iter().map(|d| Bytes::from(encode_png(d))).collect(),
        hazard_mask: None,
    }
}

fn whole_run_motion(c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let runner =
        Runner::new(Backends::default(), CpuPool::new(1), "landing pad with H".into()).with_eager_pictures(Vec::new());
    let on = RunOptions::from_json(r#"{"method": "geometry"}"#).unwrap();
    let off = RunOptions::from_json(r#"{"method": "geometry", "motion": {"enabled": false}}"#).unwrap();
    let mut group = c.benchmark_group("whole_run_motion");
    group.sample_size(20);
    for (format, jpeg) in [("png", false), ("jpeg", true)] {
        let input = yard(1280, 720, jpeg);
        for (motion, options) in [("on", &on), ("off", &off)] {
            let id = BenchmarkId::new(format!("1280x720_{format}"), motion);
            group.bench_with_input(id, &input, |b, input| {
                b.iter(|| {
                    rt.block_on(async {
                        let output = runner
                            .run_encoded(input.clone(), DecodeLimits::default(), options, &NoEvents)
                            .await
                            .unwrap();
                        assert_eq!(output.result.motion.is_some(), motion == "on");
                        output.result.zones.len()
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, whole_run, whole_run_motion);
criterion_main!(benches);
