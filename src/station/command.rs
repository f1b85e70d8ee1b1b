//! The page's commands (sans-IO): the JSON body of a `POST /cmd` in, the MQTT message the
//! robot takes out (interfaces.md, "MQTT": `cmd/estop`, `cmd/estop/release`, `cmd/mode`,
//! `cmd/drive`, `cmd/heartbeat`, `cmd/waypoints`). What the robot refuses (limits, modes) is
//! the robot's business; this only refuses what is not a command at all, with a message the
//! page shows.

use serde::Deserialize;
use thiserror::Error;

/// Lifetime of a manual drive command: the page repeats it every 100 ms while a key is
/// held, so a lost page or link stops the robot within this.
pub const DRIVE_TTL_MS: u64 = 400;
/// Most waypoints in one upload (the robot has its own limit and says so if lower).
pub const MAX_WAYPOINTS: usize = 100;

/// One command from the page.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum PageCommand {
    Estop,
    Release,
    Mode { mode: String },
    Drive { speed_mps: f64, steer_deg: f64 },
    Heartbeat,
    Waypoints { points: Vec<[f64; 2]> },
}

/// An MQTT message for the robot.
#[derive(Clone, Debug, PartialEq)]
pub struct Outgoing {
    /// After `odbot/<robot>/`.
    pub suffix: &'static str,
    /// QoS 1 except the heartbeat's 0 (interfaces.md).
    pub at_least_once: bool,
    pub payload: Vec<u8>,
}

#[derive(Debug, Error, PartialEq)]
pub enum CommandError {
    #[error("not a station command: {0}")]
    Malformed(String),
    #[error("unknown mode {0:?}: expected auto, manual or hold")]
    Mode(String),
    #[error("drive: speed and steering must be finite numbers")]
    NotFinite,
    #[error("waypoints: {0}")]
    Waypoints(String),
}

/// Decodes a page's command; `seq` numbers drive commands (it must grow: the robot refuses an
/// older one, so the caller uses a clock that survives a station restart).
pub fn decode(body: &[u8], seq: u64) -> Result<(PageCommand, Outgoing), CommandError> {
    let malformed = |e: String| CommandError::Malformed(e);
    let value: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| malformed(e.to_string()))?;
    // serde ignores unknown fields of the tag-only variants even with deny_unknown_fields:
    // a misspelt field must not pass as a bare e-stop or heartbeat, so check them here.
    let fields: &[&str] = match value.get("cmd").and_then(|c| c.as_str()) {
        Some("estop" | "release" | "heartbeat") => &["cmd"],
        Some("mode") => &["cmd", "mode"],
        Some("drive") => &["cmd", "speed_mps", "steer_deg"],
        Some("waypoints") => &["cmd", "points"],
        _ => &[],
    };
    if let Some(obj) = value.as_object() {
        if let Some(k) = obj.keys().find(|k| !fields.contains(&k.as_str())) {
            if !fields.is_empty() {
                return Err(malformed(format!("unknown field {k:?}")));
            }
        }
    }
    let cmd: PageCommand = serde_json::from_value(value).map_err(|e| malformed(e.to_string()))?;
    let out = |suffix, at_least_once, payload: Vec<u8>| Outgoing {
        suffix,
        at_least_once,
        payload,
    };
    let msg = match &cmd {
        PageCommand::Estop => out("cmd/estop", true, b"engage".to_vec()),
        PageCommand::Release => out("cmd/estop/release", true, b"release".to_vec()),
        PageCommand::Mode { mode } => match mode.as_str() {
            "auto" | "manual" | "hold" => out("cmd/mode", true, mode.as_bytes().to_vec()),
            _ => return Err(CommandError::Mode(mode.clone())),
        },
        PageCommand::Drive {
            speed_mps,
            steer_deg,
        } => {
            if !(speed_mps.is_finite() && steer_deg.is_finite()) {
                return Err(CommandError::NotFinite);
            }
            let body = serde_json::json!({
                "speed_mps": speed_mps,
                "steer_deg": steer_deg,
                "ttl_ms": DRIVE_TTL_MS,
                "seq": seq,
            });
            out("cmd/drive", true, body.to_string().into_bytes())
        }
        PageCommand::Heartbeat => out("cmd/heartbeat", false, b"station".to_vec()),
        PageCommand::Waypoints { points } => {
            if points.len() > MAX_WAYPOINTS {
                return Err(CommandError::Waypoints(format!(
                    "{} points, at most {MAX_WAYPOINTS}",
                    points.len()
                )));
            }
            if let Some(p) = points.iter().find(|p| {
                !(p[0].is_finite() && p[1].is_finite() && p[0].abs() <= 90.0 && p[1].abs() <= 180.0)
            }) {
                return Err(CommandError::Waypoints(format!(
                    "{p:?} is not a [lat, lon]"
                )));
            }
            let list: Vec<_> = points
                .iter()
                .map(|p| serde_json::json!({"lat": p[0], "lon": p[1]}))
                .collect();
            out(
                "cmd/waypoints",
                true,
                serde_json::Value::Array(list).to_string().into_bytes(),
            )
        }
    };
    Ok((cmd, msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_button_becomes_the_robots_command() {
        let topic = |body: &str| decode(body.as_bytes(), 7).map(|(_, o)| (o.suffix, o.payload));
        assert_eq!(
            topic(r#"{"cmd":"estop"}"#),
            Ok(("cmd/estop", b"engage".to_vec()))
        );
        assert_eq!(
            topic(r#"{"cmd":"release"}"#),
            Ok(("cmd/estop/release", b"release".to_vec()))
        );
        assert_eq!(
            topic(r#"{"cmd":"mode","mode":"hold"}"#),
            Ok(("cmd/mode", b"hold".to_vec()))
        );
        let (_, drive) =
            decode(br#"{"cmd":"drive","speed_mps":0.3,"steer_deg":-20}"#, 42).expect("drive");
        let v: serde_json::Value = serde_json::from_slice(&drive.payload).expect("json");
        assert_eq!(v["seq"], 42);
        assert_eq!(v["ttl_ms"], DRIVE_TTL_MS);
        assert_eq!(v["steer_deg"], -20.0);
        let (_, hb) = decode(br#"{"cmd":"heartbeat"}"#, 0).expect("heartbeat");
        assert!(!hb.at_least_once, "heartbeats are QoS 0");
        let (_, wp) = decode(br#"{"cmd":"waypoints","points":[[39.9,32.8]]}"#, 0).expect("wp");
        assert_eq!(wp.payload, br#"[{"lat":39.9,"lon":32.8}]"#.to_vec());
    }

    #[test]
    fn bad_page_messages_are_errors_not_panics() {
        for body in [
            &b""[..],
            b"{",
            b"\xff\xfe",
            br#"{"cmd":"selfdestruct"}"#,
            br#"{"cmd":"estop","extra":1}"#,
            br#"{"cmd":"drive","speed_mps":"fast","steer_deg":0}"#,
            br#"{"cmd":"waypoints","points":[[1.0]]}"#,
        ] {
            assert!(
                matches!(decode(body, 0), Err(CommandError::Malformed(_))),
                "{:?}",
                String::from_utf8_lossy(body)
            );
        }
        assert_eq!(
            decode(br#"{"cmd":"mode","mode":"turbo"}"#, 0).map(|_| ()),
            Err(CommandError::Mode("turbo".into()))
        );
        assert!(matches!(
            decode(br#"{"cmd":"waypoints","points":[[95.0,0.0]]}"#, 0),
            Err(CommandError::Waypoints(_))
        ));
    }
}
