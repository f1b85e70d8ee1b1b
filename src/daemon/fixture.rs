//! The hardware-in-the-loop fixture format (interfaces.md, "Fixtures"): its layout, its
//! readers and its writers. `daemon::recorder` (which writes the video as frames come) and
//! `daemon::replay` (which runs a fixture through the control core) both depend on this module,
//! not on each other.
//!
//! A fixture is a directory: the video (`frames/`, `video.mjpeg` or `video.y4m`) with
//! `frames.csv` (`frame,t_ms`: the camera's sequence number and arrival time of each video
//! entry, in order), `gps.log` (`<t_ms>\t<line>` per NMEA line the control loop took), the
//! optional `commands.jsonl` (`{"t_ms","topic","payload"}` per operator input), `fixture.toml`
//! (below) and `expected/trace.jsonl`. Reading checks all of it: a bad fixture is a
//! [`ReplayError::BadFixture`] naming the file and line, never a panic.
//!
//! `fixture.toml` keys: `[fixture]` `format` (1), `start_ms` (epoch ms of the recording's
//! first control tick: the virtual clock's origin and the phase of the periodic ticks),
//! `end_ms` (epoch ms of its last tick: replay ticks up to it), `video` (the video's name in
//! the directory), optional `description`, `recorded_with`, `sets` (the `--set`s given to
//! `record`, for information) and `fault` (what `hil-fixtures/inject.py` did to it); `[config]`
//! is the complete configuration of the recording with the mission resolved (origin and
//! waypoints, so replay needs no simulator). Replay's own `--set`s apply over `[config]`.

use super::RemoteInput;
use crate::config::Config;
use crate::control::trace::TraceRecord;
use crate::control::{Command, LocalFrame};
use std::path::{Path, PathBuf};

/// The fixture format version this module writes and reads.
pub const FIXTURE_FORMAT: i64 = 1;

/// Video names a fixture may use, in the order they are looked for.
pub const VIDEO_NAMES: [&str; 4] = ["frames", "video.mjpeg", "video.y4m", "video.mjpg"];

/// Why a fixture cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A missing file, a malformed line, a truncated video (exit status 2).
    #[error("{}{}: {why}", .file.display(), .line.map(|l| format!(":{l}")).unwrap_or_default())]
    BadFixture {
        file: PathBuf,
        line: Option<usize>,
        why: String,
    },
    /// The fixture's configuration or model cannot be used (exit status 2).
    #[error("{0}")]
    Setup(String),
    /// Re-recording the replay (`--record`) failed to write (exit status 1).
    #[error("recording the replay: {0}")]
    Record(#[from] RecordError),
}

impl ReplayError {
    pub(crate) fn at(file: &Path, line: Option<usize>, why: impl Into<String>) -> Self {
        ReplayError::BadFixture {
            file: file.to_path_buf(),
            line,
            why: why.into(),
        }
    }
}

/// One `frames.csv` row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameRow {
    pub frame: u64,
    pub t_ms: u64,
    /// Line in `frames.csv` (for messages).
    pub line: usize,
}

/// One `gps.log` line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpsRow {
    pub t_ms: u64,
    pub line: String,
}

/// One `commands.jsonl` line: an MQTT command (`cmd/...`), or the link going up or down
/// (topic `link`, payload `up`/`down`: an odbot extension, what the recorder sees of the
/// broker connection).
#[derive(Clone, Debug, PartialEq)]
pub struct CommandRow {
    pub t_ms: u64,
    pub topic: String,
    /// The payload as the broker delivered it (a JSON string's text, else the JSON text).
    pub payload: String,
    pub line: usize,
}

/// The `[fixture]` table of `fixture.toml`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixtureMeta {
    pub format: i64,
    pub start_ms: u64,
    pub end_ms: u64,
    pub video: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub recorded_with: String,
    #[serde(default)]
    pub sets: Vec<String>,
    #[serde(default)]
    pub fault: String,
    /// A recording still being written, or cut (`kill -9`, a full disk, a power cut): its
    /// line files may end in a partial line, which replay drops, and it has no golden trace.
    /// `odbot record` writes `true` while recording and the final `fixture.toml` without it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub interrupted: bool,
}

