//! `odbot presence INPUT [--model NAME|PATH] [--csv FILE] [--plot FILE] [--truth CSV|labels.txt]
//! [--zero color,texture,edge]`: the per-frame features and obstacle presence of a recorded
//! video (first frame = reference), as CSV (to `--csv FILE`, or to stdout), with the MSE
//! against a truth CSV and a plot like the thesis' figures 52-54.
//!
//! Binary truth (`labels.txt`, one 0/1 per frame: `--truth DIR/labels.txt`, or found in the
//! frame directory without `--truth`) prints ROC AUC, F1, accuracy, precision and recall at
//! the threshold, and the best F1 ([`crate::eval`]). A label count that differs from the
//! frame count, or a label other than 0/1, is bad input naming the file (and line).
//!
//! A corrupt or truncated frame stops the run: the rows of the frames before it are written,
//! the message names the frame, and the exit status is 2.

use super::{Classify, CliError};
use crate::eval::sequence::BinaryScores;
use crate::eval::truth::{read_labels, Labels};
use crate::perception::ahead::DescribeAhead;
use crate::perception::features::{smooth, Features, FEATURE_NAMES};
use crate::perception::mlp::InputMask;
use crate::perception::model::{self, Model};
use crate::perception::pipeline::{Perception, RefreshPolicy};
use crate::perception::train::slope_similarity;
use crate::plot::{Dash, Figure, Panel, Series};
use crate::video::frames_dir::FrameDir;
use crate::video::Frame;
use anyhow::Context;
use std::io::Write;
use std::path::Path;

/// Loads `--model NAME|PATH` ([`model::resolve`]), or without one the default built-in
/// model ([`model::DEFAULT_MODEL_NAME`]).
pub fn load_model(spec: Option<&str>) -> anyhow::Result<Model> {
    let spec = spec.unwrap_or(model::DEFAULT_MODEL_NAME);
    model::resolve(spec).with_context(|| format!("--model {spec}: cannot load model"))
}

/// Truth read by `--truth`, or found in the frame directory.
enum Truth {
    /// A truth CSV: desired presence per frame.
    Csv(Vec<(u64, f64)>),
    /// `labels.txt`: one 0/1 per frame.
    Labels(Labels),
}

/// `--truth FILE`: a `.txt` file is a `labels.txt` (one 0/1 per frame), anything else a truth
/// CSV. Without `--truth`, a frame directory's own `labels.txt` (said on stderr).
fn find_truth(input: &Path, truth: Option<&Path>) -> anyhow::Result<Option<Truth>> {
    let is_labels = |p: &Path| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("txt"));
    let path = match truth {
        Some(p) if is_labels(p) => p.to_path_buf(),
        Some(p) => return Ok(Some(Truth::Csv(read_truth(p)?))),
        None => {
            let beside = input.join("labels.txt");
            if !(input.is_dir() && beside.is_file()) {
                return Ok(None);
            }
            eprintln!(
                "odbot presence: scoring against {} (found in the frame directory; --truth overrides)",
                beside.display()
            );
            beside
        }
    };
    let labels = read_labels(&path)?;
    // A frame directory is counted now, before any frame is processed; a stream when it ends.
    if input.is_dir() {
        let frames = FrameDir::open(input)?.files().len();
        labels.check_count(frames, input)?;
    }
    Ok(Some(Truth::Labels(labels)))
}

/// Prints the binary scores of `presence` against `labels` at `threshold`.
pub fn print_binary_scores(labels: &Labels, presence: &[f64], threshold: f64) {
    let s = BinaryScores::of(presence, &labels.labels, threshold);
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    println!(
        "labels {}: {} frames, {} labelled 1",
        labels.path.display(),
        s.frames,
        s.positives
    );
    println!(
        "ROC AUC {}  F1 {}  accuracy {}  precision {}  recall {}  (presence > {threshold})",
        f(s.auc),
        f(s.f1),
        f(s.accuracy),
        f(s.precision),
        f(s.recall)
    );
    match s.best_f1 {
        Some(b) => println!("best F1 {:.3} at presence > {:.4}", b.f1, b.threshold),
        None => println!("best F1 - (no frame labelled 1)"),
    }
}

/// Reads a truth CSV: a header with at least `frame` and `presence`.
pub fn read_truth(path: &Path) -> anyhow::Result<Vec<(u64, f64)>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .with_context(|| format!("{}: empty truth file", path.display()))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let fi = cols.iter().position(|c| *c == "frame");
    let pi = cols.iter().position(|c| *c == "presence");
    let (Some(fi), Some(pi)) = (fi, pi) else {
        anyhow::bail!(
            "{}: line 1: header needs columns frame and presence",
            path.display()
        );
    };
    let mut out = Vec::new();
    for (n, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let frame = f.get(fi).and_then(|s| s.parse::<u64>().ok());
        let presence = f
            .get(pi)
            .and_then(|s| s.parse::<f64>().ok())
            .filter(|p| p.is_finite());
        match (frame, presence) {
            (Some(fr), Some(p)) => out.push((fr, p)),
            _ => anyhow::bail!(
                "{}: line {}: expected a frame number and a presence value",
                path.display(),
                n + 1
            ),
        }
    }
    Ok(out)
}

