//! The one decision of a session, carried from batch to batch.
//!
//! Each batch's run proposes zones; the session keeps its zone unless
//! - it became unsafe: a hazard is on it in this batch, was seen on it
//!   recently (the [`Evidence`]), or a moving object is predicted to reach it
//!   within the motion horizon; then it changes at once, with a
//!   `zone_compromised` alert;
//! - it left the view (it cannot be checked any more);
//! - another zone was safer by `switch_margin` in `switch_batches` batches in
//!   a row (hysteresis: depth noise does not move the drone).
//!
//! A new zone is the first of the run's ranked zones (its order honours the
//! preference) that is safe with the session's evidence too. How a zone is
//! judged in one batch is [`super::judge`]; what the decision raises,
//! [`super::alert`].

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

pub use super::alert::{Alert, AlertEvidence, AlertKind};
use super::evidence::Evidence;
use super::judge::{assess, disk_samples, threats, zone_on_plane, Assessment, MIN_SEEN};
use super::view::{Plane, View};
use crate::domain::timestamp;
use crate::pipeline::buffers::Mask;
use crate::pipeline::ground_candidates::GroundFigures;
use crate::pipeline::motion::Track;
use crate::pipeline::ranking::{RankedZone, ZoneSource};
use crate::pipeline::result::{PadSource, PadVerdict};

/// When the session may change its zone for a better one (session option `hysteresis`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Hysteresis {
    /// How much safer (safe ratio, 0-1) another zone must be.
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub switch_margin: f64,
    /// In how many batches in a row.
    #[schema(minimum = 1, maximum = 1000)]
    pub switch_batches: u32,
}

impl Default for Hysteresis {
    fn default() -> Self {
        Self {
            switch_margin: 0.05,
            switch_batches: 3,
        }
    }
}

impl Hysteresis {
    pub fn check(&self) -> Result<(), String> {
        if !(self.switch_margin.is_finite() && (0.0..=1.0).contains(&self.switch_margin)) {
            return Err(format!(
                "hysteresis.switch_margin must be in [0, 1], got {}",
                self.switch_margin
            ));
        }
        if !(1..=1000).contains(&self.switch_batches) {
            return Err(format!(
                "hysteresis.switch_batches must be from 1 to 1000, got {}",
                self.switch_batches
            ));
        }
        Ok(())
    }
}

/// What the drone should aim for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Aim {
    /// The pad: it is judged safe.
    Pad,
    /// `decision.zone`: the pad is unsafe or unknown.
    Zone,
    /// Nothing is safe: hold, or go elsewhere.
    None,
}

/// The zone a session aims for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DecisionZone {
    /// Its centre on the session's plane (see `plane`), fixed while the zone holds.
    pub at: [f64; 2],
    /// Its radius on the plane (metres on the ground, else pixels).
    pub radius: f64,
    /// `ground`: `at` is `[east_m, north_m]` from the first batch's position (with
    /// `yaw_deg` and `position`), `[east_m, north_m]` from the point below the camera
    /// (`yaw_deg` alone) or `[right_m, forward_m]` (neither); `pixels`: the first
    /// batch's pixels.
    pub plane: Plane,
    /// Its centre and radius in the latest batch's decision frame, pixels.
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
    /// Share of it safe in the latest batch with the session's evidence (from the zone's
    /// sample points, not its pixels: a run's own ratio counts pixels).
    pub safe_ratio: f64,
    /// Who ranked it when it was chosen.
    pub source: ZoneSource,
    /// Where it lies on the latest batch's ground (with a camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<GroundFigures>,
}

/// The pad's verdict as the session holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DecisionPad {
    pub safe: Option<bool>,
    pub source: PadSource,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f64>,
    /// True when the batch found the pad safe but a hazard was seen on it recently.
    #[serde(default)]
    pub remembered_hazard: bool,
}

/// A zone that is safer than the current one, counting the batches it has been.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Challenger {
    pub at: [f64; 2],
    pub radius: f64,
    pub safe_ratio: f64,
    /// Batches in a row it was safer by the margin.
    pub batches: u32,
}

