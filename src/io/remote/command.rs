//! Operator command decoding (sans-IO): the payload of one `odbot/<id>/cmd/...` message in, a
//! `crate::control::Command` or a typed `Rejection` out. The MQTT task (`super::mqtt`) calls it
//! for every message it receives, replay calls it for the `commands.jsonl` of a fixture; neither
//! the controller nor the broker link repeats any of these checks.
//!
//! Payloads (interfaces.md, "MQTT"):
//! - `cmd/drive`: `{"speed_mps":x,"steer_deg":y,"ttl_ms":500,"seq":n}`, `ttl_ms` and `seq`
//!   optional (`seq` a whole number >= 0; the controller refuses one older than the last).
//! - `cmd/mode`: `auto`, `manual` or `hold`, as a bare word or a JSON string.
//! - `cmd/estop`: `engage` or `release`, as a bare word or a JSON string.
//! - `cmd/estop/release`: `release`: the release on a topic of its own, so a broker ACL can
//!   give it to a different role than driving (a broker ACL sees topics, not payloads). With
//!   `mqtt.release_on_own_topic` a `release` on `cmd/estop` is refused: only the role that
//!   may write `cmd/estop/release` can clear a latch.
//! - `cmd/waypoints`: `[{"lat":..,"lon":..}, ...]`, replacing the mission.
//! - `cmd/heartbeat`: any payload: the operator's station is alive (needed in manual mode).
//!
//! What is clamped and what is rejected. A value that is finite and within a sane bound but
//! above the configured limit is clamped to the limit (interfaces.md: "speeds and steering are
//! clamped"), because an operator asking for "full speed" with a large number means the limit.
//! A value beyond the sane bound is not a request anyone meant, it is a bug or an attack (a
//! unit mix-up such as mm/s for m/s, a swapped field): it is rejected and changes nothing.
//!
//! | Field | Clamped | Rejected |
//! | --- | --- | --- |
//! | `speed_mps` | to `[-max_reverse_mps, max_speed_mps]` | `NaN`, `Infinity`, `1e999` (malformed JSON); `|v|` above `ABSURD_FACTOR` (10) x the larger of the two speed limits |
//! | `steer_deg` | to `[-max_steer_deg, max_steer_deg]` | as speed; `|s|` above 10 x `max_steer_deg` or above 90 deg (no front-wheel angle) |
//! | `ttl_ms` | down to `max_ttl_ms` (a shorter life is always the safe side) | 0, negative, fractional, not a number |
//! | waypoints | never | more than `max_waypoints`; lat/lon non-finite or outside [-90, 90] / [-180, 180]; farther than `max_waypoint_distance_m` from the mission origin (swapped lat/lon, a typo in a degree) |
//!
//! Unknown fields are rejected too: a misspelt `ttl` would otherwise silently fall back to the
//! default lifetime. An empty waypoint list is accepted: it clears the mission (the robot then
//! stops in auto mode).

use crate::control::controller::Limits;
use crate::control::{Command, Enu, LatLon, LocalFrame, Mode};
use serde_json::{Map, Value};
use thiserror::Error;

/// Above this multiple of the configured limit a speed or steering angle is rejected instead of
/// clamped.
pub const ABSURD_FACTOR: f64 = 10.0;

/// A steering angle beyond this is no front-wheel angle at all, whatever the limits say.
pub const ABSURD_STEER_DEG: f64 = 90.0;

/// Everything decoding needs to know about the robot: the mission frame, the limits and the
/// bounds of what an operator may ask for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecodeContext {
    /// The local frame waypoints are converted into (the mission's origin).
    pub frame: LocalFrame,
    /// The limits speeds and steering angles are clamped to.
    pub limits: Limits,
    /// Lifetime of a drive command that does not carry `ttl_ms`.
    pub default_ttl_ms: u64,
    /// Longer lifetimes are clamped down to this.
    pub max_ttl_ms: u64,
    /// Longest waypoint list accepted.
    pub max_waypoints: usize,
    /// Waypoints farther than this from the frame origin are rejected.
    pub max_waypoint_distance_m: f64,
    /// An e-stop release is accepted only on `cmd/estop/release`.
    pub release_on_own_topic: bool,
}

