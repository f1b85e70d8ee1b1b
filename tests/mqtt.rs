//! The MQTT link (`odbot::io::remote::mqtt::run`) against a real broker: the test broker
//! (`tests/support/broker.rs`) started in this process on an ephemeral 127.0.0.1 port, an
//! operator that is a plain rumqttc client, and the daemon's ends of the channels held by the
//! test. A TCP relay between robot and broker lets the tests cut the link and refuse
//! connections (the broker itself stays up: with `ODBOT_TEST_MQTT_PORT` it is a mosquitto the
//! tests do not own).

mod support;

use odbot::control::controller::Limits;
use odbot::control::{Command, Enu, Event, EventKind, LatLon, LocalFrame, Mode};
use odbot::io::remote::mqtt::{run, MqttSettings, RemoteError, RemoteInput, RemoteLink};
use odbot::io::remote::{DecodeContext, Telemetry};
use serde_json::Value;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use support::{start_broker, Operator};
use tokio::sync::{broadcast, mpsc, watch};
use tokio::time::{timeout, Instant};
use tokio_util::sync::CancellationToken;

const ORIGIN: LatLon = LatLon {
    lat_deg: 52.0,
    lon_deg: 13.0,
};

/// A TCP relay in front of the broker: `cut()` closes every relayed connection (the robot
/// sees its link die), `freeze()` stops forwarding but keeps the sockets open (a radio link
/// gone quiet: only the keep-alive notices), `refuse` closes new connections at once (broker
/// unreachable).
struct Relay {
    port: u16,
    cut: broadcast::Sender<()>,
    freeze: broadcast::Sender<()>,
    refuse: Arc<AtomicBool>,
    accepted: Arc<AtomicUsize>,
}

impl Relay {
    async fn start(broker_port: u16) -> Relay {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind relay");
        let port = listener.local_addr().expect("relay addr").port();
        let (cut, _) = broadcast::channel(4);
        let (freeze, _) = broadcast::channel(4);
        let refuse = Arc::new(AtomicBool::new(false));
        let accepted = Arc::new(AtomicUsize::new(0));
        let (cut2, freeze2, refuse2, accepted2) = (
            cut.clone(),
            freeze.clone(),
            refuse.clone(),
            accepted.clone(),
        );
        tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                accepted2.fetch_add(1, Ordering::SeqCst);
                if refuse2.load(Ordering::SeqCst) {
                    continue; // dropped: closed at once
                }
                let mut cut_rx = cut2.subscribe();
                let mut freeze_rx = freeze2.subscribe();
                tokio::spawn(async move {
                    let Ok(mut outbound) =
                        tokio::net::TcpStream::connect(("127.0.0.1", broker_port)).await
                    else {
                        return;
                    };
                    tokio::select! {
                        _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound) => {}
                        _ = cut_rx.recv() => {}
                        // Silent until cut: both sockets stay open, nothing moves.
                        _ = freeze_rx.recv() => { let _ = cut_rx.recv().await; }
                    }
                });
            }
        });
        Relay {
            port,
            cut,
            freeze,
            refuse,
            accepted,
        }
    }

    fn cut(&self) {
        let _ = self.cut.send(());
    }

    fn freeze(&self) {
        let _ = self.freeze.send(());
    }
}

/// The daemon's side of one link under test.
struct Robot {
    id: String,
    inputs: mpsc::Receiver<RemoteInput>,
    telemetry: watch::Sender<Option<Telemetry>>,
    events: broadcast::Sender<Event>,
    cancel: CancellationToken,
    handle: tokio::task::JoinHandle<Result<(), RemoteError>>,
}

fn ctx() -> DecodeContext {
    let mut c = DecodeContext::new(LocalFrame::new(ORIGIN), Limits::default());
    c.max_waypoints = 10;
    c
}

fn settings(id: &str, port: u16) -> MqttSettings {
    let mut s = MqttSettings::new(id, "127.0.0.1", port);
    s.telemetry_hz = 20.0;
    s.route_period_s = 0.5;
    s.reconnect_min_ms = 50;
    s.reconnect_max_ms = 400;
    s
}

