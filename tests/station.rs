//! `odbot station` end to end in a real browser: the test broker (`support::broker`) in this
//! process, the simulated daemon (`odbot run`, the built-in Table 6 simulation with MQTT and
//! the camera topic on) and `odbot station` as child processes, and Debian's headless
//! Chromium driven through chromedriver (`support::webdriver`, plain WebDriver over HTTP).
//!
//! What it checks, as an operator would see it: the thumbnail updates, the robot moves on the
//! map, the e-stop button stops the robot within 300 ms (the daemon's own telemetry says
//! `estop` and speed 0), waypoints clicked on the map reach the robot, a held arrow key
//! drives it in manual mode (with the page's heartbeat), a second tab shows the same state,
//! and a broker restart or the robot's stop (SIGTERM) shows "offline" and then recovers. A
//! second test, without a browser, puts the camera topic on a slow link.
//!
//! Without chromium and chromium-driver installed: in CI (`CI` set) the test fails saying
//! what to install, so a CI machine that lost the packages cannot pass silently; on a
//! developer's machine it prints a loud notice and passes, so a fresh checkout's
//! `cargo test` stays green (docs/station.md, "The browser test").

#![cfg(feature = "station")]

mod support;

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use support::broker::{Broker, Limits};
use support::webdriver::{self, Driver, Session};
use support::{free_port, OpMsg, Operator};

const ROBOT: &str = "station-test";

/// True when the browser test can run; otherwise fails in CI or says loudly why it is
/// skipped.
fn browser_or_skip() -> bool {
    if webdriver::available() {
        return true;
    }
    let msg = format!(
        "{} or {} missing: install Debian's `chromium` and `chromium-driver` (apt-get install chromium chromium-driver)",
        webdriver::chromium(),
        webdriver::chromedriver()
    );
    if std::env::var_os("CI").is_some() {
        panic!("CI: the station's browser test cannot run: {msg}");
    }
    // Straight to stderr, not `eprintln!`: the test harness captures that for a passing test,
    // and this notice must be seen.
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "\n**********\n*** SKIPPED tests/station.rs: {msg}\n**********\n"
    );
    false
}

fn epoch_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("odbot-station-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// A child process killed on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// One test at a time: each measures timing, and the machine has two cores.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// `odbot run`: the built-in simulation (Table 6), MQTT to the test broker, thumbnails on,
/// then the `extra` sets.
fn spawn_daemon(port: u16, log: &std::path::Path, extra: &[&str]) -> Proc {
    let sets = [
        format!("robot.id={ROBOT}"),
        "mqtt.enabled=true".into(),
        "mqtt.host=127.0.0.1".into(),
        format!("mqtt.port={port}"),
        "mqtt.telemetry_hz=20".into(),
        "mqtt.route_period_s=1".into(),
        "mqtt.reconnect_min_ms=100".into(),
        "mqtt.reconnect_max_ms=400".into(),
        "mqtt.camera_enabled=true".into(),
        "mission.exit_on_complete=false".into(),
        "log.summary_period_s=0".into(),
        // Other builds on the machine may starve perception; this test is about the station.
        "failsafe.perception_deadline_ms=1000".into(),
        "failsafe.frame_timeout_ms=1000".into(),
    ];
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_odbot"));
    cmd.arg("run");
    for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
        cmd.args(["--set", s]);
    }
    let log = std::fs::File::create(log).expect("daemon log");
    Proc(
        cmd.stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start odbot run"),
    )
}

fn spawn_station(broker: u16, listen: u16, log: &std::path::Path) -> Proc {
    let log = std::fs::File::create(log).expect("station log");
    Proc(
        Command::new(env!("CARGO_BIN_EXE_odbot"))
            .args([
                "station",
                "--broker",
                &format!("127.0.0.1:{broker}"),
                "--robot",
                ROBOT,
                "--listen",
                &format!("127.0.0.1:{listen}"),
            ])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start odbot station"),
    )
}

/// The robot's telemetry as the operator's client received it, drained from `op`.
fn telemetry(op: &mut Operator) -> Vec<Value> {
    let mut out = Vec::new();
    while let Ok(m) = op.rx.try_recv() {
        if let OpMsg::Publish { topic, payload, .. } = m {
            if topic.ends_with("/telemetry") {
                if let Ok(v) = serde_json::from_slice(&payload) {
                    out.push(v);
                }
            }
        }
    }
    out
}

