//! systemd notification (placeholder until the sd_notify implementation lands).

use std::time::Duration;

/// Talks to systemd's notify socket.
pub struct Notifier;

impl Notifier {
    pub fn from_env() -> Self {
        Notifier
    }
    pub fn ready(&self) {}
    pub fn watchdog(&self) {}
    pub fn stopping(&self) {}
    pub fn watchdog_interval(&self) -> Option<Duration> {
        None
    }
}
