//! The simulator's closed loop (thesis chapter 9.4.2): each step renders what the camera sees,
//! estimates the obstacle presence (the vision pipeline, or the ideal reference from the known
//! geometry), steps the same controller the robot runs, and moves the vehicle model. A run
//! ends when the mission completes, the robot collides, or the step budget is spent.
//!
//! Time is virtual: one step lasts `step_m / cruise_speed_mps` seconds, so at cruise speed the
//! robot moves the thesis' 0.10 m per step. The robot starts at cruise speed, as the thesis'
//! simulator moved it a constant step from the first frame.

use super::ideal::{self, IdealRule};
use super::render::{Camera, Pose, SensorEffects};
use super::vehicle::{Vehicle, VehicleState};
use super::world::World;
use crate::control::avoid::PresenceReading;
use crate::control::{Controller, EventKind, Located, Mode, Perceived, TickInput};
use crate::perception::pipeline::Perception;
use crate::rng::Rng;
use crate::vision::RgbImage;
use serde::Serialize;

/// Something that turns what the robot sees into a presence reading.
pub trait Estimator {
    fn name(&self) -> &'static str;
    /// Whether it looks at the rendered frame (the ideal reference does not, which makes its
    /// runs fast).
    fn needs_frame(&self) -> bool;
    /// Called once before a run (the vision estimator takes its reference frame here).
    fn start(&mut self, _world: &World) {}
    fn estimate(&mut self, frame: Option<&RgbImage>, pose: Pose, world: &World) -> PresenceReading;
}

/// The vision pipeline in the loop: the same [`Perception`] stage the robot runs.
///
/// Reference frame: the thesis' simulator "builds the reference frame" before the run
/// (section 9.4.2); here it is the view from the start pose with no obstacles, rendered with
/// the scenario's camera effects. (On the robot the reference is the first camera frame.)
pub struct VisionEstimator {
    pub perception: Perception,
    /// Frames whose features could not be computed (counted, presence taken as 0).
    pub errors: usize,
}

impl VisionEstimator {
    pub fn new(perception: Perception) -> Self {
        Self {
            perception,
            errors: 0,
        }
    }
}

impl Estimator for VisionEstimator {
    fn name(&self) -> &'static str {
        "vision"
    }

    fn needs_frame(&self) -> bool {
        true
    }

    fn start(&mut self, world: &World) {
        self.perception.reset_reference();
        let s = &world.scenario;
        let pose = Pose {
            x_m: s.robot.x_m,
            y_m: s.robot.y_m,
            heading_deg: s.robot.heading_deg,
        };
        let effects = SensorEffects {
            gain: s.camera.gain,
            noise_sigma: s.camera.noise_sigma,
        };
        let mut rng = Rng::new(s.world.seed ^ 0x5EF);
        let mut buf = Vec::new();
        world
            .renderer
            .render_into(pose, &[], effects, &mut rng, &mut buf);
        let cam = world.renderer.camera;
        if let Ok(img) = RgbImage::new(cam.width_px, cam.height_px, buf) {
            if self.perception.process(&img).is_err() {
                self.errors += 1;
            }
        }
    }

    fn estimate(
        &mut self,
        frame: Option<&RgbImage>,
        _pose: Pose,
        _world: &World,
    ) -> PresenceReading {
        let centre = match frame.map(|f| self.perception.process(f)) {
            Some(Ok(r)) => r.presence,
            _ => {
                self.errors += 1;
                0.0
            }
        };
        PresenceReading {
            centre,
            left: None,
            right: None,
        }
    }
}

/// The thesis' ideal reference.
pub struct IdealEstimator {
    pub rule: IdealRule,
}

impl Estimator for IdealEstimator {
    fn name(&self) -> &'static str {
        match self.rule {
            IdealRule::Thesis => "ideal",
            IdealRule::VisibleWidth => "ideal_visible",
        }
    }

    fn needs_frame(&self) -> bool {
        false
    }

    fn estimate(
        &mut self,
        _frame: Option<&RgbImage>,
        pose: Pose,
        world: &World,
    ) -> PresenceReading {
        let cam = &world.renderer.camera;
        PresenceReading {
            centre: ideal::presence(cam, pose, &world.discs, self.rule),
            left: None,
            right: None,
        }
    }
}

