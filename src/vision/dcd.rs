//! Dominant Color Descriptor (DCD): extraction (XM `DominantColorExtraction`) and matching
//! (XM `DominantColorSearch`), value for value as `docs/mpeg7.md` sections 2 and 7 specify.
//!
//! The perception stage calls [`DcdExtractor::extract_frame`] every frame for the 320x240
//! whole frame and its 160x120 centre (without spatial coherency), and the `descriptors`
//! command calls [`DcdExtractor::extract`] on the six regions; the
//! network compares descriptors with [`distance`]. The module owns the generalised Lloyd
//! clustering with splitting, the agglomerative merge, the quantisation to the MPEG-7 binary
//! ranges, the spatial coherency and the XM matching functions.
//!
//! Decisions and XM quirks (mpeg7.md sections 0 and 8):
//! - Pure-colour failure (quirk 6): fixed as XM-2015 does it: the Lloyd loop stops when the
//!   distortion is exactly 0, an empty cluster is removed (and the loop ends, as in XM-2015)
//!   instead of being reset to black, so no phantom colour and no NaN can appear; colours
//!   whose quantised percentage is 0 are then dropped, as MPEG7FEX and the golden JSON do.
//! - Reproduced: weights divided by the region area (7; there is no mask here, so this equals
//!   XM-2015's mask count); the split divides by the weights of the previous centroid pass
//!   (8); colours stay in cluster creation order (9); the spatial-coherency neighbourhood
//!   wraps across rows and is only bounds-checked on the linear index (10); matching
//!   dequantises to bin corners (index·8) and scales by 1e9 as XM-2015 (11); percentages use
//!   MPEG7FEX's 31.99999 and the counts of the final centroid pass (2.2 step 6); `i == 0`
//!   always splits, even when `max_colors` is 1 (so at most `max(max_colors, 2)` colours).
//! - Deliberate numeric deviation, invisible in the golden data: each pixel's L*u*v* (the
//!   XM's f32 values) is put on a fixed-point grid of 2^-32 (exact for every |value| >=
//!   2^-9, otherwise rounded by at most 1.2e-10), and centroids, distortions and variances are
//!   computed exactly in integers (the mean is rounded to the grid) instead of the XM's f32
//!   running sums, whose result depends on pixel order. This is what makes the fast path
//!   exact (see below) and it changes nothing in the 30 golden regions.
//! - Matching with variance is clamped at 0 (it can round slightly negative for identical
//!   descriptors).
//! - The distance of a descriptor to an identical one is exactly 0 (a deviation). The XM
//!   value is not: without variance it is `sqrt|Σ_{i≠j, d_ij<Td} 2(1-d_ij/dmax)p_i p_j|`,
//!   non-zero when two dequantised colours of `x` lie within √255 of each other, and otherwise
//!   up to 3.5e-4 (3.5e5 after scaling) because the XM squares the f32 percentages in f32
//!   before the square root. For every pair of different descriptors the XM formula is kept
//!   as it is; the golden data's one identical pair (flat green, centre vs whole) is 0 either
//!   way.
//!
//! Fast path (same bits as the per-pixel reference in the tests, proven by proptest):
//! - identical colours are grouped by an LSD radix sort of their packed RGB, and runs of
//!   equal keys are found without a branch per pixel; the distinct colours' L*u*v* comes
//!   from a cache (4-way set-associative, exact `rgb_to_luv` values) kept across calls.
//!   [`DcdExtractor::extract_frame`] sorts the whole frame once with an "inside the centre"
//!   bit in the key and so gets the colours of the frame and of its centre from one sort and
//!   one conversion;
//! - the distinct colours are then put in the Morton order of their L*u*v* (8 bits per
//!   component on one scale), so that the filtering tree below, which splits on bits of that
//!   order, has compact L*u*v* boxes: a third of the work of the RGB order on the rendered
//!   scene;
//! - cluster sums are exact integers (first and second moments per component), so
//!   distortion, split variances and final variances are O(K) and independent of the order
//!   in which pixels are added: sums over tree nodes equal the per-pixel sums bit for bit;
//! - every assignment pass is the "filtering" k-means of Kanungo et al. (2002): a binary tree
//!   over that order (one bit of the L*u*v* Morton code per split, leaves of up to 64
//!   colours) keeps each node's L*u*v* box and exact moments; the candidate centroids are
//!   pushed down and a candidate is pruned where another is nearer for the whole box (linear
//!   corner test with a margin above the f64 rounding), a node left with one candidate
//!   contributes its moments in O(1), and leaf colours are evaluated exactly (same `dist2`,
//!   strict `<`, lowest index on ties) over the remaining candidates, which are the only ones
//!   that can win. No per-pixel assignment is kept: nothing downstream needs it.
//! - spatial coherency is computed only when asked for ([`DcdParams::spatial_coherency`]);
//!   its colour tests reuse the tree's leaf boxes (a leaf entirely inside or outside the
//!   √255 ball needs no per-colour test). Without it the result is the same except for the
//!   coherency value 0.
// Index loops over the 3 components and the 8 cluster lanes mirror the XM code and keep
// several parallel arrays in step; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

use super::color::{luv_to_rgb, rgb_to_luv};
use super::{Rect, RgbView};

pub mod fast;
pub mod xm_f32;

/// Extraction settings.
#[derive(Clone, Copy, Debug)]
pub struct DcdParams {
    /// MaximumDCNumber (XM default 8), clamped to 1..=8.
    pub max_colors: usize,
    /// Compute the 5-bit spatial coherency (MPEG7FEX default: on).
    pub spatial_coherency: bool,
}

impl Default for DcdParams {
    fn default() -> Self {
        Self {
            max_colors: 8,
            spatial_coherency: true,
        }
    }
}

/// One dominant colour, quantised as the MPEG-7 binary form.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DominantColorEntry {
    /// Percentage 0..31.
    pub percentage: u8,
    /// 5-bit RGB bin index per channel (rgb >> 3).
    pub color: [u8; 3],
    /// Variance bit per LUV component.
    pub variance: [u8; 3],
}

#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct DominantColor {
    /// Colours in cluster creation order; colours with percentage 0 are dropped.
    pub colors: Vec<DominantColorEntry>,
    /// 5-bit spatial coherency; 0 = not computed.
    pub spatial_coherency: u8,
}

/// Matching options.
#[derive(Clone, Copy, Debug, Default)]
pub struct DcdMatch {
    /// Gaussian-mixture distance with variances reconstructed as 60/90 (XM default when both
    /// descriptors carry variances). Not square-rooted; clamped at 0.
    pub variance: bool,
    /// Weight by the spatial coherency difference when both SC values are non-zero:
    /// 0.3/0.7 without variance, 0.6/0.4 (XM-2015) with variance.
    pub spatial_coherency: bool,
}

/// Unquantised extraction result, for information and tests.
#[derive(Clone, Debug, PartialEq)]
pub struct DcdRaw {
    /// Centroids in L*u*v* (f32), creation order, empty clusters removed.
    pub luv: Vec<[f32; 3]>,
    /// Centroids converted back to RGB 0..255 (XM `luv2rgb`).
    pub rgb: Vec<[u8; 3]>,
    /// Pixel counts of the final centroid pass.
    pub counts: Vec<u64>,
    /// count / pixels, as the XM's f32 weights.
    pub weights: Vec<f32>,
    /// Per-component L*u*v* variances.
    pub variances: Vec<[f64; 3]>,
    /// 5-bit spatial coherency (0 when not computed).
    pub spatial_coherency: u8,
}

