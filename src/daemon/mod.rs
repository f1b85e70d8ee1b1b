//! The on-robot daemon (`odbot run`): wires the sources, perception, the control core and the
//! motor with tokio, as ARCHITECTURE.md draws it:
//!
//! ```text
//! camera thread ──watch (latest frame)──▶ perception thread ──mpsc(8)──▶ control loop ──orders──▶ motor thread
//! gps task ──mpsc(64) NMEA lines──────────────────────────────────────▶ control loop
//! remote (MQTT) ──mpsc──▶ control loop ──events broadcast(256) / telemetry watch──▶ remote
//! remote (MQTT), operator hook ──e-stop latch (direct)──────────────────────────▶ motor thread
//! motor replies ──health (faults, ACKs)──▶ control loop
//! ```
//!
//! An e-stop reaches the motor thread without the control loop (`orders`): the motors stop
//! even while the loop is busy or stalled; the loop still takes the e-stop as a command, and
//! only the loop releases it.
//!
//! Queues and what happens when they are full: the frame `watch` and the motor orders hold
//! only the latest value (a slow reader skips, never queues); perception results (8) and NMEA
//! lines (64) are dropped and counted when the control loop does not keep up; the events
//! broadcast (256) drops the oldest for a lagging reader; the decision-log writer (1024
//! lines) drops and counts.
//!
//! Blocking work runs on dedicated threads (camera capture and decoding, perception, serial
//! I/O), never on the reactor. The control loop ticks at `control.rate_hz` and also at once
//! when a perception result or an operator command arrives, so a frame never waits for the
//! next period. Shutdown (SIGTERM, SIGINT, mission complete, or a failed task) commands a
//! stop first and waits (100 ms at most) until the motor task has written it, then cancels
//! every task and awaits every thread and task (`shutdown::Tracked`, 2 s for all), so the
//! MQTT link's `offline` and DISCONNECT are out before `run` returns; a panicked task stops
//! the motors and makes the daemon exit non-zero so that systemd restarts it.

pub mod arming;
pub mod camera;
pub mod clock;
pub mod core;
pub mod fixture;
pub mod gps;
pub mod health;
pub mod journal;
pub mod latch;
pub mod latency;
pub mod motor;
pub mod orders;
pub mod perceive;
pub mod position;
pub mod ready;
pub mod recorder;
pub mod replay;
pub mod shutdown;
pub mod sim;
pub mod stats;
pub mod systemd;
pub mod trace;

use self::camera::LatestFrame;
use self::clock::Clock;
use self::core::{Core, CoreSettings, Input, Taken};
use self::gps::GpsLine;
use self::health::MotorHealth;
use self::motor::{MockLog, MockMotor, MotorSink, MotorTiming, SerialMotor, SimMotor};
use self::orders::{EstopLatch, LatchFollower};
use self::position::FixPolicy;
use self::shutdown::Tracked;
use self::sim::SimWorld;
use self::stats::Stats;
use crate::config::{CameraBackend, Config, GpsBackend, MotorBackend};
use crate::control::{Command, Enu, Event, LocalFrame, MotorCommand, Perceived};
use crate::io::camera::{CameraError, CapturedFrame, FrameSource};
use crate::io::remote::telemetry::Telemetry;
use crate::perception::pipeline::Perception;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

/// Why the daemon stopped, when it stopped cleanly.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The last waypoint was reached and `mission.exit_on_complete` is set.
    MissionComplete,
    /// SIGTERM or SIGINT.
    Signal(&'static str),
    /// The caller's cancellation token (library use, tests).
    Cancelled,
}

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// A configured input cannot be used (exit status 2).
    #[error("{0}")]
    Setup(String),
    /// A task failed or panicked while running (exit status 1; systemd restarts).
    #[error("{0}")]
    Failed(String),
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct Report {
    pub outcome: Outcome,
    /// The simulated vehicle's run, when the simulator was in use.
    pub sim: Option<sim::SimOutcome>,
    pub latency: Option<latency::LatencySummary>,
}

/// An operator's input to the control loop (from MQTT, or a test).
pub use crate::io::remote::mqtt::RemoteInput;

