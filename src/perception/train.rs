//! Training and selection of the presence network (thesis chapter 8, and chapter 7.2.2 for
//! the selection). `odbot train` calls [`train_and_select`] with the training set (the
//! synthetic video C, ~153 frames) and the validation set, and saves the returned
//! [`Model`]; the [`Report`] lists every network that was tried.
//!
//! # Training
//!
//! - Inputs are scaled per feature by min-max over the training set ([`InputScaling`]), then
//!   the ablation mask zeroes the chosen inputs; the same scaling and mask go into the model.
//! - For each hidden size `h` in [`TrainConfig::hidden_sizes`] (thesis: 3, 4, 5, 6; both hidden
//!   layers have `h` neurons) and each restart `r` in `0..restarts` (thesis: 16), one network
//!   is trained from its own seed [`restart_seed`]`(seed, h, r)`, so a network's result does
//!   not depend on which others were trained, or in which order.
//! - Initial state (thesis 8.1.2): every weight and bias uniform in
//!   [-[`TrainConfig::init_half_range`], +init_half_range) = [-0.05, 0.05), drawn from
//!   [`crate::rng::Rng`] layer by layer (hidden 1, hidden 2, output), per layer each neuron's
//!   weights in input order, then that layer's biases.
//! - Algorithm: full-batch gradient descent with momentum on the mean squared error over the
//!   training set, gradients by backpropagation (thesis 7.1 trains in batch; 8.1.3 uses plain
//!   gradient descent, which from a [-0.05, 0.05] start sits on a plateau for thousands of
//!   epochs, hence the momentum). Per epoch `v <- momentum * v - learning_rate * dMSE/dw`,
//!   `w <- w + v`, with `dMSE/dw` the gradient of `(1/n) sum (y - t)^2`. Defaults: learning
//!   rate 4.0, momentum 0.9 (an effective step of 40 once the velocity builds up). Measured on
//!   a thesis-like set of 153 samples: with 0.5 / 0.9, a quarter of the restarts still sat on
//!   the initial plateau after 500 epochs and none reached the goal in 3000; with 4.0 / 0.9,
//!   63 of 64 reach the goal, in about 1400 epochs on average.
//! - Stopping rule, checked each epoch on the MSE of the current weights before the update:
//!   stop when MSE <= `mse_goal` (default 1e-4, an RMS error of 0.01 presence: finer than the
//!   targets mean anything, and stopping there limits over-fitting), or when the best MSE so
//!   far has not dropped by a relative `min_relative_improvement` (default 1e-4) for
//!   `patience_epochs` (default 1000: long enough to get off the initial plateau) epochs, or
//!   after `max_epochs` (default 5000) updates, or when the MSE is not finite (diverged; such
//!   a network is never selected). The weights kept are those at the stop.
//!
//! # Selection (thesis 7.2.2, made precise)
//!
//! See [`select`]: (1) keep the networks whose training MSE is at most
//! `max(train_mse_factor * best, train_mse_floor)` (defaults 2 and 1e-3); (2) of those, keep the
//! ones whose validation MSE is at most `max(validation_mse_factor * best_kept,
//! validation_mse_floor)` (defaults 2 and 1e-3); (3) of those, pick the highest
//! [`slope_similarity`] on the validation set; ties go to the lower validation MSE, then the
//! lower training MSE, then the smaller network, then the lower restart index.
//!
//! # Cost
//!
//! Per epoch about `6 n (5h + h^2 + h)` multiply-adds. The thesis run, 64 networks on 153
//! samples, took 2 to 4 s in release mode pinned to one core of a shared machine (worst case,
//! every network running 5000 epochs: about 7 s). Networks are trained one after the other
//! on the calling thread.

use serde::Serialize;

use super::mlp::{
    sigmoid, DescriptorGroup, InputMask, InputScaling, LayerParams, Mlp, MlpError, PresenceNet,
    INPUT_COUNT,
};
use super::model::{
    hash_samples, DescriptorSettings, Model, Provenance, StreamSettings, TrainingParameters,
};
use crate::rng::Rng;
use nalgebra::{DMatrix, DVector};

/// A set of samples in frame order: raw (unscaled) feature vectors and desired presence.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dataset {
    pub inputs: Vec<[f64; INPUT_COUNT]>,
    pub targets: Vec<f64>,
}

impl Dataset {
    /// `fnv1a64:...` hash of the samples (see [`hash_samples`]).
    pub fn content_hash(&self) -> String {
        hash_samples(&self.inputs, &self.targets)
    }

    pub fn len(&self) -> usize {
        self.targets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    fn check(&self, which: &'static str, min_len: usize) -> Result<(), TrainError> {
        if self.inputs.len() != self.targets.len() {
            return Err(TrainError::LengthMismatch {
                which,
                inputs: self.inputs.len(),
                targets: self.targets.len(),
            });
        }
        if self.len() < min_len {
            return Err(TrainError::TooFewSamples {
                which,
                found: self.len(),
                needed: min_len,
            });
        }
        for (index, (x, &t)) in self.inputs.iter().zip(&self.targets).enumerate() {
            if x.iter().any(|v| !v.is_finite()) {
                return Err(TrainError::NonFiniteInput { which, index });
            }
            if !(0.0..=1.0).contains(&t) {
                return Err(TrainError::TargetOutOfRange {
                    which,
                    index,
                    value: t,
                });
            }
        }
        Ok(())
    }
}

/// Why training could not run or produced nothing usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrainError {
    #[error("{which} set: {inputs} input vectors but {targets} targets")]
    LengthMismatch {
        which: &'static str,
        inputs: usize,
        targets: usize,
    },
    #[error("{which} set: {found} samples, at least {needed} needed")]
    TooFewSamples {
        which: &'static str,
        found: usize,
        needed: usize,
    },
    #[error("{which} set, sample {index}: a feature is not a finite number")]
    NonFiniteInput { which: &'static str, index: usize },
    #[error("{which} set, sample {index}: target presence {value} is not in [0, 1]")]
    TargetOutOfRange {
        which: &'static str,
        index: usize,
        value: f64,
    },
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error("every network diverged (non-finite MSE): no model to select")]
    NothingSelected,
    #[error("trained network is invalid: {0}")]
    Network(#[from] MlpError),
}

/// The selection rule of thesis 7.2.2 with its thresholds (see [`select`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SelectionRule {
    pub train_mse_factor: f64,
    pub train_mse_floor: f64,
    pub validation_mse_factor: f64,
    pub validation_mse_floor: f64,
    /// Half width, in frames, of the moving average applied before comparing slopes.
    pub slope_smoothing_half_width: usize,
}

impl Default for SelectionRule {
    fn default() -> Self {
        Self {
            train_mse_factor: 2.0,
            train_mse_floor: 1e-3,
            validation_mse_factor: 2.0,
            validation_mse_floor: 1e-3,
            slope_smoothing_half_width: 2,
        }
    }
}

