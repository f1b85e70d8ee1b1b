//! `odbot evaluate INPUT... [--model NAME|PATH] [--json] [--csv FILE] [--plot-dir DIR]
//! [--jobs J] [--threshold T]`: one model over many labelled sequences, in parallel (each
//! sequence its own perception, first frame = reference), scored per sequence and over all
//! frames pooled.
//!
//! What an INPUT expands to and which truth is used is [`crate::eval::sequence`]'s rule. Bad
//! input (a sequence without truth, a bad `labels.txt`, a corrupt frame) exits 2 naming the
//! file; every truth file is read and checked before the first frame is processed.

use super::presence::{label_series, load_model};
use super::{Classify, CliError};
use crate::eval::metrics::{self, FalseTrigger};
use crate::eval::sequence::{self, EvalError, SequenceResult, SequenceSpec, SequenceTruth};
use crate::eval::Totals;
use crate::perception::model::{Model, DEFAULT_MODEL_NAME};
use crate::plot::{Color, Dash, Figure, LegendPos, Panel, Series};
use anyhow::Context;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

pub struct EvaluateArgs<'a> {
    pub inputs: &'a [PathBuf],
    /// `--model NAME|PATH`; `None` = the default built-in model.
    pub model: Option<&'a str>,
    pub json: bool,
    pub csv: Option<&'a Path>,
    pub plot_dir: Option<&'a Path>,
    /// Worker threads; `None` = one per core.
    pub jobs: Option<usize>,
    pub threshold: f64,
}

pub fn run(args: EvaluateArgs) -> Result<(), CliError> {
    let model_name = args.model.unwrap_or(DEFAULT_MODEL_NAME);
    let model = load_model(args.model).bad_input()?;
    if !(0.0..=1.0).contains(&args.threshold) {
        return Err(CliError::Input(anyhow::anyhow!(
            "--threshold {}: must be in [0, 1]",
            args.threshold
        )));
    }
    if args.jobs == Some(0) {
        return Err(CliError::Input(anyhow::anyhow!(
            "--jobs 0: need at least 1"
        )));
    }
    let mut specs = Vec::new();
    for input in args.inputs {
        specs.extend(sequence::expand(input).bad_input()?);
    }
    unique_names(&mut specs);
    let truths = specs
        .iter()
        .map(SequenceTruth::read)
        .collect::<Result<Vec<_>, _>>()
        .bad_input()?;
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, specs.len().max(1));
    let t0 = std::time::Instant::now();
    let results = run_all(&specs, &truths, &model, args.threshold, jobs)?;
    let totals = Totals::of(&results, args.threshold);
    eprintln!(
        "odbot evaluate: {} sequences, {} frames in {:.1} s ({jobs} jobs)",
        results.len(),
        totals.frames,
        t0.elapsed().as_secs_f64()
    );
    if let Some(path) = args.csv {
        write_csv(path, &results).failed()?;
        eprintln!(
            "odbot evaluate: per-sequence CSV written to {}",
            path.display()
        );
    }
    if let Some(dir) = args.plot_dir {
        write_plots(dir, &results, &totals, model_name, args.threshold).failed()?;
        eprintln!("odbot evaluate: plots written to {}", dir.display());
    }
    if args.json {
        let report = JsonReport {
            model: model_name,
            threshold: args.threshold,
            sequences: results.iter().map(JsonSequence::of).collect(),
            totals: &totals,
        };
        let text = serde_json::to_string_pretty(&report).failed()?;
        println!("{text}");
    } else {
        print_table(&results, &totals, model_name, args.threshold);
    }
    Ok(())
}

/// Makes sequence names unique (two inputs may both hold a `test_2`): later duplicates get
/// `#2`, `#3`, ... appended.
fn unique_names(specs: &mut [SequenceSpec]) {
    let mut seen = std::collections::HashMap::<String, usize>::new();
    for s in specs {
        let n = seen.entry(s.name.clone()).or_insert(0);
        *n += 1;
        if *n > 1 {
            s.name = format!("{}#{}", s.name, n);
        }
    }
}

