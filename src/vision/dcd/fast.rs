//! Fast approximate DCD for the robot's per-frame features: the same XM clustering (Lloyd
//! passes with splitting, merging, quantisation) run on a colour histogram instead of on
//! pixels. Conformance stays with the exact extractor ([`super::DcdExtractor`]) and the strict
//! one ([`super::xm_f32`]); this path is selected only by the `dcd_path = "fast"` feature
//! setting, and its effect on the presence is measured by `tests/dcd_fast.rs`.
//!
//! How it differs from the exact extractor:
//! - every pixel falls into one of 32^3 bins (the top 5 bits of R, G and B, the very
//!   resolution at which the descriptor stores its colours); a bin stands for its pixels with
//!   the L*u*v* of their mean colour, linearised around the bin's centre, and with the spread
//!   of colours uniform over the bin (see `luv_table`);
//! - one pass over the frame fills two count arrays (inside and outside the centre), so the
//!   whole frame and its centre come from one histogram; the bins in use are listed as their
//!   first pixel arrives, then gathered in bin order (and their counts zeroed for the next
//!   frame) without a sweep over all 32 768 cells;
//! - the Lloyd passes run over the occupied bins (a few hundred to a few thousand on camera
//!   frames instead of 76 800 pixels) with f32 distances and f64 weighted moments; above
//!   `MAX_POINTS` bins (pure noise: twenty thousand) they are first merged into coarser bins
//!   that keep the exact moments. A pass costs O(bins x clusters) and every buffer is reused;
//! - a frame of few colours (at most `MAX_EXACT_COLOURS` distinct colours: a grey-scale
//!   camera, a flat scene) is clustered on its distinct
//!   colours at their exact L*u*v*, which gives the exact extractor's DCD (on the Himax
//!   grey-scale footage, every frame; a second pass over the pixels, hashed).
//!
//! Measured (`cargo bench --bench descriptors -- robot_describe_path`, `docs/performance.md`):
//! the DCDs of frame and centre 7-9x faster than the exact path. With the default model the
//! presence moves by more than 0.02 on 4.1 % of the frames of the test set of
//! `tests/dcd_fast.rs` (up to 0.10, on colour frames), which is why `exact` stays the default.
//!
//! The per-frame working set is the 1 MiB count array (32 bytes per bin), the occupied part
//! of the 1.5 MiB table and the point lists; the exact path streams 4.7 MB per frame.

use super::{quantise, DcdRaw, DominantColor, DCNMAX, DSTMIN, EPSGLOB, EPSSPLT, SPLFCT};
use crate::vision::color::{luv_to_rgb, rgb_to_luv};
use crate::vision::{Rect, RgbView};
use serde::{Deserialize, Serialize};

/// Which DCD the per-frame features use. `exact` (the default) is the conformance extractor;
/// `fast` is this module's histogram clustering.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DcdPath {
    #[default]
    Exact,
    Fast,
}

impl DcdPath {
    /// The name used by config files, the command line and model files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Exact => "exact",
            Self::Fast => "fast",
        }
    }

    /// Parses [`DcdPath::name`]; `None` for anything else.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "exact" => Some(Self::Exact),
            "fast" => Some(Self::Fast),
            _ => None,
        }
    }
}

/// Bits kept per channel.
const BIN_BITS: u32 = 5;
const BINS: usize = 1 << (3 * BIN_BITS);

#[inline]
fn bin_of(p: &[u8]) -> usize {
    let s = 8 - BIN_BITS;
    (((p[0] >> s) as usize) << (2 * BIN_BITS))
        | (((p[1] >> s) as usize) << BIN_BITS)
        | (p[2] >> s) as usize
}

