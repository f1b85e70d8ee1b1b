//! The training recipes of the built-in models (`odbot train --recipe NAME`): which frames a
//! network is trained and selected on, with which feature set, which stream rules and which
//! search over networks. Two recipes:
//!
//! - **thesis**: the thesis' chapter 8 as `config/model.json` was made: Table 5 on the raw
//!   frame, trained on the synthetic video C, selected on the rendered approaches r1-r3, 4
//!   hidden sizes x 16 restarts, first frame = reference. Bit for bit reproducible.
//! - **robust**: the same network, features and selection rule, with the departures the
//!   measurements chose (docs/robust-model.md): the frame described at half resolution and
//!   with its gain normalised (feature set `senlet2006-table5+half+gain`), trained on 120
//!   randomised sequences of `odbot synth random` (seed [`ROBUST_TRAIN_SEED`], every second
//!   frame) plus video C, selected on 60 others (seed [`ROBUST_VALIDATION_SEED`]), 4 hidden
//!   sizes x 6 restarts of up to 15000 epochs; the selection's last step ranks the survivors
//!   on real labelled footage ([`ROBUST_SELECTION_FOOTAGE`], F1 at 0.55) instead of the
//!   slope similarity. The footage selects; it never trains. The test seed
//!   [`ROBUST_TEST_SEED`] is never read here.
//!
//! Every sequence's features are computed with its own first frame as reference; the
//! sequences are described on all cores, each by one thread, and concatenated in index order,
//! so the data (and its hash in the model) do not depend on the thread count.

use crate::perception::condition::Conditioning;
use crate::perception::dataset;
use crate::perception::features::FeatureSettings;
use crate::perception::model::{DescriptorSettings, RefreshPolicy, StreamSettings};
use crate::perception::train::Dataset;
use crate::synth::random::{self, SequenceRenderer};
use crate::synth::{self, SynthKind};
use crate::vision::dcd::fast::DcdPath;
use anyhow::Context;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Seed of the robust recipe's training sequences.
pub const ROBUST_TRAIN_SEED: u64 = 1501;
/// Seed of the robust recipe's validation sequences.
pub const ROBUST_VALIDATION_SEED: u64 = 1502;
/// Seed of the randomised test set the robust model is reported on; never trained or
/// selected on.
pub const ROBUST_TEST_SEED: u64 = 1503;

/// The robust recipe's selection footage: the Himax collision sequences kept in the repository
/// (real grey-scale camera frames with binary labels; their README says where they come
/// from), relative to the repository's root, where `odbot train` is run from.
pub const ROBUST_SELECTION_FOOTAGE: &str = "tests/fixtures/himax";

/// The master seed of the shipped thesis model (`odbot train` and `odbot report` default).
pub const THESIS_SEED: u64 = 2006;

/// The thesis recipe's training set, as model files name it.
pub const THESIS_TRAIN_NAME: &str = "synthetic video C";
/// The thesis recipe's validation set, as model files name it.
pub const THESIS_VALIDATION_NAME: &str = "rendered approach sequences r1, r2, r3";

/// Which recipe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecipeName {
    Thesis,
    Robust,
}

impl RecipeName {
    pub const ALL: [RecipeName; 2] = [RecipeName::Thesis, RecipeName::Robust];

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == s)
    }

    pub fn name(self) -> &'static str {
        match self {
            RecipeName::Thesis => "thesis",
            RecipeName::Robust => "robust",
        }
    }
}

/// Where a recipe's frames come from.
#[derive(Clone, Debug, PartialEq)]
pub enum DataPlan {
    /// Video C for training, r1-r3 for validation.
    Thesis,
    /// Randomised sequences (`odbot synth random`) for both, video C added to training.
    Random {
        train_seed: u64,
        train_count: usize,
        validation_seed: u64,
        validation_count: usize,
        /// Every `stride`-th frame of a sequence becomes a sample (all frames are described,
        /// in order, for the reference rules).
        stride: usize,
        with_video_c: bool,
    },
}

/// Everything a recipe fixes besides the master seed.
#[derive(Clone, Debug, PartialEq)]
pub struct Recipe {
    pub name: RecipeName,
    pub settings: FeatureSettings,
    pub stream: StreamSettings,
    pub data: DataPlan,
    pub hidden_sizes: Vec<usize>,
    pub restarts: usize,
    /// Largest number of weight updates per network.
    pub max_epochs: usize,
    /// Real labelled footage the selection's step 3 ranks the networks on (F1 at the
    /// threshold; see [`crate::perception::train::select`]); `None`: the thesis' slope step.
    pub selection_footage: Option<PathBuf>,
}

