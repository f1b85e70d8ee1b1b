//! The broker link: one async task (`run`) that keeps an MQTT connection to the operator's
//! broker, turns `odbot/<id>/cmd/...` messages into `RemoteInput`s for the daemon and
//! publishes what the daemon reports (`status`, `telemetry`, `route`, `events`). The daemon
//! owns the other ends of the channels in `RemoteLink`; decoding is `super::command`, the
//! payloads are `super::telemetry`.
//!
//! Two tokio tasks: the rumqttc event loop runs alone in a child task (so no `select!` ever
//! cancels it halfway through writing a packet) and hands connection changes and incoming
//! messages over a small bounded channel; `run` itself owns all state and never awaits
//! anything but its `select!`, so a slow daemon, a flood of commands or a dead broker cannot
//! stall it. Every queue is bounded; each one's doc comment says what happens when it is full.
//!
//! Behaviour (interfaces.md, "MQTT"): client id `odbot-<robot_id>`, last will `offline`
//! (retained, QoS 1) on `status`; after each connect `online` (retained) and a QoS 1
//! subscription to `cmd/#` (clean session: nothing queued at the broker while the robot was
//! away is ever delivered late); `telemetry` at `telemetry_hz` and `route` every
//! `route_period_s`, only while connected (dropped, never queued, while offline); `events` as
//! they come. A command the broker delivers with the retain flag (stored by an earlier session,
//! sent on subscribing) is refused with `command_rejected`, never obeyed. A rejected command publishes `command_rejected` and logs a warning with topic and
//! reason (both rate-limited during a flood: see `Throttle`). Reconnects back off exponentially
//! from `reconnect_min_ms` to `reconnect_max_ms`. On cancel it publishes `offline` and
//! disconnects; if it is dropped instead, the socket closes and the broker publishes the will.

use super::command::{decode, DecodeContext};
use super::telemetry::{
    event_json, LinkState, RouteMessage, RouteRecorder, Status, Telemetry, TelemetryMessage,
};
use crate::control::{Command, Event, EventKind};
use rumqttc::{
    AsyncClient, ClientError, ConnectionError, EventLoop, LastWill, MqttOptions, Outgoing, Packet,
    QoS,
};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::sync::{broadcast, mpsc, watch};
use tokio::time::{Instant, MissedTickBehavior};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

/// Where and how to connect, and how often to publish. The config layer fills it (and reads
/// the password from `mqtt.password_file`).
#[derive(Clone)]
pub struct MqttSettings {
    /// Topic prefix `odbot/<robot_id>/`, client id `odbot-<robot_id>`.
    pub robot_id: String,
    pub host: String,
    pub port: u16,
    /// A Unix-domain socket of the broker (e.g. the robot's own mosquitto): used in place of
    /// `host`:`port`, so the daemon needs no network at all (the systemd unit runs it with
    /// `PrivateNetwork=yes`).
    pub socket_path: Option<PathBuf>,
    pub username: Option<String>,
    pub password: Option<String>,
    /// Telemetry messages per second while connected.
    pub telemetry_hz: f64,
    /// Period of the `route` message.
    pub route_period_s: f64,
    /// MQTT keep-alive: a silent broker is noticed within about twice this.
    pub keep_alive_s: u64,
    /// First delay before a reconnect attempt; doubles per failure up to the max.
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// CA certificate (PEM) of the broker: connect with TLS. Needs the `mqtt-tls` feature.
    pub tls_ca_file: Option<PathBuf>,
    /// Largest MQTT packet accepted or sent. Larger incoming packets make rumqttc drop the
    /// connection, so keep it above the broker's own limit (the example mosquitto config has
    /// 256 kB); a 1000-point route is about 25 kB.
    pub max_packet_bytes: usize,
}

impl std::fmt::Debug for MqttSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the password: settings end up in logs.
        f.debug_struct("MqttSettings")
            .field("robot_id", &self.robot_id)
            .field("host", &self.host)
            .field("port", &self.port)
            .field("socket_path", &self.socket_path)
            .field("username", &self.username)
            .field("password", &self.password.as_ref().map(|_| "<redacted>"))
            .field("telemetry_hz", &self.telemetry_hz)
            .field("route_period_s", &self.route_period_s)
            .field("keep_alive_s", &self.keep_alive_s)
            .field("reconnect_min_ms", &self.reconnect_min_ms)
            .field("reconnect_max_ms", &self.reconnect_max_ms)
            .field("tls_ca_file", &self.tls_ca_file)
            .field("max_packet_bytes", &self.max_packet_bytes)
            .finish()
    }
}

impl MqttSettings {
    /// Settings with the documented defaults: telemetry 5 Hz, route every 10 s, keep-alive
    /// 5 s, reconnect 250 ms doubling to 10 s, packets up to 1 MiB, no credentials, no TLS.
    pub fn new(robot_id: impl Into<String>, host: impl Into<String>, port: u16) -> Self {
        Self {
            robot_id: robot_id.into(),
            host: host.into(),
            port,
            socket_path: None,
            username: None,
            password: None,
            telemetry_hz: 5.0,
            route_period_s: 10.0,
            keep_alive_s: 5,
            reconnect_min_ms: 250,
            reconnect_max_ms: 10_000,
            tls_ca_file: None,
            max_packet_bytes: 1 << 20,
        }
    }