/// Per bin: the L*u*v* of its centre colour and the local Jacobian of the conversion (central
/// differences of one level), computed once per process (48 bytes per bin, 1.5 MiB, of which a
/// frame touches only its occupied bins).
///
/// A bin stands for its pixels with the L*u*v* of their mean colour, linearised around the
/// centre (`luv + J (mean - centre)`), and with the spread of colours uniform over the bin
/// (`8² / 12` per channel through `J`). Both are needed (measured on video C): with the centre
/// colour alone, or without the spread (which the XM's distortion and split vectors see), the
/// split and stop decisions of the loop differ from the per-pixel ones on noisy frames and the
/// presence moves by up to 0.15.
fn luv_table() -> &'static [BinLuv] {
    static TABLE: std::sync::OnceLock<Vec<BinLuv>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let step = 1i32 << (8 - BIN_BITS);
        let mask = (1usize << BIN_BITS) - 1;
        (0..BINS)
            .map(|i| {
                let lo = |shift: u32| (((i >> shift) & mask) as i32) * step;
                let centre =
                    [lo(2 * BIN_BITS), lo(BIN_BITS), lo(0)].map(|v| v + CENTRE_OFFSET as i32);
                let at = |c: usize, d: i32| {
                    let mut rgb = centre;
                    rgb[c] = (rgb[c] + d).clamp(0, 255);
                    (rgb[c], rgb_to_luv(rgb.map(|v| v as u8)))
                };
                let luv = at(0, 0).1;
                let jac = std::array::from_fn(|c| {
                    let ((x0, a), (x1, b)) = (at(c, -1), at(c, 1));
                    std::array::from_fn(|q| (b[q] - a[q]) / (x1 - x0) as f32)
                });
                BinLuv { luv, jac }
            })
            .collect()
    })
}

/// The colour a bin's table entry is taken at: `8 q + 4`.
const CENTRE_OFFSET: u32 = 1 << (8 - BIN_BITS - 1);

/// Variance of an integer uniform over the 8 levels of a bin, per channel.
const BIN_VAR: f32 = ((1u32 << (2 * (8 - BIN_BITS))) - 1) as f32 / 12.0;

/// One entry of [`luv_table`].
#[derive(Clone, Copy)]
struct BinLuv {
    luv: [f32; 3],
    /// `jac[c][q]`: change of component q per level of channel c.
    jac: [[f32; 3]; 3],
}

impl BinLuv {
    /// The point standing for `n` pixels whose channel offsets in the bin sum to `off`.
    fn point(&self, n: u32, off: [u32; 3]) -> ([f32; 3], [f32; 3]) {
        let inv = 1.0 / n as f64;
        let d: [f32; 3] = off.map(|o| (o as f64 * inv) as f32 - CENTRE_OFFSET as f32);
        let mut luv = self.luv;
        let mut var = [0.0f32; 3];
        for c in 0..3 {
            for q in 0..3 {
                luv[q] += self.jac[c][q] * d[c];
                var[q] += self.jac[c][q] * self.jac[c][q] * BIN_VAR;
            }
        }
        (luv, var)
    }
}

/// Pixel counts and per-channel sums of the offsets within the bin (0..7), outside ([0]) and
/// inside ([1]) the centre. u32 sums hold 613 M pixels of one bin.
#[derive(Clone, Copy, Default, PartialEq, Eq, Debug)]
struct Cell {
    n: [u32; 2],
    off: [[u32; 3]; 2],
}

/// Weighted points (one per occupied bin), structure of arrays.
#[derive(Default)]
struct Points {
    /// Bin index of each point (5 bits per channel, R high).
    bin: Vec<u32>,
    x: [Vec<f32>; 3],
    /// Spread of the bin's pixels per component (see [`luv_table`]).
    var: [Vec<f32>; 3],
    w: Vec<f32>,
    label: Vec<u8>,
}

impl Points {
    fn clear(&mut self) {
        for v in self.x.iter_mut().chain(self.var.iter_mut()) {
            v.clear();
        }
        self.w.clear();
        self.bin.clear();
    }

    fn len(&self) -> usize {
        self.w.len()
    }

    fn push(&mut self, bin: u32, (luv, var): ([f32; 3], [f32; 3]), w: u32) {
        self.bin.push(bin);
        for q in 0..3 {
            self.x[q].push(luv[q]);
            self.var[q].push(var[q]);
        }
        self.w.push(w as f32);
    }
}

/// Weighted first and second moments of one cluster.
#[derive(Clone, Copy, Default)]
struct Moments {
    n: f64,
    s1: [f64; 3],
    s2: [f64; 3],
}

impl Moments {
    fn err(&self, c: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|q| {
            (self.s2[q] - 2.0 * c[q] * self.s1[q] + self.n * c[q] * c[q]).max(0.0)
        })
    }
}