impl DecodeContext {
    /// A context with the documented defaults: ttl 500 ms (at most 1 s), at most 1000
    /// waypoints within 20 km of the origin.
    pub fn new(frame: LocalFrame, limits: Limits) -> Self {
        Self {
            frame,
            limits,
            default_ttl_ms: 500,
            max_ttl_ms: crate::control::controller::MAX_MANUAL_TTL_MS,
            max_waypoints: 1_000,
            max_waypoint_distance_m: 20_000.0,
            release_on_own_topic: false,
        }
    }
}

/// Why a command was refused. The text is what `command_rejected` carries in `detail`.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum Rejection {
    #[error("unknown command topic cmd/{0}")]
    UnknownTopic(String),
    #[error("payload is not UTF-8 (byte {valid_up_to} is invalid)")]
    NotUtf8 { valid_up_to: usize },
    #[error("malformed JSON: {0}")]
    MalformedJson(String),
    #[error("{field}: expected {expected}, got {got}")]
    WrongType {
        field: String,
        expected: &'static str,
        got: &'static str,
    },
    #[error("missing field {0}")]
    MissingField(String),
    #[error("unknown field {0}")]
    UnknownField(String),
    #[error("{field} = {value} is out of range ({bound})")]
    OutOfRange {
        field: String,
        value: String,
        bound: String,
    },
    #[error("unknown mode {0:?}: expected auto, manual or hold")]
    UnknownMode(String),
    #[error("mode estop cannot be requested on cmd/mode: publish engage on cmd/estop")]
    EstopViaMode,
    #[error("unknown e-stop action {0:?}: expected engage or release")]
    UnknownEstopAction(String),
    #[error("e-stop release is accepted only on cmd/estop/release (mqtt.release_on_own_topic)")]
    ReleaseOnOwnTopic,
    #[error("cmd/estop/release takes only release, got {0:?}")]
    NotARelease(String),
    #[error("{count} waypoints: at most {max} accepted")]
    TooManyWaypoints { count: usize, max: usize },
    #[error("waypoint {index}: lat {lat_deg}, lon {lon_deg} is not a valid position (lat in [-90, 90], lon in [-180, 180])")]
    LatLonOutOfRange {
        index: usize,
        lat_deg: f64,
        lon_deg: f64,
    },
    #[error("waypoint {index}: {distance_m:.0} m from the mission origin, at most {max_m:.0} m accepted")]
    WaypointTooFar {
        index: usize,
        distance_m: f64,
        max_m: f64,
    },
}

/// Decodes the payload of `odbot/<id>/cmd/<topic_suffix>` (`topic_suffix` is `drive`, `mode`,
/// `estop`, `estop/release`, `waypoints` or `heartbeat`).
pub fn decode(
    topic_suffix: &str,
    payload: &[u8],
    ctx: &DecodeContext,
) -> Result<Command, Rejection> {
    // The topic is checked first so an unknown topic is reported as such whatever it carries.
    if !matches!(
        topic_suffix,
        "drive" | "mode" | "estop" | "estop/release" | "waypoints" | "heartbeat"
    ) {
        return Err(Rejection::UnknownTopic(topic_suffix.to_string()));
    }
    if topic_suffix == "heartbeat" {
        // Any payload: only its arrival matters.
        return Ok(Command::Heartbeat);
    }
    let text = std::str::from_utf8(payload).map_err(|e| Rejection::NotUtf8 {
        valid_up_to: e.valid_up_to(),
    })?;
    match topic_suffix {
        "drive" => decode_drive(text, ctx),
        "mode" => decode_mode(text),
        "estop" => match decode_estop(text)? {
            Command::EstopRelease if ctx.release_on_own_topic => Err(Rejection::ReleaseOnOwnTopic),
            c => Ok(c),
        },
        "estop/release" => match decode_estop(text) {
            Ok(Command::EstopRelease) => Ok(Command::EstopRelease),
            _ => Err(Rejection::NotARelease(text.trim().to_string())),
        },
        _ => decode_waypoints(text, ctx),
    }
}