/// A session's decision after a batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Decision {
    pub aim: Aim,
    /// Null when nothing is safe (with a `no_zone` alert).
    pub zone: Option<DecisionZone>,
    pub pad: DecisionPad,
    /// Batches the decision has stood, this one included.
    pub held_batches: u32,
    /// When it last changed, RFC 3339.
    pub changed_at: String,
    /// Why it last changed, in words.
    pub reason: String,
    /// The run (batch) it was made on.
    pub batch: Uuid,
    /// When VLM agents last ran for the session, RFC 3339; null when they have not.
    pub vlm_at: Option<String>,
    /// A safer zone waiting out the hysteresis; null when none.
    #[serde(default)]
    pub challenger: Option<Challenger>,
}

/// What one batch's run saw, as the decision reads it.
pub struct Observation<'a> {
    pub batch: Uuid,
    /// When the batch arrived, ms since the epoch.
    pub at_ms: i64,
    pub view: View,
    /// The run's final unsafe mask (hazards, the unsafe pad, moving objects' footprints).
    pub unsafe_mask: &'a Mask,
    pub zones: &'a [RankedZone],
    pub pad: &'a PadVerdict,
    pub tracks: &'a [Track],
    /// The run's `eta`: the least safe ratio of a zone.
    pub eta: f64,
    /// The last VLM round's pad verdict, standing until the next round (batches between
    /// rounds run without the VLM): an unsafe one holds over the batch's own.
    pub vlm_pad: Option<&'a DecisionPad>,
    /// The run looked with something, and with every kind its options `require`: else it
    /// proposed no zone, and its mask cannot vouch for the zone held either.
    pub answered: bool,
}

impl Observation<'_> {
    pub(super) fn at_s(&self) -> f64 {
        self.at_ms as f64 / 1000.0
    }
}

/// The decision after a batch, with its alerts.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub decision: Decision,
    pub alerts: Vec<Alert>,
    /// True when the zone, the aim or the pad's verdict changed.
    pub changed: bool,
}

/// A zone the run proposed, judged with the session's evidence.
struct Proposal<'a> {
    zone: &'a RankedZone,
    at: [f64; 2],
    radius: f64,
    assessment: Assessment,
    threats: Vec<usize>,
}

impl Proposal<'_> {
    fn usable(&self, eta: f64) -> bool {
        self.assessment.seen >= MIN_SEEN && self.assessment.safe_ratio >= eta && self.threats.is_empty()
    }
}

fn same_place(a: [f64; 2], b: [f64; 2], radius: f64) -> bool {
    (a[0] - b[0]).hypot(a[1] - b[1]) <= radius
}

/// The zone as the decision shows it in this batch.
fn decision_zone(
    at: [f64; 2],
    radius: f64,
    source: ZoneSource,
    safe_ratio: f64,
    observation: &Observation,
) -> DecisionZone {
    let view = &observation.view;
    let [cx, cy] = view.to_pixel(at).unwrap_or([f64::NAN, f64::NAN]);
    let r = view.radius_px(at, radius).unwrap_or(0.0);
    // The run's own figures when it proposed this very zone (they carry its clearance).
    let proposed = observation.zones.iter().find(|z| (z.cx - cx).hypot(z.cy - cy) < 0.5);
    let ground = proposed.and_then(|z| z.ground.clone()).or_else(|| {
        let model = view.camera_model()?;
        let point = view.ground_point(at)?;
        let north_east = model.north_east(point);
        let geo = model.geographic(point);
        Some(GroundFigures {
            right_m: point.right_m,
            forward_m: point.forward_m,
            distance_m: point.distance_m(),
            radius_m: radius,
            clearance_m: None,
            north_m: north_east.map(|(n, _)| n),
            east_m: north_east.map(|(_, e)| e),
            lat_deg: geo.map(|g| g.lat_deg),
            lon_deg: geo.map(|g| g.lon_deg),
            pad_distance_m: None,
        })
    });
    DecisionZone {
        at,
        radius,
        plane: view.plane(),
        cx,
        cy,
        r,
        safe_ratio,
        source,
        ground,
    }
}