/// The XM loop's state over weighted points.
struct Lloyd<'a> {
    pts: &'a mut Points,
    k: usize,
    c: [[f64; 3]; DCNMAX],
    w: [f64; DCNMAX],
    m: [Moments; DCNMAX],
}

impl Lloyd<'_> {
    /// Nearest centroid of every point (strict `<`, lowest index on ties) and the moments of
    /// that assignment.
    fn assign(&mut self) {
        let k = self.k;
        let cf: [[f32; 3]; DCNMAX] = std::array::from_fn(|j| self.c[j].map(|v| v as f32));
        let mut m = [Moments::default(); DCNMAX];
        let [x0, x1, x2] = &self.pts.x;
        self.pts.label.resize(x0.len(), 0);
        for i in 0..x0.len() {
            let p = [x0[i], x1[i], x2[i]];
            let mut best = 0usize;
            let mut best_d = f32::INFINITY;
            for (j, c) in cf[..k].iter().enumerate() {
                let (a, b, d) = (p[0] - c[0], p[1] - c[1], p[2] - c[2]);
                let dist = a * a + b * b + d * d;
                if dist < best_d {
                    best_d = dist;
                    best = j;
                }
            }
            self.pts.label[i] = best as u8;
            let w = self.pts.w[i] as f64;
            let mj = &mut m[best];
            mj.n += w;
            for q in 0..3 {
                let v = p[q] as f64;
                mj.s1[q] += w * v;
                mj.s2[q] += w * (v * v + self.pts.var[q][i] as f64);
            }
        }
        self.m = m;
    }

    fn distortion(&self) -> f64 {
        (0..self.k)
            .map(|j| self.m[j].err(self.c[j]).iter().sum::<f64>())
            .sum()
    }

    /// Means of the clusters; empty ones are removed (returns false then).
    fn centroids(&mut self) -> bool {
        let mut kept = 0;
        let k = self.k;
        for j in 0..k {
            let m = self.m[j];
            if m.n == 0.0 {
                continue;
            }
            self.c[kept] = m.s1.map(|s| s / m.n);
            self.w[kept] = m.n;
            self.m[kept] = m;
            kept += 1;
        }
        self.k = kept;
        kept == k
    }

    fn split(&mut self) {
        let mut jmax = 0;
        let mut distmax = 0.0;
        let mut errs = [[0.0f64; 3]; DCNMAX];
        for j in 0..self.k {
            errs[j] = self.m[j].err(self.c[j]);
            let d: f64 = errs[j].iter().sum();
            if d > distmax {
                distmax = d;
                jmax = j;
            }
        }
        let w = self.w[jmax].max(1.0);
        let c = self.c[jmax];
        let kn = self.k;
        for q in 0..3 {
            let delta = SPLFCT * (errs[jmax][q] / w).sqrt();
            self.c[kn][q] = c[q] + delta;
            self.c[jmax][q] = c[q] - delta;
        }
        self.w[kn] = 0.0;
        self.k += 1;
    }

    fn agglom(&mut self) {
        loop {
            let mut distmin = f64::MAX;
            let (mut ja_min, mut jb_min) = (0, 0);
            for ja in 0..self.k {
                for jb in 0..ja {
                    let d: f64 = (0..3)
                        .map(|q| (self.c[ja][q] - self.c[jb][q]).powi(2))
                        .sum();
                    if d < distmin {
                        distmin = d;
                        ja_min = ja;
                        jb_min = jb;
                    }
                }
            }
            if distmin > DSTMIN {
                break;
            }
            let (w1, w2) = (self.w[ja_min], self.w[jb_min]);
            let wt = (w1 + w2).max(f64::MIN_POSITIVE);
            for q in 0..3 {
                self.c[jb_min][q] = (w1 * self.c[ja_min][q] + w2 * self.c[jb_min][q]) / wt;
            }
            self.w[jb_min] += w1;
            for t in ja_min..self.k - 1 {
                self.c[t] = self.c[t + 1];
                self.w[t] = self.w[t + 1];
            }
            self.k -= 1;
            if !(self.k > 1 && distmin < DSTMIN) {
                break;
            }
        }
    }

    /// The exact extractor's loop (`super::cluster`), step for step, on the weighted points.
    fn run(mut self, npx: usize, max_colors: usize) -> DcdRaw {
        let max_k = max_colors.clamp(1, DCNMAX);
        self.assign();
        let mut distold = f32::MAX as f64;
        let mut eps = 1.0f64;
        let mut i = 0usize;
        while eps > EPSGLOB {
            if !self.centroids() {
                self.assign();
                break;
            }
            self.assign();
            let distnew = self.distortion() / npx as f64;
            eps = if distold > 0.0 {
                (distold - distnew) / distold
            } else {
                0.0
            };
            distold = distnew;
            if distnew == 0.0 {
                break;
            }
            if (i == 0 || (eps < EPSSPLT && self.k < max_k)) && self.k < DCNMAX {
                self.split();
                self.assign();
                eps = 1.0;
            }
            i += 1;
        }
        self.agglom();
        self.assign();
        self.centroids();
        self.assign();
        let k = self.k;
        let luv: Vec<[f32; 3]> = (0..k).map(|j| self.c[j].map(|v| v as f32)).collect();
        DcdRaw {
            rgb: luv.iter().map(|&c| luv_to_rgb(c)).collect(),
            luv,
            counts: self.w[..k].iter().map(|&w| w.round() as u64).collect(),
            weights: self.w[..k]
                .iter()
                .map(|&w| (w / npx as f64) as f32)
                .collect(),
            variances: (0..k)
                .map(|j| {
                    let e = self.m[j].err(self.c[j]);
                    let w = self.w[j].max(1.0);
                    e.map(|v| v / w)
                })
                .collect(),
            spatial_coherency: 0,
        }
    }
}