    /// `odbot/<robot_id>/<suffix>`.
    pub fn topic(&self, suffix: &str) -> String {
        format!("odbot/{}/{suffix}", self.robot_id)
    }

    pub fn client_id(&self) -> String {
        format!("odbot-{}", self.robot_id)
    }

    /// Every problem at once, one per line.
    pub fn validate(&self) -> Result<(), RemoteError> {
        let mut problems = Vec::new();
        let id = &self.robot_id;
        if id.is_empty()
            || id
                .chars()
                .any(|c| matches!(c, '/' | '+' | '#') || c.is_control() || c.is_whitespace())
        {
            problems.push(format!(
                "robot id {id:?} must be non-empty, without '/', '+', '#', spaces or control characters (it is an MQTT topic level)"
            ));
        }
        match &self.socket_path {
            None if self.host.is_empty() => problems.push("mqtt host is empty".to_string()),
            None => {}
            Some(path) => {
                if let Some(problem) = socket_path_problem(path) {
                    problems.push(problem);
                }
                if self.tls_ca_file.is_some() {
                    problems.push(format!(
                        "socket {} with TLS: a Unix socket to a local broker is not encrypted; set one of the two",
                        path.display()
                    ));
                }
            }
        }
        if !(self.telemetry_hz.is_finite() && self.telemetry_hz > 0.0 && self.telemetry_hz <= 50.0)
        {
            problems.push(format!(
                "telemetry_hz = {} must be in (0, 50]",
                self.telemetry_hz
            ));
        }
        if !(self.route_period_s.is_finite() && self.route_period_s >= 0.1) {
            problems.push(format!(
                "route_period_s = {} must be at least 0.1",
                self.route_period_s
            ));
        }
        if self.keep_alive_s == 0 || self.keep_alive_s > 3600 {
            problems.push(format!(
                "keep_alive_s = {} must be in [1, 3600] (0 would turn link-loss detection off)",
                self.keep_alive_s
            ));
        }
        if self.reconnect_min_ms == 0 || self.reconnect_min_ms > self.reconnect_max_ms {
            problems.push(format!(
                "reconnect backoff {}..{} ms: the minimum must be at least 1 and at most the maximum",
                self.reconnect_min_ms, self.reconnect_max_ms
            ));
        }
        if self.max_packet_bytes < 4096 {
            problems.push(format!(
                "max_packet_bytes = {} must be at least 4096",
                self.max_packet_bytes
            ));
        }
        if self.password.is_some() && self.username.is_none() {
            problems.push("a password is set but no username".to_string());
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(RemoteError::Settings(problems.join("\n")))
        }
    }
}

/// Longest Unix socket path connect(2) takes on Linux (`sun_path` is 108 bytes with the NUL).
pub const MAX_SOCKET_PATH_BYTES: usize = 107;

/// Why `path` cannot name a broker socket, if it cannot.
pub fn socket_path_problem(path: &std::path::Path) -> Option<String> {
    let len = path.as_os_str().len();
    if !path.is_absolute() {
        Some(format!(
            "socket {}: must be an absolute path",
            path.display()
        ))
    } else if len > MAX_SOCKET_PATH_BYTES {
        Some(format!(
            "socket {}: {len} bytes, longer than the {MAX_SOCKET_PATH_BYTES} a Unix socket path may have",
            path.display()
        ))
    } else if path.to_str().is_none() {
        Some(format!("socket {}: not valid UTF-8", path.display()))
    } else {
        None
    }
}

#[derive(Debug, Error)]
pub enum RemoteError {
    #[error("invalid mqtt settings:\n{0}")]
    Settings(String),
    #[error("mqtt TLS (tls_ca_file {0:?}) needs odbot built with the mqtt-tls feature")]
    TlsNotBuilt(PathBuf),
    #[error("mqtt TLS CA file {path:?}: {source}")]
    TlsCa {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the daemon closed the remote input channel")]
    InputsClosed,
}

/// What the link hands to the daemon.
#[derive(Clone, Debug, PartialEq)]
pub enum RemoteInput {
    /// A decoded, range-checked operator command.
    Command(Command),
    /// Connected (after each successful connect). The link starts down: no `LinkDown` is sent
    /// before the first `LinkUp`.
    LinkUp,
    /// The connection was lost (the daemon applies the link-loss policy).
    LinkDown,
}

/// Milliseconds since the Unix epoch, or the daemon's virtual clock in sim and replay. Stamps
/// the link's own `command_rejected` events and the `route` messages.
pub type Clock = Arc<dyn Fn() -> u64 + Send + Sync>;

/// The wall clock.
pub fn wall_clock() -> Clock {
    Arc::new(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0)
    })
}

