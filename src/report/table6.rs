//! Table 6 (thesis sections 7.1.4 and 9.4-9.5, figures 41-50): the obstacle avoidance
//! scenario in the simulator with the vision pipeline (the scenario's thesis model, and the
//! robust default beside it) and with the thesis' ideal presence, and what the thesis measured
//! on it: where the robot predicts the obstacle from its presence. Presence p of an obstacle
//! of diameter D straight ahead is its image width over the centre region's width,
//! `p = f D / (d W/2)`, so the distance is `d = f D / (p W/2)`: 1.5 / p m for the 0.60 m
//! obstacle and the 320 px, f = 400 px camera (thesis equation 3, section 7.1.4). The
//! predicted obstacle position is that distance along the camera's axis at each turning point
//! (the hatched rings of figures 41 and 45); its distance from the true obstacle is the
//! prediction error the thesis' 30 cm (section 9.5, figure 50) measures.

use super::doc::{num, Doc};
use super::{Progress, ReportError};
use crate::perception::model::Model;
use crate::perception::pipeline::Perception;
use crate::plot::{Color, Dash, Figure, LegendPos, Marker, Panel, Series};
use crate::sim::closed_loop::{self, IdealEstimator, RunResult, StepRecord, VisionEstimator};
use crate::sim::ideal::IdealRule;
use crate::sim::render::{Camera, Pose, SensorEffects};
use crate::sim::scenario::{Scenario, TABLE6_TOML};
use crate::sim::world::World;
use std::path::{Path, PathBuf};

/// The thesis' measured discrepancy between desired and actual avoidance (section 9.5).
pub const THESIS_DISCREPANCY_M: f64 = 0.30;

/// Metres per unit of inverse presence for an obstacle of `diameter_m` straight ahead of
/// `camera`: presence p puts it at `distance_scale_m / p` (1.5 m for Table 6).
pub fn distance_scale_m(camera: &Camera, diameter_m: f64) -> f64 {
    let centre_width_px = camera.width_px as f64 / 2.0;
    camera.focal_px * diameter_m / centre_width_px
}

/// The distance presence `p` predicts (thesis equation 3 inverted); `None` for no presence.
/// Presence is capped at 1, so the prediction is never nearer than `scale_m`.
pub fn predicted_distance_m(presence: f64, scale_m: f64) -> Option<f64> {
    (presence.is_finite() && presence > 0.0).then(|| scale_m / presence.min(1.0))
}

/// The point `distance_m` ahead of a robot at (x, y) with compass heading `heading_deg`
/// (x east, y north, 0 deg = north, clockwise).
pub fn point_ahead(x_m: f64, y_m: f64, heading_deg: f64, distance_m: f64) -> [f64; 2] {
    let (s, c) = heading_deg.to_radians().sin_cos();
    [x_m + distance_m * s, y_m + distance_m * c]
}

/// Distance between a predicted and the true obstacle centre.
pub fn prediction_error_m(predicted: [f64; 2], obstacle: [f64; 2]) -> f64 {
    (predicted[0] - obstacle[0]).hypot(predicted[1] - obstacle[1])
}

/// The steps of a trace where an avoidance episode starts (the turning points).
pub fn turn_steps(trace: &[StepRecord]) -> Vec<usize> {
    (0..trace.len())
        .filter(|&i| trace[i].avoiding && (i == 0 || !trace[i - 1].avoiding))
        .collect()
}

/// One turning point and what the presence predicted there.
#[derive(Clone, Debug)]
pub struct Turn {
    pub step: usize,
    pub x_m: f64,
    pub y_m: f64,
    pub heading_deg: f64,
    pub presence: f64,
    pub predicted_distance_m: Option<f64>,
    /// Distance from the camera to the obstacle's centre.
    pub true_distance_m: f64,
    pub predicted_obstacle: Option<[f64; 2]>,
    pub error_m: Option<f64>,
}

/// One run of the scenario and its turning points.
pub struct Run {
    pub name: String,
    pub result: RunResult,
    pub turns: Vec<Turn>,
    /// Camera frames written at the turning points (file names in the report directory).
    pub frames: Vec<String>,
}

