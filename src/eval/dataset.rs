//! A labelled evaluation set on disk, checked in full before any work.
//!
//! Layout: one folder per batch under the dataset folder (any name; taken in
//! name order; hidden folders and loose files are ignored), each holding
//!
//! - `frame_0.png` ... `frame_N.png`: RGB frames, oldest first; the last is
//!   the decision frame (1 to 16 frames, numbered without gaps);
//! - optional `depth_0.png` ... `depth_N.png`: one 8- or 16-bit grayscale
//!   depth map per frame (none or all);
//! - `gt_unsafe.png`: the decision frame's ground truth, `>= 128` = unsafe;
//! - optional `scene.json`: `{"pad_safe": bool, "pad_bbox": [x, y, w, h]}`,
//!   either key optional, other keys ignored.
//!
//! Every image is decoded once while checking, so a malformed file stops the
//! evaluation before the first run, with the batch and the file named.

use crate::pipeline::camera::Camera;
use crate::pipeline::options::DepthConvention;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use bytes::Bytes;
use image::{ColorType, DynamicImage};
use serde::Deserialize;
use thiserror::Error;

use crate::pipeline::decode::{EncodedBatch, MAX_FRAMES};
use crate::pipeline::Mask;

/// What is wrong with a dataset, naming the batch and file.
#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("dataset folder {path}: {problem}")]
    Folder { path: PathBuf, problem: String },
    #[error("batch {batch}: {file}: {problem}")]
    Batch {
        batch: String,
        file: String,
        problem: String,
    },
}

/// What `scene.json` says about a batch.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
pub struct SceneInfo {
    /// Whether the pad is truly safe at the decision frame.
    #[serde(default)]
    pub pad_safe: Option<bool>,
    /// The pad's box `[x, y, w, h]` in pixels of the decision frame.
    #[serde(default)]
    pub pad_bbox: Option<[f64; 4]>,
    /// The camera and pose of the batch (the run option `camera`).
    #[serde(default)]
    pub camera: Option<Camera>,
    /// How the batch's depth maps are read (the run option `depth_convention`).
    #[serde(default)]
    pub depth_convention: Option<DepthConvention>,
    /// The boxes `[x, y, w, h]` of the people in view in the decision frame.
    #[serde(default)]
    pub people: Vec<[f64; 4]>,
}

/// One batch's files, checked.
#[derive(Debug, Clone)]
pub struct BatchFiles {
    /// The folder's name.
    pub name: String,
    pub dir: PathBuf,
    pub frames: Vec<PathBuf>,
    /// Empty, or one per frame.
    pub depth: Vec<PathBuf>,
    pub gt_unsafe: PathBuf,
    pub scene: SceneInfo,
    pub width: usize,
    pub height: usize,
}

/// A checked dataset: its batches in name order.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub batches: Vec<BatchFiles>,
}

fn batch_error(batch: &str, file: &str, problem: impl Into<String>) -> DatasetError {
    DatasetError::Batch {
        batch: batch.to_string(),
        file: file.to_string(),
        problem: problem.into(),
    }
}

/// `frame_12.png` -> 12 for prefix `frame_` and extension `.png`.
fn numbered(name: &str, prefix: &str, extension: &str) -> Option<usize> {
    let digits = name.strip_prefix(prefix)?.strip_suffix(extension)?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || (digits.len() > 1 && digits.starts_with('0'))
    {
        return None;
    }
    digits.parse().ok()
}

fn open_image(batch: &str, dir: &Path, file: &str) -> Result<DynamicImage, DatasetError> {
    let path = dir.join(file);
    let reader = image::ImageReader::open(&path)
        .map_err(|e| batch_error(batch, file, format!("cannot be read: {e}")))?
        .with_guessed_format()
        .map_err(|e| batch_error(batch, file, format!("cannot be read: {e}")))?;
    reader
        .decode()
        .map_err(|e| batch_error(batch, file, format!("is not a decodable image: {e}")))
}

/// A binary mask from a decoded picture: set where the gray value is `>= 128`.
fn mask_of(image: &DynamicImage) -> Mask {
    let gray = image.to_luma8();
    let (w, h) = gray.dimensions();
    Mask::from_vec(
        w as usize,
        h as usize,
        gray.into_raw().into_iter().map(|v| u8::from(v >= 128)).collect(),
    )
}

