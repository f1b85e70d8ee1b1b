//! The simulator's closed loop through the `odbot` binary: the thesis' Table 6 run with the
//! vision pipeline and the ideal reference, the JSON contract of interfaces.md, and bad
//! scenario files rejected with the file and key named and exit status 2.

use serde_json::Value;
use std::process::Command;

fn odbot(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .output()
        .expect("run odbot")
}

mod scratch;
use scratch::path as tmp;

#[test]
fn table6_both_controllers_reach_the_target_without_collision() {
    let plot = tmp("table6.svg");
    let out = odbot(&["simulate", "--json", "--plot", plot.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["scenario"], "table6");
    let runs = v["runs"].as_array().unwrap();
    let run = |name: &str| {
        runs.iter()
            .find(|r| r["controller"] == name)
            .unwrap()
            .clone()
    };
    for name in ["vision", "ideal"] {
        let r = run(name);
        assert_eq!(r["reached"], true, "{name}: {r}");
        assert_eq!(r["collided"], false, "{name}: {r}");
        assert!(r["min_clearance_m"].as_f64().unwrap() > 0.0);
        assert!(
            !r["turning_points"].as_array().unwrap().is_empty(),
            "{name} avoided"
        );
        assert!(r["steps"].as_u64().unwrap() > 50);
        let len = r["path_length_m"].as_f64().unwrap();
        assert!((7.5..12.0).contains(&len), "{name}: path {len}");
    }
    // The vision run starts avoiding no further from the ideal turning point than the
    // thesis' 0.30 m (docs/simulation.md states the measured figure).
    let d = v["turning_point_discrepancy_m"].as_f64().unwrap();
    assert!(d <= 0.30, "turning point discrepancy {d}");
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.contains("<svg") && svg.contains("vision route") && svg.contains("obstacles"));
}

#[test]
fn csv_trace_has_a_row_per_step_of_every_run() {
    let csv = tmp("trace.csv");
    let out = odbot(&["simulate", "--csv", csv.to_str().unwrap()]);
    assert!(out.status.success());
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("controller,step,t_ms,x_m,y_m"));
    let rows: Vec<&str> = lines.collect();
    assert!(
        rows.iter().any(|r| r.starts_with("vision,"))
            && rows.iter().any(|r| r.starts_with("ideal,"))
    );
    assert!(rows.iter().all(|r| r.split(',').count() == 15));
}

fn bad_scenario(text: &str, expected_key: &str) {
    let path = tmp(&format!(
        "bad-{}.toml",
        expected_key.replace(['[', ']', '.'], "_")
    ));
    std::fs::write(&path, text).unwrap();
    let out = odbot(&["simulate", "--scenario", path.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2), "{text}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(path.to_str().unwrap()),
        "names the file: {err}"
    );
    assert!(err.contains(expected_key), "names {expected_key}: {err}");
}

const GOOD: &str = "step_m = 0.1\n[robot]\nx_m = 0.0\ny_m = 0.0\nheading_deg = 0.0\n[target]\nx_m = 0.0\ny_m = 8.0\n[[obstacles]]\nx_m = 0.0\ny_m = 4.0\ndiameter_m = 0.6\n";

