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
use crate::control::LocalFrame;
use crate::daemon::camera::CameraFrame;
use crate::daemon::fixture::{
    self, CommandRow, FixtureMeta, FixtureText, RecordError, FIXTURE_FORMAT,
};
use crate::daemon::gps::GpsLine;
use crate::daemon::recorder::{self, RecordedVideo, VideoRecorder};
use crate::daemon::replay;
use crate::daemon::trace::TraceRecord;
use crate::daemon::{self, Hooks, RemoteInput};
use crate::io::camera::Delivered;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Frames queued for the writer thread before the tap drops (counted by the daemon).
const FRAME_QUEUE: usize = 256;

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
    let world = daemon::sim::load_world(&cfg.sim.scenario).map_err(bad)?;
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

/// Writes frames as they come until the tap closes; drains after an error so the camera
/// thread never blocks.
fn write_frames(
    out: PathBuf,
    rx: std::sync::mpsc::Receiver<Arc<CameraFrame>>,
) -> Result<RecordedVideo, RecordError> {
    let mut rec = VideoRecorder::new(&out);
    let mut error = None;
    while let Ok(f) = rx.recv() {
        if error.is_some() {
            continue;
        }
        let delivered = f.raw.as_ref().map_or(Delivered::Decoded, |r| r.delivered());
        if let Err(e) = rec.push(f.seq, f.captured_ms, &f.image, delivered) {
            error = Some(e);
        }
    }
    match error {
        Some(e) => Err(e),
        None => rec.finish(),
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
    fixture::clear_fixture(&args.out).map_err(write_failed)?;

    let (frame_tx, frame_rx) = std::sync::mpsc::sync_channel(FRAME_QUEUE);
    let writer = {
        let out = args.out.clone();
        std::thread::Builder::new()
            .name("record-frames".into())
            .spawn(move || write_frames(out, frame_rx))
            .map_err(|e| CliError::Runtime(anyhow::anyhow!("frame writer thread: {e}")))?
    };
    let (gps_tx, mut gps_rx) = mpsc::unbounded_channel::<GpsLine>();
    let (remote_tap_tx, mut remote_tap_rx) = mpsc::unbounded_channel::<(u64, RemoteInput)>();
    let (trace_tx, mut trace_rx) = mpsc::unbounded_channel::<TraceRecord>();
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
    let runtime = super::run::daemon_runtime()?;
    let duration = args
        .duration_s
        .map(|d| {
            Duration::try_from_secs_f64(d)
                .map_err(|e| bad(format!("--duration-s {d}: not a usable duration: {e}")))
        })
        .transpose()?;
    let result = runtime.block_on(async {
        let start = tokio::time::Instant::now();
        if let Some(d) = duration {
            let cancel = cancel.clone();
            tokio::spawn(async move {
                tokio::time::sleep(d).await;
                cancel.cancel();
            });
        }
        tokio::spawn(play_script(script, remote_tx, start));
        daemon::run(cfg.clone(), hooks).await
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    let report = result.map_err(super::run::daemon_error)?;
    let video = writer
        .join()
        .map_err(|_| CliError::Runtime(anyhow::anyhow!("the frame writer panicked")))?
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("recording frames: {e}")))?;
    let dropped = daemon::stats::Stats::get(&stats.tap_dropped);
    if dropped > 0 {
        tracing::warn!(
            dropped,
            "frames the recorder was too slow to take are missing from the fixture"
        );
    }

    let mut trace = Vec::new();
    while let Ok(t) = trace_rx.try_recv() {
        trace.push(t);
    }
    let (Some(first), Some(last)) = (trace.first(), trace.last()) else {
        return Err(CliError::Runtime(anyhow::anyhow!(
            "the daemon made no control tick: nothing recorded"
        )));
    };
    let (start_ms, end_ms) = (first.t_ms, last.t_ms);
    let mut gps = Vec::new();
    while let Ok(l) = gps_rx.try_recv() {
        gps.push((l.t_ms, l.line));
    }
    let mut inputs = Vec::new();
    while let Ok(i) = remote_tap_rx.try_recv() {
        inputs.push(i);
    }
    let meta = FixtureMeta {
        format: FIXTURE_FORMAT,
        start_ms,
        end_ms,
        video: video.name.clone(),
        description: args.description.clone(),
        recorded_with: format!("odbot {}", env!("CARGO_PKG_VERSION")),
        sets: args.sets.clone(),
        fault: String::new(),
    };
    let config = recorder::fixture_config(&cfg, &frame, waypoints, &video.name);
    let out = &args.out;
    fixture::write_fixture(
        out,
        &FixtureText {
            frames: &video.rows,
            gps: &gps,
            inputs: &inputs,
            frame: &frame,
            meta: &meta,
            config: &config,
        },
    )
    .map_err(write_failed)?;

    let run = super::replay::replay_dir(out, &[])?;
    super::replay::write_file(
        &fixture::golden_path(out),
        &fixture::trace_text(&run.replayed.trace),
    )?;
    eprintln!(
        "recorded {}: {} frames, {} NMEA lines, {} operator inputs, {:.1} s ({:?}); golden trace: {} ticks (replayed at {:.0}x real time)",
        out.display(),
        video.rows.len(),
        gps.len(),
        inputs.len(),
        (end_ms - start_ms) as f64 / 1e3,
        report.outcome,
        run.replayed.trace.len(),
        run.speed_x()
    );
    Ok(())
}
