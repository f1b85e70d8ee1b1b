//! Homogeneous Texture Descriptor (HTD): extraction and the XM matching function
//! (`docs/mpeg7.md` sections 0, 6, 7 and 8).
//!
//! This module owns the 62-value HTD (dc, std, 30 channel energies, 30 energy deviations, all
//! 8-bit) of a region's BT.601 luma image ([`color::luma_bt601`]) and the XM `HomoTextureSearch`
//! distance. The perception stage calls [`HtdExtractor::extract`] on the centre region every
//! frame (so the extractor keeps its FFT plans, kernel tables and scratch buffers across calls)
//! and the `descriptors` command calls it on all six regions.
//!
//! Two region modes ([`HtdMode`]):
//! - `Xm` is exactly the XM: the top-left 128x128 pixels of the region are described and smaller
//!   regions are refused (quirks 1 and 2 reproduced). The golden JSON and `distances.csv` use it.
//! - `Resample` (the default) resamples the whole region to 128x128 first, so every pixel counts
//!   and the 160x120 centre of a 320x240 frame has an HTD. Each axis is resampled on its own,
//!   pixel-centre aligned (output sample `X` sits at source coordinate
//!   `(X + 0.5) * len / 128 - 0.5`). An axis that grows or keeps its length (`len <= 128`) is
//!   interpolated linearly between the two nearest source pixels, clamped to the first/last
//!   pixel at the borders; an axis that shrinks (`len > 128`) is box-filtered instead: each output
//!   sample is the area-weighted mean of the source pixels its footprint `[X*s, (X+1)*s)`,
//!   `s = len / 128`, covers (fractional weights at both ends), because a plain bilinear
//!   downsample would skip pixels and alias. The resampled grey values stay in `f64` (no
//!   rounding back to 8 bits). A 128x128 region gives exactly the `Xm` result; any region from
//!   1x1 up is accepted (a 1x1 region is a flat 128x128 block).
//!
//! XM quirks (section 8): 1 and 2 reproduced in `Xm` mode and deliberately lifted in `Resample`
//! mode; 3 (the XM describes the green channel) deliberately replaced by BT.601 luma, as
//! section 0 decides; 4 (a flat image has non-zero channel energies because the zero-padded,
//! fractional-bin sampling leaks DC into r >= 1) reproduced, it is part of the values; 5 (static
//! C arrays) not applicable, the extractor owns its buffers. In the matching function the XM's
//! float (`f32`) dequantisation and normalisation are reproduced, and so is the "s" option's
//! double counting of the dc/std terms for the candidates that shift the reference rows; the
//! "rs" option follows the XM code, which does not add them a second time.
//!
//! Fast path. The spectrum is the 2-D DFT of the 128x128 block zero-padded to 384x384 and
//! rolled by (-64, -64), sampled bilinearly in polar coordinates. Instead of a full 384x384
//! complex FFT the extractor
//! - transforms only the 128 non-zero rows, two real rows packed into one complex transform and
//!   separated by Hermitian symmetry;
//! - transforms only the 191 columns of the half-plane `col >= 192` that the polar sampling
//!   reads (the other half mirrors a real input's spectrum and is never needed);
//! - computes each 384-point DFT of 128 consecutive non-zero inputs as three 128-point FFTs of
//!   twisted inputs (`F[3s + t] = FFT128(x_j w384^(t (j - 64)))[s]`), so no zeros are
//!   transformed;
//! - transforms and samples the columns in blocks of 8 that stay in cache, reads the spectrum
//!   through the fftshift index map instead of moving it, and takes the bilinear indices and
//!   weights of the 11340 polar samples from a table built in [`HtdExtractor::new`];
//! - uses that the 30 channel kernels are separable (angular x radial), so
//!   `sum t = sum_i A_m(i) sum_k G_n(k) P(i,k)` and
//!   `sum t^2 = sum_i A_m(i)^2 sum_k G_n(k)^2 P(i,k)^2` cost 10 radial sums per angle plus
//!   2 x 30 angular sums, skipping radial kernel values that are exactly 0.0 in `f64`.
//!
//! These are exact identities, but floating-point sums in another order are not bit-identical,
//! so what the tests prove against the naive reference (in the test module: a literal full
//! 384x384 FFT, fftshift, 180x64 array and per-channel sums of t and t^2, and a direct 2-D
//! evaluation of the resampling weights) is: the quantised 62-value descriptor is equal on
//! random images (flat, few-colour, smooth, noisy; both modes; sizes 1x1 up), and the
//! unquantised dc/std/energies/deviations agree to 1e-9 relative.

use super::color;
use super::RgbView;
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;
use thiserror::Error;

/// Side of the square block the XM describes.
pub const XM_BLOCK_PX: usize = 128;
const BLOCK_AREA_PX: usize = XM_BLOCK_PX * XM_BLOCK_PX;
/// Side of the zero-padded DFT grid (3 samples per 128-point bin).
const PAD_PX: usize = 3 * XM_BLOCK_PX;
/// Index of DC after fftshift.
const CENTRE: usize = PAD_PX / 2;
const N_ANGLES: usize = 180;
/// Columns of the polar array: k = 64 - r, r = 1..63 in 128-point bins; k = 0 stays 0.
const N_RADIAL_COLS: usize = 64;
const MAX_RADIUS_BINS: usize = 63;
/// Spectrum columns transformed and sampled together (9 x 384 complex = 54 KiB, so a block
/// stays in L1/L2 between its FFTs and its samples; 8 measured faster than 4, 16 or 32).
const COL_BLOCK: usize = 8;
/// Samples each channel average runs over (180 x 64, the always-zero column included).
const N_POLAR_SAMPLES: f64 = (N_ANGLES * N_RADIAL_COLS) as f64;
const RADIAL: usize = 5;
const ANGULAR: usize = 6;
const CHANNELS: usize = RADIAL * ANGULAR;
/// Number of values of a full-layer descriptor.
pub const HTD_LEN: usize = 2 + 2 * CHANNELS;

/// Radial kernel centres (index-domain shift) and bandwidths, n = 0 (lowest frequency) .. 4.
const RADIAL_SHIFT: [f64; RADIAL] = [2.0, 5.0, 11.0, 23.0, 47.0];
const RADIAL_BANDWIDTH: [f64; RADIAL] = [2.0, 4.0, 8.0, 16.0, 32.0];
/// Angular kernel shifts in degrees (centres at -0.5, 29.5, ..., 149.5 degrees).
const ANGULAR_VSHIFT: [i32; ANGULAR] = [90, 60, 30, 0, -30, -60];
/// Angular kernel FWHM is 30 degrees: sigma = 15 / sqrt(2 ln 2).
const ANGULAR_HALF_WIDTH_DEG: f64 = 15.0;

const DC_RANGE: (f64, f64) = (0.0, 255.0);
const STD_RANGE: (f64, f64) = (1.309462, 109.476530);

#[rustfmt::skip]
const MMAX: [[f64; ANGULAR]; RADIAL] = [
    [18.392888, 18.014313, 18.002143, 18.083845, 18.046575, 17.962099],
    [19.368960, 18.628248, 18.682786, 19.785603, 18.714615, 18.879544],
    [20.816939, 19.093605, 20.837982, 20.488190, 20.763511, 19.262577],
    [22.298871, 20.316787, 20.659550, 21.463502, 20.159304, 20.280403],
    [21.516125, 19.954733, 20.381041, 22.129800, 20.184864, 19.999331],
];
#[rustfmt::skip]
const MMIN: [[f64; ANGULAR]; RADIAL] = [
    [6.549734, 8.886816, 8.885367, 6.155831, 8.810013, 8.888925],
    [6.999376, 7.859269, 7.592031, 6.754764, 7.807377, 7.635503],
    [8.299334, 8.067422, 7.955684, 7.939576, 8.518458, 8.672599],
    [9.933642, 9.732479, 9.725933, 9.802238, 10.076958, 10.428015],
    [11.704927, 11.690975, 11.896972, 11.996963, 11.977944, 11.944282],
];
#[rustfmt::skip]
const DMAX: [[f64; ANGULAR]; RADIAL] = [
    [21.099482, 20.749788, 20.786944, 20.847705, 20.772294, 20.747129],
    [22.658359, 21.334119, 21.283285, 22.621111, 21.773690, 21.702166],
    [24.317046, 21.618960, 24.396872, 23.797967, 24.329333, 21.688523],
    [25.638742, 24.102725, 22.687910, 25.216958, 22.334769, 22.234942],
    [24.692990, 22.978804, 23.891302, 25.244315, 24.281915, 22.699811],
];
#[rustfmt::skip]
const DMIN: [[f64; ANGULAR]; RADIAL] = [
    [9.052970, 11.754891, 11.781252, 8.649997, 11.674788, 11.738701],
    [9.275178, 10.386329, 10.066189, 8.914539, 10.292868, 10.152977],
    [10.368594, 10.196313, 10.211122, 10.112823, 10.648101, 10.801070],
    [11.737487, 11.560674, 11.551509, 11.608201, 11.897524, 12.246614],
    [13.303207, 13.314553, 13.450340, 13.605001, 13.547492, 13.435994],
];

