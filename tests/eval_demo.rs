//! `seesay demo`: one synthetic batch, run and explained.

use std::process::Command;

#[test]
fn the_demo_prints_verdict_zones_and_picture_paths() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["demo", "--seed", "3", "--detector", "none", "--out"])
        .arg(tmp.path())
        .output()
        .expect("the binary runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("pad: "), "{text}");
    assert!(text.contains("zones"), "{text}");
    let safety_map = tmp.path().join("pictures/safety_map.png");
    assert!(text.contains(&safety_map.display().to_string()), "{text}");
    assert!(safety_map.is_file());
    assert!(tmp.path().join("batch/frame_4.png").is_file());
    let result = tmp.path().join("result.json");
    assert!(text.contains(&format!("result: {}", result.display())), "{text}");
    assert!(result.is_file());
    // A second demo writes over the first, leaving nothing of it behind.
    std::fs::write(tmp.path().join("pictures/stale.png"), b"old").unwrap();
    let again = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["demo", "--seed", "3", "--detector", "none", "--out"])
        .arg(tmp.path())
        .output()
        .expect("the binary runs");
    assert!(again.status.success());
    assert!(!tmp.path().join("pictures/stale.png").exists());
}
