//! The control loop (`odbot run`): one `select!` over the inputs (signals, the caller's
//! cancel, task ends, operator inputs, perception results, NMEA lines, the periodic tick),
//! each handed to the pure core through [`Core::on_input`]; when its [`Wake`](crate::control::core::Wake)
//! says so, or at the period, one tick, whose command goes to the motor thread and whose
//! events, trace and telemetry go to their readers.
//!
//! What only the shell does stays here: the e-stop latch the motor side holds (`estop`), the
//! latch file, logging, the test taps, the capture-to-command latency, systemd's readiness,
//! watchdog and status.

use super::latch::LatchRecorder;
use super::signals::Signals;
use super::stats::Stats;
use super::tasks::WorkerExit;
use super::{ready, systemd, DaemonError, Outcome, RemoteInput};
use crate::config::{Config, MotorBackend};
use crate::control::arming;
use crate::control::core::{Core, Input, Taken, TickReport};
use crate::control::position::LineOutcome;
use crate::control::trace::TraceRecord;
use crate::control::{Command, Event, Mode, Perceived};
use crate::io::clock::Clock;
use crate::io::counter;
use crate::io::gps::source::GpsLine;
use crate::io::motor::health::MotorHealth;
use crate::io::motor::orders::{LatchFollower, Orders};
use crate::io::remote::telemetry::Telemetry;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

/// Everything the loop reads and writes, as the wiring built it.
pub(super) struct ControlLoop<'a> {
    pub cfg: &'a Config,
    pub clock: Clock,
    pub core: Core,
    pub stats: Arc<Stats>,
    // Inputs, in the select's order.
    pub signals: Signals,
    /// The caller's cancellation (`Hooks::cancel`).
    pub external: CancellationToken,
    pub exits: mpsc::UnboundedReceiver<WorkerExit>,
    pub remote: Option<mpsc::Receiver<RemoteInput>>,
    pub results: mpsc::Receiver<(Perceived, Instant)>,
    pub gps: mpsc::Receiver<GpsLine>,
    pub tick_period: Duration,
    /// The test hook (`Hooks::stall`).
    pub stall: Option<watch::Receiver<bool>>,
    // Outputs.
    pub motor: Orders,
    pub estop: LatchFollower,
    pub motor_health: Arc<MotorHealth>,
    pub latch_recorder: Option<LatchRecorder>,
    pub events: broadcast::Sender<Event>,
    /// The decision-log writer's queue; shutdown drops it so that the writer flushes and ends.
    pub trace_log: Option<std::sync::mpsc::SyncSender<String>>,
    pub telemetry: watch::Sender<Option<Telemetry>>,
    pub notifier: systemd::Notifier,
    pub summary_every: Option<Duration>,
    pub taps: Taps,
}

/// The test and recorder taps (`Hooks::trace`, `gps_tap`, `remote_tap`): bounded by the
/// caller, offered each record without waiting (see [`offer`]).
#[derive(Default)]
pub(super) struct Taps {
    pub trace: Option<mpsc::Sender<TraceRecord>>,
    pub gps: Option<mpsc::Sender<GpsLine>>,
    pub remote: Option<mpsc::Sender<(u64, RemoteInput)>>,
}

/// Hands `value` to `tap` if it has room: a full tap drops it and counts it in
/// `Stats::tap_records_dropped` (the loop never waits for a reader); a closed tap (its reader
/// gone) is no loss worth counting.
fn offer<T>(tap: &Option<mpsc::Sender<T>>, value: T, stats: &Stats) {
    if let Some(tap) = tap {
        if let Err(mpsc::error::TrySendError::Full(_)) = tap.try_send(value) {
            counter::bump(&stats.tap_records_dropped);
        }
    }
}

/// What woke the loop.
enum Woke {
    /// The run ends (a signal, the caller's cancel, a panicked task).
    Stop(Result<Outcome, DaemonError>),
    /// Tick now.
    Tick,
    /// Nothing to tick for (an NMEA line, a task that ended cleanly, the stall hook).
    Wait,
}

/// The loop's own clocks for systemd and the summary log, and the frame whose latency the
/// next tick closes.
struct Pacing {
    ready: ready::ReadyGate,
    last_watchdog: Instant,
    last_summary: Instant,
    /// `(frame, captured_at)` of the fresh result this tick acts on.
    pending_latency: Option<(u64, Instant)>,
}

