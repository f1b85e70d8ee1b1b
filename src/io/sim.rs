//! The simulator as the daemon's camera, GPS and motor backends (ARCHITECTURE: "it plugs in
//! as camera, gps and motor backends, so `odbot run` with the sim config is the same daemon
//! that runs on the robot").
//!
//! One [`SimWorld`] is shared by the three backends. Time is the daemon's clock: whoever
//! touches the world first advances the vehicle model to "now" with the last motor command,
//! in steps of at most `MAX_STEP_MS`, checking for collisions on the way. The camera
//! renders the view from the vehicle's pose outside the lock (the renderer is read-only).

use crate::control::{Enu, MotorCommand};
use crate::io::camera::{CameraError, CapturedFrame, FrameSource};
use crate::io::clock::Clock;
use crate::rng::Rng;
use crate::sim::closed_loop::frame_effects;
use crate::sim::gps::SimGps;
use crate::sim::render::Pose;
use crate::sim::scenario::{Scenario, ScenarioError};
use crate::sim::vehicle::{Vehicle, VehicleState};
use crate::sim::world::World;
use crate::vision::RgbImage;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

/// The built-in scenario (the thesis' Table 6).
pub const TABLE6_TOML: &str = include_str!("../../config/scenarios/table6.toml");

/// Longest integration step of the vehicle model.
const MAX_STEP_MS: u64 = 10;

/// Loads `path`, or the built-in Table 6 when it is empty.
pub fn load_world(path: &Path) -> Result<World, ScenarioError> {
    if path.as_os_str().is_empty() {
        let s = Scenario::parse(
            TABLE6_TOML,
            "config/scenarios/table6.toml",
            PathBuf::from("config/scenarios"),
        )?;
        World::new(s, "config/scenarios/table6.toml (built in)")
    } else {
        World::load(path)
    }
}

/// How the simulated run went, for the log at the end.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimOutcome {
    pub position: Enu,
    pub collided: bool,
    pub min_clearance_m: f64,
    pub path_length_m: f64,
}

struct State {
    vehicle: Vehicle,
    command: MotorCommand,
    t_ms: u64,
    collided: bool,
    min_clearance_m: f64,
    path_length_m: f64,
    gps: SimGps,
    effects_rng: Rng,
    iris_phase: f64,
    /// The next frame is the reference view (no obstacles).
    reference_pending: bool,
}

/// The simulated world the sim backends share.
pub struct SimWorld {
    world: Arc<World>,
    state: Mutex<State>,
}

