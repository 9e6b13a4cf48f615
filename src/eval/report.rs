//! What an evaluation found: per-frame figures, their summary per method
//! (`metrics.json`), and the Markdown report in the paper's table layout.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use super::pose_error::{PoseFigures, PoseSummary};

use super::metrics::{average_precision, roc_auc, MeanStd, SafetyMapMetrics, ETAS};

/// The figures of one batch for one method, already averaged over its runs.
#[derive(Debug, Clone)]
pub struct FrameEval {
    /// The batch folder's name.
    pub batch: String,
    pub safety: SafetyMapMetrics,
    /// Per η of [`ETAS`]: AP, ROC-AUC, MAE (each `None` when undefined for the frame).
    pub zones: Vec<[Option<f64>; 3]>,
    /// Per η: `(ŝ, y)` of every circle of every run, for the pooled curves.
    pub pooled: Vec<(Vec<f64>, Vec<bool>)>,
    /// Share of runs whose pad verdict matched `scene.json`; `None` without a label.
    pub pad_success: Option<f64>,
    /// Zones returned over all runs, and those whose footprint is truly at least 95% safe.
    pub zones_returned: usize,
    pub zones_truly_safe: usize,
    /// Runs made (1 for deterministic methods).
    pub runs: u32,
    /// Problems seen in the runs (degraded method, backend warnings), deduplicated.
    pub warnings: Vec<String>,
    /// How the first run found the pose, when the batch has a camera.
    pub pose: Option<PoseFigures>,
}

/// `{"iou": {"mean", "std"}, ...}` of Table 2.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyMapSummary {
    pub iou: MeanStd,
    pub dice: MeanStd,
    pub precision: MeanStd,
    pub recall: MeanStd,
    pub specificity: MeanStd,
    pub accuracy: MeanStd,
    pub balanced_accuracy: MeanStd,
}

/// Drop-zone figures at one η, over the frames where they are defined.
#[derive(Debug, Clone, Serialize)]
pub struct ZoneSummary {
    pub ap: Option<MeanStd>,
    pub roc_auc: Option<MeanStd>,
    pub mae: Option<MeanStd>,
    /// Frames without AP and ROC-AUC (all circles of one label, or no circle).
    pub skipped: usize,
}

