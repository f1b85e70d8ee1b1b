//! The daemon's configuration: the TOML file `odbot run`, `record` and `replay` read, with
//! `--set section.key=value` overrides.
//!
//! Loading goes raw → checked → typed, and reports every problem at once:
//! 1. the file is parsed as a TOML table, the `--set` overrides are applied to it;
//! 2. every key is checked against the schema (the serialised [`Config::default`]): unknown
//!    sections and keys, and values of the wrong TOML type, are listed with their key;
//! 3. the user's table is merged over the defaults (a missing key takes its documented
//!    default) and each key is deserialised on its own, so a bad enum value names its key;
//! 4. [`Config::problems`] checks ranges and cross-key rules (rates > 0, a serial backend
//!    needs a path, ...).
//!
//! The built-in default, used when `odbot run` gets no `--config`, is `config/sim.toml`
//! embedded in the binary (`odbot print-default-config` prints it with its comments). Keys a
//! file leaves out take the defaults of [`Config::default`], which are the robot's
//! (`config/odbot.toml`): a file never silently inherits a simulated backend.

use crate::control::avoid::{AvoidParams, AvoidPolicy};
use crate::control::controller::{ControlParams, FailsafeParams, Limits, MAX_MANUAL_TTL_MS};
use crate::control::core::LinkLoss;
use crate::control::navigate::{NavParams, Steering};
use crate::control::position::NOT_MEASURED_QUALITIES;
use crate::control::{LatLon, Mode};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use toml::Value;

/// The embedded default configuration (the simulation), identical to `config/sim.toml`.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../config/sim.toml");
/// Name used for the embedded default in messages.
pub const DEFAULT_CONFIG_NAME: &str = "<built-in config/sim.toml>";

/// A configuration that cannot be used: every problem found, each with its key.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {} problem(s) in the configuration:\n{}", .problems.len(), render_problems(.problems))]
pub struct ConfigError {
    pub file: String,
    pub problems: Vec<Problem>,
}

/// One problem: the key (`section.key`, or the file for syntax errors) and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Problem {
    pub key: String,
    pub why: String,
}

impl Problem {
    fn new(key: impl Into<String>, why: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            why: why.into(),
        }
    }
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.key, self.why)
    }
}

