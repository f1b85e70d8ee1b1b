//! `odbot train [--out FILE] [--seed S] [--report FILE] [--plot FILE] [--zero GROUPS]`:
//! trains and selects the presence network as in thesis chapter 8 and writes the model file.
//!
//! Training set: the synthetic video C (153 frames), as in the thesis. Validation set: the
//! simulator's rendered approach sequences r1, r2, r3 (393 frames; the thesis used a real
//! video, K). The stand-in V (C's construction with other colours and noise) is still
//! available as `odbot synth v`. The test videos D and E are never used here. The shipped default
//! `config/model.json` is exactly `odbot train --out config/model.json` (the default seed),
//! and `.ci/run` checks that it reproduces bit for bit.

use crate::perception::features::FeatureSettings;
use crate::perception::mlp::DescriptorGroup;
use crate::perception::model::StreamSettings;
use crate::perception::model::MAX_SMOOTHING_FRAMES;
use crate::perception::train::{
    model_from, ranks_on_footage, train_candidates, Progress, TrainConfig,
};
use crate::plot::Figure;
use crate::recipe::{self, DataPlan, Recipe, RecipeName};
use anyhow::Context;
use std::path::PathBuf;

/// The seed of the shipped model.
pub const DEFAULT_SEED: u64 = crate::recipe::THESIS_SEED;

/// What `odbot train` was asked for.
#[derive(Clone, Debug)]
pub struct TrainArgs {
    pub out: PathBuf,
    pub seed: u64,
    pub report: Option<PathBuf>,
    pub plot: Option<PathBuf>,
    /// Descriptor groups whose inputs are zeroed (ablation).
    pub zero: Vec<DescriptorGroup>,
    /// Data, feature set, stream rules and network search (with any command-line overrides).
    pub recipe: Recipe,
}

/// The recipe options of `odbot train` as given.
pub struct RecipeArgs<'a> {
    pub recipe: &'a str,
    pub features: Option<&'a str>,
    pub refresh_reference: Option<&'a str>,
    pub smoothing: Option<u32>,
    pub train_sequences: Option<usize>,
    pub validation_sequences: Option<usize>,
    pub restarts: Option<usize>,
    /// Empty: the recipe's.
    pub hidden_sizes: &'a [usize],
    pub max_epochs: Option<usize>,
    /// `--selection-footage`: a directory, or `none`.
    pub selection_footage: Option<&'a std::path::Path>,
}

/// The named recipe with the overrides applied; any bad value is an error naming the option.
pub fn recipe_from_args(a: &RecipeArgs) -> anyhow::Result<Recipe> {
    let name = RecipeName::parse(a.recipe)
        .with_context(|| format!("unknown recipe {:?}: use thesis or robust", a.recipe))?;
    let mut r = Recipe::new(name);
    if let Some(f) = a.features {
        (r.settings.conditioning, r.settings.colour) = FeatureSettings::parse_feature_set(f)
            .with_context(|| {
                format!("--features {f:?}: use senlet2006-table5, optionally with +half, +gain and/or +scd (in that order)")
            })?;
    }
    match a.refresh_reference {
        Some("off") => r.stream.reference_refresh = None,
        Some(s) => r.stream.reference_refresh = Some(super::presence::parse_refresh(s)?),
        None => {}
    }
    if let Some(n) = a.smoothing {
        if !(1..=MAX_SMOOTHING_FRAMES).contains(&n) {
            anyhow::bail!("--smoothing {n}: expected 1 to {MAX_SMOOTHING_FRAMES}");
        }
        r.stream.smoothing_frames = n;
    }
    if let Some(n) = a.restarts {
        if n == 0 {
            anyhow::bail!("--restarts must be at least 1");
        }
        r.restarts = n;
    }
    if !a.hidden_sizes.is_empty() {
        r.hidden_sizes = a.hidden_sizes.to_vec();
    }
    if let Some(n) = a.max_epochs {
        if n == 0 {
            anyhow::bail!("--max-epochs must be at least 1");
        }
        r.max_epochs = n;
    }
    match a.selection_footage {
        Some(p) if p.as_os_str() == "none" => r.selection_footage = None,
        Some(p) => r.selection_footage = Some(p.to_path_buf()),
        None => {}
    }
    if a.train_sequences.is_some() || a.validation_sequences.is_some() {
        let DataPlan::Random {
            train_count,
            validation_count,
            ..
        } = &mut r.data
        else {
            anyhow::bail!("--train-sequences and --validation-sequences are for --recipe robust");
        };
        for (n, slot, what) in [
            (a.train_sequences, train_count, "--train-sequences"),
            (
                a.validation_sequences,
                validation_count,
                "--validation-sequences",
            ),
        ] {
            if let Some(n) = n {
                if n == 0 {
                    anyhow::bail!("{what} must be at least 1");
                }
                *slot = n;
            }
        }
    }
    Ok(r)
}

