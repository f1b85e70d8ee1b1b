//! The obstacle-presence network at inference time (thesis chapter 8.1): a multi-layer
//! perceptron with 5 inputs (the Table 5 feature vector), two sigmoid hidden layers and one
//! sigmoid output, the obstacle presence in [0, 1]; plus the input scaling and the ablation
//! mask that sit in front of it.
//!
//! This module owns the maths only: [`Mlp`] (weights and the forward pass), [`InputScaling`]
//! (raw feature to network input), [`InputMask`] (which inputs are zeroed, thesis chapter 9's
//! descriptor ablations) and [`PresenceNet`], which chains the three. The perception stage
//! calls [`PresenceNet::presence`] on every camera frame, so the forward pass allocates
//! nothing: it writes into [`ForwardBuffers`] that the caller creates once (or uses
//! [`PresenceEstimator`], which owns them). `model.rs` stores these types in the model file and
//! `train.rs` produces them.
//!
//! Non-finite inputs: presence is never NaN. A raw feature that is NaN or infinite becomes the
//! network input 0 (the training set's minimum of that feature after min-max scaling: "no
//! change from the reference frame" for the distance features), and every scaled input is
//! clamped to +-[`SCALED_INPUT_LIMIT`]. Together with the bound [`MAX_ABS_PARAMETER`] on every
//! weight and bias, checked whenever a network is built, every pre-activation is finite, so
//! every sigmoid output is a number in [0, 1].

use nalgebra::{DMatrix, DVector, Dyn, OMatrix, SVector, U5};
use serde::{Deserialize, Serialize};

/// Length of the feature vector (thesis Table 5).
pub const INPUT_COUNT: usize = 5;

/// Names of the five inputs, in order, as the `presence --csv` header spells them.
pub const INPUT_NAMES: [&str; INPUT_COUNT] =
    ["dcd_ref", "dcd_whole", "htd_ref", "ehd_ref", "ehd_amount"];

/// Largest hidden layer a network may have. The thesis tries 3 to 6 neurons; the bound only
/// keeps a corrupt model file from asking for an absurd allocation.
pub const MAX_HIDDEN_NEURONS: usize = 256;

/// Largest magnitude a weight or bias may have. Training from [-0.05, 0.05] never gets near
/// it; the bound is what makes the forward pass provably finite (see the module doc).
pub const MAX_ABS_PARAMETER: f64 = 1.0e6;

/// Scaled inputs are clamped to +-this. Training inputs are in [0, 1]; a value a thousand
/// ranges away from the training data saturates every sigmoid anyway.
pub const SCALED_INPUT_LIMIT: f64 = 1.0e3;

/// The logistic function, written so that it never overflows: for z < 0 it uses
/// e^z / (1 + e^z), for z >= 0 1 / (1 + e^-z). Infinite z gives exactly 0 or 1.
#[inline]
pub fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// Why a set of layer parameters is not a valid network.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MlpError {
    #[error("expected 3 layers (two hidden and the output), found {0}")]
    LayerCount(usize),
    #[error("layer {layer}: {detail}")]
    Shape { layer: usize, detail: String },
    #[error("layer {layer}: {what} is {value}, not a finite number within +-{MAX_ABS_PARAMETER}")]
    Parameter {
        layer: usize,
        what: String,
        value: f64,
    },
    #[error("input scaling for input {input} ({name}): {what} is {value}, not finite")]
    Scaling {
        input: usize,
        name: &'static str,
        what: &'static str,
        value: f64,
    },
}

/// One fully connected layer as stored in a model file: `weights[j][i]` connects input `i` to
/// neuron `j` (one row per neuron), `biases[j]` is neuron `j`'s bias.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerParams {
    pub weights: Vec<Vec<f64>>,
    pub biases: Vec<f64>,
}