impl ControlLoop<'_> {
    /// Runs until a signal, the caller's cancel, a panicked task or (with
    /// `mission.exit_on_complete`) the end of the mission.
    pub async fn run(&mut self) -> Result<Outcome, DaemonError> {
        // The first tick is at once: the robot commands a stop before any input arrives.
        let mut tick = tokio::time::interval(self.tick_period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        // READY=1 once the devices are open (see `ready`), polled after every tick.
        let mut pacing = Pacing {
            ready: ready::ReadyGate::default(),
            last_watchdog: Instant::now(),
            last_summary: Instant::now(),
            pending_latency: None,
        };
        loop {
            if let Some(gate) = &mut self.stall {
                // The test hook (`Hooks::stall`): wait here, commanding nothing, until released.
                if *gate.borrow() {
                    tokio::select! {
                        biased;
                        _ = self.external.cancelled() => return Ok(Outcome::Cancelled),
                        _ = gate.wait_for(|stalled| !*stalled) => {}
                    }
                }
            }
            match self.next_input(&mut tick, &mut pacing).await {
                Woke::Stop(outcome) => return outcome,
                Woke::Wait => continue,
                Woke::Tick => {}
            }
            if self.tick(&mut pacing) && self.cfg.mission.exit_on_complete {
                return Ok(Outcome::MissionComplete);
            }
        }
    }

    /// Waits for the next input and hands it to the core: the core's `on_input` says whether
    /// it ticks now (a new presence or an operator input acts at once; an NMEA line waits for
    /// the period).
    async fn next_input(&mut self, tick: &mut tokio::time::Interval, pacing: &mut Pacing) -> Woke {
        let clock = self.clock;
        tokio::select! {
            biased;
            sig = self.signals.recv() => Woke::Stop(Ok(Outcome::Signal(sig))),
            _ = self.external.cancelled() => Woke::Stop(Ok(Outcome::Cancelled)),
            // The test hook stalls the loop now, not after its next tick.
            _ = stall_requested(&mut self.stall) => Woke::Wait,
            Some(exit) = self.exits.recv() => {
                match exit.panicked {
                    Some(msg) => Woke::Stop(Err(DaemonError::Failed(format!("the {} task panicked: {msg}", exit.name)))),
                    None => {
                        tracing::warn!(task = exit.name, "task ended");
                        Woke::Wait
                    }
                }
            }
            Some(input) = recv_remote(&mut self.remote) => {
                let t_ms = clock.now_ms();
                if self.taps.remote.is_some() {
                    offer(&self.taps.remote, (t_ms, input.clone()), &self.stats);
                }
                if let RemoteInput::Command(c) = &input {
                    // Heartbeats come at 2 Hz or more: not worth a line each.
                    if *c == Command::Heartbeat {
                        tracing::trace!("operator heartbeat");
                    } else {
                        tracing::info!(command = ?c, "operator command");
                    }
                    if *c == Command::EstopEngage {
                        self.estop.taken();
                    }
                }
                woke(self.core.on_input(t_ms, Input::Remote(input)).tick_now)
            }
            Some((p, captured_at)) = self.results.recv() => {
                let wake = self.core.on_input(clock.now_ms(), Input::Perceived(p));
                if wake.taken == (Taken::Perceived { fresh: true }) {
                    pacing.pending_latency = Some((p.frame, captured_at));
                }
                woke(wake.tick_now)
            }
            Some(line) = self.gps.recv() => {
                // Stamped on arrival by the GPS source, not when the loop gets to it.
                let wake = self.core.on_input(line.t_ms, Input::Nmea(&line.line));
                offer(&self.taps.gps, line, &self.stats);
                if let Taken::Nmea(LineOutcome::Refused(r)) = &wake.taken {
                    tracing::debug!(reason = %r, "GPS fix refused");
                }
                woke(wake.tick_now)
            }
            _ = tick.tick() => Woke::Tick,
        }
    }

    /// One tick: the core's command to the motor thread, then everything that reports it.
    /// `true` when the mission completed in it.
    fn tick(&mut self, pacing: &mut Pacing) -> bool {
        let t_ms = self.clock.now_ms();
        let core = &mut self.core;
        core.on_motor_link(motor_link(self.cfg, &self.stats));
        core.on_motor_fault(t_ms, self.motor_health.fault(Instant::now()));
        let report = core.tick(t_ms);
        // The latch follows the mode: engaged for an estop the motor side has not seen (the
        // one restored from the latch file), released after the core's release.
        if self
            .estop
            .follow(report.output.snapshot.mode == Mode::Estop)
            == Some(false)
        {
            tracing::info!("e-stop released: the motor task takes the loop's commands again");
        }
        self.motor.send_replace(report.output.command);
        // After the command is out: the latch file follows the mode (a write is rare).
        if let Some(r) = &mut self.latch_recorder {
            if let Some(e) = r.observe(report.output.snapshot.mode) {
                tracing::error!(error = %e, "e-stop latch not recorded; retrying every tick");
            }
        }
        let stats = &self.stats;
        // Capture to command handed to the motor task, once per frame.
        if let Some((frame, captured_at)) = pacing.pending_latency.take() {
            if report.trace.frame == Some(frame) {
                stats.record_latency(captured_at.elapsed().as_secs_f64() * 1e3);
            }
        }
        for e in &report.output.events {
            tracing::info!(kind = e.kind.name(), detail = %e.detail, t_ms = e.t_ms, "event");
            let _ = self.events.send(e.clone());
        }
        if let Some(tx) = &self.trace_log {
            if tx.try_send(report.trace.to_line()).is_err() {
                counter::bump(&stats.trace_dropped);
            }
        }
        if self.taps.trace.is_some() {
            offer(&self.taps.trace, report.trace.clone(), stats);
        }
        if self.telemetry.receiver_count() > 0 {
            self.telemetry
                .send_replace(Some(telemetry(&self.core, &report, stats, t_ms)));
        }
        let notifier = &self.notifier;
        pacing.ready.poll(stats, notifier);
        if let Some(every) = notifier.watchdog_ping_period() {
            if pacing.last_watchdog.elapsed() >= every {
                if let Err(e) = notifier.watchdog() {
                    tracing::warn!(error = %e, "systemd watchdog notify failed");
                }
                pacing.last_watchdog = Instant::now();
            }
        }
        if let Some(every) = self.summary_every {
            if pacing.last_summary.elapsed() >= every {
                log_summary(&self.core, stats, &report.trace);
                let _ = notifier.status(&status_line(&self.core, stats, &report.trace));
                pacing.last_summary = Instant::now();
            }
        }
        report.mission_complete
    }
}