/// The fast DCD extractor (no spatial coherency: the features do not use it). Reuse one per
/// camera: its buffers are kept between frames.
pub struct FastDcd {
    max_colors: usize,
    /// Per bin: pixels outside and inside the centre rectangle; all zero between calls.
    counts: Vec<Cell>,
    whole: Points,
    centre: Points,
    /// The points merged to coarser bins when there are too many (see [`coarsen`]).
    coarse: Points,
    acc: Vec<Acc>,
    /// The frame's distinct colours when it has few (see [`FastDcd::exact_colours`]).
    colours: ColourTable,
    /// The bins the current frame's pixels fell into.
    occupied: Vec<u32>,
}

impl Default for FastDcd {
    fn default() -> Self {
        Self::new(DCNMAX)
    }
}

impl FastDcd {
    pub fn new(max_colors: usize) -> Self {
        Self {
            max_colors,
            counts: vec![Cell::default(); BINS],
            whole: Points::default(),
            centre: Points::default(),
            coarse: Points::default(),
            acc: Vec::new(),
            colours: ColourTable::new(),
            occupied: Vec::new(),
        }
    }

    /// The DCD of one view.
    pub fn extract(&mut self, view: &RgbView) -> DominantColor {
        self.histogram(view, None);
        let (npx, max_colors) = (view.len(), self.max_colors);
        let pts = coarsen(&mut self.whole, &mut self.coarse, &mut self.acc);
        quantise(&cluster(pts, npx, max_colors))
    }

    /// The DCDs of a frame and of a rectangle of it, from one histogram.
    pub fn extract_frame(&mut self, whole: &RgbView, rect: Rect) -> (DominantColor, DominantColor) {
        let centre_px = whole.crop(rect).len();
        self.histogram(whole, Some(rect));
        let max_colors = self.max_colors;
        let pts = coarsen(&mut self.whole, &mut self.coarse, &mut self.acc);
        let a = quantise(&cluster(pts, whole.len(), max_colors));
        let pts = coarsen(&mut self.centre, &mut self.coarse, &mut self.acc);
        let b = quantise(&cluster(pts, centre_px, max_colors));
        (a, b)
    }