#[test]
fn bad_scenarios_are_rejected_naming_file_and_key() {
    bad_scenario(&format!("{GOOD}[camera]\nnoise = 2.0\n"), "noise");
    bad_scenario(&GOOD.replace("heading_deg = 0.0\n", ""), "heading_deg");
    bad_scenario(
        &GOOD.replace("diameter_m = 0.6", "diameter_m = -0.6"),
        "obstacles[0].diameter_m",
    );
    bad_scenario(&GOOD.replace("y_m = 8.0", "y_m = 4.1"), "target");
    bad_scenario("step_m = [", "step_m");
    let out = odbot(&["simulate", "--scenario", "/nonexistent/scenario.toml"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn a_valid_custom_scenario_runs() {
    let path = tmp("good.toml");
    std::fs::write(&path, GOOD).unwrap();
    let out = odbot(&["simulate", "--scenario", path.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["scenario"], "good");
    assert_eq!(v["runs"].as_array().unwrap().len(), 3);
}

#[test]
fn random_outcomes_name_every_scenario_and_the_side_policy_beats_the_thesis_on_the_geometry() {
    let rate = |policy: &str| {
        let csv = tmp(&format!("outcomes-{policy}.csv"));
        let out = odbot(&[
            "simulate",
            "--random",
            "8",
            "--seed",
            "1",
            "--ideal-only",
            "--json",
            "--policy",
            policy,
            "--outcomes",
            csv.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["policy"], policy);
        let text = std::fs::read_to_string(&csv).unwrap();
        let rows: Vec<&str> = text.lines().skip(1).collect();
        assert_eq!(rows.len(), 8, "one row per scenario (ideal only)");
        // A collision is reported with its circumstances, never hidden.
        let collisions = rows
            .iter()
            .filter(|r| r.split(',').nth(4) == Some("true"))
            .count();
        assert_eq!(
            collisions as u64,
            v["ideal"]["collisions"].as_u64().unwrap()
        );
        v["ideal"]["success_rate"].as_f64().unwrap()
    };
    let thesis = rate("scenario");
    let side = rate("freer_side");
    assert!(
        side >= 0.99 && side > thesis,
        "freer_side {side} vs thesis {thesis}"
    );
}

/// `odbot simulate --random COUNT --seed SEED --ideal-only --json` plus `extra`: the summary.
fn ideal_batch(count: &str, seed: &str, extra: &[&str]) -> Value {
    let mut args = vec![
        "simulate",
        "--random",
        count,
        "--seed",
        seed,
        "--ideal-only",
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = odbot(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<Value>(&out.stdout).expect("simulate --json output")
}

#[test]
fn a_random_batch_defaults_to_the_side_aware_policy() {
    let batch = |extra: &[&str]| ideal_batch("4", "3", extra);
    let default = batch(&[]);
    assert_eq!(
        default["policy"], "freer_side",
        "the robot's default policy"
    );
    let explicit = batch(&["--policy", "freer_side"]);
    assert_eq!(default["ideal"], explicit["ideal"], "the same runs");
    assert_ne!(
        batch(&["--policy", "scenario"])["policy"],
        default["policy"],
        "the thesis rule is still there by name"
    );
}

#[test]
fn speed_scaling_slows_the_robot_near_obstacles_and_the_batch_reports_its_cost() {
    let batch = |extra: &[&str]| ideal_batch("12", "5", extra);
    let off = batch(&["--min-speed-fraction", "1"]);
    let on = batch(&["--slow-from", "0.3", "--min-speed-fraction", "0.5"]);
    assert_eq!(on["min_speed_fraction"], 0.5, "{on}");
    assert_eq!(on["slow_from_presence"], 0.3);
    let time = |v: &Value| v["ideal"]["mean_time_to_target_s"].as_f64().unwrap();
    // The same missions, slower near each obstacle: they take longer, with no more
    // collisions.
    assert!(
        time(&on) > time(&off),
        "{} s vs {} s",
        time(&on),
        time(&off)
    );
    assert!(time(&off) > 5.0, "8-20 m missions at 1 m/s: {}", time(&off));
    assert!(
        on["ideal"]["collisions"].as_u64() <= off["ideal"]["collisions"].as_u64(),
        "{on}\n{off}"
    );
    let worst = on["ideal"]["worst_min_clearance_m"].as_f64().unwrap();
    assert!(worst <= on["ideal"]["mean_min_clearance_m"].as_f64().unwrap());
    // Hysteresis off: the release threshold is the threshold.
    assert_eq!(
        batch(&["--release-threshold", "0.55"])["release_threshold"],
        0.55
    );
    // A value the daemon's configuration would refuse is refused here too.
    let out = odbot(&[
        "simulate",
        "--random",
        "1",
        "--ideal-only",
        "--min-speed-fraction",
        "0",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--min-speed-fraction"), "{err}");
}
