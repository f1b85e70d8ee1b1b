//! `odbot evaluate INPUT... [--model NAME|PATH]... [--by kind|nuisance|kind,nuisance]
//! [--quiet-sequences] [--json | --markdown] [--csv FILE] [--plot-dir DIR] [--jobs J]
//! [--threshold T]`: models over many labelled sequences, in parallel (each sequence its own
//! perception, first frame = reference), scored per sequence, over all frames pooled and,
//! with `--by`, per sequence kind and nuisance (from `index.csv`, [`crate::eval::groups`]).
//! Several `--model`s run every sequence once per model and show one row per model.
//!
//! What an INPUT expands to and which truth is used is [`crate::eval::sequence`]'s rule. Bad
//! input (a sequence without truth, a bad `labels.txt`, a corrupt frame) exits 2 naming the
//! file; every truth file is read and checked before the first frame is processed.

use super::presence::{label_series, load_model};
use super::{Classify, CliError};
use crate::eval::groups::{self, Group, GroupError, Grouping, SequenceClass, SequenceIndex};
use crate::eval::metrics::{self, FalseTrigger};
use crate::eval::sequence::{self, SequenceResult, SequenceSpec, SequenceTruth};
use crate::eval::Totals;
use crate::perception::model::{Model, DEFAULT_MODEL_NAME};
use crate::plot::{Color, Dash, Figure, LegendPos, Panel, Series};
use anyhow::Context;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct EvaluateArgs<'a> {
    pub inputs: &'a [PathBuf],
    /// `--model NAME|PATH`, repeatable; empty = the default built-in model.
    pub models: &'a [String],
    /// `--by kind|nuisance|kind,nuisance`: group tables after the totals.
    pub by: Option<&'a str>,
    /// `--quiet-sequences`: no per-sequence table, only the totals and the groups.
    pub quiet_sequences: bool,
    pub json: bool,
    /// `--markdown`: the totals and group tables as Markdown tables.
    pub markdown: bool,
    pub csv: Option<&'a Path>,
    pub plot_dir: Option<&'a Path>,
    /// Worker threads; `None` = one per core.
    pub jobs: Option<usize>,
    pub threshold: f64,
}

/// One model's results over all sequences.
struct ModelRun {
    name: String,
    results: Vec<SequenceResult>,
    totals: Totals,
    /// One entry per `--by` grouping, in the order given.
    groups: Vec<(Grouping, Vec<Group>)>,
}

