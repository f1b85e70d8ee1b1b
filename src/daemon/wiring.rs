//! Wiring: which backends the config names, built and started. `start` resolves the config
//! (the simulator, the mission frame and waypoints, the camera, the perception model), starts
//! the camera and perception threads, the GPS source, the motor thread, the decision-log
//! writer and the operator's inputs ([`remote`](super::remote)), restores the e-stop latch,
//! and hands the control loop its ends of every channel. Queues and their depths are the ones
//! the module doc of [`daemon`](super) lists.

use super::control_loop::{ControlLoop, Taps};
use super::remote::{self, RemoteWiring};
use super::shutdown::Teardown;
use super::signals::Signals;
use super::stats::Stats;
use super::tasks::Supervisor;
use super::thumbnails::{self, ThumbnailSettings, ThumbnailTap};
use super::{latch, perceive, systemd, DaemonError, Hooks};
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend};
use crate::control::arming;
use crate::control::core::{Core, CoreSettings};
use crate::control::position::FixPolicy;
use crate::control::{Enu, Event, LocalFrame, Mode, Perceived};
use crate::io::camera::capture::{self as camera, LatestFrame};
use crate::io::camera::FrameSource;
use crate::io::clock::Clock;
use crate::io::gps::source::{self as gps, GpsLine};
use crate::io::motor::health::MotorHealth;
use crate::io::motor::link::{
    self as motor, MockLog, MockMotor, MotorSink, MotorTiming, SerialMotor, SimMotor,
};
use crate::io::motor::orders::{self, LatchFollower};
use crate::io::remote::camera::ThumbnailCounters;
use crate::io::remote::mqtt::CameraFeed;
use crate::io::remote::telemetry::Telemetry;
use crate::io::sim::{self, SimCamera, SimWorld};
use crate::perception::pipeline::Perception;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

/// The running daemon: the control loop, and what shutdown needs once it ends.
pub(super) struct Wired<'a> {
    pub control: ControlLoop<'a>,
    pub teardown: Teardown,
}

