//! Presence on the videos (thesis chapter 10, figures 52-67): for the training video C, the
//! validation sequences r1-r3 and the test videos D and E, the feature vector (scaled as the
//! network sees it), the smoothed feature vector (5-frame moving average), the presence
//! against the desired presence with the least-squares line of each (figure 67 fits one to
//! video E), and the measures of [`super::trend`].

use super::data::{VideoSets, VIDEOS};
use super::doc::{num, Doc};
use super::trend::{trend, Trend};
use super::ReportError;
use crate::perception::features::{smooth, FEATURE_NAMES};
use crate::perception::mlp::{InputMask, PresenceNet};
use crate::perception::train::Dataset;
use crate::plot::{Color, Dash, Figure, LegendPos, Panel, Series};
use std::path::Path;

/// Frames of the moving average of the "smoothed feature vector" figures.
pub const FEATURE_SMOOTHING_FRAMES: usize = 5;

/// One video's presence and measures.
pub struct VideoPresence {
    pub presence: Vec<f64>,
    pub desired: Vec<f64>,
    pub trend: Trend,
}

/// The presence of `net` on every video of `sets`, in [`crate::report::data::VIDEOS`] order,
/// plus the pooled validation set's measures.
pub fn presence_on(net: &PresenceNet, sets: &VideoSets) -> (Vec<VideoPresence>, Trend) {
    let per: Vec<VideoPresence> = sets
        .sets
        .iter()
        .map(|d| {
            let presence = super::training::response(net, d);
            VideoPresence {
                trend: trend(&presence, &d.targets),
                presence,
                desired: d.targets.clone(),
            }
        })
        .collect();
    let validation = sets.validation();
    let pooled = trend(
        &super::training::response(net, &validation),
        &validation.targets,
    );
    (per, pooled)
}

/// The features of `d` scaled and masked as `net` reads them.
fn scaled_features(net: &PresenceNet, d: &Dataset) -> Vec<[f64; 5]> {
    let mask = InputMask::none();
    d.inputs
        .iter()
        .map(|x| net.scaling.apply(x, &mask))
        .collect()
}

/// Writes the section: a table of the measures and one figure per video.
pub fn write(
    doc: &mut Doc,
    dir: &Path,
    net: &PresenceNet,
    sets: &VideoSets,
) -> Result<(Vec<VideoPresence>, Trend), ReportError> {
    let (per, pooled) = presence_on(net, sets);
    doc.h2("Presence on the videos (thesis chapter 10)");
    doc.p(
        "The selected network on each video, first frame = reference. The thesis prints no \
         MSE for these videos, only the figures named in the last column; its findings: C and \
         D very close to the desired output, E (no hatching) lower but catching the growing \
         trend (figure 67).",
    );
    let mut rows = Vec::new();
    for ((v, p), d) in VIDEOS.iter().zip(&per).zip(&sets.sets) {
        rows.push(trend_row(
            &format!("{} ({})", v.label, v.role.name()),
            d.len(),
            &p.trend,
            v.thesis_figures,
        ));
    }
    rows.push(trend_row(
        "r1-r3 pooled (validation)",
        sets.validation().len(),
        &pooled,
        "figure 58 (video K)",
    ));
    doc.table(&trend_headers("video"), rows);
    for ((v, p), d) in VIDEOS.iter().zip(&per).zip(&sets.sets) {
        // Video E, the test the thesis discusses most, as PNG (the README shows it); the
        // others as SVG.
        let ext = if v.label == "E" { "png" } else { "svg" };
        let file = format!("presence_{}.{ext}", v.label.to_ascii_lowercase());
        video_figure(v.label, net, d, p).save(dir.join(&file))?;
        doc.figure(
            &file,
            format!(
                "Video {}: feature vector, smoothed feature vector, presence vs desired with linear fits (thesis {})",
                v.label, v.thesis_figures
            ),
        );
    }
    Ok((per, pooled))
}

/// The columns of a measures table whose rows [`trend_row`] writes, the first named `first`.
pub fn trend_headers(first: &str) -> [&str; 9] {
    [
        first,
        "frames",
        "MSE",
        "correlation",
        "slope similarity",
        "fitted slope / frame",
        "desired slope / frame",
        "slope ratio",
        "thesis",
    ]
}