/// The pad's verdict in this batch, with the hazards seen on it recently and the last
/// VLM round's verdict when that was unsafe.
fn pad_verdict(observation: &Observation, evidence: &Evidence) -> DecisionPad {
    if let Some(vlm) = observation.vlm_pad.filter(|v| v.safe == Some(false)) {
        if observation.pad.safe != Some(false) {
            return vlm.clone();
        }
    }
    let pad = observation.pad;
    let mut verdict = DecisionPad {
        safe: pad.safe,
        source: pad.source,
        confidence: pad.confidence,
        remembered_hazard: false,
    };
    if pad.safe == Some(true) {
        if let Some([x, y, w, h]) = pad.bbox {
            let view = &observation.view;
            let centre = view.to_plane(x + w / 2.0, y + h / 2.0);
            let radius = match (&pad.ground, view.plane()) {
                (Some(ground), Plane::Ground) => Some(ground.size_m / 2.0),
                (_, Plane::Pixels) => Some(w.min(h) / 2.0),
                (None, Plane::Ground) => None,
            };
            if let (Some(centre), Some(radius)) = (centre, radius) {
                let now = observation.at_s();
                let clear = assess(centre, radius, observation, evidence);
                let remembered = disk_samples(centre, radius).any(|point| evidence.is_unsafe(point, now));
                if remembered && clear.safe_ratio < observation.eta {
                    verdict.safe = Some(false);
                    verdict.source = PadSource::Geometry;
                    verdict.confidence = None;
                    verdict.remembered_hazard = true;
                }
            }
        }
    }
    verdict
}

fn aim(pad: &DecisionPad, zone: &Option<DecisionZone>) -> Aim {
    match (pad.safe, zone) {
        (Some(true), _) => Aim::Pad,
        (_, Some(_)) => Aim::Zone,
        (_, None) => Aim::None,
    }
}

/// Rounds a ratio for the words of a reason.
fn ratio(value: f64) -> String {
    format!("{:.2}", (value * 100.0).floor() / 100.0)
}

/// Why a batch whose run may not answer (its coverage below `require`, or nothing
/// checked) leaves the session without a zone.
const UNANSWERED: &str = "the batch did not look with every kind its options require (or with nothing): no zone \
                          can be judged; see its run's warnings";

