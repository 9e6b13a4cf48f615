//! Sequences: a drone hovering over one yard and posting a batch every
//! second, each batch its last `frames` frames (one new frame a batch, 1 s
//! apart), for `seesay eval --sessions`.
//!
//! Each sequence tells one of four stories, in turn by its index:
//! - `static`: nobody moves; the hover drifts and the depth is noisy. A
//!   session should never change its zone.
//! - `crossing`: people walk across the yard at 0.5-1.2 m/s, through places a
//!   zone may be; the session must move before or as they enter its zone.
//! - `onto_pad`: one person walks from the middle of the yard onto the pad
//!   and on across it; the pad is unsafe from the frame before they reach it
//!   until they have left it.
//! - `into_zone`: one person walks through the free ground farthest from
//!   every hazard and the frame's edges, where a drop zone is likely chosen
//!   (the heuristic order breaks ties by clearance), and on; the session must
//!   leave its zone before or as they enter it.
//!
//! The hover drifts: every frame is the scene shifted by a bounded random
//! walk (at most [`MAX_DRIFT_PX`] pixels each way, a few centimetres on the
//! ground), and no position is given, as from a drone holding its position
//! by its camera. The depth is noisier than a single batch's ([`DEPTH_NOISE`]). Every batch has its own truth (`gt_unsafe.png` of its
//! decision frame, and `pad_safe`).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::draw::{render_frame, walker_at};
use super::scene::{layout_scene, Canvas, Layout, Walker, SHIRTS, SKINS};
use super::{batch_of, mix64, write_batch, SplitMix64, SyntheticBatch};
use crate::config::FrameFormat;
use crate::pipeline::options::DepthConvention;

/// How far the hover drifts from where it began, pixels each way.
pub const MAX_DRIFT_PX: i64 = 6;
/// The relative per-pixel noise of a sequence's depth: twenty times a single batch's, as a
/// monocular depth model's jitter from frame to frame.
pub const DEPTH_NOISE: f64 = 0.008;

/// What happens in a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Story {
    Static,
    Crossing,
    OntoPad,
    IntoZone,
}

/// What `sequence.json` says.
#[derive(Debug, Clone, Serialize)]
pub struct SequenceLabel {
    pub story: Story,
    pub batches: usize,
    pub frames_per_batch: usize,
    /// Seconds between two batches (and two frames).
    pub interval_s: f64,
    pub description: String,
}

/// A sequence of batches over one yard.
pub struct SyntheticSequence {
    pub batches: Vec<SyntheticBatch>,
    pub label: SequenceLabel,
}

/// Generates sequence number `index` of the set seeded by `seed`: `batches` batches of
/// `frames` frames each, batch `k` being frames `k .. k + frames` of the hover.
pub fn generate_sequence(
    seed: u64,
    index: usize,
    (width, height): (usize, usize),
    frames: usize,
    batches: usize,
    convention: DepthConvention,
) -> SyntheticSequence {
    let scene_seed = mix64(seed ^ mix64(index as u64 + 1) ^ 0x5E9_0E4CE);
    let total = batches + frames - 1;
    let mut layout = layout_scene(width, height, frames, scene_seed);
    let story = [Story::Static, Story::Crossing, Story::OntoPad, Story::IntoZone][index % 4];
    let mut rng = SplitMix64::new(scene_seed ^ 0x57_0A1E);
    retime_walkers(&mut layout, story, total, frames, &mut rng);
    let drift = drift_walk(total, &mut rng);
    let description = format!(
        "{} over a yard with {}",
        match story {
            Story::Static => "A still hover (nothing moves)",
            Story::Crossing => "People walk across",
            Story::OntoPad => "A person walks from the middle of the yard onto the pad and on",
            Story::IntoZone => "A person walks through the freest ground, where a zone is likely, and on",
        },
        if layout.objects.is_empty() {
            "a lawn only".to_string()
        } else {
            layout.objects.join(", ")
        }
    );
    let mut window: VecDeque<Canvas> = VecDeque::with_capacity(frames);
    let mut out = Vec::with_capacity(batches);
    for t in 0..total {
        window.push_back(render_frame(&layout, t));
        if window.len() > frames {
            window.pop_front();
        }
        if window.len() == frames {
            let first = t + 1 - frames;
            let canvases: Vec<&Canvas> = window.iter().collect();
            let pad_safe = pad_free(&layout, t);
            let mut batch = batch_of(
                &layout,
                &canvases,
                first,
                &drift[first..=t],
                pad_safe,
                DEPTH_NOISE,
                convention,
            );
            batch.scene.description = format!("{description}; batch {} of {batches}.", first + 1);
            out.push(batch);
        }
    }
    SyntheticSequence {
        batches: out,
        label: SequenceLabel {
            story,
            batches,
            frames_per_batch: frames,
            interval_s: 1.0,
            description,
        },
    }
}

