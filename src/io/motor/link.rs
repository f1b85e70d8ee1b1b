//! The motor task: sends the control loop's latest command to the motor backend (serial
//! `$ODDRV` line protocol, a recording mock, or the simulator).
//!
//! Timing: the command is re-sent every `1 / motor.rate_hz` (the controller stops by itself
//! after 250 ms of silence, so the daemon never goes silent while it runs), and a *changed*
//! command is sent at once rather than at the next period. The command arrives through
//! [`orders`](super::orders) (latest wins: a command superseded before it was sent is never
//! sent), and the task waits on nothing else: no tokio timer, so a starved runtime cannot
//! delay it.
//!
//! E-stop: the e-stop sources engage the latch in `orders` directly; the task wakes, writes a
//! stop at once and sends only stops while it is latched, whatever the control loop
//! commands, until the loop releases it.
//!
//! Freshness: the control loop hands over a command at every tick, changed or not. A command
//! older than `command_max_age_ms` means the loop has stalled (a blocked task, a deadlock, a
//! starved process); the task then sends stops instead of repeating the last command, with a
//! `failsafe` event, until a new command arrives. Without this a stalled loop would keep the
//! wheels turning until the watchdog killed the service, and for ever when run by hand.
//!
//! Failure: a write error (a sentence that has not left the port within its bound counts) is
//! an event and a log line; the port is reopened with a delay that doubles from
//! `reconnect_min_ms` to `reconnect_max_ms` (never a tight loop), and sending resumes with the
//! then-latest command. On shutdown a stop is the last sentence. The serial controller's
//! replies feed [`MotorHealth`] (one reader thread per connection), which the control loop
//! turns into a hold.

use super::health::MotorHealth;
use super::orders::OrderInbox;
use crate::control::{Event, EventKind, MotorCommand};
use crate::io::clock::Clock;
use crate::io::counter;
use crate::io::motor::protocol::{decode_reply, encode_drive, Framed, LineFramer, Reply};
use crate::io::sim::SimWorld;
use serde::Serialize;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::runtime::Handle;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// What the motor task and its reply reader count and flag.
#[derive(Debug, Default)]
pub struct MotorCounters {
    pub writes: AtomicU64,
    pub errors: AtomicU64,
    pub acks: AtomicU64,
    /// Reply-reader threads running now (one per open serial connection at most).
    pub reply_readers: AtomicU64,
    /// Whether the last command written to the motor controller was a stop (set after each
    /// write; shutdown waits for it).
    pub stopped: AtomicBool,
    /// The motor port is open: set when an open succeeds, cleared when a write fails
    /// (arming and READY=1 wait for it).
    pub link_up: AtomicBool,
    /// An `$ODACK` arrived since the motor port last opened.
    pub acked: AtomicBool,
}

impl MotorCounters {
    /// Whether the last command written was a stop.
    pub fn stopped(&self) -> bool {
        counter::flag(&self.stopped)
    }
}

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
    /// The reply reader of the current connection: one per connection, stopped (and joined)
    /// before the next one starts.
    reader: Option<ReplyReader>,
    counters: Arc<MotorCounters>,
    health: Arc<MotorHealth>,
    cancel: CancellationToken,
}

/// A reply-reader thread and its stop flag.
struct ReplyReader {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<()>,
}

/// How long a read or write on the motor port may block, and the base of the drain bound.
const PORT_TIMEOUT: Duration = Duration::from_millis(100);

impl SerialMotor {
    pub fn new(
        path: &Path,
        baud: u32,
        counters: Arc<MotorCounters>,
        health: Arc<MotorHealth>,
        cancel: CancellationToken,
    ) -> Self {
        Self {
            path: path.to_path_buf(),
            baud,
            port: None,
            reader: None,
            counters,
            health,
            cancel,
        }
    }

    /// Tells the current reader to stop; `join` also waits for it (it notices within one
    /// read timeout).
    fn stop_reader(&mut self, join: bool) {
        if let Some(r) = &self.reader {
            r.stop.store(true, Ordering::Release);
        }
        if join {
            if let Some(r) = self.reader.take() {
                let _ = r.thread.join();
            }
        }
    }

    /// The longest a written sentence may wait in the port's output queue: the port timeout
    /// plus the sentence's time on the wire (10 bits a byte).
    fn drain_limit(&self, bytes: usize) -> Duration {
        let wire_ms = (bytes as u64 * 10 * 1000).div_ceil(u64::from(self.baud.max(1)));
        PORT_TIMEOUT + Duration::from_millis(wire_ms)
    }
}

impl Drop for SerialMotor {
    fn drop(&mut self) {
        self.stop_reader(true);
    }
}

/// Counts a running reader in `Stats::motor_reply_readers` for as long as it lives.
struct ReaderCount(Arc<MotorCounters>);

impl ReaderCount {
    fn new(counters: Arc<MotorCounters>) -> Self {
        counters.reply_readers.fetch_add(1, Ordering::AcqRel);
        Self(counters)
    }
}

