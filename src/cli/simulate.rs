//! `odbot simulate [--scenario PATH] [--random N --seed S] [--plot FILE] [--csv FILE] [--json]`:
//! the closed loop in the simulated world, with the vision pipeline and with the thesis'
//! ideal reference (presence from the known geometry, both rules), as in thesis chapter 9.4.
//! Exit 0 whatever the outcome (a collision is a result); 2 for a bad scenario.

use super::presence::load_model;
use super::{Classify, CliError};
use crate::control::avoid::{AvoidParams, Side};
use crate::perception::pipeline::Perception;
use crate::plot::{Color, Dash, Figure, LegendPos, Marker, Panel, Series};
use crate::sim::closed_loop::{self, IdealEstimator, RunResult, VisionEstimator};
use crate::sim::ideal::IdealRule;
use crate::sim::random;
use crate::sim::scenario::Scenario;
use crate::sim::world::World;
use anyhow::Context;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The thesis' Table 6 scenario, built in so `odbot simulate` runs on a fresh machine.
pub const TABLE6_TOML: &str = include_str!("../../config/scenarios/table6.toml");

pub struct SimulateArgs {
    pub scenario: Option<PathBuf>,
    pub random: Option<usize>,
    pub seed: u64,
    pub plot: Option<PathBuf>,
    pub csv: Option<PathBuf>,
    pub json: bool,
    /// `--model NAME|PATH`; `None` = the default built-in model.
    pub model: Option<String>,
    pub policy: Policy,
    /// `--random`: per-scenario outcomes CSV.
    pub outcomes: Option<PathBuf>,
    /// `--random`: run only the ideal reference (fast: no rendering).
    pub ideal_only: bool,
    /// `--random`: start at this scenario index (scenario i is the same whatever N, so a
    /// batch can be split over processes).
    pub first: usize,
    /// Hysteresis and speed scaling over the policy's own values.
    pub options: AvoidOptions,
}

/// `--release-threshold`, `--slow-from` and `--min-speed-fraction`: the avoidance options
/// measured on top of a policy (`None` = the policy's or the scenario's value).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AvoidOptions {
    pub release_threshold: Option<f64>,
    pub slow_from_presence: Option<f64>,
    pub min_speed_fraction: Option<f64>,
}

impl AvoidOptions {
    /// Applies the options to a world's avoidance parameters, refusing values the daemon's
    /// configuration would refuse too (same ranges as `avoidance.*` in src/config.rs).
    fn apply(&self, world: &mut World) -> Result<(), CliError> {
        let a = &mut world.control.avoid;
        let within = |name: &str, v: f64, lo: f64, hi: f64| {
            if (lo..=hi).contains(&v) {
                Ok(v)
            } else {
                Err(CliError::Input(anyhow::anyhow!(
                    "{name} must be in [{lo}, {hi}] (the avoidance threshold is {}), got {v}",
                    a.threshold
                )))
            }
        };
        if let Some(v) = self.release_threshold {
            a.release_threshold = within("--release-threshold", v, 0.0, a.threshold)?;
        }
        if let Some(v) = self.slow_from_presence {
            a.slow_from_presence = within("--slow-from", v, 0.0, a.threshold)?;
        }
        if let Some(v) = self.min_speed_fraction {
            a.min_speed_fraction = within("--min-speed-fraction", v, 0.05, 1.0)?;
        }
        Ok(())
    }
}

/// The avoidance options a run used, for the summaries.
fn describe_options(a: &AvoidParams) -> String {
    let hysteresis = if a.release_threshold < a.threshold {
        format!("release threshold {:.2}", a.release_threshold)
    } else {
        "no hysteresis".to_string()
    };
    let speed = if a.scales_speed() {
        format!(
            "speed scaled from presence {:.2} to {:.2} of it at {:.2}",
            a.slow_from_presence, a.min_speed_fraction, a.threshold
        )
    } else {
        "speed not scaled".to_string()
    };
    format!("{hysteresis}, {speed}")
}

/// Avoidance policy for the run: the thesis' as the scenario says, with hysteresis and a
/// straight stretch after each episode, or the side-aware `freer_side` policy
/// ([`crate::control::avoid::AvoidPolicy::FreerSide`], which also computes the left and right presences).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    Scenario,
    Hysteresis,
    FreerSide,
}

