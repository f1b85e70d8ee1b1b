//! `odbot record --out DIR [--config PATH] [--duration-s S] [--commands FILE]
//! [--description TEXT] [--set k=v]...`: runs the live daemon (`daemon::run`) with the
//! recorder taps of `Hooks` and writes a hardware-in-the-loop fixture (interfaces.md,
//! "Fixtures"; keys of `fixture.toml` in `daemon::replay`):
//!
//! - camera frames as the camera delivered them: MJPEG bytes appended to `video.mjpeg` (a
//!   V4L2 MJPEG camera, an MJPEG file), YUYV samples into a 4:2:2 `video.y4m` (a V4L2 YUYV
//!   camera, a 4:2:2 Y4M file), otherwise lossless PNG in `frames/` (the simulator, lossless
//!   files), and `frames.csv` with each frame's sequence number and arrival time (the
//!   writing is `daemon::recorder`'s, shared with `odbot replay --record`);
//! - `gps.log`: every NMEA line the control loop took, with its arrival time;
//! - `commands.jsonl`: every operator input, re-encoded as the MQTT message that carries it;
//! - `fixture.toml`: the configuration with the mission resolved (origin and waypoints, so
//!   replay needs no simulator) and the first and last control tick's times;
//! - `expected/trace.jsonl`: written by replaying the recording, so the golden trace is
//!   replay's own and deterministic (the live loop's timing is not).
//!
//! `--commands FILE` plays an operator script during the recording: lines of the
//! `commands.jsonl` format whose `t_ms` counts from the start of the recording; they are
//! decoded with the MQTT decoder and sent to the daemon as MQTT would. Stops at
//! `--duration-s`, at mission end (`mission.exit_on_complete`), or on SIGINT/SIGTERM.

use super::replay::write_failed;
use super::CliError;
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend};
use crate::control::trace::TraceRecord;
use crate::control::LocalFrame;
use crate::daemon::fixture::{self, CommandRow, FixtureMeta, RecordError, FIXTURE_FORMAT};
use crate::daemon::journal::{self, LineLog};
use crate::daemon::recorder::{self, RecordedVideo, VideoRecorder};
use crate::daemon::replay;
use crate::daemon::{self, Hooks, RemoteInput};
use crate::io::camera::capture::CameraFrame;
use crate::io::camera::Delivered;
use crate::io::gps::source::GpsLine;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Frames queued for the writer thread before the tap drops (counted by the daemon).
const FRAME_QUEUE: usize = 256;
/// NMEA lines, operator inputs and ticks queued for the journal before a tap drops (counted
/// in `Stats::tap_records_dropped`): a few minutes of a GPS at 10 Hz or ticks at 20 Hz, so
/// only a stalled disk loses any.
const LINE_QUEUE: usize = 4096;

/// The arguments of `odbot record`.
#[derive(Clone, Debug, Default)]
pub struct RecordArgs {
    pub out: PathBuf,
    pub config: Option<PathBuf>,
    pub duration_s: Option<f64>,
    pub sets: Vec<String>,
    pub commands: Option<PathBuf>,
    pub description: String,
}

fn bad(e: impl std::fmt::Display) -> CliError {
    CliError::Input(anyhow::anyhow!("{e}"))
}

/// The mission frame and waypoints the daemon will use (the scenario's with the simulator).
fn resolve_mission(cfg: &Config) -> Result<(LocalFrame, Vec<crate::config::Waypoint>), CliError> {
    let uses_sim = cfg.camera.backend == CameraBackend::Sim
        || cfg.gps.backend == GpsBackend::Sim
        || cfg.motor.backend == MotorBackend::Sim;
    let origin = replay::mission_frame(cfg);
    if !uses_sim {
        return Ok((origin, cfg.mission.waypoints.clone()));
    }
    let world = crate::io::sim::load_world(&cfg.sim.scenario).map_err(bad)?;
    let frame = if cfg.gps.backend == GpsBackend::Sim {
        world.frame
    } else {
        origin
    };
    let waypoints = if cfg.mission.waypoints.is_empty() {
        world
            .route
            .iter()
            .map(|p| {
                let ll = frame.to_latlon(*p);
                crate::config::Waypoint {
                    lat: ll.lat_deg,
                    lon: ll.lon_deg,
                }
            })
            .collect()
    } else {
        cfg.mission.waypoints.clone()
    };
    Ok((frame, waypoints))
}

