//! Scores of a presence series against truth: binary (ROC AUC, ROC curve, F1, accuracy,
//! precision and recall at a threshold, best F1) and continuous (MSE, trigger analysis, linear fit and correlation).
//!
//! Pure functions on slices; no I/O. A score that is undefined for the data (AUC without a
//! positive or without a negative frame, precision with nothing predicted positive, ...) is
//! `None`, never NaN and never a panic. Inputs are presences and truths the project computes
//! (finite); a non-finite value is still ordered (by [`f64::total_cmp`]) rather than panicking.
//!
//! Decision rule at a threshold, as the robot applies it (`control::avoid`): a frame is
//! predicted positive when `presence > threshold`.

use serde::Serialize;

/// The avoidance threshold of the shipped configuration (`avoidance.threshold`).
pub const DEFAULT_THRESHOLD: f64 = 0.55;

/// Counts of a binary decision against binary truth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    pub true_pos: usize,
    pub false_pos: usize,
    pub true_neg: usize,
    pub false_neg: usize,
}

impl Confusion {
    /// The counts of "presence > threshold" against `labels` (pairs beyond the shorter slice
    /// are ignored).
    pub fn at_threshold(presence: &[f64], labels: &[bool], threshold: f64) -> Self {
        let mut c = Confusion::default();
        for (&p, &positive) in presence.iter().zip(labels) {
            match (p > threshold, positive) {
                (true, true) => c.true_pos += 1,
                (true, false) => c.false_pos += 1,
                (false, false) => c.true_neg += 1,
                (false, true) => c.false_neg += 1,
            }
        }
        c
    }

    pub fn total(&self) -> usize {
        self.true_pos + self.false_pos + self.true_neg + self.false_neg
    }

    /// Fraction of frames decided right; `None` without frames.
    pub fn accuracy(&self) -> Option<f64> {
        ratio(self.true_pos + self.true_neg, self.total())
    }

    /// TP / (TP + FP); `None` when nothing is predicted positive.
    pub fn precision(&self) -> Option<f64> {
        ratio(self.true_pos, self.true_pos + self.false_pos)
    }

    /// TP / (TP + FN); `None` without positive frames.
    pub fn recall(&self) -> Option<f64> {
        ratio(self.true_pos, self.true_pos + self.false_neg)
    }

    /// 2 TP / (2 TP + FP + FN), the harmonic mean of precision and recall written so that it
    /// is 0 (not undefined) when there are positives and none is found. `None` only when there
    /// is neither a positive frame nor a positive decision.
    pub fn f1(&self) -> Option<f64> {
        ratio(
            2 * self.true_pos,
            2 * self.true_pos + self.false_pos + self.false_neg,
        )
    }
}

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// ROC AUC in the Mann-Whitney form: the probability that a random positive frame has a
/// higher presence than a random negative one, ties counting half. Computed from mid-ranks
/// in O(n log n). `None` unless both classes occur.
pub fn roc_auc(presence: &[f64], labels: &[bool]) -> Option<f64> {
    let n = presence.len().min(labels.len());
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| presence[a].total_cmp(&presence[b]));
    let positives = labels[..n].iter().filter(|&&l| l).count();
    let negatives = n - positives;
    if positives == 0 || negatives == 0 {
        return None;
    }
    // Sum of the (1-based, tie-averaged) ranks of the positive frames.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < n {
        let mut j = i + 1;
        while j < n && presence[order[j]].total_cmp(&presence[order[i]]).is_eq() {
            j += 1;
        }
        let mid_rank = (i + 1 + j) as f64 / 2.0;
        let tied_positives = order[i..j].iter().filter(|&&k| labels[k]).count();
        rank_sum += mid_rank * tied_positives as f64;
        i = j;
    }
    let p = positives as f64;
    let u = rank_sum - p * (p + 1.0) / 2.0;
    Some(u / (p * negatives as f64))
}