    /// Counts the view's pixels per bin (split by the rectangle), then gathers the occupied
    /// bins as points and zeroes the counts.
    fn histogram(&mut self, view: &RgbView, rect: Option<Rect>) {
        let (w, h) = (view.width(), view.height());
        let r = rect.map(|r| {
            let x0 = r.x.min(w);
            let x1 = (r.x + r.w).min(w);
            let y0 = r.y.min(h);
            let y1 = (r.y + r.h).min(h);
            (x0, x1, y0, y1)
        });
        let (counts, occupied) = (&mut self.counts, &mut self.occupied);
        occupied.clear();
        for y in 0..h {
            let row = view.row(y);
            match r {
                Some((x0, x1, y0, y1)) if y >= y0 && y < y1 => {
                    add_pixels(counts, occupied, &row[..3 * x0], 0);
                    add_pixels(counts, occupied, &row[3 * x0..3 * x1], 1);
                    add_pixels(counts, occupied, &row[3 * x1..], 0);
                }
                _ => add_pixels(counts, occupied, row, 0),
            }
        }
        // In bin order, as a sweep over the whole array would gather them (the points' order
        // is that of the sums in the passes), without visiting the 32 768 cells.
        occupied.sort_unstable();
        let table = luv_table();
        self.whole.clear();
        self.centre.clear();
        for &i in occupied.iter() {
            let (i, c) = (i as usize, &mut counts[i as usize]);
            let [out, inside] = c.n;
            let t = &table[i];
            let off: [u32; 3] = std::array::from_fn(|k| c.off[0][k] + c.off[1][k]);
            self.whole
                .push(i as u32, t.point(out + inside, off), out + inside);
            if inside != 0 {
                self.centre
                    .push(i as u32, t.point(inside, c.off[1]), inside);
            }
            *c = Cell::default();
        }
        // Every occupied bin holds a distinct colour at least: with more bins than that there
        // are more colours, and the second pass would only find it out.
        if self.whole.len() <= MAX_EXACT_COLOURS {
            self.exact_colours(view, r);
        }
    }

    /// On a frame of few colours (a grey-scale camera: 32 occupied bins on the grey axis; a
    /// flat scene), clusters its distinct colours themselves, each at its exact L*u*v*, as the
    /// exact extractor does: there a bin of eight grey levels assigned as one moves a
    /// cluster's mean and its share by whole bins, and the DCD flips where the exact one does
    /// not. Leaves the bin points as they are when the frame has more than
    /// [`MAX_EXACT_COLOURS`] distinct colours (then the bins are fine enough).
    fn exact_colours(&mut self, view: &RgbView, r: Option<(usize, usize, usize, usize)>) {
        let t = &mut self.colours;
        t.clear();
        let (w, h) = (view.width(), view.height());
        for y in 0..h {
            let row = view.row(y);
            let inside = |x: usize| match r {
                Some((x0, x1, y0, y1)) => (y0..y1).contains(&y) && (x0..x1).contains(&x),
                None => false,
            };
            for (x, p) in row.chunks_exact(3).enumerate().take(w) {
                let code = (u32::from(p[0]) << 16) | (u32::from(p[1]) << 8) | u32::from(p[2]);
                if !t.add(code, inside(x) as usize) {
                    t.clear();
                    return;
                }
            }
        }
        t.used.sort_unstable_by_key(|&slot| t.key[slot as usize]);
        self.whole.clear();
        self.centre.clear();
        for &slot in &t.used {
            let (code, [out, inside]) = (t.key[slot as usize], t.n[slot as usize]);
            let rgb = [(code >> 16) as u8, (code >> 8) as u8, code as u8];
            let luv = rgb_to_luv(rgb);
            let bin = bin_of(&rgb) as u32;
            self.whole.push(bin, (luv, [0.0; 3]), out + inside);
            if inside != 0 {
                self.centre.push(bin, (luv, [0.0; 3]), inside);
            }
        }
        t.clear();
    }
}

/// Most distinct colours clustered one by one: every grey level (a grey-scale camera), and no
/// more points than the occupied bins of a colour frame, so the passes cost what they would.
const MAX_EXACT_COLOURS: usize = 256;
/// Slots of the colour table: a power of two, four per colour it may hold (short probes).
const COLOUR_SLOTS: usize = 4 * MAX_EXACT_COLOURS;
const EMPTY_SLOT: u32 = u32::MAX;

