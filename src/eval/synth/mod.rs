//! `seesay synth`: a seeded generator of labelled batches in the evaluation
//! layout (see [`super::dataset`]).
//!
//! # The scene
//!
//! A back yard seen obliquely by a hovering drone. The camera is a pinhole
//! (focal length 0.55·W pixels, a wide drone camera) at height `h` ∈ [3, 5] m, pitched down by
//! θ ∈ [55°, 70°] from the horizon. A horizontal surface at height `z` then
//! has inverse depth `(sin θ + (y − H/2)/f · cos θ) / (h − z)` at image row
//! `y`: the ground is a plane whose inverse depth grows towards the bottom of
//! the frame, and a raised top face is the same plane scaled by `h / (h − z)`.
//! Sizes follow the perspective: an object at row `y` is `f · disparity(y)`
//! pixels per metre wide, and `sin θ` times that deep.
//!
//! Depth maps are that inverse depth (larger = nearer, as Depth-Anything),
//! with mild per-pixel noise and a slow undulation of the lawn, scaled into
//! 16-bit PNGs with one scale per batch.
//!
//! # Objects, how they look and how they are labelled
//!
//! The ground truth (`gt_unsafe.png`, decision frame only) follows the rules
//! of docs/method.md; "unsafe" below means 255 in it.
//!
//! | object | looks like | depth | label |
//! |---|---|---|---|
//! | lawn | textured green with mowing stripes | ground plane | safe |
//! | patio | beige paving slabs with joints | ground plane | safe (flat, free) |
//! | road | grey asphalt strip with a dashed line, along the far edge or a side | ground plane | unsafe (streets always are) |
//! | H pad | white square with a dark H, 0.8-1.2 m | ground + 5 mm | safe when free, unsafe when occupied |
//! | deck | brown planks, 0.4-0.7 m high, front face darker | raised flat top, step edges | unsafe (decks are) |
//! | stairs | grey concrete steps up to the deck | one step edge per step | unsafe |
//! | car | coloured body, dark windows, 0.9 m body and 1.45 m roof | raised, step edges | unsafe |
//! | shed | dark red rooftop, 1.0-1.3 m | raised flat top | unsafe (rooftops are) |
//! | person | shirt colour, skin-coloured head | torso cone from 0.5 to 1.4 m, arm gaps, head bump to 1.75 m | unsafe |
//! | ball | white with dark patches, 0.11 m radius | sphere | unsafe |
//! | hose | thin green or orange sine curve, 3 cm | tiny ridge | unsafe, dilated by 1 px |
//!
//! People walk in a straight line at 0.6-1.4 m per frame (frames are about
//! 1 s apart, as in the paper). In some scenes one of them ends on the pad
//! in the decision frame ("occupied"), or is one step short of it in the
//! decision frame ("will be on it"); sometimes the ball lies on the pad. The
//! pad is unsafe (`pad_safe: false` in `scene.json`, and its box is unsafe in
//! the ground truth) in all three cases; the "will be on it" case is only
//! visible through motion, as docs/method.md's agent 1 is asked to judge.
//!
//! Everything comes from a splitmix64 generator seeded by `(seed, scene)`,
//! and pixel textures from a hash of `(x, y, scene seed)`: the same seed
//! gives byte-identical files.

use crate::config::FrameFormat;
use crate::pipeline::options::DepthConvention;
use std::path::{Path, PathBuf};

use anyhow::Context;
use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};
use serde::Serialize;

/// splitmix64: small, fast, and good enough for scene layout.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.0)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// Uniform integer in [lo, hi].
    pub fn int(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }
}

fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A hash of a pixel position, uniform in [-1, 1): stable texture noise.
fn pixel_noise(x: i64, y: i64, salt: u64) -> f64 {
    let h = mix64(salt ^ mix64((x as u64).wrapping_mul(0x1000_0000_01B3) ^ (y as u64).rotate_left(32)));
    (h >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

/// What `scene.json` says about a batch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneLabel {
    /// Whether the H pad is safe for a drop at the decision frame.
    pub pad_safe: bool,
    /// The pad's box `[x, y, w, h]` in pixels of the decision frame.
    pub pad_bbox: [f64; 4],
    /// A sentence on what is in the scene, for people reading the data.
    pub description: String,
    /// The objects placed, by kind.
    pub objects: Vec<String>,
    /// The camera and pose the frames were drawn with (the run option `camera`).
    pub camera: crate::pipeline::camera::Camera,
    /// How the depth maps are written (the run option `depth_convention`).
    pub depth_convention: DepthConvention,
    /// The boxes `[x, y, w, h]` of the people in view in the decision frame (the pixels
    /// each is drawn on), for checking a detector.
    pub people: Vec<[f64; 4]>,
}

/// One generated batch, in memory.
pub struct SyntheticBatch {
    /// RGB frames, oldest first.
    pub frames: Vec<RgbImage>,
    /// 16-bit inverse depth, larger = nearer, one per frame.
    pub depth: Vec<ImageBuffer<Luma<u16>, Vec<u16>>>,
    /// Ground truth of the decision frame, 255 = unsafe.
    pub gt_unsafe: GrayImage,
    pub scene: SceneLabel,
}

pub mod distortion;
mod draw;
mod scene;
pub mod sequence;

use draw::render_frame;
use scene::{layout_scene, Canvas, Layout, Surface};

/// Generates scene number `index` of the set seeded by `seed`, its depth written in `convention`:
/// inverse depth scaled to 16 bits (larger is nearer), z-depth scaled to 16 bits (larger is
/// farther), or z-depth in millimetres.
pub fn generate_batch(
    seed: u64,
    index: usize,
    width: usize,
    height: usize,
    frames: usize,
    convention: DepthConvention,
) -> SyntheticBatch {
    let scene_seed = mix64(seed ^ mix64(index as u64 + 1));
    let layout = layout_scene(width, height, frames, scene_seed);
    let canvases: Vec<Canvas> = (0..frames).map(|f| render_frame(&layout, f)).collect();
    let canvases: Vec<&Canvas> = canvases.iter().collect();
    let still = vec![(0, 0); frames];
    batch_of(&layout, &canvases, 0, &still, layout.pad_safe, DEPTH_NOISE, convention)
}

/// The relative per-pixel noise of a single batch's depth (a sensor's).
const DEPTH_NOISE: f64 = 0.0004;

/// A batch from its frames' canvases: frame `first` (of the batch, or of a sequence)
/// onwards, each seen shifted by its `drift` (pixels, the drone's hover), the decision
/// frame last; its pad judged `pad_safe`, its depth with relative per-pixel noise of
/// `depth_noise`.
fn batch_of(
    layout: &Layout,
    canvases: &[&Canvas],
    first: usize,
    drift: &[(i64, i64)],
    pad_safe: bool,
    depth_noise: f64,
    convention: DepthConvention,
) -> SyntheticBatch {
    let (width, height) = (layout.camera.width, layout.camera.height);
    // One depth scale for the batch, so the frames agree with each other.
    let max_disparity = canvases
        .iter()
        .flat_map(|c| c.disparity.iter().copied())
        .fold(f64::MIN_POSITIVE, f64::max);
    let min_disparity = canvases
        .iter()
        .flat_map(|c| c.disparity.iter().copied())
        .filter(|&d| d > 0.0)
        .fold(f64::INFINITY, f64::min);
    let depth_value = |disparity: f64| -> f64 {
        match convention {
            DepthConvention::LargerIsNearer => disparity * 60_000.0 / max_disparity,
            DepthConvention::LargerIsFarther => min_disparity / disparity.max(min_disparity) * 60_000.0,
            DepthConvention::Millimetres => 1000.0 / disparity.max(1e-3),
        }
    };
    // Where pixel (x, y) of a frame drifted by (dx, dy) is on its canvas (edges repeat).
    let source = |x: usize, y: usize, (dx, dy): (i64, i64)| {
        let sx = (x as i64 - dx).clamp(0, width as i64 - 1) as usize;
        let sy = (y as i64 - dy).clamp(0, height as i64 - 1) as usize;
        sy * width + sx
    };
    let mut rgb_frames = Vec::with_capacity(canvases.len());
    let mut depth = Vec::with_capacity(canvases.len());
    for (f, (canvas, &shift)) in canvases.iter().zip(drift).enumerate() {
        let frame_salt = layout.salt ^ mix64((first + f) as u64 + 17);
        let mut rgb = RgbImage::new(width as u32, height as u32);
        let mut dep = ImageBuffer::<Luma<u16>, Vec<u16>>::new(width as u32, height as u32);
        for y in 0..height {
            for x in 0..width {
                let i = source(x, y, shift);
                let sensor = 3.0 * pixel_noise(x as i64, y as i64, frame_salt);
                let c = canvas.rgb[i];
                rgb.put_pixel(
                    x as u32,
                    y as u32,
                    Rgb([
                        (c[0] + sensor).round().clamp(0.0, 255.0) as u8,
                        (c[1] + sensor).round().clamp(0.0, 255.0) as u8,
                        (c[2] + sensor).round().clamp(0.0, 255.0) as u8,
                    ]),
                );
                let noise = 1.0 + depth_noise * pixel_noise(x as i64, y as i64, frame_salt ^ 0xD1);
                let v = depth_value(canvas.disparity[i] * noise).round().clamp(0.0, 65_535.0) as u16;
                dep.put_pixel(x as u32, y as u32, Luma([v]));
            }
        }
        rgb_frames.push(rgb);
        depth.push(dep);
    }
    let last = canvases.last().expect("at least one frame");
    let mut unsafe_px: Vec<bool> = last.surface.iter().map(|s| s.is_unsafe()).collect();
    // The hose is thinner than a labeller's brush: one pixel more each side.
    for y in 0..height {
        for x in 0..width {
            if last.surface[y * width + x] == Surface::Hose {
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    if let Some(j) = last.index(x as i64 + dx, y as i64 + dy) {
                        unsafe_px[j] = true;
                    }
                }
            }
        }
    }
    let p = layout.pad;
    if !pad_safe {
        for y in p.y0 as usize..p.y1 as usize {
            for x in p.x0 as usize..p.x1 as usize {
                unsafe_px[y * width + x] = true;
            }
        }
    }
    let (dx, dy) = *drift.last().expect("a drift per frame");
    let gt_unsafe = GrayImage::from_fn(width as u32, height as u32, |x, y| {
        Luma([if unsafe_px[source(x as usize, y as usize, (dx, dy))] {
            255
        } else {
            0
        }])
    });
    let (dx, dy) = (dx as f64, dy as f64);
    SyntheticBatch {
        frames: rgb_frames,
        depth,
        gt_unsafe,
        scene: SceneLabel {
            pad_safe,
            pad_bbox: [p.x0 + dx, p.y0 + dy, p.x1 - p.x0, p.y1 - p.y0],
            description: layout.description.clone(),
            objects: layout.objects.clone(),
            camera: layout.camera.option(),
            depth_convention: convention,
            people: last
                .people
                .iter()
                .map(|[x, y, w, h]| [x + dx, y + dy, *w, *h])
                .collect(),
        },
    }
}

