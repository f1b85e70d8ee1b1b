//! Counters shared by the daemon's tasks (atomics: written by one task, read by the summary
//! log and telemetry; each device's own set lives with its backend in `io`), and the
//! capture-to-command latency window.

use super::latency::{LatencySummary, LatencyWindow};
use crate::io::camera::capture::CameraCounters;
use crate::io::gps::source::GpsCounters;
use crate::io::motor::link::MotorCounters;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};

/// Latency samples kept for the percentiles (at 30 fps, the last ~34 s).
const LATENCY_WINDOW: usize = 1024;

/// The daemon's counts: one set per device (written by its backend in `io`) and the
/// pipeline's own.
#[derive(Debug)]
pub struct Stats {
    pub camera: Arc<CameraCounters>,
    pub gps: Arc<GpsCounters>,
    pub motor: Arc<MotorCounters>,
    pub frames_processed: AtomicU64,
    pub perception_errors: AtomicU64,
    /// Perception results the control loop was too busy to take.
    pub results_dropped: AtomicU64,
    pub trace_dropped: AtomicU64,
    /// Trace records, NMEA lines and operator inputs a full tap (`Hooks::trace`, `gps_tap`,
    /// `remote_tap`) did not take.
    pub tap_records_dropped: AtomicU64,
    latency: Mutex<LatencyWindow>,
}

impl Default for Stats {
    fn default() -> Self {
        Self {
            camera: Arc::default(),
            gps: Arc::default(),
            motor: Arc::default(),
            frames_processed: AtomicU64::new(0),
            perception_errors: AtomicU64::new(0),
            results_dropped: AtomicU64::new(0),
            trace_dropped: AtomicU64::new(0),
            tap_records_dropped: AtomicU64::new(0),
            latency: Mutex::new(LatencyWindow::new(LATENCY_WINDOW)),
        }
    }
}

impl Stats {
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