/// Everything [`train_and_select`] needs besides the data. See the module doc for meanings.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    pub seed: u64,
    pub hidden_sizes: Vec<usize>,
    pub restarts: usize,
    pub learning_rate: f64,
    pub momentum: f64,
    pub max_epochs: usize,
    pub mse_goal: f64,
    pub patience_epochs: usize,
    pub min_relative_improvement: f64,
    pub init_half_range: f64,
    /// Descriptor groups whose inputs are zeroed after scaling, in training and in the model.
    pub zeroed_groups: Vec<DescriptorGroup>,
    pub selection: SelectionRule,
    /// Stored in the model as given, except `zeroed_groups`, which is set from the field above.
    pub descriptors: DescriptorSettings,
    /// How the model runs over a stream; stored in the model as given (the caller computed
    /// the features with the same reference policy).
    pub stream: StreamSettings,
    /// Threads training networks at once (the result does not depend on it).
    pub threads: usize,
}

impl TrainConfig {
    /// The thesis' setup (hidden sizes 3 to 6, 16 restarts) with this crate's defaults.
    pub fn thesis(seed: u64, descriptors: DescriptorSettings) -> Self {
        Self {
            seed,
            hidden_sizes: vec![3, 4, 5, 6],
            restarts: 16,
            learning_rate: 4.0,
            momentum: 0.9,
            max_epochs: 5000,
            mse_goal: 1e-4,
            patience_epochs: 1000,
            min_relative_improvement: 1e-4,
            init_half_range: 0.05,
            zeroed_groups: Vec::new(),
            selection: SelectionRule::default(),
            descriptors,
            stream: StreamSettings::THESIS,
            threads: 1,
        }
    }

    fn check(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        if self.hidden_sizes.is_empty() || self.restarts == 0 {
            return bad("at least one hidden size and one restart are needed");
        }
        if self
            .hidden_sizes
            .iter()
            .any(|&h| h == 0 || h > super::mlp::MAX_HIDDEN_NEURONS)
        {
            return bad("hidden sizes must be between 1 and MAX_HIDDEN_NEURONS");
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad("learning_rate must be a positive number");
        }
        if !(0.0..1.0).contains(&self.momentum) {
            return bad("momentum must be in [0, 1)");
        }
        if !(self.init_half_range.is_finite() && self.init_half_range >= 0.0) {
            return bad("init_half_range must be a non-negative number");
        }
        let mut sizes = self.hidden_sizes.clone();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.len() != self.hidden_sizes.len() {
            return bad("hidden sizes must not repeat (a repeat would train identical networks)");
        }
        if self.mse_goal.is_nan() {
            return bad("mse_goal must be a number");
        }
        if !(0.0..1.0).contains(&self.min_relative_improvement) {
            return bad("min_relative_improvement must be in [0, 1)");
        }
        let s = &self.selection;
        if [s.train_mse_factor, s.validation_mse_factor]
            .iter()
            .any(|f| !(f.is_finite() && *f >= 1.0))
            || [s.train_mse_floor, s.validation_mse_floor]
                .iter()
                .any(|f| !(f.is_finite() && *f >= 0.0))
        {
            return bad("selection factors must be >= 1 and floors >= 0");
        }
        Ok(())
    }

    fn training_parameters(&self) -> TrainingParameters {
        TrainingParameters {
            algorithm: "batch-gradient-descent-momentum".to_string(),
            learning_rate: self.learning_rate,
            momentum: self.momentum,
            max_epochs: self.max_epochs,
            mse_goal: self.mse_goal,
            patience_epochs: self.patience_epochs,
            min_relative_improvement: self.min_relative_improvement,
            init_half_range: self.init_half_range,
        }
    }
}

/// Why a network's training stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    GoalReached,
    Stalled,
    MaxEpochs,
    Diverged,
}

/// Reported once per trained network.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// 0-based position of this network in the run, and the run's total.
    pub network_index: usize,
    pub network_count: usize,
    pub hidden_neurons: usize,
    pub restart: usize,
    pub epochs: usize,
    pub train_mse: f64,
    pub stop: StopReason,
}

/// One trained network's scores and its fate in the selection.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    pub hidden_neurons: usize,
    pub restart: usize,
    pub seed: u64,
    pub epochs: usize,
    pub stop: StopReason,
    pub train_mse: f64,
    pub validation_mse: f64,
    pub slope_similarity: f64,
    /// F1 at the decision threshold on real labelled footage, when the recipe selects on it
    /// (set between [`train_candidates`] and [`model_from`]; see [`select`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub footage_f1: Option<f64>,
    /// Survived step 1 (training MSE), step 2 (validation MSE), and was picked in step 3.
    pub passed_train: bool,
    pub passed_validation: bool,
    pub selected: bool,
}

/// Every candidate, in training order (hidden size, then restart), and the selection.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub candidates: Vec<Candidate>,
    /// Index into `candidates` of the selected network.
    pub selected: usize,
    pub rule: SelectionRule,
}

/// SplitMix64's output function: a bijective 64-bit mixer.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of one restart: `mix64(seed ^ mix64((hidden << 32) | restart))`, with `mix64` the
/// SplitMix64 finaliser. Depends only on its arguments, so restarts can run in any order.
pub fn restart_seed(seed: u64, hidden_neurons: usize, restart: usize) -> u64 {
    let id = ((hidden_neurons as u64) << 32) | (restart as u64 & 0xFFFF_FFFF);
    mix64(seed ^ mix64(id))
}

