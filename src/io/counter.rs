//! Counters and flags that a device task writes and other tasks read (the daemon's summary
//! log, telemetry, readiness, shutdown): relaxed atomics for counts, which only have to add
//! up, and acquire/release for flags, which other tasks act on.
//!
//! Each device family owns its set ([`CameraCounters`](super::camera::capture::CameraCounters),
//! [`GpsCounters`](super::gps::source::GpsCounters),
//! [`MotorCounters`](super::motor::link::MotorCounters)); the daemon's `Stats` holds one of
//! each beside its own, so a backend knows nothing of the daemon that runs it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Adds one.
pub fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// Adds `n` (bytes, microseconds).
pub fn add(counter: &AtomicU64, n: u64) {
    counter.fetch_add(n, Ordering::Relaxed);
}

/// The count so far.
pub fn get(counter: &AtomicU64) -> u64 {
    counter.load(Ordering::Relaxed)
}

/// Reads a flag set by another task.
pub fn flag(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Acquire)
}

/// Sets a flag for the other tasks.
pub fn set_flag(flag: &AtomicBool, value: bool) {
    flag.store(value, Ordering::Release);
}
