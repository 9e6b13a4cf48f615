//! Step 6: candidate circles on the final safety map, the feasible ones in
//! the heuristic order, and the pad verdict where no VLM gave one.

use std::sync::Arc;

use crate::backends::PadAssessment;
use crate::pipeline::camera::CameraModel;
use crate::pipeline::candidates::{self, Candidate};
use crate::pipeline::ground_candidates::{self, PadGround};
use crate::pipeline::options::{RunOptions, DEFAULT_DROP_RADIUS_M, MAX_DROP_RADIUS_M, MIN_DROP_RADIUS_M};
use crate::pipeline::result::{PadSource, PadVerdict, WarningCode};
use crate::pipeline::Mask;
use crate::runner::state::RunState;
use crate::runner::{RunError, Runner, Stage};

/// The candidate radius and the first `top_k` feasible circles (none when `top_k` is 0).
pub struct Zones {
    /// In pixels (with a camera: of a ground disk seen at the principal point).
    pub radius: f64,
    /// On the ground, with a camera.
    pub radius_m: Option<f64>,
    pub feasible: Vec<Candidate>,
}

/// What the candidates are measured against.
pub struct ZoneInput<'a> {
    pub final_unsafe: &'a Arc<Mask>,
    pub pad_bbox: Option<[f64; 4]>,
    /// With a camera: candidates are disks on the ground.
    pub camera: Option<CameraModel>,
    pub pad_ground: Option<&'a PadGround>,
    /// Feasible candidates kept; 0 when nothing was looked at.
    pub top_k: usize,
}

/// The feasible candidates of `final_unsafe`: ground disks of the drop radius with a
/// camera, else circles at the radius of the pad box (else `radius_px`), brought into
/// bounds with a warning when the pad gives an absurd one.
pub async fn feasible(
    runner: &Runner,
    input: ZoneInput<'_>,
    options: &RunOptions,
    run: &mut RunState<'_>,
) -> Result<Zones, RunError> {
    let (width, height) = (input.final_unsafe.width(), input.final_unsafe.height());
    let eta = options.eta;
    let top_k = input.top_k;
    if let Some(camera) = input.camera {
        let asked = options
            .drop_radius_m
            .or(input.pad_ground.map(PadGround::radius_m))
            .unwrap_or(DEFAULT_DROP_RADIUS_M);
        let radius_m = asked.clamp(MIN_DROP_RADIUS_M, MAX_DROP_RADIUS_M);
        if radius_m != asked {
            run.warn(
                WarningCode::RadiusBounded,
                format!(
                    "the pad gives a drop radius of {asked:.3} m; used {radius_m} m, the nearest of \
                     [{MIN_DROP_RADIUS_M}, {MAX_DROP_RADIUS_M}]"
                ),
            );
        }
        let radius = ground_candidates::radius_px_at_centre(&camera, width, height, radius_m);
        let (mask, pad) = (input.final_unsafe.clone(), input.pad_ground.cloned());
        let feasible = run
            .timed(
                Stage::Zones,
                runner.cpu(move || {
                    if top_k == 0 {
                        return Vec::new();
                    }
                    ground_candidates::feasible_ground_candidates(&mask, &camera, radius_m, eta, top_k, pad.as_ref())
                }),
            )
            .await?;
        return Ok(Zones {
            radius,
            radius_m: Some(radius_m),
            feasible,
        });
    }
    if options.drop_radius_m.is_some() {
        run.warn(
            WarningCode::CameraOptionIgnored,
            "drop_radius_m needs the camera option to measure the ground; the candidates are circles in pixels",
        );
    }
    let pad_bbox = input.pad_bbox;
    let (radius, unbounded) = candidates::candidate_radius(pad_bbox, options.radius_px);
    if let Some(asked) = unbounded {
        run.warn(
            WarningCode::RadiusBounded,
            format!(
                "the pad box {pad_bbox:?} gives a candidate radius of {asked} px; used {radius} px, the nearest \
                 of [{}, {}]",
                candidates::MIN_RADIUS_PX,
                candidates::MAX_RADIUS_PX
            ),
        );
    }
    let mask = input.final_unsafe.clone();
    let feasible = run
        .timed(
            Stage::Zones,
            runner.cpu(move || {
                if top_k == 0 {
                    // None asked for (nothing was looked at): no lattice to score.
                    return Vec::new();
                }
                candidates::feasible_candidates(&mask, radius, eta, top_k)
            }),
        )
        .await?;
    Ok(Zones {
        radius,
        radius_m: None,
        feasible,
    })
}

/// The pad verdict: the VLM's when it answered; else geometry (the pad box is
/// safe when at least `eta` of its pixels are safe); else unknown.
pub fn pad_verdict(
    pad_bbox: Option<[f64; 4]>,
    assessment: Option<&(PadAssessment, f64)>,
    reached_by_motion: bool,
    final_unsafe: &Mask,
    eta: f64,
    ground: Option<PadGround>,
) -> PadVerdict {
    let verdict = judge_pad(pad_bbox, assessment, final_unsafe, eta);
    // Someone walking onto the pad makes it unsafe whatever else said it was free (a VLM
    // that saw it unsafe keeps its own verdict and reasons).
    let verdict = match verdict.bbox {
        Some(_) if reached_by_motion && verdict.safe != Some(false) => PadVerdict {
            safe: Some(false),
            source: PadSource::Motion,
            confidence: None,
            ..verdict
        },
        _ => verdict,
    };
    PadVerdict {
        ground: verdict.bbox.and(ground),
        ..verdict
    }
}