/// Extension points for tests and library users: each replaces what the config names.
#[derive(Default)]
pub struct Hooks {
    /// A camera in place of the configured one.
    pub camera: Option<Box<dyn FrameSource>>,
    /// Where the mock motor records (otherwise a private log).
    pub mock_log: Option<MockLog>,
    /// Cancelling it shuts the daemon down like a signal.
    pub cancel: Option<CancellationToken>,
    /// Operator inputs (in addition to MQTT when enabled).
    pub remote: Option<mpsc::Receiver<RemoteInput>>,
    /// Receives every decision-trace record (as well as the configured log file).
    pub trace: Option<mpsc::UnboundedSender<trace::TraceRecord>>,
    /// Receives every event.
    pub events: Option<broadcast::Sender<Event>>,
    /// Shared counters (for tests that look inside).
    pub stats: Option<Arc<Stats>>,
    /// Receives every camera frame as captured (the recorder). Bounded by the caller; a
    /// full tap drops the frame for the tap only and counts it in `Stats::tap_dropped`.
    pub frame_tap: Option<std::sync::mpsc::SyncSender<Arc<camera::CameraFrame>>>,
    /// Receives every NMEA line as the control loop takes it (the recorder).
    pub gps_tap: Option<mpsc::UnboundedSender<GpsLine>>,
    /// Receives every operator input with the time the control loop took it (the recorder).
    pub remote_tap: Option<mpsc::UnboundedSender<(u64, RemoteInput)>>,
    /// Test-only: while it holds `true` the control loop stops at the top of its next
    /// iteration (takes no input, hands the motor thread no command, feeds no watchdog), as
    /// a deadlocked or starved loop would, so that tests can show what the motor side does
    /// without it. Cancelling still ends the run. Not for production use.
    pub stall: Option<watch::Receiver<bool>>,
}

/// The sim camera backend.
struct SimCamera {
    sim: Arc<SimWorld>,
    clock: Clock,
    fps: f64,
    buf: Vec<u8>,
}

impl FrameSource for SimCamera {
    fn describe(&self) -> String {
        "sim (scene renderer)".into()
    }

    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError> {
        match self.sim.render(self.clock.now_ms(), &mut self.buf) {
            Some(image) => Ok(Some(CapturedFrame { image, raw: None })),
            None => Err(CameraError::BadFrame {
                source_name: self.describe(),
                reason: "renderer produced a frame of the wrong size".into(),
            }),
        }
    }

    fn pace_fps(&self) -> Option<f64> {
        Some(self.fps)
    }
}

/// How long shutdown waits for the motor task to write the stop before it cancels it.
const MOTOR_STOP_WAIT: Duration = Duration::from_millis(100);
/// One deadline for every task and thread to end after the cancel (the MQTT link's clean
/// close takes at most `mqtt::CLOSE_TIMEOUT` of it).
const SHUTDOWN_TIMEOUT: Duration = Duration::from_secs(2);

/// A worker thread's end, for the supervisor.
struct WorkerExit {
    name: &'static str,
    panicked: Option<String>,
}

fn spawn_worker(
    name: &'static str,
    exits: mpsc::UnboundedSender<WorkerExit>,
    f: impl FnOnce() + Send + 'static,
) -> Result<std::thread::JoinHandle<()>, DaemonError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
            let panicked = r.err().map(|p| {
                p.downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| p.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into())
            });
            let _ = exits.send(WorkerExit { name, panicked });
        })
        .map_err(|e| DaemonError::Failed(format!("cannot start the {name} thread: {e}")))
}

/// Spawns an async task whose panic reaches the supervisor like a thread's; shutdown awaits
/// it through `tracked`.
fn spawn_task(
    name: &'static str,
    exits: mpsc::UnboundedSender<WorkerExit>,
    tracked: &mut Tracked,
    f: impl std::future::Future<Output = ()> + Send + 'static,
) {
    let task = tokio::spawn(f);
    let work = task.abort_handle();
    let supervisor = tokio::spawn(async move {
        let panicked = match task.await {
            Err(e) if e.is_panic() => Some(format!("{e}")),
            _ => None,
        };
        let _ = exits.send(WorkerExit { name, panicked });
    });
    tracked.task(name, supervisor, work);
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
            CameraBackend::Sim => Box::new(SimCamera {
                sim: sim
                    .clone()
                    .ok_or_else(|| setup("camera.backend = \"sim\" without a simulator".into()))?,
                clock,
                fps: cfg.camera.fps,
                buf: Vec::new(),
            }),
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
    Perception::with_dcd_path(&model, None, None, Some(cfg.perception.dcd_path))
        .map_err(|e| setup(format!("perception.model: {e}")))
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
                && cfg.mqtt.on_link_loss != crate::config::LinkLoss::Continue,
            require_motor_ack: cfg.motor.arm_requires_ack
                && cfg.motor.backend == MotorBackend::Serial,
        },
    }
}

