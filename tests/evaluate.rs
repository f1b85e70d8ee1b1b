//! Labelled footage through the `odbot` binary: `presence` scores a frame directory's
//! `labels.txt`, `evaluate` scores many sequences (the real Himax collision set in
//! tests/fixtures/himax, the thesis' synthetic videos with continuous truth), and every
//! number it prints is checked against the metrics module applied to the per-frame presence
//! `presence --csv` writes. Bad truth files exit 2 naming the file and line.

use odbot::eval::metrics;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const HIMAX: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/himax");
const SEQUENCES: [&str; 4] = ["test_2", "test_10", "test_15", "test_23"];

fn odbot(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_odbot"))
        .args(args)
        .output()
        .expect("run odbot")
}

fn ok(args: &[&str]) -> String {
    let out = odbot(args);
    assert!(
        out.status.success(),
        "odbot {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 output")
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("odbot-evaluate-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// The presence column of a `presence --csv` file.
fn presence_csv(path: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(path).expect("presence csv");
    text.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .nth(1)
                .expect("presence column")
                .parse()
                .expect("number")
        })
        .collect()
}

/// Per-frame presence of one video as `odbot presence --csv` computes it.
fn presence_of(video: &Path, name: &str) -> Vec<f64> {
    let csv = tmp(&format!("{name}.presence.csv"));
    ok(&["presence", s(video), "--csv", s(&csv)]);
    presence_csv(&csv)
}

fn labels_of(dir: &Path) -> Vec<bool> {
    std::fs::read_to_string(dir.join("labels.txt"))
        .expect("labels.txt")
        .lines()
        .map(|l| l.trim() == "1")
        .collect()
}

/// The number after `key` in a line of text output.
fn number_after(text: &str, key: &str) -> f64 {
    let rest = &text[text
        .find(key)
        .unwrap_or_else(|| panic!("{key:?} in {text}"))
        + key.len()..];
    let token = rest.split_whitespace().next().expect("a value");
    token
        .parse()
        .unwrap_or_else(|_| panic!("{key:?}: {token:?}"))
}

#[test]
fn presence_scores_the_labels_of_a_frame_directory() {
    let dir = Path::new(HIMAX).join("test_10");
    let out = odbot(&["presence", s(&dir)]);
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Found without --truth, and said so.
    assert!(stderr.contains("labels.txt"), "{stderr}");
    let presence = presence_of(&dir, "test_10");
    let labels = labels_of(&dir);
    assert_eq!(presence.len(), 32);
    let auc = metrics::roc_auc(&presence, &labels).expect("both classes");
    let f1 = metrics::Confusion::at_threshold(&presence, &labels, 0.55)
        .f1()
        .expect("f1");
    assert!(
        (number_after(&stdout, "ROC AUC ") - auc).abs() < 5e-4,
        "{stdout}"
    );
    assert!((number_after(&stdout, "F1 ") - f1).abs() < 5e-4, "{stdout}");
    assert!(
        stdout.contains("accuracy ") && stdout.contains("best F1 "),
        "{stdout}"
    );
    // The model's recorded performance on this sequence (README): it separates the frames.
    assert!(auc > 0.95, "AUC {auc}");
    // --truth naming the file scores the same.
    let labels_path = dir.join("labels.txt");
    let again = ok(&[
        "presence",
        s(&dir),
        "--truth",
        s(&labels_path),
        "--model",
        "thesis",
    ]);
    assert!(
        (number_after(&again, "ROC AUC ") - auc).abs() < 5e-4,
        "{again}"
    );
}

