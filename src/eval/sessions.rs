//! `seesay eval --sessions`: each sequence of a set (`seesay synth --sequence`:
//! `sequence_*/batch_*`, each batch a labelled batch folder) through the
//! runner batch by batch, in order, decided by a session exactly as the
//! service decides one ([`Tracker`]), and against the same runs taken one at
//! a time (each batch's best zone, as independent runs answer).
//!
//! Conventions:
//! - Batches are 1 s apart (the session's clock); each batch's options are
//!   `--options` with the batch's `scene.json` (camera, pad box, depth
//!   convention) and motion on, as a session's batches have it.
//! - A zone is truly safe when at least 95% of its footprint is safe in the
//!   batch's ground truth (as `seesay eval`).
//! - A zone switch: the zone moved farther than its radius from the last
//!   batch's (or appeared, or went).
//! - An entry: the zone held from the batch before is truly unsafe in this
//!   batch and was truly safe in the one before; it is alerted in time when
//!   this batch raised `zone_compromised` (or the session left the zone
//!   earlier, in which case there is no entry).
//! - Latency: the run and the decision in process, per batch.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;
use uuid::Uuid;

use super::dataset::{self, BatchFiles};
use super::evaluate::ZONE_TRULY_SAFE;
use crate::pipeline::candidates::circle_safe_ratio;
use crate::pipeline::decode::DecodeLimits;
use crate::pipeline::ground_candidates::ground_disk_safe_ratio;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::ranking::RankedZone;
use crate::pipeline::Mask;
use crate::runner::stages::decode::decode;
use crate::runner::{NoEvents, Runner};
use crate::session::decision::DecisionZone;
use crate::session::{AlertKind, Decision, SessionSettings, Tracker, View};

/// How one method did over the sequences, session and independent runs side by side.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionOutcome {
    pub method: String,
    pub sequences: usize,
    pub batches: usize,
    pub session: Figures,
    pub independent: Figures,
    /// Hazards entering the zone the session held.
    pub entries: usize,
    /// Of those, alerted (`zone_compromised`) in the batch they entered.
    pub entries_alerted: usize,
    /// `zone_compromised` alerts raised while the zone was still truly safe and a
    /// hazard entered it within the next 3 batches (alerted ahead, by prediction).
    pub alerted_ahead: usize,
    /// Per-batch in-process milliseconds: the run alone, and run plus decision.
    pub run_ms: Percentiles,
    pub decision_ms: Percentiles,
}

/// Zone figures of one way of answering.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Figures {
    /// Batches that answered a zone.
    pub zones: usize,
    pub zones_truly_safe: usize,
    /// Share of answered zones truly safe.
    pub truly_safe_rate: Option<f64>,
    /// Answered zones that no person's box (`scene.json`'s `people`) reaches: what
    /// motion and sessions are for, whatever a model-free method cannot see (a road).
    pub clear_of_people: usize,
    pub switches: usize,
    /// Switches in the sequences where nothing moves (`story: static`).
    pub static_switches: usize,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
}

impl Percentiles {
    fn of(mut values: Vec<f64>) -> Percentiles {
        if values.is_empty() {
            return Percentiles::default();
        }
        values.sort_by(f64::total_cmp);
        let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
        Percentiles {
            p50: at(0.5),
            p99: at(0.99),
        }
    }
}

/// A sequence folder: its batches in order, and whether nothing moves in it.
struct Sequence {
    name: String,
    batches: Vec<BatchFiles>,
    still: bool,
}

