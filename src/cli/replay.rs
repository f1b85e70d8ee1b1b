//! `odbot replay DIR [--trace FILE] [--set k=v]...`: replays a hardware-in-the-loop fixture
//! through the daemon's control core and perception (`daemon::replay`) and compares the
//! decision trace with `DIR/expected/trace.jsonl`. Exit status 0 equal, 1 different (the
//! first differing tick and field are printed), 2 bad fixture (file and line named).
//! `REGENERATE=1` rewrites the golden trace instead of comparing.

use super::CliError;
use crate::daemon::replay::{self, ReplayError, Replayed};
use std::path::Path;
use std::time::Instant;

/// The outcome of one replay, for the CLI and tests.
#[derive(Clone, Debug)]
pub struct ReplayRun {
    pub replayed: Replayed,
    /// Virtual duration of the fixture.
    pub duration_ms: u64,
    pub wall_s: f64,
}

impl ReplayRun {
    /// Fixture duration / replay wall time.
    pub fn speed_x(&self) -> f64 {
        self.duration_ms as f64 / 1e3 / self.wall_s.max(1e-9)
    }
}

fn input(e: ReplayError) -> CliError {
    CliError::Input(anyhow::anyhow!(e))
}

/// Loads and replays `dir` (no comparison).
pub fn replay_dir(dir: &Path, sets: &[String]) -> Result<ReplayRun, CliError> {
    let fx = replay::load(dir, sets).map_err(input)?;
    let t0 = Instant::now();
    let replayed = replay::replay(&fx).map_err(input)?;
    Ok(ReplayRun {
        replayed,
        duration_ms: fx.duration_ms(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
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

pub fn run(dir: &Path, trace: Option<&Path>, sets: &[String]) -> Result<(), CliError> {
    let golden = replay::golden_path(dir);
    let regen = regenerate();
    // Read the golden trace first: a fixture without one is bad before any work is done.
    let expected = if regen {
        None
    } else {
        Some(replay::read_trace(&golden).map_err(input)?)
    };
    let run = replay_dir(dir, sets)?;
    let r = &run.replayed;
    let text = replay::trace_text(&r.trace);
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