/// One step of a decision threshold swept down through the distinct presence values: the
/// frames `order[..end]` (presence descending) are decided positive, `tp` of them labelled 1
/// and `fp` labelled 0. Tied frames move together.
struct SweepStep {
    end: usize,
    tp: usize,
    fp: usize,
}

/// The first `n` frames in descending presence, and one [`SweepStep`] per distinct value.
fn sweep_down(presence: &[f64], labels: &[bool], n: usize) -> (Vec<usize>, Vec<SweepStep>) {
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| presence[b].total_cmp(&presence[a]));
    let mut steps = Vec::new();
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j < n && presence[order[j]].total_cmp(&presence[order[i]]).is_eq() {
            if labels[order[j]] {
                tp += 1;
            } else {
                fp += 1;
            }
            j += 1;
        }
        steps.push(SweepStep { end: j, tp, fp });
        i = j;
    }
    (order, steps)
}

/// One point of a ROC curve: false and true positive rates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RocPoint {
    pub fpr: f64,
    pub tpr: f64,
}

/// The ROC curve from (0, 0) to (1, 1), one point per distinct presence value (the threshold
/// swept from above the highest presence to below the lowest; tied frames move together, so
/// a tie is a diagonal step and the trapezoid area under the curve equals [`roc_auc`]).
/// `None` unless both classes occur.
pub fn roc_curve(presence: &[f64], labels: &[bool]) -> Option<Vec<RocPoint>> {
    let n = presence.len().min(labels.len());
    let positives = labels[..n].iter().filter(|&&l| l).count();
    let negatives = n - positives;
    if positives == 0 || negatives == 0 {
        return None;
    }
    let points = std::iter::once(RocPoint { fpr: 0.0, tpr: 0.0 })
        .chain(sweep_down(presence, labels, n).1.iter().map(|s| RocPoint {
            fpr: s.fp as f64 / negatives as f64,
            tpr: s.tp as f64 / positives as f64,
        }))
        .collect();
    Some(points)
}

/// Area under a polyline of ROC points by the trapezoid rule.
pub fn trapezoid_area(points: &[RocPoint]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1].fpr - w[0].fpr) * (w[1].tpr + w[0].tpr) / 2.0)
        .sum()
}

/// The best F1 over all thresholds and a threshold that achieves it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BestF1 {
    pub f1: f64,
    /// Decide "presence > threshold" with this value to get `f1`: the midpoint between the
    /// lowest presence decided positive and the highest decided negative (or just below the
    /// lowest presence when every frame is decided positive).
    pub threshold: f64,
}

/// The highest F1 over every distinct decision the threshold can make. Ties go to the higher
/// threshold (fewer alarms for the same F1). `None` without positive frames (F1 measures
/// finding positives).
pub fn best_f1(presence: &[f64], labels: &[bool]) -> Option<BestF1> {
    let n = presence.len().min(labels.len());
    let positives = labels[..n].iter().filter(|&&l| l).count();
    if positives == 0 {
        return None;
    }
    let (order, steps) = sweep_down(presence, labels, n);
    let mut best: Option<BestF1> = None;
    for s in steps {
        // Frames order[..s.end] decided positive.
        let f1 = 2.0 * s.tp as f64 / (s.tp + positives + s.fp) as f64;
        let lowest_positive = presence[order[s.end - 1]];
        let threshold = match order.get(s.end) {
            Some(&k) => (lowest_positive + presence[k]) / 2.0,
            None => lowest_positive - 1e-6,
        };
        if best.is_none_or(|b| f1 > b.f1) {
            best = Some(BestF1 { f1, threshold });
        }
    }
    best
}

/// Mean squared error over the pairs of the two slices; `None` when there is no pair.
pub fn mse(presence: &[f64], truth: &[f64]) -> Option<f64> {
    let n = presence.len().min(truth.len());
    (n > 0).then(|| {
        presence
            .iter()
            .zip(truth)
            .map(|(p, t)| (p - t).powi(2))
            .sum::<f64>()
            / n as f64
    })
}

