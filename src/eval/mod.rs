//! Evaluation of a presence model against truth: the metrics ([`metrics`]), the truth files
//! ([`truth`]: `labels.txt`, truth CSV), the sequences an input names ([`sequence`]) and
//! scores grouped by sequence kind and nuisance ([`groups`]).
//! `odbot presence` and `odbot evaluate` print what these compute.

pub mod groups;
pub mod metrics;
pub mod sequence;
pub mod truth;

use sequence::{BinaryScores, SequenceResult};
use serde::Serialize;

/// Scores over all evaluated sequences: binary metrics over all labelled frames pooled (not
/// averaged per sequence), MSE over all frames with a desired presence, and the trigger
/// analysis summed up.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Totals {
    pub sequences: usize,
    pub frames: usize,
    pub binary: Option<BinaryScores>,
    /// Pooled MSE against the desired presence.
    pub mse: Option<f64>,
    /// Sequences whose truth crosses the threshold, and those where the presence never does.
    pub trigger_sequences: usize,
    pub missed_triggers: usize,
    /// Median (signed, as [`metrics::Trigger`] defines it) and largest absolute trigger
    /// error over the sequences that have one.
    pub median_trigger_error_frames: Option<f64>,
    pub median_trigger_error_m: Option<f64>,
    pub max_abs_trigger_error_m: Option<f64>,
    /// Sequences whose truth never crosses the threshold, and how many of them have a false
    /// trigger.
    pub clear_sequences: usize,
    pub false_triggers: usize,
}

impl Totals {
    pub fn of<'a>(results: impl IntoIterator<Item = &'a SequenceResult>, threshold: f64) -> Self {
        let (mut presence, mut labels) = (Vec::new(), Vec::new());
        let (mut p_known, mut d_known) = (Vec::new(), Vec::new());
        let (mut err_frames, mut err_m) = (Vec::new(), Vec::new());
        let mut t = Totals {
            sequences: 0,
            frames: 0,
            binary: None,
            mse: None,
            trigger_sequences: 0,
            missed_triggers: 0,
            median_trigger_error_frames: None,
            median_trigger_error_m: None,
            max_abs_trigger_error_m: None,
            clear_sequences: 0,
            false_triggers: 0,
        };
        for r in results {
            t.sequences += 1;
            t.frames += r.presence.len();
            if let Some((l, _)) = &r.labels {
                presence.extend_from_slice(&r.presence);
                labels.extend_from_slice(l);
            }
            if let (Some(d), Some(c)) = (&r.desired, &r.continuous) {
                let (p, d) = sequence::known_pairs(&r.presence, d);
                p_known.extend(p);
                d_known.extend(d);
                if c.trigger.truth_frame.is_some() {
                    t.trigger_sequences += 1;
                    t.missed_triggers += usize::from(c.trigger.missed());
                }
                err_frames.extend(c.trigger.error_frames.map(|e| e as f64));
                err_m.extend(c.trigger.error_m);
                match c.false_trigger {
                    metrics::FalseTrigger::NotApplicable => {}
                    metrics::FalseTrigger::Clear => t.clear_sequences += 1,
                    metrics::FalseTrigger::At { .. } => {
                        t.clear_sequences += 1;
                        t.false_triggers += 1;
                    }
                }
            }
        }
        if !labels.is_empty() {
            t.binary = Some(BinaryScores::of(&presence, &labels, threshold));
        }
        t.mse = metrics::mse(&p_known, &d_known);
        t.median_trigger_error_frames = metrics::median(&err_frames);
        t.median_trigger_error_m = metrics::median(&err_m);
        t.max_abs_trigger_error_m = err_m.iter().map(|e| e.abs()).reduce(f64::max);
        t
    }
}

#[cfg(test)]
mod tests {
    use super::sequence::{ContinuousScores, SequenceSpec};
    use super::*;

    fn result(
        presence: &[f64],
        labels: Option<&[bool]>,
        desired: Option<&[f64]>,
    ) -> SequenceResult {
        let distance: Option<Vec<f64>> = desired.map(|d| {
            d.iter()
                .map(|&p| if p > 0.0 { 1.5 / p } else { f64::INFINITY })
                .collect()
        });
        SequenceResult {
            spec: SequenceSpec {
                name: "s".into(),
                video: "s".into(),
                labels: None,
                truth_csv: None,
            },
            presence: presence.to_vec(),
            labels: labels.map(|l| (l.to_vec(), "s/labels.txt".into())),
            desired: desired.map(<[f64]>::to_vec),
            distance_m: distance.clone(),
            binary: labels.map(|l| BinaryScores::of(presence, l, 0.55)),
            continuous: desired
                .map(|d| ContinuousScores::of(presence, d, distance.as_deref(), 0.55)),
        }
    }

    #[test]
    fn totals_pool_frames_and_summarise_triggers() {
        let (t, f) = (true, false);
        // Each sequence alone ranks perfectly, pooled they do not: the totals pool frames
        // (AUC over the 6 frames: positives 0.6 and 0.9 against negatives 0.2, 0.7, 0.1,
        // 0.3: 0.6 beats 3 of 4, 0.9 all 4: 7/8), not average the per-sequence AUCs (1.0).
        let a = result(&[0.2, 0.6, 0.9], Some(&[f, t, t]), None);
        let b = result(&[0.1, 0.3, 0.7], Some(&[f, f, f]), None);
        // Continuous: an approach crossing at frame 2 (truth 0.6, 2.5 m) that the presence
        // crosses at frame 1 (truth 0.5, 3 m): 1 frame, 0.5 m early; a clear sequence with two
        // frames in a row above 0.55 (a false trigger); one that never crosses (missed).
        let c = result(&[0.1, 0.7, 0.8], None, Some(&[0.3, 0.5, 0.6]));
        let d = result(&[0.6, 0.6, 0.1], None, Some(&[0.0, 0.0, 0.0]));
        let e = result(&[0.1, 0.1, 0.1], None, Some(&[0.3, 0.5, 0.6]));
        let totals = Totals::of(&[a, b, c, d, e], 0.55);
        assert_eq!((totals.sequences, totals.frames), (5, 15));
        let binary = totals.binary.expect("labelled frames");
        assert_eq!(binary.frames, 6);
        assert_eq!(binary.auc, Some(7.0 / 8.0));
        assert_eq!(totals.trigger_sequences, 2);
        assert_eq!(totals.missed_triggers, 1);
        assert_eq!(totals.median_trigger_error_frames, Some(-1.0));
        let error_m = totals.median_trigger_error_m.expect("metres");
        assert!((error_m - 0.5).abs() < 1e-12, "{error_m}");
        assert_eq!((totals.clear_sequences, totals.false_triggers), (1, 1));
        // Pooled MSE over the 9 frames with a desired presence.
        let sq = |p: &[f64], d: &[f64]| p.iter().zip(d).map(|(p, d)| (p - d).powi(2)).sum::<f64>();
        let expected = (sq(&[0.1, 0.7, 0.8], &[0.3, 0.5, 0.6])
            + sq(&[0.6, 0.6, 0.1], &[0.0; 3])
            + sq(&[0.1; 3], &[0.3, 0.5, 0.6]))
            / 9.0;
        assert!((totals.mse.expect("mse") - expected).abs() < 1e-12);
    }
}
