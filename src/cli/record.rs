//! `odbot record --out DIR [--config PATH] [--duration-s S] [--commands FILE]
//! [--description TEXT] [--set k=v]...`: runs the live daemon (`daemon::run`) with the
//! recorder taps of `Hooks` and writes a hardware-in-the-loop fixture (interfaces.md,
//! "Fixtures"; keys of `fixture.toml` in `daemon::replay`):
//!
//! - camera frames as the camera delivered them: the device's MJPEG bytes appended to
//!   `video.mjpeg` when `CameraFrame::raw` has the MJPG fourcc, otherwise lossless PNG in
//!   `frames/` (the simulator, files, YUYV devices: the decoded image is the original), and
//!   `frames.csv` with each frame's sequence number and arrival time;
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

use super::CliError;
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend};
use crate::control::{Command, LocalFrame};
use crate::daemon::camera::CameraFrame;
use crate::daemon::gps::GpsLine;
use crate::daemon::replay::{self, CommandRow, FixtureMeta, FIXTURE_FORMAT};
use crate::daemon::trace::TraceRecord;
use crate::daemon::{self, DaemonError, Hooks, RemoteInput};
use crate::video::frames_dir::FrameDirWriter;
use std::io::Write;
use std::path::{Path, PathBuf};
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

fn io_err(path: &Path, e: impl std::fmt::Display) -> CliError {
    CliError::Runtime(anyhow::anyhow!("{}: {e}", path.display()))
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

/// The MQTT message that carries an operator input (the inverse of the decoder).
fn encode_input(t_ms: u64, input: &RemoteInput, frame: &LocalFrame) -> serde_json::Value {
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
            } => {
                let mut o = json!({"speed_mps": speed_mps, "steer_deg": steer_deg});
                if let (Some(t), Some(map)) = (ttl_ms, o.as_object_mut()) {
                    map.insert("ttl_ms".into(), json!(t));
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
        },
    };
    json!({"t_ms": t_ms, "topic": topic, "payload": payload})
}

/// What the frame writer thread produced.
struct FramesWritten {
    video: String,
    rows: Vec<(u64, u64)>,
    error: Option<String>,
}

/// Writes frames as they come (PNG, or the device's MJPEG bytes) until the tap closes.
fn write_frames(out: PathBuf, rx: std::sync::mpsc::Receiver<Arc<CameraFrame>>) -> FramesWritten {
    let mut w = FramesWritten {
        video: "frames".into(),
        rows: Vec::new(),
        error: None,
    };
    let mut pngs: Option<FrameDirWriter> = None;
    let mut mjpeg: Option<std::io::BufWriter<std::fs::File>> = None;
    while let Ok(f) = rx.recv() {
        if w.error.is_some() {
            continue; // drain, so the camera thread never blocks
        }
        let is_mjpg = f.raw.as_ref().is_some_and(|r| &r.fourcc == b"MJPG");
        let r = if w.rows.is_empty() && is_mjpg {
            w.video = "video.mjpeg".into();
            let path = out.join(&w.video);
            std::fs::File::create(&path)
                .map(|file| mjpeg = Some(std::io::BufWriter::new(file)))
                .map_err(|e| format!("{}: {e}", path.display()))
        } else {
            Ok(())
        };
        let r = r.and_then(|()| match (&mut mjpeg, f.raw.as_ref()) {
            (Some(file), Some(raw)) if is_mjpg => file
                .write_all(&raw.bytes)
                .map_err(|e| format!("video.mjpeg: {e}")),
            (Some(_), _) => Err("the camera switched from MJPEG to another format".into()),
            (None, _) => {
                if pngs.is_none() {
                    pngs = Some(
                        FrameDirWriter::create(&out.join("frames")).map_err(|e| e.to_string())?,
                    );
                }
                match &mut pngs {
                    Some(p) => p
                        .write_frame(&f.image)
                        .map(|_| ())
                        .map_err(|e| e.to_string()),
                    None => Err("no frame writer".into()),
                }
            }
        });
        match r {
            Ok(()) => w.rows.push((f.seq, f.captured_ms)),
            Err(e) => w.error = Some(e),
        }
    }
    if let Some(mut m) = mjpeg {
        if let Err(e) = m.flush() {
            w.error.get_or_insert(format!("video.mjpeg: {e}"));
        }
    }
    w
}

