//! `odbot report`: the thesis' experiments run on the embedded data and written as one page
//! (`report.md` and `index.html`, figures as SVG and PNG files beside them) with each number
//! next to the thesis' own number or figure. The experiments, one module each:
//!
//! - [`training`]: the 64 networks of chapter 8, the best per hidden size (8.1.6), the
//!   selected one;
//! - [`presence`]: presence on C, r1-r3, D and E (chapter 10), with [`trend`]'s measures;
//! - [`ablation`]: every combination of zeroed descriptor groups (10.3.6, 10.3.8) and the SCD
//!   colour variant as a trained network (5.4.1.6, future work 1);
//! - [`table6`]: the obstacle avoidance scenario, predicted obstacle positions from presence
//!   and their error against the true obstacle (7.1.4, 9.4-9.5);
//! - [`compare`]: the thesis model and the robust default side by side.
//!
//! [`data`] computes the videos' features (one video per thread), [`doc`] writes the page.
//! Deterministic: every number depends only on the seed and `quick` (the page carries no
//! timings). The command line (`cli::report`) prints progress and the wall time.

pub mod ablation;
pub mod compare;
pub mod data;
pub mod doc;
pub mod presence;
pub mod table6;
pub mod training;
pub mod trend;

use crate::perception::features::{ColourDescriptor, FeatureSettings};
use crate::perception::model::{builtin_by_name, Model};
use doc::{num, opt, Doc};
use std::path::{Path, PathBuf};

/// The master seed of the shipped thesis model (`odbot train`'s default).
pub const DEFAULT_SEED: u64 = crate::recipe::THESIS_SEED;

/// A progress line for the terminal.
pub type Progress<'a> = &'a (dyn Fn(&str) + Sync);

/// What the report is asked for.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    pub out_dir: PathBuf,
    /// A test-sized run: every third frame of each video, and 2 restarts per hidden size of at
    /// most 1500 epochs instead of 16 of 5000 for both trained variants; Table 6 as in the
    /// full run.
    pub quick: bool,
    /// Master seed of the training runs (the shipped model's is 2006).
    pub seed: u64,
    /// Threads for independent work (videos, networks, simulation runs).
    pub threads: usize,
}

