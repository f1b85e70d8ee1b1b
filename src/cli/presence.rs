//! `odbot presence INPUT [--model PATH] [--csv FILE] [--plot FILE] [--truth CSV]
//! [--zero color,texture,edge]`: the per-frame features and obstacle presence of a recorded
//! video (first frame = reference), as CSV (to `--csv FILE`, or to stdout), with the MSE
//! against a truth CSV and a plot like the thesis' figures 52-54.
//!
//! A corrupt or truncated frame stops the run: the rows of the frames before it are written,
//! the message names the frame, and the exit status is 2.

use super::{Classify, CliError};
use crate::perception::features::{smooth, Features, FEATURE_NAMES};
use crate::perception::mlp::InputMask;
use crate::perception::model::Model;
use crate::perception::pipeline::{Perception, RefreshPolicy};
use crate::perception::train::slope_similarity;
use crate::plot::{Dash, Figure, Panel, Series};
use anyhow::Context;
use std::io::Write;
use std::path::Path;

/// Loads `--model PATH` or the built-in default ([`Model::builtin`]).
pub fn load_model(path: Option<&Path>) -> anyhow::Result<Model> {
    match path {
        Some(p) => {
            Model::load(p, None).with_context(|| format!("{}: cannot load model", p.display()))
        }
        None => Model::builtin().context("built-in default model"),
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

/// Least-squares line through (i, y_i): (slope per frame, intercept).
pub fn linear_fit(ys: &[f64]) -> (f64, f64) {
    let n = ys.len() as f64;
    if ys.len() < 2 {
        return (0.0, ys.first().copied().unwrap_or(0.0));
    }
    let mx = (n - 1.0) / 2.0;
    let my = ys.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, y) in ys.iter().enumerate() {
        sxy += (i as f64 - mx) * (y - my);
        sxx += (i as f64 - mx).powi(2);
    }
    let slope = sxy / sxx;
    (slope, my - slope * mx)
}

/// Pearson correlation of two equally long series (0 if either is constant).
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 2 {
        return 0.0;
    }
    let ma = a[..n].iter().sum::<f64>() / n as f64;
    let mb = b[..n].iter().sum::<f64>() / n as f64;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for i in 0..n {
        sab += (a[i] - ma) * (b[i] - mb);
        saa += (a[i] - ma).powi(2);
        sbb += (b[i] - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

pub struct PresenceArgs<'a> {
    pub input: &'a Path,
    pub model: Option<&'a Path>,
    pub csv: Option<&'a Path>,
    pub plot: Option<&'a Path>,
    pub truth: Option<&'a Path>,
    pub zero: Option<InputMask>,
    /// Refresh the reference from frames believed obstacle-free (off by default).
    pub refresh: Option<RefreshPolicy>,
    /// DCD path of the features (`--dcd-path`); `None` = the one the model records.
    pub dcd_path: Option<crate::vision::dcd::fast::DcdPath>,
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
    let truth = args.truth.map(read_truth).transpose().bad_input()?;
    let mut perception =
        Perception::with_dcd_path(&model, args.zero, args.refresh, args.dcd_path).bad_input()?;
    let source = crate::video::open(args.input).bad_input()?;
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
    for frame in source {
        let frame = match frame {
            Ok(f) => f,
            Err(e) => {
                failure = Some(anyhow::Error::from(e));
                break;
            }
        };
        match perception.process(&frame.image) {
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
    let desired: Option<Vec<f64>> = truth.as_ref().map(|t| {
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
    if let Some(path) = args.plot {
        plot(
            path,
            &model,
            &features,
            &presence,
            desired.as_deref(),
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

fn plot(
    path: &Path,
    model: &Model,
    features: &[Features],
    presence: &[f64],
    desired: Option<&[f64]>,
    input: &Path,
) -> anyhow::Result<()> {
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
    pres = pres.series(Series::hline("threshold 0.55", 0.55).dash(Dash::Dotted));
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
