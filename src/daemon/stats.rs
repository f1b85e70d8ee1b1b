//! Counters shared by the daemon's tasks (atomics: written by one task, read by the summary
//! log and telemetry), and the capture-to-command latency window.

use super::latency::{LatencySummary, LatencyWindow};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

/// Latency samples kept for the percentiles (at 30 fps, the last ~34 s).
const LATENCY_WINDOW: usize = 1024;

#[derive(Debug)]
pub struct Stats {
    pub frames_captured: AtomicU64,
    pub frames_bad: AtomicU64,
    pub frames_processed: AtomicU64,
    pub perception_errors: AtomicU64,
    /// Perception results the control loop was too busy to take.
    pub results_dropped: AtomicU64,
    pub gps_lines: AtomicU64,
    pub gps_truncated: AtomicU64,
    /// NMEA lines the control loop was too busy to take.
    pub gps_dropped: AtomicU64,
    pub motor_writes: AtomicU64,
    pub motor_errors: AtomicU64,
    pub motor_acks: AtomicU64,
    /// Reply-reader threads running now (one per open serial connection at most).
    pub motor_reply_readers: AtomicU64,
    /// Whether the last command written to the motor controller was a stop (set by the
    /// motor task after each write; shutdown waits for it).
    pub motor_stopped: AtomicBool,
    /// The motor port is open: set by the motor task when an open succeeds, cleared when a
    /// write fails (arming and READY=1 wait for it).
    pub motor_link_up: AtomicBool,
    /// An `$ODACK` arrived since the motor port last opened.
    pub motor_acked: AtomicBool,
    /// The GPS source is open (serial port or log file; the simulator at once).
    pub gps_open: AtomicBool,
    pub trace_dropped: AtomicU64,
    /// Frames the recorder's tap was too slow to take.
    pub tap_dropped: AtomicU64,
    /// Trace records, NMEA lines and operator inputs a full tap (`Hooks::trace`, `gps_tap`,
    /// `remote_tap`) did not take.
    pub tap_records_dropped: AtomicU64,
    latency: Mutex<LatencyWindow>,
}

impl Default for Stats {
    fn default() -> Self {
        Self {
            frames_captured: AtomicU64::new(0),
            frames_bad: AtomicU64::new(0),
            frames_processed: AtomicU64::new(0),
            perception_errors: AtomicU64::new(0),
            results_dropped: AtomicU64::new(0),
            gps_lines: AtomicU64::new(0),
            gps_truncated: AtomicU64::new(0),
            gps_dropped: AtomicU64::new(0),
            motor_writes: AtomicU64::new(0),
            motor_errors: AtomicU64::new(0),
            motor_acks: AtomicU64::new(0),
            motor_reply_readers: AtomicU64::new(0),
            motor_stopped: AtomicBool::new(false),
            motor_link_up: AtomicBool::new(false),
            motor_acked: AtomicBool::new(false),
            gps_open: AtomicBool::new(false),
            trace_dropped: AtomicU64::new(0),
            tap_dropped: AtomicU64::new(0),
            tap_records_dropped: AtomicU64::new(0),
            latency: Mutex::new(LatencyWindow::new(LATENCY_WINDOW)),
        }
    }
}

impl Stats {
    pub fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Whether the last command the motor task wrote was a stop.
    pub fn motor_stopped(&self) -> bool {
        self.motor_stopped.load(Ordering::Acquire)
    }

    /// Reads a flag set by another task.
    pub fn flag(flag: &AtomicBool) -> bool {
        flag.load(Ordering::Acquire)
    }

    /// Sets a flag for the other tasks.
    pub fn set_flag(flag: &AtomicBool, value: bool) {
        flag.store(value, Ordering::Release);
    }

    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }

    pub fn record_latency(&self, ms: f64) {
        self.latency
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .record(ms);
    }

    pub fn latency(&self) -> Option<LatencySummary> {
        self.latency
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .summary()
    }
}
