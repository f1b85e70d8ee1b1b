//! What the robot publishes (sans-IO): the JSON payloads of `status`, `telemetry`, `route` and
//! `events` (interfaces.md, "MQTT"), and the `RouteRecorder` that keeps the traversed route
//! within a fixed number of points. The daemon fills a `Telemetry` each control tick and puts
//! it in the link's `watch`; the MQTT task (`super::mqtt`) stamps the publish counter, encodes
//! and publishes. Operator tools and tests parse the same types back.

use crate::control::{Event, LatLon, Mode};
use serde::{Deserialize, Serialize};

/// `status` payload state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LinkState {
    Online,
    Offline,
}

/// `status` (retained, QoS 1): `{"state":"online"|"offline","version":"..."}`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Status {
    pub state: LinkState,
    pub version: String,
}

impl Status {
    /// This build's status message.
    pub fn new(state: LinkState) -> Self {
        Self {
            state,
            version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        to_json(self)
    }
}

/// The robot's state as the daemon last saw it: the body of a `telemetry` message. `None`
/// fields are `null` in JSON (unknown: no fix yet, no frame yet, no mission). Non-finite
/// numbers are written as `null` too (serde_json's rule), so a NaN never reaches an operator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// When the daemon took this snapshot (its clock: virtual in replay and sim).
    pub t_ms: u64,
    pub mode: Mode,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    /// GGA fix quality (0 no fix, 1 GPS, 2 DGPS, 4 RTK fixed, ...).
    pub fix_quality: Option<u8>,
    pub hdop: Option<f64>,
    pub heading_deg: Option<f64>,
    /// The speed and steering angle last commanded to the motors.
    pub speed_mps: Option<f64>,
    pub steer_deg: Option<f64>,
    /// Obstacle presence of the latest frame, 0..1.
    pub presence: Option<f64>,
    pub avoiding: bool,
    pub waypoint_index: Option<usize>,
    pub waypoint_distance_m: Option<f64>,
    /// Age of the latest camera frame when the snapshot was taken.
    pub frame_age_ms: Option<u64>,
    /// Capture-to-presence latency percentiles over the daemon's recent window.
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
}

impl Telemetry {
    /// A snapshot that knows nothing but the time and the mode.
    pub fn unknown(t_ms: u64, mode: Mode) -> Self {
        Self {
            t_ms,
            mode,
            lat: None,
            lon: None,
            fix_quality: None,
            hdop: None,
            heading_deg: None,
            speed_mps: None,
            steer_deg: None,
            presence: None,
            avoiding: false,
            waypoint_index: None,
            waypoint_distance_m: None,
            frame_age_ms: None,
            latency_p50_ms: None,
            latency_p99_ms: None,
        }
    }

    /// The position, if both coordinates are known and valid.
    pub fn position(&self) -> Option<LatLon> {
        let p = LatLon::new(self.lat?, self.lon?);
        p.is_valid().then_some(p)
    }
}

/// The fields every `telemetry` message carries (interfaces.md, the MQTT table).
pub const FIELDS: [&str; 17] = [
    "t_ms",
    "seq",
    "mode",
    "lat",
    "lon",
    "fix_quality",
    "hdop",
    "heading_deg",
    "speed_mps",
    "steer_deg",
    "presence",
    "avoiding",
    "waypoint_index",
    "waypoint_distance_m",
    "frame_age_ms",
    "latency_p50_ms",
    "latency_p99_ms",
];

/// A `telemetry` message: the snapshot plus `seq`, the link's publish counter (from 1, one per
/// telemetry message the link tried to publish while connected), so an operator sees gaps.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TelemetryMessage<'a> {
    pub seq: u64,
    #[serde(flatten)]
    pub telemetry: &'a Telemetry,
}

impl TelemetryMessage<'_> {
    pub fn to_json(&self) -> Vec<u8> {
        to_json(self)
    }
}

/// A `route` message: `{"t_ms","points":[[lat,lon],...]}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RouteMessage {
    pub t_ms: u64,
    pub points: Vec<[f64; 2]>,
}

