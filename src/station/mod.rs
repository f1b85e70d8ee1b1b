//! `odbot station`: the operator's station, a small web server for the operator's laptop.
//! It keeps one MQTT connection to the robot's broker (subscribed to `odbot/<robot>/`
//! status, telemetry, route, events and camera), keeps the latest of everything in
//! [`state::StationState`], serves one page (HTML, CSS and JS built into the binary) and
//! pushes every update to each open page as server-sent events; the page's buttons and keys
//! come back as `POST /cmd` and go out as the robot's `cmd/...` messages. Design, protocol and
//! measurements: docs/station.md.
//!
//! Queues: the updates to the pages are a `broadcast` of `UPDATES_CAPACITY`; a page that falls
//! behind loses the oldest and is sent a fresh snapshot instead, so a slow tab never slows the
//! station or another tab. The MQTT client's request queue holds `REQUEST_CAPACITY` commands;
//! a command is refused (HTTP 503, shown on the page) while the broker link is down rather
//! than queued, so no drive command is delivered late after a reconnect.

pub mod command;
mod page;
pub mod state;

use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use state::StationState;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// Updates waiting for the slowest page; past this it gets a snapshot instead.
pub const UPDATES_CAPACITY: usize = 256;
/// Commands waiting for the MQTT event loop (a full queue refuses the command: HTTP 503).
const REQUEST_CAPACITY: usize = 64;
/// Largest `POST /cmd` body (a 100-waypoint upload is about 5 kB).
const MAX_BODY_BYTES: usize = 64 * 1024;
/// Reconnect delays to the broker.
const RECONNECT_MIN: Duration = Duration::from_millis(200);
const RECONNECT_MAX: Duration = Duration::from_secs(2);

/// Where to connect and listen.
#[derive(Clone)]
pub struct StationSettings {
    pub broker_host: String,
    pub broker_port: u16,
    pub robot_id: String,
    pub listen: SocketAddr,
    pub username: Option<String>,
    pub password: Option<String>,
    pub threshold: f64,
}

impl std::fmt::Debug for StationSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the password.
        f.debug_struct("StationSettings")
            .field("broker_host", &self.broker_host)
            .field("broker_port", &self.broker_port)
            .field("robot_id", &self.robot_id)
            .field("listen", &self.listen)
            .field("username", &self.username)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Error)]
pub enum StationError {
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("http server: {0}")]
    Serve(#[source] std::io::Error),
    #[error("robot id {0:?} must be non-empty, without '/', '+', '#' or spaces")]
    RobotId(String),
}

/// What the handlers share.
struct Shared {
    robot: String,
    state: Mutex<StationState>,
    updates: broadcast::Sender<Arc<str>>,
    client: AsyncClient,
    /// Drive command numbers: milliseconds since the epoch at start, then +1 each, so a
    /// restarted station's commands are never older than its last (the robot refuses those).
    seq: std::sync::atomic::AtomicU64,
    /// Ends the pages' event streams on shutdown (the server waits for every connection).
    cancel: CancellationToken,
}

impl Shared {
    /// The state, even if a handler panicked while holding it (it is only ever replaced
    /// whole, field by field, so it stays consistent).
    fn state(&self) -> std::sync::MutexGuard<'_, StationState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn push(&self, update: state::Update) {
        // No page open: nobody to tell, not an error.
        let _ = self.updates.send(Arc::from(update.to_string()));
    }
}