/// The daemon's ends of the link.
pub struct RemoteLink {
    /// Commands and link changes to the control loop; the daemon chooses the capacity. When
    /// it is full a command is rejected (`command_rejected`, "controller busy") and dropped;
    /// only `EstopEngage`, `LinkUp` and `LinkDown` are never dropped: they wait in a holder of
    /// at most three entries (repeated e-stops collapse into one, down-up-down into down) and
    /// go first as soon as there is room, and every other command is rejected while they
    /// wait, so none overtakes them.
    pub inputs: mpsc::Sender<RemoteInput>,
    /// The daemon's latest snapshot (`None` until it has one). A `watch`: the link samples it
    /// at `telemetry_hz`, so a fast daemon never builds a backlog here. The position of every
    /// snapshot the link sees (at most one per change, online or not) feeds the `route`.
    pub telemetry: watch::Receiver<Option<Telemetry>>,
    /// The controller's events. A `broadcast` with the daemon's capacity: a link that falls
    /// behind loses the oldest (it logs how many). While the broker is unreachable the link
    /// keeps the latest `OFFLINE_EVENTS` and publishes them after reconnecting.
    pub events: broadcast::Receiver<Event>,
    pub clock: Clock,
    /// Called at once for every `cmd/estop engage`, before the e-stop is queued for the
    /// control loop: the daemon's direct path to the motors (an e-stop must not wait for a
    /// busy or stalled loop).
    pub estop: Option<EstopHook>,
}

/// The direct e-stop path: engages the motor side's latch.
pub type EstopHook = Arc<dyn Fn() + Send + Sync>;

impl RemoteLink {
    /// A link stamping its own messages with the wall clock.
    pub fn new(
        inputs: mpsc::Sender<RemoteInput>,
        telemetry: watch::Receiver<Option<Telemetry>>,
        events: broadcast::Receiver<Event>,
    ) -> Self {
        Self {
            inputs,
            telemetry,
            events,
            clock: wall_clock(),
            estop: None,
        }
    }

    pub fn with_clock(mut self, clock: Clock) -> Self {
        self.clock = clock;
        self
    }

    pub fn with_estop(mut self, estop: EstopHook) -> Self {
        self.estop = Some(estop);
        self
    }
}

/// The `command_rejected` reason for a retained command.
pub const RETAINED_REFUSED: &str = "retained publish refused: commands must be live operator \
actions (clear it on the broker with an empty retained publish on the topic)";

/// Events kept while offline; older ones are dropped (and counted in the log).
pub const OFFLINE_EVENTS: usize = 64;
/// Capacity of rumqttc's request channel (publishes waiting for the event loop). When full,
/// the publish is dropped and counted (telemetry is QoS 0 anyway; a burst of events longer
/// than this while the broker is slow loses the excess).
const REQUEST_CAPACITY: usize = 256;
/// Event-loop task to `run`: the event loop waits (TCP back-pressure to the broker) when full.
const NET_CAPACITY: usize = 64;
/// Points in the published route.
const ROUTE_POINTS: usize = 1000;
/// Route samples closer than this to the previous one are not recorded.
const ROUTE_MIN_STEP_M: f64 = 0.05;
/// How long a clean exit waits for the broker to take `offline` and the disconnect.
const CLOSE_TIMEOUT: Duration = Duration::from_millis(1500);
/// How long the event loop waits, after DISCONNECT, for the broker to close the connection
/// (within `CLOSE_TIMEOUT`).
const DRAIN_TIMEOUT: Duration = Duration::from_millis(1000);
/// Rejections reported one by one per second during a flood (events and log lines); the
/// rest are summed up once a second.
const REJECTIONS_PER_S: f64 = 20.0;

/// From the event-loop task to `run`.
#[derive(Debug)]
enum NetEvent {
    Connected,
    Lost(String),
    Message {
        topic: String,
        payload: Vec<u8>,
        /// The broker delivered a retained message (stored earlier, sent on subscribing).
        retained: bool,
    },
    Closed,
}

/// Aborts the event-loop task when `run` ends or is dropped, which closes the socket without
/// a DISCONNECT: the broker then publishes the last will.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Exponential reconnect delay.
#[derive(Clone, Copy, Debug)]
struct Backoff {
    min_ms: u64,
    max_ms: u64,
    next_ms: u64,
}

impl Backoff {
    fn new(min_ms: u64, max_ms: u64) -> Self {
        Self {
            min_ms,
            max_ms,
            next_ms: min_ms,
        }
    }

    fn next_delay(&mut self) -> Duration {
        let d = self.next_ms;
        self.next_ms = self.next_ms.saturating_mul(2).min(self.max_ms);
        Duration::from_millis(d)
    }

    fn reset(&mut self) {
        self.next_ms = self.min_ms;
    }
}

/// Token bucket for reporting rejections: a burst of `rate` then `rate` per second; what does
/// not fit is counted and summed up by `summary`.
#[derive(Debug)]
struct Throttle {
    rate: f64,
    tokens: f64,
    refilled: Instant,
    suppressed: u64,
    last_detail: String,
}

impl Throttle {
    fn new(rate: f64) -> Self {
        Self {
            rate,
            tokens: rate,
            refilled: Instant::now(),
            suppressed: 0,
            last_detail: String::new(),
        }
    }

    fn refill(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.refilled).as_secs_f64();
        self.tokens = (self.tokens + dt * self.rate).min(self.rate);
        self.refilled = now;
    }

    /// True when this rejection may be reported on its own.
    fn allow(&mut self, now: Instant, detail: &str) -> bool {
        self.refill(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.suppressed += 1;
            self.last_detail.clear();
            self.last_detail.push_str(detail);
            false
        }
    }

    /// The summary of the suppressed rejections, once there is a token for it.
    fn summary(&mut self, now: Instant) -> Option<String> {
        if self.suppressed == 0 {
            return None;
        }
        self.refill(now);
        if self.tokens < 1.0 {
            return None;
        }
        self.tokens -= 1.0;
        let s = format!(
            "{} more commands rejected (not reported one by one); the latest: {}",
            self.suppressed, self.last_detail
        );
        self.suppressed = 0;
        Some(s)
    }
}