/// The whole study.
pub struct Table6 {
    pub world: World,
    pub runs: Vec<Run>,
    pub obstacle: [f64; 2],
    pub scale_m: f64,
}

impl Table6 {
    pub fn run_named(&self, name: &str) -> Option<&Run> {
        self.runs.iter().find(|r| r.name == name)
    }

    /// First-turn prediction error of a run.
    pub fn first_error_m(&self, name: &str) -> Option<f64> {
        self.run_named(name)?.turns.first()?.error_m
    }

    /// |predicted avoidance distance, vision - ideal| at the first turns: the "desired vs
    /// actual avoidance distance" of figure 50.
    pub fn distance_discrepancy_m(&self, vision: &str) -> Option<f64> {
        let v = self
            .run_named(vision)?
            .turns
            .first()?
            .predicted_distance_m?;
        let i = self
            .run_named("ideal")?
            .turns
            .first()?
            .predicted_distance_m?;
        Some((v - i).abs())
    }

    /// Distance between the first turning points of a vision run and the ideal run.
    pub fn turning_point_discrepancy_m(&self, vision: &str) -> Option<f64> {
        closed_loop::turning_point_discrepancy_m(
            &self.run_named(vision)?.result,
            &self.run_named("ideal")?.result,
        )
    }
}

/// The runs: the scenario's vision run with each model, then the two ideal references.
enum Estimate<'a> {
    Vision(&'a Model),
    Ideal(IdealRule),
}

/// Runs Table 6 with `thesis` (the scenario's model) and `robust`, and the ideal references,
/// on `threads` threads, then writes the turning-point frames into `dir`.
pub fn run(
    thesis: &Model,
    robust: &Model,
    threads: usize,
    dir: &Path,
    progress: Progress,
) -> Result<Table6, ReportError> {
    let scenario = Scenario::parse(
        TABLE6_TOML,
        "config/scenarios/table6.toml",
        PathBuf::from("config/scenarios"),
    )?;
    let world = World::new(scenario, "config/scenarios/table6.toml (built in)")?;
    let plans: [(&str, Estimate); 4] = [
        ("vision", Estimate::Vision(thesis)),
        ("ideal", Estimate::Ideal(IdealRule::Thesis)),
        ("ideal_visible", Estimate::Ideal(IdealRule::VisibleWidth)),
        ("vision_robust", Estimate::Vision(robust)),
    ];
    let results = crate::par::map_indexed(
        plans.len(),
        threads,
        |i| -> Result<RunResult, ReportError> {
            Ok(match &plans[i].1 {
                Estimate::Vision(model) => {
                    let p = Perception::new(model, None, None)?;
                    let mut est = VisionEstimator::new(p)
                        .with_sides(world.control.avoid.policy.needs_sides());
                    closed_loop::run(&world, &mut est)
                }
                Estimate::Ideal(rule) => {
                    closed_loop::run(&world, &mut IdealEstimator { rule: *rule })
                }
            })
        },
        |done, i, _| {
            progress(&format!(
                "Table 6: [{done}/{}] run {} done",
                plans.len(),
                plans[i].0
            ))
        },
    )?;
    let disc = world
        .discs
        .first()
        .copied()
        .ok_or_else(|| ReportError::Missing("Table 6 obstacle".into()))?;
    let obstacle = [disc.x_m, disc.y_m];
    let camera = world.renderer.camera;
    let scale_m = distance_scale_m(&camera, disc.diameter_m);
    let mut runs = Vec::new();
    for ((name, _), r) in plans.iter().zip(results) {
        let result = r.ok_or_else(|| ReportError::Missing(format!("Table 6 run {name}")))??;
        let turns: Vec<Turn> = turn_steps(&result.trace)
            .into_iter()
            .map(|step| {
                let s = &result.trace[step];
                let heading = s.heading_deg + camera.yaw_deg;
                let predicted_distance_m = predicted_distance_m(s.presence, scale_m);
                let predicted_obstacle =
                    predicted_distance_m.map(|d| point_ahead(s.x_m, s.y_m, heading, d));
                Turn {
                    step,
                    x_m: s.x_m,
                    y_m: s.y_m,
                    heading_deg: s.heading_deg,
                    presence: s.presence,
                    predicted_distance_m,
                    true_distance_m: (obstacle[0] - s.x_m).hypot(obstacle[1] - s.y_m),
                    predicted_obstacle,
                    error_m: predicted_obstacle.map(|p| prediction_error_m(p, obstacle)),
                }
            })
            .collect();
        // The camera frames at the turning points (figures 44 and 48), rendered from the
        // turning pose without the run's sensor noise (the run's noise draws are not kept).
        let mut frames = Vec::new();
        if *name == "vision" || *name == "ideal" {
            for (k, t) in turns.iter().enumerate().take(3) {
                let img = world.renderer.render(
                    Pose {
                        x_m: t.x_m,
                        y_m: t.y_m,
                        heading_deg: t.heading_deg,
                    },
                    &world.obstacles,
                    SensorEffects::default(),
                );
                let file = format!("table6_frame_{name}_{}.png", k + 1);
                img.save_png(&dir.join(&file))?;
                frames.push(file);
            }
        }
        runs.push(Run {
            name: name.to_string(),
            result,
            turns,
            frames,
        });
    }
    Ok(Table6 {
        world,
        runs,
        obstacle,
        scale_m,
    })
}