/// One simulation step, as `--csv` writes it.
#[derive(Clone, Debug, Serialize)]
pub struct StepRecord {
    pub step: usize,
    pub t_ms: u64,
    pub x_m: f64,
    pub y_m: f64,
    pub heading_deg: f64,
    pub presence: f64,
    pub ideal_thesis: f64,
    pub ideal_visible: f64,
    pub avoiding: bool,
    pub speed_mps: f64,
    pub steer_deg: f64,
    pub clearance_m: f64,
}

/// The outcome of one run (interfaces.md `odbot simulate --json`).
#[derive(Clone, Debug, Serialize)]
pub struct RunResult {
    pub controller: String,
    pub reached: bool,
    pub collided: bool,
    pub min_clearance_m: f64,
    pub path_length_m: f64,
    pub turning_points: Vec<[f64; 2]>,
    pub steps: usize,
    #[serde(skip)]
    pub trace: Vec<StepRecord>,
    #[serde(skip)]
    pub render_ms: f64,
    #[serde(skip)]
    pub estimate_ms: f64,
}

/// Sensor effects of one frame: noise, auto-iris gain and shake, drawn from the run's RNG.
/// (The closed loop and the daemon's simulated camera draw them the same way.)
pub fn frame_effects(
    world: &World,
    rng: &mut Rng,
    iris_phase: &mut f64,
) -> (SensorEffects, Camera) {
    let spec = world.scenario.camera;
    let mut gain = spec.gain;
    if spec.auto_iris > 0.0 {
        // A slow random walk of the iris, bounded to +-auto_iris.
        *iris_phase = (*iris_phase + rng.uniform(-0.15, 0.15)).clamp(-1.0, 1.0);
        gain *= 1.0 + spec.auto_iris * *iris_phase;
    }
    let mut camera = world.renderer.camera;
    if spec.shake_deg > 0.0 {
        camera.roll_deg = rng.uniform(-spec.shake_deg, spec.shake_deg);
        camera.pitch_deg = rng.uniform(-spec.shake_deg, spec.shake_deg);
    }
    (
        SensorEffects {
            gain,
            noise_sigma: spec.noise_sigma,
        },
        camera,
    )
}

