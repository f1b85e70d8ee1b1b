//! Scalable Color Descriptor (SCD): a 256-bin HSV histogram, Haar-transformed and quantised,
//! exactly as the MPEG-7 XM (MPEG7FEX `ScalableColorExtraction.cpp`, `mpeg7.md` section 3)
//! computes it, plus the XM matching function (`ScalableColorSearch`: L1 on the coefficients).
//!
//! This module owns the whole SCD pipeline; perception (one descriptor per region of every
//! frame) and the `descriptors` command call [`ScdExtractor::extract`] / [`distance`].
//!
//! Pipeline: per pixel `color::hsv_xm`, binned 16 (H) x 4 (S) x 4 (V); each bin normalised to
//! 11 bits (`int(2047 count / total + 0.49999)`), compressed to 4 bits
//! (`int(15 (b / 818.8)^0.4 + 0.5)`, 15 above 818.8); the 255 unnormalised Haar sum/difference
//! steps in the XM's fixed pair order; read out in the XM `sorttab` order; offset and clamped by
//! `scalableColorQuantValues`. NumberOfBitplanesDiscarded is 0 (the XM default).
//!
//! XM quirks:
//! - 12 (hue branch: R > G = B lands in hue bin 15) is reproduced, through `color::hsv_xm`.
//! - 13 (MPEG7FEX with fewer than 256 coefficients drops pixels and transforms a truncated
//!   histogram) is deliberately fixed: all 256 coefficients are always computed; the scalable
//!   forms are prefixes of them ([`ScalableColor::truncated`], [`distance`] with [`NumCoeffs`]).
//! - 14 (libmpeg7 writes every pixel to `./test.txt`) is, of course, not reproduced.
//! - An empty view (the XM would divide 0 by 0) is described as an all-zero histogram, which
//!   yields the fixed descriptor `clamp(-offset[j])`; never NaN, never a panic.
//!
//! Fast path (exactly equal to the straightforward per-pixel `hsv_xm` + `pow` version kept in
//! the tests): the bin of a pixel is computed without the double-precision hue: in every XM
//! branch the hue fraction is `(mid - min) / (max - min)`, and the hue and saturation bins are
//! floors of integer quotients, evaluated branch-free in f32 so that the per-row loop
//! vectorises (see `bin_of`; an exhaustive test over all 2^24 colours proves equality with
//! `color::hsv_xm`). Bins are counted into four interleaved histograms; the 4-bit compression
//! of the 2048 possible 11-bit values is a table computed once.

use super::RgbView;
use std::sync::OnceLock;
use thiserror::Error;

/// Number of coefficients the extractor always computes (16 H x 4 S x 4 V bins).
pub const NUM_COEFFS: usize = 256;

/// Hue, saturation and value bins of the XM 16 x 4 x 4 HSV quantisation.
const HUE_BINS: usize = 16;

/// Number of pair operations of the Haar transform (a full binary tree over 256 leaves).
const HAAR_STEPS: usize = NUM_COEFFS - 1;

/// `NoBitsProBin = 11`: each bin is first normalised to 0..2047.
const BIN_SCALE: f64 = 2047.0;

/// The knee of the non-linear 4-bit compression: 40 % of 2047, written as the XM writes it.
const COMPRESS_KNEE: f64 = 40.0 * 2047.0 / 100.0;

/// The 4-bit compression's top value.
const COMPRESS_MAX: i32 = 15;