/// Writes the Table 6 section.
pub fn write(doc: &mut Doc, dir: &Path, t: &Table6) -> Result<(), ReportError> {
    doc.h2("Table 6: obstacle avoidance (thesis sections 9.4-9.5)");
    let s = &t.world.scenario;
    doc.p(format!(
        "Robot at ({}, {}), obstacle {} m at ({}, {}), target ({}, {}), step {} m (thesis \
         Table 6). Runs: `vision` with the scenario's thesis model, `ideal` with the thesis' \
         ideal presence (1.5/d while the obstacle's centre is in the centre region), \
         `ideal_visible` with the visible width, `vision_robust` with the robust default model \
         under the same thesis policy. Presence predicts the obstacle at {} / p m ahead \
         (section 7.1.4).",
        num(s.robot.x_m, 2),
        num(s.robot.y_m, 2),
        num(t.world.discs.first().map_or(0.0, |d| d.diameter_m), 2),
        num(t.obstacle[0], 2),
        num(t.obstacle[1], 2),
        num(t.world.route.last().map_or(0.0, |p| p.x_m), 2),
        num(t.world.route.last().map_or(0.0, |p| p.y_m), 2),
        num(s.step_m, 2),
        num(t.scale_m, 2),
    ));
    let rows = t
        .runs
        .iter()
        .map(|r| {
            vec![
                r.name.clone(),
                if r.result.reached { "yes" } else { "no" }.to_string(),
                if r.result.collided { "yes" } else { "no" }.to_string(),
                r.turns.len().to_string(),
                num(r.result.min_clearance_m, 2),
                num(r.result.path_length_m, 2),
            ]
        })
        .collect();
    doc.table(
        &[
            "run",
            "reached",
            "collided",
            "turning points",
            "min clearance (m)",
            "path length (m)",
        ],
        rows,
    );
    doc.h3("Predicted obstacle positions and the prediction error (figures 41, 45, 49, 50)");
    let mut rows = Vec::new();
    for r in &t.runs {
        for (k, turn) in r.turns.iter().enumerate() {
            let pred = turn.predicted_obstacle;
            rows.push(vec![
                r.name.clone(),
                (k + 1).to_string(),
                turn.step.to_string(),
                format!("({}, {})", num(turn.x_m, 2), num(turn.y_m, 2)),
                num(turn.presence, 3),
                super::doc::opt(turn.predicted_distance_m, 2),
                num(turn.true_distance_m, 2),
                pred.map_or("-".into(), |p| {
                    format!("({}, {})", num(p[0], 2), num(p[1], 2))
                }),
                super::doc::opt(turn.error_m, 2),
                num(THESIS_DISCREPANCY_M, 2),
            ]);
        }
    }
    doc.table(
        &[
            "run",
            "turn",
            "step",
            "robot (m)",
            "presence",
            "predicted distance 1.5/p (m)",
            "true distance (m)",
            "predicted obstacle (m)",
            "error vs true obstacle (m)",
            "thesis (m)",
        ],
        rows,
    );
    doc.p(format!(
        "Like for like with the thesis' 30 cm: the vision run's first prediction is {} m from \
         the true obstacle (the ideal run's {} m); the avoidance distances 1.5/p of the first \
         turns differ by {} m between the vision and the ideal run; their turning points are {} m \
         apart. The robust model under the thesis policy: {} m from the obstacle at its first \
         turn.",
        super::doc::opt(t.first_error_m("vision"), 2),
        super::doc::opt(t.first_error_m("ideal"), 2),
        super::doc::opt(t.distance_discrepancy_m("vision"), 2),
        super::doc::opt(t.turning_point_discrepancy_m("vision"), 2),
        super::doc::opt(t.first_error_m("vision_robust"), 2),
    ));
    routes_figure(t).save(dir.join("table6_routes.png"))?;
    doc.figure(
        "table6_routes.png",
        "Routes, obstacle (dark disc), predicted obstacle positions at the turning points (light discs), presence along the runs (thesis figures 41, 42, 45, 46, 49)",
    );
    approach_figure(t).save(dir.join("table6_distance.svg"))?;
    doc.figure(
        "table6_distance.svg",
        "Distance predicted from presence (1.5/p) against the true distance to the obstacle, up to the first turn (thesis figure 50)",
    );
    for r in &t.runs {
        for (k, f) in r.frames.iter().enumerate() {
            doc.figure(
                f,
                format!(
                    "Camera frame at turning point {} of the {} run (thesis figure {}; rendered without sensor noise)",
                    k + 1,
                    r.name,
                    if r.name == "ideal" { 44 } else { 48 }
                ),
            );
        }
    }
    Ok(())
}