/// The selection footage is the one input training reads from disk: a missing or unlabelled
/// one is bad input (exit 2), found before any training. The rest reads the embedded videos, so
/// every failure after it is one at run time (exit 1): features that cannot be computed, an
/// output that cannot be written.
pub fn run(args: &TrainArgs) -> Result<(), super::CliError> {
    use super::Classify;
    let footage = selection_footage(&args.recipe).bad_input()?;
    train(args, footage).failed()
}

/// The recipe's selection footage, described with its features; `None` when it has none or
/// its stream rules are not the thesis' (the footage is scored frame by frame with the first
/// frame as reference: only those rules give the presences the robot would see there).
fn selection_footage(r: &Recipe) -> anyhow::Result<Option<recipe::Footage>> {
    let Some(dir) = &r.selection_footage else {
        return Ok(None);
    };
    if r.stream != StreamSettings::THESIS {
        eprintln!(
            "odbot train: selection footage {} not used: it needs the thesis' stream rules (no refresh, no smoothing); step 3 ranks on slope similarity",
            dir.display()
        );
        return Ok(None);
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let f = recipe::footage(dir, r.settings, threads)?;
    eprintln!(
        "odbot train: selection footage {}: {} frames; the selection's last step ranks on F1 at {} there",
        f.name,
        f.data.len(),
        crate::eval::metrics::DEFAULT_THRESHOLD
    );
    Ok(Some(f))
}

fn train(args: &TrainArgs, footage: Option<recipe::Footage>) -> anyhow::Result<()> {
    let (out, seed) = (args.out.as_path(), args.seed);
    let (report, plot, zero) = (args.report.as_deref(), args.plot.as_deref(), &args.zero);
    // The output's directory first: a path that cannot be written fails now, not after the
    // minutes of training.
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let r = &args.recipe;
    let settings = r.settings;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    eprintln!(
        "odbot train: recipe {}, feature set {}: computing the features of the training and validation sets on {threads} threads ...",
        r.name.name(),
        settings.feature_set_name()
    );
    let t0 = std::time::Instant::now();
    let progress = |done: usize, total: usize, what: &str| {
        eprintln!("  [{done:>3}/{total}] described {what}");
    };
    let data = recipe::data(r, threads, &progress)?;
    eprintln!(
        "odbot train: {} training frames, {} validation frames ({:.1} s); training {} hidden sizes x {} restarts",
        data.train.len(),
        data.validation.len(),
        t0.elapsed().as_secs_f64(),
        r.hidden_sizes.len(),
        r.restarts
    );
    let mut config = TrainConfig::thesis(
        seed,
        recipe::descriptor_settings(settings, &data.train_name, &data.validation_name, r.name),
    );
    config.zeroed_groups = zero.to_vec();
    config.stream = r.stream;
    config.hidden_sizes = r.hidden_sizes.clone();
    config.restarts = r.restarts;
    config.max_epochs = r.max_epochs;
    config.threads = threads;
    let threshold = crate::eval::metrics::DEFAULT_THRESHOLD;
    let t1 = std::time::Instant::now();
    let mut trained = train_candidates(&data.train, &data.validation, &config, |p: &Progress| {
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
    if let Some(f) = &footage {
        f.score(&mut trained, threshold);
    }
    let (mut model, rep) = model_from(trained, &data.train, &data.validation, &config)?;
    if let Some(f) = &footage {
        let chosen = &rep.candidates[rep.selected];
        if let Some(f1) = chosen
            .footage_f1
            .filter(|_| ranks_on_footage(&rep.candidates))
        {
            model.provenance.selection_footage = Some(f.provenance(threshold, f1));
            eprintln!("odbot train: F1 at {threshold} on {}: {f1:.3}", f.name);
        }
    }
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
        // The report's response and panel, so both figures of a network's response agree.
        use crate::report::training::{response, response_panel as panel};
        let train_out = response(&model.net, &data.train);
        let val_out = response(&model.net, &data.validation);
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
