//! GPS sources: a serial NMEA receiver, an NMEA log paced by its own time stamps, or the
//! simulator. Each sends the raw sentences, stamped with their arrival time, to the control
//! loop, which decodes them (so replay sees exactly the same lines). The channel is bounded:
//! when the control loop is too busy to take a line it is dropped and counted (a newer fix
//! follows within a second).

use super::clock::Clock;
use super::sim::SimWorld;
use super::stats::Stats;
use crate::io::gps::nmea::{Frame, Framer};
use std::io::{BufRead, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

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
    stats: &Stats,
) -> bool {
    let t_ms = clock.now_ms();
    for f in frames.drain(..) {
        match f {
            Frame::Sentence(line) => {
                Stats::bump(&stats.gps_lines);
                match tx.try_send(GpsLine { t_ms, line }) {
                    Ok(()) => {}
                    Err(mpsc::error::TrySendError::Full(_)) => Stats::bump(&stats.gps_dropped),
                    Err(mpsc::error::TrySendError::Closed(_)) => return false,
                }
            }
            Frame::Truncated => Stats::bump(&stats.gps_truncated),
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
    stats: Arc<Stats>,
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
                    if !forward(&mut frames, &clock, &tx, &stats) {
                        return;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "GPS: read failed; reopening");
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

/// Plays an NMEA log until its end or cancellation. Stamped lines are paced by their
/// stamps; bare NMEA by the time fields of its sentences (a time going backwards, a
/// receiver restart or midnight, is not waited for). Binary noise and cut lines go through
/// the same framer as a serial port.
pub fn run_file(
    path: &Path,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    stats: Arc<Stats>,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let file = std::fs::File::open(path)?;
    let mut reader = std::io::BufReader::new(file);
    let start = Instant::now();
    let mut first_stamp: Option<u64> = None;
    let mut last_time: Option<u64> = None;
    let mut offset = Duration::ZERO;
    let mut framer = Framer::new();
    let mut frames = Vec::new();
    let mut raw = Vec::new();
    loop {
        if cancel.is_cancelled() {
            return Ok(());
        }
        raw.clear();
        if reader.read_until(b'\n', &mut raw)? == 0 {
            break;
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
            sleep_cancellable(
                (start + due).saturating_duration_since(Instant::now()),
                &cancel,
            );
        }
        framer.push(body.as_bytes(), &mut frames);
        if stamp.is_some() && !body.ends_with('\n') {
            framer.push(b"\n", &mut frames);
        }
        if !forward(&mut frames, &clock, &tx, &stats) {
            return Ok(());
        }
    }
    framer.finish(&mut frames);
    forward(&mut frames, &clock, &tx, &stats);
    tracing::warn!(path = %path.display(), "GPS log ended; no more fixes");
    Ok(())
}

/// The simulated receiver: polls the simulator every 10 ms for due sentences.
pub async fn run_sim(
    sim: Arc<SimWorld>,
    clock: Clock,
    tx: mpsc::Sender<GpsLine>,
    stats: Arc<Stats>,
    cancel: CancellationToken,
) {
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            _ = tick.tick() => {}
        }
        let t_ms = clock.now_ms();
        for line in sim.gps_lines(t_ms) {
            Stats::bump(&stats.gps_lines);
            let line = line.trim_end().to_string();
            if tx.try_send(GpsLine { t_ms, line }).is_err() {
                Stats::bump(&stats.gps_dropped);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