fn routes_figure(t: &Table6) -> Figure {
    let mut map = Panel::new()
        .title("Routes (top view, metres; x east, y north)")
        .x_label("x (m)")
        .y_label("y (m)")
        .equal_aspect(true)
        .legend(LegendPos::OutsideRight)
        .height_weight(1.6)
        .series(
            Series::discs(
                "obstacle",
                t.world
                    .discs
                    .iter()
                    .map(|d| (d.x_m, d.y_m, d.diameter_m / 2.0)),
            )
            .color(Color::palette(7))
            .fill_alpha(0.8),
        );
    let styles = [Dash::Solid, Dash::Dashed, Dash::Dotted, Dash::Solid];
    let radius = t.world.discs.first().map_or(0.3, |d| d.diameter_m / 2.0);
    for (i, (r, dash)) in t.runs.iter().zip(styles).enumerate() {
        let c = Color::palette(i);
        map = map.series(
            Series::line(
                &format!("{} route", r.name),
                r.result.trace.iter().map(|s| (s.x_m, s.y_m)),
            )
            .color(c)
            .dash(dash)
            .width(2.0),
        );
        map = map.series(
            Series::points(
                &format!("{} turning points", r.name),
                r.turns.iter().map(|p| (p.x_m, p.y_m)),
                Marker::Circle,
            )
            .color(c)
            .marker_size(8.0),
        );
        map = map.series(
            Series::discs(
                &format!("{} predicted obstacle", r.name),
                r.turns
                    .iter()
                    .filter_map(|p| p.predicted_obstacle)
                    .map(|p| (p[0], p[1], radius)),
            )
            .color(c)
            .fill_alpha(0.15),
        );
    }
    if let Some(target) = t.world.route.last() {
        map = map.series(
            Series::points("target", [(target.x_m, target.y_m)], Marker::Cross)
                .color(Color::palette(3))
                .marker_size(14.0),
        );
    }
    let runs = t.runs.iter().zip(styles).enumerate();
    let pres = presence_panel(
        runs.map(|(i, (r, dash))| (r.name.as_str(), &r.result, Color::palette(i), dash)),
        t.world.scenario.control.avoid_threshold,
    );
    Figure::new(1000, 900)
        .title("Table 6 in the simulator")
        .panel(map)
        .panel(pres)
}