fn load_sequences(root: &Path, threads: usize) -> anyhow::Result<Vec<Sequence>> {
    let mut names: Vec<String> = std::fs::read_dir(root)
        .with_context(|| format!("cannot list {}", root.display()))?
        .filter_map(Result::ok)
        .filter(|e| e.path().join("sequence.json").is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    if names.is_empty() {
        anyhow::bail!(
            "{} holds no sequences (folders with a sequence.json, as `seesay synth --sequence` writes)",
            root.display()
        );
    }
    names
        .into_iter()
        .map(|name| {
            let dir = root.join(&name);
            let label: serde_json::Value = serde_json::from_slice(
                &std::fs::read(dir.join("sequence.json")).with_context(|| format!("{name}/sequence.json"))?,
            )
            .with_context(|| format!("{name}/sequence.json is not JSON"))?;
            let batches = dataset::load(&dir, threads)?.batches;
            Ok(Sequence {
                name,
                batches,
                still: label["story"] == "static",
            })
        })
        .collect()
}

/// A zone's footprint's safe share in a ground truth: a ground disk with a camera, else a circle.
fn truth_ratio(truth: &Mask, view: &View, at: [f64; 2], radius: f64) -> Option<f64> {
    match view.camera_model() {
        Some(camera) => ground_disk_safe_ratio(truth, camera, view.ground_point(at)?, radius),
        None => {
            let [cx, cy] = view.to_pixel(at)?;
            circle_safe_ratio(truth, cx, cy, radius)
        }
    }
}

fn run_zone_truth(truth: &Mask, view: &View, zone: &RankedZone) -> Option<f64> {
    let at = view.to_plane(zone.cx, zone.cy)?;
    let radius = match (&zone.ground, view.camera_model()) {
        (Some(g), Some(_)) => g.radius_m,
        _ => zone.r,
    };
    truth_ratio(truth, view, at, radius)
}

/// Half a person's width on the ground, metres.
const PERSON_HALF_WIDTH_M: f64 = 0.25;

/// Whether no person stands in a zone: with a camera, no person's feet (the bottom
/// middle of their box) within the disk's radius and half a person's width; without one,
/// no box meeting the circle.
fn clear_of_people(people: &[[f64; 4]], view: &View, at: [f64; 2], radius: f64) -> bool {
    people.iter().all(|&[x, y, w, h]| match view.camera_model() {
        Some(_) => view
            .to_plane(x + w / 2.0, y + h)
            .is_none_or(|[fx, fy]| (fx - at[0]).hypot(fy - at[1]) > radius + PERSON_HALF_WIDTH_M),
        None => {
            let Some([cx, cy]) = view.to_pixel(at) else { return true };
            let (nx, ny) = (cx.clamp(x, x + w), cy.clamp(y, y + h));
            (nx - cx).hypot(ny - cy) > radius
        }
    })
}

fn moved(a: Option<([f64; 2], f64)>, b: Option<([f64; 2], f64)>) -> bool {
    match (a, b) {
        (Some((p, r)), Some((q, _))) => (p[0] - q[0]).hypot(p[1] - q[1]) > r,
        (None, None) => false,
        _ => true,
    }
}

/// What one sequence's batches answered, in order.
#[derive(Default)]
struct SequenceRun {
    decisions: Vec<(Decision, Vec<AlertKind>)>,
    run_ms: Vec<f64>,
    decision_ms: Vec<f64>,
}

/// One sequence through one method: its figures added to `outcome`.
async fn evaluate_sequence(
    runner: &Runner,
    sequence: &Sequence,
    method: Method,
    base: &RunOptions,
    outcome: &mut SessionOutcome,
) -> anyhow::Result<SequenceRun> {
    let mut tracker = Tracker::new(SessionSettings::default());
    let mut answered = SequenceRun::default();
    let mut last_independent: Option<([f64; 2], f64)> = None;
    // Whether the last batch's zone was truly safe in that batch (no zone: nothing to enter).
    let mut held_was_safe = true;
    // Alerts raised while the zone was truly safe: (batch index, the zone).
    let mut early: Vec<(usize, DecisionZone)> = Vec::new();
    let mut views_truths: Vec<(View, Mask)> = Vec::new();
    for (k, files) in sequence.batches.iter().enumerate() {
        let mut options = base.clone();
        options.method = Some(method);
        options.motion.enabled = Some(true);
        options.pad_bbox = files.scene.pad_bbox.or(options.pad_bbox);
        options.camera = files.scene.camera.clone().or(options.camera);
        options.depth_convention = files.scene.depth_convention.unwrap_or(options.depth_convention);
        options
            .validate_for_frame(files.width, files.height)
            .with_context(|| format!("{}/{}", sequence.name, files.name))?;
        let reads = runner.reads(&options, files.frames.len(), !files.depth.is_empty());
        let owned = files.clone();
        let (decoded, truth) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
            let encoded = owned.encoded()?;
            let decoded = decode(&encoded, DecodeLimits::default(), &reads)
                .with_context(|| format!("batch {} cannot be decoded", owned.name))?;
            Ok((decoded, owned.ground_truth()?))
        })
        .await
        .map_err(|e| anyhow::anyhow!("a worker thread failed: {e}"))??;
        let started = Instant::now();
        let output = runner
            .execute(decoded.batch, decoded.decode_ms, &options, &NoEvents)
            .await
            .map_err(|e| anyhow::anyhow!("{}/{}: the run failed: {e}", sequence.name, files.name))?;
        let run_ms = started.elapsed().as_secs_f64() * 1000.0;
        let held = tracker.decision.as_ref().and_then(|d| d.zone.clone());
        let at_ms = k as i64 * 1000;
        let step = tracker.observe(
            Uuid::from_u128(k as u128 + 1),
            at_ms,
            &options,
            &output.result,
            &output.safety_map,
        );
        let decision_ms = started.elapsed().as_secs_f64() * 1000.0;
        let view = tracker.view(&options, files.width, files.height);
        let kinds: Vec<AlertKind> = step.alerts.iter().map(|a| a.kind).collect();
        // The held zone entered in this batch?
        if let Some(zone) = &held {
            let now_safe = truth_ratio(&truth, &view, zone.at, zone.radius).is_some_and(|r| r >= ZONE_TRULY_SAFE);
            if held_was_safe && !now_safe {
                outcome.entries += 1;
                outcome.entries_alerted += usize::from(kinds.contains(&AlertKind::ZoneCompromised));
            }
            if now_safe && kinds.contains(&AlertKind::ZoneCompromised) {
                early.push((k, zone.clone()));
            }
        }
        // The decision's zone in this batch.
        let zone = step.decision.zone.as_ref().map(|z| (z.at, z.radius));
        if let Some((at, radius)) = zone {
            outcome.session.clear_of_people += usize::from(clear_of_people(&files.scene.people, &view, at, radius));
            outcome.session.zones += 1;
            let safe = truth_ratio(&truth, &view, at, radius).is_some_and(|r| r >= ZONE_TRULY_SAFE);
            outcome.session.zones_truly_safe += usize::from(safe);
            held_was_safe = safe;
        } else {
            held_was_safe = true;
        }
        if k > 0 && moved(zone, held.as_ref().map(|z| (z.at, z.radius))) {
            outcome.session.switches += 1;
            outcome.session.static_switches += usize::from(sequence.still);
        }
        // Independent runs: each batch's best zone.
        let best = output.result.zones.first();
        let independent = best.and_then(|z| {
            let at = view.to_plane(z.cx, z.cy)?;
            let radius = z.ground.as_ref().map_or(z.r, |g| g.radius_m);
            Some((at, radius))
        });
        if let (Some(z), Some((at, radius))) = (best, independent) {
            outcome.independent.clear_of_people += usize::from(clear_of_people(&files.scene.people, &view, at, radius));
            outcome.independent.zones += 1;
            outcome.independent.zones_truly_safe +=
                usize::from(run_zone_truth(&truth, &view, z).is_some_and(|r| r >= ZONE_TRULY_SAFE));
        }
        if k > 0 && moved(independent, last_independent) {
            outcome.independent.switches += 1;
            outcome.independent.static_switches += usize::from(sequence.still);
        }
        last_independent = independent;
        views_truths.push((view, truth));
        outcome.batches += 1;
        answered.run_ms.push(run_ms);
        answered.decision_ms.push(decision_ms);
        answered.decisions.push((step.decision, kinds));
    }
    // Alerts ahead: the zone alerted while safe was entered within the next 3 batches.
    for (k, zone) in early {
        let entered =
            views_truths.iter().skip(k + 1).take(3).any(|(view, truth)| {
                truth_ratio(truth, view, zone.at, zone.radius).is_some_and(|r| r < ZONE_TRULY_SAFE)
            });
        outcome.alerted_ahead += usize::from(entered);
    }
    outcome.sequences += 1;
    Ok(answered)
}