/// `scalableColorQuantValues[256][3]` of the XM (`Descriptors/ScalableColor.h`): per coefficient
/// in output order {offset, bits, max}, where max = 2^(bits-1) - 1. Generated from
/// `tests/fixtures/mpeg7-golden/tables/scd_quant_values.csv`; a test checks it against the CSV.
#[rustfmt::skip]
pub const QUANT_VALUES: [[i16; 3]; NUM_COEFFS] = [
    [217, 9, 255], [-71, 9, 255], [-27, 8, 127], [-54, 9, 255], [-8, 7, 63], [-14, 7, 63],
    [-22, 7, 63], [-29, 8, 127], [-6, 6, 31], [-13, 7, 63], [-11, 6, 31], [-22, 7, 63],
    [-9, 7, 63], [-14, 7, 63], [-19, 7, 63], [-22, 7, 63], [0, 4, 7], [-1, 5, 15],
    [0, 3, 3], [-2, 6, 31], [1, 5, 15], [-5, 6, 31], [0, 5, 15], [0, 7, 63],
    [2, 5, 15], [-2, 6, 31], [-2, 5, 15], [0, 7, 63], [3, 5, 15], [-5, 6, 31],
    [-1, 6, 31], [4, 7, 63], [0, 3, 3], [0, 3, 3], [0, 3, 3], [-1, 5, 15],
    [0, 3, 3], [0, 3, 3], [-1, 5, 15], [-2, 5, 15], [-1, 5, 15], [-1, 4, 7],
    [-1, 5, 15], [-3, 5, 15], [-1, 5, 15], [-2, 5, 15], [-4, 5, 15], [-5, 5, 15],
    [-1, 5, 15], [0, 3, 3], [-2, 5, 15], [-2, 5, 15], [-2, 5, 15], [-3, 5, 15],
    [-3, 5, 15], [0, 5, 15], [0, 5, 15], [0, 5, 15], [0, 5, 15], [2, 5, 15],
    [-1, 5, 15], [0, 5, 15], [3, 6, 31], [3, 5, 15], [0, 2, 1], [0, 2, 1],
    [0, 3, 3], [0, 4, 7], [0, 2, 1], [0, 2, 1], [0, 3, 3], [-1, 4, 7],
    [-1, 4, 7], [-1, 4, 7], [-2, 5, 15], [-1, 5, 15], [-2, 5, 15], [-2, 5, 15],
    [-2, 5, 15], [-1, 5, 15], [0, 3, 3], [0, 2, 1], [0, 3, 3], [-1, 4, 7],
    [0, 2, 1], [0, 3, 3], [-1, 4, 7], [-1, 5, 15], [-2, 5, 15], [-1, 4, 7],
    [-2, 5, 15], [-1, 5, 15], [-3, 5, 15], [-3, 5, 15], [-2, 5, 15], [0, 5, 15],
    [0, 3, 3], [0, 3, 3], [0, 3, 3], [-1, 4, 7], [0, 3, 3], [0, 3, 3],
    [-2, 5, 15], [-2, 5, 15], [-2, 5, 15], [-2, 4, 7], [-2, 5, 15], [-1, 5, 15],
    [-3, 5, 15], [-3, 5, 15], [-1, 5, 15], [0, 5, 15], [1, 4, 7], [0, 3, 3],
    [0, 4, 7], [-1, 4, 7], [0, 3, 3], [0, 4, 7], [-1, 4, 7], [0, 4, 7],
    [-1, 4, 7], [-1, 3, 3], [-1, 4, 7], [0, 4, 7], [-1, 5, 15], [0, 5, 15],
    [1, 5, 15], [-1, 5, 15], [0, 2, 1], [0, 2, 1], [0, 3, 3], [0, 3, 3],
    [0, 2, 1], [0, 2, 1], [0, 3, 3], [0, 3, 3], [0, 2, 1], [0, 2, 1],
    [0, 3, 3], [0, 4, 7], [0, 2, 1], [0, 2, 1], [0, 3, 3], [0, 3, 3],
    [0, 3, 3], [0, 2, 1], [0, 3, 3], [1, 4, 7], [0, 2, 1], [0, 3, 3],
    [-1, 4, 7], [1, 4, 7], [0, 3, 3], [0, 3, 3], [0, 3, 3], [0, 4, 7],
    [0, 3, 3], [0, 3, 3], [-1, 4, 7], [0, 4, 7], [0, 3, 3], [0, 2, 1],
    [0, 3, 3], [0, 3, 3], [0, 2, 1], [0, 2, 1], [0, 3, 3], [0, 3, 3],
    [0, 3, 3], [0, 2, 1], [0, 3, 3], [1, 4, 7], [0, 2, 1], [0, 3, 3],
    [0, 4, 7], [1, 4, 7], [0, 3, 3], [0, 2, 1], [0, 3, 3], [1, 5, 15],
    [0, 3, 3], [0, 3, 3], [-1, 5, 15], [2, 5, 15], [0, 3, 3], [0, 3, 3],
    [0, 3, 3], [0, 4, 7], [0, 3, 3], [0, 3, 3], [-1, 4, 7], [1, 5, 15],
    [0, 3, 3], [0, 2, 1], [0, 3, 3], [0, 3, 3], [0, 2, 1], [0, 3, 3],
    [0, 4, 7], [0, 4, 7], [0, 3, 3], [0, 2, 1], [0, 3, 3], [1, 4, 7],
    [0, 3, 3], [0, 3, 3], [-1, 5, 15], [1, 5, 15], [0, 3, 3], [0, 2, 1],
    [-1, 3, 3], [1, 5, 15], [0, 3, 3], [-1, 4, 7], [-1, 5, 15], [2, 5, 15],
    [0, 3, 3], [0, 3, 3], [0, 3, 3], [0, 4, 7], [0, 3, 3], [-1, 3, 3],
    [0, 4, 7], [1, 4, 7], [1, 3, 3], [0, 2, 1], [-1, 3, 3], [0, 3, 3],
    [0, 3, 3], [0, 3, 3], [0, 3, 3], [1, 4, 7], [0, 3, 3], [0, 2, 1],
    [-1, 3, 3], [0, 4, 7], [0, 3, 3], [0, 3, 3], [0, 4, 7], [1, 4, 7],
    [0, 3, 3], [0, 2, 1], [0, 3, 3], [0, 4, 7], [0, 3, 3], [-1, 3, 3],
    [0, 4, 7], [1, 4, 7], [0, 3, 3], [0, 3, 3], [0, 3, 3], [0, 3, 3],
    [0, 3, 3], [-1, 3, 3], [0, 3, 3], [-1, 4, 7],
];