/// A fixture read and checked, ready to replay.
#[derive(Clone, Debug)]
pub struct Fixture {
    pub dir: PathBuf,
    pub meta: FixtureMeta,
    /// `[config]` with the replay's `--set`s applied.
    pub config: Config,
    pub frames: Vec<FrameRow>,
    pub gps: Vec<GpsRow>,
    pub commands: Vec<CommandRow>,
    /// Files of an interrupted recording whose partial last line was dropped.
    pub cut_files: Vec<PathBuf>,
}

impl Fixture {
    pub fn video_path(&self) -> PathBuf {
        self.dir.join(&self.meta.video)
    }

    pub fn golden_path(&self) -> PathBuf {
        golden_path(&self.dir)
    }

    /// Virtual duration of the recording.
    pub fn duration_ms(&self) -> u64 {
        self.meta.end_ms.saturating_sub(self.meta.start_ms)
    }
}

/// `DIR/expected/trace.jsonl`.
pub fn golden_path(dir: &Path) -> PathBuf {
    dir.join("expected").join("trace.jsonl")
}

fn read_text(path: &Path) -> Result<String, ReplayError> {
    let bytes = std::fs::read(path).map_err(|e| ReplayError::at(path, None, e.to_string()))?;
    // NMEA logs may carry binary noise: replace, never refuse, as a serial port would.
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// The part of an interrupted recording's line file that its writer finished: up to the last
/// line end (a recording cut mid-write leaves a partial line after it). `None` when nothing
/// was cut. A finished fixture keeps every line: a missing last line end is not a cut there.
fn finished_part(text: &str, interrupted: bool) -> Option<&str> {
    if !interrupted || text.is_empty() || text.ends_with('\n') {
        return None;
    }
    Some(text.rfind('\n').map_or("", |i| &text[..=i]))
}

/// Reads a line file of the fixture in `dir`, without the partial last line of an
/// interrupted recording (noted in `cut`).
fn read_lines_file(
    path: &Path,
    interrupted: bool,
    cut: &mut Vec<PathBuf>,
) -> Result<String, ReplayError> {
    let text = read_text(path)?;
    Ok(match finished_part(&text, interrupted) {
        Some(part) => {
            cut.push(path.to_path_buf());
            part.to_string()
        }
        None => text,
    })
}

/// Lines with their 1-based numbers, without line ends; blank lines skipped.
fn lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(|(_, l)| !l.trim().is_empty())
}

/// Reads `fixture.toml`; returns the meta and the `[config]` table as TOML text.
fn read_meta(dir: &Path) -> Result<(FixtureMeta, String), ReplayError> {
    let path = dir.join("fixture.toml");
    let text = read_text(&path)?;
    let line_of = |e: &toml::de::Error| {
        e.span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1)
    };
    let mut table: toml::Table = toml::from_str(&text)
        .map_err(|e| ReplayError::at(&path, line_of(&e), e.message().to_string()))?;
    let meta = table
        .remove("fixture")
        .ok_or_else(|| ReplayError::at(&path, None, "no [fixture] table"))?;
    let meta: FixtureMeta = meta
        .try_into()
        .map_err(|e: toml::de::Error| ReplayError::at(&path, None, format!("[fixture]: {e}")))?;
    if meta.format != FIXTURE_FORMAT {
        return Err(ReplayError::at(
            &path,
            None,
            format!(
                "[fixture] format {} (this odbot reads {FIXTURE_FORMAT})",
                meta.format
            ),
        ));
    }
    if meta.end_ms < meta.start_ms {
        return Err(ReplayError::at(
            &path,
            None,
            "[fixture] end_ms is before start_ms",
        ));
    }
    let config = match table.remove("config") {
        Some(t @ toml::Value::Table(_)) => toml::to_string(&t)
            .map_err(|e| ReplayError::at(&path, None, format!("[config]: {e}")))?,
        Some(_) => return Err(ReplayError::at(&path, None, "[config] is not a table")),
        None => return Err(ReplayError::at(&path, None, "no [config] table")),
    };
    if let Some(k) = table.keys().next() {
        return Err(ReplayError::at(&path, None, format!("unknown table [{k}]")));
    }
    Ok((meta, config))
}

/// What `fixture.toml` holds, in its order: `[fixture]`, then `[config.*]`.
#[derive(serde::Serialize)]
struct FixtureFile<'a> {
    fixture: &'a FixtureMeta,
    config: &'a Config,
}