/// Builds every backend `cfg` names (or `hooks` replaces) and starts its thread or task.
pub(super) fn start(cfg: &Config, mut hooks: Hooks) -> Result<Wired<'_>, DaemonError> {
    let clock = Clock::start();
    let resolved = resolve(cfg, &mut hooks, clock)?;
    let stats = hooks.stats.take().unwrap_or_default();
    let cancel = CancellationToken::new();
    let external = hooks.cancel.take().unwrap_or_default();
    let (mut sup, exits) = Supervisor::new();
    let events = hooks
        .events
        .take()
        .unwrap_or_else(|| broadcast::channel(256).0);
    let handle = tokio::runtime::Handle::current();
    let notifier = systemd::Notifier::from_env();
    log_start(cfg, &resolved);

    // Before any task starts: a SIGTERM as soon as `online` is out must reach the shutdown,
    // not the default action (which ends the process with no stop and no `offline`).
    let signals = Signals::new()?;

    // Camera -> perception (-> thumbnails for the camera topic).
    let (frame_tx, frame_rx) = watch::channel::<LatestFrame>(None);
    let (thumbnail_tap, camera_feed) = start_thumbnails(cfg, &cancel, &mut sup)?;
    let (result_tx, results) = mpsc::channel::<(Perceived, Instant)>(8);
    {
        let (source, counters, cancel) = (resolved.camera, stats.camera.clone(), cancel.clone());
        let tap = hooks.frame_tap.take();
        sup.worker("camera", move || {
            let _ = camera::run(source, clock, frame_tx, tap, counters, cancel);
        })?;
    }
    {
        let (perception, stats, cancel, handle) = (
            resolved.perception,
            stats.clone(),
            cancel.clone(),
            handle.clone(),
        );
        let sides = cfg.avoidance.policy.needs_sides();
        sup.worker("perception", move || {
            perceive::run(
                perception,
                sides,
                frame_rx,
                result_tx,
                thumbnail_tap,
                stats,
                handle,
                cancel,
            )
        })?;
    }

    let gps = start_gps(cfg, &resolved.sim, clock, &stats, &cancel, &mut sup)?;

    // Motor. Only a serial controller replies, so only it can be required to ACK.
    let (motor_tx, estop_latch, motor_rx) = orders::channel();
    let motor_health = Arc::new(MotorHealth::new(match cfg.motor.backend {
        MotorBackend::Serial => cfg.motor.ack_timeout_ms,
        MotorBackend::Mock | MotorBackend::Sim => 0,
    }));
    {
        let mock_log = hooks.mock_log.take().unwrap_or_default();
        let sink = motor_sink(cfg, &resolved.sim, mock_log, &stats, &motor_health, &cancel)?;
        let timing = MotorTiming {
            rate_hz: cfg.motor.rate_hz,
            reconnect_min_ms: cfg.motor.reconnect_min_ms,
            reconnect_max_ms: cfg.motor.reconnect_max_ms,
            command_max_age_ms: cfg.motor.command_max_age_ms,
        };
        let (counters, events, cancel, handle) = (
            stats.motor.clone(),
            events.clone(),
            cancel.clone(),
            handle.clone(),
        );
        sup.worker("motor", move || {
            motor::run(
                sink, timing, clock, motor_rx, counters, events, handle, cancel,
            )
        })?;
    }

    let trace_log = trace_writer(&cfg.log.decision_log, &mut sup)?;
    let (telemetry_tx, telemetry_rx) = watch::channel::<Option<Telemetry>>(None);
    let remote_rx = remote::start(
        RemoteWiring {
            cfg,
            frame: &resolved.frame,
            events: &events,
            estop: &estop_latch,
            telemetry: telemetry_rx,
            cancel: &cancel,
            clock,
            camera: camera_feed,
        },
        hooks.remote.take(),
        &mut sup,
    )?;
    let taps = Taps {
        trace: hooks.trace.take(),
        gps: hooks.gps_tap.take(),
        remote: hooks.remote_tap.take(),
    };
    let estop = LatchFollower::new(estop_latch);

    let mut settings = core_settings(cfg, resolved.frame, resolved.waypoints);
    let (latch_recorder, latched_event) = restore_latch(cfg, clock.now_ms())?;
    if latched_event.is_some() {
        settings.start_mode = Mode::Estop;
    }
    let mut core = Core::new(settings);
    if let Some(e) = latched_event {
        core.push_event(e);
    }

    let setup = |p: crate::config::Problem| DaemonError::Setup(p.to_string());
    let tick_period =
        crate::config::period_from_hz("control.rate_hz", cfg.control.rate_hz).map_err(setup)?;
    let summary_every = if cfg.log.summary_period_s > 0.0 {
        Some(
            crate::config::period_from_secs("log.summary_period_s", cfg.log.summary_period_s)
                .map_err(setup)?,
        )
    } else {
        None
    };
    Ok(Wired {
        control: ControlLoop {
            cfg,
            clock,
            core,
            stats: stats.clone(),
            signals,
            external,
            exits,
            remote: remote_rx,
            results,
            gps,
            tick_period,
            stall: hooks.stall.take(),
            motor: motor_tx,
            estop,
            motor_health,
            latch_recorder,
            events,
            trace_log,
            telemetry: telemetry_tx,
            notifier,
            summary_every,
            taps,
        },
        teardown: Teardown {
            clock,
            stats,
            cancel,
            supervisor: sup,
            sim: resolved.sim,
        },
    })
}

/// With MQTT and `mqtt.camera_enabled`: the thumbnail thread, perception's tap to it and the
/// MQTT link's feed from it.
fn start_thumbnails(
    cfg: &Config,
    cancel: &CancellationToken,
    sup: &mut Supervisor,
) -> Result<(Option<ThumbnailTap>, Option<CameraFeed>), DaemonError> {
    let m = &cfg.mqtt;
    if !(m.enabled && m.camera_enabled) {
        return Ok((None, None));
    }
    let setup = |p: crate::config::Problem| DaemonError::Setup(p.to_string());
    let settings = ThumbnailSettings {
        // The config's ranges keep these far inside u32 and u8.
        width_px: m.camera_width.min(4096) as u32,
        height_px: m.camera_height.min(4096) as u32,
        quality: m.camera_quality.clamp(1, 100) as u8,
        period: crate::config::period_from_hz("mqtt.camera_hz", m.camera_hz).map_err(setup)?,
    };
    let counters = Arc::new(ThumbnailCounters::default());
    let (tap, frames) = thumbnails::channel(settings, counters.clone());
    let (tx, rx) = watch::channel(None);
    let (c2, cancel) = (counters.clone(), cancel.clone());
    sup.worker("thumbnails", move || {
        thumbnails::run(settings, frames, tx, c2, cancel)
    })?;
    Ok((
        Some(tap),
        Some(CameraFeed {
            thumbnails: rx,
            counters,
        }),
    ))
}

