//! What the station knows about the robot (sans-IO): the latest `status`, `telemetry`,
//! `route` and camera thumbnail, the last events, a minute of presence, the track driven since
//! the station started, the mission this station uploaded and the broker link's state. Each
//! MQTT message goes in through [`StationState::on_message`] and comes out as one update for
//! the pages; [`StationState::snapshot`] is everything at once, for a page that has just
//! connected (a second tab sees what the first sees) or fell behind. Malformed payloads are
//! errors naming the topic; the state is unchanged by them.

use crate::io::remote::camera::{CameraTopicError, Thumbnail};
use crate::io::remote::telemetry::{LinkState, RouteMessage, Status, Telemetry};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;
use thiserror::Error;

/// Events kept for a new page.
pub const EVENTS_KEPT: usize = 50;
/// The presence trace covers this much of the robot's clock.
pub const TRACE_SPAN_MS: u64 = 60_000;
/// At most this many trace samples (60 s at 20 Hz telemetry).
pub const TRACE_MAX: usize = 1200;
/// At most this many track points; the oldest go first.
pub const TRACK_MAX: usize = 5000;
/// A new track point only after the robot moved this far (keeps a parked robot's track short).
pub const TRACK_STEP_M: f64 = 0.05;
/// The thesis' presence threshold, drawn over the thumbnail and the trace.
pub const DEFAULT_THRESHOLD: f64 = 0.55;

#[derive(Debug, Error)]
pub enum MessageError {
    #[error("{topic}: malformed payload: {reason}")]
    Malformed { topic: String, reason: String },
    #[error("camera: {0}")]
    Camera(#[from] CameraTopicError),
}

fn malformed(topic: &str, e: impl std::fmt::Display) -> MessageError {
    MessageError::Malformed {
        topic: topic.to_string(),
        reason: e.to_string(),
    }
}

/// A value and when the station received it.
#[derive(Clone, Debug)]
struct Stamped<T> {
    value: T,
    at: Instant,
}

/// The `events` payload as the station reads it (any kind: a newer robot may add some).
#[derive(Clone, Debug, Deserialize, Serialize)]
struct EventMsg {
    t_ms: u64,
    kind: String,
    #[serde(default)]
    detail: String,
}

/// The broker link as the station sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct Link {
    pub connected: bool,
    /// Why it is down (the last connection error), when it is.
    pub error: Option<String>,
}

/// One update for the pages: a JSON object with a `type`.
pub type Update = Value;

pub struct StationState {
    robot: String,
    threshold: f64,
    link: Link,
    status: Option<Stamped<Status>>,
    telemetry: Option<Stamped<Value>>,
    route: Option<Stamped<RouteMessage>>,
    events: VecDeque<EventMsg>,
    /// (robot t_ms, presence).
    trace: VecDeque<(u64, f64)>,
    track: VecDeque<[f64; 2]>,
    /// The local map's origin: the first position the station saw.
    origin: Option<[f64; 2]>,
    camera: Option<Stamped<Arc<Thumbnail>>>,
    mission: Option<Vec<[f64; 2]>>,
    /// Malformed messages dropped so far.
    pub dropped: u64,
}

impl StationState {
    pub fn new(robot: impl Into<String>, threshold: f64) -> Self {
        Self {
            robot: robot.into(),
            threshold,
            link: Link {
                connected: false,
                error: Some("connecting".into()),
            },
            status: None,
            telemetry: None,
            route: None,
            events: VecDeque::new(),
            trace: VecDeque::new(),
            track: VecDeque::new(),
            origin: None,
            camera: None,
            mission: None,
            dropped: 0,
        }
    }

    pub fn link(&self) -> &Link {
        &self.link
    }

    /// The latest thumbnail's JPEG and frame number.
    pub fn camera(&self) -> Option<Arc<Thumbnail>> {
        self.camera.as_ref().map(|c| c.value.clone())
    }

    pub fn set_link(&mut self, connected: bool, error: Option<String>) -> Update {
        self.link = Link { connected, error };
        self.link_json()
    }

    /// The mission this station uploaded (lat, lon), shown on every page.
    pub fn set_mission(&mut self, points: Vec<[f64; 2]>) -> Update {
        self.mission = Some(points);
        json!({"type": "mission", "points": self.mission})
    }

    /// One message on `odbot/<robot>/<suffix>`; `Ok(None)` for a topic the station ignores.
    pub fn on_message(
        &mut self,
        suffix: &str,
        payload: &[u8],
        now: Instant,
    ) -> Result<Option<Update>, MessageError> {
        let r = self.decode(suffix, payload, now);
        if r.is_err() {
            self.dropped += 1;
        }
        r
    }