impl BatchFiles {
    /// The batch's encoded images, as the runner takes them.
    pub fn encoded(&self) -> Result<EncodedBatch, DatasetError> {
        let read = |path: &PathBuf| -> Result<Bytes, DatasetError> {
            std::fs::read(path).map(Bytes::from).map_err(|e| {
                let file = path
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_default();
                batch_error(&self.name, &file, format!("cannot be read: {e}"))
            })
        };
        Ok(EncodedBatch {
            frames: self.frames.iter().map(read).collect::<Result<_, _>>()?,
            depth: self.depth.iter().map(read).collect::<Result<_, _>>()?,
            hazard_mask: None,
        })
    }

    /// The ground-truth unsafe mask of the decision frame.
    pub fn ground_truth(&self) -> Result<Mask, DatasetError> {
        Ok(mask_of(&open_image(&self.name, &self.dir, "gt_unsafe.png")?))
    }
}

/// Checks one batch folder fully: names, counts, decodability, sizes, scene.json.
pub fn check_batch(name: &str, dir: &Path) -> Result<BatchFiles, DatasetError> {
    let entries = std::fs::read_dir(dir).map_err(|e| batch_error(name, ".", format!("cannot be listed: {e}")))?;
    let mut frame_ids = Vec::new();
    let mut frame_files = std::collections::BTreeMap::new();
    let mut depth_ids = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| batch_error(name, ".", format!("cannot be listed: {e}")))?;
        let file = entry.file_name().to_string_lossy().into_owned();
        // Frames in PNG or JPEG (as drone cameras send them).
        let frame = [".png", ".jpg", ".jpeg"]
            .iter()
            .find_map(|ext| numbered(&file, "frame_", ext));
        if let Some(i) = frame {
            if let Some(other) = frame_files.insert(i, file.clone()) {
                return Err(batch_error(name, &file, format!("is frame {i} again ({other} is too)")));
            }
            frame_ids.push(i);
        } else if let Some(i) = numbered(&file, "depth_", ".png") {
            depth_ids.push(i);
        }
    }
    frame_ids.sort_unstable();
    depth_ids.sort_unstable();
    if frame_ids.is_empty() {
        return Err(batch_error(
            name,
            "frame_0.png",
            "is missing (a batch needs at least one frame)",
        ));
    }
    if frame_ids.len() > MAX_FRAMES {
        return Err(batch_error(
            name,
            &format!("frame_{}.png", frame_ids[MAX_FRAMES]),
            format!("is one frame too many: a batch holds at most {MAX_FRAMES}"),
        ));
    }
    if let Some(gap) = (0..frame_ids.len()).find(|&i| frame_ids[i] != i) {
        return Err(batch_error(
            name,
            &format!("frame_{gap}.png"),
            format!("is missing, but frame_{}.png exists", frame_ids[gap]),
        ));
    }
    if !depth_ids.is_empty() && depth_ids != frame_ids {
        let missing = (0..frame_ids.len()).find(|i| !depth_ids.contains(i));
        let file = match missing {
            Some(i) => format!("depth_{i}.png"),
            None => format!("depth_{}.png", depth_ids[depth_ids.len() - 1]),
        };
        return Err(batch_error(
            name,
            &file,
            format!(
                "depth maps must be none or one per frame: {} frames, {} depth maps",
                frame_ids.len(),
                depth_ids.len()
            ),
        ));
    }
    let mut size: Option<(u32, u32, String)> = None;
    let mut check_size = |file: &str, image: &DynamicImage| -> Result<(), DatasetError> {
        let (w, h) = (image.width(), image.height());
        match &size {
            None => size = Some((w, h, file.to_string())),
            Some((ew, eh, first)) if (*ew, *eh) != (w, h) => {
                return Err(batch_error(
                    name,
                    file,
                    format!("is {w}x{h}, but {first} is {ew}x{eh}; all images of a batch must have one size"),
                ))
            }
            Some(_) => {}
        }
        Ok(())
    };
    let mut frames = Vec::new();
    for i in 0..frame_ids.len() {
        let file = frame_files[&i].clone();
        check_size(&file, &open_image(name, dir, &file)?)?;
        frames.push(dir.join(file));
    }
    let mut depth = Vec::new();
    for i in 0..depth_ids.len() {
        let file = format!("depth_{i}.png");
        let image = open_image(name, dir, &file)?;
        if !matches!(image.color(), ColorType::L8 | ColorType::L16) {
            return Err(batch_error(
                name,
                &file,
                format!("must be an 8- or 16-bit grayscale PNG, but it is {:?}", image.color()),
            ));
        }
        check_size(&file, &image)?;
        depth.push(dir.join(file));
    }
    let gt_path = dir.join("gt_unsafe.png");
    if !gt_path.is_file() {
        return Err(batch_error(name, "gt_unsafe.png", "is missing"));
    }
    check_size("gt_unsafe.png", &open_image(name, dir, "gt_unsafe.png")?)?;
    let (width, height, _) = size.expect("at least one frame was checked");
    let scene_path = dir.join("scene.json");
    let scene = if scene_path.exists() {
        let text = std::fs::read_to_string(&scene_path)
            .map_err(|e| batch_error(name, "scene.json", format!("cannot be read: {e}")))?;
        let scene: SceneInfo = serde_json::from_str(&text).map_err(|e| {
            batch_error(
                name,
                "scene.json",
                format!("is not {{\"pad_safe\": bool, \"pad_bbox\": [x, y, w, h]}}: {e}"),
            )
        })?;
        if let Some(problem) = scene.camera.as_ref().and_then(|c| c.check().err()) {
            return Err(batch_error(name, "scene.json", problem));
        }
        if let Some([x, y, w, h]) = scene.pad_bbox {
            let fits = [x, y, w, h].iter().all(|v| v.is_finite())
                && x >= 0.0
                && y >= 0.0
                && w > 0.0
                && h > 0.0
                && x + w <= width as f64
                && y + h <= height as f64;
            if !fits {
                return Err(batch_error(
                    name,
                    "scene.json",
                    format!(
                        "pad_bbox {:?} is not a box inside the {width}x{height} frame",
                        [x, y, w, h]
                    ),
                ));
            }
        }
        scene
    } else {
        SceneInfo::default()
    };
    Ok(BatchFiles {
        name: name.to_string(),
        dir: dir.to_path_buf(),
        frames,
        depth,
        gt_unsafe: gt_path,
        scene,
        width: width as usize,
        height: height as usize,
    })
}