fn log_start(cfg: &Config, resolved: &Resolved) {
    tracing::info!(
        robot = %cfg.robot.id,
        camera = %resolved.camera.describe(),
        gps = ?cfg.gps.backend,
        motor = ?cfg.motor.backend,
        waypoints = resolved.waypoints.len(),
        mode = %cfg.control.start_mode,
        "odbot starting"
    );
    if let Some(s) = &resolved.sim {
        let sc = &s.world().scenario;
        tracing::info!(
            scenario = %sc.description,
            obstacles = sc.obstacles.len(),
            start_x_m = sc.robot.x_m,
            start_y_m = sc.robot.y_m,
            heading_deg = sc.robot.heading_deg,
            "simulator ready"
        );
    }
}

/// The GPS source `gps.backend` names, started; the NMEA lines it sends (64 deep: dropped
/// and counted when the loop does not keep up).
fn start_gps(
    cfg: &Config,
    sim: &Option<Arc<SimWorld>>,
    clock: Clock,
    stats: &Arc<Stats>,
    cancel: &CancellationToken,
    sup: &mut Supervisor,
) -> Result<mpsc::Receiver<GpsLine>, DaemonError> {
    let (gps_tx, gps_rx) = mpsc::channel::<GpsLine>(64);
    match cfg.gps.backend {
        GpsBackend::Serial => {
            let (path, baud, counters, cancel) = (
                cfg.gps.path.clone(),
                cfg.gps.baud,
                stats.gps.clone(),
                cancel.clone(),
            );
            sup.worker("gps", move || {
                gps::run_serial(path, baud, clock, gps_tx, counters, cancel)
            })?;
        }
        GpsBackend::File => {
            let (path, counters, cancel) =
                (cfg.gps.path.clone(), stats.gps.clone(), cancel.clone());
            std::fs::metadata(&path)
                .map_err(|e| DaemonError::Setup(format!("gps.path: {}: {e}", path.display())))?;
            sup.worker("gps", move || {
                if let Err(e) = gps::run_file(&path, clock, gps_tx, counters, cancel) {
                    tracing::error!(path = %path.display(), error = %e, "GPS log unreadable");
                }
            })?;
        }
        GpsBackend::Sim => {
            let sim = sim.clone().ok_or_else(|| {
                DaemonError::Setup("gps.backend = \"sim\" without a simulator".into())
            })?;
            sup.task(
                "gps",
                gps::run_sim(sim, clock, gps_tx, stats.gps.clone(), cancel.clone()),
            );
        }
    }
    Ok(gps_rx)
}

/// Everything resolved from the config before the tasks start.
struct Resolved {
    camera: Box<dyn FrameSource>,
    sim: Option<Arc<SimWorld>>,
    frame: LocalFrame,
    waypoints: Vec<Enu>,
    perception: Perception,
}