/// The perceptron: 5 inputs -> h1 sigmoid -> h2 sigmoid -> 1 sigmoid.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    w1: OMatrix<f64, Dyn, U5>,
    b1: DVector<f64>,
    w2: DMatrix<f64>,
    b2: DVector<f64>,
    /// Output weights as a column so that the output is one `dot` without a transpose.
    w3: DVector<f64>,
    b3: f64,
}

/// Scratch space of one forward pass: the two hidden activations. Create once per thread
/// with [`Mlp::buffers`]; the forward pass resizes them only if they belong to a network of
/// another size.
#[derive(Debug, Clone)]
pub struct ForwardBuffers {
    hidden1: DVector<f64>,
    hidden2: DVector<f64>,
}

fn check_parameter(
    layer: usize,
    what: impl FnOnce() -> String,
    value: f64,
) -> Result<(), MlpError> {
    if value.is_finite() && value.abs() <= MAX_ABS_PARAMETER {
        Ok(())
    } else {
        Err(MlpError::Parameter {
            layer,
            what: what(),
            value,
        })
    }
}

/// Checks one layer's shape and values; returns its neuron count.
fn check_layer(layer: usize, params: &LayerParams, inputs: usize) -> Result<usize, MlpError> {
    let neurons = params.weights.len();
    if neurons == 0 || neurons > MAX_HIDDEN_NEURONS {
        return Err(MlpError::Shape {
            layer,
            detail: format!("{neurons} neurons, expected 1 to {MAX_HIDDEN_NEURONS}"),
        });
    }
    if params.biases.len() != neurons {
        return Err(MlpError::Shape {
            layer,
            detail: format!("{} biases for {neurons} neurons", params.biases.len()),
        });
    }
    for (j, row) in params.weights.iter().enumerate() {
        if row.len() != inputs {
            return Err(MlpError::Shape {
                layer,
                detail: format!("neuron {j} has {} weights, expected {inputs}", row.len()),
            });
        }
        for (i, &w) in row.iter().enumerate() {
            check_parameter(layer, || format!("weight [{j}][{i}]"), w)?;
        }
    }
    for (j, &b) in params.biases.iter().enumerate() {
        check_parameter(layer, || format!("bias [{j}]"), b)?;
    }
    Ok(neurons)
}

impl Mlp {
    /// Builds a network from its three layers (hidden 1, hidden 2, output), checking every
    /// shape and that every parameter is finite and within +-[`MAX_ABS_PARAMETER`].
    pub fn from_layers(layers: &[LayerParams]) -> Result<Self, MlpError> {
        let [l1, l2, l3] = layers else {
            return Err(MlpError::LayerCount(layers.len()));
        };
        let h1 = check_layer(0, l1, INPUT_COUNT)?;
        let h2 = check_layer(1, l2, h1)?;
        let out = check_layer(2, l3, h2)?;
        if out != 1 {
            return Err(MlpError::Shape {
                layer: 2,
                detail: format!("{out} output neurons, expected 1"),
            });
        }
        Ok(Self {
            w1: OMatrix::<f64, Dyn, U5>::from_fn(h1, |j, i| l1.weights[j][i]),
            b1: DVector::from_column_slice(&l1.biases),
            w2: DMatrix::from_fn(h2, h1, |j, i| l2.weights[j][i]),
            b2: DVector::from_column_slice(&l2.biases),
            w3: DVector::from_column_slice(&l3.weights[0]),
            b3: l3.biases[0],
        })
    }

    /// The three layers in model-file form (inverse of [`Mlp::from_layers`]).
    pub fn layers(&self) -> Vec<LayerParams> {
        let rows = |m: &DMatrix<f64>| -> Vec<Vec<f64>> {
            m.row_iter().map(|r| r.iter().copied().collect()).collect()
        };
        let w1_rows: Vec<Vec<f64>> = self
            .w1
            .row_iter()
            .map(|r| r.iter().copied().collect())
            .collect();
        vec![
            LayerParams {
                weights: w1_rows,
                biases: self.b1.iter().copied().collect(),
            },
            LayerParams {
                weights: rows(&self.w2),
                biases: self.b2.iter().copied().collect(),
            },
            LayerParams {
                weights: vec![self.w3.iter().copied().collect()],
                biases: vec![self.b3],
            },
        ]
    }

