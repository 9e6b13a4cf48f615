//! `seesay synth`: seeded, byte-for-byte reproducible labelled batches.

use std::path::Path;
use std::process::Command;

fn synth(out: &Path, seed: u64) {
    let status = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["synth", "--scenes", "3", "--size", "96x64", "--frames", "3", "--seed"])
        .arg(seed.to_string())
        .arg("--out")
        .arg(out)
        .status()
        .expect("the binary runs");
    assert!(status.success());
}

/// Every file under `dir`, relative path and bytes, in name order.
fn contents(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                files.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn the_same_seed_gives_byte_identical_files() {
    let tmp = tempfile::tempdir().unwrap();
    synth(&tmp.path().join("a"), 11);
    synth(&tmp.path().join("b"), 11);
    let (a, b) = (contents(&tmp.path().join("a")), contents(&tmp.path().join("b")));
    assert_eq!(
        a.len(),
        3 * (3 + 3 + 2),
        "3 frames, 3 depth maps, gt and scene.json per batch"
    );
    assert!(a == b, "same seed, different files");
}

#[test]
fn a_different_seed_gives_different_scenes() {
    let tmp = tempfile::tempdir().unwrap();
    synth(&tmp.path().join("a"), 11);
    synth(&tmp.path().join("b"), 12);
    let (a, b) = (contents(&tmp.path().join("a")), contents(&tmp.path().join("b")));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b));
    assert!(a.iter().zip(&b).any(|(x, y)| x.1 != y.1));
}

#[test]
fn generated_batches_follow_the_dataset_layout() {
    let tmp = tempfile::tempdir().unwrap();
    synth(tmp.path(), 3);
    let dataset = seesay::eval::dataset::load(tmp.path(), 2).expect("a valid dataset");
    assert_eq!(dataset.batches.len(), 3);
    for b in &dataset.batches {
        assert_eq!((b.width, b.height, b.frames.len(), b.depth.len()), (96, 64, 3, 3));
        assert!(b.scene.pad_safe.is_some());
        let [x, y, w, h] = b.scene.pad_bbox.expect("synth writes the pad box");
        assert!(x + w <= 96.0 && y + h <= 64.0 && w > 0.0 && h > 0.0);
        let depth = image::open(&b.depth[0]).unwrap();
        assert_eq!(depth.color(), image::ColorType::L16);
    }
}

#[test]
fn zero_frames_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args(["synth", "--scenes", "1", "--frames", "0", "--out"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--frames"));
}
