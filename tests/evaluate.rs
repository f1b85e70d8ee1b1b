//! Labelled footage through the `odbot` binary: `presence` scores a frame directory's
//! `labels.txt`, `evaluate` scores many sequences (the real Himax collision set in
//! tests/fixtures/himax, the thesis' synthetic videos with continuous truth), and every
//! number it prints is checked against the metrics module applied to the per-frame presence
//! `presence --csv` writes. Bad truth files exit 2 naming the file and line. A small
//! randomised set from `odbot synth random` checks the groups by kind and nuisance and
//! several models side by side.

use odbot::eval::metrics;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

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

mod scratch;
use scratch::path as tmp;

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

/// Per-frame presence of one video as `odbot presence --csv` computes it with the thesis
/// model (these tests check the scores against the thesis model's recorded numbers).
fn presence_of(video: &Path, name: &str) -> Vec<f64> {
    let csv = tmp(&format!("{name}.presence.csv"));
    ok(&["presence", s(video), "--csv", s(&csv), "--model", "thesis"]);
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
    let out = odbot(&["presence", s(&dir), "--model", "thesis"]);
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
    // The model's recorded performance on this sequence (docs/evaluate.md): it separates the frames.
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
    let text = ok(&["evaluate", HIMAX, "--model", "thesis"]);
    let json: serde_json::Value = serde_json::from_str(&ok(&[
        "evaluate", HIMAX, "--json", "--jobs", "3", "--model", "thesis",
    ]))
    .expect("json");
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
        "--model",
        "thesis",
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
        serde_json::from_str(&ok(&["evaluate", s(&root), "--json", "--model", "thesis"]))
            .expect("json");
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

/// `odbot synth random --seed 5 --count 10`: every kind twice, two primary nuisances. Rendered
/// once per test binary run (~15 s) and shared by the tests that need it.
fn random_set() -> &'static Path {
    static SET: OnceLock<PathBuf> = OnceLock::new();
    SET.get_or_init(|| {
        let dir = tmp("random-seed-5");
        ok(&[
            "synth",
            "random",
            "--seed",
            "5",
            "--count",
            "10",
            "--out",
            s(&dir),
        ]);
        dir
    })
}

/// One `index.csv` row: name, kind, primary nuisance, frames.
struct IndexRow {
    name: String,
    kind: String,
    nuisance: String,
    frames: usize,
}

fn index_rows(set: &Path) -> Vec<IndexRow> {
    let text = std::fs::read_to_string(set.join("index.csv")).expect("index.csv");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("name,kind,primary_nuisance,frames"));
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            IndexRow {
                name: c[0].into(),
                kind: c[1].into(),
                nuisance: c[2].into(),
                frames: c[3].parse().expect("frames"),
            }
        })
        .collect()
}

/// The distinct values in first-seen order.
fn first_seen<'a>(values: impl IntoIterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for v in values {
        if !out.contains(&v) {
            out.push(v);
        }
    }
    out
}

/// The `presence` column of a truth CSV, by its `frame` column (NaN where a frame is absent).
fn desired_presence(truth_csv: &Path, frames: usize) -> Vec<f64> {
    let text = std::fs::read_to_string(truth_csv).expect("truth.csv");
    let mut d = vec![f64::NAN; frames];
    for line in text.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let frame: usize = c[0].parse().expect("frame");
        if let Some(slot) = d.get_mut(frame) {
            *slot = c[1].parse().expect("presence");
        }
    }
    d
}

fn group_rows<'a>(json: &'a serde_json::Value, by: &str) -> &'a Vec<serde_json::Value> {
    json["groups"][by].as_array().expect("group rows")
}

