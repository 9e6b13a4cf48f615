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
//! of METHOD.md; "unsafe" below means 255 in it.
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
//! visible through motion, as METHOD.md's agent 1 is asked to judge.
//!
//! Everything comes from a splitmix64 generator seeded by `(seed, scene)`,
//! and pixel textures from a hash of `(x, y, scene seed)`: the same seed
//! gives byte-identical files.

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

/// What a pixel shows; decides its ground-truth label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surface {
    Lawn,
    Patio,
    Road,
    Pad,
    Deck,
    Stairs,
    Car,
    Roof,
    Person,
    Ball,
    Hose,
}

impl Surface {
    fn is_unsafe(self) -> bool {
        !matches!(self, Surface::Lawn | Surface::Patio | Surface::Pad)
    }
}

/// The camera and ground plane of a scene.
#[derive(Debug, Clone, Copy)]
struct Camera {
    width: usize,
    height: usize,
    focal: f64,
    height_m: f64,
    sin_pitch: f64,
    cos_pitch: f64,
}

impl Camera {
    /// Inverse depth (1/m) of a horizontal surface `z` metres above ground, at image row `y`.
    fn disparity(&self, y: f64, z: f64) -> f64 {
        let ray = self.sin_pitch + (y - self.height as f64 / 2.0) / self.focal * self.cos_pitch;
        ray.max(0.05) / (self.height_m - z).max(0.3)
    }

    /// Pixels per metre across the image at row `y` on the ground.
    fn px_per_m(&self, y: f64) -> f64 {
        self.focal * self.disparity(y, 0.0)
    }
}

/// Colour, inverse depth and surface of every pixel of one frame.
struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<[f64; 3]>,
    disparity: Vec<f64>,
    surface: Vec<Surface>,
}

impl Canvas {
    fn index(&self, x: i64, y: i64) -> Option<usize> {
        (x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height)
            .then(|| y as usize * self.width + x as usize)
    }

    /// Paints a pixel if it is nearer than what is there (a z-buffer).
    fn put(&mut self, x: i64, y: i64, disparity: f64, rgb: [f64; 3], surface: Surface) {
        if let Some(i) = self.index(x, y) {
            if disparity >= self.disparity[i] {
                self.disparity[i] = disparity;
                self.rgb[i] = rgb;
                self.surface[i] = surface;
            }
        }
    }
}

/// An axis-aligned box in pixels, `[x0, x1) × [y0, y1)`.
#[derive(Debug, Clone, Copy)]
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Rect {
    fn overlaps(&self, other: &Rect, margin: f64) -> bool {
        self.x0 - margin < other.x1
            && other.x0 - margin < self.x1
            && self.y0 - margin < other.y1
            && other.y0 - margin < self.y1
    }
}

/// A raised box: ground footprint in image space, height, colours.
#[derive(Debug, Clone, Copy)]
struct Block {
    footprint: Rect,
    z: f64,
    top: [f64; 3],
    front: [f64; 3],
    surface: Surface,
    /// Horizontal lines on the top face every this many metres (deck planks), 0 = none.
    planks_m: f64,
}

#[derive(Debug, Clone, Copy)]
struct Walker {
    /// Foot position of the decision frame, in pixels.
    end: (f64, f64),
    /// Movement per frame, in metres on the ground (x across, y along the view).
    step_m: (f64, f64),
    shirt: [f64; 3],
    skin: [f64; 3],
}

struct Layout {
    camera: Camera,
    salt: u64,
    road: Option<Rect>,
    patio: Option<Rect>,
    pad: Rect,
    blocks: Vec<Block>,
    walkers: Vec<Walker>,
    ball: Option<(f64, f64)>,
    hose: Option<Hose>,
    pad_safe: bool,
    description: String,
    objects: Vec<String>,
}

#[derive(Debug, Clone, Copy)]
struct Hose {
    x0: f64,
    x1: f64,
    y: f64,
    amplitude: f64,
    wavelength: f64,
    colour: [f64; 3],
}

