//! The OdBot 2 vehicle model: the "steering equation" of thesis section 4.2.1, which the
//! thesis names but does not give. OdBot 2 is car-like (front-wheel steering), so this is the
//! kinematic bicycle model with actuator limits:
//!
//! - yaw rate = v * tan(steer) / wheelbase; position integrated exactly along the arc for a
//!   step of constant speed and steering;
//! - speed follows the command within the acceleration and braking limits, capped at the
//!   thesis' 2 m/s maximum (Table 1);
//! - the steering angle follows the command at a limited slew rate and is capped at the
//!   steering lock.
//!
//! Default parameters (documented in the README and in `config/scenarios/*.toml`), chosen for
//! an 8.5 kg, roughly 0.5 m long rover: wheelbase 0.40 m, steering lock 30 deg (turning radius
//! 0.69 m), steering slew 180 deg/s, acceleration 1.0 m/s^2, braking 2.0 m/s^2.

use crate::control::MotorCommand;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    pub wheelbase_m: f64,
    pub max_steer_deg: f64,
    pub max_steer_rate_deg_s: f64,
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            wheelbase_m: 0.40,
            max_steer_deg: 30.0,
            max_steer_rate_deg_s: 180.0,
            max_speed_mps: 2.0,
            max_accel_mps2: 1.0,
            max_decel_mps2: 2.0,
        }
    }
}

impl VehicleParams {
    /// Problems with the parameters, as (key, reason).
    pub fn problems(&self) -> Vec<(&'static str, String)> {
        let mut p = Vec::new();
        let positive = [
            ("wheelbase_m", self.wheelbase_m),
            ("max_steer_rate_deg_s", self.max_steer_rate_deg_s),
            ("max_speed_mps", self.max_speed_mps),
            ("max_accel_mps2", self.max_accel_mps2),
            ("max_decel_mps2", self.max_decel_mps2),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                p.push((k, format!("must be a positive number, got {v}")));
            }
        }
        if !(self.max_steer_deg.is_finite()
            && self.max_steer_deg > 0.0
            && self.max_steer_deg < 89.0)
        {
            p.push((
                "max_steer_deg",
                format!("must be in (0, 89), got {}", self.max_steer_deg),
            ));
        }
        p
    }
}

/// The vehicle's true state in the local frame.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct VehicleState {
    pub x_m: f64,
    pub y_m: f64,
    /// Compass heading, degrees clockwise from north, [0, 360).
    pub heading_deg: f64,
    pub speed_mps: f64,
    pub steer_deg: f64,
}

#[derive(Clone, Debug)]
pub struct Vehicle {
    pub params: VehicleParams,
    pub state: VehicleState,
    /// Distance driven so far (odometry).
    pub odometer_m: f64,
}

fn approach(current: f64, target: f64, max_up: f64, max_down: f64) -> f64 {
    if target > current {
        (current + max_up).min(target)
    } else {
        (current - max_down).max(target)
    }
}

impl Vehicle {
    pub fn new(params: VehicleParams, state: VehicleState) -> Self {
        Self {
            params,
            state,
            odometer_m: 0.0,
        }
    }

