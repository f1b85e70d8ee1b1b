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
use crate::control::avoid::{PresenceReading, Side};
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
    /// Whether the left and right presences are computed too (only when the avoidance policy
    /// reads them: they cost two more regions' descriptors per frame).
    pub sides: bool,
}

impl VisionEstimator {
    pub fn new(perception: Perception) -> Self {
        Self {
            perception,
            errors: 0,
            sides: false,
        }
    }

    /// The estimator with the side presences on or off.
    pub fn with_sides(mut self, sides: bool) -> Self {
        if sides {
            self.perception.enable_sides();
        }
        self.sides = sides;
        self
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
        let Some(frame) = frame else {
            self.errors += 1;
            return PresenceReading::default();
        };
        let centre = match self.perception.process(frame) {
            Ok(r) => r.presence,
            Err(_) => {
                self.errors += 1;
                return PresenceReading::default();
            }
        };
        if !self.sides {
            return PresenceReading {
                centre,
                left: None,
                right: None,
            };
        }
        match self.perception.process_sides(frame) {
            Some(Ok(s)) => PresenceReading {
                centre,
                left: Some(s.left),
                right: Some(s.right),
            },
            _ => {
                self.errors += 1;
                PresenceReading {
                    centre,
                    left: None,
                    right: None,
                }
            }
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
        let (left, right) = ideal::side_presence(cam, pose, &world.discs);
        PresenceReading {
            centre: ideal::presence(cam, pose, &world.discs, self.rule),
            left: Some(left),
            right: Some(right),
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
    /// Left and right presences (NaN when the estimator does not compute them).
    pub presence_left: f64,
    pub presence_right: f64,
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
    /// Side of each avoidance episode, in order (extra field).
    pub turn_sides: Vec<Side>,
    /// Where and how the run collided (extra field; `null` without a collision).
    pub collision: Option<Collision>,
    /// Virtual time of the run's last tick: the time to target when it was reached (not in
    /// the JSON of interfaces.md; the `--random` summary and outcomes report it).
    #[serde(skip)]
    pub time_s: f64,
    #[serde(skip)]
    pub trace: Vec<StepRecord>,
    #[serde(skip)]
    pub render_ms: f64,
    #[serde(skip)]
    pub estimate_ms: f64,
}

/// The circumstances of a collision, for diagnosing failures.
#[derive(Clone, Debug, Serialize)]
pub struct Collision {
    /// Index of the obstacle hit, in scenario order.
    pub obstacle: usize,
    /// Its signed distance from the straight start-to-target line (positive = right of it).
    pub obstacle_offset_m: f64,
    /// Its bearing from the robot's heading at the collision (positive = right).
    pub bearing_deg: f64,
    /// Whether an avoidance episode was running on the last tick.
    pub avoiding: bool,
    /// Steps since the last avoidance episode ended (`null`: none had ended).
    pub steps_since_avoidance: Option<usize>,
    /// Centre presence of the last tick.
    pub presence: f64,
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
    let mut last_end: Option<usize> = None;
    let mut result = RunResult {
        controller: estimator.name().to_string(),
        reached: false,
        collided: false,
        min_clearance_m: world.clearance_m(s.robot.x_m, s.robot.y_m),
        path_length_m: 0.0,
        turning_points: Vec::new(),
        steps: 0,
        turn_sides: Vec::new(),
        collision: None,
        time_s: 0.0,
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
                EventKind::AvoidanceStart => {
                    result.turning_points.push([st.x_m, st.y_m]);
                    result.turn_sides.push(if out.command.steer_deg < 0.0 {
                        Side::Left
                    } else {
                        Side::Right
                    });
                }
                EventKind::AvoidanceEnd => last_end = Some(step),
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
            presence_left: presence.left.unwrap_or(f64::NAN),
            presence_right: presence.right.unwrap_or(f64::NAN),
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
        result.time_s = t_ms as f64 / 1000.0;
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
            result.collision = collision_of(world, &vehicle.state, &out, presence, step, last_end);
            break;
        }
    }
    result
}

fn collision_of(
    world: &World,
    st: &VehicleState,
    out: &crate::control::TickOutput,
    presence: PresenceReading,
    step: usize,
    last_end: Option<usize>,
) -> Option<Collision> {
    let (i, d) = world.discs.iter().enumerate().min_by(|a, b| {
        let da = (a.1.x_m - st.x_m).hypot(a.1.y_m - st.y_m) - a.1.diameter_m / 2.0;
        let db = (b.1.x_m - st.x_m).hypot(b.1.y_m - st.y_m) - b.1.diameter_m / 2.0;
        da.total_cmp(&db)
    })?;
    let s = &world.scenario;
    let (sx, sy) = (s.robot.x_m, s.robot.y_m);
    let offset = match world.route.last() {
        Some(t) => {
            let (ux, uy) = (t.x_m - sx, t.y_m - sy);
            let len = ux.hypot(uy).max(1e-9);
            // Right of the direction of travel: cross product sign for x east, y north.
            ((d.x_m - sx) * uy - (d.y_m - sy) * ux) / len
        }
        None => 0.0,
    };
    let bearing = (d.x_m - st.x_m).atan2(d.y_m - st.y_m).to_degrees();
    Some(Collision {
        obstacle: i,
        obstacle_offset_m: offset,
        bearing_deg: crate::control::geo::angle_diff_deg(st.heading_deg, bearing),
        avoiding: out.snapshot.avoiding,
        steps_since_avoidance: last_end.map(|e| step - e),
        presence: presence.centre,
    })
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
