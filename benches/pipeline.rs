//! The pipeline core from a decoded depth map and hazard mask to ranked zones,
//! each step on its own, the ground geometry (elevation step, ground-disk
//! candidates, the core with a camera), and the pictures:
//! `cargo bench --bench pipeline`.
//!
//! Times are the benchmark thread's CPU time (`CLOCK_THREAD_CPUTIME_ID` on
//! Linux), not wall time: the build machines are shared, and CPU time does
//! not count the time the thread waits for a core. Set `SEESAY_BENCH_WALL=1`
//! to measure wall time instead. Everything runs single-threaded.

use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{BenchmarkId, Criterion, Throughput};
use image::{Rgb, RgbImage};
use seesay::eval::synth::generate_batch;
use seesay::pipeline::camera::{CameraModel, DEFAULT_ALTITUDE_PRIOR, DEFAULT_ATTITUDE_PRIOR_DEG};
use seesay::pipeline::candidates::{feasible_candidates, feasible_in_order, score_lattice, DEFAULT_RADIUS_PX};
use seesay::pipeline::depth::normalize;
use seesay::pipeline::elevation::{elevation_hazards, fit_ground, height_map};
use seesay::pipeline::flatness::{
    close, flat_by_window, gaussian_smooth, geometric_hazards, open, remove_small_flat_components, sub_threshold_mask,
};
use seesay::pipeline::ground_candidates::{feasible_ground_candidates, pad_ground};
use seesay::pipeline::motion::registration::register;
use seesay::pipeline::motion::{find_motion, MotionParams};
use seesay::pipeline::options::{DepthConvention, ElevationParams, GradientParams};
use seesay::pipeline::pose::PosePriors;
use seesay::pipeline::ranking::heuristic_zones;
use seesay::pipeline::render::{
    candidates_overlay, encode_png, hazard_overlay, hazard_wash, mask_image, no_candidate_overlay, ranked_overlay,
    safety_overlay,
};
use seesay::pipeline::result::{PadSource, PadVerdict};
use seesay::pipeline::{Mask, Plane};

/// CPU time of the calling thread, in nanoseconds.
#[cfg(target_os = "linux")]
fn thread_cpu_ns() -> u64 {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID) failed");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Elsewhere, wall time since the first call (the thread's CPU time is not read).
#[cfg(not(target_os = "linux"))]
fn thread_cpu_ns() -> u64 {
    static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    START.get_or_init(std::time::Instant::now).elapsed().as_nanos() as u64
}

/// The benchmark thread's CPU time.
struct ThreadCpuTime;

struct NanosFormatter;

impl ValueFormatter for NanosFormatter {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (factor, unit) = if typical < 1e3 {
            (1.0, "ns")
        } else if typical < 1e6 {
            (1e-3, "µs")
        } else if typical < 1e9 {
            (1e-6, "ms")
        } else {
            (1e-9, "s")
        };
        values.iter_mut().for_each(|v| *v *= factor);
        unit
    }

    fn scale_throughputs(&self, _typical: f64, throughput: &Throughput, values: &mut [f64]) -> &'static str {
        // The benchmarks set no throughput; this keeps the trait whole.
        let per_iteration = match throughput {
            Throughput::Bytes(n) | Throughput::BytesDecimal(n) | Throughput::Elements(n) => *n as f64,
            _ => 1.0,
        };
        values.iter_mut().for_each(|v| *v = per_iteration * 1e9 / *v);
        "/s"
    }

    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

impl Measurement for ThreadCpuTime {
    type Intermediate = u64;
    type Value = u64;
    fn start(&self) -> u64 {
        thread_cpu_ns()
    }
    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns() - start
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, value: &u64) -> f64 {
        *value as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &NanosFormatter
    }
}

const SIZES: [(usize, usize); 2] = [(1280, 720), (1920, 1080)];
/// The camera's default priors: the ground fit searches pitch and roll within them.
const PRIORS: PosePriors = PosePriors {
    attitude_deg: DEFAULT_ATTITUDE_PRIOR_DEG,
    altitude: DEFAULT_ALTITUDE_PRIOR,
};

