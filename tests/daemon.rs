//! The daemon end to end: the simulated Table 6 mission, the motor and GPS tasks over real
//! pseudo-terminal pairs, every failsafe, shutdown, and configuration errors.

use odbot::config::Config;
use odbot::control::trace::TraceRecord;
use odbot::control::{Command, Event, EventKind, Mode};
use odbot::daemon::stats::Stats;
use odbot::daemon::{self, DaemonError, Hooks, Outcome, RemoteInput};
use odbot::io::camera::{CameraError, CapturedFrame, FrameSource};
use odbot::io::counter;
use odbot::io::motor::link::MockLog;
use odbot::vision::RgbImage;
use serialport::SerialPort;
use std::io::Read;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;

fn config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(None, &sets).expect("config")
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

/// Held by the daemons that keep perception busy in real time (the Table 6 run, the systemd
/// child) and by the tests that measure wall-clock rates and reaction times, so a rate is never measured while the two cores are
/// taken by another test's daemon: on a slow CI machine that starved the motor thread to
/// 44 sentences in 2 s at 25 Hz.
static CPU_BOUND: Mutex<()> = Mutex::new(());

/// The depth of the trace and input taps (bounded: a full one drops, counted in
/// `Stats::tap_records_dropped`): far more ticks than any test runs.
const TAP_DEPTH: usize = 1 << 16;

fn cpu_bound() -> MutexGuard<'static, ()> {
    // A failed test poisons the lock; the others still run.
    CPU_BOUND
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Collects traces and events while a daemon runs.
struct Observed {
    traces: mpsc::Receiver<TraceRecord>,
    events: broadcast::Receiver<Event>,
}

impl Observed {
    fn hooks() -> (Hooks, Observed) {
        // Drained at the end of a run: deep enough for every tick of the longest test.
        let (ttx, traces) = mpsc::channel(TAP_DEPTH);
        let (etx, events) = broadcast::channel(4096);
        (
            Hooks {
                trace: Some(ttx),
                events: Some(etx),
                ..Hooks::default()
            },
            Observed { traces, events },
        )
    }

    fn drain(&mut self) -> (Vec<TraceRecord>, Vec<Event>) {
        let mut t = Vec::new();
        while let Ok(r) = self.traces.try_recv() {
            t.push(r);
        }
        let mut e = Vec::new();
        while let Ok(x) = self.events.try_recv() {
            e.push(x);
        }
        (t, e)
    }
}

#[test]
fn the_sim_config_drives_table6_to_the_target_avoiding_the_obstacle() {
    let _cpu = cpu_bound();
    let (hooks, mut seen) = Observed::hooks();
    let cfg = config(&["log.summary_period_s=0"]);
    let t0 = Instant::now();
    let report = runtime()
        .block_on(async {
            tokio::time::timeout(Duration::from_secs(60), daemon::run(cfg, hooks)).await
        })
        .expect("mission within 60 s")
        .expect("daemon ran");
    assert_eq!(report.outcome, Outcome::MissionComplete);
    let sim = report.sim.expect("sim outcome");
    assert!(!sim.collided, "{sim:?}");
    assert!(sim.min_clearance_m > 0.0, "{sim:?}");
    let target = odbot::control::Enu::new(7.90, 1.68);
    assert!(sim.position.distance_m(target) < 0.6, "{sim:?}");
    let (traces, events) = seen.drain();
    let kinds: Vec<EventKind> = events.iter().map(|e| e.kind).collect();
    assert!(kinds.contains(&EventKind::AvoidanceStart), "{kinds:?}");
    assert!(kinds.contains(&EventKind::MissionComplete), "{kinds:?}");
    assert!(traces.iter().any(|t| t.avoiding && t.steer_deg > 0.0));
    let latency = report.latency.expect("latency measured");
    eprintln!(
        "table6 daemon run: {:.1} s, path {:.2} m, clearance {:.2} m, latency p50 {:.2} ms p99 {:.2} ms",
        t0.elapsed().as_secs_f64(),
        sim.path_length_m,
        sim.min_clearance_m,
        latency.p50_ms,
        latency.p99_ms
    );
}

/// A camera that delivers plain frames, then does what the test asks.
struct ScriptedCamera {
    frames: u64,
    stall_after: Option<u64>,
    panic_after: Option<u64>,
}

impl FrameSource for ScriptedCamera {
    fn describe(&self) -> String {
        "scripted test camera".into()
    }

    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError> {
        self.frames += 1;
        if self.panic_after.is_some_and(|n| self.frames > n) {
            panic!("scripted camera failure");
        }
        if self.stall_after.is_some_and(|n| self.frames > n) {
            std::thread::sleep(Duration::from_millis(50));
            return Err(CameraError::BadFrame {
                source_name: self.describe(),
                reason: "stalled".into(),
            });
        }
        let image = RgbImage::from_fn(320, 240, |x, y| {
            if y < 120 {
                [120, 160, 220]
            } else {
                [(60 + (x * 7 + y * 3) % 40) as u8, 110, 50]
            }
        });
        Ok(Some(CapturedFrame { image, raw: None }))
    }

    fn pace_fps(&self) -> Option<f64> {
        Some(20.0)
    }
}

fn run_for(cfg: Config, mut hooks: Hooks, d: Duration) -> Result<daemon::Report, DaemonError> {
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    runtime().block_on(async move {
        let c = cancel.clone();
        tokio::spawn(async move {
            tokio::time::sleep(d).await;
            c.cancel();
        });
        daemon::run(cfg, hooks).await
    })
}

#[test]
fn a_camera_that_stops_delivering_stops_the_robot_within_the_frame_timeout() {
    let _cpu = cpu_bound();
    let (mut hooks, mut seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: Some(20),
        panic_after: None,
    }));
    let log = MockLog::default();
    hooks.mock_log = Some(log.clone());
    let cfg = config(&["motor.backend=mock", "log.summary_period_s=0"]);
    let report = run_for(cfg, hooks, Duration::from_millis(2500)).expect("ran");
    assert_eq!(report.outcome, Outcome::Cancelled);
    let (traces, events) = seen.drain();
    let moving = traces.iter().position(|t| t.speed_mps > 0.0);
    assert!(moving.is_some(), "the robot drove while frames came");
    // The stop after the last frame (a loaded machine may also stall earlier for a moment).
    let last_frame = traces.iter().filter_map(|t| t.frame).max();
    let stale = traces
        .iter()
        .position(|t| t.stop_reason.as_deref() == Some("frame_stale") && t.frame == last_frame)
        .expect("frame_stale failsafe");
    let last_frame_t = traces
        .iter()
        .filter(|t| t.frame == traces[stale].frame)
        .map(|t| t.t_ms)
        .min()
        .expect("ticks with the last frame");
    // The last frame arrived about 1 s in; the stop comes 250 ms after its capture (+ at
    // most one 50 ms tick). The first tick that used it ran a few ms after the capture.
    let reaction_ms = traces[stale].t_ms - last_frame_t;
    assert!(
        (230..=320).contains(&reaction_ms),
        "reaction {reaction_ms} ms"
    );
    assert!(traces[stale..].iter().all(|t| t.speed_mps == 0.0));
    assert!(events
        .iter()
        .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("camera frame")));
    let cmds = log.lock().expect("log");
    assert_eq!(cmds.last().map(|c| c.speed_mps), Some(0.0));
}