    /// Neuron counts of the layers, input first: `[5, h1, h2, 1]`.
    pub fn layer_sizes(&self) -> [usize; 4] {
        [INPUT_COUNT, self.b1.len(), self.b2.len(), 1]
    }

    /// Scratch buffers sized for this network.
    pub fn buffers(&self) -> ForwardBuffers {
        ForwardBuffers {
            hidden1: DVector::zeros(self.b1.len()),
            hidden2: DVector::zeros(self.b2.len()),
        }
    }

    /// The network output for already scaled inputs, in [0, 1]. Allocates nothing when
    /// `buffers` came from [`Mlp::buffers`] of a network of the same size. The caller
    /// guarantees finite inputs ([`InputScaling::apply`] does); [`PresenceNet::presence`] is
    /// the entry point for raw features.
    pub fn forward_scaled(&self, input: &[f64; INPUT_COUNT], buffers: &mut ForwardBuffers) -> f64 {
        if buffers.hidden1.len() != self.b1.len() || buffers.hidden2.len() != self.b2.len() {
            *buffers = self.buffers();
        }
        let x = SVector::<f64, INPUT_COUNT>::from_column_slice(input);
        let ForwardBuffers { hidden1, hidden2 } = buffers;
        hidden1.copy_from(&self.b1);
        hidden1.gemv(1.0, &self.w1, &x, 1.0);
        hidden1.apply(|z| *z = sigmoid(*z));
        hidden2.copy_from(&self.b2);
        hidden2.gemv(1.0, &self.w2, hidden1, 1.0);
        hidden2.apply(|z| *z = sigmoid(*z));
        sigmoid(self.w3.dot(hidden2) + self.b3)
    }
}

/// Per-feature affine map from raw feature to network input, learned from the training set
/// as min-max scaling: `scaled = (raw - offset) * scale`, with `offset` the training minimum
/// and `scale` = 1 / (max - min), so the training set maps onto [0, 1]. A feature that is
/// constant over the training set gets `scale` 0 (it carries no information there).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputScaling {
    pub offset: [f64; INPUT_COUNT],
    pub scale: [f64; INPUT_COUNT],
}

impl InputScaling {
    /// The identity scaling (offset 0, scale 1).
    pub fn identity() -> Self {
        Self {
            offset: [0.0; INPUT_COUNT],
            scale: [1.0; INPUT_COUNT],
        }
    }

    /// Learns min-max scaling from samples; samples must be finite (the trainer checks).
    /// With no samples, the identity.
    pub fn min_max(samples: &[[f64; INPUT_COUNT]]) -> Self {
        if samples.is_empty() {
            return Self::identity();
        }
        let mut lo = [f64::INFINITY; INPUT_COUNT];
        let mut hi = [f64::NEG_INFINITY; INPUT_COUNT];
        for s in samples {
            for i in 0..INPUT_COUNT {
                lo[i] = lo[i].min(s[i]);
                hi[i] = hi[i].max(s[i]);
            }
        }
        let mut scale = [0.0; INPUT_COUNT];
        for i in 0..INPUT_COUNT {
            let range = hi[i] - lo[i];
            let inv = 1.0 / range;
            // A zero range (constant feature) or one so small that 1/range overflows: the
            // feature cannot be told apart across the training set, so it is mapped to 0.
            scale[i] = if range > 0.0 && inv.is_finite() {
                inv
            } else {
                0.0
            };
        }
        Self { offset: lo, scale }
    }

    /// Checks that every offset and scale is finite (a model file could say otherwise).
    pub fn validate(&self) -> Result<(), MlpError> {
        for (i, name) in INPUT_NAMES.iter().enumerate() {
            for (what, value) in [("offset", self.offset[i]), ("scale", self.scale[i])] {
                if !value.is_finite() {
                    return Err(MlpError::Scaling {
                        input: i,
                        name,
                        what,
                        value,
                    });
                }
            }
        }
        Ok(())
    }