/// A plausible raw depth map (larger = nearer, 16-bit-like values): ground
/// rising gently towards the bottom of the frame, a few raised boxes (a car,
/// a deck, a bin), and sensor noise of about one level.
fn synthetic_depth(w: usize, h: usize) -> Plane {
    let mut seed = 0x5eed_u64;
    let boxes = [
        (0.10, 0.15, 0.30, 0.35, 6000.0),
        (0.55, 0.50, 0.80, 0.70, 2500.0),
        (0.35, 0.75, 0.42, 0.85, 9000.0),
    ];
    let data = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64 / w as f64, (i / w) as f64 / h as f64);
            let mut d = 20000.0 + 3000.0 * y;
            for &(x0, y0, x1, y1, raise) in &boxes {
                if x >= x0 && x < x1 && y >= y0 && y < y1 {
                    d += raise;
                }
            }
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (d + ((seed >> 33) % 200) as f64 * 0.01) as f32
        })
        .collect();
    Plane::from_vec(w, h, data)
}

fn synthetic_hazards(w: usize, h: usize) -> Mask {
    let mut m = Mask::empty(w, h);
    m.fill_box(0.7 * w as f64, 0.1 * h as f64, 0.75 * w as f64, 0.25 * h as f64);
    m.fill_box(0.2 * w as f64, 0.6 * h as f64, 0.24 * w as f64, 0.7 * h as f64);
    m
}

fn core(raw: &Plane, hazards: &Mask, params: &GradientParams) -> usize {
    let (w, h) = (raw.width, raw.height);
    let depth = normalize(raw);
    let geometric = geometric_hazards(&depth, params);
    let fused = geometric.or(hazards);
    let ordered = feasible_candidates(&fused, DEFAULT_RADIUS_PX, 0.95, 30);
    heuristic_zones(&ordered, 3, w, h).len()
}

fn bench_core<M: Measurement>(c: &mut Criterion<M>) {
    let params = GradientParams::default();
    let mut group = c.benchmark_group("core");
    for (w, h) in SIZES {
        let (raw, hazards) = (synthetic_depth(w, h), synthetic_hazards(w, h));
        group.bench_with_input(BenchmarkId::from_parameter(format!("{w}x{h}")), &(), |b, _| {
            b.iter(|| core(&raw, &hazards, &params))
        });
    }
    group.finish();
}

fn bench_steps<M: Measurement>(c: &mut Criterion<M>) {
    let params = GradientParams::default();
    let mut group = c.benchmark_group("steps");
    for (w, h) in SIZES {
        let size = format!("{w}x{h}");
        let raw = synthetic_depth(w, h);
        let depth = normalize(&raw);
        let smoothed = gaussian_smooth(&depth, params.sigma);
        let sub = sub_threshold_mask(&smoothed, params.depth_levels, params.tau_g);
        let flat = flat_by_window(&sub, params.window, params.gamma);
        let opened = open(&flat, params.morph_kernel);
        let closed = close(&opened, params.morph_kernel);
        let geometric = geometric_hazards(&depth, &params);
        let fused = geometric.or(&synthetic_hazards(w, h));
        let scored = score_lattice(&fused, DEFAULT_RADIUS_PX);
        let min_area = params.min_flat_area(w, h);
        group.bench_function(BenchmarkId::new("normalize", &size), |b| b.iter(|| normalize(&raw)));
        group.bench_function(BenchmarkId::new("gaussian", &size), |b| {
            b.iter(|| gaussian_smooth(&depth, params.sigma))
        });
        group.bench_function(BenchmarkId::new("gradient_threshold", &size), |b| {
            b.iter(|| sub_threshold_mask(&smoothed, params.depth_levels, params.tau_g))
        });
        group.bench_function(BenchmarkId::new("window", &size), |b| {
            b.iter(|| flat_by_window(&sub, params.window, params.gamma))
        });
        group.bench_function(BenchmarkId::new("open_close", &size), |b| {
            b.iter(|| close(&open(&flat, params.morph_kernel), params.morph_kernel))
        });
        group.bench_function(BenchmarkId::new("components", &size), |b| {
            b.iter(|| remove_small_flat_components(&closed, min_area))
        });
        group.bench_function(BenchmarkId::new("geometric_hazards", &size), |b| {
            b.iter(|| geometric_hazards(&depth, &params))
        });
        group.bench_function(BenchmarkId::new("fusion_or", &size), |b| {
            let hazards = synthetic_hazards(w, h);
            b.iter(|| geometric.or(&hazards))
        });
        group.bench_function(BenchmarkId::new("score_lattice", &size), |b| {
            b.iter(|| score_lattice(&fused, DEFAULT_RADIUS_PX))
        });
        group.bench_function(BenchmarkId::new("feasible_candidates", &size), |b| {
            b.iter(|| feasible_candidates(&fused, DEFAULT_RADIUS_PX, 0.95, 30))
        });
        group.bench_function(BenchmarkId::new("order_and_rank", &size), |b| {
            b.iter(|| heuristic_zones(&feasible_in_order(&scored, 0.95, 30, w, h), 3, w, h))
        });
    }
    group.finish();
}