/// Everything up and the page open. Fields drop in order: the session first (chromedriver
/// then quits its Chromium), chromedriver after it.
struct Rig {
    page: Session,
    _driver: Driver,
    _station: Proc,
    /// `None` only while the test has stopped the robot.
    daemon: Option<Proc>,
    broker: Option<Broker>,
    broker_port: u16,
    url: String,
    dir: PathBuf,
}

fn rig(name: &str, width: u32, height: u32) -> Rig {
    let dir = scratch(name);
    let broker = Broker::start_on(0, Limits::default()).expect("test broker");
    let broker_port = broker.port();
    let daemon = spawn_daemon(broker_port, &dir.join("daemon.log"), &[]);
    let http = free_port();
    let station = spawn_station(broker_port, http, &dir.join("station.log"));
    let driver = Driver::start(free_port(), &dir.join("chromedriver.log"));
    let page = driver.session(&dir.join("profile"), width, height);
    let url = format!("http://127.0.0.1:{http}/");
    // The station may still be binding its port: retry the first load.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        page.navigate(&url);
        if page.eval("return document.getElementById('estop') !== null") == true {
            break;
        }
        assert!(Instant::now() < deadline, "the station's page did not load");
        std::thread::sleep(Duration::from_millis(100));
    }
    Rig {
        broker: Some(broker),
        broker_port,
        daemon: Some(daemon),
        _station: station,
        _driver: driver,
        page,
        url,
        dir,
    }
}

const FRAME: &str = "const i = document.getElementById('cam'); \
    return i.naturalWidth === 160 ? Number(i.dataset.frame) : -1;";
/// Where the robot is drawn on the map, in local metres east and north: the marker's own
/// transform in the map's coordinates, so it is what the operator sees.
const ROBOT_XY: &str = "const r = document.querySelector('svg#map g#robot'); \
    const m = r && r.style.display !== 'none' ? r.getCTM() : null; \
    return m && (m.e !== 0 || m.f !== 0) ? [m.e, -m.f] : null;";
const MODE: &str = "return document.getElementById('mode').textContent;";