/// The text of `fixture.toml`: `[fixture]` from `meta`, `[config.*]` from `config` (written by
/// the `toml` crate, which writes floats with a decimal point, so they stay floats).
pub fn fixture_toml(meta: &FixtureMeta, config: &Config) -> Result<String, String> {
    // The fixture names the model it was recorded with, so a later change of the default
    // model does not change what its replay means.
    let mut config = config.clone();
    if config.perception.model.is_empty() {
        config.perception.model = crate::perception::model::DEFAULT_MODEL_NAME.to_string();
    }
    let body = toml::to_string(&FixtureFile {
        fixture: meta,
        config: &config,
    })
    .map_err(|e| e.to_string())?;
    Ok(format!(
        "# odbot hardware-in-the-loop fixture, written by `odbot record`.\n\
         # Keys: see the module doc of src/daemon/fixture.rs and README \"Hardware-in-the-loop fixtures\".\n\
         {body}"
    ))
}

/// Reads a `commands.jsonl` file (a fixture's, or the operator script of `odbot record`).
pub fn read_commands_file(path: &Path) -> Result<Vec<CommandRow>, ReplayError> {
    let text = read_text(path)?;
    parse_commands(path, &text)
}

fn read_frames(
    dir: &Path,
    interrupted: bool,
    cut: &mut Vec<PathBuf>,
) -> Result<Vec<FrameRow>, ReplayError> {
    let path = dir.join("frames.csv");
    let text = read_lines_file(&path, interrupted, cut)?;
    let mut rows: Vec<FrameRow> = Vec::new();
    let mut header = false;
    for (n, l) in lines(&text) {
        if !header {
            if l.trim() != "frame,t_ms" {
                return Err(ReplayError::at(
                    &path,
                    Some(n),
                    format!("expected the header frame,t_ms, got {l:?}"),
                ));
            }
            header = true;
            continue;
        }
        let bad = || {
            ReplayError::at(
                &path,
                Some(n),
                format!("expected <frame>,<t_ms>, got {l:?}"),
            )
        };
        let (f, t) = l.split_once(',').ok_or_else(bad)?;
        let frame: u64 = f.trim().parse().map_err(|_| bad())?;
        let t_ms: u64 = t.trim().parse().map_err(|_| bad())?;
        if let Some(prev) = rows.last().copied() {
            if frame <= prev.frame || t_ms < prev.t_ms {
                return Err(ReplayError::at(
                    &path,
                    Some(n),
                    "frames and times must increase from line to line",
                ));
            }
        }
        rows.push(FrameRow {
            frame,
            t_ms,
            line: n,
        });
    }
    if !header {
        return Err(ReplayError::at(&path, None, "empty (no header frame,t_ms)"));
    }
    Ok(rows)
}

fn read_gps(
    dir: &Path,
    interrupted: bool,
    cut: &mut Vec<PathBuf>,
) -> Result<Vec<GpsRow>, ReplayError> {
    let path = dir.join("gps.log");
    let text = read_lines_file(&path, interrupted, cut)?;
    let mut rows: Vec<GpsRow> = Vec::new();
    for (n, l) in lines(&text) {
        let (stamp, body) = crate::io::gps::source::split_stamp(l);
        let t_ms = stamp.ok_or_else(|| {
            ReplayError::at(
                &path,
                Some(n),
                "expected <t_ms><TAB><NMEA line> (no time stamp)",
            )
        })?;
        if rows.last().is_some_and(|r| t_ms < r.t_ms) {
            return Err(ReplayError::at(&path, Some(n), "time goes backwards"));
        }
        rows.push(GpsRow {
            t_ms,
            line: body.to_string(),
        });
    }
    Ok(rows)
}

fn read_commands(
    dir: &Path,
    interrupted: bool,
    cut: &mut Vec<PathBuf>,
) -> Result<Vec<CommandRow>, ReplayError> {
    let path = dir.join("commands.jsonl");
    if !path.exists() {
        return Ok(Vec::new()); // optional
    }
    let text = read_lines_file(&path, interrupted, cut)?;
    parse_commands(&path, &text)
}