/// How many of the 256 coefficients a scalable SCD keeps (the standard's five choices).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NumCoeffs {
    C16,
    C32,
    C64,
    C128,
    C256,
}

impl NumCoeffs {
    pub const ALL: [NumCoeffs; 5] = [
        NumCoeffs::C16,
        NumCoeffs::C32,
        NumCoeffs::C64,
        NumCoeffs::C128,
        NumCoeffs::C256,
    ];

    /// The number of coefficients.
    pub const fn count(self) -> usize {
        match self {
            NumCoeffs::C16 => 16,
            NumCoeffs::C32 => 32,
            NumCoeffs::C64 => 64,
            NumCoeffs::C128 => 128,
            NumCoeffs::C256 => 256,
        }
    }
}

/// Why a coefficient count was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum ScdError {
    #[error("SCD coefficient count {0} is not one of 16, 32, 64, 128, 256")]
    InvalidNumCoeffs(usize),
}

impl TryFrom<usize> for NumCoeffs {
    type Error = ScdError;

    fn try_from(n: usize) -> Result<Self, ScdError> {
        NumCoeffs::ALL
            .into_iter()
            .find(|c| c.count() == n)
            .ok_or(ScdError::InvalidNumCoeffs(n))
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScalableColor {
    /// The 256 signed coefficients in XM order.
    pub coeffs: [i16; NUM_COEFFS],
}

impl ScalableColor {
    /// The scalable form with `n` coefficients: the first `n` of the 256.
    pub fn truncated(&self, n: NumCoeffs) -> &[i16] {
        &self.coeffs[..n.count()]
    }
}

/// The XM Haar pair order (`tabelle[5][255]`), as flat matrix indices `h + 16 sv` of
/// (a, b); the step is `a <- a + b`, `b <- b - a`. Derived from the level rules of section 3.3;
/// a test checks it against `scd_haar_pairs.csv`.
pub const HAAR_PAIRS: [[u8; 2]; HAAR_STEPS] = haar_pairs();

/// The XM `sorttab`: output coefficient j is matrix cell `SORT_ORDER[j]` (index `h + 16 sv`).
/// Derived from the five groups of section 3.4; a test checks it against `scd_sorttab.csv`.
pub const SORT_ORDER: [u8; NUM_COEFFS] = sort_order();

const fn cell(h: usize, sv: usize) -> u8 {
    (h + HUE_BINS * sv) as u8
}

const fn haar_pairs() -> [[u8; 2]; HAAR_STEPS] {
    let mut p = [[0u8; 2]; HAAR_STEPS];
    let mut n = 0;
    // Level 128: hue pairs (2k, 2k+1) for every sv.
    let mut sv = 0;
    while sv < 16 {
        let mut k = 0;
        while k < 8 {
            p[n] = [cell(2 * k, sv), cell(2 * k + 1, sv)];
            n += 1;
            k += 1;
        }
        sv += 1;
    }
    // Level 64: saturation pairs (2m, 2m+1) for even h.
    let mut m = 0;
    while m < 8 {
        let mut h = 0;
        while h < 16 {
            p[n] = [cell(h, 2 * m), cell(h, 2 * m + 1)];
            n += 1;
            h += 2;
        }
        m += 1;
    }
    // Level 32: value pairs (x, x+4) for x in {0, 2, 8, 10} and even h.
    let xs = [0, 2, 8, 10];
    let mut xi = 0;
    while xi < 4 {
        let mut h = 0;
        while h < 16 {
            p[n] = [cell(h, xs[xi]), cell(h, xs[xi] + 4)];
            n += 1;
            h += 2;
        }
        xi += 1;
    }
    // Level 16: hue pairs (4k, 4k+2) for sv in {0, 2, 8, 10}.
    xi = 0;
    while xi < 4 {
        let mut k = 0;
        while k < 4 {
            p[n] = [cell(4 * k, xs[xi]), cell(4 * k + 2, xs[xi])];
            n += 1;
            k += 1;
        }
        xi += 1;
    }
    // Level 8: sv pairs (x, x+2) for x in {0, 8} and h = 0 mod 4.
    let mut x = 0;
    while x <= 8 {
        let mut h = 0;
        while h < 16 {
            p[n] = [cell(h, x), cell(h, x + 2)];
            n += 1;
            h += 4;
        }
        x += 8;
    }
    // Level 4: sv (0, 8) for h = 0 mod 4.
    let mut h = 0;
    while h < 16 {
        p[n] = [cell(h, 0), cell(h, 8)];
        n += 1;
        h += 4;
    }
    // Levels 2 and 1: hue (0, 4), (8, 12), then (0, 8) at sv = 0.
    p[n] = [cell(0, 0), cell(4, 0)];
    p[n + 1] = [cell(8, 0), cell(12, 0)];
    p[n + 2] = [cell(0, 0), cell(8, 0)];
    p
}

/// Which of the five read-out groups of section 3.4 the cell (h, sv) belongs to.
const fn sort_group(h: usize, sv: usize) -> usize {
    let sv_coarse = sv == 0 || sv == 2 || sv == 8 || sv == 10;
    if h % 2 == 1 {
        4
    } else if sv % 2 == 1 {
        3
    } else if !sv_coarse {
        2
    } else if h % 4 == 2 {
        1
    } else {
        0
    }
}

const fn sort_order() -> [u8; NUM_COEFFS] {
    let mut order = [0u8; NUM_COEFFS];
    let mut n = 0;
    let mut group = 0;
    while group < 5 {
        let mut v = 0;
        while v < NUM_COEFFS {
            if sort_group(v % HUE_BINS, v / HUE_BINS) == group {
                order[n] = v as u8;
                n += 1;
            }
            v += 1;
        }
        group += 1;
    }
    order
}

/// Tables shared by every extractor (they only depend on constants).
struct Tables {
    /// The 4-bit value of every 11-bit normalised bin value.
    compress: [u8; 2048],
}

fn tables() -> &'static Tables {
    static TABLES: OnceLock<Tables> = OnceLock::new();
    TABLES.get_or_init(|| Tables {
        compress: std::array::from_fn(|b| compress_bin(b as i32)),
    })
}

/// The XM non-linear 4-bit quantisation of one 11-bit bin value (`QuantizeHistogram`).
fn compress_bin(b: i32) -> u8 {
    let wert = b as f64;
    let q = if wert > COMPRESS_KNEE {
        COMPRESS_MAX
    } else {
        (COMPRESS_MAX as f64 * (wert / COMPRESS_KNEE).powf(0.4) + 0.5) as i32
    };
    q.clamp(0, COMPRESS_MAX) as u8
}

/// The XM 11-bit normalisation of one bin (`ComputeNormalizedHistogram`).
fn normalise_bin(count: u32, total: usize) -> usize {
    if total == 0 {
        return 0;
    }
    let b = (BIN_SCALE * count as f64 / total as f64 + 0.49999) as usize;
    b.min(2047)
}

/// `floor(q)` of a non-negative f32 quotient `q = a / b` of integers below 2^24 whose exact
/// value is either an integer or at least 6e-5 away from the next integer above (true for the
/// two quotients of [`bin_of`]): `q - 0.5 + 2^-16` rounded to nearest, by the 1.5 * 2^23 trick.
/// The f32 division is correctly rounded (error < 1e-6 here), so no integer is crossed. Written
/// this way (instead of `as i32`, which saturates and is scalar) the pixel loop vectorises.
#[inline(always)]
fn floor_quotient(q: f32) -> i32 {
    const ROUND_MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23, bit pattern 0x4B40_0000
    ((q + (1.0 / 65536.0 - 0.5) + ROUND_MAGIC).to_bits() as i32) - 0x4B40_0000
}

/// Histogram bin `Hq + 16 Sq + 64 Vq` of one pixel, equal to the one from `color::hsv_xm`
/// for all 2^24 colours (tested).
///
/// In every XM hue branch the fraction is `n / d` with `d = max - min`, `n = mid - min`, and
/// `h6 = base +- n / d`; so `Hq = floor(H / 16) = floor(85 num / (32 d))` with
/// `num = base d +- n` (exact rational; the XM's double rounding never moves a value across a
/// bin boundary, which the exhaustive test confirms). `Sq = floor(255 d / max) >> 6 =
/// floor(255 d / (64 max))`. `max = min` gives `num = 0` (branch 4 + f) and `max = 0` gives
/// `d = 0`, hence the `max(1)` guards.
#[inline(always)]
fn bin_of(r: u8, g: u8, b: u8) -> u8 {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = (max - min) as i16;
    let n = r as i16 + g as i16 + b as i16 - max as i16 - 2 * min as i16;
    // The XM branch nesting of section 3.1, as (base, fraction subtracted).
    let (base, minus) = if g > b {
        if r > g {
            (0i16, false)
        } else if b > r {
            (2, false)
        } else {
            (2, true)
        }
    } else if r > b {
        (6, true)
    } else if g > r {
        (4, true)
    } else {
        (4, false)
    };
    let num = base * d + if minus { -n } else { n };
    let hq = floor_quotient((num as f32 * 85.0) / (d.max(1) as f32 * 32.0));
    let sq = floor_quotient((d as f32 * 255.0) / (max.max(1) as f32 * 64.0));
    (hq + HUE_BINS as i32 * sq + 4 * HUE_BINS as i32 * (max >> 6) as i32) as u8
}

/// Reusable SCD extractor: shared tables plus scratch buffers.
pub struct ScdExtractor {
    tables: &'static Tables,
    /// Bin index of every pixel of the current row (computed in a vectorisable first pass).
    row_bins: Vec<u8>,
    /// Four interleaved histograms, so that runs of equal bins (flat regions) do not chain
    /// every increment on the previous one.
    counts: [[u32; NUM_COEFFS]; 4],
}

impl Default for ScdExtractor {
    fn default() -> Self {
        Self::new()
    }
}

impl ScdExtractor {
    pub fn new() -> Self {
        Self {
            tables: tables(),
            row_bins: Vec::new(),
            counts: [[0; NUM_COEFFS]; 4],
        }
    }