/// The decision after `observation`, from the decision before it (None for a session's
/// first batch). `evidence` holds the batches before this one.
pub fn decide(
    previous: Option<&Decision>,
    evidence: &Evidence,
    observation: &Observation,
    hysteresis: &Hysteresis,
) -> Step {
    let eta = observation.eta;
    let now = timestamp(observation.at_ms);
    let mut alerts = Vec::new();
    let mut alert = |kind: AlertKind, detail: String, evidence: AlertEvidence| {
        alerts.push(Alert {
            kind,
            batch: observation.batch,
            at: now.clone(),
            detail,
            evidence,
        })
    };
    let proposals: Vec<Proposal> = observation
        .zones
        .iter()
        .filter_map(|zone| {
            let (at, radius) = zone_on_plane(zone, &observation.view)?;
            Some(Proposal {
                zone,
                at,
                radius,
                assessment: assess(at, radius, observation, evidence),
                threats: threats(at, radius, observation),
            })
        })
        .collect();
    let first_usable = |except: Option<[f64; 2]>| {
        proposals
            .iter()
            .filter(|p| p.usable(eta))
            .find(|p| except.is_none_or(|at| !same_place(p.at, at, p.radius)))
    };

    let held = previous.and_then(|p| p.zone.as_ref());
    let mut challenger = None;
    // The zone kept, or why it cannot be (None: it holds).
    let (zone, change_reason) = match held {
        Some(_) if !observation.answered => (None, Some(UNANSWERED.to_string())),
        Some(current) => {
            let check = assess(current.at, current.radius, observation, evidence);
            let threat = threats(current.at, current.radius, observation);
            let compromised = check.seen >= MIN_SEEN && (check.safe_ratio < eta || !threat.is_empty());
            if compromised {
                let detail = if threat.is_empty() {
                    format!(
                        "a hazard is in the chosen zone: safe ratio {} (needs {})",
                        ratio(check.safe_ratio),
                        ratio(eta)
                    )
                } else {
                    format!(
                        "{} headed into the chosen zone within the motion horizon",
                        if threat.len() == 1 {
                            "a moving object is".to_string()
                        } else {
                            format!("{} moving objects are", threat.len())
                        }
                    )
                };
                alert(
                    AlertKind::ZoneCompromised,
                    detail.clone(),
                    AlertEvidence {
                        zone_at: Some(current.at),
                        zone_radius: Some(current.radius),
                        safe_ratio: Some(check.safe_ratio),
                        tracks: threat,
                        pad_source: None,
                    },
                );
                (None, Some(detail))
            } else if check.seen < MIN_SEEN {
                (None, Some("the chosen zone left the view".to_string()))
            } else {
                // It holds; a safer zone may be waiting out the hysteresis.
                let better = proposals
                    .iter()
                    .filter(|p| p.usable(eta) && !same_place(p.at, current.at, current.radius))
                    .filter(|p| p.assessment.safe_ratio >= check.safe_ratio + hysteresis.switch_margin)
                    .max_by(|a, b| a.assessment.safe_ratio.total_cmp(&b.assessment.safe_ratio));
                let streak = |p: &Proposal| {
                    previous
                        .and_then(|d| d.challenger.as_ref())
                        .filter(|c| same_place(p.at, c.at, c.radius))
                        .map_or(1, |c| c.batches + 1)
                };
                match better {
                    Some(p) if streak(p) >= hysteresis.switch_batches => {
                        let reason = format!(
                            "another zone was safer by at least {} for {} batches in a row ({} against {})",
                            ratio(hysteresis.switch_margin),
                            streak(p),
                            ratio(p.assessment.safe_ratio),
                            ratio(check.safe_ratio)
                        );
                        let zone = decision_zone(p.at, p.radius, p.zone.source, p.assessment.safe_ratio, observation);
                        (Some(zone), Some(reason))
                    }
                    better => {
                        challenger = better.map(|p| Challenger {
                            at: p.at,
                            radius: p.radius,
                            safe_ratio: p.assessment.safe_ratio,
                            batches: streak(p),
                        });
                        let kept = decision_zone(
                            current.at,
                            current.radius,
                            current.source,
                            check.safe_ratio,
                            observation,
                        );
                        (Some(kept), None)
                    }
                }
            }
        }
        None => (None, None),
    };
    let switching = zone.is_some() && change_reason.is_some();
    // Choose anew when the zone could not be kept (or there was none).
    let (zone, reason) = match (zone, change_reason) {
        (Some(zone), reason) => (Some(zone), reason),
        (None, reason) => {
            let avoid = held.map(|z| z.at);
            let chosen = first_usable(avoid)
                .map(|p| decision_zone(p.at, p.radius, p.zone.source, p.assessment.safe_ratio, observation));
            let why = match (&chosen, previous, held) {
                (Some(_), None, _) => "the session's first batch".to_string(),
                (Some(_), Some(_), None) => "a safe zone appeared".to_string(),
                (None, _, _) if !observation.answered => UNANSWERED.to_string(),
                (None, _, _) => "no zone is safe".to_string(),
                (Some(_), Some(_), Some(_)) => reason.unwrap_or_default(),
            };
            (chosen, Some(why))
        }
    };
    match (&zone, held) {
        (Some(new), Some(old)) if !same_place(new.at, old.at, old.radius) || switching => alert(
            AlertKind::ZoneChanged,
            reason.clone().unwrap_or_default(),
            AlertEvidence {
                zone_at: Some(new.at),
                zone_radius: Some(new.radius),
                safe_ratio: Some(new.safe_ratio),
                ..AlertEvidence::default()
            },
        ),
        (None, _) if previous.is_none() || held.is_some() => alert(
            AlertKind::NoZone,
            if observation.answered {
                "no zone is safe in this batch".to_string()
            } else {
                UNANSWERED.to_string()
            },
            AlertEvidence::default(),
        ),
        _ => {}
    }
    let pad = pad_verdict(observation, evidence);
    let pad_turned = previous.is_some_and(|p| p.pad.safe != pad.safe);
    if pad.safe == Some(false) && previous.is_none_or(|p| p.pad.safe != Some(false)) {
        alert(
            AlertKind::PadUnsafe,
            if pad.remembered_hazard {
                "a hazard was seen on the pad in the last seconds".to_string()
            } else {
                format!("the pad is judged unsafe (by {})", pad_source_name(pad.source))
            },
            AlertEvidence {
                pad_source: Some(pad.source),
                ..AlertEvidence::default()
            },
        );
    }
    let aim = aim(&pad, &zone);
    let zone_moved = match (&zone, held) {
        (Some(new), Some(old)) => !same_place(new.at, old.at, old.radius) || switching,
        (None, None) => false,
        _ => true,
    };
    let changed = previous.is_none() || zone_moved || pad_turned || previous.is_some_and(|p| p.aim != aim);
    let decision = match (previous, changed) {
        (Some(previous), false) => Decision {
            aim,
            zone,
            pad,
            held_batches: previous.held_batches + 1,
            changed_at: previous.changed_at.clone(),
            reason: previous.reason.clone(),
            batch: observation.batch,
            vlm_at: previous.vlm_at.clone(),
            challenger,
        },
        _ => Decision {
            aim,
            zone,
            reason: match (zone_moved || previous.is_none(), &reason) {
                (true, Some(reason)) => reason.clone(),
                _ => format!("the pad's verdict is now {}", pad_state(&pad)),
            },
            pad,
            held_batches: 1,
            changed_at: now,
            batch: observation.batch,
            vlm_at: previous.and_then(|p| p.vlm_at.clone()),
            challenger,
        },
    };
    Step {
        decision,
        alerts,
        changed,
    }
}