/// Matching normalisation constants (section 7).
const DC_NORM: f64 = 122.331353;
const STD_NORM: f64 = 51.314701;
#[rustfmt::skip]
const MMEAN: [[f64; ANGULAR]; RADIAL] = [
    [13.948462, 15.067986, 15.077915, 13.865536, 15.031283, 15.145633],
    [15.557970, 15.172251, 15.357618, 15.166167, 15.414601, 15.414378],
    [17.212408, 16.173027, 16.742651, 16.913837, 16.911480, 16.582123],
    [17.911104, 16.761711, 17.065447, 17.867548, 17.250889, 17.050728],
    [17.942741, 16.891190, 17.101770, 18.032434, 17.295305, 17.202160],
];
#[rustfmt::skip]
const DMEAN: [[f64; ANGULAR]; RADIAL] = [
    [16.544933, 17.845844, 17.849176, 16.484509, 17.803377, 17.928810],
    [18.054886, 17.617800, 17.862095, 17.627794, 17.935352, 17.887453],
    [19.771456, 18.512341, 19.240444, 19.410559, 19.373478, 18.962496],
    [20.192045, 18.763544, 19.202494, 20.098207, 19.399082, 19.032280],
    [19.857040, 18.514065, 18.831860, 19.984838, 18.971045, 18.863575],
];
const W_DC: f64 = 0.28;
const W_STD: f64 = 0.22;
const W_ENERGY: [f64; RADIAL] = [0.42, 1.00, 1.00, 0.08, 1.00];
const W_DEVIATION: [f64; RADIAL] = [0.32, 1.00, 1.00, 1.00, 1.00];

/// Which pixels of a region the HTD describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum HtdMode {
    /// Exactly the XM: the top-left 128x128 pixels; regions under 128x128 are refused.
    Xm,
    /// The whole region resampled to 128x128 (see the module doc); any non-empty region.
    #[default]
    Resample,
}

/// Why a region has no HTD.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum HtdError {
    #[error("region is {width}x{height}; the XM mode needs at least 128x128")]
    TooSmall { width: usize, height: usize },
    #[error("region is {width}x{height}, it has no pixels")]
    Empty { width: usize, height: usize },
}

/// A quantised HTD as the XM exchanges it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HomogeneousTexture {
    /// `[0]` dc, `[1]` std, `[2 + 6n + m]` energy, `[32 + 6n + m]` deviation of radial channel n
    /// (0 = lowest frequency) and angular channel m, 8 bits each.
    pub values: [u8; HTD_LEN],
    /// Full layer (deviations present). The extractor always produces full-layer descriptors;
    /// a base-layer descriptor (deviations 0) only matters to [`distance`], which ignores the
    /// deviation terms unless both sides are full layer, as the XM does.
    pub full_layer: bool,
}

/// The unquantised features behind a [`HomogeneousTexture`]: grey-level mean and population
/// standard deviation, and `ln(1 + x)` of each channel's mean energy and energy deviation.
#[derive(Clone, Debug, PartialEq)]
pub struct HtdFeatures {
    pub dc: f64,
    pub std: f64,
    /// Index 6n + m.
    pub energy: [f64; CHANNELS],
    /// Index 6n + m.
    pub deviation: [f64; CHANNELS],
}

impl HtdFeatures {
    /// Quantises to 8 bits per value with the XM ranges (section 6.5).
    pub fn quantise(&self) -> HomogeneousTexture {
        let mut values = [0u8; HTD_LEN];
        values[0] = quantise(self.dc, DC_RANGE.0, DC_RANGE.1);
        values[1] = quantise(self.std, STD_RANGE.0, STD_RANGE.1);
        for n in 0..RADIAL {
            for m in 0..ANGULAR {
                let c = ANGULAR * n + m;
                values[2 + c] = quantise(self.energy[c], MMIN[n][m], MMAX[n][m]);
                values[2 + CHANNELS + c] = quantise(self.deviation[c], DMIN[n][m], DMAX[n][m]);
            }
        }
        HomogeneousTexture {
            values,
            full_layer: true,
        }
    }
}

/// q = clamp(trunc((x - min) / (max - min) * 255), 0, 255). `as` truncates towards zero and
/// saturates, and a NaN (which the extractor never produces) would map to 0.
fn quantise(x: f64, min: f64, max: f64) -> u8 {
    let q = ((x - min) / (max - min) * 255.0) as i64;
    q.clamp(0, 255) as u8
}

/// Options of the XM matching function: "n" (both false, the default), "r", "s" and "rs".
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HtdMatch {
    /// "r": minimum over the 6 cyclic shifts of the angular channels within each radial row.
    pub rotation_invariant: bool,
    /// "s": minimum over radial shifts of 0..2 rows, on rows n = 2..4 only.
    pub scale_invariant: bool,
}

/// Radial kernel G_n(k) = exp(-1/2 (k + shift_n - 64.5)^2 / sigma_n^2)^2.
fn radial_kernel(n: usize, k: usize) -> f64 {
    let sigma = (RADIAL_BANDWIDTH[n] / 2.0) / (2.0 * std::f64::consts::LN_2).sqrt();
    let d = k as f64 + RADIAL_SHIFT[n] - 64.5;
    let g = (-0.5 * d * d / (sigma * sigma)).exp();
    g * g
}

/// Angular kernel A_m(i) = exp(-1/2 (((i + vshift_m) mod 180 - 89.5) / a)^2)^2, mod taken
/// non-negative.
fn angular_kernel(m: usize, i: usize) -> f64 {
    let a = ANGULAR_HALF_WIDTH_DEG / (2.0 * std::f64::consts::LN_2).sqrt();
    let wrapped = (i as i32 + ANGULAR_VSHIFT[m]).rem_euclid(N_ANGLES as i32);
    let x = (wrapped as f64 - 89.5) / a;
    let g = (-0.5 * x * x).exp();
    g * g
}

/// cos and sin of angle i degrees; theta = 0 is the vertical-frequency (row) axis.
fn angle_cos_sin(i: usize) -> (f64, f64) {
    let theta = (i as f64).to_radians();
    (theta.cos(), theta.sin())
}

/// Grid coordinate (fftshifted, DC at 192) of radius `r_bins` along a direction component.
#[inline]
fn polar_coord(r_bins: f64, dir: f64) -> f64 {
    CENTRE as f64 + 3.0 * r_bins * dir
}

/// The "lam-rac" weighting r^2 / 16 applied to |F|^2.
#[inline]
fn lam_rac(r_bins: f64) -> f64 {
    r_bins * r_bins / 16.0
}

/// Per-axis resampling taps, `taps` per output sample (shorter spans are padded with zero
/// weights, which add exactly nothing): output `o` is
/// `sum_j weights[o * taps + j] * src[starts[o] + j]`.
#[derive(Default)]
struct AxisTaps {
    taps: usize,
    starts: Vec<usize>,
    weights: Vec<f64>,
}

