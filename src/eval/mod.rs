//! Evaluation of a presence model against truth: the metrics ([`metrics`]), the truth files
//! ([`truth`]: `labels.txt`, truth CSV) and the sequences an input names ([`sequence`]).
//! `odbot presence` and `odbot evaluate` print what these compute.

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
    pub fn of(results: &[SequenceResult], threshold: f64) -> Self {
        let (mut presence, mut labels) = (Vec::new(), Vec::new());
        let (mut p_known, mut d_known) = (Vec::new(), Vec::new());
        let (mut err_frames, mut err_m) = (Vec::new(), Vec::new());
        let mut t = Totals {
            sequences: results.len(),
            frames: results.iter().map(|r| r.presence.len()).sum(),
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