/// Sets the walkers of the story: none, people crossing at random times, or one who
/// reaches the pad's centre in the second half.
fn retime_walkers(layout: &mut Layout, story: Story, total: usize, frames: usize, rng: &mut SplitMix64) {
    let (w, h) = (layout.camera.width as f64, layout.camera.height as f64);
    let pad = layout.pad;
    let pad_centre = ((pad.x0 + pad.x1) / 2.0, (pad.y0 + pad.y1) / 2.0);
    let walker = |rng: &mut SplitMix64, end: (f64, f64), at_frame: f64| {
        let speed = rng.range(0.5, 1.2);
        let heading = rng.range(0.0, std::f64::consts::TAU);
        Walker {
            end,
            at_frame,
            step_m: (speed * heading.cos(), speed * heading.sin() * 0.6),
            shirt: SHIRTS[rng.int(0, SHIRTS.len() - 1)],
            skin: SKINS[rng.int(0, SKINS.len() - 1)],
        }
    };
    layout.walkers = match story {
        Story::Static => Vec::new(),
        Story::Crossing => (0..rng.int(1, 3))
            .map(|_| {
                let end = (rng.range(w * 0.1, w * 0.9), rng.range(h * 0.3, h * 0.95));
                let at = rng.range(frames as f64, total as f64);
                walker(rng, end, at)
            })
            .collect(),
        Story::OntoPad => {
            // From the middle of the yard onto the pad: in view for a while before it.
            let at = rng.range((total / 2).max(frames) as f64, total as f64);
            let mut onto = walker(rng, pad_centre, at);
            let (dx, dy) = (
                pad_centre.0 - w / 2.0,
                (pad_centre.1 - h / 2.0) / layout.camera.sin_pitch / 0.6,
            );
            let norm = dx.hypot(dy).max(1e-9);
            let speed = onto.step_m.0.hypot(onto.step_m.1 / 0.6);
            onto.step_m = (speed * dx / norm, speed * dy / norm * 0.6);
            vec![onto]
        }
        Story::IntoZone => {
            let target = freest_ground(layout);
            let at = rng.range((total / 2).max(frames) as f64, total as f64);
            vec![walker(rng, target, at)]
        }
    };
    // A ball on the pad would make it unsafe throughout: the stories keep the pad's
    // verdict to the walkers.
    let on_pad = |(x, y): (f64, f64)| x > pad.x0 && x < pad.x1 && y > pad.y0 && y < pad.y1;
    if layout.ball.is_some_and(on_pad) {
        layout.ball = None;
        layout.objects.retain(|o| o != "ball");
    }
    layout
        .objects
        .retain(|o| !o.contains("person") && !o.contains("people"));
    if !layout.walkers.is_empty() {
        layout
            .objects
            .push(crate::eval::plural(layout.walkers.len(), "person", "people"));
    }
}

/// The free ground point farthest, on the ground, from every hazard and from the frame's
/// edges (sampled every 16 pixels against hazards sampled every 8): where a zone ranked
/// by clearance lands.
fn freest_ground(layout: &Layout) -> (f64, f64) {
    let still = Layout {
        walkers: Vec::new(),
        ..layout.clone()
    };
    let canvas = render_frame(&still, 0);
    let camera = layout.camera;
    let (w, h) = (camera.width, camera.height);
    let metres = |(x0, y0): (f64, f64), (x1, y1): (f64, f64)| {
        let ppm = camera.px_per_m((y0 + y1) / 2.0).max(1e-9);
        ((x1 - x0) / ppm).hypot((y1 - y0) / (ppm * camera.sin_pitch))
    };
    let hazards: Vec<(f64, f64)> = (0..h)
        .step_by(8)
        .flat_map(|y| (0..w).step_by(8).map(move |x| (x, y)))
        .filter(|&(x, y)| canvas.surface[y * w + x].is_unsafe())
        .map(|(x, y)| (x as f64, y as f64))
        .collect();
    let mut best = ((w / 2) as f64, (h / 2) as f64, f64::MIN);
    for y in (8..h.saturating_sub(8)).step_by(16) {
        for x in (8..w.saturating_sub(8)).step_by(16) {
            if canvas.surface[y * w + x].is_unsafe() {
                continue;
            }
            let point = (x as f64, y as f64);
            let edges = [
                (0.0, point.1),
                ((w - 1) as f64, point.1),
                (point.0, 0.0),
                (point.0, (h - 1) as f64),
            ];
            let clearance = hazards
                .iter()
                .chain(&edges)
                .map(|&q| metres(point, q))
                .fold(f64::INFINITY, f64::min);
            if clearance > best.2 {
                best = (point.0, point.1, clearance);
            }
        }
    }
    (best.0, best.1)
}

