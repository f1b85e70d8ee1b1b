//! Waypoint navigation in the local ENU frame: which waypoint is current, bearing and distance
//! to it, arrival, and the steering that turns the robot towards it (proportional on the
//! heading error, or pure pursuit for a car-like robot). Pure and stepped by the controller.

use super::geo::{angle_diff_deg, Enu};
use serde::{Deserialize, Serialize};

/// How heading errors become steering angles.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Steering {
    /// steer = gain x heading error, clamped to the steering limit.
    Proportional { gain: f64 },
    /// Pure pursuit on the waypoint: steer = atan(2 L sin(alpha) / ld) with the wheelbase L
    /// and ld the distance to the waypoint, at least `min_lookahead_m`.
    PurePursuit {
        wheelbase_m: f64,
        min_lookahead_m: f64,
    },
}

/// Navigation settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavParams {
    /// A waypoint is reached within this distance.
    pub arrival_radius_m: f64,
    pub cruise_speed_mps: f64,
    pub max_steer_deg: f64,
    pub steering: Steering,
    /// Heading errors smaller than this are not corrected. The thesis' simulator navigates
    /// "if necessary"; a deadband also stops steering chatter on noisy GPS headings. 0 = off.
    pub heading_deadband_deg: f64,
    /// Within this distance of the last waypoint the speed ramps down (0 = no ramp).
    pub slowdown_radius_m: f64,
}

impl Default for NavParams {
    fn default() -> Self {
        Self {
            arrival_radius_m: 0.30,
            cruise_speed_mps: 1.0,
            max_steer_deg: 30.0,
            steering: Steering::PurePursuit {
                wheelbase_m: 0.40,
                min_lookahead_m: 1.0,
            },
            heading_deadband_deg: 0.0,
            slowdown_radius_m: 0.0,
        }
    }
}

/// What navigation wants this tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NavCommand {
    pub speed_mps: f64,
    pub steer_deg: f64,
    /// Index of the current waypoint (after any arrival this tick).
    pub waypoint_index: usize,
    pub distance_m: f64,
    pub bearing_deg: f64,
}

/// The outcome of one navigation step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NavStep {
    /// Driving to the current waypoint; `arrived` names a waypoint reached this tick.
    Drive {
        command: NavCommand,
        arrived: Option<usize>,
    },
    /// The last waypoint was reached (now or before).
    Complete { arrived: Option<usize> },
    /// There is no mission.
    Idle,
}

/// The mission: waypoints in the local frame and the index of the current one.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Navigator {
    waypoints: Vec<Enu>,
    index: usize,
}

impl Navigator {
    pub fn new(waypoints: Vec<Enu>) -> Self {
        Self {
            waypoints,
            index: 0,
        }
    }

    /// Replaces the mission and starts from its first waypoint.
    pub fn replace(&mut self, waypoints: Vec<Enu>) {
        self.waypoints = waypoints;
        self.index = 0;
    }

    pub fn waypoints(&self) -> &[Enu] {
        &self.waypoints
    }

    pub fn index(&self) -> usize {
        self.index
    }

    pub fn is_complete(&self) -> bool {
        !self.waypoints.is_empty() && self.index >= self.waypoints.len()
    }

    pub fn current(&self) -> Option<Enu> {
        self.waypoints.get(self.index).copied()
    }

    /// Steering towards `target` from `pos` with heading `heading_deg`.
    pub fn steer_towards(params: &NavParams, pos: Enu, heading_deg: f64, target: Enu) -> f64 {
        let bearing = pos.bearing_deg(target);
        let err_deg = angle_diff_deg(heading_deg, bearing);
        if err_deg.abs() < params.heading_deadband_deg {
            return 0.0;
        }
        let steer = match params.steering {
            Steering::Proportional { gain } => gain * err_deg,
            Steering::PurePursuit {
                wheelbase_m,
                min_lookahead_m,
            } => {
                let ld = pos.distance_m(target).max(min_lookahead_m).max(1e-6);
                // Behind the robot the pure-pursuit arc degenerates; turn fully that way.
                if err_deg.abs() >= 90.0 {
                    params.max_steer_deg * err_deg.signum()
                } else {
                    (2.0 * wheelbase_m * err_deg.to_radians().sin() / ld)
                        .atan()
                        .to_degrees()
                }
            }
        };
        steer.clamp(-params.max_steer_deg, params.max_steer_deg)
    }

