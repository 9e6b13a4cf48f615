//! YOLOX's raw output to boxes: one row per grid cell of the strides 8, 16
//! and 32 (row-major, stride 8 first), `x, y, w, h, objectness, classes…`
//! with objectness and class scores already through a sigmoid; then
//! class-wise non-maximum suppression.

use super::letterbox::Letterboxed;

/// The strides of the three heads, in the order of the output's rows.
pub const STRIDES: [u32; 3] = [8, 16, 32];
/// YOLOX's own IoU for non-maximum suppression.
pub const DEFAULT_NMS_IOU: f64 = 0.45;
/// The most candidates of one pass that go into suppression (the best-scoring): with a
/// threshold near 0 every cell of every class would, and suppression is quadratic.
pub const MAX_CANDIDATES: usize = 2000;

/// One box of one class, in frame pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub class: usize,
    /// Objectness × class score.
    pub score: f32,
    /// `[xmin, ymin, xmax, ymax]`.
    pub bbox: [f64; 4],
}

/// The output rows of an input of `input = (width, height)`: one per cell of each stride.
pub fn grid_rows(input: (u32, u32)) -> usize {
    STRIDES
        .iter()
        .map(|s| (input.0 / s) as usize * (input.1 / s) as usize)
        .sum()
}

/// The candidates of one pass: every row and wanted class whose score reaches
/// `threshold`, the box decoded as `cx = (x + gx)·s`, `w = e^w·s` (in `f64`) and brought
/// back to the frame through `boxed`; the best [`MAX_CANDIDATES`] when there are more
/// (ties: the earlier row, then the earlier wanted class).
pub fn candidates(
    output: &[f32],
    columns: usize,
    input: (u32, u32),
    wanted: &[usize],
    threshold: f32,
    boxed: &Letterboxed,
) -> Vec<Candidate> {
    let mut found = Vec::new();
    let mut row = 0;
    for stride in STRIDES {
        let (cols, rows) = (input.0 / stride, input.1 / stride);
        let s = stride as f64;
        for gy in 0..rows {
            for gx in 0..cols {
                let cell = &output[row * columns..(row + 1) * columns];
                row += 1;
                let objectness = cell[4];
                for &class in wanted {
                    let score = objectness * cell[5 + class];
                    if score < threshold {
                        continue;
                    }
                    let cx = (cell[0] as f64 + gx as f64) * s;
                    let cy = (cell[1] as f64 + gy as f64) * s;
                    let half_w = (cell[2] as f64).exp() * s / 2.0;
                    let half_h = (cell[3] as f64).exp() * s / 2.0;
                    let (x0, y0) = boxed.to_frame(cx - half_w, cy - half_h);
                    let (x1, y1) = boxed.to_frame(cx + half_w, cy + half_h);
                    found.push(Candidate {
                        class,
                        score,
                        bbox: [x0, y0, x1, y1],
                    });
                }
            }
        }
    }
    if found.len() > MAX_CANDIDATES {
        // A stable sort keeps the row order among equal scores.
        found.sort_by(|a, b| b.score.total_cmp(&a.score));
        found.truncate(MAX_CANDIDATES);
    }
    found
}

