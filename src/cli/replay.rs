//! `odbot replay DIR [--trace FILE] [--record OUT] [--set k=v]...`: replays a
//! hardware-in-the-loop fixture through the daemon's control core and perception
//! (`daemon::replay`) and compares the decision trace with `DIR/expected/trace.jsonl`. Exit
//! status 0 equal, 1 different (the first differing tick and field are printed), 2 bad
//! fixture (file and line named). `REGENERATE=1` rewrites the golden trace instead of
//! comparing.
//!
//! `--record OUT` records the replay itself as a new fixture: the frames, NMEA lines and
//! operator inputs the replay took, with their times, written by the same writer as
//! `odbot record` (MJPEG bytes unchanged, other frames as PNG), the fixture's configuration
//! with the replay's `--set`s applied, and this replay's trace as the golden one. Replaying
//! OUT gives the same trace: the check that a recording holds everything a decision needs.

use super::CliError;
use crate::daemon::fixture::{self, Fixture, FixtureMeta, FixtureText, RecordError, ReplayError};
use crate::daemon::recorder;
use crate::daemon::replay::{self, Consumed, Replayed};
use std::path::Path;
use std::time::Instant;

/// A fixture that could not be written (exit status 1).
pub(super) fn write_failed(e: RecordError) -> CliError {
    CliError::Runtime(anyhow::anyhow!(e))
}

/// The outcome of one replay, for the CLI and tests.
#[derive(Clone, Debug)]
pub struct ReplayRun {
    pub replayed: Replayed,
    /// Virtual duration of the fixture.
    pub duration_ms: u64,
    pub wall_s: f64,
    /// Files of an interrupted recording whose partial last line was dropped.
    pub cut_files: Vec<std::path::PathBuf>,
}

impl ReplayRun {
    /// Fixture duration / replay wall time.
    pub fn speed_x(&self) -> f64 {
        self.duration_ms as f64 / 1e3 / self.wall_s.max(1e-9)
    }
}

fn input(e: ReplayError) -> CliError {
    match e {
        ReplayError::Record(_) => CliError::Runtime(anyhow::anyhow!(e)),
        _ => CliError::Input(anyhow::anyhow!(e)),
    }
}

/// Loads and replays `dir` (no comparison).
pub fn replay_dir(dir: &Path, sets: &[String]) -> Result<ReplayRun, CliError> {
    replay_and_record(dir, sets, None)
}

/// Loads and replays `dir`, recording the replay as a fixture in `record` when given.
pub fn replay_and_record(
    dir: &Path,
    sets: &[String],
    record: Option<&Path>,
) -> Result<ReplayRun, CliError> {
    let fx = fixture::load(dir, sets).map_err(input)?;
    let mut consumed = match record {
        Some(out) => {
            if same_dir(dir, out) {
                return Err(CliError::Input(anyhow::anyhow!(
                    "--record {}: that is the fixture being replayed",
                    out.display()
                )));
            }
            fixture::clear_fixture(out).map_err(write_failed)?;
            Some(Consumed::new(out))
        }
        None => None,
    };
    let t0 = Instant::now();
    let replayed = replay::replay_recording(&fx, consumed.as_mut()).map_err(input)?;
    let wall_s = t0.elapsed().as_secs_f64();
    if let (Some(out), Some(c)) = (record, consumed) {
        write_recording(out, &fx, sets, c, &replayed)?;
    }
    Ok(ReplayRun {
        replayed,
        duration_ms: fx.duration_ms(),
        wall_s,
        cut_files: fx.cut_files,
    })
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// Writes the fixture of `--record`: what the replay consumed, its trace as the golden one.
fn write_recording(
    out: &Path,
    fx: &Fixture,
    sets: &[String],
    consumed: Consumed,
    replayed: &Replayed,
) -> Result<(), CliError> {
    let video = consumed.video.finish().map_err(write_failed)?;
    // The periodic ticks keep the original phase (start_ms); a replay that ended at mission
    // completion ends the new recording at that tick, as the live recorder would.
    let end_ms = match replayed.trace.last() {
        Some(t) if replayed.mission_complete => t.t_ms,
        _ => fx.meta.end_ms,
    };
    let mut all_sets = fx.meta.sets.clone();
    all_sets.extend(sets.iter().cloned());
    let meta = FixtureMeta {
        end_ms,
        video: video.name.clone(),
        recorded_with: format!(
            "odbot {} (replay of {})",
            env!("CARGO_PKG_VERSION"),
            fx.dir.display()
        ),
        sets: all_sets,
        ..fx.meta.clone()
    };
    let frame = replay::mission_frame(&fx.config);
    let config = recorder::fixture_config(
        &fx.config,
        &frame,
        fx.config.mission.waypoints.clone(),
        &video.name,
    );
    fixture::write_fixture(
        out,
        &FixtureText {
            frames: &video.rows,
            gps: &consumed.gps,
            inputs: &consumed.inputs,
            frame: &frame,
            meta: &meta,
            config: &config,
        },
    )
    .map_err(write_failed)?;
    write_file(
        &fixture::golden_path(out),
        &fixture::trace_text(&replayed.trace),
    )
}

/// Writes `text` to `path` (`-` = stdout), creating the parent directory.
pub fn write_file(path: &Path, text: &str) -> Result<(), CliError> {
    if path.as_os_str() == "-" {
        use std::io::Write;
        let _ = std::io::stdout().lock().write_all(text.as_bytes());
        return Ok(());
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| CliError::Runtime(anyhow::anyhow!("{}: {e}", parent.display())))?;
    }
    std::fs::write(path, text)
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("{}: {e}", path.display())))
}

