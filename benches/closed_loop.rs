//! Criterion benchmarks of the simulator's closed loop at 320x240: one step (render the
//! camera frame, perceive, control, move the vehicle) and the whole Table 6 run with the
//! vision pipeline; and what the left and right presences of the `freer_side` policy add
//! (perception of one frame with and without them, and the step and run with them).

use criterion::{criterion_group, criterion_main, Criterion};
use odbot::control::{Controller, Located, Mode, Perceived, TickInput};
use odbot::perception::model::Model;
use odbot::perception::pipeline::Perception;
use odbot::rng::Rng;
use odbot::sim::closed_loop::{self, VisionEstimator};
use odbot::sim::render::{Pose, SensorEffects};
use odbot::sim::vehicle::{Vehicle, VehicleState};
use odbot::sim::world::World;
use odbot::vision::RgbImage;
use std::hint::black_box;
use std::path::Path;

fn table6() -> World {
    World::load(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/scenarios/table6.toml"
    )))
    .expect("shipped scenario")
}

fn closed_loop_step(c: &mut Criterion) {
    step_bench(c, "closed_loop/step_320x240", false);
    step_bench(c, "closed_loop/step_320x240_sides", true);
}

/// One closed-loop step; with `sides` the perception also computes the left and right
/// presences and the controller runs the `freer_side` policy.
fn step_bench(c: &mut Criterion, name: &str, sides: bool) {
    let mut world = table6();
    if sides {
        world.control.avoid = odbot::control::avoid::AvoidParams::freer_side();
    }
    let model = Model::builtin().expect("built-in model");
    let mut perception = Perception::new(&model, None, None).expect("model matches");
    if sides {
        perception.enable_sides();
    }
    let mut controller = Controller::new(world.control, Mode::Auto, world.route.clone());
    let mut vehicle = Vehicle::new(
        world.scenario.vehicle,
        VehicleState {
            x_m: 0.0,
            y_m: 0.0,
            heading_deg: world.scenario.robot.heading_deg,
            speed_mps: 1.0,
            steer_deg: 0.0,
        },
    );
    let mut rng = Rng::new(1);
    let mut buf = Vec::new();
    let effects = SensorEffects {
        gain: 1.0,
        noise_sigma: 2.0,
    };
    let mut t_ms = 0u64;
    c.bench_function(name, |b| {
        b.iter(|| {
            // Keep the robot on the approach so every step sees the obstacle.
            if vehicle.state.x_m > 2.0 {
                vehicle.state.x_m = 0.0;
                vehicle.state.y_m = 0.0;
            }
            let st = vehicle.state;
            let pose = Pose {
                x_m: st.x_m,
                y_m: st.y_m,
                heading_deg: st.heading_deg,
            };
            world
                .renderer
                .render_into(pose, &world.obstacles, effects, &mut rng, &mut buf);
            let img = RgbImage::new(320, 240, std::mem::take(&mut buf)).expect("frame");
            let presence = perception.process(&img).map(|r| r.presence).unwrap_or(0.0);
            let side = match perception.process_sides(&img) {
                Some(Ok(s)) => Some((s.left, s.right)),
                _ => None,
            };
            buf = img.into_raw();
            let per = Perceived {
                presence: odbot::control::avoid::PresenceReading {
                    centre: presence,
                    left: side.map(|s| s.0),
                    right: side.map(|s| s.1),
                },
                frame: t_ms / 100,
                captured_ms: t_ms,
                latency_ms: 0.0,
            };
            let loc = Located {
                position: odbot::control::Enu::new(st.x_m, st.y_m),
                heading_deg: st.heading_deg,
                fix_ms: t_ms,
                fix_ok: true,
            };
            let out = controller.step(TickInput {
                t_ms,
                perceived: Some(&per),
                located: Some(&loc),
                commands: &[],
            });
            vehicle.step(out.command, 0.1);
            t_ms += 100;
            black_box(out.command)
        })
    });
}

/// Perception of the reference camera frame: centre only, and centre plus both sides.
fn perception_cost(c: &mut Criterion) {
    let model = Model::builtin().expect("built-in model");
    let frame = odbot::sim::render::reference_camera_frame();
    let mut g = c.benchmark_group("perception");
    let mut centre = Perception::new(&model, None, None).expect("model");
    g.bench_function("centre_320x240", |b| {
        b.iter(|| black_box(centre.process(&frame).map(|r| r.presence).ok()))
    });
    let mut both = Perception::new(&model, None, None).expect("model");
    both.enable_sides();
    g.bench_function("centre_and_sides_320x240", |b| {
        b.iter(|| {
            let c = both.process(&frame).map(|r| r.presence).ok();
            let s = both.process_sides(&frame).and_then(Result::ok);
            black_box((c, s.map(|s| (s.left, s.right))))
        })
    });
    g.finish();
}

fn table6_run(c: &mut Criterion) {
    let world = table6();
    let model = Model::builtin().expect("built-in model");
    let mut g = c.benchmark_group("closed_loop");
    g.sample_size(10);
    g.bench_function("table6_vision_run", |b| {
        b.iter(|| {
            let mut est = VisionEstimator::new(Perception::new(&model, None, None).expect("model"));
            black_box(closed_loop::run(&world, &mut est).steps)
        })
    });
    let mut side_world = world.clone();
    side_world.control.avoid = odbot::control::avoid::AvoidParams::freer_side();
    g.bench_function("table6_vision_run_freer_side", |b| {
        b.iter(|| {
            let p = Perception::new(&model, None, None).expect("model");
            let mut est = VisionEstimator::new(p).with_sides(true);
            black_box(closed_loop::run(&side_world, &mut est).steps)
        })
    });
    g.finish();
}

criterion_group!(benches, perception_cost, closed_loop_step, table6_run);
criterion_main!(benches);