    /// The 256-bin HSV pixel counts of the view (before normalisation), indexed
    /// `Hq + 16 Sq + 64 Vq`.
    pub fn histogram(&mut self, view: &RgbView) -> [u32; NUM_COEFFS] {
        for c in self.counts.iter_mut() {
            c.fill(0);
        }
        self.row_bins.clear();
        self.row_bins.resize(view.width(), 0);
        let [c0, c1, c2, c3] = &mut self.counts;
        for y in 0..view.height() {
            for (bin, p) in self.row_bins.iter_mut().zip(view.row(y).chunks_exact(3)) {
                *bin = bin_of(p[0], p[1], p[2]);
            }
            let mut quads = self.row_bins.chunks_exact(4);
            for q in &mut quads {
                c0[q[0] as usize] += 1;
                c1[q[1] as usize] += 1;
                c2[q[2] as usize] += 1;
                c3[q[3] as usize] += 1;
            }
            for &bin in quads.remainder() {
                c0[bin as usize] += 1;
            }
        }
        std::array::from_fn(|i| c0[i] + c1[i] + c2[i] + c3[i])
    }

    pub fn extract(&mut self, view: &RgbView) -> ScalableColor {
        let counts = self.histogram(view);
        let total = view.len();
        let mut matrix: [i32; NUM_COEFFS] =
            std::array::from_fn(|i| self.tables.compress[normalise_bin(counts[i], total)] as i32);
        haar(&mut matrix);
        ScalableColor {
            coeffs: quantise(&matrix),
        }
    }
}

/// The XM `histo_3d_hirarch_5`: 255 unnormalised sum/difference steps in place.
fn haar(matrix: &mut [i32; NUM_COEFFS]) {
    for &[p1, p2] in HAAR_PAIRS.iter() {
        let (a, b) = (matrix[p1 as usize], matrix[p2 as usize]);
        matrix[p1 as usize] = a + b;
        matrix[p2 as usize] = b - a;
    }
}

/// Read-out in `sorttab` order, then offset and clamp (`hsv_hir_quant_lin_5`).
fn quantise(matrix: &[i32; NUM_COEFFS]) -> [i16; NUM_COEFFS] {
    std::array::from_fn(|j| {
        let [offset, _bits, max] = QUANT_VALUES[j];
        let v = matrix[SORT_ORDER[j] as usize] - offset as i32;
        v.clamp(-(max as i32), max as i32) as i16
    })
}

/// SCD of a view with a fresh extractor (the tables are shared, so this is cheap).
pub fn extract(view: &RgbView) -> ScalableColor {
    ScdExtractor::new().extract(view)
}

/// XM `ScalableColorSearch`: L1 over the first `n` coefficients. Both descriptors always hold
/// all 256, so any `n` is comparable; an arbitrary count is converted with
/// `NumCoeffs::try_from(usize)`, which refuses anything but 16, 32, 64, 128 and 256.
pub fn distance(a: &ScalableColor, b: &ScalableColor, n: NumCoeffs) -> f64 {
    a.truncated(n)
        .iter()
        .zip(b.truncated(n))
        .map(|(&x, &y)| (x as i32 - y as i32).unsigned_abs())
        .sum::<u32>() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{color, Region, RgbImage};
    use proptest::prelude::*;

    use crate::vision::golden::{self, IMAGES};

    fn read_csv(name: &str) -> Vec<Vec<String>> {
        let text = golden::read(&format!("tables/{name}"));
        text.lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(|s| s.trim().to_string()).collect())
            .collect()
    }

