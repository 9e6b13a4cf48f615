//! Motion within a batch: what moved between the last frames of a hovering drone,
//! where it is going, and the ground it will cover over the next seconds.
//!
//! 1. **Registration** ([`registration`]): a hover drifts; each earlier frame's
//!    translation onto the decision frame, found coarse to fine on a pyramid of block
//!    means, and its colours read over `CELL × CELL` pixel cells through it, brightness
//!    matched (sensor noise averages out in the cells, and the rest works on 1/16 of the
//!    pixels).
//! 2. **Foreground** ([`foreground`]): cells that differ from the frames' median by
//!    more than noise and texture explain, as 8-connected objects.
//! 3. **Tracks** (here): each object of the decision frame is followed back, frame by
//!    frame, to the nearest object of about its size within a step of
//!    [`MAX_STEP_CELLS`]; it is a track when it was found in at least two frames and its
//!    centroid moved at least [`MIN_TRAVEL_CELLS`] cells (what stands still is for the
//!    geometry and the detector).
//! 4. **Velocity and prediction**: from the first to the last position over the time
//!    between them; the object's cells, swept along the velocity over `horizon_s` in
//!    steps of at most a cell, are its footprint: unsafe now and in the seconds to come.
//!    With a camera, positions are also on the ground (the foot point, the bottom centre
//!    of the object's box) in metres, with speed and heading there.

mod foreground;
pub mod registration;

use image::RgbImage;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::camera::CameraModel;
use super::Mask;

/// Pixels on a side of the cells motion is found on.
pub const CELL: usize = 4;
/// The farthest an object may go between two frames and still be the same one, cells.
pub const MAX_STEP_CELLS: f64 = 60.0;
/// How far a track's centroid must have gone over the batch, cells.
pub const MIN_TRAVEL_CELLS: f64 = 2.0;
/// The fewest frames of a batch that motion is on for by default: with two, the
/// background (the median of the frames) is their mean, and a walker leaves a ghost
/// where it stood.
pub const DEFAULT_MIN_FRAMES: usize = 3;

/// Bytes per pixel one compared frame holds while motion runs, beside the frame itself:
/// its 16-bit channel sums over 2×2 pixels (1½ B), their luma (1 B) and coarser grids
/// (⅓ B), its moved colours (¾ B), and the foreground's sorted copies of them (¾ B).
/// The memory budget counts it (a bound, not a measure, with room to spare).
pub const MOTION_BYTES_PER_PIXEL: u64 = 7;

/// The `motion` run options.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MotionParams {
    /// Look for motion. Absent (or null): on for the methods that go beyond the paper
    /// (`seesay`, `geometry`, `detector+geometry`) in batches of 3 frames or more, off
    /// for the paper's baselines, which judge each frame on its own as the paper does.
    /// `true` turns it on for any method and batches of 2 frames or more (a baseline
    /// with motion is no longer the paper's); `false` turns it off. A run's effective
    /// options say which was used.
    pub enabled: Option<bool>,
    /// How many of the batch's last frames are compared (2 to 16; the decision frame is
    /// the last). Each costs a decode; with fewer than 5, a walker slower than its own
    /// width a frame leaves ghosts where it stood in two of three frames.
    #[schema(minimum = 2, maximum = 16)]
    pub frames: usize,
    /// Seconds between two frames of a batch.
    #[schema(exclusive_minimum = 0.0, maximum = 60.0)]
    pub frame_interval_s: f64,
    /// How far ahead a moving object's footprint is unsafe, seconds.
    #[schema(minimum = 0.0, maximum = 30.0)]
    pub horizon_s: f64,
}

impl Default for MotionParams {
    fn default() -> Self {
        Self {
            enabled: None,
            frames: 5,
            frame_interval_s: 1.0,
            horizon_s: 3.0,
        }
    }
}

impl MotionParams {
    /// Whether a batch of `frame_count` frames is looked at for motion: as `enabled`
    /// says, else when its method looks for motion `by_default` and the batch has
    /// [`DEFAULT_MIN_FRAMES`] frames or more.
    pub fn looks_for_motion(&self, by_default: bool, frame_count: usize) -> bool {
        self.enabled.unwrap_or(by_default && frame_count >= DEFAULT_MIN_FRAMES)
    }

