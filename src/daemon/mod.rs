//! The on-robot daemon (`odbot run`): wires the sources, perception, the control core and the
//! motor with tokio, as ARCHITECTURE.md draws it:
//!
//! ```text
//! camera thread ──watch (latest frame)──▶ perception thread ──mpsc(8)──▶ control loop ──orders──▶ motor thread
//! gps task ──mpsc(64) NMEA lines──────────────────────────────────────▶ control loop
//! remote (MQTT) ──mpsc──▶ control loop ──events broadcast(256) / telemetry watch──▶ remote
//! remote (MQTT), operator hook ──e-stop latch (direct)──────────────────────────▶ motor thread
//! motor replies ──health (faults, ACKs)──▶ control loop
//! ```
//!
//! An e-stop reaches the motor thread without the control loop (`orders`): the motors stop
//! even while the loop is busy or stalled; the loop still takes the e-stop as a command, and
//! only the loop releases it.
//!
//! Queues and what happens when they are full: the frame `watch` and the motor orders hold
//! only the latest value (a slow reader skips, never queues); perception results (8) and NMEA
//! lines (64) are dropped and counted when the control loop does not keep up; the events
//! broadcast (256) drops the oldest for a lagging reader; the decision-log writer (1024
//! lines) drops and counts.
//!
//! Blocking work runs on dedicated threads (camera capture and decoding, perception, serial
//! I/O), never on the reactor. The control loop ticks at `control.rate_hz` and also at once
//! when a perception result or an operator command arrives, so a frame never waits for the
//! next period. Shutdown (SIGTERM, SIGINT, mission complete, or a failed task) commands a
//! stop first and waits (100 ms at most) until the motor task has written it, then cancels
//! every task and awaits every thread and task (`tasks::Tracked`, 2 s for all), so the
//! MQTT link's `offline` and DISCONNECT are out before `run` returns; a panicked task stops
//! the motors and makes the daemon exit non-zero so that systemd restarts it.
//!
//! The modules follow that flow: [`run`] is `wiring` (which backends the config names, built
//! and started, the operator's inputs in `remote`, threads and tasks under `tasks`), then
//! `control_loop` (the select over the inputs, each handed to the pure [`core`] through
//! `Core::on_input`, and the tick's outputs), then [`shutdown`]. The device backends it
//! starts live in [`crate::io`] (camera capture, GPS sources, the motor link, the simulator),
//! the pure core in [`crate::control::core`]; [`perceive`] is the perception thread;
//! [`replay`] drives the same core from a fixture.

mod control_loop;
pub mod fixture;
pub mod journal;
pub mod latch;
pub mod latency;
pub mod perceive;
pub mod ready;
pub mod recorder;
mod remote;
pub mod replay;
pub mod shutdown;
mod signals;
pub mod stats;
pub mod systemd;
mod tasks;
pub mod thumbnails;
mod wiring;

pub use wiring::{core_settings, load_perception};

use self::stats::Stats;
use crate::config::Config;
use crate::control::Event;
use crate::io::camera::FrameSource;
use crate::io::gps::source::GpsLine;
use crate::io::motor::link::MockLog;
use std::sync::Arc;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

/// Why the daemon stopped, when it stopped cleanly.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The last waypoint was reached and `mission.exit_on_complete` is set.
    MissionComplete,
    /// SIGTERM or SIGINT.
    Signal(&'static str),
    /// The caller's cancellation token (library use, tests).
    Cancelled,
}

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// A configured input cannot be used (exit status 2).
    #[error("{0}")]
    Setup(String),
    /// A task failed or panicked while running (exit status 1; systemd restarts).
    #[error("{0}")]
    Failed(String),
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct Report {
    pub outcome: Outcome,
    /// The simulated vehicle's run, when the simulator was in use.
    pub sim: Option<crate::io::sim::SimOutcome>,
    pub latency: Option<latency::LatencySummary>,
}

/// An operator's input to the control loop (from MQTT, or a test).
pub use crate::control::core::RemoteInput;

/// Extension points for tests and library users: each replaces what the config names.
#[derive(Default)]
pub struct Hooks {
    /// A camera in place of the configured one.
    pub camera: Option<Box<dyn FrameSource>>,
    /// Where the mock motor records (otherwise a private log).
    pub mock_log: Option<MockLog>,
    /// Cancelling it shuts the daemon down like a signal.
    pub cancel: Option<CancellationToken>,
    /// Operator inputs (in addition to MQTT when enabled).
    pub remote: Option<mpsc::Receiver<RemoteInput>>,
    /// Receives every decision-trace record (as well as the configured log file).
    ///
    /// This tap and `gps_tap` and `remote_tap` are bounded by the caller (make them deep
    /// enough for what is read at the end, if the reader drains only then). The control loop
    /// never waits for one: a full tap misses the record, counted in
    /// `Stats::tap_records_dropped`; a closed one is ignored. So a slow or absent reader costs
    /// the loop nothing and never grows without bound.
    pub trace: Option<mpsc::Sender<crate::control::trace::TraceRecord>>,
    /// Receives every event.
    pub events: Option<broadcast::Sender<Event>>,
    /// Shared counters (for tests that look inside).
    pub stats: Option<Arc<Stats>>,
    /// Receives every camera frame as captured (the recorder). Bounded by the caller; a
    /// full tap drops the frame for the tap only and counts it in `Stats::tap_dropped`.
    pub frame_tap:
        Option<std::sync::mpsc::SyncSender<Arc<crate::io::camera::capture::CameraFrame>>>,
    /// Receives every NMEA line as the control loop takes it (the recorder). Bounded, as
    /// `trace` says.
    pub gps_tap: Option<mpsc::Sender<GpsLine>>,
    /// Receives every operator input with the time the control loop took it (the recorder).
    /// Bounded, as `trace` says.
    pub remote_tap: Option<mpsc::Sender<(u64, RemoteInput)>>,
    /// Test-only: while it holds `true` the control loop stops at the top of its next
    /// iteration (takes no input, hands the motor thread no command, feeds no watchdog), as
    /// a deadlocked or starved loop would, so that tests can show what the motor side does
    /// without it. Cancelling still ends the run. Not for production use.
    pub stall: Option<watch::Receiver<bool>>,
}

/// Runs the daemon until a signal, the end of the mission (when configured), the caller's
/// cancellation, or a failed task: the wiring starts every backend, the control loop runs,
/// shutdown stops the motors and awaits every task.
pub async fn run(cfg: Config, hooks: Hooks) -> Result<Report, DaemonError> {
    let wiring::Wired {
        mut control,
        teardown,
    } = wiring::start(&cfg, hooks)?;
    let outcome = control.run().await;
    teardown.finish(outcome, &mut control).await
}