impl Drop for ReaderCount {
    fn drop(&mut self) {
        self.0.reply_readers.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Reads the controller's replies (ACK, status) into the health record, logging faults and
/// battery, until its connection is replaced or closed (`stop`) or the daemon ends.
fn read_replies(
    mut port: Box<dyn serialport::SerialPort>,
    counters: Arc<MotorCounters>,
    health: Arc<MotorHealth>,
    stop: Arc<AtomicBool>,
    cancel: CancellationToken,
) {
    let _count = ReaderCount::new(counters.clone());
    let mut framer = LineFramer::new(128);
    let mut lines = Vec::new();
    let mut buf = [0u8; 256];
    let mut last_status = None;
    while !cancel.is_cancelled() && !stop.load(Ordering::Acquire) {
        match port.read(&mut buf) {
            Ok(0) => std::thread::sleep(Duration::from_millis(20)),
            Ok(n) => framer.push(&buf[..n], &mut lines),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(_) => return, // the writer notices the broken link and reconnects
        }
        for l in lines.drain(..) {
            let Framed::Line(line) = l else { continue };
            match decode_reply(line.trim()) {
                Ok(Reply::Ack { seq }) => {
                    counter::bump(&counters.acks);
                    counter::set_flag(&counters.acked, true);
                    if !health.acked(seq) {
                        tracing::debug!(
                            seq,
                            "motor controller: ACK of a sentence not written lately"
                        );
                    }
                }
                Ok(Reply::Status {
                    battery_mv,
                    fault_bits,
                }) => {
                    health.status(fault_bits);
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

/// Waits until the port's output queue is empty, at most `limit`: `flush()` on a serial port
/// is `tcdrain`, which has no timeout and blocks for ever on a port that cannot send (a line
/// held by flow control, a wedged adapter). A stuck port is a write error (then a reconnect),
/// not a hung motor thread.
fn drain_bounded(
    mut queued: impl FnMut() -> std::io::Result<u32>,
    limit: Duration,
) -> std::io::Result<()> {
    let deadline = Instant::now() + limit;
    loop {
        let n = queued()?;
        if n == 0 {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!(
                    "{n} bytes still queued after {} ms: the port is not sending",
                    limit.as_millis()
                ),
            ));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

impl MotorSink for SerialMotor {
    fn describe(&self) -> String {
        format!("serial {} at {} baud", self.path.display(), self.baud)
    }

    fn open(&mut self) -> Result<(), MotorError> {
        self.port = None;
        // The previous connection's reader ends before this one's starts: two readers on one
        // device would split its replies between them.
        self.stop_reader(true);
        let port = serialport::new(self.path.to_string_lossy(), self.baud)
            .timeout(PORT_TIMEOUT)
            .open()
            .map_err(|e| MotorError::Open {
                path: self.path.display().to_string(),
                reason: e.to_string(),
            })?;
        // ACKs count for arming only from this port's replies on.
        counter::set_flag(&self.counters.acked, false);
        match port.try_clone() {
            Ok(reader) => {
                let (counters, health, cancel) = (
                    self.counters.clone(),
                    self.health.clone(),
                    self.cancel.clone(),
                );
                let stop = Arc::new(AtomicBool::new(false));
                let flag = stop.clone();
                match std::thread::Builder::new()
                    .name("motor-replies".into())
                    .spawn(move || read_replies(reader, counters, health, flag, cancel))
                {
                    Ok(thread) => self.reader = Some(ReplyReader { stop, thread }),
                    Err(e) => tracing::warn!(error = %e, "motor controller replies not read"),
                }
            }
            Err(e) => tracing::warn!(error = %e, "motor controller replies not read"),
        }
        self.port = Some(port);
        Ok(())
    }

    fn send(&mut self, _t_ms: u64, command: MotorCommand, seq: u32) -> Result<(), MotorError> {
        let line = encode_drive(command, seq);
        let limit = self.drain_limit(line.len());
        let port = self.port.as_mut().ok_or(MotorError::NotOpen)?;
        // Before the write: over a fast line the ACK can be read before the write returns.
        self.health.written(seq, Instant::now());
        let r = port
            .write_all(line.as_bytes())
            .and_then(|_| drain_bounded(|| port.bytes_to_write().map_err(Into::into), limit));
        match r {
            Ok(()) => Ok(()),
            Err(source) => {
                self.port = None;
                // Not joined here: the motor thread goes on at once; `open` joins it.
                self.stop_reader(false);
                Err(MotorError::Write {
                    path: self.path.display().to_string(),
                    source,
                })
            }
        }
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
        counters: &MotorCounters,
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
                    counter::set_flag(&counters.link_up, true);
                    self.backoff = Duration::from_millis(timing.reconnect_min_ms);
                }
                Err(e) => {
                    counter::bump(&counters.errors);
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
                counter::bump(&counters.writes);
                counters
                    .stopped
                    .store(command == MotorCommand::STOP, Ordering::Release);
                true
            }
            Err(e) => {
                counter::bump(&counters.errors);
                tracing::error!(error = %e, retry_ms = self.backoff.as_millis() as u64, "motor link failed; reconnecting");
                fault(events, clock, format!("motor link: {e}"));
                self.up = false;
                counter::set_flag(&counters.link_up, false);
                self.retry_at = Instant::now() + self.backoff;
                false
            }
        }
    }
}

/// Runs the motor task until cancelled, then sends a stop. It waits on `inbox` alone (the
/// runtime `handle` only carries the watcher that closes the inbox on cancel), so its timing
/// does not depend on the runtime's timers or workers.
#[allow(clippy::too_many_arguments)]
pub fn run(
    mut sink: Box<dyn MotorSink>,
    timing: MotorTiming,
    clock: Clock,
    mut inbox: OrderInbox,
    counters: Arc<MotorCounters>,
    events: broadcast::Sender<Event>,
    handle: Handle,
    cancel: CancellationToken,
) {
    {
        let (closer, cancel) = (inbox.closer(), cancel.clone());
        handle.spawn(async move {
            cancel.cancelled().await;
            closer.close();
        });
    }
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
    let mut latched = false;
    loop {
        // Wake when the period is up, or just after the command grows too old, so the stop
        // goes out at once rather than at the next period; a hand-over or an e-stop wakes
        // it at once.
        let expires = fresh_at
            .filter(|_| !stale)
            .map(|t| t + max_age + Duration::from_millis(1));
        let wake = inbox.wait_until(expires.map_or(next, |e| e.min(next)));
        if wake.closed || cancel.is_cancelled() {
            break;
        }
        if wake.fresh {
            fresh_at = Some(Instant::now());
        }
        if wake.estop != latched {
            latched = wake.estop;
            if latched {
                tracing::error!("e-stop: stopping the motors directly; only stops until the control loop releases it");
            } else {
                tracing::warn!("e-stop released by the control loop");
            }
        }
        let age = fresh_at.map_or(Duration::ZERO, |t| t.elapsed());
        let command = if latched {
            // Whatever the loop commands (it may not have seen the e-stop yet).
            MotorCommand::STOP
        } else if age > max_age {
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
            wake.command
        };
        let due = Instant::now() >= next;
        if due || last_sent != Some(command) {
            if link.send(sink.as_mut(), timing, &clock, command, &counters, &events) {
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
            &counters,
            &events,
        ) {
            tracing::info!("motor stopped");
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    tracing::error!("could not send the final stop; the controller stops by itself after 250 ms");
}

#[cfg(test)]
mod tests {
    use super::*;
    use serialport::SerialPort;

    fn readers(counters: &MotorCounters) -> u64 {
        counters.reply_readers.load(Ordering::Acquire)
    }

    /// Polls `f` until true, at most 2 s.
    fn eventually(f: impl Fn() -> bool) -> bool {
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until {
            if f() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        f()
    }

    #[test]
    fn a_reconnected_serial_link_has_one_reply_reader_and_counts_each_reply_once() {
        let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave name");
        let counters = Arc::new(MotorCounters::default());
        let health = Arc::new(MotorHealth::new(0));
        let mut motor = SerialMotor::new(
            Path::new(&path),
            115_200,
            counters.clone(),
            health,
            CancellationToken::new(),
        );
        // Three connections in a row on a device that stays there (a reconnect after a
        // write error): the earlier readers end.
        for _ in 0..3 {
            motor.open().expect("open");
        }
        assert!(
            eventually(|| readers(&counters) == 1),
            "{}",
            readers(&counters)
        );
        std::thread::sleep(Duration::from_millis(200));
        assert_eq!(readers(&counters), 1, "one reader per connection");
        let body = "ODACK,7";
        let ack = format!(
            "${body}*{:02X}\r\n",
            crate::io::motor::protocol::checksum(body.as_bytes())
        );
        for _ in 0..10 {
            master.write_all(ack.as_bytes()).expect("write");
        }
        assert!(eventually(|| counter::get(&counters.acks) == 10));
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(counter::get(&counters.acks), 10, "each reply read once");
        drop(motor);
        assert_eq!(readers(&counters), 0, "the reader ends with its connection");
    }

    #[test]
    fn a_port_that_does_not_send_is_a_timely_write_error_not_a_hung_thread() {
        let t0 = Instant::now();
        let e = drain_bounded(|| Ok(25), Duration::from_millis(50)).expect_err("stuck");
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut);
        assert!(e.to_string().contains("25 bytes"), "{e}");
        let waited = t0.elapsed();
        assert!(
            waited >= Duration::from_millis(50) && waited < Duration::from_millis(500),
            "{waited:?}"
        );
        let mut queued = 3u32;
        let drained = drain_bounded(
            || {
                queued = queued.saturating_sub(1);
                Ok(queued)
            },
            Duration::from_millis(50),
        );
        assert!(drained.is_ok(), "{drained:?}");
        let gone = drain_bounded(
            || Err(std::io::Error::other("device gone")),
            Duration::from_millis(50),
        );
        assert!(gone.is_err());
    }
}