impl Policy {
    /// The name `--policy` takes.
    pub fn name(self) -> &'static str {
        match self {
            Policy::Scenario => "scenario",
            Policy::Hysteresis => "hysteresis",
            Policy::FreerSide => "freer_side",
        }
    }
}

/// Release threshold and hold distance of [`Policy::Hysteresis`].
pub const HYSTERESIS_RELEASE: f64 = 0.35;
pub const HYSTERESIS_HOLD_M: f64 = 1.0;

fn apply_policy(s: &mut Scenario, policy: Policy) {
    match policy {
        Policy::Scenario => {}
        Policy::Hysteresis => {
            s.control.avoid_release_threshold = Some(HYSTERESIS_RELEASE);
            s.control.avoid_hold_m = HYSTERESIS_HOLD_M;
        }
        Policy::FreerSide => {
            let p = AvoidParams::freer_side();
            s.control.avoid_policy = p.policy;
            s.control.avoid_release_threshold = Some(p.release_threshold);
            s.control.avoid_hold_m = p.hold_after_m;
        }
    }
}

/// The vision estimator a world's avoidance policy needs (side presences only if it reads
/// them).
fn vision_for(world: &World, perception: Perception) -> VisionEstimator {
    VisionEstimator::new(perception).with_sides(world.control.avoid.policy.needs_sides())
}

#[derive(Serialize)]
struct ScenarioReport<'a> {
    scenario: String,
    runs: &'a [RunResult],
    turning_point_discrepancy_m: Option<f64>,
}

fn load_world(
    path: Option<&Path>,
    policy: Policy,
    options: &AvoidOptions,
) -> Result<(World, String), CliError> {
    let (mut scenario, name) = match path {
        Some(p) => (
            Scenario::load(p).map_err(|e| CliError::Input(e.into()))?,
            p.file_stem()
                .map_or("scenario".into(), |s| s.to_string_lossy().into_owned()),
        ),
        None => (
            Scenario::parse(
                TABLE6_TOML,
                "config/scenarios/table6.toml",
                PathBuf::from("config/scenarios"),
            )
            .map_err(|e| CliError::Input(e.into()))?,
            "table6".to_string(),
        ),
    };
    apply_policy(&mut scenario, policy);
    let label = path.map_or("config/scenarios/table6.toml (built in)".into(), |p| {
        p.display().to_string()
    });
    let mut world = World::new(scenario, &label).map_err(|e| CliError::Input(e.into()))?;
    options.apply(&mut world)?;
    Ok((world, name))
}

pub fn run(args: SimulateArgs) -> Result<(), CliError> {
    if let Some(n) = args.random {
        let model = load_model(args.model.as_deref()).bad_input()?;
        return run_random(
            &RandomArgs {
                n,
                seed: args.seed,
                json: args.json,
                policy: args.policy,
                outcomes: args.outcomes.as_deref(),
                ideal_only: args.ideal_only,
                first: args.first,
                csv: args.csv.as_deref(),
                options: args.options,
            },
            &model,
        );
    }
    let (world, name) = load_world(args.scenario.as_deref(), args.policy, &args.options)?;
    // The command's --model, else the scenario's own, else the default.
    let model =
        load_model(args.model.as_deref().or(world.scenario.model.as_deref())).bad_input()?;
    let perception = || Perception::new(&model, None, None).map_err(|e| CliError::Input(e.into()));
    let t0 = std::time::Instant::now();
    let mut vision = vision_for(&world, perception()?);
    let runs = vec![
        closed_loop::run(&world, &mut vision),
        closed_loop::run(
            &world,
            &mut IdealEstimator {
                rule: IdealRule::Thesis,
            },
        ),
        closed_loop::run(
            &world,
            &mut IdealEstimator {
                rule: IdealRule::VisibleWidth,
            },
        ),
    ];
    let wall_s = t0.elapsed().as_secs_f64();
    let discrepancy = closed_loop::turning_point_discrepancy_m(&runs[0], &runs[1]);
    if args.json {
        let report = ScenarioReport {
            scenario: name.clone(),
            runs: &runs,
            turning_point_discrepancy_m: discrepancy,
        };
        println!("{}", serde_json::to_string_pretty(&report).failed()?);
    } else {
        print_summary(&world, &name, &runs, discrepancy, wall_s);
    }
    if vision.errors > 0 {
        eprintln!(
            "odbot simulate: {} frames had no features (presence taken as 0)",
            vision.errors
        );
    }
    if let Some(path) = &args.csv {
        write_csv(path, &runs).map_err(CliError::Runtime)?;
        eprintln!(
            "odbot simulate: per-step trace written to {}",
            path.display()
        );
    }
    if let Some(path) = &args.plot {
        plot(path, &world, &name, &runs).map_err(CliError::Runtime)?;
        eprintln!("odbot simulate: plot written to {}", path.display());
    }
    Ok(())
}