    /// Checks every key; the message names the key and what is allowed.
    pub fn check(&self) -> Result<(), String> {
        if !(2..=16).contains(&self.frames) {
            return Err(format!("motion.frames must be from 2 to 16, got {}", self.frames));
        }
        if !(self.frame_interval_s.is_finite() && self.frame_interval_s > 0.0 && self.frame_interval_s <= 60.0) {
            return Err(format!(
                "motion.frame_interval_s must be in (0, 60] seconds, got {}",
                self.frame_interval_s
            ));
        }
        if !(self.horizon_s.is_finite() && (0.0..=30.0).contains(&self.horizon_s)) {
            return Err(format!(
                "motion.horizon_s must be in [0, 30] seconds, got {}",
                self.horizon_s
            ));
        }
        Ok(())
    }
}

/// A moving object, in the decision frame's pixels (earlier frames registered to it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Track {
    /// From 1, in the order of the decision frame's objects (top to bottom).
    pub id: usize,
    /// Its centroid `[x, y]` in each frame it was found in, oldest first.
    pub positions_px: Vec<[f64; 2]>,
    /// Its box `[x0, y0, x1, y1]` in the decision frame.
    pub bbox_px: [f64; 4],
    /// `[vx, vy]`, pixels per second.
    pub velocity_px_s: [f64; 2],
    pub speed_px_s: f64,
    /// Where it is going in the image, degrees clockwise from up.
    pub heading_deg: f64,
    /// Its centroid every second ahead, to the horizon.
    pub predicted_px: Vec<[f64; 2]>,
    /// Its foot point's path on the ground, with a camera.
    pub ground: Option<TrackGround>,
    /// Whether its footprint over the horizon reaches the pad's box.
    pub reaches_pad: bool,
}

/// A track on the ground (the ground frame of the camera, metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrackGround {
    /// `[right_m, forward_m]` of its foot point in each frame, oldest first.
    pub positions_m: Vec<[f64; 2]>,
    pub speed_m_s: f64,
    /// Degrees clockwise from the camera's forward direction on the ground.
    pub heading_deg: f64,
}

/// What motion found, as a run's result reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MotionReport {
    /// How many of the batch's last frames were compared.
    pub frames: usize,
    pub frame_interval_s: f64,
    pub horizon_s: f64,
    /// Each compared frame's translation `[dx, dy]` onto the decision frame, pixels,
    /// oldest first (the drone's drift; the decision frame's is `[0, 0]`).
    pub shifts_px: Vec<[f64; 2]>,
    pub tracks: Vec<Track>,
}

/// What motion found in a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub tracks: Vec<Track>,
    /// Each compared frame's translation `[dx, dy]` (pixels) onto the decision frame,
    /// oldest first; the decision frame's is `[0, 0]`.
    pub shifts_px: Vec<[f64; 2]>,
    /// Where moving objects are and will be within the horizon (frame-sized).
    pub footprint: Mask,
    /// Each track's cells in the decision frame, swept to judge a pad.
    cells: Vec<Vec<(usize, usize)>>,
    horizon_s: f64,
}

impl Motion {
    /// Sets each track's `reaches_pad`: whether its footprint over the horizon meets
    /// `pad_box` (`[x0, y0, x1, y1]` pixels; None: no pad, nothing reaches it).
    pub fn judge_pad(&mut self, pad_box: Option<[f64; 4]>) {
        for (track, cells) in self.tracks.iter_mut().zip(&self.cells) {
            let mut reaches = false;
            if let Some([px0, py0, px1, py1]) = pad_box {
                sweep(cells, track.velocity_px_s, self.horizon_s, |x0, y0, x1, y1| {
                    reaches |= x0 < px1 && px0 < x1 && y0 < py1 && py0 < y1;
                });
            }
            track.reaches_pad = reaches;
        }
    }

