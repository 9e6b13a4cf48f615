//! The evaluation set's layout is checked in full before any work, and each
//! problem names the batch and the file.

use std::path::Path;

use seesay::config::FrameFormat;
use seesay::eval::dataset::load;
use seesay::eval::synth::{generate_batch, write_batch};
use seesay::pipeline::options::DepthConvention;

fn make_set(root: &Path, batches: usize) {
    make_set_of(root, batches, FrameFormat::Png);
}

fn make_set_of(root: &Path, batches: usize, format: FrameFormat) {
    for i in 0..batches {
        write_batch(
            &generate_batch(9, i, 64, 48, 2, DepthConvention::LargerIsNearer),
            &root.join(format!("b{i}")),
            format,
        )
        .unwrap();
    }
}

fn error_of(root: &Path) -> String {
    load(root, 2).expect_err("the dataset should be refused").to_string()
}

#[test]
fn jpeg_frames_load_as_drone_cameras_send_them() {
    let tmp = tempfile::tempdir().unwrap();
    make_set_of(tmp.path(), 1, FrameFormat::Jpeg);
    let d = load(tmp.path(), 2).unwrap();
    let frames = &d.batches[0].frames;
    assert!(
        frames.iter().all(|f| f.extension().is_some_and(|e| e == "jpg")),
        "{frames:?}"
    );
    assert_eq!(frames.len(), 2);
    std::fs::copy(&frames[0], tmp.path().join("b0/frame_0.png")).unwrap();
    assert!(
        error_of(tmp.path()).contains("is frame 0 again"),
        "{}",
        error_of(tmp.path())
    );
}

#[test]
fn a_good_set_loads_in_name_order() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 3);
    std::fs::write(tmp.path().join("README.txt"), "loose files are ignored").unwrap();
    let d = load(tmp.path(), 2).unwrap();
    let names: Vec<&str> = d.batches.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(names, ["b0", "b1", "b2"]);
}

#[test]
fn a_missing_ground_truth_names_batch_and_file() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 2);
    std::fs::remove_file(tmp.path().join("b1/gt_unsafe.png")).unwrap();
    let e = error_of(tmp.path());
    assert!(
        e.contains("b1") && e.contains("gt_unsafe.png") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn a_gap_in_the_frames_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::rename(tmp.path().join("b0/frame_1.png"), tmp.path().join("b0/frame_2.png")).unwrap();
    std::fs::rename(tmp.path().join("b0/depth_1.png"), tmp.path().join("b0/depth_2.png")).unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("b0") && e.contains("frame_1.png"), "{e}");
}

#[test]
fn depth_maps_must_be_none_or_one_per_frame() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::remove_file(tmp.path().join("b0/depth_1.png")).unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("depth_1.png") && e.contains("one per frame"), "{e}");
}

#[test]
fn a_colour_depth_map_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::copy(tmp.path().join("b0/frame_0.png"), tmp.path().join("b0/depth_0.png")).unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("depth_0.png") && e.contains("grayscale"), "{e}");
}

#[test]
fn a_ground_truth_of_another_size_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    image::GrayImage::new(10, 10)
        .save(tmp.path().join("b0/gt_unsafe.png"))
        .unwrap();
    let e = error_of(tmp.path());
    assert!(
        e.contains("gt_unsafe.png") && e.contains("10x10") && e.contains("64x48"),
        "{e}"
    );
}

#[test]
fn a_corrupt_frame_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::write(tmp.path().join("b0/frame_1.png"), b"\x89PNG broken").unwrap();
    let e = error_of(tmp.path());
    assert!(
        e.contains("b0") && e.contains("frame_1.png") && e.contains("decodable"),
        "{e}"
    );
}

#[test]
fn a_malformed_scene_file_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::write(tmp.path().join("b0/scene.json"), r#"{"pad_safe": "yes"}"#).unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("b0") && e.contains("scene.json"), "{e}");
}

#[test]
fn a_pad_box_outside_the_frame_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::write(
        tmp.path().join("b0/scene.json"),
        r#"{"pad_safe": true, "pad_bbox": [60, 0, 10, 10]}"#,
    )
    .unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("pad_bbox") && e.contains("64x48"), "{e}");
}

#[test]
fn a_batch_without_frames_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    make_set(tmp.path(), 1);
    std::fs::create_dir(tmp.path().join("b9")).unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("b9") && e.contains("frame_0.png"), "{e}");
}

#[test]
fn an_empty_dataset_folder_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let e = error_of(tmp.path());
    assert!(e.contains("no batch folders"), "{e}");
}