#[test]
fn evaluate_by_kind_and_nuisance_scores_each_group_over_its_own_frames() {
    let set = random_set();
    let index = index_rows(set);
    assert_eq!(index.len(), 10);
    let json: serde_json::Value = serde_json::from_str(&ok(&[
        "evaluate",
        s(set),
        "--by",
        "kind,nuisance",
        "--json",
        "--model",
        "thesis",
    ]))
    .expect("json");
    // Per-frame presence of every sequence as `presence --csv` computes it, and its truth.
    let mut pooled: std::collections::HashMap<&str, (Vec<f64>, Vec<f64>)> = Default::default();
    for row in &index {
        let dir = set.join(&row.name);
        let p = presence_of(&dir, &row.name);
        assert_eq!(p.len(), row.frames, "{}", row.name);
        let d = desired_presence(&dir.join("truth.csv"), p.len());
        for key in [row.kind.as_str(), row.nuisance.as_str()] {
            let e = pooled.entry(key).or_default();
            for (p, d) in p.iter().zip(&d).filter(|(_, d)| !d.is_nan()) {
                e.0.push(*p);
                e.1.push(*d);
            }
        }
    }
    for (by, value_of) in [
        (
            "kind",
            (|r: &IndexRow| r.kind.as_str()) as fn(&IndexRow) -> &str,
        ),
        ("nuisance", |r: &IndexRow| r.nuisance.as_str()),
    ] {
        let rows = group_rows(&json, by);
        let values: Vec<&str> = rows
            .iter()
            .map(|g| g["value"].as_str().expect("value"))
            .collect();
        assert_eq!(values, first_seen(index.iter().map(value_of)), "--by {by}");
        for g in rows {
            let value = g["value"].as_str().expect("value");
            let members: Vec<&IndexRow> = index.iter().filter(|r| value_of(r) == value).collect();
            let t = &g["totals"];
            assert_eq!(
                t["sequences"].as_u64(),
                Some(members.len() as u64),
                "{value}"
            );
            let frames: usize = members.iter().map(|r| r.frames).sum();
            assert_eq!(t["frames"].as_u64(), Some(frames as u64), "{value}");
            let (p, d) = &pooled[value];
            let expected = metrics::mse(p, d).expect("frames with truth");
            let mse = t["mse"].as_f64().expect("group mse");
            assert!(
                (mse - expected).abs() <= 1e-12 * expected.max(1.0),
                "{by} {value}: MSE {mse}, recomputed {expected}"
            );
        }
    }
    // Every kind twice and two nuisances five times each (the set the brief describes).
    let counts = |by: &str| -> Vec<u64> {
        group_rows(&json, by)
            .iter()
            .map(|g| g["totals"]["sequences"].as_u64().expect("count"))
            .collect()
    };
    assert_eq!(counts("kind"), [2; 5]);
    assert_eq!(counts("nuisance"), [5, 5]);
    // A group's false triggers are those of its sequences, k of the n that stay clear.
    let seqs = json["sequences"].as_array().expect("sequences");
    for g in group_rows(&json, "kind") {
        let value = g["value"].as_str().expect("value");
        let members: Vec<&serde_json::Value> = seqs
            .iter()
            .filter(|q| {
                let name = q["name"].as_str().expect("name");
                index.iter().any(|r| r.name == name && r.kind == value)
            })
            .collect();
        let kinds: Vec<&str> = members
            .iter()
            .filter_map(|q| q["continuous"]["false_trigger"]["kind"].as_str())
            .collect();
        let clear = kinds.iter().filter(|k| **k != "not_applicable").count();
        let fired = kinds.iter().filter(|k| **k == "at").count();
        assert_eq!(g["totals"]["clear_sequences"].as_u64(), Some(clear as u64));
        assert_eq!(g["totals"]["false_triggers"].as_u64(), Some(fired as u64));
    }
    // The text report: --quiet-sequences leaves out the per-sequence rows, and the kind
    // table has one row per kind naming its sequence count.
    let text = ok(&[
        "evaluate",
        s(set),
        "--by",
        "kind",
        "--quiet-sequences",
        "--model",
        "thesis",
    ]);
    assert!(!text.contains("seq_0000"), "{text}");
    let table = &text[text.find("By kind:").expect("kind table")..];
    for kind in first_seen(index.iter().map(|r| r.kind.as_str())) {
        let line = table
            .lines()
            .find(|l| l.split_whitespace().next() == Some(kind))
            .unwrap_or_else(|| panic!("a {kind} row in {table}"));
        let cells: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(&cells[1..4], ["thesis", "2", "182"], "{line}");
    }
}

/// The thesis model with its output bias raised by 0.5: a second, different model file.
fn shifted_model() -> PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/model.json"))
        .expect("model.json");
    let mut m: serde_json::Value = serde_json::from_str(&text).expect("model json");
    let bias = &mut m["network"]["layers"][2]["biases"][0];
    *bias = serde_json::json!(bias.as_f64().expect("bias") + 0.5);
    let path = tmp("shifted-model.json");
    std::fs::write(&path, m.to_string()).expect("write model");
    path
}