#[test]
fn the_station_shows_the_robot_and_its_estop_stops_it_within_300_ms() {
    if !browser_or_skip() {
        return;
    }
    let _one_at_a_time = serial();
    let started = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let mut r = rig("main", 1280, 900);
    let page = &r.page;
    let mut op = rt.block_on(async {
        let mut op = Operator::connect(r.broker_port, "station-test-operator").await;
        op.subscribe(&format!("odbot/{ROBOT}/telemetry")).await;
        op
    });

    // The thumbnail updates: two different frames decoded at 160x120.
    let first = page.wait_for(
        "a thumbnail",
        &format!("const f = (() => {{ {FRAME} }})(); return f > 0 ? f : null;"),
        Duration::from_secs(15),
    );
    let first = first.as_i64().unwrap_or(0);
    page.wait_for(
        "a newer thumbnail",
        &format!("const f = (() => {{ {FRAME} }})(); return f > {first};"),
        Duration::from_secs(5),
    );
    let overlay = page.eval("return document.getElementById('camtext').textContent;");
    assert!(
        overlay
            .as_str()
            .is_some_and(|t| t.contains("presence") && t.contains("0.55")),
        "presence and threshold over the thumbnail: {overlay}"
    );

    // The robot moves on the map (Table 6 drives east at about 1 m/s).
    let xy = |v: Value| -> (f64, f64) {
        (
            v[0].as_f64().unwrap_or(f64::NAN),
            v[1].as_f64().unwrap_or(f64::NAN),
        )
    };
    let (x0, y0) = xy(page.wait_for("the robot on the map", ROBOT_XY, Duration::from_secs(5)));
    page.wait_for(
        "the robot moving 1 m on the map",
        &format!("const p = (() => {{ {ROBOT_XY} }})(); return p && Math.hypot(p[0] - {x0}, p[1] - {y0}) > 1.0;"),
        Duration::from_secs(5),
    );
    assert_eq!(page.eval(MODE), "auto");
    let trace = page.eval("return Number(document.getElementById('trace').dataset.points);");
    assert!(trace.as_u64().unwrap_or(0) > 5, "a presence trace: {trace}");

    // E-stop: the click to the daemon's telemetry saying estop and speed 0, on its own clock
    // (the same machine's), measured from before the click request.
    telemetry(&mut op);
    let clicked_ms = epoch_ms();
    page.click("#estop");
    let deadline = Instant::now() + Duration::from_secs(3);
    let stopped_ms = loop {
        std::thread::sleep(Duration::from_millis(20));
        let hit = telemetry(&mut op)
            .into_iter()
            .find(|t| t["mode"] == "estop" && t["speed_mps"].as_f64() == Some(0.0));
        if let Some(t) = hit {
            break t["t_ms"].as_u64().unwrap_or(u64::MAX);
        }
        assert!(
            Instant::now() < deadline,
            "no estop in the telemetry within 3 s of the click"
        );
    };
    // From the browser's click event (the page stamps it), and, as an upper bound, from
    // before the WebDriver click request (which includes chromedriver's own work).
    let event_ms = page
        .eval("return Number(document.body.dataset.estopAt);")
        .as_u64()
        .unwrap_or(0);
    assert!(event_ms >= clicked_ms, "the page stamped the click");
    let latency_ms = stopped_ms.saturating_sub(event_ms);
    eprintln!(
        "e-stop: click event -> telemetry estop, speed 0: {latency_ms} ms ({} ms from the WebDriver request)",
        stopped_ms.saturating_sub(clicked_ms)
    );
    assert!(latency_ms <= 300, "e-stop took {latency_ms} ms");
    page.wait_for(
        "the page showing estop",
        "return document.getElementById('mode').textContent === 'estop';",
        Duration::from_secs(2),
    );

    // A malformed command (as a broken or hostile page would send) is refused with the
    // reason, and the station carries on.
    let refused = page.eval(
        "return fetch('/cmd', {method: 'POST', body: '{\"cmd\":\"selfdestruct\"}'}) \
         .then(async r => r.status + ' ' + await r.text());",
    );
    assert!(
        refused
            .as_str()
            .is_some_and(|r| r.starts_with("400 ") && r.contains("not a station command")),
        "{refused}"
    );

    // Release (the robot then holds), and two waypoints clicked on the map and uploaded.
    page.click("#release");
    page.wait_for(
        "hold after the release",
        "return document.getElementById('mode').textContent === 'hold';",
        Duration::from_secs(3),
    );
    page.click_at("#map", 60, -40);
    page.click_at("#map", 120, -40);
    assert_eq!(
        page.eval("return Number(document.getElementById('npending').textContent);"),
        2
    );
    page.click("#upload");
    page.wait_for(
        "the uploaded mission on the map",
        "return document.querySelectorAll('#mission circle').length === 2;",
        Duration::from_secs(3),
    );
    let status = page.eval("return document.getElementById('cmdstatus').textContent;");
    assert_eq!(status, "waypoints: sent", "the station took the upload");
    let rejected = page.eval(
        "return [...document.querySelectorAll('#events li')].some(l => l.textContent.startsWith('command_rejected'));",
    );
    assert_eq!(rejected, false, "the robot took the waypoints");

    // Manual driving: the up arrow held for 0.8 s drives the robot; released, it stops, and
    // the page's heartbeat keeps it in manual mode (1.5 s without one holds it).
    page.click("#manual");
    page.wait_for(
        "manual mode",
        "return document.getElementById('mode').textContent === 'manual';",
        Duration::from_secs(3),
    );
    telemetry(&mut op);
    page.hold_key("\u{E013}", 800);
    let driving = telemetry(&mut op);
    assert!(
        driving
            .iter()
            .any(|t| t["mode"] == "manual" && t["speed_mps"].as_f64().is_some_and(|v| v > 0.1)),
        "the robot drove while the key was held"
    );
    std::thread::sleep(Duration::from_millis(2500));
    let after = telemetry(&mut op);
    let last = after.last().cloned().unwrap_or_default();
    assert_eq!(
        last["mode"], "manual",
        "still manual 2.5 s later: the heartbeat"
    );
    assert_eq!(
        last["speed_mps"].as_f64(),
        Some(0.0),
        "stopped after the key went up"
    );
    page.click("#hold");
    page.wait_for(
        "hold",
        "return document.getElementById('mode').textContent === 'hold';",
        Duration::from_secs(3),
    );

    // A second tab sees the same state at once: mode, mission, trace and thumbnail.
    let first_tab = page.window_handles().into_iter().next().expect("a tab");
    page.new_tab();
    page.navigate(&r.url);
    page.wait_for(
        "the second tab showing the same state",
        "return document.getElementById('mode').textContent === 'hold' \
         && document.querySelectorAll('#mission circle').length === 2 \
         && Number(document.getElementById('trace').dataset.points) > 5 \
         && document.getElementById('cam').naturalWidth === 160;",
        Duration::from_secs(3),
    );

    // The broker goes away: the page says offline (and why), then recovers when it is back.
    let port = r.broker_port;
    drop(r.broker.take());
    let down = Instant::now();
    page.wait_for(
        "offline after the broker stopped",
        "return document.body.dataset.online === 'false';",
        Duration::from_secs(5),
    );
    let banner = page.eval("return document.getElementById('offline').textContent;");
    assert!(
        banner
            .as_str()
            .is_some_and(|b| b.contains("OFFLINE") && b.contains("broker")),
        "{banner}"
    );
    let stale =
        page.eval("return document.getElementById('telepanel').classList.contains('stale');");
    assert_eq!(stale, true, "telemetry greyed while offline");
    eprintln!(
        "offline shown {} ms after the broker stopped",
        down.elapsed().as_millis()
    );
    r.broker = Some(Broker::start_on(port, Limits::default()).expect("broker restarts"));
    let up = Instant::now();
    page.wait_for(
        "online again after the broker restarted",
        "return document.body.dataset.online === 'true' \
         && !document.getElementById('telepanel').classList.contains('stale');",
        Duration::from_secs(8),
    );
    eprintln!(
        "online again {} ms after the broker restarted",
        up.elapsed().as_millis()
    );
    // ... in the first tab too.
    page.switch_to(&first_tab);
    page.wait_for(
        "the first tab online too",
        "return document.body.dataset.online === 'true';",
        Duration::from_secs(3),
    );

    // The robot goes away (SIGTERM: it publishes `offline` before it exits): the page says so,
    // naming the robot, and a new daemon brings it back.
    let pid = r.daemon.as_ref().expect("the daemon runs").0.id();
    let term = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .expect("kill");
    assert!(term.success(), "SIGTERM to the daemon");
    let gone = Instant::now();
    page.wait_for(
        "offline after the robot stopped",
        "const b = document.getElementById('offline').textContent; \
         return document.body.dataset.online === 'false' && b.includes('robot');",
        Duration::from_secs(5),
    );
    eprintln!(
        "robot offline shown {} ms after SIGTERM",
        gone.elapsed().as_millis()
    );
    r.daemon = Some(spawn_daemon(
        r.broker_port,
        &r.dir.join("daemon-again.log"),
        &[],
    ));
    let back = Instant::now();
    page.wait_for(
        "online again after the robot restarted",
        "return document.body.dataset.online === 'true' \
         && !document.getElementById('telepanel').classList.contains('stale');",
        Duration::from_secs(20),
    );
    eprintln!(
        "online again {} ms after the robot restarted",
        back.elapsed().as_millis()
    );
    eprintln!("tests/station.rs: {:.1} s", started.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&r.dir);
}

