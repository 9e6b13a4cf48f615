//! `seesay eval`: every batch of a labelled set through the runner, for each
//! method, scored with the paper's metrics.
//!
//! Conventions beyond docs/method.md:
//! - Stochastic methods (those calling a detector or a VLM: every method but
//!   `gradient` and `geometry`) run `--runs` times per batch; the model-free
//!   ones are deterministic and run once whatever `--runs` says (so does a
//!   method the backends degraded to one of them). Per-frame figures are averaged
//!   over runs first, then over frames.
//! - The drop-zone circles are the lattice of the decision frame at the
//!   options' `radius_px` (default 100 px, as docs/method.md), the same for every
//!   method, whatever radius a run chose for its own candidates.
//! - `scene.json`'s `pad_bbox`, `camera` and `depth_convention` are given to
//!   each run as its options of those names (they override `--options`). The pad success rate counts a
//!   null verdict as a failure; batches without `pad_safe` do not count.
//! - Zone safety: the share of returned zones whose footprint (the ground
//!   disk's projection with a camera, else the circle) is at least 95% safe
//!   in the ground truth.
//! - When the configured backends cannot run a method, the runner degrades
//!   it; the result's `method` says what ran, and the report warns.
//! - Pictures: `pred/<batch>/` with one method, `pred/<method>/<batch>/` with
//!   several; from the first run of each batch, with its `result.json`.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use futures_util::stream::{self, StreamExt};

use super::dataset::{self, BatchFiles, Dataset};
use super::metrics::{safe_labels, SafetyMapMetrics, ZoneMetrics, ETAS};
use super::plot::{self, Curve, CurveKind, Panel};
use super::pose_error::{
    run_altitude_m, true_disk, CorrectionSummary as PoseCorrectionSummary, PoseError, PoseFigures, PoseSummary,
};
use super::report::{self, FrameEval, MethodOutcome, ReportContext, SkippedMethod};
use crate::pipeline::candidates::{circle_safe_ratio, score_lattice};
use crate::pipeline::decode::DecodeLimits;
use crate::pipeline::ground_candidates::ground_disk_safe_ratio;
use crate::pipeline::options::{Method, RunOptions};
use crate::pipeline::Mask;
use crate::runner::offline::load_options;
use crate::runner::plan::Plan;
use crate::runner::stages::decode::{decode, Decoded};
use crate::runner::{NoEvents, Runner};

/// Whether a method's output can change between runs of one batch.
pub fn is_stochastic(method: Method) -> bool {
    !matches!(method, Method::Gradient | Method::Geometry)
}

/// A returned zone's footprint is truly safe when at least this share of it is safe in the ground truth.
pub const ZONE_TRULY_SAFE: f64 = 0.95;

/// Parses `--method` names; unknown names list the known ones.
pub fn parse_methods(names: &[String]) -> anyhow::Result<Vec<Method>> {
    let mut methods = Vec::new();
    for name in names {
        let name = name.trim();
        let method = Method::parse(name).with_context(|| {
            let known: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method {name:?}; known: {}", known.join(", "))
        })?;
        if !methods.contains(&method) {
            methods.push(method);
        }
    }
    if methods.is_empty() {
        anyhow::bail!("--method needs at least one method");
    }
    Ok(methods)
}

/// What to evaluate and where to write it.
pub struct EvalPlan {
    pub methods: Vec<Method>,
    pub runs: u32,
    pub jobs: usize,
    pub options: RunOptions,
    pub out: PathBuf,
    /// Added to every batch's true pose before a run is told it.
    pub pose_error: Option<PoseError>,
}

impl EvalPlan {
    fn pred_dir(&self, method: Method, batch: &str) -> PathBuf {
        if self.methods.len() == 1 {
            self.out.join("pred").join(batch)
        } else {
            self.out.join("pred").join(method.name()).join(batch)
        }
    }
}

async fn blocking<R: Send + 'static>(work: impl FnOnce() -> R + Send + 'static) -> anyhow::Result<R> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| anyhow::anyhow!("a worker thread failed: {e}"))
}

