//! The fuzz targets: one function per input parser, each fed arbitrary bytes. A target panics
//! only when the code under test panics or breaks a promise the target checks (an order that
//! is not total, a validated config whose periods do not convert, a line longer than its
//! framer's limit). Shared by the AFL++ harnesses (`fuzz/src/bin/*.rs`) and by
//! `tests/fuzz_corpus.rs`, which replays the kept corpus and every past crash in `cargo test`.

use std::cmp::Ordering;
use std::io::Cursor;

use odbot::config::{period_from_hz, period_from_secs, Config};
use odbot::control::controller::Limits;
use odbot::control::geo::{LatLon, LocalFrame};
use odbot::io::motor::protocol::{decode_reply, Framed, LineFramer};
use odbot::io::remote::command::{decode, DecodeContext};
use odbot::nmea::{self, Frame as NmeaFrame, MAX_SENTENCE_LEN};
use odbot::video::frames_dir::{frame_order, FrameDir};
use odbot::video::mjpeg::MjpegReader;
use odbot::video::y4m::Y4mReader;

/// A fuzz target: arbitrary bytes in, a panic only on a bug.
pub type Target = fn(&[u8]);

/// Every target, by the name its harness and corpus directory carry.
pub const TARGETS: &[(&str, Target)] = &[
    ("nmea", nmea),
    ("y4m", y4m),
    ("mjpeg", mjpeg),
    ("frame_names", frame_names),
    ("mqtt_command", mqtt_command),
    ("motor_reply", motor_reply),
    ("config", config),
];

/// Longest frame sequence a video target reads: enough to reach resync and end-of-stream
/// paths, few enough that one input stays fast.
const MAX_FRAMES: usize = 8;

/// The GPS receiver's byte stream: framing in two chunks split where the first byte says (the
/// framer keeps state across reads), then every sentence through the decoder.
pub fn nmea(data: &[u8]) {
    let split = data.first().map_or(0, |&b| usize::from(b)).min(data.len());
    let mut framer = nmea::Framer::new();
    let mut frames = Vec::new();
    framer.push(&data[..split], &mut frames);
    framer.push(&data[split..], &mut frames);
    for frame in frames {
        if let NmeaFrame::Sentence(line) = frame {
            assert!(
                line.len() <= MAX_SENTENCE_LEN,
                "a sentence of {} bytes passed the framer",
                line.len()
            );
            let _ = nmea::decode(&line);
        }
    }
    // The decoder on its own, for lines no framer would deliver (a file backend reads lines).
    if let Ok(text) = std::str::from_utf8(data) {
        for line in text.lines() {
            let _ = nmea::decode(line);
        }
    }
}

/// A Y4M file: the header and up to [`MAX_FRAMES`] frames, each decoded or refused.
pub fn y4m(data: &[u8]) {
    if let Ok(reader) = Y4mReader::new(Cursor::new(data), "fuzz.y4m") {
        // Errors are the answer for bad frames; the reader goes on after them.
        for frame in reader.take(MAX_FRAMES).flatten() {
            assert!(frame.image.width() > 0 && frame.image.height() > 0);
        }
    }
}

/// An MJPEG file: the JPEG splitter with its resync, and the bounded decoder.
pub fn mjpeg(data: &[u8]) {
    let reader = MjpegReader::new(Cursor::new(data), "fuzz.mjpeg");
    for frame in reader.take(MAX_FRAMES).flatten() {
        assert!(frame.image.width() > 0 && frame.image.height() > 0);
    }
}