/// The video's name, shared by the frame writer (which learns it from the first frame) with
/// the journal (which writes it into `fixture.toml`).
type VideoName = Arc<std::sync::Mutex<Option<&'static str>>>;

/// Writes frames and their `frames.csv` rows as they come until the tap closes, handing both
/// to the kernel every [`journal::FLUSH_PERIOD`] (the video first, so the rows never name a
/// frame that is not there); drains after an error so the camera thread never blocks.
fn write_frames(
    out: PathBuf,
    rx: std::sync::mpsc::Receiver<Arc<CameraFrame>>,
    name: VideoName,
) -> Result<RecordedVideo, RecordError> {
    let mut rec = VideoRecorder::new(&out);
    let mut csv = LineLog::create(&out.join("frames.csv"), Some("frame,t_ms"))?;
    let mut error = None;
    let mut flushed = Instant::now();
    loop {
        let f = match rx.recv_timeout(journal::FLUSH_PERIOD) {
            Ok(f) => Some(f),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => None,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        if error.is_some() {
            continue;
        }
        let step = (|| {
            if let Some(f) = f {
                let delivered = f.raw.as_ref().map_or(Delivered::Decoded, |r| r.delivered());
                rec.push(f.seq, f.captured_ms, &f.image, delivered)?;
                csv.append(&format!("{},{}", f.seq, f.captured_ms))?;
                if let Ok(mut n) = name.lock() {
                    *n = rec.name();
                }
            }
            if flushed.elapsed() >= journal::FLUSH_PERIOD {
                rec.flush()?;
                csv.flush()?;
                flushed = Instant::now();
            }
            Ok::<(), RecordError>(())
        })();
        if let Err(e) = step {
            tracing::error!(error = %e, "recording frames stopped; what was written before stays replayable");
            error = Some(e);
        }
    }
    match error {
        Some(e) => Err(e),
        None => {
            let video = rec.finish()?;
            csv.finish()?;
            Ok(video)
        }
    }
}

/// What the journal wrote.
struct Journaled {
    start_ms: u64,
    end_ms: u64,
    nmea_lines: usize,
    inputs: usize,
}

/// The recording's other files as the daemon's taps deliver: `gps.log` and `commands.jsonl`
/// appended line by line, and `fixture.toml` (marked `interrupted`, with the last tick as its
/// end) rewritten every [`journal::FLUSH_PERIOD`] once the first frame has named the video,
/// so a recording cut at any moment replays up to its last second. Ends when `done` is
/// cancelled (the daemon has stopped), after taking what the taps still hold.
struct Journal {
    out: PathBuf,
    frame: LocalFrame,
    config: Config,
    waypoints: Vec<crate::config::Waypoint>,
    meta: FixtureMeta,
    name: VideoName,
}

impl Journal {
    async fn run(
        self,
        mut gps_rx: mpsc::Receiver<GpsLine>,
        mut remote_rx: mpsc::Receiver<(u64, RemoteInput)>,
        mut trace_rx: mpsc::Receiver<TraceRecord>,
        done: CancellationToken,
    ) -> Result<Journaled, RecordError> {
        let mut gps = LineLog::create(&self.out.join("gps.log"), None)?;
        // Only a recording with operator inputs has this file (as write_fixture makes it).
        let mut commands: Option<LineLog> = None;
        let mut ticks: Option<(u64, u64)> = None;
        let (mut nmea_lines, mut inputs) = (0, 0);
        let mut period = tokio::time::interval(journal::FLUSH_PERIOD);
        period.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut finishing = false;
        loop {
            tokio::select! {
                biased;
                Some(l) = gps_rx.recv() => {
                    gps.append(&format!("{}\t{}", l.t_ms, l.line))?;
                    nmea_lines += 1;
                }
                Some((t, input)) = remote_rx.recv() => {
                    if commands.is_none() {
                        commands = Some(LineLog::create(&self.out.join("commands.jsonl"), None)?);
                    }
                    if let Some(c) = commands.as_mut() {
                        c.append(&fixture::encode_input(t, &input, &self.frame).to_string())?;
                    }
                    inputs += 1;
                }
                Some(t) = trace_rx.recv() => {
                    let first = ticks.map_or(t.t_ms, |(s, _)| s);
                    ticks = Some((first, t.t_ms));
                }
                _ = period.tick() => {
                    gps.flush()?;
                    if let Some(c) = commands.as_mut() {
                        c.flush()?;
                    }
                    self.write_toml(ticks, true)?;
                    if finishing {
                        break;
                    }
                }
                _ = done.cancelled(), if !finishing => {
                    // The taps' last messages are queued already: take them, then end.
                    finishing = true;
                    period.reset_immediately();
                }
            }
        }
        gps.finish()?;
        if let Some(c) = commands {
            c.finish()?;
        }
        let Some((start_ms, end_ms)) = ticks else {
            return Err(fixture::err(
                &self.out,
                "the daemon made no control tick: nothing recorded",
            ));
        };
        Ok(Journaled {
            start_ms,
            end_ms,
            nmea_lines,
            inputs,
        })
    }

    /// Writes `fixture.toml` (write-then-rename) once there is a tick and a video.
    fn write_toml(
        &self,
        ticks: Option<(u64, u64)>,
        interrupted: bool,
    ) -> Result<bool, RecordError> {
        let name = self.name.lock().ok().and_then(|n| *n);
        let (Some((start_ms, end_ms)), Some(name)) = (ticks, name) else {
            return Ok(false);
        };
        let meta = FixtureMeta {
            start_ms,
            end_ms,
            video: name.to_string(),
            interrupted,
            ..self.meta.clone()
        };
        let config =
            recorder::fixture_config(&self.config, &self.frame, self.waypoints.clone(), name);
        let path = self.out.join("fixture.toml");
        let text = fixture::fixture_toml(&meta, &config).map_err(|e| fixture::err(&path, e))?;
        journal::replace_file(&path, &text)?;
        Ok(true)
    }
}

/// Sends the operator script to the daemon at its times (counted from `start`).
async fn play_script(
    rows: Vec<(CommandRow, RemoteInput)>,
    tx: mpsc::Sender<RemoteInput>,
    start: tokio::time::Instant,
) {
    for (row, input) in rows {
        tokio::time::sleep_until(start + Duration::from_millis(row.t_ms)).await;
        if tx.send(input).await.is_err() {
            return;
        }
    }
    // Keep the channel open: a closed operator channel is not a lost link.
    std::future::pending::<()>().await;
}

pub fn run(args: RecordArgs) -> Result<(), CliError> {
    let cfg = super::run::load_config(args.config.as_deref(), &args.sets)?;
    super::run::init_logging(&cfg.log.level, cfg.log.format);
    if let Some(d) = args.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(bad(format!("--duration-s must be > 0, got {d}")));
        }
    }
    let (frame, waypoints) = resolve_mission(&cfg)?;
    let script = match &args.commands {
        None => Vec::new(),
        Some(p) => {
            let ctx = replay::decode_context(&cfg, frame);
            let rows = fixture::read_commands_file(p).map_err(bad)?;
            let mut out = Vec::new();
            for r in rows {
                let input = replay::command_input(&r, &ctx)
                    .map_err(|why| bad(format!("{}:{}: {why}", p.display(), r.line)))?;
                out.push((r, input));
            }
            out
        }
    };
    // Recorded into DIR.recording, moved to DIR once complete: a cut recording stays there,
    // replayable, and never costs the fixture DIR held before.
    let staging = journal::staging_dir(&args.out);
    if staging.exists() {
        return Err(bad(format!(
            "{}: an interrupted recording is there: `odbot replay {}` plays what it holds; remove it to record again",
            staging.display(),
            staging.display()
        )));
    }
    std::fs::create_dir_all(&staging).map_err(|e| write_failed(fixture::err(&staging, e)))?;

    let name: VideoName = Arc::default();
    let (frame_tx, frame_rx) = std::sync::mpsc::sync_channel(FRAME_QUEUE);
    let writer = {
        let (out, name) = (staging.clone(), name.clone());
        std::thread::Builder::new()
            .name("record-frames".into())
            .spawn(move || write_frames(out, frame_rx, name))
            .map_err(|e| CliError::Runtime(anyhow::anyhow!("frame writer thread: {e}")))?
    };
    let (gps_tx, gps_rx) = mpsc::channel::<GpsLine>(LINE_QUEUE);
    let (remote_tap_tx, remote_tap_rx) = mpsc::channel::<(u64, RemoteInput)>(LINE_QUEUE);
    let (trace_tx, trace_rx) = mpsc::channel::<TraceRecord>(LINE_QUEUE);
    let (remote_tx, remote_rx) = mpsc::channel::<RemoteInput>(64);
    let cancel = CancellationToken::new();
    let stats = Arc::new(daemon::stats::Stats::default());
    let hooks = Hooks {
        cancel: Some(cancel.clone()),
        remote: Some(remote_rx),
        trace: Some(trace_tx),
        stats: Some(stats.clone()),
        frame_tap: Some(frame_tx),
        gps_tap: Some(gps_tx),
        remote_tap: Some(remote_tap_tx),
        ..Hooks::default()
    };
    let journal = Journal {
        out: staging.clone(),
        frame,
        config: cfg.clone(),
        waypoints: waypoints.clone(),
        meta: FixtureMeta {
            format: FIXTURE_FORMAT,
            start_ms: 0,
            end_ms: 0,
            video: String::new(),
            description: args.description.clone(),
            recorded_with: format!("odbot {}", env!("CARGO_PKG_VERSION")),
            sets: args.sets.clone(),
            fault: String::new(),
            interrupted: true,
        },
        name,
    };
    let runtime = super::run::daemon_runtime()?;
    let duration = args
        .duration_s
        .map(|d| {
            Duration::try_from_secs_f64(d)
                .map_err(|e| bad(format!("--duration-s {d}: not a usable duration: {e}")))
        })
        .transpose()?;
    let (result, journal) = runtime.block_on(async {
        let start = tokio::time::Instant::now();
        if let Some(d) = duration {
            let cancel = cancel.clone();
            tokio::spawn(async move {
                tokio::time::sleep(d).await;
                cancel.cancel();
            });
        }
        let done = CancellationToken::new();
        let written = tokio::spawn(journal.run(gps_rx, remote_tap_rx, trace_rx, done.clone()));
        tokio::spawn(play_script(script, remote_tx, start));
        let result = daemon::run(cfg.clone(), hooks).await;
        done.cancel();
        (result, written.await)
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    let kept = || {
        eprintln!(
            "the recording so far is in {} (odbot replay plays it)",
            staging.display()
        )
    };
    let report = result.map_err(|e| {
        kept();
        super::run::daemon_error(e)
    })?;
    let journal = journal
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("the recording journal: {e}")))
        .and_then(|r| r.map_err(write_failed))
        .inspect_err(|_| kept())?;
    let video = writer
        .join()
        .map_err(|_| CliError::Runtime(anyhow::anyhow!("the frame writer panicked")))?
        .map_err(|e| {
            kept();
            CliError::Runtime(anyhow::anyhow!("recording frames: {e}"))
        })?;
    let lost = crate::io::counter::get(&stats.tap_records_dropped);
    if lost > 0 {
        tracing::warn!(
            lost,
            "NMEA lines, operator inputs or ticks the journal was too slow to take are missing from the fixture"
        );
    }
    let dropped = crate::io::counter::get(&stats.camera.tap_dropped);
    if dropped > 0 {
        tracing::warn!(
            dropped,
            "frames the recorder was too slow to take are missing from the fixture"
        );
    }
    let meta = FixtureMeta {
        format: FIXTURE_FORMAT,
        start_ms: journal.start_ms,
        end_ms: journal.end_ms,
        video: video.name.clone(),
        description: args.description.clone(),
        recorded_with: format!("odbot {}", env!("CARGO_PKG_VERSION")),
        sets: args.sets.clone(),
        fault: String::new(),
        interrupted: false,
    };
    let config = recorder::fixture_config(&cfg, &frame, waypoints, &video.name);
    let toml_path = staging.join("fixture.toml");
    let text = fixture::fixture_toml(&meta, &config)
        .map_err(|e| write_failed(fixture::err(&toml_path, e)))?;
    journal::replace_file(&toml_path, &text).map_err(write_failed)?;

    let run = super::replay::replay_dir(&staging, &[])?;
    super::replay::write_file(
        &fixture::golden_path(&staging),
        &fixture::trace_text(&run.replayed.trace),
    )?;
    journal::install(&staging, &args.out, &fixture::FIXTURE_ENTRIES).map_err(write_failed)?;
    eprintln!(
        "recorded {}: {} frames, {} NMEA lines, {} operator inputs, {:.1} s ({:?}); golden trace: {} ticks (replayed at {:.0}x real time)",
        args.out.display(),
        video.rows.len(),
        journal.nmea_lines,
        journal.inputs,
        (journal.end_ms - journal.start_ms) as f64 / 1e3,
        report.outcome,
        run.replayed.trace.len(),
        run.speed_x()
    );
    Ok(())
}