#[test]
fn evaluate_himax_prints_a_row_per_sequence_and_pooled_totals_from_the_frames() {
    let text = ok(&["evaluate", HIMAX]);
    let json: serde_json::Value =
        serde_json::from_str(&ok(&["evaluate", HIMAX, "--json", "--jobs", "3"])).expect("json");
    let (mut all_p, mut all_l) = (Vec::new(), Vec::new());
    let seqs = json["sequences"].as_array().expect("sequences");
    assert_eq!(seqs.len(), SEQUENCES.len());
    for (name, seq) in SEQUENCES.iter().zip(seqs) {
        let dir = Path::new(HIMAX).join(name);
        let p = presence_of(&dir, name);
        let l = labels_of(&dir);
        assert_eq!(seq["name"], *name);
        assert_eq!(seq["frames"], p.len());
        let auc = metrics::roc_auc(&p, &l).expect("both classes");
        assert_eq!(seq["binary"]["auc"].as_f64(), Some(auc), "{name}");
        let f1 = metrics::Confusion::at_threshold(&p, &l, 0.55).f1();
        assert_eq!(seq["binary"]["f1"].as_f64(), f1, "{name}");
        // The text table has this sequence's row with its frame count and AUC.
        let row = text
            .lines()
            .find(|r| r.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("no row for {name}: {text}"));
        let cells: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(cells[1], p.len().to_string(), "{row}");
        assert!(cells.contains(&format!("{auc:.3}").as_str()), "{row}");
        all_p.extend(p);
        all_l.extend(l);
    }
    let pooled = metrics::roc_auc(&all_p, &all_l).expect("both classes");
    assert_eq!(json["totals"]["binary"]["auc"].as_f64(), Some(pooled));
    assert_eq!(json["totals"]["frames"], 220);
    let all_row = text
        .lines()
        .find(|r| r.starts_with("all "))
        .unwrap_or_else(|| panic!("no totals row: {text}"));
    assert!(all_row.contains(&format!("{pooled:.3}")), "{all_row}");
    // The measurement of the thesis model on this set (an independent script):
    // pooled AUC about 0.87, F1 0.53.
    assert!((pooled - 0.87).abs() < 0.01, "pooled AUC {pooled}");
    let f1 = json["totals"]["binary"]["f1"].as_f64().expect("f1");
    assert!((f1 - 0.53).abs() < 0.01, "pooled F1 {f1}");
}

#[test]
fn evaluate_writes_a_per_sequence_csv_and_svg_plots() {
    let csv = tmp("himax.csv");
    let plots = tmp("plots");
    ok(&[
        "evaluate",
        &format!("{HIMAX}/test_2"),
        &format!("{HIMAX}/test_10"),
        "--csv",
        s(&csv),
        "--plot-dir",
        s(&plots),
    ]);
    let text = std::fs::read_to_string(&csv).expect("csv");
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(rows.len(), 3, "{text}");
    let header: Vec<&str> = rows[0].split(',').collect();
    let auc_col = header.iter().position(|c| *c == "auc").expect("auc column");
    let dir = Path::new(HIMAX).join("test_10");
    let auc = metrics::roc_auc(&presence_of(&dir, "csv_test_10"), &labels_of(&dir));
    let cells: Vec<&str> = rows[2].split(',').collect();
    assert_eq!(cells[0], "test_10");
    assert_eq!(cells[auc_col].parse::<f64>().ok(), auc);
    for file in ["roc.svg", "presence_test_2.svg", "presence_test_10.svg"] {
        let svg = std::fs::read_to_string(plots.join(file)).expect(file);
        assert!(svg.starts_with("<?xml") && svg.contains("<svg"), "{file}");
        assert!(svg.contains("<polyline"), "{file} draws no line");
    }
    let roc = std::fs::read_to_string(plots.join("roc.svg")).expect("roc");
    assert!(
        roc.contains("all frames pooled") && roc.contains("test_10 (AUC"),
        "roc legend"
    );
}

