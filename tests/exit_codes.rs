//! The exit status of every command, as README and interfaces.md document it: 0 success,
//! 2 bad usage or bad input (the message names the file or argument), 1 a failure at run time
//! (an output that cannot be written). Each case runs the real binary.
//!
//! Outputs that cannot be written go under `/proc`, where no directory can be created, even by
//! root (CI runs as root, so a read-only directory would not do).

use std::process::{Command, Output};

fn odbot(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .output()
        .expect("run odbot")
}

/// Asserts the exit status and that stderr mentions `names` (the file or argument at fault).
fn assert_exit(args: &[&str], code: i32, names: &str) {
    let out = odbot(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "odbot {args:?}: {err}");
    assert!(
        err.contains(names),
        "odbot {args:?}: stderr does not name {names:?}: {err}"
    );
}

const UNWRITABLE_DIR: &str = "/proc/odbot-exit-codes";

mod scratch;
use scratch::path as tmp;

#[test]
fn descriptors_of_a_missing_image_is_bad_input() {
    assert_exit(
        &["descriptors", "/nonexistent/frame.png"],
        2,
        "/nonexistent/frame.png",
    );
}

#[test]
fn gps_of_a_missing_log_is_bad_input() {
    assert_exit(&["gps", "/nonexistent/gps.log"], 2, "/nonexistent/gps.log");
}

#[test]
fn synth_of_an_unknown_video_is_bad_input_and_an_unwritable_output_a_failure() {
    let truth = tmp("truth.csv");
    let truth = truth.to_str().expect("utf-8 temp path");
    assert_exit(
        &["synth", "q", "--out", "/tmp/unused.y4m", "--truth", truth],
        2,
        "\"q\"",
    );
    let out = format!("{UNWRITABLE_DIR}/c.y4m");
    let truth_out = format!("{UNWRITABLE_DIR}/c.csv");
    assert_exit(
        &["synth", "c", "--out", &out, "--truth", &truth_out],
        1,
        UNWRITABLE_DIR,
    );
}

#[test]
fn train_with_an_unknown_group_is_bad_input_and_an_unwritable_output_a_failure() {
    assert_exit(&["train", "--zero", "colour-ish"], 2, "colour-ish");
    // Refused before any training is done: the output directory is made first.
    let model = format!("{UNWRITABLE_DIR}/model.json");
    assert_exit(&["train", "--out", &model], 1, UNWRITABLE_DIR);
    // The selection footage is read before any training: a missing one is bad input. (The
    // small recipe and the scratch output keep a regression here from training for minutes
    // or writing into config/.)
    let out = tmp("never-written.json");
    let out = out.to_str().expect("utf-8 scratch path");
    assert_exit(
        &[
            "train",
            "--recipe",
            "robust",
            "--selection-footage",
            "/proc/no-such-footage",
            "--train-sequences",
            "1",
            "--validation-sequences",
            "1",
            "--restarts",
            "1",
            "--hidden-sizes",
            "3",
            "--out",
            out,
        ],
        2,
        "no-such-footage",
    );
}

#[test]
fn presence_of_a_missing_video_is_bad_input_and_an_unwritable_csv_a_failure() {
    assert_exit(
        &["presence", "/nonexistent/video.y4m"],
        2,
        "/nonexistent/video.y4m",
    );
    let csv = format!("{UNWRITABLE_DIR}/presence.csv");
    let frames = tmp("frames");
    std::fs::create_dir_all(&frames).expect("frames dir");
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/config/sample-frame.png"),
        frames.join("0.png"),
    )
    .expect("copy a frame");
    assert_exit(
        &["presence", frames.to_str().expect("utf-8"), "--csv", &csv],
        1,
        UNWRITABLE_DIR,
    );
}

#[test]
fn simulate_of_a_missing_scenario_is_bad_input_and_an_unwritable_plot_a_failure() {
    assert_exit(
        &["simulate", "--scenario", "/nonexistent/scenario.toml"],
        2,
        "/nonexistent/scenario.toml",
    );
    let plot = format!("{UNWRITABLE_DIR}/table6.svg");
    assert_exit(&["simulate", "--plot", &plot], 1, UNWRITABLE_DIR);
}

#[test]
fn run_with_a_bad_config_key_is_bad_input() {
    assert_exit(&["run", "--set", "control.no_such_key=1"], 2, "no_such_key");
}

#[test]
fn record_into_an_unwritable_directory_is_a_failure() {
    let out = format!("{UNWRITABLE_DIR}/fixture");
    assert_exit(
        &["record", "--out", &out, "--duration-s", "0.5"],
        1,
        UNWRITABLE_DIR,
    );
}

#[test]
fn replay_of_a_missing_fixture_is_bad_input() {
    assert_exit(
        &["replay", "/nonexistent/fixture"],
        2,
        "/nonexistent/fixture",
    );
}

#[test]
fn print_default_config_succeeds() {
    let out = odbot(&["print-default-config"]);
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stdout).contains("[control]"));
}