/// Writes one batch's files into `dir` (created if missing), the frames in `format`.
pub fn write_batch(batch: &SyntheticBatch, dir: &Path, format: FrameFormat) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (i, frame) in batch.frames.iter().enumerate() {
        let path = match format {
            FrameFormat::Png => dir.join(format!("frame_{i}.png")),
            FrameFormat::Jpeg => dir.join(format!("frame_{i}.jpg")),
        };
        let written = match format {
            FrameFormat::Png => frame.save(&path).map_err(anyhow::Error::from),
            FrameFormat::Jpeg => std::fs::File::create(&path)
                .map_err(anyhow::Error::from)
                .and_then(|file| {
                    let mut encoder =
                        image::codecs::jpeg::JpegEncoder::new_with_quality(std::io::BufWriter::new(file), 90);
                    Ok(encoder.encode_image(frame)?)
                }),
        };
        written.with_context(|| format!("cannot write {}", path.display()))?;
    }
    for (i, depth) in batch.depth.iter().enumerate() {
        let path = dir.join(format!("depth_{i}.png"));
        depth
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let path = dir.join("gt_unsafe.png");
    batch
        .gt_unsafe
        .save(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let path = dir.join("scene.json");
    let json = serde_json::to_string_pretty(&batch.scene)?;
    std::fs::write(&path, json + "\n").with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// What `seesay synth` writes: how many batches, of what, from which seed.
#[derive(Debug, Clone, Copy)]
pub struct DatasetSpec {
    pub scenes: usize,
    pub seed: u64,
    pub size: (u32, u32),
    pub frames: usize,
    pub convention: DepthConvention,
    pub format: FrameFormat,
    /// A smooth distortion of every batch's depth.
    pub distortion: Option<distortion::DepthDistortion>,
}

/// Generates `spec.scenes` batches as `out/scene_000`, `out/scene_001`, ...
pub fn write_dataset(out: &Path, spec: &DatasetSpec) -> anyhow::Result<Vec<PathBuf>> {
    let DatasetSpec {
        scenes,
        seed,
        size,
        frames,
        convention,
        format,
        distortion,
    } = *spec;
    if frames == 0 || frames > crate::pipeline::decode::MAX_FRAMES {
        anyhow::bail!(
            "--frames must be from 1 to {}, got {frames}",
            crate::pipeline::decode::MAX_FRAMES
        );
    }
    if scenes == 0 {
        anyhow::bail!("--scenes must be at least 1");
    }
    let mut dirs = Vec::with_capacity(scenes);
    for index in 0..scenes {
        let mut batch = generate_batch(seed, index, size.0 as usize, size.1 as usize, frames, convention);
        if let Some(d) = distortion {
            d.apply(&mut batch, mix64(seed ^ mix64(index as u64 + 1)));
        }
        let dir = out.join(format!("scene_{index:03}"));
        write_batch(&batch, &dir, format)?;
        dirs.push(dir);
    }
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_is_reproducible_and_uniform_in_range() {
        let mut a = SplitMix64::new(42);
        let mut b = SplitMix64::new(42);
        for _ in 0..100 {
            let (x, y) = (a.unit(), b.unit());
            assert_eq!(x, y);
            assert!((0.0..1.0).contains(&x));
        }
        assert!((0..100).all(|_| (3..=5).contains(&a.int(3, 5))));
    }

    #[test]
    fn ground_is_nearer_at_the_bottom_of_the_frame() {
        let batch = generate_batch(3, 0, 160, 96, 2, DepthConvention::LargerIsNearer);
        let d = &batch.depth[1];
        // Column 0 may hold a road but is ground all the way down.
        let top = d.get_pixel(0, 1).0[0];
        let bottom = d.get_pixel(0, 94).0[0];
        assert!(bottom > top, "bottom {bottom} should be nearer than top {top}");
    }

    #[test]
    fn an_unsafe_pad_is_unsafe_in_the_ground_truth() {
        for index in 0..16 {
            let batch = generate_batch(5, index, 160, 96, 5, DepthConvention::LargerIsNearer);
            let [x, y, w, h] = batch.scene.pad_bbox;
            let (cx, cy) = ((x + w / 2.0) as u32, (y + h / 2.0) as u32);
            let centre_unsafe = batch.gt_unsafe.get_pixel(cx, cy).0[0] == 255;
            if !batch.scene.pad_safe {
                assert!(centre_unsafe, "scene {index}: occupied pad must be unsafe");
            }
        }
    }

    #[test]
    fn scenes_vary_in_pad_verdict() {
        let verdicts: Vec<bool> = (0..24)
            .map(|i| {
                generate_batch(1, i, 96, 64, 2, DepthConvention::LargerIsNearer)
                    .scene
                    .pad_safe
            })
            .collect();
        assert!(verdicts.iter().any(|&v| v) && verdicts.iter().any(|&v| !v));
    }
}
