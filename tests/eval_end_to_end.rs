//! `seesay eval` on a small generated set: every output file, sane figures.

use std::path::Path;
use std::process::Command;

fn seesay(args: &[&str], paths: &[(&str, &Path)]) -> std::process::Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_seesay"));
    cmd.args(args).env("SEESAY_DETECTOR", "none");
    for (flag, path) in paths {
        cmd.arg(flag).arg(path);
    }
    cmd.output().expect("the binary runs")
}

fn in_unit_interval(v: &serde_json::Value, what: &str) {
    let x = v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!((0.0..=1.0).contains(&x), "{what} = {x}");
}

#[test]
fn gradient_eval_writes_every_output_with_figures_in_range() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let out = tmp.path().join("out");
    let synth = seesay(
        &["synth", "--scenes", "3", "--size", "160x96", "--seed", "4"],
        &[("--out", &data)],
    );
    assert!(synth.status.success(), "{}", String::from_utf8_lossy(&synth.stderr));
    // r = 20 px so that the 160x96 frames hold a lattice of drop-zone circles.
    let eval = seesay(
        &[
            "eval",
            "--method",
            "gradient",
            "--runs",
            "3",
            "--jobs",
            "2",
            "--options",
            r#"{"radius_px": 20}"#,
        ],
        &[("--dataset", &data), ("--out", &out)],
    );
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));

    for file in ["metrics.json", "report.md", "roc.png", "pr.png"] {
        assert!(out.join(file).is_file(), "{file} is missing");
    }
    for batch in ["scene_000", "scene_001", "scene_002"] {
        let map = image::open(out.join("pred").join(batch).join("safety_map.png")).unwrap();
        assert_eq!((map.width(), map.height()), (160, 96));
        assert!(out.join("pred").join(batch).join("result.json").is_file());
    }
    let roc = image::open(out.join("roc.png")).unwrap();
    assert!(roc.width() > 500 && roc.height() > 400);

    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["method"], "gradient");
    assert_eq!(m["frames"], 3);
    assert_eq!(m["runs"], 1, "gradient is deterministic: one run whatever --runs says");
    for key in [
        "iou",
        "dice",
        "precision",
        "recall",
        "specificity",
        "accuracy",
        "balanced_accuracy",
    ] {
        in_unit_interval(&m["safety_map"][key]["mean"], key);
        in_unit_interval(&m["safety_map"][key]["std"], key);
    }
    for eta in ["0.95", "0.90", "0.85", "0.80"] {
        let z = &m["zones"][eta];
        in_unit_interval(&z["mae"]["mean"], "mae");
        let skipped = z["skipped"].as_u64().unwrap();
        assert!(skipped <= 3);
        if skipped < 3 {
            in_unit_interval(&z["ap"]["mean"], "ap");
            in_unit_interval(&z["roc_auc"]["mean"], "roc_auc");
        }
        assert!(m["pooled"][eta].get("ap").is_some());
    }
    assert_eq!(m["pad"]["frames"], 3);
    in_unit_interval(&m["pad"]["success_rate"], "pad success rate");

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("Table 2") && report.contains("Table 3"));
    assert!(report.contains("| gradient |"));
    assert!(report.contains("paper (reference)"));
}

#[test]
fn a_method_that_cannot_run_is_skipped_and_named_never_relabelled() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let out = tmp.path().join("out");
    assert!(seesay(
        &["synth", "--scenes", "2", "--size", "96x64", "--frames", "2"],
        &[("--out", &data)]
    )
    .status
    .success());
    let eval = seesay(
        &[
            "eval",
            "--method",
            "gradient,seesay",
            "--runs",
            "4",
            "--options",
            r#"{"radius_px": 12}"#,
        ],
        &[("--dataset", &data), ("--out", &out)],
    );
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["gradient"]["method"], "gradient");
    // No detector or VLM is configured here: seesay cannot run as itself, so it is skipped
    // and named, never reported as gradient under another name.
    assert!(m.get("seesay").is_none(), "{m}");
    let why = m["skipped"]["seesay"].as_str().expect("seesay is listed as skipped");
    assert!(why.contains("needs a detector"), "{why}");
    assert!(String::from_utf8_lossy(&eval.stderr).contains("skipping seesay"));
    assert!(!out.join("pred/seesay").exists());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("**seesay was not run**"), "{report}");
    assert!(report.contains("## Warnings"));
}

#[test]
fn an_unknown_method_is_refused_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let eval = seesay(
        &["eval", "--method", "magic"],
        &[("--dataset", tmp.path()), ("--out", &tmp.path().join("out"))],
    );
    assert!(!eval.status.success());
    assert!(String::from_utf8_lossy(&eval.stderr).contains("unknown method"));
    assert!(!tmp.path().join("out").exists());
}