impl AxisTaps {
    /// Rebuilds the taps for a source of `len >= 1` samples (see the module doc).
    fn build(&mut self, len: usize) {
        let out_len = XM_BLOCK_PX;
        let scale = len as f64 / out_len as f64;
        // Upper bound of a box footprint's pixel count (a footprint of width s touches at most
        // ceil(s) + 1 pixels); 2 for linear interpolation.
        self.taps = if len <= out_len {
            2.min(len)
        } else {
            (scale.ceil() as usize + 1).min(len)
        };
        let taps = self.taps;
        self.starts.clear();
        self.weights.clear();
        self.weights.resize(out_len * taps, 0.0);
        for o in 0..out_len {
            // The natural span: first source index and its weights (at most `taps`).
            let (start, count) = if len <= out_len {
                // Linear interpolation, pixel-centre aligned, clamped at the borders.
                let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (len - 1) as f64);
                let x0 = (x.floor() as usize).min(len - 1);
                let frac = x - x0 as f64;
                let w = &mut self.weights[o * taps..(o + 1) * taps];
                if frac > 0.0 && x0 + 1 < len {
                    w[0] = 1.0 - frac;
                    w[1] = frac;
                } else {
                    w[0] = 1.0;
                }
                (x0, taps)
            } else {
                // Box filter over the footprint [o*s, (o+1)*s): area-weighted mean.
                let lo = o as f64 * scale;
                let hi = (o + 1) as f64 * scale;
                let start = (lo.floor() as usize).min(len - 1);
                let end = (hi.ceil() as usize).clamp(start + 1, len).min(start + taps);
                let w = &mut self.weights[o * taps..(o + 1) * taps];
                for (wj, j) in w.iter_mut().zip(start..end) {
                    let overlap = (hi.min((j + 1) as f64) - lo.max(j as f64)).max(0.0);
                    *wj = overlap / scale;
                }
                (start, taps)
            };
            // Keep the window inside the source: move it left and the weights right.
            let shift = (start + count).saturating_sub(len);
            if shift > 0 {
                let w = &mut self.weights[o * taps..(o + 1) * taps];
                w.rotate_right(shift);
            }
            self.starts.push(start - shift);
        }
    }

    /// Applies the taps to one source line.
    fn apply(&self, src: &[f64], out: &mut [f64]) {
        match self.taps {
            1 => self.apply_fixed::<1>(src, out),
            2 => self.apply_fixed::<2>(src, out),
            3 => self.apply_fixed::<3>(src, out),
            4 => self.apply_fixed::<4>(src, out),
            taps => {
                for ((d, &start), w) in out
                    .iter_mut()
                    .zip(&self.starts)
                    .zip(self.weights.chunks_exact(taps))
                {
                    *d = src[start..start + taps]
                        .iter()
                        .zip(w)
                        .map(|(s, w)| s * w)
                        .sum();
                }
            }
        }
    }

    fn apply_fixed<const T: usize>(&self, src: &[f64], out: &mut [f64]) {
        for ((d, &start), w) in out
            .iter_mut()
            .zip(&self.starts)
            .zip(self.weights.chunks_exact(T))
        {
            let s = &src[start..start + T];
            let mut acc = 0.0;
            for j in 0..T {
                acc += s[j] * w[j];
            }
            *d = acc;
        }
    }
}

/// Reusable state of the resampler (taps and the horizontally resampled rows).
#[derive(Default)]
struct Resampler {
    taps_x: AxisTaps,
    taps_y: AxisTaps,
    luma_row: Vec<f64>,
    /// `height x 128`: each source row resampled horizontally.
    rows: Vec<f64>,
}

impl Resampler {
    /// Resamples the view's luma to the 128x128 block `out` (row-major).
    fn resample(&mut self, view: &RgbView, out: &mut [f64]) {
        let (w, h) = (view.width(), view.height());
        self.taps_x.build(w);
        self.taps_y.build(h);
        self.rows.clear();
        self.rows.resize(h * XM_BLOCK_PX, 0.0);
        for (y, dst) in self.rows.chunks_exact_mut(XM_BLOCK_PX).enumerate() {
            self.luma_row.clear();
            self.luma_row.extend(
                view.row(y)
                    .chunks_exact(3)
                    .map(|p| color::luma_bt601([p[0], p[1], p[2]]) as f64),
            );
            self.taps_x.apply(&self.luma_row, dst);
        }
        let taps = self.taps_y.taps;
        for ((dst, &start), wts) in out
            .chunks_exact_mut(XM_BLOCK_PX)
            .zip(&self.taps_y.starts)
            .zip(self.taps_y.weights.chunks_exact(taps))
        {
            let first = &self.rows[start * XM_BLOCK_PX..(start + 1) * XM_BLOCK_PX];
            for (d, s) in dst.iter_mut().zip(first) {
                *d = s * wts[0];
            }
            for (j, &wt) in wts.iter().enumerate().skip(1) {
                let src = &self.rows[(start + j) * XM_BLOCK_PX..(start + j + 1) * XM_BLOCK_PX];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s * wt;
                }
            }
        }
    }
}

/// HTD extractor with its FFT plan, kernel tables and scratch buffers, built once.
pub struct HtdExtractor {
    pub mode: HtdMode,
    /// 128-point FFT: a 384-point DFT of 128 consecutive non-zero inputs is three 128-point
    /// FFTs of twisted inputs (see [`scatter_oversampled`]).
    fft: Arc<dyn Fft<f64>>,
    fft_scratch: Vec<Complex64>,
    /// `twist[t][j] = exp(-2 pi i t (j - 64) / 384)`, t = 1, 2 (t = 0 is 1).
    twist: [[Complex64; XM_BLOCK_PX]; 2],
    /// Where the 384-point DFT value u sits in an oversampled spectrum: `(u % 3) * 128 + u / 3`.
    perm: [u16; PAD_PX],
    /// The 128x128 grey block, row-major.
    block: Vec<f64>,
    /// 64 row DFTs of 384 values in the oversampled layout (`perm`): block rows 2j (real part)
    /// and 2j + 1 (imaginary part) of the padded, rolled array.
    row_spectra: Vec<Complex64>,
    /// `COL_BLOCK + 1` columns of the unshifted 2-D DFT, 384 values each in the oversampled
    /// layout (`perm`).
    col_block: Vec<Complex64>,
    /// Spectrum columns v = 0..n_cols (shifted col 192..) the sampling reads.
    n_cols: usize,
    /// Polar samples ordered by their left column x0 - 192.
    samples_by_col: Vec<PolarSample>,
    /// `samples_by_col[starts[b]..starts[b + 1]]` have x0 - 192 in block b.
    sample_block_starts: Vec<usize>,
    radial: [[f64; N_RADIAL_COLS]; RADIAL],
    radial_sq: [[f64; N_RADIAL_COLS]; RADIAL],
    /// k range where the kernel (resp. its square) is not exactly 0.0.
    radial_support: [(usize, usize); RADIAL],
    radial_sq_support: [(usize, usize); RADIAL],
    angular: [[f64; N_ANGLES]; ANGULAR],
    angular_sq: [[f64; N_ANGLES]; ANGULAR],
    /// P(theta_i, k), 180 x 64 row-major.
    power: Vec<f64>,
    resampler: Resampler,
}

impl std::fmt::Debug for HtdExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HtdExtractor")
            .field("mode", &self.mode)
            .finish_non_exhaustive()
    }
}

fn nonzero_support(kernel: &[f64]) -> (usize, usize) {
    let first = kernel
        .iter()
        .position(|&g| g != 0.0)
        .unwrap_or(kernel.len());
    let last = kernel
        .iter()
        .rposition(|&g| g != 0.0)
        .map_or(first, |l| l + 1);
    (first, last.max(first))
}