impl DcdRaw {
    fn empty() -> Self {
        Self {
            luv: vec![],
            rgb: vec![],
            counts: vec![],
            weights: vec![],
            variances: vec![],
            spatial_coherency: 0,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Constants of the XM (DominantColorExtraction.cpp, DominantColorSearch.cpp)

const EPSGLOB: f64 = 0.01;
const EPSSPLT: f64 = 0.02;
const DCNMAX: usize = 8;
/// `float splfct = SPLFCT`: the split factor is an f32 0.1 promoted to double.
const SPLFCT: f64 = 0.1f32 as f64;
const DSTMIN: f64 = 255.0;
const VARTHR: f64 = 50.0;
/// MPEG7FEX percentage scale (XM-2015 uses 31.9999).
const PCT_SCALE: f64 = 31.99999;
/// `Td2` of DominantColorSearch.
const TD2: f64 = 255.0;
const VAR_RECL: f32 = 60.0;
const VAR_RECH: f32 = 90.0;

/// L*u*v* values live on a fixed-point grid of 2^-32 so that cluster sums are exact integers.
const GRID: f64 = 4_294_967_296.0;
/// 2^-64: squared grid units to L*u*v*².
const GRID2_INV: f64 = 1.0 / (GRID * GRID);
/// Sets of the 4-way L*u*v* cache by default (2^16 sets, 256K colours, 4 MiB). A noisy
/// camera shows many more colours over a few frames than in one: the thesis' video C has 41K
/// per frame and misses 15.2K of them per frame with 1 MiB, 4.0K with 2 MiB and 0.9K with
/// 4 MiB (a lookup that goes past L2 still costs less than `rgb_to_luv`). The cache holds
/// exact values, so its size changes the speed, never a descriptor
/// ([`DcdExtractor::with_cache_bits`]).
pub const CACHE_BITS: u32 = 16;
/// Smallest cache [`DcdExtractor::with_cache_bits`] makes (2^8 sets, 16 KiB).
pub const MIN_CACHE_BITS: u32 = 8;
/// Ways per set: with 2 ways the colours of sets that overflow miss again every frame (first
/// in, first out); on the simulator's scene (24K colours, 1 MiB) 4 ways miss 1251 colours per
/// frame where 2 ways miss 3453.
const CACHE_WAYS: usize = 4;

/// f32 L*u*v* component to the grid, rounding half away from zero (exact for |v| >= 2^-9).
#[inline]
fn to_grid(v: f32) -> i64 {
    // v·2^32 keeps v's 24 significant bits, so adding ±0.5 is exact and `as` truncates
    // towards zero; no branch, as the signs of u* and v* are anyone's guess.
    let x = v as f64 * GRID;
    (x + 0.5f64.copysign(x)) as i64
}

/// The origin and the common scale (cells per L*u*v* unit) of the 8-bit L*u*v* quantisation
/// that orders the colours for the filtering tree: the bounds of the colours of a 17^3 grid
/// over the RGB cube, one scale for all three components so that the cells are cubes.
fn luv_key_scale() -> ([f32; 3], f32) {
    static SCALE: std::sync::OnceLock<([f32; 3], f32)> = std::sync::OnceLock::new();
    *SCALE.get_or_init(|| {
        let level = |i: usize| (i * 16).min(255) as u8;
        let mut lo = [f32::MAX; 3];
        let mut hi = [f32::MIN; 3];
        for i in 0..17 * 17 * 17 {
            let c = rgb_to_luv([level(i / 289), level(i / 17 % 17), level(i % 17)]);
            for q in 0..3 {
                lo[q] = lo[q].min(c[q]);
                hi[q] = hi[q].max(c[q]);
            }
        }
        let extent = (0..3).map(|q| hi[q] - lo[q]).fold(1.0, f32::max);
        (lo, 256.0 / extent)
    })
}

#[inline]
fn from_grid(v: i64) -> f32 {
    (v as f64 / GRID) as f32
}

/// Round-half-away-from-zero integer division, b > 0.
#[inline]
fn div_round(a: i128, b: i128) -> i128 {
    if a >= 0 {
        (2 * a + b) / (2 * b)
    } else {
        -((-2 * a + b) / (2 * b))
    }
}

/// Squared distance in grid units: the single definition every assignment uses. The
/// coordinates are integers below 2^42, so the differences are exact.
#[inline]
fn dist2(p: [f64; 3], c: [f64; 3]) -> f64 {
    let d0 = p[0] - c[0];
    let d1 = p[1] - c[1];
    let d2 = p[2] - c[2];
    d0 * d0 + d1 * d1 + d2 * d2
}

#[inline]
fn as_f64(c: [i64; 3]) -> [f64; 3] {
    [c[0] as f64, c[1] as f64, c[2] as f64]
}

/// The spatial-coherency colour test `sqrt(d²) < (float)sqrt(DSTMIN)`.
#[inline]
fn within_allow(d2_grid: f64) -> bool {
    (d2_grid * GRID2_INV).sqrt() < sc_allow()
}

#[inline]
fn sc_allow() -> f64 {
    (DSTMIN.sqrt() as f32) as f64
}

/// Exact first and second moments of a set of grid points.
#[derive(Clone, Copy, Default, Debug, PartialEq)]
struct Moments {
    n: u64,
    s1: [i128; 3],
    s2: [i128; 3],
}

impl Moments {
    /// Adds `m` copies of `x`. The products are taken in i128: with |x| < 2^41, `m·x` can
    /// overflow i64 once one colour covers 2^22 pixels (a flat 2048x2048 image), while with
    /// m < 2^28 (images are at most 16384x16384) every sum of moments stays below 2^110.
    #[inline]
    fn add(&mut self, m: u64, x: [i64; 3]) {
        self.n += m;
        for k in 0..3 {
            let mx = m as i128 * x[k] as i128;
            self.s1[k] += mx;
            self.s2[k] += mx * x[k] as i128;
        }
    }
    #[inline]
    fn merge(&mut self, o: &Moments) {
        self.n += o.n;
        for k in 0..3 {
            self.s1[k] += o.s1[k];
            self.s2[k] += o.s2[k];
        }
    }
    #[inline]
    fn sub(&mut self, m: u64, x: [i64; 3]) {
        self.n -= m;
        for k in 0..3 {
            let mx = m as i128 * x[k] as i128;
            self.s1[k] -= mx;
            self.s2[k] -= mx * x[k] as i128;
        }
    }
    /// Exact Σ (x_k - c_k)² per component, grid² units.
    #[inline]
    fn err(&self, c: [i64; 3]) -> [i128; 3] {
        let mut e = [0i128; 3];
        for k in 0..3 {
            let ck = c[k] as i128;
            e[k] = self.s2[k] - 2 * ck * self.s1[k] + self.n as i128 * ck * ck;
        }
        e
    }
    /// The mean rounded to the grid.
    fn mean(&self) -> [i64; 3] {
        let n = self.n as i128;
        [
            div_round(self.s1[0], n) as i64,
            div_round(self.s1[1], n) as i64,
            div_round(self.s1[2], n) as i64,
        ]
    }
}

/// The codebook: centroids, weights of the last centroid pass and the moments of the
/// current assignment, in cluster creation order.
#[derive(Clone, Debug)]
struct Clusters {
    k: usize,
    c: [[i64; 3]; DCNMAX],
    w: [u64; DCNMAX],
    m: [Moments; DCNMAX],
}

impl Clusters {
    fn new() -> Self {
        Self {
            k: 1,
            c: [[0; 3]; DCNMAX],
            w: [0; DCNMAX],
            m: [Moments::default(); DCNMAX],
        }
    }

    /// XM-2015 `Centroids`: each centroid becomes the mean of its cluster and its weight the
    /// cluster's count. Empty clusters are removed (`mergeEmpty`); returns false if any was.
    fn centroids(&mut self) -> bool {
        let mut ok = true;
        let mut j = 0;
        while j < self.k {
            if self.m[j].n == 0 {
                ok = false;
                for t in j..self.k - 1 {
                    self.c[t] = self.c[t + 1];
                    self.w[t] = self.w[t + 1];
                    self.m[t] = self.m[t + 1];
                }
                self.k -= 1;
                continue;
            }
            self.c[j] = self.m[j].mean();
            self.w[j] = self.m[j].n;
            j += 1;
        }
        ok
    }

    /// Total distortion Σ |x - c(x)|², exact, grid² units.
    fn distortion(&self) -> f64 {
        let mut t: i128 = 0;
        for j in 0..self.k {
            let e = self.m[j].err(self.c[j]);
            t += e[0] + e[1] + e[2];
        }
        t as f64
    }

    /// XM `Split`: the cluster with the largest total error (strict `>` from 0) is split
    /// along δ = 0.1·σ per component, σ² = error / weight of the previous centroid pass.
    /// Returns the index of the split cluster; the new one is `k - 1`.
    fn split(&mut self) -> usize {
        let mut jmax = 0;
        let mut distmax: i128 = 0;
        let mut errs = [[0i128; 3]; DCNMAX];
        for j in 0..self.k {
            errs[j] = self.m[j].err(self.c[j]);
            let d = errs[j][0] + errs[j][1] + errs[j][2];
            if d > distmax {
                distmax = d;
                jmax = j;
            }
        }
        // The weight is > 0: every cluster had pixels at the last centroid pass (empty ones
        // end the loop), and the split cluster is an existing one.
        let w = self.w[jmax].max(1) as f64;
        let c = self.c[jmax];
        let kn = self.k;
        for k in 0..3 {
            let delta = (SPLFCT * (errs[jmax][k] as f64 / w).sqrt()).round() as i64;
            self.c[kn][k] = c[k] + delta;
            self.c[jmax][k] = c[k] - delta;
        }
        self.w[kn] = 0;
        self.m[kn] = Moments::default();
        self.k += 1;
        jmax
    }

    /// XM `agglom`: merge the closest pair (strict `<`, lowest pair first) while its squared
    /// distance is <= 255, into the weight-weighted mean.
    /// Returns whether any pair was merged.
    fn agglom(&mut self) -> bool {
        let thr = (DSTMIN * GRID * GRID) as i128;
        let mut merged = false;
        loop {
            let mut distmin = i128::MAX;
            let (mut ja_min, mut jb_min) = (0, 0);
            for ja in 0..self.k {
                for jb in 0..ja {
                    let mut d: i128 = 0;
                    for k in 0..3 {
                        let t = (self.c[ja][k] - self.c[jb][k]) as i128;
                        d += t * t;
                    }
                    if d < distmin {
                        distmin = d;
                        ja_min = ja;
                        jb_min = jb;
                    }
                }
            }
            if distmin > thr {
                break;
            }
            merged = true;
            let (w1, w2) = (self.w[ja_min] as i128, self.w[jb_min] as i128);
            // Weights are counts of non-empty clusters, so w1 + w2 > 0.
            let wt = (w1 + w2).max(1);
            for k in 0..3 {
                let num = w1 * self.c[ja_min][k] as i128 + w2 * self.c[jb_min][k] as i128;
                self.c[jb_min][k] = div_round(num, wt) as i64;
            }
            self.w[jb_min] += self.w[ja_min];
            for t in ja_min..self.k - 1 {
                self.c[t] = self.c[t + 1];
                self.w[t] = self.w[t + 1];
            }
            self.k -= 1;
            if !(self.k > 1 && distmin < thr) {
                break;
            }
        }
        merged
    }

    /// Variances of the final assignment, divided by the final centroid-pass weights.
    fn variances(&self) -> Vec<[f64; 3]> {
        (0..self.k)
            .map(|j| {
                let e = self.m[j].err(self.c[j]);
                let w = self.w[j].max(1) as f64;
                e.map(|v| v as f64 * GRID2_INV / w)
            })
            .collect()
    }

    fn raw(&self, npx: usize, spatial_coherency: u8) -> DcdRaw {
        let luv: Vec<[f32; 3]> = (0..self.k).map(|j| self.c[j].map(from_grid)).collect();
        DcdRaw {
            rgb: luv.iter().map(|&c| luv_to_rgb(c)).collect(),
            luv,
            counts: self.w[..self.k].to_vec(),
            weights: self.w[..self.k]
                .iter()
                .map(|&w| w as f32 / npx as f32)
                .collect(),
            variances: self.variances(),
            spatial_coherency,
        }
    }
}

/// The shape of the XM main loop, shared by the fast extractor and the test reference: both
/// provide "assign every pixel to its nearest centroid" (`assign`, or `fresh` after the
/// cluster indices changed) and keep the cluster moments of their assignment.
trait Assigner {
    fn fresh(&mut self, cl: &mut Clusters);
    /// `split_parent`: the cluster split since the last assignment, if any.
    fn assign(&mut self, cl: &mut Clusters, split_parent: Option<usize>);
}

/// XM-2015 `Extract` up to the variances.
fn cluster<A: Assigner>(a: &mut A, npx: usize, max_colors: usize) -> Clusters {
    let mut cl = Clusters::new();
    a.fresh(&mut cl);
    let max_k = max_colors.clamp(1, DCNMAX);
    let npx_f = npx as f64;
    // distold = FLT_MAX in L*u*v*² units.
    let mut distold = f32::MAX as f64 * GRID * GRID;
    let mut eps = 1.0f64;
    let mut i = 0usize;
    while eps > EPSGLOB {
        if !cl.centroids() {
            // XM-2015: an empty cluster was removed; assign and stop.
            a.fresh(&mut cl);
            break;
        }
        a.assign(&mut cl, None);
        let distnew = cl.distortion() / npx_f;
        eps = if distold > 0.0 {
            (distold - distnew) / distold
        } else {
            0.0
        };
        distold = distnew;
        if distnew == 0.0 {
            break;
        }
        if (i == 0 || (eps < EPSSPLT && cl.k < max_k)) && cl.k < DCNMAX {
            let parent = cl.split();
            a.assign(&mut cl, Some(parent));
            eps = 1.0;
        }
        i += 1;
    }
    if cl.agglom() {
        a.fresh(&mut cl);
    } else {
        // Nothing merged: the centroids (and so the assignment) are unchanged.
        a.assign(&mut cl, None);
    }
    if cl.centroids() {
        a.assign(&mut cl, None);
    } else {
        a.fresh(&mut cl);
    }
    cl
}

/// `QuantizeSC`.
fn quantize_sc(cm: f64) -> u8 {
    if cm < 0.70 {
        1
    } else {
        let q = ((cm - 0.70) / (1.0 - 0.70) * (2f64.powi(5) - 3.0) + 0.5) as i32 + 2;
        q.clamp(2, 31) as u8
    }
}

/// CM from the per-cluster pixel and neighbour counts, summed in cluster order as the XM.
fn coherency_from_counts(pix: &[u64], nbr: &[u64], all: usize) -> u8 {
    let all = all as f64;
    let mut cm = 0.0f64;
    for (p, n) in pix.iter().zip(nbr) {
        let coh = if *p == 0 {
            0.0
        } else {
            *n as f64 / *p as f64 / 8.0
        };
        cm += coh * *p as f64 / all;
    }
    quantize_sc(cm)
}

/// Quantisation to the MPEG-7 binary form, dropping 0 % colours.
fn quantise(raw: &DcdRaw) -> DominantColor {
    let mut colors = Vec::with_capacity(raw.luv.len());
    for j in 0..raw.luv.len() {
        let p = ((PCT_SCALE * raw.weights[j] as f64) as i32).clamp(0, 31) as u8;
        if p == 0 {
            continue;
        }
        let rgb = raw.rgb[j];
        colors.push(DominantColorEntry {
            percentage: p,
            color: [rgb[0] >> 3, rgb[1] >> 3, rgb[2] >> 3],
            variance: raw.variances[j].map(|v| (v > VARTHR) as u8),
        });
    }
    DominantColor {
        colors,
        spatial_coherency: raw.spatial_coherency,
    }
}

// ---------------------------------------------------------------------------------------------
// Fast extractor

/// Spreads the 8 bits of `v` to every third bit (Morton code helper, for the L*u*v* order).
const fn spread3(v: u32) -> u32 {
    let mut x = v & 0xff;
    x = (x | (x << 8)) & 0x0000_f00f;
    x = (x | (x << 4)) & 0x000c_30c3;
    x = (x | (x << 2)) & 0x0024_9249;
    x
}

#[inline]
fn morton(r: u8, g: u8, b: u8, t: &[u32; 256]) -> u32 {
    (t[r as usize] << 2) | (t[g as usize] << 1) | t[b as usize]
}

/// The key that groups identical colours: RGB packed into 24 bits.
#[inline]
fn packed(r: u8, g: u8, b: u8) -> u32 {
    ((r as u32) << 16) | ((g as u32) << 8) | b as u32
}

#[inline]
fn unpacked(c: u32) -> [u8; 3] {
    [(c >> 16) as u8, (c >> 8) as u8, c as u8]
}

/// One distinct colour of a region: its grid coordinates, its pixel count and its place in
/// the Morton order of the L*u*v* (the `code`); 32 bytes, so that the tree's leaves read
/// their colours in whole cache lines.
#[derive(Clone, Copy, Default, Debug)]
#[repr(C, align(32))]
struct Point {
    /// Grid coordinates (below 2^41 in magnitude, so exact as f64 as well).
    x: [i64; 3],
    n: u32,
    code: u32,
}

impl Point {
    /// A grouped colour on the grid, with its place `code` in the tree's order.
    #[inline]
    fn on_grid(c: &Grouped, code: u32) -> Self {
        Self {
            x: c.luv.map(to_grid),
            n: c.n,
            code,
        }
    }

    /// The coordinates for distances.
    #[inline]
    fn xf(&self) -> [f64; 3] {
        as_f64(self.x)
    }
}

/// Colours per leaf of the filtering tree: exact colour tests at a leaf are cheaper than
/// box tests further down (measured in the L*u*v* order: 64 beats 16, 32, 48, 96 and 128 on
/// the rendered scene, by 5 % over 32).
const LEAF: usize = 64;
/// Absolute margin (grid² units, 2^40 = 6e-8 L*u*v*²) of the box dominance test. Every
/// coordinate, centroid or colour, lies below 2^41 grid units, so a squared distance is below
/// 3·2^84 and its f64 evaluation (and so the comparison the reference makes) is off by less
/// than 2^33, and the dominance value `f` below by less than 2^38.
const BOX_MARGIN: f64 = 1_099_511_627_776.0;

/// Box, point range and children of a tree node.
#[derive(Clone, Copy, Default)]
struct Geo {
    lo: [f64; 3],
    hi: [f64; 3],
    start: u32,
    end: u32,
    /// Children (0 for a leaf; the root is never a child).
    kids: [u32; 2],
}

/// The filtering tree (Kanungo et al. 2002) over the sorted colours of a region.
///
/// Each node is a binary split of the code (one bit of the L*u*v* Morton code) and keeps the
/// L*u*v* bounding box and the exact moments of its colours. A pass pushes the candidate
/// centroids down the tree, pruning at every node the candidates that are farther than
/// another from every point of the box (the dominance test, with a margin above the f64
/// rounding); a node left with one candidate gives it its moments whole, a leaf left with
/// several evaluates its colours exactly over those. As the moments are exact integers, the
/// sums are those of the per-pixel assignment, bit for bit.
#[derive(Default)]
struct Tree {
    geo: Vec<Geo>,
    mom: Vec<Moments>,
    /// Work counter: node tests and colour-centroid distance evaluations.
    evals: usize,
}

impl Tree {
    fn build(&mut self, p: &[Point]) {
        self.geo.clear();
        self.mom.clear();
        self.evals = 0;
        if !p.is_empty() {
            self.geo.push(Geo::default());
            self.mom.push(Moments::default());
            self.build_node(p, 0, 0, p.len(), 23);
        }
    }

    /// Node `at` over colours `s..e`, whose codes agree above `bit`; a leaf once at most
    /// `LEAF` colours are left.
    fn build_node(&mut self, p: &[Point], at: usize, s: usize, e: usize, mut bit: i32) {
        let mut split = None;
        if e - s > LEAF {
            let pts = &p[s..e];
            while bit >= 0 {
                let mask = 1u32 << bit;
                if pts[0].code & mask != pts[pts.len() - 1].code & mask {
                    // The codes share the bits above `bit` and are sorted: the ones with
                    // `bit` set are a suffix.
                    split = Some(s + pts.partition_point(|q| q.code & mask == 0));
                    break;
                }
                bit -= 1;
            }
            // Colours with equal codes (one L*u*v* key cell) split in the middle: a leaf must
            // stay within `LEAF`, and any partition is exact.
            split = split.or(Some(s + (e - s) / 2));
        }
        let Some(mid) = split else {
            let mut lo = [f64::MAX; 3];
            let mut hi = [f64::MIN; 3];
            let mut m = Moments::default();
            for q in &p[s..e] {
                let x = q.xf();
                for k in 0..3 {
                    lo[k] = lo[k].min(x[k]);
                    hi[k] = hi[k].max(x[k]);
                }
                m.add(q.n as u64, q.x);
            }
            self.geo[at] = Geo {
                lo,
                hi,
                start: s as u32,
                end: e as u32,
                kids: [0, 0],
            };
            self.mom[at] = m;
            return;
        };
        let a = self.geo.len();
        self.geo.push(Geo::default());
        self.geo.push(Geo::default());
        self.mom.push(Moments::default());
        self.mom.push(Moments::default());
        self.build_node(p, a, s, mid, bit - 1);
        self.build_node(p, a + 1, mid, e, bit - 1);
        let (ga, gb) = (self.geo[a], self.geo[a + 1]);
        let mut geo = Geo {
            start: s as u32,
            end: e as u32,
            kids: [a as u32, a as u32 + 1],
            ..Geo::default()
        };
        for k in 0..3 {
            geo.lo[k] = ga.lo[k].min(gb.lo[k]);
            geo.hi[k] = ga.hi[k].max(gb.hi[k]);
        }
        self.geo[at] = geo;
        let mut m = self.mom[a];
        m.merge(&self.mom[a + 1]);
        self.mom[at] = m;
    }
}

/// `min over the box of |x - z|² - |x - a|²` (grid², computed; error below 2^38): the
/// function is linear in x, so the minimum is at the corner towards z.
#[inline]
fn box_gap2(g: &Geo, z: [f64; 3], a: [f64; 3]) -> f64 {
    let mut f = 0.0;
    for q in 0..3 {
        let u = z[q] - a[q];
        // The corner by a bit select, not a branch: its direction is a coin toss per node.
        let towards_hi = ((u > 0.0) as u64).wrapping_neg();
        let v =
            f64::from_bits((g.hi[q].to_bits() & towards_hi) | (g.lo[q].to_bits() & !towards_hi));
        f += u * (z[q] + a[q] - 2.0 * v);
    }
    f
}

/// The filtering tree at work on one region's colours.
struct Run<'a> {
    t: &'a mut Tree,
    p: &'a [Point],
}

impl Run<'_> {
    fn pass(&mut self, cl: &mut Clusters) {
        for m in cl.m.iter_mut() {
            *m = Moments::default();
        }
        if self.t.geo.is_empty() {
            return;
        }
        let cf = padded_centroids(cl);
        let (geo, mom, pts) = (&self.t.geo, &self.t.mom, self.p);
        let mut evals = 0;
        // Depth-first, at most one pending sibling per level (the tree is at most 25 deep).
        let mut stack = [(0u32, 0u8); 64];
        let mut sp = 1;
        stack[0] = (0, ((1u32 << cl.k) - 1) as u8);
        while sp > 0 {
            sp -= 1;
            let (ni, mut mask) = stack[sp];
            let ni = ni as usize;
            let g = &geo[ni];
            if mask & (mask - 1) != 0 {
                // z*: the candidate nearest the box centre.
                let mid = [
                    0.5 * (g.lo[0] + g.hi[0]),
                    0.5 * (g.lo[1] + g.hi[1]),
                    0.5 * (g.lo[2] + g.hi[2]),
                ];
                let mut best = mask.trailing_zeros() as usize;
                let mut bestd = dist2(mid, cf[best]);
                let mut mm = mask & (mask - 1);
                while mm != 0 {
                    let j = mm.trailing_zeros() as usize;
                    mm &= mm - 1;
                    let d = dist2(mid, cf[j]);
                    if d < bestd {
                        bestd = d;
                        best = j;
                    }
                }
                let mut mm = mask & !(1 << best);
                while mm != 0 {
                    let j = mm.trailing_zeros() as usize;
                    mm &= mm - 1;
                    evals += 1;
                    if box_gap2(g, cf[j], cf[best]) > BOX_MARGIN {
                        mask &= !(1 << j);
                    }
                }
            }
            if mask & (mask - 1) == 0 {
                cl.m[mask.trailing_zeros() as usize].merge(&mom[ni]);
                continue;
            }
            if g.kids[0] != 0 {
                stack[sp] = (g.kids[1], mask);
                stack[sp + 1] = (g.kids[0], mask);
                sp += 2;
                continue;
            }
            // Leaf: each colour exactly, over the remaining candidates in index order
            // (strict `<`, so the lowest index wins ties, as in the reference; the pruned
            // candidates are strictly farther).
            // The colours' moments are exact integers, so the leaf's total can go to the
            // candidate that wins most colours and the others be moved out one by one.
            let leaf = &pts[g.start as usize..g.end as usize];
            let mut win = [0u8; LEAF];
            let mut hits = [0u32; DCNMAX];
            let first = mask.trailing_zeros() as usize;
            let rest = mask & (mask - 1);
            for (w, q) in win.iter_mut().zip(leaf) {
                let x = q.xf();
                let mut mm = rest;
                let mut a = first;
                let mut da = dist2(x, cf[a]);
                while mm != 0 {
                    let j = mm.trailing_zeros() as usize;
                    mm &= mm - 1;
                    let d = dist2(x, cf[j]);
                    // A select rather than a branch: which centroid wins is a coin toss.
                    let nearer = d < da;
                    da = if nearer { d } else { da };
                    a = if nearer { j } else { a };
                }
                *w = a as u8;
                hits[a] += 1;
            }
            evals += mask.count_ones() as usize * leaf.len();
            let mut major = 0;
            for j in 1..DCNMAX {
                if hits[j] > hits[major] {
                    major = j;
                }
            }
            if (hits[major] as usize) * 2 <= leaf.len() {
                for (q, &w) in leaf.iter().zip(&win) {
                    cl.m[w as usize].add(q.n as u64, q.x);
                }
            } else {
                cl.m[major].merge(&mom[ni]);
                // The colours that went elsewhere, listed without a branch per colour (which
                // would be mispredicted at each of them), then moved one by one.
                let mut moved = [0u8; LEAF];
                let mut n_moved = 0;
                for (i, &w) in win[..leaf.len()].iter().enumerate() {
                    moved[n_moved] = i as u8;
                    n_moved += (w as usize != major) as usize;
                }
                for &i in &moved[..n_moved] {
                    let q = &leaf[i as usize];
                    cl.m[win[i as usize] as usize].add(q.n as u64, q.x);
                    cl.m[major].sub(q.n as u64, q.x);
                }
            }
        }
        self.t.evals += evals;
    }
}

impl Assigner for Run<'_> {
    fn fresh(&mut self, cl: &mut Clusters) {
        self.pass(cl);
    }