impl Recipe {
    pub fn new(name: RecipeName) -> Self {
        match name {
            RecipeName::Thesis => Self {
                name,
                settings: FeatureSettings::default(),
                stream: StreamSettings::THESIS,
                data: DataPlan::Thesis,
                hidden_sizes: vec![3, 4, 5, 6],
                restarts: 16,
                max_epochs: 5000,
                selection_footage: None,
            },
            RecipeName::Robust => Self {
                name,
                settings: FeatureSettings {
                    conditioning: Conditioning {
                        half_resolution: true,
                        normalize_gain: true,
                    },
                    ..FeatureSettings::default()
                },
                // Measured (docs/robust-model.md): a presence-gated refresh is trained on
                // truth-gated features and run on network-gated ones, and the mismatch cost
                // more than it bought; smoothing delayed the trigger.
                stream: StreamSettings::THESIS,
                data: DataPlan::Random {
                    train_seed: ROBUST_TRAIN_SEED,
                    train_count: 120,
                    validation_seed: ROBUST_VALIDATION_SEED,
                    validation_count: 60,
                    stride: 2,
                    with_video_c: true,
                },
                hidden_sizes: vec![3, 4, 5, 6],
                restarts: 6,
                // Measured: at 5000 every network stopped on the epoch cap; 15000 lowered the
                // validation MSE from 0.0216 to 0.0192 (docs/robust-model.md, run L).
                max_epochs: 15000,
                // Measured: of the 24 networks, the thesis' slope step chose one with F1 0.761
                // at 0.55 on this footage; ranking on the footage chose one with 0.819 and the
                // same validation MSE and false triggers (docs/robust-model.md, "Selection").
                selection_footage: Some(PathBuf::from(ROBUST_SELECTION_FOOTAGE)),
            },
        }
    }
}

/// A recipe's training and validation sets and their names.
pub struct RecipeData {
    pub train: Dataset,
    pub train_name: String,
    pub validation: Dataset,
    pub validation_name: String,
}

/// The descriptor settings a model trained by `recipe` on `data` records (`odbot train` and
/// the report write the same, so the report's thesis run can be compared with
/// `config/model.json` byte for byte).
pub fn descriptor_settings(
    settings: FeatureSettings,
    train_name: &str,
    validation_name: &str,
    recipe: RecipeName,
) -> DescriptorSettings {
    let mut extra = BTreeMap::new();
    // The thesis model's file predates recipes and stays byte-identical without the key.
    if recipe != RecipeName::Thesis {
        extra.insert("recipe".to_string(), recipe.name().to_string());
    }
    extra.insert("training_set".to_string(), train_name.to_string());
    extra.insert("validation_set".to_string(), validation_name.to_string());
    // Only a non-default path is written, so models trained on the exact path (the shipped
    // config/model.json among them) stay byte for byte what they were.
    if settings.dcd_path != DcdPath::Exact {
        extra.insert("dcd_path".to_string(), settings.dcd_path.name().to_string());
    }
    DescriptorSettings {
        feature_set: settings.feature_set_name(),
        htd_mode: settings.htd_mode_name().to_string(),
        dcd_variant: settings.dcd_variant_name().to_string(),
        zeroed_groups: Vec::new(),
        extra,
    }
}

/// Progress of describing a set: (sequences done, total, name of the one just done).
pub type DescribeProgress<'a> = &'a (dyn Fn(usize, usize, &str) + Sync);