/// Lists and checks every batch of a dataset, `threads` at a time. The first
/// problem in name order is the error.
pub fn load(root: &Path, threads: usize) -> Result<Dataset, DatasetError> {
    let folder_error = |problem: String| DatasetError::Folder {
        path: root.to_path_buf(),
        problem,
    };
    let entries = std::fs::read_dir(root).map_err(|e| folder_error(format!("cannot be listed: {e}")))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| folder_error(format!("cannot be listed: {e}")))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with('.') && entry.path().is_dir() {
            names.push(name);
        }
    }
    names.sort();
    if names.is_empty() {
        return Err(folder_error("holds no batch folders".to_string()));
    }
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<BatchFiles, DatasetError>>>> =
        Mutex::new((0..names.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, names.len()) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(name) = names.get(i) else { break };
                let checked = check_batch(name, &root.join(name));
                results.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(checked);
            });
        }
    });
    let batches = results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every batch was checked"))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Dataset {
        root: root.to_path_buf(),
        batches,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_files_parse_without_leading_zeros() {
        assert_eq!(numbered("frame_0.png", "frame_", ".png"), Some(0));
        assert_eq!(numbered("frame_12.png", "frame_", ".png"), Some(12));
        assert_eq!(numbered("frame_01.png", "frame_", ".png"), None);
        assert_eq!(numbered("frame_.png", "frame_", ".png"), None);
        assert_eq!(numbered("frame_1.jpg", "frame_", ".png"), None);
        assert_eq!(numbered("frame_1.jpg", "frame_", ".jpg"), Some(1));
        assert_eq!(numbered("depth_3.png", "frame_", ".png"), None);
    }

    #[test]
    fn masks_are_set_from_gray_128() {
        let img = image::GrayImage::from_raw(3, 1, vec![0, 127, 128]).unwrap();
        assert_eq!(mask_of(&DynamicImage::ImageLuma8(img)).data(), vec![0, 0, 1]);
    }
}
