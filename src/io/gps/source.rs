//! GPS sources: a serial NMEA receiver, an NMEA log paced by its own time stamps, or the
//! simulator. Each sends the raw sentences, stamped with their arrival time, to the control
//! loop, which decodes them (so replay sees exactly the same lines). The channel is bounded:
//! when the control loop is too busy to take a line it is dropped and counted (a newer fix
//! follows within a second).

use crate::io::clock::Clock;
use crate::io::counter;
use crate::io::sim::SimWorld;
use crate::nmea::{Frame, Framer};
use std::io::{BufRead, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// What a GPS source counts.
#[derive(Debug, Default)]
pub struct GpsCounters {
    pub lines: AtomicU64,
    /// Sentences cut off (a receiver restart, a full line buffer).
    pub truncated: AtomicU64,
    /// NMEA lines the control loop was too busy to take.
    pub dropped: AtomicU64,
    /// The source is open (serial port or log file; the simulator at once).
    pub open: AtomicBool,
}

/// One NMEA line as received.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpsLine {
    pub t_ms: u64,
    pub line: String,
}

/// Sends the sentences the framer found.
fn forward(
    frames: &mut Vec<Frame>,
    clock: &Clock,
    tx: &mpsc::Sender<GpsLine>,
    counters: &GpsCounters,
) -> bool {
    let t_ms = clock.now_ms();
    for f in frames.drain(..) {
        match f {
            Frame::Sentence(line) => {
                counter::bump(&counters.lines);
                match tx.try_send(GpsLine { t_ms, line }) {
                    Ok(()) => {}
                    Err(mpsc::error::TrySendError::Full(_)) => counter::bump(&counters.dropped),
                    Err(mpsc::error::TrySendError::Closed(_)) => return false,
                }
            }
            Frame::Truncated => counter::bump(&counters.truncated),
        }
    }
    true
}