/// Link counters, logged at exit.
#[derive(Debug, Default, Clone, Copy)]
struct Counters {
    commands: u64,
    rejected: u64,
    busy: u64,
    publishes_dropped: u64,
    events_dropped_offline: u64,
    events_lagged: u64,
    connects: u64,
}

/// Runs the link until `cancel` (then `offline`, disconnect, `Ok`). Returns an error for
/// invalid settings before connecting, and `InputsClosed` (after a clean disconnect) when the
/// daemon drops its receiver. Broker trouble is never an error: it reconnects forever.
pub async fn run(
    settings: MqttSettings,
    ctx: DecodeContext,
    link: RemoteLink,
    cancel: CancellationToken,
) -> Result<(), RemoteError> {
    settings.validate()?;
    let options = mqtt_options(&settings)?;
    let (client, eventloop) = AsyncClient::new(options, REQUEST_CAPACITY);
    let (net_tx, net_rx) = mpsc::channel(NET_CAPACITY);
    let stop = CancellationToken::new();
    let backoff = Backoff::new(settings.reconnect_min_ms, settings.reconnect_max_ms);
    let task = AbortOnDrop(tokio::spawn(drive_eventloop(
        eventloop,
        net_tx,
        backoff,
        stop.clone(),
    )));
    let RemoteLink {
        inputs,
        telemetry,
        events,
        clock,
        estop,
    } = link;
    let mut state = Link::new(settings, ctx, inputs, clock, client);
    state.estop = estop;
    let result = state.serve(&cancel, net_rx, &stop, telemetry, events).await;
    stop.cancel();
    drop(task);
    info!(counters = ?state.counters, "mqtt link stopped");
    result
}

fn mqtt_options(s: &MqttSettings) -> Result<MqttOptions, RemoteError> {
    // rumqttc takes the socket's path in place of the host (the port is unused).
    let mut o = match &s.socket_path {
        Some(path) => {
            let mut o = MqttOptions::new(s.client_id(), path.to_string_lossy(), 0);
            o.set_transport(rumqttc::Transport::unix());
            o
        }
        None => MqttOptions::new(s.client_id(), s.host.clone(), s.port),
    };
    o.set_keep_alive(Duration::from_secs(s.keep_alive_s));
    o.set_clean_session(true);
    o.set_max_packet_size(s.max_packet_bytes, s.max_packet_bytes);
    o.set_last_will(LastWill::new(
        s.topic("status"),
        Status::new(LinkState::Offline).to_json(),
        QoS::AtLeastOnce,
        true,
    ));
    if let Some(user) = &s.username {
        o.set_credentials(user.clone(), s.password.clone().unwrap_or_default());
    }
    if let Some(path) = &s.tls_ca_file {
        o.set_transport(tls_transport(path)?);
    }
    Ok(o)
}

#[cfg(feature = "mqtt-tls")]
fn tls_transport(path: &std::path::Path) -> Result<rumqttc::Transport, RemoteError> {
    let ca = std::fs::read(path).map_err(|source| RemoteError::TlsCa {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(rumqttc::Transport::tls(ca, None, None))
}

#[cfg(not(feature = "mqtt-tls"))]
fn tls_transport(path: &std::path::Path) -> Result<rumqttc::Transport, RemoteError> {
    Err(RemoteError::TlsNotBuilt(path.to_path_buf()))
}

/// The event-loop task: polls rumqttc, forwards what `run` needs, sleeps the backoff between
/// failed connects. Nothing but `stop` cancels a poll.
async fn drive_eventloop(
    mut eventloop: EventLoop,
    net: mpsc::Sender<NetEvent>,
    mut backoff: Backoff,
    stop: CancellationToken,
) {
    loop {
        let polled = tokio::select! {
            _ = stop.cancelled() => return,
            p = eventloop.poll() => p,
        };
        let forward = match polled {
            Ok(rumqttc::Event::Incoming(Packet::ConnAck(_))) => {
                backoff.reset();
                NetEvent::Connected
            }
            Ok(rumqttc::Event::Incoming(Packet::Publish(p))) => NetEvent::Message {
                topic: p.topic,
                payload: p.payload.to_vec(),
                retained: p.retain,
            },
            Ok(rumqttc::Event::Outgoing(Outgoing::Disconnect)) => {
                drain_until_broker_closes(&mut eventloop, &stop).await;
                let _ = net.send(NetEvent::Closed).await;
                return;
            }
            Ok(_) => continue,
            Err(e) => {
                let reason = describe(&e);
                if net.send(NetEvent::Lost(reason)).await.is_err() {
                    return;
                }
                let delay = backoff.next_delay();
                tokio::select! {
                    _ = stop.cancelled() => return,
                    _ = tokio::time::sleep(delay) => {},
                }
                continue;
            }
        };
        if net.send(forward).await.is_err() {
            return;
        }
    }
}

/// After DISCONNECT is written, reads (and discards) what the broker still sends until it
/// closes its side, bounded by `DRAIN_TIMEOUT`. Why: closing a TCP socket with unread bytes in
/// its receive buffer (the PUBACK of `offline`, a PINGRESP) makes the kernel send RST instead
/// of FIN, and a broker that takes the RST before it has read the DISCONNECT drops it with the
/// connection and publishes the last will (seen once in 20 SIGTERM runs on a loaded machine).
/// The first error ends the drain: polling again would reconnect.
async fn drain_until_broker_closes(eventloop: &mut EventLoop, stop: &CancellationToken) {
    let deadline = tokio::time::sleep(DRAIN_TIMEOUT);
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = &mut deadline => {
                debug!("broker kept the connection open after DISCONNECT; closing it");
                return;
            }
            p = eventloop.poll() => if p.is_err() { return },
        }
    }
}