/// Writes `docs/images/station.png`: the page during the Table 6 run as the obstacle comes
/// into view: the first thumbnail with a presence above 0.5 (the robot about to steer round
/// it), once it has loaded. `cargo test --test station -- --ignored screenshot`.
#[test]
#[ignore = "writes docs/images/station.png; run by hand"]
fn screenshot_of_the_table6_run() {
    if !browser_or_skip() {
        return;
    }
    let _one_at_a_time = serial();
    let r = rig("shot", 1280, 1000);
    r.page.wait_for(
        "the obstacle in the thumbnail",
        "return Number(document.getElementById('cam').dataset.presence) > 0.5;",
        Duration::from_secs(20),
    );
    let png = r.page.screenshot();
    assert!(png.starts_with(b"\x89PNG"), "a PNG");
    let out = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs/images/station.png");
    std::fs::write(&out, png).expect("write the screenshot");
    eprintln!("wrote {}", out.display());
    let _ = std::fs::remove_dir_all(&r.dir);
}

/// A TCP proxy to `127.0.0.1:upstream` that passes what its clients send at `bytes_per_s` (in
/// 100-byte steps) and what comes back at full speed: a slow uplink, as a radio gives the
/// robot. Runs until the test process ends.
fn slow_uplink(upstream: u16, bytes_per_s: u64) -> u16 {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("proxy bind");
    let port = listener.local_addr().expect("proxy addr").port();
    std::thread::spawn(move || {
        for client in listener.incoming().flatten() {
            let Ok(server) = std::net::TcpStream::connect(("127.0.0.1", upstream)) else {
                continue;
            };
            let (Ok(mut c_read), Ok(mut s_write)) = (client.try_clone(), server.try_clone()) else {
                continue;
            };
            let (mut s_read, mut c_write) = (server, client);
            std::thread::spawn(move || {
                let mut buf = [0u8; 100];
                let step = Duration::from_secs_f64(100.0 / bytes_per_s as f64);
                while let Ok(n) = c_read.read(&mut buf) {
                    if n == 0 || s_write.write_all(&buf[..n]).is_err() {
                        break;
                    }
                    std::thread::sleep(step);
                }
                let _ = s_write.shutdown(std::net::Shutdown::Both);
            });
            std::thread::spawn(move || {
                let _ = std::io::copy(&mut s_read, &mut c_write);
                let _ = c_write.shutdown(std::net::Shutdown::Both);
            });
        }
    });
    port
}