fn bench_render<M: Measurement>(c: &mut Criterion<M>) {
    let params = GradientParams::default();
    let mut group = c.benchmark_group("render");
    group.sample_size(20);
    for (w, h) in SIZES {
        let size = format!("{w}x{h}");
        let frame = RgbImage::from_fn(w as u32, h as u32, |x, y| Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
        let depth = normalize(&synthetic_depth(w, h));
        let fused = geometric_hazards(&depth, &params).or(&synthetic_hazards(w, h));
        let scored = score_lattice(&fused, DEFAULT_RADIUS_PX);
        let ordered = feasible_in_order(&scored, 0.95, 30, w, h);
        let zones = heuristic_zones(&ordered, 3, w, h);
        group.bench_function(BenchmarkId::new("safety_map_png", &size), |b| {
            b.iter(|| encode_png(&mask_image(&fused)))
        });
        // The pictures for people: the hazards marked once, then each picture's text and zones.
        let caption = "method gradient · not checked: people, vehicles, objects (no detector)";
        let pad = PadVerdict {
            ground: None,
            safe: Some(true),
            source: PadSource::Geometry,
            bbox: Some([0.45 * w as f64, 0.4 * h as f64, 0.1 * w as f64, 0.1 * h as f64]),
            confidence: None,
        };
        group.bench_function(BenchmarkId::new("hazard_wash", &size), |b| {
            b.iter(|| hazard_wash(&frame, &fused))
        });
        group.bench_function(BenchmarkId::new("overlay_png", &size), |b| {
            b.iter(|| encode_png(&hazard_overlay(&hazard_wash(&frame, &fused), caption)))
        });
        let wash = hazard_wash(&frame, &fused);
        group.bench_function(BenchmarkId::new("ranked_overlay_png", &size), |b| {
            b.iter(|| encode_png(&ranked_overlay(&wash, &zones, &pad, caption)))
        });
        group.bench_function(BenchmarkId::new("no_candidate_overlay_png", &size), |b| {
            b.iter(|| encode_png(&no_candidate_overlay(&wash, &pad, caption)))
        });
        // What agent 2 sees (and `candidates_overlay` stores): the green/red tints, numbered.
        let overlay = safety_overlay(&frame, &fused);
        group.bench_function(BenchmarkId::new("candidates_overlay_png", &size), |b| {
            b.iter(|| encode_png(&candidates_overlay(&overlay, &scored)))
        });
    }
    group.finish();
}

/// A synthetic yard seen with its camera: depth as relative z-depth, the camera, the pad box.
fn yard(w: usize, h: usize) -> (Plane, CameraModel, [f64; 4]) {
    let batch = generate_batch(11, 2, w, h, 1, DepthConvention::LargerIsFarther);
    let data = batch.depth[0].as_raw().iter().map(|&v| v as f32).collect();
    let camera = batch.scene.camera.model(w, h);
    (Plane::from_vec(w, h, data), camera, batch.scene.pad_bbox)
}

/// [`core`] with a camera: gradient and elevation hazards, ground-disk candidates of 0.4 m.
fn core_with_camera(raw: &Plane, camera: &CameraModel, pad_bbox: [f64; 4], params: &GradientParams) -> usize {
    let (w, h) = (raw.width, raw.height);
    let depth = normalize(raw);
    let gradient = geometric_hazards(&depth, params);
    let ground = fit_ground(raw, DepthConvention::LargerIsFarther, camera, PRIORS);
    let elevation = elevation_hazards(raw, camera, &ground, &ElevationParams::default());
    let fused = gradient.or(&elevation);
    let pad = pad_ground(camera, pad_bbox);
    let ordered = feasible_ground_candidates(&fused, camera, 0.4, 0.95, 30, pad.as_ref());
    heuristic_zones(&ordered, 3, w, h).len()
}

fn bench_ground<M: Measurement>(c: &mut Criterion<M>) {
    let params = GradientParams::default();
    let mut group = c.benchmark_group("ground");
    for (w, h) in SIZES {
        let size = format!("{w}x{h}");
        let (raw, camera, pad_bbox) = yard(w, h);
        let ground = fit_ground(&raw, DepthConvention::LargerIsFarther, &camera, PRIORS);
        assert!(ground.fitted(), "{:?}", ground.fit);
        let elevation = elevation_hazards(&raw, &camera, &ground, &ElevationParams::default());
        let fused = geometric_hazards(&normalize(&raw), &params).or(&elevation);
        group.bench_function(BenchmarkId::new("fit_ground", &size), |b| {
            b.iter(|| fit_ground(&raw, DepthConvention::LargerIsFarther, &camera, PRIORS))
        });
        group.bench_function(BenchmarkId::new("height_map", &size), |b| {
            b.iter(|| height_map(&raw, &camera, &ground))
        });
        group.bench_function(BenchmarkId::new("elevation_step", &size), |b| {
            b.iter(|| {
                let ground = fit_ground(&raw, DepthConvention::LargerIsFarther, &camera, PRIORS);
                elevation_hazards(&raw, &camera, &ground, &ElevationParams::default())
            })
        });
        group.bench_function(BenchmarkId::new("ground_candidates_0.4m", &size), |b| {
            b.iter(|| feasible_ground_candidates(&fused, &camera, 0.4, 0.95, 30, None))
        });
        group.bench_function(BenchmarkId::new("core_with_camera", &size), |b| {
            b.iter(|| core_with_camera(&raw, &camera, pad_bbox, &params))
        });
    }
    group.finish();
}

/// Five frames of a textured yard with a block walking 30 px a frame, drifting 3 px.
fn walking_frames(w: usize, h: usize) -> Vec<image::RgbImage> {
    (0..5u32)
        .map(|f| {
            let drift = 3.0 * f as f64;
            image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
                let walker = (x as i64 - 30 * f as i64 - 100).rem_euclid(w as i64) < 40 && (200..280).contains(&y);
                if walker {
                    return image::Rgb([220, 30, 40]);
                }
                let (u, v) = (x as f64 - drift, y as f64);
                let g = 120.0 + 40.0 * (u / 13.0).sin() * (v / 17.0).cos() + 20.0 * ((u + v) / 7.0).sin();
                image::Rgb([(g * 0.6) as u8, g as u8, (g * 0.4) as u8])
            })
        })
        .collect()
}

