//! The paper's metrics (docs/method.md, "Metrics" and "Exact conventions"), as
//! pure functions over masks and score lists.
//!
//! Safety map: "positive" = unsafe. The 0/0 rule of docs/method.md is applied per
//! metric to the class that metric counts:
//! - IoU and Dice count positives: 0/0 (no unsafe pixel in either mask) is 1.0.
//! - precision `TP/(TP+FP)` is 0/0 when nothing is predicted unsafe: 1.0 if the
//!   ground truth has no unsafe pixel either, else 0.0.
//! - recall `TP/(TP+FN)` is 0/0 when nothing is truly unsafe: 1.0 if nothing is
//!   predicted unsafe either, else 0.0.
//! - specificity `TN/(TN+FP)` counts negatives: 0/0 when nothing is truly safe,
//!   1.0 if nothing is predicted safe either, else 0.0.
//! - accuracy is never 0/0 on a non-empty frame; balanced accuracy is the mean
//!   of recall and specificity after the rule.
//!
//! Drop zones: "positive" = safe (`s >= η`), score = predicted safe ratio `ŝ`.
//! AP and ROC-AUC follow scikit-learn's `average_precision_score` and
//! `roc_auc_score` exactly (ties grouped); a list whose labels are all one
//! class has neither.

use serde::Serialize;

use crate::pipeline::Mask;

/// The safe-ratio thresholds η of the paper's Table 3.
pub const ETAS: [f64; 4] = [0.95, 0.90, 0.85, 0.80];

/// Pixel counts of a predicted unsafe mask against the true one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Confusion {
    pub tp: u64,
    pub fp: u64,
    pub fn_: u64,
    pub tn: u64,
}

impl Confusion {
    /// Counts pixels; both masks must have one size (1 = unsafe).
    pub fn of_masks(predicted_unsafe: &Mask, true_unsafe: &Mask) -> Confusion {
        debug_assert_eq!(
            (predicted_unsafe.width(), predicted_unsafe.height()),
            (true_unsafe.width(), true_unsafe.height())
        );
        let mut c = Confusion::default();
        for (&p, &t) in predicted_unsafe.data().iter().zip(true_unsafe.data()) {
            match (p != 0, t != 0) {
                (true, true) => c.tp += 1,
                (true, false) => c.fp += 1,
                (false, true) => c.fn_ += 1,
                (false, false) => c.tn += 1,
            }
        }
        c
    }
}

/// `num / den`, or the 0/0 rule: 1.0 when both masks lack the class counted, else 0.0.
fn ratio_or_rule(num: u64, den: u64, both_lack_class: bool) -> f64 {
    if den == 0 {
        if both_lack_class {
            1.0
        } else {
            0.0
        }
    } else {
        num as f64 / den as f64
    }
}

/// The seven safety-map metrics of one decision frame (Table 2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SafetyMapMetrics {
    pub iou: f64,
    pub dice: f64,
    pub precision: f64,
    pub recall: f64,
    pub specificity: f64,
    pub accuracy: f64,
    pub balanced_accuracy: f64,
}

impl SafetyMapMetrics {
    /// The metric names in Table 2's order, as written in `metrics.json`.
    pub const NAMES: [&'static str; 7] = [
        "iou",
        "dice",
        "precision",
        "recall",
        "specificity",
        "accuracy",
        "balanced_accuracy",
    ];

    pub fn from_confusion(c: Confusion) -> Self {
        let Confusion { tp, fp, fn_, tn } = c;
        let pred_pos = tp + fp;
        let true_pos = tp + fn_;
        let pred_neg = tn + fn_;
        let true_neg = tn + fp;
        let no_positives = pred_pos == 0 && true_pos == 0;
        let no_negatives = pred_neg == 0 && true_neg == 0;
        let recall = ratio_or_rule(tp, true_pos, no_positives);
        let specificity = ratio_or_rule(tn, true_neg, no_negatives);
        let total = tp + fp + fn_ + tn;
        Self {
            iou: ratio_or_rule(tp, tp + fp + fn_, no_positives),
            dice: ratio_or_rule(2 * tp, 2 * tp + fp + fn_, no_positives),
            precision: ratio_or_rule(tp, pred_pos, no_positives),
            recall,
            specificity,
            // An empty frame has nothing wrong in it.
            accuracy: ratio_or_rule(tp + tn, total, true),
            balanced_accuracy: (recall + specificity) / 2.0,
        }
    }

