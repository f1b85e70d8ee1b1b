//! `odbot train [--out FILE] [--seed S] [--report FILE] [--plot FILE] [--zero GROUPS]`:
//! trains and selects the presence network as in thesis chapter 8 and writes the model file.
//!
//! Training set: the synthetic video C (153 frames), as in the thesis. Validation set: the
//! simulator's rendered approach sequences r1, r2, r3 (393 frames; the thesis used a real
//! video, K). The stand-in V (C's construction with other colours and noise) is still
//! available as `odbot synth v`. The test videos D and E are never used here. The shipped default
//! `config/model.json` is exactly `odbot train --out config/model.json` (the default seed),
//! and `.ci/run` checks that it reproduces bit for bit.

use crate::perception::dataset;
use crate::perception::features::{FeatureSettings, FEATURE_SET};
use crate::perception::mlp::{DescriptorGroup, PresenceEstimator};
use crate::perception::model::DescriptorSettings;
use crate::perception::train::{train_and_select, Dataset, Progress, TrainConfig};
use crate::plot::{Dash, Figure, Panel, Series};
use crate::synth::{self, SynthKind};
use crate::vision::dcd::fast::DcdPath;
use anyhow::Context;
use std::collections::BTreeMap;
use std::path::Path;

/// The seed of the shipped model.
pub const DEFAULT_SEED: u64 = 2006;

/// The training and validation sets and their names.
pub struct TrainingData {
    pub train: Dataset,
    pub train_name: String,
    pub validation: Dataset,
    pub validation_name: String,
}

/// Builds the datasets with the default feature settings: training on video C, validation
/// on the three rendered approach sequences (each with its own first frame as reference).
pub fn default_data(settings: FeatureSettings) -> anyhow::Result<TrainingData> {
    let train = synth::dataset(SynthKind::C, settings).context("features of video C")?;
    let parts = (1..=3)
        .map(|i| {
            synth::dataset(SynthKind::Rendered(i), settings)
                .with_context(|| format!("features of sequence r{i}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(TrainingData {
        train,
        train_name: "synthetic video C".into(),
        validation: dataset::concat(&parts),
        validation_name: "rendered approach sequences r1, r2, r3".into(),
    })
}

fn descriptor_settings(settings: FeatureSettings, data: &TrainingData) -> DescriptorSettings {
    let mut extra = BTreeMap::new();
    extra.insert("training_set".to_string(), data.train_name.clone());
    extra.insert("validation_set".to_string(), data.validation_name.clone());
    // Only a non-default path is written, so models trained on the exact path (the shipped
    // config/model.json among them) stay byte for byte what they were.
    if settings.dcd_path != DcdPath::Exact {
        extra.insert("dcd_path".to_string(), settings.dcd_path.name().to_string());
    }
    DescriptorSettings {
        feature_set: FEATURE_SET.to_string(),
        htd_mode: settings.htd_mode_name().to_string(),
        dcd_variant: settings.dcd_variant_name().to_string(),
        zeroed_groups: Vec::new(),
        extra,
    }
}

/// Training reads only the embedded videos, so every failure here is one at run time (exit 1):
/// features that cannot be computed, an output that cannot be written.
pub fn run(
    out: &Path,
    seed: u64,
    report: Option<&Path>,
    plot: Option<&Path>,
    zero: &[DescriptorGroup],
) -> Result<(), super::CliError> {
    use super::Classify;
    train(out, seed, report, plot, zero).failed()
}

fn train(
    out: &Path,
    seed: u64,
    report: Option<&Path>,
    plot: Option<&Path>,
    zero: &[DescriptorGroup],
) -> anyhow::Result<()> {
    // The output's directory first: a path that cannot be written fails now, not after the
    // minutes of training.
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let settings = FeatureSettings::default();
    eprintln!("odbot train: computing features of the training and validation videos ...");
    let t0 = std::time::Instant::now();
    let data = default_data(settings)?;
    eprintln!(
        "odbot train: {} training frames, {} validation frames ({:.1} s); training 4 hidden sizes x 16 restarts",
        data.train.len(),
        data.validation.len(),
        t0.elapsed().as_secs_f64()
    );
    let mut config = TrainConfig::thesis(seed, descriptor_settings(settings, &data));
    config.zeroed_groups = zero.to_vec();
    let t1 = std::time::Instant::now();
    let (model, rep) = train_and_select(&data.train, &data.validation, &config, |p: &Progress| {
        eprintln!(
            "  [{:>2}/{}] hidden {} restart {:>2}: {:>4} epochs, training MSE {:.2e} ({:?})",
            p.network_index + 1,
            p.network_count,
            p.hidden_neurons,
            p.restart,
            p.epochs,
            p.train_mse,
            p.stop
        );
    })?;
    let pv = &model.provenance;
    eprintln!(
        "odbot train: selected hidden {} restart {}: training MSE {:.2e}, validation MSE {:.2e}, slope similarity {:.3} ({:.1} s)",
        pv.selected_hidden_neurons,
        pv.selected_restart,
        pv.train_mse,
        pv.validation_mse,
        pv.slope_similarity,
        t1.elapsed().as_secs_f64()
    );
    model.save(out)?;
    eprintln!("odbot train: model written to {}", out.display());
    if let Some(path) = report {
        std::fs::write(path, serde_json::to_string_pretty(&rep)?)
            .with_context(|| format!("{}: cannot write", path.display()))?;
    }
    if let Some(path) = plot {
        let mut est = PresenceEstimator::new(model.net.clone());
        let response = |d: &Dataset, est: &mut PresenceEstimator| -> Vec<f64> {
            d.inputs.iter().map(|x| est.presence(x)).collect()
        };
        let train_out = response(&data.train, &mut est);
        let val_out = response(&data.validation, &mut est);
        let panel = |title: &str, out: &[f64], desired: &[f64]| {
            Panel::new()
                .title(title)
                .x_label("frame")
                .y_label("presence")
                .y_range(0.0, 1.05)
                .series(Series::line_y("network", out).width(2.0))
                .series(Series::line_y("desired", desired).dash(Dash::Dashed))
        };
        Figure::new(900, 700)
            .title(&format!(
                "Selected network: 5-{h}-{h}-1, seed {seed}",
                h = pv.selected_hidden_neurons
            ))
            .panel(panel(
                "Training set (video C)",
                &train_out,
                &data.train.targets,
            ))
            .panel(panel(
                "Validation set (rendered approach sequences r1, r2, r3)",
                &val_out,
                &data.validation.targets,
            ))
            .save(path)?;
        eprintln!("odbot train: plot written to {}", path.display());
    }
    Ok(())
}
