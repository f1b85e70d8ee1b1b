//! The motor task: sends the control loop's latest command to the motor backend (serial
//! `$ODDRV` line protocol, a recording mock, or the simulator).
//!
//! Timing: the command is re-sent every `1 / motor.rate_hz` (the controller stops by itself
//! after 250 ms of silence, so the daemon never goes silent while it runs), and a *changed*
//! command is sent at once rather than at the next period. The command arrives on a `watch`
//! (latest wins: a command superseded before it was sent is never sent).
//!
//! Freshness: the control loop hands over a command at every tick, changed or not. A command
//! older than `command_max_age_ms` means the loop has stalled (a blocked task, a deadlock, a
//! starved process); the task then sends stops instead of repeating the last command, with a
//! `failsafe` event, until a new command arrives. Without this a stalled loop would keep the
//! wheels turning until the watchdog killed the service, and for ever when run by hand.
//!
//! Failure: a write error is an event and a log line; the port is reopened with a delay that
//! doubles from `reconnect_min_ms` to `reconnect_max_ms` (never a tight loop), and sending
//! resumes with the then-latest command. On shutdown a stop is the last sentence.

use super::clock::Clock;
use super::sim::SimWorld;
use super::stats::Stats;
use crate::control::{Event, EventKind, MotorCommand};
use crate::io::motor::protocol::{decode_reply, encode_drive, Framed, LineFramer, Reply};
use serde::Serialize;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::runtime::Handle;
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;

/// Why a motor backend could not take a command.
#[derive(Debug, thiserror::Error)]
pub enum MotorError {
    #[error("{path}: cannot open: {reason}")]
    Open { path: String, reason: String },
    #[error("{path}: write failed: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("motor link is not open")]
    NotOpen,
}

/// A motor backend.
pub trait MotorSink: Send {
    fn describe(&self) -> String;
    /// (Re)opens the link; a no-op for backends without one.
    fn open(&mut self) -> Result<(), MotorError>;
    /// Sends one command with its sequence number at `t_ms`.
    fn send(&mut self, t_ms: u64, command: MotorCommand, seq: u32) -> Result<(), MotorError>;
}

/// The serial motor controller.
pub struct SerialMotor {
    path: PathBuf,
    baud: u32,
    port: Option<Box<dyn serialport::SerialPort>>,
    stats: Arc<Stats>,
    cancel: CancellationToken,
}

impl SerialMotor {
    pub fn new(path: &Path, baud: u32, stats: Arc<Stats>, cancel: CancellationToken) -> Self {
        Self {
            path: path.to_path_buf(),
            baud,
            port: None,
            stats,
            cancel,
        }
    }
}

/// Reads the controller's optional replies (ACK, status) and logs faults and battery.
fn read_replies(
    mut port: Box<dyn serialport::SerialPort>,
    stats: Arc<Stats>,
    cancel: CancellationToken,
) {
    let mut framer = LineFramer::new(128);
    let mut lines = Vec::new();
    let mut buf = [0u8; 256];
    let mut last_status = None;
    while !cancel.is_cancelled() {
        match port.read(&mut buf) {
            Ok(0) => std::thread::sleep(Duration::from_millis(20)),
            Ok(n) => framer.push(&buf[..n], &mut lines),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(_) => return, // the writer notices the broken link and reconnects
        }
        for l in lines.drain(..) {
            let Framed::Line(line) = l else { continue };
            match decode_reply(line.trim()) {
                Ok(Reply::Ack { .. }) => {
                    Stats::bump(&stats.motor_acks);
                    Stats::set_flag(&stats.motor_acked, true);
                }
                Ok(Reply::Status {
                    battery_mv,
                    fault_bits,
                }) => {
                    if last_status != Some(fault_bits) {
                        if fault_bits != 0 {
                            tracing::warn!(
                                battery_mv,
                                fault_bits,
                                "motor controller reports a fault"
                            );
                        } else {
                            tracing::info!(battery_mv, "motor controller status");
                        }
                        last_status = Some(fault_bits);
                    }
                }
                Err(e) => tracing::debug!(error = %e, "motor controller: unreadable reply"),
            }
        }
    }
}

impl MotorSink for SerialMotor {
    fn describe(&self) -> String {
        format!("serial {} at {} baud", self.path.display(), self.baud)
    }

    fn open(&mut self) -> Result<(), MotorError> {
        self.port = None;
        let port = serialport::new(self.path.to_string_lossy(), self.baud)
            .timeout(Duration::from_millis(100))
            .open()
            .map_err(|e| MotorError::Open {
                path: self.path.display().to_string(),
                reason: e.to_string(),
            })?;
        // ACKs count for arming only from this port's replies on.
        Stats::set_flag(&self.stats.motor_acked, false);
        if let Ok(reader) = port.try_clone() {
            let stats = self.stats.clone();
            let cancel = self.cancel.clone();
            let _ = std::thread::Builder::new()
                .name("motor-replies".into())
                .spawn(move || read_replies(reader, stats, cancel));
        }
        self.port = Some(port);
        Ok(())
    }