fn describe(e: &ConnectionError) -> String {
    match e {
        ConnectionError::ConnectionRefused(code) => {
            format!("broker refused the connection: {code:?}")
        }
        other => other.to_string(),
    }
}

/// The state `run` owns.
struct Link {
    settings: MqttSettings,
    ctx: DecodeContext,
    inputs: mpsc::Sender<RemoteInput>,
    clock: Clock,
    estop: Option<EstopHook>,
    client: AsyncClient,
    cmd_prefix: String,
    connected: bool,
    need_subscribe: bool,
    telemetry_open: bool,
    events_open: bool,
    /// Inputs that must not be dropped, waiting for room in `inputs`.
    urgent: VecDeque<RemoteInput>,
    offline_events: VecDeque<Event>,
    route: RouteRecorder,
    seq: u64,
    throttle: Throttle,
    daemon_gone: bool,
    counters: Counters,
}

impl Link {
    fn new(
        settings: MqttSettings,
        ctx: DecodeContext,
        inputs: mpsc::Sender<RemoteInput>,
        clock: Clock,
        client: AsyncClient,
    ) -> Self {
        Self {
            cmd_prefix: settings.topic("cmd/"),
            settings,
            ctx,
            inputs,
            clock,
            estop: None,
            client,
            connected: false,
            need_subscribe: false,
            telemetry_open: true,
            events_open: true,
            urgent: VecDeque::with_capacity(3),
            offline_events: VecDeque::with_capacity(OFFLINE_EVENTS),
            route: RouteRecorder::new(ROUTE_POINTS, ROUTE_MIN_STEP_M),
            seq: 0,
            throttle: Throttle::new(REJECTIONS_PER_S),
            daemon_gone: false,
            counters: Counters::default(),
        }
    }

    async fn serve(
        &mut self,
        cancel: &CancellationToken,
        mut net: mpsc::Receiver<NetEvent>,
        stop: &CancellationToken,
        mut telemetry: watch::Receiver<Option<Telemetry>>,
        mut events: broadcast::Receiver<Event>,
    ) -> Result<(), RemoteError> {
        let settings_err = |p: crate::config::Problem| RemoteError::Settings(p.to_string());
        let telemetry_period =
            crate::config::period_from_hz("mqtt.telemetry_hz", self.settings.telemetry_hz)
                .map_err(settings_err)?;
        let mut telemetry_tick = tokio::time::interval(telemetry_period);
        telemetry_tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let route_period =
            crate::config::period_from_secs("mqtt.route_period_s", self.settings.route_period_s)
                .map_err(settings_err)?;
        let mut route_tick = tokio::time::interval_at(Instant::now() + route_period, route_period);
        route_tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let mut housekeeping = tokio::time::interval(Duration::from_millis(200));
        housekeeping.set_missed_tick_behavior(MissedTickBehavior::Skip);
        // A clone so `reserve` does not borrow `self` across the select.
        let inputs = self.inputs.clone();

        loop {
            if self.daemon_gone {
                break;
            }
            tokio::select! {
                biased;
                _ = cancel.cancelled() => break,
                permit = inputs.reserve(), if !self.urgent.is_empty() => match permit {
                    Ok(p) => {
                        if let Some(i) = self.urgent.pop_front() {
                            p.send(i);
                        }
                    }
                    Err(_) => self.daemon_gone = true,
                },
                _ = inputs.closed() => self.daemon_gone = true,
                ev = events.recv(), if self.events_open => self.on_event(ev),
                changed = telemetry.changed(), if self.telemetry_open => {
                    if changed.is_err() {
                        self.telemetry_open = false;
                    } else {
                        let p = telemetry.borrow_and_update().as_ref().and_then(Telemetry::position);
                        if let Some(p) = p {
                            self.route.record(p);
                        }
                    }
                }
                // Disabled while offline: telemetry is dropped, never queued.
                _ = telemetry_tick.tick(), if self.connected => {
                    let payload = telemetry.borrow().as_ref().map(|t| TelemetryMessage {
                        seq: self.seq + 1,
                        telemetry: t,
                    }.to_json());
                    self.publish_telemetry(payload);
                }
                _ = route_tick.tick() => self.publish_route(),
                _ = housekeeping.tick() => self.housekeeping(),
                // Last in the biased order: a flood of incoming commands cannot starve the
                // timers and the daemon's events (they fire rarely, so they cannot starve it).
                ev = net.recv() => match ev {
                    Some(ev) => self.on_net(ev),
                    // The event-loop task ended by itself: cannot happen before `stop`.
                    None => break,
                },
            }
        }
        self.close(&mut net, stop).await;
        if self.daemon_gone {
            Err(RemoteError::InputsClosed)
        } else {
            Ok(())
        }
    }