impl HtdExtractor {
    pub fn new(mode: HtdMode) -> Self {
        let fft = FftPlanner::<f64>::new().plan_fft_forward(XM_BLOCK_PX);
        let fft_scratch = vec![Complex64::default(); fft.get_inplace_scratch_len()];
        let mut twist = [[Complex64::default(); XM_BLOCK_PX]; 2];
        for (t, row) in twist.iter_mut().enumerate() {
            for (j, w) in row.iter_mut().enumerate() {
                let angle = -2.0
                    * std::f64::consts::PI
                    * ((t + 1) as f64)
                    * (j as f64 - (XM_BLOCK_PX / 2) as f64)
                    / PAD_PX as f64;
                let (sin, cos) = angle.sin_cos();
                *w = Complex64::new(cos, sin);
            }
        }
        let mut perm = [0u16; PAD_PX];
        for (u, slot) in perm.iter_mut().enumerate() {
            *slot = ((u % 3) * XM_BLOCK_PX + u / 3) as u16;
        }
        // Group the polar samples by the spectrum column they start in; the last column the
        // bilinear sampling touches decides how many columns of the DFT are computed.
        let mut samples_by_col = Vec::with_capacity(N_ANGLES * MAX_RADIUS_BINS);
        for i in 0..N_ANGLES {
            let (c, s) = angle_cos_sin(i);
            for r in 1..=MAX_RADIUS_BINS {
                let (y, x) = (polar_coord(r as f64, c), polar_coord(r as f64, s));
                let (y0, x0) = (y.floor(), x.floor());
                // sin >= 0 on 0..179 degrees: only the half-plane col >= 192 is read. The
                // fftshift is an index map: shifted (row, col) is unshifted
                // (row + 192 mod 384, col - 192); perm locates a row in the oversampled layout.
                let (row0, col0) = (y0 as usize, x0 as usize);
                samples_by_col.push(PolarSample {
                    frac_row: y - y0,
                    frac_col: x - x0,
                    u0: perm[(row0 + CENTRE) % PAD_PX],
                    u1: perm[(row0 + 1 + CENTRE) % PAD_PX],
                    col: (col0 - CENTRE) as u16,
                    out: (i * N_RADIAL_COLS + N_RADIAL_COLS - r) as u16,
                    lam_rac: lam_rac(r as f64),
                });
            }
        }
        samples_by_col.sort_by_key(|s| (s.col, s.out));
        let n_cols = samples_by_col.last().map_or(1, |s| s.col as usize + 2);
        let n_blocks = n_cols.div_ceil(COL_BLOCK);
        let mut sample_block_starts = vec![0; n_blocks + 1];
        for (blk, start) in sample_block_starts.iter_mut().enumerate() {
            *start = samples_by_col.partition_point(|s| (s.col as usize) < blk * COL_BLOCK);
        }
        let mut radial = [[0.0; N_RADIAL_COLS]; RADIAL];
        let mut radial_sq = [[0.0; N_RADIAL_COLS]; RADIAL];
        let mut radial_support = [(0, 0); RADIAL];
        let mut radial_sq_support = [(0, 0); RADIAL];
        for n in 0..RADIAL {
            for k in 0..N_RADIAL_COLS {
                radial[n][k] = radial_kernel(n, k);
                radial_sq[n][k] = radial[n][k] * radial[n][k];
            }
            radial_support[n] = nonzero_support(&radial[n]);
            radial_sq_support[n] = nonzero_support(&radial_sq[n]);
        }
        let mut angular = [[0.0; N_ANGLES]; ANGULAR];
        let mut angular_sq = [[0.0; N_ANGLES]; ANGULAR];
        for m in 0..ANGULAR {
            for i in 0..N_ANGLES {
                angular[m][i] = angular_kernel(m, i);
                angular_sq[m][i] = angular[m][i] * angular[m][i];
            }
        }
        Self {
            mode,
            fft,
            fft_scratch,
            twist,
            perm,
            block: vec![0.0; BLOCK_AREA_PX],
            row_spectra: vec![Complex64::default(); XM_BLOCK_PX / 2 * PAD_PX],
            col_block: vec![Complex64::default(); (COL_BLOCK + 1) * PAD_PX],
            n_cols,
            samples_by_col,
            sample_block_starts,
            radial,
            radial_sq,
            radial_support,
            radial_sq_support,
            angular,
            angular_sq,
            power: vec![0.0; N_ANGLES * N_RADIAL_COLS],
            resampler: Resampler::default(),
        }
    }

    /// The quantised full-layer HTD of the view's BT.601 luma.
    pub fn extract(&mut self, view: &RgbView) -> Result<HomogeneousTexture, HtdError> {
        Ok(self.extract_features(view)?.quantise())
    }

    /// The unquantised features (what [`Self::extract`] quantises).
    pub fn extract_features(&mut self, view: &RgbView) -> Result<HtdFeatures, HtdError> {
        self.load_block(view)?;
        Ok(self.describe_block())
    }

    /// Fills `self.block` with the 128x128 grey block of the view for the current mode.
    fn load_block(&mut self, view: &RgbView) -> Result<(), HtdError> {
        let (width, height) = (view.width(), view.height());
        if width == 0 || height == 0 {
            return Err(HtdError::Empty { width, height });
        }
        match self.mode {
            HtdMode::Xm => {
                if width < XM_BLOCK_PX || height < XM_BLOCK_PX {
                    return Err(HtdError::TooSmall { width, height });
                }
                for (y, dst) in self.block.chunks_exact_mut(XM_BLOCK_PX).enumerate() {
                    let src = &view.row(y)[..3 * XM_BLOCK_PX];
                    for (d, p) in dst.iter_mut().zip(src.chunks_exact(3)) {
                        *d = color::luma_bt601([p[0], p[1], p[2]]) as f64;
                    }
                }
            }
            HtdMode::Resample => self.resampler.resample(view, &mut self.block),
        }
        Ok(())
    }

    fn describe_block(&mut self) -> HtdFeatures {
        // Two passes: E[x^2] - dc^2 would cancel to rounding noise on flat blocks.
        let dc = self.block.iter().sum::<f64>() / BLOCK_AREA_PX as f64;
        let var =
            self.block.iter().map(|g| (g - dc) * (g - dc)).sum::<f64>() / BLOCK_AREA_PX as f64;
        let std = var.sqrt();
        self.polar_power();
        let (energy, deviation) = self.channel_features();
        HtdFeatures {
            dc,
            std,
            energy,
            deviation,
        }
    }

    /// Fills `self.power` with P(theta_i, k = 64 - r) = |F|^2 r^2 / 16, F the bilinearly
    /// interpolated 2-D DFT of the padded, rolled block.
    fn polar_power(&mut self) {
        self.row_pass();
        self.power.fill(0.0);
        // Column pass and sampling, one cache-sized block of spectrum columns at a time. Slot
        // 0 of the block buffer holds the last column of the previous block (the bilinear
        // sampling of a point in column x0 also reads x0 + 1).
        let n_blocks = self.sample_block_starts.len() - 1;
        for blk in 0..n_blocks {
            let first_col = blk * COL_BLOCK;
            let (fresh_from, fresh_to) = if blk == 0 {
                (0, (COL_BLOCK + 1).min(self.n_cols))
            } else {
                self.col_block
                    .copy_within(COL_BLOCK * PAD_PX..(COL_BLOCK + 1) * PAD_PX, 0);
                (first_col + 1, (first_col + COL_BLOCK + 1).min(self.n_cols))
            };
            self.column_pass(first_col, fresh_from, fresh_to);
            let samples = self.sample_block_starts[blk]..self.sample_block_starts[blk + 1];
            self.sample_block(first_col, samples);
        }
    }

    /// Row DFTs (384 points) of the 128 non-zero rows of the padded, rolled block, two real
    /// rows (2j in the real part, 2j + 1 in the imaginary part) per complex transform.
    fn row_pass(&mut self) {
        for (pair, buf) in self.row_spectra.chunks_exact_mut(PAD_PX).enumerate() {
            let re = &self.block[2 * pair * XM_BLOCK_PX..(2 * pair + 1) * XM_BLOCK_PX];
            let im = &self.block[(2 * pair + 1) * XM_BLOCK_PX..(2 * pair + 2) * XM_BLOCK_PX];
            for x in 0..XM_BLOCK_PX {
                scatter_oversampled(buf, x, Complex64::new(re[x], im[x]), &self.twist);
            }
        }
        self.fft
            .process_with_scratch(&mut self.row_spectra, &mut self.fft_scratch);
    }

    /// Column DFTs (384 points) of the unshifted spectrum columns `from..to` into block slots
    /// `from - first_col ..`. The row spectra are unpacked with Hermitian symmetry,
    /// A[v] = (Z[v] + conj Z[-v]) / 2 and B[v] = (Z[v] - conj Z[-v]) / 2i.
    fn column_pass(&mut self, first_col: usize, from: usize, to: usize) {
        if from >= to {
            return;
        }
        let slots = &mut self.col_block[(from - first_col) * PAD_PX..(to - first_col) * PAD_PX];
        for (col, v) in slots.chunks_exact_mut(PAD_PX).zip(from..to) {
            let (at_v, at_minus_v) = (
                self.perm[v] as usize,
                self.perm[(PAD_PX - v) % PAD_PX] as usize,
            );
            for (pair, z) in self.row_spectra.chunks_exact(PAD_PX).enumerate() {
                let zv = z[at_v];
                let zm = z[at_minus_v].conj();
                let sum = zv + zm;
                let diff = zv - zm;
                let a = Complex64::new(0.5 * sum.re, 0.5 * sum.im);
                // diff / 2i
                let b = Complex64::new(0.5 * diff.im, -0.5 * diff.re);
                scatter_oversampled(col, 2 * pair, a, &self.twist);
                scatter_oversampled(col, 2 * pair + 1, b, &self.twist);
            }
        }
        self.fft.process_with_scratch(slots, &mut self.fft_scratch);
    }

    /// Bilinear samples whose left column x0 - 192 lies in this block.
    fn sample_block(&mut self, first_col: usize, samples: std::ops::Range<usize>) {
        sample_polar(
            &self.col_block,
            first_col,
            &self.samples_by_col[samples],
            &mut self.power,
        );
    }