/// Runs the station until `cancel`: the broker link and the web server. `ready` gets the
/// address actually bound (for `--listen 127.0.0.1:0`).
pub async fn run(
    settings: StationSettings,
    cancel: CancellationToken,
    ready: Option<tokio::sync::oneshot::Sender<SocketAddr>>,
) -> Result<(), StationError> {
    let id = &settings.robot_id;
    if id.is_empty()
        || id
            .chars()
            .any(|c| matches!(c, '/' | '+' | '#') || c.is_control() || c.is_whitespace())
    {
        return Err(StationError::RobotId(id.clone()));
    }
    let client_id = format!("odbot-station-{id}-{}", std::process::id());
    let mut options = MqttOptions::new(
        client_id,
        settings.broker_host.clone(),
        settings.broker_port,
    );
    options.set_keep_alive(Duration::from_secs(5));
    options.set_clean_session(true);
    options.set_max_packet_size(1 << 20, 1 << 20);
    if let Some(user) = &settings.username {
        options.set_credentials(user.clone(), settings.password.clone().unwrap_or_default());
    }
    let (client, eventloop) = AsyncClient::new(options, REQUEST_CAPACITY);
    let (updates, _) = broadcast::channel(UPDATES_CAPACITY);
    let start_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0);
    let shared = Arc::new(Shared {
        robot: id.clone(),
        state: Mutex::new(StationState::new(id.clone(), settings.threshold)),
        updates,
        client,
        seq: std::sync::atomic::AtomicU64::new(start_ms),
        cancel: cancel.clone(),
    });

    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .map_err(|source| StationError::Listen {
            addr: settings.listen,
            source,
        })?;
    let bound = listener.local_addr().map_err(StationError::Serve)?;
    tracing::info!(
        listen = %bound,
        broker = %format!("{}:{}", settings.broker_host, settings.broker_port),
        robot = %id,
        "station: open http://{bound}/"
    );
    if let Some(ready) = ready {
        let _ = ready.send(bound);
    }

    let link = tokio::spawn(mqtt_link(eventloop, shared.clone(), cancel.clone()));
    let app = Router::new()
        .route("/", get(page::index))
        .route("/station.js", get(page::script))
        .route("/station.css", get(page::style))
        .route("/events", get(events))
        .route("/camera.jpg", get(camera))
        .route("/cmd", post(cmd))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(shared.clone());
    let stop = cancel.clone();
    let served = axum::serve(listener, app)
        .with_graceful_shutdown(async move { stop.cancelled().await })
        .await;
    cancel.cancel();
    let _ = link.await;
    let _ = shared.client.try_disconnect();
    served.map_err(StationError::Serve)
}

/// The broker link: polls rumqttc (which reconnects on the next poll after an error), subscribes
/// after every connect (clean session: the broker forgets subscriptions), feeds the state.
async fn mqtt_link(
    mut eventloop: rumqttc::EventLoop,
    shared: Arc<Shared>,
    cancel: CancellationToken,
) {
    let prefix = format!("odbot/{}/", shared.robot);
    let mut delay = RECONNECT_MIN;
    let mut warned_malformed = 0u64;
    loop {
        let polled = tokio::select! {
            _ = cancel.cancelled() => return,
            p = eventloop.poll() => p,
        };
        match polled {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                delay = RECONNECT_MIN;
                tracing::info!("station: broker connected");
                // The camera at QoS 0: the broker may drop thumbnails for a slow station
                // rather than queue them (the robot publishes them at QoS 1 for its own flow
                // control only).
                let topics = [
                    ("status", QoS::AtLeastOnce),
                    ("telemetry", QoS::AtMostOnce),
                    ("route", QoS::AtLeastOnce),
                    ("events", QoS::AtLeastOnce),
                    ("camera", QoS::AtMostOnce),
                ];
                for (suffix, qos) in topics {
                    if let Err(e) = shared
                        .client
                        .try_subscribe(format!("{prefix}{suffix}"), qos)
                    {
                        tracing::warn!(error = %e, topic = suffix, "station: subscribe not queued");
                    }
                }
                let u = shared.state().set_link(true, None);
                shared.push(u);
            }
            Ok(Event::Incoming(Packet::Publish(p))) => {
                let Some(suffix) = p.topic.strip_prefix(&prefix) else {
                    continue;
                };
                let result = shared
                    .state()
                    .on_message(suffix, &p.payload, Instant::now());
                match result {
                    Ok(Some(u)) => shared.push(u),
                    Ok(None) => {}
                    Err(e) => {
                        // A flood of garbage gets one line per 100, not one each.
                        if warned_malformed.is_multiple_of(100) {
                            tracing::warn!(error = %e, dropped = warned_malformed + 1, "station: message dropped");
                        }
                        warned_malformed += 1;
                    }
                }
            }
            Ok(_) => {}
            Err(e) => {
                let reason = e.to_string();
                let was_up = shared.state().link().connected;
                if was_up {
                    tracing::warn!(%reason, "station: broker link lost; reconnecting");
                }
                let u = shared.state().set_link(false, Some(reason));
                shared.push(u);
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    _ = tokio::time::sleep(delay) => {}
                }
                delay = (delay * 2).min(RECONNECT_MAX);
            }
        }
    }
}