/// Reads a serial receiver until cancelled. An unplugged or failing port is reopened with
/// a growing delay (0.5 s to 5 s), never in a tight loop.
pub fn run_serial(
    path: PathBuf,
    baud: u32,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    counters: Arc<GpsCounters>,
    cancel: CancellationToken,
) {
    let mut backoff = Duration::from_millis(500);
    let mut frames = Vec::new();
    let mut buf = [0u8; 512];
    while !cancel.is_cancelled() {
        let port = serialport::new(path.to_string_lossy(), baud)
            .timeout(Duration::from_millis(100))
            .open();
        let mut port = match port {
            Ok(p) => {
                tracing::info!(path = %path.display(), baud, "GPS receiver opened");
                counter::set_flag(&counters.open, true);
                backoff = Duration::from_millis(500);
                p
            }
            Err(e) => {
                tracing::warn!(path = %path.display(), error = %e, retry_ms = backoff.as_millis() as u64, "GPS: cannot open the receiver");
                sleep_cancellable(backoff, &cancel);
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        let mut framer = Framer::new();
        while !cancel.is_cancelled() {
            match port.read(&mut buf) {
                Ok(0) => {
                    // A pty whose other end closed reads 0 bytes at once: wait, don't spin.
                    sleep_cancellable(Duration::from_millis(50), &cancel);
                }
                Ok(n) => {
                    framer.push(&buf[..n], &mut frames);
                    if !forward(&mut frames, &clock, &tx, &counters) {
                        return;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "GPS: read failed; reopening");
                    counter::set_flag(&counters.open, false);
                    sleep_cancellable(backoff, &cancel);
                    break;
                }
            }
        }
    }
}

fn sleep_cancellable(d: Duration, cancel: &CancellationToken) {
    let end = Instant::now() + d;
    while !cancel.is_cancelled() {
        let now = Instant::now();
        if now >= end {
            return;
        }
        std::thread::sleep((end - now).min(Duration::from_millis(50)));
    }
}

/// Milliseconds of the day of an NMEA time field (`hhmmss.sss`) of GGA, RMC, GLL or ZDA.
fn nmea_time_ms(line: &str) -> Option<u64> {
    let mut fields = line.split(',');
    let head = fields.next()?;
    let kind = head.get(head.len().checked_sub(3)?..)?;
    let field = match kind {
        "GGA" | "RMC" | "ZDA" => fields.next()?,
        "GLL" => fields.nth(4)?,
        _ => return None,
    };
    let (hms, frac) = field.split_once('.').unwrap_or((field, ""));
    if hms.len() != 6 || !hms.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n = |r: std::ops::Range<usize>| hms[r].parse::<u64>().ok();
    let ms_frac = format!("{frac:0<3}").get(..3)?.parse::<u64>().ok()?;
    Some(((n(0..2)? * 60 + n(2..4)?) * 60 + n(4..6)?) * 1000 + ms_frac)
}

/// A log line: `<t_ms>\t<line>` (a fixture's gps.log) or a bare NMEA line.
pub fn split_stamp(line: &str) -> (Option<u64>, &str) {
    match line.split_once('\t') {
        Some((t, rest)) if !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit()) => {
            (t.parse().ok(), rest)
        }
        _ => (None, line),
    }
}

/// Longest log line read whole: an NMEA sentence is at most 82 bytes and a fixture stamp
/// adds about 20, so anything longer is garbage; reading it is bounded by this (a file
/// without newlines cannot make the reader buffer without limit).
pub const MAX_LOG_LINE_BYTES: usize = 4096;

/// Longest wait between two lines of a paced log. A log whose time jumps further forward
/// (a receiver restarted, an edited or corrupt stamp) goes on after this wait, with the
/// jump logged, instead of putting the GPS thread to sleep for hours.
pub const MAX_LOG_GAP: Duration = Duration::from_secs(10);

/// Reads one line of at most [`MAX_LOG_LINE_BYTES`] into `raw`. `Ok(None)` at the end of
/// the file; `Ok(Some(false))` for an overlong line, whose rest is skipped up to its
/// newline in bounded reads.
fn read_log_line(reader: &mut impl BufRead, raw: &mut Vec<u8>) -> std::io::Result<Option<bool>> {
    raw.clear();
    let limit = MAX_LOG_LINE_BYTES as u64;
    if reader.by_ref().take(limit).read_until(b'\n', raw)? == 0 {
        return Ok(None);
    }
    if raw.len() < MAX_LOG_LINE_BYTES || raw.ends_with(b"\n") {
        return Ok(Some(true));
    }
    loop {
        raw.clear();
        if reader.by_ref().take(limit).read_until(b'\n', raw)? == 0 || raw.ends_with(b"\n") {
            raw.clear();
            return Ok(Some(false));
        }
    }
}

/// Plays an NMEA log until its end or cancellation. Stamped lines are paced by their
/// stamps; bare NMEA by the time fields of its sentences (a time going backwards, a
/// receiver restart or midnight, is not waited for). Binary noise and cut lines go through
/// the same framer as a serial port. A line longer than [`MAX_LOG_LINE_BYTES`] is skipped
/// and counted as truncated; a wait longer than [`MAX_LOG_GAP`] is cut to it and logged.
pub fn run_file(
    path: &Path,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    counters: Arc<GpsCounters>,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    play_file(path, clock, tx, counters, cancel, MAX_LOG_GAP)
}

/// [`run_file`] with the longest wait as a parameter (the tests use a short one).
fn play_file(
    path: &Path,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    counters: Arc<GpsCounters>,
    cancel: CancellationToken,
    max_gap: Duration,
) -> std::io::Result<()> {
    let file = std::fs::File::open(path)?;
    counter::set_flag(&counters.open, true);
    let mut reader = std::io::BufReader::new(file);
    let start = Instant::now();
    let mut first_stamp: Option<u64> = None;
    let mut last_time: Option<u64> = None;
    let mut offset = Duration::ZERO;
    // Log time skipped by cutting long waits to MAX_LOG_GAP.
    let mut skipped = Duration::ZERO;
    let mut framer = Framer::new();
    let mut frames = Vec::new();
    let mut raw = Vec::new();
    let mut line_no = 0u64;
    loop {
        if cancel.is_cancelled() {
            return Ok(());
        }
        line_no += 1;
        match read_log_line(&mut reader, &mut raw)? {
            None => break,
            Some(false) => {
                tracing::warn!(path = %path.display(), line = line_no, max_bytes = MAX_LOG_LINE_BYTES, "GPS log: overlong line skipped");
                counter::bump(&counters.truncated);
                continue;
            }
            Some(true) => {}
        }
        let text = String::from_utf8_lossy(&raw);
        let (stamp, body) = split_stamp(&text);
        let due = match stamp {
            Some(t) => {
                let t0 = *first_stamp.get_or_insert(t);
                Some(Duration::from_millis(t.saturating_sub(t0)))
            }
            None => nmea_time_ms(body.trim_start_matches('$')).map(|t| {
                if let Some(prev) = last_time.filter(|p| t > *p) {
                    offset += Duration::from_millis(t - prev);
                }
                last_time = Some(t);
                offset
            }),
        };
        if let Some(due) = due {
            // No `Instant` arithmetic with log times: a stamp near u64::MAX ms would
            // overflow it.
            let mut wait = due.saturating_sub(skipped).saturating_sub(start.elapsed());
            if wait > max_gap {
                tracing::warn!(
                    path = %path.display(),
                    line = line_no,
                    jump_s = wait.as_secs_f64(),
                    "GPS log: time jumps forward; waiting {} s instead",
                    max_gap.as_secs_f64()
                );
                skipped += wait - max_gap;
                wait = max_gap;
            }
            sleep_cancellable(wait, &cancel);
        }
        framer.push(body.as_bytes(), &mut frames);
        if stamp.is_some() && !body.ends_with('\n') {
            framer.push(b"\n", &mut frames);
        }
        if !forward(&mut frames, &clock, &tx, &counters) {
            return Ok(());
        }
    }
    framer.finish(&mut frames);
    forward(&mut frames, &clock, &tx, &counters);
    tracing::warn!(path = %path.display(), "GPS log ended; no more fixes");
    Ok(())
}

/// The simulated receiver: polls the simulator every 10 ms for due sentences.
pub async fn run_sim(
    sim: Arc<SimWorld>,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    counters: Arc<GpsCounters>,
    cancel: CancellationToken,
) {
    counter::set_flag(&counters.open, true);
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            _ = tick.tick() => {}
        }
        let t_ms = clock.now_ms();
        for line in sim.gps_lines(t_ms) {
            counter::bump(&counters.lines);
            let line = line.trim_end().to_string();
            if tx.try_send(GpsLine { t_ms, line }).is_err() {
                counter::bump(&counters.dropped);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plays `log` through `run_file` on a thread; returns the lines, the truncated count and
    /// the time taken (the thread is cancelled after `limit`).
    fn play(log: &[u8], name: &str, limit: Duration) -> (Vec<String>, u64, Duration) {
        play_with_gap(log, name, limit, MAX_LOG_GAP)
    }

    /// [`play`] with a cap on the waits other than [`MAX_LOG_GAP`].
    fn play_with_gap(
        log: &[u8],
        name: &str,
        limit: Duration,
        max_gap: Duration,
    ) -> (Vec<String>, u64, Duration) {
        let path = std::env::temp_dir().join(format!("odbot-gps-{}-{name}", std::process::id()));
        std::fs::write(&path, log).unwrap();
        let (tx, mut rx) = mpsc::channel(1024);
        let counters = Arc::new(GpsCounters::default());
        let cancel = CancellationToken::new();
        let t0 = Instant::now();
        let worker = {
            let (path, counters, cancel) = (path.clone(), counters.clone(), cancel.clone());
            std::thread::spawn(move || {
                play_file(&path, Clock::start(), tx, counters, cancel, max_gap)
            })
        };
        while !worker.is_finished() && t0.elapsed() < limit {
            std::thread::sleep(Duration::from_millis(10));
        }
        cancel.cancel();
        worker.join().unwrap().unwrap();
        let elapsed = t0.elapsed();
        let mut lines = Vec::new();
        while let Ok(l) = rx.try_recv() {
            lines.push(l.line);
        }
        std::fs::remove_file(&path).unwrap();
        let truncated = counters
            .truncated
            .load(std::sync::atomic::Ordering::Relaxed);
        (lines, truncated, elapsed)
    }

    const GGA: &str = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47";

    #[test]
    fn an_overlong_log_line_is_skipped_and_counted_and_the_next_line_follows() {
        let mut log = format!("{GGA}\n").into_bytes();
        // 8 MiB of printable bytes without a newline, then a newline and a good line.
        log.extend(std::iter::repeat_n(b'A', 8 << 20));
        log.extend_from_slice(format!("\n{GGA}\n").as_bytes());
        let (lines, truncated, _) = play(&log, "overlong", Duration::from_secs(20));
        assert_eq!(lines, [GGA, GGA]);
        assert_eq!(truncated, 1);
        // One line just under the bound is read whole (and is garbage to the framer only).
        let mut read = std::io::Cursor::new(vec![b'$'; MAX_LOG_LINE_BYTES - 1]);
        let mut raw = Vec::new();
        assert_eq!(read_log_line(&mut read, &mut raw).unwrap(), Some(true));
        assert_eq!(raw.len(), MAX_LOG_LINE_BYTES - 1);
    }

    #[test]
    fn a_huge_forward_jump_in_log_time_waits_at_most_the_cap() {
        // Stamped lines: the second is 2^63 ms later (an Instant cannot even hold that).
        let log = format!("1000\t{GGA}\n9223372036854775807\t{GGA}\n9223372036854775907\t{GGA}\n");
        // The cap is MAX_LOG_GAP (10 s) in the daemon; a short one keeps the test quick and
        // exercises the same cut.
        let gap = Duration::from_millis(300);
        let limit = gap + Duration::from_secs(20);
        let (lines, _, elapsed) = play_with_gap(log.as_bytes(), "jump", limit, gap);
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert!(elapsed >= gap, "{elapsed:?}");
        assert!(elapsed < gap + Duration::from_secs(5), "{elapsed:?}");
    }

    #[test]
    fn nmea_time_fields_become_milliseconds_of_the_day() {
        assert_eq!(
            nmea_time_ms("GPGGA,092750.25,5321.6802,N"),
            Some(34_070_250)
        );
        assert_eq!(nmea_time_ms("GNRMC,235959,A"), Some(86_399_000));
        assert_eq!(
            nmea_time_ms("GPGLL,4916.45,N,12311.12,W,225444,A"),
            Some(82_484_000)
        );
        assert_eq!(nmea_time_ms("GPGSA,A,3"), None);
        assert_eq!(nmea_time_ms("GPGGA,xx"), None);
        assert_eq!(nmea_time_ms("GGA"), None);
    }

    #[test]
    fn fixture_stamps_are_split_from_the_line() {
        assert_eq!(split_stamp("1200\t$GPGGA,1"), (Some(1200), "$GPGGA,1"));
        assert_eq!(split_stamp("$GPGGA,1"), (None, "$GPGGA,1"));
        assert_eq!(split_stamp("x\t$GP"), (None, "x\t$GP"));
    }
}