fn start_robot(s: MqttSettings, inputs_capacity: usize) -> Robot {
    let (in_tx, in_rx) = mpsc::channel(inputs_capacity);
    let (t_tx, t_rx) = watch::channel(None);
    let (e_tx, e_rx) = broadcast::channel(64);
    let cancel = CancellationToken::new();
    let id = s.robot_id.clone();
    let link = RemoteLink::new(in_tx, t_rx, e_rx);
    let handle = tokio::spawn(run(s, ctx(), link, cancel.clone()));
    Robot {
        id,
        inputs: in_rx,
        telemetry: t_tx,
        events: e_tx,
        cancel,
        handle,
    }
}

impl Robot {
    fn topic(&self, suffix: &str) -> String {
        format!("odbot/{}/{suffix}", self.id)
    }

    async fn next_input(&mut self, within: Duration) -> Option<RemoteInput> {
        timeout(within, self.inputs.recv()).await.ok().flatten()
    }

    /// The next input that is not a link change.
    async fn next_command(&mut self, within: Duration) -> Option<Command> {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if let RemoteInput::Command(c) = self.next_input(left).await? {
                return Some(c);
            }
        }
    }
}

/// Broker, operator subscribed to the robot's outputs, robot connected and subscribed (its
/// retained `online` has reached the operator, and it published it after subscribing).
async fn setup(id: &str, inputs_capacity: usize) -> (u16, Operator, Robot) {
    let port = start_broker().await;
    let mut op = Operator::connect(port, &format!("operator-{id}")).await;
    op.subscribe(&format!("odbot/{id}/+")).await;
    let mut robot = start_robot(settings(id, port), inputs_capacity);
    assert_eq!(
        robot.next_input(Duration::from_secs(5)).await,
        Some(RemoteInput::LinkUp)
    );
    assert!(
        op.wait_status("online", Duration::from_secs(5))
            .await
            .is_some(),
        "online status"
    );
    (port, op, robot)
}

const T: Duration = Duration::from_secs(3);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_is_online_retained_and_offline_after_a_clean_exit() {
    let (port, _op, robot) = setup("status", 8).await;

    // A late operator still learns the robot is online: the status is retained.
    let mut late = Operator::connect(port, "late").await;
    late.subscribe("odbot/status/status").await;
    assert_eq!(
        late.wait_status("online", T).await,
        Some(true),
        "retained online"
    );

    robot.cancel.cancel();
    let result = timeout(T, robot.handle).await.expect("exits promptly");
    assert!(matches!(result, Ok(Ok(()))), "{result:?}");
    assert!(
        late.wait_status("offline", T).await.is_some(),
        "offline on exit"
    );

    let mut later = Operator::connect(port, "later").await;
    later.subscribe("odbot/status/status").await;
    assert_eq!(
        later.wait_status("offline", T).await,
        Some(true),
        "offline is retained"
    );
}

