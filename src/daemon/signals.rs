//! SIGTERM and SIGINT as one stream. Installed before any task starts: a SIGTERM as soon as
//! `online` is out must reach the shutdown, not the default action (which ends the process
//! with no stop and no `offline`).

use super::DaemonError;
use tokio::signal::unix::{signal, Signal, SignalKind};

/// The two signals that shut the daemon down cleanly.
pub struct Signals {
    term: Signal,
    int: Signal,
}

impl Signals {
    pub fn new() -> Result<Self, DaemonError> {
        let f = |k| signal(k).map_err(|e| DaemonError::Failed(format!("signal handler: {e}")));
        Ok(Self {
            term: f(SignalKind::terminate())?,
            int: f(SignalKind::interrupt())?,
        })
    }

    /// The next of either, by name.
    pub async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.term.recv() => "SIGTERM",
            _ = self.int.recv() => "SIGINT",
        }
    }
}