fn bench_motion<M: Measurement>(c: &mut Criterion<M>) {
    let mut group = c.benchmark_group("motion");
    let params = MotionParams::default();
    for (w, h) in SIZES {
        let frames = walking_frames(w, h);
        let refs: Vec<&image::RgbImage> = frames.iter().collect();
        assert_eq!(find_motion(&refs, &params, None).tracks.len(), 1, "the walker is found");
        group.bench_function(BenchmarkId::new("five_frames", format!("{w}x{h}")), |b| {
            b.iter(|| find_motion(&refs, &params, None))
        });
        // Registration alone: the drift of each frame and its colours read through it.
        group.bench_function(BenchmarkId::new("registration", format!("{w}x{h}")), |b| {
            b.iter(|| register(&refs))
        });
    }
    group.finish();
}

fn run<M: Measurement>(mut c: Criterion<M>) {
    bench_core(&mut c);
    bench_ground(&mut c);
    bench_steps(&mut c);
    bench_render(&mut c);
    bench_motion(&mut c);
}

fn main() {
    let wall = std::env::var_os("SEESAY_BENCH_WALL").is_some_and(|v| v == "1");
    if wall {
        run(Criterion::default().with_measurement(WallTime).configure_from_args());
    } else {
        run(Criterion::default()
            .with_measurement(ThreadCpuTime)
            .configure_from_args());
    }
    Criterion::default().configure_from_args().final_summary();
}
