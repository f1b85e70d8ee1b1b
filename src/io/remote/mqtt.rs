//! The broker link: one async task (`run`) that keeps an MQTT connection to the operator's
//! broker, turns `odbot/<id>/cmd/...` messages into `RemoteInput`s for the daemon and
//! publishes what the daemon reports (`status`, `telemetry`, `route`, `events`). The daemon
//! owns the other ends of the channels in `RemoteLink`; decoding is `super::command`, the
//! payloads are `super::telemetry`.
//!
//! Two tokio tasks: the rumqttc event loop runs alone in a child task (so no `select!` ever
//! cancels it halfway through writing a packet) and hands connection changes and incoming
//! messages over a small bounded channel, and takes back the delay before each reconnect;
//! `run` never awaits anything but its `select!`, so a slow daemon, a flood of commands or a
//! dead broker cannot stall it. Every queue is bounded; each one's doc comment says what
//! happens when it is full. All the decisions (what to publish, deliver, refuse, log, when to
//! reconnect) are `super::link_state::LinkMachine`'s, tested without a broker; this module
//! feeds it the network's and the daemon's events and performs its `Action`s.
//!
//! Behaviour (interfaces.md, "MQTT"): client id `odbot-<robot_id>`, last will `offline`
//! (retained, QoS 1) on `status`; after each connect `online` (retained) and a QoS 1
//! subscription to `cmd/#` (clean session: nothing queued at the broker while the robot was
//! away is ever delivered late); `telemetry` at `telemetry_hz` and `route` every
//! `route_period_s`, only while connected (dropped, never queued, while offline); `events` as
//! they come; `camera` (QoS 1, not retained) with each new thumbnail while connected and the
//! broker has acknowledged everything sent before (see `CameraFeed`). A command the broker delivers with the retain flag (stored by an earlier session,
//! sent on subscribing) is refused with `command_rejected`, never obeyed. A rejected command
//! publishes `command_rejected` and logs a warning with topic and reason (both rate-limited
//! during a flood: see `link_state`'s `Throttle`). Reconnects back off exponentially from
//! `reconnect_min_ms` to `reconnect_max_ms`. On cancel it publishes `offline` and disconnects;
//! if it is dropped instead, the socket closes and the broker publishes the will.

use super::camera::{Thumbnail, ThumbnailCounters};
use super::command::DecodeContext;
use super::link_state::{Action, LinkConfig, LinkMachine, Log, Now, Qos};
pub use super::link_state::{OFFLINE_EVENTS, RETAINED_REFUSED};
use super::telemetry::{LinkState, Status, Telemetry};
pub use crate::control::core::RemoteInput;
use crate::control::Event;
use crate::io::counter;
use rumqttc::{
    AsyncClient, ClientError, ConnectionError, EventLoop, LastWill, MqttOptions, Outgoing, Packet,
    QoS,
};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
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
                if let Some(problem) = crate::config::socket_path_problem(path) {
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
    /// The camera topic's thumbnails, when it is on.
    pub camera: Option<CameraFeed>,
}

/// The thumbnails for `camera`. A `watch`: the link publishes each new one while connected,
/// at QoS 1, and only once the broker has acknowledged every QoS 1 message sent before it (the
/// previous thumbnail, events, the route). While something is unacknowledged (the link is
/// slower than the thumbnails: a radio, a congested broker), and while offline, a new
/// thumbnail is dropped and counted (`ThumbnailCounters::dropped_link`), never queued. Waiting
/// for the broker's PUBACK rather than for the local socket matters: the kernel's send buffer
/// takes megabytes at once, and thumbnails queued there would delay telemetry and events by
/// seconds on a slow link; this way at most one thumbnail is ahead of them. And after an
/// acknowledgement the link waits as long again as the thumbnail took to be acknowledged
/// before it sends the next (a fast link: milliseconds, no effect at 2 Hz), so on a slow link
/// the camera takes at most about half of it and telemetry keeps the rest.
pub struct CameraFeed {
    pub thumbnails: watch::Receiver<Option<Arc<Thumbnail>>>,
    pub counters: Arc<ThumbnailCounters>,
}

