//! Simulation scenarios: TOML files in `config/scenarios/` (the thesis' Table 6 is
//! `table6.toml`) describing the robot's start, the target or waypoints, the obstacles and the
//! world's look. Read in two stages: raw (serde, unknown keys rejected) then validated, with
//! every problem reported at once as `file: key: why`.

use super::vehicle::VehicleParams;
use crate::control::avoid::{AvoidPolicy, Side};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The thesis' Table 6 scenario as shipped (`config/scenarios/table6.toml`), built in so the
/// commands that run it work from any directory.
pub const TABLE6_TOML: &str = include_str!("../../config/scenarios/table6.toml");

#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("{path}: cannot read: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: invalid scenario:\n{}", .problems.iter().map(|(k, w)| format!("  {k}: {w}")).collect::<Vec<_>>().join("\n"))]
    Invalid {
        path: String,
        problems: Vec<(String, String)>,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointSpec {
    pub x_m: f64,
    pub y_m: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    pub x_m: f64,
    pub y_m: f64,
    /// Compass heading at the start, degrees clockwise from north.
    pub heading_deg: f64,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    pub x_m: f64,
    pub y_m: f64,
    pub diameter_m: f64,
    /// Height of the obstacle image; defaults to the diameter.
    pub height_m: Option<f64>,
    /// `"barrel"` (the project's own default image) or a PNG path relative to the file.
    #[serde(default = "default_barrel")]
    pub image: String,
    /// Colour of the default barrel.
    #[serde(default = "default_barrel_color")]
    pub color: [u8; 3],
}

fn default_barrel() -> String {
    "barrel".into()
}

fn default_barrel_color() -> [u8; 3] {
    [40, 80, 170]
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldSpec {
    pub origin_lat_deg: f64,
    pub origin_lon_deg: f64,
    /// `"meadow"` (default texture) or a PNG path: a tiling ground texture.
    pub ground: String,
    pub ground_dark: [u8; 3],
    pub ground_light: [u8; 3],
    pub ground_texel_m: f64,
    /// `"default"` or a PNG panorama (columns: azimuth 0..360 deg; rows: zenith to horizon).
    pub sky: String,
    pub seed: u64,
}

impl Default for WorldSpec {
    fn default() -> Self {
        Self {
            // METU campus, Ankara: where the thesis was written.
            origin_lat_deg: 39.8914,
            origin_lon_deg: 32.7760,
            ground: "meadow".into(),
            ground_dark: [92, 86, 52],
            ground_light: [150, 140, 92],
            ground_texel_m: 0.02,
            sky: "default".into(),
            seed: 1,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    /// Additive Gaussian sensor noise, 8-bit levels.
    pub noise_sigma: f64,
    /// Image brightness factor (1 = as rendered).
    pub gain: f64,
    /// Auto-iris: the gain wanders by up to this fraction (0 = off).
    pub auto_iris: f64,
    /// Camera shake: random roll and pitch of up to this many degrees per frame.
    pub shake_deg: f64,
}

impl Default for CameraSpec {
    fn default() -> Self {
        Self {
            noise_sigma: 2.0,
            gain: 1.0,
            auto_iris: 0.0,
            shake_deg: 0.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GpsSpec {
    pub rate_hz: f64,
    /// Horizontal position noise, standard deviation per axis.
    pub noise_m: f64,
}

impl Default for GpsSpec {
    fn default() -> Self {
        Self {
            rate_hz: 5.0,
            noise_m: 0.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSpec {
    pub cruise_speed_mps: f64,
    pub arrival_radius_m: f64,
    /// Heading errors below this are not corrected (see `control::navigate`).
    pub heading_deadband_deg: f64,
    pub avoid_threshold: f64,
    /// Hysteresis: keep turning until presence <= this (default: the threshold, as the thesis).
    pub avoid_release_threshold: Option<f64>,
    /// Drive straight this far after an avoidance episode (default 0, as the thesis).
    pub avoid_hold_m: f64,
    pub avoid_side: Side,
    pub avoid_steer_deg: f64,
    pub avoid_policy: AvoidPolicy,
}

impl Default for ControlSpec {
    fn default() -> Self {
        Self {
            cruise_speed_mps: 1.0,
            arrival_radius_m: 0.30,
            heading_deadband_deg: 0.0,
            avoid_threshold: 0.55,
            avoid_release_threshold: None,
            avoid_hold_m: 0.0,
            avoid_side: Side::Right,
            avoid_steer_deg: 30.0,
            avoid_policy: AvoidPolicy::Fixed,
        }
    }
}

/// A scenario as written in the file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    #[serde(default)]
    pub description: String,
    /// Distance driven per simulation step at cruise speed (the thesis: 0.10 m).
    pub step_m: f64,
    /// The run ends unfinished after this many steps.
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    #[serde(default = "default_robot_radius")]
    pub robot_radius_m: f64,
    pub robot: RobotSpec,
    /// A single target (the thesis' Table 6) ...
    pub target: Option<PointSpec>,
    /// ... or a list of waypoints driven in order.
    #[serde(default)]
    pub waypoints: Vec<PointSpec>,
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
    #[serde(default)]
    pub world: WorldSpec,
    #[serde(default)]
    pub camera: CameraSpec,
    #[serde(default)]
    pub gps: GpsSpec,
    #[serde(default)]
    pub control: ControlSpec,
    #[serde(default)]
    pub vehicle: VehicleParams,
    /// The presence model the scenario is run with when the command names none (`odbot
    /// simulate --model`): a built-in name or a model file. Table 6 names `thesis`: it is the
    /// thesis' experiment, with the thesis' network and its one-step avoidance rule.
    #[serde(default)]
    pub model: Option<String>,
    /// Where relative image paths are resolved (the file's directory).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

fn default_max_steps() -> usize {
    1000
}

fn default_robot_radius() -> f64 {
    0.25
}

impl Scenario {
    /// Reads, parses and validates a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::parse(&text, &path.display().to_string(), base)
    }

    /// Parses and validates scenario text; `name` is used in messages.
    pub fn parse(text: &str, name: &str, base_dir: PathBuf) -> Result<Self, ScenarioError> {
        let mut s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: name.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        s.base_dir = base_dir;
        let problems = s.problems();
        if problems.is_empty() {
            Ok(s)
        } else {
            Err(ScenarioError::Invalid {
                path: name.to_string(),
                problems,
            })
        }
    }

    /// The waypoints to drive: the target, or the waypoint list.
    pub fn route(&self) -> Vec<PointSpec> {
        match self.target {
            Some(t) => vec![t],
            None => self.waypoints.clone(),
        }
    }

    /// Every problem of the scenario, as (key, why).
    pub fn problems(&self) -> Vec<(String, String)> {
        let mut p: Vec<(String, String)> = Vec::new();
        for (k, v) in [
            ("robot.x_m", self.robot.x_m),
            ("robot.y_m", self.robot.y_m),
            ("robot.heading_deg", self.robot.heading_deg),
        ] {
            if !v.is_finite() {
                p.push((k.into(), format!("must be a finite number, got {v}")));
            }
        }
        for (k, v) in [
            ("step_m", self.step_m),
            ("robot_radius_m", self.robot_radius_m),
            ("control.cruise_speed_mps", self.control.cruise_speed_mps),
            ("control.arrival_radius_m", self.control.arrival_radius_m),
            ("world.ground_texel_m", self.world.ground_texel_m),
            ("gps.rate_hz", self.gps.rate_hz),
        ] {
            if !(v.is_finite() && v > 0.0) {
                p.push((k.into(), format!("must be positive, got {v}")));
            }
        }
        if self.max_steps == 0 {
            p.push(("max_steps".into(), "must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&self.control.avoid_threshold) {
            p.push((
                "control.avoid_threshold".into(),
                format!("must be in [0, 1], got {}", self.control.avoid_threshold),
            ));
        }
        for (k, v) in [
            ("camera.noise_sigma", self.camera.noise_sigma),
            ("camera.auto_iris", self.camera.auto_iris),
            ("camera.shake_deg", self.camera.shake_deg),
            ("gps.noise_m", self.gps.noise_m),
            (
                "control.heading_deadband_deg",
                self.control.heading_deadband_deg,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                p.push((k.into(), format!("must be zero or positive, got {v}")));
            }
        }
        if !(self.camera.gain.is_finite() && self.camera.gain > 0.0) {
            p.push((
                "camera.gain".into(),
                format!("must be positive, got {}", self.camera.gain),
            ));
        }
        if !(self.world.origin_lat_deg.abs() <= 89.0 && self.world.origin_lon_deg.abs() <= 180.0) {
            p.push((
                "world.origin_lat_deg".into(),
                "origin must be a valid latitude/longitude".into(),
            ));
        }
        for (k, why) in self.vehicle.problems() {
            p.push((format!("vehicle.{k}"), why));
        }
        match (&self.target, self.waypoints.is_empty()) {
            (None, true) => p.push((
                "target".into(),
                "a target or at least one [[waypoints]] is required".into(),
            )),
            (Some(_), false) => p.push((
                "waypoints".into(),
                "give either target or waypoints, not both".into(),
            )),
            _ => {}
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let key = |f: &str| format!("obstacles[{i}].{f}");
            if !(o.x_m.is_finite() && o.y_m.is_finite()) {
                p.push((key("x_m"), "position must be finite".into()));
            }
            if !(o.diameter_m.is_finite() && o.diameter_m > 0.0) {
                p.push((
                    key("diameter_m"),
                    format!("must be positive, got {}", o.diameter_m),
                ));
            }
            if let Some(h) = o.height_m {
                if !(h.is_finite() && h > 0.0) {
                    p.push((key("height_m"), format!("must be positive, got {h}")));
                }
            }
            let gap =
                |x: f64, y: f64, r: f64| (o.x_m - x).hypot(o.y_m - y) - o.diameter_m / 2.0 - r;
            if gap(self.robot.x_m, self.robot.y_m, self.robot_radius_m) < 0.0 {
                p.push((key("x_m"), "the robot starts inside this obstacle".into()));
            }
            for (j, w) in self.route().iter().enumerate() {
                if gap(w.x_m, w.y_m, 0.0) < 0.0 {
                    let what = if self.target.is_some() {
                        "target".to_string()
                    } else {
                        format!("waypoints[{j}]")
                    };
                    p.push((what, format!("lies inside obstacles[{i}]")));
                }
            }
        }
        for (j, w) in self.route().iter().enumerate() {
            if !(w.x_m.is_finite() && w.y_m.is_finite()) {
                p.push((format!("waypoints[{j}]"), "position must be finite".into()));
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE6: &str = r#"
        step_m = 0.10
        [robot]
        x_m = 0.0
        y_m = 0.0
        heading_deg = 66.7
        [target]
        x_m = 7.90
        y_m = 1.68
        [[obstacles]]
        x_m = 5.00
        y_m = 2.15
        diameter_m = 0.60
    "#;

    fn parse(text: &str) -> Result<Scenario, ScenarioError> {
        Scenario::parse(text, "test.toml", PathBuf::new())
    }

    #[test]
    fn a_minimal_scenario_parses_with_defaults() {
        let s = parse(TABLE6).unwrap();
        assert_eq!(
            s.route(),
            vec![PointSpec {
                x_m: 7.9,
                y_m: 1.68
            }]
        );
        assert_eq!(s.obstacles[0].image, "barrel");
        assert_eq!(s.control.avoid_threshold, 0.55);
        assert_eq!(s.robot_radius_m, 0.25);
    }

    #[test]
    fn unknown_keys_are_rejected_with_file_and_key() {
        let e = parse(&format!("{TABLE6}\n[camera]\nnoise = 3\n"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("test.toml:") && e.contains("noise"), "{e}");
        let e = parse(&TABLE6.replace("step_m", "stepsize_m"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("stepsize_m") || e.contains("step_m"), "{e}");
    }

    #[test]
    fn missing_fields_are_named() {
        let e = parse(&TABLE6.replace("heading_deg = 66.7", ""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("heading_deg"), "{e}");
    }

    #[test]
    fn impossible_geometry_lists_every_problem() {
        let text = TABLE6
            .replace(
                "x_m = 7.90\n        y_m = 1.68",
                "x_m = 5.1\n        y_m = 2.1",
            )
            .replace(
                "diameter_m = 0.60",
                "diameter_m = 0.60\n        height_m = -1.0",
            );
        let e = parse(&text).unwrap_err();
        let ScenarioError::Invalid { problems, .. } = &e else {
            panic!("{e}")
        };
        let keys: Vec<&str> = problems.iter().map(|(k, _)| k.as_str()).collect();
        assert!(keys.contains(&"target"), "{keys:?}");
        assert!(keys.contains(&"obstacles[0].height_m"), "{keys:?}");
        let e = parse(&TABLE6.replace("diameter_m = 0.60", "diameter_m = -0.6"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("obstacles[0].diameter_m"), "{e}");
    }
}