fn parse_commands(path: &Path, text: &str) -> Result<Vec<CommandRow>, ReplayError> {
    let mut rows: Vec<CommandRow> = Vec::new();
    for (n, l) in lines(text) {
        let v: serde_json::Value = serde_json::from_str(l)
            .map_err(|e| ReplayError::at(path, Some(n), format!("not JSON: {e}")))?;
        let bad = |why: &str| ReplayError::at(path, Some(n), why.to_string());
        let t_ms = v
            .get("t_ms")
            .and_then(|t| t.as_u64())
            .ok_or_else(|| bad("t_ms missing or not a non-negative integer"))?;
        let topic = v
            .get("topic")
            .and_then(|t| t.as_str())
            .ok_or_else(|| bad("topic missing or not a string"))?
            .to_string();
        let payload = match v.get("payload") {
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(other) => other.to_string(),
            None => return Err(bad("payload missing")),
        };
        if !(topic.starts_with("cmd/") || topic == "link") {
            return Err(bad("topic must be cmd/<name> or link"));
        }
        if topic == "link" && payload != "up" && payload != "down" {
            return Err(bad("a link payload is up or down"));
        }
        if rows.last().is_some_and(|r| t_ms < r.t_ms) {
            return Err(bad("time goes backwards"));
        }
        rows.push(CommandRow {
            t_ms,
            topic,
            payload,
            line: n,
        });
    }
    Ok(rows)
}

/// Reads and checks a fixture directory; `sets` apply over its `[config]`.
pub fn load(dir: &Path, sets: &[String]) -> Result<Fixture, ReplayError> {
    if !dir.is_dir() {
        return Err(ReplayError::at(dir, None, "not a fixture directory"));
    }
    let (meta, config_text) = read_meta(dir)?;
    let name = format!("{} [config]", dir.join("fixture.toml").display());
    let config =
        Config::parse(&config_text, &name, sets).map_err(|e| ReplayError::Setup(e.to_string()))?;
    let video = dir.join(&meta.video);
    if !video.exists() {
        return Err(ReplayError::at(
            &video,
            None,
            "missing (fixture.toml names it)",
        ));
    }
    let mut cut_files = Vec::new();
    let interrupted = meta.interrupted;
    Ok(Fixture {
        dir: dir.to_path_buf(),
        frames: read_frames(dir, interrupted, &mut cut_files)?,
        gps: read_gps(dir, interrupted, &mut cut_files)?,
        commands: read_commands(dir, interrupted, &mut cut_files)?,
        cut_files,
        meta,
        config,
    })
}

/// Whether the fixture in `dir` is an interrupted recording (`[fixture] interrupted`).
pub fn is_interrupted(dir: &Path) -> Result<bool, ReplayError> {
    read_meta(dir).map(|(meta, _)| meta.interrupted)
}

/// Reads a trace file (the golden one).
pub fn read_trace(path: &Path) -> Result<Vec<TraceRecord>, ReplayError> {
    let text = read_text(path)?;
    lines(&text)
        .map(|(n, l)| {
            serde_json::from_str::<TraceRecord>(l)
                .map_err(|e| ReplayError::at(path, Some(n), format!("not a trace record: {e}")))
        })
        .collect()
}

/// The trace as JSONL text.
pub fn trace_text(trace: &[TraceRecord]) -> String {
    let mut s = String::new();
    for r in trace {
        s.push_str(&r.to_line());
        s.push('\n');
    }
    s
}

/// Why a fixture could not be written (the path and the reason).
#[derive(Debug, thiserror::Error)]
#[error("{}: {why}", .path.display())]
pub struct RecordError {
    pub path: PathBuf,
    pub why: String,
}

pub(crate) fn err(path: &Path, why: impl std::fmt::Display) -> RecordError {
    RecordError {
        path: path.to_path_buf(),
        why: why.to_string(),
    }
}

/// The entries of a fixture directory that its writers make (directories first).
pub const FIXTURE_ENTRIES: [&str; 8] = [
    "frames",
    "expected",
    "frames.csv",
    "gps.log",
    "commands.jsonl",
    "fixture.toml",
    "video.mjpeg",
    "video.y4m",
];

/// Removes what an earlier recording left in `out` (only the fixture's own files).
pub fn clear_fixture(out: &Path) -> Result<(), RecordError> {
    std::fs::create_dir_all(out).map_err(|e| err(out, e))?;
    for name in FIXTURE_ENTRIES {
        let p = out.join(name);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).map_err(|e| err(&p, e))?;
        } else if p.exists() {
            std::fs::remove_file(&p).map_err(|e| err(&p, e))?;
        }
    }
    Ok(())
}