fn resolve(cfg: &Config, hooks: &mut Hooks, clock: Clock) -> Result<Resolved, DaemonError> {
    let setup = DaemonError::Setup;
    let uses_sim = cfg.camera.backend == CameraBackend::Sim
        || cfg.gps.backend == GpsBackend::Sim
        || cfg.motor.backend == MotorBackend::Sim;
    let sim = if uses_sim {
        let world = sim::load_world(&cfg.sim.scenario).map_err(|e| setup(e.to_string()))?;
        Some(Arc::new(SimWorld::new(
            world,
            clock.now_ms(),
            cfg.gps.rate_hz,
        )))
    } else {
        None
    };
    let frame = match (&sim, cfg.gps.backend) {
        (Some(s), GpsBackend::Sim) => s.world().frame,
        _ => LocalFrame::new(crate::control::LatLon::new(
            cfg.mission.origin_lat,
            cfg.mission.origin_lon,
        )),
    };
    let waypoints: Vec<Enu> = if cfg.mission.waypoints.is_empty() {
        sim.as_ref()
            .map(|s| s.world().route.clone())
            .unwrap_or_default()
    } else {
        cfg.mission
            .waypoints
            .iter()
            .map(|w| frame.to_enu(w.latlon()))
            .collect()
    };
    let camera: Box<dyn FrameSource> = match hooks.camera.take() {
        Some(c) => c,
        None => match cfg.camera.backend {
            CameraBackend::Sim => Box::new(SimCamera::new(
                sim.clone()
                    .ok_or_else(|| setup("camera.backend = \"sim\" without a simulator".into()))?,
                clock,
                cfg.camera.fps,
            )),
            CameraBackend::File => Box::new(
                crate::io::camera::file::FileCamera::open(
                    &cfg.camera.path,
                    cfg.camera.fps,
                    cfg.camera.pace,
                    cfg.camera.loop_file,
                )
                .map_err(|e| setup(format!("camera.path: {e}")))?,
            ),
            CameraBackend::V4l2 => open_v4l2(cfg)?,
        },
    };
    let perception = load_perception(cfg)?;
    Ok(Resolved {
        camera,
        sim,
        frame,
        waypoints,
        perception,
    })
}

/// The perception stage `perception.model` names (shared with `replay`, so both run the same
/// model with the same settings).
pub fn load_perception(cfg: &Config) -> Result<Perception, DaemonError> {
    let setup = DaemonError::Setup;
    let spec = match cfg.perception.model.as_str() {
        "" => crate::perception::model::DEFAULT_MODEL_NAME,
        s => s,
    };
    let model = crate::perception::model::resolve(spec)
        .map_err(|e| setup(format!("perception.model: {e}")))?;
    let mut perception =
        Perception::with_dcd_path(&model, None, None, Some(cfg.perception.dcd_path))
            .map_err(|e| setup(format!("perception.model: {e}")))?;
    perception.set_threads(cfg.perception.frame_threads());
    Ok(perception)
}

/// Reads the e-stop latch from `robot.state_dir`: the recorder that keeps the file current
/// (`None` without a state directory) and, when the robot has to start latched, the event
/// that says why. An unreadable or malformed file latches (fail safe); a directory that
/// cannot take the file is a setup error, found now rather than at the first e-stop.
fn restore_latch(
    cfg: &Config,
    t_ms: u64,
) -> Result<(Option<latch::LatchRecorder>, Option<Event>), DaemonError> {
    use crate::control::EventKind;
    let Some(file) = latch::LatchFile::in_dir(&cfg.robot.state_dir) else {
        return Ok((None, None));
    };
    let (latched, detail) = match file.load() {
        Ok(true) => {
            tracing::warn!(
                path = %file.path().display(),
                start_mode = %cfg.control.start_mode,
                "e-stop latched before restart: starting in estop; release to continue"
            );
            (
                true,
                "e-stop latched before restart: release to continue".to_string(),
            )
        }
        Ok(false) => (false, String::new()),
        Err(e) => {
            tracing::error!(error = %e, "e-stop state unknown: starting in estop (fail safe); release to continue");
            (
                true,
                format!("{e}: e-stop latched (fail safe): release to continue"),
            )
        }
    };
    // Rewrite what holds now: proves the directory writable and replaces a corrupt file.
    file.store(latched)
        .map_err(|e| DaemonError::Setup(format!("robot.state_dir: {e}")))?;
    let event = latched.then_some(Event {
        t_ms,
        kind: EventKind::Failsafe,
        detail,
    });
    Ok((Some(latch::LatchRecorder::new(file, latched)), event))
}

/// The control core's settings from the config (shared with `replay`).
pub fn core_settings(cfg: &Config, frame: LocalFrame, waypoints: Vec<Enu>) -> CoreSettings {
    CoreSettings {
        control: cfg.control_params(),
        start_mode: cfg.control.start_mode,
        frame,
        waypoints,
        fix: FixPolicy {
            max_hdop: cfg.gps.max_hdop,
            min_fix_quality: cfg.gps.min_fix_quality,
            refuse_qualities: cfg.gps.refuse_qualities.clone(),
            course_min_speed_mps: cfg.gps.course_min_speed_mps,
        },
        link_loss: cfg.mqtt.on_link_loss,
        arming: arming::ArmingPolicy {
            // A robot that holds when the link goes must not drive off without one.
            require_remote_link: cfg.mqtt.enabled
                && cfg.mqtt.on_link_loss != crate::control::core::LinkLoss::Continue,
            require_motor_ack: cfg.motor.arm_requires_ack
                && cfg.motor.backend == MotorBackend::Serial,
        },
    }
}