#[test]
fn evaluate_scores_continuous_truth_of_frame_directories_and_y4m_files() {
    let root = tmp("synthetic");
    let frames = root.join("c");
    std::fs::create_dir_all(&frames).expect("dir");
    ok(&[
        "synth",
        "c",
        "--out",
        s(&frames),
        "--truth",
        s(&frames.join("truth.csv")),
    ]);
    let y4m = root.join("e.y4m");
    let e_truth = root.join("e.truth.csv");
    ok(&["synth", "e", "--out", s(&y4m), "--truth", s(&e_truth)]);
    // The columns `odbot synth random` adds: the distance of a 0.60 m obstacle at this
    // presence (p = 1.5 / d, interfaces.md) and the collision label (nearer than 2.75 m).
    let plain = std::fs::read_to_string(&e_truth).expect("e truth");
    let mut with_columns = String::from("frame,presence,side_px,distance_m,collision\n");
    let mut distance = Vec::new();
    let mut collision = Vec::new();
    for line in plain.lines().skip(1) {
        let p: f64 = line
            .split(',')
            .nth(1)
            .expect("presence")
            .parse()
            .expect("number");
        let d = 1.5 / p;
        distance.push(d);
        collision.push(d < 2.75);
        with_columns.push_str(&format!("{line},{d},{}\n", u8::from(d < 2.75)));
    }
    std::fs::write(&e_truth, with_columns).expect("rewrite e truth");
    let json: serde_json::Value =
        serde_json::from_str(&ok(&["evaluate", s(&root), "--json"])).expect("json");
    let seqs = json["sequences"].as_array().expect("sequences");
    let names: Vec<&str> = seqs
        .iter()
        .map(|q| q["name"].as_str().expect("name"))
        .collect();
    assert_eq!(names, ["c", "e.y4m"]);
    for (seq, video, truth) in [
        (&seqs[0], frames.clone(), frames.join("truth.csv")),
        (&seqs[1], y4m.clone(), root.join("e.truth.csv")),
    ] {
        let p = presence_of(&video, seq["name"].as_str().expect("name"));
        let t = odbot::eval::truth::read_truth_csv(&truth).expect("truth");
        let d = t.presence_by_frame(p.len());
        let c = &seq["continuous"];
        assert_eq!(c["mse"].as_f64(), metrics::mse(&p, &d));
        let tr = metrics::trigger(&p, &d, None, 0.55);
        assert!(tr.truth_frame.is_some(), "the videos approach an obstacle");
        assert_eq!(
            c["trigger"]["truth_frame"].as_u64(),
            tr.truth_frame.map(|f| f as u64)
        );
        assert_eq!(c["trigger"]["error_frames"].as_i64(), tr.error_frames);
        assert_eq!(c["false_trigger"]["kind"], "not_applicable");
    }
    // C has neither labels nor a collision column: no binary scores, no metres.
    assert!(seqs[0]["binary"].is_null());
    assert!(seqs[0]["continuous"]["trigger"]["error_m"].is_null());
    // E's collision column is its binary truth, and its distances give the error in metres.
    let p = presence_of(&y4m, "e-again");
    let d = odbot::eval::truth::read_truth_csv(&e_truth)
        .expect("truth")
        .presence_by_frame(p.len());
    assert_eq!(
        seqs[1]["binary"]["auc"].as_f64(),
        metrics::roc_auc(&p, &collision)
    );
    let tr = metrics::trigger(&p, &d, Some(&distance), 0.55);
    let error_m = seqs[1]["continuous"]["trigger"]["error_m"].as_f64();
    assert!(error_m.is_some());
    assert_eq!(error_m, tr.error_m);
    // The thesis' bound for its training video C (chapter 10).
    assert!(seqs[0]["continuous"]["mse"].as_f64().expect("mse") <= 0.005);
}

/// A copy of test_10 whose labels.txt is `labels`.
fn with_labels(name: &str, labels: &str) -> PathBuf {
    let dir = tmp(name);
    std::fs::create_dir_all(&dir).expect("dir");
    for entry in std::fs::read_dir(Path::new(HIMAX).join("test_10")).expect("test_10") {
        let path = entry.expect("entry").path();
        std::fs::copy(&path, dir.join(path.file_name().expect("name"))).expect("copy");
    }
    std::fs::write(dir.join("labels.txt"), labels).expect("labels");
    dir
}

fn assert_bad_input(args: &[&str], names: &[&str]) {
    let out = odbot(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "odbot {args:?}: {err}");
    for n in names {
        assert!(
            err.contains(n),
            "odbot {args:?}: stderr does not name {n:?}: {err}"
        );
    }
}

#[test]
fn a_bad_labels_file_is_bad_input_naming_file_and_line() {
    let good = labels_of(&Path::new(HIMAX).join("test_10"));
    let as_text = |l: &[bool]| {
        l.iter()
            .map(|&b| if b { "1\n" } else { "0\n" })
            .collect::<String>()
    };
    let mut bad_value = as_text(&good);
    bad_value.replace_range(8..9, "2"); // line 5
    let dir = with_labels("bad-value", &bad_value);
    let labels = dir.join("labels.txt");
    assert_bad_input(&["presence", s(&dir)], &[s(&labels), "line 5", "\"2\""]);
    assert_bad_input(&["evaluate", s(&dir)], &[s(&labels), "line 5"]);
    // One label short: the count names the file, both counts and the video.
    let dir = with_labels("short", &as_text(&good[..31]));
    let labels = dir.join("labels.txt");
    assert_bad_input(
        &["presence", s(&dir)],
        &[s(&labels), "31 labels", "32 frames"],
    );
    assert_bad_input(&["evaluate", s(&dir)], &[s(&labels), "31 labels"]);
    // A sequence without truth, an unknown model name.
    let bare = tmp("bare");
    std::fs::create_dir_all(&bare).expect("dir");
    std::fs::copy(
        Path::new(HIMAX).join("test_10/frame_1.pgm"),
        bare.join("frame_1.pgm"),
    )
    .expect("copy");
    assert_bad_input(&["evaluate", s(&bare)], &[s(&bare), "labels.txt"]);
    assert_bad_input(
        &["evaluate", HIMAX, "--model", "robsut"],
        &["robsut", "thesis"],
    );
}
