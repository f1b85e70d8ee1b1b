//! Randomised scenarios for `odbot simulate --random N --seed S`: the thesis' Table 6 run
//! generalised. Each scenario draws, from its own seed:
//! - a start in a 20 m square and a heading towards the target give or take 5 deg;
//! - a target 8 to 20 m away;
//! - one to three 0.40-0.80 m obstacles near the straight path: at 30-85 % of the way, at most
//!   0.5 m to either side of it, at least 3 m apart along the path (the thesis' assumption 1.1,
//!   "distant obstacles"), none within 1.5 m of the start or the target;
//! - ground colours and texture seed, obstacle colour and height, sensor noise 1-4 levels,
//!   brightness 0.8-1.2 and an auto-iris drift of up to 10 %.
//!
//! Scenario `i` of seed `S` is the same on every run and does not depend on N.

use super::scenario::{
    CameraSpec, ControlSpec, GpsSpec, ObstacleSpec, PointSpec, RobotSpec, Scenario, WorldSpec,
};
use super::vehicle::VehicleParams;
use crate::rng::Rng;

fn color(rng: &mut Rng, lo: [f64; 3], hi: [f64; 3]) -> [u8; 3] {
    std::array::from_fn(|k| rng.uniform(lo[k], hi[k]).round() as u8)
}

/// The `index`-th random scenario of `seed`.
pub fn scenario(seed: u64, index: usize) -> Scenario {
    let mut rng = Rng::new(seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let start = PointSpec {
        x_m: rng.uniform(-10.0, 10.0),
        y_m: rng.uniform(-10.0, 10.0),
    };
    let bearing = rng.uniform(0.0, 360.0);
    let dist = rng.uniform(8.0, 20.0);
    let (sb, cb) = bearing.to_radians().sin_cos();
    let target = PointSpec {
        x_m: start.x_m + dist * sb,
        y_m: start.y_m + dist * cb,
    };
    let count = rng.int_inclusive(1, 3) as usize;
    let mut obstacles: Vec<ObstacleSpec> = Vec::new();
    let mut attempts = 0;
    while obstacles.len() < count && attempts < 100 {
        attempts += 1;
        let along = rng.uniform(0.30, 0.85) * dist;
        let lateral = rng.uniform(-0.5, 0.5);
        let diameter = rng.uniform(0.40, 0.80);
        let ok_ends = along > 1.5 + diameter / 2.0 && dist - along > 1.5 + diameter / 2.0;
        let ok_apart = obstacles.iter().all(|o| {
            let (dx, dy) = (o.x_m - start.x_m, o.y_m - start.y_m);
            ((dx * sb + dy * cb) - along).abs() >= 3.0
        });
        if !(ok_ends && ok_apart) {
            continue;
        }
        obstacles.push(ObstacleSpec {
            x_m: start.x_m + along * sb + lateral * cb,
            y_m: start.y_m + along * cb - lateral * sb,
            diameter_m: diameter,
            height_m: Some(diameter * rng.uniform(0.8, 1.6)),
            image: "barrel".into(),
            color: color(&mut rng, [20.0, 20.0, 20.0], [230.0, 230.0, 230.0]),
        });
    }
    let dark = color(&mut rng, [50.0, 45.0, 25.0], [120.0, 110.0, 80.0]);
    let light = dark.map(|c| c.saturating_add(rng.int_inclusive(30, 70) as u8));
    Scenario {
        description: format!("random scenario {index} of seed {seed}"),
        step_m: 0.10,
        max_steps: ((dist * 3.0) / 0.10) as usize,
        robot_radius_m: 0.25,
        robot: RobotSpec {
            x_m: start.x_m,
            y_m: start.y_m,
            heading_deg: (bearing + rng.uniform(-5.0, 5.0)).rem_euclid(360.0),
        },
        target: Some(target),
        waypoints: Vec::new(),
        obstacles,
        world: WorldSpec {
            ground_dark: dark,
            ground_light: light,
            seed: rng.next_u64() % 1_000_000,
            ..WorldSpec::default()
        },
        camera: CameraSpec {
            noise_sigma: rng.uniform(1.0, 4.0),
            gain: rng.uniform(0.8, 1.2),
            auto_iris: rng.uniform(0.0, 0.1),
            shake_deg: 0.0,
        },
        gps: GpsSpec::default(),
        control: ControlSpec::default(),
        vehicle: VehicleParams::default(),
        model: None,
        base_dir: Default::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenarios_are_valid_reproducible_and_varied() {
        for i in 0..50 {
            let s = scenario(1, i);
            assert!(s.problems().is_empty(), "{i}: {:?}", s.problems());
            assert!((1..=3).contains(&s.obstacles.len()));
            let t = s.target.unwrap();
            let d = (t.x_m - s.robot.x_m).hypot(t.y_m - s.robot.y_m);
            assert!((8.0..=20.0).contains(&d));
            assert_eq!(s, scenario(1, i));
        }
        assert_ne!(scenario(1, 0), scenario(2, 0));
        assert_ne!(scenario(1, 0), scenario(1, 1));
    }
}
