//! How a presence series follows its desired presence, the measures every section of the
//! report prints: MSE (the thesis' test criterion, 7.3.2), Pearson correlation, the thesis'
//! slope similarity (7.2.2, 5-frame smoothing as in the selection rule) and the least-squares
//! line of each (the thesis' figure 67 fits a line to video E's output).

use crate::eval::metrics::{correlation, linear_fit, mse};
use crate::perception::train::slope_similarity;

/// Half width of the smoothing before the slopes are compared: the selection rule's.
pub const SLOPE_SMOOTHING_HALF_WIDTH: usize = 2;

/// The measures of one presence series against its desired presence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trend {
    pub mse: f64,
    pub correlation: f64,
    pub slope_similarity: f64,
    /// Fitted line of the presence: slope per frame and intercept.
    pub fit_slope: f64,
    pub fit_intercept: f64,
    /// Fitted line of the desired presence.
    pub desired_slope: f64,
    pub desired_intercept: f64,
}

impl Trend {
    /// The fitted slope as a share of the desired one (1 = the same trend); 0 when the
    /// desired presence is flat.
    pub fn slope_ratio(&self) -> f64 {
        if self.desired_slope.abs() > 0.0 {
            self.fit_slope / self.desired_slope
        } else {
            0.0
        }
    }
}

/// The measures of `presence` against `desired` (the first `min(len)` samples). An empty
/// series has MSE 0.
pub fn trend(presence: &[f64], desired: &[f64]) -> Trend {
    let n = presence.len().min(desired.len());
    let (p, d) = (&presence[..n], &desired[..n]);
    let (fit_slope, fit_intercept) = linear_fit(p);
    let (desired_slope, desired_intercept) = linear_fit(d);
    Trend {
        mse: mse(p, d).unwrap_or(0.0),
        correlation: correlation(p, d),
        slope_similarity: slope_similarity(p, d, SLOPE_SMOOTHING_HALF_WIDTH),
        fit_slope,
        fit_intercept,
        desired_slope,
        desired_intercept,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_series_on_its_desired_presence_scores_perfectly() {
        let d: Vec<f64> = (0..50).map(|i| i as f64 / 49.0).collect();
        let t = trend(&d, &d);
        assert_eq!(t.mse, 0.0);
        assert!((t.correlation - 1.0).abs() < 1e-12);
        assert!((t.slope_similarity - 1.0).abs() < 1e-12);
        assert!((t.slope_ratio() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn half_the_rise_with_an_offset_keeps_correlation_and_halves_the_slope() {
        let d: Vec<f64> = (0..50).map(|i| i as f64 / 49.0).collect();
        let p: Vec<f64> = d.iter().map(|v| 0.2 + v / 2.0).collect();
        let t = trend(&p, &d);
        assert!(
            (t.correlation - 1.0).abs() < 1e-12,
            "a linear map correlates fully"
        );
        assert!((t.slope_ratio() - 0.5).abs() < 1e-12);
        assert!((t.slope_similarity - 2.0 / 3.0).abs() < 1e-9);
        assert!(t.mse > 0.0);
    }
}