/// Whether `REGENERATE=1` (or any value but empty and `0`) is set.
pub fn regenerate() -> bool {
    std::env::var("REGENERATE").is_ok_and(|v| !v.is_empty() && v != "0")
}

pub fn run(
    dir: &Path,
    trace: Option<&Path>,
    record: Option<&Path>,
    sets: &[String],
) -> Result<(), CliError> {
    let golden = fixture::golden_path(dir);
    let regen = regenerate();
    // A recording cut short (`odbot record` killed, a full disk) has no golden trace: it is
    // replayed up to where it stopped, and compared with nothing.
    let interrupted = fixture::is_interrupted(dir).map_err(input)? && !golden.exists();
    // Read the golden trace first: a fixture without one is bad before any work is done.
    let expected = if regen || interrupted {
        None
    } else {
        Some(fixture::read_trace(&golden).map_err(input)?)
    };
    let run = replay_and_record(dir, sets, record)?;
    if let Some(out) = record {
        eprintln!(
            "recorded the replay as the fixture {} (golden trace: this replay's)",
            out.display()
        );
    }
    let r = &run.replayed;
    let text = fixture::trace_text(&r.trace);
    if let Some(path) = trace {
        write_file(path, &text)?;
    }
    eprintln!(
        "replayed {}: {} ticks, {} frames ({} bad), {} NMEA lines ({} rejected), {} commands ({} rejected){}; {:.1} s of recording in {:.2} s ({:.0}x real time)",
        dir.display(),
        r.counts.ticks,
        r.counts.frames,
        r.counts.bad_frames,
        r.counts.nmea_lines,
        r.counts.nmea_rejected,
        r.counts.commands,
        r.counts.commands_rejected,
        if r.mission_complete { ", mission complete" } else { "" },
        run.duration_ms as f64 / 1e3,
        run.wall_s,
        run.speed_x()
    );
    if interrupted {
        let cut: Vec<String> = run
            .cut_files
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        eprintln!(
            "{}: an interrupted recording, replayed up to its last written second ({:.1} s); {}; no golden trace to compare with",
            dir.display(),
            run.duration_ms as f64 / 1e3,
            if cut.is_empty() {
                "no partial line".to_string()
            } else {
                format!("the partial last line of {} dropped", cut.join(", "))
            }
        );
        return Ok(());
    }
    match expected {
        None => {
            write_file(&golden, &text)?;
            eprintln!("REGENERATE: wrote {}", golden.display());
            Ok(())
        }
        Some(expected) => match replay::compare(&expected, &r.trace) {
            None => {
                eprintln!("trace equal to {}", golden.display());
                Ok(())
            }
            Some(d) => Err(CliError::Runtime(anyhow::anyhow!(
                "trace differs from {}: first difference at {d}",
                golden.display()
            ))),
        },
    }
}