const SHIRTS: [[f64; 3]; 6] = [
    [200.0, 40.0, 40.0],
    [40.0, 70.0, 170.0],
    [230.0, 200.0, 60.0],
    [30.0, 30.0, 35.0],
    [240.0, 240.0, 235.0],
    [120.0, 60.0, 150.0],
];
const SKINS: [[f64; 3]; 3] = [[230.0, 195.0, 165.0], [185.0, 135.0, 95.0], [110.0, 75.0, 50.0]];
const CARS: [[f64; 3]; 5] = [
    [180.0, 20.0, 25.0],
    [210.0, 210.0, 215.0],
    [25.0, 30.0, 40.0],
    [40.0, 80.0, 150.0],
    [120.0, 125.0, 130.0],
];

/// Scales a colour (shading).
fn shade(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

fn layout_scene(width: usize, height: usize, scene_seed: u64) -> Layout {
    let mut rng = SplitMix64::new(scene_seed);
    let pitch = rng.range(55.0, 70.0).to_radians();
    let camera = Camera {
        width,
        height,
        focal: 0.55 * width as f64,
        height_m: rng.range(3.0, 5.0),
        sin_pitch: pitch.sin(),
        cos_pitch: pitch.cos(),
    };
    let (w, h) = (width as f64, height as f64);
    let mut taken: Vec<Rect> = Vec::new();
    let mut objects = Vec::new();

    // The road runs along the far edge or one side of the yard.
    let road = if rng.chance(0.6) {
        let r = match rng.int(0, 2) {
            0 => Rect {
                x0: 0.0,
                y0: 0.0,
                x1: w,
                y1: h * rng.range(0.12, 0.2),
            },
            1 => Rect {
                x0: 0.0,
                y0: 0.0,
                x1: w * rng.range(0.1, 0.16),
                y1: h,
            },
            _ => Rect {
                x0: w * rng.range(0.84, 0.9),
                y0: 0.0,
                x1: w,
                y1: h,
            },
        };
        objects.push("road".to_string());
        Some(r)
    } else {
        None
    };

    // The pad lies on the lawn, in the middle band of the frame.
    let pad_side = rng.range(0.8, 1.2);
    let pad_cy = h * rng.range(0.5, 0.75);
    let ppm = camera.px_per_m(pad_cy);
    let (pw, ph) = (pad_side * ppm, pad_side * ppm * camera.sin_pitch);
    let (pw, ph) = (pw.min(w * 0.4), ph.min(h * 0.4));
    let lo_x = road.map_or(0.0, |r| if r.x0 == 0.0 && r.x1 < w { r.x1 } else { 0.0 }) + pw * 0.6;
    let hi_x = road.map_or(w, |r| if r.x0 > 0.0 { r.x0 } else { w }) - pw * 0.6;
    let pad_cx = rng.range(lo_x.min(hi_x), hi_x.max(lo_x));
    let pad = Rect {
        x0: (pad_cx - pw / 2.0).floor().max(0.0),
        y0: (pad_cy - ph / 2.0).floor().max(0.0),
        x1: (pad_cx + pw / 2.0).ceil().min(w),
        y1: (pad_cy + ph / 2.0).ceil().min(h),
    };
    taken.push(pad);
    if let Some(r) = road {
        taken.push(r);
    }

    let try_place = |rng: &mut SplitMix64, size_m: (f64, f64), z: f64, taken: &mut Vec<Rect>| -> Option<Rect> {
        for _ in 0..40 {
            let cy = rng.range(h * 0.15, h * 0.95);
            let ppm = camera.px_per_m(cy);
            let (fw, fh) = (size_m.0 * ppm, size_m.1 * ppm * camera.sin_pitch);
            // Large objects may reach past the frame's edge, as in real footage.
            let cx = rng.range(fw.min(w) * 0.3, w - fw.min(w) * 0.3);
            let lift = z * ppm * camera.cos_pitch;
            let footprint = Rect {
                x0: cx - fw / 2.0,
                y0: cy - fh / 2.0,
                x1: cx + fw / 2.0,
                y1: cy + fh / 2.0,
            };
            let seen = Rect {
                y0: footprint.y0 - lift,
                ..footprint
            };
            if seen.y0 >= -0.3 * (seen.y1 - seen.y0)
                && seen.y1 <= h
                && !taken.iter().any(|t| t.overlaps(&seen, 0.2 * ppm))
            {
                taken.push(seen);
                return Some(footprint);
            }
        }
        None
    };

    let patio = if rng.chance(0.5) {
        let size = (rng.range(2.0, 3.5), rng.range(1.5, 2.5));
        try_place(&mut rng, size, 0.0, &mut taken).inspect(|_| {
            objects.push("patio".to_string());
        })
    } else {
        None
    };

    let mut blocks = Vec::new();
    if rng.chance(0.7) {
        let z = rng.range(0.4, 0.7);
        let size = (rng.range(2.5, 4.0), rng.range(2.0, 3.0));
        let stairs_m = 1.2;
        // Deck and stairs in front of it as one footprint, so nothing lands between them.
        if let Some(all) = try_place(&mut rng, (size.0, size.1 + stairs_m), z, &mut taken) {
            let ppm = camera.px_per_m((all.y0 + all.y1) / 2.0);
            let stairs_px = stairs_m * ppm * camera.sin_pitch;
            let deck = Rect {
                y1: all.y1 - stairs_px,
                ..all
            };
            blocks.push(Block {
                footprint: deck,
                z,
                top: [150.0, 100.0, 60.0],
                front: [95.0, 62.0, 38.0],
                surface: Surface::Deck,
                planks_m: 0.15,
            });
            objects.push("deck".to_string());
            let steps = rng.int(3, 4);
            let sw = 1.2 * ppm;
            let sx = rng.range(deck.x0, (deck.x1 - sw).max(deck.x0));
            for i in 0..steps {
                let depth = stairs_px / steps as f64;
                blocks.push(Block {
                    footprint: Rect {
                        x0: sx,
                        x1: sx + sw,
                        y0: deck.y1 + depth * i as f64,
                        y1: deck.y1 + depth * (i + 1) as f64,
                    },
                    z: z * (steps - i) as f64 / (steps + 1) as f64,
                    top: [175.0, 175.0, 170.0],
                    front: [120.0, 120.0, 118.0],
                    surface: Surface::Stairs,
                    planks_m: 0.0,
                });
            }
            objects.push("stairs".to_string());
        }
    }
    if rng.chance(0.6) {
        if let Some(body) = try_place(&mut rng, (4.2, 1.8), 1.45, &mut taken) {
            let colour = CARS[rng.int(0, CARS.len() - 1)];
            blocks.push(Block {
                footprint: body,
                z: 0.9,
                top: colour,
                front: shade(colour, 0.6),
                surface: Surface::Car,
                planks_m: 0.0,
            });
            let (bw, bh) = (body.x1 - body.x0, body.y1 - body.y0);
            blocks.push(Block {
                footprint: Rect {
                    x0: body.x0 + 0.25 * bw,
                    x1: body.x1 - 0.22 * bw,
                    y0: body.y0 + 0.1 * bh,
                    y1: body.y1 - 0.1 * bh,
                },
                z: 1.45,
                top: shade(colour, 0.9),
                front: [35.0, 45.0, 55.0],
                surface: Surface::Car,
                planks_m: 0.0,
            });
            objects.push("car".to_string());
        }
    }
    if rng.chance(0.35) {
        let z = rng.range(1.0, 1.3);
        let size = (rng.range(1.5, 2.2), rng.range(1.5, 2.0));
        if let Some(shed) = try_place(&mut rng, size, z, &mut taken) {
            blocks.push(Block {
                footprint: shed,
                z,
                top: [125.0, 55.0, 45.0],
                front: [150.0, 140.0, 120.0],
                surface: Surface::Roof,
                planks_m: 0.3,
            });
            objects.push("shed rooftop".to_string());
        }
    }

    // What happens on the pad.
    let pad_centre = ((pad.x0 + pad.x1) / 2.0, (pad.y0 + pad.y1) / 2.0);
    let pad_event = rng.unit();
    let mut walkers = Vec::new();
    let mut ball = None;
    let people = rng.int(0, 2);
    for k in 0..people + usize::from(pad_event < 0.45) {
        let speed = rng.range(0.6, 1.4);
        let heading = rng.range(0.0, std::f64::consts::TAU);
        let step_m = (speed * heading.cos(), speed * heading.sin() * 0.6);
        let end = if k == people && pad_event < 0.3 {
            pad_centre
        } else if k == people {
            // One step short of the pad: it will be on it in the next frame.
            let ppm = camera.px_per_m(pad_centre.1);
            (
                pad_centre.0 - step_m.0 * ppm,
                pad_centre.1 - step_m.1 * ppm * camera.sin_pitch,
            )
        } else {
            (rng.range(0.0, w), rng.range(h * 0.2, h))
        };
        walkers.push(Walker {
            end,
            step_m,
            shirt: SHIRTS[rng.int(0, SHIRTS.len() - 1)],
            skin: SKINS[rng.int(0, SKINS.len() - 1)],
        });
    }
    if !walkers.is_empty() {
        objects.push(super::plural(walkers.len(), "person", "people"));
    }
    let ball_on_pad = (0.45..0.55).contains(&pad_event);
    if ball_on_pad {
        ball = Some((
            pad_centre.0 + (pad.x1 - pad.x0) * 0.2,
            pad_centre.1 - (pad.y1 - pad.y0) * 0.15,
        ));
    } else if rng.chance(0.5) {
        ball = try_place(&mut rng, (0.3, 0.3), 0.22, &mut taken).map(|r| ((r.x0 + r.x1) / 2.0, (r.y0 + r.y1) / 2.0));
    }
    if ball.is_some() {
        objects.push("ball".to_string());
    }
    let hose = if rng.chance(0.5) {
        let y = rng.range(h * 0.3, h * 0.95);
        let x0 = rng.range(0.0, w * 0.4);
        Some(Hose {
            x0,
            x1: x0 + rng.range(w * 0.3, w * 0.6),
            y,
            amplitude: rng.range(0.02, 0.06) * h,
            wavelength: rng.range(0.15, 0.3) * w,
            colour: if rng.chance(0.5) {
                [40.0, 150.0, 60.0]
            } else {
                [230.0, 120.0, 30.0]
            },
        })
    } else {
        None
    };
    if hose.is_some() {
        objects.push("hose".to_string());
    }
    let pad_safe = pad_event >= 0.55;
    let verdict = if pad_event < 0.3 {
        "a person stands on the pad"
    } else if pad_event < 0.45 {
        "a person walks onto the pad"
    } else if ball_on_pad {
        "a ball lies on the pad"
    } else {
        "the pad is free"
    };
    let description = format!(
        "Back yard from {:.1} m, pitch {:.0} degrees, with {}; {verdict}.",
        camera.height_m,
        pitch.to_degrees(),
        if objects.is_empty() {
            "a lawn only".to_string()
        } else {
            objects.join(", ")
        }
    );
    Layout {
        camera,
        salt: mix64(scene_seed ^ 0xA5A5_5A5A_0F0F_F0F0),
        road,
        patio,
        pad,
        blocks,
        walkers,
        ball,
        hose,
        pad_safe,
        description,
        objects,
    }
}

fn inside(r: &Rect, x: f64, y: f64) -> bool {
    x >= r.x0 && x < r.x1 && y >= r.y0 && y < r.y1
}

fn ground(layout: &Layout, canvas: &mut Canvas) {
    let cam = layout.camera;
    let salt = layout.salt;
    for y in 0..canvas.height {
        for x in 0..canvas.width {
            let (fx, fy) = (x as f64, y as f64);
            let n = pixel_noise(x as i64, y as i64, salt);
            let ppm = cam.px_per_m(fy);
            // A slow undulation of the lawn, a few millimetres.
            let bump = 0.004 * ((fx / ppm * 0.7).sin() * (fy / ppm * 0.9 + 1.0).cos());
            let disparity = cam.disparity(fy, bump);
            let (rgb, surface) = if layout.road.is_some_and(|r| inside(&r, fx, fy)) {
                let r = layout.road.expect("checked");
                let along_x = r.x1 - r.x0 > r.y1 - r.y0;
                let (c, len) = if along_x {
                    ((r.y0 + r.y1) / 2.0 - fy, fx / ppm)
                } else {
                    ((r.x0 + r.x1) / 2.0 - fx, fy / ppm)
                };
                let line = c.abs() < (0.06 * ppm).max(0.6) && (len % 3.0) < 1.5;
                if line {
                    ([225.0, 215.0, 120.0], Surface::Road)
                } else {
                    let g = 88.0 + 10.0 * n;
                    ([g, g, g + 4.0], Surface::Road)
                }
            } else if layout.patio.is_some_and(|r| inside(&r, fx, fy)) {
                let joint = ((fx / ppm) % 0.5) < 0.03 || ((fy / (ppm * cam.sin_pitch)) % 0.5) < 0.03;
                let c = if joint {
                    [150.0, 140.0, 125.0]
                } else {
                    [205.0, 190.0, 165.0]
                };
                ([c[0] + 8.0 * n, c[1] + 8.0 * n, c[2] + 8.0 * n], Surface::Patio)
            } else {
                let stripe = if ((fx / ppm) / 0.8).floor() as i64 % 2 == 0 {
                    1.0
                } else {
                    0.88
                };
                let blade = 22.0 * n;
                (
                    [
                        (62.0 + blade * 0.5) * stripe,
                        (128.0 + blade) * stripe,
                        (48.0 + blade * 0.4) * stripe,
                    ],
                    Surface::Lawn,
                )
            };
            let i = y * canvas.width + x;
            canvas.rgb[i] = rgb;
            canvas.disparity[i] = disparity;
            canvas.surface[i] = surface;
        }
    }
}

fn pad(layout: &Layout, canvas: &mut Canvas) {
    let r = layout.pad;
    let (pw, ph) = (r.x1 - r.x0, r.y1 - r.y0);
    for y in r.y0 as i64..r.y1 as i64 {
        for x in r.x0 as i64..r.x1 as i64 {
            let u = (x as f64 + 0.5 - r.x0) / pw;
            let v = (y as f64 + 0.5 - r.y0) / ph;
            let border = !(0.06..0.94).contains(&u) || !(0.06..0.94).contains(&v);
            let bar = (0.25..0.37).contains(&u) || (0.63..0.75).contains(&u);
            let h_mark = (0.2..0.8).contains(&v) && (bar || ((0.25..0.75).contains(&u) && (0.45..0.55).contains(&v)));
            let rgb = if border || h_mark {
                [50.0, 55.0, 60.0]
            } else {
                [236.0, 236.0, 232.0]
            };
            let d = layout.camera.disparity(y as f64, 0.005);
            canvas.put(x, y, d, rgb, Surface::Pad);
        }
    }
}

fn block(layout: &Layout, b: &Block, canvas: &mut Canvas) {
    let cam = layout.camera;
    let f = b.footprint;
    let lift = b.z * cam.px_per_m((f.y0 + f.y1) / 2.0) * cam.cos_pitch;
    let (top0, top1) = (f.y0 - lift, f.y1 - lift);
    for y in top0.floor() as i64..f.y1.ceil() as i64 {
        let fy = y as f64 + 0.5;
        for x in f.x0.floor() as i64..f.x1.ceil() as i64 {
            let n = pixel_noise(x, y, layout.salt ^ 0x55);
            if fy < top1 && fy >= top0 {
                let d = cam.disparity(fy, b.z);
                let ppm = cam.px_per_m(fy);
                let plank = b.planks_m > 0.0 && ((fy - top0) / (ppm * cam.sin_pitch) % b.planks_m) < 0.02;
                let c = if plank { shade(b.top, 0.7) } else { b.top };
                canvas.put(x, y, d, [c[0] + 6.0 * n, c[1] + 6.0 * n, c[2] + 6.0 * n], b.surface);
            } else if fy >= top1 {
                // The front face: from the top face's edge down to the ground.
                let t = ((fy - top1) / (f.y1 - top1).max(1e-6)).clamp(0.0, 1.0);
                let d_top = cam.disparity(top1, b.z);
                let d_ground = cam.disparity(f.y1, 0.0);
                let d = d_top + (d_ground - d_top) * t;
                canvas.put(
                    x,
                    y,
                    d,
                    [b.front[0] + 4.0 * n, b.front[1] + 4.0 * n, b.front[2] + 4.0 * n],
                    b.surface,
                );
            }
        }
    }
}

fn walker_at(layout: &Layout, w: &Walker, frames_before_end: f64) -> (f64, f64) {
    let ppm = layout.camera.px_per_m(w.end.1);
    (
        w.end.0 - w.step_m.0 * ppm * frames_before_end,
        w.end.1 - w.step_m.1 * ppm * layout.camera.sin_pitch * frames_before_end,
    )
}

fn person(layout: &Layout, w: &Walker, foot: (f64, f64), canvas: &mut Canvas) {
    let cam = layout.camera;
    let ppm = cam.px_per_m(foot.1);
    // Seen obliquely, a standing person is a blob leaning up the image.
    let (rx, ry) = ((0.25 * ppm).max(1.5), (0.5 * ppm).max(2.0));
    let (cx, cy) = (foot.0, foot.1 - ry * 0.8);
    let head = (cx, cy - ry * 0.55, (0.12 * ppm).max(1.0));
    for y in (cy - ry).floor() as i64..=(cy + ry).ceil() as i64 {
        for x in (cx - rx).floor() as i64..=(cx + rx).ceil() as i64 {
            let (dx, dy) = ((x as f64 - cx) / rx, (y as f64 - cy) / ry);
            let d2 = dx * dx + dy * dy;
            if d2 > 1.0 {
                continue;
            }
            let hx = x as f64 - head.0;
            let hy = y as f64 - head.1;
            let h2 = (hx * hx + hy * hy) / (head.2 * head.2);
            // A torso sloping from 0.5 m at its rim to 1.4 m, the gaps beside the arms lower,
            // the head a separate bump up to 1.75 m: a person is not flat.
            let arm_gap = (0.55..0.7).contains(&dx.abs());
            let (z, rgb) = if h2 <= 1.0 {
                (1.55 + 0.2 * (1.0 - h2).sqrt(), w.skin)
            } else {
                let torso = (0.5 + 0.9 * (1.0 - d2.sqrt())) * if arm_gap { 0.8 } else { 1.0 };
                (torso, if arm_gap { shade(w.shirt, 0.75) } else { w.shirt })
            };
            let disparity = cam.disparity(foot.1, z);
            canvas.put(x, y, disparity, rgb, Surface::Person);
        }
    }
}

fn ball(layout: &Layout, at: (f64, f64), canvas: &mut Canvas) {
    let cam = layout.camera;
    let r = (0.11 * cam.px_per_m(at.1)).max(1.5);
    for y in (at.1 - r).floor() as i64..=(at.1 + r).ceil() as i64 {
        for x in (at.0 - r).floor() as i64..=(at.0 + r).ceil() as i64 {
            let (dx, dy) = ((x as f64 - at.0) / r, (y as f64 - at.1) / r);
            let d2 = dx * dx + dy * dy;
            if d2 > 1.0 {
                continue;
            }
            let z = 0.11 + 0.11 * (1.0 - d2).sqrt();
            let patch = pixel_noise(
                (x as f64 / (r * 0.5)) as i64,
                (y as f64 / (r * 0.5)) as i64,
                layout.salt,
            ) > 0.5;
            let rgb = if patch {
                [40.0, 40.0, 45.0]
            } else {
                [245.0, 245.0, 245.0]
            };
            canvas.put(x, y, cam.disparity(at.1, z), rgb, Surface::Ball);
        }
    }
}

fn hose_path(h: &Hose, x: f64) -> f64 {
    h.y + h.amplitude * (std::f64::consts::TAU * (x - h.x0) / h.wavelength).sin()
}

fn hose(layout: &Layout, h: &Hose, canvas: &mut Canvas) {
    let cam = layout.camera;
    let mut x = h.x0;
    while x < h.x1 {
        let y = hose_path(h, x);
        let half = (0.015 * cam.px_per_m(y)).max(0.5);
        for yy in (y - half).round() as i64..=(y + half).round() as i64 {
            canvas.put(x as i64, yy, cam.disparity(yy as f64, 0.03), h.colour, Surface::Hose);
        }
        x += 0.5;
    }
}

fn render_frame(layout: &Layout, frame: usize, frames: usize) -> Canvas {
    let (width, height) = (layout.camera.width, layout.camera.height);
    let mut canvas = Canvas {
        width,
        height,
        rgb: vec![[0.0; 3]; width * height],
        disparity: vec![0.0; width * height],
        surface: vec![Surface::Lawn; width * height],
    };
    ground(layout, &mut canvas);
    pad(layout, &mut canvas);
    if let Some(h) = &layout.hose {
        hose(layout, h, &mut canvas);
    }
    for b in &layout.blocks {
        block(layout, b, &mut canvas);
    }
    if let Some(at) = layout.ball {
        ball(layout, at, &mut canvas);
    }
    let before_end = (frames - 1 - frame) as f64;
    for w in &layout.walkers {
        let foot = walker_at(layout, w, before_end);
        person(layout, w, foot, &mut canvas);
    }
    canvas
}

/// Generates scene number `index` of the set seeded by `seed`.
pub fn generate_batch(seed: u64, index: usize, width: usize, height: usize, frames: usize) -> SyntheticBatch {
    let scene_seed = mix64(seed ^ mix64(index as u64 + 1));
    let layout = layout_scene(width, height, scene_seed);
    let canvases: Vec<Canvas> = (0..frames).map(|f| render_frame(&layout, f, frames)).collect();
    // One depth scale for the batch, so the frames agree with each other.
    let max_disparity = canvases
        .iter()
        .flat_map(|c| c.disparity.iter().copied())
        .fold(f64::MIN_POSITIVE, f64::max);
    let scale = 60_000.0 / max_disparity;
    let mut rgb_frames = Vec::with_capacity(frames);
    let mut depth = Vec::with_capacity(frames);
    for (f, canvas) in canvases.iter().enumerate() {
        let frame_salt = layout.salt ^ mix64(f as u64 + 17);
        let mut rgb = RgbImage::new(width as u32, height as u32);
        let mut dep = ImageBuffer::<Luma<u16>, Vec<u16>>::new(width as u32, height as u32);
        for y in 0..height {
            for x in 0..width {
                let i = y * width + x;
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
                let noise = 1.0 + 0.0004 * pixel_noise(x as i64, y as i64, frame_salt ^ 0xD1);
                let v = (canvas.disparity[i] * noise * scale).round().clamp(0.0, 65_535.0) as u16;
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
    if !layout.pad_safe {
        for y in p.y0 as usize..p.y1 as usize {
            for x in p.x0 as usize..p.x1 as usize {
                unsafe_px[y * width + x] = true;
            }
        }
    }
    let gt_unsafe = GrayImage::from_fn(width as u32, height as u32, |x, y| {
        Luma([if unsafe_px[y as usize * width + x as usize] {
            255
        } else {
            0
        }])
    });
    SyntheticBatch {
        frames: rgb_frames,
        depth,
        gt_unsafe,
        scene: SceneLabel {
            pad_safe: layout.pad_safe,
            pad_bbox: [p.x0, p.y0, p.x1 - p.x0, p.y1 - p.y0],
            description: layout.description,
            objects: layout.objects,
        },
    }
}

/// Writes one batch's files into `dir` (created if missing).
pub fn write_batch(batch: &SyntheticBatch, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (i, frame) in batch.frames.iter().enumerate() {
        let path = dir.join(format!("frame_{i}.png"));
        frame
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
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

/// Generates `scenes` batches as `out/scene_000`, `out/scene_001`, ...
pub fn write_dataset(
    out: &Path,
    scenes: usize,
    seed: u64,
    size: (u32, u32),
    frames: usize,
) -> anyhow::Result<Vec<PathBuf>> {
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
        let batch = generate_batch(seed, index, size.0 as usize, size.1 as usize, frames);
        let dir = out.join(format!("scene_{index:03}"));
        write_batch(&batch, &dir)?;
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
        let batch = generate_batch(3, 0, 160, 96, 2);
        let d = &batch.depth[1];
        // Column 0 may hold a road but is ground all the way down.
        let top = d.get_pixel(0, 1).0[0];
        let bottom = d.get_pixel(0, 94).0[0];
        assert!(bottom > top, "bottom {bottom} should be nearer than top {top}");
    }

    #[test]
    fn an_unsafe_pad_is_unsafe_in_the_ground_truth() {
        for index in 0..16 {
            let batch = generate_batch(5, index, 160, 96, 5);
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
            .map(|i| generate_batch(1, i, 96, 64, 2).scene.pad_safe)
            .collect();
        assert!(verdicts.iter().any(|&v| v) && verdicts.iter().any(|&v| !v));
    }
}