/// Centred moving average over `2 * half_width + 1` samples, the window cut at the ends.
fn smooth(values: &[f64], half_width: usize) -> Vec<f64> {
    let n = values.len();
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(half_width);
            let hi = (i + half_width).min(n - 1);
            values[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect()
}

/// How alike the trends of two curves are (thesis 7.2.2's "slope similarity"), in [0, 1].
///
/// Both curves are smoothed by a centred moving average of `2 * half_width + 1` frames (the
/// window cut at the ends), giving `y` (network output) and `d` (desired), and their frame to
/// frame slopes `dy_i = y_{i+1} - y_i`, `dd_i = d_{i+1} - d_i` are compared:
///
/// `S = 1 - sum_i |dy_i - dd_i| / (sum_i |dy_i| + sum_i |dd_i|)`
///
/// S = 1 when the slopes are identical (an offset between the curves does not count: MSE
/// covers that), 0 when every slope is reversed (`dy = -dd`) or when one curve is flat and the
/// other is not; a curve rising at half the desired rate scores 2/3. Two flat curves (zero
/// denominator), or fewer than two samples, score 1. Only the first `min(len)` samples of the
/// two curves are used.
pub fn slope_similarity(output: &[f64], desired: &[f64], half_width: usize) -> f64 {
    let n = output.len().min(desired.len());
    if n < 2 {
        return 1.0;
    }
    let y = smooth(&output[..n], half_width);
    let d = smooth(&desired[..n], half_width);
    let (mut diff, mut total) = (0.0, 0.0);
    for i in 0..n - 1 {
        let dy = y[i + 1] - y[i];
        let dd = d[i + 1] - d[i];
        diff += (dy - dd).abs();
        total += dy.abs() + dd.abs();
    }
    if total > 0.0 {
        (1.0 - diff / total).clamp(0.0, 1.0)
    } else {
        1.0
    }
}

/// Applies the selection rule of the module doc to `candidates`: sets every `passed_train`,
/// `passed_validation` and `selected` flag and returns the selected index, or `None` when no
/// candidate has finite scores.
///
/// - Step 1 keeps training MSE <= `max(train_mse_factor * min training MSE,
///   train_mse_floor)`; a candidate with any non-finite score fails it.
/// - Step 2 keeps, of those, validation MSE <= `max(validation_mse_factor * min validation
///   MSE among the step 1 survivors, validation_mse_floor)`.
/// - Step 3 picks, of those, the greatest slope similarity; ties go to the lower validation
///   MSE, lower training MSE, fewer hidden neurons, lower restart index. When every step 2
///   survivor has a finite `footage_f1` (the robust recipe scores its candidates on real
///   labelled footage), step 3 ranks by that F1 instead of the slope similarity, with the same
///   ties: the robot acts on the threshold, and real footage is the one evidence of how a
///   network's decisions carry over from the renderer (issue 15 allows it for selection).
///
/// The floors stop a factor rule from splitting hairs: when the best MSE is 1e-6, networks at
/// 3e-6 are just as good for steering a rover.
pub fn select(candidates: &mut [Candidate], rule: &SelectionRule) -> Option<usize> {
    for c in candidates.iter_mut() {
        c.passed_train = false;
        c.passed_validation = false;
        c.selected = false;
    }
    let finite = |c: &Candidate| {
        c.train_mse.is_finite() && c.validation_mse.is_finite() && c.slope_similarity.is_finite()
    };
    let best_train = candidates
        .iter()
        .filter(|c| finite(c))
        .map(|c| c.train_mse)
        .fold(f64::INFINITY, f64::min);
    if !best_train.is_finite() {
        return None;
    }
    let train_limit = (rule.train_mse_factor * best_train).max(rule.train_mse_floor);
    for c in candidates.iter_mut() {
        c.passed_train = finite(c) && c.train_mse <= train_limit;
    }
    let best_val = candidates
        .iter()
        .filter(|c| c.passed_train)
        .map(|c| c.validation_mse)
        .fold(f64::INFINITY, f64::min);
    let val_limit = (rule.validation_mse_factor * best_val).max(rule.validation_mse_floor);
    for c in candidates.iter_mut() {
        c.passed_validation = c.passed_train && c.validation_mse <= val_limit;
    }
    let on_footage = ranks_on_footage(candidates);
    let step3 = |c: &Candidate| match c.footage_f1 {
        Some(f1) if on_footage => f1,
        _ => c.slope_similarity,
    };
    let better = |a: &Candidate, b: &Candidate| {
        // true when a ranks strictly before b.
        use std::cmp::Ordering::*;
        let key = step3(b)
            .total_cmp(&step3(a))
            .then(a.validation_mse.total_cmp(&b.validation_mse))
            .then(a.train_mse.total_cmp(&b.train_mse))
            .then(a.hidden_neurons.cmp(&b.hidden_neurons))
            .then(a.restart.cmp(&b.restart));
        key == Less
    };
    let mut chosen: Option<usize> = None;
    for (i, c) in candidates.iter().enumerate() {
        let beats_chosen = match chosen {
            None => true,
            Some(j) => better(c, &candidates[j]),
        };
        if c.passed_validation && beats_chosen {
            chosen = Some(i);
        }
    }
    if let Some(i) = chosen {
        candidates[i].selected = true;
    }
    chosen
}

/// Whether [`select`]'s step 3 ranks on `footage_f1`: every step 2 survivor has a finite one.
pub fn ranks_on_footage(candidates: &[Candidate]) -> bool {
    candidates
        .iter()
        .filter(|c| c.passed_validation)
        .all(|c| c.footage_f1.is_some_and(f64::is_finite))
}

/// Scaled, masked training inputs and targets as matrices, plus every buffer one epoch
/// needs, so that an epoch allocates nothing. Layout is sample-major (one row per sample);
/// weights are stored input-major (`w1t` is 5 x h) so that a layer is one `gemm`.
struct Trainer<'a> {
    x: &'a DMatrix<f64>,
    t: &'a DVector<f64>,
    w1t: DMatrix<f64>,
    b1: DVector<f64>,
    w2t: DMatrix<f64>,
    b2: DVector<f64>,
    w3: DVector<f64>,
    b3: f64,
    // Velocities (momentum) of every parameter.
    v_w1t: DMatrix<f64>,
    v_b1: DVector<f64>,
    v_w2t: DMatrix<f64>,
    v_b2: DVector<f64>,
    v_w3: DVector<f64>,
    v_b3: f64,
    // Gradients.
    g_w1t: DMatrix<f64>,
    g_b1: DVector<f64>,
    g_w2t: DMatrix<f64>,
    g_b2: DVector<f64>,
    g_w3: DVector<f64>,
    g_b3: f64,
    // Activations and back-propagated errors.
    a1: DMatrix<f64>,
    a2: DMatrix<f64>,
    y: DVector<f64>,
    d3: DVector<f64>,
    d2: DMatrix<f64>,
    d1: DMatrix<f64>,
    w2: DMatrix<f64>,
}

fn fill_rows_with(m: &mut DMatrix<f64>, bias: &DVector<f64>) {
    for (j, mut col) in m.column_iter_mut().enumerate() {
        col.fill(bias[j]);
    }
}

fn sigmoid_in_place(m: &mut DMatrix<f64>) {
    m.apply(|z| *z = sigmoid(*z));
}

/// Multiplies each back-propagated error by the sigmoid derivative a (1 - a).
fn times_sigmoid_slope(d: &mut DMatrix<f64>, a: &DMatrix<f64>) {
    d.zip_apply(a, |d, a| *d *= a * (1.0 - a));
}

impl<'a> Trainer<'a> {
    fn new(
        x: &'a DMatrix<f64>,
        t: &'a DVector<f64>,
        hidden: usize,
        rng: &mut Rng,
        half: f64,
    ) -> Self {
        let n = x.nrows();
        // Drawn in model-file order: per layer, each neuron's weights, then the biases.
        let mut draw = || rng.uniform(-half, half);
        let mut w1t = DMatrix::zeros(INPUT_COUNT, hidden);
        for j in 0..hidden {
            for i in 0..INPUT_COUNT {
                w1t[(i, j)] = draw();
            }
        }
        let b1 = DVector::from_fn(hidden, |_, _| draw());
        let mut w2t = DMatrix::zeros(hidden, hidden);
        for j in 0..hidden {
            for i in 0..hidden {
                w2t[(i, j)] = draw();
            }
        }
        let b2 = DVector::from_fn(hidden, |_, _| draw());
        let w3 = DVector::from_fn(hidden, |_, _| draw());
        let b3 = draw();
        Self {
            x,
            t,
            v_w1t: DMatrix::zeros(INPUT_COUNT, hidden),
            v_b1: DVector::zeros(hidden),
            v_w2t: DMatrix::zeros(hidden, hidden),
            v_b2: DVector::zeros(hidden),
            v_w3: DVector::zeros(hidden),
            v_b3: 0.0,
            g_w1t: DMatrix::zeros(INPUT_COUNT, hidden),
            g_b1: DVector::zeros(hidden),
            g_w2t: DMatrix::zeros(hidden, hidden),
            g_b2: DVector::zeros(hidden),
            g_w3: DVector::zeros(hidden),
            g_b3: 0.0,
            a1: DMatrix::zeros(n, hidden),
            a2: DMatrix::zeros(n, hidden),
            y: DVector::zeros(n),
            d3: DVector::zeros(n),
            d2: DMatrix::zeros(n, hidden),
            d1: DMatrix::zeros(n, hidden),
            w2: DMatrix::zeros(hidden, hidden),
            w1t,
            b1,
            w2t,
            b2,
            w3,
            b3,
        }
    }