/// Least-squares line through (i, y_i): (slope per frame, intercept).
pub fn linear_fit(ys: &[f64]) -> (f64, f64) {
    let n = ys.len() as f64;
    if ys.len() < 2 {
        return (0.0, ys.first().copied().unwrap_or(0.0));
    }
    let mx = (n - 1.0) / 2.0;
    let my = ys.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, y) in ys.iter().enumerate() {
        sxy += (i as f64 - mx) * (y - my);
        sxx += (i as f64 - mx).powi(2);
    }
    let slope = sxy / sxx;
    (slope, my - slope * mx)
}

/// Pearson correlation of two equally long series (0 if either is constant).
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 2 {
        return 0.0;
    }
    let ma = a[..n].iter().sum::<f64>() / n as f64;
    let mb = b[..n].iter().sum::<f64>() / n as f64;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for i in 0..n {
        sab += (a[i] - ma) * (b[i] - mb);
        saa += (a[i] - ma).powi(2);
        sbb += (b[i] - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// The first frame whose value is above `threshold`.
pub fn first_above(values: &[f64], threshold: f64) -> Option<usize> {
    values.iter().position(|&v| v > threshold)
}

/// Where the presence first crosses the threshold compared with where the truth does.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Trigger {
    /// First frame with presence above the threshold.
    pub presence_frame: Option<usize>,
    /// First frame with truth above the threshold.
    pub truth_frame: Option<usize>,
    /// `presence_frame - truth_frame`: negative = the estimate triggers early.
    pub error_frames: Option<i64>,
    /// Distance to the obstacle at the presence's crossing and at the truth's.
    pub presence_distance_m: Option<f64>,
    pub truth_distance_m: Option<f64>,
    /// `presence_distance_m - truth_distance_m`: positive = the estimate triggers early
    /// (further away), as the issue reports "+4.4 m".
    pub error_m: Option<f64>,
}

impl Trigger {
    /// The truth crosses the threshold but the presence never does.
    pub fn missed(&self) -> bool {
        self.truth_frame.is_some() && self.presence_frame.is_none()
    }
}

/// The trigger analysis of one sequence. `distance_m`, when given, is the distance to the
/// nearest obstacle in the path per frame (a non-finite entry = unknown there).
pub fn trigger(
    presence: &[f64],
    truth: &[f64],
    distance_m: Option<&[f64]>,
    threshold: f64,
) -> Trigger {
    let presence_frame = first_above(presence, threshold);
    let truth_frame = first_above(truth, threshold);
    let at = |frame: Option<usize>| {
        frame
            .and_then(|f| distance_m.and_then(|d| d.get(f)))
            .copied()
            .filter(|d| d.is_finite())
    };
    let presence_distance_m = at(presence_frame);
    let truth_distance_m = at(truth_frame);
    Trigger {
        presence_frame,
        truth_frame,
        error_frames: presence_frame
            .zip(truth_frame)
            .map(|(p, t)| p as i64 - t as i64),
        presence_distance_m,
        truth_distance_m,
        error_m: presence_distance_m
            .zip(truth_distance_m)
            .map(|(p, t)| p - t),
    }
}

/// A false avoidance on a sequence where nothing should trigger one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum FalseTrigger {
    /// The truth crosses the threshold: a trigger is expected, so none is false.
    NotApplicable,
    /// Never two frames in a row above the threshold.
    Clear,
    /// Two frames in a row above the threshold, the first of them at `frame`.
    At { frame: usize },
}

/// The false trigger: on a sequence whose truth never goes above the threshold, two
/// consecutive frames with presence above it (one frame alone is noise the robot may ride
/// out; two start a swerve).
pub fn false_trigger(presence: &[f64], truth: &[f64], threshold: f64) -> FalseTrigger {
    if first_above(truth, threshold).is_some() {
        return FalseTrigger::NotApplicable;
    }
    match presence
        .windows(2)
        .position(|w| w[0] > threshold && w[1] > threshold)
    {
        Some(frame) => FalseTrigger::At { frame },
        None => FalseTrigger::Clear,
    }
}