/// A bounded random walk of whole pixels, one step a frame.
fn drift_walk(total: usize, rng: &mut SplitMix64) -> Vec<(i64, i64)> {
    let mut at = (0i64, 0i64);
    (0..total)
        .map(|t| {
            if t > 0 {
                let step = |rng: &mut SplitMix64| rng.int(0, 2) as i64 - 1;
                at = (
                    (at.0 + step(rng)).clamp(-MAX_DRIFT_PX, MAX_DRIFT_PX),
                    (at.1 + step(rng)).clamp(-MAX_DRIFT_PX, MAX_DRIFT_PX),
                );
            }
            at
        })
        .collect()
}

/// Whether the pad is free for a drop at frame `t`: no ball on it, nobody on it now or
/// in the next frame (a drop takes a moment).
fn pad_free(layout: &Layout, t: usize) -> bool {
    let pad = layout.pad;
    let (mx, my) = ((pad.x1 - pad.x0) * 0.25, (pad.y1 - pad.y0) * 0.25);
    let on_pad = |(x, y): (f64, f64)| x > pad.x0 - mx && x < pad.x1 + mx && y > pad.y0 - my && y < pad.y1 + my;
    let ball = layout.ball.is_some_and(on_pad);
    let walker = layout.walkers.iter().any(|w| {
        [0.0, 1.0]
            .iter()
            .any(|ahead| on_pad(walker_at(layout, w, w.at_frame - t as f64 - ahead)))
    });
    !(ball || walker)
}

/// Writes `sequences` sequences as `out/sequence_000/batch_000`, ... with a
/// `sequence.json` each.
pub fn write_sequences(
    out: &Path,
    sequences: usize,
    seed: u64,
    size: (u32, u32),
    (frames, batches): (usize, usize),
    convention: DepthConvention,
    format: FrameFormat,
) -> anyhow::Result<Vec<PathBuf>> {
    if !(2..=1000).contains(&batches) {
        anyhow::bail!("--sequence must be from 2 to 1000 batches, got {batches}");
    }
    if frames == 0 || frames > crate::pipeline::decode::MAX_FRAMES {
        anyhow::bail!(
            "--frames must be from 1 to {}, got {frames}",
            crate::pipeline::decode::MAX_FRAMES
        );
    }
    if sequences == 0 {
        anyhow::bail!("--scenes must be at least 1");
    }
    let mut dirs = Vec::with_capacity(sequences);
    for index in 0..sequences {
        let sequence = generate_sequence(
            seed,
            index,
            (size.0 as usize, size.1 as usize),
            frames,
            batches,
            convention,
        );
        let dir = out.join(format!("sequence_{index:03}"));
        for (k, batch) in sequence.batches.iter().enumerate() {
            write_batch(batch, &dir.join(format!("batch_{k:03}")), format)?;
        }
        let path = dir.join("sequence.json");
        std::fs::write(&path, serde_json::to_string_pretty(&sequence.label)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        dirs.push(dir);
    }
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_overlap_by_all_but_one_frame_and_the_hover_drifts_within_bounds() {
        let sequence = generate_sequence(4, 0, (96, 64), 3, 6, DepthConvention::LargerIsNearer);
        assert_eq!(sequence.label.story, Story::Static);
        assert_eq!(sequence.batches.len(), 6);
        // Batch k's second frame is batch k-1's third, pixel for pixel.
        for k in 1..6 {
            assert_eq!(sequence.batches[k].frames[1], sequence.batches[k - 1].frames[2]);
        }
        let drift = drift_walk(500, &mut SplitMix64::new(3));
        assert!(drift
            .iter()
            .all(|(x, y)| x.abs() <= MAX_DRIFT_PX && y.abs() <= MAX_DRIFT_PX));
        assert!(drift.iter().any(|&d| d != (0, 0)));
    }

    #[test]
    fn the_pad_is_unsafe_while_the_walker_is_on_it_and_free_before() {
        let sequence = generate_sequence(2, 2, (160, 96), 3, 30, DepthConvention::LargerIsNearer);
        assert_eq!(sequence.label.story, Story::OntoPad);
        let verdicts: Vec<bool> = sequence.batches.iter().map(|b| b.scene.pad_safe).collect();
        let first_unsafe = verdicts
            .iter()
            .position(|safe| !safe)
            .expect("the walker reaches the pad");
        assert!(first_unsafe > 0, "{verdicts:?}");
        assert!(verdicts[..first_unsafe].iter().all(|safe| *safe));
        // The truth marks the pad unsafe in those batches.
        let batch = &sequence.batches[first_unsafe];
        let [x, y, w, h] = batch.scene.pad_bbox;
        let centre = batch.gt_unsafe.get_pixel((x + w / 2.0) as u32, (y + h / 2.0) as u32).0[0];
        assert_eq!(centre, 255);
    }
}