/// The decision after the VLM agents answered for a batch the fast path decided already:
/// their pad verdict replaces the one held (an unsafe one with a `pad_unsafe` alert); the
/// zone stays, as the hysteresis keeps it. `batch` is the run they answered for.
pub fn amend(decision: &Decision, vlm_pad: &PadVerdict, batch: Uuid, at_ms: i64) -> Step {
    let now = timestamp(at_ms);
    let mut amended = decision.clone();
    amended.vlm_at = Some(now.clone());
    let mut alerts = Vec::new();
    let mut changed = false;
    if vlm_pad.source == PadSource::Vlm {
        let pad = DecisionPad {
            safe: vlm_pad.safe,
            source: PadSource::Vlm,
            confidence: vlm_pad.confidence,
            remembered_hazard: false,
        };
        if pad.safe != decision.pad.safe {
            changed = true;
            if pad.safe == Some(false) {
                alerts.push(Alert {
                    kind: AlertKind::PadUnsafe,
                    batch,
                    at: now.clone(),
                    detail: "the VLM judges the pad unsafe".to_string(),
                    evidence: AlertEvidence {
                        pad_source: Some(PadSource::Vlm),
                        ..AlertEvidence::default()
                    },
                });
            }
        }
        amended.aim = aim(&pad, &amended.zone);
        amended.pad = pad;
    }
    if changed {
        amended.held_batches = 1;
        amended.changed_at = now;
        amended.reason = format!("the VLM judged the pad {}", pad_state(&amended.pad));
    }
    Step {
        decision: amended,
        alerts,
        changed,
    }
}

fn pad_source_name(source: PadSource) -> &'static str {
    match source {
        PadSource::Vlm => "the VLM",
        PadSource::Geometry => "the hazards on it",
        PadSource::Motion => "a moving object headed onto it",
        PadSource::Unknown => "nothing",
    }
}