    /// Clean exit: `offline`, then DISCONNECT, and wait (bounded) until the event loop has
    /// written it. If the broker is unreachable the will does the job.
    async fn close(&mut self, net: &mut mpsc::Receiver<NetEvent>, stop: &CancellationToken) {
        if !self.connected {
            return;
        }
        let offline = Status::new(LinkState::Offline).to_json();
        let queued = self
            .client
            .try_publish(
                self.settings.topic("status"),
                QoS::AtLeastOnce,
                true,
                offline,
            )
            .and_then(|_| self.client.try_disconnect());
        if let Err(e) = queued {
            warn!(error = %e, "could not queue the offline status; the broker's last will reports it");
            return;
        }
        let deadline = tokio::time::sleep(CLOSE_TIMEOUT);
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                _ = &mut deadline => {
                    warn!("broker did not take the disconnect in time; the last will reports offline");
                    break;
                }
                ev = net.recv() => match ev {
                    Some(NetEvent::Closed) | None => break,
                    Some(NetEvent::Lost(_)) => break,
                    Some(_) => {}
                },
            }
        }
        stop.cancel();
    }

    fn on_net(&mut self, ev: NetEvent) {
        match ev {
            NetEvent::Connected => {
                self.counters.connects += 1;
                self.connected = true;
                info!(
                    host = %self.settings.host,
                    port = self.settings.port,
                    client_id = %self.settings.client_id(),
                    "mqtt connected"
                );
                self.need_subscribe = true;
                self.subscribe();
                self.publish(
                    "status",
                    QoS::AtLeastOnce,
                    true,
                    Status::new(LinkState::Online).to_json(),
                );
                self.urgent_input(RemoteInput::LinkUp);
                while let Some(e) = self.offline_events.pop_front() {
                    self.publish("events", QoS::AtLeastOnce, false, event_json(&e));
                }
            }
            NetEvent::Lost(reason) => {
                if self.connected {
                    self.connected = false;
                    warn!(%reason, "mqtt link lost; reconnecting with backoff");
                    self.urgent_input(RemoteInput::LinkDown);
                } else {
                    debug!(%reason, "mqtt connect failed");
                }
            }
            NetEvent::Message {
                topic,
                payload,
                retained,
            } => self.on_message(&topic, &payload, retained),
            NetEvent::Closed => {}
        }
    }

    fn subscribe(&mut self) {
        if !self.need_subscribe || !self.connected {
            return;
        }
        match self
            .client
            .try_subscribe(self.settings.topic("cmd/#"), QoS::AtLeastOnce)
        {
            Ok(()) => self.need_subscribe = false,
            // Retried by `housekeeping`: the request channel drains within milliseconds.
            Err(e) => warn!(error = %e, "subscribe to commands not queued yet; retrying"),
        }
    }

    fn on_message(&mut self, topic: &str, payload: &[u8], retained: bool) {
        let Some(suffix) = topic.strip_prefix(&self.cmd_prefix) else {
            // Only `cmd/#` is subscribed: anything else is the broker's doing, not a command.
            debug!(topic, "ignoring a message outside cmd/");
            return;
        };
        self.counters.commands += 1;
        if retained {
            // A retained command was left on the broker by an earlier session: obeying it
            // on connect would replay an old operator's action (a `mode auto` that drives off,
            // a `estop release`). Commands are live actions only (interfaces.md, "MQTT").
            self.reject(topic, RETAINED_REFUSED);
            return;
        }
        match decode(suffix, payload, &self.ctx) {
            Ok(cmd) => self.deliver(topic, cmd),
            Err(r) => self.reject(topic, &r.to_string()),
        }
    }

    fn deliver(&mut self, topic: &str, cmd: Command) {
        self.flush_urgent();
        if cmd == Command::EstopEngage {
            // The motors first, then the control loop's bookkeeping.
            if let Some(estop) = &self.estop {
                estop();
            }
            self.urgent_input(RemoteInput::Command(cmd));
            return;
        }
        if !self.urgent.is_empty() {
            self.counters.busy += 1;
            self.reject(
                topic,
                "controller busy: e-stop or link change still waiting for the control loop",
            );
            return;
        }
        match self.inputs.try_send(RemoteInput::Command(cmd)) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.counters.busy += 1;
                let capacity = self.inputs.max_capacity();
                self.reject(
                    topic,
                    &format!("controller busy: {capacity} commands already waiting"),
                );
            }
            Err(mpsc::error::TrySendError::Closed(_)) => self.daemon_gone = true,
        }
    }

    /// Sends an input that must not be lost, or keeps it until there is room.
    fn urgent_input(&mut self, input: RemoteInput) {
        self.flush_urgent();
        if self.urgent.is_empty() {
            match self.inputs.try_send(input) {
                Ok(()) => return,
                Err(mpsc::error::TrySendError::Closed(_)) => {
                    self.daemon_gone = true;
                    return;
                }
                Err(mpsc::error::TrySendError::Full(i)) => {
                    hold_urgent(&mut self.urgent, i);
                    return;
                }
            }
        }
        hold_urgent(&mut self.urgent, input);
    }

    fn flush_urgent(&mut self) {
        while let Some(i) = self.urgent.pop_front() {
            match self.inputs.try_send(i) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(i)) => {
                    self.urgent.push_front(i);
                    return;
                }
                Err(mpsc::error::TrySendError::Closed(_)) => {
                    self.daemon_gone = true;
                    self.urgent.clear();
                    return;
                }
            }
        }
    }

    fn reject(&mut self, topic: &str, reason: &str) {
        self.counters.rejected += 1;
        let detail = format!(
            "{}: {reason}",
            topic
                .strip_prefix(&format!("odbot/{}/", self.settings.robot_id))
                .unwrap_or(topic)
        );
        if self.throttle.allow(Instant::now(), &detail) {
            warn!(topic, reason, "command rejected");
            self.publish_rejection(detail);
        }
    }

    fn publish_rejection(&mut self, detail: String) {
        let e = Event {
            t_ms: (self.clock)(),
            kind: EventKind::CommandRejected,
            detail,
        };
        self.publish("events", QoS::AtLeastOnce, false, event_json(&e));
    }

    fn on_event(&mut self, ev: Result<Event, broadcast::error::RecvError>) {
        match ev {
            Ok(e) if self.connected => {
                self.publish("events", QoS::AtLeastOnce, false, event_json(&e));
            }
            Ok(e) => {
                if self.offline_events.len() == OFFLINE_EVENTS {
                    self.offline_events.pop_front();
                    self.counters.events_dropped_offline += 1;
                }
                self.offline_events.push_back(e);
            }
            Err(broadcast::error::RecvError::Lagged(n)) => {
                self.counters.events_lagged += n;
                warn!(lost = n, "mqtt link fell behind the controller's events");
            }
            Err(broadcast::error::RecvError::Closed) => self.events_open = false,
        }
    }

    /// `payload` is the latest snapshot encoded with `seq + 1` (`None`: no snapshot yet).
    fn publish_telemetry(&mut self, payload: Option<Vec<u8>>) {
        let Some(payload) = payload else { return };
        if !self.connected {
            return;
        }
        self.seq += 1;
        self.publish("telemetry", QoS::AtMostOnce, false, payload);
    }

    fn publish_route(&mut self) {
        if !self.connected {
            return;
        }
        let points = self.route.points();
        if points.is_empty() {
            return;
        }
        let msg = RouteMessage::new((self.clock)(), &points);
        self.publish("route", QoS::AtLeastOnce, false, msg.to_json());
    }

    fn housekeeping(&mut self) {
        self.subscribe();
        self.flush_urgent();
        if let Some(summary) = self.throttle.summary(Instant::now()) {
            warn!(%summary, "commands rejected");
            if self.connected {
                self.publish_rejection(summary);
            }
        }
    }

    /// Queues a publish without waiting; a full request queue drops it (counted).
    fn publish(&mut self, suffix: &str, qos: QoS, retain: bool, payload: Vec<u8>) {
        match self
            .client
            .try_publish(self.settings.topic(suffix), qos, retain, payload)
        {
            Ok(()) => {}
            Err(ClientError::TryRequest(_)) | Err(ClientError::Request(_)) => {
                self.counters.publishes_dropped += 1;
                if self.counters.publishes_dropped.is_power_of_two() {
                    warn!(
                        dropped = self.counters.publishes_dropped,
                        suffix, "mqtt publish queue full: dropping"
                    );
                }
            }
        }
    }
}

