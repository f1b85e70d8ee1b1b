//! The model file: one JSON document that holds everything needed to reproduce a presence
//! estimate, and to know where the network came from (docs/interfaces.md, "Model file").
//!
//! `odbot train` writes it through [`Model::save`] (the model comes from
//! [`train_and_select`](super::train::train_and_select)); the daemon, `presence` and replay read
//! it through [`Model::load`] and then run [`Model::net`]. Layout, version 1:
//!
//! ```json
//! {
//!   "format": "odbot-presence-model",
//!   "version": 1,
//!   "network": { "layer_sizes": [5, 4, 4, 1], "activation": "sigmoid",
//!                "layers": [ { "weights": [[..5..], ..4 rows..], "biases": [..4..] }, ..3 layers.. ] },
//!   "inputs": { "names": ["dcd_ref", "dcd_whole", "htd_ref", "ehd_ref", "ehd_amount"],
//!               "scaling": "min-max", "offset": [..5..], "scale": [..5..], "zeroed": [..5 bools..] },
//!   "descriptors": { "feature_set": "..", "htd_mode": "..", "dcd_variant": "..",
//!                    "zeroed_groups": ["texture"], "extra": {} },
//!   "provenance": { "seed": .., "restarts": 16, "hidden_sizes_tried": [3, 4, 5, 6], .. }
//! }
//! ```
//!
//! `weights[j][i]` connects input `i` to neuron `j`; a network input is
//! `(raw - offset) * scale`, then 0 where `zeroed` (see [`super::mlp`]). Floats are written in
//! serde_json's shortest round-trip form and read back exactly (the crate enables serde_json's
//! `float_roundtrip`; without it about one weight in ten came back one ulp off), so
//! save -> load -> save is byte-identical. Loading checks the format tag, the version, the
//! feature set the caller expects, every shape and every parameter, and reports the first
//! problem as a [`ModelError`]; it never panics.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::mlp::{
    DescriptorGroup, InputMask, InputScaling, LayerParams, Mlp, MlpError, PresenceNet, INPUT_COUNT,
    INPUT_NAMES,
};

/// Format tag of a presence model file.
pub const MODEL_FORMAT: &str = "odbot-presence-model";
/// The one version this code reads and writes.
pub const MODEL_VERSION: u64 = 1;
/// The activation of every layer.
pub const ACTIVATION: &str = "sigmoid";
/// The input scaling method.
pub const SCALING_METHOD: &str = "min-max";

/// The descriptor settings a model was trained with. The perception code that computes the
/// features fills these in; this module only stores them and compares `feature_set`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DescriptorSettings {
    /// Name of the feature vector definition (which five values, in which order, how
    /// computed); a model only runs on features of the same set.
    pub feature_set: String,
    /// HTD mode used for `htd_ref` (e.g. "xm" or "resample").
    pub htd_mode: String,
    /// DCD matching variant used for `dcd_ref` and `dcd_whole`.
    pub dcd_variant: String,
    /// Descriptor groups whose inputs are zeroed (must agree with `inputs.zeroed`).
    #[serde(default)]
    pub zeroed_groups: Vec<DescriptorGroup>,
    /// Any further settings, free form, kept sorted so files are byte-stable.
    #[serde(default)]
    pub extra: BTreeMap<String, String>,
}

/// The training parameters, recorded so that a model can be reproduced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingParameters {
    pub algorithm: String,
    pub learning_rate: f64,
    pub momentum: f64,
    pub max_epochs: usize,
    pub mse_goal: f64,
    pub patience_epochs: usize,
    pub min_relative_improvement: f64,
    pub init_half_range: f64,
}

/// Where the network came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Master seed of the whole training run.
    pub seed: u64,
    /// Restarts per hidden size.
    pub restarts: usize,
    pub hidden_sizes_tried: Vec<usize>,
    pub selected_hidden_neurons: usize,
    pub selected_restart: usize,
    /// Seed of the selected restart (derived from `seed`, hidden size and restart index).
    pub restart_seed: u64,
    /// Weight updates the selected network received.
    pub epochs: usize,
    pub train_mse: f64,
    pub validation_mse: f64,
    pub slope_similarity: f64,
    pub training_samples: usize,
    pub validation_samples: usize,
    /// `fnv1a64:<16 hex digits>`, see [`hash_samples`].
    pub training_data_hash: String,
    pub validation_data_hash: String,
    pub training: TrainingParameters,
    /// The real labelled footage step 3 of the selection ranked on, when it did (the robust
    /// recipe); absent otherwise, so the thesis model's file is unchanged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection_footage: Option<SelectionFootage>,
}