// The trend measures live with the other scores (the report reads them too).
pub use crate::eval::metrics::{correlation, linear_fit};

pub struct PresenceArgs<'a> {
    pub input: &'a Path,
    /// `--model NAME|PATH`; `None` = the default built-in model.
    pub model: Option<&'a str>,
    pub csv: Option<&'a Path>,
    pub plot: Option<&'a Path>,
    pub truth: Option<&'a Path>,
    pub zero: Option<InputMask>,
    /// Refresh the reference from frames believed obstacle-free (off by default).
    pub refresh: Option<RefreshPolicy>,
    /// Decision threshold of the binary scores (`avoidance.threshold`, 0.55).
    pub threshold: f64,
    /// DCD path of the features (`--dcd-path`); `None` = the one the model records.
    pub dcd_path: Option<crate::vision::dcd::fast::DcdPath>,
    /// Threads describing frames at once (`--threads`, resolved: at least 1).
    pub threads: usize,
}

/// Parses `--refresh-reference BELOW:FRAMES`, e.g. `0.1:30`.
pub fn parse_refresh(s: &str) -> anyhow::Result<RefreshPolicy> {
    let (below, frames) = s.split_once(':').with_context(|| {
        format!("--refresh-reference {s:?}: expected BELOW:FRAMES, e.g. 0.1:30")
    })?;
    let below: f64 = below
        .trim()
        .parse()
        .with_context(|| format!("--refresh-reference: bad presence {below:?}"))?;
    let frames: u32 = frames
        .trim()
        .parse()
        .with_context(|| format!("--refresh-reference: bad frame count {frames:?}"))?;
    if !(0.0..=1.0).contains(&below) || frames == 0 {
        anyhow::bail!("--refresh-reference: presence must be in [0, 1] and frames at least 1");
    }
    Ok(RefreshPolicy { below, frames })
}

pub fn run(args: PresenceArgs) -> Result<(), CliError> {
    let model = load_model(args.model).bad_input()?;
    let truth = find_truth(args.input, args.truth).bad_input()?;
    let mut perception =
        Perception::with_dcd_path(&model, args.zero, args.refresh, args.dcd_path).bad_input()?;
    // Decoding overlaps with perception (two frames ahead at most), and `threads` frames are
    // described at once: the same presences, in frame order.
    let decoded =
        crate::video::ahead::DecodeAhead::new(crate::video::open(args.input).bad_input()?, 2);
    let source = DescribeAhead::new(decoded, |f: &Frame| &f.image, &perception, args.threads);
    let mut csv: Box<dyn Write> = match args.csv {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p)
                .with_context(|| format!("{}: cannot create", p.display()))
                .failed()?,
        )),
        None => Box::new(std::io::BufWriter::new(std::io::stdout())),
    };
    writeln!(csv, "frame,presence,{}", FEATURE_NAMES.join(",")).failed()?;
    let mut features: Vec<Features> = Vec::new();
    let mut presence: Vec<f64> = Vec::new();
    let mut failure = None;
    let t0 = std::time::Instant::now();
    for item in source {
        let (frame, described) = match item {
            Ok(f) => f,
            Err(e) => {
                failure = Some(anyhow::Error::from(e));
                break;
            }
        };
        match perception.process_described(described) {
            Ok(r) => {
                let f = r.features;
                writeln!(
                    csv,
                    "{},{},{},{},{},{},{}",
                    frame.index, r.presence, f[0], f[1], f[2], f[3], f[4]
                )
                .failed()?;
                features.push(f);
                presence.push(r.presence);
            }
            Err(e) => {
                failure = Some(anyhow::anyhow!(
                    "{}: frame {}: {e}",
                    args.input.display(),
                    frame.index
                ));
                break;
            }
        }
    }
    csv.flush().failed()?;
    drop(csv);
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "odbot presence: {} frames in {:.2} s ({:.0} frames/s)",
        presence.len(),
        secs,
        presence.len() as f64 / secs.max(1e-9)
    );
    let csv_truth = match &truth {
        Some(Truth::Csv(t)) => Some(t),
        _ => None,
    };
    let desired: Option<Vec<f64>> = csv_truth.map(|t| {
        let map: std::collections::HashMap<u64, f64> = t.iter().copied().collect();
        (0..presence.len() as u64)
            .map(|i| map.get(&i).copied().unwrap_or(f64::NAN))
            .collect()
    });
    if let Some(d) = &desired {
        let pairs: Vec<(f64, f64)> = presence
            .iter()
            .zip(d)
            .filter(|(_, d)| d.is_finite())
            .map(|(p, d)| (*p, *d))
            .collect();
        let mse =
            pairs.iter().map(|(p, d)| (p - d).powi(2)).sum::<f64>() / pairs.len().max(1) as f64;
        let (ps, ds): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
        let (slope_out, _) = linear_fit(&ps);
        let (slope_des, _) = linear_fit(&ds);
        println!(
            "frames {}  MSE {:.5}  RMSE {:.4}",
            pairs.len(),
            mse,
            mse.sqrt()
        );
        println!(
            "trend: correlation {:.3}, slope similarity {:.3}, linear-fit slope {:.5}/frame vs desired {:.5}/frame",
            correlation(&ps, &ds),
            slope_similarity(&ps, &ds, 2),
            slope_out,
            slope_des
        );
    }
    let labels = match (&truth, &failure) {
        (Some(Truth::Labels(l)), None) => {
            l.check_count(presence.len(), args.input).bad_input()?;
            print_binary_scores(l, &presence, args.threshold);
            Some(l)
        }
        _ => None,
    };
    if let Some(path) = args.plot {
        plot(
            path,
            &model,
            &features,
            &presence,
            PlotTruth {
                desired: desired.as_deref(),
                labels: labels.map(|l| l.labels.as_slice()),
                threshold: args.threshold,
            },
            args.input,
        )
        .failed()?;
        eprintln!("odbot presence: plot written to {}", path.display());
    }
    match failure {
        Some(e) => Err(CliError::Input(e)),
        None => Ok(()),
    }
}