/// An open-addressing count table of 24-bit colours (outside and inside the centre), at most
/// [`MAX_EXACT_COLOURS`] of them; reused between frames (12 KiB).
struct ColourTable {
    key: Vec<u32>,
    n: Vec<[u32; 2]>,
    /// The slots in use, for the gather and for clearing only what was used.
    used: Vec<u32>,
}

impl ColourTable {
    fn new() -> Self {
        Self {
            key: vec![EMPTY_SLOT; COLOUR_SLOTS],
            n: vec![[0; 2]; COLOUR_SLOTS],
            used: Vec::with_capacity(MAX_EXACT_COLOURS),
        }
    }

    /// Counts one pixel; `false` when it would be colour number `MAX_EXACT_COLOURS + 1`.
    #[inline]
    fn add(&mut self, code: u32, side: usize) -> bool {
        // Fibonacci hashing: neighbouring colours land far apart.
        let mut slot = (code.wrapping_mul(0x9E37_79B1) >> 20) as usize & (COLOUR_SLOTS - 1);
        loop {
            let k = self.key[slot];
            if k == code {
                self.n[slot][side] += 1;
                return true;
            }
            if k == EMPTY_SLOT {
                if self.used.len() == MAX_EXACT_COLOURS {
                    return false;
                }
                self.key[slot] = code;
                self.n[slot] = [0; 2];
                self.n[slot][side] = 1;
                self.used.push(slot as u32);
                return true;
            }
            slot = (slot + 1) & (COLOUR_SLOTS - 1);
        }
    }

    fn clear(&mut self) {
        for &slot in &self.used {
            self.key[slot as usize] = EMPTY_SLOT;
        }
        self.used.clear();
    }
}

/// Most points a Lloyd pass visits: above this the bins are merged into coarser ones. A pass
/// costs points x clusters; a noisy camera frame occupies a few thousand 5-bit bins, pure noise
/// (the golden pink-noise image) twenty thousand.
const MAX_POINTS: usize = 1024;

/// Weighted moments of one coarse bin.
#[derive(Clone, Copy, Default)]
struct Acc {
    n: f64,
    s1: [f64; 3],
    s2: [f64; 3],
}

/// The points to cluster: `fine` itself when it has at most [`MAX_POINTS`] points, otherwise
/// its points merged into bins with 1, 2 or 3 bits fewer per channel (the first level that
/// fits, at most 3), each keeping the exact weight, mean and second moments (spread included)
/// of what it merges, so distortions and split vectors are those of the fine points for any
/// assignment at the coarse level.
fn coarsen<'a>(fine: &'a mut Points, coarse: &'a mut Points, acc: &mut Vec<Acc>) -> &'a mut Points {
    if fine.len() <= MAX_POINTS {
        return fine;
    }
    let mut drop = 1;
    loop {
        let bits = BIN_BITS - drop;
        let key = |b: u32| {
            let m = (1u32 << BIN_BITS) - 1;
            let (r, g, bl) = ((b >> (2 * BIN_BITS)) & m, (b >> BIN_BITS) & m, b & m);
            (((r >> drop) << (2 * bits)) | ((g >> drop) << bits) | (bl >> drop)) as usize
        };
        acc.clear();
        acc.resize(1 << (3 * bits), Acc::default());
        for i in 0..fine.len() {
            let a = &mut acc[key(fine.bin[i])];
            let w = fine.w[i] as f64;
            a.n += w;
            for q in 0..3 {
                let x = fine.x[q][i] as f64;
                a.s1[q] += w * x;
                a.s2[q] += w * (x * x + fine.var[q][i] as f64);
            }
        }
        let used = acc.iter().filter(|a| a.n > 0.0).count();
        if used <= MAX_POINTS || drop == 3 {
            break;
        }
        drop += 1;
    }
    coarse.clear();
    for (k, a) in acc.iter().enumerate().filter(|(_, a)| a.n > 0.0) {
        let mean: [f64; 3] = a.s1.map(|s| s / a.n);
        let var: [f32; 3] =
            std::array::from_fn(|q| (a.s2[q] / a.n - mean[q] * mean[q]).max(0.0) as f32);
        coarse.push(k as u32, (mean.map(|v| v as f32), var), 0);
        *coarse.w.last_mut().expect("just pushed") = a.n as f32;
    }
    coarse
}