/// Computes a recipe's datasets on `threads` threads.
pub fn data(
    recipe: &Recipe,
    threads: usize,
    progress: DescribeProgress,
) -> anyhow::Result<RecipeData> {
    let (settings, refresh) = (recipe.settings, recipe.stream.reference_refresh);
    match recipe.data {
        DataPlan::Thesis => {
            let train =
                synth::dataset(SynthKind::C, settings, refresh).context("features of video C")?;
            let parts = (1..=3)
                .map(|i| {
                    synth::dataset(SynthKind::Rendered(i), settings, refresh)
                        .with_context(|| format!("features of sequence r{i}"))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            Ok(RecipeData {
                train,
                train_name: THESIS_TRAIN_NAME.into(),
                validation: dataset::concat(&parts),
                validation_name: THESIS_VALIDATION_NAME.into(),
            })
        }
        DataPlan::Random {
            train_seed,
            train_count,
            validation_seed,
            validation_count,
            stride,
            with_video_c,
        } => {
            let mut train = random_set(
                train_seed,
                train_count,
                settings,
                refresh,
                stride,
                threads,
                progress,
            )?;
            if with_video_c {
                let c = synth::dataset(SynthKind::C, settings, refresh)
                    .context("features of video C")?;
                train = dataset::concat(&[train, c]);
            }
            let validation = random_set(
                validation_seed,
                validation_count,
                settings,
                refresh,
                stride,
                threads,
                progress,
            )?;
            Ok(RecipeData {
                train,
                train_name: format!(
                    "synth random seed {train_seed} sequences 0..{train_count} (one frame in {stride}){}",
                    if with_video_c { " + synthetic video C" } else { "" }
                ),
                validation,
                validation_name: format!(
                    "synth random seed {validation_seed} sequences 0..{validation_count} (one frame in {stride})"
                ),
            })
        }
    }
}

/// The features of sequences `0..count` of `seed`, every `stride`-th frame, concatenated in
/// index order.
pub fn random_set(
    seed: u64,
    count: usize,
    settings: FeatureSettings,
    refresh: Option<RefreshPolicy>,
    stride: usize,
    threads: usize,
    progress: DescribeProgress,
) -> anyhow::Result<Dataset> {
    let stride = stride.max(1);
    let parts = crate::par::map_indexed(
        count,
        threads,
        |index| sequence_set(seed, index, settings, refresh, stride),
        |done, index, _| progress(done, count, &format!("seed {seed} sequence {index}")),
    )?;
    let mut sets = Vec::with_capacity(count);
    for (index, p) in parts.into_iter().enumerate() {
        match p {
            Some(r) => sets.push(r?),
            None => anyhow::bail!("seed {seed} sequence {index} was not described"),
        }
    }
    Ok(dataset::concat(&sets))
}

/// One randomised sequence's samples.
fn sequence_set(
    seed: u64,
    index: usize,
    settings: FeatureSettings,
    refresh: Option<RefreshPolicy>,
    stride: usize,
) -> anyhow::Result<Dataset> {
    let spec = random::spec(seed, index);
    let r =
        SequenceRenderer::new(&spec).with_context(|| format!("seed {seed} sequence {index}"))?;
    let mut frames = Vec::with_capacity(r.frame_count());
    for i in 0..r.frame_count() {
        let img = r
            .frame(i)
            .with_context(|| format!("seed {seed} sequence {index}"))?;
        frames.push((img, r.truth(i).presence));
    }
    let all = dataset::from_frames_refreshed(frames, settings, refresh)
        .with_context(|| format!("features of seed {seed} sequence {index}"))?;
    Ok(Dataset {
        inputs: all.inputs.iter().step_by(stride).copied().collect(),
        targets: all.targets.iter().step_by(stride).copied().collect(),
    })
}

/// Real labelled footage described with a recipe's features: one sample per frame, the label
/// (0 or 1) as target, each sequence against its own first frame.
pub struct Footage {
    /// The directory as given.
    pub name: String,
    pub data: Dataset,
}

/// Describes every labelled sequence under `dir` (as `odbot evaluate` finds them) with
/// `settings`, one sequence per thread. A sequence without binary labels is an error.
pub fn footage(dir: &Path, settings: FeatureSettings, threads: usize) -> anyhow::Result<Footage> {
    let specs = crate::eval::sequence::expand(dir).with_context(|| {
        format!(
            "selection footage {}: run from the repository's root, or pass --selection-footage DIR or none",
            dir.display()
        )
    })?;
    let parts = crate::par::map_indexed(
        specs.len(),
        threads,
        |i| footage_sequence(&specs[i], settings),
        |_, _, _| {},
    )?;
    let mut sets = Vec::with_capacity(parts.len());
    for (spec, part) in specs.iter().zip(parts) {
        match part {
            Some(r) => sets.push(r?),
            None => anyhow::bail!("{}: was not described", spec.video.display()),
        }
    }
    Ok(Footage {
        name: dir.display().to_string(),
        data: dataset::concat(&sets),
    })
}

fn footage_sequence(
    spec: &crate::eval::sequence::SequenceSpec,
    settings: FeatureSettings,
) -> anyhow::Result<Dataset> {
    let video = &spec.video;
    let truth = crate::eval::sequence::SequenceTruth::read(spec)?;
    let labels = truth
        .labels
        .with_context(|| format!("{}: selection footage needs labels.txt", video.display()))?;
    let mut features = crate::perception::features::FeatureExtractor::new(settings);
    let mut data = Dataset::default();
    for frame in crate::video::open(video)? {
        let frame = frame?;
        let f = features
            .features(&frame.image)
            .with_context(|| format!("{}: frame {}", video.display(), frame.index))?;
        data.inputs.push(f);
    }
    labels.check_count(data.inputs.len(), video)?;
    data.targets = labels
        .labels
        .iter()
        .map(|&l| f64::from(u8::from(l)))
        .collect();
    Ok(data)
}

impl Footage {
    /// Sets every trained candidate's `footage_f1`: its network's F1 at `threshold` on this
    /// footage (a diverged candidate keeps `None`).
    pub fn score(&self, trained: &mut crate::perception::train::Trained, threshold: f64) {
        let labels: Vec<bool> = self.data.targets.iter().map(|&t| t > 0.5).collect();
        for (c, net) in trained.candidates.iter_mut().zip(&trained.nets) {
            c.footage_f1 = net.as_ref().and_then(|net| {
                let mut est = crate::perception::mlp::PresenceEstimator::new(net.clone());
                let presence: Vec<f64> = self.data.inputs.iter().map(|x| est.presence(x)).collect();
                crate::eval::metrics::Confusion::at_threshold(&presence, &labels, threshold).f1()
            });
        }
    }

    /// What the model file records of the footage and of `f1`, the selected network's score.
    pub fn provenance(
        &self,
        threshold: f64,
        f1: f64,
    ) -> crate::perception::model::SelectionFootage {
        crate::perception::model::SelectionFootage {
            footage: self.name.clone(),
            frames: self.data.len(),
            positives: self.data.targets.iter().filter(|&&t| t > 0.5).count(),
            data_hash: self.data.content_hash(),
            threshold,
            f1,
        }
    }
}