#[test]
fn no_failsafe_event_before_the_first_frame_is_due() {
    let _cpu = cpu_bound();
    let (hooks, mut seen) = Observed::hooks();
    // A loaded machine may deliver the first result late; that failsafe is not this test's.
    let cfg = config(&[
        "motor.backend=mock",
        "log.summary_period_s=0",
        "failsafe.perception_deadline_ms=1000",
    ]);
    run_for(cfg, hooks, Duration::from_millis(1200)).expect("ran");
    let (traces, events) = seen.drain();
    let start_ms = traces.first().expect("ticks").t_ms;
    let timeout_ms = cfg_frame_timeout_ms();
    let early: Vec<&Event> = events
        .iter()
        .filter(|e| e.kind == EventKind::Failsafe && e.t_ms < start_ms + timeout_ms)
        .collect();
    assert!(
        early.is_empty(),
        "failsafe events before the first frame was due: {early:?}"
    );
    assert!(
        traces.iter().any(|t| t.frame.is_some()),
        "frames came (the check above is not vacuous)"
    );
}

/// The built-in config's `failsafe.frame_timeout_ms`.
fn cfg_frame_timeout_ms() -> u64 {
    config(&[]).failsafe.frame_timeout_ms
}

#[test]
fn perception_slower_than_its_deadline_stops_and_reports() {
    let (hooks, mut seen) = Observed::hooks();
    // Perception takes a few ms; a 0.01 ms deadline makes every result late.
    let cfg = config(&[
        "motor.backend=mock",
        "failsafe.perception_deadline_ms=0.01",
        "log.summary_period_s=0",
    ]);
    run_for(cfg, hooks, Duration::from_millis(1500)).expect("ran");
    let (traces, events) = seen.drain();
    let with_frames: Vec<&TraceRecord> = traces.iter().filter(|t| t.frame.is_some()).collect();
    assert!(!with_frames.is_empty());
    assert!(with_frames.iter().all(|t| t.speed_mps == 0.0));
    assert!(with_frames
        .iter()
        .any(|t| t.stop_reason.as_deref() == Some("perception_late")));
    assert!(events
        .iter()
        .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("deadline")));
}