/// The MQTT message that carries an operator input (the inverse of the decoder).
pub fn encode_input(t_ms: u64, input: &RemoteInput, frame: &LocalFrame) -> serde_json::Value {
    use serde_json::json;
    let (topic, payload) = match input {
        RemoteInput::LinkUp => ("link", json!("up")),
        RemoteInput::LinkDown => ("link", json!("down")),
        RemoteInput::Command(c) => match c {
            Command::EstopEngage => ("cmd/estop", json!("engage")),
            Command::EstopRelease => ("cmd/estop", json!("release")),
            Command::SetMode(m) => ("cmd/mode", json!(m.name())),
            Command::Drive {
                speed_mps,
                steer_deg,
                ttl_ms,
                seq,
            } => {
                let mut o = json!({"speed_mps": speed_mps, "steer_deg": steer_deg});
                if let Some(map) = o.as_object_mut() {
                    if let Some(t) = ttl_ms {
                        map.insert("ttl_ms".into(), json!(t));
                    }
                    if let Some(n) = seq {
                        map.insert("seq".into(), json!(n));
                    }
                }
                ("cmd/drive", o)
            }
            Command::Waypoints(w) => (
                "cmd/waypoints",
                serde_json::Value::Array(
                    w.iter()
                        .map(|p| {
                            let ll = frame.to_latlon(*p);
                            json!({"lat": ll.lat_deg, "lon": ll.lon_deg})
                        })
                        .collect(),
                ),
            ),
            Command::Heartbeat => ("cmd/heartbeat", json!("")),
        },
    };
    json!({"t_ms": t_ms, "topic": topic, "payload": payload})
}

/// Everything of a fixture but its video (already written, by `daemon::recorder`) and its
/// golden trace.
pub struct FixtureText<'a> {
    /// `(sequence number, arrival ms)` of each frame the video holds.
    pub frames: &'a [(u64, u64)],
    /// `(arrival ms, line)` of each NMEA line.
    pub gps: &'a [(u64, String)],
    /// `(arrival ms, input)` of each operator input.
    pub inputs: &'a [(u64, RemoteInput)],
    pub frame: &'a LocalFrame,
    pub meta: &'a FixtureMeta,
    /// As the fixture's `fixture.toml` gives it.
    pub config: &'a Config,
}

/// Writes `frames.csv`, `gps.log`, `commands.jsonl` (when there are inputs) and
/// `fixture.toml` into `out`.
pub fn write_fixture(out: &Path, f: &FixtureText) -> Result<(), RecordError> {
    let mut csv = String::from("frame,t_ms\n");
    for (seq, t) in f.frames {
        csv.push_str(&format!("{seq},{t}\n"));
    }
    let mut gps = String::new();
    for (t, line) in f.gps {
        gps.push_str(&format!("{t}\t{line}\n"));
    }
    let mut commands = String::new();
    for (t, input) in f.inputs {
        commands.push_str(&encode_input(*t, input, f.frame).to_string());
        commands.push('\n');
    }
    let toml = fixture_toml(f.meta, f.config).map_err(|e| err(&out.join("fixture.toml"), e))?;
    let write = |name: &str, text: &str| {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(|e| err(&p, e))
    };
    write("frames.csv", &csv)?;
    write("gps.log", &gps)?;
    if !commands.is_empty() {
        write("commands.jsonl", &commands)?;
    }
    write("fixture.toml", &toml)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gps_lines_need_a_stamp_and_commands_valid_json() {
        let dir = std::env::temp_dir().join(format!("odbot-fixture-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join("gps.log"), "10\t$GPGGA,x\n$GPRMC,no stamp\n").expect("w");
        match read_gps(&dir, false, &mut Vec::new()) {
            Err(ReplayError::BadFixture { line, .. }) => assert_eq!(line, Some(2)),
            other => panic!("{other:?}"),
        }
        std::fs::write(
            dir.join("commands.jsonl"),
            "{\"t_ms\":5,\"topic\":\"cmd/estop\",\"payload\":\"engage\"}\n{\"t_ms\":6,\"topic\"\n",
        )
        .expect("w");
        match read_commands(&dir, false, &mut Vec::new()) {
            Err(e @ ReplayError::BadFixture { .. }) => {
                assert!(e.to_string().contains("commands.jsonl:2"), "{e}")
            }
            other => panic!("{other:?}"),
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
