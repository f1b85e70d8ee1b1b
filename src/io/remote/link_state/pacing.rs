//! Pacing for the link, sans IO: the exponential reconnect delay and the token bucket that
//! rate-limits rejection reports. Time is passed in.

use std::time::{Duration, Instant};

/// Exponential reconnect delay.
#[derive(Clone, Copy, Debug)]
pub(super) struct Backoff {
    min_ms: u64,
    max_ms: u64,
    next_ms: u64,
}

impl Backoff {
    pub(super) fn new(min_ms: u64, max_ms: u64) -> Self {
        Self {
            min_ms,
            max_ms,
            next_ms: min_ms,
        }
    }

    pub(super) fn next_delay(&mut self) -> Duration {
        let d = self.next_ms;
        self.next_ms = self.next_ms.saturating_mul(2).min(self.max_ms);
        Duration::from_millis(d)
    }

    pub(super) fn reset(&mut self) {
        self.next_ms = self.min_ms;
    }
}

/// Token bucket for reporting rejections: a burst of `rate` then `rate` per second; what does
/// not fit is counted and summed up by `summary`.
#[derive(Debug)]
pub(super) struct Throttle {
    rate: f64,
    tokens: f64,
    refilled: Instant,
    suppressed: u64,
    last_detail: String,
}

impl Throttle {
    pub(super) fn new(rate: f64, now: Instant) -> Self {
        Self {
            rate,
            tokens: rate,
            refilled: now,
            suppressed: 0,
            last_detail: String::new(),
        }
    }

    fn refill(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.refilled).as_secs_f64();
        self.tokens = (self.tokens + dt * self.rate).min(self.rate);
        self.refilled = now;
    }

    /// True when this rejection may be reported on its own.
    pub(super) fn allow(&mut self, now: Instant, detail: &str) -> bool {
        self.refill(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.suppressed += 1;
            self.last_detail.clear();
            self.last_detail.push_str(detail);
            false
        }
    }

    /// The summary of the suppressed rejections, once there is a token for it.
    pub(super) fn summary(&mut self, now: Instant) -> Option<String> {
        if self.suppressed == 0 {
            return None;
        }
        self.refill(now);
        if self.tokens < 1.0 {
            return None;
        }
        self.tokens -= 1.0;
        let s = format!(
            "{} more commands rejected (not reported one by one); the latest: {}",
            self.suppressed, self.last_detail
        );
        self.suppressed = 0;
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_maximum_and_resets() {
        let mut b = Backoff::new(100, 1000);
        let d: Vec<u64> = (0..6).map(|_| b.next_delay().as_millis() as u64).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1000, 1000]);
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(100));
    }

    #[test]
    fn throttle_reports_a_burst_then_sums_up_the_rest() {
        let now = Instant::now();
        let mut t = Throttle::new(20.0, now);
        let allowed = (0..1000).filter(|i| t.allow(now, &format!("r{i}"))).count();
        assert_eq!(allowed, 20);
        assert_eq!(t.summary(now), None, "no token left for the summary yet");
        let later = now + Duration::from_millis(100);
        let s = t.summary(later).unwrap_or_default();
        assert!(s.starts_with("980 more commands rejected"), "{s}");
        assert!(s.ends_with("r999"), "{s}");
        assert_eq!(t.summary(later), None, "summed up once");
    }
}
