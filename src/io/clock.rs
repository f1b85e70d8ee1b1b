//! The daemon's clock: milliseconds since the Unix epoch (the `t_ms` of every message), read
//! from the monotonic clock and anchored to the wall clock once at start, so an NTP step
//! while the robot drives can neither fire nor mask a staleness failsafe.

use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// A monotonic epoch-millisecond clock shared by every task of one daemon run.
#[derive(Clone, Copy, Debug)]
pub struct Clock {
    start: Instant,
    start_epoch_ms: u64,
}

impl Clock {
    /// Anchored at the current wall-clock time.
    pub fn start() -> Self {
        let start_epoch_ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0);
        Self {
            start: Instant::now(),
            start_epoch_ms,
        }
    }

    /// Milliseconds since the Unix epoch, monotonic.
    pub fn now_ms(&self) -> u64 {
        self.start_epoch_ms + self.start.elapsed().as_millis() as u64
    }

    /// The epoch time of a monotonic instant taken during this run.
    pub fn at(&self, t: Instant) -> u64 {
        self.start_epoch_ms + t.saturating_duration_since(self.start).as_millis() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_moves_forward_from_the_wall_clock() {
        let c = Clock::start();
        let a = c.now_ms();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let b = c.now_ms();
        assert!(b >= a + 20, "{a} {b}");
        // 2020-01-01 or later: anchored to the epoch, not to boot.
        assert!(a > 1_577_836_800_000);
        assert_eq!(c.at(c.start), c.start_epoch_ms);
    }
}