fn parse_json(text: &str) -> Result<Value, Rejection> {
    serde_json::from_str(text).map_err(|e| Rejection::MalformedJson(e.to_string()))
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn as_object<'a>(v: &'a Value, field: &str) -> Result<&'a Map<String, Value>, Rejection> {
    v.as_object().ok_or_else(|| Rejection::WrongType {
        field: field.to_string(),
        expected: "an object",
        got: type_name(v),
    })
}

fn check_fields(obj: &Map<String, Value>, prefix: &str, known: &[&str]) -> Result<(), Rejection> {
    match obj.keys().find(|k| !known.contains(&k.as_str())) {
        Some(k) => Err(Rejection::UnknownField(format!("{prefix}{k}"))),
        None => Ok(()),
    }
}

/// A required finite number.
fn number(obj: &Map<String, Value>, key: &str, field: &str) -> Result<f64, Rejection> {
    let v = obj
        .get(key)
        .ok_or_else(|| Rejection::MissingField(field.to_string()))?;
    let x = v.as_f64().ok_or_else(|| Rejection::WrongType {
        field: field.to_string(),
        expected: "a number",
        got: type_name(v),
    })?;
    // Always finite: serde_json refuses `NaN`, `Infinity` and overflowing literals such as
    // `1e999` as malformed JSON. The range checks below also reject NaN and infinities, so
    // no other number source could smuggle one through.
    Ok(x)
}

fn decode_drive(text: &str, ctx: &DecodeContext) -> Result<Command, Rejection> {
    let v = parse_json(text)?;
    let obj = as_object(&v, "drive")?;
    check_fields(obj, "", &["speed_mps", "steer_deg", "ttl_ms", "seq"])?;
    let limits = &ctx.limits;

    let speed_mps = number(obj, "speed_mps", "speed_mps")?;
    let speed_bound = ABSURD_FACTOR * limits.max_speed_mps.max(limits.max_reverse_mps);
    if speed_mps.is_nan() || speed_mps.abs() > speed_bound {
        return Err(Rejection::OutOfRange {
            field: "speed_mps".into(),
            value: speed_mps.to_string(),
            bound: format!("|speed_mps| <= {speed_bound} (10x the speed limit)"),
        });
    }

    let steer_deg = number(obj, "steer_deg", "steer_deg")?;
    let steer_bound = (ABSURD_FACTOR * limits.max_steer_deg).min(ABSURD_STEER_DEG);
    if steer_deg.is_nan() || steer_deg.abs() > steer_bound {
        return Err(Rejection::OutOfRange {
            field: "steer_deg".into(),
            value: steer_deg.to_string(),
            bound: format!("|steer_deg| <= {steer_bound}"),
        });
    }

    let ttl_ms = match obj.get("ttl_ms") {
        None => ctx.default_ttl_ms,
        Some(v) => {
            let ttl = v.as_u64().ok_or_else(|| match v {
                Value::Number(_) => Rejection::OutOfRange {
                    field: "ttl_ms".into(),
                    value: v.to_string(),
                    bound: "a whole number of milliseconds >= 1".into(),
                },
                _ => Rejection::WrongType {
                    field: "ttl_ms".into(),
                    expected: "a number",
                    got: type_name(v),
                },
            })?;
            if ttl == 0 {
                return Err(Rejection::OutOfRange {
                    field: "ttl_ms".into(),
                    value: "0".into(),
                    bound: "a whole number of milliseconds >= 1".into(),
                });
            }
            ttl.min(ctx.max_ttl_ms)
        }
    };

    let seq = match obj.get("seq") {
        None => None,
        Some(v) => Some(v.as_u64().ok_or_else(|| match v {
            Value::Number(_) => Rejection::OutOfRange {
                field: "seq".into(),
                value: v.to_string(),
                bound: "a whole number >= 0".into(),
            },
            _ => Rejection::WrongType {
                field: "seq".into(),
                expected: "a number",
                got: type_name(v),
            },
        })?),
    };

    let clamped = limits.clamp(crate::control::MotorCommand {
        speed_mps,
        steer_deg,
    });
    Ok(Command::Drive {
        speed_mps: clamped.speed_mps,
        steer_deg: clamped.steer_deg,
        ttl_ms: Some(ttl_ms),
        seq,
    })
}