/// Intersection over union of two `[xmin, ymin, xmax, ymax]` boxes (areas as continuous
/// rectangles; 0 when both are empty).
pub fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f64; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Class-wise greedy non-maximum suppression: within each class, best score first
/// (ties: the earlier candidate), a box whose IoU with a kept box exceeds `max_iou` is
/// dropped. The kept boxes come out best score first (ties: the earlier candidate).
pub fn suppress(mut candidates: Vec<Candidate>, max_iou: f64) -> Vec<Candidate> {
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Candidate> = Vec::new();
    for candidate in candidates {
        let overlaps = kept
            .iter()
            .any(|k| k.class == candidate.class && iou(&k.bbox, &candidate.bbox) > max_iou);
        if !overlaps {
            kept.push(candidate);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::super::letterbox::Region;
    use super::*;

    fn identity() -> Letterboxed {
        Letterboxed {
            tensor: Vec::new(),
            scale: 1.0,
            region: Region {
                x: 0,
                y: 0,
                width: 64,
                height: 64,
            },
        }
    }

    #[test]
    fn a_416_input_has_the_3549_rows_of_the_shipped_model() {
        assert_eq!(grid_rows((416, 416)), 52 * 52 + 26 * 26 + 13 * 13);
        assert_eq!(grid_rows((416, 416)), 3549);
        assert_eq!(grid_rows((640, 480)), 80 * 60 + 40 * 30 + 20 * 15);
    }

    /// An output of a 64×64 input (84 rows) with 2 classes, all scores 0 but `set`.
    fn output(set: &[(usize, [f32; 7])]) -> Vec<f32> {
        let mut out = vec![0f32; grid_rows((64, 64)) * 7];
        for (row, values) in set {
            out[row * 7..row * 7 + 7].copy_from_slice(values);
        }
        out
    }

    #[test]
    fn cells_decode_by_their_stride_and_grid_position() {
        // Row 9 is stride 8, gx 1, gy 1; row 64 is the first of stride 16; row 80 of stride 32.
        let out = output(&[
            (9, [0.5, 0.25, 0.0, (2f32).ln(), 0.9, 0.0, 1.0]),
            (64 + 5, [0.0, 0.0, 0.0, 0.0, 0.5, 0.6, 0.0]),
            (80, [0.5, 0.5, 0.0, 0.0, 1.0, 0.3, 0.0]),
        ]);
        let found = candidates(&out, 7, (64, 64), &[0, 1], 0.25, &identity());
        assert_eq!(found.len(), 3);
        let first = &found[0];
        assert_eq!((first.class, first.score), (1, 0.9));
        // cx = (0.5 + 1)·8 = 12, cy = (0.25 + 1)·8 = 10, w = 8, h = 16.
        assert!(first
            .bbox
            .iter()
            .zip([8.0, 2.0, 16.0, 18.0])
            .all(|(a, b)| (a - b).abs() < 1e-5));
        // Stride 16, gx 1, gy 1: centre (16, 16), 16 × 16.
        assert_eq!(found[1].bbox, [8.0, 8.0, 24.0, 24.0]);
        assert_eq!((found[1].class, found[1].score), (0, 0.3));
        assert_eq!(found[2].bbox, [0.0, 0.0, 32.0, 32.0]);
    }

    #[test]
    fn only_wanted_classes_at_or_above_the_threshold_count() {
        let out = output(&[(0, [0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.49])]);
        let found = candidates(&out, 7, (64, 64), &[1], 0.245, &identity());
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].class, 1);
        assert!(candidates(&out, 7, (64, 64), &[0], 0.26, &identity()).is_empty());
        assert_eq!(candidates(&out, 7, (64, 64), &[0], 0.25, &identity()).len(), 1);
    }

    #[test]
    fn boxes_come_back_through_the_letterbox_scale_and_region() {
        let out = output(&[(0, [0.5, 0.5, 0.0, 0.0, 1.0, 1.0, 0.0])]);
        let boxed = Letterboxed {
            tensor: Vec::new(),
            scale: 0.5,
            region: Region {
                x: 100,
                y: 10,
                width: 128,
                height: 128,
            },
        };
        let found = candidates(&out, 7, (64, 64), &[0], 0.5, &boxed);
        // Input box [0, 0, 8, 8] → frame [100, 10, 116, 26].
        assert_eq!(found[0].bbox, [100.0, 10.0, 116.0, 26.0]);
    }

    #[test]
    fn too_many_candidates_keep_the_best_scoring() {
        let rows = grid_rows((416, 416));
        let mut out = vec![0f32; rows * 7];
        for row in 0..rows {
            out[row * 7 + 4] = 1.0;
            out[row * 7 + 5] = (row % 100) as f32 / 100.0;
            out[row * 7 + 6] = 0.5;
        }
        let boxed = Letterboxed {
            tensor: Vec::new(),
            scale: 1.0,
            region: Region {
                x: 0,
                y: 0,
                width: 416,
                height: 416,
            },
        };
        let found = candidates(&out, 7, (416, 416), &[0, 1], 0.0, &boxed);
        assert_eq!(found.len(), MAX_CANDIDATES);
        assert!(found.windows(2).all(|w| w[0].score >= w[1].score));
        assert_eq!(found[0].score, 0.99);
    }

    fn candidate(class: usize, score: f32, bbox: [f64; 4]) -> Candidate {
        Candidate { class, score, bbox }
    }

    #[test]
    fn iou_of_boxes() {
        assert_eq!(iou(&[0.0, 0.0, 2.0, 2.0], &[1.0, 0.0, 3.0, 2.0]), 2.0 / 6.0);
        assert_eq!(iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 2.0, 3.0, 3.0]), 0.0);
        assert_eq!(iou(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0]), 0.0);
        assert_eq!(iou(&[0.0, 0.0, 4.0, 4.0], &[0.0, 0.0, 4.0, 4.0]), 1.0);
    }

    #[test]
    fn suppression_is_class_wise_and_keeps_the_best() {
        let kept = suppress(
            vec![
                candidate(0, 0.5, [0.0, 0.0, 10.0, 10.0]),
                candidate(0, 0.9, [1.0, 0.0, 11.0, 10.0]),
                candidate(1, 0.7, [0.0, 0.0, 10.0, 10.0]),
                candidate(0, 0.6, [20.0, 0.0, 30.0, 10.0]),
            ],
            DEFAULT_NMS_IOU,
        );
        let scores: Vec<(usize, f32)> = kept.iter().map(|c| (c.class, c.score)).collect();
        assert_eq!(scores, [(0, 0.9), (1, 0.7), (0, 0.6)]);
    }

    #[test]
    fn suppression_needs_more_than_the_iou_limit() {
        // IoU exactly 1/3: kept at a limit of 1/3, dropped below it.
        let pair = || {
            vec![
                candidate(0, 0.9, [0.0, 0.0, 2.0, 2.0]),
                candidate(0, 0.8, [1.0, 0.0, 3.0, 2.0]),
            ]
        };
        assert_eq!(suppress(pair(), 1.0 / 3.0).len(), 2);
        assert_eq!(suppress(pair(), 0.3).len(), 1);
    }
}