    fn decode(
        &mut self,
        suffix: &str,
        payload: &[u8],
        now: Instant,
    ) -> Result<Option<Update>, MessageError> {
        match suffix {
            "status" => {
                let s: Status =
                    serde_json::from_slice(payload).map_err(|e| malformed(suffix, e))?;
                let update = json!({"type": "status", "age_ms": 0, "data": s});
                self.status = Some(Stamped { value: s, at: now });
                Ok(Some(update))
            }
            "telemetry" => {
                // Parsed as the robot's own type (so a wrong field type is refused here),
                // passed on as it came (`seq` included).
                let t: Telemetry =
                    serde_json::from_slice(payload).map_err(|e| malformed(suffix, e))?;
                let raw: Value =
                    serde_json::from_slice(payload).map_err(|e| malformed(suffix, e))?;
                self.record(&t);
                let update = json!({"type": "telemetry", "age_ms": 0, "data": raw});
                self.telemetry = Some(Stamped {
                    value: raw,
                    at: now,
                });
                Ok(Some(update))
            }
            "route" => {
                let r: RouteMessage =
                    serde_json::from_slice(payload).map_err(|e| malformed(suffix, e))?;
                if r.points.iter().any(|p| !valid(*p)) {
                    return Err(malformed(suffix, "a point is not a valid [lat, lon]"));
                }
                let update = json!({"type": "route", "age_ms": 0, "data": r});
                self.route = Some(Stamped { value: r, at: now });
                Ok(Some(update))
            }
            "events" => {
                let e: EventMsg =
                    serde_json::from_slice(payload).map_err(|e| malformed(suffix, e))?;
                let update = json!({"type": "event", "data": e});
                if self.events.len() == EVENTS_KEPT {
                    self.events.pop_front();
                }
                self.events.push_back(e);
                Ok(Some(update))
            }
            "camera" => {
                let t = Arc::new(Thumbnail::from_payload(payload)?);
                let update = json!({"type": "camera", "age_ms": 0, "data": camera_json(&t)});
                self.camera = Some(Stamped { value: t, at: now });
                Ok(Some(update))
            }
            _ => Ok(None),
        }
    }

    /// Trace and track from one telemetry snapshot.
    fn record(&mut self, t: &Telemetry) {
        if let Some(p) = t.presence.filter(|p| p.is_finite()) {
            // A robot restart turns its clock back: start the trace again.
            if self.trace.back().is_some_and(|&(last, _)| t.t_ms < last) {
                self.trace.clear();
            }
            self.trace.push_back((t.t_ms, p));
            while self.trace.len() > TRACE_MAX
                || self
                    .trace
                    .front()
                    .is_some_and(|&(first, _)| first + TRACE_SPAN_MS < t.t_ms)
            {
                self.trace.pop_front();
            }
        }
        if let Some(p) = t.position() {
            let here = [p.lat_deg, p.lon_deg];
            self.origin.get_or_insert(here);
            let moved = self
                .track
                .back()
                .is_none_or(|&last| distance_m(last, here) >= TRACK_STEP_M);
            if moved {
                if self.track.len() == TRACK_MAX {
                    self.track.pop_front();
                }
                self.track.push_back(here);
            }
        }
    }

    fn link_json(&self) -> Update {
        json!({"type": "link", "connected": self.link.connected, "error": self.link.error})
    }

    /// Everything, with the age of each part at `now`.
    pub fn snapshot(&self, now: Instant) -> Update {
        let age = |at: Instant| now.saturating_duration_since(at).as_millis() as u64;
        let online = self
            .status
            .as_ref()
            .map(|s| s.value.state == LinkState::Online);
        json!({
            "type": "snapshot",
            "robot": self.robot,
            "threshold": self.threshold,
            "link": self.link_json(),
            "status": self.status.as_ref().map(|s| json!({"age_ms": age(s.at), "data": s.value})),
            "online": online,
            "telemetry": self.telemetry.as_ref().map(|t| json!({"age_ms": age(t.at), "data": t.value})),
            "route": self.route.as_ref().map(|r| json!({"age_ms": age(r.at), "data": r.value})),
            "camera": self.camera.as_ref().map(|c| json!({"age_ms": age(c.at), "data": camera_json(&c.value)})),
            "events": self.events,
            "trace": self.trace.iter().map(|&(t, p)| json!([t, p])).collect::<Vec<_>>(),
            "track": self.track,
            "origin": self.origin,
            "mission": self.mission,
        })
    }
}

/// The thumbnail's header for the page (the JPEG itself is fetched from `/camera.jpg`).
fn camera_json(t: &Thumbnail) -> Value {
    json!({
        "frame": t.frame,
        "captured_ms": t.captured_ms,
        "presence": t.presence,
        "width": t.width,
        "height": t.height,
        "bytes": t.jpeg.len(),
    })
}