/// The presence of closed-loop runs step by step, one styled line per run, and the avoidance
/// threshold (the lower panel of `odbot simulate --plot` and of the report's Table 6 figure).
pub fn presence_panel<'a>(
    runs: impl IntoIterator<Item = (&'a str, &'a RunResult, Color, Dash)>,
    threshold: f64,
) -> Panel {
    let mut pres = Panel::new()
        .title("Obstacle presence along the runs")
        .x_label("step (0.10 m)")
        .y_label("presence")
        .y_range(0.0, 1.05)
        .legend(LegendPos::OutsideRight);
    for (name, run, color, dash) in runs {
        let ys: Vec<f64> = run.trace.iter().map(|s| s.presence).collect();
        pres = pres.series(Series::line_y(name, &ys).color(color).dash(dash).width(2.0));
    }
    pres.series(Series::hline(&format!("threshold {threshold}"), threshold).dash(Dash::Dotted))
}

fn approach_figure(t: &Table6) -> Figure {
    let mut panel = Panel::new()
        .title("Predicted (1.5/p) and true distance to the obstacle before the first turn")
        .x_label("true distance to the obstacle centre (m)")
        .y_label("distance (m)")
        .legend(LegendPos::OutsideRight);
    let mut max_d: f64 = 1.0;
    for (i, r) in t.runs.iter().enumerate() {
        let end = r.turns.first().map_or(r.result.trace.len(), |f| f.step + 1);
        let pts: Vec<(f64, f64)> = r.result.trace[..end.min(r.result.trace.len())]
            .iter()
            .filter_map(|s| {
                let d = (t.obstacle[0] - s.x_m).hypot(t.obstacle[1] - s.y_m);
                max_d = max_d.max(d);
                // Far predictions (presence near 0) are off the scale of the approach.
                predicted_distance_m(s.presence, t.scale_m)
                    .filter(|p| *p <= 12.0)
                    .map(|p| (d, p))
            })
            .collect();
        panel = panel.series(
            Series::points(&r.name, pts, Marker::Circle)
                .color(Color::palette(i))
                .marker_size(5.0),
        );
    }
    panel = panel.series(
        Series::line("prediction = truth", [(0.0, 0.0), (max_d, max_d)]).dash(Dash::Dashed),
    );
    Figure::new(900, 500)
        .title("Table 6: distance from presence")
        .panel(panel)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thesis_camera_and_obstacle_give_one_and_a_half_metres_over_presence() {
        let scale = distance_scale_m(&Camera::default(), 0.60);
        assert!((scale - 1.5).abs() < 1e-12, "{scale}");
        assert_eq!(predicted_distance_m(0.5, scale), Some(3.0));
        assert_eq!(predicted_distance_m(0.55, scale), Some(1.5 / 0.55));
        // Presence is capped at 1: nearer than 1.5 m all reads 1.5 m.
        assert_eq!(predicted_distance_m(1.0, scale), Some(1.5));
        assert_eq!(predicted_distance_m(0.0, scale), None);
        assert_eq!(predicted_distance_m(f64::NAN, scale), None);
    }

    #[test]
    fn a_prediction_along_the_heading_to_the_obstacle_has_no_error() {
        // Table 6's start faces the obstacle: heading 66.73 deg, 5.44 m away.
        let (obstacle, d) = ([5.0, 2.15], 5.0f64.hypot(2.15));
        let p = point_ahead(0.0, 0.0, 66.73, d);
        assert!(prediction_error_m(p, obstacle) < 0.01, "{p:?}");
        // Predicting 0.3 m short along the same line is 0.3 m of error.
        let short = point_ahead(0.0, 0.0, 66.73, d - 0.3);
        assert!((prediction_error_m(short, obstacle) - 0.3).abs() < 0.01);
    }

    #[test]
    fn turning_points_are_the_first_steps_of_each_episode() {
        let step = |i: usize, avoiding: bool| StepRecord {
            step: i,
            t_ms: 0,
            x_m: 0.0,
            y_m: 0.0,
            heading_deg: 0.0,
            presence: 0.0,
            presence_left: f64::NAN,
            presence_right: f64::NAN,
            ideal_thesis: 0.0,
            ideal_visible: 0.0,
            avoiding,
            speed_mps: 0.0,
            steer_deg: 0.0,
            clearance_m: 1.0,
        };
        let trace: Vec<StepRecord> = [false, true, true, false, true, false]
            .iter()
            .enumerate()
            .map(|(i, &a)| step(i, a))
            .collect();
        assert_eq!(turn_steps(&trace), vec![1, 4]);
    }
}