    fn csv_ints(name: &str) -> Vec<Vec<i32>> {
        read_csv(name)
            .into_iter()
            .map(|r| r.iter().map(|s| s.parse().unwrap()).collect())
            .collect()
    }

    // ---- naive reference: hsv_xm per pixel, pow per bin, the CSV tables as given ----

    fn naive_extract(view: &RgbView) -> ScalableColor {
        let mut hist = [0u64; 256];
        for p in view.pixels() {
            let (h, s, v) = color::hsv_xm(p);
            hist[(h as usize >> 4) + 16 * (s as usize >> 6) + 64 * (v as usize >> 6)] += 1;
        }
        let total = view.len();
        let mut m = [0i32; 256];
        for i in 0..256 {
            let b = if total == 0 {
                0.0
            } else {
                ((2047.0 * hist[i] as f64 / total as f64 + 0.49999) as i32).min(2047) as f64
            };
            let knee = 40.0 * 2047.0 / 100.0;
            m[i] = if b > knee {
                15
            } else {
                ((15.0 * (b / knee).powf(0.4) + 0.5) as i32).min(15)
            };
        }
        for row in csv_ints("scd_haar_pairs.csv") {
            let (i1, i2) = (
                (row[1] + 16 * row[2]) as usize,
                (row[3] + 16 * row[4]) as usize,
            );
            let (a, b) = (m[i1], m[i2]);
            m[i1] = a + b;
            m[i2] = b - a;
        }
        let sort = csv_ints("scd_sorttab.csv");
        let quant = csv_ints("scd_quant_values.csv");
        let mut coeffs = [0i16; 256];
        for j in 0..256 {
            let v = m[sort[j][1] as usize] - quant[j][1];
            coeffs[j] = v.clamp(-quant[j][3], quant[j][3]) as i16;
        }
        ScalableColor { coeffs }
    }