pub fn run(args: EvaluateArgs) -> Result<(), CliError> {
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
    if args.json && args.markdown {
        return Err(CliError::Input(anyhow::anyhow!(
            "--json and --markdown: choose one output format"
        )));
    }
    let by = args
        .by
        .map(Grouping::parse_list)
        .transpose()
        .bad_input()?
        .unwrap_or_default();
    let default_model = [DEFAULT_MODEL_NAME.to_string()];
    let model_names = if args.models.is_empty() {
        &default_model[..]
    } else {
        args.models
    };
    let models = model_names
        .iter()
        .map(|name| load_model(Some(name)))
        .collect::<Result<Vec<Model>, _>>()
        .bad_input()?;
    let mut specs = Vec::new();
    let mut classes: Vec<Option<SequenceClass>> = Vec::new();
    let mut any_index = false;
    for input in args.inputs {
        let expanded = sequence::expand(input).bad_input()?;
        // The index is read only when asked for, so a stray bad index.csv does not stop a
        // plain evaluation.
        let index = if by.is_empty() {
            None
        } else {
            SequenceIndex::find(input).bad_input()?
        };
        any_index |= index.is_some();
        for spec in &expanded {
            classes.push(
                index
                    .as_ref()
                    .and_then(|i| i.classes.get(&spec.name).cloned()),
            );
        }
        specs.extend(expanded);
    }
    if !by.is_empty() && !any_index {
        let inputs = args
            .inputs
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        return Err(CliError::Input(GroupError::NoIndex { inputs }.into()));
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
    let mut runs = Vec::with_capacity(models.len());
    for (name, model) in model_names.iter().zip(&models) {
        let t0 = std::time::Instant::now();
        if models.len() > 1 {
            eprintln!("odbot evaluate: model {name}");
        }
        let results = run_all(&specs, &truths, model, args.threshold, jobs)?;
        let totals = Totals::of(&results, args.threshold);
        eprintln!(
            "odbot evaluate: model {name}: {} sequences, {} frames in {:.1} s ({jobs} jobs)",
            results.len(),
            totals.frames,
            t0.elapsed().as_secs_f64()
        );
        let groups = by
            .iter()
            .map(|&g| (g, groups::group(&results, &classes, g, args.threshold)))
            .collect();
        runs.push(ModelRun {
            name: name.clone(),
            results,
            totals,
            groups,
        });
    }
    if let Some(path) = args.csv {
        write_csv(path, &runs).failed()?;
        eprintln!(
            "odbot evaluate: per-sequence CSV written to {}",
            path.display()
        );
    }
    if let Some(dir) = args.plot_dir {
        for run in &runs {
            // Several models: one sub-directory per model, so their plots do not overwrite.
            let dir = if runs.len() > 1 {
                dir.join(file_stem_of(&run.name))
            } else {
                dir.to_path_buf()
            };
            write_plots(&dir, &run.results, &run.totals, &run.name, args.threshold).failed()?;
            eprintln!("odbot evaluate: plots written to {}", dir.display());
        }
    }
    if args.json {
        let text = json_report(&runs, args.threshold).failed()?;
        println!("{text}");
    } else if args.markdown {
        print!("{}", summary_tables(&runs, args.threshold, Style::Markdown));
    } else {
        for run in &runs {
            print_table(run, args.threshold, !args.quiet_sequences);
        }
        if runs.len() > 1 || args.quiet_sequences || !by.is_empty() {
            println!();
            print!("{}", summary_tables(&runs, args.threshold, Style::Text));
        }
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
    let n = specs.len();
    let slots = crate::par::map_indexed(
        n,
        jobs,
        |i| {
            let t0 = std::time::Instant::now();
            sequence::evaluate(&specs[i], &truths[i], model, threshold)
                .map(|r| (r, t0.elapsed().as_secs_f64()))
        },
        |k, i, r| match r {
            Ok((r, seconds)) => eprintln!(
                "odbot evaluate: [{k}/{n}] {}: {} frames, {seconds:.1} s",
                specs[i].name,
                r.presence.len(),
            ),
            Err(_) => eprintln!("odbot evaluate: [{k}/{n}] {}: failed", specs[i].name),
        },
    )
    .map_err(|_| CliError::Runtime(anyhow::anyhow!("an evaluation worker panicked")))?;
    let mut results = Vec::with_capacity(n);
    let mut first_error = None;
    for slot in slots {
        match slot {
            Some(Ok((r, _))) => results.push(r),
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

/// One model's text report: the per-sequence table with its `all` row (when `sequences`),
/// then the pooled binary and continuous summaries.
fn print_table(run: &ModelRun, threshold: f64, sequences: bool) {
    let (results, totals, model) = (&run.results, &run.totals, run.name.as_str());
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
    if sequences {
        print_sequence_rows(results, totals, w);
    }
    print_summary_lines(totals, threshold);
}

fn print_sequence_rows(results: &[SequenceResult], totals: &Totals, w: usize) {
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
}

fn print_summary_lines(totals: &Totals, threshold: f64) {
    if let Some(b) = totals.binary.as_ref() {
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

/// How the summary tables are written.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Style {
    /// Aligned columns for a terminal.
    Text,
    /// Markdown tables (for a README).
    Markdown,
}

/// A table of cells: the first `left` columns (names) left-aligned, the others (numbers)
/// right-aligned.
struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
    left: usize,
}

impl Table {
    fn render(&self, style: Style) -> String {
        let mut out = String::new();
        match style {
            Style::Text => {
                let mut widths: Vec<usize> =
                    self.header.iter().map(|h| h.chars().count()).collect();
                for row in &self.rows {
                    for (w, cell) in widths.iter_mut().zip(row) {
                        *w = (*w).max(cell.chars().count());
                    }
                }
                for row in std::iter::once(&self.header).chain(&self.rows) {
                    let cells: Vec<String> = row
                        .iter()
                        .zip(&widths)
                        .enumerate()
                        .map(|(i, (c, &w))| {
                            if i < self.left {
                                format!("{c:<w$}")
                            } else {
                                format!("{c:>w$}")
                            }
                        })
                        .collect();
                    out.push_str(cells.join("  ").trim_end());
                    out.push('\n');
                }
            }
            Style::Markdown => {
                let line = |cells: &[String]| format!("| {} |\n", cells.join(" | "));
                out.push_str(&line(&self.header));
                let rule: Vec<String> = (0..self.header.len())
                    .map(|i| if i < self.left { ":--" } else { "--:" }.to_string())
                    .collect();
                out.push_str(&line(&rule));
                for row in &self.rows {
                    out.push_str(&line(row));
                }
            }
        }
        out
    }
}

/// The score columns of a totals or group row.
const SCORE_COLUMNS: [&str; 9] = [
    "sequences",
    "frames",
    "MSE",
    "trigger_m",
    "trigger_fr",
    "missed",
    "false_trg",
    "AUC",
    "F1",
];

/// `k/n`, or `-` when there is nothing to count.
fn of_n(k: usize, n: usize) -> String {
    if n == 0 {
        "-".into()
    } else {
        format!("{k}/{n}")
    }
}

/// A totals or group row: median trigger errors in metres and frames (positive metres,
/// negative frames = early), missed triggers of the sequences whose truth crosses, false
/// triggers of those whose truth stays below, ROC AUC and F1 over the pooled labelled frames.
fn score_cells(t: &Totals) -> Vec<String> {
    let b = t.binary.as_ref();
    vec![
        t.sequences.to_string(),
        t.frames.to_string(),
        t.mse.map_or_else(|| "-".into(), |m| format!("{m:.5}")),
        fmt_signed(t.median_trigger_error_m, 2),
        fmt_signed(t.median_trigger_error_frames, 1),
        of_n(t.missed_triggers, t.trigger_sequences),
        of_n(t.false_triggers, t.clear_sequences),
        fmt3(b.and_then(|b| b.auc)),
        fmt3(b.and_then(|b| b.f1)),
    ]
}

/// The totals table (one row per model) and one table per grouping (one row per group
/// value and model, groups in first-seen order, the models in `--model` order within each).
fn summary_tables(runs: &[ModelRun], threshold: f64, style: Style) -> String {
    let header = |first: &str| {
        let mut h = vec![first.to_string()];
        if first != "model" {
            h.push("model".into());
        }
        h.extend(SCORE_COLUMNS.iter().map(|c| c.to_string()));
        h
    };
    let sequences = runs.first().map_or(0, |r| r.totals.sequences);
    let mut out = format!(
        "Totals over {sequences} sequences (presence threshold {threshold}; trigger error: median, positive m = early; missed and false triggers: k of n sequences):\n\n"
    );
    let totals = Table {
        left: 1,
        header: header("model"),
        rows: runs
            .iter()
            .map(|r| {
                let mut row = vec![r.name.clone()];
                row.extend(score_cells(&r.totals));
                row
            })
            .collect(),
    };
    out.push_str(&totals.render(style));
    let Some(first) = runs.first() else {
        return out;
    };
    for (g, (by, groups)) in first.groups.iter().enumerate() {
        let mut rows = Vec::new();
        for (i, group) in groups.iter().enumerate() {
            for run in runs {
                // Every model ran the same sequences, so its groups are the same, in the same
                // order.
                let Some(t) = run.groups.get(g).and_then(|(_, gs)| gs.get(i)) else {
                    continue;
                };
                let mut row = vec![group.value.clone(), run.name.clone()];
                row.extend(score_cells(&t.totals));
                rows.push(row);
            }
        }
        out.push_str(&format!("\nBy {}:\n\n", by.name()));
        out.push_str(
            &Table {
                left: 2,
                header: header(by.name()),
                rows,
            }
            .render(style),
        );
    }
    out
}

/// `--json`: one model keeps the single-model shape (`model`, `threshold`, `sequences`,
/// `totals`, and `groups` with `--by`); several give `threshold` and `models`, one such
/// object (without `threshold`) per model in `--model` order.
fn json_report(runs: &[ModelRun], threshold: f64) -> serde_json::Result<String> {
    fn report(r: &ModelRun, threshold: Option<f64>) -> JsonReport<'_> {
        let mut groups = JsonGroups::default();
        for (by, g) in &r.groups {
            match by {
                Grouping::Kind => groups.kind = Some(g.as_slice()),
                Grouping::Nuisance => groups.nuisance = Some(g.as_slice()),
            }
        }
        JsonReport {
            model: r.name.clone(),
            threshold,
            sequences: r.results.iter().map(JsonSequence::of).collect(),
            totals: &r.totals,
            groups: (!r.groups.is_empty()).then_some(groups),
        }
    }
    match runs {
        [one] => serde_json::to_string_pretty(&report(one, Some(threshold))),
        _ => serde_json::to_string_pretty(&JsonModels {
            threshold,
            models: runs.iter().map(|r| report(r, None)).collect(),
        }),
    }
}

#[derive(Serialize)]
struct JsonModels<'a> {
    threshold: f64,
    models: Vec<JsonReport<'a>>,
}

#[derive(Serialize)]
struct JsonReport<'a> {
    model: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    threshold: Option<f64>,
    sequences: Vec<JsonSequence<'a>>,
    totals: &'a Totals,
    #[serde(skip_serializing_if = "Option::is_none")]
    groups: Option<JsonGroups<'a>>,
}

#[derive(Default, Serialize)]
struct JsonGroups<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    kind: Option<&'a [Group]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    nuisance: Option<&'a [Group]>,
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

/// One row per sequence; with several models, one per sequence and model, a leading `model`
/// column saying which.
fn write_csv(path: &Path, runs: &[ModelRun]) -> anyhow::Result<()> {
    let file = std::fs::File::create(path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let num = |v: Option<f64>| v.map_or_else(String::new, |v| v.to_string());
    let int = |v: Option<i64>| v.map_or_else(String::new, |v| v.to_string());
    let several = runs.len() > 1;
    if several {
        writeln!(w, "model,{CSV_HEADER}")?;
    } else {
        writeln!(w, "{CSV_HEADER}")?;
    }
    for (model, r) in runs
        .iter()
        .flat_map(|run| run.results.iter().map(move |r| (run.name.as_str(), r)))
    {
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
        if several {
            write!(w, "{},", csv_cell(model))?;
        }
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