    fn send(&mut self, _t_ms: u64, command: MotorCommand, seq: u32) -> Result<(), MotorError> {
        let port = self.port.as_mut().ok_or(MotorError::NotOpen)?;
        let line = encode_drive(command, seq);
        let r = port.write_all(line.as_bytes()).and_then(|_| port.flush());
        r.map_err(|source| {
            self.port = None;
            MotorError::Write {
                path: self.path.display().to_string(),
                source,
            }
        })
    }
}

/// A command as the mock recorded it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RecordedCommand {
    pub t_ms: u64,
    pub seq: u32,
    pub speed_mps: f64,
    pub steer_deg: f64,
}

/// Every command the mock received, shared with whoever wants to look (tests, replay).
pub type MockLog = Arc<Mutex<Vec<RecordedCommand>>>;

/// The mock backend: records every command in memory (bounded: the oldest half is dropped
/// past `MOCK_MEMORY` entries) and, if configured, in a JSONL file.
pub struct MockMotor {
    log: MockLog,
    file: Option<std::io::BufWriter<std::fs::File>>,
    path: PathBuf,
}

/// Commands the mock keeps in memory (at 20 Hz, more than an hour).
const MOCK_MEMORY: usize = 100_000;

impl MockMotor {
    pub fn new(log: MockLog, path: &Path) -> Self {
        Self {
            log,
            file: None,
            path: path.to_path_buf(),
        }
    }
}

impl MotorSink for MockMotor {
    fn describe(&self) -> String {
        if self.path.as_os_str().is_empty() {
            "mock".into()
        } else {
            format!("mock recording to {}", self.path.display())
        }
    }

    fn open(&mut self) -> Result<(), MotorError> {
        if !self.path.as_os_str().is_empty() && self.file.is_none() {
            let f = std::fs::File::create(&self.path).map_err(|e| MotorError::Open {
                path: self.path.display().to_string(),
                reason: e.to_string(),
            })?;
            self.file = Some(std::io::BufWriter::new(f));
        }
        Ok(())
    }

    fn send(&mut self, t_ms: u64, command: MotorCommand, seq: u32) -> Result<(), MotorError> {
        let rec = RecordedCommand {
            t_ms,
            seq,
            speed_mps: command.speed_mps,
            steer_deg: command.steer_deg,
        };
        {
            let mut log = self.log.lock().unwrap_or_else(|p| p.into_inner());
            if log.len() >= MOCK_MEMORY {
                log.drain(..MOCK_MEMORY / 2);
            }
            log.push(rec);
        }
        if let Some(f) = &mut self.file {
            let line = serde_json::to_string(&rec).unwrap_or_default();
            writeln!(f, "{line}")
                .and_then(|_| f.flush())
                .map_err(|source| MotorError::Write {
                    path: self.path.display().to_string(),
                    source,
                })?;
        }
        Ok(())
    }
}

/// The simulator: the command drives the vehicle model.
pub struct SimMotor {
    pub sim: Arc<SimWorld>,
}

impl MotorSink for SimMotor {
    fn describe(&self) -> String {
        "sim (vehicle model)".into()
    }

    fn open(&mut self) -> Result<(), MotorError> {
        Ok(())
    }

    fn send(&mut self, t_ms: u64, command: MotorCommand, _seq: u32) -> Result<(), MotorError> {
        self.sim.set_command(t_ms, command);
        Ok(())
    }
}

/// Timing of the motor task.
#[derive(Clone, Copy, Debug)]
pub struct MotorTiming {
    pub rate_hz: f64,
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// A command older than this is not repeated: the task sends stops until a new one comes.
    pub command_max_age_ms: u64,
}

struct Link {
    seq: u32,
    up: bool,
    backoff: Duration,
    retry_at: Instant,
}

fn fault(events: &broadcast::Sender<Event>, clock: &Clock, detail: String) {
    // No receiver (MQTT off) is fine: the event is logged where it happens.
    let _ = events.send(Event {
        t_ms: clock.now_ms(),
        kind: EventKind::Fault,
        detail,
    });
}