/// The median of the values (mean of the middle two for an even count); `None` when empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    const T: bool = true;
    const F: bool = false;

    #[test]
    fn auc_of_a_perfect_and_an_inverted_ranking() {
        let p = [0.1, 0.2, 0.8, 0.9];
        assert_eq!(roc_auc(&p, &[F, F, T, T]), Some(1.0));
        assert_eq!(roc_auc(&p, &[T, T, F, F]), Some(0.0));
    }

    #[test]
    fn auc_counts_pairs_and_ties_half() {
        // Positives 0.4 and 0.8, negatives 0.1, 0.4, 0.6. Pairs (pos > neg): 0.4 beats 0.1,
        // ties 0.4 (half), loses to 0.6; 0.8 beats all three: (1 + 0.5 + 0 + 3) / 6 = 0.75.
        let p = [0.1, 0.4, 0.4, 0.6, 0.8];
        let l = [F, T, F, F, T];
        assert!(close(roc_auc(&p, &l).unwrap(), 0.75));
        // Every frame tied: no ranking information, AUC 0.5.
        assert!(close(roc_auc(&[0.3; 4], &[T, F, T, F]).unwrap(), 0.5));
    }

    #[test]
    fn auc_is_undefined_with_one_class_only() {
        assert_eq!(roc_auc(&[0.1, 0.9], &[F, F]), None);
        assert_eq!(roc_auc(&[0.1, 0.9], &[T, T]), None);
        assert_eq!(roc_auc(&[], &[]), None);
        assert_eq!(roc_curve(&[0.1, 0.9], &[F, F]), None);
    }

    #[test]
    fn roc_curve_steps_through_each_distinct_presence() {
        let p = [0.1, 0.4, 0.4, 0.6, 0.8];
        let l = [F, T, F, F, T];
        let c = roc_curve(&p, &l).unwrap();
        let pts: Vec<(f64, f64)> = c.iter().map(|q| (q.fpr, q.tpr)).collect();
        // 0.8 (pos), 0.6 (neg), 0.4 (pos + neg together), 0.1 (neg).
        assert_eq!(
            pts,
            vec![
                (0.0, 0.0),
                (0.0, 0.5),
                (1.0 / 3.0, 0.5),
                (2.0 / 3.0, 1.0),
                (1.0, 1.0)
            ]
        );
        assert!(close(trapezoid_area(&c), roc_auc(&p, &l).unwrap()));
    }

    #[test]
    fn confusion_and_its_rates_at_the_threshold() {
        // > 0.55: frames 2, 3 and 4 positive; labels T at 1, 3, 4.
        let p = [0.1, 0.5, 0.6, 0.7, 0.56, 0.55];
        let l = [F, T, F, T, T, F];
        let c = Confusion::at_threshold(&p, &l, DEFAULT_THRESHOLD);
        assert_eq!(
            c,
            Confusion {
                true_pos: 2,
                false_pos: 1,
                true_neg: 2,
                false_neg: 1
            }
        );
        assert!(close(c.accuracy().unwrap(), 4.0 / 6.0));
        assert!(close(c.precision().unwrap(), 2.0 / 3.0));
        assert!(close(c.recall().unwrap(), 2.0 / 3.0));
        assert!(close(c.f1().unwrap(), 4.0 / 6.0));
    }

    #[test]
    fn degenerate_confusions_are_none_or_zero_never_nan() {
        // No positives and nothing predicted: precision, recall and F1 undefined.
        let c = Confusion::at_threshold(&[0.1, 0.2], &[F, F], 0.55);
        assert_eq!((c.precision(), c.recall(), c.f1()), (None, None, None));
        assert_eq!(c.accuracy(), Some(1.0));
        // Positives, none found: F1 and recall 0, precision undefined.
        let c = Confusion::at_threshold(&[0.1, 0.2], &[T, F], 0.55);
        assert_eq!(
            (c.precision(), c.recall(), c.f1()),
            (None, Some(0.0), Some(0.0))
        );
        assert_eq!(Confusion::default().accuracy(), None);
    }

    #[test]
    fn best_f1_sweeps_every_cut_and_names_a_threshold_that_reproduces_it() {
        let p = [0.1, 0.4, 0.4, 0.6, 0.8];
        let l = [F, T, F, F, T];
        // Cuts: {0.8} F1 2/3; {0.8, 0.6} 2/4; {.., 0.4, 0.4} 4/6; all 4/7. Best 2/3, and the
        // first (highest) cut wins the tie with 4/6.
        let b = best_f1(&p, &l).unwrap();
        assert!(close(b.f1, 2.0 / 3.0));
        assert!(close(b.threshold, 0.7));
        let at = Confusion::at_threshold(&p, &l, b.threshold).f1().unwrap();
        assert!(close(at, b.f1));
        // Only the all-positive cut separates nothing: threshold below the lowest presence.
        let b = best_f1(&[0.3, 0.3], &[T, T]).unwrap();
        assert_eq!(b.f1, 1.0);
        assert!(b.threshold < 0.3);
        assert_eq!(best_f1(&[0.3, 0.9], &[F, F]), None);
    }

    #[test]
    fn mse_and_median() {
        assert!(close(mse(&[0.0, 1.0], &[0.5, 0.5]).unwrap(), 0.25));
        assert_eq!(mse(&[], &[]), None);
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn trigger_error_in_frames_and_metres() {
        // Truth crosses 0.55 at frame 3 (2.7 m); presence at frame 1 (7.5 m): early by 2
        // frames, 4.8 m.
        let truth = [0.2, 0.3, 0.5, 0.56, 0.6];
        let presence = [0.1, 0.7, 0.4, 0.8, 0.9];
        let dist = [10.0, 7.5, 3.0, 2.7, 2.5];
        let t = trigger(&presence, &truth, Some(&dist), 0.55);
        assert_eq!((t.presence_frame, t.truth_frame), (Some(1), Some(3)));
        assert_eq!(t.error_frames, Some(-2));
        assert!(close(t.error_m.unwrap(), 4.8));
        assert!(!t.missed());
        // Without a distance column, frames only.
        let t = trigger(&presence, &truth, None, 0.55);
        assert_eq!((t.error_frames, t.error_m), (Some(-2), None));
        // Never crossing: missed, no error.
        let t = trigger(&[0.1; 5], &truth, Some(&dist), 0.55);
        assert!(t.missed());
        assert_eq!((t.error_frames, t.error_m), (None, None));
        // Unknown distance at the crossing (no obstacle in the path): no metres.
        let t = trigger(&presence, &truth, Some(&[f64::INFINITY; 5]), 0.55);
        assert_eq!(t.error_m, None);
    }

    #[test]
    fn false_trigger_needs_two_frames_in_a_row_and_a_clear_truth() {
        let clear = [0.0; 6];
        assert_eq!(
            false_trigger(&[0.1, 0.6, 0.1, 0.6, 0.2, 0.1], &clear, 0.55),
            FalseTrigger::Clear
        );
        assert_eq!(
            false_trigger(&[0.1, 0.6, 0.1, 0.6, 0.7, 0.1], &clear, 0.55),
            FalseTrigger::At { frame: 3 }
        );
        let approach = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0];
        assert_eq!(
            false_trigger(&[0.9; 6], &approach, 0.55),
            FalseTrigger::NotApplicable
        );
        assert_eq!(false_trigger(&[], &[], 0.55), FalseTrigger::Clear);
    }
}