/// One batch through one method, `runs` times, scored.
async fn evaluate_batch(
    runner: &Runner,
    plan: &EvalPlan,
    files: &BatchFiles,
    method: Method,
) -> anyhow::Result<FrameEval> {
    let batch_name = files.name.clone();
    let mut options = plan.options.clone();
    options.method = Some(method);
    options.pad_bbox = files.scene.pad_bbox.or(options.pad_bbox);
    let true_camera = files.scene.camera.clone().or(options.camera.clone());
    options.camera = match (&true_camera, plan.pose_error) {
        (Some(truth), Some(error)) => Some(error.stated(truth)),
        (truth, _) => truth.clone(),
    };
    options.depth_convention = files.scene.depth_convention.unwrap_or(options.depth_convention);
    let reads = runner.reads(&options, files.frames.len(), !files.depth.is_empty());
    let loaded = {
        let files = files.clone();
        blocking(move || -> anyhow::Result<_> {
            let encoded = files.encoded()?;
            let decoded = decode(&encoded, DecodeLimits::default(), &reads)
                .with_context(|| format!("batch {}: cannot be decoded", files.name))?;
            Ok((decoded, files.ground_truth()?))
        })
        .await??
    };
    let (Decoded { batch, decode_ms }, truth) = loaded;
    let camera = true_camera.as_ref().map(|c| c.model(files.width, files.height));
    let mut pose = None;
    options
        .validate_for_frame(files.width, files.height)
        .with_context(|| format!("batch {batch_name}"))?;
    let zone_radius = plan.options.radius_px;
    let truth = Arc::new(truth);
    let true_ratios: Arc<Vec<f64>> = {
        let truth = truth.clone();
        Arc::new(
            blocking(move || {
                score_lattice(&truth, zone_radius)
                    .into_iter()
                    .map(|c| c.safe_ratio)
                    .collect()
            })
            .await?,
        )
    };
    let mut runs = if is_stochastic(method) { plan.runs.max(1) } else { 1 };
    let mut safety_runs = Vec::new();
    let mut zone_runs: Vec<Vec<ZoneMetrics>> = Vec::new();
    let mut pooled: Vec<(Vec<f64>, Vec<bool>)> = vec![(Vec::new(), Vec::new()); ETAS.len()];
    let mut pad_hits = Vec::new();
    let (mut zones_returned, mut zones_truly_safe) = (0usize, 0usize);
    let mut warnings: Vec<String> = Vec::new();
    for run in 0..runs {
        let output = runner
            .execute(batch.clone(), decode_ms, &options, &NoEvents)
            .await
            .map_err(|e| anyhow::anyhow!("batch {batch_name}, method {method}: the run failed: {e}"))?;
        // A degraded method is named in the runner's warnings ("method X needs ...; ran Y instead").
        let ran = output.result.method;
        for w in &output.result.warnings {
            if !warnings.contains(&w.message) {
                warnings.push(w.message.clone());
            }
        }
        if let Some(truth_label) = files.scene.pad_safe {
            pad_hits.push(if output.result.pad.safe == Some(truth_label) {
                1.0
            } else {
                0.0
            });
        }
        if run == 0 {
            let dir = plan.pred_dir(method, &batch_name);
            let artifacts = output.artifacts.clone();
            let result_json = serde_json::to_string_pretty(&output.result)?;
            blocking(move || -> anyhow::Result<()> {
                std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
                for a in &artifacts {
                    let path = dir.join(format!("{}.png", a.name));
                    std::fs::write(&path, &a.png).with_context(|| format!("cannot write {}", path.display()))?;
                }
                std::fs::write(dir.join("result.json"), result_json + "\n")
                    .with_context(|| format!("cannot write {}", dir.join("result.json").display()))?;
                Ok(())
            })
            .await??;
        }
        if let (Some(stated), Some(truth), 0) = (&options.camera, &true_camera, run) {
            pose = Some(PoseFigures::of_run(
                &output.result,
                stated,
                truth,
                (files.width, files.height),
            ));
        }
        // A zone's footprint is the ground disk where its pixel truly is, measured in the
        // run's metres (see `PoseFigures`).
        let run_altitude = options.camera.as_ref().map(|c| run_altitude_m(&output.result, c));
        for zone in &output.result.zones {
            let disk = match (&zone.ground, &camera, run_altitude) {
                (Some(g), Some(camera), Some(altitude)) => true_disk(camera, zone.cx, zone.cy, g.radius_m, altitude),
                _ => None,
            };
            let ratio = match (disk, &camera) {
                (Some((centre, radius)), Some(camera)) => ground_disk_safe_ratio(&truth, camera, centre, radius),
                _ => circle_safe_ratio(&truth, zone.cx, zone.cy, zone.r),
            };
            zones_returned += 1;
            zones_truly_safe += usize::from(ratio.is_some_and(|r| r >= ZONE_TRULY_SAFE));
        }
        let truth = truth.clone();
        let ratios_of_truth = true_ratios.clone();
        let name = batch_name.clone();
        let predicted: Mask = output.safety_map;
        let (safety, predicted_ratios) = blocking(move || -> anyhow::Result<(SafetyMapMetrics, Vec<f64>)> {
            if (predicted.width(), predicted.height()) != (truth.width(), truth.height()) {
                anyhow::bail!(
                    "batch {name}: the safety map is {}x{}, the ground truth {}x{}",
                    predicted.width(),
                    predicted.height(),
                    truth.width(),
                    truth.height()
                );
            }
            let ratios: Vec<f64> = score_lattice(&predicted, zone_radius)
                .into_iter()
                .map(|c| c.safe_ratio)
                .collect();
            if ratios.len() != ratios_of_truth.len() {
                anyhow::bail!("batch {name}: the lattice of the prediction and the ground truth differ");
            }
            Ok((SafetyMapMetrics::of_masks(&predicted, &truth), ratios))
        })
        .await??;
        safety_runs.push(safety);
        zone_runs.push(
            ETAS.iter()
                .map(|&eta| ZoneMetrics::of_ratios(&predicted_ratios, &true_ratios, eta))
                .collect(),
        );
        for (k, &eta) in ETAS.iter().enumerate() {
            pooled[k].0.extend_from_slice(&predicted_ratios);
            pooled[k].1.extend(safe_labels(&true_ratios, eta));
        }
        // A method degraded to a model-free one gives the same answer every time.
        if !is_stochastic(ran) {
            runs = run + 1;
            break;
        }
    }
    let zones = (0..ETAS.len())
        .map(|k| {
            let mean = |f: fn(&ZoneMetrics) -> Option<f64>| {
                super::metrics::mean_of_present(zone_runs.iter().map(|r| f(&r[k])))
            };
            [mean(|z| z.ap), mean(|z| z.roc_auc), mean(|z| z.mae)]
        })
        .collect();
    Ok(FrameEval {
        batch: batch_name,
        safety: SafetyMapMetrics::mean_of(&safety_runs),
        zones,
        pooled,
        pad_success: super::metrics::MeanStd::of(&pad_hits).map(|m| m.mean),
        zones_returned,
        zones_truly_safe,
        runs,
        warnings,
        pose,
    })
}