/// Evaluates every sequence on `jobs` threads, each taking the next sequence when it is done
/// with one; progress on stderr as sequences finish. The first failure (in input order) is
/// returned; the workers stop taking new sequences once one has failed.
fn run_all(
    specs: &[SequenceSpec],
    truths: &[SequenceTruth],
    model: &Model,
    threshold: f64,
    jobs: usize,
) -> Result<Vec<SequenceResult>, CliError> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let n = specs.len();
    let worker = || {
        let mut out: Vec<(usize, Result<SequenceResult, EvalError>)> = Vec::new();
        while !failed.load(Ordering::Relaxed) {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(spec) = specs.get(i) else { break };
            let t0 = std::time::Instant::now();
            let r = sequence::evaluate(spec, &truths[i], model, threshold);
            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
            match &r {
                Ok(r) => eprintln!(
                    "odbot evaluate: [{k}/{n}] {}: {} frames, {:.1} s",
                    spec.name,
                    r.presence.len(),
                    t0.elapsed().as_secs_f64()
                ),
                Err(_) => {
                    failed.store(true, Ordering::Relaxed);
                    eprintln!("odbot evaluate: [{k}/{n}] {}: failed", spec.name);
                }
            }
            out.push((i, r));
        }
        out
    };
    let mut slots: Vec<Option<Result<SequenceResult, EvalError>>> = (0..n).map(|_| None).collect();
    let joined: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs).map(|_| s.spawn(worker)).collect();
        handles.into_iter().map(|h| h.join()).collect()
    });
    for j in joined {
        let part =
            j.map_err(|_| CliError::Runtime(anyhow::anyhow!("an evaluation worker panicked")))?;
        for (i, r) in part {
            slots[i] = Some(r);
        }
    }
    let mut results = Vec::with_capacity(n);
    let mut first_error = None;
    for slot in slots {
        match slot {
            Some(Ok(r)) => results.push(r),
            Some(Err(e)) if first_error.is_none() => first_error = Some(e),
            _ => {}
        }
    }
    match first_error {
        Some(e) => Err(CliError::Input(e.into())),
        None => Ok(results),
    }
}

fn fmt3(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.3}"))
}

fn fmt_signed(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:+.digits$}"))
}

/// The trigger columns of a sequence: error in frames, in metres, false trigger.
fn trigger_cells(r: &SequenceResult) -> [String; 3] {
    let Some(c) = &r.continuous else {
        return ["-".into(), "-".into(), "-".into()];
    };
    let t = &c.trigger;
    let frames = if t.missed() {
        "missed".into()
    } else {
        fmt_signed(t.error_frames.map(|e| e as f64), 0)
    };
    let metres = fmt_signed(t.error_m, 2);
    let false_trigger = match c.false_trigger {
        FalseTrigger::NotApplicable => "-".into(),
        FalseTrigger::Clear => "no".into(),
        FalseTrigger::At { frame } => format!("at {frame}"),
    };
    [frames, metres, false_trigger]
}

fn print_table(results: &[SequenceResult], totals: &Totals, model: &str, threshold: f64) {
    println!(
        "odbot evaluate: model {model}, threshold {threshold}, {} sequences, {} frames",
        totals.sequences, totals.frames
    );
    let w = results
        .iter()
        .map(|r| r.spec.name.chars().count())
        .max()
        .unwrap_or(0)
        .max(8);
    println!(
        "{:<w$}  {:>6}  {:>8}  {:>10}  {:>9}  {:>9}  {:>6}  {:>6}  {:>8}  {:>7}",
        "sequence",
        "frames",
        "MSE",
        "trigger_fr",
        "trigger_m",
        "false_trg",
        "AUC",
        "F1",
        "accuracy",
        "best_F1"
    );
    for r in results {
        let b = r.binary.as_ref();
        let [tf, tm, ft] = trigger_cells(r);
        println!(
            "{:<w$}  {:>6}  {:>8}  {:>10}  {:>9}  {:>9}  {:>6}  {:>6}  {:>8}  {:>7}",
            r.spec.name,
            r.presence.len(),
            r.continuous
                .as_ref()
                .and_then(|c| c.mse)
                .map_or_else(|| "-".into(), |m| format!("{m:.5}")),
            tf,
            tm,
            ft,
            fmt3(b.and_then(|b| b.auc)),
            fmt3(b.and_then(|b| b.f1)),
            fmt3(b.and_then(|b| b.accuracy)),
            fmt3(b.and_then(|b| b.best_f1.map(|x| x.f1))),
        );
    }
    let b = totals.binary.as_ref();
    let false_trg = if totals.clear_sequences > 0 {
        format!("{}/{}", totals.false_triggers, totals.clear_sequences)
    } else {
        "-".into()
    };
    println!(
        "{:<w$}  {:>6}  {:>8}  {:>10}  {:>9}  {:>9}  {:>6}  {:>6}  {:>8}  {:>7}",
        "all",
        totals.frames,
        totals.mse.map_or_else(|| "-".into(), |m| format!("{m:.5}")),
        fmt_signed(totals.median_trigger_error_frames, 1),
        fmt_signed(totals.median_trigger_error_m, 2),
        false_trg,
        fmt3(b.and_then(|b| b.auc)),
        fmt3(b.and_then(|b| b.f1)),
        fmt3(b.and_then(|b| b.accuracy)),
        fmt3(b.and_then(|b| b.best_f1.map(|x| x.f1))),
    );
    if let Some(b) = b {
        println!(
            "binary truth, all {} labelled frames pooled ({} labelled 1): ROC AUC {}, F1 {}, accuracy {}, precision {}, recall {} (presence > {threshold}); best F1 {}",
            b.frames,
            b.positives,
            fmt3(b.auc),
            fmt3(b.f1),
            fmt3(b.accuracy),
            fmt3(b.precision),
            fmt3(b.recall),
            b.best_f1.map_or_else(
                || "-".into(),
                |x| format!("{:.3} at presence > {:.4}", x.f1, x.threshold)
            ),
        );
    }
    if totals.trigger_sequences > 0 || totals.clear_sequences > 0 {
        println!(
            "continuous truth: {} sequences where the truth crosses {threshold} ({} missed), median trigger error {} frames / {} m (negative frames, positive metres = early), largest |error| {} m; false triggers (2 frames in a row above {threshold}) in {} of {} sequences whose truth stays below",
            totals.trigger_sequences,
            totals.missed_triggers,
            fmt_signed(totals.median_trigger_error_frames, 1),
            fmt_signed(totals.median_trigger_error_m, 2),
            totals
                .max_abs_trigger_error_m
                .map_or_else(|| "-".into(), |m| format!("{m:.2}")),
            totals.false_triggers,
            totals.clear_sequences,
        );
    }
}