#[test]
fn a_lost_gps_fix_holds_the_robot() {
    // A GPS log with good fixes for 1 s, then only "no fix" sentences.
    let dir = std::env::temp_dir().join(format!("odbot-gpslost-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let log = dir.join("gps.log");
    let mut text = String::new();
    let nmea = |body: &str| odbot::sim::gps::with_checksum(body).trim_end().to_string();
    for i in 0..40u64 {
        let t_ms = i * 100;
        let hdt = nmea("GPHDT,0.0,T");
        let gga = if i < 10 {
            nmea("GPGGA,120000.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,")
        } else {
            nmea("GPGGA,120000.00,,,,,0,00,,,M,,M,,")
        };
        text.push_str(&format!("{t_ms}\t{gga}\n{t_ms}\t{hdt}\n"));
    }
    std::fs::write(&log, text).expect("log");
    let (mut hooks, mut seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: None,
        panic_after: None,
    }));
    let gps_path = format!("gps.path={}", log.display());
    let cfg = config(&[
        "motor.backend=mock",
        "gps.backend=file",
        &gps_path,
        "mission.origin_lat=39.8910",
        "mission.origin_lon=32.7810",
        "mission.waypoints=[{lat = 39.8919, lon = 32.7810}]",
        "log.summary_period_s=0",
    ]);
    run_for(cfg, hooks, Duration::from_millis(3000)).expect("ran");
    let (traces, _) = seen.drain();
    let moving = traces
        .iter()
        .position(|t| t.speed_mps > 0.0)
        .expect("drives while the fix is good");
    // Before the first fix arrives the robot is held for the same reason; the hold that
    // matters is the one after it drove.
    let held = moving
        + traces[moving..]
            .iter()
            .position(|t| t.stop_reason.as_deref() == Some("fix_stale"))
            .expect("fix_stale failsafe");
    assert!(
        traces[held..]
            .iter()
            .all(|t| t.speed_mps == 0.0 && t.mode == "auto"),
        "holds position in auto mode"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_panicking_task_stops_the_motors_and_fails_the_run() {
    let log = MockLog::default();
    let hooks = Hooks {
        camera: Some(Box::new(ScriptedCamera {
            frames: 0,
            stall_after: None,
            panic_after: Some(10),
        })),
        mock_log: Some(log.clone()),
        ..Hooks::default()
    };
    let cfg = config(&["motor.backend=mock", "log.summary_period_s=0"]);
    let r = run_for(cfg, hooks, Duration::from_secs(10));
    match r {
        Err(DaemonError::Failed(m)) => assert!(m.contains("camera"), "{m}"),
        other => panic!("expected a failure, got {other:?}"),
    }
    let cmds = log.lock().expect("log");
    assert!(cmds.iter().any(|c| c.speed_mps > 0.0), "it was driving");
    assert_eq!(
        cmds.last().map(|c| c.speed_mps),
        Some(0.0),
        "last command a stop"
    );
}

/// Reads `$ODDRV` sentences from the master side of a pty for `d`.
fn read_sentences(master: &mut serialport::TTYPort, d: Duration) -> Vec<(Instant, String)> {
    let mut out = Vec::new();
    let mut buf = [0u8; 1024];
    let mut partial = String::new();
    let end = Instant::now() + d;
    master
        .set_timeout(Duration::from_millis(20))
        .expect("timeout");
    while Instant::now() < end {
        match master.read(&mut buf) {
            Ok(n) => {
                partial.push_str(&String::from_utf8_lossy(&buf[..n]));
                while let Some(i) = partial.find("\r\n") {
                    let line: String = partial.drain(..i + 2).collect();
                    out.push((Instant::now(), line.trim_end().to_string()));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("pty read: {e}"),
        }
    }
    out
}

fn parse_drive(line: &str) -> (i64, i64, u32) {
    let body = line.strip_prefix('$').expect("$");
    let (payload, sum) = body.rsplit_once('*').expect("*");
    let computed = payload.bytes().fold(0u8, |a, b| a ^ b);
    assert_eq!(format!("{computed:02X}"), sum, "checksum of {line}");
    let f: Vec<&str> = payload.split(',').collect();
    assert_eq!(f[0], "ODDRV", "{line}");
    (
        f[1].parse().expect("speed"),
        f[2].parse().expect("steer"),
        f[3].parse().expect("seq"),
    )
}

#[test]
fn the_motor_task_writes_oddrv_at_the_rate_over_a_pty_and_stops_on_shutdown() {
    let _cpu = cpu_bound();
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let (cmd_tx, cmd_rx) = mpsc::channel(16);
    let cancel = CancellationToken::new();
    let hooks = Hooks {
        remote: Some(cmd_rx),
        camera: Some(Box::new(ScriptedCamera {
            frames: 0,
            stall_after: None,
            panic_after: None,
        })),
        cancel: Some(cancel.clone()),
        ..Hooks::default()
    };
    let motor_path = format!("motor.path={slave_path}");
    let cfg = config(&[
        "motor.backend=serial",
        &motor_path,
        "motor.rate_hz=25",
        "control.start_mode=hold",
        "log.summary_period_s=0",
    ]);
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    // Hold mode: a constant stop, sent at exactly the configured rate.
    let _ = read_sentences(&mut master, Duration::from_millis(300));
    let held = read_sentences(&mut master, Duration::from_secs(2));
    let n = held.len();
    assert!((46..=54).contains(&n), "{n} sentences in 2 s at 25 Hz");
    let parsed: Vec<(i64, i64, u32)> = held.iter().map(|(_, l)| parse_drive(l)).collect();
    assert!(parsed.iter().all(|p| p.0 == 0 && p.1 == 0));
    for w in parsed.windows(2) {
        assert_eq!(w[1].2, w[0].2.wrapping_add(1), "sequence numbers count up");
    }
    // Manual drive: 0.5 m/s, 10 deg right, ttl 400 ms -> then a stop.
    rt.block_on(async {
        cmd_tx
            .send(RemoteInput::Command(Command::SetMode(Mode::Manual)))
            .await
            .expect("send");
        cmd_tx
            .send(RemoteInput::Command(Command::Drive {
                speed_mps: 0.5,
                steer_deg: 10.0,
                ttl_ms: Some(400),
                seq: None,
            }))
            .await
            .expect("send");
    });
    let driven = read_sentences(&mut master, Duration::from_millis(800));
    let p: Vec<(i64, i64, u32)> = driven.iter().map(|(_, l)| parse_drive(l)).collect();
    let first = p.iter().position(|x| x.0 == 500).expect("drive sentence");
    assert_eq!(p[first].1, 1000, "steer in centidegrees, positive right");
    let stop = p[first..]
        .iter()
        .position(|x| x.0 == 0)
        .expect("stop after the ttl");
    let drive_ms = driven[first + stop].0 - driven[first].0;
    assert!(
        (350..=500).contains(&(drive_ms.as_millis() as u64)),
        "manual command lasted {drive_ms:?}"
    );
    cancel.cancel();
    let tail = read_sentences(&mut master, Duration::from_millis(500));
    let report = rt.block_on(daemon).expect("join").expect("ran");
    assert_eq!(report.outcome, Outcome::Cancelled);
    let last = tail
        .last()
        .map(|(_, l)| parse_drive(l))
        .expect("a final sentence");
    assert_eq!((last.0, last.1), (0, 0), "the last sentence is a stop");
}

#[test]
fn a_stalled_control_loop_gets_stops_on_the_motor_line_within_200_ms() {
    use odbot::control::MotorCommand;
    use odbot::io::clock::Clock;
    use odbot::io::motor::health::MotorHealth;
    use odbot::io::motor::link::{self as motor, MotorTiming, SerialMotor};
    let _cpu = cpu_bound();
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let rt = runtime();
    // The test plays the control loop: the sending end of the motor task's orders.
    let (orders, _latch, rx) = odbot::io::motor::orders::channel();
    let cancel = CancellationToken::new();
    let stats = Arc::new(Stats::default());
    let (events_tx, mut events_rx) = broadcast::channel(64);
    let sink = Box::new(SerialMotor::new(
        std::path::Path::new(&slave_path),
        115_200,
        stats.motor.clone(),
        Arc::new(MotorHealth::new(0)),
        cancel.clone(),
    ));
    let timing = MotorTiming {
        rate_hz: 20.0,
        reconnect_min_ms: 100,
        reconnect_max_ms: 1000,
        command_max_age_ms: 150,
    };
    let (handle, c) = (rt.handle().clone(), cancel.clone());
    let motor = std::thread::spawn(move || {
        motor::run(
            sink,
            timing,
            Clock::start(),
            rx,
            stats.motor.clone(),
            events_tx,
            handle,
            c,
        )
    });
    let drive = MotorCommand {
        speed_mps: 0.5,
        steer_deg: 0.0,
    };
    // 0.6 s of commands at the control rate, then the loop stalls (the sender stays alive:
    // a stalled loop, not a finished one).
    let commander = std::thread::spawn(move || {
        for _ in 0..12 {
            orders.send_replace(drive);
            std::thread::sleep(Duration::from_millis(50));
        }
        orders.send_replace(drive);
        (orders, Instant::now())
    });
    let seen = read_sentences(&mut master, Duration::from_millis(1600));
    let (orders, last_command) = commander.join().expect("commander");
    let p: Vec<(Instant, i64)> = seen.iter().map(|(t, l)| (*t, parse_drive(l).0)).collect();
    let driving = p
        .iter()
        .position(|x| x.1 == 500)
        .expect("the command drove");
    let stop = driving
        + p[driving..]
            .iter()
            .position(|x| x.1 == 0)
            .expect("a stop after the stall");
    let after_ms = p[stop]
        .0
        .saturating_duration_since(last_command)
        .as_millis();
    eprintln!(
        "control loop stalled: first stop on the motor line {after_ms} ms after its last command"
    );
    assert!(
        after_ms <= 200,
        "stopped {after_ms} ms after the last command"
    );
    assert!(after_ms >= 140, "stopped early: {after_ms} ms");
    assert!(
        p[driving..stop].iter().all(|x| x.1 == 500),
        "drove until then"
    );
    let stops = &p[stop..];
    assert!(stops.iter().all(|x| x.1 == 0), "only stops while stalled");
    assert!(
        stops.len() >= 12,
        "stops keep coming at the rate: {}",
        stops.len()
    );
    let event = events_rx.try_recv().expect("an event");
    assert_eq!(event.kind, EventKind::Failsafe);
    assert!(event.detail.contains("control loop"), "{}", event.detail);
    // The loop recovers: its next command drives again.
    orders.send_replace(drive);
    let resumed = read_sentences(&mut master, Duration::from_millis(200));
    assert!(
        resumed.iter().any(|(_, l)| parse_drive(l).0 == 500),
        "driving again after the loop commanded"
    );
    cancel.cancel();
    motor.join().expect("motor thread");
}

#[test]
fn a_broken_motor_link_reconnects_with_backoff_not_a_tight_loop() {
    let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let (mut hooks, mut seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: None,
        panic_after: None,
    }));
    let stats = Arc::new(Stats::default());
    hooks.stats = Some(stats.clone());
    let motor_path = format!("motor.path={slave_path}");
    let cfg = config(&[
        "motor.backend=serial",
        &motor_path,
        "motor.reconnect_min_ms=100",
        "motor.reconnect_max_ms=800",
        "log.summary_period_s=0",
    ]);
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    std::thread::sleep(Duration::from_millis(500));
    let writes_before = counter::get(&stats.motor.writes);
    assert!(writes_before > 0, "wrote while the link was up");
    // Pull the cable: the pty master and slave go away.
    drop(master);
    drop(slave);
    std::thread::sleep(Duration::from_secs(3));
    cancel.cancel();
    rt.block_on(daemon).expect("join").expect("ran");
    let errors = counter::get(&stats.motor.errors);
    let (_, events) = seen.drain();
    let faults = events
        .iter()
        .filter(|e| e.kind == EventKind::Fault && e.detail.contains("motor link"))
        .count();
    // 100, 200, 400, 800, 800 ms...: about 5-7 attempts in 3 s, never hundreds.
    assert!((2..=10).contains(&errors), "{errors} motor errors in 3 s");
    assert!(
        faults >= 2 && faults as u64 <= errors,
        "{faults} fault events"
    );
}

#[test]
fn the_gps_task_reads_a_real_nmea_stream_over_a_pty_counting_the_garbage() {
    use odbot::control::position::{FixPolicy, FixTracker, LineOutcome};
    use odbot::io::gps::source::run_serial;
    use std::io::Write;
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let path = slave.name().expect("slave");
    let (tx, mut rx) = mpsc::channel(256);
    let stats = Arc::new(Stats::default());
    let cancel = CancellationToken::new();
    let clock = odbot::io::clock::Clock::start();
    let reader = {
        let (counters, cancel) = (stats.gps.clone(), cancel.clone());
        std::thread::spawn(move || run_serial(path.into(), 9600, clock, tx, counters, cancel))
    };
    std::thread::sleep(Duration::from_millis(200));
    let good = [
        "$GNGGA,120000.00,3953.4600,N,03246.8600,E,1,12,0.8,850.0,M,36.0,M,,*",
        "$GPRMC,120000.20,A,3953.4610,N,03246.8610,E,1.5,45.0,131226,,,A*",
        "$GLGLL,3953.4620,N,03246.8620,E,120000.40,A,A*",
    ];
    let with_sum = |s: &str| {
        let body = &s[1..s.len() - 1];
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        format!("{s}{sum:02X}\r\n")
    };
    let mut stream: Vec<u8> = Vec::new();
    for _ in 0..5 {
        for g in good {
            stream.extend_from_slice(with_sum(g).as_bytes());
        }
        stream.extend_from_slice(&[0x00, 0xff, 0x13, 0x88, 0xb5, 0x62]); // binary (UBX) noise
        stream.extend_from_slice(
            b"$GPGGA,120001.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,*00\r\n",
        ); // bad checksum
        stream.extend_from_slice(b"$GPRMC,120001.20,A,3953.46"); // cut off ...
        stream.extend_from_slice(b"$$GPGSV,3,1,11*4A\r\n"); // ... by the next sentence
    }
    master.write_all(&stream).expect("write");
    master.flush().expect("flush");
    std::thread::sleep(Duration::from_millis(500));
    cancel.cancel();
    reader.join().expect("reader");
    let mut tracker = FixTracker::new(
        odbot::control::LocalFrame::new(odbot::control::LatLon::new(39.891, 32.781)),
        FixPolicy {
            max_hdop: 5.0,
            min_fix_quality: 1,
            refuse_qualities: vec![6, 7, 8],
            course_min_speed_mps: 0.3,
        },
    );
    let (mut fixes, mut rejected) = (0, 0);
    while let Ok(l) = rx.try_recv() {
        match tracker.on_line(l.t_ms, &l.line) {
            LineOutcome::Fix => fixes += 1,
            LineOutcome::Rejected(_) => rejected += 1,
            _ => {}
        }
    }
    assert_eq!(fixes, 15, "3 good sentences x 5");
    assert_eq!(rejected, 10, "bad checksum and unsupported GSV x 5");
    assert_eq!(counter::get(&stats.gps.truncated), 5, "the cut RMC x 5");
    let ll = tracker.latest.expect("position");
    assert!(
        (ll.lat_deg - (39.0 + 53.4620 / 60.0)).abs() < 1e-7,
        "{ll:?}"
    );
    assert!(
        (ll.lon_deg - (32.0 + 46.8620 / 60.0)).abs() < 1e-7,
        "{ll:?}"
    );
}

#[test]
fn a_bad_config_lists_every_problem_and_exits_2() {
    let dir = std::env::temp_dir().join(format!("odbot-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("bad.toml");
    std::fs::write(
        &path,
        "[camera]\nbackend = \"sim\"\nfps = \"fast\"\n[motor]\nspeed = 3\n[nonsense]\n",
    )
    .expect("write");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(["run", "--config"])
        .arg(&path)
        .output()
        .expect("odbot");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    for needle in ["bad.toml", "camera.fps", "motor.speed", "nonsense"] {
        assert!(err.contains(needle), "{needle} missing from: {err}");
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(["run", "--set", "avoidance.threshold=high"])
        .output()
        .expect("odbot");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("avoidance.threshold"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn print_default_config_is_the_embedded_sim_config() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .arg("print-default-config")
        .output()
        .expect("odbot");
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).expect("utf-8");
    assert_eq!(text, include_str!("../config/sim.toml"));
}

#[test]
fn sigterm_commands_a_stop_and_exits_0() {
    let dir = std::env::temp_dir().join(format!("odbot-sigterm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let motor_log = dir.join("motor.jsonl");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(["run", "--set", "motor.backend=mock", "--set"])
        .arg(format!("motor.path={}", motor_log.display()))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("odbot");
    std::thread::sleep(Duration::from_millis(2500));
    let pid = child.id().to_string();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    let status = child.wait().expect("wait");
    assert_eq!(status.code(), Some(0));
    let text = std::fs::read_to_string(&motor_log).expect("mock log");
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    assert!(
        lines.iter().any(|v| v["speed_mps"].as_f64() > Some(0.0)),
        "it drove"
    );
    let last = lines.last().expect("commands");
    assert_eq!(last["speed_mps"].as_f64(), Some(0.0));
    assert_eq!(last["steer_deg"].as_f64(), Some(0.0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn under_systemd_it_notifies_ready_feeds_the_watchdog_and_says_stopping() {
    let _cpu = cpu_bound();
    use std::os::unix::net::UnixDatagram;
    let dir = std::env::temp_dir().join(format!("odbot-notify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let sock_path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&sock_path);
    let sock = UnixDatagram::bind(&sock_path).expect("bind");
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .expect("timeout");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args([
            "run",
            "--set",
            "motor.backend=mock",
            "--set",
            "log.summary_period_s=0.5",
        ])
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "1000000")
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("odbot");
    let mut got: Vec<(Instant, String)> = Vec::new();
    let start = Instant::now();
    let mut buf = [0u8; 512];
    while start.elapsed() < Duration::from_secs(3) {
        if let Ok(n) = sock.recv(&mut buf) {
            got.push((
                Instant::now(),
                String::from_utf8_lossy(&buf[..n]).into_owned(),
            ));
        }
    }
    let pid = child.id().to_string();
    std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    let status = child.wait().expect("wait");
    while let Ok(n) = sock.recv(&mut buf) {
        got.push((
            Instant::now(),
            String::from_utf8_lossy(&buf[..n]).into_owned(),
        ));
    }
    assert_eq!(status.code(), Some(0));
    let msgs: Vec<&str> = got.iter().map(|(_, m)| m.as_str()).collect();
    // READY=1 once, when the devices are open (a watchdog ping may come before it: the
    // loop feeds the watchdog while it waits for the devices).
    assert_eq!(
        msgs.iter().filter(|m| **m == "READY=1").count(),
        1,
        "{msgs:?}"
    );
    let ready = msgs.iter().position(|m| *m == "READY=1");
    let stopping = msgs.iter().position(|m| *m == "STOPPING=1");
    assert!(ready < stopping, "{msgs:?}");
    let pings: Vec<Instant> = got
        .iter()
        .filter(|(_, m)| m == "WATCHDOG=1")
        .map(|(t, _)| *t)
        .collect();
    // WatchdogSec=1s: fed every 0.5 s from the control loop, never a gap near 1 s.
    assert!(pings.len() >= 4, "{} pings in 3 s", pings.len());
    for w in pings.windows(2) {
        assert!(
            w[1] - w[0] < Duration::from_millis(800),
            "{:?}",
            w[1] - w[0]
        );
    }
    assert!(
        msgs.iter().any(|m| m.starts_with("STATUS=mode auto")),
        "{msgs:?}"
    );
    assert!(msgs.contains(&"STOPPING=1"), "{msgs:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_closed_stdout_ends_a_one_shot_command_quietly_not_with_a_panic() {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .arg("print-default-config")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("odbot");
    drop(child.stdout.take()); // the reader goes away, as `| head` does
    let out = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args([
            "descriptors",
            concat!(env!("CARGO_MANIFEST_DIR"), "/config/sample-frame.png"),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .and_then(|mut c| {
            drop(c.stdout.take());
            c.wait_with_output()
        })
        .expect("odbot");
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}

/// A daemon running inside the caller's runtime, fed operator inputs through the hook.
struct Session {
    inputs: mpsc::Sender<RemoteInput>,
    seen: Observed,
    traces: Vec<TraceRecord>,
    events: Vec<Event>,
    log: MockLog,
    cancel: CancellationToken,
    run: tokio::task::JoinHandle<Result<daemon::Report, DaemonError>>,
}

impl Session {
    fn start(state_dir: &std::path::Path) -> Session {
        let (mut hooks, seen) = Observed::hooks();
        hooks.camera = Some(Box::new(ScriptedCamera {
            frames: 0,
            stall_after: None,
            panic_after: None,
        }));
        let log = MockLog::default();
        hooks.mock_log = Some(log.clone());
        let (inputs, rx) = mpsc::channel(16);
        hooks.remote = Some(rx);
        let cancel = CancellationToken::new();
        hooks.cancel = Some(cancel.clone());
        let dir = format!("robot.state_dir={}", state_dir.display());
        let cfg = config(&[
            "motor.backend=mock",
            "log.summary_period_s=0",
            "mission.exit_on_complete=false",
            // What a restart must not obey while the latch is on record.
            "control.start_mode=auto",
            &dir,
        ]);
        let run = tokio::spawn(daemon::run(cfg, hooks));
        Session {
            inputs,
            seen,
            traces: Vec::new(),
            events: Vec::new(),
            log,
            cancel,
            run,
        }
    }

    fn collect(&mut self) {
        let (t, e) = self.seen.drain();
        self.traces.extend(t);
        self.events.extend(e);
    }

    async fn send(&self, c: Command) {
        self.inputs
            .send(RemoteInput::Command(c))
            .await
            .expect("daemon takes inputs");
    }

    /// Polls the traces until `pred` holds for the newest one, at most `limit`.
    async fn wait_for(&mut self, limit: Duration, pred: impl Fn(&TraceRecord) -> bool) -> bool {
        let until = Instant::now() + limit;
        while Instant::now() < until {
            self.collect();
            if self.traces.last().is_some_and(&pred) {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        false
    }

    async fn stop(mut self) -> Session {
        self.cancel.cancel();
        let report = (&mut self.run).await.expect("join").expect("daemon ran");
        assert_eq!(report.outcome, Outcome::Cancelled);
        self.collect();
        self
    }
}

fn latch_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("odbot-latch-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("state dir");
    dir
}

#[test]
fn a_restarted_daemon_keeps_its_estop_latch_until_released_then_holds() {
    let _cpu = cpu_bound();
    let dir = latch_dir("restart");
    let file = dir.join("estop.json");
    runtime().block_on(async {
        // First run: drives in auto, gets an e-stop, and is stopped while latched.
        let mut s = Session::start(&dir);
        assert!(
            s.wait_for(Duration::from_secs(5), |t| t.speed_mps > 0.0)
                .await,
            "the first run drove in auto"
        );
        s.send(Command::EstopEngage).await;
        assert!(
            s.wait_for(Duration::from_secs(1), |t| t.mode == "estop")
                .await
        );
        // On disk while the daemon still runs: a crash from here on keeps the latch.
        tokio::time::sleep(Duration::from_millis(100)).await;
        let on_disk = std::fs::read_to_string(&file).expect("state file");
        assert_eq!(on_disk.trim(), r#"{"estop_latched":true}"#);
        s.stop().await;

        // Second run, start_mode = auto: up in estop, the motor gets only stops.
        let mut s = Session::start(&dir);
        tokio::time::sleep(Duration::from_millis(1500)).await;
        s.collect();
        assert!(s.traces.len() > 10, "{} ticks", s.traces.len());
        assert!(
            s.traces
                .iter()
                .all(|t| t.mode == "estop" && t.speed_mps == 0.0),
            "{:?}",
            s.traces
                .iter()
                .find(|t| t.mode != "estop" || t.speed_mps != 0.0)
        );
        let before_release: Vec<_> = s.log.lock().expect("log").clone();
        assert!(
            before_release.len() > 10,
            "{} commands",
            before_release.len()
        );
        assert!(before_release.iter().all(|c| c.speed_mps == 0.0));
        assert!(
            s.events.iter().any(|e| e.kind == EventKind::Failsafe
                && e.detail.contains("e-stop latched before restart")),
            "{:?}",
            s.events
        );
        // An auto request is refused while latched, a release holds.
        s.send(Command::SetMode(Mode::Auto)).await;
        s.send(Command::EstopRelease).await;
        assert!(
            s.wait_for(Duration::from_secs(1), |t| t.mode == "hold")
                .await
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        let s = s.stop().await;
        assert!(s
            .events
            .iter()
            .any(|e| e.kind == EventKind::CommandRejected));
        assert!(s
            .events
            .iter()
            .any(|e| e.kind == EventKind::ModeChanged && e.detail == "estop -> hold"));
        assert!(
            s.traces.iter().all(|t| t.speed_mps == 0.0),
            "hold drives not"
        );
        assert!(s
            .log
            .lock()
            .expect("log")
            .iter()
            .all(|c| c.speed_mps == 0.0));
        let on_disk = std::fs::read_to_string(&file).expect("state file");
        assert_eq!(on_disk.trim(), r#"{"estop_latched":false}"#);

        // Third run: released on record, so start_mode (auto) applies again.
        let mut s = Session::start(&dir);
        assert!(
            s.wait_for(Duration::from_secs(5), |t| t.mode == "auto"
                && t.speed_mps > 0.0)
                .await,
            "drives again after the release"
        );
        s.stop().await;
    });
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_corrupt_latch_file_starts_the_daemon_latched_naming_the_file() {
    let _cpu = cpu_bound();
    let dir = latch_dir("corrupt");
    let file = dir.join("estop.json");
    // What a torn write would have left, had the write not been atomic.
    std::fs::write(&file, "{\"estop_lat").expect("write");
    runtime().block_on(async {
        let mut s = Session::start(&dir);
        tokio::time::sleep(Duration::from_millis(800)).await;
        let s = {
            s.collect();
            s.stop().await
        };
        assert!(!s.traces.is_empty());
        assert!(s
            .traces
            .iter()
            .all(|t| t.mode == "estop" && t.speed_mps == 0.0));
        assert!(s
            .log
            .lock()
            .expect("log")
            .iter()
            .all(|c| c.speed_mps == 0.0));
        let e = s
            .events
            .iter()
            .find(|e| e.kind == EventKind::Failsafe && e.detail.contains("latched"))
            .expect("latched event");
        assert!(
            e.detail.contains(&file.display().to_string()),
            "{}",
            e.detail
        );
        assert!(e.detail.contains("malformed"), "{}", e.detail);
    });
    // Replaced by the state the daemon runs in.
    let on_disk = std::fs::read_to_string(&file).expect("state file");
    assert_eq!(on_disk.trim(), r#"{"estop_latched":true}"#);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_state_dir_that_cannot_take_the_latch_file_is_a_setup_error() {
    let dir = std::env::temp_dir().join(format!("odbot-latch-missing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    runtime().block_on(async {
        let s = Session::start(&dir);
        match s.run.await.expect("join") {
            Err(DaemonError::Setup(m)) => {
                assert!(
                    m.contains("robot.state_dir") && m.contains("estop.json"),
                    "{m}"
                )
            }
            other => panic!("expected a setup error, got {other:?}"),
        }
    });
}

/// Reads `$ODDRV` sentences until one drives (speed above 0), at most `limit`.
fn read_until_a_drive(master: &mut serialport::TTYPort, limit: Duration) -> Vec<(Instant, String)> {
    let mut got = Vec::new();
    let until = Instant::now() + limit;
    while Instant::now() < until
        && !got
            .iter()
            .any(|(_, l): &(Instant, String)| parse_drive(l).0 > 0)
    {
        got.extend(read_sentences(master, Duration::from_millis(100)));
    }
    got
}

/// A motor path that does not exist yet, in a directory of its own: the daemon's port opens
/// only once the test links it to a pty.
fn missing_motor_path(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("odbot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let link = dir.join("motor");
    (dir, link)
}

#[test]
fn start_mode_auto_holds_until_the_motor_link_opens_then_arms_and_drives() {
    let _cpu = cpu_bound();
    let (dir, link) = missing_motor_path("arming");
    let (mut hooks, mut seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: None,
        panic_after: None,
    }));
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    let motor_path = format!("motor.path={}", link.display());
    let cfg = config(&[
        "motor.backend=serial",
        &motor_path,
        "motor.reconnect_min_ms=50",
        "motor.reconnect_max_ms=100",
        "control.start_mode=auto",
        "mission.exit_on_complete=false",
        "log.summary_period_s=0",
        // A loaded machine may deliver a result late; that failsafe is not this test's.
        "failsafe.perception_deadline_ms=1000",
    ]);
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    // Frames and a fix come at once (sim GPS, scripted camera); the motor port is missing.
    // Until the refusal is reported (1 s after the first tick; later on a loaded machine).
    let (mut traces, mut events) = (Vec::new(), Vec::new());
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until
        && !events
            .iter()
            .any(|e: &Event| e.kind == EventKind::ArmingRefused)
    {
        std::thread::sleep(Duration::from_millis(50));
        let (t, e) = seen.drain();
        traces.extend(t);
        events.extend(e);
    }
    assert!(traces.len() > 20, "{} ticks", traces.len());
    assert!(
        traces
            .iter()
            .all(|t| t.mode == "hold" && t.speed_mps == 0.0),
        "{:?}",
        traces
            .iter()
            .find(|t| t.mode != "hold" || t.speed_mps != 0.0)
    );
    assert!(traces.iter().any(|t| t.frame.is_some()), "frames came");
    let refused: Vec<&Event> = events
        .iter()
        .filter(|e| e.kind == EventKind::ArmingRefused)
        .collect();
    // Once the start-up wait is over (1 s, the sim config's fix timeout), and again only if
    // the failed checks change (a first frame late on a loaded machine).
    assert!((1..=3).contains(&refused.len()), "{events:?}");
    let last = refused.last().expect("an arming_refused");
    assert!(
        last.detail.contains("motor_link (motor link not open)")
            && !last.detail.contains("gps_fix")
            && !last.detail.contains("camera_frames"),
        "{last:?}"
    );
    // The port appears: the robot arms and the line carries a drive.
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    std::os::unix::fs::symlink(&slave_path, &link).expect("symlink");
    let sentences = read_until_a_drive(&mut master, Duration::from_secs(5));
    assert!(
        sentences.iter().any(|(_, l)| parse_drive(l).0 > 0),
        "no drive on the motor line after it opened: {sentences:?}"
    );
    let (traces, events) = seen.drain();
    assert!(traces.iter().any(|t| t.mode == "auto"), "armed");
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::ModeChanged && e.detail == "hold -> auto"),
        "{events:?}"
    );
    cancel.cancel();
    let report = rt.block_on(daemon).expect("join").expect("ran");
    assert_eq!(report.outcome, Outcome::Cancelled);
    drop(slave);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn under_systemd_ready_waits_until_the_motor_port_is_open() {
    let _cpu = cpu_bound();
    use std::os::unix::net::UnixDatagram;
    let (dir, link) = missing_motor_path("ready");
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).expect("bind");
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let motor_path = format!("motor.path={}", link.display());
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args([
            "run",
            "--set",
            "motor.backend=serial",
            "--set",
            &motor_path,
            "--set",
            "motor.reconnect_min_ms=50",
            "--set",
            "motor.reconnect_max_ms=100",
            "--set",
            "log.summary_period_s=0",
        ])
        .env("NOTIFY_SOCKET", &sock_path)
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("odbot");
    let mut buf = [0u8; 512];
    let mut recv_until = |limit: Duration| {
        let mut got = Vec::new();
        let end = Instant::now() + limit;
        while Instant::now() < end {
            if let Ok(n) = sock.recv(&mut buf) {
                got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
                if got.last().is_some_and(|m| m == "READY=1") {
                    break;
                }
            }
        }
        got
    };
    // Camera (sim) and GPS (sim) are up within milliseconds; the motor port is missing.
    let before = recv_until(Duration::from_millis(1500));
    assert!(
        !before.iter().any(|m| m == "READY=1"),
        "READY before the motor port opened: {before:?}"
    );
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let linked_at = Instant::now();
    std::os::unix::fs::symlink(&slave_path, &link).expect("symlink");
    let after = recv_until(Duration::from_secs(10));
    let ready_after = linked_at.elapsed();
    assert!(
        after.iter().any(|m| m == "READY=1"),
        "no READY within 10 s of the port appearing: {after:?}"
    );
    // The daemon is writing to the port it reported ready with.
    let sentences = read_sentences(&mut master, Duration::from_millis(300));
    assert!(!sentences.is_empty(), "no $ODDRV on the motor line");
    let pid = child.id().to_string();
    std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    let status = child.wait().expect("wait");
    assert_eq!(status.code(), Some(0));
    eprintln!(
        "READY {} ms after the motor port appeared",
        ready_after.as_millis()
    );
    drop(slave);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn with_arm_requires_ack_the_robot_arms_only_after_the_motor_controller_acknowledges() {
    use std::io::Write;
    let _cpu = cpu_bound();
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave name");
    let (mut hooks, mut seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: None,
        panic_after: None,
    }));
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    let motor_path = format!("motor.path={slave_path}");
    let cfg = config(&[
        "motor.backend=serial",
        &motor_path,
        "motor.arm_requires_ack=true",
        "control.start_mode=auto",
        "mission.exit_on_complete=false",
        "log.summary_period_s=0",
        "failsafe.perception_deadline_ms=1000",
    ]);
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    // The port is open and the daemon writes to it, but the controller has not answered:
    // read until the refusal is reported (1 s after the first tick; later on a loaded machine).
    let (mut silent, mut traces, mut events) = (Vec::new(), Vec::new(), Vec::new());
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until
        && !events
            .iter()
            .any(|e: &Event| e.kind == EventKind::ArmingRefused)
    {
        silent.extend(read_sentences(&mut master, Duration::from_millis(100)));
        let (t, e) = seen.drain();
        traces.extend(t);
        events.extend(e);
    }
    assert!(silent.len() > 10, "{} sentences", silent.len());
    assert!(
        silent.iter().all(|(_, l)| parse_drive(l).0 == 0),
        "drove without an ACK"
    );
    assert!(traces.iter().all(|t| t.mode == "hold"));
    let last = events
        .iter()
        .rfind(|e| e.kind == EventKind::ArmingRefused)
        .expect("arming_refused");
    assert!(
        last.detail
            .contains("motor_link (no $ODACK from the motor controller since the link opened)"),
        "{last:?}"
    );
    // The controller acknowledges a sentence: the robot arms and drives.
    let ack = odbot::sim::gps::with_checksum("ODACK,5");
    master.write_all(ack.as_bytes()).expect("write ACK");
    let after = read_until_a_drive(&mut master, Duration::from_secs(5));
    assert!(
        after.iter().any(|(_, l)| parse_drive(l).0 > 0),
        "no drive after the ACK: {after:?}"
    );
    let (traces, _) = seen.drain();
    assert!(traces.iter().any(|t| t.mode == "auto"), "armed");
    cancel.cancel();
    let report = rt.block_on(daemon).expect("join").expect("ran");
    assert_eq!(report.outcome, Outcome::Cancelled);
    drop(slave);
}

/// The motor controller's end of a pty pair: records every `$ODDRV` with the time it arrived,
/// and answers as the test asks (an `$ODACK` per sentence, an `$ODSTA` every 50 ms).
struct FakeController {
    sentences: Arc<Mutex<Vec<(Instant, i64)>>>,
    ack: Arc<std::sync::atomic::AtomicBool>,
    fault_bits: Arc<std::sync::atomic::AtomicU32>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn reply(body: &str) -> String {
    let sum = body.bytes().fold(0u8, |a, b| a ^ b);
    format!("${body}*{sum:02X}\r\n")
}

impl FakeController {
    fn start(mut master: serialport::TTYPort, ack: bool) -> FakeController {
        use std::io::Write;
        use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
        let sentences = Arc::new(Mutex::new(Vec::new()));
        let ack = Arc::new(AtomicBool::new(ack));
        let fault_bits = Arc::new(AtomicU32::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (log, acking, bits, stopping) = (
            sentences.clone(),
            ack.clone(),
            fault_bits.clone(),
            stop.clone(),
        );
        let thread = std::thread::spawn(move || {
            master
                .set_timeout(Duration::from_millis(10))
                .expect("timeout");
            let mut buf = [0u8; 1024];
            let mut partial = String::new();
            let mut last_status = Instant::now();
            while !stopping.load(Ordering::Acquire) {
                match master.read(&mut buf) {
                    Ok(n) => partial.push_str(&String::from_utf8_lossy(&buf[..n])),
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(_) => return,
                }
                while let Some(i) = partial.find("\r\n") {
                    let line: String = partial.drain(..i + 2).collect();
                    let (speed, _, seq) = parse_drive(line.trim_end());
                    log.lock().expect("log").push((Instant::now(), speed));
                    if acking.load(Ordering::Acquire) {
                        let _ = master.write_all(reply(&format!("ODACK,{seq}")).as_bytes());
                    }
                }
                if last_status.elapsed() >= Duration::from_millis(50) {
                    let b = bits.load(Ordering::Acquire);
                    let _ = master.write_all(reply(&format!("ODSTA,12100,{b}")).as_bytes());
                    last_status = Instant::now();
                }
            }
        });
        FakeController {
            sentences,
            ack,
            fault_bits,
            stop,
            thread: Some(thread),
        }
    }

    fn since(&self, t: Instant) -> Vec<(Instant, i64)> {
        let log = self.sentences.lock().expect("log");
        log.iter().copied().filter(|(at, _)| *at >= t).collect()
    }

    /// Waits until a sentence after `t` has `speed`; when it arrived.
    fn wait_speed(&self, t: Instant, speed: i64, limit: Duration) -> Option<Instant> {
        let until = Instant::now() + limit;
        while Instant::now() < until {
            if let Some((at, _)) = self.since(t).into_iter().find(|(_, s)| *s == speed) {
                return Some(at);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    }
}

impl Drop for FakeController {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// An operator driving in manual mode through the hook: manual, then a 0.5 m/s drive and a
/// heartbeat every 100 ms until the returned flag is set.
fn manual_driver(
    inputs: mpsc::Sender<RemoteInput>,
) -> (
    Arc<std::sync::atomic::AtomicBool>,
    std::thread::JoinHandle<()>,
) {
    use std::sync::atomic::{AtomicBool, Ordering};
    let done = Arc::new(AtomicBool::new(false));
    let stop = done.clone();
    let thread = std::thread::spawn(move || {
        let send = |c: Command| inputs.blocking_send(RemoteInput::Command(c)).is_ok();
        if !send(Command::SetMode(Mode::Manual)) {
            return;
        }
        while !stop.load(Ordering::Acquire) {
            let drive = Command::Drive {
                speed_mps: 0.5,
                steer_deg: 0.0,
                ttl_ms: Some(500),
                seq: None,
            };
            if !send(drive) || !send(Command::Heartbeat) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    (done, thread)
}

/// A daemon with the serial motor on `slave`, started in hold, with the scripted camera, the
/// operator hook and the observers.
fn serial_daemon(
    slave: &serialport::TTYPort,
    extra: &[&str],
) -> (Config, Hooks, Observed, mpsc::Sender<RemoteInput>) {
    let (mut hooks, seen) = Observed::hooks();
    hooks.camera = Some(Box::new(ScriptedCamera {
        frames: 0,
        stall_after: None,
        panic_after: None,
    }));
    let (inputs, rx) = mpsc::channel(64);
    hooks.remote = Some(rx);
    let motor_path = format!("motor.path={}", slave.name().expect("slave name"));
    let mut sets = vec![
        "motor.backend=serial",
        motor_path.as_str(),
        "control.start_mode=hold",
        "log.summary_period_s=0",
    ];
    sets.extend_from_slice(extra);
    (config(&sets), hooks, seen, inputs)
}

#[test]
fn a_stalled_control_loop_in_the_daemon_gets_stops_on_the_serial_line_within_200_ms() {
    let _cpu = cpu_bound();
    let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let controller = FakeController::start(master, false);
    let (cfg, mut hooks, mut seen, inputs) = serial_daemon(&slave, &[]);
    let (stall_tx, stall_rx) = tokio::sync::watch::channel(false);
    hooks.stall = Some(stall_rx);
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    let (done, driver) = manual_driver(inputs);
    let t0 = Instant::now();
    controller
        .wait_speed(t0, 500, Duration::from_secs(10))
        .expect("the operator drives in manual");
    std::thread::sleep(Duration::from_millis(300));

    // The loop stalls: it hands over nothing more, while the operator's drives keep coming.
    let stalled_at = Instant::now();
    stall_tx.send_replace(true);
    let stopped_at = controller
        .wait_speed(stalled_at, 0, Duration::from_secs(1))
        .expect("a stop while the loop is stalled");
    let after_ms = stopped_at.duration_since(stalled_at).as_millis();
    eprintln!("daemon control loop stalled: first stop on the serial line after {after_ms} ms");
    assert!(after_ms <= 200, "stopped {after_ms} ms after the stall");
    std::thread::sleep(Duration::from_millis(500));
    let while_stalled = controller.since(stopped_at);
    assert!(
        while_stalled.len() >= 8,
        "stops keep coming at the rate: {}",
        while_stalled.len()
    );
    assert!(
        while_stalled.iter().all(|(_, s)| *s == 0),
        "only stops while stalled"
    );
    let (_, events) = seen.drain();
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("control loop")),
        "{events:?}"
    );

    // The loop comes back: the operator's next drive moves the robot again.
    let resumed_at = Instant::now();
    stall_tx.send_replace(false);
    assert!(
        controller
            .wait_speed(resumed_at, 500, Duration::from_secs(1))
            .is_some(),
        "driving again once the loop commands"
    );
    done.store(true, std::sync::atomic::Ordering::Release);
    cancel.cancel();
    let report = rt.block_on(daemon).expect("join").expect("ran");
    assert_eq!(report.outcome, Outcome::Cancelled);
    let _ = driver.join();
}

/// The modes the traces went through, in order.
fn modes(traces: &[TraceRecord]) -> Vec<&str> {
    let mut m: Vec<&str> = traces.iter().map(|t| t.mode.as_str()).collect();
    m.dedup();
    m
}

#[test]
fn a_controller_reporting_a_fault_holds_the_robot_until_it_clears_and_an_operator_says_so() {
    use std::sync::atomic::Ordering;
    let _cpu = cpu_bound();
    let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let controller = FakeController::start(master, true);
    let (cfg, hooks, mut seen, inputs) = serial_daemon(&slave, &[]);
    let cancel = CancellationToken::new();
    let mut hooks = hooks;
    hooks.cancel = Some(cancel.clone());
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    let (done, driver) = manual_driver(inputs.clone());
    let t0 = Instant::now();
    controller
        .wait_speed(t0, 500, Duration::from_secs(10))
        .expect("the operator drives in manual");

    let fault_at = Instant::now();
    controller.fault_bits.store(0x4, Ordering::Release);
    let stopped_at = controller
        .wait_speed(fault_at, 0, Duration::from_secs(1))
        .expect("a stop after the fault");
    eprintln!(
        "$ODSTA fault: first stop on the serial line after {} ms",
        stopped_at.duration_since(fault_at).as_millis()
    );
    // The operator keeps driving and asks for manual again: refused while the fault stands.
    std::thread::sleep(Duration::from_millis(200));
    rt.block_on(inputs.send(RemoteInput::Command(Command::SetMode(Mode::Manual))))
        .expect("send");
    std::thread::sleep(Duration::from_millis(400));
    let (traces, events) = seen.drain();
    let fault = events
        .iter()
        .find(|e| e.kind == EventKind::Fault)
        .expect("a fault event");
    assert!(
        fault.detail.contains("0x4") && fault.detail.contains("holding"),
        "{}",
        fault.detail
    );
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::CommandRejected && e.detail.contains("motor fault")),
        "manual refused: {events:?}"
    );
    assert_eq!(modes(&traces).last(), Some(&"hold"), "{:?}", modes(&traces));
    assert!(
        controller.since(stopped_at).iter().all(|(_, s)| *s == 0),
        "only stops while the fault stands"
    );

    // Cleared: reported, but the robot stays in hold although drives keep coming.
    let cleared_at = Instant::now();
    controller.fault_bits.store(0, Ordering::Release);
    std::thread::sleep(Duration::from_millis(500));
    let (traces, events) = seen.drain();
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::Fault && e.detail.contains("cleared")),
        "{events:?}"
    );
    assert!(traces.iter().all(|t| t.mode == "hold"));
    assert!(controller.since(cleared_at).iter().all(|(_, s)| *s == 0));
    // The operator sends manual: it drives again.
    let resumed_at = Instant::now();
    rt.block_on(inputs.send(RemoteInput::Command(Command::SetMode(Mode::Manual))))
        .expect("send");
    assert!(
        controller
            .wait_speed(resumed_at, 500, Duration::from_secs(1))
            .is_some(),
        "drives again after the operator's mode"
    );
    done.store(true, Ordering::Release);
    cancel.cancel();
    rt.block_on(daemon).expect("join").expect("ran");
    let _ = driver.join();
}

#[test]
fn a_controller_that_stops_acking_holds_the_robot_when_acks_are_required() {
    use std::sync::atomic::Ordering;
    let _cpu = cpu_bound();
    let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let controller = FakeController::start(master, true);
    let (cfg, hooks, mut seen, inputs) = serial_daemon(&slave, &["motor.ack_timeout_ms=300"]);
    let cancel = CancellationToken::new();
    let mut hooks = hooks;
    hooks.cancel = Some(cancel.clone());
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    let (done, driver) = manual_driver(inputs.clone());
    let t0 = Instant::now();
    controller
        .wait_speed(t0, 500, Duration::from_secs(10))
        .expect("the operator drives in manual");
    std::thread::sleep(Duration::from_millis(500));
    let (_, events) = seen.drain();
    assert!(
        !events.iter().any(|e| e.kind == EventKind::Fault),
        "no fault while the controller ACKs: {events:?}"
    );

    let silent_at = Instant::now();
    controller.ack.store(false, Ordering::Release);
    let stopped_at = controller
        .wait_speed(silent_at, 0, Duration::from_secs(2))
        .expect("a stop once the ACKs are missing");
    let after_ms = stopped_at.duration_since(silent_at).as_millis();
    eprintln!("ACKs stopped: first stop on the serial line after {after_ms} ms (timeout 300 ms)");
    // Not before the timeout; after it, within a motor period (the first sentence left
    // unacknowledged), a control tick and a motor period, with slack for a loaded machine.
    assert!(
        (250..=800).contains(&after_ms),
        "stopped after {after_ms} ms"
    );
    std::thread::sleep(Duration::from_millis(300));
    let (traces, events) = seen.drain();
    let fault = events
        .iter()
        .find(|e| e.kind == EventKind::Fault)
        .expect("a fault event");
    assert!(fault.detail.contains("ODACK"), "{}", fault.detail);
    assert_eq!(modes(&traces).last(), Some(&"hold"));
    assert!(controller.since(stopped_at).iter().all(|(_, s)| *s == 0));

    // ACKs again: the fault clears, the robot stays in hold.
    controller.ack.store(true, Ordering::Release);
    std::thread::sleep(Duration::from_millis(300));
    let (traces, events) = seen.drain();
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::Fault && e.detail.contains("cleared")),
        "{events:?}"
    );
    assert!(traces.iter().all(|t| t.mode == "hold"));
    done.store(true, Ordering::Release);
    cancel.cancel();
    rt.block_on(daemon).expect("join").expect("ran");
    let _ = driver.join();
}

#[test]
fn an_estop_through_the_operator_hook_reaches_the_serial_line_while_the_loop_is_stalled() {
    let _cpu = cpu_bound();
    let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let controller = FakeController::start(master, false);
    // Freshness at 1 s: a stop within 100 ms of the e-stop can only be the e-stop's path.
    let (cfg, mut hooks, mut seen, inputs) =
        serial_daemon(&slave, &["motor.command_max_age_ms=1000"]);
    let (stall_tx, stall_rx) = tokio::sync::watch::channel(false);
    hooks.stall = Some(stall_rx);
    let cancel = CancellationToken::new();
    hooks.cancel = Some(cancel.clone());
    let rt = runtime();
    let daemon = rt.spawn(daemon::run(cfg, hooks));
    let (done, driver) = manual_driver(inputs.clone());
    let t0 = Instant::now();
    controller
        .wait_speed(t0, 500, Duration::from_secs(10))
        .expect("the operator drives in manual");

    stall_tx.send_replace(true);
    std::thread::sleep(Duration::from_millis(100));
    let sent_at = Instant::now();
    rt.block_on(inputs.send(RemoteInput::Command(Command::EstopEngage)))
        .expect("send");
    let stopped_at = controller
        .wait_speed(sent_at, 0, Duration::from_secs(2))
        .expect("a stop after the e-stop");
    let latency_ms = stopped_at.duration_since(sent_at).as_millis();
    eprintln!("hook e-stop during a stalled loop: stop on the serial line after {latency_ms} ms");
    assert!(latency_ms < 100, "e-stop took {latency_ms} ms");

    // The loop comes back, takes the e-stop and keeps the robot stopped although the
    // operator's drives keep coming.
    std::thread::sleep(Duration::from_millis(200));
    stall_tx.send_replace(false);
    std::thread::sleep(Duration::from_millis(500));
    let (traces, events) = seen.drain();
    assert_eq!(
        modes(&traces).last(),
        Some(&"estop"),
        "{:?}",
        modes(&traces)
    );
    assert!(
        events
            .iter()
            .any(|e| e.kind == EventKind::ModeChanged && e.detail.ends_with("estop")),
        "{events:?}"
    );
    assert!(
        controller.since(stopped_at).iter().all(|(_, s)| *s == 0),
        "only stops after the e-stop"
    );
    done.store(true, std::sync::atomic::Ordering::Release);
    cancel.cancel();
    rt.block_on(daemon).expect("join").expect("ran");
    let _ = driver.join();
}
