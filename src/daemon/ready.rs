//! When the daemon tells systemd it has started (`READY=1`): once its devices are open, not
//! as soon as its tasks are spawned. A unit that reports started while the motor port is
//! still missing would let `systemctl start` (and whatever is ordered after the service)
//! believe the robot works.
//!
//! The devices: the camera has delivered a frame (good or bad: the device is open and
//! streaming; the file and V4L2 backends open theirs before the tasks start, the first frame
//! proves the capture runs), the motor link is open (the motor task's first open succeeded),
//! and the GPS source is open (serial port or log file). Until then the control loop runs as
//! usual (it holds the robot: nothing can arm without frames, fix and motor link). A device
//! that never opens leaves the service "activating" until systemd's `TimeoutStartSec` ends
//! it, and `Restart=on-failure` tries again; the daemon logs once, after
//! [`SLOW_START`], which devices it is still waiting for.

use super::stats::Stats;
use super::systemd::Notifier;
use crate::io::counter;
use std::time::{Duration, Instant};

/// How long the start may take before the daemon warns which devices are missing.
pub const SLOW_START: Duration = Duration::from_secs(5);

/// The devices not open yet, by name (empty: ready).
pub fn pending_devices(stats: &Stats) -> Vec<&'static str> {
    let mut pending = Vec::new();
    if counter::get(&stats.camera.captured) + counter::get(&stats.camera.bad) == 0 {
        pending.push("camera");
    }
    if !counter::flag(&stats.motor.link_up) {
        pending.push("motor");
    }
    if !counter::flag(&stats.gps.open) {
        pending.push("gps");
    }
    pending
}

/// Sends `READY=1` once, the first time every device is open.
#[derive(Debug)]
pub struct ReadyGate {
    started: Instant,
    sent: bool,
    warned: bool,
}

impl Default for ReadyGate {
    fn default() -> Self {
        Self {
            started: Instant::now(),
            sent: false,
            warned: false,
        }
    }
}

impl ReadyGate {
    /// Whether `READY=1` has gone out.
    pub fn is_ready(&self) -> bool {
        self.sent
    }

    /// Called from the control loop: notifies when the devices have become ready.
    pub fn poll(&mut self, stats: &Stats, notifier: &Notifier) {
        if self.sent {
            return;
        }
        let pending = pending_devices(stats);
        if pending.is_empty() {
            self.sent = true;
            tracing::info!(
                after_ms = self.started.elapsed().as_millis() as u64,
                "camera, motor link and GPS open: ready"
            );
            if let Err(e) = notifier.ready() {
                tracing::warn!(error = %e, "systemd notify (READY) failed");
            }
        } else if !self.warned && self.started.elapsed() >= SLOW_START {
            self.warned = true;
            tracing::warn!(
                waiting_for = ?pending,
                "devices not open yet: not reporting ready to systemd"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::Ordering;

    #[test]
    fn ready_needs_a_camera_frame_the_motor_link_and_the_gps_source() {
        let stats = Stats::default();
        assert_eq!(pending_devices(&stats), vec!["camera", "motor", "gps"]);
        stats.camera.bad.fetch_add(1, Ordering::Relaxed);
        counter::set_flag(&stats.gps.open, true);
        assert_eq!(pending_devices(&stats), vec!["motor"]);
        counter::set_flag(&stats.motor.link_up, true);
        assert!(pending_devices(&stats).is_empty());
        let mut gate = ReadyGate::default();
        gate.poll(&stats, &Notifier::disabled());
        assert!(gate.is_ready());
    }
}