#[derive(Serialize)]
struct JsonReport<'a> {
    model: &'a str,
    threshold: f64,
    sequences: Vec<JsonSequence<'a>>,
    totals: &'a Totals,
}

#[derive(Serialize)]
struct JsonSequence<'a> {
    name: &'a str,
    video: String,
    frames: usize,
    labels: Option<String>,
    truth_csv: Option<String>,
    binary: Option<&'a sequence::BinaryScores>,
    continuous: Option<&'a sequence::ContinuousScores>,
}

impl<'a> JsonSequence<'a> {
    fn of(r: &'a SequenceResult) -> Self {
        Self {
            name: &r.spec.name,
            video: r.spec.video.display().to_string(),
            frames: r.presence.len(),
            labels: r.labels.as_ref().map(|(_, p)| p.display().to_string()),
            truth_csv: r.spec.truth_csv.as_ref().map(|p| p.display().to_string()),
            binary: r.binary.as_ref(),
            continuous: r.continuous.as_ref(),
        }
    }
}

/// A CSV cell: quoted when it holds a comma, a quote or a line break.
fn csv_cell(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

const CSV_HEADER: &str = "sequence,video,frames,positives,auc,f1,accuracy,precision,recall,\
best_f1,best_f1_threshold,mse,presence_trigger_frame,truth_trigger_frame,trigger_error_frames,\
trigger_error_m,false_trigger,false_trigger_frame";

fn write_csv(path: &Path, results: &[SequenceResult]) -> anyhow::Result<()> {
    let file = std::fs::File::create(path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let num = |v: Option<f64>| v.map_or_else(String::new, |v| v.to_string());
    let int = |v: Option<i64>| v.map_or_else(String::new, |v| v.to_string());
    writeln!(w, "{CSV_HEADER}")?;
    for r in results {
        let b = r.binary.as_ref();
        let c = r.continuous.as_ref();
        let t = c.map(|c| c.trigger);
        let (ft, ft_frame) = match c.map(|c| c.false_trigger) {
            None | Some(FalseTrigger::NotApplicable) => ("", None),
            Some(FalseTrigger::Clear) => ("no", None),
            Some(FalseTrigger::At { frame }) => ("yes", Some(frame as i64)),
        };
        let cells = [
            csv_cell(&r.spec.name),
            csv_cell(&r.spec.video.display().to_string()),
            r.presence.len().to_string(),
            b.map_or_else(String::new, |b| b.positives.to_string()),
            num(b.and_then(|b| b.auc)),
            num(b.and_then(|b| b.f1)),
            num(b.and_then(|b| b.accuracy)),
            num(b.and_then(|b| b.precision)),
            num(b.and_then(|b| b.recall)),
            num(b.and_then(|b| b.best_f1.map(|x| x.f1))),
            num(b.and_then(|b| b.best_f1.map(|x| x.threshold))),
            num(c.and_then(|c| c.mse)),
            int(t.and_then(|t| t.presence_frame.map(|f| f as i64))),
            int(t.and_then(|t| t.truth_frame.map(|f| f as i64))),
            int(t.and_then(|t| t.error_frames)),
            num(t.and_then(|t| t.error_m)),
            ft.to_string(),
            int(ft_frame),
        ];
        writeln!(w, "{}", cells.join(","))?;
    }
    w.flush()?;
    Ok(())
}

/// A sequence name as a file name: anything but letters, digits, `-`, `_` and `.` becomes `_`.
fn file_stem_of(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `roc.svg` (all labelled frames pooled, and each sequence) and one `presence_NAME.svg` per
/// sequence (presence against its truth and the threshold).
fn write_plots(
    dir: &Path,
    results: &[SequenceResult],
    totals: &Totals,
    model: &str,
    threshold: f64,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let (mut pooled_p, mut pooled_l) = (Vec::new(), Vec::new());
    let mut roc = Panel::new()
        .title("ROC curves (binary truth)")
        .x_label("false positive rate")
        .y_label("true positive rate")
        .x_range(0.0, 1.0)
        .y_range(0.0, 1.0)
        .equal_aspect(true)
        .legend(LegendPos::OutsideRight);
    let mut any_curve = false;
    for r in results {
        let Some((labels, _)) = &r.labels else {
            continue;
        };
        pooled_p.extend_from_slice(&r.presence);
        pooled_l.extend_from_slice(labels);
        if let (Some(curve), Some(auc)) = (
            metrics::roc_curve(&r.presence, labels),
            metrics::roc_auc(&r.presence, labels),
        ) {
            let pts = curve.iter().map(|q| (q.fpr, q.tpr));
            roc.push(Series::line(&format!("{} (AUC {auc:.3})", r.spec.name), pts).width(1.2));
            any_curve = true;
        }
    }
    if let (Some(curve), Some(auc)) = (
        metrics::roc_curve(&pooled_p, &pooled_l),
        totals.binary.as_ref().and_then(|b| b.auc),
    ) {
        let pts = curve.iter().map(|q| (q.fpr, q.tpr));
        roc.push(
            Series::line(&format!("all frames pooled (AUC {auc:.3})"), pts)
                .width(3.0)
                .color(Color::BLACK),
        );
        any_curve = true;
    }
    if any_curve {
        roc.push(
            Series::line("chance", [(0.0, 0.0), (1.0, 1.0)])
                .dash(Dash::Dotted)
                .color(Color::GRAY),
        );
        Figure::new(900, 650)
            .title(&format!("odbot evaluate: model {model}"))
            .panel(roc)
            .save(dir.join("roc.svg"))?;
    } else {
        eprintln!("odbot evaluate: no sequence has both labels 0 and 1: no ROC plot");
    }
    for r in results {
        let mut p = Panel::new()
            .title(&format!("{}: presence against truth", r.spec.name))
            .x_label("frame")
            .y_label("presence")
            .y_range(-0.05, 1.05)
            .series(Series::line_y("estimated", &r.presence).width(2.0));
        if let Some(d) = &r.desired {
            p = p.series(Series::line_y("desired", d).dash(Dash::Dashed));
        }
        if let Some((l, _)) = &r.labels {
            p = p.series(label_series(l));
        }
        p = p
            .series(Series::hline(&format!("threshold {threshold}"), threshold).dash(Dash::Dotted));
        let path = dir.join(format!("presence_{}.svg", file_stem_of(&r.spec.name)));
        Figure::new(900, 400)
            .title(&format!("odbot evaluate: model {model}"))
            .panel(p)
            .save(&path)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicate_sequence_names_are_numbered_and_file_names_are_safe() {
        let spec = |n: &str| SequenceSpec {
            name: n.into(),
            video: n.into(),
            labels: None,
            truth_csv: None,
        };
        let mut s = vec![spec("test_2"), spec("a b"), spec("test_2")];
        unique_names(&mut s);
        let names: Vec<&str> = s.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["test_2", "a b", "test_2#2"]);
        assert_eq!(file_stem_of("test_2#2"), "test_2_2");
        assert_eq!(csv_cell("a,b"), "\"a,b\"");
    }
}