/// Every sequence of `root` through every method; writes `sessions.json`, `report.md`
/// and `pred/<sequence>/decisions.json` into `out`.
pub async fn evaluate(
    runner: &Runner,
    root: &Path,
    methods: &[Method],
    options: &RunOptions,
    threads: usize,
    out: &Path,
) -> anyhow::Result<Vec<SessionOutcome>> {
    let sequences = load_sequences(root, threads)?;
    let mut outcomes = Vec::new();
    for &method in methods {
        let mut outcome = SessionOutcome {
            method: method.name().to_string(),
            ..Default::default()
        };
        let (mut runs, mut decisions_ms) = (Vec::new(), Vec::new());
        for sequence in &sequences {
            let answered = evaluate_sequence(runner, sequence, method, options, &mut outcome).await?;
            runs.extend(&answered.run_ms);
            decisions_ms.extend(&answered.decision_ms);
            let decisions = answered.decisions;
            let dir: PathBuf = out.join("pred").join(method.name()).join(&sequence.name);
            std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            let json: Vec<serde_json::Value> = decisions
                .iter()
                .zip(&sequence.batches)
                .map(|((decision, alerts), files)| {
                    serde_json::json!({"batch": files.name, "decision": decision, "alerts": alerts})
                })
                .collect();
            std::fs::write(dir.join("decisions.json"), serde_json::to_string_pretty(&json)? + "\n")?;
            eprintln!(
                "sessions: {} with {method}: {} batches",
                sequence.name,
                sequence.batches.len()
            );
        }
        for figures in [&mut outcome.session, &mut outcome.independent] {
            figures.truly_safe_rate =
                (figures.zones > 0).then(|| figures.zones_truly_safe as f64 / figures.zones as f64);
        }
        outcome.run_ms = Percentiles::of(runs);
        outcome.decision_ms = Percentiles::of(decisions_ms);
        outcomes.push(outcome);
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(
        out.join("sessions.json"),
        serde_json::to_string_pretty(&outcomes)? + "\n",
    )?;
    std::fs::write(out.join("report.md"), report(&outcomes, root))?;
    Ok(outcomes)
}

fn report(outcomes: &[SessionOutcome], root: &Path) -> String {
    let rate = |f: &Figures| f.truly_safe_rate.map_or("–".to_string(), |r| format!("{r:.3}"));
    let people = |f: &Figures| format!("{} of {}", f.clear_of_people, f.zones);
    let mut text = format!(
        "# Sessions over {}\n\n| method | sequences | batches | zones truly safe (session / independent) | zones clear of people (session / independent) | zone switches (session / independent) | in static hovers | entries alerted in their batch | alerted ahead | run p50 / p99 ms | run + decision p50 / p99 ms |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        root.display()
    );
    for o in outcomes {
        text.push_str(&format!(
            "| {} | {} | {} | {} / {} | {} / {} | {} / {} | {} / {} | {} of {} | {} | {:.1} / {:.1} | {:.1} / {:.1} |\n",
            o.method,
            o.sequences,
            o.batches,
            rate(&o.session),
            rate(&o.independent),
            people(&o.session),
            people(&o.independent),
            o.session.switches,
            o.independent.switches,
            o.session.static_switches,
            o.independent.static_switches,
            o.entries_alerted,
            o.entries,
            o.alerted_ahead,
            o.run_ms.p50,
            o.run_ms.p99,
            o.decision_ms.p50,
            o.decision_ms.p99,
        ));
    }
    text
}