/// One row of a measures table ([`trend_headers`] are its columns).
pub fn trend_row(name: &str, frames: usize, t: &Trend, thesis: &str) -> Vec<String> {
    vec![
        name.to_string(),
        frames.to_string(),
        num(t.mse, 5),
        num(t.correlation, 3),
        num(t.slope_similarity, 3),
        num(t.fit_slope, 5),
        num(t.desired_slope, 5),
        num(t.slope_ratio(), 2),
        thesis.to_string(),
    ]
}

/// Two networks' presence against the desired one on videos E and r1, a panel each: the
/// figure of the SCD study and of the thesis-vs-robust comparison.
pub fn two_networks_figure(
    title: &str,
    (a_name, a): (&str, &[VideoPresence]),
    (b_name, b): (&str, &[VideoPresence]),
) -> Figure {
    let mut fig = Figure::new(1000, 700).title(title);
    for label in ["E", "r1"] {
        let Some(vi) = VIDEOS.iter().position(|v| v.label == label) else {
            continue;
        };
        let (Some(pa), Some(pb)) = (a.get(vi), b.get(vi)) else {
            continue;
        };
        fig.push(
            Panel::new()
                .title(&format!("Video {label}"))
                .x_label("frame")
                .y_label("presence")
                .y_range(0.0, 1.05)
                .legend(LegendPos::OutsideRight)
                .series(Series::line_y(a_name, &pa.presence).width(2.0))
                .series(
                    Series::line_y(b_name, &pb.presence)
                        .width(2.0)
                        .color(Color::palette(2)),
                )
                .series(
                    Series::line_y("desired", &pa.desired)
                        .dash(Dash::Dashed)
                        .color(Color::palette(1)),
                ),
        );
    }
    fig
}

fn video_figure(label: &str, net: &PresenceNet, d: &Dataset, p: &VideoPresence) -> Figure {
    let scaled = scaled_features(net, d);
    let mut raw = Panel::new()
        .title("Feature vector (scaled as the network sees it)")
        .x_label("frame")
        .y_label("scaled feature")
        .legend(LegendPos::OutsideRight);
    let mut smoothed = Panel::new()
        .title(&format!(
            "Smoothed feature vector ({FEATURE_SMOOTHING_FRAMES}-frame moving average)"
        ))
        .x_label("frame")
        .y_label("scaled feature")
        .legend(LegendPos::OutsideRight);
    for (k, name) in FEATURE_NAMES.iter().enumerate() {
        let ys: Vec<f64> = scaled.iter().map(|x| x[k]).collect();
        raw = raw.series(Series::line_y(name, &ys).color(Color::palette(k)));
        smoothed = smoothed.series(
            Series::line_y(name, &smooth(&ys, FEATURE_SMOOTHING_FRAMES)).color(Color::palette(k)),
        );
    }
    let t = &p.trend;
    let n = d.len();
    let line =
        |slope: f64, intercept: f64| (0..n).map(move |i| (i as f64, intercept + slope * i as f64));
    let pres = Panel::new()
        .title(&format!(
            "Presence: MSE {}, correlation {}, slope similarity {}",
            num(t.mse, 5),
            num(t.correlation, 3),
            num(t.slope_similarity, 3)
        ))
        .x_label("frame")
        .y_label("presence")
        .y_range(0.0, 1.05)
        .legend(LegendPos::OutsideRight)
        .series(
            Series::line_y("network", &p.presence)
                .width(2.0)
                .color(Color::palette(0)),
        )
        .series(
            Series::line_y("desired", &d.targets)
                .dash(Dash::Dashed)
                .color(Color::palette(1)),
        )
        .series(
            Series::line("fit (network)", line(t.fit_slope, t.fit_intercept))
                .dash(Dash::Dotted)
                .color(Color::palette(0)),
        )
        .series(
            Series::line("fit (desired)", line(t.desired_slope, t.desired_intercept))
                .dash(Dash::Dotted)
                .color(Color::palette(1)),
        );
    Figure::new(1000, 900)
        .title(&format!("Video {label}"))
        .panel(raw)
        .panel(smoothed)
        .panel(pres)
}