/// Removes what an earlier recording left in `out` (only the fixture's own files).
fn clear_fixture(out: &Path) -> Result<(), CliError> {
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    for d in ["frames", "expected"] {
        let p = out.join(d);
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(|e| io_err(&p, e))?;
        }
    }
    for f in [
        "frames.csv",
        "gps.log",
        "commands.jsonl",
        "fixture.toml",
        "video.mjpeg",
        "video.y4m",
    ] {
        let p = out.join(f);
        if p.exists() {
            std::fs::remove_file(&p).map_err(|e| io_err(&p, e))?;
        }
    }
    Ok(())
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
            let rows = replay::read_commands_file(p).map_err(bad)?;
            let mut out = Vec::new();
            for r in rows {
                let input = replay::command_input(&r, &ctx)
                    .map_err(|why| bad(format!("{}:{}: {why}", p.display(), r.line)))?;
                out.push((r, input));
            }
            out
        }
    };
    clear_fixture(&args.out)?;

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
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("odbot-rt")
        .build()
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("tokio runtime: {e}")))?;
    let duration = args.duration_s.map(Duration::from_secs_f64);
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
    let report = match result {
        Ok(r) => r,
        Err(DaemonError::Setup(m)) => return Err(bad(m)),
        Err(DaemonError::Failed(m)) => return Err(CliError::Runtime(anyhow::anyhow!(m))),
    };
    let frames = writer
        .join()
        .map_err(|_| CliError::Runtime(anyhow::anyhow!("the frame writer panicked")))?;
    if let Some(e) = frames.error {
        return Err(CliError::Runtime(anyhow::anyhow!("recording frames: {e}")));
    }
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

    let mut csv = String::from("frame,t_ms\n");
    for (seq, t) in &frames.rows {
        csv.push_str(&format!("{seq},{t}\n"));
    }
    let mut gps = String::new();
    while let Ok(l) = gps_rx.try_recv() {
        gps.push_str(&format!("{}\t{}\n", l.t_ms, l.line));
    }
    let mut commands = String::new();
    while let Ok((t, input)) = remote_tap_rx.try_recv() {
        commands.push_str(&encode_input(t, &input, &frame).to_string());
        commands.push('\n');
    }

    let mut fixture_cfg = cfg.clone();
    fixture_cfg.mission.origin_lat = frame.origin().lat_deg;
    fixture_cfg.mission.origin_lon = frame.origin().lon_deg;
    fixture_cfg.mission.waypoints = waypoints;
    // What replay stands for: the recorded video and NMEA, the mock motor.
    fixture_cfg.camera.backend = CameraBackend::File;
    fixture_cfg.camera.path = PathBuf::from(&frames.video);
    fixture_cfg.gps.backend = GpsBackend::File;
    fixture_cfg.gps.path = PathBuf::from("gps.log");
    fixture_cfg.motor.backend = MotorBackend::Mock;
    fixture_cfg.motor.path = PathBuf::new();
    fixture_cfg.log.decision_log = PathBuf::new();
    fixture_cfg.mqtt.enabled = false;
    let meta = FixtureMeta {
        format: FIXTURE_FORMAT,
        start_ms,
        end_ms,
        video: frames.video.clone(),
        description: args.description.clone(),
        recorded_with: format!("odbot {}", env!("CARGO_PKG_VERSION")),
        sets: args.sets.clone(),
        fault: String::new(),
    };
    let toml = replay::fixture_toml(&meta, &fixture_cfg)
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("fixture.toml: {e}")))?;
    let out = &args.out;
    let write = |name: &str, text: &str| {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(|e| io_err(&p, e))
    };
    write("frames.csv", &csv)?;
    write("gps.log", &gps)?;
    if !commands.is_empty() {
        write("commands.jsonl", &commands)?;
    }
    write("fixture.toml", &toml)?;

    let run = super::replay::replay_dir(out, &[])?;
    super::replay::write_file(
        &replay::golden_path(out),
        &replay::trace_text(&run.replayed.trace),
    )?;
    eprintln!(
        "recorded {}: {} frames, {} NMEA lines, {} operator inputs, {:.1} s ({:?}); golden trace: {} ticks (replayed at {:.0}x real time)",
        out.display(),
        frames.rows.len(),
        gps.lines().count(),
        commands.lines().count(),
        (end_ms - start_ms) as f64 / 1e3,
        report.outcome,
        run.replayed.trace.len(),
        run.speed_x()
    );
    Ok(())
}