    /// Forward pass over the whole batch and the gradient of the MSE; returns the MSE of the
    /// current weights.
    fn forward_backward(&mut self) -> f64 {
        let n = self.x.nrows() as f64;
        fill_rows_with(&mut self.a1, &self.b1);
        self.a1.gemm(1.0, self.x, &self.w1t, 1.0);
        sigmoid_in_place(&mut self.a1);
        fill_rows_with(&mut self.a2, &self.b2);
        self.a2.gemm(1.0, &self.a1, &self.w2t, 1.0);
        sigmoid_in_place(&mut self.a2);
        self.y.fill(self.b3);
        self.y.gemv(1.0, &self.a2, &self.w3, 1.0);
        self.y.apply(|z| *z = sigmoid(*z));

        // d3 = dMSE/dz3 = (2/n) (y - t) y (1 - y); MSE from the same residuals.
        let mut sse = 0.0;
        for i in 0..self.y.len() {
            let (y, e) = (self.y[i], self.y[i] - self.t[i]);
            sse += e * e;
            self.d3[i] = 2.0 / n * e * y * (1.0 - y);
        }
        self.g_w3.gemv_tr(1.0, &self.a2, &self.d3, 0.0);
        let g_b3 = self.d3.sum();
        self.d2.ger(1.0, &self.d3, &self.w3, 0.0);
        times_sigmoid_slope(&mut self.d2, &self.a2);
        self.g_w2t.gemm_tr(1.0, &self.a1, &self.d2, 0.0);
        for (j, col) in self.d2.column_iter().enumerate() {
            self.g_b2[j] = col.sum();
        }
        self.w2t.transpose_to(&mut self.w2);
        self.d1.gemm(1.0, &self.d2, &self.w2, 0.0);
        times_sigmoid_slope(&mut self.d1, &self.a1);
        self.g_w1t.gemm_tr(1.0, self.x, &self.d1, 0.0);
        for (j, col) in self.d1.column_iter().enumerate() {
            self.g_b1[j] = col.sum();
        }
        self.g_b3 = g_b3;
        sse / n
    }

    /// One momentum step with the gradients of the last `forward_backward`.
    fn step(&mut self, learning_rate: f64, momentum: f64) {
        let update = |p: &mut [f64], v: &mut [f64], g: &[f64]| {
            for ((p, v), g) in p.iter_mut().zip(v.iter_mut()).zip(g) {
                *v = momentum * *v - learning_rate * g;
                *p += *v;
            }
        };
        update(
            self.w1t.as_mut_slice(),
            self.v_w1t.as_mut_slice(),
            self.g_w1t.as_slice(),
        );
        update(
            self.b1.as_mut_slice(),
            self.v_b1.as_mut_slice(),
            self.g_b1.as_slice(),
        );
        update(
            self.w2t.as_mut_slice(),
            self.v_w2t.as_mut_slice(),
            self.g_w2t.as_slice(),
        );
        update(
            self.b2.as_mut_slice(),
            self.v_b2.as_mut_slice(),
            self.g_b2.as_slice(),
        );
        update(
            self.w3.as_mut_slice(),
            self.v_w3.as_mut_slice(),
            self.g_w3.as_slice(),
        );
        update(
            std::slice::from_mut(&mut self.b3),
            std::slice::from_mut(&mut self.v_b3),
            std::slice::from_ref(&self.g_b3),
        );
    }

    /// The weights in model-file form.
    fn layers(&self) -> Vec<LayerParams> {
        let rows_of_transposed = |wt: &DMatrix<f64>| -> Vec<Vec<f64>> {
            wt.column_iter()
                .map(|c| c.iter().copied().collect())
                .collect()
        };
        vec![
            LayerParams {
                weights: rows_of_transposed(&self.w1t),
                biases: self.b1.iter().copied().collect(),
            },
            LayerParams {
                weights: rows_of_transposed(&self.w2t),
                biases: self.b2.iter().copied().collect(),
            },
            LayerParams {
                weights: vec![self.w3.iter().copied().collect()],
                biases: vec![self.b3],
            },
        ]
    }
}

/// Trains one network from `seed`; returns its layers, the number of updates and why it
/// stopped. The MSE is checked before each update, so the returned weights are exactly those
/// whose MSE triggered the stop.
fn train_network(
    x: &DMatrix<f64>,
    t: &DVector<f64>,
    hidden: usize,
    seed: u64,
    config: &TrainConfig,
) -> (Vec<LayerParams>, usize, StopReason) {
    let mut rng = Rng::new(seed);
    let mut trainer = Trainer::new(x, t, hidden, &mut rng, config.init_half_range);
    let mut best_mse = f64::INFINITY;
    let mut best_epoch = 0;
    let mut epoch = 0;
    let stop = loop {
        let mse = trainer.forward_backward();
        if !mse.is_finite() {
            break StopReason::Diverged;
        }
        if mse <= config.mse_goal {
            break StopReason::GoalReached;
        }
        if mse < best_mse * (1.0 - config.min_relative_improvement) {
            best_mse = mse;
            best_epoch = epoch;
        } else if epoch - best_epoch >= config.patience_epochs {
            break StopReason::Stalled;
        }
        if epoch >= config.max_epochs {
            break StopReason::MaxEpochs;
        }
        trainer.step(config.learning_rate, config.momentum);
        epoch += 1;
    };
    (trainer.layers(), epoch, stop)
}