    /// The report of it, for the run's result.
    pub fn report(&self, params: &MotionParams) -> MotionReport {
        MotionReport {
            frames: self.shifts_px.len(),
            frame_interval_s: params.frame_interval_s,
            horizon_s: params.horizon_s,
            shifts_px: self.shifts_px.clone(),
            tracks: self.tracks.clone(),
        }
    }
}

/// Motion over `frames` (oldest first, the decision frame last, all of one size).
/// Fewer than two frames: nothing moves. No track reaches the pad until
/// [`Motion::judge_pad`] is told where it is.
pub fn find_motion(frames: &[&RgbImage], params: &MotionParams, camera: Option<&CameraModel>) -> Motion {
    let decision = frames.last().expect("a batch has a decision frame");
    let (width, height) = (decision.width() as usize, decision.height() as usize);
    let mut motion = Motion {
        tracks: Vec::new(),
        shifts_px: vec![[0.0, 0.0]; frames.len()],
        footprint: Mask::empty(width, height),
        cells: Vec::new(),
        horizon_s: params.horizon_s,
    };
    if frames.len() < 2 || width < CELL * 4 || height < CELL * 4 {
        return motion;
    }
    let registered = registration::register(frames);
    motion.shifts_px = registered
        .shifts
        .iter()
        .map(|&(dx, dy)| [dx as f64, dy as f64])
        .collect();
    let frame_objects = foreground::objects_per_frame(&registered);

    let last = frame_objects.len() - 1;
    let cell = CELL as f64;
    let to_px = |(x, y): (f64, f64)| [x * cell, y * cell];
    for object in &frame_objects[last] {
        // Back through the earlier frames, nearest object within a step.
        let mut path = vec![object.centroid];
        let mut times = vec![last];
        let mut at = object.centroid;
        for f in (0..last).rev() {
            let size = object.cells.len() as f64;
            let nearest = frame_objects[f]
                .iter()
                // The same object keeps about its size from one second to the next.
                .filter(|o| (0.5..=2.0).contains(&(o.cells.len() as f64 / size)))
                .map(|o| (o, (o.centroid.0 - at.0).hypot(o.centroid.1 - at.1)))
                .filter(|(_, d)| *d <= MAX_STEP_CELLS)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let Some((previous, _)) = nearest else { break };
            at = previous.centroid;
            path.push(at);
            times.push(f);
        }
        path.reverse();
        times.reverse();
        let (first, now) = (path[0], *path.last().expect("the decision frame's position"));
        let travel = (now.0 - first.0).hypot(now.1 - first.1);
        if path.len() < 2 || travel < MIN_TRAVEL_CELLS {
            continue;
        }
        let seconds = (times[times.len() - 1] - times[0]) as f64 * params.frame_interval_s;
        let velocity = [(now.0 - first.0) * cell / seconds, (now.1 - first.1) * cell / seconds];
        let positions_px: Vec<[f64; 2]> = path.iter().map(|&p| to_px(p)).collect();
        let (bx0, by0, bx1, by1) = object.bbox;
        let bbox_px = [
            bx0 as f64 * cell,
            by0 as f64 * cell,
            bx1 as f64 * cell,
            by1 as f64 * cell,
        ];
        let now_px = to_px(now);
        let whole_seconds = params.horizon_s.floor() as usize;
        let predicted_px = (1..=whole_seconds)
            .map(|t| [now_px[0] + velocity[0] * t as f64, now_px[1] + velocity[1] * t as f64])
            .collect();
        let footprint = &mut motion.footprint;
        sweep(&object.cells, velocity, params.horizon_s, |x0, y0, x1, y1| {
            footprint.fill_box(x0, y0, x1, y1)
        });
        let ground = camera.and_then(|camera| {
            // Foot points: the bottom centre of the box in each frame, moved by the
            // centroid's path (the box is the decision frame's).
            let foot_now = ((bbox_px[0] + bbox_px[2]) / 2.0, bbox_px[3]);
            let points: Option<Vec<[f64; 2]>> = positions_px
                .iter()
                .map(|p| {
                    let (u, v) = (foot_now.0 + p[0] - now_px[0], foot_now.1 + p[1] - now_px[1]);
                    camera.ground_point(u, v).map(|g| [g.right_m, g.forward_m])
                })
                .collect();
            let points = points?;
            let (a, b) = (points[0], *points.last()?);
            let (dr, df) = (b[0] - a[0], b[1] - a[1]);
            Some(TrackGround {
                speed_m_s: dr.hypot(df) / seconds,
                heading_deg: dr.atan2(df).to_degrees().rem_euclid(360.0),
                positions_m: points,
            })
        });
        motion.tracks.push(Track {
            id: motion.tracks.len() + 1,
            positions_px,
            bbox_px,
            velocity_px_s: velocity,
            speed_px_s: velocity[0].hypot(velocity[1]),
            heading_deg: velocity[0].atan2(-velocity[1]).to_degrees().rem_euclid(360.0),
            predicted_px,
            ground,
            reaches_pad: false,
        });
        motion.cells.push(object.cells.clone());
    }
    motion
}