/// Adds an input to the holder of never-dropped inputs, bounded at three: an e-stop already
/// waiting absorbs another; a link change equal to the last waiting one is a repeat; a third
/// link change undoes the second (down, up, down is down).
fn hold_urgent(urgent: &mut VecDeque<RemoteInput>, input: RemoteInput) {
    let is_link = |i: &RemoteInput| matches!(i, RemoteInput::LinkUp | RemoteInput::LinkDown);
    if input == RemoteInput::Command(Command::EstopEngage) {
        if !urgent.contains(&input) {
            urgent.push_back(input);
        }
        return;
    }
    let links: Vec<usize> = (0..urgent.len()).filter(|&i| is_link(&urgent[i])).collect();
    match links.last() {
        Some(&last) if urgent[last] == input => {}
        Some(&last) if links.len() == 2 => {
            urgent.remove(last);
        }
        _ => urgent.push_back(input),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use RemoteInput::{LinkDown, LinkUp};

    const ESTOP: RemoteInput = RemoteInput::Command(Command::EstopEngage);

    #[tokio::test]
    async fn a_retained_command_is_refused_and_never_reaches_the_daemon() {
        use crate::control::controller::Limits;
        use crate::control::{LatLon, LocalFrame};
        let settings = MqttSettings::new("r1", "127.0.0.1", 1);
        // The event loop is never polled: publishes just queue in the client's channel.
        let (client, _eventloop) = AsyncClient::new(MqttOptions::new("t", "127.0.0.1", 1), 16);
        let (tx, mut rx) = mpsc::channel(8);
        let ctx = DecodeContext::new(LocalFrame::new(LatLon::new(0.0, 0.0)), Limits::default());
        let mut link = Link::new(settings, ctx, tx, Arc::new(|| 0), client);
        // What an earlier operator session left on the broker, delivered on subscribing.
        for (topic, payload) in [
            ("odbot/r1/cmd/mode", "auto"),
            ("odbot/r1/cmd/estop", "release"),
            ("odbot/r1/cmd/drive", r#"{"speed_mps":1.0,"steer_deg":0.0}"#),
        ] {
            link.on_message(topic, payload.as_bytes(), true);
        }
        assert!(
            rx.try_recv().is_err(),
            "no retained command reaches the daemon"
        );
        assert_eq!(link.counters.rejected, 3);
        // The same command sent live is obeyed.
        link.on_message("odbot/r1/cmd/estop", b"release", false);
        assert_eq!(
            rx.try_recv().ok(),
            Some(RemoteInput::Command(Command::EstopRelease))
        );
    }

    #[test]
    fn backoff_doubles_up_to_the_maximum_and_resets() {
        let mut b = Backoff::new(100, 1000);
        let d: Vec<u64> = (0..6).map(|_| b.next_delay().as_millis() as u64).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1000, 1000]);
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(100));
    }

    #[test]
    fn urgent_holder_stays_bounded_and_keeps_the_net_link_state() {
        let mut u = VecDeque::new();
        hold_urgent(&mut u, LinkDown);
        hold_urgent(&mut u, LinkDown);
        assert_eq!(u, [LinkDown]);
        hold_urgent(&mut u, LinkUp);
        assert_eq!(u, [LinkDown, LinkUp]);
        hold_urgent(&mut u, LinkDown);
        assert_eq!(u, [LinkDown], "down, up, down is down");
        for _ in 0..100 {
            hold_urgent(&mut u, ESTOP);
            hold_urgent(&mut u, LinkUp);
            hold_urgent(&mut u, LinkDown);
        }
        assert!(u.len() <= 3, "{u:?}");
        assert_eq!(u.iter().filter(|i| **i == ESTOP).count(), 1);
        assert_eq!(u.iter().rev().find(|i| **i != ESTOP), Some(&LinkDown));
    }

    #[test]
    fn throttle_reports_a_burst_then_sums_up_the_rest() {
        let mut t = Throttle::new(20.0);
        let now = Instant::now();
        let allowed = (0..1000).filter(|i| t.allow(now, &format!("r{i}"))).count();
        assert_eq!(allowed, 20);
        assert_eq!(t.summary(now), None, "no token left for the summary yet");
        let later = now + Duration::from_millis(100);
        let s = t.summary(later).unwrap_or_default();
        assert!(s.starts_with("980 more commands rejected"), "{s}");
        assert!(s.ends_with("r999"), "{s}");
        assert_eq!(t.summary(later), None, "summed up once");
    }

    #[test]
    fn settings_validation_reports_every_problem() {
        let mut s = MqttSettings::new("a/b", "", 1883);
        s.telemetry_hz = f64::NAN;
        s.keep_alive_s = 0;
        s.reconnect_min_ms = 5000;
        s.reconnect_max_ms = 100;
        s.password = Some("secret".into());
        let Err(RemoteError::Settings(msg)) = s.validate() else {
            panic!("accepted");
        };
        assert_eq!(msg.lines().count(), 6, "{msg}");
        assert!(MqttSettings::new("7", "localhost", 1883).validate().is_ok());
    }

    #[test]
    fn a_broker_socket_must_be_an_absolute_short_path_without_tls() {
        let with = |path: &str| {
            let mut s = MqttSettings::new("7", "", 0);
            s.socket_path = Some(PathBuf::from(path));
            s
        };
        // The host is not needed with a socket.
        assert!(with("/run/mosquitto/odbot.sock").validate().is_ok());
        for (path, names) in [
            ("run/odbot.sock", "absolute"),
            (
                &format!("/{}", "s".repeat(MAX_SOCKET_PATH_BYTES)),
                "longer than the 107",
            ),
        ] {
            let Err(RemoteError::Settings(msg)) = with(path).validate() else {
                panic!("{path} accepted");
            };
            assert!(msg.contains(names), "{path}: {msg}");
        }
        let mut tls = with("/run/mosquitto/odbot.sock");
        tls.tls_ca_file = Some(PathBuf::from("/etc/ssl/ca.pem"));
        let Err(RemoteError::Settings(msg)) = tls.validate() else {
            panic!("socket with TLS accepted");
        };
        assert!(msg.contains("not encrypted"), "{msg}");
    }

    #[test]
    fn debug_never_shows_the_password() {
        let mut s = MqttSettings::new("7", "localhost", 1883);
        s.username = Some("odbot-7".into());
        s.password = Some("hunter2".into());
        let d = format!("{s:?}");
        assert!(!d.contains("hunter2"), "{d}");
        assert!(d.contains("<redacted>"));
    }

    #[cfg(not(feature = "mqtt-tls"))]
    #[test]
    fn a_ca_file_without_the_tls_feature_is_a_clear_error() {
        let mut s = MqttSettings::new("7", "localhost", 8883);
        s.tls_ca_file = Some("/etc/odbot/ca.pem".into());
        let e = mqtt_options(&s)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("mqtt-tls feature"), "{e}");
    }

    #[cfg(feature = "mqtt-tls")]
    #[test]
    fn a_missing_ca_file_names_the_file() {
        let mut s = MqttSettings::new("7", "localhost", 8883);
        s.tls_ca_file = Some("/nonexistent/ca.pem".into());
        let e = mqtt_options(&s)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("/nonexistent/ca.pem"), "{e}");
    }
}