/// What the presence panel draws the estimate against.
struct PlotTruth<'a> {
    desired: Option<&'a [f64]>,
    labels: Option<&'a [bool]>,
    threshold: f64,
}

fn plot(
    path: &Path,
    model: &Model,
    features: &[Features],
    presence: &[f64],
    truth: PlotTruth,
    input: &Path,
) -> anyhow::Result<()> {
    let PlotTruth {
        desired,
        labels,
        threshold,
    } = truth;
    // Raw features span eight orders of magnitude (DCD is scaled by 1e9 in the XM); plot them
    // as the network sees them, after the model's min-max input scaling.
    let no_mask = InputMask::none();
    let scaled: Vec<[f64; 5]> = features
        .iter()
        .map(|f| model.net.scaling.apply(f, &no_mask))
        .collect();
    let mut raw = Panel::new()
        .title("Feature vector (scaled as the network sees it)")
        .x_label("frame")
        .y_label("scaled feature");
    let mut smoothed = Panel::new()
        .title("Smoothed feature vector (9-frame moving average)")
        .x_label("frame")
        .y_label("scaled feature");
    for (k, name) in FEATURE_NAMES.iter().enumerate() {
        let ys: Vec<f64> = scaled.iter().map(|f| f[k]).collect();
        smoothed = smoothed.series(Series::line_y(name, &smooth(&ys, 9)).width(1.5));
        raw = raw.series(Series::line_y(name, &ys));
    }
    let mut pres = Panel::new()
        .title("Obstacle presence")
        .x_label("frame")
        .y_label("presence")
        .y_range(0.0, 1.05)
        .series(Series::line_y("estimated", presence).width(2.0));
    if let Some(d) = desired {
        pres = pres.series(Series::line_y("desired", d).dash(Dash::Dashed));
    }
    if let Some(l) = labels {
        pres = pres.y_range(-0.05, 1.05).series(label_series(l));
    }
    pres =
        pres.series(Series::hline(&format!("threshold {threshold}"), threshold).dash(Dash::Dotted));
    let name = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Figure::new(1000, 1000)
        .title(&format!("odbot presence: {name}"))
        .panel(raw)
        .panel(smoothed)
        .panel(pres)
        .save(path)?;
    Ok(())
}

/// Binary labels drawn as a step line at 0 and 1 (each label held over its frame, clipped to
/// the frame range), so they read against the presence on the same axis. The panel's y range
/// should start a little below 0 so that the 0 level is not hidden by the axis.
pub fn label_series(labels: &[bool]) -> Series {
    let last = labels.len().saturating_sub(1) as f64;
    let points = labels.iter().enumerate().flat_map(|(i, &l)| {
        let y = if l { 1.0 } else { 0.0 };
        let x = i as f64;
        [((x - 0.5).max(0.0), y), ((x + 0.5).min(last), y)]
    });
    Series::line("label (1 = collision)", points).dash(Dash::Dashed)
}