    /// Raw features to network inputs: scale, zero the masked inputs, replace non-finite
    /// values by 0 and clamp to +-[`SCALED_INPUT_LIMIT`] (see the module doc for why).
    pub fn apply(&self, raw: &[f64; INPUT_COUNT], mask: &InputMask) -> [f64; INPUT_COUNT] {
        let mut out = [0.0; INPUT_COUNT];
        for i in 0..INPUT_COUNT {
            if mask.zeroed[i] || !raw[i].is_finite() {
                continue;
            }
            // (raw - offset) can still overflow to infinity for huge raw values, and then
            // infinity * 0 is NaN: hence the NaN check before the clamp.
            let s = (raw[i] - self.offset[i]) * self.scale[i];
            out[i] = if s.is_nan() {
                0.0
            } else {
                s.clamp(-SCALED_INPUT_LIMIT, SCALED_INPUT_LIMIT)
            };
        }
        out
    }
}

/// The thesis' descriptor groups, as chapter 9 zeroes them: colour = inputs 0 and 1 (DCD
/// against the reference and the whole image), texture = input 2 (HTD), edge = inputs 3 and
/// 4 (EHD distance and edge amount).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorGroup {
    Color,
    Texture,
    Edge,
}

impl DescriptorGroup {
    /// The network inputs this group feeds.
    pub fn inputs(self) -> &'static [usize] {
        match self {
            DescriptorGroup::Color => &[0, 1],
            DescriptorGroup::Texture => &[2],
            DescriptorGroup::Edge => &[3, 4],
        }
    }

    /// The name used on the command line (`--zero color,texture,edge`) and in model files.
    pub fn name(self) -> &'static str {
        match self {
            DescriptorGroup::Color => "color",
            DescriptorGroup::Texture => "texture",
            DescriptorGroup::Edge => "edge",
        }
    }
}

/// A group name that is not `color`, `texture` or `edge`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown descriptor group {0:?}: expected color, texture or edge")]
pub struct UnknownGroup(pub String);

impl std::str::FromStr for DescriptorGroup {
    type Err = UnknownGroup;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "color" | "colour" => Ok(DescriptorGroup::Color),
            "texture" => Ok(DescriptorGroup::Texture),
            "edge" => Ok(DescriptorGroup::Edge),
            _ => Err(UnknownGroup(s.to_string())),
        }
    }
}

/// Which of the five network inputs are forced to 0 after scaling, in training and at
/// inference alike (the thesis' ablation experiments).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct InputMask {
    pub zeroed: [bool; INPUT_COUNT],
}

impl InputMask {
    /// No input zeroed.
    pub fn none() -> Self {
        Self::default()
    }

    /// Zeroes every input of the given groups.
    pub fn from_groups(groups: &[DescriptorGroup]) -> Self {
        let mut mask = Self::none();
        for g in groups {
            for &i in g.inputs() {
                mask.zeroed[i] = true;
            }
        }
        mask
    }

    /// Parses a comma-separated group list (`"color,edge"`; empty means none).
    pub fn parse_groups(list: &str) -> Result<Self, UnknownGroup> {
        let groups = list
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(str::parse)
            .collect::<Result<Vec<DescriptorGroup>, _>>()?;
        Ok(Self::from_groups(&groups))
    }
}

/// What runs on every frame: raw features -> scaling -> mask -> perceptron -> presence.
#[derive(Debug, Clone, PartialEq)]
pub struct PresenceNet {
    pub scaling: InputScaling,
    pub mask: InputMask,
    pub mlp: Mlp,
}

impl PresenceNet {
    /// Scratch buffers for [`PresenceNet::presence`].
    pub fn buffers(&self) -> ForwardBuffers {
        self.mlp.buffers()
    }