impl RouteMessage {
    /// Coordinates are rounded to 1e-7 degrees (about 1 cm), which keeps a 1000-point route
    /// near 25 kB instead of 40 kB with all 17 digits.
    pub fn new(t_ms: u64, points: &[LatLon]) -> Self {
        let round = |d: f64| (d * 1e7).round() / 1e7;
        Self {
            t_ms,
            points: points
                .iter()
                .map(|p| [round(p.lat_deg), round(p.lon_deg)])
                .collect(),
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        to_json(self)
    }
}

/// An `events` payload: `{"t_ms","kind","detail"}`.
pub fn event_json(event: &Event) -> Vec<u8> {
    to_json(event)
}

fn to_json<T: Serialize + ?Sized>(value: &T) -> Vec<u8> {
    // These types hold only strings, integers, floats and options: serialising them into
    // memory cannot fail (serde_json writes non-finite floats as null).
    serde_json::to_vec(value).unwrap_or_else(|_| b"{}".to_vec())
}

/// The traversed route, bounded. Every `stride`-th accepted sample is kept; when the kept list
/// reaches `max_points - 1`, every other kept point is dropped (the first always stays) and
/// the stride doubles, so the kept points stay evenly spaced in sample count and the memory
/// stays fixed however long the mission. The latest accepted sample is always appended, so
/// the route ends where the robot is: at most `max_points` points in all.
///
/// A sample closer than `min_step_m` to the previous accepted one is ignored, so a robot
/// standing still for an hour does not spend the route's resolution on one spot. Invalid
/// positions (NaN, latitude beyond 90 deg) are ignored.
#[derive(Clone, Debug)]
pub struct RouteRecorder {
    max_points: usize,
    min_step_m: f64,
    stride: u64,
    accepted: u64,
    kept: Vec<LatLon>,
    latest: Option<LatLon>,
}

impl RouteRecorder {
    /// `max_points` is at least 2 (start and the latest position).
    pub fn new(max_points: usize, min_step_m: f64) -> Self {
        let max_points = max_points.max(2);
        Self {
            max_points,
            min_step_m: if min_step_m.is_finite() {
                min_step_m.max(0.0)
            } else {
                0.0
            },
            stride: 1,
            accepted: 0,
            kept: Vec::with_capacity(max_points),
            latest: None,
        }
    }

    /// Records a position; false when it was ignored (invalid or too close to the last one).
    pub fn record(&mut self, p: LatLon) -> bool {
        if !p.is_valid() {
            return false;
        }
        if let Some(last) = self.latest {
            if approx_distance_m(last, p) < self.min_step_m {
                return false;
            }
        }
        self.latest = Some(p);
        if self.accepted.is_multiple_of(self.stride) {
            self.kept.push(p);
            if self.kept.len() >= self.max_points - 1 {
                let mut i = 0;
                self.kept.retain(|_| {
                    i += 1;
                    i % 2 == 1
                });
                self.stride *= 2;
            }
        }
        self.accepted += 1;
        true
    }

    /// The route from the first accepted sample to the latest.
    pub fn points(&self) -> Vec<LatLon> {
        let mut out = self.kept.clone();
        if let Some(l) = self.latest {
            if out.last() != Some(&l) {
                out.push(l);
            }
        }
        out
    }