/// The footage a network was selected on and how it scored there (model file provenance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectionFootage {
    /// The footage as the recipe names it (a directory of labelled sequences).
    pub footage: String,
    /// Frames scored, and how many of them are labelled positive.
    pub frames: usize,
    pub positives: usize,
    /// `fnv1a64:<16 hex digits>` over the frames' features and labels.
    pub data_hash: String,
    /// The decision threshold of the F1.
    pub threshold: f64,
    /// The selected network's F1 there.
    pub f1: f64,
}

/// When the perception stage takes a new reference frame (thesis future work): after
/// `frames` consecutive frames whose presence stayed below `below`, the current frame becomes
/// the reference, so slow changes of lighting and scenery do not accumulate into presence, while
/// a frame with an obstacle in view never becomes the reference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefreshPolicy {
    /// Presence below which a frame counts as obstacle-free.
    pub below: f64,
    /// Consecutive obstacle-free frames before the current one becomes the reference.
    pub frames: u32,
}

/// How a model is run over a stream of frames, recorded with it because it was selected that
/// way. The thesis model has the thesis' rules (first frame = reference for ever, no smoothing)
/// and its file has no `stream` section.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamSettings {
    /// Presence-gated reference refresh; `None` keeps the first frame.
    #[serde(default)]
    pub reference_refresh: Option<RefreshPolicy>,
    /// The presence is the mean of the network's outputs on the last `smoothing_frames`
    /// frames (1 = the current frame's output only).
    pub smoothing_frames: u32,
}

/// Most frames the presence may be averaged over (a longer window delays the reaction).
pub const MAX_SMOOTHING_FRAMES: u32 = 8;

impl StreamSettings {
    /// The thesis' rules.
    pub const THESIS: StreamSettings = StreamSettings {
        reference_refresh: None,
        smoothing_frames: 1,
    };

    fn is_thesis(&self) -> bool {
        *self == Self::THESIS
    }
}

impl Default for StreamSettings {
    fn default() -> Self {
        Self::THESIS
    }
}

/// A loaded or freshly trained model.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub net: PresenceNet,
    pub descriptors: DescriptorSettings,
    pub provenance: Provenance,
    /// How it runs over a stream (reference refresh, smoothing).
    pub stream: StreamSettings,
}