    /// The metrics of a predicted unsafe mask against the ground truth.
    pub fn of_masks(predicted_unsafe: &Mask, true_unsafe: &Mask) -> Self {
        Self::from_confusion(Confusion::of_masks(predicted_unsafe, true_unsafe))
    }

    /// The values in [`Self::NAMES`] order.
    pub fn values(&self) -> [f64; 7] {
        [
            self.iou,
            self.dice,
            self.precision,
            self.recall,
            self.specificity,
            self.accuracy,
            self.balanced_accuracy,
        ]
    }

    /// The element-wise mean of several runs' metrics of one frame.
    pub fn mean_of(runs: &[SafetyMapMetrics]) -> SafetyMapMetrics {
        let n = runs.len().max(1) as f64;
        let mut sum = [0.0; 7];
        for m in runs {
            for (s, v) in sum.iter_mut().zip(m.values()) {
                *s += v;
            }
        }
        let [iou, dice, precision, recall, specificity, accuracy, balanced_accuracy] = sum.map(|s| s / n);
        SafetyMapMetrics {
            iou,
            dice,
            precision,
            recall,
            specificity,
            accuracy,
            balanced_accuracy,
        }
    }
}

/// Scores grouped by distinct value, highest first: `(positives, negatives)` per group.
fn grouped_by_score_descending(scores: &[f64], labels: &[bool]) -> Vec<(u64, u64)> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut groups: Vec<(u64, u64)> = Vec::new();
    let mut last: Option<f64> = None;
    for i in order {
        if last != Some(scores[i]) {
            groups.push((0, 0));
            last = Some(scores[i]);
        }
        let g = groups.last_mut().expect("a group was just pushed");
        if labels[i] {
            g.0 += 1;
        } else {
            g.1 += 1;
        }
    }
    groups
}

/// Whether labels hold both classes (AP and ROC-AUC are defined only then).
pub fn has_both_classes(labels: &[bool]) -> bool {
    labels.iter().any(|&l| l) && labels.iter().any(|&l| !l)
}

/// Average precision as scikit-learn's `average_precision_score`:
/// `Σ (R_n − R_{n−1}) P_n` over distinct score thresholds from the highest
/// down, tied scores forming one threshold. `None` without both classes.
pub fn average_precision(scores: &[f64], labels: &[bool]) -> Option<f64> {
    if scores.len() != labels.len() || !has_both_classes(labels) {
        return None;
    }
    let positives = labels.iter().filter(|&&l| l).count() as f64;
    let (mut tp, mut fp) = (0u64, 0u64);
    let mut previous_recall = 0.0;
    let mut ap = 0.0;
    for (pos, neg) in grouped_by_score_descending(scores, labels) {
        tp += pos;
        fp += neg;
        let recall = tp as f64 / positives;
        let precision = tp as f64 / (tp + fp) as f64;
        ap += (recall - previous_recall) * precision;
        previous_recall = recall;
    }
    Some(ap)
}

/// ROC curve points `(false positive rate, true positive rate)`, from `(0, 0)`,
/// one point per distinct score threshold. `None` without both classes.
pub fn roc_curve(scores: &[f64], labels: &[bool]) -> Option<Vec<(f64, f64)>> {
    if scores.len() != labels.len() || !has_both_classes(labels) {
        return None;
    }
    let positives = labels.iter().filter(|&&l| l).count() as f64;
    let negatives = labels.len() as f64 - positives;
    let (mut tp, mut fp) = (0u64, 0u64);
    let mut points = vec![(0.0, 0.0)];
    for (pos, neg) in grouped_by_score_descending(scores, labels) {
        tp += pos;
        fp += neg;
        points.push((fp as f64 / negatives, tp as f64 / positives));
    }
    Some(points)
}