fn print_summary(
    world: &World,
    name: &str,
    runs: &[RunResult],
    discrepancy: Option<f64>,
    wall_s: f64,
) {
    let s = &world.scenario;
    let route: Vec<String> = world
        .route
        .iter()
        .map(|p| format!("({:.2}, {:.2})", p.x_m, p.y_m))
        .collect();
    println!(
        "scenario {name}: start ({:.2}, {:.2}) heading {:.1} deg, target {}, {} obstacle(s), step {:.2} m",
        s.robot.x_m,
        s.robot.y_m,
        s.robot.heading_deg,
        route.join(" -> "),
        s.obstacles.len(),
        s.step_m
    );
    println!(
        "{:<14} {:<8} {:<9} {:>6}  {:<22} {:>14} {:>12} {:>6}",
        "controller",
        "reached",
        "collided",
        "turns",
        "first turning point",
        "min clearance",
        "path length",
        "steps"
    );
    for r in runs {
        let tp = r
            .turning_points
            .first()
            .map_or("-".to_string(), |p| format!("({:.2}, {:.2})", p[0], p[1]));
        println!(
            "{:<14} {:<8} {:<9} {:>6}  {:<22} {:>12.2} m {:>10.2} m {:>6}",
            r.controller,
            if r.reached { "yes" } else { "no" },
            if r.collided { "YES" } else { "no" },
            r.turning_points.len(),
            tp,
            r.min_clearance_m,
            r.path_length_m,
            r.steps
        );
    }
    match discrepancy {
        Some(d) => println!(
            "turning-point discrepancy, vision vs ideal: {:.3} m (the thesis measured 0.30 m)",
            d
        ),
        None => println!("turning-point discrepancy: none (a run did not avoid)"),
    }
    let v = &runs[0];
    println!(
        "time: {:.2} s in all; vision run {} steps, {:.2} ms/step rendering, {:.2} ms/step perception",
        wall_s,
        v.steps,
        v.render_ms / v.steps.max(1) as f64,
        v.estimate_ms / v.steps.max(1) as f64
    );
}

/// A side presence for the CSV: empty when the run did not compute it.
fn side_cell(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.5}")
    } else {
        String::new()
    }
}

fn write_csv(path: &Path, runs: &[RunResult]) -> anyhow::Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path)
            .with_context(|| format!("{}: cannot create", path.display()))?,
    );
    writeln!(
        f,
        "controller,step,t_ms,x_m,y_m,heading_deg,presence,ideal_thesis,ideal_visible,avoiding,speed_mps,steer_deg,clearance_m,presence_left,presence_right"
    )?;
    for r in runs {
        for s in &r.trace {
            writeln!(
                f,
                "{},{},{},{:.4},{:.4},{:.3},{:.5},{:.5},{:.5},{},{:.3},{:.3},{:.4},{},{}",
                r.controller,
                s.step,
                s.t_ms,
                s.x_m,
                s.y_m,
                s.heading_deg,
                s.presence,
                s.ideal_thesis,
                s.ideal_visible,
                s.avoiding,
                s.speed_mps,
                s.steer_deg,
                s.clearance_m,
                side_cell(s.presence_left),
                side_cell(s.presence_right)
            )?;
        }
    }
    f.flush()?;
    Ok(())
}