impl Link {
    /// Sends, handling failure and reconnection; true when the command went out.
    fn send(
        &mut self,
        sink: &mut dyn MotorSink,
        timing: MotorTiming,
        clock: &Clock,
        command: MotorCommand,
        stats: &Stats,
        events: &broadcast::Sender<Event>,
    ) -> bool {
        if !self.up {
            if Instant::now() < self.retry_at {
                return false;
            }
            match sink.open() {
                Ok(()) => {
                    tracing::info!(motor = %sink.describe(), "motor link (re)connected");
                    self.up = true;
                    Stats::set_flag(&stats.motor_link_up, true);
                    self.backoff = Duration::from_millis(timing.reconnect_min_ms);
                }
                Err(e) => {
                    Stats::bump(&stats.motor_errors);
                    tracing::warn!(error = %e, retry_ms = self.backoff.as_millis() as u64, "motor link: reconnect failed");
                    fault(events, clock, format!("motor link: {e}"));
                    self.retry_at = Instant::now() + self.backoff;
                    self.backoff = (self.backoff * 2)
                        .min(Duration::from_millis(timing.reconnect_max_ms.max(1)));
                    return false;
                }
            }
        }
        match sink.send(clock.now_ms(), command, self.seq) {
            Ok(()) => {
                self.seq = self.seq.wrapping_add(1);
                Stats::bump(&stats.motor_writes);
                stats
                    .motor_stopped
                    .store(command == MotorCommand::STOP, Ordering::Release);
                true
            }
            Err(e) => {
                Stats::bump(&stats.motor_errors);
                tracing::error!(error = %e, retry_ms = self.backoff.as_millis() as u64, "motor link failed; reconnecting");
                fault(events, clock, format!("motor link: {e}"));
                self.up = false;
                Stats::set_flag(&stats.motor_link_up, false);
                self.retry_at = Instant::now() + self.backoff;
                false
            }
        }
    }
}

/// Runs the motor task until cancelled, then sends a stop.
#[allow(clippy::too_many_arguments)]
pub fn run(
    mut sink: Box<dyn MotorSink>,
    timing: MotorTiming,
    clock: Clock,
    mut orders: watch::Receiver<MotorCommand>,
    stats: Arc<Stats>,
    events: broadcast::Sender<Event>,
    handle: Handle,
    cancel: CancellationToken,
) {
    // Validation keeps motor.rate_hz in [5, 1000]; the checked conversion is the second
    // line (a period of 1 s at worst, still within the controller's failsafe restart).
    let period = crate::config::period_from_hz("motor.rate_hz", timing.rate_hz.max(1.0))
        .unwrap_or(Duration::from_secs(1));
    let mut link = Link {
        seq: 0,
        up: false,
        backoff: Duration::from_millis(timing.reconnect_min_ms),
        retry_at: Instant::now(),
    };
    tracing::info!(motor = %sink.describe(), rate_hz = timing.rate_hz, "motor task started");
    let mut last_sent: Option<MotorCommand> = None;
    let mut next = Instant::now();
    let max_age = Duration::from_millis(timing.command_max_age_ms);
    // When the control loop last handed over a command (none yet: the initial stop stands,
    // however long the daemon takes to start), and whether its silence has been reported.
    let mut fresh_at: Option<Instant> = None;
    let mut stale = false;
    loop {
        // Wake when the period is up, or just after the command grows too old, so the stop
        // goes out at once rather than at the next period.
        let expires = fresh_at
            .filter(|_| !stale)
            .map(|t| t + max_age + Duration::from_millis(1));
        let wake = expires.map_or(next, |e| e.min(next));
        let deadline = tokio::time::Instant::from_std(wake);
        let woke = handle.block_on(async {
            tokio::select! {
                _ = cancel.cancelled() => None,
                r = tokio::time::timeout_at(deadline, orders.changed()) => Some(r.map(|c| c.is_ok())),
            }
        });
        match woke {
            None | Some(Ok(false)) => break, // cancelled, or the control loop is gone
            Some(Ok(true)) => fresh_at = Some(Instant::now()),
            Some(Err(_)) => {} // the period ran out without a new command
        }
        let age = fresh_at.map_or(Duration::ZERO, |t| t.elapsed());
        let command = if age > max_age {
            if !stale {
                stale = true;
                let detail = format!(
                    "no command from the control loop for {} ms (limit {} ms): stopping the motors",
                    age.as_millis(),
                    max_age.as_millis()
                );
                tracing::error!("{detail}");
                let _ = events.send(Event {
                    t_ms: clock.now_ms(),
                    kind: EventKind::Failsafe,
                    detail,
                });
            }
            MotorCommand::STOP
        } else {
            if stale {
                stale = false;
                tracing::warn!("the control loop is commanding again");
            }
            *orders.borrow_and_update()
        };
        let due = Instant::now() >= next;
        if due || last_sent != Some(command) {
            if link.send(sink.as_mut(), timing, &clock, command, &stats, &events) {
                last_sent = Some(command);
            }
            // On schedule: keep the grid so a late wake-up does not lower the average rate;
            // after a change (sent early) or a long stall, restart the period from now.
            let now = Instant::now();
            next = if due && next + period > now {
                next + period
            } else {
                now + period
            };
        }
    }
    // The last sentence is a stop: a few tries, in case the link is just reconnecting.
    for _ in 0..3 {
        link.retry_at = Instant::now();
        if link.send(
            sink.as_mut(),
            timing,
            &clock,
            MotorCommand::STOP,
            &stats,
            &events,
        ) {
            tracing::info!("motor stopped");
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    tracing::error!("could not send the final stop; the controller stops by itself after 250 ms");
}