/// Precision-recall curve points `(recall, precision)`, one per distinct
/// score threshold from the highest down. `None` without both classes.
pub fn pr_curve(scores: &[f64], labels: &[bool]) -> Option<Vec<(f64, f64)>> {
    if scores.len() != labels.len() || !has_both_classes(labels) {
        return None;
    }
    let positives = labels.iter().filter(|&&l| l).count() as f64;
    let (mut tp, mut fp) = (0u64, 0u64);
    let mut points = Vec::new();
    for (pos, neg) in grouped_by_score_descending(scores, labels) {
        tp += pos;
        fp += neg;
        points.push((tp as f64 / positives, tp as f64 / (tp + fp) as f64));
    }
    Some(points)
}

/// ROC-AUC as scikit-learn's `roc_auc_score`: trapezoid area under the ROC
/// curve with tied scores grouped. `None` without both classes.
pub fn roc_auc(scores: &[f64], labels: &[bool]) -> Option<f64> {
    let points = roc_curve(scores, labels)?;
    Some(
        points
            .windows(2)
            .map(|w| (w[1].0 - w[0].0) * (w[1].1 + w[0].1) / 2.0)
            .sum(),
    )
}

/// Mean absolute error `mean |ŝ − s|`; `None` for an empty list.
pub fn mean_absolute_error(predicted: &[f64], truth: &[f64]) -> Option<f64> {
    if predicted.is_empty() || predicted.len() != truth.len() {
        return None;
    }
    Some(predicted.iter().zip(truth).map(|(p, t)| (p - t).abs()).sum::<f64>() / predicted.len() as f64)
}

/// The drop-zone metrics of one frame at one η.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoneMetrics {
    /// `None` when every circle has the same label (the frame is skipped).
    pub ap: Option<f64>,
    pub roc_auc: Option<f64>,
    /// `None` when the frame has no circle at all.
    pub mae: Option<f64>,
}

/// Labels `y = 1[s >= η]` of true safe ratios.
pub fn safe_labels(true_safe_ratio: &[f64], eta: f64) -> Vec<bool> {
    true_safe_ratio.iter().map(|&s| s >= eta).collect()
}

impl ZoneMetrics {
    /// AP, ROC-AUC and MAE of predicted safe ratios `ŝ` against true ones `s`.
    pub fn of_ratios(predicted_safe_ratio: &[f64], true_safe_ratio: &[f64], eta: f64) -> Self {
        let labels = safe_labels(true_safe_ratio, eta);
        Self {
            ap: average_precision(predicted_safe_ratio, &labels),
            roc_auc: roc_auc(predicted_safe_ratio, &labels),
            mae: mean_absolute_error(predicted_safe_ratio, true_safe_ratio),
        }
    }
}

/// Mean and population standard deviation (ddof 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    /// `None` for an empty list.
    pub fn of(values: &[f64]) -> Option<MeanStd> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let variance = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        Some(MeanStd {
            mean,
            std: variance.sqrt(),
        })
    }
}