/// The broker's PUBACKs as the event loop counts them, and when the last came (ms since the
/// link started).
struct Acks {
    count: AtomicU64,
    last_ms: AtomicU64,
    epoch: std::time::Instant,
}

impl Default for Acks {
    fn default() -> Self {
        Self {
            count: AtomicU64::new(0),
            last_ms: AtomicU64::new(0),
            epoch: std::time::Instant::now(),
        }
    }
}

impl Acks {
    fn record(&self) {
        self.last_ms.store(self.now_ms(), Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }
}

/// How long the link waits for the acknowledgements before it assumes they were lost with a
/// broken connection (and stops waiting for them).
const CAMERA_ACK_TIMEOUT: Duration = Duration::from_secs(2);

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
            camera: None,
        }
    }

    pub fn with_camera(mut self, camera: CameraFeed) -> Self {
        self.camera = Some(camera);
        self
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

/// Capacity of rumqttc's request channel (publishes waiting for the event loop). When full,
/// the publish is dropped and counted (telemetry is QoS 0 anyway; a burst of events longer
/// than this while the broker is slow loses the excess).
const REQUEST_CAPACITY: usize = 256;
/// Event-loop task to `run`: the event loop waits (TCP back-pressure to the broker) when full.
const NET_CAPACITY: usize = 64;
/// How long a clean exit waits for the broker to take `offline` and the disconnect.
const CLOSE_TIMEOUT: Duration = Duration::from_millis(1500);
/// How long the event loop waits, after DISCONNECT, for the broker to close the connection
/// (within `CLOSE_TIMEOUT`).
const DRAIN_TIMEOUT: Duration = Duration::from_millis(1000);
/// How often `LinkMachine::tick` runs (subscribe retries, held inputs, rejection summaries).
const HOUSEKEEPING_PERIOD: Duration = Duration::from_millis(200);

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
    // One delay per `NetEvent::Lost`, and the event loop waits for it before the next.
    let (reconnect_tx, reconnect_rx) = mpsc::channel(1);
    let stop = CancellationToken::new();
    let acked = Arc::new(Acks::default());
    let task = AbortOnDrop(tokio::spawn(drive_eventloop(
        eventloop,
        net_tx,
        reconnect_rx,
        acked.clone(),
        stop.clone(),
    )));
    let RemoteLink {
        inputs,
        telemetry,
        events,
        clock,
        estop,
        camera,
    } = link;
    let config = LinkConfig {
        robot_id: settings.robot_id.clone(),
        reconnect_min_ms: settings.reconnect_min_ms,
        reconnect_max_ms: settings.reconnect_max_ms,
        inbox_capacity: inputs.max_capacity(),
    };
    let mut shell = Link {
        machine: LinkMachine::new(config, ctx, Instant::now().into_std()),
        settings,
        inputs,
        clock,
        estop,
        client,
        reconnect: reconnect_tx,
        daemon_gone: false,
        qos1_sent: 0,
        acked,
        camera_counters: camera.as_ref().map(|c| c.counters.clone()),
        camera_sent_at: None,
    };
    let thumbnails = camera.map(|c| c.thumbnails);
    let result = shell
        .serve(&cancel, net_rx, &stop, telemetry, events, thumbnails)
        .await;
    stop.cancel();
    drop(task);
    info!(counters = ?shell.machine.counters(), "mqtt link stopped");
    if let Some(c) = &shell.camera_counters {
        info!(
            sent = counter::get(&c.sent),
            sent_bytes = counter::get(&c.sent_bytes),
            dropped_link = counter::get(&c.dropped_link),
            dropped_busy = counter::get(&c.dropped_busy),
            encode_mean_us = c.mean_encode_us(),
            encode_max_us = counter::get(&c.encode_us_max),
            "camera topic"
        );
    }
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

/// The event-loop task: polls rumqttc, forwards what `run` needs, and after each failure
/// sleeps the delay `run` sends back (the machine's backoff) before polling again, which
/// reconnects. Nothing but `stop` cancels a poll.
async fn drive_eventloop(
    mut eventloop: EventLoop,
    net: mpsc::Sender<NetEvent>,
    mut reconnect: mpsc::Receiver<Duration>,
    acked: Arc<Acks>,
    stop: CancellationToken,
) {
    loop {
        let polled = tokio::select! {
            _ = stop.cancelled() => return,
            p = eventloop.poll() => p,
        };
        let forward = match polled {
            Ok(rumqttc::Event::Incoming(Packet::ConnAck(_))) => NetEvent::Connected,
            Ok(rumqttc::Event::Incoming(Packet::Publish(p))) => NetEvent::Message {
                topic: p.topic,
                payload: p.payload.to_vec(),
                retained: p.retain,
            },
            // The broker has a QoS 1 publish: what lets the next thumbnail go.
            Ok(rumqttc::Event::Incoming(Packet::PubAck(_))) => {
                acked.record();
                continue;
            }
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
                let delay = tokio::select! {
                    _ = stop.cancelled() => return,
                    d = reconnect.recv() => match d {
                        Some(d) => d,
                        // `run` has ended.
                        None => return,
                    },
                };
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

/// The shell `run` owns: the machine plus the means to perform its actions.
struct Link {
    settings: MqttSettings,
    machine: LinkMachine,
    inputs: mpsc::Sender<RemoteInput>,
    clock: Clock,
    estop: Option<EstopHook>,
    client: AsyncClient,
    /// Reconnect delays to the event-loop task.
    reconnect: mpsc::Sender<Duration>,
    daemon_gone: bool,
    /// QoS 1 publishes queued on the client so far, and (from the event loop) PUBACKs
    /// received: the difference is what the broker has not acknowledged yet.
    qos1_sent: u64,
    acked: Arc<Acks>,
    camera_counters: Option<Arc<ThumbnailCounters>>,
    /// When the last thumbnail was published (`Acks`' clock).
    camera_sent_at: Option<u64>,
}

impl Link {
    async fn serve(
        &mut self,
        cancel: &CancellationToken,
        mut net: mpsc::Receiver<NetEvent>,
        stop: &CancellationToken,
        mut telemetry: watch::Receiver<Option<Telemetry>>,
        mut events: broadcast::Receiver<Event>,
        mut thumbnails: Option<watch::Receiver<Option<Arc<Thumbnail>>>>,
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
        let mut housekeeping = tokio::time::interval(HOUSEKEEPING_PERIOD);
        housekeeping.set_missed_tick_behavior(MissedTickBehavior::Skip);
        // A clone so `reserve` does not borrow `self` across the select.
        let inputs = self.inputs.clone();
        let mut telemetry_open = true;
        let mut events_open = true;

        loop {
            if self.daemon_gone {
                break;
            }
            tokio::select! {
                biased;
                _ = cancel.cancelled() => break,
                // Urgent inputs go as soon as there is room; the permit carries the first.
                permit = inputs.reserve(), if self.machine.holds_urgent() => match permit {
                    Ok(permit) => {
                        let now = self.now();
                        let mut out = Vec::new();
                        // The permit is one slot more than `capacity` shows.
                        self.machine.set_daemon_room(self.inputs.capacity() + 1);
                        self.machine.on_daemon_ready(&mut out);
                        self.perform(now, out, Some(permit));
                    }
                    Err(_) => self.daemon_gone = true,
                },
                _ = inputs.closed() => self.daemon_gone = true,
                ev = events.recv(), if events_open => match ev {
                    Ok(e) => self.step(|m, _, out| m.on_event(e, out)),
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        self.step(|m, _, out| m.on_events_lagged(n, out));
                    }
                    Err(broadcast::error::RecvError::Closed) => events_open = false,
                },
                changed = telemetry.changed(), if telemetry_open => {
                    if changed.is_err() {
                        telemetry_open = false;
                    } else {
                        self.machine.on_telemetry_changed(telemetry.borrow_and_update().as_ref());
                    }
                }
                // Disabled while offline: telemetry is dropped, never queued.
                _ = telemetry_tick.tick(), if self.machine.is_connected() => {
                    self.step(|m, _, out| m.on_telemetry_tick(telemetry.borrow().as_ref(), out));
                }
                changed = async {
                    match thumbnails.as_mut() {
                        Some(rx) => rx.changed().await,
                        None => std::future::pending().await,
                    }
                } => match (changed, thumbnails.as_mut()) {
                    (Ok(()), Some(rx)) => {
                        let thumb = rx.borrow_and_update().clone();
                        if let Some(thumb) = thumb {
                            self.on_thumbnail(&thumb);
                        }
                    }
                    _ => thumbnails = None,
                },
                _ = route_tick.tick() => self.step(|m, now, out| m.on_route_tick(now, out)),
                _ = housekeeping.tick() => self.step(|m, now, out| m.tick(now, out)),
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

    fn now(&self) -> Now {
        Now {
            // tokio's clock, so a test with paused time controls the throttle too.
            instant: Instant::now().into_std(),
            clock_ms: (self.clock)(),
        }
    }

    /// Publishes a thumbnail, or drops it (offline, or something not yet acknowledged).
    fn on_thumbnail(&mut self, thumb: &Thumbnail) {
        let Some(counters) = self.camera_counters.clone() else {
            return;
        };
        if !self.machine.is_connected() {
            counter::bump(&counters.dropped_link);
            return;
        }
        let acked = self.acked.count();
        let now_ms = self.acked.now_ms();
        if self.qos1_sent > acked {
            let waited_ms = self
                .camera_sent_at
                .map_or(u64::MAX, |t| now_ms.saturating_sub(t));
            if waited_ms < CAMERA_ACK_TIMEOUT.as_millis() as u64 {
                counter::bump(&counters.dropped_link);
                return;
            }
            // Lost with a connection (or never to come): count from here on.
            self.qos1_sent = acked;
        } else if let Some(sent_ms) = self.camera_sent_at {
            // Everything acknowledged: rest as long as the last round took.
            let acked_ms = self.acked.last_ms.load(Ordering::Relaxed);
            let round_ms = acked_ms.saturating_sub(sent_ms);
            if now_ms < acked_ms + round_ms {
                counter::bump(&counters.dropped_link);
                return;
            }
        }
        let payload = thumb.to_payload();
        let bytes = payload.len() as u64;
        match self.client.try_publish(
            self.settings.topic("camera"),
            QoS::AtLeastOnce,
            false,
            payload,
        ) {
            Ok(()) => {
                self.qos1_sent += 1;
                self.camera_sent_at = Some(now_ms);
                counter::bump(&counters.sent);
                counter::add(&counters.sent_bytes, bytes);
            }
            Err(_) => counter::bump(&counters.dropped_link),
        }
    }

    /// Feeds one input to the machine (telling it how much room the daemon has) and performs
    /// what it asks for.
    fn step(&mut self, input: impl FnOnce(&mut LinkMachine, Now, &mut Vec<Action>)) {
        let now = self.now();
        let mut out = Vec::new();
        self.machine.set_daemon_room(self.inputs.capacity());
        input(&mut self.machine, now, &mut out);
        self.perform(now, out, None);
    }

    fn on_net(&mut self, ev: NetEvent) {
        match ev {
            NetEvent::Connected => {
                // A new session: what the old one left unacknowledged will not be (clean
                // session), so the thumbnails do not wait for it.
                self.qos1_sent = self.acked.count();
                self.step(|m, _, out| m.on_connected(out))
            }
            NetEvent::Lost(reason) => self.step(|m, _, out| m.on_disconnected(&reason, out)),
            NetEvent::Message {
                topic,
                payload,
                retained,
            } => self.step(|m, now, out| m.on_message(now, &topic, &payload, retained, out)),
            NetEvent::Closed => {}
        }
    }

    /// Performs `batch` in order, then what the machine says about what failed. `permit`, if
    /// any, carries the first delivery.
    fn perform(
        &mut self,
        now: Now,
        mut batch: Vec<Action>,
        mut permit: Option<mpsc::Permit<'_, RemoteInput>>,
    ) {
        // Follow-ups carry no deliveries (`on_daemon_full` leaves no room), so this ends.
        while !batch.is_empty() {
            let mut follow_up = Vec::new();
            let mut refused = Vec::new();
            for action in batch.drain(..) {
                match action {
                    Action::Publish {
                        topic_suffix,
                        qos,
                        retain,
                        payload,
                    } => {
                        let topic = self.settings.topic(topic_suffix);
                        match self.client.try_publish(topic, qos_of(qos), retain, payload) {
                            Ok(()) if qos == Qos::AtLeastOnce => self.qos1_sent += 1,
                            Ok(()) => {}
                            Err(ClientError::TryRequest(_)) | Err(ClientError::Request(_)) => {
                                self.machine
                                    .on_publish_dropped(topic_suffix, &mut follow_up);
                            }
                        }
                    }
                    Action::Subscribe { topic_suffix, qos } => {
                        let filter = self.settings.topic(topic_suffix);
                        if let Err(e) = self.client.try_subscribe(filter, qos_of(qos)) {
                            // Retried by `tick`: the request channel drains within milliseconds.
                            warn!(error = %e, "subscribe to commands not queued yet; retrying");
                            self.machine.on_subscribe_failed();
                        }
                    }
                    Action::EngageEstop => {
                        if let Some(estop) = &self.estop {
                            estop();
                        }
                    }
                    Action::Deliver(input) if !refused.is_empty() => refused.push(input),
                    Action::Deliver(input) => {
                        let sent = match permit.take() {
                            Some(p) => {
                                p.send(input);
                                Ok(())
                            }
                            None => self.inputs.try_send(input),
                        };
                        match sent {
                            Ok(()) => {}
                            Err(mpsc::error::TrySendError::Full(input)) => refused.push(input),
                            Err(mpsc::error::TrySendError::Closed(_)) => self.daemon_gone = true,
                        }
                    }
                    Action::Reconnect { after } => {
                        // Full or closed only once the event loop is gone.
                        let _ = self.reconnect.try_send(after);
                    }
                    Action::Disconnect => {
                        if let Err(e) = self.client.try_disconnect() {
                            warn!(error = %e, "could not queue the disconnect");
                        }
                    }
                    Action::Log(line) => self.log(line),
                }
            }
            if !refused.is_empty() {
                self.machine.on_daemon_full(now, refused, &mut follow_up);
            }
            batch = follow_up;
        }
    }

    fn log(&self, line: Log) {
        match line {
            Log::Connected => info!(
                host = %self.settings.host,
                port = self.settings.port,
                client_id = %self.settings.client_id(),
                "mqtt connected"
            ),
            Log::Lost { reason } => warn!(%reason, "mqtt link lost; reconnecting with backoff"),
            Log::ConnectFailed { reason } => debug!(%reason, "mqtt connect failed"),
            Log::IgnoredTopic { topic } => {
                debug!(topic = topic.as_str(), "ignoring a message outside cmd/");
            }
            Log::Rejected { topic, reason } => warn!(
                topic = topic.as_str(),
                reason = reason.as_str(),
                "command rejected"
            ),
            Log::RejectedSummary { summary } => warn!(%summary, "commands rejected"),
            Log::EventsLagged { lost } => {
                warn!(lost, "mqtt link fell behind the controller's events");
            }
            Log::PublishQueueFull {
                dropped,
                topic_suffix,
            } => warn!(
                dropped,
                suffix = topic_suffix,
                "mqtt publish queue full: dropping"
            ),
        }
    }

    /// Clean exit: `offline`, then DISCONNECT, and wait (bounded) until the event loop has
    /// written it. If the broker is unreachable the will does the job.
    async fn close(&mut self, net: &mut mpsc::Receiver<NetEvent>, stop: &CancellationToken) {
        let mut out = Vec::new();
        self.machine.close(&mut out);
        if out.is_empty() {
            return;
        }
        for action in out {
            let queued = match action {
                Action::Publish {
                    topic_suffix,
                    qos,
                    retain,
                    payload,
                } => self.client.try_publish(
                    self.settings.topic(topic_suffix),
                    qos_of(qos),
                    retain,
                    payload,
                ),
                Action::Disconnect => self.client.try_disconnect(),
                // `close` asks for nothing else.
                _ => Ok(()),
            };
            if let Err(e) = queued {
                warn!(error = %e, "could not queue the offline status; the broker's last will reports it");
                return;
            }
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
}

fn qos_of(qos: Qos) -> QoS {
    match qos {
        Qos::AtMostOnce => QoS::AtMostOnce,
        Qos::AtLeastOnce => QoS::AtLeastOnce,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                &format!("/{}", "s".repeat(crate::config::MAX_SOCKET_PATH_BYTES)),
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