    /// Advances the model by `dt_s` under `command`.
    pub fn step(&mut self, command: MotorCommand, dt_s: f64) {
        let p = &self.params;
        let s = &mut self.state;
        let target_speed = if command.speed_mps.is_finite() {
            command.speed_mps.clamp(-p.max_speed_mps, p.max_speed_mps)
        } else {
            0.0
        };
        let target_steer = if command.steer_deg.is_finite() {
            command.steer_deg.clamp(-p.max_steer_deg, p.max_steer_deg)
        } else {
            0.0
        };
        // Braking towards zero uses the braking limit, speeding up the acceleration limit.
        let speeding_up =
            target_speed.abs() > s.speed_mps.abs() && target_speed * s.speed_mps >= 0.0;
        let limit = if speeding_up {
            p.max_accel_mps2
        } else {
            p.max_decel_mps2
        } * dt_s;
        s.speed_mps = approach(s.speed_mps, target_speed, limit, limit);
        let slew = p.max_steer_rate_deg_s * dt_s;
        s.steer_deg = approach(s.steer_deg, target_steer, slew, slew);

        let distance = s.speed_mps * dt_s;
        let yaw_rate_per_m = s.steer_deg.to_radians().tan() / p.wheelbase_m;
        let dpsi = yaw_rate_per_m * distance;
        let h0 = s.heading_deg.to_radians();
        let (dx, dy) = if dpsi.abs() < 1e-9 {
            (distance * h0.sin(), distance * h0.cos())
        } else {
            // Exact arc of radius 1/curvature: compass heading turns clockwise for dpsi > 0.
            let r = 1.0 / yaw_rate_per_m;
            let h1 = h0 + dpsi;
            (r * (h0.cos() - h1.cos()), r * (h1.sin() - h0.sin()))
        };
        s.x_m += dx;
        s.y_m += dy;
        s.heading_deg = (s.heading_deg + dpsi.to_degrees()).rem_euclid(360.0);
        self.odometer_m += distance.abs();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_speed(speed: f64) -> Vehicle {
        Vehicle::new(
            VehicleParams::default(),
            VehicleState {
                speed_mps: speed,
                ..Default::default()
            },
        )
    }

    #[test]
    fn straight_line_north_at_one_metre_per_second() {
        let mut v = at_speed(1.0);
        for _ in 0..10 {
            v.step(
                MotorCommand {
                    speed_mps: 1.0,
                    steer_deg: 0.0,
                },
                0.1,
            );
        }
        assert!((v.state.y_m - 1.0).abs() < 1e-9 && v.state.x_m.abs() < 1e-9);
        assert!((v.odometer_m - 1.0).abs() < 1e-9);
    }

    #[test]
    fn full_lock_drives_a_circle_of_the_turning_radius() {
        let mut v = at_speed(1.0);
        v.state.steer_deg = 30.0;
        let radius = 0.40 / 30f64.to_radians().tan();
        let circumference = std::f64::consts::TAU * radius;
        let steps = 1000;
        let dt = circumference / steps as f64;
        let mut max_x: f64 = 0.0;
        for _ in 0..steps {
            v.step(
                MotorCommand {
                    speed_mps: 1.0,
                    steer_deg: 30.0,
                },
                dt,
            );
            max_x = max_x.max(v.state.x_m);
        }
        // Steering right from north: the circle lies east of the start, back at the start.
        assert!(
            v.state.x_m.abs() < 1e-6 && v.state.y_m.abs() < 1e-6,
            "{:?}",
            v.state
        );
        assert!((max_x - 2.0 * radius).abs() < 1e-3);
        assert!(v.state.heading_deg < 1e-6 || v.state.heading_deg > 360.0 - 1e-6);
    }

    #[test]
    fn acceleration_braking_and_steering_slew_are_limited() {
        let mut v = at_speed(0.0);
        v.step(
            MotorCommand {
                speed_mps: 2.0,
                steer_deg: 30.0,
            },
            0.1,
        );
        assert!((v.state.speed_mps - 0.1).abs() < 1e-12);
        assert!((v.state.steer_deg - 18.0).abs() < 1e-12);
        v.state.speed_mps = 2.0;
        v.step(MotorCommand::STOP, 0.1);
        assert!((v.state.speed_mps - 1.8).abs() < 1e-12);
        v.step(
            MotorCommand {
                speed_mps: 99.0,
                steer_deg: f64::NAN,
            },
            10.0,
        );
        assert_eq!(v.state.speed_mps, 2.0, "capped at the thesis' 2 m/s");
        assert_eq!(v.state.steer_deg, 0.0, "NaN steering means straight");
    }

    #[test]
    fn bad_parameters_are_named() {
        let p = VehicleParams {
            wheelbase_m: -1.0,
            max_steer_deg: 95.0,
            ..Default::default()
        };
        let keys: Vec<_> = p.problems().into_iter().map(|(k, _)| k).collect();
        assert_eq!(keys, vec!["wheelbase_m", "max_steer_deg"]);
    }
}