fn plot(path: &Path, world: &World, name: &str, runs: &[RunResult]) -> anyhow::Result<()> {
    let mut map = Panel::new()
        .title("Routes (top view, metres; x east, y north)")
        .x_label("x (m)")
        .y_label("y (m)")
        .equal_aspect(true)
        .legend(LegendPos::OutsideRight)
        .height_weight(1.6);
    map = map.series(
        Series::discs(
            "obstacles",
            world
                .discs
                .iter()
                .map(|d| (d.x_m, d.y_m, d.diameter_m / 2.0)),
        )
        .color(Color::palette(7)),
    );
    let styles = [
        (Color::palette(0), Dash::Solid),
        (Color::palette(1), Dash::Dashed),
        (Color::palette(2), Dash::Dotted),
    ];
    for (r, (c, dash)) in runs.iter().zip(styles) {
        map = map.series(
            Series::line(
                &format!("{} route", r.controller),
                r.trace.iter().map(|s| (s.x_m, s.y_m)),
            )
            .color(c)
            .dash(dash)
            .width(2.0),
        );
        map = map.series(
            Series::points(
                &format!("{} turning points", r.controller),
                r.turning_points.iter().map(|p| (p[0], p[1])),
                Marker::Circle,
            )
            .color(c)
            .marker_size(9.0),
        );
    }
    let s = &world.scenario;
    map = map
        .series(
            Series::points("start", [(s.robot.x_m, s.robot.y_m)], Marker::Square)
                .color(Color::palette(4)),
        )
        .series(
            Series::points(
                "target",
                world.route.iter().map(|p| (p.x_m, p.y_m)),
                Marker::Cross,
            )
            .color(Color::palette(3))
            .marker_size(14.0),
        );
    let pres = crate::report::table6::presence_panel(
        runs.iter()
            .zip(styles)
            .map(|(r, (c, dash))| (r.controller.as_str(), r, c, dash)),
        s.control.avoid_threshold,
    );
    Figure::new(1000, 900)
        .title(&format!("odbot simulate: {name}"))
        .panel(map)
        .panel(pres)
        .save(path)?;
    Ok(())
}

#[derive(Default, Serialize)]
struct Stats {
    success_rate: f64,
    collisions: usize,
    not_reached: usize,
    mean_min_clearance_m: f64,
    mean_path_length_ratio: f64,
    /// The lowest min clearance of any run (negative = the deepest collision).
    worst_min_clearance_m: f64,
    /// Mean virtual time from start to target over the successful runs.
    mean_time_to_target_s: f64,
    #[serde(skip)]
    successes: usize,
    #[serde(skip)]
    time_sum_s: f64,
    #[serde(skip)]
    clearance_sum: f64,
    #[serde(skip)]
    ratio_sum: f64,
    #[serde(skip)]
    ratio_count: usize,
}

impl Stats {
    fn add(&mut self, r: &RunResult, ideal_length_m: f64) {
        let first = self.successes + self.collisions + self.not_reached == 0;
        if first || r.min_clearance_m < self.worst_min_clearance_m {
            self.worst_min_clearance_m = r.min_clearance_m;
        }
        if r.reached && !r.collided {
            self.successes += 1;
            self.time_sum_s += r.time_s;
        }
        if r.collided {
            self.collisions += 1;
        } else if !r.reached {
            self.not_reached += 1;
        }
        self.clearance_sum += r.min_clearance_m;
        if ideal_length_m > 0.0 {
            self.ratio_sum += r.path_length_m / ideal_length_m;
            self.ratio_count += 1;
        }
    }

    fn finish(&mut self, n: usize) {
        self.success_rate = self.successes as f64 / n.max(1) as f64;
        self.mean_min_clearance_m = self.clearance_sum / n.max(1) as f64;
        self.mean_path_length_ratio = self.ratio_sum / self.ratio_count.max(1) as f64;
        self.mean_time_to_target_s = self.time_sum_s / self.successes.max(1) as f64;
    }
}

/// Options of a `--random` batch.
struct RandomArgs<'a> {
    n: usize,
    seed: u64,
    json: bool,
    policy: Policy,
    outcomes: Option<&'a Path>,
    ideal_only: bool,
    first: usize,
    /// Per-step traces of every run (controller named `<name>#<scenario>`).
    csv: Option<&'a Path>,
    options: AvoidOptions,
}