/// Trains one candidate network and scores it on both sets.
#[allow(clippy::too_many_arguments)]
fn train_candidate(
    x: &DMatrix<f64>,
    t: &DVector<f64>,
    train: &Dataset,
    validation: &Dataset,
    hidden: usize,
    restart: usize,
    config: &TrainConfig,
    scaling: InputScaling,
    mask: InputMask,
) -> (Candidate, Option<PresenceNet>) {
    let seed = restart_seed(config.seed, hidden, restart);
    let (layers, epochs, stop) = train_network(x, t, hidden, seed, config);
    // A diverged network (or one whose weights left the allowed range) has no usable
    // weights: it stays in the report with NaN scores and is never selected.
    let net = Mlp::from_layers(&layers)
        .ok()
        .map(|mlp| PresenceNet { scaling, mask, mlp });
    let (train_mse, validation_mse, slope) = match &net {
        Some(net) => {
            let (_, train_mse) = evaluate(net, train);
            let (outputs, validation_mse) = evaluate(net, validation);
            let slope = slope_similarity(
                &outputs,
                &validation.targets,
                config.selection.slope_smoothing_half_width,
            );
            (train_mse, validation_mse, slope)
        }
        None => (f64::NAN, f64::NAN, f64::NAN),
    };
    let stop = if net.is_none() {
        StopReason::Diverged
    } else {
        stop
    };
    let candidate = Candidate {
        hidden_neurons: hidden,
        restart,
        seed,
        epochs,
        stop,
        train_mse,
        validation_mse,
        slope_similarity: slope,
        footage_f1: None,
        passed_train: false,
        passed_validation: false,
        selected: false,
    };
    (candidate, net)
}

/// Network outputs over a data set and their MSE against its targets, through the same
/// inference path the robot uses.
fn evaluate(net: &PresenceNet, data: &Dataset) -> (Vec<f64>, f64) {
    let mut buffers = net.buffers();
    let outputs: Vec<f64> = data
        .inputs
        .iter()
        .map(|x| net.presence(x, &mut buffers))
        .collect();
    let sse: f64 = outputs
        .iter()
        .zip(&data.targets)
        .map(|(y, t)| (y - t) * (y - t))
        .sum();
    let mse = sse / data.len() as f64;
    (outputs, mse)
}

/// Every network [`train_candidates`] trained, in training order (hidden size, then restart),
/// with its scores and its weights (`None` for a diverged network). The selection flags of
/// the candidates are not set yet ([`select`] sets them).
#[derive(Debug, Clone)]
pub struct Trained {
    pub candidates: Vec<Candidate>,
    pub nets: Vec<Option<PresenceNet>>,
}