    /// One step: checks arrival, then steers to the current waypoint.
    pub fn step(&mut self, params: &NavParams, pos: Enu, heading_deg: f64) -> NavStep {
        if self.waypoints.is_empty() {
            return NavStep::Idle;
        }
        let mut arrived = None;
        if let Some(target) = self.current() {
            if pos.distance_m(target) <= params.arrival_radius_m {
                arrived = Some(self.index);
                self.index += 1;
            }
        }
        let Some(target) = self.current() else {
            return NavStep::Complete { arrived };
        };
        let distance_m = pos.distance_m(target);
        let last = self.index + 1 == self.waypoints.len();
        let mut speed_mps = params.cruise_speed_mps;
        if last && params.slowdown_radius_m > 0.0 && distance_m < params.slowdown_radius_m {
            speed_mps *= (distance_m / params.slowdown_radius_m).max(0.25);
        }
        NavStep::Drive {
            command: NavCommand {
                speed_mps,
                steer_deg: Self::steer_towards(params, pos, heading_deg, target),
                waypoint_index: self.index,
                distance_m,
                bearing_deg: pos.bearing_deg(target),
            },
            arrived,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> NavParams {
        NavParams::default()
    }

    #[test]
    fn steers_right_when_the_waypoint_is_to_the_right() {
        let p = params();
        let s = Navigator::steer_towards(&p, Enu::new(0.0, 0.0), 0.0, Enu::new(5.0, 5.0));
        assert!(s > 0.0);
        let s = Navigator::steer_towards(&p, Enu::new(0.0, 0.0), 0.0, Enu::new(-5.0, 5.0));
        assert!(s < 0.0);
        let s = Navigator::steer_towards(&p, Enu::new(0.0, 0.0), 0.0, Enu::new(0.0, 5.0));
        assert_eq!(s, 0.0);
        // Behind: full lock towards the nearer side.
        let s = Navigator::steer_towards(&p, Enu::new(0.0, 0.0), 0.0, Enu::new(1.0, -5.0));
        assert_eq!(s, 30.0);
    }

    #[test]
    fn proportional_steering_is_clamped_and_deadband_respected() {
        let p = NavParams {
            steering: Steering::Proportional { gain: 2.0 },
            heading_deadband_deg: 5.0,
            ..params()
        };
        let o = Enu::new(0.0, 0.0);
        assert_eq!(
            Navigator::steer_towards(&p, o, 0.0, o.offset(4.0, 10.0)),
            0.0
        );
        let s = Navigator::steer_towards(&p, o, 0.0, o.offset(10.0, 10.0));
        assert!((s - 20.0).abs() < 1e-9);
        assert_eq!(
            Navigator::steer_towards(&p, o, 0.0, o.offset(60.0, 10.0)),
            30.0
        );
    }

    #[test]
    fn arrival_advances_and_the_last_one_completes() {
        let mut n = Navigator::new(vec![Enu::new(0.0, 1.0), Enu::new(0.0, 2.0)]);
        let p = params();
        match n.step(&p, Enu::new(0.0, 0.0), 0.0) {
            NavStep::Drive { command, arrived } => {
                assert_eq!(arrived, None);
                assert_eq!(command.waypoint_index, 0);
                assert!((command.distance_m - 1.0).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        match n.step(&p, Enu::new(0.0, 0.9), 0.0) {
            NavStep::Drive { command, arrived } => {
                assert_eq!(arrived, Some(0));
                assert_eq!(command.waypoint_index, 1);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            n.step(&p, Enu::new(0.0, 1.95), 0.0),
            NavStep::Complete { arrived: Some(1) }
        );
        assert!(n.is_complete());
        assert_eq!(
            n.step(&p, Enu::new(0.0, 1.95), 0.0),
            NavStep::Complete { arrived: None }
        );
        assert_eq!(
            Navigator::default().step(&p, Enu::default(), 0.0),
            NavStep::Idle
        );
    }
}