/// Signed distance of each obstacle from the straight start-to-target line (positive = right
/// of the direction of travel), for the outcomes file.
fn obstacle_offsets_m(world: &World) -> Vec<f64> {
    let s = &world.scenario;
    let Some(t) = world.route.last() else {
        return vec![0.0; world.discs.len()];
    };
    let (ux, uy) = (t.x_m - s.robot.x_m, t.y_m - s.robot.y_m);
    let len = ux.hypot(uy).max(1e-9);
    world
        .discs
        .iter()
        .map(|d| ((d.x_m - s.robot.x_m) * uy - (d.y_m - s.robot.y_m) * ux) / len)
        .collect()
}

fn outcome_row(i: usize, world: &World, r: &RunResult) -> String {
    let offsets: Vec<String> = obstacle_offsets_m(world)
        .iter()
        .map(|o| format!("{o:.3}"))
        .collect();
    let diameters: Vec<String> = world
        .discs
        .iter()
        .map(|d| format!("{:.3}", d.diameter_m))
        .collect();
    let sides: String = r
        .turn_sides
        .iter()
        .map(|s| match s {
            Side::Left => 'L',
            Side::Right => 'R',
        })
        .collect();
    let c = r.collision.as_ref();
    let opt = |v: Option<String>| v.unwrap_or_default();
    format!(
        "{i},{},{},{},{},{:.4},{:.3},{},{},{},{},{},{},{},{},{},{},{:.2}",
        r.controller,
        world.discs.len(),
        r.reached,
        r.collided,
        r.min_clearance_m,
        r.path_length_m,
        r.steps,
        r.turning_points.len(),
        sides,
        offsets.join(";"),
        diameters.join(";"),
        opt(c.map(|c| c.obstacle.to_string())),
        opt(c.map(|c| format!("{:.3}", c.obstacle_offset_m))),
        opt(c.map(|c| format!("{:.1}", c.bearing_deg))),
        opt(c.map(|c| c.avoiding.to_string())),
        opt(c.and_then(|c| c.steps_since_avoidance.map(|s| s.to_string()))),
        r.time_s,
    )
}

const OUTCOMES_HEADER: &str = "scenario,controller,obstacles,reached,collided,min_clearance_m,path_length_m,steps,turns,turn_sides,obstacle_offsets_m,obstacle_diameters_m,hit_obstacle,hit_offset_m,hit_bearing_deg,hit_while_avoiding,hit_steps_since_avoidance,time_s";