/// `GET /events`: a snapshot, then every update; a fresh snapshot after falling behind.
async fn events(State(shared): State<Arc<Shared>>) -> impl IntoResponse {
    // Subscribe before the snapshot: nothing between the two is missed (a duplicate is
    // harmless, the page keys its trace by the robot's time).
    let rx = shared.updates.subscribe();
    let first = shared.state().snapshot(Instant::now()).to_string();
    let stream = futures_util::stream::unfold(
        (Some(first), rx, shared),
        |(pending, mut rx, shared)| async move {
            if let Some(first) = pending {
                return Some((
                    Ok::<_, std::convert::Infallible>(SseEvent::default().data(first)),
                    (None, rx, shared),
                ));
            }
            let next = tokio::select! {
                _ = shared.cancel.cancelled() => return None,
                next = rx.recv() => next,
            };
            let data = match next {
                Ok(u) => u.to_string(),
                Err(broadcast::error::RecvError::Lagged(_)) => {
                    shared.state().snapshot(Instant::now()).to_string()
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            };
            Some((Ok(SseEvent::default().data(data)), (None, rx, shared)))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(2)))
}

/// `GET /camera.jpg`: the latest thumbnail (404 before the first).
async fn camera(State(shared): State<Arc<Shared>>) -> Response {
    match shared.state().camera() {
        Some(t) => (
            [
                (header::CONTENT_TYPE, "image/jpeg".to_string()),
                (header::CACHE_CONTROL, "no-store".to_string()),
                (
                    header::HeaderName::from_static("x-frame"),
                    t.frame.to_string(),
                ),
            ],
            t.jpeg.clone(),
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, "no thumbnail yet").into_response(),
    }
}

/// `POST /cmd`: one command from the page. A request from another origin (a web page the
/// operator happens to have open, posting to localhost) is refused: only this station's own
/// page may drive the robot.
async fn cmd(
    State(shared): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    if let Some(origin) = headers.get(header::ORIGIN) {
        let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
        let same = origin
            .to_str()
            .ok()
            .and_then(|o| o.split_once("://").map(|(_, rest)| rest))
            .zip(host)
            .is_some_and(|(o, h)| o == h);
        if !same {
            return (
                StatusCode::FORBIDDEN,
                "commands only from the station's own page",
            )
                .into_response();
        }
    }
    let seq = shared
        .seq
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let (cmd, out) = match command::decode(&body, seq) {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!(error = %e, "station: bad command from the page");
            return (StatusCode::BAD_REQUEST, e.to_string()).into_response();
        }
    };
    if !shared.state().link().connected {
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            "broker link down: not sent",
        )
            .into_response();
    }
    let qos = if out.at_least_once {
        QoS::AtLeastOnce
    } else {
        QoS::AtMostOnce
    };
    let topic = format!("odbot/{}/{}", shared.robot, out.suffix);
    if let Err(e) = shared.client.try_publish(topic, qos, false, out.payload) {
        return (StatusCode::SERVICE_UNAVAILABLE, format!("not sent: {e}")).into_response();
    }
    if let command::PageCommand::Waypoints { points } = cmd {
        let u = shared.state().set_mission(points);
        shared.push(u);
    }
    (StatusCode::OK, "sent").into_response()
}