/// Counts a run of pixels into their bins (`side`: 0 outside the centre, 1 inside), listing
/// each bin in `occupied` when its first pixel arrives.
#[inline]
fn add_pixels(counts: &mut [Cell], occupied: &mut Vec<u32>, run: &[u8], side: usize) {
    let m = (1u8 << (8 - BIN_BITS)) - 1;
    for p in run.chunks_exact(3) {
        let bin = bin_of(p);
        let c = &mut counts[bin];
        if c.n[0] | c.n[1] == 0 {
            occupied.push(bin as u32);
        }
        c.n[side] += 1;
        let o = &mut c.off[side];
        o[0] += (p[0] & m) as u32;
        o[1] += (p[1] & m) as u32;
        o[2] += (p[2] & m) as u32;
    }
}

fn cluster(pts: &mut Points, npx: usize, max_colors: usize) -> DcdRaw {
    if npx == 0 || pts.w.is_empty() {
        return DcdRaw::empty();
    }
    Lloyd {
        pts,
        k: 1,
        c: [[0.0; 3]; DCNMAX],
        w: [0.0; DCNMAX],
        m: [Moments::default(); DCNMAX],
    }
    .run(npx, max_colors)
}

/// The DCD extractor the per-frame features use: exact or fast, by [`DcdPath`].
pub enum PathDcd {
    Exact(Box<super::DcdExtractor>),
    Fast(Box<FastDcd>),
}

impl PathDcd {
    /// An extractor without spatial coherency (what the features match on).
    pub fn new(path: DcdPath) -> Self {
        Self::with_cache_bits(path, super::CACHE_BITS)
    }

    /// Like [`PathDcd::new`], the exact path's L*u*v* cache with 2^`cache_bits` sets (see
    /// [`super::DcdExtractor::with_cache_bits`]; the fast path has no such cache).
    pub fn with_cache_bits(path: DcdPath, cache_bits: u32) -> Self {
        match path {
            DcdPath::Exact => Self::Exact(Box::new(super::DcdExtractor::with_cache_bits(
                super::DcdParams {
                    spatial_coherency: false,
                    ..super::DcdParams::default()
                },
                cache_bits,
            ))),
            DcdPath::Fast => Self::Fast(Box::default()),
        }
    }

    pub fn path(&self) -> DcdPath {
        match self {
            Self::Exact(_) => DcdPath::Exact,
            Self::Fast(_) => DcdPath::Fast,
        }
    }

    pub fn extract(&mut self, view: &RgbView) -> DominantColor {
        match self {
            Self::Exact(x) => x.extract(view),
            Self::Fast(x) => x.extract(view),
        }
    }