fn woke(tick_now: bool) -> Woke {
    if tick_now {
        Woke::Tick
    } else {
        Woke::Wait
    }
}

/// The motor link as the motor task reports it (ACKs exist only on the serial line).
fn motor_link(cfg: &Config, stats: &Stats) -> arming::MotorLink {
    arming::MotorLink {
        open: counter::flag(&stats.motor.link_up),
        acked: cfg.motor.backend != MotorBackend::Serial || counter::flag(&stats.motor.acked),
    }
}

/// The telemetry snapshot after a tick.
fn telemetry(core: &Core, report: &TickReport, stats: &Stats, t_ms: u64) -> Telemetry {
    let tr = core.tracker();
    let latency = stats.latency();
    let out = &report.output;
    Telemetry {
        t_ms,
        mode: out.snapshot.mode,
        lat: tr.latest.map(|l| l.lat_deg),
        lon: tr.latest.map(|l| l.lon_deg),
        fix_quality: tr.fix_quality,
        hdop: tr.hdop,
        heading_deg: tr.heading_deg(),
        speed_mps: Some(out.command.speed_mps),
        steer_deg: Some(out.command.steer_deg),
        presence: core.perceived().map(|p| p.presence.centre),
        avoiding: out.snapshot.avoiding,
        waypoint_index: out.snapshot.waypoint_index,
        waypoint_distance_m: out.snapshot.waypoint_distance_m,
        frame_age_ms: core.perceived().map(|p| t_ms.saturating_sub(p.captured_ms)),
        latency_p50_ms: latency.map(|l| l.p50_ms),
        latency_p99_ms: latency.map(|l| l.p99_ms),
    }
}

/// Returns once the test hook (`Hooks::stall`) asks for a stall; never without the hook.
async fn stall_requested(gate: &mut Option<watch::Receiver<bool>>) {
    match gate {
        Some(g) => {
            if g.wait_for(|stalled| *stalled).await.is_err() {
                std::future::pending::<()>().await;
            }
        }
        None => std::future::pending().await,
    }
}

async fn recv_remote(rx: &mut Option<mpsc::Receiver<RemoteInput>>) -> Option<RemoteInput> {
    match rx {
        Some(r) => match r.recv().await {
            Some(v) => Some(v),
            None => {
                *rx = None;
                std::future::pending().await
            }
        },
        None => std::future::pending().await,
    }
}

/// One line for `systemctl status`.
fn status_line(core: &Core, stats: &Stats, last: &TraceRecord) -> String {
    let p99 = stats
        .latency()
        .map_or("-".to_string(), |l| format!("{:.1} ms", l.p99_ms));
    format!(
        "mode {}, presence {}, {:.2} m/s, {} frames, latency p99 {p99}",
        core.mode(),
        last.presence.map_or("-".into(), |p| format!("{p:.2}")),
        last.speed_mps,
        counter::get(&stats.camera.captured),
    )
}

fn log_summary(core: &Core, stats: &Stats, last: &TraceRecord) {
    let l = stats.latency();
    tracing::info!(
        mode = %core.mode(),
        frames = counter::get(&stats.camera.captured),
        processed = counter::get(&stats.frames_processed),
        bad_frames = counter::get(&stats.camera.bad),
        presence = last.presence,
        avoiding = last.avoiding,
        speed_mps = last.speed_mps,
        steer_deg = last.steer_deg,
        waypoint = last.waypoint_index,
        nmea_lines = core.counters.nmea_lines,
        nmea_rejected = core.counters.nmea_rejected,
        latency_p50_ms = l.map(|l| l.p50_ms),
        latency_p99_ms = l.map(|l| l.p99_ms),
        "status"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_tap_drops_and_counts_and_a_closed_one_is_ignored() {
        let stats = Stats::default();
        let (tx, mut rx) = mpsc::channel(2);
        let tap = Some(tx);
        for i in 0..5u32 {
            offer(&tap, i, &stats);
        }
        assert_eq!(counter::get(&stats.tap_records_dropped), 3);
        assert_eq!((rx.try_recv().ok(), rx.try_recv().ok()), (Some(0), Some(1)));
        drop(rx);
        offer(&tap, 9, &stats);
        offer(&None::<mpsc::Sender<u32>>, 9, &stats);
        assert_eq!(counter::get(&stats.tap_records_dropped), 3);
    }
}
