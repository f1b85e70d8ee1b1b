//! The motor controller's health as its replies show it: the fault bits of its last `$ODSTA`
//! and whether it acknowledges (`$ODACK`) the sentences the motor thread writes. The reply
//! reader and the motor thread write it; the control loop reads it at every tick and the core
//! holds the robot while a fault stands (`Core::on_motor_fault`).

use crate::control::core::MotorFault;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// ACKs for any of the latest this many sentences count (older ones, or sequence numbers
/// never written, are ignored): at 20 Hz about three seconds.
const ACK_WINDOW: u32 = 64;

#[derive(Debug, Default)]
struct State {
    fault_bits: u32,
    /// The last sequence number written.
    written_seq: Option<u32>,
    /// The oldest moment still waiting for an ACK: when the first sentence after the last ACK
    /// (or ever) was written.
    unacked_since: Option<Instant>,
}

/// The shared health record.
#[derive(Debug)]
pub struct MotorHealth {
    state: Mutex<State>,
    /// `None`: ACKs are not required.
    ack_timeout: Option<Duration>,
}

impl MotorHealth {
    /// `ack_timeout_ms = 0`: ACKs are not required. The wait starts with the first sentence
    /// written (the daemon's start-up is not the controller's delay): a controller that
    /// never acknowledges is a fault one timeout after it.
    pub fn new(ack_timeout_ms: u64) -> Self {
        Self {
            state: Mutex::new(State::default()),
            ack_timeout: (ack_timeout_ms > 0).then(|| Duration::from_millis(ack_timeout_ms)),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The motor thread is writing the sentence `seq` at `at` (said before the write, so that
    /// an ACK read at once is not taken for one of a sentence never written).
    pub fn written(&self, seq: u32, at: Instant) {
        let mut s = self.lock();
        s.written_seq = Some(seq);
        s.unacked_since.get_or_insert(at);
    }

    /// The controller acknowledged `seq`; false when it is not one of the latest sentences
    /// written (then it is ignored).
    pub fn acked(&self, seq: u32) -> bool {
        let mut s = self.lock();
        let recent = s
            .written_seq
            .is_some_and(|w| w.wrapping_sub(seq) < ACK_WINDOW);
        if recent {
            s.unacked_since = None;
        }
        recent
    }

    /// The controller's `$ODSTA` fault bits.
    pub fn status(&self, fault_bits: u32) {
        self.lock().fault_bits = fault_bits;
    }

    /// The fault that stands at `now`, the controller's own first.
    pub fn fault(&self, now: Instant) -> Option<MotorFault> {
        let s = self.lock();
        if s.fault_bits != 0 {
            return Some(MotorFault::Reported {
                fault_bits: s.fault_bits,
            });
        }
        let limit = self.ack_timeout?;
        let waiting = s.unacked_since?;
        (now.saturating_duration_since(waiting) > limit).then_some(MotorFault::NoAck {
            limit_ms: limit.as_millis() as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_bits_stand_until_a_clear_status() {
        let h = MotorHealth::new(0);
        let now = Instant::now();
        assert_eq!(h.fault(now), None);
        h.status(0x4);
        assert_eq!(h.fault(now), Some(MotorFault::Reported { fault_bits: 4 }));
        h.status(0);
        assert_eq!(h.fault(now), None);
    }

    #[test]
    fn a_missing_ack_is_a_fault_only_when_acks_are_required() {
        let t0 = Instant::now();
        let late = t0 + Duration::from_millis(500);
        assert_eq!(MotorHealth::new(0).fault(late), None, "not required");
        let h = MotorHealth::new(200);
        assert_eq!(h.fault(late), None, "nothing written yet");
        // The first sentence is never acknowledged.
        h.written(6, t0);
        assert_eq!(h.fault(late), Some(MotorFault::NoAck { limit_ms: 200 }));
        h.written(7, t0);
        assert!(h.acked(7));
        assert_eq!(h.fault(late), None);
        // A sentence written and not acknowledged: a fault once the timeout has passed.
        h.written(8, late);
        assert_eq!(h.fault(late + Duration::from_millis(150)), None);
        assert_eq!(
            h.fault(late + Duration::from_millis(250)),
            Some(MotorFault::NoAck { limit_ms: 200 })
        );
        // An ACK of a sequence number never written does not count.
        assert!(!h.acked(9));
        assert!(h.fault(late + Duration::from_millis(250)).is_some());
        assert!(h.acked(8));
        assert_eq!(h.fault(late + Duration::from_millis(250)), None);
    }
}