/// Runs the scenario once with `estimator` in the loop.
pub fn run(world: &World, estimator: &mut dyn Estimator) -> RunResult {
    estimator.start(world);
    let s = &world.scenario;
    let dt_s = s.step_m / s.control.cruise_speed_mps;
    let mut vehicle = Vehicle::new(
        s.vehicle,
        VehicleState {
            x_m: s.robot.x_m,
            y_m: s.robot.y_m,
            heading_deg: s.robot.heading_deg.rem_euclid(360.0),
            speed_mps: s.control.cruise_speed_mps.min(s.vehicle.max_speed_mps),
            steer_deg: 0.0,
        },
    );
    let mut controller = Controller::new(world.control, Mode::Auto, world.route.clone());
    let mut rng = Rng::new(s.world.seed ^ 0xF00D);
    let mut gps_rng = Rng::new(s.world.seed ^ 0x6E55);
    let mut iris_phase = 0.0;
    let mut frame_buf = Vec::new();
    let mut result = RunResult {
        controller: estimator.name().to_string(),
        reached: false,
        collided: false,
        min_clearance_m: world.clearance_m(s.robot.x_m, s.robot.y_m),
        path_length_m: 0.0,
        turning_points: Vec::new(),
        steps: 0,
        trace: Vec::new(),
        render_ms: 0.0,
        estimate_ms: 0.0,
    };
    for step in 0..s.max_steps {
        let t_ms = (step as f64 * dt_s * 1000.0).round() as u64;
        let st = vehicle.state;
        let pose = Pose {
            x_m: st.x_m,
            y_m: st.y_m,
            heading_deg: st.heading_deg,
        };
        let frame = if estimator.needs_frame() {
            let (effects, camera) = frame_effects(world, &mut rng, &mut iris_phase);
            let t0 = std::time::Instant::now();
            let renderer = super::render::Renderer {
                camera,
                backdrop: world.renderer.backdrop.clone(),
            };
            renderer.render_into(pose, &world.obstacles, effects, &mut rng, &mut frame_buf);
            result.render_ms += t0.elapsed().as_secs_f64() * 1e3;
            RgbImage::new(
                camera.width_px,
                camera.height_px,
                std::mem::take(&mut frame_buf),
            )
            .ok()
        } else {
            None
        };
        let t0 = std::time::Instant::now();
        let presence = estimator.estimate(frame.as_ref(), pose, world);
        result.estimate_ms += t0.elapsed().as_secs_f64() * 1e3;
        if let Some(f) = frame {
            frame_buf = f.into_raw();
        }
        let noise = s.gps.noise_m;
        let position = crate::control::Enu::new(
            st.x_m + noise * gps_rng.normal(),
            st.y_m + noise * gps_rng.normal(),
        );
        let perceived = Perceived {
            presence,
            frame: step as u64,
            captured_ms: t_ms,
            latency_ms: 0.0,
        };
        let located = Located {
            position,
            heading_deg: st.heading_deg,
            fix_ms: t_ms,
            fix_ok: true,
        };
        let out = controller.step(TickInput {
            t_ms,
            perceived: Some(&perceived),
            located: Some(&located),
            commands: &[],
        });
        for e in &out.events {
            match e.kind {
                EventKind::AvoidanceStart => result.turning_points.push([st.x_m, st.y_m]),
                EventKind::MissionComplete => result.reached = true,
                _ => {}
            }
        }
        let clearance = world.clearance_m(st.x_m, st.y_m);
        result.trace.push(StepRecord {
            step,
            t_ms,
            x_m: st.x_m,
            y_m: st.y_m,
            heading_deg: st.heading_deg,
            presence: presence.centre,
            ideal_thesis: ideal::presence(
                &world.renderer.camera,
                pose,
                &world.discs,
                IdealRule::Thesis,
            ),
            ideal_visible: ideal::presence(
                &world.renderer.camera,
                pose,
                &world.discs,
                IdealRule::VisibleWidth,
            ),
            avoiding: out.snapshot.avoiding,
            speed_mps: out.command.speed_mps,
            steer_deg: out.command.steer_deg,
            clearance_m: clearance,
        });
        result.steps = step + 1;
        if result.reached {
            break;
        }
        let before = (vehicle.state.x_m, vehicle.state.y_m);
        vehicle.step(out.command, dt_s);
        result.path_length_m += (vehicle.state.x_m - before.0).hypot(vehicle.state.y_m - before.1);
        let clearance = world.clearance_m(vehicle.state.x_m, vehicle.state.y_m);
        result.min_clearance_m = result.min_clearance_m.min(clearance);
        if clearance < 0.0 {
            result.collided = true;
            break;
        }
    }
    result
}

/// Distance between the first turning points of two runs, if both have one.
pub fn turning_point_discrepancy_m(a: &RunResult, b: &RunResult) -> Option<f64> {
    match (a.turning_points.first(), b.turning_points.first()) {
        (Some(p), Some(q)) => Some((p[0] - q[0]).hypot(p[1] - q[1])),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table6() -> World {
        World::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/scenarios/table6.toml"
        )))
        .expect("shipped scenario")
    }

    #[test]
    fn ideal_table6_run_turns_and_reaches_the_target_without_collision() {
        let world = table6();
        let r = run(
            &world,
            &mut IdealEstimator {
                rule: IdealRule::Thesis,
            },
        );
        assert!(r.reached && !r.collided, "{r:?}");
        assert!(!r.turning_points.is_empty());
        let tp = r.turning_points[0];
        // 1.5/d > 0.55 below d = 2.73 m: the turn starts about there from the obstacle.
        let d = (tp[0] - 5.0).hypot(tp[1] - 2.15);
        assert!((2.6..=2.8).contains(&d), "turning point {tp:?} at {d} m");
        assert!(r.min_clearance_m > 0.0);
        println!(
            "{:?} tp {:?} clearance {} length {}",
            r.steps, r.turning_points, r.min_clearance_m, r.path_length_m
        );
    }
}
