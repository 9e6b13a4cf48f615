//! Drawing one frame of a laid-out scene: colour, inverse depth and surface per pixel.

use super::pixel_noise;
use super::scene::*;

pub(super) fn inside(r: &Rect, x: f64, y: f64) -> bool {
    x >= r.x0 && x < r.x1 && y >= r.y0 && y < r.y1
}

pub(super) fn ground(layout: &Layout, canvas: &mut Canvas) {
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

pub(super) fn pad(layout: &Layout, canvas: &mut Canvas) {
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

pub(super) fn block(layout: &Layout, b: &Block, canvas: &mut Canvas) {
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

/// Where a walker's feet are `frames_before_end` frames before it reaches `end`.
pub(super) fn walker_at(layout: &Layout, w: &Walker, frames_before_end: f64) -> (f64, f64) {
    let ppm = layout.camera.px_per_m(w.end.1);
    (
        w.end.0 - w.step_m.0 * ppm * frames_before_end,
        w.end.1 - w.step_m.1 * ppm * layout.camera.sin_pitch * frames_before_end,
    )
}

/// Trousers and hair, chosen from the shirt so the scene's random sequence (and so
/// every layout) does not depend on them.
const TROUSERS: [[f64; 3]; 4] = [
    [42.0, 50.0, 88.0],
    [70.0, 62.0, 50.0],
    [35.0, 35.0, 38.0],
    [95.0, 100.0, 110.0],
];
const HAIR: [[f64; 3]; 3] = [[55.0, 38.0, 22.0], [25.0, 22.0, 20.0], [150.0, 110.0, 60.0]];
const SHOES: [f64; 3] = [30.0, 30.0, 32.0];

/// Which part of a standing figure a point is, in head units `u` (the figure is 8.6 `u`
/// tall) from the point between its feet, `up` upwards: legs with a gap between them and
/// shoes, a torso with arms beside it and hands below, a neck, a head with hair on top.
fn figure_part(dx: f64, up: f64) -> Option<FigurePart> {
    let ellipse = |cx: f64, cy: f64, rx: f64, ry: f64| ((dx - cx) / rx).powi(2) + ((up - cy) / ry).powi(2) <= 1.0;
    let side = dx.abs();
    if ellipse(0.0, 8.2, 0.62, 0.4) && up > 7.9 {
        Some(FigurePart::Hair)
    } else if ellipse(0.0, 7.85, 0.6, 0.7) || (side <= 0.25 && (6.8..7.3).contains(&up)) {
        Some(FigurePart::Skin)
    } else if side <= 1.1 && (3.8..6.9).contains(&up) || (1.1..1.6).contains(&side) && (4.2..6.8).contains(&up) {
        Some(FigurePart::Shirt)
    } else if ellipse(1.35, 3.9, 0.3, 0.35) || ellipse(-1.35, 3.9, 0.3, 0.35) {
        Some(FigurePart::Skin)
    } else if (0.1..1.0).contains(&side) && (0.0..0.3).contains(&up) {
        Some(FigurePart::Shoe)
    } else if (0.1..0.9).contains(&side) && (0.2..4.0).contains(&up) {
        Some(FigurePart::Trousers)
    } else {
        None
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum FigurePart {
    Hair,
    Skin,
    Shirt,
    Trousers,
    Shoe,
}

/// A person standing at `foot`: seen obliquely, an upright figure about 1 m of ground
/// tall in the image and half a metre wide, each point as high above the ground as it
/// is up the figure (to 1.75 m at the top of the head), shaded round at its sides.
pub(super) fn person(layout: &Layout, w: &Walker, foot: (f64, f64), canvas: &mut Canvas) {
    let cam = layout.camera;
    let ppm = cam.px_per_m(foot.1);
    let u = (ppm / 8.6).max(0.35);
    let pick = (w.shirt[0] + w.shirt[1] * 3.0 + w.shirt[2] * 7.0) as usize;
    let (trousers, hair) = (TROUSERS[pick % TROUSERS.len()], HAIR[pick / 3 % HAIR.len()]);
    let (x0, x1) = ((foot.0 - 1.7 * u).floor() as i64, (foot.0 + 1.7 * u).ceil() as i64);
    let (y0, y1) = ((foot.1 - 8.7 * u).floor() as i64, foot.1.ceil() as i64);
    let mut drawn: Option<[i64; 4]> = None;
    for y in y0..=y1 {
        for x in x0..=x1 {
            // The pixel's centre, in head units from the feet.
            let dx = (x as f64 + 0.5 - foot.0) / u;
            let up = (foot.1 - (y as f64 + 0.5)) / u;
            let Some(part) = figure_part(dx, up) else { continue };
            let colour = match part {
                FigurePart::Hair => hair,
                FigurePart::Skin => w.skin,
                FigurePart::Shirt => w.shirt,
                FigurePart::Trousers => trousers,
                FigurePart::Shoe => SHOES,
            };
            let round = 0.78 + 0.22 * (1.0 - (dx / 1.6).powi(2)).max(0.0);
            let z = (1.75 * up / 8.6).clamp(0.02, 1.75);
            if canvas.put(x, y, cam.disparity(foot.1, z), shade(colour, round), Surface::Person) {
                drawn = Some(match drawn {
                    None => [x, y, x, y],
                    Some(b) => [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)],
                });
            }
        }
    }
    if let Some([x0, y0, x1, y1]) = drawn {
        canvas
            .people
            .push([x0 as f64, y0 as f64, (x1 - x0 + 1) as f64, (y1 - y0 + 1) as f64]);
    }
}

pub(super) fn ball(layout: &Layout, at: (f64, f64), canvas: &mut Canvas) {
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

pub(super) fn hose_path(h: &Hose, x: f64) -> f64 {
    h.y + h.amplitude * (std::f64::consts::TAU * (x - h.x0) / h.wavelength).sin()
}

pub(super) fn hose(layout: &Layout, h: &Hose, canvas: &mut Canvas) {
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

/// Draws frame `frame` of a layout: everything still, the walkers where they are then.
pub(super) fn render_frame(layout: &Layout, frame: usize) -> Canvas {
    let (width, height) = (layout.camera.width, layout.camera.height);
    let mut canvas = Canvas {
        width,
        height,
        rgb: vec![[0.0; 3]; width * height],
        disparity: vec![0.0; width * height],
        surface: vec![Surface::Lawn; width * height],
        people: Vec::new(),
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
    for w in &layout.walkers {
        let foot = walker_at(layout, w, w.at_frame - frame as f64);
        person(layout, w, foot, &mut canvas);
    }
    canvas
}