    fn naive_bin(p: [u8; 3]) -> usize {
        let (h, s, v) = color::hsv_xm(p);
        (h as usize >> 4) + 16 * (s as usize >> 6) + 64 * (v as usize >> 6)
    }

    // ---- tables ----

    #[test]
    fn quant_values_equal_the_csv() {
        let rows = csv_ints("scd_quant_values.csv");
        assert_eq!(rows.len(), 256);
        for (j, r) in rows.iter().enumerate() {
            assert_eq!(r[0], j as i32);
            let q = QUANT_VALUES[j];
            assert_eq!(
                [q[0] as i32, q[1] as i32, q[2] as i32],
                [r[1], r[2], r[3]],
                "{j}"
            );
            assert_eq!(q[2] as i32, (1 << (q[1] - 1)) - 1, "{j}");
        }
        let bits: i32 = QUANT_VALUES.iter().map(|q| q[1] as i32).sum();
        assert_eq!(bits, 1018);
    }

    #[test]
    fn haar_pairs_equal_the_csv() {
        let rows = csv_ints("scd_haar_pairs.csv");
        assert_eq!(rows.len(), HAAR_STEPS);
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r[0], i as i32);
            let want = [(r[1] + 16 * r[2]) as u8, (r[3] + 16 * r[4]) as u8];
            assert_eq!(HAAR_PAIRS[i], want, "step {i}");
        }
    }

    #[test]
    fn sort_order_equals_the_csv() {
        let rows = csv_ints("scd_sorttab.csv");
        assert_eq!(rows.len(), 256);
        for (j, r) in rows.iter().enumerate() {
            assert_eq!(r[0], j as i32);
            assert_eq!(SORT_ORDER[j] as i32, r[1], "coeff {j}");
        }
    }

    #[test]
    fn fast_bin_equals_hsv_xm_for_every_colour() {
        // All 2^24 colours: the table path must be the XM formula bit for bit.
        for r in 0..=255u8 {
            for g in 0..=255u8 {
                for b in 0..=255u8 {
                    let fast = bin_of(r, g, b) as usize;
                    if fast != naive_bin([r, g, b]) {
                        panic!("{r} {g} {b}: {fast} vs {}", naive_bin([r, g, b]));
                    }
                }
            }
        }
    }

    #[test]
    fn compress_table_equals_the_formula() {
        let t = tables();
        for b in 0..2048 {
            let knee = 40.0 * 2047.0 / 100.0;
            let bf = b as f64;
            let want = if bf > knee {
                15
            } else {
                ((15.0 * (bf / knee).powf(0.4) + 0.5) as i32).min(15)
            };
            assert_eq!(t.compress[b] as i32, want, "{b}");
        }
        assert_eq!(t.compress[0], 0);
        assert_eq!(t.compress[2047], 15);
    }

    // ---- conformance ----

    fn region_named(name: &str) -> Region {
        Region::from_name(name).expect("golden region name")
    }

    #[test]
    fn golden_descriptors_match_exactly() {
        let mut ex = ScdExtractor::new();
        let mut failures = Vec::new();
        for image in IMAGES {
            let (img, json) = golden::load(image);
            let regions = json["regions"].as_array().unwrap();
            assert_eq!(regions.len(), 6);
            for (reg, rj) in Region::ALL.into_iter().zip(regions) {
                assert_eq!(rj["region"].as_str().unwrap(), reg.name());
                let want: Vec<i16> = rj["scd"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_i64().unwrap() as i16)
                    .collect();
                let view = img.crop(reg.rect(img.width(), img.height()));
                let got = ex.extract(&view);
                assert_eq!(got, naive_extract(&view), "{image} {reg}: fast vs naive");
                if got.coeffs[..] != want[..] {
                    failures.push(format!("{image} {reg}"));
                }
            }
        }
        assert!(failures.is_empty(), "SCD differs from golden: {failures:?}");
    }

    #[test]
    fn golden_distances_match() {
        let text = golden::read("distances.csv");
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = header.iter().position(|h| *h == "scd256").unwrap();
        let mut cache = std::collections::HashMap::new();
        let mut ex = ScdExtractor::new();
        let mut describe = |image: &str, region: &str| -> ScalableColor {
            cache
                .entry((image.to_string(), region.to_string()))
                .or_insert_with(|| {
                    let (img, _) = golden::load(image);
                    let view = img.crop(region_named(region).rect(img.width(), img.height()));
                    ex.extract(&view)
                })
                .clone()
        };
        let mut rows = 0;
        for line in lines.filter(|l| !l.trim().is_empty()) {
            let f: Vec<&str> = line.split(',').collect();
            let want: f64 = f[col].parse().unwrap();
            let a = describe(f[0], f[1]);
            let b = describe(f[2], f[3]);
            let got = distance(&a, &b, NumCoeffs::C256);
            if want == 0.0 {
                assert!(got.abs() <= 1e-9, "{line}: {got}");
            } else {
                assert!(
                    ((got - want) / want).abs() <= 1e-6,
                    "{line}: {got} vs {want}"
                );
            }
            rows += 1;
        }
        assert_eq!(rows, 35);
    }

    // ---- API details ----

    #[test]
    fn num_coeffs_conversion() {
        for n in [16, 32, 64, 128, 256] {
            assert_eq!(NumCoeffs::try_from(n).unwrap().count(), n);
        }
        for n in [0, 1, 15, 17, 100, 255, 257, 512] {
            assert_eq!(NumCoeffs::try_from(n), Err(ScdError::InvalidNumCoeffs(n)));
        }
    }

    #[test]
    fn distance_is_a_prefix_l1() {
        let mut a = ScalableColor { coeffs: [0; 256] };
        let b = ScalableColor { coeffs: [0; 256] };
        a.coeffs[3] = -5;
        a.coeffs[20] = 7;
        a.coeffs[200] = 255;
        assert_eq!(distance(&a, &b, NumCoeffs::C16), 5.0);
        assert_eq!(distance(&a, &b, NumCoeffs::C32), 12.0);
        assert_eq!(distance(&a, &b, NumCoeffs::C128), 12.0);
        assert_eq!(distance(&a, &b, NumCoeffs::C256), 267.0);
    }

    #[test]
    fn tiny_and_empty_views_do_not_panic() {
        let img = RgbImage::from_fn(32, 32, |x, y| [x as u8 * 8, y as u8 * 8, 77]);
        let mut ex = ScdExtractor::new();
        for (w, h) in [(1, 1), (1, 32), (32, 1), (3, 5), (0, 0), (0, 5)] {
            let v = img.crop(crate::vision::Rect::new(0, 0, w, h));
            let d = ex.extract(&v);
            assert_eq!(d, naive_extract(&v), "{w}x{h}");
        }
        // The empty view is the all-zero histogram: clamp(-offset).
        let empty = ex.extract(&img.crop(crate::vision::Rect::new(40, 40, 4, 4)));
        let mut m = [0i32; 256];
        haar(&mut m);
        assert_eq!(m, [0; 256]);
        for (&c, &[off, _, max]) in empty.coeffs.iter().zip(QUANT_VALUES.iter()) {
            assert_eq!(c, (-off).clamp(-max, max));
        }
    }

    // ---- property tests ----

    /// Random images: flat, few-colour, noisy colour, noisy grey, and greys with the
    /// R > G = B hue quirk sprinkled in.
    fn arb_image(max_w: usize, max_h: usize) -> impl Strategy<Value = RgbImage> {
        (32..=max_w, 32..=max_h, 0u8..5, any::<u64>()).prop_map(|(w, h, kind, seed)| {
            let mut s = seed | 1;
            let mut next = move || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                s
            };
            let palette: Vec<[u8; 3]> = (0..4)
                .map(|_| {
                    let v = next();
                    [v as u8, (v >> 8) as u8, (v >> 16) as u8]
                })
                .collect();
            RgbImage::from_fn(w, h, |_, _| {
                let v = next();
                match kind {
                    0 => palette[0],
                    1 => palette[(v % 4) as usize],
                    2 => [v as u8, (v >> 8) as u8, (v >> 16) as u8],
                    3 => [v as u8; 3],
                    _ => [v as u8, (v >> 8) as u8, (v >> 8) as u8],
                }
            })
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        #[test]
        fn fast_equals_naive_and_outputs_are_in_range(img in arb_image(640, 480)) {
            let mut ex = ScdExtractor::new();
            for reg in Region::ALL {
                let view = img.crop(reg.rect(img.width(), img.height()));
                let d = ex.extract(&view);
                prop_assert_eq!(&d, &naive_extract(&view));
                for (&c, q) in d.coeffs.iter().zip(QUANT_VALUES.iter()) {
                    prop_assert!((c as i32).abs() <= q[2] as i32);
                }
                for n in NumCoeffs::ALL {
                    prop_assert_eq!(distance(&d, &d, n), 0.0);
                }
            }
            let whole = ex.extract(&img.view());
            let center = ex.extract(&img.crop(Region::Center.rect(img.width(), img.height())));
            for n in NumCoeffs::ALL {
                let dist = distance(&whole, &center, n);
                prop_assert!(dist.is_finite() && dist >= 0.0);
                prop_assert_eq!(dist, distance(&center, &whole, n));
            }
        }
    }
}
