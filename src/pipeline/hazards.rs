//! Semantic hazards (docs/method.md, step 3): detections merged into `B_det`.

use super::Mask;

/// θ_d: a merged detection map is unsafe where it is at least this.
pub const DETECTION_THRESHOLD: f32 = 0.5;

/// One object found by a detector, in pixels of the decision frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// The prompt it answers, lower-cased and trimmed.
    pub label: String,
    pub score: f32,
    /// `[xmin, ymin, xmax, ymax]` in pixels.
    pub bbox: [f64; 4],
    /// Its pixels (1 = object), same size as the frame; the box counts when absent.
    pub mask: Option<Mask>,
}

/// Merges detections pixel-wise by max and binarises at θ_d: `B_det` (1 = unsafe).
///
/// Each detection is binary (1 inside its mask, or its box when it has no
/// mask), so the max followed by `>= θ_d` is the union. A mask of another
/// size than the frame is not trusted: its box is used instead. Boxes are
/// rounded to whole pixels, ordered and clipped to the frame; a box with a
/// coordinate that is not finite marks nothing.
pub fn detector_mask(detections: &[Detection], width: usize, height: usize) -> Mask {
    let mut merged = Mask::empty(width, height);
    for detection in detections {
        match &detection.mask {
            Some(mask) if mask.width() == width && mask.height() == height => {
                for (m, &v) in merged.data_mut().iter_mut().zip(mask.data()) {
                    *m |= (v != 0) as u8;
                }
            }
            _ => fill_box(&mut merged, detection.bbox),
        }
    }
    merged
}

fn fill_box(mask: &mut Mask, [x0, y0, x1, y1]: [f64; 4]) {
    if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
        return;
    }
    let clip = |v: f64, max: usize| v.round().clamp(0.0, max as f64) as usize;
    let (xa, xb) = (clip(x0.min(x1), mask.width()), clip(x0.max(x1), mask.width()));
    let (ya, yb) = (clip(y0.min(y1), mask.height()), clip(y0.max(y1), mask.height()));
    for y in ya..yb {
        let w = mask.width();
        mask.data_mut()[y * w + xa..y * w + xb].fill(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn boxed(bbox: [f64; 4]) -> Detection {
        Detection {
            label: "person".into(),
            score: 0.9,
            bbox,
            mask: None,
        }
    }

    #[test]
    fn a_box_without_mask_fills_its_pixels() {
        let m = detector_mask(&[boxed([1.0, 1.0, 3.0, 2.0])], 4, 3);
        assert_eq!(m.data(), vec![0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn masks_are_merged_by_union() {
        let a = Mask::from_vec(2, 2, vec![1, 0, 0, 0]);
        let b = Mask::from_vec(2, 2, vec![0, 0, 0, 1]);
        let dets: Vec<Detection> = [a, b]
            .into_iter()
            .map(|m| Detection {
                mask: Some(m),
                ..boxed([0.0, 0.0, 0.0, 0.0])
            })
            .collect();
        assert_eq!(detector_mask(&dets, 2, 2).data(), vec![1, 0, 0, 1]);
    }

    #[test]
    fn a_mask_of_the_wrong_size_falls_back_to_its_box() {
        let det = Detection {
            mask: Some(Mask::full(5, 5)),
            ..boxed([0.0, 0.0, 1.0, 1.0])
        };
        assert_eq!(detector_mask(&[det], 2, 2).data(), vec![1, 0, 0, 0]);
    }

    #[test]
    fn boxes_outside_inverted_or_not_finite_never_panic() {
        let dets = [
            boxed([-50.0, -50.0, 1e9, 1e9]),
            boxed([3.0, 3.0, 1.0, 1.0]),
            boxed([f64::NAN, 0.0, 2.0, 2.0]),
        ];
        let m = detector_mask(&dets, 4, 4);
        assert_eq!(m.count(), 16);
        let m = detector_mask(&dets[1..], 4, 4);
        assert_eq!(m.count(), 4);
    }

    proptest! {
        #[test]
        fn more_detections_never_make_a_pixel_safe(
            boxes in proptest::collection::vec((0.0..20.0f64, 0.0..20.0f64, 0.0..20.0f64, 0.0..20.0f64), 0..6),
            extra in (0.0..20.0f64, 0.0..20.0f64, 0.0..20.0f64, 0.0..20.0f64),
        ) {
            let mut dets: Vec<Detection> = boxes.iter().map(|&(a, b, c, d)| boxed([a, b, c, d])).collect();
            let before = detector_mask(&dets, 16, 12);
            dets.push(boxed([extra.0, extra.1, extra.2, extra.3]));
            let after = detector_mask(&dets, 16, 12);
            prop_assert!(before.data().iter().zip(after.data()).all(|(&b, &a)| a >= b));
        }
    }
}