fn pad_state(pad: &DecisionPad) -> &'static str {
    match pad.safe {
        Some(true) => "safe",
        Some(false) => "unsafe",
        None => "unknown",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::evidence::{EvidenceParams, Sighting};

    const W: usize = 200;
    const H: usize = 120;

    fn zone(rank: usize, cx: f64, cy: f64, r: f64) -> RankedZone {
        RankedZone {
            rank,
            index: rank,
            cx,
            cy,
            r,
            safe_ratio: 1.0,
            reason: String::new(),
            source: ZoneSource::Heuristic,
            ground: None,
        }
    }

    fn pad(safe: Option<bool>) -> PadVerdict {
        PadVerdict {
            safe,
            source: PadSource::Geometry,
            bbox: Some([90.0, 50.0, 20.0, 20.0]),
            confidence: None,
            ground: None,
        }
    }

    struct Batch {
        mask: Mask,
        zones: Vec<RankedZone>,
        pad: PadVerdict,
        tracks: Vec<Track>,
        answered: bool,
    }

    impl Batch {
        fn quiet(zones: Vec<RankedZone>) -> Batch {
            Batch {
                mask: Mask::empty(W, H),
                zones,
                pad: pad(Some(false)),
                tracks: Vec::new(),
                answered: true,
            }
        }
    }

    /// Runs batches one second apart through the decision, remembering each.
    fn session(batches: &[Batch]) -> Vec<Step> {
        let mut evidence = Evidence::new(EvidenceParams::default());
        let mut steps: Vec<Step> = Vec::new();
        for (i, batch) in batches.iter().enumerate() {
            let view = View::pixels(W, H, [0.0, 0.0]);
            let observation = Observation {
                batch: Uuid::from_u128(i as u128 + 1),
                at_ms: 1_000_000 + i as i64 * 1000,
                view,
                unsafe_mask: &batch.mask,
                zones: &batch.zones,
                pad: &batch.pad,
                tracks: &batch.tracks,
                eta: 0.95,
                vlm_pad: None,
                answered: batch.answered,
            };
            let step = decide(
                steps.last().map(|s| &s.decision),
                &evidence,
                &observation,
                &Hysteresis::default(),
            );
            evidence.remember(Sighting::new(observation.at_ms as f64 / 1000.0, view, &batch.mask));
            steps.push(step);
        }
        steps
    }

    fn kinds(step: &Step) -> Vec<AlertKind> {
        step.alerts.iter().map(|a| a.kind).collect()
    }

    #[test]
    fn the_first_batch_takes_the_runs_best_zone_and_keeps_it_while_ranks_flicker() {
        let a = zone(1, 40.0, 40.0, 10.0);
        let b = zone(1, 150.0, 80.0, 10.0);
        let batches: Vec<Batch> = (0..30)
            .map(|i| {
                // Depth noise: the run's order flips from batch to batch.
                let (first, second) = if i % 2 == 0 { (&a, &b) } else { (&b, &a) };
                Batch::quiet(vec![first.clone(), second.clone()])
            })
            .collect();
        let steps = session(&batches);
        assert_eq!(steps[0].decision.reason, "the session's first batch");
        assert_eq!(steps[0].decision.aim, Aim::Zone);
        assert!(steps[1..].iter().all(|s| !s.changed && s.alerts.is_empty()));
        let last = &steps[29].decision;
        assert_eq!(last.zone.as_ref().unwrap().at, [40.0, 40.0]);
        assert_eq!(last.held_batches, 30);
    }

    #[test]
    fn a_hazard_in_the_zone_changes_it_at_once_and_is_remembered() {
        let zones = vec![zone(1, 40.0, 40.0, 10.0), zone(2, 150.0, 80.0, 10.0)];
        let mut batches: Vec<Batch> = (0..4).map(|_| Batch::quiet(zones.clone())).collect();
        batches[1].mask.fill_box(35.0, 35.0, 46.0, 46.0);
        let steps = session(&batches);
        assert_eq!(
            kinds(&steps[1]),
            vec![AlertKind::ZoneCompromised, AlertKind::ZoneChanged]
        );
        assert_eq!(steps[1].decision.zone.as_ref().unwrap().at, [150.0, 80.0]);
        assert!(steps[1].decision.reason.contains("hazard is in the chosen zone"));
        // Gone from the next batch's mask, it is still remembered: the run's first zone
        // is not taken back, and the second holds.
        assert!(steps[2..].iter().all(|s| !s.changed));
    }

    #[test]
    fn a_walker_headed_for_the_zone_compromises_it_before_it_arrives() {
        let zones = vec![zone(1, 40.0, 40.0, 10.0), zone(2, 150.0, 80.0, 10.0)];
        let mut batches: Vec<Batch> = (0..2).map(|_| Batch::quiet(zones.clone())).collect();
        batches[1].tracks.push(Track {
            id: 3,
            positions_px: vec![[90.0, 40.0], [80.0, 40.0]],
            bbox_px: [76.0, 34.0, 84.0, 46.0],
            velocity_px_s: [-10.0, 0.0],
            speed_px_s: 10.0,
            heading_deg: 270.0,
            predicted_px: vec![[70.0, 40.0], [60.0, 40.0], [50.0, 40.0]],
            ground: None,
            reaches_pad: false,
        });
        let steps = session(&batches);
        let alert = &steps[1].alerts[0];
        assert_eq!(alert.kind, AlertKind::ZoneCompromised);
        assert_eq!(alert.evidence.tracks, vec![3]);
        assert!(alert.detail.contains("moving object"), "{}", alert.detail);
    }

    #[test]
    fn a_safer_zone_wins_only_after_the_hysteresis() {
        let current = zone(1, 40.0, 40.0, 10.0);
        let better = zone(2, 150.0, 80.0, 10.0);
        let mut batches = vec![Batch::quiet(vec![current.clone(), better.clone()])];
        for _ in 0..4 {
            let mut batch = Batch::quiet(vec![current.clone(), better.clone()]);
            // A sliver of the current zone turns unsafe, not enough to compromise it.
            batch.mask.fill_box(30.0, 30.0, 32.0, 50.0);
            batches.push(batch);
        }
        let mut eta_ok = session(&batches);
        // With a margin of 0.05 the sliver (one sample point of 81) is not enough...
        assert!(eta_ok.iter().skip(1).all(|s| !s.changed));
        // ...a tighter margin switches on the third batch in a row.
        let mut evidence = Evidence::new(EvidenceParams::default());
        let hysteresis = Hysteresis {
            switch_margin: 0.01,
            switch_batches: 3,
        };
        eta_ok.clear();
        for (i, batch) in batches.iter().enumerate() {
            let view = View::pixels(W, H, [0.0, 0.0]);
            let observation = Observation {
                batch: Uuid::from_u128(i as u128 + 1),
                at_ms: i as i64 * 1000,
                view,
                unsafe_mask: &batch.mask,
                zones: &batch.zones,
                pad: &batch.pad,
                tracks: &batch.tracks,
                eta: 0.5,
                vlm_pad: None,
                answered: true,
            };
            let step = decide(eta_ok.last().map(|s| &s.decision), &evidence, &observation, &hysteresis);
            evidence.remember(Sighting::new(i as f64, view, &batch.mask));
            eta_ok.push(step);
        }
        let changed: Vec<bool> = eta_ok.iter().map(|s| s.changed).collect();
        assert_eq!(changed, vec![true, false, false, true, false]);
        assert_eq!(kinds(&eta_ok[3]), vec![AlertKind::ZoneChanged]);
        assert_eq!(eta_ok[2].decision.challenger.as_ref().unwrap().batches, 2);
        assert!(
            eta_ok[3].decision.reason.contains("3 batches in a row"),
            "{}",
            eta_ok[3].decision.reason
        );
    }

    #[test]
    fn nothing_safe_is_no_zone_once_and_the_pad_turning_unsafe_alerts() {
        let zones = vec![zone(1, 40.0, 40.0, 10.0)];
        let mut batches: Vec<Batch> = (0..4).map(|_| Batch::quiet(zones.clone())).collect();
        batches[0].pad = pad(Some(true));
        for batch in &mut batches[1..3] {
            batch.mask.fill_box(0.0, 0.0, W as f64, H as f64);
        }
        let steps = session(&batches);
        assert_eq!(steps[0].decision.aim, Aim::Pad);
        assert_eq!(
            kinds(&steps[1]),
            vec![AlertKind::ZoneCompromised, AlertKind::NoZone, AlertKind::PadUnsafe]
        );
        assert_eq!(steps[1].decision.aim, Aim::None);
        assert!(steps[2].alerts.is_empty(), "{:?}", steps[2].alerts);
        assert!(steps[2].decision.zone.is_none());
        // The hazard is still remembered one second after it was last seen.
        assert!(steps[3].decision.zone.is_none());
    }

    #[test]
    fn a_batch_that_may_not_answer_drops_the_held_zone_with_a_no_zone_alert() {
        let zones = vec![zone(1, 40.0, 40.0, 10.0)];
        let mut batches: Vec<Batch> = (0..3).map(|_| Batch::quiet(zones.clone())).collect();
        // Its run looked without a required kind: no zones, and a mask clear of what it
        // did not look for.
        batches[1] = Batch {
            answered: false,
            ..Batch::quiet(Vec::new())
        };
        let steps = session(&batches);
        assert!(steps[0].decision.zone.is_some());
        let unanswered = &steps[1];
        assert_eq!(kinds(unanswered), vec![AlertKind::NoZone]);
        assert_eq!(unanswered.alerts[0].detail, UNANSWERED);
        assert_eq!(
            (unanswered.decision.zone.as_ref(), unanswered.decision.aim),
            (None, Aim::None)
        );
        assert_eq!(unanswered.decision.reason, UNANSWERED);
        assert_eq!(steps[2].decision.reason, "a safe zone appeared");
    }

    #[test]
    fn the_vlm_amends_the_pad_verdict_and_keeps_the_zone() {
        let steps = session(&[Batch {
            pad: pad(Some(true)),
            ..Batch::quiet(vec![zone(1, 40.0, 40.0, 10.0)])
        }]);
        let held = &steps[0].decision;
        let vlm = PadVerdict {
            safe: Some(false),
            source: PadSource::Vlm,
            confidence: Some(0.8),
            ..pad(Some(false))
        };
        let step = amend(held, &vlm, held.batch, 5_000);
        assert!(step.changed);
        assert_eq!(kinds(&step), vec![AlertKind::PadUnsafe]);
        assert_eq!(
            (step.decision.aim, step.decision.zone.clone()),
            (Aim::Zone, held.zone.clone())
        );
        assert_eq!(step.decision.vlm_at.as_deref(), Some("1970-01-01T00:00:05.000Z"));
        // A pad judged by geometry is not the VLM's verdict: nothing changes but the time.
        let again = amend(&step.decision, &pad(Some(true)), held.batch, 6_000);
        assert!(!again.changed && again.alerts.is_empty());
    }

    #[test]
    fn a_pad_safe_in_this_batch_is_unsafe_while_a_hazard_on_it_is_remembered() {
        let zones = vec![zone(1, 40.0, 40.0, 10.0)];
        let mut batches: Vec<Batch> = (0..2).map(|_| Batch::quiet(zones.clone())).collect();
        batches[0].mask.fill_box(90.0, 50.0, 110.0, 70.0);
        batches[1].pad = pad(Some(true));
        let steps = session(&batches);
        let pad = &steps[1].decision.pad;
        assert_eq!((pad.safe, pad.remembered_hazard), (Some(false), true));
        assert!(steps[1].alerts.is_empty(), "the pad was unsafe already");
    }
}