/// Why a model file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("not a valid model file: {0}")]
    Malformed(#[source] serde_json::Error),
    #[error("not an odbot presence model: format tag is {found:?}, expected {MODEL_FORMAT:?}")]
    WrongFormat { found: Option<String> },
    #[error("unsupported model version {found:?}: this odbot reads version {MODEL_VERSION}")]
    UnsupportedVersion { found: Option<u64> },
    #[error("model was trained on feature set {found:?}, but this pipeline computes {expected:?}")]
    FeatureSetMismatch { expected: String, found: String },
    #[error("unsupported activation {0:?}: only {ACTIVATION:?}")]
    UnsupportedActivation(String),
    #[error("unsupported input scaling {0:?}: only {SCALING_METHOD:?}")]
    UnsupportedScaling(String),
    #[error("input names {found:?} differ from the feature vector {INPUT_NAMES:?}")]
    InputNames { found: Vec<String> },
    #[error("layer_sizes says {declared:?} but the layers are {actual:?}")]
    LayerSizes {
        declared: Vec<usize>,
        actual: Vec<usize>,
    },
    #[error("invalid network: {0}")]
    Network(#[from] MlpError),
    #[error("inputs.zeroed {zeroed:?} does not match descriptors.zeroed_groups {groups:?}")]
    InconsistentMask {
        zeroed: [bool; INPUT_COUNT],
        groups: Vec<DescriptorGroup>,
    },
    #[error("stream section: {0}")]
    Stream(String),
    #[error("{name:?} is neither a built-in model ({names}) nor a model file")]
    UnknownName { name: String, names: String },
    #[error("provenance field {0} is not a finite number")]
    NonFiniteProvenance(&'static str),
}

#[derive(Serialize, Deserialize)]
struct NetworkSection {
    layer_sizes: Vec<usize>,
    activation: String,
    layers: Vec<LayerParams>,
}

#[derive(Serialize, Deserialize)]
struct InputsSection {
    names: Vec<String>,
    scaling: String,
    offset: [f64; INPUT_COUNT],
    scale: [f64; INPUT_COUNT],
    zeroed: [bool; INPUT_COUNT],
}

#[derive(Serialize, Deserialize)]
struct ModelFile {
    format: String,
    version: u64,
    network: NetworkSection,
    inputs: InputsSection,
    descriptors: DescriptorSettings,
    provenance: Provenance,
    #[serde(default, skip_serializing_if = "StreamSettings::is_thesis")]
    stream: StreamSettings,
}

/// The shipped default model (`config/model.json`), built into the binary so every command
/// works on a fresh machine from any directory.
pub const BUILTIN_MODEL_JSON: &str = include_str!("../../config/model.json");

/// The robust model (`config/model-robust.json`, `odbot train --recipe robust`), built in.
pub const ROBUST_MODEL_JSON: &str = include_str!("../../config/model-robust.json");

/// The built-in models, selectable by name (`--model NAME`, `perception.model = "NAME"`):
/// name, model file text, one line for `--help`. A new built-in is one more line here.
pub const BUILTIN_MODELS: &[(&str, &str, &str)] = &[
    (
        "robust",
        ROBUST_MODEL_JSON,
        "trained on randomised scenes with nuisances, config/model-robust.json; the default",
    ),
    (
        "thesis",
        BUILTIN_MODEL_JSON,
        "the thesis reproduction, config/model.json",
    ),
];

/// The model a command runs when none is named (the `perception.model` default): the robust
/// model, which holds up under lighting changes and sensor noise (docs/robust-model.md).
pub const DEFAULT_MODEL_NAME: &str = "robust";

/// The names of the built-in models, comma-separated, for messages and `--help`.
pub fn builtin_names() -> String {
    BUILTIN_MODELS
        .iter()
        .map(|(name, _, _)| *name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// The help text of a `--model` option: the built-in names with what each is, the default.
pub fn model_option_help() -> String {
    let names: Vec<String> = BUILTIN_MODELS
        .iter()
        .map(|(name, _, what)| format!("`{name}` ({what})"))
        .collect();
    format!(
        "Presence model: a built-in name, {}, or a model file path. Default: `{DEFAULT_MODEL_NAME}`.",
        names.join(", ")
    )
}

/// The built-in model called `name`; `None` for a name that is not built in.
pub fn builtin_by_name(name: &str) -> Option<Result<Model, ModelError>> {
    BUILTIN_MODELS
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, json, _)| Model::from_json(json, None))
}

/// A model by name or path, as `--model` and `perception.model` take it: a built-in name
/// first; otherwise a model file. A value that is neither a built-in name nor an existing
/// file, and does not look like a path (no `/`, no `.json`), is [`ModelError::UnknownName`]
/// (a mistyped name gets the list of names, not "file not found").
pub fn resolve(spec: &str) -> Result<Model, ModelError> {
    if let Some(model) = builtin_by_name(spec) {
        return model;
    }
    let path = Path::new(spec);
    let looks_like_path = spec.contains(std::path::MAIN_SEPARATOR)
        || spec.contains('/')
        || path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if !path.exists() && !looks_like_path {
        return Err(ModelError::UnknownName {
            name: spec.to_string(),
            names: builtin_names(),
        });
    }
    Model::load(path, None)
}

impl Model {
    /// The built-in thesis model ([`BUILTIN_MODEL_JSON`]); the default model a command runs
    /// is [`DEFAULT_MODEL_NAME`].
    pub fn builtin() -> Result<Self, ModelError> {
        Self::from_json(BUILTIN_MODEL_JSON, None)
    }

    /// The model as its JSON file text (pretty-printed, ending in a newline).
    pub fn to_json(&self) -> Result<String, ModelError> {
        // serde_json writes a non-finite float as `null`, which would then not load: refuse
        // to write such a file in the first place.
        let p = &self.provenance;
        for (name, v) in [
            ("train_mse", p.train_mse),
            ("validation_mse", p.validation_mse),
            ("slope_similarity", p.slope_similarity),
            ("training.learning_rate", p.training.learning_rate),
            ("training.momentum", p.training.momentum),
            ("training.mse_goal", p.training.mse_goal),
            (
                "training.min_relative_improvement",
                p.training.min_relative_improvement,
            ),
            ("training.init_half_range", p.training.init_half_range),
        ] {
            if !v.is_finite() {
                return Err(ModelError::NonFiniteProvenance(name));
            }
        }
        let file = ModelFile {
            format: MODEL_FORMAT.to_string(),
            version: MODEL_VERSION,
            network: NetworkSection {
                layer_sizes: self.net.mlp.layer_sizes().to_vec(),
                activation: ACTIVATION.to_string(),
                layers: self.net.mlp.layers(),
            },
            inputs: InputsSection {
                names: INPUT_NAMES.iter().map(|s| s.to_string()).collect(),
                scaling: SCALING_METHOD.to_string(),
                offset: self.net.scaling.offset,
                scale: self.net.scaling.scale,
                zeroed: self.net.mask.zeroed,
            },
            descriptors: self.descriptors.clone(),
            provenance: self.provenance.clone(),
            stream: self.stream,
        };
        let mut text = serde_json::to_string_pretty(&file).map_err(ModelError::Malformed)?;
        text.push('\n');
        Ok(text)
    }

    /// Parses and checks a model file's text. With `expected_feature_set`, a model trained
    /// on another feature set is [`ModelError::FeatureSetMismatch`].
    pub fn from_json(text: &str, expected_feature_set: Option<&str>) -> Result<Self, ModelError> {
        // Format and version first, from a loose parse, so that a file of another kind or
        // version gets that error rather than a complaint about some missing field.
        let value: serde_json::Value = serde_json::from_str(text).map_err(ModelError::Malformed)?;
        let format = value.get("format").and_then(|v| v.as_str());
        if format != Some(MODEL_FORMAT) {
            return Err(ModelError::WrongFormat {
                found: format.map(str::to_string),
            });
        }
        let version = value.get("version").and_then(|v| v.as_u64());
        if version != Some(MODEL_VERSION) {
            return Err(ModelError::UnsupportedVersion { found: version });
        }
        // Parsed again from the text (not from `value`) so that errors carry line and column.
        let file: ModelFile = serde_json::from_str(text).map_err(ModelError::Malformed)?;
        if let Some(expected) = expected_feature_set {
            if file.descriptors.feature_set != expected {
                return Err(ModelError::FeatureSetMismatch {
                    expected: expected.to_string(),
                    found: file.descriptors.feature_set,
                });
            }
        }
        if file.network.activation != ACTIVATION {
            return Err(ModelError::UnsupportedActivation(file.network.activation));
        }
        if file.inputs.scaling != SCALING_METHOD {
            return Err(ModelError::UnsupportedScaling(file.inputs.scaling));
        }
        if file.inputs.names.iter().map(String::as_str).ne(INPUT_NAMES) {
            return Err(ModelError::InputNames {
                found: file.inputs.names,
            });
        }
        let mlp = Mlp::from_layers(&file.network.layers)?;
        if file.network.layer_sizes != mlp.layer_sizes() {
            return Err(ModelError::LayerSizes {
                declared: file.network.layer_sizes,
                actual: mlp.layer_sizes().to_vec(),
            });
        }
        let scaling = InputScaling {
            offset: file.inputs.offset,
            scale: file.inputs.scale,
        };
        scaling.validate()?;
        let mask = InputMask {
            zeroed: file.inputs.zeroed,
        };
        if InputMask::from_groups(&file.descriptors.zeroed_groups) != mask {
            return Err(ModelError::InconsistentMask {
                zeroed: mask.zeroed,
                groups: file.descriptors.zeroed_groups,
            });
        }
        let stream = file.stream;
        if !(1..=MAX_SMOOTHING_FRAMES).contains(&stream.smoothing_frames) {
            return Err(ModelError::Stream(format!(
                "smoothing_frames is {}, expected 1 to {MAX_SMOOTHING_FRAMES}",
                stream.smoothing_frames
            )));
        }
        if let Some(r) = stream.reference_refresh {
            if !(r.below.is_finite() && (0.0..=1.0).contains(&r.below) && r.frames >= 1) {
                return Err(ModelError::Stream(format!(
                    "reference_refresh needs below in [0, 1] and frames >= 1, got {} and {}",
                    r.below, r.frames
                )));
            }
        }
        Ok(Self {
            net: PresenceNet { scaling, mask, mlp },
            descriptors: file.descriptors,
            provenance: file.provenance,
            stream,
        })
    }

    /// Writes the model file.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let text = self.to_json()?;
        std::fs::write(path, text).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads and checks a model file (see [`Model::from_json`]).
    pub fn load(path: &Path, expected_feature_set: Option<&str>) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, expected_feature_set)
    }
}

