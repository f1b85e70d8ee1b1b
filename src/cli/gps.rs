//! `odbot gps SOURCE [--baud N] [--json]`: prints every position a GPS receiver (a serial
//! character device) or an NMEA log delivers, then the sentence counts. Logs may be plain
//! NMEA as a receiver wrote it, or a fixture's `gps.log` (`<t_ms><TAB><line>`); binary noise,
//! bad checksums and cut sentences are counted and skipped.

use super::{Classify, CliError};
use crate::nmea::{decode, Decoded, Frame, Framer, Stats};
use std::io::{Read, Write};
use std::path::Path;

/// Strips a fixture's `<t_ms>\t` prefix from each line, leaving raw NMEA bytes.
fn strip_fixture_stamps(bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len());
    for line in bytes.split_inclusive(|&b| b == b'\n') {
        let body = match line.iter().position(|&b| b == b'\t') {
            Some(tab) if tab > 0 && line[..tab].iter().all(u8::is_ascii_digit) => &line[tab + 1..],
            _ => line,
        };
        out.extend_from_slice(body);
    }
    out
}

fn is_char_device(path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        std::fs::metadata(path).is_ok_and(|m| m.file_type().is_char_device())
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        false
    }
}

/// Feeds frames to the decoder, printing positions; returns false when stdout is closed.
fn report(frames: &mut Vec<Frame>, stats: &mut Stats, json: bool, out: &mut impl Write) -> bool {
    for f in frames.drain(..) {
        let line = match f {
            Frame::Sentence(s) => s,
            Frame::Truncated => {
                stats.count(Err(crate::nmea::Reject::Truncated));
                continue;
            }
        };
        match decode(&line) {
            Ok(Decoded::Position(p)) => {
                stats.count(Ok(()));
                if !p.valid {
                    continue;
                }
                let text = if json {
                    serde_json::to_string(&p).unwrap_or_default()
                } else {
                    format!(
                        "{:<6} {} {:>13.8} {:>14.8}  fix {}  sats {}  hdop {}  {}",
                        p.sentence,
                        p.time.as_deref().unwrap_or("--:--:--.---"),
                        p.lat,
                        p.lon,
                        p.fix_quality.map_or("-".into(), |q| q.to_string()),
                        p.satellites.map_or("-".into(), |q| q.to_string()),
                        p.hdop.map_or("-".into(), |q| format!("{q:.1}")),
                        p.speed_mps.map_or(String::new(), |v| format!(
                            "{v:.2} m/s {:.1} deg",
                            p.course_deg.unwrap_or(0.0)
                        )),
                    )
                };
                if writeln!(out, "{text}").is_err() {
                    return false;
                }
            }
            Ok(Decoded::Other { .. } | Decoded::Heading { .. }) => stats.count(Ok(())),
            Err(r) => stats.count(Err(r)),
        }
    }
    true
}

fn print_summary(stats: &Stats, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::json!({ "summary": stats }));
    } else {
        println!(
            "{} sentences, {} used; rejected: {} checksum, {} truncated, {} unsupported, {} other",
            stats.sentences,
            stats.used,
            stats.rejected.checksum,
            stats.rejected.truncated,
            stats.rejected.unsupported,
            stats.rejected.other
        );
    }
    Ok(())
}

/// Runs the command on a log file or a serial device. A source that cannot be opened or read
/// is bad input (exit 2); a serial device that fails after it opened is a run-time failure
/// (exit 1).
pub fn run(source: &Path, baud: u32, json: bool) -> Result<(), CliError> {
    let mut framer = Framer::new();
    let mut frames = Vec::new();
    let mut stats = Stats::default();
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    if is_char_device(source) {
        let mut port = serialport::new(source.to_string_lossy(), baud)
            .timeout(std::time::Duration::from_millis(500))
            .open()
            .map_err(|e| anyhow::anyhow!("{}: cannot open serial port: {e}", source.display()))
            .bad_input()?;
        let mut buf = [0u8; 1024];
        loop {
            match port.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => framer.push(&buf[..n], &mut frames),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    return Err(CliError::Runtime(anyhow::anyhow!(
                        "{}: read error: {e}",
                        source.display()
                    )))
                }
            }
            if !report(&mut frames, &mut stats, json, &mut out) {
                break;
            }
        }
    } else {
        let bytes = std::fs::read(source)
            .map_err(|e| anyhow::anyhow!("{}: {e}", source.display()))
            .bad_input()?;
        framer.push(&strip_fixture_stamps(&bytes), &mut frames);
        framer.finish(&mut frames);
        report(&mut frames, &mut stats, json, &mut out);
    }
    framer.finish(&mut frames);
    report(&mut frames, &mut stats, json, &mut out);
    drop(out);
    print_summary(&stats, json).failed()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixture_stamps_are_stripped_and_plain_lines_kept() {
        let s = strip_fixture_stamps(b"1000\t$GPGGA,1*00\r\n$GPRMC,2*00\r\n12ab\tx\n");
        assert_eq!(s, b"$GPGGA,1*00\r\n$GPRMC,2*00\r\n12ab\tx\n".to_vec());
    }
}