fn open_v4l2(cfg: &Config) -> Result<Box<dyn FrameSource>, DaemonError> {
    use crate::config::PixelFormat;
    use crate::io::camera::v4l2::{FormatPreference, V4l2Settings};
    let settings = V4l2Settings {
        device: cfg.camera.path.clone(),
        width: cfg.camera.width,
        height: cfg.camera.height,
        fps: cfg.camera.fps.round() as u32,
        format: match cfg.camera.format {
            PixelFormat::Auto => FormatPreference::Auto,
            PixelFormat::Yuyv => FormatPreference::Yuyv,
            PixelFormat::Mjpg => FormatPreference::Mjpg,
        },
    };
    // A camera that cannot be opened is a runtime failure (exit 1): systemd retries, and
    // the device may appear (USB re-enumeration) by then.
    crate::io::camera::V4l2Source::open(&settings)
        .map(|s| Box::new(s) as Box<dyn FrameSource>)
        .map_err(|e| DaemonError::Failed(e.to_string()))
}

fn motor_sink(
    cfg: &Config,
    sim: &Option<Arc<SimWorld>>,
    mock_log: MockLog,
    stats: &Arc<Stats>,
    health: &Arc<MotorHealth>,
    cancel: &CancellationToken,
) -> Result<Box<dyn MotorSink>, DaemonError> {
    Ok(match cfg.motor.backend {
        MotorBackend::Serial => Box::new(SerialMotor::new(
            &cfg.motor.path,
            cfg.motor.baud,
            stats.motor.clone(),
            health.clone(),
            cancel.clone(),
        )),
        MotorBackend::Mock => Box::new(MockMotor::new(mock_log, &cfg.motor.path)),
        MotorBackend::Sim => Box::new(SimMotor {
            sim: sim.clone().ok_or_else(|| {
                DaemonError::Setup("motor.backend = \"sim\" without a simulator".into())
            })?,
        }),
    })
}

/// Writes decision-trace lines on its own thread (disk stalls never reach the loop).
fn trace_writer(
    path: &Path,
    sup: &mut Supervisor,
) -> Result<Option<std::sync::mpsc::SyncSender<String>>, DaemonError> {
    if path.as_os_str().is_empty() {
        return Ok(None);
    }
    let file = std::fs::File::create(path)
        .map_err(|e| DaemonError::Setup(format!("log.decision_log: {}: {e}", path.display())))?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<String>(1024);
    // It ends (flushed) when the daemon drops `tx` at shutdown.
    sup.worker("decision-log", move || {
        let mut w = std::io::BufWriter::new(file);
        while let Ok(line) = rx.recv() {
            if writeln!(w, "{line}").is_err() {
                tracing::error!("decision log: write failed; no more lines");
                return;
            }
            // Flush when the queue is drained, so the file is current but writes are batched.
            if let Ok(l) = rx.try_recv() {
                let _ = writeln!(w, "{l}");
            } else {
                let _ = w.flush();
            }
        }
        let _ = w.flush();
    })?;
    Ok(Some(tx))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perception_model_takes_a_built_in_name_or_the_default_and_names_itself_when_wrong() {
        let cfg = Config::load(None, &[]).expect("built-in default");
        assert_eq!(cfg.perception.model, "robust");
        assert!(load_perception(&cfg).is_ok());
        let cfg = Config::load(None, &["perception.model=".into()]).expect("empty = default");
        assert!(load_perception(&cfg).is_ok());
        let cfg = Config::load(None, &["perception.model=robsut".into()]).expect("a string");
        let e = load_perception(&cfg)
            .err()
            .expect("unknown name")
            .to_string();
        assert!(
            e.contains("perception.model") && e.contains("robsut") && e.contains("thesis"),
            "{e}"
        );
    }
}