fn run_random(args: &RandomArgs, model: &crate::perception::model::Model) -> Result<(), CliError> {
    let RandomArgs {
        n,
        seed,
        json,
        policy,
        first,
        ..
    } = *args;
    // Rows are written as scenarios finish, so a long batch can be watched and an
    // interrupted one keeps what it did.
    let mut outcomes = match args.outcomes {
        Some(path) => {
            let mut f = std::fs::File::create(path)
                .with_context(|| format!("{}: cannot create", path.display()))
                .map_err(CliError::Runtime)?;
            writeln!(f, "{OUTCOMES_HEADER}")
                .map_err(|e| CliError::Runtime(anyhow::Error::from(e)))?;
            Some((path, f))
        }
        None => None,
    };
    let mut write_row = |row: String| -> Result<(), CliError> {
        if let Some((path, f)) = &mut outcomes {
            writeln!(f, "{row}")
                .with_context(|| format!("{}: cannot write", path.display()))
                .map_err(CliError::Runtime)?;
        }
        Ok(())
    };
    let t0 = std::time::Instant::now();
    let mut vision_est: Option<VisionEstimator> = None;
    let (mut vision, mut ideal) = (Stats::default(), Stats::default());
    let mut failures = Vec::new();
    let mut steps = 0usize;
    let mut vision_s = 0.0;
    let count = n.saturating_sub(first);
    let mut traces: Vec<RunResult> = Vec::new();
    let mut options = None;
    for i in first..n {
        let mut scenario = random::scenario(seed, i);
        apply_policy(&mut scenario, policy);
        let mut world = World::new(scenario, &format!("random scenario {i}"))
            .map_err(|e| CliError::Runtime(e.into()))?;
        args.options.apply(&mut world)?;
        options.get_or_insert(world.control.avoid);
        let id = closed_loop::run(
            &world,
            &mut IdealEstimator {
                rule: IdealRule::Thesis,
            },
        );
        ideal.add(&id, id.path_length_m);
        write_row(outcome_row(i, &world, &id))?;
        let ideal_word = if id.collided {
            "collided"
        } else if id.reached {
            "reached"
        } else {
            "did not reach"
        };
        if args.ideal_only {
            if !id.reached || id.collided {
                failures.push(format!(
                    "scenario {i}: ideal {ideal_word} (min clearance {:.2} m)",
                    id.min_clearance_m
                ));
            }
            continue;
        }
        let est = match &mut vision_est {
            Some(e) => e,
            None => {
                let p =
                    Perception::new(model, None, None).map_err(|e| CliError::Input(e.into()))?;
                vision_est.insert(vision_for(&world, p))
            }
        };
        let tv = std::time::Instant::now();
        let v = closed_loop::run(&world, est);
        vision_s += tv.elapsed().as_secs_f64();
        steps += v.steps;
        vision.add(&v, id.path_length_m);
        write_row(outcome_row(i, &world, &v))?;
        if args.csv.is_some() {
            for r in [&id, &v] {
                let mut r = r.clone();
                r.controller = format!("{}#{i}", r.controller);
                traces.push(r);
            }
        }
        if !v.reached || v.collided {
            failures.push(format!(
                "scenario {i}: vision {} (min clearance {:.2} m); ideal {ideal_word}",
                if v.collided {
                    "collided"
                } else {
                    "did not reach the target"
                },
                v.min_clearance_m,
            ));
        }
        if !json && (i + 1) % 10 == 0 {
            eprintln!(
                "  {}/{} scenarios, {:.0} s",
                i + 1 - first,
                count,
                t0.elapsed().as_secs_f64()
            );
        }
    }
    vision.finish(count);
    ideal.finish(count);
    let secs = t0.elapsed().as_secs_f64();
    if let Some(path) = args.csv {
        write_csv(path, &traces).map_err(CliError::Runtime)?;
    }
    if let Some(path) = args.outcomes {
        eprintln!(
            "odbot simulate: per-scenario outcomes written to {}",
            path.display()
        );
    }
    let controllers: Vec<(&str, &Stats)> = if args.ideal_only {
        vec![("ideal", &ideal)]
    } else {
        vec![("vision", &vision), ("ideal", &ideal)]
    };
    if json {
        let mut obj = serde_json::json!({
            "scenarios": count, "first": first, "seed": seed, "policy": policy.name(),
            "wall_time_s": secs, "vision_steps": steps,
            "vision_ms_per_step": 1e3 * vision_s / steps.max(1) as f64,
        });
        if let Some(a) = &options {
            obj["release_threshold"] = a.release_threshold.into();
            obj["slow_from_presence"] = a.slow_from_presence.into();
            obj["min_speed_fraction"] = a.min_speed_fraction.into();
        }
        for (name, st) in &controllers {
            obj[*name] = serde_json::to_value(st).failed()?;
        }
        println!("{}", serde_json::to_string_pretty(&obj).failed()?);
    } else {
        println!(
            "{count} random scenarios ({first}..{n}), seed {seed}, policy {}:",
            policy.name()
        );
        if let Some(a) = &options {
            println!("  options: {}", describe_options(a));
        }
        for (name, s) in &controllers {
            println!(
                "  {:<7} success {:>5.1} % ({} of {count}), collisions {}, not reached {}, mean min clearance {:.2} m, mean path length / ideal {:.3}, worst min clearance {:.2} m, mean time to target {:.1} s",
                name,
                100.0 * s.success_rate,
                s.successes,
                s.collisions,
                s.not_reached,
                s.mean_min_clearance_m,
                s.mean_path_length_ratio,
                s.worst_min_clearance_m,
                s.mean_time_to_target_s
            );
        }
        for f in &failures {
            println!("  {f}");
        }
        println!(
            "  time {:.1} s ({:.1} ms per vision step incl. rendering, {} steps)",
            secs,
            1e3 * vision_s / steps.max(1) as f64,
            steps
        );
    }
    Ok(())
}