/// A bare word (`mosquitto_pub -m auto`) or a JSON string (`"auto"`), surrounding whitespace
/// ignored (`mosquitto_pub -f` and `-l` keep a trailing newline).
fn word(text: &str) -> Result<String, Rejection> {
    let t = text.trim();
    if t.starts_with('"') {
        return match parse_json(t)? {
            Value::String(s) => Ok(s.trim().to_string()),
            other => Err(Rejection::WrongType {
                field: "payload".into(),
                expected: "a string",
                got: type_name(&other),
            }),
        };
    }
    if t.starts_with(['{', '[']) {
        let v = parse_json(t)?;
        return Err(Rejection::WrongType {
            field: "payload".into(),
            expected: "a string",
            got: type_name(&v),
        });
    }
    Ok(t.to_string())
}

fn decode_mode(text: &str) -> Result<Command, Rejection> {
    let w = word(text)?;
    if w == "estop" {
        return Err(Rejection::EstopViaMode);
    }
    Mode::parse_request(&w)
        .map(Command::SetMode)
        .ok_or(Rejection::UnknownMode(w))
}

fn decode_estop(text: &str) -> Result<Command, Rejection> {
    match word(text)?.as_str() {
        "engage" => Ok(Command::EstopEngage),
        "release" => Ok(Command::EstopRelease),
        other => Err(Rejection::UnknownEstopAction(other.to_string())),
    }
}