/// The robot template's transport: the robot's own mosquitto over a Unix socket (the systemd
/// unit gives the daemon no network). Status, commands and the clean `offline` as over TCP.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_link_works_over_a_unix_socket_to_mosquitto() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mqtt-socket");
    std::fs::create_dir_all(&dir).expect("socket dir");
    let socket = dir.join("broker.sock");
    let Some(broker) = support::Mosquitto::start_with_socket(&socket).await else {
        eprintln!(
            "SKIPPED: no mosquitto binary on PATH or in /usr/sbin (apt-get install mosquitto)"
        );
        return;
    };
    let mut op = Operator::connect(broker.port, "operator-unix").await;
    op.subscribe("odbot/unix/+").await;
    let mut s = settings("unix", 0);
    s.host = String::new();
    s.socket_path = Some(socket.clone());
    let mut robot = start_robot(s, 8);
    assert_eq!(
        robot.next_input(Duration::from_secs(5)).await,
        Some(RemoteInput::LinkUp),
        "connected over {}",
        socket.display()
    );
    assert!(op.wait_status("online", T).await.is_some(), "online status");
    op.publish("odbot/unix/cmd/mode", "hold").await;
    assert_eq!(
        robot.next_command(T).await,
        Some(Command::SetMode(Mode::Hold)),
        "a command over the socket"
    );
    robot.cancel.cancel();
    let result = timeout(T, robot.handle).await.expect("exits promptly");
    assert!(matches!(result, Ok(Ok(()))), "{result:?}");
    assert!(
        op.wait_status("offline", T).await.is_some(),
        "offline on exit"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_last_will_reports_offline_when_the_task_is_aborted() {
    let (port, mut op, robot) = setup("will", 8).await;
    robot.handle.abort();
    assert!(
        op.wait_status("offline", Duration::from_secs(5))
            .await
            .is_some(),
        "last will published"
    );
    let mut later = Operator::connect(port, "later").await;
    later.subscribe("odbot/will/status").await;
    assert_eq!(later.wait_status("offline", T).await, Some(true));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn valid_commands_of_every_kind_arrive_decoded() {
    let (_port, op, mut robot) = setup("cmds", 16).await;
    let frame = LocalFrame::new(ORIGIN);
    let wp = frame.to_latlon(Enu::new(3.0, 4.0));
    let cases: Vec<(&str, String, Command)> = vec![
        (
            "cmd/drive",
            r#"{"speed_mps":0.8,"steer_deg":-12.5,"ttl_ms":300}"#.into(),
            Command::Drive {
                speed_mps: 0.8,
                steer_deg: -12.5,
                ttl_ms: Some(300),
                seq: None,
            },
        ),
        (
            "cmd/drive",
            r#"{"speed_mps":9,"steer_deg":40}"#.into(),
            Command::Drive {
                speed_mps: 2.0,
                steer_deg: 30.0,
                ttl_ms: Some(500),
                seq: None,
            },
        ),
        ("cmd/mode", "manual".into(), Command::SetMode(Mode::Manual)),
        ("cmd/mode", r#""auto""#.into(), Command::SetMode(Mode::Auto)),
        ("cmd/estop", "engage".into(), Command::EstopEngage),
        ("cmd/estop", "release".into(), Command::EstopRelease),
        ("cmd/heartbeat", "".into(), Command::Heartbeat),
        (
            "cmd/drive",
            r#"{"speed_mps":0.5,"steer_deg":0,"seq":17}"#.into(),
            Command::Drive {
                speed_mps: 0.5,
                steer_deg: 0.0,
                ttl_ms: Some(500),
                seq: Some(17),
            },
        ),
        (
            "cmd/waypoints",
            format!(r#"[{{"lat":{},"lon":{}}}]"#, wp.lat_deg, wp.lon_deg),
            Command::Waypoints(vec![Enu::new(3.0, 4.0)]),
        ),
    ];
    for (topic, payload, want) in cases {
        op.publish(&robot.topic(topic), payload.clone()).await;
        let got = robot.next_command(T).await;
        match (&got, &want) {
            (Some(Command::Waypoints(g)), Command::Waypoints(w)) => {
                assert_eq!(g.len(), w.len());
                assert!(g[0].distance_m(w[0]) < 1e-6, "{g:?}");
            }
            _ => assert_eq!(got.as_ref(), Some(&want), "{topic} {payload}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_commands_are_rejected_on_events_and_never_reach_the_daemon() {
    let (_port, mut op, mut robot) = setup("bad", 16).await;
    let too_many = format!("[{}]", [r#"{"lat":52,"lon":13}"#; 11].join(","));
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "cmd/drive",
            br#"{"speed_mps":1,"steer_deg":"#.to_vec(),
            "malformed JSON",
        ),
        (
            "cmd/drive",
            br#"{"speed_mps":"fast","steer_deg":0}"#.to_vec(),
            "expected a number",
        ),
        (
            "cmd/drive",
            br#"{"speed_mps":NaN,"steer_deg":0}"#.to_vec(),
            "malformed JSON",
        ),
        (
            "cmd/drive",
            br#"{"speed_mps":1e6,"steer_deg":0}"#.to_vec(),
            "out of range",
        ),
        (
            "cmd/drive",
            br#"{"speed_mps":1,"steer_deg":1e300}"#.to_vec(),
            "out of range",
        ),
        ("cmd/reboot", b"now".to_vec(), "unknown command topic"),
        ("cmd/mode", b"fly".to_vec(), "unknown mode"),
        ("cmd/estop", b"\xff\xfe".to_vec(), "not UTF-8"),
        ("cmd/waypoints", too_many.into_bytes(), "at most 10"),
        (
            "cmd/waypoints",
            br#"[{"lat":95,"lon":13}]"#.to_vec(),
            "not a valid position",
        ),
    ];
    for (topic, payload, reason) in cases {
        op.publish(&robot.topic(topic), payload).await;
        let ev = op.next_json("/events", T).await.expect("rejection event");
        assert_eq!(ev["kind"], "command_rejected", "{ev}");
        let detail = ev["detail"].as_str().unwrap_or_default();
        assert!(detail.starts_with(topic), "names the topic: {detail}");
        assert!(detail.contains(reason), "{topic}: {detail}");
        assert!(ev["t_ms"].as_u64().unwrap_or(0) > 1_600_000_000_000);
    }
    // Nothing reached the daemon, and the link still serves a valid command.
    assert!(
        robot.inputs.try_recv().is_err(),
        "no input from a bad command"
    );
    op.publish(&robot.topic("cmd/estop"), "engage").await;
    assert_eq!(robot.next_command(T).await, Some(Command::EstopEngage));
}

fn snapshot(t_ms: u64) -> Telemetry {
    let mut t = Telemetry::unknown(t_ms, Mode::Auto);
    t.lat = Some(52.0);
    t.lon = Some(13.0 + t_ms as f64 * 1e-9);
    t.speed_mps = Some(1.0);
    t.steer_deg = Some(0.0);
    t.presence = Some(0.2);
    t
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn telemetry_route_and_events_are_published() {
    let (_port, mut op, robot) = setup("telem", 8).await;
    // No snapshot yet: nothing is published.
    assert!(op
        .next_on("/telemetry", Duration::from_millis(300))
        .await
        .is_none());

    robot.telemetry.send_replace(Some(snapshot(1_000)));
    let start = Instant::now();
    let mut seqs = Vec::new();
    let mut first = None;
    while start.elapsed() < Duration::from_secs(2) {
        if let Some(v) = op.next_json("/telemetry", Duration::from_millis(500)).await {
            seqs.push(v["seq"].as_u64().unwrap_or(0));
            first.get_or_insert(v);
        }
        // The daemon moves on: new positions feed the route.
        let t = 1_000 + start.elapsed().as_millis() as u64;
        robot.telemetry.send_replace(Some(snapshot(t * 100_000)));
    }
    let rate_hz = seqs.len() as f64 / 2.0;
    eprintln!(
        "telemetry: {} messages in 2 s at 20 Hz configured",
        seqs.len()
    );
    assert!((14.0..=26.0).contains(&rate_hz), "{rate_hz} Hz");
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    let v = first.unwrap_or_default();
    for f in support::TELEMETRY_FIELDS {
        assert!(v.get(f).is_some(), "telemetry lacks {f}: {v}");
    }
    assert_eq!(v["mode"], "auto");
    assert_eq!(v["fix_quality"], Value::Null);

    let route = op
        .next_json("/route", Duration::from_secs(2))
        .await
        .expect("route within its period");
    let points = route["points"].as_array().cloned().unwrap_or_default();
    assert!(points.len() >= 2, "{route}");
    assert_eq!(points[0][0], 52.0);

    let e = Event {
        t_ms: 42,
        kind: EventKind::AvoidanceStart,
        detail: "presence 0.61".into(),
    };
    let _ = robot.events.send(e);
    let v = op.next_json("/events", T).await.expect("event");
    assert_eq!(v["kind"], "avoidance_start");
    assert_eq!(v["t_ms"], 42);
    assert_eq!(v["detail"], "presence 0.61");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn link_loss_is_reported_and_reconnected_with_backoff_without_stale_telemetry() {
    let broker = start_broker().await;
    let relay = Relay::start(broker).await;
    let mut op = Operator::connect(broker, "operator-loss").await;
    op.subscribe("odbot/loss/+").await;

    // Broker unreachable at start: the link retries with backoff, no tight loop.
    relay.refuse.store(true, Ordering::SeqCst);
    let mut robot = start_robot(settings("loss", relay.port), 8);
    robot.telemetry.send_replace(Some(snapshot(1)));
    tokio::time::sleep(Duration::from_secs(2)).await;
    let attempts = relay.accepted.load(Ordering::SeqCst);
    eprintln!("connect attempts in 2 s with backoff 50..400 ms: {attempts}");
    // 50 + 100 + 200 + 400 + 400 + ... ms: about 7 attempts in 2 s.
    assert!((3..=12).contains(&attempts), "{attempts} attempts");
    assert!(
        robot.inputs.try_recv().is_err(),
        "no LinkUp while unreachable"
    );

    relay.refuse.store(false, Ordering::SeqCst);
    assert_eq!(robot.next_input(T).await, Some(RemoteInput::LinkUp));
    assert!(op.wait_status("online", T).await.is_some());

    // Cut the link for a second: LinkDown, no telemetry queued meanwhile, LinkUp again.
    relay.refuse.store(true, Ordering::SeqCst);
    relay.cut();
    let cut_at = Instant::now();
    assert_eq!(
        robot.next_input(Duration::from_secs(5)).await,
        Some(RemoteInput::LinkDown)
    );
    let detected = cut_at.elapsed();
    eprintln!("link loss detected after {detected:?}");
    tokio::time::sleep(Duration::from_secs(1)).await;
    while op.rx.try_recv().is_ok() {}
    relay.refuse.store(false, Ordering::SeqCst);
    let back_at = Instant::now();
    assert_eq!(robot.next_input(T).await, Some(RemoteInput::LinkUp));
    eprintln!(
        "reconnected {:?} after the relay accepted again",
        back_at.elapsed()
    );
    // After the reconnect the first telemetry messages come at the configured rate, not as
    // a burst of what would have been queued during the outage.
    let mut count = 0;
    let window = Instant::now();
    while window.elapsed() < Duration::from_millis(500) {
        if op
            .next_on("/telemetry", Duration::from_millis(100))
            .await
            .is_some()
        {
            count += 1;
        }
    }
    eprintln!("telemetry in the first 500 ms after reconnecting: {count}");
    assert!((5..=14).contains(&count), "{count} messages: a backlog?");

    // A command after the reconnect is delivered: the subscription was renewed.
    op.publish("odbot/loss/cmd/mode", "hold").await;
    assert_eq!(
        robot.next_command(T).await,
        Some(Command::SetMode(Mode::Hold))
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_commands_stays_bounded_and_an_estop_still_gets_through() {
    const CAPACITY: usize = 32;
    const FLOOD: usize = 10_000;
    let (port, mut op, robot) = setup("flood", CAPACITY).await;
    let Robot {
        mut inputs,
        cancel,
        handle,
        ..
    } = robot;

    // The daemon drains at a 20 Hz control tick, as the control loop would.
    let (seen_tx, mut seen_rx) = mpsc::unbounded_channel();
    let drain = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        let (mut delivered, mut max_len) = (0usize, 0usize);
        let mut max_late = Duration::ZERO;
        loop {
            let scheduled = tick.tick().await;
            // How late this control tick runs: the link shares the runtime with it.
            max_late = max_late.max(scheduled.elapsed());
            max_len = max_len.max(inputs.len());
            loop {
                match inputs.try_recv() {
                    Ok(RemoteInput::Command(Command::EstopEngage)) => {
                        let _ = seen_tx.send(Instant::now());
                    }
                    Ok(_) => delivered += 1,
                    Err(mpsc::error::TryRecvError::Empty) => break,
                    Err(mpsc::error::TryRecvError::Disconnected) => {
                        return (delivered, max_len, max_late)
                    }
                }
            }
        }
    });

    let flooder = Operator::connect(port, "flooder").await;
    let start = Instant::now();
    for i in 0..FLOOD {
        let payload = format!(
            r#"{{"speed_mps":{},"steer_deg":0}}"#,
            (i % 10) as f64 / 10.0
        );
        flooder.publish("odbot/flood/cmd/drive", payload).await;
    }
    let published = start.elapsed();
    // An e-stop from another operator right behind the flood.
    let estop_op = Operator::connect(port, "estop").await;
    let estop_at = Instant::now();
    estop_op.publish("odbot/flood/cmd/estop", "engage").await;
    let seen = timeout(Duration::from_secs(10), seen_rx.recv())
        .await
        .ok()
        .flatten()
        .expect("e-stop delivered after the flood");
    let estop_latency = seen.saturating_duration_since(estop_at);

    // Rejections are reported, but rate-limited: a burst, then summaries.
    let mut rejected_events = 0usize;
    let mut summarised = 0u64;
    while let Some(v) = op.next_json("/events", Duration::from_millis(1500)).await {
        if v["kind"] == "command_rejected" {
            rejected_events += 1;
            let d = v["detail"].as_str().unwrap_or_default();
            if let Some((n, _)) = d.split_once(" more commands rejected") {
                summarised += n.parse::<u64>().unwrap_or(0);
            }
            assert!(d.contains("controller busy"), "{d}");
        }
    }
    let total = start.elapsed();

    cancel.cancel();
    let result = timeout(T, handle).await.expect("link exits");
    assert!(matches!(result, Ok(Ok(()))), "{result:?}");
    let (delivered, max_len, max_late) = drain.await.expect("drain task");
    eprintln!(
        "flood: {FLOOD} drive commands published in {published:?}; delivered {delivered}, \
         inputs queue at most {max_len}/{CAPACITY}; {rejected_events} command_rejected events \
         ({summarised} rejections summed up); e-stop after the flood delivered in \
         {estop_latency:?}; control tick at most {max_late:?} late; whole test {total:?}"
    );
    assert!(
        max_late < Duration::from_millis(50),
        "the 20 Hz tick slipped by {max_late:?}"
    );
    assert!(max_len <= CAPACITY);
    assert!(
        delivered >= CAPACITY,
        "commands still got through: {delivered}"
    );
    assert!(delivered < FLOOD, "the queue did not grow: {delivered}");
    assert!(rejected_events >= 1);
    // 20 reported one by one per second plus one summary per housekeeping tick (5 per s).
    let bound = 20.0 + 25.0 * total.as_secs_f64();
    assert!(
        (rejected_events as f64) <= bound && rejected_events < FLOOD / 10,
        "rejections are rate-limited: {rejected_events} events in {total:?}"
    );
    assert!(summarised > 0, "the suppressed rejections are summed up");
    assert!(estop_latency < Duration::from_secs(2), "{estop_latency:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_gone_quiet_is_noticed_by_the_keep_alive() {
    let broker = start_broker().await;
    let relay = Relay::start(broker).await;
    let mut s = settings("quiet", relay.port);
    s.keep_alive_s = 1;
    let mut robot = start_robot(s, 8);
    assert_eq!(robot.next_input(T).await, Some(RemoteInput::LinkUp));
    relay.freeze();
    let frozen_at = Instant::now();
    assert_eq!(
        robot.next_input(Duration::from_secs(5)).await,
        Some(RemoteInput::LinkDown),
        "a silent link is detected"
    );
    let detected = frozen_at.elapsed();
    eprintln!("silent link detected after {detected:?} with keep_alive_s = 1");
    assert!(detected <= Duration::from_millis(3500), "{detected:?}");
    relay.cut();
    assert_eq!(robot.next_input(T).await, Some(RemoteInput::LinkUp));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_link_ends_cleanly_when_the_daemon_drops_its_inputs() {
    let (_port, mut op, robot) = setup("gone", 8).await;
    drop(robot.inputs);
    let result = timeout(T, robot.handle).await.expect("the link notices");
    assert!(
        matches!(result, Ok(Err(RemoteError::InputsClosed))),
        "{result:?}"
    );
    assert!(
        op.wait_status("offline", T).await.is_some(),
        "offline published"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_input_queue_rejects_commands_but_holds_the_estop_until_there_is_room() {
    let (_port, mut op, mut robot) = setup("busy", 2).await;
    let drive = r#"{"speed_mps":0.5,"steer_deg":0}"#;
    for _ in 0..3 {
        op.publish(&robot.topic("cmd/drive"), drive).await;
    }
    let ev = op.next_json("/events", T).await.expect("busy rejection");
    assert!(
        ev["detail"]
            .as_str()
            .unwrap_or_default()
            .contains("controller busy: 2 commands already waiting"),
        "{ev}"
    );
    op.publish(&robot.topic("cmd/estop"), "engage").await;
    op.publish(&robot.topic("cmd/mode"), "auto").await;
    let ev = op
        .next_json("/events", T)
        .await
        .expect("rejection while the e-stop waits");
    assert!(
        ev["detail"]
            .as_str()
            .unwrap_or_default()
            .starts_with("cmd/mode: controller busy: e-stop"),
        "{ev}"
    );
    // The control loop drains: the two queued drives, then the e-stop, and nothing else.
    let mut got = Vec::new();
    while let Some(c) = robot.next_command(Duration::from_millis(500)).await {
        got.push(c);
    }
    let want_drive = Command::Drive {
        speed_mps: 0.5,
        steer_deg: 0.0,
        ttl_ms: Some(500),
        seq: None,
    };
    assert_eq!(
        got,
        vec![want_drive.clone(), want_drive, Command::EstopEngage]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retained_commands_left_on_the_broker_are_refused_and_never_reach_the_daemon() {
    let port = start_broker().await;
    let id = "retained-link";
    let mut op = Operator::connect(port, &format!("operator-{id}")).await;
    // An earlier session left an e-stop release and a mode change retained on the broker.
    // The operator's own subscription sees them come back: the broker stored them.
    op.subscribe(&format!("odbot/{id}/cmd/+")).await;
    let left = [("cmd/estop", "release"), ("cmd/mode", "auto")];
    for (suffix, payload) in left {
        op.client
            .publish(
                format!("odbot/{id}/{suffix}"),
                rumqttc::QoS::AtLeastOnce,
                true,
                payload,
            )
            .await
            .expect("publish queued");
        assert!(op.next_on(suffix, T).await.is_some(), "{suffix} stored");
    }
    op.subscribe(&format!("odbot/{id}/+")).await;
    let mut robot = start_robot(settings(id, port), 16);
    assert_eq!(robot.next_input(T).await, Some(RemoteInput::LinkUp));
    // Both are answered with command_rejected, saying why.
    let mut details = Vec::new();
    let deadline = Instant::now() + T;
    while details.len() < 2 {
        let left = deadline.saturating_duration_since(Instant::now());
        let Some(v) = op.next_json("/events", left).await else {
            break;
        };
        if v["kind"] == "command_rejected" {
            details.push(v["detail"].as_str().unwrap_or_default().to_string());
        }
    }
    details.sort();
    assert_eq!(details.len(), 2, "{details:?}");
    assert!(details[0].starts_with("cmd/estop: retained"), "{details:?}");
    assert!(details[1].starts_with("cmd/mode: retained"), "{details:?}");
    // Nothing reached the daemon; a live command right after still does.
    op.publish(&robot.topic("cmd/estop"), "engage").await;
    assert_eq!(robot.next_command(T).await, Some(Command::EstopEngage));
    // Clear them (a broker shared between runs would keep them).
    for (suffix, _) in left {
        op.client
            .publish(
                format!("odbot/{id}/{suffix}"),
                rumqttc::QoS::AtLeastOnce,
                true,
                Vec::new(),
            )
            .await
            .expect("publish queued");
    }
    robot.cancel.cancel();
}