    pub fn extract_frame(&mut self, whole: &RgbView, rect: Rect) -> (DominantColor, DominantColor) {
        match self {
            Self::Exact(x) => x.extract_frame(whole, rect),
            Self::Fast(x) => x.extract_frame(whole, rect),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{Region, RgbImage};

    fn noisy_frame(seed: u64) -> RgbImage {
        let mut s = seed | 1;
        RgbImage::from_fn(320, 240, |x, y| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let n = (s % 21) as i32 - 10;
            let base: [i32; 3] = if y < 100 {
                [120, 160, 220]
            } else if (120..200).contains(&x) && y > 110 {
                [40, 150, 60]
            } else {
                [110, 90, 60]
            };
            base.map(|b| (b + n).clamp(0, 255) as u8)
        })
    }

    #[test]
    fn a_grey_scale_cameras_frames_get_the_exact_extractors_dcds() {
        // Real grey-scale footage (the Himax collision set): 32 occupied bins on the grey
        // axis, where whole-bin assignment would move shares and colours by whole bins.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/himax");
        let mut exact = super::super::DcdExtractor::new(super::super::DcdParams {
            spatial_coherency: false,
            ..Default::default()
        });
        let mut fast = FastDcd::default();
        let mut frames = 0;
        for seq in ["test_2", "test_15"] {
            let mut names: Vec<_> = std::fs::read_dir(dir.join(seq))
                .expect("himax sequence")
                .map(|e| e.expect("entry").path())
                .filter(|p| p.extension().is_some_and(|e| e == "pgm"))
                .collect();
            names.sort();
            for path in names.iter().step_by(4) {
                let img = RgbImage::open(path).expect("frame");
                let rect = Region::Center.rect(img.width(), img.height());
                assert_eq!(
                    fast.extract_frame(&img.view(), rect),
                    exact.extract_frame(&img.view(), rect),
                    "{}",
                    path.display()
                );
                frames += 1;
                // A colourful frame in between: the bins again, the colour table left empty.
                let (w, _) = fast.extract_frame(&noisy_frame(frames).view(), rect);
                assert!(!w.colors.is_empty());
                assert!(fast.colours.used.is_empty());
                assert!(fast.colours.key.iter().all(|&k| k == EMPTY_SLOT));
            }
        }
        assert!(frames >= 20, "{frames} frames compared");
    }

    #[test]
    fn frame_api_equals_separate_calls_and_counts_are_zeroed_between_frames() {
        let img = noisy_frame(3);
        let rect = Region::Center.rect(320, 240);
        let mut fx = FastDcd::default();
        let (whole, centre) = fx.extract_frame(&img.view(), rect);
        assert!(fx.counts.iter().all(|c| *c == Cell::default()));
        assert_eq!(whole, FastDcd::default().extract(&img.view()));
        assert_eq!(centre, FastDcd::default().extract(&img.crop(rect)));
        // Same frame again on the reused extractor: same result.
        assert_eq!(fx.extract_frame(&img.view(), rect), (whole, centre));
    }

    #[test]
    fn fast_finds_the_same_dominant_colours_as_exact_on_a_noisy_three_colour_frame() {
        let img = noisy_frame(11);
        let mut exact = super::super::DcdExtractor::new(super::super::DcdParams {
            spatial_coherency: false,
            ..Default::default()
        });
        let mut fast = FastDcd::default();
        for region in [Region::Whole, Region::Center] {
            let v = img.crop(region.rect(320, 240));
            let (e, f) = (exact.extract(&v), fast.extract(&v));
            let m = super::super::DcdMatch::default();
            // The distance between the two descriptors is small against the distance to
            // another scene (the same frame without its obstacle colour).
            let d = super::super::distance(&e, &f, m);
            let other = RgbImage::from_fn(320, 240, |_, y| {
                if y < 100 {
                    [120, 160, 220]
                } else {
                    [110, 90, 60]
                }
            });
            let far =
                super::super::distance(&e, &exact.extract(&other.crop(region.rect(320, 240))), m);
            assert!(
                d < 0.2 * far,
                "{region}: fast vs exact {d}, vs other scene {far}"
            );
            let pe: u32 = e.colors.iter().map(|c| c.percentage as u32).sum();
            let pf: u32 = f.colors.iter().map(|c| c.percentage as u32).sum();
            assert!(pe.abs_diff(pf) <= 2, "{e:?} {f:?}");
        }
    }

    #[test]
    fn flat_tiny_and_empty_views() {
        let flat = RgbImage::from_fn(40, 30, |_, _| [30, 140, 60]);
        let mut fx = FastDcd::default();
        let d = fx.extract(&flat.view());
        assert_eq!(d.colors.len(), 1);
        assert_eq!(d.colors[0].percentage, 31);
        let img = noisy_frame(5);
        for (w, h) in [(1, 1), (3, 1), (1, 4), (7, 5)] {
            let d = fx.extract(&img.crop(Rect::new(2, 3, w, h)));
            assert!(!d.colors.is_empty() && d.colors.len() <= DCNMAX);
        }
        let empty = img.crop(Rect::new(400, 0, 3, 3));
        assert_eq!(fx.extract(&empty), DominantColor::default());
        let (a, b) = fx.extract_frame(&img.view(), Rect::new(500, 500, 10, 10));
        assert!(!a.colors.is_empty());
        assert_eq!(b, DominantColor::default());
    }

    #[test]
    fn names_round_trip() {
        for p in [DcdPath::Exact, DcdPath::Fast] {
            assert_eq!(DcdPath::parse(p.name()), Some(p));
        }
        assert_eq!(DcdPath::parse("quick"), None);
        assert_eq!(DcdPath::default(), DcdPath::Exact);
    }
}