/// Trains every (hidden size, restart) network of `config` on `train` and scores each on
/// `train` and `validation`, without selecting: [`train_and_select`] and the report's
/// best-per-hidden-size study (thesis 8.1.6) both start from this. `progress` is called after
/// each network. Same data checks and determinism as [`train_and_select`].
pub fn train_candidates(
    train: &Dataset,
    validation: &Dataset,
    config: &TrainConfig,
    mut progress: impl FnMut(&Progress),
) -> Result<Trained, TrainError> {
    config.check()?;
    train.check("training", 2)?;
    validation.check("validation", 2)?;

    let scaling = InputScaling::min_max(&train.inputs);
    let mask = InputMask::from_groups(&config.zeroed_groups);
    let scaled: Vec<[f64; INPUT_COUNT]> = train
        .inputs
        .iter()
        .map(|x| scaling.apply(x, &mask))
        .collect();
    let x = DMatrix::from_fn(scaled.len(), INPUT_COUNT, |i, k| scaled[i][k]);
    let t = DVector::from_column_slice(&train.targets);

    // Every network is trained from its own seed, so the result is the same whatever the
    // number of threads and whatever order they finish in: workers take the next job index,
    // the calling thread reports progress as results arrive and files them by index.
    let jobs: Vec<(usize, usize)> = config
        .hidden_sizes
        .iter()
        .flat_map(|&h| (0..config.restarts).map(move |r| (h, r)))
        .collect();
    let network_count = jobs.len();
    let threads = config.threads.clamp(1, network_count);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut results: Vec<Option<(Candidate, Option<PresenceNet>)>> =
        (0..network_count).map(|_| None).collect();
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::channel();
        for _ in 0..threads {
            let (tx, next, jobs, x, t) = (tx.clone(), &next, &jobs, &x, &t);
            scope.spawn(move || loop {
                let index = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(&(hidden, restart)) = jobs.get(index) else {
                    break;
                };
                let trained = train_candidate(
                    x, t, train, validation, hidden, restart, config, scaling, mask,
                );
                if tx.send((index, trained)).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        for (done, (index, (candidate, net))) in rx.iter().enumerate() {
            let p = Progress {
                network_index: done,
                network_count,
                hidden_neurons: candidate.hidden_neurons,
                restart: candidate.restart,
                epochs: candidate.epochs,
                train_mse: candidate.train_mse,
                stop: candidate.stop,
            };
            tracing::debug!(
                hidden_neurons = candidate.hidden_neurons,
                restart = candidate.restart,
                epochs = candidate.epochs,
                train_mse = candidate.train_mse,
                validation_mse = candidate.validation_mse,
                slope_similarity = candidate.slope_similarity,
                stop = ?candidate.stop,
                "trained presence network {}/{}",
                done + 1,
                network_count
            );
            progress(&p);
            results[index] = Some((candidate, net));
        }
    });
    let mut candidates = Vec::with_capacity(network_count);
    let mut nets = Vec::with_capacity(network_count);
    for r in results {
        // Every index was sent exactly once (a worker that panicked would have ended the
        // scope with that panic first).
        let (c, n) = r.ok_or(TrainError::NothingSelected)?;
        candidates.push(c);
        nets.push(n);
    }

    Ok(Trained { candidates, nets })
}

/// Trains every (hidden size, restart) network of `config` on `train`, scores each on
/// `train` and `validation`, and returns the selected one as a [`Model`] with the [`Report`]
/// of all candidates. `progress` is called after each network (and a `tracing` debug event
/// is emitted). Both data sets must be in frame order (slope similarity compares
/// consecutive samples), have at least 2 samples, finite features and targets in [0, 1].
///
/// Deterministic: the same data and config give bit-identical weights on every run.
pub fn train_and_select(
    train: &Dataset,
    validation: &Dataset,
    config: &TrainConfig,
    mut progress: impl FnMut(&Progress),
) -> Result<(Model, Report), TrainError> {
    let trained = train_candidates(train, validation, config, &mut progress)?;
    model_from(trained, train, validation, config)
}

/// The selection of thesis 7.2.2 over what [`train_candidates`] trained with the same data
/// and config: the selected network as a [`Model`] and the [`Report`] of all candidates.
pub fn model_from(
    trained: Trained,
    train: &Dataset,
    validation: &Dataset,
    config: &TrainConfig,
) -> Result<(Model, Report), TrainError> {
    let Trained {
        mut candidates,
        mut nets,
    } = trained;
    let selected = select(&mut candidates, &config.selection).ok_or(TrainError::NothingSelected)?;
    let net = nets[selected].take().ok_or(TrainError::NothingSelected)?;
    let chosen = &candidates[selected];
    tracing::info!(
        hidden_neurons = chosen.hidden_neurons,
        restart = chosen.restart,
        train_mse = chosen.train_mse,
        validation_mse = chosen.validation_mse,
        slope_similarity = chosen.slope_similarity,
        "selected presence network"
    );

    let mut descriptors = config.descriptors.clone();
    let mut groups = config.zeroed_groups.clone();
    groups.sort();
    groups.dedup();
    descriptors.zeroed_groups = groups;
    let provenance = Provenance {
        seed: config.seed,
        restarts: config.restarts,
        hidden_sizes_tried: config.hidden_sizes.clone(),
        selected_hidden_neurons: chosen.hidden_neurons,
        selected_restart: chosen.restart,
        restart_seed: chosen.seed,
        epochs: chosen.epochs,
        train_mse: chosen.train_mse,
        validation_mse: chosen.validation_mse,
        slope_similarity: chosen.slope_similarity,
        training_samples: train.len(),
        validation_samples: validation.len(),
        training_data_hash: train.content_hash(),
        validation_data_hash: validation.content_hash(),
        training: config.training_parameters(),
        // Filled in by the caller that scored the candidates on footage.
        selection_footage: None,
    };
    let model = Model {
        net,
        descriptors,
        provenance,
        stream: config.stream,
    };
    let report = Report {
        candidates,
        selected,
        rule: config.selection.clone(),
    };
    Ok((model, report))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A stand-in for the thesis' training video: an obstacle whose width grows linearly from
    /// 8 to 160 px over `n` frames (presence w / 160), and five features that are noisy,
    /// differently shaped monotone functions of presence on different scales, like the
    /// distances of Table 5. `curve` bends the presence progression for a validation set.
    pub(crate) fn thesis_like(n: usize, seed: u64, noise: f64, curve: f64) -> Dataset {
        let mut rng = Rng::new(seed);
        let mut data = Dataset::default();
        for k in 0..n {
            let s = (k as f64 / (n - 1) as f64).powf(curve);
            let p = (8.0 + 152.0 * s) / 160.0;
            let mut e = || noise * rng.normal();
            data.inputs.push([
                0.8 * p.powf(0.7) + e(),
                0.3 * p + 0.5 * e(),
                0.2 * p.sqrt() + e(),
                40.0 * p * p + 40.0 * e(),
                500.0 + 300.0 * p + 300.0 * e(),
            ]);
            data.targets.push(p);
        }
        data
    }

    fn settings() -> DescriptorSettings {
        DescriptorSettings {
            feature_set: "test-features".to_string(),
            htd_mode: "resample".to_string(),
            dcd_variant: "test".to_string(),
            zeroed_groups: Vec::new(),
            extra: Default::default(),
        }
    }

    /// A candidate with these scores and no selection flags (also the report's tests').
    pub(crate) fn candidate(h: usize, r: usize, train: f64, val: f64, slope: f64) -> Candidate {
        Candidate {
            hidden_neurons: h,
            restart: r,
            seed: 0,
            epochs: 1,
            stop: StopReason::GoalReached,
            train_mse: train,
            validation_mse: val,
            slope_similarity: slope,
            footage_f1: None,
            passed_train: false,
            passed_validation: false,
            selected: false,
        }
    }

    fn small_config(seed: u64) -> TrainConfig {
        TrainConfig {
            hidden_sizes: vec![3, 4],
            restarts: 2,
            ..TrainConfig::thesis(seed, settings())
        }
    }

    #[test]
    fn slope_similarity_is_one_for_identical_and_offset_curves() {
        let d: Vec<f64> = (0..50).map(|k| (k as f64 / 10.0).sin()).collect();
        assert_eq!(slope_similarity(&d, &d, 2), 1.0);
        let shifted: Vec<f64> = d.iter().map(|v| v + 0.3).collect();
        assert!((slope_similarity(&shifted, &d, 2) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn slope_similarity_is_low_for_opposite_or_flat_trends() {
        let d: Vec<f64> = (0..50).map(|k| k as f64 / 49.0).collect();
        let opposite: Vec<f64> = d.iter().map(|v| 1.0 - v).collect();
        assert!(slope_similarity(&opposite, &d, 2) < 1e-12);
        let flat = vec![0.5; 50];
        assert!(slope_similarity(&flat, &d, 2) < 1e-12);
        let half: Vec<f64> = d.iter().map(|v| 0.5 * v).collect();
        assert!((slope_similarity(&half, &d, 2) - 2.0 / 3.0).abs() < 1e-9);
        // Both flat, or too short to have a slope: nothing to disagree about.
        assert_eq!(slope_similarity(&flat, &flat, 2), 1.0);
        assert_eq!(slope_similarity(&[0.1], &[0.9], 2), 1.0);
    }

    #[test]
    fn slope_similarity_prefers_the_right_trend_under_noise() {
        let mut rng = Rng::new(3);
        let d: Vec<f64> = (0..100).map(|k| k as f64 / 99.0).collect();
        let noisy: Vec<f64> = d.iter().map(|v| v + 0.01 * rng.normal()).collect();
        let noisy_reversed: Vec<f64> = noisy.iter().map(|v| 1.0 - v).collect();
        let s_same = slope_similarity(&noisy, &d, 2);
        let s_rev = slope_similarity(&noisy_reversed, &d, 2);
        assert!(s_same > 0.5 && s_rev < 0.2, "{s_same} {s_rev}");
        // Smoothing is what makes jitter matter less than trend.
        assert!(s_same > slope_similarity(&noisy, &d, 0));
    }

    #[test]
    fn selection_follows_the_three_steps() {
        let rule = SelectionRule::default(); // factors 2, floors 1e-3
        let mut c = vec![
            // Best training MSE 0.002: step 1 keeps train <= 0.004.
            candidate(3, 0, 0.002, 0.050, 0.99), // passes 1, fails 2 (val limit 2 * 0.010)
            candidate(3, 1, 0.0041, 0.010, 0.99), // fails 1 (0.0041 > 0.004)
            candidate(4, 0, 0.003, 0.010, 0.60), // passes 1, best validation
            candidate(4, 1, 0.004, 0.019, 0.80), // passes 1 and 2, best slope: selected
            candidate(5, 0, 0.0035, 0.021, 0.95), // fails 2 (0.021 > 0.020)
            candidate(6, 0, f64::NAN, f64::NAN, f64::NAN), // diverged
        ];
        assert_eq!(select(&mut c, &rule), Some(3));
        let flags: Vec<(bool, bool, bool)> = c
            .iter()
            .map(|c| (c.passed_train, c.passed_validation, c.selected))
            .collect();
        assert_eq!(
            flags,
            [
                (true, false, false),
                (false, false, false),
                (true, true, false),
                (true, true, true),
                (true, false, false),
                (false, false, false),
            ]
        );
    }

    #[test]
    fn footage_f1_replaces_the_slope_in_step_3_only_when_every_survivor_has_one() {
        let rule = SelectionRule::default();
        let with = |mut c: Candidate, f1: Option<f64>| {
            c.footage_f1 = f1;
            c
        };
        let set = |f1s: [Option<f64>; 4]| {
            vec![
                with(candidate(3, 0, 0.002, 0.010, 0.90), f1s[0]), // best slope
                with(candidate(4, 0, 0.002, 0.011, 0.70), f1s[1]),
                with(candidate(5, 0, 0.002, 0.012, 0.80), f1s[2]),
                with(candidate(6, 0, 0.002, 0.090, 0.99), f1s[3]), // fails step 2
            ]
        };
        // The best footage F1 among the step 2 survivors wins; the failed one's never counts.
        let mut c = set([Some(0.70), Some(0.81), Some(0.79), Some(0.99)]);
        assert_eq!(select(&mut c, &rule), Some(1));
        // Equal F1: the lower validation MSE.
        let mut c = set([Some(0.80), Some(0.80), Some(0.79), None]);
        assert_eq!(select(&mut c, &rule), Some(0));
        // A survivor without a score (or a NaN one): the thesis' slope step, for all.
        let mut c = set([Some(0.70), None, Some(0.79), Some(0.99)]);
        assert_eq!(select(&mut c, &rule), Some(0));
        let mut c = set([Some(0.70), Some(f64::NAN), Some(0.79), None]);
        assert_eq!(select(&mut c, &rule), Some(0));
    }

    #[test]
    fn selection_floors_ties_and_empty_cases() {
        let rule = SelectionRule::default();
        // Tiny MSEs: the floor of 1e-3 keeps all, and the slope decides.
        let mut c = vec![
            candidate(3, 0, 1e-6, 1e-5, 0.7),
            candidate(3, 1, 5e-4, 9e-4, 0.9),
        ];
        assert_eq!(select(&mut c, &rule), Some(1));
        // Equal slopes: lower validation MSE, then smaller network, then lower restart.
        let mut c = vec![
            candidate(5, 1, 1e-4, 2e-4, 0.8),
            candidate(5, 0, 1e-4, 2e-4, 0.8),
            candidate(4, 3, 1e-4, 2e-4, 0.8),
            candidate(6, 0, 1e-4, 1e-4, 0.8),
        ];
        assert_eq!(select(&mut c, &rule), Some(3));
        c[3].validation_mse = 2e-4;
        assert_eq!(select(&mut c, &rule), Some(2));
        let mut c = vec![candidate(3, 0, f64::NAN, 1.0, 1.0)];
        assert_eq!(select(&mut c, &rule), None);
        assert_eq!(select(&mut [], &rule), None);
    }

    #[test]
    fn restart_seeds_are_distinct_and_stable() {
        let mut seeds: Vec<u64> = (3..=6)
            .flat_map(|h| (0..16).map(move |r| restart_seed(42, h, r)))
            .collect();
        assert_eq!(restart_seed(42, 4, 7), restart_seed(42, 4, 7));
        assert_ne!(restart_seed(42, 4, 7), restart_seed(43, 4, 7));
        // Pinned, so that a change of derivation (which changes every model) is noticed.
        assert_eq!(restart_seed(0, 0, 0), mix64(mix64(0)));
        // SplitMix64's first output for state 0 (published reference value).
        assert_eq!(mix64(0x9E37_79B9_7F4A_7C15), 0xE220_A839_7B1D_CDAF);
        assert_eq!(restart_seed(42, 4, 7), 9_219_844_272_542_520_762);
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(seeds.len(), 64);
    }

    #[test]
    fn backpropagation_matches_numerical_gradients() {
        let data = thesis_like(20, 5, 0.05, 1.0);
        let scaling = InputScaling::min_max(&data.inputs);
        let m = InputMask::none();
        let x = DMatrix::from_fn(20, INPUT_COUNT, |i, k| {
            scaling.apply(&data.inputs[i], &m)[k]
        });
        let t = DVector::from_column_slice(&data.targets);
        // A wider init than training uses, so that every gradient is well above rounding.
        let mut tr = Trainer::new(&x, &t, 3, &mut Rng::new(9), 1.0);
        tr.forward_backward();
        let analytic = [
            tr.g_w1t[(2, 1)],
            tr.g_b1[0],
            tr.g_w2t[(0, 2)],
            tr.g_b2[1],
            tr.g_w3[2],
            tr.g_b3,
        ];
        let h = 1e-6;
        let mut numeric = [0.0; 6];
        for (k, num) in numeric.iter_mut().enumerate() {
            let mse_at = |delta: f64| {
                let mut t2 = Trainer::new(&x, &t, 3, &mut Rng::new(9), 1.0);
                match k {
                    0 => t2.w1t[(2, 1)] += delta,
                    1 => t2.b1[0] += delta,
                    2 => t2.w2t[(0, 2)] += delta,
                    3 => t2.b2[1] += delta,
                    4 => t2.w3[2] += delta,
                    _ => t2.b3 += delta,
                }
                t2.forward_backward()
            };
            *num = (mse_at(h) - mse_at(-h)) / (2.0 * h);
        }
        for (a, n) in analytic.iter().zip(&numeric) {
            assert!(
                (a - n).abs() <= 1e-7 * (1.0 + n.abs()),
                "analytic {a} numeric {n}"
            );
        }
    }

    #[test]
    fn learns_a_smooth_function() {
        let train = thesis_like(153, 1, 0.01, 1.0);
        let val = thesis_like(100, 2, 0.01, 1.4);
        let (model, report) =
            train_and_select(&train, &val, &small_config(11), |_| {}).expect("trains");
        // Measured: the goal (1e-4) is reached; on the validation set about 2e-4.
        assert!(
            model.provenance.train_mse <= 1.5e-4,
            "{:?}",
            model.provenance
        );
        assert!(
            model.provenance.validation_mse <= 1e-3,
            "{:?}",
            model.provenance
        );
        assert!(
            model.provenance.slope_similarity > 0.6,
            "{:?}",
            model.provenance
        );
        assert_eq!(report.candidates.len(), 4);
        assert_eq!(report.candidates.iter().filter(|c| c.selected).count(), 1);
        assert!(report.candidates[report.selected].selected);
        assert_eq!(model.provenance.training_data_hash, train.content_hash());
    }

    #[test]
    fn learns_xor_of_two_inputs() {
        // XOR needs the hidden layers' non-linearity; the other inputs are constant zeros.
        // From the thesis' [-0.05, 0.05] start XOR sits on its symmetric saddle (MSE 0.16,
        // constant output) for all 5000 epochs, so this test starts from [-1, 1]: it checks
        // the capacity of the network and the training, not the plateau.
        let mut data = Dataset::default();
        for k in 0..40 {
            let (a, b) = ((k & 1) as f64, ((k >> 1) & 1) as f64);
            data.inputs.push([a, b, 0.0, 0.0, 0.0]);
            data.targets.push(if a != b { 0.9 } else { 0.1 });
        }
        let config = TrainConfig {
            hidden_sizes: vec![4],
            restarts: 4,
            mse_goal: 1e-3,
            init_half_range: 1.0,
            ..TrainConfig::thesis(5, settings())
        };
        let (model, _) = train_and_select(&data, &data, &config, |_| {}).expect("trains");
        assert!(model.provenance.train_mse <= 1e-3, "{:?}", model.provenance);
        let mut buf = model.net.buffers();
        assert!(model.net.presence(&[0.0, 1.0, 0.0, 0.0, 0.0], &mut buf) > 0.8);
        assert!(model.net.presence(&[1.0, 1.0, 0.0, 0.0, 0.0], &mut buf) < 0.2);
    }

    fn weight_bits(model: &Model) -> Vec<u64> {
        model
            .net
            .mlp
            .layers()
            .iter()
            .flat_map(|l| {
                l.weights
                    .iter()
                    .flatten()
                    .chain(&l.biases)
                    .map(|w| w.to_bits())
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    #[test]
    fn training_is_deterministic_per_seed() {
        let train = thesis_like(60, 1, 0.01, 1.0);
        let val = thesis_like(40, 2, 0.01, 1.4);
        let mut seen = Vec::new();
        let (a, ra) = train_and_select(&train, &val, &small_config(21), |p| seen.push(p.clone()))
            .expect("trains");
        let (b, rb) = train_and_select(&train, &val, &small_config(21), |_| {}).expect("trains");
        let (c, _) = train_and_select(&train, &val, &small_config(22), |_| {}).expect("trains");
        let threaded = TrainConfig {
            threads: 3,
            ..small_config(21)
        };
        let (d, rd) = train_and_select(&train, &val, &threaded, |_| {}).expect("trains");
        assert_eq!(weight_bits(&a), weight_bits(&b));
        assert_eq!(ra, rb);
        assert_eq!(
            weight_bits(&a),
            weight_bits(&d),
            "threads do not change the model"
        );
        assert_eq!(ra, rd, "nor the report");
        assert_ne!(weight_bits(&a), weight_bits(&c));
        // One progress report per network, in training order.
        assert_eq!(seen.len(), 4);
        assert_eq!(
            (
                seen[3].hidden_neurons,
                seen[3].restart,
                seen[3].network_count
            ),
            (4, 1, 4)
        );
        // A restart's result does not depend on the other networks of the run.
        let only = TrainConfig {
            hidden_sizes: vec![4],
            ..small_config(21)
        };
        let (_, r_only) = train_and_select(&train, &val, &only, |_| {}).expect("trains");
        assert_eq!(
            r_only.candidates[1].train_mse.to_bits(),
            ra.candidates[3].train_mse.to_bits()
        );
    }

    #[test]
    fn zeroed_groups_reach_training_and_the_model() {
        let train = thesis_like(60, 1, 0.01, 1.0);
        let config = TrainConfig {
            zeroed_groups: vec![
                DescriptorGroup::Edge,
                DescriptorGroup::Color,
                DescriptorGroup::Edge,
            ],
            ..small_config(3)
        };
        let (model, _) = train_and_select(&train, &train, &config, |_| {}).expect("trains");
        assert_eq!(model.net.mask.zeroed, [true, true, false, true, true]);
        assert_eq!(
            model.descriptors.zeroed_groups,
            [DescriptorGroup::Color, DescriptorGroup::Edge]
        );
        // The zeroed inputs have no influence on the output.
        let mut buf = model.net.buffers();
        let p1 = model.net.presence(&[0.0, 0.0, 0.1, 0.0, 0.0], &mut buf);
        let p2 = model.net.presence(&[9.0, -9.0, 0.1, 99.0, 1e9], &mut buf);
        assert_eq!(p1, p2);
    }

    #[test]
    fn bad_data_and_config_are_typed_errors() {
        let good = thesis_like(10, 1, 0.01, 1.0);
        let cfg = small_config(1);
        let run = |t: &Dataset, v: &Dataset, c: &TrainConfig| {
            train_and_select(t, v, c, |_| {}).map(|_| ())
        };
        let mut short = good.clone();
        short.targets.pop();
        assert!(matches!(
            run(&short, &good, &cfg),
            Err(TrainError::LengthMismatch {
                which: "training",
                ..
            })
        ));
        let mut nan = good.clone();
        nan.inputs[4][2] = f64::NAN;
        assert_eq!(
            run(&good, &nan, &cfg),
            Err(TrainError::NonFiniteInput {
                which: "validation",
                index: 4
            })
        );
        let mut big = good.clone();
        big.targets[3] = 1.5;
        assert!(matches!(
            run(&big, &good, &cfg),
            Err(TrainError::TargetOutOfRange { index: 3, .. })
        ));
        assert!(matches!(
            run(&Dataset::default(), &good, &cfg),
            Err(TrainError::TooFewSamples { .. })
        ));
        for bad in [
            TrainConfig {
                restarts: 0,
                ..cfg.clone()
            },
            TrainConfig {
                hidden_sizes: vec![4, 4],
                ..cfg.clone()
            },
            TrainConfig {
                learning_rate: f64::NAN,
                ..cfg.clone()
            },
            TrainConfig {
                momentum: 1.0,
                ..cfg.clone()
            },
        ] {
            assert!(matches!(
                run(&good, &good, &bad),
                Err(TrainError::Config(_))
            ));
        }
    }

    /// The thesis-scale run (16 restarts of hidden sizes 3 to 6 on 153 samples), printing
    /// every network and the time taken. `LR`, `MU`, `EPOCHS`, `PATIENCE` and `SEED` in the
    /// environment override the defaults, which is how those defaults were chosen.
    #[test]
    #[ignore = "measurement: cargo test --release -- --ignored --nocapture"]
    fn measure_thesis_scale_training() {
        let train = thesis_like(153, 1, 0.01, 1.0);
        let val = thesis_like(120, 2, 0.02, 1.4);
        let mut config = TrainConfig::thesis(7, settings());
        let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
        if let Some(v) = env("LR") {
            config.learning_rate = v;
        }
        if let Some(v) = env("MU") {
            config.momentum = v;
        }
        if let Some(v) = env("EPOCHS") {
            config.max_epochs = v as usize;
        }
        if let Some(v) = env("PATIENCE") {
            config.patience_epochs = v as usize;
        }
        if let Some(v) = env("SEED") {
            config.seed = v as u64;
        }
        let start = std::time::Instant::now();
        let (model, report) = train_and_select(&train, &val, &config, |p| {
            eprintln!(
                "h {} r {:2} epochs {:5} mse {:.3e} {:?}",
                p.hidden_neurons, p.restart, p.epochs, p.train_mse, p.stop
            )
        })
        .expect("trains");
        eprintln!("elapsed {:?}", start.elapsed());
        let stuck = report
            .candidates
            .iter()
            .filter(|c| c.train_mse > 0.01)
            .count();
        let mut good: Vec<f64> = report
            .candidates
            .iter()
            .filter(|c| c.train_mse <= 0.01)
            .map(|c| c.train_mse)
            .collect();
        good.sort_by(f64::total_cmp);
        eprintln!(
            "SUMMARY stuck {stuck} median-good {:?} best {:?}",
            good.get(good.len() / 2),
            good.first()
        );
        for c in &report.candidates {
            eprintln!(
                "h {} r {:2} train {:.3e} val {:.3e} slope {:.4} {} {} {}",
                c.hidden_neurons,
                c.restart,
                c.train_mse,
                c.validation_mse,
                c.slope_similarity,
                c.passed_train,
                c.passed_validation,
                c.selected
            );
        }
        eprintln!("{:?}", model.provenance);
    }
}