    /// ln(1 + mean) and ln(1 + deviation) of t = P A_m G_n per channel, by separable sums.
    fn channel_features(&self) -> ([f64; CHANNELS], [f64; CHANNELS]) {
        // Per angle: sum_k G_n(k) P(i,k) and sum_k G_n(k)^2 P(i,k)^2.
        let mut radial_sum = [[0.0; N_ANGLES]; RADIAL];
        let mut radial_sum_sq = [[0.0; N_ANGLES]; RADIAL];
        for (i, prow) in self.power.chunks_exact(N_RADIAL_COLS).enumerate() {
            for n in 0..RADIAL {
                let (lo, hi) = self.radial_support[n];
                radial_sum[n][i] = dot8(&prow[lo..hi], &self.radial[n][lo..hi], |p, g| p * g);
                let (lo, hi) = self.radial_sq_support[n];
                radial_sum_sq[n][i] = dot8(&prow[lo..hi], &self.radial_sq[n][lo..hi], |p, g2| {
                    (p * p) * g2
                });
            }
        }
        let mut energy = [0.0; CHANNELS];
        let mut deviation = [0.0; CHANNELS];
        for n in 0..RADIAL {
            for m in 0..ANGULAR {
                let sum_t = dot8(&self.angular[m], &radial_sum[n], |a, s| a * s);
                let sum_t_sq = dot8(&self.angular_sq[m], &radial_sum_sq[n], |a2, s| a2 * s);
                let (e, dev) = mean_and_deviation(sum_t, sum_t_sq);
                energy[ANGULAR * n + m] = e.ln_1p();
                deviation[ANGULAR * n + m] = dev.ln_1p();
            }
        }
        (energy, deviation)
    }
}

/// Places input `j` (block row or column j, at padded index j - 64 mod 384) of a 384-point DFT
/// whose only non-zero inputs are j = 0..127 into the three 128-point FFT inputs of `out`:
/// with u = 3s + t, `F[u] = sum_j x_j w384^(t (j - 64)) w128^(s (j - 64))`, and since
/// w128^(s k) depends only on k mod 128, input j goes to position (j + 64) mod 128 of FFT t,
/// twisted by `w384^(t (j - 64))`. After the FFTs, `out[perm[u]]` is F[u].
#[inline]
fn scatter_oversampled(
    out: &mut [Complex64],
    j: usize,
    x: Complex64,
    twist: &[[Complex64; XM_BLOCK_PX]; 2],
) {
    let dst = (j + XM_BLOCK_PX / 2) % XM_BLOCK_PX;
    out[dst] = x;
    out[XM_BLOCK_PX + dst] = x * twist[0][j];
    out[2 * XM_BLOCK_PX + dst] = x * twist[1][j];
}

/// One bilinear polar sample, precomputed in [`HtdExtractor::new`].
#[derive(Clone, Copy, Debug)]
struct PolarSample {
    frac_row: f64,
    frac_col: f64,
    /// Oversampled-layout index of the rows floor(y) and floor(y) + 1.
    u0: u16,
    u1: u16,
    /// Unshifted spectrum column of floor(x) (x0 - 192).
    col: u16,
    /// Index into the 180 x 64 polar array.
    out: u16,
    /// r^2 / 16.
    lam_rac: f64,
}

/// Bilinear polar samples of one block of spectrum columns (slot 0 = unshifted column
/// `first_col`), written as P(theta_i, 64 - r) = |F|^2 r^2 / 16.
fn sample_polar(cols: &[Complex64], first_col: usize, samples: &[PolarSample], power: &mut [f64]) {
    for s in samples {
        let c0 = (s.col as usize - first_col) * PAD_PX;
        let c1 = c0 + PAD_PX;
        let (u0, u1) = (s.u0 as usize, s.u1 as usize);
        let (fy, fx) = (s.frac_row, s.frac_col);
        let f = cols[c0 + u0] * ((1.0 - fy) * (1.0 - fx))
            + cols[c0 + u1] * (fy * (1.0 - fx))
            + cols[c1 + u0] * ((1.0 - fy) * fx)
            + cols[c1 + u1] * (fy * fx);
        power[s.out as usize] = f.norm_sqr() * s.lam_rac;
    }
}

