//! Capture-to-command latency statistics: a fixed window of the most recent samples (so the
//! figures describe the robot now, not since boot, and memory stays constant), with p50/p99.

use std::collections::VecDeque;

/// The last `capacity` latencies, in milliseconds.
#[derive(Clone, Debug)]
pub struct LatencyWindow {
    samples_ms: VecDeque<f64>,
    capacity: usize,
    total: u64,
}

/// Percentiles of a window.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl LatencyWindow {
    pub fn new(capacity: usize) -> Self {
        Self {
            samples_ms: VecDeque::with_capacity(capacity.max(1)),
            capacity: capacity.max(1),
            total: 0,
        }
    }

    pub fn record(&mut self, ms: f64) {
        if !ms.is_finite() {
            return;
        }
        if self.samples_ms.len() == self.capacity {
            self.samples_ms.pop_front();
        }
        self.samples_ms.push_back(ms);
        self.total += 1;
    }

    /// Nearest-rank percentiles of the window; `None` before the first sample.
    pub fn summary(&self) -> Option<LatencySummary> {
        if self.samples_ms.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.samples_ms.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let rank = |p: f64| {
            let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
            v[i]
        };
        Some(LatencySummary {
            count: self.total,
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: v[v.len() - 1],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_nearest_rank_of_the_recent_window() {
        let mut w = LatencyWindow::new(100);
        assert!(w.summary().is_none());
        for i in 1..=200 {
            w.record(i as f64);
        }
        w.record(f64::NAN);
        let s = w.summary().expect("samples");
        // The window holds 101..=200.
        assert_eq!(s.count, 200);
        assert_eq!(s.p50_ms, 150.0);
        assert_eq!(s.p99_ms, 199.0);
        assert_eq!(s.max_ms, 200.0);
    }
}