    /// Samples accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }
}

/// Equirectangular distance: exact enough for the centimetre-to-metre steps it is used for.
fn approx_distance_m(a: LatLon, b: LatLon) -> f64 {
    const R_M: f64 = 6_371_000.0;
    let mean_lat = ((a.lat_deg + b.lat_deg) / 2.0).to_radians();
    let dy = (b.lat_deg - a.lat_deg).to_radians() * R_M;
    let dx = (b.lon_deg - a.lon_deg).to_radians() * R_M * mean_lat.cos();
    dx.hypot(dy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::EventKind;
    use serde_json::Value;

    #[test]
    fn status_json_matches_the_contract() {
        let v: Value =
            serde_json::from_slice(&Status::new(LinkState::Offline).to_json()).unwrap_or_default();
        assert_eq!(v["state"], "offline");
        assert_eq!(v["version"], env!("CARGO_PKG_VERSION"));
        let back: Result<Status, _> =
            serde_json::from_slice(br#"{"state":"online","version":"x"}"#);
        assert_eq!(back.ok().map(|s| s.state), Some(LinkState::Online));
    }

    #[test]
    fn telemetry_has_every_contract_field_with_null_where_unknown() {
        let mut t = Telemetry::unknown(1_700_000_000_000, Mode::Auto);
        t.lat = Some(52.5);
        t.heading_deg = Some(f64::NAN);
        let v: Value = serde_json::from_slice(
            &TelemetryMessage {
                seq: 7,
                telemetry: &t,
            }
            .to_json(),
        )
        .unwrap_or_default();
        let obj = v.as_object().cloned().unwrap_or_default();
        for f in FIELDS {
            assert!(obj.contains_key(f), "missing {f}: {v}");
        }
        assert_eq!(obj.len(), FIELDS.len(), "no extra fields: {v}");
        assert_eq!(v["seq"], 7);
        assert_eq!(v["mode"], "auto");
        assert_eq!(v["lat"], 52.5);
        assert_eq!(v["lon"], Value::Null);
        assert_eq!(v["heading_deg"], Value::Null, "NaN is written as null");
        assert_eq!(v["avoiding"], false);
    }

    #[test]
    fn position_needs_both_coordinates_and_a_valid_value() {
        let mut t = Telemetry::unknown(0, Mode::Hold);
        t.lat = Some(52.0);
        assert_eq!(t.position(), None);
        t.lon = Some(13.0);
        assert_eq!(t.position(), Some(LatLon::new(52.0, 13.0)));
        t.lat = Some(f64::NAN);
        assert_eq!(t.position(), None);
    }

    #[test]
    fn event_json_matches_the_contract() {
        let e = Event {
            t_ms: 5,
            kind: EventKind::CommandRejected,
            detail: "cmd/drive: bad".into(),
        };
        let v: Value = serde_json::from_slice(&event_json(&e)).unwrap_or_default();
        assert_eq!(v["t_ms"], 5);
        assert_eq!(v["kind"], "command_rejected");
        assert_eq!(v["detail"], "cmd/drive: bad");
    }

    #[test]
    fn route_json_is_lat_lon_pairs_rounded_to_a_centimetre() {
        let m = RouteMessage::new(9, &[LatLon::new(52.123_456_789, 13.000_000_04)]);
        let v: Value = serde_json::from_slice(&m.to_json()).unwrap_or_default();
        assert_eq!(v["t_ms"], 9);
        assert_eq!(v["points"][0][0], 52.123_456_8);
        assert_eq!(v["points"][0][1], 13.0);
    }

    fn track(i: u64) -> LatLon {
        // 1e-5 deg of latitude is about 1.1 m.
        LatLon::new(52.0 + i as f64 * 1e-5, 13.0)
    }

    #[test]
    fn route_is_decimated_to_at_most_max_points_from_start_to_latest() {
        let mut r = RouteRecorder::new(1000, 0.0);
        let n = 100_000;
        for i in 0..n {
            assert!(r.record(track(i)));
        }
        let pts = r.points();
        assert!(pts.len() <= 1000, "{} points", pts.len());
        assert!(pts.len() >= 500, "not decimated too far: {}", pts.len());
        assert_eq!(pts[0], track(0), "starts at the start");
        assert_eq!(
            pts[pts.len() - 1],
            track(n - 1),
            "ends at the latest position"
        );
        // Evenly spaced in sample count (all but the appended latest point).
        let step = pts[1].lat_deg - pts[0].lat_deg;
        for w in pts[..pts.len() - 1].windows(2) {
            assert!(((w[1].lat_deg - w[0].lat_deg) - step).abs() < 1e-9);
        }
        assert_eq!(r.accepted(), n);
    }

    #[test]
    fn a_short_route_is_kept_whole() {
        let mut r = RouteRecorder::new(1000, 0.0);
        for i in 0..10 {
            r.record(track(i));
        }
        assert_eq!(r.points(), (0..10).map(track).collect::<Vec<_>>());
    }

    #[test]
    fn standing_still_and_invalid_positions_add_nothing() {
        let mut r = RouteRecorder::new(1000, 0.5);
        assert!(r.record(track(0)));
        for _ in 0..1000 {
            assert!(!r.record(LatLon::new(52.0 + 1e-6, 13.0)), "0.11 m step");
        }
        assert!(!r.record(LatLon::new(f64::NAN, 13.0)));
        assert!(!r.record(LatLon::new(95.0, 13.0)));
        assert!(r.record(track(1)));
        assert_eq!(r.points(), vec![track(0), track(1)]);
    }
}