/// Why the report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("features of {what}: {source}")]
    Features {
        what: String,
        #[source]
        source: crate::perception::features::FeatureError,
    },
    #[error("training: {0}")]
    Train(#[from] crate::perception::train::TrainError),
    #[error("built-in model: {0}")]
    Model(#[from] crate::perception::model::ModelError),
    #[error("perception: {0}")]
    Perception(#[from] crate::perception::pipeline::PerceptionError),
    #[error("Table 6 scenario: {0}")]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error("figure: {0}")]
    Plot(#[from] crate::plot::PlotError),
    #[error("camera frame: {0}")]
    Image(#[from] crate::vision::ImageError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Worker(#[from] crate::par::WorkerPanicked),
    #[error("{0} was not computed")]
    Missing(String),
}

/// The files written and the headline numbers, for the terminal.
pub struct Summary {
    pub files: Vec<PathBuf>,
    pub headline: Vec<String>,
}

fn builtin(name: &str) -> Result<Model, ReportError> {
    builtin_by_name(name)
        .ok_or_else(|| ReportError::Missing(format!("built-in model {name}")))?
        .map_err(ReportError::from)
}

fn write_file(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::write(path, text).map_err(|source| ReportError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Runs every experiment and writes the page into `opts.out_dir` (created if needed).
pub fn run(opts: &ReportOptions, progress: Progress) -> Result<Summary, ReportError> {
    let dir = opts.out_dir.as_path();
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let threads = opts.threads.max(1);
    let stages = 6;
    let stage = |k: usize, what: &str| {
        progress(&format!("[{k}/{stages}] {what}"));
        tracing::info!(stage = k, "report: {what}");
    };

    stage(
        1,
        "features of the videos C, r1-r3, D, E (DCD, SCD colour, the robust model's)",
    );
    let thesis_model = builtin("thesis")?;
    let robust_model = builtin("robust")?;
    let described = |v: &str| progress(&format!("  described video {v}"));
    let scd_settings = FeatureSettings {
        colour: ColourDescriptor::Scd,
        ..FeatureSettings::default()
    };
    // Quick: every third frame of each video (a third of the rendering and descriptor work,
    // most of a quick run's time).
    let stride = if opts.quick { 3 } else { 1 };
    let settings = [
        FeatureSettings::default(),
        scd_settings,
        compare::settings_of(&robust_model)?,
    ];
    let mut sets = data::VideoSets::compute(&settings, stride, threads, &described)?.into_iter();
    let (Some(dcd_sets), Some(scd_sets), Some(robust_sets)) =
        (sets.next(), sets.next(), sets.next())
    else {
        return Err(ReportError::Missing("the videos' features".into()));
    };

    stage(2, "training the thesis recipe's networks (chapter 8)");
    let config = training::config(dcd_sets.settings, opts.seed, opts.quick, threads);
    let study = training::train(&dcd_sets, &config, "DCD", progress)?;

    stage(3, "training the SCD colour variant (section 5.4.1.6)");
    let scd_config = training::config(scd_settings, opts.seed, opts.quick, threads);
    let scd_study = training::train(&scd_sets, &scd_config, "SCD", progress)?;

    stage(
        4,
        "presence, ablation and both built-in models on the videos",
    );
    let net = &study.model.net;
    let combos = ablation::run(net, &dcd_sets);
    let comparison = compare::run(&thesis_model, &robust_model, &dcd_sets, &robust_sets);

    stage(5, "Table 6 in the simulator (sections 9.4-9.5)");
    let t6 = table6::run(&thesis_model, &robust_model, threads, dir, progress)?;

    stage(6, "writing the figures and the page");
    let mut page = Doc::new("odbot report: the thesis' experiments");
    page.p(format!(
        "Generated by `odbot report{}{}` (seed {}). Senlet (2006), *Vision Based Obstacle \
         Detection and Avoidance Using Low Level Image Features*; every number is this run's, \
         next to the thesis' number or figure. Reasoning and departures: docs/report.md.",
        if opts.quick { " --quick" } else { "" },
        if opts.seed != DEFAULT_SEED {
            format!(" --seed {}", opts.seed)
        } else {
            String::new()
        },
        opts.seed
    ));
    // The headline table first, filled from the sections' results.
    let mut body = Doc::new("");
    study.write(&mut body, dir, &dcd_sets, opts.quick)?;
    let (per_video, pooled) = presence::write(&mut body, dir, net, &dcd_sets)?;
    ablation::write(&mut body, dir, &combos)?;
    let scd = ablation::ScdStudy {
        dcd_presence: presence::presence_on(&study.model.net, &dcd_sets),
        scd_presence: presence::presence_on(&scd_study.model.net, &scd_sets),
        dcd: study,
        scd: scd_study,
    };
    ablation::write_scd(&mut body, dir, &scd)?;
    table6::write(&mut body, dir, &t6)?;
    compare::write(&mut body, dir, &comparison, &t6)?;

    let video = |label: &str| {
        data::VIDEOS
            .iter()
            .position(|v| v.label == label)
            .map(|i| &per_video[i].trend)
    };
    let full = combos.first().map(|c| c.validation.mse);
    let edge_colour = combos
        .iter()
        .find(|c| c.zeroed == [crate::perception::mlp::DescriptorGroup::Texture])
        .map(|c| c.validation.mse);
    let edge_only = combos
        .iter()
        .find(|c| {
            c.zeroed
                == [
                    crate::perception::mlp::DescriptorGroup::Color,
                    crate::perception::mlp::DescriptorGroup::Texture,
                ]
        })
        .map(|c| c.validation.mse);
    let headline = vec![
        vec![
            "Table 6: error of the predicted obstacle position at the first turn (vision)".into(),
            format!("{} m", opt(t6.first_error_m("vision"), 2)),
            "0.30 m (section 9.5, figure 50)".into(),
        ],
        vec![
            "Table 6: avoidance distance 1.5/p, vision vs ideal, first turn".into(),
            format!("{} m", opt(t6.distance_discrepancy_m("vision"), 2)),
            "0.30 m (section 9.5, figure 50)".into(),
        ],
        vec![
            "Table 6: turning points, vision vs ideal".into(),
            format!("{} m", opt(t6.turning_point_discrepancy_m("vision"), 2)),
            "0.30 m (section 9.5)".into(),
        ],
        vec![
            "MSE on video C (training)".into(),
            opt(video("C").map(|t| t.mse), 5),
            "\"very close\" (figure 54)".into(),
        ],
        vec![
            "MSE on r1-r3 pooled (validation)".into(),
            num(pooled.mse, 5),
            "\"very close\" on K (figure 58)".into(),
        ],
        vec![
            "MSE on video D (test)".into(),
            opt(video("D").map(|t| t.mse), 5),
            "\"very close\" (figure 62)".into(),
        ],
        vec![
            "MSE on video E (test); fitted slope / desired".into(),
            format!(
                "{}; {}",
                opt(video("E").map(|t| t.mse), 5),
                opt(video("E").map(|t| t.slope_ratio()), 2)
            ),
            "lower, catches the trend (figures 66, 67)".into(),
        ],
        vec![
            "Ablation, r1-r3 MSE: all / edge + colour / edge only".into(),
            format!(
                "{} / {} / {}",
                opt(full, 4),
                opt(edge_colour, 4),
                opt(edge_only, 4)
            ),
            "texture adds little (figures 91, 106)".into(),
        ],
        vec![
            "SCD instead of DCD, r1-r3 MSE (DCD network / SCD network)".into(),
            format!(
                "{} / {}",
                num(scd.dcd_presence.1.mse, 4),
                num(scd.scd_presence.1.mse, 4)
            ),
            "future work (item 1)".into(),
        ],
    ];
    page.h2("Thesis vs odbot");
    page.table(&["measure", "odbot", "thesis"], headline.clone());
    page.blocks.extend(body.blocks);
    page.h2("Method");
    page.p(
        "Training data: video C; validation: r1-r3 rendered by the simulator (the thesis' K is \
         a real video that is not available); tests: D and E. The thesis' real videos N, U, V \
         are not available either, so the ablation runs on these. Details: docs/report.md.",
    );

    let md = dir.join("report.md");
    let html = dir.join("index.html");
    write_file(&md, &page.to_markdown())?;
    write_file(&html, &page.to_html())?;
    let mut files = vec![md, html];
    files.extend(page.figure_files().into_iter().map(|f| dir.join(f)));
    Ok(Summary {
        files,
        headline: headline
            .iter()
            .map(|r| format!("{}: {} (thesis {})", r[0], r[1], r[2]))
            .collect(),
    })
}