fn valid(p: [f64; 2]) -> bool {
    p[0].is_finite() && p[1].is_finite() && p[0].abs() <= 90.0 && p[1].abs() <= 180.0
}

/// Equirectangular distance: plenty for steps of centimetres.
fn distance_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    const R_M: f64 = 6_371_000.0;
    let mean_lat = ((a[0] + b[0]) / 2.0).to_radians();
    let dy = (b[0] - a[0]).to_radians() * R_M;
    let dx = (b[1] - a[1]).to_radians() * R_M * mean_lat.cos();
    dx.hypot(dy)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn telemetry(t_ms: u64, lat: f64, presence: f64) -> Vec<u8> {
        format!(
            r#"{{"t_ms":{t_ms},"seq":1,"mode":"auto","lat":{lat},"lon":32.78,"fix_quality":8,"hdop":0.9,"heading_deg":90.0,"speed_mps":0.5,"steer_deg":0.0,"presence":{presence},"avoiding":false,"waypoint_index":0,"waypoint_distance_m":3.0,"frame_age_ms":10,"latency_p50_ms":20.0,"latency_p99_ms":30.0}}"#
        )
        .into_bytes()
    }

    #[test]
    fn a_new_page_gets_everything_the_others_got() {
        let now = Instant::now();
        let mut s = StationState::new("odbot2", DEFAULT_THRESHOLD);
        s.set_link(true, None);
        s.on_message("status", br#"{"state":"online","version":"0.1.0"}"#, now)
            .expect("status");
        for i in 0..10u64 {
            let u = s
                .on_message(
                    "telemetry",
                    &telemetry(1000 + i * 100, 39.89 + i as f64 * 1e-5, 0.1),
                    now,
                )
                .expect("telemetry")
                .expect("an update");
            assert_eq!(u["type"], "telemetry");
        }
        s.on_message(
            "events",
            br#"{"t_ms":5,"kind":"failsafe","detail":"x"}"#,
            now,
        )
        .expect("event");
        s.set_mission(vec![[39.9, 32.8]]);
        let snap = s.snapshot(now + std::time::Duration::from_millis(250));
        assert_eq!(snap["online"], true);
        assert_eq!(snap["link"]["connected"], true);
        assert_eq!(snap["telemetry"]["age_ms"], 250, "ages at the snapshot");
        assert_eq!(snap["telemetry"]["data"]["seq"], 1, "passed on as it came");
        assert_eq!(snap["trace"].as_array().map(Vec::len), Some(10));
        // 1.1 m apart each: every position is a track point.
        assert_eq!(snap["track"].as_array().map(Vec::len), Some(10));
        assert_eq!(snap["origin"][0], 39.89);
        assert_eq!(snap["events"][0]["kind"], "failsafe");
        assert_eq!(snap["mission"][0][1], 32.8);
    }

    #[test]
    fn the_trace_keeps_one_minute_of_the_robots_clock() {
        let now = Instant::now();
        let mut s = StationState::new("r", DEFAULT_THRESHOLD);
        for i in 0..700u64 {
            s.on_message("telemetry", &telemetry(i * 100, 39.89, 0.5), now)
                .expect("telemetry");
        }
        let trace = s.snapshot(now)["trace"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        assert_eq!(trace.first().map(|p| p[0].clone()), Some(json!(9_900)));
        assert_eq!(trace.last().map(|p| p[0].clone()), Some(json!(69_900)));
        // A parked robot adds one track point, not 700.
        assert_eq!(s.snapshot(now)["track"].as_array().map(Vec::len), Some(1));
    }

    #[test]
    fn malformed_messages_are_errors_and_change_nothing() {
        let now = Instant::now();
        let mut s = StationState::new("r", DEFAULT_THRESHOLD);
        for (topic, payload) in [
            ("telemetry", &b"not json"[..]),
            ("telemetry", br#"{"t_ms":"soon","mode":"auto"}"#),
            ("status", br#"{"state":"sleeping","version":"1"}"#),
            ("route", br#"{"t_ms":1,"points":[[91.0,0.0]]}"#),
            ("events", br#"[1,2]"#),
            ("camera", b"ODC1"),
        ] {
            let e = s.on_message(topic, payload, now).expect_err(topic);
            assert!(e.to_string().contains(topic), "{e}");
        }
        assert_eq!(s.dropped, 6);
        let snap = s.snapshot(now);
        assert!(snap["telemetry"].is_null() && snap["status"].is_null());
        assert!(s
            .on_message("cmd/drive", b"{}", now)
            .expect("ignored")
            .is_none());
    }
}