    /// Obstacle presence in [0, 1] for raw (unscaled) features; never NaN, whatever the
    /// input. Allocates nothing with buffers from [`PresenceNet::buffers`].
    pub fn presence(&self, raw: &[f64; INPUT_COUNT], buffers: &mut ForwardBuffers) -> f64 {
        let x = self.scaling.apply(raw, &self.mask);
        self.mlp.forward_scaled(&x, buffers)
    }
}

/// A [`PresenceNet`] with its own buffers, for a single caller (the perception thread).
#[derive(Debug, Clone)]
pub struct PresenceEstimator {
    net: PresenceNet,
    buffers: ForwardBuffers,
}

impl PresenceEstimator {
    pub fn new(net: PresenceNet) -> Self {
        let buffers = net.buffers();
        Self { net, buffers }
    }

    pub fn net(&self) -> &PresenceNet {
        &self.net
    }

    /// Obstacle presence in [0, 1] for raw features (see [`PresenceNet::presence`]).
    pub fn presence(&mut self, raw: &[f64; INPUT_COUNT]) -> f64 {
        self.net.presence(raw, &mut self.buffers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(neurons: usize, inputs: usize, w: f64, b: f64) -> LayerParams {
        LayerParams {
            weights: vec![vec![w; inputs]; neurons],
            biases: vec![b; neurons],
        }
    }

    fn net(w: f64) -> Mlp {
        Mlp::from_layers(&[layer(4, 5, w, -w), layer(4, 4, -w, w), layer(1, 4, w, 0.1)])
            .expect("valid layers")
    }

    #[test]
    fn sigmoid_is_stable_at_the_extremes() {
        assert_eq!(sigmoid(f64::INFINITY), 1.0);
        assert_eq!(sigmoid(f64::NEG_INFINITY), 0.0);
        assert_eq!(sigmoid(0.0), 0.5);
        assert!(sigmoid(-800.0) >= 0.0 && sigmoid(800.0) <= 1.0);
        assert!((sigmoid(2.0) + sigmoid(-2.0) - 1.0).abs() < 1e-15);
    }

    #[test]
    fn forward_matches_a_hand_computation() {
        let m = net(0.3);
        let x = [0.1, 0.2, 0.3, 0.4, 0.5];
        let h1 = sigmoid(0.3 * 1.5 - 0.3);
        let h2 = sigmoid(-0.3 * 4.0 * h1 + 0.3);
        let y = sigmoid(0.3 * 4.0 * h2 + 0.1);
        let mut buf = m.buffers();
        assert!((m.forward_scaled(&x, &mut buf) - y).abs() < 1e-15);
        // Foreign buffers are resized rather than misused.
        let mut small = ForwardBuffers {
            hidden1: DVector::zeros(1),
            hidden2: DVector::zeros(1),
        };
        assert!((m.forward_scaled(&x, &mut small) - y).abs() < 1e-15);
    }

    #[test]
    fn layers_round_trip_through_params() {
        let m = net(0.7);
        assert_eq!(Mlp::from_layers(&m.layers()).expect("valid"), m);
        assert_eq!(m.layer_sizes(), [5, 4, 4, 1]);
    }

    #[test]
    fn bad_layers_are_rejected() {
        assert_eq!(
            Mlp::from_layers(&[layer(4, 5, 0.1, 0.0)]),
            Err(MlpError::LayerCount(1))
        );
        let wrong_inputs = [
            layer(4, 4, 0.1, 0.0),
            layer(4, 4, 0.1, 0.0),
            layer(1, 4, 0.1, 0.0),
        ];
        assert!(matches!(
            Mlp::from_layers(&wrong_inputs),
            Err(MlpError::Shape { layer: 0, .. })
        ));
        let two_outputs = [
            layer(4, 5, 0.1, 0.0),
            layer(4, 4, 0.1, 0.0),
            layer(2, 4, 0.1, 0.0),
        ];
        assert!(matches!(
            Mlp::from_layers(&two_outputs),
            Err(MlpError::Shape { layer: 2, .. })
        ));
        for bad in [f64::NAN, f64::INFINITY, 2.0 * MAX_ABS_PARAMETER] {
            let layers = [
                layer(4, 5, 0.1, 0.0),
                layer(4, 4, 0.1, bad),
                layer(1, 4, 0.1, 0.0),
            ];
            assert!(matches!(
                Mlp::from_layers(&layers),
                Err(MlpError::Parameter { layer: 1, .. })
            ));
        }
    }

    #[test]
    fn extreme_inputs_give_a_presence_in_the_unit_interval() {
        // Largest allowed weights, so that any overflow would show.
        for w in [MAX_ABS_PARAMETER, -MAX_ABS_PARAMETER, 1.0] {
            let scaling = InputScaling {
                offset: [-1.0e300; INPUT_COUNT],
                scale: [1.0e300; INPUT_COUNT],
            };
            let pn = PresenceNet {
                scaling,
                mask: InputMask::none(),
                mlp: net(w),
            };
            let mut est = PresenceEstimator::new(pn);
            let values = [
                0.0,
                1.0e-320,
                -1.0e-320,
                1.0e308,
                -1.0e308,
                f64::MAX,
                f64::MIN,
                f64::NAN,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ];
            for &a in &values {
                for &b in &values {
                    let p = est.presence(&[a, b, a, b, a]);
                    assert!((0.0..=1.0).contains(&p), "w {w}, inputs {a} {b}: {p}");
                }
            }
        }
    }

    #[test]
    fn non_finite_raw_inputs_behave_as_scaled_zero() {
        let scaling = InputScaling {
            offset: [1.0, 2.0, 3.0, 4.0, 5.0],
            scale: [0.5; INPUT_COUNT],
        };
        let m = InputMask::none();
        let x = scaling.apply(&[f64::NAN, f64::INFINITY, 3.0, 8.0, f64::NEG_INFINITY], &m);
        assert_eq!(x, [0.0, 0.0, 0.0, 2.0, 0.0]);
        // Clamped, not infinite.
        let big = scaling.apply(&[f64::MAX, -f64::MAX, 0.0, 0.0, 0.0], &m);
        assert_eq!(big[0], SCALED_INPUT_LIMIT);
        assert_eq!(big[1], -SCALED_INPUT_LIMIT);
    }

    #[test]
    fn min_max_maps_the_training_set_onto_the_unit_interval() {
        let s = InputScaling::min_max(&[[0.0, 10.0, 5.0, -1.0, 2.0], [4.0, 20.0, 5.0, 1.0, 2.0]]);
        assert_eq!(s.offset, [0.0, 10.0, 5.0, -1.0, 2.0]);
        assert_eq!(s.scale, [0.25, 0.1, 0.0, 0.5, 0.0]);
        let x = s.apply(&[2.0, 15.0, 7.0, 0.0, 9.0], &InputMask::none());
        assert_eq!(x, [0.5, 0.5, 0.0, 0.5, 0.0]);
        assert!(s.validate().is_ok());
        let mut bad = s;
        bad.scale[3] = f64::NAN;
        assert!(matches!(
            bad.validate(),
            Err(MlpError::Scaling { input: 3, .. })
        ));
    }

    #[test]
    fn masks_zero_the_thesis_groups() {
        let m = InputMask::parse_groups("color, edge").expect("known groups");
        assert_eq!(m.zeroed, [true, true, false, true, true]);
        assert_eq!(
            InputMask::parse_groups("texture").expect("known").zeroed,
            [false, false, true, false, false]
        );
        assert_eq!(
            InputMask::parse_groups("").expect("empty"),
            InputMask::none()
        );
        assert!(InputMask::parse_groups("colour,shape").is_err());
        let x = InputScaling::identity().apply(&[1.0, 2.0, 3.0, 4.0, 5.0], &m);
        assert_eq!(x, [0.0, 0.0, 3.0, 0.0, 0.0]);
    }
}