impl SimWorld {
    /// The world at `start_ms`, the robot at rest at the scenario's start pose.
    pub fn new(world: World, start_ms: u64, gps_rate_hz: f64) -> Self {
        let s = &world.scenario;
        let vehicle = Vehicle::new(
            s.vehicle,
            VehicleState {
                x_m: s.robot.x_m,
                y_m: s.robot.y_m,
                heading_deg: s.robot.heading_deg.rem_euclid(360.0),
                speed_mps: 0.0,
                steer_deg: 0.0,
            },
        );
        let gps = SimGps::new(
            world.frame,
            gps_rate_hz,
            s.gps.noise_m,
            s.world.seed ^ 0x6E55,
        );
        let state = State {
            min_clearance_m: world.clearance_m(s.robot.x_m, s.robot.y_m),
            vehicle,
            command: MotorCommand::STOP,
            t_ms: start_ms,
            collided: false,
            path_length_m: 0.0,
            gps,
            effects_rng: Rng::new(s.world.seed ^ 0xF00D),
            iris_phase: 0.0,
            reference_pending: true,
        };
        Self {
            world: Arc::new(world),
            state: Mutex::new(state),
        }
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic elsewhere while holding the lock leaves a consistent vehicle state (each
        // integration step is applied whole), so a poisoned lock is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn advance(world: &World, st: &mut State, t_ms: u64) {
        while st.t_ms < t_ms {
            let dt_ms = (t_ms - st.t_ms).min(MAX_STEP_MS);
            st.t_ms += dt_ms;
            if st.collided {
                continue;
            }
            let before = (st.vehicle.state.x_m, st.vehicle.state.y_m);
            st.vehicle.step(st.command, dt_ms as f64 / 1000.0);
            let (x, y) = (st.vehicle.state.x_m, st.vehicle.state.y_m);
            st.path_length_m += (x - before.0).hypot(y - before.1);
            let clearance = world.clearance_m(x, y);
            st.min_clearance_m = st.min_clearance_m.min(clearance);
            if clearance < 0.0 {
                st.collided = true;
                st.vehicle.state.speed_mps = 0.0;
                tracing::error!(x_m = x, y_m = y, "simulator: the robot hit an obstacle");
            }
        }
    }

    /// The motor backend: the command acts from `t_ms` on.
    pub fn set_command(&self, t_ms: u64, command: MotorCommand) {
        let mut st = self.lock();
        Self::advance(&self.world, &mut st, t_ms);
        st.command = command;
    }

    /// The GPS backend: the NMEA sentences due at `t_ms`.
    pub fn gps_lines(&self, t_ms: u64) -> Vec<String> {
        let mut st = self.lock();
        Self::advance(&self.world, &mut st, t_ms);
        let v = st.vehicle.state;
        st.gps
            .poll(t_ms, Enu::new(v.x_m, v.y_m), v.speed_mps, v.heading_deg)
    }

    /// The camera backend: renders the view at `t_ms` into `buf` (reused between frames).
    ///
    /// The first frame is the view without the obstacles: perception takes its first frame
    /// as the reference, and the thesis' simulator "builds the reference frame" of the empty
    /// scene before the run (section 9.4.2), as `sim::closed_loop` does. A robot in the field
    /// starts with a clear view instead.
    pub fn render(&self, t_ms: u64, buf: &mut Vec<u8>) -> Option<RgbImage> {
        let (pose, effects, camera, mut noise_rng, reference) = {
            let mut st = self.lock();
            Self::advance(&self.world, &mut st, t_ms);
            let v = st.vehicle.state;
            let pose = Pose {
                x_m: v.x_m,
                y_m: v.y_m,
                heading_deg: v.heading_deg,
            };
            let st = &mut *st;
            let (effects, camera) =
                frame_effects(&self.world, &mut st.effects_rng, &mut st.iris_phase);
            let seed = st.effects_rng.next_u64();
            let reference = std::mem::take(&mut st.reference_pending);
            (pose, effects, camera, Rng::new(seed), reference)
        };
        let renderer = crate::sim::render::Renderer {
            camera,
            backdrop: self.world.renderer.backdrop.clone(),
        };
        let obstacles = if reference {
            &[][..]
        } else {
            &self.world.obstacles[..]
        };
        renderer.render_into(pose, obstacles, effects, &mut noise_rng, buf);
        RgbImage::new(camera.width_px, camera.height_px, std::mem::take(buf)).ok()
    }

    pub fn outcome(&self, t_ms: u64) -> SimOutcome {
        let mut st = self.lock();
        Self::advance(&self.world, &mut st, t_ms);
        SimOutcome {
            position: Enu::new(st.vehicle.state.x_m, st.vehicle.state.y_m),
            collided: st.collided,
            min_clearance_m: st.min_clearance_m,
            path_length_m: st.path_length_m,
        }
    }
}

/// The sim camera backend: renders the view from the vehicle's pose at the daemon's clock.
pub struct SimCamera {
    sim: Arc<SimWorld>,
    clock: Clock,
    fps: f64,
    buf: Vec<u8>,
}

impl SimCamera {
    pub fn new(sim: Arc<SimWorld>, clock: Clock, fps: f64) -> Self {
        Self {
            sim,
            clock,
            fps,
            buf: Vec::new(),
        }
    }
}

impl FrameSource for SimCamera {
    fn describe(&self) -> String {
        "sim (scene renderer)".into()
    }

    fn next_frame(&mut self) -> Result<Option<CapturedFrame>, CameraError> {
        match self.sim.render(self.clock.now_ms(), &mut self.buf) {
            Some(image) => Ok(Some(CapturedFrame { image, raw: None })),
            None => Err(CameraError::BadFrame {
                source_name: self.describe(),
                reason: "renderer produced a frame of the wrong size".into(),
            }),
        }
    }

    fn pace_fps(&self) -> Option<f64> {
        Some(self.fps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vehicle_moves_with_the_last_command_and_gps_reports_it() {
        let world = load_world(Path::new("")).expect("table 6");
        let sim = SimWorld::new(world, 1_000_000, 10.0);
        let start = sim.outcome(1_000_000).position;
        sim.set_command(
            1_000_000,
            MotorCommand {
                speed_mps: 1.0,
                steer_deg: 0.0,
            },
        );
        let lines = sim.gps_lines(1_003_000);
        assert_eq!(lines.len(), 3, "{lines:?}");
        let o = sim.outcome(1_003_000);
        // 1 m/s^2 to 1 m/s takes 1 s (0.5 m), then 2 s at 1 m/s: 2.5 m along 66.73 deg.
        let moved = o.position.distance_m(start);
        assert!((moved - 2.5).abs() < 0.05, "{moved}");
        assert!(!o.collided && o.min_clearance_m > 0.0);
        let mut buf = Vec::new();
        let img = sim.render(1_003_000, &mut buf).expect("frame");
        assert_eq!((img.width(), img.height()), (320, 240));
    }

    #[test]
    fn driving_into_the_obstacle_is_a_collision_and_the_robot_stays_put() {
        let world = load_world(Path::new("")).expect("table 6");
        let sim = SimWorld::new(world, 0, 10.0);
        sim.set_command(
            0,
            MotorCommand {
                speed_mps: 1.0,
                steer_deg: 0.0,
            },
        );
        let o = sim.outcome(20_000);
        assert!(o.collided, "{o:?}");
        // The obstacle is 5.44 m ahead: the robot stops at contact, 0.55 m before its centre.
        assert!(o.position.distance_m(Enu::new(5.0, 2.15)) > 0.5, "{o:?}");
    }
}
