//! The thesis model next to the robust default where both apply: presence on the videos (the
//! robust model reads them through its own feature set, half resolution and gain-normalised)
//! and Table 6 under the thesis' policy. The robust model is not part of the thesis; it is the
//! robot's default (docs/robust-model.md), so this section shows what that departure costs or
//! buys on the thesis' own experiments.

use super::data::{VideoSets, VIDEOS};
use super::doc::{num, opt, Doc};
use super::presence::{presence_on, two_networks_figure, VideoPresence};
use super::table6::Table6;
use super::trend::Trend;
use super::ReportError;
use crate::perception::features::FeatureSettings;
use crate::perception::model::Model;
use crate::perception::pipeline::model_dcd_path;
use std::path::Path;

/// The feature settings a model's features are computed with (as the perception stage reads
/// them from the model file).
pub fn settings_of(model: &Model) -> Result<FeatureSettings, ReportError> {
    let d = &model.descriptors;
    let bad = || ReportError::Missing(format!("feature settings of model {:?}", d.feature_set));
    let (conditioning, colour) =
        FeatureSettings::parse_feature_set(&d.feature_set).ok_or_else(bad)?;
    let base = FeatureSettings::from_names(&d.htd_mode, &d.dcd_variant).ok_or_else(bad)?;
    Ok(FeatureSettings {
        conditioning,
        colour,
        dcd_path: model_dcd_path(model)?,
        ..base
    })
}

/// Both models' presence on the videos.
pub struct Comparison {
    pub thesis: (Vec<VideoPresence>, Trend),
    pub robust: (Vec<VideoPresence>, Trend),
}

/// Runs both models over the videos, each on the features of its own feature set.
pub fn run(
    thesis: &Model,
    robust: &Model,
    thesis_sets: &VideoSets,
    robust_sets: &VideoSets,
) -> Comparison {
    Comparison {
        thesis: presence_on(&thesis.net, thesis_sets),
        robust: presence_on(&robust.net, robust_sets),
    }
}

/// Writes the comparison section.
pub fn write(doc: &mut Doc, dir: &Path, c: &Comparison, t6: &Table6) -> Result<(), ReportError> {
    doc.h2("The thesis model and the robust default side by side");
    doc.p(
        "`thesis` is `config/model.json` (the thesis reproduction), `robust` the robot's \
         default `config/model-robust.json` (trained on randomised scenes, docs/robust-model.md). \
         Neither number is the thesis'; the thesis column of the other sections applies to \
         `thesis`.",
    );
    let mut rows = Vec::new();
    let both = c.thesis.0.iter().zip(&c.robust.0);
    for (v, (a, b)) in VIDEOS.iter().zip(both) {
        rows.push(row(
            &format!("{} ({})", v.label, v.role.name()),
            &a.trend,
            &b.trend,
        ));
    }
    rows.push(row("r1-r3 pooled", &c.thesis.1, &c.robust.1));
    doc.table(
        &[
            "video",
            "MSE thesis",
            "MSE robust",
            "correlation thesis",
            "correlation robust",
            "slope sim. thesis",
            "slope sim. robust",
        ],
        rows,
    );
    let mut rows = Vec::new();
    for name in ["vision", "vision_robust"] {
        if let Some(r) = t6.run_named(name) {
            rows.push(vec![
                if name == "vision" { "thesis" } else { "robust" }.to_string(),
                if r.result.reached { "yes" } else { "no" }.to_string(),
                if r.result.collided { "yes" } else { "no" }.to_string(),
                r.turns.len().to_string(),
                num(r.result.min_clearance_m, 2),
                opt(t6.first_error_m(name), 2),
                opt(t6.turning_point_discrepancy_m(name), 2),
            ]);
        }
    }
    doc.table(
        &[
            "Table 6, model",
            "reached",
            "collided",
            "turning points",
            "min clearance (m)",
            "first prediction error (m)",
            "turning point vs ideal (m)",
        ],
        rows,
    );
    two_networks_figure(
        "Thesis and robust models: presence",
        ("thesis", &c.thesis.0),
        ("robust", &c.robust.0),
    )
    .save(dir.join("models_compare.svg"))?;
    doc.figure(
        "models_compare.svg",
        "The thesis and the robust model on video E and r1",
    );
    Ok(())
}

fn row(name: &str, a: &Trend, b: &Trend) -> Vec<String> {
    vec![
        name.to_string(),
        num(a.mse, 5),
        num(b.mse, 5),
        num(a.correlation, 3),
        num(b.correlation, 3),
        num(a.slope_similarity, 3),
        num(b.slope_similarity, 3),
    ]
}
