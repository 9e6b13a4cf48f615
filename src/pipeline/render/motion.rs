//! The `motion` picture: what moved over a batch, on the decision frame.
//!
//! The hazards are washed as on the other overlays (a moving object's predicted
//! footprint is among them); each track is drawn over them: its path through the
//! batch (solid, a dot where each frame saw it), its box now, where it is predicted to
//! be every second to the horizon (dashed, hollow rings), and a label with its id and
//! speed (on the ground with a camera, else in the image).

use image::{Rgb, RgbImage};

use super::{draw_ring, keyed_hazard_overlay, line_width};
use crate::pipeline::motion::Track;
use crate::pipeline::text::{Line, Rect};

/// A track's colour: cyan stands out from the red hazards and from grass and roofs.
pub const TRACK_COLOUR: Rgb<u8> = Rgb([0, 210, 255]);

/// Its prediction's colour: the same hue, lighter.
const PREDICTED_COLOUR: Rgb<u8> = Rgb([170, 240, 255]);

/// Paints the segment from `a` to `b`, `width` pixels wide, as disks a pixel apart;
/// with `dash` the segment is drawn in dashes and gaps of that many pixels.
fn draw_segment(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], width: f64, dash: Option<f64>, colour: Rgb<u8>) {
    let length = (b[0] - a[0]).hypot(b[1] - a[1]);
    let steps = length.ceil().max(1.0) as usize;
    for step in 0..=steps {
        let along = length * step as f64 / steps as f64;
        if dash.is_some_and(|dash| (along / dash) as usize % 2 == 1) {
            continue;
        }
        let t = step as f64 / steps as f64;
        let (x, y) = (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t);
        draw_ring(img, x, y, width / 2.0, width, colour);
    }
}

/// What a track's label says: its id and speed.
fn track_label(track: &Track) -> String {
    match &track.ground {
        Some(ground) => format!("{} · {:.1} m/s", track.id, ground.speed_m_s),
        None => format!("{} · {:.0} px/s", track.id, track.speed_px_s),
    }
}

/// Draws `text` in the track's colour on a dark box centred at `cx`, its top at `top`
/// (clipped to the picture).
fn draw_label(img: &mut RgbImage, text: &str, cx: f64, top: f64) {
    let size = (img.width().min(img.height()) as f32 / 26.0).max(11.0);
    let line = Line::new(text, size);
    let pad = (size * 0.3).round().max(2.0);
    let (w, h) = (line.width + 2.0 * pad, line.height() + 2.0 * pad);
    let x0 = (cx as f32 - w / 2.0).clamp(0.0, (img.width() as f32 - w).max(0.0));
    let y0 = (top as f32).clamp(0.0, (img.height() as f32 - h).max(0.0));
    let (width, height) = (img.width() as i64, img.height() as i64);
    for y in (y0 as i64).max(0)..((y0 + h) as i64).min(height) {
        for x in (x0 as i64).max(0)..((x0 + w) as i64).min(width) {
            img.put_pixel(x as u32, y as u32, Rgb([20, 20, 20]));
        }
    }
    line.draw_at(img, x0 + pad, y0 + pad, TRACK_COLOUR);
}

/// `wash` ([`super::hazard_wash`]) with every track drawn, the legend (with the tracks'
/// key, in the corner they cross least) and `caption`.
pub fn motion_picture(wash: &RgbImage, tracks: &[Track], caption: &str) -> RgbImage {
    let mut out = wash.clone();
    let width = line_width(&out);
    for track in tracks {
        let now = *track.positions_px.last().expect("a track has its position now");
        let mut ahead = vec![now];
        ahead.extend(&track.predicted_px);
        for pair in ahead.windows(2) {
            draw_segment(&mut out, pair[0], pair[1], width, Some(4.0 * width), PREDICTED_COLOUR);
        }
        for &[x, y] in &track.predicted_px {
            draw_ring(&mut out, x, y, 3.0 * width, width, PREDICTED_COLOUR);
        }
        for pair in track.positions_px.windows(2) {
            draw_segment(&mut out, pair[0], pair[1], width, None, TRACK_COLOUR);
        }
        for &[x, y] in &track.positions_px {
            draw_ring(&mut out, x, y, 2.0 * width, 2.0 * width, TRACK_COLOUR);
        }
        let [x0, y0, x1, y1] = track.bbox_px;
        for (a, b) in [
            ([x0, y0], [x1, y0]),
            ([x1, y0], [x1, y1]),
            ([x1, y1], [x0, y1]),
            ([x0, y1], [x0, y0]),
        ] {
            draw_segment(&mut out, a, b, width, None, TRACK_COLOUR);
        }
        // Below its box: the legend sits in a top corner.
        draw_label(&mut out, &track_label(track), (x0 + x1) / 2.0, y1 + width);
    }
    let keys = [
        (TRACK_COLOUR, "moving: its path and where it is now"),
        (PREDICTED_COLOUR, "where it will be, a ring a second"),
    ];
    let avoid: Vec<Rect> = tracks.iter().map(track_extent).collect();
    keyed_hazard_overlay(&out, caption, if tracks.is_empty() { &[] } else { &keys }, &avoid)
}