    fn assign(&mut self, cl: &mut Clusters, _split_parent: Option<usize>) {
        self.pass(cl);
    }
}

/// The centroids as f64, unused lanes far away (2^100 grid units, beyond any colour).
fn padded_centroids(cl: &Clusters) -> [[f64; 3]; DCNMAX] {
    let mut cf = [[1.2676506002282294e30; 3]; DCNMAX];
    for (j, c) in cf.iter_mut().enumerate().take(cl.k) {
        *c = as_f64(cl.c[j]);
    }
    cf
}

/// Reusable extractor holding scratch buffers and the L*u*v* cache.
pub struct DcdExtractor {
    pub params: DcdParams,
    morton: [u32; 256],
    keys: Vec<u32>,
    keys_b: Vec<u32>,
    order_a: Vec<u32>,
    order_b: Vec<u32>,
    hist: Vec<u32>,
    /// Point (distinct colour) index of each pixel, raster order (spatial coherency only).
    gid: Vec<u32>,
    px_mask: Vec<u8>,
    pt_mask: Vec<u8>,
    /// Colours of the view (or of the whole frame) and of the frame's centre.
    pts: Vec<Point>,
    /// Grow-only: the first `n_c` are the centre's colours.
    pts_c: Vec<Point>,
    n_c: usize,
    /// Colours of the frame in packed-RGB order (the grouping's output): code, pixel count,
    /// pixels inside the centre, L*u*v*.
    rgb_code: Vec<u32>,
    rgb_n: Vec<u32>,
    rgb_inside: Vec<u32>,
    /// How many of the `rgb_*` entries are colours (the rest is scratch).
    n_rgb: usize,
    /// The same colours' L*u*v* and pixel counts.
    grouped: Vec<Grouped>,
    /// Scratch of [`Self::order_by_luv`].
    luv_keys: Vec<u64>,
    luv_keys_b: Vec<u64>,
    /// Place in `pts` of each colour of `rgb_code` (spatial coherency only).
    rank: Vec<u32>,
    tree: Tree,
    cache: Vec<CacheSet>,
    /// log2 of the cache's set count.
    cache_bits: u32,
}