fn render_problems(problems: &[Problem]) -> String {
    problems
        .iter()
        .map(|p| format!("  {}: {}", p.key, p.why))
        .collect::<Vec<_>>()
        .join("\n")
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraBackend {
    V4l2,
    File,
    Sim,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GpsBackend {
    Serial,
    File,
    Sim,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MotorBackend {
    Serial,
    Mock,
    Sim,
}

/// V4L2 pixel format to ask the camera for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// YUYV when the device offers the size and rate in it, else MJPG.
    Auto,
    Yuyv,
    Mjpg,
}

/// How a recorded file camera delivers frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pace {
    /// At `camera.fps` (or the file's own frame rate when `camera.fps` is 0).
    Realtime,
    /// As fast as perception takes them (the latest-frame watch drops the rest).
    Fast,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SteeringLaw {
    PurePursuit,
    Proportional,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    pub id: String,
    /// Where the e-stop latch is kept across restarts (`estop.json`, see
    /// `daemon::latch`); empty = not kept.
    pub state_dir: PathBuf,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub backend: CameraBackend,
    /// V4L2 device or recorded video (Y4M, MJPEG or a frame directory).
    pub path: PathBuf,
    pub width: u32,
    pub height: u32,
    /// Frames per second asked of the device, the simulator's render rate, or the file's
    /// pace (0 = the file's own rate).
    pub fps: f64,
    pub format: PixelFormat,
    pub pace: Pace,
    /// File backend: start again at the first frame at the end (otherwise the camera stops
    /// and the stale-frame failsafe stops the robot).
    pub loop_file: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpsConfig {
    pub backend: GpsBackend,
    /// Serial device or NMEA log (`<t_ms>\t<line>` fixture log or plain NMEA lines).
    pub path: PathBuf,
    pub baud: u32,
    /// Simulator: fixes per second.
    pub rate_hz: f64,
    /// Fixes with a worse HDOP are refused (the robot holds).
    pub max_hdop: f64,
    /// GGA fix quality below this is refused (1 = GPS fix, 4 = RTK fixed).
    pub min_fix_quality: u8,
    /// GGA fix qualities refused even above `min_fix_quality`; RMC/GLL positions follow the
    /// last GGA's quality.
    pub refuse_qualities: Vec<u8>,
    /// Course over ground is used as the heading only above this speed (below it a GNSS
    /// course is noise); an HDT heading sentence is always used.
    pub course_min_speed_mps: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorConfig {
    pub backend: MotorBackend,
    /// Serial device, or for the mock an optional JSONL file recording every command.
    pub path: PathBuf,
    pub baud: u32,
    /// Sentences per second (the controller stops by itself after 250 ms of silence).
    pub rate_hz: f64,
    /// First reconnect delay after a write error; doubles up to `reconnect_max_ms`.
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// The motor task sends stops instead of a command older than this (a stalled control
    /// loop); must be at least two control ticks.
    pub command_max_age_ms: u64,
    /// Arming auto mode also needs an `$ODACK` from the serial controller since its port
    /// opened (for controllers that send ACKs; the protocol makes them optional).
    #[serde(default)]
    pub arm_requires_ack: bool,
    /// Serial backend: no `$ODACK` for this long after a written sentence is a motor fault
    /// (`fault` event, hold); 0 = ACKs are not required. At least two motor periods.
    pub ack_timeout_ms: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    /// Presence model: a built-in name (`thesis`, see
    /// [`BUILTIN_MODELS`](crate::perception::model::BUILTIN_MODELS)) or a model file path;
    /// "" = the default built-in model.
    pub model: String,
    /// DCD extractor of the per-frame features: exact (conformance) or fast (histogram).
    #[serde(default)]
    pub dcd_path: crate::vision::dcd::fast::DcdPath,
    /// Threads one frame's descriptors may use (0 = the available cores, at most
    /// [`MAX_FRAME_PARTS`](crate::perception::features::MAX_FRAME_PARTS)): the centre and the
    /// side regions at once, for a lower capture-to-command latency. 1 = one thread.
    #[serde(default)]
    pub threads: u32,
}

impl PerceptionConfig {
    /// `threads` resolved by [`frame_threads`].
    pub fn frame_threads(&self) -> usize {
        frame_threads(self.threads)
    }
}

/// A `perception.threads` (or `--threads`) value resolved: 0 becomes the available cores;
/// capped at the parts of a frame.
pub fn frame_threads(threads: u32) -> usize {
    let cap = crate::perception::features::MAX_FRAME_PARTS;
    match threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n as usize,
    }
    .clamp(1, cap)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Control loop rate.
    pub rate_hz: f64,
    /// Mode at start: auto arms (drives the mission) as soon as the pre-arm checks pass,
    /// hold waits for an operator.
    pub start_mode: Mode,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavigationConfig {
    pub cruise_speed_mps: f64,
    pub arrival_radius_m: f64,
    pub steering: SteeringLaw,
    /// Pure pursuit: the vehicle's wheelbase.
    pub wheelbase_m: f64,
    /// Pure pursuit: the shortest look-ahead distance.
    pub min_lookahead_m: f64,
    /// Proportional: steer_deg per degree of heading error.
    pub steering_gain: f64,
    pub heading_deadband_deg: f64,
    pub slowdown_radius_m: f64,
}

/// `[avoidance]`: the avoidance parameters themselves (`control::avoid::AvoidParams`, whose
/// fields document each key); `avoidance.steer_deg` is capped at `limits.max_steer_deg` when
/// the controller's parameters are made.
pub type AvoidanceConfig = AvoidParams;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionConfig {
    /// `odbot run` exits 0 when the last waypoint is reached.
    pub exit_on_complete: bool,
    /// Origin of the local ENU frame (degrees); required unless the GPS is simulated (the
    /// scenario has its own origin).
    pub origin_lat: f64,
    pub origin_lon: f64,
    /// The mission; for the simulator empty means the scenario's target.
    pub waypoints: Vec<Waypoint>,
}

/// A mission waypoint, degrees (as `cmd/waypoints` sends them).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub lat: f64,
    pub lon: f64,
}

impl Waypoint {
    pub fn latlon(self) -> LatLon {
        LatLon::new(self.lat, self.lon)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    pub enabled: bool,
    /// Broker host name or address, or the absolute path of its Unix socket (`/...`; the
    /// robot's own mosquitto, so the daemon needs no network; `port` is then unused).
    pub host: String,
    pub port: u16,
    /// Empty = no authentication.
    pub username: String,
    /// File holding the password (never the password itself in the config).
    pub password_file: PathBuf,
    /// Name of a systemd credential holding the password (the unit's `LoadCredential=`), read
    /// from `$CREDENTIALS_DIRECTORY`; empty = none. At most one of this and `password_file`.
    pub password_credential: String,
    /// CA certificate for TLS; empty = plain TCP (TLS needs the `mqtt-tls` feature).
    pub tls_ca_file: PathBuf,
    pub telemetry_hz: f64,
    pub route_period_s: f64,
    pub keep_alive_s: u64,
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    pub on_link_loss: LinkLoss,
    /// Lifetime of a manual drive command that does not give its own `ttl_ms` (at most
    /// `MAX_MANUAL_TTL_MS`; longer `ttl_ms` are cut to that).
    pub manual_ttl_ms: u64,
    /// Manual mode without an operator heartbeat (`cmd/heartbeat`) for this long: hold.
    pub heartbeat_timeout_ms: u64,
    /// An e-stop release is accepted only on `cmd/estop/release` (a `release` on
    /// `cmd/estop` is refused), so the broker ACL can give releasing to its own role.
    pub release_on_own_topic: bool,
    /// Publish JPEG thumbnails of the frames perception saw on `camera` (docs/station.md).
    pub camera_enabled: bool,
    /// Thumbnails per second (at most one per frame perceived).
    pub camera_hz: f64,
    pub camera_width: u64,
    pub camera_height: u64,
    /// JPEG quality, 1-100.
    pub camera_quality: u64,
}

impl MqttConfig {
    /// The broker's Unix socket when `host` is an absolute path (a host name never starts
    /// with `/`).
    pub fn socket_path(&self) -> Option<&Path> {
        self.host
            .starts_with('/')
            .then(|| Path::new(self.host.as_str()))
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Scenario file; empty = the built-in Table 6 scenario.
    pub scenario: PathBuf,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    pub format: LogFormat,
    /// tracing filter, e.g. `info` or `odbot=debug`; RUST_LOG overrides it.
    pub level: String,
    /// Per-tick decision trace (JSONL, the fixture trace format); empty = none.
    pub decision_log: PathBuf,
    /// Seconds between summary lines (frames, latency p50/p99, presence); 0 = none.
    pub summary_period_s: f64,
}

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub robot: RobotConfig,
    pub camera: CameraConfig,
    pub gps: GpsConfig,
    pub motor: MotorConfig,
    pub perception: PerceptionConfig,
    pub control: ControlConfig,
    pub navigation: NavigationConfig,
    pub avoidance: AvoidanceConfig,
    pub limits: Limits,
    pub failsafe: FailsafeParams,
    pub mission: MissionConfig,
    pub mqtt: MqttConfig,
    pub sim: SimConfig,
    pub log: LogConfig,
}

impl Default for Config {
    /// The robot's defaults (config/odbot.toml documents each).
    fn default() -> Self {
        let nav = NavParams::default();
        Self {
            robot: RobotConfig {
                id: "odbot2".into(),
                // The unit's StateDirectory=: a robot config that leaves the key out still
                // keeps its latch, and fails loudly at start where the directory is missing.
                // The simulation config (the built-in one) sets "" so runs leave nothing.
                state_dir: "/var/lib/odbot".into(),
            },
            camera: CameraConfig {
                backend: CameraBackend::V4l2,
                path: "/dev/video0".into(),
                width: 320,
                height: 240,
                fps: 30.0,
                format: PixelFormat::Auto,
                pace: Pace::Realtime,
                loop_file: false,
            },
            gps: GpsConfig {
                backend: GpsBackend::Serial,
                path: "/dev/ttyACM0".into(),
                baud: 9600,
                rate_hz: 5.0,
                max_hdop: 5.0,
                min_fix_quality: 1,
                refuse_qualities: NOT_MEASURED_QUALITIES.to_vec(),
                course_min_speed_mps: 0.3,
            },
            motor: MotorConfig {
                backend: MotorBackend::Serial,
                path: "/dev/ttyUSB0".into(),
                baud: 115_200,
                rate_hz: 20.0,
                reconnect_min_ms: 100,
                reconnect_max_ms: 5000,
                command_max_age_ms: 150,
                arm_requires_ack: false,
                ack_timeout_ms: 0,
            },
            perception: PerceptionConfig {
                model: crate::perception::model::DEFAULT_MODEL_NAME.to_string(),
                dcd_path: crate::vision::dcd::fast::DcdPath::Exact,
                threads: 0,
            },
            control: ControlConfig {
                rate_hz: 20.0,
                start_mode: Mode::Hold,
            },
            navigation: NavigationConfig {
                cruise_speed_mps: nav.cruise_speed_mps,
                arrival_radius_m: nav.arrival_radius_m,
                steering: SteeringLaw::PurePursuit,
                wheelbase_m: 0.40,
                min_lookahead_m: 1.0,
                steering_gain: 1.0,
                heading_deadband_deg: nav.heading_deadband_deg,
                slowdown_radius_m: nav.slowdown_radius_m,
            },
            avoidance: AvoidanceConfig {
                // Hysteresis, not the thesis' single threshold (config/odbot.toml says why).
                release_threshold: 0.35,
                hold_after_m: 1.0,
                // The side-aware policy: the thesis' fixed side fails most random scenarios
                // (docs/simulation.md, "The side-aware policy").
                policy: AvoidPolicy::FreerSide,
                ..AvoidParams::default()
            },
            limits: Limits::default(),
            failsafe: FailsafeParams::default(),
            mission: MissionConfig {
                exit_on_complete: false,
                origin_lat: 0.0,
                origin_lon: 0.0,
                waypoints: Vec::new(),
            },
            mqtt: MqttConfig {
                enabled: false,
                // The robot's own mosquitto (config/mosquitto): the unit gives the daemon no
                // network.
                host: "/run/mosquitto/odbot.sock".into(),
                port: 1883,
                username: String::new(),
                password_file: PathBuf::new(),
                // The unit's LoadCredential= (systemd/odbot.service).
                password_credential: "mqtt-password".into(),
                tls_ca_file: PathBuf::new(),
                telemetry_hz: 5.0,
                route_period_s: 10.0,
                keep_alive_s: 5,
                reconnect_min_ms: 500,
                reconnect_max_ms: 10_000,
                // A robot whose operator can no longer reach it stops (config/odbot.toml).
                on_link_loss: LinkLoss::Hold,
                manual_ttl_ms: 500,
                heartbeat_timeout_ms: crate::control::controller::DEFAULT_HEARTBEAT_TIMEOUT_MS,
                // Releasing is the supervisor's (config/mosquitto/acl), not every driver's.
                release_on_own_topic: true,
                // A robot's link may be a radio: the operator turns the thumbnails on.
                camera_enabled: false,
                camera_hz: 2.0,
                camera_width: 160,
                camera_height: 120,
                camera_quality: 60,
            },
            sim: SimConfig {
                scenario: PathBuf::new(),
            },
            log: LogConfig {
                format: LogFormat::Text,
                level: "info".into(),
                decision_log: PathBuf::new(),
                summary_period_s: 10.0,
            },
        }
    }
}

/// A systemd credential ID: a file name in `$CREDENTIALS_DIRECTORY`.
fn credential_name_ok(name: &str) -> bool {
    (1..=255).contains(&name.len())
        && name != "."
        && name != ".."
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "a boolean",
        Value::Datetime(_) => "a date-time",
        Value::Array(_) => "an array",
        Value::Table(_) => "a table",
    }
}

/// Whether `got` can stand where the schema has `want` (an integer is a fine float).
fn same_type(want: &Value, got: &Value) -> bool {
    matches!(
        (want, got),
        (Value::String(_), Value::String(_))
            | (Value::Integer(_), Value::Integer(_))
            | (Value::Float(_), Value::Float(_) | Value::Integer(_))
            | (Value::Boolean(_), Value::Boolean(_))
            | (Value::Array(_), Value::Array(_))
            | (Value::Table(_), Value::Table(_))
    )
}

fn schema() -> toml::Table {
    // The default serialises without error: it only holds strings, numbers, booleans and
    // arrays of tables, all of which TOML represents.
    match Value::try_from(Config::default()) {
        Ok(Value::Table(t)) => t,
        _ => toml::Table::new(),
    }
}

/// Checks every key of `user` against `schema`: unknown keys and wrong types.
fn check_keys(schema: &toml::Table, user: &toml::Table, problems: &mut Vec<Problem>) {
    for (section, value) in user {
        let Some(Value::Table(known)) = schema.get(section) else {
            problems.push(Problem::new(section, "unknown section"));
            continue;
        };
        let Value::Table(keys) = value else {
            problems.push(Problem::new(
                section,
                format!("must be a table ([{section}]), not {}", type_name(value)),
            ));
            continue;
        };
        for (key, v) in keys {
            let name = format!("{section}.{key}");
            match known.get(key) {
                None => problems.push(Problem::new(name, "unknown key")),
                Some(want) if !same_type(want, v) => problems.push(Problem::new(
                    name,
                    format!("must be {}, not {}", type_name(want), type_name(v)),
                )),
                Some(_) => {}
            }
        }
    }
}

/// Converts a `--set` value to the type the key's default has.
fn convert_set(want: &Value, raw: &str) -> Result<Value, String> {
    match want {
        Value::String(_) => Ok(Value::String(raw.to_string())),
        Value::Integer(_) => raw
            .trim()
            .parse::<i64>()
            .map(Value::Integer)
            .map_err(|_| format!("`{raw}` is not an integer")),
        Value::Float(_) => raw
            .trim()
            .parse::<f64>()
            .map(Value::Float)
            .map_err(|_| format!("`{raw}` is not a number")),
        Value::Boolean(_) => match raw.trim() {
            "true" => Ok(Value::Boolean(true)),
            "false" => Ok(Value::Boolean(false)),
            _ => Err(format!("`{raw}` is not true or false")),
        },
        _ => {
            // Arrays (waypoints) take a TOML inline value.
            let doc: toml::Table =
                toml::from_str(&format!("v = {raw}")).map_err(|e| format!("`{raw}`: {e}"))?;
            doc.get("v")
                .cloned()
                .ok_or_else(|| format!("`{raw}` is not a TOML value"))
        }
    }
}

/// Applies `section.key=value` overrides to the user table.
fn apply_sets(
    schema: &toml::Table,
    user: &mut toml::Table,
    sets: &[String],
    problems: &mut Vec<Problem>,
) {
    for s in sets {
        let Some((key, raw)) = s.split_once('=') else {
            problems.push(Problem::new(s, "--set takes section.key=value"));
            continue;
        };
        let key = key.trim();
        let Some((section, name)) = key.split_once('.') else {
            problems.push(Problem::new(key, "--set takes section.key=value"));
            continue;
        };
        let Some(want) = schema
            .get(section)
            .and_then(Value::as_table)
            .and_then(|t| t.get(name))
        else {
            problems.push(Problem::new(key, "unknown key (from --set)"));
            continue;
        };
        match convert_set(want, raw) {
            Ok(v) => {
                let entry = user
                    .entry(section.to_string())
                    .or_insert_with(|| Value::Table(toml::Table::new()));
                if let Value::Table(t) = entry {
                    t.insert(name.to_string(), v);
                }
            }
            Err(why) => problems.push(Problem::new(key, format!("{why} (from --set)"))),
        }
    }
}

fn merge(defaults: &toml::Table, user: &toml::Table) -> toml::Table {
    let mut out = defaults.clone();
    for (section, value) in user {
        if let (Some(Value::Table(d)), Value::Table(u)) = (out.get_mut(section), value) {
            for (k, v) in u {
                d.insert(k.clone(), v.clone());
            }
        }
    }
    out
}

/// Deserialises each user key on its own over the defaults, so that a bad value (an enum
/// name, a negative unsigned) names its key; returns the problems found.
fn check_values(defaults: &toml::Table, user: &toml::Table, problems: &mut Vec<Problem>) {
    for (section, value) in user {
        let Value::Table(keys) = value else { continue };
        for (key, v) in keys {
            let mut one = toml::Table::new();
            let mut sec = toml::Table::new();
            sec.insert(key.clone(), v.clone());
            one.insert(section.clone(), Value::Table(sec));
            let merged = merge(defaults, &one);
            if let Err(e) = Value::Table(merged).try_into::<Config>() {
                problems.push(Problem::new(
                    format!("{section}.{key}"),
                    e.message().trim().to_string(),
                ));
            }
        }
    }
}

/// The accepted range of every numeric key, inclusive: `(key, lowest, highest)`, as the
/// templates' comments state them. The bounds keep every value a TOML file can hold (NaN,
/// infinities, 1e300, negatives) away from the arithmetic that would panic on it
/// (`Duration` from seconds, `Instant` plus a period) and from settings that disable a
/// failsafe in practice (a control loop at 1e-30 Hz never ticks). Keys with a tighter rule
/// (`> 0`, a cross-key rule) keep it too; a key gets one problem, the first found.
pub const RANGES: &[(&str, f64, f64)] = &[
    ("camera.width", 32.0, 4096.0),
    ("camera.height", 32.0, 4096.0),
    ("camera.fps", 0.0, 1000.0),
    ("gps.baud", 1.0, 10_000_000.0),
    ("gps.rate_hz", 0.01, 1000.0),
    ("gps.max_hdop", 0.0, 100.0),
    ("gps.min_fix_quality", 0.0, 9.0),
    ("gps.course_min_speed_mps", 0.0, 100.0),
    ("motor.baud", 1.0, 10_000_000.0),
    ("motor.rate_hz", 5.0, 1000.0),
    ("motor.reconnect_min_ms", 1.0, 3_600_000.0),
    ("motor.reconnect_max_ms", 1.0, 3_600_000.0),
    // Past 2 s a stalled control loop would keep the wheels turning long after the
    // controller's own 250 ms silence stop could have caught a dead daemon.
    ("motor.command_max_age_ms", 1.0, 2_000.0),
    // 0 = not required; past 5 s a silent controller would be noticed long after its own
    // 250 ms silence stop.
    ("motor.ack_timeout_ms", 0.0, 5_000.0),
    ("control.rate_hz", 1.0, 1000.0),
    ("navigation.cruise_speed_mps", 0.0, 100.0),
    ("navigation.arrival_radius_m", 0.0, 10_000.0),
    ("navigation.wheelbase_m", 0.0, 100.0),
    ("navigation.min_lookahead_m", 0.0, 10_000.0),
    ("navigation.steering_gain", 0.0, 100.0),
    ("navigation.heading_deadband_deg", 0.0, 90.0),
    ("navigation.slowdown_radius_m", 0.0, 10_000.0),
    ("avoidance.threshold", 0.0, 1.0),
    ("avoidance.release_threshold", 0.0, 1.0),
    ("avoidance.hold_after_m", 0.0, 10_000.0),
    ("avoidance.steer_deg", 0.0, 90.0),
    ("avoidance.speed_mps", 0.0, 100.0),
    ("avoidance.side_guard_threshold", 0.0, 1.0),
    ("avoidance.side_escape_threshold", 0.0, 1.0),
    ("avoidance.side_escape_margin", 0.0, 1.0),
    ("avoidance.side_tie_margin", 0.0, 1.0),
    ("avoidance.side_memory_m", 0.0, 10_000.0),
    ("avoidance.side_persist_frames", 1.0, 10_000.0),
    ("avoidance.side_guard_max_m", 0.0, 10_000.0),
    ("avoidance.slow_from_presence", 0.0, 1.0),
    // Not 0: a robot that stops at the threshold never drives out of an avoidance episode.
    ("avoidance.min_speed_fraction", 0.05, 1.0),
    ("perception.threads", 0.0, 3.0),
    ("limits.max_speed_mps", 0.0, 100.0),
    ("limits.max_reverse_mps", 0.0, 100.0),
    ("limits.max_steer_deg", 0.0, 90.0),
    ("failsafe.frame_timeout_ms", 1.0, 600_000.0),
    ("failsafe.perception_deadline_ms", 0.0, 600_000.0),
    ("failsafe.fix_timeout_ms", 1.0, 600_000.0),
    ("mission.origin_lat", -90.0, 90.0),
    ("mission.origin_lon", -180.0, 180.0),
    ("mqtt.port", 1.0, 65_535.0),
    ("mqtt.telemetry_hz", 0.01, 1000.0),
    ("mqtt.route_period_s", 0.1, 86_400.0),
    ("mqtt.keep_alive_s", 1.0, 86_400.0),
    ("mqtt.reconnect_min_ms", 1.0, 3_600_000.0),
    ("mqtt.reconnect_max_ms", 1.0, 3_600_000.0),
    ("mqtt.manual_ttl_ms", 1.0, MAX_MANUAL_TTL_MS as f64),
    // An operator's station that has been silent for more than 10 s is not driving.
    ("mqtt.heartbeat_timeout_ms", 100.0, 10_000.0),
    ("mqtt.camera_hz", 0.1, 30.0),
    ("mqtt.camera_width", 16.0, 1280.0),
    ("mqtt.camera_height", 16.0, 960.0),
    ("mqtt.camera_quality", 1.0, 100.0),
    ("log.summary_period_s", 0.0, 86_400.0),
];

/// Longest Unix socket path connect(2) takes on Linux (`sun_path` is 108 bytes with the NUL).
pub const MAX_SOCKET_PATH_BYTES: usize = 107;

/// Why `path` cannot name a broker socket (`mqtt.host` as a path), if it cannot: checked
/// here with the rest of the configuration, and by the link before it connects.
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

/// Lowest `camera.fps` other than 0: one frame every 10 s is far below any failsafe's
/// patience already; below it the pacing period runs into `Instant` overflow.
pub const MIN_CAMERA_FPS: f64 = 0.1;

/// A period of `secs` seconds from the configuration, through a checked conversion:
/// validation ([`RANGES`]) keeps configured values well inside what a `Duration` holds,
/// and this is the second line for any value that did not pass through it.
pub fn period_from_secs(key: &str, secs: f64) -> Result<std::time::Duration, Problem> {
    std::time::Duration::try_from_secs_f64(secs)
        .map_err(|e| Problem::new(key, format!("{secs} s is not a usable period: {e}")))
}

/// The period of a rate of `hz` per second from the configuration (checked, see
/// [`period_from_secs`]).
pub fn period_from_hz(key: &str, hz: f64) -> Result<std::time::Duration, Problem> {
    period_from_secs(key, 1.0 / hz)
}

impl Config {
    /// Parses a configuration text (`name` is the file for messages) with overrides.
    pub fn parse(text: &str, name: &str, sets: &[String]) -> Result<Config, ConfigError> {
        let fail = |problems| ConfigError {
            file: name.to_string(),
            problems,
        };
        let mut user: toml::Table = toml::from_str(text).map_err(|e| {
            let at = e
                .span()
                .map(|s| {
                    let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
                    format!("line {line}")
                })
                .unwrap_or_else(|| "syntax".into());
            fail(vec![Problem::new(at, e.message().to_string())])
        })?;
        let schema = schema();
        let mut problems = Vec::new();
        apply_sets(&schema, &mut user, sets, &mut problems);
        check_keys(&schema, &user, &mut problems);
        if problems.is_empty() {
            check_values(&schema, &user, &mut problems);
        }
        if !problems.is_empty() {
            return Err(fail(problems));
        }
        let config: Config = Value::Table(merge(&schema, &user))
            .try_into()
            .map_err(|e: toml::de::Error| fail(vec![Problem::new("config", e.to_string())]))?;
        let problems = config.problems();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(fail(problems))
        }
    }

    /// Reads a configuration file, or the embedded default when `path` is `None`.
    pub fn load(path: Option<&Path>, sets: &[String]) -> Result<Config, ConfigError> {
        match path {
            None => Self::parse(DEFAULT_CONFIG_TOML, DEFAULT_CONFIG_NAME, sets),
            Some(p) => {
                let name = p.display().to_string();
                let text = std::fs::read_to_string(p).map_err(|e| ConfigError {
                    file: name.clone(),
                    problems: vec![Problem::new("file", format!("cannot read: {e}"))],
                })?;
                Self::parse(&text, &name, sets)
            }
        }
    }

    /// Range and cross-key checks, all at once.
    pub fn problems(&self) -> Vec<Problem> {
        let mut p = self.specific_problems();
        self.range_problems(&mut p);
        p
    }

    /// The [`RANGES`] of the numeric keys, for keys without a problem already.
    fn range_problems(&self, p: &mut Vec<Problem>) {
        // Read back through the same TOML shape the file has, so a key here is the key a
        // user writes.
        let Ok(table) = toml::Table::try_from(self) else {
            p.push(Problem::new(
                "config",
                "cannot be represented as TOML to check its ranges",
            ));
            return;
        };
        for &(key, lowest, highest) in RANGES {
            let Some((section, name)) = key.split_once('.') else {
                continue;
            };
            let value = match table.get(section).and_then(|t| t.get(name)) {
                Some(Value::Float(v)) => *v,
                Some(Value::Integer(v)) => *v as f64,
                _ => continue,
            };
            // `contains` is false for NaN, so NaN is out of range too.
            let in_range = (lowest..=highest).contains(&value);
            if !in_range && !p.iter().any(|q| q.key == key) {
                p.push(Problem::new(
                    key,
                    format!("must be in [{lowest}, {highest}], got {value}"),
                ));
            }
        }
    }

    /// The checks particular to some keys: `> 0`, cross-key rules, paths, features.
    fn specific_problems(&self) -> Vec<Problem> {
        let mut p = Vec::new();
        let mut positive = |key: &str, v: f64| {
            if !(v.is_finite() && v > 0.0) {
                p.push(Problem::new(key, format!("must be > 0, got {v}")));
            }
        };
        positive("camera.width", f64::from(self.camera.width));
        positive("camera.height", f64::from(self.camera.height));
        positive("gps.baud", f64::from(self.gps.baud));
        positive("gps.rate_hz", self.gps.rate_hz);
        positive("gps.max_hdop", self.gps.max_hdop);
        positive("motor.baud", f64::from(self.motor.baud));
        positive("motor.rate_hz", self.motor.rate_hz);
        positive("motor.reconnect_min_ms", self.motor.reconnect_min_ms as f64);
        positive("control.rate_hz", self.control.rate_hz);
        positive(
            "navigation.cruise_speed_mps",
            self.navigation.cruise_speed_mps,
        );
        positive(
            "navigation.arrival_radius_m",
            self.navigation.arrival_radius_m,
        );
        positive("navigation.wheelbase_m", self.navigation.wheelbase_m);
        positive(
            "navigation.min_lookahead_m",
            self.navigation.min_lookahead_m,
        );
        positive("navigation.steering_gain", self.navigation.steering_gain);
        positive("avoidance.steer_deg", self.avoidance.steer_deg);
        positive("avoidance.speed_mps", self.avoidance.speed_mps);
        positive("limits.max_speed_mps", self.limits.max_speed_mps);
        positive("limits.max_steer_deg", self.limits.max_steer_deg);
        positive(
            "failsafe.frame_timeout_ms",
            self.failsafe.frame_timeout_ms as f64,
        );
        positive(
            "failsafe.perception_deadline_ms",
            self.failsafe.perception_deadline_ms,
        );
        positive(
            "failsafe.fix_timeout_ms",
            self.failsafe.fix_timeout_ms as f64,
        );
        positive("mqtt.telemetry_hz", self.mqtt.telemetry_hz);
        positive("mqtt.route_period_s", self.mqtt.route_period_s);
        positive("mqtt.keep_alive_s", self.mqtt.keep_alive_s as f64);
        positive("mqtt.reconnect_min_ms", self.mqtt.reconnect_min_ms as f64);
        positive("mqtt.manual_ttl_ms", self.mqtt.manual_ttl_ms as f64);
        positive(
            "mqtt.heartbeat_timeout_ms",
            self.mqtt.heartbeat_timeout_ms as f64,
        );
        let mut check = |ok: bool, key: &str, why: String| {
            if !ok {
                p.push(Problem::new(key, why));
            }
        };
        // Only against a control rate that is itself valid: a bad rate is its own problem,
        // not one of this key.
        let tick_ms = 1000.0 / self.control.rate_hz;
        let rate_valid = RANGES
            .iter()
            .find(|(k, _, _)| *k == "control.rate_hz")
            .is_some_and(|&(_, lo, hi)| (lo..=hi).contains(&self.control.rate_hz));
        check(
            !rate_valid || self.motor.command_max_age_ms as f64 >= 2.0 * tick_ms,
            "motor.command_max_age_ms",
            format!(
                "must be at least two control ticks ({:.0} ms at control.rate_hz = {}), got {}",
                2.0 * tick_ms,
                self.control.rate_hz,
                self.motor.command_max_age_ms
            ),
        );
        // An ACK cannot come before the next sentence is written: under two motor periods the
        // timeout would fault a controller that answers every sentence on time.
        let motor_period_ms = 1000.0 / self.motor.rate_hz;
        check(
            self.motor.ack_timeout_ms == 0
                || !self.motor.rate_hz.is_finite()
                || self.motor.rate_hz <= 0.0
                || self.motor.ack_timeout_ms as f64 >= 2.0 * motor_period_ms,
            "motor.ack_timeout_ms",
            format!(
                "must be 0 (ACKs not required) or at least two motor periods ({:.0} ms at motor.rate_hz = {}), got {}",
                2.0 * motor_period_ms,
                self.motor.rate_hz,
                self.motor.ack_timeout_ms
            ),
        );
        check(
            self.mqtt.manual_ttl_ms <= MAX_MANUAL_TTL_MS,
            "mqtt.manual_ttl_ms",
            format!(
                "at most {MAX_MANUAL_TTL_MS} (a manual command must not outlive the operator's \
                 attention), got {}",
                self.mqtt.manual_ttl_ms
            ),
        );
        check(
            !self.robot.id.is_empty()
                && self
                    .robot
                    .id
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
            "robot.id",
            format!(
                "`{}`: must be non-empty letters, digits, - or _ (it is an MQTT topic level)",
                self.robot.id
            ),
        );
        check(
            self.camera.width >= 32 && self.camera.height >= 32,
            "camera.width",
            "frames must be at least 32x32".into(),
        );
        check(
            self.camera.fps.is_finite()
                && (self.camera.fps >= MIN_CAMERA_FPS
                    || (self.camera.fps == 0.0 && self.camera.backend == CameraBackend::File)),
            "camera.fps",
            format!(
                "must be at least {MIN_CAMERA_FPS} (0 = the file's own rate, file backend only), got {}",
                self.camera.fps
            ),
        );
        let needs_path = |b: bool, path: &Path| !b || !path.as_os_str().is_empty();
        check(
            needs_path(self.camera.backend != CameraBackend::Sim, &self.camera.path),
            "camera.path",
            "required for the v4l2 and file backends".into(),
        );
        check(
            needs_path(self.gps.backend != GpsBackend::Sim, &self.gps.path),
            "gps.path",
            "required for the serial and file backends".into(),
        );
        check(
            needs_path(self.motor.backend == MotorBackend::Serial, &self.motor.path),
            "motor.path",
            "required for the serial backend".into(),
        );
        check(
            self.motor.reconnect_max_ms >= self.motor.reconnect_min_ms,
            "motor.reconnect_max_ms",
            "must be >= motor.reconnect_min_ms".into(),
        );
        if let Some(socket) = self.mqtt.socket_path() {
            let problem = socket_path_problem(socket);
            check(problem.is_none(), "mqtt.host", problem.unwrap_or_default());
        }
        check(
            self.mqtt.password_file.as_os_str().is_empty()
                || self.mqtt.password_credential.is_empty(),
            "mqtt.password_credential",
            "set either mqtt.password_file or mqtt.password_credential, not both".into(),
        );
        check(
            self.mqtt.password_credential.is_empty()
                || credential_name_ok(&self.mqtt.password_credential),
            "mqtt.password_credential",
            format!(
                "{:?}: a systemd credential name is 1-255 ASCII letters, digits and -_. (no /)",
                self.mqtt.password_credential
            ),
        );
        check(
            self.mqtt.reconnect_max_ms >= self.mqtt.reconnect_min_ms,
            "mqtt.reconnect_max_ms",
            "must be >= mqtt.reconnect_min_ms".into(),
        );
        check(
            self.motor.rate_hz >= 5.0 || !self.motor.rate_hz.is_finite(),
            "motor.rate_hz",
            format!(
                "{} Hz: the motor controller stops after 250 ms without a sentence, so at least 5 Hz",
                self.motor.rate_hz
            ),
        );
        let a = &self.avoidance;
        check(
            (0.0..=1.0).contains(&a.threshold),
            "avoidance.threshold",
            format!("must be in [0, 1], got {}", a.threshold),
        );
        check(
            (0.0..=a.threshold).contains(&a.release_threshold),
            "avoidance.release_threshold",
            format!(
                "must be in [0, avoidance.threshold], got {}",
                a.release_threshold
            ),
        );
        check(
            (0.0..=a.threshold).contains(&a.slow_from_presence),
            "avoidance.slow_from_presence",
            format!(
                "must be in [0, avoidance.threshold], got {}",
                a.slow_from_presence
            ),
        );
        check(
            a.hold_after_m.is_finite() && a.hold_after_m >= 0.0,
            "avoidance.hold_after_m",
            "must be >= 0".into(),
        );
        for (key, v) in [
            ("avoidance.side_guard_threshold", a.side_guard_threshold),
            ("avoidance.side_escape_threshold", a.side_escape_threshold),
            ("avoidance.side_escape_margin", a.side_escape_margin),
            ("avoidance.side_tie_margin", a.side_tie_margin),
        ] {
            check(
                (0.0..=1.0).contains(&v),
                key,
                format!("must be in [0, 1], got {v}"),
            );
        }
        for (key, v) in [
            ("avoidance.side_memory_m", a.side_memory_m),
            ("avoidance.side_guard_max_m", a.side_guard_max_m),
        ] {
            check(
                v.is_finite() && v >= 0.0,
                key,
                format!("must be >= 0, got {v}"),
            );
        }
        check(
            a.side_persist_frames >= 1,
            "avoidance.side_persist_frames",
            "must be at least 1 (frames)".into(),
        );
        let nav = &self.navigation;
        check(
            nav.heading_deadband_deg.is_finite() && (0.0..90.0).contains(&nav.heading_deadband_deg),
            "navigation.heading_deadband_deg",
            "must be in [0, 90)".into(),
        );
        check(
            nav.slowdown_radius_m.is_finite() && nav.slowdown_radius_m >= 0.0,
            "navigation.slowdown_radius_m",
            "must be >= 0".into(),
        );
        check(
            self.limits.max_reverse_mps.is_finite() && self.limits.max_reverse_mps >= 0.0,
            "limits.max_reverse_mps",
            "must be >= 0".into(),
        );
        check(
            nav.cruise_speed_mps <= self.limits.max_speed_mps,
            "navigation.cruise_speed_mps",
            "must not exceed limits.max_speed_mps".into(),
        );
        let m = &self.mission;
        if self.gps.backend != GpsBackend::Sim {
            check(
                LatLon::new(m.origin_lat, m.origin_lon).is_valid()
                    && (m.origin_lat, m.origin_lon) != (0.0, 0.0),
                "mission.origin_lat",
                "the local frame's origin (near the work area) is required with a real or recorded GPS".into(),
            );
        }
        for (i, w) in m.waypoints.iter().enumerate() {
            check(
                w.latlon().is_valid(),
                &format!("mission.waypoints[{i}]"),
                format!("lat {} lon {} is not a position", w.lat, w.lon),
            );
        }
        if cfg!(not(feature = "v4l2")) {
            check(
                self.camera.backend != CameraBackend::V4l2,
                "camera.backend",
                "v4l2: this binary was built without the `v4l2` cargo feature (cargo build --features v4l2)".into(),
            );
        }
        if cfg!(not(feature = "mqtt-tls")) {
            check(
                self.mqtt.tls_ca_file.as_os_str().is_empty(),
                "mqtt.tls_ca_file",
                "TLS needs a binary built with the `mqtt-tls` cargo feature".into(),
            );
        }
        check(
            !self.log.level.trim().is_empty(),
            "log.level",
            "must not be empty (e.g. info)".into(),
        );
        check(
            self.log.summary_period_s.is_finite() && self.log.summary_period_s >= 0.0,
            "log.summary_period_s",
            "must be >= 0".into(),
        );
        p
    }

    /// The controller's parameters.
    pub fn control_params(&self) -> ControlParams {
        let n = &self.navigation;
        let a = &self.avoidance;
        let steering = match n.steering {
            SteeringLaw::PurePursuit => Steering::PurePursuit {
                wheelbase_m: n.wheelbase_m,
                min_lookahead_m: n.min_lookahead_m,
            },
            SteeringLaw::Proportional => Steering::Proportional {
                gain: n.steering_gain,
            },
        };
        ControlParams {
            nav: NavParams {
                arrival_radius_m: n.arrival_radius_m,
                cruise_speed_mps: n.cruise_speed_mps,
                max_steer_deg: self.limits.max_steer_deg,
                steering,
                heading_deadband_deg: n.heading_deadband_deg,
                slowdown_radius_m: n.slowdown_radius_m,
            },
            avoid: AvoidParams {
                steer_deg: a.steer_deg.min(self.limits.max_steer_deg),
                ..*a
            },
            limits: self.limits,
            failsafe: self.failsafe,
            manual_ttl_ms: self.mqtt.manual_ttl_ms,
            heartbeat_timeout_ms: self.mqtt.heartbeat_timeout_ms,
        }
    }

    /// Every `section.key` of the schema (for documentation checks).
    pub fn all_keys() -> Vec<String> {
        let mut keys = Vec::new();
        for (section, v) in schema() {
            if let Value::Table(t) = v {
                keys.extend(t.keys().map(|k| format!("{section}.{k}")));
            }
        }
        keys
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_default_is_the_simulation_and_valid() {
        let c = Config::load(None, &[]).expect("built-in default");
        assert_eq!(c.camera.backend, CameraBackend::Sim);
        assert_eq!(c.gps.backend, GpsBackend::Sim);
        assert_eq!(c.motor.backend, MotorBackend::Sim);
        assert!(c.mission.exit_on_complete);
        assert_eq!(c.avoidance.threshold, 0.55);
    }

    #[test]
    fn every_key_is_documented_in_both_shipped_files() {
        let files = [
            ("config/sim.toml", DEFAULT_CONFIG_TOML),
            ("config/odbot.toml", include_str!("../config/odbot.toml")),
        ];
        for (name, text) in files {
            let table: toml::Table = toml::from_str(text).expect(name);
            for key in Config::all_keys() {
                let (s, k) = key.split_once('.').expect("section.key");
                let present = table
                    .get(s)
                    .and_then(Value::as_table)
                    .is_some_and(|t| t.contains_key(k));
                assert!(present, "{name} does not set {key}");
                // Documented: a comment line right above the key (or above its section for
                // arrays of tables).
                let idx = text
                    .lines()
                    .position(|l| l.trim_start().starts_with(&format!("{k} =")))
                    .unwrap_or_else(|| panic!("{name}: {key} not found as a line"));
                let above = text.lines().nth(idx.saturating_sub(1)).unwrap_or("");
                assert!(
                    above.trim_start().starts_with('#'),
                    "{name}: {key} has no comment above it"
                );
            }
        }
    }

    #[test]
    fn the_robot_template_is_valid_with_a_v4l2_build_or_names_the_feature() {
        let r = Config::parse(include_str!("../config/odbot.toml"), "odbot.toml", &[]);
        if cfg!(feature = "v4l2") && cfg!(not(feature = "mqtt-tls")) {
            let c = r.expect("robot template");
            assert_eq!(c.motor.backend, MotorBackend::Serial);
        } else if let Err(e) = r {
            assert!(e.problems.iter().all(|p| p.key == "camera.backend"), "{e}");
        }
    }

    #[test]
    fn the_robot_template_states_the_defaults() {
        let mut template: toml::Table =
            toml::from_str(include_str!("../config/odbot.toml")).expect("template");
        let mut defaults = schema();
        for t in [&mut template, &mut defaults] {
            if let Some(Value::Table(m)) = t.get_mut("mission") {
                // The template's example mission and origin; the defaults have none.
                m.remove("origin_lat");
                m.remove("origin_lon");
                m.remove("waypoints");
            }
        }
        assert_eq!(template, defaults);
    }

    /// The numeric keys of the built-in configuration, with whether each is an integer.
    fn numeric_keys() -> Vec<(String, bool)> {
        let mut keys = Vec::new();
        for (section, table) in schema() {
            let Value::Table(table) = table else { continue };
            for (name, v) in table {
                match v {
                    Value::Integer(_) => keys.push((format!("{section}.{name}"), true)),
                    Value::Float(_) => keys.push((format!("{section}.{name}"), false)),
                    _ => {}
                }
            }
        }
        keys
    }

    #[test]
    fn every_numeric_key_has_a_range_that_holds_both_templates() {
        let keys = numeric_keys();
        assert!(keys.len() >= 40, "{keys:?}");
        for (key, _) in &keys {
            assert!(
                RANGES.iter().any(|(k, _, _)| k == key),
                "{key} has no range in RANGES"
            );
        }
        for (key, lowest, highest) in RANGES {
            assert!(
                keys.iter().any(|(k, _)| k == key),
                "{key} is not a numeric key"
            );
            assert!(lowest <= highest && lowest.is_finite() && highest.is_finite());
        }
        for (name, text) in [
            ("config/odbot.toml", include_str!("../config/odbot.toml")),
            ("config/sim.toml", include_str!("../config/sim.toml")),
        ] {
            let table: toml::Table = toml::from_str(text).unwrap();
            for (key, lowest, highest) in RANGES {
                let (section, k) = key.split_once('.').unwrap();
                let v = table[section][k]
                    .as_float()
                    .or(table[section][k].as_integer().map(|i| i as f64));
                let v = v.unwrap_or_else(|| panic!("{name}: {key} missing"));
                assert!((*lowest..=*highest).contains(&v), "{name}: {key} = {v}");
                // The template states the range in its section's comments.
                let start = text.find(&format!("\n[{section}]\n")).unwrap();
                let end = text[start + 1..]
                    .find("\n[")
                    .map_or(text.len(), |e| start + 1 + e);
                let stated = format!("{k} [{lowest}, {highest}]");
                assert!(
                    text[start..end].contains(&stated),
                    "{name}: [{section}] does not state `{stated}`"
                );
            }
        }
    }

    #[test]
    fn the_values_that_used_to_panic_are_config_errors_naming_their_key() {
        for (key, value) in [
            ("control.rate_hz", "1e300"),
            ("control.rate_hz", "1e-30"),
            ("log.summary_period_s", "1e300"),
            ("mqtt.route_period_s", "1e300"),
            ("camera.fps", "1e-30"),
        ] {
            let e = Config::parse(DEFAULT_CONFIG_TOML, "t.toml", &[format!("{key}={value}")])
                .expect_err(key);
            let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
            assert_eq!(keys, [key], "{e}");
        }
    }

    #[test]
    fn hostile_numbers_in_every_numeric_key_are_problems_never_panics() {
        let floats = ["nan", "inf", "-inf", "1e300", "-1e300", "1e-300", "-1", "0"];
        let ints = [
            "-1",
            "0",
            "9223372036854775807",
            "-9223372036854775808",
            "1e300",
            "nan",
        ];
        for (key, is_int) in numeric_keys() {
            let &(_, lowest, highest) = RANGES.iter().find(|(k, _, _)| *k == key).unwrap();
            for raw in if is_int { &ints[..] } else { &floats[..] } {
                let result =
                    Config::parse(DEFAULT_CONFIG_TOML, "t.toml", &[format!("{key}={raw}")]);
                let in_range = raw
                    .parse::<f64>()
                    .is_ok_and(|v| (lowest..=highest).contains(&v))
                    && (!is_int || raw.parse::<i64>().is_ok());
                match result {
                    // Out of range: a problem names the key. In range, a cross-key rule
                    // may still refuse it (a threshold under its release threshold).
                    Err(e) => assert!(
                        in_range || e.problems.iter().any(|p| p.key == key),
                        "{key}={raw}: the problems do not name the key: {e}"
                    ),
                    Ok(cfg) => {
                        assert!(in_range, "{key}={raw} was accepted");
                        // What the daemon builds from the rates and periods is then sound.
                        for (k, hz) in [
                            ("control.rate_hz", cfg.control.rate_hz),
                            ("motor.rate_hz", cfg.motor.rate_hz),
                            ("mqtt.telemetry_hz", cfg.mqtt.telemetry_hz),
                            ("gps.rate_hz", cfg.gps.rate_hz),
                        ] {
                            let period = period_from_hz(k, hz).unwrap();
                            assert!(period > std::time::Duration::ZERO && period.as_secs() <= 100);
                            let _ = std::time::Instant::now() + period;
                        }
                        for (k, secs) in [
                            ("mqtt.route_period_s", cfg.mqtt.route_period_s),
                            ("log.summary_period_s", cfg.log.summary_period_s),
                        ] {
                            let period = period_from_secs(k, secs).unwrap();
                            let _ = std::time::Instant::now() + period;
                        }
                    }
                }
            }
        }
        assert!(period_from_secs("k", f64::NAN).is_err());
        assert!(period_from_secs("k", 1e300).is_err());
        assert!(period_from_hz("k", 1e-30).is_err());
    }

    #[test]
    fn all_problems_are_listed_at_once_with_their_keys() {
        let text = r#"
[robot]
id = "r1"
colour = "red"
[camera]
backend = "sim"
fps = "fast"
[motor]
backend = "warp"
rate_hz = -3.0
[avoidance]
threshold = 1.5
[nonsense]
x = 1
"#;
        let e = Config::parse(text, "bad.toml", &[]).expect_err("bad config");
        let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
        assert!(keys.contains(&"robot.colour"), "{keys:?}");
        assert!(keys.contains(&"camera.fps"), "{keys:?}");
        assert!(keys.contains(&"nonsense"), "{keys:?}");
        assert!(e.to_string().starts_with("bad.toml:"), "{e}");
        // Type and name problems are fixed first; then the values are checked per key.
        let text2 = "[motor]\nbackend = \"warp\"\nrate_hz = -3.0\n[avoidance]\nthreshold = 1.5\n[gps]\nbaud = -1\n";
        let e = Config::parse(text2, "bad2.toml", &[]).expect_err("bad values");
        let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
        assert!(keys.contains(&"motor.backend"), "{keys:?}");
        assert!(keys.contains(&"gps.baud"), "{keys:?}");
        let text3 = "[motor]\nbackend = \"mock\"\nrate_hz = -3.0\n[avoidance]\nthreshold = 1.5\n[camera]\nbackend = \"sim\"\n[gps]\nbackend = \"sim\"\n";
        let e = Config::parse(text3, "bad3.toml", &[]).expect_err("bad ranges");
        let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
        assert!(keys.contains(&"motor.rate_hz"), "{keys:?}");
        assert!(keys.contains(&"avoidance.threshold"), "{keys:?}");
    }

    #[test]
    fn set_overrides_convert_to_the_type_of_the_key() {
        let sets = vec![
            "robot.id=7".to_string(),
            "avoidance.threshold=0.6".to_string(),
            "control.rate_hz=50".to_string(),
            "mission.exit_on_complete=false".to_string(),
        ];
        let c = Config::load(None, &sets).expect("overrides");
        assert_eq!(c.robot.id, "7");
        assert_eq!(c.avoidance.threshold, 0.6);
        assert_eq!(c.control.rate_hz, 50.0);
        assert!(!c.mission.exit_on_complete);
        let e = Config::load(None, &["control.rate_hz=fast".into(), "x.y=1".into()])
            .expect_err("bad overrides");
        let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
        assert_eq!(keys, ["control.rate_hz", "x.y"]);
    }

    #[test]
    fn an_ack_timeout_is_off_or_at_least_two_motor_periods() {
        for ok in ["0", "100", "5000"] {
            let c = Config::load(None, &[format!("motor.ack_timeout_ms={ok}")]);
            assert!(c.is_ok(), "{ok}: {c:?}");
        }
        for bad in ["60", "5001", "-1"] {
            let e = Config::load(None, &[format!("motor.ack_timeout_ms={bad}")]).expect_err(bad);
            let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
            assert_eq!(keys, ["motor.ack_timeout_ms"], "{bad}: {e}");
        }
        let e = Config::load(None, &["motor.ack_timeout_ms=60".into()]).expect_err("short");
        assert!(e.to_string().contains("two motor periods (100 ms"), "{e}");
    }

    #[test]
    fn speed_scaling_reaches_the_controller_and_its_bad_values_name_their_key() {
        let on = Config::load(
            None,
            &[
                "avoidance.slow_from_presence=0.25".into(),
                "avoidance.min_speed_fraction=0.5".into(),
            ],
        )
        .expect("valid scaling");
        let a = on.control_params().avoid;
        assert!(a.scales_speed() && a.speed_fraction(0.5) < a.speed_fraction(0.2));
        for (set, key) in [
            // Above the threshold the ramp would start where avoidance already has.
            (
                "avoidance.slow_from_presence=0.6",
                "avoidance.slow_from_presence",
            ),
            (
                "avoidance.slow_from_presence=-0.1",
                "avoidance.slow_from_presence",
            ),
            (
                "avoidance.min_speed_fraction=0",
                "avoidance.min_speed_fraction",
            ),
            (
                "avoidance.min_speed_fraction=1.5",
                "avoidance.min_speed_fraction",
            ),
            (
                "avoidance.min_speed_fraction=nan",
                "avoidance.min_speed_fraction",
            ),
        ] {
            let e =
                Config::parse(DEFAULT_CONFIG_TOML, "t.toml", &[set.to_string()]).expect_err(set);
            let keys: Vec<&str> = e.problems.iter().map(|p| p.key.as_str()).collect();
            assert_eq!(keys, [key], "{set}: {e}");
        }
    }

    #[test]
    fn syntax_errors_name_the_line() {
        let e =
            Config::parse("[robot]\nid = \"a\"\nport = = 3\n", "s.toml", &[]).expect_err("syntax");
        assert_eq!(e.problems[0].key, "line 3", "{e}");
    }
}