/// A frame directory's file names: the input is a list of names separated by `/` (the one byte
/// besides NUL a name cannot hold; any other bytes, UTF-8 or not, are allowed). The order must
/// be total (a sort with a broken comparator panics since Rust 1.81), and the directory of those
/// files must open, list every frame file once and deliver each as an error (they are empty),
/// never a panic.
pub fn frame_names(data: &[u8]) {
    use std::os::unix::ffi::OsStrExt;

    let names: Vec<&[u8]> = data
        .split(|&b| b == b'/')
        .filter(|n| !n.is_empty() && !n.contains(&0) && *n != b"." && *n != b"..")
        .take(64)
        .collect();
    let lossy: Vec<String> = names
        .iter()
        .map(|n| String::from_utf8_lossy(n).into_owned())
        .collect();
    // The order checks are cubic in the names: on the first 24 only (the first campaign's
    // "hangs" of this target were this loop over 50-200 long names, not the code under test).
    let checked = &lossy[..lossy.len().min(24)];
    for a in checked {
        assert_eq!(frame_order(a, a), Ordering::Equal, "{a:?} against itself");
        for b in checked {
            let ab = frame_order(a, b);
            assert_eq!(ab, frame_order(b, a).reverse(), "{a:?} vs {b:?}");
            for c in checked {
                if ab != Ordering::Greater && frame_order(b, c) != Ordering::Greater {
                    assert_ne!(frame_order(a, c), Ordering::Greater, "{a:?} {b:?} {c:?}");
                }
            }
        }
    }

    let Some(dir) = scratch_dir() else { return };
    let mut made = 0usize;
    for name in &names {
        let path = dir.join(std::ffi::OsStr::from_bytes(name));
        // Too long for the file system (over 255 bytes) and the like: not the code under test.
        if std::fs::write(&path, b"").is_ok() {
            made += 1;
        }
    }
    if let Ok(frames) = FrameDir::open(&dir) {
        let listed = frames.files().len();
        assert!(listed <= made, "{listed} frames from {made} files");
        let mut seen = frames.files().to_vec();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), listed, "a file listed twice");
        let mut delivered = 0;
        for frame in frames.take(MAX_FRAMES * 8) {
            assert!(frame.is_err(), "an empty file decoded as a frame");
            delivered += 1;
        }
        assert_eq!(delivered, listed.min(MAX_FRAMES * 8));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// An empty directory of this process's own under the system's temporary directory.
fn scratch_dir() -> Option<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("odbot-fuzz-names-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).ok()?;
    Some(dir)
}

/// An MQTT command: the first byte picks the topic (the six the robot subscribes to, and one it
/// does not), the rest is the payload.
pub fn mqtt_command(data: &[u8]) {
    const TOPICS: [&str; 7] = [
        "drive",
        "mode",
        "estop",
        "estop/release",
        "waypoints",
        "heartbeat",
        "unknown",
    ];
    let Some((&pick, payload)) = data.split_first() else {
        return;
    };
    let topic = TOPICS[usize::from(pick) % TOPICS.len()];
    let ctx = DecodeContext::new(LocalFrame::new(LatLon::new(52.0, 13.0)), Limits::default());
    let _ = decode(topic, payload, &ctx);
}

/// The motor controller's reply stream (`$ODACK`, `$ODSTA`, garbage): the line framer in two
/// chunks, then every line through the reply decoder.
pub fn motor_reply(data: &[u8]) {
    const MAX_LINE: usize = 128;
    let split = data.first().map_or(0, |&b| usize::from(b)).min(data.len());
    let mut framer = LineFramer::new(MAX_LINE);
    let mut lines = Vec::new();
    framer.push(&data[..split], &mut lines);
    framer.push(&data[split..], &mut lines);
    for framed in lines {
        if let Framed::Line(line) = framed {
            assert!(line.len() <= MAX_LINE * 3, "{} bytes", line.len());
            let _ = decode_reply(&line);
        }
    }
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = decode_reply(text);
    }
}

/// A configuration file, with `--set`s after a NUL byte (one per line). A config the loader
/// accepts must give periods that convert (the daemon builds its timers from them) and the
/// control parameters.
pub fn config(data: &[u8]) {
    let (file, sets) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    let Ok(text) = std::str::from_utf8(file) else {
        return;
    };
    let sets: Vec<String> = String::from_utf8_lossy(sets)
        .lines()
        .map(str::to_owned)
        .collect();
    let Ok(cfg) = Config::parse(text, "fuzz.toml", &sets) else {
        return;
    };
    for (key, hz) in [
        ("control.rate_hz", cfg.control.rate_hz),
        ("motor.rate_hz", cfg.motor.rate_hz),
        ("mqtt.telemetry_hz", cfg.mqtt.telemetry_hz),
        ("camera.fps", cfg.camera.fps),
    ] {
        // camera.fps = 0 is "the file's own rate" for a file camera.
        if key == "camera.fps" && hz == 0.0 {
            continue;
        }
        assert!(period_from_hz(key, hz).is_ok(), "accepted {key} = {hz}");
    }
    for (key, s) in [
        ("log.summary_period_s", cfg.log.summary_period_s),
        ("mqtt.route_period_s", cfg.mqtt.route_period_s),
    ] {
        assert!(period_from_secs(key, s).is_ok(), "accepted {key} = {s}");
    }
    let _ = cfg.control_params();
    let _ = cfg.mqtt.socket_path();
}