/// `cells` (of [`CELL`] pixels) swept along `velocity` (pixels a second) from now to
/// `horizon_s` in steps of at most a cell: every cell's box on the way goes to
/// `each_box` as `x0, y0, x1, y1` pixels.
fn sweep(cells: &[(usize, usize)], velocity: [f64; 2], horizon_s: f64, mut each_box: impl FnMut(f64, f64, f64, f64)) {
    let cell = CELL as f64;
    let travel = velocity[0].hypot(velocity[1]) * horizon_s;
    // Steps no longer than a cell: the swept cells leave no gaps.
    let steps = (travel / cell).ceil().max(0.0) as usize;
    for step in 0..=steps {
        let t = if steps == 0 {
            0.0
        } else {
            horizon_s * step as f64 / steps as f64
        };
        let (dx, dy) = (velocity[0] * t, velocity[1] * t);
        for &(x, y) in cells {
            let (x0, y0) = (x as f64 * cell + dx, y as f64 * cell + dy);
            each_box(x0, y0, x0 + cell, y0 + cell);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::camera::Camera;
    use image::Rgb;

    /// A yard-like texture: smooth stripes and blobs, moved by `(dx, dy)` pixels.
    pub(super) fn texture(width: u32, height: u32, (dx, dy): (f64, f64)) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            let (u, v) = (x as f64 - dx, y as f64 - dy);
            let g = 120.0 + 40.0 * (u / 13.0).sin() * (v / 17.0).cos() + 20.0 * ((u + v) / 7.0).sin();
            Rgb([(g * 0.6) as u8, g as u8, (g * 0.4) as u8])
        })
    }

    /// `frame` with a red `w × h` block whose top left corner is at `(x, y)`.
    fn with_block(mut frame: RgbImage, (x, y): (u32, u32), (w, h): (u32, u32)) -> RgbImage {
        for yy in y..(y + h).min(frame.height()) {
            for xx in x..(x + w).min(frame.width()) {
                frame.put_pixel(xx, yy, Rgb([220, 30, 40]));
            }
        }
        frame
    }

    fn params() -> MotionParams {
        MotionParams::default()
    }

    fn run(frames: &[RgbImage], pad: Option<[f64; 4]>) -> Motion {
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let mut motion = find_motion(&refs, &params(), None);
        motion.judge_pad(pad);
        motion
    }

    /// A deterministic noise in [-amplitude, amplitude] per pixel and channel.
    fn noisy(frame: &RgbImage, seed: u64, amplitude: i32) -> RgbImage {
        let mut state = seed | 1;
        let mut out = frame.clone();
        for value in out.iter_mut() {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let n = (state % (2 * amplitude as u64 + 1)) as i32 - amplitude;
            *value = (*value as i32 + n).clamp(0, 255) as u8;
        }
        out
    }

    #[test]
    fn a_block_walking_across_is_one_track_with_its_velocity_and_footprint() {
        let frames: Vec<RgbImage> = (0..3)
            .map(|f| with_block(texture(320, 240, (0.0, 0.0)), (40 + 30 * f, 100), (24, 40)))
            .collect();
        let motion = run(&frames, None);
        assert_eq!(motion.tracks.len(), 1, "{:?}", motion.tracks);
        let track = &motion.tracks[0];
        assert!(
            (track.velocity_px_s[0] - 30.0).abs() <= 4.0,
            "{:?}",
            track.velocity_px_s
        );
        assert!(track.velocity_px_s[1].abs() <= 4.0, "{:?}", track.velocity_px_s);
        assert!((track.heading_deg - 90.0).abs() <= 10.0, "{}", track.heading_deg);
        assert_eq!(track.positions_px.len(), 3);
        assert_eq!(track.predicted_px.len(), 3);
        // Where it is now, and three seconds on (90 px further right), is unsafe; behind it is not.
        assert!(motion.footprint.get(110, 120));
        assert!(motion.footprint.get(110 + 90, 120));
        assert!(!motion.footprint.get(60, 120));
        assert!(!motion.footprint.get(110, 200));
    }

    #[test]
    fn a_pad_in_the_walkers_way_is_reached_and_one_behind_it_is_not() {
        let frames: Vec<RgbImage> = (0..3)
            .map(|f| with_block(texture(320, 240, (0.0, 0.0)), (40 + 30 * f, 100), (24, 40)))
            .collect();
        let ahead = run(&frames, Some([180.0, 110.0, 220.0, 130.0]));
        assert!(ahead.tracks[0].reaches_pad);
        let behind = run(&frames, Some([10.0, 110.0, 30.0, 130.0]));
        assert!(!behind.tracks[0].reaches_pad);
    }

    #[test]
    fn still_frames_noise_flicker_and_drift_invent_no_motion() {
        let still = texture(320, 240, (0.0, 0.0));
        let cases: Vec<(&str, Vec<RgbImage>)> = vec![
            ("still", vec![still.clone(); 3]),
            ("noise", (0..3).map(|i| noisy(&still, i + 1, 25)).collect()),
            (
                "flicker",
                [1.0, 1.15, 0.9]
                    .iter()
                    .map(|g| {
                        let mut f = still.clone();
                        f.iter_mut().for_each(|v| *v = (*v as f64 * g).min(255.0) as u8);
                        f
                    })
                    .collect(),
            ),
            (
                "drift",
                [(9.0, -6.0), (4.0, -3.0), (0.0, 0.0)]
                    .iter()
                    .map(|&d| noisy(&texture(320, 240, d), 7, 10))
                    .collect(),
            ),
        ];
        for (name, frames) in cases {
            let motion = run(&frames, None);
            assert!(motion.tracks.is_empty(), "{name}: {:?}", motion.tracks);
            assert_eq!(motion.footprint.count(), 0, "{name}");
        }
    }

    #[test]
    fn a_drifting_hover_is_registered_and_its_walker_still_found() {
        let drift = [(9.0, -6.0), (4.0, -3.0), (0.0, 0.0)];
        let frames: Vec<RgbImage> = (0..3)
            .map(|f| {
                let (dx, dy) = drift[f];
                // The block walks 30 px a frame on the ground, which moves with the drift.
                let at = ((40.0 + 30.0 * f as f64 + dx) as u32, (100.0 + dy) as u32);
                with_block(texture(320, 240, drift[f]), at, (24, 40))
            })
            .collect();
        let motion = run(&frames, None);
        assert!(
            (motion.shifts_px[0][0] + 9.0).abs() <= 4.0 && (motion.shifts_px[0][1] - 6.0).abs() <= 4.0,
            "{:?}",
            motion.shifts_px
        );
        assert_eq!(motion.tracks.len(), 1, "{:?}", motion.tracks);
        assert!(
            (motion.tracks[0].velocity_px_s[0] - 30.0).abs() <= 6.0,
            "{:?}",
            motion.tracks[0]
        );
    }

    #[test]
    fn a_drift_that_is_not_whole_cells_leaves_only_the_walker() {
        // 3 px a frame: between cells, where a registration to the cell leaves edges behind;
        // the walker, 40 px wide, goes 33 px a frame on the ground.
        let frames: Vec<RgbImage> = (0..5)
            .map(|f| {
                let drift = (3.0 * f as f64, -(f as f64));
                with_block(texture(640, 360, drift), (100 + 30 * f, 150), (40, 80))
            })
            .collect();
        let motion = run(&frames, None);
        assert_eq!(motion.tracks.len(), 1, "{:?}", motion.tracks);
        let [dx, dy] = motion.shifts_px[0];
        assert!(
            (dx - 12.0).abs() <= 2.0 && (dy + 4.0).abs() <= 2.0,
            "{:?}",
            motion.shifts_px
        );
    }

    #[test]
    fn one_frame_has_no_motion_and_the_options_are_checked_by_name() {
        let motion = run(&[texture(64, 48, (0.0, 0.0))], None);
        assert!(motion.tracks.is_empty() && motion.footprint.count() == 0);
        let bad = MotionParams { frames: 1, ..params() };
        assert!(bad.check().unwrap_err().contains("motion.frames"));
        let bad = MotionParams {
            horizon_s: f64::NAN,
            ..params()
        };
        assert!(bad.check().unwrap_err().contains("motion.horizon_s"));
        assert!(params().check().is_ok());
    }

    #[test]
    fn with_a_camera_the_walker_has_a_ground_speed() {
        let frames: Vec<RgbImage> = (0..3)
            .map(|f| with_block(texture(320, 240, (0.0, 0.0)), (40 + 30 * f, 100), (24, 40)))
            .collect();
        // Straight down from 4 m with a focal length of 200 px: 50 px a metre.
        let camera = Camera {
            altitude_m: 4.0,
            pitch_deg: 90.0,
            hfov_deg: None,
            focal_px: Some(200.0),
            principal_px: None,
            roll_deg: 0.0,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
        .model(320, 240);
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let motion = find_motion(&refs, &params(), Some(&camera));
        let ground = motion.tracks[0].ground.as_ref().unwrap();
        assert!((ground.speed_m_s - 0.6).abs() <= 0.1, "{ground:?}");
        assert!((ground.heading_deg - 90.0).abs() <= 10.0, "{ground:?}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// Any frames a client may send (tiny, odd-sized, flat, random) give tracks
        /// inside the frame and a footprint of the frame's size, never a panic.
        #[test]
        fn any_frames_give_bounded_tracks_and_no_panic(
            width in 1u32..90,
            height in 1u32..70,
            count in 1usize..6,
            seed in 0u64..1000,
            amplitude in 0i32..128,
            blocks in proptest::collection::vec((0u32..90, 0u32..70, 1u32..30, 1u32..30), 0..4),
        ) {
            let frames: Vec<RgbImage> = (0..count)
                .map(|f| {
                    let mut frame = noisy(&texture(width, height, (f as f64, 0.0)), seed + f as u64, amplitude);
                    for &(x, y, w, h) in &blocks {
                        let (x, w) = ((x + 7 * f as u32) % width, w.min(width));
                        let (y, h) = (y % height, h.min(height));
                        frame = with_block(frame, (x.min(width - w), y.min(height - h)), (w, h));
                    }
                    frame
                })
                .collect();
            let motion = run(&frames, Some([0.0, 0.0, width as f64 / 2.0, height as f64 / 2.0]));
            proptest::prop_assert_eq!(motion.footprint.width(), width as usize);
            proptest::prop_assert_eq!(motion.footprint.height(), height as usize);
            proptest::prop_assert_eq!(motion.shifts_px.len(), count);
            for track in &motion.tracks {
                let [x0, y0, x1, y1] = track.bbox_px;
                proptest::prop_assert!(0.0 <= x0 && x0 < x1 && x1 <= width as f64, "{:?}", track);
                proptest::prop_assert!(0.0 <= y0 && y0 < y1 && y1 <= height as f64, "{:?}", track);
                proptest::prop_assert!(track.speed_px_s.is_finite());
            }
        }
    }
}