/// The box around a track's path, its box now and its predictions.
fn track_extent(track: &Track) -> Rect {
    let [x0, y0, x1, y1] = track.bbox_px;
    let points = track.positions_px.iter().chain(&track.predicted_px);
    let (x0, y0, x1, y1) = points.fold((x0, y0, x1, y1), |(a, b, c, d), &[x, y]| {
        (a.min(x), b.min(y), c.max(x), d.max(y))
    });
    Rect {
        x0: x0.floor() as i64,
        y0: y0.floor() as i64,
        x1: x1.ceil() as i64,
        y1: y1.ceil() as i64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::render::hazard_wash;
    use crate::pipeline::Mask;

    /// A walker going right in the bottom right of a 640×400 frame.
    fn track() -> Track {
        Track {
            id: 1,
            positions_px: vec![[340.0, 300.0], [360.0, 300.0], [380.0, 300.0]],
            bbox_px: [372.0, 284.0, 388.0, 316.0],
            velocity_px_s: [20.0, 0.0],
            speed_px_s: 20.0,
            heading_deg: 90.0,
            predicted_px: vec![[400.0, 300.0], [420.0, 300.0], [440.0, 300.0]],
            ground: None,
            reaches_pad: false,
        }
    }

    #[test]
    fn a_track_is_drawn_along_its_path_and_ahead_of_it_with_its_key_and_nothing_else_changes() {
        let frame = RgbImage::from_pixel(640, 400, Rgb([90, 120, 80]));
        let wash = hazard_wash(&frame, &Mask::empty(640, 400));
        let without = motion_picture(&wash, &[], "method gradient");
        let with = motion_picture(&wash, &[track()], "method gradient");
        assert_eq!(with.dimensions(), (640, 400));
        // Its past positions in the track's colour, its predictions lighter.
        assert_eq!(*with.get_pixel(350, 300), TRACK_COLOUR);
        assert_eq!(*with.get_pixel(440, 294), PREDICTED_COLOUR);
        // The key joins the legend, in the corner away from the track (top left).
        let in_key = |x: u32, y: u32| x < 320 && y < 160;
        assert!((0..160).any(|y| (0..320).any(|x| *with.get_pixel(x, y) == TRACK_COLOUR)));
        // Elsewhere, the picture is the plain overlay.
        let on_track = |x: u32, y: u32| (320..480).contains(&x) && (250..360).contains(&y);
        let stray = (0..400)
            .flat_map(|y| (0..640).map(move |x| (x, y)))
            .filter(|&(x, y)| with.get_pixel(x, y) != without.get_pixel(x, y))
            .find(|&(x, y)| !on_track(x, y) && !in_key(x, y));
        assert_eq!(stray, None);
    }

    #[test]
    fn the_label_says_the_speed_on_the_ground_when_there_is_a_camera() {
        let mut on_ground = track();
        assert_eq!(track_label(&on_ground), "1 · 20 px/s");
        on_ground.ground = Some(crate::pipeline::motion::TrackGround {
            positions_m: vec![[0.0, 5.0], [1.2, 5.0]],
            speed_m_s: 0.6,
            heading_deg: 90.0,
        });
        assert_eq!(track_label(&on_ground), "1 · 0.6 m/s");
    }
}