/// FNV-1a, 64 bit: a small, stable, non-cryptographic hash (no crypto crate is available, and
/// this only has to tell data sets apart, not resist forgery).
pub fn fnv1a_64(bytes: impl IntoIterator<Item = u8>) -> u64 {
    const OFFSET_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    bytes
        .into_iter()
        .fold(OFFSET_BASIS, |h, b| (h ^ b as u64).wrapping_mul(PRIME))
}

/// Hash of a data set, `fnv1a64:<16 lower-case hex digits>`: FNV-1a 64 over the sample count
/// as u64, then per sample the five inputs and the target, each value's IEEE-754 bit pattern
/// as u64, all little-endian. Identical values give identical hashes on every platform.
pub fn hash_samples(inputs: &[[f64; INPUT_COUNT]], targets: &[f64]) -> String {
    let count = (inputs.len() as u64).to_le_bytes();
    let samples = inputs.iter().zip(targets).flat_map(|(x, t)| {
        x.iter()
            .chain(std::iter::once(t))
            .flat_map(|v| v.to_bits().to_le_bytes())
            .collect::<Vec<u8>>()
    });
    format!(
        "fnv1a64:{:016x}",
        fnv1a_64(count.into_iter().chain(samples))
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_model_loads_and_thesis_is_the_shipped_file() {
        for (name, _, _) in BUILTIN_MODELS {
            assert!(builtin_by_name(name).expect(name).is_ok(), "{name}");
        }
        let thesis = resolve("thesis").expect("thesis");
        assert_eq!(thesis, Model::builtin().expect("builtin"));
        assert_eq!(thesis.to_json().expect("json"), BUILTIN_MODEL_JSON);
        assert!(builtin_by_name(DEFAULT_MODEL_NAME).is_some());
        assert!(model_option_help().contains("`thesis`"));
        // The default is the robust model, with its conditioned feature set.
        let robust = resolve(DEFAULT_MODEL_NAME).expect("default");
        assert_eq!(
            robust.descriptors.feature_set,
            "senlet2006-table5+half+gain"
        );
        assert_eq!(robust.to_json().expect("json"), ROBUST_MODEL_JSON);
    }

    #[test]
    fn an_unknown_name_lists_the_built_in_names_and_a_path_is_loaded() {
        let e = resolve("robsut").unwrap_err().to_string();
        assert_eq!(
            e,
            "\"robsut\" is neither a built-in model (robust, thesis) nor a model file"
        );
        // Something that looks like a path is a file error naming the path.
        let e = resolve("no/such/model.json").unwrap_err().to_string();
        assert!(e.starts_with("no/such/model.json: "), "{e}");
        let path = std::env::temp_dir().join(format!("odbot-resolve-{}.json", std::process::id()));
        std::fs::write(&path, BUILTIN_MODEL_JSON).expect("write");
        let loaded = resolve(path.to_str().expect("utf-8")).expect("load by path");
        assert_eq!(loaded, Model::builtin().expect("builtin"));
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(fnv1a_64(*b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a_64(*b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a_64(*b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn data_hash_sees_every_bit() {
        let x = vec![[0.0, 1.0, 2.0, 3.0, 4.0]; 3];
        let t = vec![0.1, 0.2, 0.3];
        let h = hash_samples(&x, &t);
        assert!(h.starts_with("fnv1a64:") && h.len() == 8 + 16);
        assert_eq!(h, hash_samples(&x, &t));
        let mut t2 = t.clone();
        t2[2] = f64::from_bits(t2[2].to_bits() + 1);
        assert_ne!(h, hash_samples(&x, &t2));
        let mut x2 = x.clone();
        x2[0][0] = -0.0;
        assert_ne!(h, hash_samples(&x2, &t));
        assert_ne!(h, hash_samples(&x[..2], &t[..2]));
    }
}