/// `sum f(a[j], b[j])` with eight interleaved accumulators, so the compiler can keep them in
/// SIMD registers (a different summation order than a serial loop, covered by the tests'
/// tolerance).
#[inline]
fn dot8(a: &[f64], b: &[f64], f: impl Fn(f64, f64) -> f64) -> f64 {
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for j in 0..8 {
            acc[j] += f(x[j], y[j]);
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(&x, &y)| f(x, y)).sum();
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// e = sum t / 11520, dev = sqrt(sum t^2 / 11520 - e^2), the variance clamped at 0 against
/// rounding.
fn mean_and_deviation(sum_t: f64, sum_t_sq: f64) -> (f64, f64) {
    let e = sum_t / N_POLAR_SAMPLES;
    let dev = (sum_t_sq / N_POLAR_SAMPLES - e * e).max(0.0).sqrt();
    (e, dev)
}

/// One-shot extraction (plans the FFT each call; keep an [`HtdExtractor`] for repeated use).
pub fn extract(view: &RgbView, mode: HtdMode) -> Result<HomogeneousTexture, HtdError> {
    HtdExtractor::new(mode).extract(view)
}

/// XM `dequantization` then `Normalization`, in the XM's `f32` arithmetic: the step is a float,
/// `q * step` is a float product, the sum with the double minimum is stored as float, and the
/// division by the double constant is stored as float again.
fn dequantise_normalise(t: &HomogeneousTexture) -> [f32; HTD_LEN] {
    let value = |q: u8, (min, max): (f64, f64), norm: f64| -> f32 {
        let step = ((max - min) / 255.0) as f32;
        let v = (min + (q as f32 * step) as f64) as f32;
        (v as f64 / norm) as f32
    };
    let mut f = [0f32; HTD_LEN];
    f[0] = value(t.values[0], DC_RANGE, DC_NORM);
    f[1] = value(t.values[1], STD_RANGE, STD_NORM);
    for n in 0..RADIAL {
        for m in 0..ANGULAR {
            let c = ANGULAR * n + m;
            f[2 + c] = value(t.values[2 + c], (MMIN[n][m], MMAX[n][m]), MMEAN[n][m]);
            f[2 + CHANNELS + c] = value(
                t.values[2 + CHANNELS + c],
                (DMIN[n][m], DMAX[n][m]),
                DMEAN[n][m],
            );
        }
    }
    f
}

/// XM `fabs(float - float)`: the difference is taken in `f32`.
#[inline]
fn abs_diff(a: f32, b: f32) -> f64 {
    (a - b).abs() as f64
}

/// XM `HomoTextureSearch` distance of `reference` (the XM's database descriptor) and `query`.
/// Symmetric except with `scale_invariant`, whose candidates shift the query rows down (no
/// dc/std) or the reference rows down (dc/std counted a second time, an XM quirk).
/// Always finite and >= 0; `distance(x, x, _) == 0`.
pub fn distance(reference: &HomogeneousTexture, query: &HomogeneousTexture, opts: HtdMatch) -> f64 {
    let fr = dequantise_normalise(reference);
    let fq = dequantise_normalise(query);
    let flag = if reference.full_layer && query.full_layer {
        1.0
    } else {
        0.0
    };
    // Channel term of reference channel (nr, mr) against query channel (nq, mq), weighted by
    // the row n of the loop as in the XM.
    let term = |n: usize, nr: usize, mr: usize, nq: usize, mq: usize| -> f64 {
        let (cr, cq) = (ANGULAR * nr + mr, ANGULAR * nq + mq);
        W_ENERGY[n] * abs_diff(fr[2 + cr], fq[2 + cq])
            + flag * (W_DEVIATION[n] * abs_diff(fr[2 + CHANNELS + cr], fq[2 + CHANNELS + cq]))
    };
    let dc_std = W_DC * abs_diff(fr[0], fq[0]) + W_STD * abs_diff(fr[1], fq[1]);
    // Reference angular index for cyclic shift `i` (XM loops i = 6 down to 1; 6 is identity).
    let rot = |m: usize, i: usize| (m + ANGULAR - i) % ANGULAR;

    match (opts.rotation_invariant, opts.scale_invariant) {
        (false, false) => {
            let mut d = dc_std;
            for n in 0..RADIAL {
                for m in 0..ANGULAR {
                    d += term(n, n, m, n, m);
                }
            }
            d
        }
        (true, false) => {
            let mut min = f64::MAX;
            for i in (1..=ANGULAR).rev() {
                let mut t = 0.0;
                for n in 0..RADIAL {
                    for m in 0..ANGULAR {
                        t += term(n, n, rot(m, i), n, m);
                    }
                }
                min = min.min(t);
            }
            dc_std + min
        }
        (false, true) => {
            let mut min = f64::MAX;
            for i in 0..3 {
                let mut t = 0.0;
                for n in 2..RADIAL {
                    for m in 0..ANGULAR {
                        t += term(n, n, m, n - i, m);
                    }
                }
                min = min.min(t);
            }
            for i in 1..3 {
                // XM quirk: these candidates include the dc/std terms again.
                let mut t = dc_std;
                for n in 2..RADIAL {
                    for m in 0..ANGULAR {
                        t += term(n, n - i, m, n, m);
                    }
                }
                min = min.min(t);
            }
            dc_std + min
        }
        (true, true) => {
            let mut min = f64::MAX;
            for j in 0..3 {
                for i in (1..=ANGULAR).rev() {
                    let mut t = 0.0;
                    for n in 2..RADIAL {
                        for m in 0..ANGULAR {
                            t += term(n, n, rot(m, i), n - j, m);
                        }
                    }
                    min = min.min(t);
                }
            }
            for j in 1..3 {
                for i in (1..=ANGULAR).rev() {
                    let mut t = 0.0;
                    for n in 2..RADIAL {
                        for m in 0..ANGULAR {
                            t += term(n, n - j, rot(m, i), n, m);
                        }
                    }
                    min = min.min(t);
                }
            }
            dc_std + min
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{Rect, Region, RgbImage};
    use proptest::prelude::*;
    use rustfft::FftPlanner;

    use crate::vision::golden::{self, IMAGES};

    // ---------------------------------------------------------------- naive reference

    /// The spec taken literally: 384x384 zero pad, roll (-64, -64), full complex 2-D FFT,
    /// fftshift, bilinear polar sampling into a 180x64 array, per-channel sums of t and t^2.
    fn naive_features(block: &[f64]) -> HtdFeatures {
        assert_eq!(block.len(), BLOCK_AREA_PX);
        let n = PAD_PX;
        let mut pad = vec![Complex64::default(); n * n];
        for i in 0..XM_BLOCK_PX {
            for j in 0..XM_BLOCK_PX {
                // np.roll(pad, (-64, -64)): element (i, j) moves to (i - 64, j - 64) mod 384.
                let (p, q) = ((i + n - 64) % n, (j + n - 64) % n);
                pad[p * n + q] = Complex64::new(block[i * XM_BLOCK_PX + j], 0.0);
            }
        }
        let fft = FftPlanner::<f64>::new().plan_fft_forward(n);
        fft.process(&mut pad); // every row
        let mut transposed = vec![Complex64::default(); n * n];
        for p in 0..n {
            for q in 0..n {
                transposed[q * n + p] = pad[p * n + q];
            }
        }
        fft.process(&mut transposed); // every column
                                      // fftshift: DC to (192, 192). spectrum[u][v] = F[u - 192][v - 192].
        let mut spectrum = vec![Complex64::default(); n * n];
        for u in 0..n {
            for v in 0..n {
                let (su, sv) = ((u + n / 2) % n, (v + n / 2) % n);
                spectrum[su * n + sv] = transposed[v * n + u];
            }
        }
        let mut polar = vec![[0.0f64; N_RADIAL_COLS]; N_ANGLES];
        for (i, prow) in polar.iter_mut().enumerate() {
            let (c, s) = angle_cos_sin(i);
            for r in 1..=MAX_RADIUS_BINS {
                let rf = r as f64;
                let (y, x) = (polar_coord(rf, c), polar_coord(rf, s));
                let (y0, x0) = (y.floor() as usize, x.floor() as usize);
                let (fy, fx) = (y - y0 as f64, x - x0 as f64);
                let at = |yy: usize, xx: usize| spectrum[yy * n + xx];
                let f = at(y0, x0) * ((1.0 - fy) * (1.0 - fx))
                    + at(y0 + 1, x0) * (fy * (1.0 - fx))
                    + at(y0, x0 + 1) * ((1.0 - fy) * fx)
                    + at(y0 + 1, x0 + 1) * (fy * fx);
                prow[64 - r] = f.norm_sqr() * rf * rf / 16.0;
            }
        }
        let mut energy = [0.0; CHANNELS];
        let mut deviation = [0.0; CHANNELS];
        for nr in 0..RADIAL {
            for m in 0..ANGULAR {
                let (mut sum, mut sum_sq) = (0.0, 0.0);
                for (i, prow) in polar.iter().enumerate() {
                    for (k, &p) in prow.iter().enumerate() {
                        let t = p * angular_kernel(m, i) * radial_kernel(nr, k);
                        sum += t;
                        sum_sq += t * t;
                    }
                }
                let e = sum / 11520.0;
                let dev = (sum_sq / 11520.0 - e * e).max(0.0).sqrt();
                energy[6 * nr + m] = (1.0 + e).ln();
                deviation[6 * nr + m] = (1.0 + dev).ln();
            }
        }
        let mean = block.iter().sum::<f64>() / BLOCK_AREA_PX as f64;
        let var = block.iter().map(|g| (g - mean) * (g - mean)).sum::<f64>() / BLOCK_AREA_PX as f64;
        HtdFeatures {
            dc: mean,
            std: var.sqrt(),
            energy,
            deviation,
        }
    }

    /// Naive 2-D resampling: each output pixel evaluated from the per-axis weight functions of
    /// the module doc, without the separable tap tables.
    fn naive_axis_weight(len: usize, o: usize, j: usize) -> f64 {
        let s = len as f64 / 128.0;
        if len <= 128 {
            let x = ((o as f64 + 0.5) * s - 0.5).clamp(0.0, (len - 1) as f64);
            let x0 = x.floor() as usize;
            let frac = x - x0 as f64;
            if j == x0 {
                1.0 - frac
            } else if j == x0 + 1 && j < len {
                frac
            } else {
                0.0
            }
        } else {
            let (lo, hi) = (o as f64 * s, (o + 1) as f64 * s);
            (hi.min(j as f64 + 1.0) - lo.max(j as f64)).max(0.0) / s
        }
    }

    fn naive_block(view: &RgbView, mode: HtdMode) -> Vec<f64> {
        let gray = view.to_gray(color::luma_bt601);
        let mut out = vec![0.0; BLOCK_AREA_PX];
        for oy in 0..128 {
            for ox in 0..128 {
                out[oy * 128 + ox] = match mode {
                    HtdMode::Xm => gray.get(ox, oy) as f64,
                    HtdMode::Resample => {
                        let mut acc = 0.0;
                        for y in 0..gray.height {
                            let wy = naive_axis_weight(gray.height, oy, y);
                            if wy == 0.0 {
                                continue;
                            }
                            for x in 0..gray.width {
                                acc += wy
                                    * naive_axis_weight(gray.width, ox, x)
                                    * gray.get(x, y) as f64;
                            }
                        }
                        acc
                    }
                };
            }
        }
        out
    }

    // ---------------------------------------------------------------- helpers

    fn golden_image(name: &str) -> RgbImage {
        golden::load(name).0
    }

    fn golden_json(name: &str) -> serde_json::Value {
        golden::load(name).1
    }

    fn golden_htd(json: &serde_json::Value, region: &str) -> Option<HomogeneousTexture> {
        let r = json["regions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["region"] == region)
            .unwrap();
        r["htd"].as_array().map(|a| {
            let mut values = [0u8; HTD_LEN];
            assert_eq!(a.len(), HTD_LEN);
            for (v, x) in values.iter_mut().zip(a) {
                *v = x.as_u64().unwrap() as u8;
            }
            HomogeneousTexture {
                values,
                full_layer: true,
            }
        })
    }

    /// Small deterministic generator for random test images.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn byte(&mut self) -> u8 {
            (self.next() >> 32) as u8
        }
    }

    /// kind 0 flat, 1 few colours (blocks), 2 smooth texture, 3 noise, 4 grey noise.
    fn random_image(w: usize, h: usize, kind: u8, seed: u64) -> RgbImage {
        let mut rng = Rng(seed | 1);
        let flat = [rng.byte(), rng.byte(), rng.byte()];
        let palette: Vec<[u8; 3]> = (0..3)
            .map(|_| [rng.byte(), rng.byte(), rng.byte()])
            .collect();
        let (fx, fy) = (
            0.05 + (rng.byte() as f64) / 300.0,
            0.05 + (rng.byte() as f64) / 300.0,
        );
        let cell = 4 + (rng.byte() as usize % 29);
        RgbImage::from_fn(w, h, |x, y| match kind {
            0 => flat,
            1 => palette[(x / cell + 2 * (y / cell)) % 3],
            2 => {
                let v = 127.5 + 120.0 * ((x as f64 * fx).sin() * (y as f64 * fy).cos());
                let g = v as u8;
                [g, g.wrapping_add(30), 255 - g]
            }
            3 => [rng.byte(), rng.byte(), rng.byte()],
            _ => {
                let g = rng.byte();
                [g, g, g]
            }
        })
    }

    fn assert_features_close(fast: &HtdFeatures, naive: &HtdFeatures) {
        let close = |a: f64, b: f64, what: &str| {
            // Relative, with a floor of 1 (the values are logs and grey levels).
            let tol = 1e-9 * a.abs().max(b.abs()).max(1.0);
            assert!((a - b).abs() <= tol, "{what}: fast {a} naive {b}");
        };
        close(fast.dc, naive.dc, "dc");
        close(fast.std, naive.std, "std");
        for c in 0..CHANNELS {
            close(fast.energy[c], naive.energy[c], "energy");
            close(fast.deviation[c], naive.deviation[c], "deviation");
        }
    }

    const ALL_OPTS: [HtdMatch; 4] = [
        HtdMatch {
            rotation_invariant: false,
            scale_invariant: false,
        },
        HtdMatch {
            rotation_invariant: true,
            scale_invariant: false,
        },
        HtdMatch {
            rotation_invariant: false,
            scale_invariant: true,
        },
        HtdMatch {
            rotation_invariant: true,
            scale_invariant: true,
        },
    ];

    // ---------------------------------------------------------------- conformance

    #[test]
    fn xm_mode_matches_the_golden_descriptors() {
        let mut ex = HtdExtractor::new(HtdMode::Xm);
        for name in IMAGES {
            let img = golden_image(name);
            let json = golden_json(name);
            for region in Region::ALL {
                let rect = region.rect(img.width(), img.height());
                let got = ex.extract(&img.crop(rect));
                match golden_htd(&json, region.name()) {
                    None => assert_eq!(
                        got,
                        Err(HtdError::TooSmall {
                            width: rect.w,
                            height: rect.h
                        }),
                        "{name} {region}"
                    ),
                    Some(want) => {
                        let got = got.unwrap();
                        assert_eq!(got.values.to_vec(), want.values.to_vec(), "{name} {region}");
                    }
                }
            }
        }
    }

    #[test]
    fn naive_reference_matches_the_golden_descriptors() {
        for name in IMAGES {
            let img = golden_image(name);
            let want = golden_htd(&golden_json(name), "whole").unwrap();
            let got = naive_features(&naive_block(&img.view(), HtdMode::Xm)).quantise();
            assert_eq!(got.values.to_vec(), want.values.to_vec(), "{name}");
        }
    }

    #[test]
    fn distance_matches_the_golden_csv() {
        let text = golden::read("distances.csv");
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = header.iter().position(|&h| h == "htd").unwrap();
        let mut ex = HtdExtractor::new(HtdMode::Xm);
        let mut checked = 0;
        for line in lines {
            let f: Vec<&str> = line.split(',').collect();
            let descr = |img: &str, region: &str| golden_htd(&golden_json(img), region);
            let (a, b) = (descr(f[0], f[1]), descr(f[2], f[3]));
            let cell = f[col].trim();
            match (a, b) {
                (Some(a), Some(b)) => {
                    let want: f64 = cell.parse().unwrap();
                    let got = distance(&a, &b, HtdMatch::default());
                    let tol = if want == 0.0 { 1e-9 } else { 1e-6 * want.abs() };
                    assert!((got - want).abs() <= tol, "{line}: got {got}");
                    // Our own descriptors give the same values.
                    let mut region_of = |img: &str, reg: &str| {
                        let image = golden_image(img);
                        let r = Region::ALL.iter().find(|r| r.name() == reg).unwrap();
                        ex.extract(&image.crop(r.rect(image.width(), image.height())))
                            .unwrap()
                    };
                    let (oa, ob) = (region_of(f[0], f[1]), region_of(f[2], f[3]));
                    assert_eq!(distance(&oa, &ob, HtdMatch::default()), got);
                    checked += 1;
                }
                _ => assert!(cell.is_empty(), "{line}: HTD distance without descriptors"),
            }
        }
        assert!(checked >= 10, "only {checked} HTD distances checked");
    }

    // ---------------------------------------------------------------- behaviour

    #[test]
    fn flat_image_has_nonzero_energies_quirk_4() {
        let img = RgbImage::from_gray(128, 128, &[110; 128 * 128]).unwrap();
        let d = extract(&img.view(), HtdMode::Xm).unwrap();
        assert_eq!(d.values[0], 110);
        assert_eq!(d.values[1], 0);
        assert!(d.values[2..32].iter().any(|&e| e > 100), "{:?}", d.values);
    }

    #[test]
    fn only_the_top_left_block_counts_in_xm_mode() {
        let mut img = random_image(200, 150, 3, 7);
        let before = extract(&img.view(), HtdMode::Xm).unwrap();
        for y in 0..150 {
            for x in 0..200 {
                if x >= 128 || y >= 128 {
                    img.put_pixel(x, y, [0, 0, 0]);
                }
            }
        }
        assert_eq!(extract(&img.view(), HtdMode::Xm).unwrap(), before);
        let mut ex = HtdExtractor::new(HtdMode::Xm);
        let features = ex.extract_features(&img.view()).unwrap();
        img.put_pixel(127, 127, [255, 0, 255]);
        assert_ne!(ex.extract_features(&img.view()).unwrap(), features);
    }

    #[test]
    fn resample_of_a_128_block_is_the_xm_descriptor() {
        let img = random_image(128, 128, 2, 11);
        let mut xm = HtdExtractor::new(HtdMode::Xm);
        let mut rs = HtdExtractor::new(HtdMode::Resample);
        assert_eq!(
            xm.extract_features(&img.view()).unwrap(),
            rs.extract_features(&img.view()).unwrap()
        );
    }

    #[test]
    fn centre_of_a_camera_frame_has_a_resampled_htd() {
        let img = golden_image("texture_320x240");
        let centre = img.crop(Region::Center.rect(320, 240));
        let mut ex = HtdExtractor::new(HtdMode::default());
        let d = ex.extract(&centre).unwrap();
        assert!(d.full_layer);
        assert_eq!(
            HtdExtractor::new(HtdMode::Xm).extract(&centre),
            Err(HtdError::TooSmall {
                width: 160,
                height: 120
            })
        );
    }

    #[test]
    fn tiny_and_empty_regions() {
        let img = random_image(32, 32, 3, 5);
        let mut ex = HtdExtractor::new(HtdMode::Resample);
        for (w, h) in [(1, 1), (1, 8), (8, 1), (2, 3), (8, 8), (32, 32)] {
            let f = ex
                .extract_features(&img.crop(Rect::new(0, 0, w, h)))
                .unwrap();
            assert!(f.energy.iter().chain(&f.deviation).all(|x| x.is_finite()));
        }
        // A 1x1 region is a flat block of that pixel's luma.
        let one = ex.extract(&img.crop(Rect::new(3, 4, 1, 1))).unwrap();
        assert_eq!(one.values[0], color::luma_bt601(img.pixel(3, 4)));
        assert!(matches!(
            ex.extract(&img.crop(Rect::new(40, 0, 5, 5))),
            Err(HtdError::Empty { width: 0, .. })
        ));
    }

    /// The XM `GetDistance` loops transcribed with their flat indices (`n*6 + m + 2 - i`, ...).
    fn xm_literal_distance(r: &HomogeneousTexture, q: &HomogeneousTexture, o: HtdMatch) -> f64 {
        let (fr, fq) = (dequantise_normalise(r), dequantise_normalise(q));
        let flag = (r.full_layer && q.full_layer) as i32 as f64;
        let (wm, wd) = (W_ENERGY, W_DEVIATION);
        let d = |a: f32, b: f32| (a - b).abs() as f64;
        let mut distance = 0.28 * d(fr[0], fq[0]);
        distance += 0.22 * d(fr[1], fq[1]);
        let a = 6;
        match (o.rotation_invariant, o.scale_invariant) {
            (true, false) => {
                let mut min = f64::MAX;
                for i in (1..=6).rev() {
                    let mut t = 0.0;
                    for n in 0..5 {
                        for m in 0..6 {
                            let ri = if m >= i {
                                n * a + m + 2 - i
                            } else {
                                (n + 1) * a + m + 2 - i
                            };
                            let qi = n * a + m + 2;
                            t += wm[n] * d(fr[ri], fq[qi])
                                + flag * (wd[n] * d(fr[ri + 30], fq[qi + 30]));
                        }
                    }
                    if t < min {
                        min = t;
                    }
                }
                distance + min
            }
            (false, true) => {
                let mut min = f64::MAX;
                for i in 0..3 {
                    let mut t = 0.0;
                    for n in 2..5 {
                        for m in 0..6 {
                            let (ri, qi) = (n * a + m + 2, (n - i) * a + m + 2);
                            t += wm[n] * d(fr[ri], fq[qi])
                                + flag * (wd[n] * d(fr[ri + 30], fq[qi + 30]));
                        }
                    }
                    if t < min {
                        min = t;
                    }
                }
                for i in 1..3 {
                    let mut t = 0.28 * d(fr[0], fq[0]);
                    t += 0.22 * d(fr[1], fq[1]);
                    for n in 2..5 {
                        for m in 0..6 {
                            let (ri, qi) = ((n - i) * a + m + 2, n * a + m + 2);
                            t += wm[n] * d(fr[ri], fq[qi])
                                + flag * (wd[n] * d(fr[ri + 30], fq[qi + 30]));
                        }
                    }
                    if t < min {
                        min = t;
                    }
                }
                distance + min
            }
            (true, true) => {
                let mut min = f64::MAX;
                for j in 0..3 {
                    for i in (1..=6).rev() {
                        let mut t = 0.0;
                        for n in 2..5 {
                            for m in 0..6 {
                                let ri = if m >= i {
                                    n * a + m + 2 - i
                                } else {
                                    (n + 1) * a + m + 2 - i
                                };
                                let qi = (n - j) * a + m + 2;
                                t += wm[n] * d(fr[ri], fq[qi])
                                    + flag * (wd[n] * d(fr[ri + 30], fq[qi + 30]));
                            }
                        }
                        if t < min {
                            min = t;
                        }
                    }
                }
                for j in 1..3 {
                    for i in (1..=6).rev() {
                        let mut t = 0.0;
                        for n in 2..5 {
                            for m in 0..6 {
                                let ri = if m >= i {
                                    (n - j) * a + m + 2 - i
                                } else {
                                    (n + 1 - j) * a + m + 2 - i
                                };
                                let qi = n * a + m + 2;
                                t += wm[n] * d(fr[ri], fq[qi])
                                    + flag * (wd[n] * d(fr[ri + 30], fq[qi + 30]));
                            }
                        }
                        if t < min {
                            min = t;
                        }
                    }
                }
                distance + min
            }
            (false, false) => {
                for n in 0..5 {
                    for m in 0..6 {
                        let i = n * a + m + 2;
                        distance +=
                            wm[n] * d(fr[i], fq[i]) + flag * (wd[n] * d(fr[i + 30], fq[i + 30]));
                    }
                }
                distance
            }
        }
    }

    #[test]
    fn scale_option_follows_the_xm_loops_and_rotation_finds_a_cyclic_shift() {
        // Same channels, different dc: every option is the literal XM expression, and "s"
        // picks the unshifted candidate (channel part 0), so dc/std count once.
        let mut b = HomogeneousTexture {
            values: [0; HTD_LEN],
            full_layer: true,
        };
        for c in 0..CHANNELS {
            b.values[2 + c] = (37 * c % 251) as u8;
            b.values[32 + c] = (53 * c % 241) as u8;
        }
        let mut a = b.clone();
        a.values[0] = 200;
        let s = HtdMatch {
            rotation_invariant: false,
            scale_invariant: true,
        };
        for opts in ALL_OPTS {
            assert_eq!(distance(&a, &b, opts), xm_literal_distance(&a, &b, opts));
        }
        // Equal channels: the unshifted candidate is 0, dc/std once.
        let dc_std = distance(&a, &b, HtdMatch::default());
        assert_eq!(distance(&a, &b, s), dc_std);
        // Rotation: a cyclic angular shift of every row (same q per channel) costs only the
        // differences of the per-channel dequantisation ranges, far below the plain distance.
        let mut c = b.clone();
        for n in 0..RADIAL {
            for m in 0..ANGULAR {
                c.values[2 + 6 * n + (m + 2) % 6] = b.values[2 + 6 * n + m];
                c.values[32 + 6 * n + (m + 2) % 6] = b.values[32 + 6 * n + m];
            }
        }
        let r = HtdMatch {
            rotation_invariant: true,
            scale_invariant: false,
        };
        assert!(distance(&c, &b, r) < 0.5 * distance(&c, &b, HtdMatch::default()));
    }

    #[test]
    fn base_layer_ignores_deviations() {
        let a = HomogeneousTexture {
            values: [0; HTD_LEN],
            full_layer: false,
        };
        let mut b = a.clone();
        b.values[40] = 200;
        b.full_layer = true;
        assert_eq!(distance(&a, &b, HtdMatch::default()), 0.0);
        let full = HomogeneousTexture {
            full_layer: true,
            ..a
        };
        assert!(distance(&full, &b, HtdMatch::default()) > 0.0);
    }

    // ---------------------------------------------------------------- properties

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]

        /// Fast extractor == naive reference: same quantised descriptor, features to 1e-9.
        #[test]
        fn fast_path_equals_naive_reference(
            w in 1usize..330,
            h in 1usize..250,
            kind in 0u8..5,
            seed in any::<u64>(),
            xm in any::<bool>(),
        ) {
            let (w, h) = if xm { (w.max(128), h.max(128)) } else { (w, h) };
            let img = random_image(w.max(32), h.max(32), kind, seed);
            let view = img.crop(Rect::new(0, 0, w, h));
            let mode = if xm { HtdMode::Xm } else { HtdMode::Resample };
            let mut ex = HtdExtractor::new(mode);
            let fast = ex.extract_features(&view).unwrap();
            let block = naive_block(&view, mode);
            for (a, b) in ex.block.iter().zip(&block) {
                prop_assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "block {a} {b}");
            }
            let naive = naive_features(&block);
            assert_features_close(&fast, &naive);
            prop_assert_eq!(fast.quantise().values.to_vec(), naive.quantise().values.to_vec());
            // The extractor is reusable: a second call gives the same bits.
            prop_assert_eq!(ex.extract_features(&view).unwrap(), fast);
        }

        /// The distance equals the literal transcription of the XM loops for every option.
        #[test]
        fn distance_equals_the_xm_loops(
            a in proptest::collection::vec(any::<u8>(), HTD_LEN),
            b in proptest::collection::vec(any::<u8>(), HTD_LEN),
            full_a in any::<bool>(),
            full_b in any::<bool>(),
        ) {
            let mk = |v: &[u8], full| {
                let mut values = [0u8; HTD_LEN];
                values.copy_from_slice(v);
                HomogeneousTexture { values, full_layer: full }
            };
            let (a, b) = (mk(&a, full_a), mk(&b, full_b));
            for opts in ALL_OPTS {
                prop_assert_eq!(distance(&a, &b, opts), xm_literal_distance(&a, &b, opts));
            }
        }

        /// Any view size: no panic, finite features, distances finite, >= 0, d(x, x) = 0.
        #[test]
        fn robust_on_any_frame(
            w in 32usize..641,
            h in 32usize..481,
            kind in 0u8..5,
            seed in any::<u64>(),
        ) {
            let img = random_image(w, h, kind, seed);
            let mut rs = HtdExtractor::new(HtdMode::Resample);
            let mut xm = HtdExtractor::new(HtdMode::Xm);
            let mut descriptors = Vec::new();
            for region in Region::ALL {
                let rect = region.rect(w, h);
                let view = img.crop(rect);
                let f = rs.extract_features(&view).unwrap();
                prop_assert!(f.dc.is_finite() && f.std.is_finite());
                prop_assert!(f.energy.iter().chain(&f.deviation).all(|x| x.is_finite() && *x >= 0.0));
                descriptors.push(f.quantise());
                match xm.extract(&view) {
                    Ok(d) => {
                        prop_assert!(rect.w >= 128 && rect.h >= 128);
                        descriptors.push(d);
                    }
                    Err(e) => prop_assert_eq!(e, HtdError::TooSmall { width: rect.w, height: rect.h }),
                }
            }
            for a in &descriptors {
                for opts in ALL_OPTS {
                    prop_assert_eq!(distance(a, a, opts), 0.0);
                    for b in &descriptors {
                        let d = distance(a, b, opts);
                        prop_assert!(d.is_finite() && d >= 0.0);
                    }
                }
            }
        }
    }
}