fn decode_waypoints(text: &str, ctx: &DecodeContext) -> Result<Command, Rejection> {
    let v = parse_json(text)?;
    let list = v.as_array().ok_or_else(|| Rejection::WrongType {
        field: "waypoints".into(),
        expected: "an array",
        got: type_name(&v),
    })?;
    if list.len() > ctx.max_waypoints {
        return Err(Rejection::TooManyWaypoints {
            count: list.len(),
            max: ctx.max_waypoints,
        });
    }
    let mut out = Vec::with_capacity(list.len());
    for (index, item) in list.iter().enumerate() {
        let field = format!("waypoints[{index}]");
        let obj = as_object(item, &field)?;
        check_fields(obj, &format!("{field}."), &["lat", "lon"])?;
        let lat_deg = number(obj, "lat", &format!("{field}.lat"))?;
        let lon_deg = number(obj, "lon", &format!("{field}.lon"))?;
        let p = LatLon::new(lat_deg, lon_deg);
        if !p.is_valid() {
            return Err(Rejection::LatLonOutOfRange {
                index,
                lat_deg,
                lon_deg,
            });
        }
        let enu = ctx.frame.to_enu(p);
        let distance_m = enu.distance_m(Enu::default());
        // A NaN distance (cannot happen for a valid position) is rejected too.
        if distance_m.is_nan() || distance_m > ctx.max_waypoint_distance_m {
            return Err(Rejection::WaypointTooFar {
                index,
                distance_m,
                max_m: ctx.max_waypoint_distance_m,
            });
        }
        out.push(enu);
    }
    Ok(Command::Waypoints(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> DecodeContext {
        DecodeContext::new(LocalFrame::new(LatLon::new(52.0, 13.0)), Limits::default())
    }

    fn dec(topic: &str, payload: &str) -> Result<Command, Rejection> {
        decode(topic, payload.as_bytes(), &ctx())
    }

    fn drive(speed_mps: f64, steer_deg: f64, ttl_ms: u64) -> Command {
        Command::Drive {
            speed_mps,
            steer_deg,
            ttl_ms: Some(ttl_ms),
            seq: None,
        }
    }

    #[test]
    fn drive_within_limits_passes_unchanged_with_default_ttl() {
        assert_eq!(
            dec("drive", r#"{"speed_mps":0.5,"steer_deg":-10}"#),
            Ok(drive(0.5, -10.0, 500))
        );
        assert_eq!(
            dec(
                "drive",
                r#"{"speed_mps":-0.2,"steer_deg":5.5,"ttl_ms":200}"#
            ),
            Ok(drive(-0.2, 5.5, 200))
        );
    }

    #[test]
    fn drive_above_the_limit_is_clamped_to_it() {
        // Limits: 2 m/s forward, 0.5 m/s reverse, 30 deg.
        assert_eq!(
            dec("drive", r#"{"speed_mps":5,"steer_deg":45}"#),
            Ok(drive(2.0, 30.0, 500))
        );
        assert_eq!(
            dec("drive", r#"{"speed_mps":-3,"steer_deg":-60}"#),
            Ok(drive(-0.5, -30.0, 500))
        );
    }

    #[test]
    fn drive_with_absurd_values_is_rejected() {
        // 10 x 2 m/s = 20 m/s is the sane bound.
        assert!(dec("drive", r#"{"speed_mps":20,"steer_deg":0}"#).is_ok());
        for p in [
            r#"{"speed_mps":20.01,"steer_deg":0}"#,
            r#"{"speed_mps":-1000,"steer_deg":0}"#,
            r#"{"speed_mps":1e300,"steer_deg":0}"#,
        ] {
            assert!(
                matches!(dec("drive", p), Err(Rejection::OutOfRange { ref field, .. }) if field == "speed_mps"),
                "{p}"
            );
        }
        // Steering: 10 x 30 = 300, but 90 deg is the physical bound.
        assert!(dec("drive", r#"{"speed_mps":0,"steer_deg":-90}"#).is_ok());
        let e = dec("drive", r#"{"speed_mps":0,"steer_deg":91}"#).unwrap_err();
        assert!(
            matches!(e, Rejection::OutOfRange { ref field, .. } if field == "steer_deg"),
            "{e}"
        );
    }

    #[test]
    fn a_small_steer_limit_lowers_the_absurd_bound() {
        let mut c = ctx();
        c.limits.max_steer_deg = 5.0;
        assert!(decode("drive", br#"{"speed_mps":0,"steer_deg":50}"#, &c).is_ok());
        assert!(decode("drive", br#"{"speed_mps":0,"steer_deg":51}"#, &c).is_err());
    }

    #[test]
    fn nan_and_infinity_literals_are_malformed_json() {
        for p in [
            r#"{"speed_mps":NaN,"steer_deg":0}"#,
            r#"{"speed_mps":Infinity,"steer_deg":0}"#,
            r#"{"speed_mps":1e999,"steer_deg":0}"#,
        ] {
            assert!(
                matches!(dec("drive", p), Err(Rejection::MalformedJson(_))),
                "{p}"
            );
        }
    }

    #[test]
    fn drive_wrong_types_missing_and_unknown_fields_are_rejected() {
        assert_eq!(
            dec("drive", r#"{"speed_mps":"fast","steer_deg":0}"#),
            Err(Rejection::WrongType {
                field: "speed_mps".into(),
                expected: "a number",
                got: "a string"
            })
        );
        assert_eq!(
            dec("drive", r#"{"speed_mps":null,"steer_deg":0}"#),
            Err(Rejection::WrongType {
                field: "speed_mps".into(),
                expected: "a number",
                got: "null"
            })
        );
        assert_eq!(
            dec("drive", r#"{"speed_mps":1}"#),
            Err(Rejection::MissingField("steer_deg".into()))
        );
        assert_eq!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"ttl":100}"#),
            Err(Rejection::UnknownField("ttl".into()))
        );
        assert_eq!(
            dec("drive", "[1,2]"),
            Err(Rejection::WrongType {
                field: "drive".into(),
                expected: "an object",
                got: "an array"
            })
        );
        assert!(matches!(
            dec("drive", r#"{"speed_mps":1,"#),
            Err(Rejection::MalformedJson(_))
        ));
        assert!(matches!(dec("drive", ""), Err(Rejection::MalformedJson(_))));
    }

    #[test]
    fn drive_seq_is_a_whole_number_and_heartbeat_takes_any_payload() {
        assert_eq!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"seq":42}"#),
            Ok(Command::Drive {
                speed_mps: 1.0,
                steer_deg: 0.0,
                ttl_ms: Some(500),
                seq: Some(42),
            })
        );
        for p in [
            r#"{"speed_mps":1,"steer_deg":0,"seq":-1}"#,
            r#"{"speed_mps":1,"steer_deg":0,"seq":1.5}"#,
        ] {
            assert!(
                matches!(dec("drive", p), Err(Rejection::OutOfRange { ref field, .. }) if field == "seq"),
                "{p}"
            );
        }
        assert!(matches!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"seq":"7"}"#),
            Err(Rejection::WrongType { .. })
        ));
        for p in ["", "1", "{\"t\":3}"] {
            assert_eq!(dec("heartbeat", p), Ok(Command::Heartbeat), "{p:?}");
        }
        assert_eq!(
            decode("heartbeat", &[0xff, 0xfe], &ctx()),
            Ok(Command::Heartbeat),
            "not even UTF-8 needed"
        );
    }

    #[test]
    fn ttl_is_clamped_down_and_zero_negative_or_fractional_is_rejected() {
        assert_eq!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":600000}"#),
            Ok(drive(1.0, 0.0, 1_000))
        );
        assert_eq!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":5000}"#),
            Ok(drive(1.0, 0.0, 1_000)),
            "a manual command lives at most 1 s"
        );
        for p in [
            r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":0}"#,
            r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":-5}"#,
            r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":2.5}"#,
        ] {
            assert!(
                matches!(dec("drive", p), Err(Rejection::OutOfRange { ref field, .. }) if field == "ttl_ms"),
                "{p}"
            );
        }
        assert!(matches!(
            dec("drive", r#"{"speed_mps":1,"steer_deg":0,"ttl_ms":"500"}"#),
            Err(Rejection::WrongType { .. })
        ));
    }

    #[test]
    fn mode_accepts_bare_words_and_json_strings() {
        assert_eq!(dec("mode", "auto"), Ok(Command::SetMode(Mode::Auto)));
        assert_eq!(dec("mode", "manual\n"), Ok(Command::SetMode(Mode::Manual)));
        assert_eq!(dec("mode", r#""hold""#), Ok(Command::SetMode(Mode::Hold)));
        assert_eq!(dec("mode", "estop"), Err(Rejection::EstopViaMode));
        assert_eq!(
            dec("mode", "fly"),
            Err(Rejection::UnknownMode("fly".into()))
        );
        assert_eq!(dec("mode", ""), Err(Rejection::UnknownMode(String::new())));
        assert_eq!(
            dec("mode", r#"{"mode":"auto"}"#),
            Err(Rejection::WrongType {
                field: "payload".into(),
                expected: "a string",
                got: "an object"
            })
        );
        assert!(matches!(
            dec("mode", r#""auto"#),
            Err(Rejection::MalformedJson(_))
        ));
    }

    #[test]
    fn release_on_its_own_topic_and_only_there_when_configured() {
        assert_eq!(dec("estop/release", "release"), Ok(Command::EstopRelease));
        assert_eq!(
            dec("estop/release", "engage"),
            Err(Rejection::NotARelease("engage".into()))
        );
        let mut c = ctx();
        c.release_on_own_topic = true;
        assert_eq!(
            decode("estop", b"release", &c),
            Err(Rejection::ReleaseOnOwnTopic)
        );
        assert_eq!(decode("estop", b"engage", &c), Ok(Command::EstopEngage));
        assert_eq!(
            decode("estop/release", b"release", &c),
            Ok(Command::EstopRelease)
        );
    }

    #[test]
    fn estop_engage_and_release() {
        assert_eq!(dec("estop", "engage"), Ok(Command::EstopEngage));
        assert_eq!(dec("estop", r#" "release" "#), Ok(Command::EstopRelease));
        assert_eq!(
            dec("estop", "stop"),
            Err(Rejection::UnknownEstopAction("stop".into()))
        );
        assert!(matches!(
            dec("estop", "[1]"),
            Err(Rejection::WrongType { .. })
        ));
    }

    #[test]
    fn waypoints_convert_to_the_local_frame() {
        let c = ctx();
        let north = c.frame.to_latlon(Enu::new(0.0, 10.0));
        let p = format!(
            r#"[{{"lat":52.0,"lon":13.0}},{{"lat":{},"lon":{}}}]"#,
            north.lat_deg, north.lon_deg
        );
        let Ok(Command::Waypoints(w)) = dec("waypoints", &p) else {
            panic!("not decoded: {:?}", dec("waypoints", &p));
        };
        assert_eq!(w.len(), 2);
        assert!(w[0].distance_m(Enu::default()) < 1e-6);
        assert!(w[1].distance_m(Enu::new(0.0, 10.0)) < 1e-6, "{:?}", w[1]);
        assert_eq!(dec("waypoints", "[]"), Ok(Command::Waypoints(vec![])));
    }

    #[test]
    fn waypoints_bad_positions_are_rejected() {
        assert!(matches!(
            dec("waypoints", r#"[{"lat":52,"lon":13},{"lat":91,"lon":13}]"#),
            Err(Rejection::LatLonOutOfRange { index: 1, .. })
        ));
        assert!(matches!(
            dec("waypoints", r#"[{"lat":52,"lon":-181}]"#),
            Err(Rejection::LatLonOutOfRange { index: 0, .. })
        ));
        // Swapped lat/lon: valid on the globe, thousands of km from the mission.
        assert!(matches!(
            dec("waypoints", r#"[{"lat":13,"lon":52}]"#),
            Err(Rejection::WaypointTooFar { index: 0, .. })
        ));
        assert_eq!(
            dec("waypoints", r#"[{"lat":52}]"#),
            Err(Rejection::MissingField("waypoints[0].lon".into()))
        );
        assert_eq!(
            dec("waypoints", r#"[{"lat":52,"lon":13,"alt":3}]"#),
            Err(Rejection::UnknownField("waypoints[0].alt".into()))
        );
        assert!(matches!(
            dec("waypoints", r#"[[52,13]]"#),
            Err(Rejection::WrongType { ref field, .. }) if field == "waypoints[0]"
        ));
        assert!(matches!(
            dec("waypoints", r#"{"lat":52,"lon":13}"#),
            Err(Rejection::WrongType { ref field, .. }) if field == "waypoints"
        ));
    }

    #[test]
    fn too_many_waypoints_are_rejected_before_any_is_parsed() {
        let mut c = ctx();
        c.max_waypoints = 3;
        let p = "[1,2,3,4]";
        assert_eq!(
            decode("waypoints", p.as_bytes(), &c),
            Err(Rejection::TooManyWaypoints { count: 4, max: 3 })
        );
    }

    #[test]
    fn unknown_topics_and_non_utf8_are_rejected() {
        assert_eq!(
            dec("reboot", "now"),
            Err(Rejection::UnknownTopic("reboot".into()))
        );
        assert_eq!(
            dec("drive/extra", "{}"),
            Err(Rejection::UnknownTopic("drive/extra".into()))
        );
        assert_eq!(
            decode("estop", b"eng\xffage", &ctx()),
            Err(Rejection::NotUtf8 { valid_up_to: 3 })
        );
    }

    #[test]
    fn rejection_text_says_why() {
        let e = dec("drive", r#"{"speed_mps":100,"steer_deg":0}"#).unwrap_err();
        assert_eq!(
            e.to_string(),
            "speed_mps = 100 is out of range (|speed_mps| <= 20 (10x the speed limit))"
        );
    }
}
