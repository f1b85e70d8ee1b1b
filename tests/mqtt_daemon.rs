//! The MQTT link end to end through the whole daemon (`odbot::daemon::run` with the built-in
//! sim config and `mqtt.enabled = true`): an operator (a plain rumqttc client) on the same
//! broker publishes commands and reads `status`, `telemetry`, `route` and `events`; the
//! daemon's decision traces, events, operator inputs and (with `motor.backend = "mock"`) motor
//! commands are tapped through `Hooks`; the e-stop-during-a-stall test reads the serial motor
//! line on a pseudo-terminal instead, with the control loop stalled by `Hooks::stall`.
//!
//! The broker is the test broker (`tests/support/broker.rs`) in this process, except for the
//! broker-restart test, which needs a broker it can kill: mosquitto in a child process
//! (skipped, saying so, without the binary).
//! The tests run one at a time (a shared lock): each measures timing (e-stop latency, tick
//! gaps), and the machine has few cores.

mod support;

use odbot::config::Config;
use odbot::control::trace::TraceRecord;
use odbot::control::{Enu, Event, EventKind};
use odbot::daemon::{self, DaemonError, Hooks, RemoteInput, Report};
use odbot::io::motor::link::{MockLog, RecordedCommand};
use serde_json::Value;
use std::future::Future;
use std::sync::Mutex;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use support::{start_broker, Mosquitto, Operator};
use tokio::sync::{broadcast, mpsc};
use tokio::time::{timeout, Instant};
use tokio_util::sync::CancellationToken;

/// One daemon at a time: the timing assertions must not compete with another daemon's
/// perception for the CPU.
static SERIAL: Mutex<()> = Mutex::new(());

/// The depth of the trace and input taps (bounded: a full one drops, counted in
/// `Stats::tap_records_dropped`): far more ticks than any test runs.
const TAP_DEPTH: usize = 1 << 16;

fn serial(test: impl Future<Output = ()>) {
    let _guard = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(test);
}

/// Milliseconds since the Unix epoch: the clock of the daemon's `t_ms` (mock log, events).
fn epoch_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A daemon under test and its taps.
struct Daemon {
    id: String,
    cancel: CancellationToken,
    handle: tokio::task::JoinHandle<Result<Report, DaemonError>>,
    traces: mpsc::Receiver<TraceRecord>,
    events: broadcast::Receiver<Event>,
    inputs: mpsc::Receiver<(u64, RemoteInput)>,
    log: MockLog,
}

impl Daemon {
    /// Starts the sim config with MQTT on `port` and the extra `--set`s.
    fn start(id: &str, port: u16, extra: &[&str]) -> Daemon {
        let mut sets: Vec<String> = vec![
            format!("robot.id={id}"),
            "mqtt.enabled=true".into(),
            format!("mqtt.port={port}"),
            "mqtt.telemetry_hz=10".into(),
            "mqtt.route_period_s=0.5".into(),
            "mqtt.reconnect_min_ms=100".into(),
            "mqtt.reconnect_max_ms=400".into(),
            "mission.exit_on_complete=false".into(),
            "log.summary_period_s=0".into(),
            // The perception failsafes stop the robot when the CPU is starved (other builds
            // on the machine); these tests are about the link, so they get more slack.
            "failsafe.perception_deadline_ms=1000".into(),
            "failsafe.frame_timeout_ms=1000".into(),
        ];
        sets.extend(extra.iter().map(|s| s.to_string()));
        let cfg = Config::load(None, &sets).expect("config");
        // The taps are drained now and then: deep enough for every tick of the longest test.
        let (trace_tx, traces) = mpsc::channel(TAP_DEPTH);
        let (events_tx, events) = broadcast::channel(16384);
        let (tap_tx, inputs) = mpsc::channel(TAP_DEPTH);
        let log = MockLog::default();
        let cancel = CancellationToken::new();
        let hooks = Hooks {
            trace: Some(trace_tx),
            events: Some(events_tx),
            remote_tap: Some(tap_tx),
            mock_log: Some(log.clone()),
            cancel: Some(cancel.clone()),
            ..Hooks::default()
        };
        let handle = tokio::spawn(daemon::run(cfg, hooks));
        Daemon {
            id: id.to_string(),
            cancel,
            handle,
            traces,
            events,
            inputs,
            log,
        }
    }

    fn topic(&self, suffix: &str) -> String {
        format!("odbot/{}/{suffix}", self.id)
    }