/// Evaluates every method on every batch, `jobs` batches at a time, with a
/// progress line on stderr. Outcomes come back in the order of `plan.methods`.
pub async fn evaluate(runner: &Runner, dataset: &Dataset, plan: &EvalPlan) -> anyhow::Result<Vec<MethodOutcome>> {
    let work: Vec<(usize, usize)> = (0..plan.methods.len())
        .flat_map(|m| (0..dataset.batches.len()).map(move |b| (m, b)))
        .collect();
    let total = work.len();
    let done = AtomicUsize::new(0);
    let started = Instant::now();
    // A progress line redrawn in place on a terminal; one line per tenth in a file or pipe.
    let terminal = std::io::stderr().is_terminal();
    if terminal {
        eprint!("evaluating: 0/{total} batch runs");
    }
    let results: Vec<anyhow::Result<(usize, usize, FrameEval)>> = stream::iter(work)
        .map(|(m, b)| {
            let done = &done;
            async move {
                let frame = evaluate_batch(runner, plan, &dataset.batches[b], plan.methods[m]).await?;
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                let line = format!(
                    "evaluating: {n}/{total} batch runs, {:.0} s, last {} with {}",
                    started.elapsed().as_secs_f64(),
                    frame.batch,
                    plan.methods[m]
                );
                if terminal {
                    eprint!("\r{line}   ");
                } else if n == total || n.is_multiple_of(total.div_ceil(10)) {
                    eprintln!("{line}");
                }
                Ok((m, b, frame))
            }
        })
        .buffer_unordered(plan.jobs.max(1))
        .collect()
        .await;
    if terminal {
        eprintln!();
    }
    let mut per_method: Vec<Vec<(usize, FrameEval)>> = vec![Vec::new(); plan.methods.len()];
    for r in results {
        let (m, b, frame) = r?;
        per_method[m].push((b, frame));
    }
    Ok(per_method
        .into_iter()
        .zip(&plan.methods)
        .map(|(mut frames, method)| {
            frames.sort_by_key(|(b, _)| *b);
            let frames: Vec<FrameEval> = frames.into_iter().map(|(_, f)| f).collect();
            let mut outcome = report::summarise(method.name(), &frames);
            outcome.summary.pose = plan.pose_error.map(|error| {
                let figures: Vec<&PoseFigures> = frames.iter().filter_map(|f| f.pose.as_ref()).collect();
                PoseSummary::of(error, &figures)
            });
            outcome
        })
        .collect())
}