/// A distinct colour of the grouping, in packed-RGB order: its exact L*u*v* and its pixel
/// count; 16 bytes, so that [`DcdExtractor::order_by_luv`] gathers each with one read.
#[derive(Clone, Copy)]
#[repr(C, align(16))]
struct Grouped {
    luv: [f32; 3],
    n: u32,
}

/// One set of the L*u*v* cache: four colours (packed RGB, newest first) and their exact
/// `rgb_to_luv` values; 64 bytes, one cache line.
#[derive(Clone, Copy)]
#[repr(align(64))]
struct CacheSet {
    tag: [u32; CACHE_WAYS],
    luv: [[f32; 3]; CACHE_WAYS],
}

const CACHE_EMPTY: CacheSet = CacheSet {
    tag: [u32::MAX; CACHE_WAYS],
    luv: [[0.0; 3]; CACHE_WAYS],
};

/// How many colours ahead [`DcdExtractor::convert_colours`] asks for cache sets: enough
/// lookups in flight to cover a miss to memory while the colours before are converted.
const PREFETCH_AHEAD: usize = 16;

/// Asks the CPU to bring `r`'s cache line closer; only a hint, it changes no value.
#[inline(always)]
fn prefetch<T>(r: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE (and so `prefetcht0`) is part of the x86_64 baseline, and a prefetch
    // neither reads the value nor faults; `r` is a live reference anyway.
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>((r as *const T).cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = r;
}

#[inline]
fn cache_set(code: u32, bits: u32) -> usize {
    (code.wrapping_mul(0x9E37_79B1) >> (32 - bits)) as usize
}

impl Default for DcdExtractor {
    fn default() -> Self {
        Self::new(DcdParams::default())
    }
}

/// Work counters of the last extraction (for tests and benches).
#[derive(Clone, Copy, Debug, Default)]
pub struct DcdWork {
    /// Distinct colours.
    pub colors: usize,
    /// Node tests and colour-centroid distance evaluations of the clustering.
    pub evals: usize,
}

/// Bits of the second radix pass (the first takes the low 13 of the 25-bit keys).
const RADIX_LO: u32 = 13;

impl DcdExtractor {
    pub fn new(params: DcdParams) -> Self {
        Self::with_cache_bits(params, CACHE_BITS)
    }

    /// An extractor whose L*u*v* cache has 2^`cache_bits` sets of 4 colours (64 bytes each),
    /// `cache_bits` clamped to [`MIN_CACHE_BITS`]..=[`CACHE_BITS`]: a smaller cache for views
    /// with fewer colours (a half-resolution frame has a quarter of the pixels). Results are
    /// the same bit for bit whatever the size.
    pub fn with_cache_bits(params: DcdParams, cache_bits: u32) -> Self {
        let cache_bits = cache_bits.clamp(MIN_CACHE_BITS, CACHE_BITS);
        Self {
            params,
            cache_bits,
            morton: std::array::from_fn(|v| spread3(v as u32)),
            keys: Vec::new(),
            keys_b: Vec::new(),
            order_a: Vec::new(),
            order_b: Vec::new(),
            hist: vec![0; 1 << RADIX_LO],
            gid: Vec::new(),
            px_mask: Vec::new(),
            pt_mask: Vec::new(),
            pts: Vec::new(),
            pts_c: Vec::new(),
            n_c: 0,
            rgb_code: Vec::new(),
            rgb_n: Vec::new(),
            rgb_inside: Vec::new(),
            n_rgb: 0,
            grouped: Vec::new(),
            luv_keys: Vec::new(),
            luv_keys_b: Vec::new(),
            rank: Vec::new(),
            tree: Tree::default(),
            // Allocated by the first extraction: an extractor that is built and never used
            // (a stage whose frames are described elsewhere) costs no 4 MiB of writes.
            cache: Vec::new(),
        }
    }

    pub fn extract(&mut self, view: &RgbView) -> DominantColor {
        let raw = self.extract_raw(view);
        quantise(&raw)
    }

    /// The unquantised result (centroids, counts, variances) of the same extraction.
    pub fn extract_raw(&mut self, view: &RgbView) -> DcdRaw {
        let npx = view.len();
        if npx == 0 {
            return DcdRaw::empty();
        }
        if self.params.spatial_coherency {
            self.group_indexed(view);
            let cl = self.cluster_points(false, npx);
            let sc = self.spatial_coherency(view, &cl);
            cl.raw(npx, sc)
        } else {
            self.group_counts(view, None);
            self.cluster_points(false, npx).raw(npx, 0)
        }
    }

    /// The DCDs of a frame and of a rectangle of it (the perception's whole frame and
    /// centre): equal to `(extract(whole), extract(&whole.crop(rect)))`, but the colours are
    /// grouped and converted once for both.
    pub fn extract_frame(&mut self, whole: &RgbView, rect: Rect) -> (DominantColor, DominantColor) {
        let (a, b) = self.extract_frame_raw(whole, rect);
        (quantise(&a), quantise(&b))
    }

    /// The unquantised results of [`Self::extract_frame`].
    pub fn extract_frame_raw(&mut self, whole: &RgbView, rect: Rect) -> (DcdRaw, DcdRaw) {
        let centre = whole.crop(rect);
        if self.params.spatial_coherency || whole.is_empty() {
            // The coherency needs each view's own pixel-to-colour map.
            return (self.extract_raw(whole), self.extract_raw(&centre));
        }
        self.group_counts(whole, Some(rect));
        let a = self.cluster_points(false, whole.len()).raw(whole.len(), 0);
        let b = if centre.is_empty() {
            DcdRaw::empty()
        } else {
            self.cluster_points(true, centre.len()).raw(centre.len(), 0)
        };
        (a, b)
    }

    /// Work counters of the last extraction.
    pub fn work(&self) -> DcdWork {
        DcdWork {
            colors: self.pts.len(),
            evals: self.tree.evals,
        }
    }

    /// Drops the cached L*u*v* values (benches measure the cold cost with it).
    pub fn clear_cache(&mut self) {
        self.cache.fill(CACHE_EMPTY);
    }

    fn cluster_points(&mut self, centre: bool, npx: usize) -> Clusters {
        let pts = if centre {
            &self.pts_c[..self.n_c]
        } else {
            &self.pts[..]
        };
        self.tree.build(pts);
        let mut run = Run {
            t: &mut self.tree,
            p: pts,
        };
        cluster(&mut run, npx, self.params.max_colors)
    }

    /// Fills `grouped` with the L*u*v* and pixel counts of `rgb_code` and `rgb_n`, the L*u*v*
    /// through the cache, and `luv_keys` for [`Self::order_by_luv`]. The cache set of the
    /// colour `PREFETCH_AHEAD` places on is prefetched, so that the (hashed, so scattered)
    /// set reads overlap instead of waiting for memory one by one.
    fn convert_colours(&mut self) {
        if self.cache.is_empty() {
            self.cache = vec![CACHE_EMPTY; 1 << self.cache_bits];
        }
        let (codes, counts) = (&self.rgb_code[..self.n_rgb], &self.rgb_n[..self.n_rgb]);
        self.grouped.clear();
        self.luv_keys.clear();
        let t = &self.morton;
        let (lo, scale) = luv_key_scale();
        for (i, (&c, &n)) in codes.iter().zip(counts).enumerate() {
            if let Some(&ahead) = codes.get(i + PREFETCH_AHEAD) {
                prefetch(&self.cache[cache_set(ahead, self.cache_bits)]);
            }
            let set = &mut self.cache[cache_set(c, self.cache_bits)];
            // The way that holds `c`, by selects: which way hits is anyone's guess, and a
            // search loop would mispredict its exit at most colours.
            let mut way = CACHE_WAYS;
            for w in (0..CACHE_WAYS).rev() {
                way = if set.tag[w] == c { w } else { way };
            }
            let luv = match set.luv.get(way) {
                Some(&luv) => luv,
                None => {
                    let luv = rgb_to_luv(unpacked(c));
                    set.tag.copy_within(..CACHE_WAYS - 1, 1);
                    set.luv.copy_within(..CACHE_WAYS - 1, 1);
                    set.tag[0] = c;
                    set.luv[0] = luv;
                    luv
                }
            };
            // Saturating casts: colours outside the sampled gamut take the edge cells.
            let q = |k: usize| ((luv[k] - lo[k]) * scale) as u8;
            let key = morton(q(0), q(1), q(2), t);
            self.luv_keys
                .push(((key as u64) << 32) | self.grouped.len() as u64);
            self.grouped.push(Grouped { luv, n });
        }
    }

    /// Groups identical colours of `view` (and counts those inside `rect`, into `pts_c`):
    /// an LSD radix sort (13 + 12 bits) of the keys `packed RGB << 1 | inside`.
    fn group_counts(&mut self, view: &RgbView, rect: Option<Rect>) {
        let n = view.len();
        // The rectangle clipped as `RgbView::crop` clips it.
        let (x0, x1, y0, y1) = match rect {
            Some(r) => {
                let x0 = r.x.min(view.width());
                let y0 = r.y.min(view.height());
                (
                    x0,
                    x0 + r.w.min(view.width() - x0),
                    y0,
                    y0 + r.h.min(view.height() - y0),
                )
            }
            None => (0, 0, 0, 0),
        };
        self.keys.resize(n, 0);
        self.keys_b.resize(n, 0);
        let mut h_lo = [0u32; 1 << RADIX_LO];
        let mut h_hi = [0u32; 1 << (25 - RADIX_LO)];
        let w = view.width();
        for (y, keys) in self.keys.chunks_exact_mut(w.max(1)).enumerate() {
            let row = view.row(y);
            // The row in three segments, the middle one inside the rectangle (empty outside
            // its rows), so that the inside bit costs nothing per pixel.
            let (a, b) = if y >= y0 && y < y1 { (x0, x1) } else { (w, w) };
            for (span, inside) in [(0..a, 0), (a..b, 1), (b..w, 0)] {
                let px = &row[3 * span.start..3 * span.end];
                for (k, p) in keys[span].iter_mut().zip(px.chunks_exact(3)) {
                    *k = (packed(p[0], p[1], p[2]) << 1) | inside;
                    h_lo[(*k & ((1 << RADIX_LO) - 1)) as usize] += 1;
                    h_hi[(*k >> RADIX_LO) as usize] += 1;
                }
            }
        }
        radix_scatter2(
            &mut self.keys,
            &mut self.keys_b,
            [&mut h_lo, &mut h_hi],
            |k| (k & ((1 << RADIX_LO) - 1)) as usize,
            |k| (k >> RADIX_LO) as usize,
        );
        // Runs of equal colours, without a branch per pixel: a run's first pixel records the
        // colour, its position and the running count of centre pixels in slot `runs` (any
        // other pixel writes the same into the spare last slot), and the counts are the
        // differences of consecutive records.
        let keys = &self.keys;
        // Scratch that only grows: re-zeroing it every frame would cost more than the runs.
        if self.rgb_code.len() < n + 2 {
            self.rgb_code.resize(n + 2, 0);
            self.rgb_n.resize(n + 2, 0);
            self.rgb_inside.resize(n + 2, 0);
        }
        let spare = n + 1;
        let (codes, starts, cums) = (
            &mut self.rgb_code[..],
            &mut self.rgb_n[..],
            &mut self.rgb_inside[..],
        );
        let mut prev = u32::MAX;
        let mut runs = 0usize;
        let mut cum = 0u32;
        for (i, &k) in keys.iter().enumerate() {
            let code = k >> 1;
            let first = code != prev;
            let slot = if first { runs } else { spare };
            runs += first as usize;
            codes[slot] = code;
            starts[slot] = i as u32;
            cums[slot] = cum;
            cum += k & 1;
            prev = code;
        }
        starts[runs] = n as u32;
        cums[runs] = cum;
        for j in 0..runs {
            starts[j] = starts[j + 1] - starts[j];
            cums[j] = cums[j + 1] - cums[j];
        }
        self.n_rgb = runs;
        self.convert_colours();
        self.order_by_luv(rect.is_some());
    }

    /// Makes `pts` (and with `centre` also `pts_c`) from the colours grouped in
    /// RGB order (`rgb_*`, `luv`, `luv_keys`), in the Morton order of their L*u*v*; that
    /// order becomes their `code`. The filtering tree splits on code bits, so its nodes are
    /// compact L*u*v* boxes instead of the images of RGB cubes, which are long and thin in
    /// L*u*v*, and it prunes far more (on the simulator's scene a third fewer node tests and
    /// colour evaluations). The order changes no result: the sums are exact.
    fn order_by_luv(&mut self, centre: bool) {
        let n = self.luv_keys.len();
        // LSD radix sort of the (key << 32 | index) pairs, 2 x 12 bits.
        let lo = |k: u64| (k >> 32) as usize & 0xfff;
        let hi = |k: u64| (k >> 44) as usize & 0xfff;
        self.luv_keys_b.resize(n, 0);
        let (mut h_lo, mut h_hi) = ([0u32; 1 << 12], [0u32; 1 << 12]);
        for &k in &self.luv_keys {
            h_lo[lo(k)] += 1;
            h_hi[hi(k)] += 1;
        }
        radix_scatter2(
            &mut self.luv_keys,
            &mut self.luv_keys_b,
            [&mut h_lo, &mut h_hi],
            lo,
            hi,
        );
        self.pts.resize(n, Point::default());
        // Room for all colours, of which the first `n_c` end up the centre's: about half of
        // them have centre pixels, in no pattern, so each is written and kept by its count
        // instead of by a (mispredicted) branch. Grow-only, as zeroing it would cost more.
        if centre && self.pts_c.len() < n {
            self.pts_c.resize(n, Point::default());
        }
        let mut n_c = 0;
        let (grouped, inside, pts_c) = (&self.grouped, &self.rgb_inside, &mut self.pts_c);
        let keys = &self.luv_keys;
        for (o, (p, &k)) in self.pts.iter_mut().zip(keys).enumerate() {
            // The reads below jump around the RGB order: ask for them early.
            if let Some(&ahead) = keys.get(o + PREFETCH_AHEAD) {
                let i = ahead as u32 as usize;
                prefetch(&grouped[i]);
                if centre {
                    prefetch(&inside[i]);
                }
            }
            let i = k as u32 as usize;
            *p = Point::on_grid(&grouped[i], (k >> 32) as u32);
            if centre {
                pts_c[n_c] = Point { n: inside[i], ..*p };
                n_c += (inside[i] > 0) as usize;
            }
        }
        self.n_c = n_c;
    }

    /// Groups identical colours and records each pixel's colour (for the spatial coherency):
    /// an LSD radix sort (2 x 12 bits) of the pixel indices by packed RGB.
    fn group_indexed(&mut self, view: &RgbView) {
        let n = view.len();
        self.keys.clear();
        for y in 0..view.height() {
            self.keys.extend(
                view.row(y)
                    .chunks_exact(3)
                    .map(|p| packed(p[0], p[1], p[2])),
            );
        }
        self.order_a.resize(n, 0);
        self.order_b.resize(n, 0);
        self.gid.resize(n, 0);
        counting_pass(&self.keys, 0, None, &mut self.order_a, &mut self.hist);
        counting_pass(
            &self.keys,
            12,
            Some(&self.order_a),
            &mut self.order_b,
            &mut self.hist,
        );
        self.rgb_code.clear();
        self.rgb_n.clear();
        let mut last = u32::MAX;
        for &i in &self.order_b {
            let k = self.keys[i as usize];
            if k != last {
                last = k;
                self.rgb_code.push(k);
                self.rgb_n.push(0);
            }
            let g = self.rgb_code.len() - 1;
            self.rgb_n[g] += 1;
            self.gid[i as usize] = g as u32;
        }
        self.n_rgb = self.rgb_code.len();
        self.convert_colours();
        self.order_by_luv(false);
        // `gid` now names each pixel's colour by its place in `pts`.
        self.rank.resize(self.luv_keys.len(), 0);
        for (new, &k) in self.luv_keys.iter().enumerate() {
            self.rank[k as u32 as usize] = new as u32;
        }
        for g in &mut self.gid[..n] {
            *g = self.rank[*g as usize];
        }
    }

    /// LG spatial coherency. A pixel counts for the first centroid (in order) it lies within
    /// √255 of, exactly as the XM's per-centroid raster scans with the visited mask; its
    /// neighbours count when they lie within √255 of that centroid. Colours are tested leaf
    /// by leaf of the tree: a leaf box entirely inside (outside) the radius needs no test.
    fn spatial_coherency(&mut self, view: &RgbView, cl: &Clusters) -> u8 {
        let allow = sc_allow();
        let k = cl.k;
        let cf: Vec<[f64; 3]> = (0..k).map(|j| as_f64(cl.c[j])).collect();
        let pts = &self.pts;
        self.pt_mask.clear();
        self.pt_mask.resize(pts.len(), 0);
        for g in &self.tree.geo {
            if g.kids[0] != 0 {
                continue;
            }
            let (s, e) = (g.start as usize, g.end as usize);
            for (j, c) in cf.iter().enumerate() {
                let bit = 1u8 << j;
                let (mut near2, mut far2) = (0.0f64, 0.0f64);
                for q in 0..3 {
                    let dn = (g.lo[q] - c[q]).max(c[q] - g.hi[q]).max(0.0);
                    let df = (c[q] - g.lo[q]).abs().max((g.hi[q] - c[q]).abs());
                    near2 += dn * dn;
                    far2 += df * df;
                }
                let near = (near2 * GRID2_INV).sqrt();
                let far = (far2 * GRID2_INV).sqrt();
                if near > allow * (1.0 + 1e-9) {
                    continue;
                }
                if far * (1.0 + 1e-9) < allow {
                    for m in &mut self.pt_mask[s..e] {
                        *m |= bit;
                    }
                    continue;
                }
                for p in s..e {
                    if within_allow(dist2(pts[p].xf(), *c)) {
                        self.pt_mask[p] |= bit;
                    }
                }
            }
        }
        let n = view.len();
        self.px_mask.clear();
        let pt_mask = &self.pt_mask;
        self.px_mask
            .extend(self.gid[..n].iter().map(|&g| pt_mask[g as usize]));
        let (pix, nbr) = neighbour_counts(&self.px_mask, view.width());
        coherency_from_counts(&pix[..k], &nbr[..k], n)
    }
}

/// Exclusive prefix sums in place.
fn prefix_sums(h: &mut [u32]) {
    let mut acc = 0;
    for v in h.iter_mut() {
        let c = *v;
        *v = acc;
        acc += c;
    }
}
/// The two scatters of a two-digit LSD radix sort, given the counts of both digits (which
/// callers gather in a loop of their own, along with the keys): `keys` ends sorted, `scratch`
/// (as long as `keys`) holds the order by the low digit.
#[inline]
fn radix_scatter2<T: Copy>(
    keys: &mut [T],
    scratch: &mut [T],
    counts: [&mut [u32]; 2],
    lo: impl Fn(T) -> usize,
    hi: impl Fn(T) -> usize,
) {
    let [h_lo, h_hi] = counts;
    prefix_sums(h_lo);
    prefix_sums(h_hi);
    for &k in keys.iter() {
        let b = lo(k);
        scratch[h_lo[b] as usize] = k;
        h_lo[b] += 1;
    }
    for &k in scratch.iter() {
        let b = hi(k);
        keys[h_hi[b] as usize] = k;
        h_hi[b] += 1;
    }
}

/// One stable counting pass on 12 bits of the keys.
fn counting_pass(
    keys: &[u32],
    shift: u32,
    input: Option<&[u32]>,
    out: &mut [u32],
    hist: &mut [u32],
) {
    hist.fill(0);
    for &k in keys {
        hist[((k >> shift) & 0xfff) as usize] += 1;
    }
    let mut acc = 0;
    for h in hist.iter_mut() {
        let c = *h;
        *h = acc;
        acc += c;
    }
    match input {
        None => {
            for (i, &k) in keys.iter().enumerate() {
                let b = ((k >> shift) & 0xfff) as usize;
                out[hist[b] as usize] = i as u32;
                hist[b] += 1;
            }
        }
        Some(order) => {
            for &i in order {
                let b = ((keys[i as usize] >> shift) & 0xfff) as usize;
                out[hist[b] as usize] = i;
                hist[b] += 1;
            }
        }
    }
}

/// Per first-centroid pixel and neighbour counts over the pixel masks (raster order, 8
/// neighbours bounds-checked on the linear index only, so rows wrap).
fn neighbour_counts(mask: &[u8], width: usize) -> ([u64; DCNMAX], [u64; DCNMAX]) {
    let n = mask.len();
    let w = width as isize;
    let offs = [-w - 1, -w, -w + 1, -1, 1, w - 1, w, w + 1];
    let mut pix = [0u64; DCNMAX];
    let mut nbr = [0u64; DCNMAX];
    let count_at = |p: usize, bit: u8| -> u64 {
        let mut c = 0;
        for &o in &offs {
            let q = p as isize + o;
            if q >= 0 && (q as usize) < n && mask[q as usize] & bit != 0 {
                c += 1;
            }
        }
        c
    };
    // Interior pixels have all 8 linear neighbours in range.
    let lo = (width + 1).min(n);
    let hi = n.saturating_sub(width + 1).max(lo);
    for p in (0..lo).chain(hi..n) {
        let m = mask[p];
        if m != 0 {
            let j = m.trailing_zeros() as usize;
            pix[j] += 1;
            nbr[j] += count_at(p, 1 << j);
        }
    }
    let wu = width;
    for p in lo..hi {
        let m = mask[p];
        if m == 0 {
            continue;
        }
        let bit = m & m.wrapping_neg();
        let j = bit.trailing_zeros() as usize;
        let c = ((mask[p - wu - 1] & bit != 0) as u64)
            + ((mask[p - wu] & bit != 0) as u64)
            + ((mask[p - wu + 1] & bit != 0) as u64)
            + ((mask[p - 1] & bit != 0) as u64)
            + ((mask[p + 1] & bit != 0) as u64)
            + ((mask[p + wu - 1] & bit != 0) as u64)
            + ((mask[p + wu] & bit != 0) as u64)
            + ((mask[p + wu + 1] & bit != 0) as u64);
        pix[j] += 1;
        nbr[j] += c;
    }
    (pix, nbr)
}

/// Extracts the DCD of a view with a fresh extractor (use [`DcdExtractor`] in loops).
pub fn extract(view: &RgbView, params: &DcdParams) -> DominantColor {
    DcdExtractor::new(*params).extract(view)
}

// ---------------------------------------------------------------------------------------------
// Matching

/// Dequantised descriptor: normalised f32 percentages and f32 L*u*v* of the bin corners.
fn dequantise(d: &DominantColor) -> (Vec<f32>, Vec<[f32; 3]>) {
    let mut per: Vec<f32> = Vec::with_capacity(d.colors.len());
    let mut luv = Vec::with_capacity(d.colors.len());
    let mut total = 0.0f64;
    for c in &d.colors {
        // icnts = index·256/32: the bin corner.
        luv.push(rgb_to_luv(
            c.color.map(|v| ((v as u32 * 256 / 32).min(255)) as u8),
        ));
        let p = ((c.percentage as f32 as f64 + 0.5) / 31.9999) as f32;
        total += p as f64;
        per.push(p);
    }
    if total > 0.0 {
        for p in per.iter_mut() {
            *p = (*p as f64 / total) as f32;
        }
    }
    (per, luv)
}

/// `GetDistanceVariance`: ∫(f - g)² of the two Gaussian mixtures, expanded as ff + gg - 2fg.
fn distance_variance(
    per1: &[f32],
    col1: &[[f32; 3]],
    var1: &[[f32; 3]],
    per2: &[f32],
    col2: &[[f32; 3]],
    var2: &[[f32; 3]],
) -> f64 {
    let twopi = 2.0 * std::f64::consts::PI;
    let term = |pa: f32, ca: [f32; 3], va: [f32; 3], pb: f32, cb: [f32; 3], vb: [f32; 3]| {
        let d0 = (ca[0] - cb[0]) as f64;
        let d1 = (ca[1] - cb[1]) as f64;
        let d2 = (ca[2] - cb[2]) as f64;
        let v0 = (va[0] + vb[0]) as f64;
        let v1 = (va[1] + vb[1]) as f64;
        let v2 = (va[2] + vb[2]) as f64;
        let arg1 = (d0 * d0 / v0 + d1 * d1 / v1 + d2 * d2 / v2) / 2.0;
        let arg2 = twopi * (twopi * v0 * v1 * v2).sqrt();
        (pa * pb) as f64 * (-arg1).exp() / arg2
    };
    let mut val = 0.0f64;
    for i in 0..per1.len() {
        for j in 0..per1.len() {
            val += term(per1[i], col1[i], var1[i], per1[j], col1[j], var1[j]);
        }
    }
    for i in 0..per2.len() {
        for j in 0..per2.len() {
            val += term(per2[i], col2[i], var2[i], per2[j], col2[j], var2[j]);
        }
    }
    for i in 0..per1.len() {
        for j in 0..per2.len() {
            val -= 2.0 * term(per1[i], col1[i], var1[i], per2[j], col2[j], var2[j]);
        }
    }
    val
}

/// XM `DominantColorSearch::GetDistance` scaled by 1e9 (XM-2015; libmpeg7 scales by 1e8).
///
/// Without variance: `sqrt|Σp² + Σq² - Σ_{d<Td} 2(1 - d/dmax)pq|`, Td = √255, dmax = 1.2·Td.
/// With variance: the Gaussian-mixture integral (not square-rooted), clamped at 0. With
/// `spatial_coherency` and both SC non-zero: `0.3·D·|Δsc|/31 + 0.7·D` without variance,
/// `0.6·D·|Δsc|/31 + 0.4·D` with variance (XM-2015's form; libmpeg7 always uses 0.3/0.7).
pub fn distance(a: &DominantColor, b: &DominantColor, opts: DcdMatch) -> f64 {
    if a == b {
        return 0.0;
    }
    let (per1, col1) = dequantise(a);
    let (per2, col2) = dequantise(b);
    let mut dist = if opts.variance {
        let rec = |d: &DominantColor| -> Vec<[f32; 3]> {
            d.colors
                .iter()
                .map(|c| c.variance.map(|v| if v > 0 { VAR_RECH } else { VAR_RECL }))
                .collect()
        };
        let v = distance_variance(&per1, &col1, &rec(a), &per2, &col2, &rec(b));
        // Documented deviation: identical inputs can round slightly below 0.
        v.max(0.0)
    } else {
        let td = TD2.sqrt();
        let dmax = 1.2 * td;
        let mut dist = 0.0f64;
        for p in &per1 {
            dist += (p * p) as f64;
        }
        for q in &per2 {
            dist += (q * q) as f64;
        }
        for i in 0..per1.len() {
            for j in 0..per2.len() {
                let (c1, c2) = (col1[i], col2[j]);
                let s = (c1[0] - c2[0]) * (c1[0] - c2[0])
                    + (c1[1] - c2[1]) * (c1[1] - c2[1])
                    + (c1[2] - c2[2]) * (c1[2] - c2[2]);
                let d = (s as f64).sqrt();
                if d < td {
                    dist -= 2.0 * (1.0 - d / dmax) * per1[i] as f64 * per2[j] as f64;
                }
            }
        }
        dist.abs().sqrt()
    };
    let (sc1, sc2) = (a.spatial_coherency, b.spatial_coherency);
    if opts.spatial_coherency && sc1 != 0 && sc2 != 0 {
        let fsc1 = (sc1 as f32 as f64 / 31.0) as f32;
        let fsc2 = (sc2 as f32 as f64 / 31.0) as f32;
        let dsc = (fsc1 - fsc2).abs() as f64;
        dist = if opts.variance {
            0.6 * dist * dsc + 0.4 * dist
        } else {
            0.3 * dist * dsc + 0.7 * dist
        };
    }
    1_000_000_000.0 * dist
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{Region, RgbImage};
    use proptest::prelude::*;

    use crate::vision::golden::{self, IMAGES};

    // -----------------------------------------------------------------------------------------
    // Naive reference: the spec literally, one pixel at a time, raster order.

    /// Per-pixel assignment with moments summed pixel by pixel.
    struct NaivePixels {
        x: Vec<[i64; 3]>,
        asg: Vec<usize>,
    }

    impl NaivePixels {
        fn assign_all(&mut self, cl: &mut Clusters) {
            for m in cl.m.iter_mut() {
                *m = Moments::default();
            }
            for (i, p) in self.x.iter().enumerate() {
                let pf = as_f64(*p);
                let mut jmin = 0;
                let mut distmin = dist2(pf, as_f64(cl.c[0]));
                for j in 1..cl.k {
                    let d = dist2(pf, as_f64(cl.c[j]));
                    if d < distmin {
                        jmin = j;
                        distmin = d;
                    }
                }
                self.asg[i] = jmin;
                cl.m[jmin].add(1, *p);
            }
        }
    }

    /// The whole extraction, literally: every step recomputed from the pixels.
    fn naive_raw(view: &RgbView, params: &DcdParams) -> DcdRaw {
        let npx = view.len();
        if npx == 0 {
            return DcdRaw::empty();
        }
        let x: Vec<[i64; 3]> = view.pixels().map(|p| rgb_to_luv(p).map(to_grid)).collect();
        let mut px = NaivePixels {
            asg: vec![0; npx],
            x: x.clone(),
        };
        let cl = naive_cluster(&mut px, npx, params.max_colors);
        // Moments of the final assignment recomputed literally from the pixels.
        for j in 0..cl.k {
            let mut m = Moments::default();
            for (i, p) in x.iter().enumerate() {
                if px.asg[i] == j {
                    m.add(1, *p);
                }
            }
            assert_eq!(m, cl.m[j]);
        }
        let sc = if params.spatial_coherency {
            naive_sc(&x, view.width(), &cl)
        } else {
            0
        };
        cl.raw(npx, sc)
    }

    /// The main loop written out again (not shared with the fast path), per mpeg7.md 2.2.
    fn naive_cluster(px: &mut NaivePixels, npx: usize, max_colors: usize) -> Clusters {
        let mut cl = Clusters::new();
        px.assign_all(&mut cl);
        let max_k = max_colors.clamp(1, DCNMAX);
        let mut distold = f32::MAX as f64 * GRID * GRID;
        let mut eps = 1.0f64;
        let mut i = 0;
        // Exact per-pixel distortion of the current assignment.
        let distortion = |px: &NaivePixels, cl: &Clusters| -> f64 {
            let mut t: i128 = 0;
            for (p, &a) in px.x.iter().zip(&px.asg) {
                for k in 0..3 {
                    let d = (p[k] - cl.c[a][k]) as i128;
                    t += d * d;
                }
            }
            t as f64
        };
        while eps > EPSGLOB {
            if !cl.centroids() {
                px.assign_all(&mut cl);
                break;
            }
            px.assign_all(&mut cl);
            let distnew = distortion(px, &cl) / npx as f64;
            assert_eq!(distnew, cl.distortion() / npx as f64);
            eps = if distold > 0.0 {
                (distold - distnew) / distold
            } else {
                0.0
            };
            distold = distnew;
            if distnew == 0.0 {
                break;
            }
            if (i == 0 || (eps < EPSSPLT && cl.k < max_k)) && cl.k < DCNMAX {
                cl.split();
                px.assign_all(&mut cl);
                eps = 1.0;
            }
            i += 1;
        }
        cl.agglom();
        px.assign_all(&mut cl);
        // (b) centroids, removing empty clusters, then (c) assign.
        cl.centroids();
        px.assign_all(&mut cl);
        cl
    }

    /// `GetSpatialCoherency` / `GetCoherencyWithColorAllow`, literally.
    fn naive_sc(x: &[[i64; 3]], width: usize, cl: &Clusters) -> u8 {
        let n = x.len();
        let mut visited = vec![false; n];
        let mut pix = vec![0u64; cl.k];
        let mut nbr = vec![0u64; cl.k];
        let within = |p: [i64; 3], c: [i64; 3]| within_allow(dist2(as_f64(p), as_f64(c)));
        for j in 0..cl.k {
            let c = cl.c[j];
            for idx in 0..n {
                let (i, jj) = ((idx % width) as isize, (idx / width) as isize);
                if within(x[idx], c) && !visited[idx] {
                    visited[idx] = true;
                    pix[j] += 1;
                    for yy in jj - 1..=jj + 1 {
                        for xx in i - 1..=i + 1 {
                            if !(xx == i && yy == jj) {
                                let q = yy * width as isize + xx;
                                if q >= 0 && (q as usize) < n && within(x[q as usize], c) {
                                    nbr[j] += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
        coherency_from_counts(&pix, &nbr, n)
    }

    // -----------------------------------------------------------------------------------------
    // Golden data

    fn golden_pair(name: &str) -> (RgbImage, serde_json::Value) {
        golden::load(name)
    }

    pub(super) fn from_json(v: &serde_json::Value) -> DominantColor {
        let u8s = |a: &serde_json::Value| -> [u8; 3] {
            let a = a.as_array().expect("array");
            [0, 1, 2].map(|i| a[i].as_u64().expect("int") as u8)
        };
        DominantColor {
            colors: v["colors"]
                .as_array()
                .expect("colors")
                .iter()
                .map(|c| DominantColorEntry {
                    percentage: c["p"].as_u64().expect("p") as u8,
                    color: u8s(&c["c"]),
                    variance: u8s(&c["v"]),
                })
                .collect(),
            spatial_coherency: v["spatial_coherency"].as_u64().expect("sc") as u8,
        }
    }

    #[test]
    fn golden_descriptors_match_exactly() {
        let mut ex = DcdExtractor::new(DcdParams::default());
        let mut bad = vec![];
        for name in IMAGES {
            let (img, json) = golden_pair(name);
            for (ri, reg) in Region::ALL.iter().enumerate() {
                let v = img.crop(reg.rect(img.width(), img.height()));
                let got = ex.extract(&v);
                let want = from_json(&json["regions"][ri]["dcd"]);
                assert_eq!(
                    json["regions"][ri]["dcd"]["n"].as_u64(),
                    Some(want.colors.len() as u64)
                );
                if got != want {
                    bad.push(format!("{name} {reg}:\n got  {got:?}\n want {want:?}"));
                }
            }
        }
        assert!(bad.is_empty(), "{}", bad.join("\n"));
    }

    #[test]
    fn golden_raw_rgb_matches_where_colour_survives() {
        // dcd_raw (informational) lists the unquantised RGB of every colour with percent >= 1
        // of 100; our colours with percentage >= 1 of 32 are a subset in the same order.
        let mut ex = DcdExtractor::new(DcdParams::default());
        for name in IMAGES {
            let (img, json) = golden_pair(name);
            for (ri, reg) in Region::ALL.iter().enumerate() {
                let raw = ex.extract_raw(&img.crop(reg.rect(img.width(), img.height())));
                let want: Vec<[u8; 3]> = json["regions"][ri]["dcd_raw"]["colors"]
                    .as_array()
                    .expect("raw colors")
                    .iter()
                    .map(|c| {
                        let a = c["rgb"].as_array().expect("rgb");
                        [0, 1, 2].map(|i| a[i].as_u64().expect("int") as u8)
                    })
                    .collect();
                let got: Vec<[u8; 3]> = raw
                    .rgb
                    .iter()
                    .zip(&raw.counts)
                    .filter(|(_, &c)| c * 100 >= raw.counts.iter().sum::<u64>())
                    .map(|(rgb, _)| *rgb)
                    .collect();
                assert_eq!(got, want, "{name} {reg}");
            }
        }
    }

    #[test]
    fn golden_distances_match() {
        let mut ex = DcdExtractor::new(DcdParams::default());
        let mut descs = std::collections::HashMap::new();
        for name in IMAGES {
            let (img, json) = golden_pair(name);
            for (ri, reg) in Region::ALL.iter().enumerate() {
                let d = ex.extract(&img.crop(reg.rect(img.width(), img.height())));
                assert_eq!(d, from_json(&json["regions"][ri]["dcd"]));
                descs.insert(format!("{name}/{reg}"), d);
            }
        }
        let csv = golden::read("distances.csv");
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().expect("header").split(',').collect();
        let col = |n: &str| header.iter().position(|h| *h == n).expect("column");
        let (cd, cv, cs) = (col("dcd"), col("dcd_variance"), col("dcd_sc"));
        let mut checked = 0;
        for line in lines {
            let f: Vec<&str> = line.split(',').collect();
            let a = &descs[&format!("{}/{}", f[0], f[1])];
            let b = &descs[&format!("{}/{}", f[2], f[3])];
            for (c, opts) in [
                (cd, DcdMatch::default()),
                (
                    cv,
                    DcdMatch {
                        variance: true,
                        spatial_coherency: false,
                    },
                ),
                (
                    cs,
                    DcdMatch {
                        variance: false,
                        spatial_coherency: true,
                    },
                ),
            ] {
                let want: f64 = f[c].parse().expect("number");
                let got = distance(a, b, opts);
                if want == 0.0 {
                    assert!(got.abs() <= 1e-9, "{line} col {c}: got {got}");
                } else {
                    assert!(
                        ((got - want) / want).abs() <= 1e-6,
                        "{line} col {c}: got {got} want {want}"
                    );
                }
                checked += 1;
            }
        }
        assert_eq!(checked, 35 * 3);
    }

    #[test]
    fn fast_equals_naive_on_golden_regions() {
        let mut ex = DcdExtractor::new(DcdParams::default());
        for name in IMAGES {
            let (img, _) = golden_pair(name);
            for reg in [Region::Center, Region::Top] {
                let v = img.crop(reg.rect(img.width(), img.height()));
                assert_eq!(
                    ex.extract_raw(&v),
                    naive_raw(&v, &ex.params),
                    "{name} {reg}"
                );
            }
        }
    }

    /// The rendered camera-like frame of the benches (the robot's reference workload).
    fn rendered_scene() -> RgbImage {
        crate::sim::render::reference_camera_frame()
    }

    #[test]
    fn frame_api_equals_naive_on_rendered_scene_and_pinknoise() {
        for img in [rendered_scene(), golden_pair("pinknoise_320x240").0] {
            let whole = img.view();
            let rect = Region::Center.rect(img.width(), img.height());
            let centre = img.crop(rect);
            for sc in [false, true] {
                let params = DcdParams {
                    spatial_coherency: sc,
                    ..DcdParams::default()
                };
                let mut ex = DcdExtractor::new(params);
                let (a, b) = ex.extract_frame_raw(&whole, rect);
                assert_eq!(a, naive_raw(&whole, &params));
                assert_eq!(b, naive_raw(&centre, &params));
            }
        }
    }

    #[test]
    fn colours_sharing_a_key_still_split_into_leaves() {
        // Distinct colours can share a cell of the tree's 8-bit L*u*v* key, and the tree
        // must then split them by position to keep its leaves within `LEAF`. The extreme
        // case: every colour of the scene with the same code.
        let img = rendered_scene();
        let npx = img.width() * img.height();
        let mut ex = DcdExtractor::new(DcdParams {
            spatial_coherency: false,
            ..DcdParams::default()
        });
        let keyed = ex.extract_raw(&img.view());
        ex.pts.iter_mut().for_each(|p| p.code = 0);
        let one_cell = ex.cluster_points(false, npx).raw(npx, 0);
        let leaves: Vec<&Geo> = ex.tree.geo.iter().filter(|g| g.kids[0] == 0).collect();
        assert!(leaves.len() > ex.pts.len() / LEAF);
        assert!(leaves.iter().all(|g| g.end - g.start <= LEAF as u32));
        assert_eq!(one_cell, keyed, "the tree's shape changes no result");
    }

    #[test]
    fn luv_order_prunes_more_than_the_rgb_order() {
        // What the L*u*v* order is for: the same clustering with the tree built over the
        // colours in packed-RGB order (the grouping's own order) does more work.
        let img = rendered_scene();
        let params = DcdParams {
            spatial_coherency: false,
            ..DcdParams::default()
        };
        let mut ex = DcdExtractor::new(params);
        let fast = ex.extract_raw(&img.view());
        let luv_work = ex.work().evals;
        // The grouping's colours in packed-RGB order, with their RGB codes.
        ex.pts = (ex.rgb_code[..ex.n_rgb].iter().zip(&ex.grouped))
            .map(|(&code, c)| Point::on_grid(c, code))
            .collect();
        let npx = img.width() * img.height();
        let slow = ex.cluster_points(false, npx).raw(npx, 0);
        let rgb_work = ex.work().evals;
        assert_eq!(slow, fast, "the order changes no result");
        assert!(
            (luv_work as f64) < 0.5 * rgb_work as f64,
            "work in L*u*v* order {luv_work}, in RGB order {rgb_work}"
        );
    }

    #[test]
    fn colours_covering_millions_of_pixels_keep_exact_moments() {
        // A flat 16384x16384 image (the largest the decoder accepts) is 2^28 pixels of one
        // colour; 2^26 pixels times a grid coordinate already needs more than 64 bits.
        let red = rgb_to_luv([255, 0, 0]).map(to_grid);
        let blue = rgb_to_luv([0, 0, 255]).map(to_grid);
        let mut ex = DcdExtractor::new(DcdParams {
            spatial_coherency: false,
            ..DcdParams::default()
        });
        ex.pts = vec![
            Point {
                x: red,
                n: 3 << 26,
                code: 0,
            },
            Point {
                x: blue,
                n: 1 << 26,
                code: 1,
            },
        ];
        let npx = 1 << 28;
        let raw = ex.cluster_points(false, npx).raw(npx, 0);
        let mut found: Vec<(u64, [f32; 3])> = raw.counts.iter().copied().zip(raw.luv).collect();
        found.sort_by_key(|f| f.0);
        assert_eq!(
            found,
            vec![
                (1 << 26, blue.map(from_grid)),
                (3 << 26, red.map(from_grid))
            ]
        );
        assert!(raw.variances.iter().flatten().all(|&v| v == 0.0));
    }

    #[test]
    fn variance_with_sc_uses_the_xm2015_form() {
        let (img, _) = golden_pair("corridor_320x240");
        let mut ex = DcdExtractor::new(DcdParams::default());
        let a = ex.extract(&img.crop(Region::Left.rect(320, 240)));
        let b = ex.extract(&img.crop(Region::Right.rect(320, 240)));
        let v = distance(
            &a,
            &b,
            DcdMatch {
                variance: true,
                spatial_coherency: false,
            },
        );
        let vs = distance(
            &a,
            &b,
            DcdMatch {
                variance: true,
                spatial_coherency: true,
            },
        );
        let dsc = ((a.spatial_coherency as f32 / 31.0) - (b.spatial_coherency as f32 / 31.0)).abs()
            as f64;
        assert!((vs - (0.6 * v * dsc + 0.4 * v)).abs() <= 1e-9 * v);
    }

    #[test]
    fn tiny_views_and_empty_views() {
        let img = RgbImage::from_fn(40, 36, |x, y| [(x * 7) as u8, (y * 5) as u8, 90]);
        let mut ex = DcdExtractor::default();
        for (w, h) in [(1, 1), (1, 7), (7, 1), (2, 2), (8, 8)] {
            let v = img.crop(crate::vision::Rect::new(3, 2, w, h));
            let d = ex.extract(&v);
            assert!(!d.colors.is_empty());
            assert_eq!(ex.extract_raw(&v), naive_raw(&v, &ex.params));
        }
        let empty = img.crop(crate::vision::Rect::new(100, 100, 4, 4));
        assert_eq!(ex.extract(&empty), DominantColor::default());
    }

    // -----------------------------------------------------------------------------------------
    // Property tests

    /// Random images: flat, few-colour, noisy (colour or grey), smooth with noise.
    fn image_strategy(max_side: usize) -> impl Strategy<Value = (RgbImage, usize, usize)> {
        (
            8usize..=max_side,
            8usize..=max_side,
            0u8..5,
            any::<u64>(),
            1u32..40,
        )
            .prop_map(|(w, h, kind, seed, amp)| {
                let mut s = seed | 1;
                let mut rnd = move || {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    s
                };
                let palette: Vec<[u8; 3]> = (0..4)
                    .map(|_| [rnd() as u8, rnd() as u8, rnd() as u8])
                    .collect();
                let data: Vec<u8> = (0..w * h)
                    .flat_map(|i| {
                        let (x, y) = (i % w, i / w);
                        let r = rnd();
                        match kind {
                            0 => palette[0],
                            1 => palette[(r % 3) as usize],
                            2 => [r as u8, (r >> 8) as u8, (r >> 16) as u8],
                            3 => [r as u8; 3],
                            _ => {
                                let base = palette[(x * 3 / w + 2 * (y * 2 / h)) % 4];
                                let n = |v: u8, k: u64| {
                                    (v as i32 + ((k % (2 * amp as u64 + 1)) as i32 - amp as i32))
                                        .clamp(0, 255) as u8
                                };
                                [n(base[0], r), n(base[1], r >> 16), n(base[2], r >> 32)]
                            }
                        }
                    })
                    .collect();
                // RgbImage refuses frames under 32x32; build a padded one and crop in tests.
                let (pw, ph) = (w.max(32), h.max(32));
                let mut padded = vec![0u8; pw * ph * 3];
                for y in 0..h {
                    padded[y * pw * 3..y * pw * 3 + w * 3]
                        .copy_from_slice(&data[y * w * 3..(y + 1) * w * 3]);
                }
                (RgbImage::new(pw, ph, padded).expect("valid image"), w, h)
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

        #[test]
        fn fast_path_equals_naive((img, w, h) in image_strategy(96), x0 in 0usize..4, y0 in 0usize..4) {
            let v = img.crop(crate::vision::Rect::new(x0.min(w - 1), y0.min(h - 1), w - x0.min(w - 1), h - y0.min(h - 1)));
            let mut ex = DcdExtractor::new(DcdParams::default());
            let fast = ex.extract_raw(&v);
            prop_assert_eq!(&fast, &naive_raw(&v, &ex.params));
            // A second call (warm cache, reused buffers) gives the same bits.
            prop_assert_eq!(&ex.extract_raw(&v), &fast);
            // So does the smallest cache, whose sets overflow and evict all the time.
            let mut small = DcdExtractor::with_cache_bits(DcdParams::default(), MIN_CACHE_BITS);
            prop_assert_eq!(&small.extract_raw(&v), &fast);
            prop_assert_eq!(&small.extract_raw(&v), &fast);
        }

        #[test]
        fn frame_api_and_sc_off_equal_naive(
            (img, w, h) in image_strategy(120),
            rx in 0usize..130, ry in 0usize..130, rw in 0usize..130, rh in 0usize..130,
            maxc in 1usize..=8,
        ) {
            let whole = img.crop(crate::vision::Rect::new(0, 0, w, h));
            let rect = crate::vision::Rect::new(rx, ry, rw, rh);
            let centre = whole.crop(rect);
            let off = DcdParams { max_colors: maxc, spatial_coherency: false };
            let on = DcdParams { max_colors: maxc, spatial_coherency: true };
            let mut ex = DcdExtractor::new(off);
            let (a, b) = ex.extract_frame_raw(&whole, rect);
            let (na, nb) = (naive_raw(&whole, &off), naive_raw(&centre, &off));
            prop_assert_eq!(&a, &na);
            prop_assert_eq!(&b, &nb);
            prop_assert_eq!(&ex.extract_raw(&whole), &na);
            prop_assert_eq!(&ex.extract_raw(&centre), &nb);
            prop_assert_eq!(ex.extract_frame(&whole, rect), (quantise(&na), quantise(&nb)));
            // Spatial coherency off changes nothing but the coherency itself.
            let mut ex_on = DcdExtractor::new(on);
            let (mut a_on, b_on) = ex_on.extract_frame_raw(&whole, rect);
            prop_assert!(a_on.spatial_coherency != 0);
            a_on.spatial_coherency = 0;
            prop_assert_eq!(&a_on, &na);
            prop_assert_eq!(b_on.spatial_coherency == 0, centre.is_empty());
            let mut b_on = b_on;
            b_on.spatial_coherency = 0;
            prop_assert_eq!(&b_on, &nb);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

        #[test]
        fn outputs_in_range_and_distances_sane(
            (a, aw, ah) in image_strategy(640),
            (b, bw, bh) in image_strategy(200),
            maxc in 1usize..=8,
        ) {
            let mut ex = DcdExtractor::new(DcdParams { max_colors: maxc, spatial_coherency: true });
            let va = a.crop(crate::vision::Rect::new(0, 0, aw, ah));
            let vb = b.crop(crate::vision::Rect::new(0, 0, bw, bh));
            let da = ex.extract(&va);
            let db = ex.extract(&vb);
            let ra = ex.extract_raw(&va);
            for d in [&da, &db] {
                prop_assert!(!d.colors.is_empty() && d.colors.len() <= 8);
                prop_assert!(d.colors.len() <= maxc.max(2));
                prop_assert!((1..=31).contains(&d.spatial_coherency));
                for c in &d.colors {
                    prop_assert!((1..=31).contains(&c.percentage));
                    prop_assert!(c.color.iter().all(|&v| v < 32));
                    prop_assert!(c.variance.iter().all(|&v| v <= 1));
                }
            }
            prop_assert!(ra.luv.iter().flatten().all(|v| v.is_finite()));
            prop_assert!(ra.variances.iter().flatten().all(|v| v.is_finite() && *v >= 0.0));
            prop_assert_eq!(ra.counts.iter().sum::<u64>(), va.len() as u64);
            for variance in [false, true] {
                for sc in [false, true] {
                    let o = DcdMatch { variance, spatial_coherency: sc };
                    let dab = distance(&da, &db, o);
                    prop_assert!(dab.is_finite() && dab >= 0.0);
                    // Identical descriptors are at distance 0 (documented deviation).
                    prop_assert_eq!(distance(&da, &da, o), 0.0);
                }
            }
        }
    }
}