/// AP and ROC-AUC of all circles of all frames and runs together.
#[derive(Debug, Clone, Serialize)]
pub struct PooledSummary {
    pub ap: Option<f64>,
    pub roc_auc: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PadSummary {
    /// Share of labelled frames with a correct verdict (a null verdict is wrong); null without labels.
    pub success_rate: Option<f64>,
    /// Frames with a `pad_safe` label.
    pub frames: usize,
}

/// The zones a method returned, and how many of them are truly safe.
#[derive(Debug, Clone, Serialize)]
pub struct ZoneSafety {
    pub returned: usize,
    /// Zones whose footprint is at least 95% safe in the ground truth.
    pub truly_safe: usize,
    /// `truly_safe / returned`; null when no zone was returned.
    pub share: Option<f64>,
}

/// One method's entry of `metrics.json`.
#[derive(Debug, Clone, Serialize)]
pub struct MethodSummary {
    pub method: String,
    pub frames: usize,
    pub runs: u32,
    pub safety_map: SafetyMapSummary,
    pub zones: BTreeMap<String, ZoneSummary>,
    pub pooled: BTreeMap<String, PooledSummary>,
    pub pad: PadSummary,
    /// The returned zones against the ground truth.
    pub zone_safety: ZoneSafety,
    /// How the runs found the pose they were told wrong (`--pose-error`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose: Option<PoseSummary>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// A method's summary and the pooled `(ŝ, y)` pairs per η behind its curves.
#[derive(Debug, Clone)]
pub struct MethodOutcome {
    pub summary: MethodSummary,
    pub pooled: Vec<(Vec<f64>, Vec<bool>)>,
}

/// `0.95` -> `"0.95"`, `0.9` -> `"0.90"`.
pub fn eta_key(eta: f64) -> String {
    format!("{eta:.2}")
}

fn stat(values: impl Iterator<Item = f64>) -> MeanStd {
    let values: Vec<f64> = values.collect();
    MeanStd::of(&values).unwrap_or(MeanStd {
        mean: f64::NAN,
        std: f64::NAN,
    })
}

/// Averages per-frame figures over frames.
pub fn summarise(method: &str, frames: &[FrameEval]) -> MethodOutcome {
    let by = |f: fn(&SafetyMapMetrics) -> f64| stat(frames.iter().map(|e| f(&e.safety)));
    let safety_map = SafetyMapSummary {
        iou: by(|m| m.iou),
        dice: by(|m| m.dice),
        precision: by(|m| m.precision),
        recall: by(|m| m.recall),
        specificity: by(|m| m.specificity),
        accuracy: by(|m| m.accuracy),
        balanced_accuracy: by(|m| m.balanced_accuracy),
    };
    let mut zones = BTreeMap::new();
    let mut pooled_summary = BTreeMap::new();
    let mut pooled = Vec::new();
    for (k, &eta) in ETAS.iter().enumerate() {
        let column = |j: usize| -> Vec<f64> { frames.iter().filter_map(|e| e.zones[k][j]).collect() };
        let ap = column(0);
        zones.insert(
            eta_key(eta),
            ZoneSummary {
                ap: MeanStd::of(&ap),
                roc_auc: MeanStd::of(&column(1)),
                mae: MeanStd::of(&column(2)),
                skipped: frames.len() - ap.len(),
            },
        );
        let mut scores = Vec::new();
        let mut labels = Vec::new();
        for e in frames {
            scores.extend_from_slice(&e.pooled[k].0);
            labels.extend_from_slice(&e.pooled[k].1);
        }
        pooled_summary.insert(
            eta_key(eta),
            PooledSummary {
                ap: average_precision(&scores, &labels),
                roc_auc: roc_auc(&scores, &labels),
            },
        );
        pooled.push((scores, labels));
    }
    let pad: Vec<f64> = frames.iter().filter_map(|e| e.pad_success).collect();
    let mut warnings: Vec<String> = Vec::new();
    for e in frames {
        for w in &e.warnings {
            if !warnings.contains(w) {
                warnings.push(w.clone());
            }
        }
    }
    MethodOutcome {
        summary: MethodSummary {
            method: method.to_string(),
            frames: frames.len(),
            runs: frames.iter().map(|e| e.runs).max().unwrap_or(0),
            safety_map,
            zones,
            pooled: pooled_summary,
            pad: PadSummary {
                success_rate: MeanStd::of(&pad).map(|m| m.mean),
                frames: pad.len(),
            },
            pose: None,
            zone_safety: {
                let returned: usize = frames.iter().map(|e| e.zones_returned).sum();
                let truly_safe: usize = frames.iter().map(|e| e.zones_truly_safe).sum();
                ZoneSafety {
                    returned,
                    truly_safe,
                    share: (returned > 0).then(|| truly_safe as f64 / returned as f64),
                }
            },
            warnings,
        },
        pooled,
    }
}

/// `metrics.json`: one method's object, or an object per method name; methods that could
/// not run are under `skipped` (method name: why), and then the per-name form is used.
pub fn metrics_json(outcomes: &[MethodOutcome], skipped: &[SkippedMethod]) -> serde_json::Result<String> {
    if let ([one], []) = (outcomes, skipped) {
        return serde_json::to_string_pretty(&one.summary);
    }
    let mut map: BTreeMap<&str, serde_json::Value> = outcomes
        .iter()
        .map(|o| Ok((o.summary.method.as_str(), serde_json::to_value(&o.summary)?)))
        .collect::<serde_json::Result<_>>()?;
    if !skipped.is_empty() {
        let why: BTreeMap<&str, &str> = skipped.iter().map(|s| (s.method.as_str(), s.reason.as_str())).collect();
        map.insert("skipped", serde_json::to_value(why)?);
    }
    serde_json::to_string_pretty(&map)
}

/// A method asked for that was not run, and why (never run as another under its name).
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedMethod {
    pub method: String,
    pub reason: String,
}

/// A published row of the paper (docs/method.md, "Headline numbers").
struct PaperRow {
    label: &'static str,
    /// IoU, Dice, recall, accuracy, balanced accuracy.
    safety: [f64; 5],
    /// AP, ROC-AUC, MAE at η = 0.95.
    zones: [f64; 3],
}

const PAPER_ROWS: [PaperRow; 4] = [
    PaperRow {
        label: "gradient only",
        safety: [0.610, 0.736, 0.618, 0.813, 0.802],
        zones: [0.741, 0.724, 0.151],
    },
    PaperRow {
        label: "detector + gradient",
        safety: [0.619, 0.744, 0.627, 0.817, 0.806],
        zones: [0.741, 0.722, 0.151],
    },
    PaperRow {
        label: "vanilla VLM boxes",
        safety: [0.535, 0.687, 0.684, 0.746, 0.732],
        zones: [0.633, 0.560, 0.149],
    },
    PaperRow {
        label: "See&Say",
        safety: [0.797, 0.880, 0.868, 0.886, 0.880],
        zones: [0.969, 0.933, 0.036],
    },
];

const PAPER_PAD: [(&str, f64); 4] = [
    ("detector, VisDrone classes", 0.483),
    ("detector, complete class list", 0.916),
    ("See&Say, single frame", 0.958),
    ("See&Say, 5 frames", 0.975),
];

fn pm(m: &MeanStd) -> String {
    format!("{:.3} ± {:.3}", m.mean, m.std)
}

fn pm_opt(m: &Option<MeanStd>) -> String {
    m.as_ref().map_or("–".to_string(), pm)
}

fn num_opt(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{v:.3}"))
}

/// What the report says about the set it was computed on.
pub struct ReportContext<'a> {
    pub dataset: &'a str,
    pub batches: usize,
    pub runs_asked: u32,
    pub zone_radius: f64,
    pub backends: &'a str,
    pub skipped: &'a [SkippedMethod],
}

/// `report.md`: Table 2 (safety map), Table 3 (drop zones), pad decisions,
/// each with the paper's published rows beside, and the warnings.
pub fn report_markdown(outcomes: &[MethodOutcome], ctx: &ReportContext<'_>) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# seesay evaluation\n");
    let _ = writeln!(
        md,
        "Dataset `{}`: {} batches. Backends: {}. Runs per batch: {} for stochastic methods \
         (detector, VLM), 1 for gradient; per-frame figures are averaged over runs, then over \
         frames (mean ± population std).\n",
        ctx.dataset, ctx.batches, ctx.backends, ctx.runs_asked
    );
    for s in ctx.skipped {
        let _ = writeln!(md, "**{} was not run**: {}.\n", s.method, s.reason);
    }
    let _ = writeln!(md, "## Table 2: safety map (positive = unsafe)\n");
    let _ = writeln!(
        md,
        "| method | IoU | Dice | precision | recall | specificity | accuracy | bal. acc. |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for o in outcomes {
        let s = &o.summary.safety_map;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            o.summary.method,
            pm(&s.iou),
            pm(&s.dice),
            pm(&s.precision),
            pm(&s.recall),
            pm(&s.specificity),
            pm(&s.accuracy),
            pm(&s.balanced_accuracy)
        );
    }
    for p in &PAPER_ROWS {
        let [iou, dice, recall, acc, bacc] = p.safety;
        let _ = writeln!(
            md,
            "| {}, paper (reference) | {iou:.3} | {dice:.3} | – | {recall:.3} | – | {acc:.3} | {bacc:.3} |",
            p.label
        );
    }
    let _ = writeln!(
        md,
        "\n## Table 3: drop zones (lattice circles at r = {} px, positive = safe ratio ≥ η)\n",
        ctx.zone_radius
    );
    let _ = writeln!(
        md,
        "| method | η | AP | ROC-AUC | MAE | skipped | pooled AP | pooled ROC-AUC |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for o in outcomes {
        for eta in ETAS {
            let key = eta_key(eta);
            let z = &o.summary.zones[&key];
            let p = &o.summary.pooled[&key];
            let _ = writeln!(
                md,
                "| {} | {key} | {} | {} | {} | {} | {} | {} |",
                o.summary.method,
                pm_opt(&z.ap),
                pm_opt(&z.roc_auc),
                pm_opt(&z.mae),
                z.skipped,
                num_opt(p.ap),
                num_opt(p.roc_auc)
            );
        }
    }
    for p in &PAPER_ROWS {
        let [ap, roc, mae] = p.zones;
        let _ = writeln!(
            md,
            "| {}, paper (reference) | 0.95 | {ap:.3} | {roc:.3} | {mae:.3} | – | – | – |",
            p.label
        );
    }
    let _ = writeln!(
        md,
        "\n## Pad decision (against `scene.json` `pad_safe`; a null verdict counts as wrong)\n"
    );
    let _ = writeln!(md, "| method | success rate | labelled frames |");
    let _ = writeln!(md, "|---|---|---|");
    for o in outcomes {
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            o.summary.method,
            num_opt(o.summary.pad.success_rate),
            o.summary.pad.frames
        );
    }
    for (label, rate) in PAPER_PAD {
        let _ = writeln!(md, "| {label}, paper (reference) | {rate:.3} | 24 |");
    }
    let _ = writeln!(
        md,
        "\n## Returned zones (truly safe: at least 95% of the footprint safe in the ground truth)\n"
    );
    let _ = writeln!(md, "| method | zones returned | truly safe | share |");
    let _ = writeln!(md, "|---|---|---|---|");
    for o in outcomes {
        let z = &o.summary.zone_safety;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            o.summary.method,
            z.returned,
            z.truly_safe,
            num_opt(z.share)
        );
    }
    let _ = writeln!(
        md,
        "\nPaper rows: the paper's headline numbers (24 batches, 3 suburban scenes; docs/method.md); \
         \"–\" where the paper gives no figure. Pooled curves: `roc.png`, `pr.png`."
    );
    let warned: Vec<&MethodOutcome> = outcomes.iter().filter(|o| !o.summary.warnings.is_empty()).collect();
    if !warned.is_empty() {
        let _ = writeln!(md, "\n## Warnings\n");
        for o in warned {
            for w in &o.summary.warnings {
                let _ = writeln!(md, "- **{}**: {w}", o.summary.method);
            }
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(batch: &str, iou: f64, ap: Option<f64>, pad: Option<f64>) -> FrameEval {
        FrameEval {
            batch: batch.into(),
            safety: SafetyMapMetrics {
                iou,
                ..Default::default()
            },
            zones: vec![[ap, ap, Some(0.1)]; ETAS.len()],
            pooled: vec![(vec![0.9, 0.2], vec![true, false]); ETAS.len()],
            pad_success: pad,
            zones_returned: 3,
            zones_truly_safe: 2,
            runs: 1,
            warnings: vec![],
            pose: None,
        }
    }

    #[test]
    fn frames_without_ap_are_skipped_and_counted() {
        let o = summarise(
            "gradient",
            &[frame("a", 0.5, Some(0.8), Some(1.0)), frame("b", 1.0, None, None)],
        );
        let z = &o.summary.zones["0.95"];
        assert_eq!(z.skipped, 1);
        assert_eq!(z.ap.unwrap().mean, 0.8);
        assert_eq!(o.summary.safety_map.iou.mean, 0.75);
        assert_eq!(o.summary.pad.frames, 1);
        assert_eq!(o.summary.pooled["0.80"].roc_auc, Some(1.0));
    }

    #[test]
    fn one_method_is_the_object_and_several_are_keyed_by_name() {
        let a = summarise("gradient", &[frame("a", 0.5, Some(0.8), None)]);
        let one: serde_json::Value =
            serde_json::from_str(&metrics_json(std::slice::from_ref(&a), &[]).unwrap()).unwrap();
        assert_eq!(one["method"], "gradient");
        assert!(one["zones"]["0.90"]["ap"]["mean"].is_number());
        assert!(one["pad"]["success_rate"].is_null());
        let b = summarise("seesay", &[frame("a", 0.5, None, Some(0.0))]);
        let two: serde_json::Value = serde_json::from_str(&metrics_json(&[a.clone(), b], &[]).unwrap()).unwrap();
        assert_eq!(two["seesay"]["pad"]["success_rate"], 0.0);
        assert_eq!(two["gradient"]["frames"], 1);
        let skipped = [SkippedMethod {
            method: "seesay".into(),
            reason: "it needs a detector, which is not configured".into(),
        }];
        let with_skipped: serde_json::Value = serde_json::from_str(&metrics_json(&[a], &skipped).unwrap()).unwrap();
        assert_eq!(with_skipped["gradient"]["frames"], 1);
        assert!(with_skipped["skipped"]["seesay"].as_str().unwrap().contains("detector"));
        assert!(
            with_skipped.get("seesay").is_none(),
            "a method that did not run has no figures"
        );
    }
}