#[test]
fn two_models_give_one_block_each_equal_to_their_single_runs() {
    // One sequence of each kind (sequence i is kind i mod 5): every kind row, at half the
    // frames of the whole set, since the command runs six model passes here.
    let set = random_set();
    let seqs: Vec<PathBuf> = (0..5).map(|i| set.join(format!("seq_{i:04}"))).collect();
    let inputs: Vec<&str> = seqs.iter().map(|p| s(p)).collect();
    let shifted = shifted_model();
    let run = |extra: &[&str]| ok(&[&["evaluate"], &inputs[..], extra].concat());
    let both: serde_json::Value = serde_json::from_str(&run(&[
        "--model",
        "thesis",
        "--model",
        s(&shifted),
        "--by",
        "kind",
        "--json",
    ]))
    .expect("json");
    assert_eq!(both["threshold"].as_f64(), Some(0.55));
    let models = both["models"].as_array().expect("models");
    assert_eq!(models.len(), 2);
    for (block, model) in models.iter().zip(["thesis", s(&shifted)]) {
        let mut single: serde_json::Value =
            serde_json::from_str(&run(&["--model", model, "--by", "kind", "--json"]))
                .expect("json");
        // The single-model shape is the block plus the threshold.
        assert_eq!(single["threshold"].as_f64(), Some(0.55));
        single.as_object_mut().expect("object").remove("threshold");
        assert_eq!(block, &single, "model {model}");
    }
    // Two different models, two different results.
    assert_ne!(models[0]["totals"]["mse"], models[1]["totals"]["mse"]);
    // Markdown: the totals table has a row per model, the kind table one per kind and model.
    let md = run(&[
        "--model",
        "thesis",
        "--model",
        s(&shifted),
        "--by",
        "kind",
        "--markdown",
    ]);
    let mse_cell = |v: &serde_json::Value| format!("{:.5}", v.as_f64().expect("mse"));
    for (i, model) in ["thesis", s(&shifted)].into_iter().enumerate() {
        assert_eq!(group_rows(&models[i], "kind").len(), 5, "one row per kind");
        let total = format!(
            "| {model} | 5 | 455 | {} |",
            mse_cell(&models[i]["totals"]["mse"])
        );
        assert!(md.contains(&total), "{total:?} in {md}");
        for g in group_rows(&models[i], "kind") {
            let row = format!(
                "| {} | {model} | 1 | 91 | {} |",
                g["value"].as_str().expect("value"),
                mse_cell(&g["totals"]["mse"])
            );
            assert!(md.contains(&row), "{row:?} in {md}");
        }
    }
    assert!(!md.contains("seq_0000"), "{md}");
}

#[test]
fn bad_groupings_are_bad_input() {
    assert_bad_input(
        &["evaluate", HIMAX, "--by", "colour"],
        &["--by colour", "kind", "nuisance"],
    );
    // The Himax set has no index.csv to group by.
    assert_bad_input(&["evaluate", HIMAX, "--by", "kind"], &["index.csv", HIMAX]);
    assert_bad_input(
        &["evaluate", HIMAX, "--json", "--markdown"],
        &["--markdown"],
    );
}

#[test]
fn a_sequence_of_an_indexed_set_is_grouped_and_one_without_an_index_is_in_group_dash() {
    let set = random_set();
    let first = &index_rows(set)[0];
    let json: serde_json::Value = serde_json::from_str(&ok(&[
        "evaluate",
        s(&set.join(&first.name)),
        s(&Path::new(HIMAX).join("test_10")),
        "--by",
        "kind",
        "--json",
    ]))
    .expect("json");
    let rows: Vec<(&str, u64)> = group_rows(&json, "kind")
        .iter()
        .map(|g| {
            (
                g["value"].as_str().expect("value"),
                g["totals"]["frames"].as_u64().expect("frames"),
            )
        })
        .collect();
    assert_eq!(
        rows,
        [(first.kind.as_str(), first.frames as u64), ("-", 32)]
    );
}

/// The default model on real footage: docs/robust-model.md records pooled AUC 0.935 and F1
/// 0.819 at 0.55 for the shipped robust model (issue 15 asks 0.92 and 0.80; the network was
/// selected on this footage), against 0.871 and 0.528 for the thesis model.
#[test]
fn the_default_model_separates_the_himax_collisions_better_than_the_thesis_model() {
    let totals = |model: Option<&str>| {
        let mut args = vec!["evaluate", HIMAX, "--json"];
        if let Some(m) = model {
            args.extend(["--model", m]);
        }
        let json: serde_json::Value = serde_json::from_str(&ok(&args)).expect("json");
        let b = &json["totals"]["binary"];
        (
            b["auc"].as_f64().expect("auc"),
            b["f1"].as_f64().expect("f1"),
        )
    };
    let (auc_default, f1_default) = totals(None);
    let (auc_robust, f1_robust) = totals(Some("robust"));
    let (auc_thesis, f1_thesis) = totals(Some("thesis"));
    assert_eq!(
        (auc_default, f1_default),
        (auc_robust, f1_robust),
        "robust is the default"
    );
    assert!(auc_robust >= 0.92, "AUC {auc_robust} (thesis {auc_thesis})");
    assert!(f1_robust >= 0.80, "F1 {f1_robust} (thesis {f1_thesis})");
    assert!(
        auc_robust > auc_thesis + 0.04,
        "AUC {auc_robust} vs {auc_thesis}"
    );
    assert!(
        f1_robust > f1_thesis + 0.15,
        "F1 {f1_robust} vs {f1_thesis}"
    );
}