fn judge_pad(
    pad_bbox: Option<[f64; 4]>,
    assessment: Option<&(PadAssessment, f64)>,
    final_unsafe: &Mask,
    eta: f64,
) -> PadVerdict {
    if let Some((answer, agreement)) = assessment {
        return PadVerdict {
            safe: answer.landing_pad_safe,
            source: PadSource::Vlm,
            bbox: pad_bbox,
            confidence: Some(*agreement),
            ground: None,
        };
    }
    match pad_bbox {
        Some(bbox) => {
            let safe = box_safe_ratio(final_unsafe, bbox).map(|ratio| ratio >= eta);
            PadVerdict {
                safe,
                source: PadSource::Geometry,
                bbox: Some(bbox),
                confidence: None,
                ground: None,
            }
        }
        None => PadVerdict {
            safe: None,
            source: PadSource::Unknown,
            bbox: None,
            confidence: None,
            ground: None,
        },
    }
}

/// The final map with an unsafe pad's box marked unsafe, so no zone overlaps it (the
/// paper's agent 1 adds an unsafe pad to the hazards; this does it for every method).
pub fn with_unsafe_pad(final_unsafe: &Arc<Mask>, pad: &PadVerdict) -> Arc<Mask> {
    match (pad.safe, pad.bbox) {
        (Some(false), Some([x, y, w, h])) => {
            let mut mask = Mask::clone(final_unsafe);
            mask.fill_box(x, y, x + w, y + h);
            Arc::new(mask)
        }
        _ => final_unsafe.clone(),
    }
}

/// Share of safe pixels inside `[x, y, w, h]` (pixel centres inside the box), if any.
fn box_safe_ratio(unsafe_mask: &Mask, [x, y, w, h]: [f64; 4]) -> Option<f64> {
    let x0 = x.ceil().max(0.0) as usize;
    let y0 = y.ceil().max(0.0) as usize;
    let x1 = ((x + w).floor() as usize).min(unsafe_mask.width().saturating_sub(1));
    let y1 = ((y + h).floor() as usize).min(unsafe_mask.height().saturating_sub(1));
    if x0 > x1 || y0 > y1 {
        return None;
    }
    let mut unsafe_count = 0usize;
    for row in y0..=y1 {
        let start = row * unsafe_mask.width();
        unsafe_count += unsafe_mask.data()[start + x0..=start + x1]
            .iter()
            .map(|&v| v as usize)
            .sum::<usize>();
    }
    let total = (x1 - x0 + 1) * (y1 - y0 + 1);
    Some(1.0 - unsafe_count as f64 / total as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pad_box_with_hazards_inside_is_unsafe_by_geometry() {
        let mut mask = Mask::empty(100, 100);
        mask.fill_box(10.0, 10.0, 20.0, 20.0);
        let verdict = pad_verdict(Some([5.0, 5.0, 20.0, 20.0]), None, false, &mask, 0.95, None);
        assert_eq!(verdict.safe, Some(false));
        assert_eq!(verdict.source, PadSource::Geometry);
        let verdict = pad_verdict(Some([50.0, 50.0, 20.0, 20.0]), None, false, &mask, 0.95, None);
        assert_eq!(verdict.safe, Some(true));
    }

    #[test]
    fn a_pad_someone_is_walking_onto_is_unsafe_by_motion() {
        let free = Mask::empty(100, 100);
        let verdict = pad_verdict(Some([50.0, 50.0, 20.0, 20.0]), None, true, &free, 0.95, None);
        assert_eq!((verdict.safe, verdict.source), (Some(false), PadSource::Motion));
        // No pad box: nothing for motion to judge either.
        let verdict = pad_verdict(None, None, true, &free, 0.95, None);
        assert_eq!((verdict.safe, verdict.source), (None, PadSource::Unknown));
        // Already unsafe by what covers it: that reason stands.
        let mut covered = Mask::empty(100, 100);
        covered.fill_box(50.0, 50.0, 70.0, 70.0);
        let verdict = pad_verdict(Some([50.0, 50.0, 20.0, 20.0]), None, true, &covered, 0.95, None);
        assert_eq!((verdict.safe, verdict.source), (Some(false), PadSource::Geometry));
    }

    #[test]
    fn without_a_pad_box_or_vlm_the_pad_is_unknown() {
        let verdict = pad_verdict(None, None, false, &Mask::empty(10, 10), 0.95, None);
        assert_eq!((verdict.safe, verdict.source), (None, PadSource::Unknown));
    }

    #[test]
    fn box_safe_ratio_counts_pixel_centres_inside_the_box() {
        let mut mask = Mask::empty(10, 10);
        mask.set(2, 2, true);
        // Pixels 0..=3 × 0..=3: 16 pixels, one unsafe.
        assert_eq!(box_safe_ratio(&mask, [0.0, 0.0, 3.0, 3.0]), Some(15.0 / 16.0));
    }
}