/// The camera topic on a link too slow for it: 3 kB/s up, where 2 thumbnails/s of about 2 kB
/// and telemetry at 2 Hz need about 5 kB/s. The robot must drop thumbnails (never queue
/// them), so the telemetry behind them stays fresh; and every thumbnail that arrives is a
/// whole one (header, frame number, presence, a 160x120 JPEG). Needs no browser.
#[test]
fn on_a_slow_link_thumbnails_are_dropped_and_telemetry_stays_fresh() {
    let _one_at_a_time = serial();
    let dir = scratch("slow");
    let broker = Broker::start_on(0, Limits::default()).expect("test broker");
    let proxy = slow_uplink(broker.port(), 3000);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let mut op = rt.block_on(async {
        let mut op = Operator::connect(broker.port(), "station-slow-operator").await;
        op.subscribe(&format!("odbot/{ROBOT}/#")).await;
        op
    });
    let log = dir.join("daemon.log");
    // The route (hundreds of bytes a second here) every minute only: this is about the camera.
    let daemon = spawn_daemon(
        proxy,
        &log,
        &["mqtt.telemetry_hz=2", "mqtt.route_period_s=60"],
    );
    let (mut lags_ms, mut thumbs) = (Vec::new(), Vec::new());
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
        while let Ok(m) = op.rx.try_recv() {
            let OpMsg::Publish { topic, payload, .. } = m else {
                continue;
            };
            if topic.ends_with("/telemetry") {
                let t: Value = serde_json::from_slice(&payload).expect("telemetry JSON");
                let sent = t["t_ms"].as_u64().expect("t_ms");
                lags_ms.push(epoch_ms().saturating_sub(sent));
            } else if topic.ends_with("/camera") {
                thumbs.push(
                    odbot::io::remote::camera::Thumbnail::from_payload(&payload)
                        .expect("a whole thumbnail"),
                );
            }
        }
    }
    // SIGTERM: the daemon logs the camera counters as its link stops.
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(daemon.0.id() as i32, libc::SIGTERM) };
    std::thread::sleep(Duration::from_millis(1500));
    drop(daemon);
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let counters = text
        .lines()
        .find(|l| l.contains("camera topic"))
        .unwrap_or_default()
        .to_string();
    let field = |name: &str| -> u64 {
        counters
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    eprintln!(
        "slow uplink: {} thumbnails arrived in 10 s; telemetry lag max {:?} ms over the last 5 s; {counters}",
        thumbs.len(),
        lags_ms[lags_ms.len() / 2..].iter().max()
    );
    assert!(field("dropped_link") > 0, "thumbnails dropped: {counters}");
    assert!(field("sent") > 0, "and some sent: {counters}");
    assert!(!thumbs.is_empty(), "thumbnails still arrive");
    assert!(
        thumbs.windows(2).all(|w| w[0].frame < w[1].frame),
        "in order"
    );
    for t in &thumbs {
        assert_eq!((t.width, t.height), (160, 120));
        assert!(t.presence.is_some_and(|p| (0.0..=1.0).contains(&p)));
        let img = image::load_from_memory(&t.jpeg).expect("a JPEG");
        assert_eq!(img.width(), 160);
    }
    // The link keeps up with telemetry: no backlog builds (queued thumbnails would add about
    // 0.7 s of lag per second, over 3.5 s by the second half). One thumbnail in flight (about
    // 2 kB, 0.7 s at 3 kB/s) plus the telemetry before it may delay a message by up to about
    // 1.8 s (seen once in CI at load 1.5), so the bound sits between the two.
    assert!(
        lags_ms.len() >= 15,
        "telemetry arrives: {} messages",
        lags_ms.len()
    );
    let late = lags_ms[lags_ms.len() / 2..]
        .iter()
        .max()
        .copied()
        .unwrap_or(u64::MAX);
    assert!(late < 2500, "telemetry {late} ms late in the second half");
    let _ = std::fs::remove_dir_all(&dir);
}
