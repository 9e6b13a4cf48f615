//! The scene of a synthetic batch: its surfaces, camera, canvas and objects, laid out
//! from the scene's seed.

use super::{mix64, SplitMix64};

/// What a pixel shows; decides its ground-truth label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Surface {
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
    pub(super) fn is_unsafe(self) -> bool {
        !matches!(self, Surface::Lawn | Surface::Patio | Surface::Pad)
    }
}

/// The camera and ground plane of a scene.
#[derive(Debug, Clone, Copy)]
pub(super) struct Camera {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) focal: f64,
    pub(super) height_m: f64,
    pub(super) sin_pitch: f64,
    pub(super) cos_pitch: f64,
}

impl Camera {
    /// Inverse depth (1/m) of a horizontal surface `z` metres above ground, at image row `y`.
    pub(super) fn disparity(&self, y: f64, z: f64) -> f64 {
        let ray = self.sin_pitch + (y - self.height as f64 / 2.0) / self.focal * self.cos_pitch;
        ray.max(0.05) / (self.height_m - z).max(0.3)
    }

    /// The run option that states this camera: the principal point is the image's
    /// centre as `disparity` takes it, `(W/2, H/2)`.
    pub(super) fn option(&self) -> crate::pipeline::camera::Camera {
        crate::pipeline::camera::Camera {
            altitude_m: self.height_m,
            pitch_deg: self.sin_pitch.atan2(self.cos_pitch).to_degrees(),
            hfov_deg: None,
            focal_px: Some(self.focal),
            principal_px: Some([self.width as f64 / 2.0, self.height as f64 / 2.0]),
            roll_deg: 0.0,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
    }

    /// Pixels per metre across the image at row `y` on the ground.
    pub(super) fn px_per_m(&self, y: f64) -> f64 {
        self.focal * self.disparity(y, 0.0)
    }
}

/// Colour, inverse depth and surface of every pixel of one frame.
pub(super) struct Canvas {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) rgb: Vec<[f64; 3]>,
    pub(super) disparity: Vec<f64>,
    pub(super) surface: Vec<Surface>,
    /// The box `[x, y, w, h]` of the pixels each person was drawn on (the people in view).
    pub(super) people: Vec<[f64; 4]>,
}

impl Canvas {
    pub(super) fn index(&self, x: i64, y: i64) -> Option<usize> {
        (x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height)
            .then(|| y as usize * self.width + x as usize)
    }

    /// Paints a pixel if it is nearer than what is there (a z-buffer).
    /// Draws a pixel unless something nearer is there; whether it was drawn.
    pub(super) fn put(&mut self, x: i64, y: i64, disparity: f64, rgb: [f64; 3], surface: Surface) -> bool {
        match self.index(x, y) {
            Some(i) if disparity >= self.disparity[i] => {
                self.disparity[i] = disparity;
                self.rgb[i] = rgb;
                self.surface[i] = surface;
                true
            }
            _ => false,
        }
    }
}

/// An axis-aligned box in pixels, `[x0, x1) × [y0, y1)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Rect {
    pub(super) x0: f64,
    pub(super) y0: f64,
    pub(super) x1: f64,
    pub(super) y1: f64,
}

impl Rect {
    pub(super) fn overlaps(&self, other: &Rect, margin: f64) -> bool {
        self.x0 - margin < other.x1
            && other.x0 - margin < self.x1
            && self.y0 - margin < other.y1
            && other.y0 - margin < self.y1
    }
}

/// A raised box: ground footprint in image space, height, colours.
#[derive(Debug, Clone, Copy)]
pub(super) struct Block {
    pub(super) footprint: Rect,
    pub(super) z: f64,
    pub(super) top: [f64; 3],
    pub(super) front: [f64; 3],
    pub(super) surface: Surface,
    /// Horizontal lines on the top face every this many metres (deck planks), 0 = none.
    pub(super) planks_m: f64,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Walker {
    /// Foot position at frame `at_frame`, in pixels.
    pub(super) end: (f64, f64),
    /// The frame (of the batch, or of a sequence) at which the feet are at `end`: the
    /// decision frame of a single batch.
    pub(super) at_frame: f64,
    /// Movement per frame, in metres on the ground (x across, y along the view).
    pub(super) step_m: (f64, f64),
    pub(super) shirt: [f64; 3],
    pub(super) skin: [f64; 3],
}

#[derive(Clone)]
pub(super) struct Layout {
    pub(super) camera: Camera,
    pub(super) salt: u64,
    pub(super) road: Option<Rect>,
    pub(super) patio: Option<Rect>,
    pub(super) pad: Rect,
    pub(super) blocks: Vec<Block>,
    pub(super) walkers: Vec<Walker>,
    pub(super) ball: Option<(f64, f64)>,
    pub(super) hose: Option<Hose>,
    pub(super) pad_safe: bool,
    pub(super) description: String,
    pub(super) objects: Vec<String>,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Hose {
    pub(super) x0: f64,
    pub(super) x1: f64,
    pub(super) y: f64,
    pub(super) amplitude: f64,
    pub(super) wavelength: f64,
    pub(super) colour: [f64; 3],
}

pub(super) const SHIRTS: [[f64; 3]; 6] = [
    [200.0, 40.0, 40.0],
    [40.0, 70.0, 170.0],
    [230.0, 200.0, 60.0],
    [30.0, 30.0, 35.0],
    [240.0, 240.0, 235.0],
    [120.0, 60.0, 150.0],
];
pub(super) const SKINS: [[f64; 3]; 3] = [[230.0, 195.0, 165.0], [185.0, 135.0, 95.0], [110.0, 75.0, 50.0]];
pub(super) const CARS: [[f64; 3]; 5] = [
    [180.0, 20.0, 25.0],
    [210.0, 210.0, 215.0],
    [25.0, 30.0, 40.0],
    [40.0, 80.0, 150.0],
    [120.0, 125.0, 130.0],
];

/// Scales a colour (shading).
pub(super) fn shade(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// The layout of a scene whose decision frame is frame `frames - 1`.
pub(super) fn layout_scene(width: usize, height: usize, frames: usize, scene_seed: u64) -> Layout {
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
            at_frame: frames as f64 - 1.0,
            step_m,
            shirt: SHIRTS[rng.int(0, SHIRTS.len() - 1)],
            skin: SKINS[rng.int(0, SKINS.len() - 1)],
        });
    }
    if !walkers.is_empty() {
        objects.push(crate::eval::plural(walkers.len(), "person", "people"));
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