/// The motor link as the motor task reports it (ACKs exist only on the serial line).
fn motor_link(cfg: &Config, stats: &Stats) -> arming::MotorLink {
    arming::MotorLink {
        open: Stats::flag(&stats.motor_link_up),
        acked: cfg.motor.backend != MotorBackend::Serial || Stats::flag(&stats.motor_acked),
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
            stats.clone(),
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
    path: &std::path::Path,
    exits: mpsc::UnboundedSender<WorkerExit>,
    tracked: &mut Tracked,
) -> Result<Option<std::sync::mpsc::SyncSender<String>>, DaemonError> {
    if path.as_os_str().is_empty() {
        return Ok(None);
    }
    let file = std::fs::File::create(path)
        .map_err(|e| DaemonError::Setup(format!("log.decision_log: {}: {e}", path.display())))?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<String>(1024);
    let writer = spawn_worker("decision-log", exits, move || {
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
    // It ends (flushed) when the daemon drops `tx` at shutdown.
    tracked.thread("decision-log", writer);
    Ok(Some(tx))
}

/// Runs the daemon until a signal, the end of the mission (when configured), the caller's
/// cancellation, or a failed task.
pub async fn run(cfg: Config, mut hooks: Hooks) -> Result<Report, DaemonError> {
    let clock = Clock::start();
    let resolved = resolve(&cfg, &mut hooks, clock)?;
    let stats = hooks.stats.take().unwrap_or_default();
    let cancel = CancellationToken::new();
    let external = hooks.cancel.take().unwrap_or_default();
    let (exits_tx, mut exits_rx) = mpsc::unbounded_channel::<WorkerExit>();
    let events = hooks
        .events
        .take()
        .unwrap_or_else(|| broadcast::channel(256).0);
    let handle = tokio::runtime::Handle::current();
    let notifier = systemd::Notifier::from_env();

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

    // Before any task starts: a SIGTERM as soon as `online` is out must reach the shutdown
    // below, not the default action (which ends the process with no stop and no `offline`).
    let mut sigterm = signals::Signals::new()?;

    // Camera -> perception.
    let (frame_tx, frame_rx) = watch::channel::<LatestFrame>(None);
    let (result_tx, mut result_rx) = mpsc::channel::<(Perceived, Instant)>(8);
    let mut tracked = Tracked::default();
    {
        let (source, stats, cancel) = (resolved.camera, stats.clone(), cancel.clone());
        let tap = hooks.frame_tap.take();
        let camera = spawn_worker("camera", exits_tx.clone(), move || {
            let _ = camera::run(source, clock, frame_tx, tap, stats, cancel);
        })?;
        tracked.thread("camera", camera);
    }
    {
        let (perception, stats, cancel, handle) = (
            resolved.perception,
            stats.clone(),
            cancel.clone(),
            handle.clone(),
        );
        let sides = cfg.avoidance.policy.needs_sides();
        let perception = spawn_worker("perception", exits_tx.clone(), move || {
            perceive::run(
                perception, sides, frame_rx, result_tx, stats, handle, cancel,
            )
        })?;
        tracked.thread("perception", perception);
    }

    // GPS.
    let (gps_tx, mut gps_rx) = mpsc::channel::<GpsLine>(64);
    match cfg.gps.backend {
        GpsBackend::Serial => {
            let (path, baud, stats, cancel) = (
                cfg.gps.path.clone(),
                cfg.gps.baud,
                stats.clone(),
                cancel.clone(),
            );
            let gps = spawn_worker("gps", exits_tx.clone(), move || {
                gps::run_serial(path, baud, clock, gps_tx, stats, cancel)
            })?;
            tracked.thread("gps", gps);
        }
        GpsBackend::File => {
            let (path, stats, cancel) = (cfg.gps.path.clone(), stats.clone(), cancel.clone());
            std::fs::metadata(&path)
                .map_err(|e| DaemonError::Setup(format!("gps.path: {}: {e}", path.display())))?;
            let gps = spawn_worker("gps", exits_tx.clone(), move || {
                if let Err(e) = gps::run_file(&path, clock, gps_tx, stats, cancel) {
                    tracing::error!(path = %path.display(), error = %e, "GPS log unreadable");
                }
            })?;
            tracked.thread("gps", gps);
        }
        GpsBackend::Sim => {
            let sim = resolved.sim.clone().ok_or_else(|| {
                DaemonError::Setup("gps.backend = \"sim\" without a simulator".into())
            })?;
            spawn_task(
                "gps",
                exits_tx.clone(),
                &mut tracked,
                gps::run_sim(sim, clock, gps_tx, stats.clone(), cancel.clone()),
            );
        }
    }

    // Motor. Only a serial controller replies, so only it can be required to ACK.
    let (motor_tx, estop_latch, motor_rx) = orders::channel();
    let motor_health = Arc::new(MotorHealth::new(match cfg.motor.backend {
        MotorBackend::Serial => cfg.motor.ack_timeout_ms,
        MotorBackend::Mock | MotorBackend::Sim => 0,
    }));
    {
        let mock_log = hooks.mock_log.take().unwrap_or_default();
        let sink = motor_sink(
            &cfg,
            &resolved.sim,
            mock_log,
            &stats,
            &motor_health,
            &cancel,
        )?;
        let timing = MotorTiming {
            rate_hz: cfg.motor.rate_hz,
            reconnect_min_ms: cfg.motor.reconnect_min_ms,
            reconnect_max_ms: cfg.motor.reconnect_max_ms,
            command_max_age_ms: cfg.motor.command_max_age_ms,
        };
        let (stats, events, cancel, handle) = (
            stats.clone(),
            events.clone(),
            cancel.clone(),
            handle.clone(),
        );
        let motor = spawn_worker("motor", exits_tx.clone(), move || {
            motor::run(sink, timing, clock, motor_rx, stats, events, handle, cancel)
        })?;
        tracked.thread("motor", motor);
    }

    let trace_tx = trace_writer(&cfg.log.decision_log, exits_tx.clone(), &mut tracked)?;
    let (telemetry_tx, telemetry_rx) = watch::channel::<Option<Telemetry>>(None);
    hooks.remote = hooks
        .remote
        .take()
        .map(|rx| direct_estop(rx, estop_latch.clone(), &cancel, &mut tracked));
    let mut remote_rx = match start_remote(
        &cfg,
        &resolved.frame,
        &mut hooks,
        &events,
        &cancel,
        clock,
        &mut tracked,
    )? {
        Some((rx, link)) => {
            if let Some(link) = link {
                let mqtt = link.start(telemetry_rx, estop_latch.clone());
                spawn_task("mqtt", exits_tx.clone(), &mut tracked, mqtt);
            }
            Some(rx)
        }
        None => None,
    };
    let gps_tap = hooks.gps_tap.take();
    let remote_tap = hooks.remote_tap.take();
    let hook_trace = hooks.trace.take();
    let mut stall = hooks.stall.take();
    let mut estop = LatchFollower::new(estop_latch);

    let mut settings = core_settings(&cfg, resolved.frame, resolved.waypoints);
    let (mut latch_recorder, latched_event) = restore_latch(&cfg, clock.now_ms())?;
    if latched_event.is_some() {
        settings.start_mode = crate::control::Mode::Estop;
    }
    let mut core = Core::new(settings);
    if let Some(e) = latched_event {
        core.push_event(e);
    }

    // READY=1 once the devices are open (see `ready`), polled after every tick.
    let mut ready = ready::ReadyGate::default();
    let watchdog_every = notifier.watchdog_ping_period();
    let mut last_watchdog = Instant::now();
    let setup = |p: crate::config::Problem| DaemonError::Setup(p.to_string());
    let tick_period =
        crate::config::period_from_hz("control.rate_hz", cfg.control.rate_hz).map_err(setup)?;
    let mut tick = tokio::time::interval(tick_period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let summary_every = if cfg.log.summary_period_s > 0.0 {
        Some(
            crate::config::period_from_secs("log.summary_period_s", cfg.log.summary_period_s)
                .map_err(setup)?,
        )
    } else {
        None
    };
    let mut last_summary = Instant::now();
    let mut pending_latency: Option<(u64, Instant)> = None;

    let outcome: Result<Outcome, DaemonError> = loop {
        if let Some(gate) = &mut stall {
            // The test hook (`Hooks::stall`): wait here, commanding nothing, until released.
            if *gate.borrow() {
                tokio::select! {
                    biased;
                    _ = external.cancelled() => break Ok(Outcome::Cancelled),
                    _ = gate.wait_for(|stalled| !*stalled) => {}
                }
            }
        }
        // Which input woke the loop: the core's `on_input` says whether it ticks now (a new
        // presence or an operator input acts at once; an NMEA line waits for the period).
        let tick_now = tokio::select! {
            biased;
            sig = sigterm.recv() => break Ok(Outcome::Signal(sig)),
            _ = external.cancelled() => break Ok(Outcome::Cancelled),
            // The test hook stalls the loop now, not after its next tick.
            _ = stall_requested(&mut stall) => continue,
            Some(exit) = exits_rx.recv() => {
                match exit.panicked {
                    Some(msg) => break Err(DaemonError::Failed(format!("the {} task panicked: {msg}", exit.name))),
                    None => {
                        tracing::warn!(task = exit.name, "task ended");
                        continue;
                    }
                }
            }
            Some(input) = recv_remote(&mut remote_rx) => {
                let t_ms = clock.now_ms();
                if let Some(tap) = &remote_tap {
                    let _ = tap.send((t_ms, input.clone()));
                }
                if let RemoteInput::Command(c) = &input {
                    // Heartbeats come at 2 Hz or more: not worth a line each.
                    if *c == Command::Heartbeat {
                        tracing::trace!("operator heartbeat");
                    } else {
                        tracing::info!(command = ?c, "operator command");
                    }
                    if *c == Command::EstopEngage {
                        estop.taken();
                    }
                }
                core.on_input(t_ms, Input::Remote(input)).tick_now
            }
            Some((p, captured_at)) = result_rx.recv() => {
                let wake = core.on_input(clock.now_ms(), Input::Perceived(p));
                if wake.taken == (Taken::Perceived { fresh: true }) {
                    pending_latency = Some((p.frame, captured_at));
                }
                wake.tick_now
            }
            Some(line) = gps_rx.recv() => {
                // Stamped on arrival by the GPS source, not when the loop gets to it.
                let wake = core.on_input(line.t_ms, Input::Nmea(&line.line));
                if let Some(tap) = &gps_tap {
                    let _ = tap.send(line);
                }
                if let Taken::Nmea(position::LineOutcome::Refused(r)) = &wake.taken {
                    tracing::debug!(reason = %r, "GPS fix refused");
                }
                wake.tick_now
            }
            _ = tick.tick() => true,
        };
        if !tick_now {
            continue;
        }
        let t_ms = clock.now_ms();
        core.on_motor_link(motor_link(&cfg, &stats));
        core.on_motor_fault(t_ms, motor_health.fault(Instant::now()));
        let report = core.tick(t_ms);
        // The latch follows the mode: engaged for an estop the motor side has not seen (the
        // one restored from the latch file), released after the core's release.
        if estop.follow(report.output.snapshot.mode == crate::control::Mode::Estop) == Some(false) {
            tracing::info!("e-stop released: the motor task takes the loop's commands again");
        }
        motor_tx.send_replace(report.output.command);
        // After the command is out: the latch file follows the mode (a write is rare).
        if let Some(r) = &mut latch_recorder {
            if let Some(e) = r.observe(report.output.snapshot.mode) {
                tracing::error!(error = %e, "e-stop latch not recorded; retrying every tick");
            }
        }
        // Capture to command handed to the motor task, once per frame.
        if let Some((frame, captured_at)) = pending_latency.take() {
            if report.trace.frame == Some(frame) {
                stats.record_latency(captured_at.elapsed().as_secs_f64() * 1e3);
            }
        }
        for e in &report.output.events {
            tracing::info!(kind = e.kind.name(), detail = %e.detail, t_ms = e.t_ms, "event");
            let _ = events.send(e.clone());
        }
        if let Some(tx) = &trace_tx {
            if tx.try_send(report.trace.to_line()).is_err() {
                Stats::bump(&stats.trace_dropped);
            }
        }
        if let Some(tx) = &hook_trace {
            let _ = tx.send(report.trace.clone());
        }
        if telemetry_tx.receiver_count() > 0 {
            telemetry_tx.send_replace(Some(telemetry(&core, &report, &stats, t_ms)));
        }
        ready.poll(&stats, &notifier);
        if let Some(every) = watchdog_every {
            if last_watchdog.elapsed() >= every {
                if let Err(e) = notifier.watchdog() {
                    tracing::warn!(error = %e, "systemd watchdog notify failed");
                }
                last_watchdog = Instant::now();
            }
        }
        if let Some(every) = summary_every {
            if last_summary.elapsed() >= every {
                log_summary(&core, &stats, &report.trace);
                let _ = notifier.status(&status_line(&core, &stats, &report.trace));
                last_summary = Instant::now();
            }
        }
        if report.mission_complete && cfg.mission.exit_on_complete {
            break Ok(Outcome::MissionComplete);
        }
    };

    // Stop first, then tear down.
    motor_tx.send_replace(MotorCommand::STOP);
    if let Err(e) = notifier.stopping() {
        tracing::warn!(error = %e, "systemd notify (STOPPING) failed");
    }
    match &outcome {
        Ok(o) => tracing::info!(reason = ?o, "shutting down: motors stopped"),
        Err(e) => tracing::error!(error = %e, "shutting down after a failure: motors stopped"),
    }
    // Cancel once the motor task has written the stop while it still runs its loop (it
    // wakes on the changed command), or after a short wait when the link is down; it sends
    // a stop again as its last sentence either way.
    let stop_deadline = Instant::now() + MOTOR_STOP_WAIT;
    while !stats.motor_stopped() && Instant::now() < stop_deadline {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    if !stats.motor_stopped() {
        tracing::warn!(
            wait_ms = MOTOR_STOP_WAIT.as_millis() as u64,
            "the motor task has not written the stop yet; cancelling (it sends a final stop)"
        );
    }
    cancel.cancel();
    // The decision-log writer ends, flushed, when its queue's last sender goes.
    drop(trace_tx);
    // Every task and thread, the MQTT link's `offline` and DISCONNECT included, before the
    // runtime that `odbot run` built is dropped.
    tracked.join(SHUTDOWN_TIMEOUT).await;
    let sim_outcome = resolved.sim.as_ref().map(|s| s.outcome(clock.now_ms()));
    if let Some(o) = sim_outcome {
        tracing::info!(
            x_m = o.position.x_m,
            y_m = o.position.y_m,
            collided = o.collided,
            min_clearance_m = o.min_clearance_m,
            path_length_m = o.path_length_m,
            "simulated run"
        );
        if o.collided && matches!(outcome, Ok(Outcome::MissionComplete)) {
            tracing::warn!("the mission completed, but the robot touched an obstacle on the way");
        }
    }
    let latency = stats.latency();
    if let Some(l) = latency {
        tracing::info!(
            frames = l.count,
            p50_ms = l.p50_ms,
            p99_ms = l.p99_ms,
            max_ms = l.max_ms,
            "capture-to-command latency (last 1024 frames)"
        );
    }
    outcome.map(|outcome| Report {
        outcome,
        sim: sim_outcome,
        latency,
    })
}

/// The MQTT password: the first line of `mqtt.password_file`, or of the systemd credential
/// `mqtt.password_credential` in `credentials_dir` (`$CREDENTIALS_DIRECTORY`). An empty
/// first line is no password (the unit's `SetCredential=` default when /etc/odbot/mqtt-password
/// does not exist).
fn mqtt_password(
    m: &crate::config::MqttConfig,
    credentials_dir: Option<&Path>,
) -> Result<Option<String>, DaemonError> {
    let (key, path) = if !m.password_file.as_os_str().is_empty() {
        ("mqtt.password_file", m.password_file.clone())
    } else if !m.password_credential.is_empty() {
        let Some(dir) = credentials_dir else {
            if m.username.is_empty() {
                // No authentication configured: nothing needs the credential.
                return Ok(None);
            }
            return Err(DaemonError::Setup(format!(
                "mqtt.password_credential = {:?}: $CREDENTIALS_DIRECTORY is not set (not started by systemd with LoadCredential={}:...); set mqtt.password_file to run by hand",
                m.password_credential, m.password_credential
            )));
        };
        ("mqtt.password_credential", dir.join(&m.password_credential))
    } else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| DaemonError::Setup(format!("{key}: {}: {e}", path.display())))?;
    let first = text.lines().next().unwrap_or_default();
    Ok((!first.is_empty()).then(|| first.to_string()))
}

/// The MQTT link, ready to start once the telemetry channel exists.
struct PendingLink {
    settings: crate::io::remote::mqtt::MqttSettings,
    ctx: crate::io::remote::command::DecodeContext,
    inputs: mpsc::Sender<RemoteInput>,
    events: broadcast::Receiver<Event>,
    clock: Clock,
    cancel: CancellationToken,
}

impl PendingLink {
    async fn start(self, telemetry: watch::Receiver<Option<Telemetry>>, estop: EstopLatch) {
        use crate::io::remote::mqtt::{run, RemoteLink};
        let clock = self.clock;
        let link = RemoteLink::new(self.inputs, telemetry, self.events)
            .with_clock(Arc::new(move || clock.now_ms()))
            .with_estop(Arc::new(move || estop.engage()));
        if let Err(e) = run(self.settings, self.ctx, link, self.cancel).await {
            tracing::error!(error = %e, "MQTT link stopped");
        }
    }
}

/// The channel the control loop reads operator inputs from: MQTT (when enabled) and the
/// caller's hook, merged.
#[allow(clippy::type_complexity)]
fn start_remote(
    cfg: &Config,
    frame: &LocalFrame,
    hooks: &mut Hooks,
    events: &broadcast::Sender<Event>,
    cancel: &CancellationToken,
    clock: Clock,
    tracked: &mut Tracked,
) -> Result<Option<(mpsc::Receiver<RemoteInput>, Option<PendingLink>)>, DaemonError> {
    let hook = hooks.remote.take();
    if !cfg.mqtt.enabled {
        return Ok(hook.map(|rx| (rx, None)));
    }
    let m = &cfg.mqtt;
    let credentials_dir = std::env::var_os("CREDENTIALS_DIRECTORY").map(PathBuf::from);
    let password = mqtt_password(m, credentials_dir.as_deref())?;
    let mut settings =
        crate::io::remote::mqtt::MqttSettings::new(cfg.robot.id.clone(), m.host.clone(), m.port);
    settings.socket_path = m.socket_path().map(Path::to_path_buf);
    settings.username = (!m.username.is_empty()).then(|| m.username.clone());
    settings.password = password;
    settings.telemetry_hz = m.telemetry_hz;
    settings.route_period_s = m.route_period_s;
    settings.keep_alive_s = m.keep_alive_s;
    settings.reconnect_min_ms = m.reconnect_min_ms;
    settings.reconnect_max_ms = m.reconnect_max_ms;
    settings.tls_ca_file = (!m.tls_ca_file.as_os_str().is_empty()).then(|| m.tls_ca_file.clone());
    settings
        .validate()
        .map_err(|e| DaemonError::Setup(format!("mqtt: {e}")))?;
    let ctx = replay::decode_context(cfg, *frame);
    // Operator inputs: 64 deep; the link rejects commands ("controller busy") when full and
    // never drops an e-stop or a link change (see `RemoteLink::inputs`).
    let (tx, rx) = mpsc::channel(64);
    if let Some(hook) = hook {
        // The hook's inputs join MQTT's on the one channel the loop reads.
        forward_inputs("remote-hook", hook, tx.clone(), cancel, tracked, |_| {});
    }
    tracing::info!(host = %m.host, port = m.port, robot = %cfg.robot.id, "MQTT remote link enabled");
    Ok(Some((
        rx,
        Some(PendingLink {
            settings,
            ctx,
            inputs: tx,
            events: events.subscribe(),
            clock,
            cancel: cancel.clone(),
        }),
    )))
}

/// The operator hook's inputs, passed on in order, with the direct e-stop path: an e-stop
/// engages the motor side's latch as it goes by, before the control loop takes it.
fn direct_estop(
    hook: mpsc::Receiver<RemoteInput>,
    latch: EstopLatch,
    cancel: &CancellationToken,
    tracked: &mut Tracked,
) -> mpsc::Receiver<RemoteInput> {
    let (tx, rx) = mpsc::channel(64);
    forward_inputs("remote-estop", hook, tx, cancel, tracked, move |i| {
        if *i == RemoteInput::Command(Command::EstopEngage) {
            latch.engage();
        }
    });
    rx
}

/// Starts the task `name` that passes `rx`'s inputs on to `tx` in order, handing each to
/// `on_input` as it goes by. It ends when `rx` ends, when `tx`'s reader is gone, or on
/// `cancel`: the caller of a hook may hold its sender past the daemon's end, and shutdown
/// awaits the task through `tracked`. A full `tx` holds the input back until the loop makes
/// room, so nothing is dropped or reordered here (an e-stop's `on_input` has run by then).
fn forward_inputs(
    name: &'static str,
    mut rx: mpsc::Receiver<RemoteInput>,
    tx: mpsc::Sender<RemoteInput>,
    cancel: &CancellationToken,
    tracked: &mut Tracked,
    mut on_input: impl FnMut(&RemoteInput) + Send + 'static,
) {
    let cancel = cancel.clone();
    let forward = tokio::spawn(async move {
        loop {
            let input = tokio::select! {
                _ = cancel.cancelled() => return,
                i = rx.recv() => i,
            };
            let Some(i) = input else { return };
            on_input(&i);
            if tx.send(i).await.is_err() {
                return;
            }
        }
    });
    let work = forward.abort_handle();
    tracked.task(name, forward, work);
}

/// The telemetry snapshot after a tick.
fn telemetry(core: &Core, report: &core::TickReport, stats: &Stats, t_ms: u64) -> Telemetry {
    let tr = core.tracker();
    let latency = stats.latency();
    let out = &report.output;
    Telemetry {
        t_ms,
        mode: out.snapshot.mode,
        lat: tr.latest.map(|l| l.lat_deg),
        lon: tr.latest.map(|l| l.lon_deg),
        fix_quality: tr.fix_quality,
        hdop: tr.hdop,
        heading_deg: tr.heading_deg(),
        speed_mps: Some(out.command.speed_mps),
        steer_deg: Some(out.command.steer_deg),
        presence: core.perceived().map(|p| p.presence.centre),
        avoiding: out.snapshot.avoiding,
        waypoint_index: out.snapshot.waypoint_index,
        waypoint_distance_m: out.snapshot.waypoint_distance_m,
        frame_age_ms: core.perceived().map(|p| t_ms.saturating_sub(p.captured_ms)),
        latency_p50_ms: latency.map(|l| l.p50_ms),
        latency_p99_ms: latency.map(|l| l.p99_ms),
    }
}

/// Returns once the test hook (`Hooks::stall`) asks for a stall; never without the hook.
async fn stall_requested(gate: &mut Option<watch::Receiver<bool>>) {
    match gate {
        Some(g) => {
            if g.wait_for(|stalled| *stalled).await.is_err() {
                std::future::pending::<()>().await;
            }
        }
        None => std::future::pending().await,
    }
}

async fn recv_remote(rx: &mut Option<mpsc::Receiver<RemoteInput>>) -> Option<RemoteInput> {
    match rx {
        Some(r) => match r.recv().await {
            Some(v) => Some(v),
            None => {
                *rx = None;
                std::future::pending().await
            }
        },
        None => std::future::pending().await,
    }
}

/// One line for `systemctl status`.
fn status_line(core: &Core, stats: &Stats, last: &trace::TraceRecord) -> String {
    let p99 = stats
        .latency()
        .map_or("-".to_string(), |l| format!("{:.1} ms", l.p99_ms));
    format!(
        "mode {}, presence {}, {:.2} m/s, {} frames, latency p99 {p99}",
        core.mode(),
        last.presence.map_or("-".into(), |p| format!("{p:.2}")),
        last.speed_mps,
        Stats::get(&stats.frames_captured),
    )
}

fn log_summary(core: &Core, stats: &Stats, last: &trace::TraceRecord) {
    let l = stats.latency();
    tracing::info!(
        mode = %core.mode(),
        frames = Stats::get(&stats.frames_captured),
        processed = Stats::get(&stats.frames_processed),
        bad_frames = Stats::get(&stats.frames_bad),
        presence = last.presence,
        avoiding = last.avoiding,
        speed_mps = last.speed_mps,
        steer_deg = last.steer_deg,
        waypoint = last.waypoint_index,
        nmea_lines = core.counters.nmea_lines,
        nmea_rejected = core.counters.nmea_rejected,
        latency_p50_ms = l.map(|l| l.p50_ms),
        latency_p99_ms = l.map(|l| l.p99_ms),
        "status"
    );
}

mod signals {
    //! SIGTERM and SIGINT as one stream.
    use super::DaemonError;
    use tokio::signal::unix::{signal, Signal, SignalKind};

    pub struct Signals {
        term: Signal,
        int: Signal,
    }

    impl Signals {
        pub fn new() -> Result<Self, DaemonError> {
            let f = |k| signal(k).map_err(|e| DaemonError::Failed(format!("signal handler: {e}")));
            Ok(Self {
                term: f(SignalKind::terminate())?,
                int: f(SignalKind::interrupt())?,
            })
        }

        pub async fn recv(&mut self) -> &'static str {
            tokio::select! {
                _ = self.term.recv() => "SIGTERM",
                _ = self.int.recv() => "SIGINT",
            }
        }
    }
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

    #[test]
    fn the_mqtt_password_comes_from_the_file_or_the_systemd_credential() {
        let dir = std::env::temp_dir().join(format!("odbot-cred-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join("mqtt-password"), "s3cret\nignored\n").expect("write");
        std::fs::write(dir.join("empty"), "").expect("write");
        let mut m = Config::default().mqtt;
        assert_eq!(
            m.password_credential, "mqtt-password",
            "the unit's credential"
        );
        m.password_credential.clear();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(None),
            "none configured"
        );

        m.password_credential = "mqtt-password".into();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(Some("s3cret".to_string())),
            "the credential's first line"
        );
        m.password_credential = "empty".into();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(None),
            "an empty credential (the unit's SetCredential= default) is no password"
        );
        // Run by hand (no $CREDENTIALS_DIRECTORY): fine without a user, an error naming the
        // key with one.
        assert_eq!(mqtt_password(&m, None).ok(), Some(None));
        m.username = "robot".into();
        let e = mqtt_password(&m, None)
            .expect_err("no credentials dir")
            .to_string();
        assert!(
            e.contains("mqtt.password_credential") && e.contains("CREDENTIALS_DIRECTORY"),
            "{e}"
        );
        m.password_credential = "missing".into();
        let e = mqtt_password(&m, Some(&dir))
            .expect_err("missing")
            .to_string();
        assert!(e.contains("missing"), "{e}");

        m.password_credential.clear();
        m.password_file = dir.join("mqtt-password");
        assert_eq!(
            mqtt_password(&m, None).ok(),
            Some(Some("s3cret".to_string())),
            "the password file's first line"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