/// Writes `metrics.json`, `report.md`, `roc.png` and `pr.png` into `out`.
pub fn write_outputs(out: &Path, outcomes: &[MethodOutcome], ctx: &ReportContext<'_>) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let write = |name: &str, bytes: &[u8]| -> anyhow::Result<()> {
        let path = out.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
    };
    write(
        "metrics.json",
        (report::metrics_json(outcomes, ctx.skipped)? + "\n").as_bytes(),
    )?;
    write("report.md", report::report_markdown(outcomes, ctx).as_bytes())?;
    for (kind, file) in [(CurveKind::Roc, "roc.png"), (CurveKind::PrecisionRecall, "pr.png")] {
        let panels: Vec<Panel> = ETAS
            .iter()
            .enumerate()
            .map(|(k, &eta)| Panel {
                title: format!("{} · η = {eta:.2}", if kind == CurveKind::Roc { "ROC" } else { "PR" }),
                curves: outcomes
                    .iter()
                    .map(|o| {
                        let (scores, labels) = &o.pooled[k];
                        let points = match kind {
                            CurveKind::Roc => super::metrics::roc_curve(scores, labels),
                            CurveKind::PrecisionRecall => super::metrics::pr_curve(scores, labels).map(|mut p| {
                                // Start at recall 0, as scikit-learn's curve does.
                                if let Some(&(_, first)) = p.first() {
                                    p.insert(0, (0.0, first));
                                }
                                p
                            }),
                        };
                        // The pooled figures of the same pairs (report.md's "pooled" columns).
                        let pooled = o.summary.pooled.get(&report::eta_key(eta));
                        let area = pooled.and_then(|p| match kind {
                            CurveKind::Roc => p.roc_auc,
                            CurveKind::PrecisionRecall => p.ap,
                        });
                        Curve {
                            method: o.summary.method.clone(),
                            points: points.unwrap_or_default(),
                            area,
                        }
                    })
                    .collect(),
            })
            .collect();
        let picture = plot::draw_curves(&panels, kind);
        let path = out.join(file);
        picture
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// `seesay eval` from its parsed flags.
pub async fn run(args: crate::config::EvalArgs) -> anyhow::Result<()> {
    let methods = parse_methods(&args.method)?;
    let options = load_options(args.options.as_deref()).context("--options")?;
    if args.runs == 0 {
        anyhow::bail!("--runs must be at least 1");
    }
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .max(1);
    let cpu = crate::runner::CpuPool::new(jobs);
    let backends = crate::backends::build(&args.backends, &cpu).context("cannot set up the backends")?;
    let mut described: Vec<String> = Vec::new();
    if let Some(d) = &backends.depth {
        described.push(format!("depth {}", d.describe()));
    }
    if let Some(d) = &backends.detector {
        described.push(format!("detector {}", d.describe()));
    }
    if let Some(v) = &backends.vlm {
        described.push(format!("VLM {}", v.describe()));
    }
    let backends_text = if described.is_empty() {
        "none (given depth maps only)".to_string()
    } else {
        described.join(", ")
    };
    // A method whose backends are missing is skipped and named, never run as another
    // method under its name (the report would hold one result twice).
    let (methods, skipped) = runnable_methods(methods, &options, &backends);
    for s in &skipped {
        eprintln!("skipping {}: {}", s.method, s.reason);
    }
    if methods.is_empty() {
        anyhow::bail!("none of the methods asked for can run with the configured backends");
    }
    let runner = Runner::new(backends, cpu, args.backends.pad_prompt.clone());
    if args.sessions {
        let outcomes = super::sessions::evaluate(&runner, &args.dataset, &methods, &options, jobs, &args.out).await?;
        for o in &outcomes {
            println!(
                "{}: zones truly safe {} (independent {}), zone switches {} (independent {}), {} of {} entries alerted in their batch, decision p50 {:.1} ms p99 {:.1} ms",
                o.method,
                o.session.truly_safe_rate.map_or("–".to_string(), |r| format!("{r:.3}")),
                o.independent.truly_safe_rate.map_or("–".to_string(), |r| format!("{r:.3}")),
                o.session.switches,
                o.independent.switches,
                o.entries_alerted,
                o.entries,
                o.decision_ms.p50,
                o.decision_ms.p99,
            );
        }
        println!(
            "wrote {}, {}",
            args.out.join("sessions.json").display(),
            args.out.join("report.md").display()
        );
        return Ok(());
    }
    let dataset_root = args.dataset.clone();
    let dataset = blocking(move || dataset::load(&dataset_root, jobs)).await??;
    let plan = EvalPlan {
        methods,
        runs: args.runs,
        jobs,
        options,
        out: args.out.clone(),
        pose_error: args.pose_error,
    };
    let outcomes = evaluate(&runner, &dataset, &plan).await?;
    let dataset_text = args.dataset.display().to_string();
    let ctx = ReportContext {
        dataset: &dataset_text,
        batches: dataset.batches.len(),
        runs_asked: plan.runs,
        zone_radius: plan.options.radius_px,
        backends: &backends_text,
        skipped: &skipped,
    };
    write_outputs(&args.out, &outcomes, &ctx)?;
    for o in &outcomes {
        let s = &o.summary;
        println!(
            "{}: IoU {:.3} ± {:.3}, AP@0.95 {}, pad success {}",
            s.method,
            s.safety_map.iou.mean,
            s.safety_map.iou.std,
            s.zones["0.95"].ap.map_or("–".to_string(), |m| format!("{:.3}", m.mean)),
            s.pad.success_rate.map_or("–".to_string(), |v| format!("{v:.3}"))
        );
        if let Some(p) = &s.pose {
            let found = |c: &Option<PoseCorrectionSummary>, unit: &str| match c {
                Some(c) => format!(
                    "found in {} (error mean {:.2}{unit}, max {:.2}{unit}, within 2 sd {})",
                    c.found,
                    c.error_mean,
                    c.error_max,
                    c.within_two_sd
                        .map_or("–".to_string(), |v| format!("{:.0}%", v * 100.0))
                ),
                None => "not found".to_string(),
            };
            println!(
                "  pose: {} weak fits, {} pose_uncertain of {} batches; {} zones {} from where they truly are (max {}); pitch {}; roll {}; altitude {}",
                p.weak_fits,
                p.pose_uncertain,
                p.batches,
                p.zones,
                p.zone_error_mean_m.map_or("–".to_string(), |v| format!("{v:.2} m")),
                p.zone_error_max_m.map_or("–".to_string(), |v| format!("{v:.2} m")),
                found(&p.pitch, "°"),
                found(&p.roll, "°"),
                found(&p.altitude_scale, ""),
            );
        }
        for w in &s.warnings {
            eprintln!("warning: {}: {w}", s.method);
        }
    }
    println!(
        "wrote {}, {}, {}, {}",
        args.out.join("metrics.json").display(),
        args.out.join("report.md").display(),
        args.out.join("roc.png").display(),
        args.out.join("pr.png").display()
    );
    Ok(())
}

/// The methods that can run as themselves with `backends`, and the others with the reason.
fn runnable_methods(
    methods: Vec<Method>,
    options: &RunOptions,
    backends: &crate::backends::Backends,
) -> (Vec<Method>, Vec<SkippedMethod>) {
    let mut skipped = Vec::new();
    let runnable = methods
        .into_iter()
        .filter(|&method| {
            let asked = RunOptions {
                method: Some(method),
                ..options.clone()
            };
            match Plan::resolve(&asked, backends, 1).1 {
                None => true,
                Some(fallback) => {
                    skipped.push(SkippedMethod {
                        method: method.to_string(),
                        reason: fallback.message,
                    });
                    false
                }
            }
        })
        .collect();
    (runnable, skipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_method_without_its_backends_is_skipped_with_the_reason() {
        let methods = vec![Method::Gradient, Method::DetectorGradient, Method::Seesay];
        let (runnable, skipped) = runnable_methods(methods, &RunOptions::default(), &Default::default());
        assert_eq!(runnable, vec![Method::Gradient]);
        assert_eq!(skipped.len(), 2);
        assert!(skipped[0].reason.contains("needs a detector"), "{:?}", skipped[0]);
    }

    #[test]
    fn only_the_model_free_methods_are_deterministic() {
        assert!(!is_stochastic(Method::Gradient) && !is_stochastic(Method::Geometry));
        assert!(Method::ALL.iter().filter(|m| is_stochastic(**m)).count() == Method::ALL.len() - 2);
    }

    #[test]
    fn method_names_parse_and_unknown_ones_list_the_known() {
        let m = parse_methods(&["gradient".into(), "detector+gradient".into(), "gradient".into()]).unwrap();
        assert_eq!(m, vec![Method::Gradient, Method::DetectorGradient]);
        let err = parse_methods(&["magic".into()]).unwrap_err().to_string();
        assert!(err.contains("magic") && err.contains("seesay"), "{err}");
    }

    #[test]
    fn options_are_validated() {
        assert_eq!(load_options(None).unwrap(), RunOptions::default());
        assert_eq!(load_options(Some(r#"{"radius_px": 20}"#)).unwrap().radius_px, 20.0);
        assert!(load_options(Some(r#"{"radiuss": 20}"#)).is_err());
    }
}