/// The mean of the present values, `None` when none is present.
pub fn mean_of_present(values: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
    let present: Vec<f64> = values.into_iter().flatten().collect();
    MeanStd::of(&present).map(|m| m.mean)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask(w: usize, h: usize, bits: &[u8]) -> Mask {
        Mask::from_vec(w, h, bits.to_vec())
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn safety_metrics_of_a_hand_counted_frame() {
        // truth:     1 1 0 0 0   predicted: 1 0 1 0 0  -> TP 1, FN 1, FP 1, TN 2
        let truth = mask(5, 1, &[1, 1, 0, 0, 0]);
        let predicted = mask(5, 1, &[1, 0, 1, 0, 0]);
        let m = SafetyMapMetrics::of_masks(&predicted, &truth);
        assert!(close(m.iou, 1.0 / 3.0));
        assert!(close(m.dice, 0.5));
        assert!(close(m.precision, 0.5));
        assert!(close(m.recall, 0.5));
        assert!(close(m.specificity, 2.0 / 3.0));
        assert!(close(m.accuracy, 0.6));
        assert!(close(m.balanced_accuracy, (0.5 + 2.0 / 3.0) / 2.0));
    }

    #[test]
    fn both_masks_all_safe_count_positive_metrics_as_one() {
        let empty = Mask::empty(4, 2);
        let m = SafetyMapMetrics::of_masks(&empty, &empty);
        assert_eq!(m.values(), [1.0; 7]);
    }

    #[test]
    fn both_masks_all_unsafe_count_specificity_as_one() {
        let full = Mask::full(4, 2);
        let m = SafetyMapMetrics::of_masks(&full, &full);
        assert_eq!(m.values(), [1.0; 7]);
    }

    #[test]
    fn predicting_hazards_on_a_safe_frame_scores_zero_recall_and_precision() {
        // Truth has no unsafe pixel, the prediction has one: recall is 0/0 with
        // the class present in one mask only, so 0.0.
        let truth = Mask::empty(4, 1);
        let predicted = mask(4, 1, &[1, 0, 0, 0]);
        let m = SafetyMapMetrics::of_masks(&predicted, &truth);
        assert_eq!(m.recall, 0.0);
        assert_eq!(m.precision, 0.0);
        assert_eq!(m.iou, 0.0);
        assert!(close(m.specificity, 0.75));
        assert!(close(m.balanced_accuracy, 0.375));
    }

    #[test]
    fn predicting_nothing_on_a_hazardous_frame_scores_zero_precision() {
        let truth = mask(4, 1, &[0, 1, 1, 0]);
        let predicted = Mask::empty(4, 1);
        let m = SafetyMapMetrics::of_masks(&predicted, &truth);
        assert_eq!(m.precision, 0.0);
        assert_eq!(m.recall, 0.0);
        assert_eq!(m.specificity, 1.0);
        assert!(close(m.accuracy, 0.5));
    }

    #[test]
    fn all_unsafe_truth_with_some_safe_prediction_scores_zero_specificity() {
        let truth = Mask::full(4, 1);
        let predicted = mask(4, 1, &[1, 1, 1, 0]);
        let m = SafetyMapMetrics::of_masks(&predicted, &truth);
        assert_eq!(m.specificity, 0.0);
        assert!(close(m.recall, 0.75));
        assert!(close(m.precision, 1.0));
    }

    #[test]
    fn average_precision_groups_tied_scores_into_one_threshold() {
        // Hand-computed: thresholds 0.9 (P 1, R 1/3), 0.8 tie (P 2/3, R 2/3),
        // 0.3 (P 3/4, R 1), 0.1 (R unchanged): AP = 1/3 + 2/9 + 1/4 = 29/36.
        let scores = [0.9, 0.8, 0.8, 0.3, 0.1];
        let labels = [true, false, true, true, false];
        assert!(close(average_precision(&scores, &labels).unwrap(), 29.0 / 36.0));
    }

    #[test]
    fn average_precision_of_a_perfect_ranking_is_one() {
        let ap = average_precision(&[0.99, 0.97, 0.5, 0.2], &[true, true, false, false]).unwrap();
        assert!(close(ap, 1.0));
    }

    #[test]
    fn average_precision_when_all_scores_tie_is_the_positive_share() {
        let ap = average_precision(&[0.5; 4], &[true, false, false, false]).unwrap();
        assert!(close(ap, 0.25));
    }

    #[test]
    fn roc_auc_counts_a_tie_between_classes_as_half() {
        // Pairs (pos, neg): 6; wins 4, one tie (0.8 vs 0.8), one loss: 4.5 / 6.
        let scores = [0.9, 0.8, 0.8, 0.3, 0.1];
        let labels = [true, false, true, true, false];
        assert!(close(roc_auc(&scores, &labels).unwrap(), 0.75));
    }

    #[test]
    fn roc_auc_of_a_reversed_ranking_is_zero_and_of_all_ties_half() {
        assert!(close(roc_auc(&[0.1, 0.9], &[true, false]).unwrap(), 0.0));
        assert!(close(roc_auc(&[0.7, 0.7, 0.7], &[true, false, true]).unwrap(), 0.5));
    }

    #[test]
    fn single_class_labels_have_no_ap_and_no_roc_auc() {
        assert_eq!(average_precision(&[0.2, 0.9], &[true, true]), None);
        assert_eq!(roc_auc(&[0.2, 0.9], &[false, false]), None);
        assert_eq!(pr_curve(&[0.2], &[true]), None);
        let m = ZoneMetrics::of_ratios(&[0.99, 0.5], &[1.0, 0.97], 0.95);
        assert_eq!((m.ap, m.roc_auc), (None, None));
        assert!(close(m.mae.unwrap(), (0.01 + 0.47) / 2.0));
    }

    #[test]
    fn zone_labels_are_safe_at_or_above_eta() {
        assert_eq!(safe_labels(&[0.95, 0.9499, 1.0], 0.95), vec![true, false, true]);
    }

    #[test]
    fn zone_metrics_of_hand_computed_ratios() {
        // s = [1.0, 0.96, 0.5, 0.94]; at η 0.95 labels [1, 1, 0, 0].
        // ŝ = [0.98, 0.9, 0.9, 0.2]: 0.98 (P 1, R 1/2), 0.9 tie (P 2/3, R 1):
        // AP = 1/2 + 1/3 = 5/6; ROC: points (0,0) (0,.5) (.5,1) (1,1) -> 0.875.
        let m = ZoneMetrics::of_ratios(&[0.98, 0.9, 0.9, 0.2], &[1.0, 0.96, 0.5, 0.94], 0.95);
        assert!(close(m.ap.unwrap(), 5.0 / 6.0));
        assert!(close(m.roc_auc.unwrap(), 0.875));
        assert!(close(m.mae.unwrap(), (0.02 + 0.06 + 0.4 + 0.74) / 4.0));
    }

    #[test]
    fn roc_and_pr_curves_have_a_point_per_distinct_score() {
        let scores = [0.9, 0.8, 0.8, 0.3];
        let labels = [true, false, true, false];
        let roc = roc_curve(&scores, &labels).unwrap();
        assert_eq!(roc, vec![(0.0, 0.0), (0.0, 0.5), (0.5, 1.0), (1.0, 1.0)]);
        let pr = pr_curve(&scores, &labels).unwrap();
        assert_eq!(pr, vec![(0.5, 1.0), (1.0, 2.0 / 3.0), (1.0, 0.5)]);
    }

    #[test]
    fn mean_std_uses_the_population_deviation() {
        let m = MeanStd::of(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!(close(m.mean, 2.5));
        assert!(close(m.std, 1.25f64.sqrt()));
        assert_eq!(MeanStd::of(&[]), None);
        assert_eq!(MeanStd::of(&[0.7]).unwrap().std, 0.0);
    }

    #[test]
    fn run_means_are_taken_per_metric() {
        let a = SafetyMapMetrics {
            iou: 0.2,
            ..Default::default()
        };
        let b = SafetyMapMetrics {
            iou: 0.6,
            recall: 1.0,
            ..Default::default()
        };
        let m = SafetyMapMetrics::mean_of(&[a, b]);
        assert!(close(m.iou, 0.4));
        assert!(close(m.recall, 0.5));
        assert_eq!(mean_of_present([Some(0.5), None, Some(1.0)]), Some(0.75));
        assert_eq!(mean_of_present([None]), None);
    }
}
