//! How a zone (or the pad) is judged in one batch: sample points over its disk on
//! the session's plane, read in the batch's own mask and in the evidence of the
//! batches before it, and the tracks headed into it.

use super::decision::Observation;
use super::evidence::Evidence;
use super::view::{Plane, View};
use crate::pipeline::ranking::RankedZone;

/// How much of a zone is seen, and safe, in one batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Assessment {
    /// Share of its sample points inside the frame.
    pub seen: f64,
    /// Share of the seen points that are safe.
    pub safe_ratio: f64,
}

/// A zone must be this wholly in view to be checked.
pub(super) const MIN_SEEN: f64 = 0.9;
/// Sample points across a zone's radius (both ways): 81 points in the disk.
const SAMPLES_PER_RADIUS: i32 = 5;

/// The sample points of a plane disk: a square grid of `radius / SAMPLES_PER_RADIUS`
/// steps, the points within the radius.
pub(super) fn disk_samples(centre: [f64; 2], radius: f64) -> impl Iterator<Item = [f64; 2]> {
    let step = radius / SAMPLES_PER_RADIUS as f64;
    let span = -SAMPLES_PER_RADIUS..=SAMPLES_PER_RADIUS;
    span.clone()
        .flat_map(move |i| span.clone().map(move |j| (i, j)))
        .filter(|(i, j)| i * i + j * j <= SAMPLES_PER_RADIUS * SAMPLES_PER_RADIUS)
        .map(move |(i, j)| [centre[0] + i as f64 * step, centre[1] + j as f64 * step])
}

/// Samples a plane disk in this batch: the batch's own mask, and the evidence of the
/// batches before it (`evidence` must not yet hold this one).
pub(super) fn assess(centre: [f64; 2], radius: f64, observation: &Observation, evidence: &Evidence) -> Assessment {
    let (mut total, mut seen, mut safe) = (0usize, 0usize, 0usize);
    let now = observation.at_s();
    for point in disk_samples(centre, radius) {
        total += 1;
        let Some((x, y)) = observation.view.pixel_inside(point) else {
            continue;
        };
        seen += 1;
        if !observation.unsafe_mask.get(x, y) && !evidence.is_unsafe(point, now) {
            safe += 1;
        }
    }
    Assessment {
        seen: seen as f64 / total.max(1) as f64,
        safe_ratio: if seen == 0 { 0.0 } else { safe as f64 / seen as f64 },
    }
}

/// The tracks headed into a plane disk: where they stand now or will within the horizon.
pub(super) fn threats(centre: [f64; 2], radius: f64, observation: &Observation) -> Vec<usize> {
    let view = &observation.view;
    let near = |point: Option<[f64; 2]>, reach: f64| {
        point.is_some_and(|[x, y]| (x - centre[0]).hypot(y - centre[1]) <= radius + reach)
    };
    observation
        .tracks
        .iter()
        .filter(|track| {
            let [x0, _, x1, y1] = track.bbox_px;
            // Where it stands: the bottom middle of its box (a standing figure's centroid,
            // seen obliquely, meets the ground behind it); its path is the centroid's.
            let Some(&[cx, cy]) = track.positions_px.last() else {
                return false;
            };
            let (dx, dy) = ((x0 + x1) / 2.0 - cx, y1 - cy);
            // Half its width on the plane, at its feet: how far from them it reaches.
            let reach = match (view.to_plane(x0, y1), view.to_plane(x1, y1)) {
                (Some(a), Some(b)) => (a[0] - b[0]).hypot(a[1] - b[1]) / 2.0,
                _ => 0.0,
            };
            std::iter::once([cx, cy])
                .chain(track.predicted_px.iter().copied())
                .any(|[u, v]| near(view.to_plane(u + dx, v + dy), reach))
        })
        .map(|track| track.id)
        .collect()
}

/// A run's zone on the plane: its centre and radius.
pub(super) fn zone_on_plane(zone: &RankedZone, view: &View) -> Option<([f64; 2], f64)> {
    let centre = view.to_plane(zone.cx, zone.cy)?;
    let radius = match (view.plane(), &zone.ground) {
        (Plane::Ground, Some(ground)) => ground.radius_m,
        // A pixel zone seen with a camera: its radius measured on the ground there.
        (Plane::Ground, None) => {
            let edge = view.to_plane(zone.cx + zone.r, zone.cy)?;
            (edge[0] - centre[0]).hypot(edge[1] - centre[1])
        }
        (Plane::Pixels, _) => zone.r,
    };
    Some((centre, radius))
}