    fn motor(&self) -> Vec<RecordedCommand> {
        self.log.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// Polls the mock log until a command after index `from` satisfies `pred`.
    async fn wait_motor(
        &self,
        from: usize,
        within: Duration,
        pred: impl Fn(&RecordedCommand) -> bool,
    ) -> Option<(usize, RecordedCommand)> {
        let deadline = Instant::now() + within;
        loop {
            let log = self.motor();
            if let Some((i, c)) = log.iter().enumerate().skip(from).find(|(_, c)| pred(c)) {
                return Some((i, *c));
            }
            if Instant::now() >= deadline {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }

    /// Operator commands the control loop has taken so far (link changes left out).
    fn commands_taken(&mut self) -> usize {
        let mut n = 0;
        while let Ok((_, i)) = self.inputs.try_recv() {
            if matches!(i, RemoteInput::Command(_)) {
                n += 1;
            }
        }
        n
    }

    fn drain_events(&mut self) -> Vec<Event> {
        let mut v = Vec::new();
        while let Ok(e) = self.events.try_recv() {
            v.push(e);
        }
        v
    }

    fn drain_traces(&mut self) -> Vec<TraceRecord> {
        let mut v = Vec::new();
        while let Ok(t) = self.traces.try_recv() {
            v.push(t);
        }
        v
    }

    async fn stop(self) -> Report {
        self.cancel.cancel();
        timeout(Duration::from_secs(5), self.handle)
            .await
            .expect("daemon stops within 5 s")
            .expect("daemon task")
            .expect("daemon ran")
    }
}

/// An operator subscribed to the robot's outputs, and the daemon, connected: its `online`
/// status has arrived.
async fn connected(id: &str, port: u16, extra: &[&str]) -> (Operator, Daemon) {
    let mut op = Operator::connect(port, &format!("operator-{id}")).await;
    op.subscribe(&format!("odbot/{id}/+")).await;
    let d = Daemon::start(id, port, extra);
    assert!(
        op.wait_status("online", Duration::from_secs(10))
            .await
            .is_some(),
        "the daemon reports online"
    );
    (op, d)
}

/// The next telemetry message satisfying `pred`.
async fn telemetry_where(
    op: &mut Operator,
    within: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Option<Value> {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let v = op.next_json("/telemetry", left).await?;
        if pred(&v) {
            return Some(v);
        }
    }
}

/// The next event of `kind` on the `events` topic.
async fn event_of(op: &mut Operator, kind: &str, within: Duration) -> Option<Value> {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let v = op.next_json("/events", left).await?;
        if v["kind"] == kind {
            return Some(v);
        }
    }
}

/// `{"lat":..,"lon":..}` of a point of the sim world's local frame.
fn waypoint_json(p: Enu) -> String {
    let world = odbot::io::sim::load_world(std::path::Path::new("")).expect("table6");
    let ll = world.frame.to_latlon(p);
    format!("{{\"lat\":{},\"lon\":{}}}", ll.lat_deg, ll.lon_deg)
}

const DRIVING: Duration = Duration::from_secs(10);

/// The operator station's heartbeat (`cmd/heartbeat` at 4 Hz) until the task is aborted:
/// manual mode holds after 1.5 s without one.
fn heartbeats(op: &Operator, topic: String) -> tokio::task::JoinHandle<()> {
    let client = op.client.clone();
    tokio::spawn(async move {
        loop {
            if client
                .publish(&topic, rumqttc::QoS::AtMostOnce, false, "1")
                .await
                .is_err()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    })
}

#[test]
fn an_estop_stops_the_motor_within_100_ms_and_latches_until_release() {
    serial(async {
        let port = start_broker().await;
        let (mut op, d) = connected("e1", port, &["motor.backend=mock"]).await;
        let (moving, _) = d
            .wait_motor(0, DRIVING, |c| c.speed_mps > 0.0)
            .await
            .expect("the robot drives its mission");
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            d.motor()[moving..].iter().all(|c| c.speed_mps > 0.0),
            "still driving before the e-stop"
        );

        let t_pub_ms = epoch_ms();
        op.publish(&d.topic("cmd/estop"), "engage").await;
        let (stop_i, stop) = d
            .wait_motor(0, Duration::from_secs(2), |c| {
                c.t_ms >= t_pub_ms && c.speed_mps == 0.0
            })
            .await
            .expect("a stop command after the e-stop");
        // The daemon's clock truncates twice (its epoch anchor and the elapsed time), so it
        // reads up to 2 ms behind this process' wall clock: the bound adds those 2 ms.
        let latency_ms = stop.t_ms.saturating_sub(t_pub_ms) + 2;
        eprintln!("e-stop: publish -> first stop command in the motor log <= {latency_ms} ms");
        assert!(latency_ms < 100, "e-stop took {latency_ms} ms");
        let t = telemetry_where(&mut op, Duration::from_secs(2), |v| v["mode"] == "estop")
            .await
            .expect("telemetry reports the e-stop");
        assert_eq!(t["speed_mps"], 0.0);

        // Latched: neither a mode change nor a drive command moves it.
        op.publish(&d.topic("cmd/mode"), "auto").await;
        op.publish(&d.topic("cmd/mode"), "manual").await;
        op.publish(
            &d.topic("cmd/drive"),
            r#"{"speed_mps":0.5,"steer_deg":0,"ttl_ms":1000}"#,
        )
        .await;
        tokio::time::sleep(Duration::from_millis(700)).await;
        let after = d.motor();
        assert!(after.len() > stop_i + 5, "the motor task keeps sending");
        assert!(
            after[stop_i..].iter().all(|c| c.speed_mps == 0.0),
            "stopped until release"
        );
        assert!(
            telemetry_where(&mut op, Duration::from_secs(1), |v| v["mode"] == "estop")
                .await
                .is_some(),
            "still in estop"
        );

        op.publish(&d.topic("cmd/estop"), "release").await;
        let t = telemetry_where(&mut op, Duration::from_secs(2), |v| v["mode"] != "estop")
            .await
            .expect("telemetry after the release");
        assert_eq!(t["mode"], "hold");
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            d.motor()[stop_i..].iter().all(|c| c.speed_mps == 0.0),
            "hold does not drive"
        );
        d.stop().await;
        assert!(
            op.wait_status("offline", Duration::from_secs(3))
                .await
                .is_some(),
            "offline after a clean exit"
        );
    });
}

#[test]
fn an_expired_manual_drive_command_stops_the_robot() {
    serial(async {
        let port = start_broker().await;
        let (mut op, d) = connected("ttl", port, &["motor.backend=mock"]).await;
        let beat = heartbeats(&op, d.topic("cmd/heartbeat"));
        op.publish(&d.topic("cmd/mode"), "manual").await;
        telemetry_where(&mut op, DRIVING, |v| v["mode"] == "manual")
            .await
            .expect("manual mode");
        // Entering manual without a drive command stands still.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let start = d.motor().len();
        assert_eq!(
            d.motor().last().map(|c| c.speed_mps),
            Some(0.0),
            "manual without a command stands still"
        );
        let t_pub_ms = epoch_ms();
        op.publish(
            &d.topic("cmd/drive"),
            r#"{"speed_mps":0.4,"steer_deg":5,"ttl_ms":300}"#,
        )
        .await;
        let (go_i, go) = d
            .wait_motor(start, Duration::from_secs(2), |c| c.speed_mps > 0.0)
            .await
            .expect("the drive command moves the robot");
        assert_eq!((go.speed_mps, go.steer_deg), (0.4, 5.0));
        let (stop_i, stop) = d
            .wait_motor(go_i, Duration::from_secs(2), |c| c.speed_mps == 0.0)
            .await
            .expect("a stop when the command expires");
        let drove_ms = stop.t_ms - go.t_ms;
        eprintln!(
            "manual ttl 300 ms: drive from {} ms to {} ms after publishing ({drove_ms} ms)",
            go.t_ms.saturating_sub(t_pub_ms),
            stop.t_ms.saturating_sub(t_pub_ms)
        );
        // The ttl runs from the tick that took the command; the stop comes at the first tick
        // (50 ms period) after it ran out.
        assert!((280..=380).contains(&drove_ms), "drove {drove_ms} ms");
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(d.motor()[stop_i..].iter().all(|c| c.speed_mps == 0.0));
        assert!(
            telemetry_where(&mut op, Duration::from_secs(1), |v| v["mode"] == "manual")
                .await
                .is_some(),
            "an expiry stops but stays in manual"
        );
        beat.abort();
        d.stop().await;
    });
}

#[test]
fn bad_commands_are_rejected_and_change_nothing() {
    serial(async {
        let port = start_broker().await;
        let (mut op, mut d) = connected("bad", port, &["motor.backend=mock"]).await;
        d.wait_motor(0, DRIVING, |c| c.speed_mps > 0.0)
            .await
            .expect("the robot drives its mission");
        // A telemetry message of the drive (one from the start, in hold waiting to arm, may
        // still be queued).
        let before = telemetry_where(&mut op, Duration::from_secs(2), |v| {
            v["speed_mps"].as_f64() > Some(0.0)
        })
        .await
        .expect("telemetry");
        assert_eq!(before["mode"], "auto");
        let _ = d.commands_taken();
        let _ = d.drain_traces();
        let from = d.motor().len();
        let bad: Vec<(&str, Vec<u8>)> = vec![
            ("cmd/drive", b"{\"speed_mps\":0.5,".to_vec()),
            (
                "cmd/drive",
                br#"{"speed_mps":"fast","steer_deg":0}"#.to_vec(),
            ),
            ("cmd/drive", br#"{"speed_mps":NaN,"steer_deg":0}"#.to_vec()),
            (
                "cmd/drive",
                br#"{"speed_mps":1e300,"steer_deg":0}"#.to_vec(),
            ),
            ("cmd/mode", b"fly".to_vec()),
            ("cmd/mode", b"estop".to_vec()),
            ("cmd/estop", b"maybe".to_vec()),
            ("cmd/waypoints", br#"[{"lat":91.0,"lon":0.0}]"#.to_vec()),
            ("cmd/waypoints", br#"[{"lat":0.0,"lon":200.0}]"#.to_vec()),
            ("cmd/waypoints", br#"[{"lat":0.0,"lon":0.0}"#.to_vec()),
            ("cmd/waypoints", br#"{"lat":1,"lon":2}"#.to_vec()),
            ("cmd/launch", b"now".to_vec()),
            ("cmd/mode", vec![0xff, 0xfe, 0x61]),
        ];
        for (topic, payload) in &bad {
            op.publish(&d.topic(topic), payload.clone()).await;
            // Spaced, so that no rejection is summed up by the link's report throttle.
            tokio::time::sleep(Duration::from_millis(60)).await;
        }
        let mut details = Vec::new();
        for _ in &bad {
            let e = event_of(&mut op, "command_rejected", Duration::from_secs(3))
                .await
                .expect("a command_rejected event for each bad command");
            details.push(e["detail"].as_str().unwrap_or_default().to_string());
        }
        for ((topic, _), detail) in bad.iter().zip(&details) {
            assert!(
                detail.starts_with(topic),
                "{detail:?} names {topic} and why"
            );
        }
        eprintln!("rejections: {details:#?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(
            d.commands_taken(),
            0,
            "no bad command reached the control loop"
        );
        let traces = d.drain_traces();
        assert!(traces.len() > 10);
        assert!(traces.iter().all(|t| t.mode == "auto"), "mode unchanged");
        assert!(
            traces
                .iter()
                .all(|t| t.waypoint_index == before["waypoint_index"].as_u64().map(|i| i as usize)),
            "mission unchanged"
        );
        let motor = d.motor();
        assert!(
            motor[from..].iter().all(|c| c.speed_mps > 0.0),
            "the robot drove on as before"
        );
        d.stop().await;
    });
}

#[test]
fn waypoints_uploaded_over_mqtt_are_driven_to() {
    serial(async {
        let port = start_broker().await;
        // The simulated vehicle moves (motor.backend = sim). The target is 2.5 m north of the
        // start, 4.5 m clear of the Table 6 obstacle at (5.00, 2.15).
        let (mut op, d) = connected("wp", port, &[]).await;
        let target = Enu::new(0.5, 2.5);
        op.publish(
            &d.topic("cmd/waypoints"),
            format!("[{}]", waypoint_json(target)),
        )
        .await;
        let t0 = Instant::now();
        let reached = event_of(&mut op, "waypoint_reached", Duration::from_secs(15))
            .await
            .expect("waypoint_reached");
        let done = event_of(&mut op, "mission_complete", Duration::from_secs(2))
            .await
            .expect("mission_complete");
        eprintln!(
            "uploaded waypoint reached in {:.1} s: {} / {}",
            t0.elapsed().as_secs_f64(),
            reached["detail"],
            done["detail"]
        );
        let report = d.stop().await;
        let sim = report.sim.expect("sim outcome");
        assert!(!sim.collided);
        assert!(
            sim.position.distance_m(target) < 0.6,
            "ended at {:?}",
            sim.position
        );
    });
}

#[test]
fn the_daemon_reconnects_after_the_broker_restarts_and_the_mission_goes_on() {
    serial(async {
        let Some(mut broker) = Mosquitto::start().await else {
            eprintln!(
                "SKIPPED: no mosquitto binary on PATH or in /usr/sbin (apt-get install mosquitto)"
            );
            return;
        };
        let (mut op, mut d) = connected("restart", broker.port, &[]).await;
        let before = telemetry_where(&mut op, DRIVING, |v| {
            v["mode"] == "auto" && v["speed_mps"].as_f64() > Some(0.0) && !v["lat"].is_null()
        })
        .await
        .expect("driving in auto");
        let seq_before = before["seq"].as_u64().unwrap_or(0);
        broker.kill();
        let killed = Instant::now();
        tokio::time::sleep(Duration::from_millis(1500)).await;
        broker.restart().await.expect("mosquitto restarts");
        let restarted = Instant::now();
        // The operator's subscriptions died with the broker: a fresh client.
        let mut op = Operator::connect(broker.port, "operator-restart-2").await;
        op.subscribe("odbot/restart/+").await;
        assert!(
            op.wait_status("online", Duration::from_secs(5))
                .await
                .is_some(),
            "online again after the restart"
        );
        let after = telemetry_where(&mut op, Duration::from_secs(3), |_| true)
            .await
            .expect("telemetry resumes");
        eprintln!(
            "broker down {:.1} s; online + telemetry again {:.2} s after the restart",
            (restarted - killed).as_secs_f64(),
            restarted.elapsed().as_secs_f64()
        );
        assert_eq!(after["mode"], "auto", "the mission goes on in auto");
        assert!(after["seq"].as_u64().unwrap_or(0) > seq_before);
        let moved = ((after["lat"].as_f64().unwrap_or(0.0)
            - before["lat"].as_f64().unwrap_or(0.0))
        .powi(2)
            + (after["lon"].as_f64().unwrap_or(0.0) - before["lon"].as_f64().unwrap_or(0.0))
                .powi(2))
        .sqrt();
        assert!(moved > 1e-6, "the robot drove on while the broker was down");
        let events = d.drain_events();
        assert!(
            events
                .iter()
                .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("carrying on")),
            "{events:?}"
        );
        // The robot waits in hold for its first tick or two (arming at start_mode auto); from
        // then on it never leaves auto, broker or not.
        let traces = d.drain_traces();
        let armed = traces.iter().position(|t| t.mode == "auto").expect("armed");
        assert!(traces[..armed].iter().all(|t| t.mode == "hold"));
        assert!(traces[armed..].iter().all(|t| t.mode == "auto"));
        d.stop().await;
    });
}

/// Peak resident memory of this process, kB (Linux).
fn vm_hwm_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

#[test]
fn a_flood_of_commands_keeps_the_control_loop_on_time() {
    serial(async {
        const FLOOD: usize = 10_000;
        let port = start_broker().await;
        let (mut op, mut d) = connected("flood", port, &["motor.backend=mock"]).await;
        op.publish(&d.topic("cmd/mode"), "manual").await;
        telemetry_where(&mut op, DRIVING, |v| v["mode"] == "manual")
            .await
            .expect("manual mode");
        let _ = d.drain_traces();
        let _ = d.commands_taken();
        let hwm_before = vm_hwm_kb();
        let mut watcher = Operator::connect(port, "flood-watcher").await;
        watcher.subscribe(&d.topic("events")).await;
        let flooder = Operator::connect(port, "flooder").await;
        let topic = d.topic("cmd/drive");
        let t0 = Instant::now();
        for i in 0..FLOOD {
            let payload = format!(
                r#"{{"speed_mps":0.3,"steer_deg":{},"ttl_ms":400}}"#,
                (i % 21) as f64 - 10.0
            );
            flooder.publish(&topic, payload).await;
        }
        let published = t0.elapsed();
        // The e-stop right behind the flood still gets through.
        op.publish(&d.topic("cmd/estop"), "engage").await;
        let t_estop = Instant::now();
        telemetry_where(&mut op, Duration::from_secs(10), |v| v["mode"] == "estop")
            .await
            .expect("the e-stop after the flood");
        let estop_after = t_estop.elapsed();
        tokio::time::sleep(Duration::from_millis(200)).await;
        let traces = d.drain_traces();
        let taken = d.commands_taken();
        // "controller busy" rejections are the link's own: they reach the operator, not the
        // daemon's event bus. Throttled, so one message may sum up many.
        let mut rejected = Vec::new();
        while let Ok(m) = watcher.rx.try_recv() {
            if let support::OpMsg::Publish { topic, payload, .. } = m {
                let v: Value = serde_json::from_slice(&payload).unwrap_or_default();
                if topic.ends_with("/events") && v["kind"] == "command_rejected" {
                    rejected.push(v["detail"].as_str().unwrap_or_default().to_string());
                }
            }
        }
        let max_gap_ms = traces
            .windows(2)
            .map(|w| w[1].t_ms - w[0].t_ms)
            .max()
            .unwrap_or(u64::MAX);
        let hwm_after = vm_hwm_kb();
        eprintln!(
            "flood through the daemon: {FLOOD} drive commands published in {published:?}; \
             the control loop took {taken} operator inputs; {} rejection events, last {:?}; \
             {} ticks, longest gap {max_gap_ms} ms; e-stop seen in telemetry {estop_after:?} \
             after publishing; peak RSS {hwm_before:?} -> {hwm_after:?} kB",
            rejected.len(),
            rejected.last(),
            traces.len()
        );
        assert!(traces.len() > 20, "the loop ticked during the flood");
        assert!(max_gap_ms <= 100, "a tick gap of {max_gap_ms} ms");
        assert!(
            taken > 0,
            "the control loop took the commands it had room for"
        );
        if let (Some(a), Some(b)) = (hwm_before, hwm_after) {
            assert!(b < a + 64 * 1024, "peak RSS grew {} kB", b - a);
        }
        let last = d.motor().last().copied().expect("motor commands");
        assert_eq!(last.speed_mps, 0.0, "stopped by the e-stop");
        d.stop().await;
    });
}

#[test]
fn telemetry_and_route_carry_real_values() {
    serial(async {
        let port = start_broker().await;
        let (mut op, d) = connected("telem", port, &[]).await;
        let world = odbot::io::sim::load_world(std::path::Path::new("")).expect("table6");
        let origin = world.frame.origin();
        let t = telemetry_where(&mut op, DRIVING, |v| {
            !v["lat"].is_null() && !v["presence"].is_null() && !v["latency_p50_ms"].is_null()
        })
        .await
        .expect("telemetry with a fix, a frame and a latency");
        for key in support::TELEMETRY_FIELDS {
            assert!(t.get(key).is_some(), "telemetry lacks {key}: {t}");
        }
        assert_eq!(t["mode"], "auto");
        let lat = t["lat"].as_f64().unwrap_or(f64::NAN);
        let lon = t["lon"].as_f64().unwrap_or(f64::NAN);
        // Within about 10 m of the scenario's origin.
        assert!((lat - origin.lat_deg).abs() < 1e-4, "{t}");
        assert!((lon - origin.lon_deg).abs() < 1e-4, "{t}");
        let presence = t["presence"].as_f64().unwrap_or(-1.0);
        assert!((0.0..=1.0).contains(&presence), "{t}");
        let p50 = t["latency_p50_ms"].as_f64().unwrap_or(-1.0);
        assert!(p50 > 0.0 && p50 < 100.0, "{t}");
        assert!(
            t["t_ms"].as_u64().unwrap_or(0) > 1_577_836_800_000,
            "epoch ms"
        );
        assert!(t["waypoint_distance_m"].as_f64().is_some(), "{t}");
        let route = op
            .next_json("/route", Duration::from_secs(3))
            .await
            .expect("a route message");
        let points = route["points"].as_array().cloned().unwrap_or_default();
        assert!(!points.is_empty(), "{route}");
        for p in &points {
            let lat = p[0].as_f64().unwrap_or(f64::NAN);
            let lon = p[1].as_f64().unwrap_or(f64::NAN);
            assert!((lat - origin.lat_deg).abs() < 1e-4 && (lon - origin.lon_deg).abs() < 1e-4);
        }
        eprintln!("telemetry: {t}\nroute: {} points", points.len());
        d.stop().await;
    });
}

#[test]
fn manual_mode_holds_when_the_broker_goes_away() {
    serial(async {
        let Some(mut broker) = Mosquitto::start().await else {
            eprintln!(
                "SKIPPED: no mosquitto binary on PATH or in /usr/sbin (apt-get install mosquitto)"
            );
            return;
        };
        let (mut op, mut d) = connected("lost", broker.port, &["motor.backend=mock"]).await;
        let beat = heartbeats(&op, d.topic("cmd/heartbeat"));
        op.publish(&d.topic("cmd/mode"), "manual").await;
        telemetry_where(&mut op, DRIVING, |v| v["mode"] == "manual")
            .await
            .expect("manual mode");
        // The longest ttl (cut to 1 s): only the link-loss policy can stop this sooner (the
        // heartbeats keep manual mode alive until the broker goes). The wait starts
        // after what is logged now and looks for this command's speed: the auto mode the
        // daemon started in may have logged a drive before the switch to manual.
        let before = d.motor().len();
        op.publish(
            &d.topic("cmd/drive"),
            r#"{"speed_mps":0.4,"steer_deg":0,"ttl_ms":5000}"#,
        )
        .await;
        let (go_i, _) = d
            .wait_motor(before, Duration::from_secs(2), |c| c.speed_mps == 0.4)
            .await
            .expect("driving by hand");
        let _ = d.drain_events();
        let t_kill_ms = epoch_ms();
        broker.kill();
        let (stop_i, stop) = d
            .wait_motor(go_i, Duration::from_secs(3), |c| c.speed_mps == 0.0)
            .await
            .expect("the robot stops when the link goes");
        let reaction_ms = stop.t_ms.saturating_sub(t_kill_ms);
        eprintln!("manual, broker killed: first stop command {reaction_ms} ms later");
        assert!(
            reaction_ms < 1000,
            "stopped {reaction_ms} ms after the broker died"
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            d.motor()[stop_i..].iter().all(|c| c.speed_mps == 0.0),
            "{:?}",
            &d.motor()[go_i..]
        );
        let events = d.drain_events();
        assert!(
            events
                .iter()
                .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("holding position")),
            "{events:?}"
        );
        let traces = d.drain_traces();
        assert_eq!(traces.last().map(|t| t.mode.as_str()), Some("hold"));
        beat.abort();
        d.stop().await;
    });
}

#[test]
fn a_retained_mode_command_left_on_the_broker_is_refused_and_the_robot_stays_in_hold() {
    serial(async {
        let port = start_broker().await;
        let id = "retained1";
        let mode_topic = format!("odbot/{id}/cmd/mode");
        // An earlier operator session left `auto` retained on the broker; the operator's own
        // subscription sees it come back, so the broker has stored it before the robot starts.
        let mut op = Operator::connect(port, &format!("operator-{id}")).await;
        op.subscribe(&mode_topic).await;
        op.client
            .publish(&mode_topic, rumqttc::QoS::AtLeastOnce, true, "auto")
            .await
            .expect("publish queued");
        assert!(
            op.next_on("/cmd/mode", Duration::from_secs(5))
                .await
                .is_some(),
            "the broker took the retained command"
        );
        op.subscribe(&format!("odbot/{id}/+")).await;
        let mut d = Daemon::start(id, port, &["motor.backend=mock", "control.start_mode=hold"]);
        assert!(
            op.wait_status("online", Duration::from_secs(10))
                .await
                .is_some(),
            "the daemon reports online"
        );
        let rejected = event_of(&mut op, "command_rejected", Duration::from_secs(5))
            .await
            .expect("the retained command is answered with command_rejected");
        let detail = rejected["detail"].as_str().unwrap_or_default();
        assert!(
            detail.contains("cmd/mode") && detail.contains("retained"),
            "{detail}"
        );
        // The robot would drive its mission within a second in auto mode.
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let t = telemetry_where(&mut op, Duration::from_secs(2), |_| true)
            .await
            .expect("telemetry");
        assert_eq!(t["mode"], "hold");
        let traces = d.drain_traces();
        assert!(!traces.is_empty());
        assert!(traces.iter().all(|t| t.mode == "hold"), "never left hold");
        assert!(
            d.motor().iter().all(|c| c.speed_mps == 0.0),
            "the motors never drove"
        );
        assert_eq!(d.commands_taken(), 0, "nothing reached the control loop");
        assert!(!d
            .drain_events()
            .iter()
            .any(|e| e.kind == EventKind::ModeChanged));
        // Clear the retained message (a broker shared between test runs keeps it otherwise).
        op.client
            .publish(&mode_topic, rumqttc::QoS::AtLeastOnce, true, Vec::new())
            .await
            .expect("publish queued");
        d.stop().await;
    });
}

#[test]
fn a_silent_operator_station_in_manual_mode_holds_the_robot_within_1600_ms() {
    serial(async {
        let port = start_broker().await;
        let (mut op, mut d) = connected("heartbeat", port, &["motor.backend=mock"]).await;
        let beat = heartbeats(&op, d.topic("cmd/heartbeat"));
        op.publish(&d.topic("cmd/mode"), "manual").await;
        telemetry_where(&mut op, DRIVING, |v| v["mode"] == "manual")
            .await
            .expect("manual mode");
        // Driving by hand for 2 s (longer than the heartbeat timeout), fresh drive commands
        // every 200 ms, each newer than the one before.
        let drive =
            |seq: u64| format!(r#"{{"speed_mps":0.3,"steer_deg":0,"ttl_ms":500,"seq":{seq}}}"#);
        let mut seq = 0;
        for _ in 0..10 {
            seq += 1;
            op.publish(&d.topic("cmd/drive"), drive(seq)).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        assert!(
            d.motor().iter().rev().take(5).all(|c| c.speed_mps == 0.3),
            "drives while the heartbeat comes"
        );
        // An older drive than the last is refused (a late or replayed message).
        op.publish(&d.topic("cmd/drive"), drive(seq - 5)).await;
        let stale = event_of(&mut op, "command_rejected", Duration::from_secs(2))
            .await
            .expect("the older drive is refused");
        assert!(
            stale["detail"]
                .as_str()
                .unwrap_or_default()
                .contains("older"),
            "{stale}"
        );
        // The station goes silent; the drive commands keep coming (a stuck joystick).
        let _ = d.drain_traces();
        let _ = d.drain_events();
        beat.abort();
        let t_last_beat_ms = epoch_ms();
        let deadline = Instant::now() + Duration::from_millis(2500);
        while Instant::now() < deadline {
            seq += 1;
            op.publish(&d.topic("cmd/drive"), drive(seq)).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let traces = d.drain_traces();
        let held = traces
            .iter()
            .find(|t| t.mode == "hold")
            .expect("manual mode holds without a heartbeat");
        // The last heartbeat went out at most 250 ms before `t_last_beat_ms`.
        let after_ms = held.t_ms.saturating_sub(t_last_beat_ms);
        eprintln!(
            "heartbeat lost: hold {after_ms} ms after the last heartbeat was sent (<= 250 ms more)"
        );
        assert!(
            after_ms <= 1600,
            "held {after_ms} ms after the last heartbeat"
        );
        assert!(after_ms + 250 >= 1400, "held too early: {after_ms} ms");
        assert!(traces
            .iter()
            .filter(|t| t.t_ms >= held.t_ms)
            .all(|t| t.mode == "hold" && t.speed_mps == 0.0));
        let events = d.drain_events();
        assert!(
            events
                .iter()
                .any(|e| e.kind == EventKind::Failsafe && e.detail.contains("heartbeat")),
            "{events:?}"
        );
        let last = d.motor().last().copied().expect("motor commands");
        assert_eq!(last.speed_mps, 0.0, "stopped");
        d.stop().await;
    });
}

/// `odbot run` (the binary) with MQTT on `port` as robot `id`, its log discarded.
fn spawn_odbot(id: &str, port: u16) -> std::process::Child {
    let sets = [
        format!("robot.id={id}"),
        "mqtt.enabled=true".into(),
        format!("mqtt.port={port}"),
        "mqtt.reconnect_min_ms=100".into(),
        "mqtt.reconnect_max_ms=400".into(),
        "mission.exit_on_complete=false".into(),
        "log.summary_period_s=0".into(),
    ];
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_odbot"));
    cmd.arg("run");
    for s in &sets {
        cmd.args(["--set", s]);
    }
    cmd.stderr(std::process::Stdio::null())
        .spawn()
        .expect("start odbot")
}

/// Issue #19: on SIGTERM the daemon itself publishes the retained `offline` and disconnects
/// cleanly before the process ends, 20 runs out of 20. The will carries the same payload, so
/// the test broker's count of published wills tells them apart: it must not move.
#[test]
fn sigterm_publishes_offline_and_disconnects_before_exit_every_time() {
    serial(async {
        let broker = support::broker::Broker::start().expect("test broker");
        let port = broker.port();
        let mut op = Operator::connect(port, "op-sigterm").await;
        op.subscribe("odbot/+/status").await;
        let started = Instant::now();
        let mut failures = Vec::new();
        for run in 0..20 {
            let id = format!("sigterm{run}");
            let topic = format!("odbot/{id}/status");
            let mut child = spawn_odbot(&id, port);
            let mut online = false;
            let deadline = Instant::now() + Duration::from_secs(15);
            while let Some((p, _)) = op
                .next_on(&topic, deadline.saturating_duration_since(Instant::now()))
                .await
            {
                let v: Value = serde_json::from_slice(&p).expect("status JSON");
                if v["state"] == "online" {
                    online = true;
                    break;
                }
            }
            assert!(online, "run {run}: no `online` within 15 s");
            let wills_before = broker.wills_published();
            let pid = i32::try_from(child.id()).expect("pid");
            // SAFETY: kill(2) with a pid this test spawned and has not yet reaped.
            assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0, "kill");
            let status = tokio::task::spawn_blocking(move || child.wait())
                .await
                .expect("join")
                .expect("wait");
            assert_eq!(status.code(), Some(0), "run {run}: exit status");
            // The process has exited: whatever it sent is already in the broker's hands.
            let offline = match op.next_on(&topic, Duration::from_secs(3)).await {
                Some((p, _)) => {
                    let v: Value = serde_json::from_slice(&p).expect("status JSON");
                    v["state"] == "offline"
                }
                None => false,
            };
            // Wait until the broker has seen the connection end, then count wills.
            let gone = Instant::now() + Duration::from_secs(3);
            while broker.connected(&format!("odbot-{id}")) && Instant::now() < gone {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            assert!(
                !broker.connected(&format!("odbot-{id}")),
                "run {run}: the broker still serves the daemon's connection after its exit"
            );
            let wills = broker.wills_published() - wills_before;
            if !offline || wills != 0 {
                failures.push(format!(
                    "run {run}: offline received: {offline}, wills published: {wills}"
                ));
            }
        }
        eprintln!(
            "20 SIGTERM runs in {:.1} s; failures: {failures:?}",
            started.elapsed().as_secs_f64()
        );
        assert!(
            failures.is_empty(),
            "the daemon's own `offline` before exit, 20 of 20: {failures:?}"
        );
    });
}

/// The speed of every `$ODDRV` on the serial line (mm/s) with the time it arrived.
type SerialLog = std::sync::Arc<Mutex<Vec<(std::time::Instant, i64)>>>;

/// Records every `$ODDRV` the daemon writes to the controller's end of a pty pair until
/// `stop`.
fn record_serial_line(
    mut master: serialport::TTYPort,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> (SerialLog, std::thread::JoinHandle<()>) {
    use std::io::Read;
    let seen = std::sync::Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    let thread = std::thread::spawn(move || {
        use serialport::SerialPort;
        let _ = master.set_timeout(Duration::from_millis(10));
        let mut buf = [0u8; 1024];
        let mut partial = String::new();
        while !stop.load(std::sync::atomic::Ordering::Acquire) {
            match master.read(&mut buf) {
                Ok(n) => partial.push_str(&String::from_utf8_lossy(&buf[..n])),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => return,
            }
            while let Some(i) = partial.find("\r\n") {
                let line: String = partial.drain(..i + 2).collect();
                // $ODDRV,<speed_mm_s>,<steer>,<seq>*HH
                let speed = line
                    .trim_end()
                    .strip_prefix("$ODDRV,")
                    .and_then(|r| r.split(',').next())
                    .and_then(|v| v.parse::<i64>().ok())
                    .expect("an $ODDRV sentence");
                if let Ok(mut l) = log.lock() {
                    l.push((std::time::Instant::now(), speed));
                }
            }
        }
    });
    (seen, thread)
}

#[test]
fn an_mqtt_estop_during_a_stalled_control_loop_reaches_the_serial_line_within_100_ms() {
    use serialport::SerialPort;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    serial(async {
        let port = start_broker().await;
        let id = "stall1";
        let mut op = Operator::connect(port, "operator-stall1").await;
        op.subscribe(&format!("odbot/{id}/+")).await;
        let (master, slave) = serialport::TTYPort::pair().expect("pty pair");
        let stop_reading = Arc::new(AtomicBool::new(false));
        let (line, reader) = record_serial_line(master, stop_reading.clone());
        let since = |t: std::time::Instant| -> Vec<(std::time::Instant, i64)> {
            let l = line.lock().map(|l| l.clone()).unwrap_or_default();
            l.into_iter().filter(|(at, _)| *at >= t).collect()
        };
        let sets: Vec<String> = vec![
            format!("robot.id={id}"),
            "mqtt.enabled=true".into(),
            format!("mqtt.port={port}"),
            "mqtt.telemetry_hz=10".into(),
            "mission.exit_on_complete=false".into(),
            "log.summary_period_s=0".into(),
            "motor.backend=serial".into(),
            format!("motor.path={}", slave.name().expect("slave name")),
            "control.start_mode=hold".into(),
            // The freshness stop comes only after 1 s: a stop within 100 ms of the e-stop
            // can only be the e-stop's own path.
            "motor.command_max_age_ms=1000".into(),
            "camera.fps=5".into(),
        ];
        let cfg = Config::load(None, &sets).expect("config");
        let (stall_tx, stall_rx) = tokio::sync::watch::channel(false);
        let (events_tx, mut events) = broadcast::channel(4096);
        let cancel = CancellationToken::new();
        let hooks = Hooks {
            events: Some(events_tx),
            cancel: Some(cancel.clone()),
            stall: Some(stall_rx),
            ..Hooks::default()
        };
        let daemon = tokio::spawn(daemon::run(cfg, hooks));
        assert!(
            op.wait_status("online", Duration::from_secs(10))
                .await
                .is_some(),
            "the daemon reports online"
        );
        // The operator drives in manual: drives at 10 Hz with heartbeats.
        op.publish(&format!("odbot/{id}/cmd/mode"), "manual").await;
        let beats = heartbeats(&op, format!("odbot/{id}/cmd/heartbeat"));
        let client = op.client.clone();
        let drive_topic = format!("odbot/{id}/cmd/drive");
        let drives = tokio::spawn(async move {
            loop {
                let body = r#"{"speed_mps":0.5,"steer_deg":0,"ttl_ms":500}"#;
                if client
                    .publish(&drive_topic, rumqttc::QoS::AtLeastOnce, false, body)
                    .await
                    .is_err()
                {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        });
        let t0 = std::time::Instant::now();
        let deadline = Instant::now() + Duration::from_secs(10);
        while !since(t0).iter().any(|(_, s)| *s == 500) {
            assert!(Instant::now() < deadline, "the operator drives in manual");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }

        // The control loop stalls; the motor thread repeats the last command (within its
        // 1 s freshness) and the wheels still turn.
        let stalled_at = std::time::Instant::now();
        stall_tx.send_replace(true);
        tokio::time::sleep(Duration::from_millis(150)).await;
        let stalled = since(stalled_at);
        assert!(
            !stalled.is_empty() && stalled.iter().all(|(_, s)| *s == 500),
            "still driving with the loop stalled: {stalled:?}"
        );

        let t_pub = std::time::Instant::now();
        op.publish(&format!("odbot/{id}/cmd/estop"), "engage").await;
        let deadline = Instant::now() + Duration::from_secs(1);
        let stopped_at = loop {
            if let Some((at, _)) = since(t_pub).into_iter().find(|(_, s)| *s == 0) {
                break at;
            }
            assert!(Instant::now() < deadline, "no stop on the serial line");
            tokio::time::sleep(Duration::from_millis(1)).await;
        };
        let latency_ms = stopped_at.duration_since(t_pub).as_millis();
        eprintln!("e-stop during a stalled control loop: publish -> $ODDRV stop on the pty {latency_ms} ms");
        assert!(latency_ms < 100, "e-stop took {latency_ms} ms");

        // Still stalled, then the loop comes back to the e-stop and latches it: stops only,
        // although drives keep coming, until the end.
        tokio::time::sleep(Duration::from_millis(300)).await;
        stall_tx.send_replace(false);
        let t = telemetry_where(&mut op, Duration::from_secs(2), |v| v["mode"] == "estop")
            .await
            .expect("the control loop takes the e-stop once it runs again");
        assert_eq!(t["speed_mps"], 0.0);
        tokio::time::sleep(Duration::from_millis(500)).await;
        let after = since(stopped_at);
        assert!(after.len() > 10, "{} sentences", after.len());
        assert!(
            after.iter().all(|(_, s)| *s == 0),
            "only stops after the e-stop: {after:?}"
        );
        let mut kinds = Vec::new();
        while let Ok(e) = events.try_recv() {
            kinds.push((e.kind, e.detail));
        }
        assert!(
            kinds
                .iter()
                .any(|(k, d)| *k == EventKind::ModeChanged && d.ends_with("estop")),
            "{kinds:?}"
        );
        drives.abort();
        beats.abort();
        cancel.cancel();
        timeout(Duration::from_secs(5), daemon)
            .await
            .expect("daemon stops within 5 s")
            .expect("daemon task")
            .expect("daemon ran");
        stop_reading.store(true, Ordering::Release);
        let _ = reader.join();
    });
}
