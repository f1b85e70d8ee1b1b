//! Edge Histogram Descriptor (EHD): the 4 x 4 sub-image histogram of five edge types, exactly
//! as the MPEG-7 XM (MPEG7FEX `EdgeHistExtraction.cpp`, `mpeg7.md` sections 4 and 7) computes
//! it, with the XM matching function (`EdgeHistogramSearch`: L1 over global x5, local and
//! semi-global values reconstructed from the three-bit indices).
//!
//! This module owns EHD extraction and matching. Perception calls [`EhdExtractor::extract`]
//! on the 160 x 120 centre of every frame (and the other regions), and uses
//! [`EdgeHistogram::amount`] as the thesis' "amount of edges" feature; the `descriptors`
//! command prints the bins.
//!
//! Pipeline: grey = truncated f32 mean of R, G, B (`color::ehd_gray`); regions whose shorter
//! side is under 70 px are bilinearly upsampled so that it becomes 70; non-overlapping square
//! blocks of side `2 floor(sqrt(floor(w h / 1100)) / 2)` (at least 2) from (0, 0); each block's
//! 2 x 2 sub-block means give five filter strengths, the largest (earlier type on ties) wins
//! unless it is below 11; per sub-image the fraction of blocks of each type is quantised to the
//! nearest-by-midpoint entry of the XM table.
//!
//! XM quirks:
//! - 15 (grey is the truncated channel mean, not luma): reproduced.
//! - 16 (integer division before the square root; a block belongs to the sub-image of its
//!   top-left corner, so sub-images hold different block counts): reproduced.
//! - 17 (an edge exactly on a block boundary is invisible): reproduced (it is what the block
//!   grid does).
//! - 18 (the upsampler reads one pixel past the last column and one row past the last row):
//!   the column neighbour is reproduced, the row neighbour is clamped. The XM indexes the grey
//!   image linearly (`x + 1 + y * width`), so the "right neighbour" of the last column is the
//!   first pixel of the *next* row; that is inside its buffer and defined, and the reference
//!   output depends on it: the 324 x 244 golden frame's 61 px high top and bottom regions
//!   (-> 372 x 70, every column covered by a block) differ from the reference in three
//!   vertical/non-directional bins of the right sub-image column when the neighbour is
//!   clamped instead (`docs/mpeg7.md`). Only reads outside the XM's buffer are decisions: the
//!   row after the last one is the last row (edge replication) and the single pixel past the
//!   end is the last pixel. For 320 x 60 (-> 373 x 70) neither is covered by any block.
//! - Decisions where the XM divides 0 by 0: an empty view, and any sub-image that receives no
//!   block (only for extremely elongated regions, e.g. 1 x 640 -> 70 x 44800 with 52 px blocks,
//!   where three of the four sub-image columns get none), give local value 0 (index 0).
//!
//! Fast path (exactly equal to the per-pixel reference in the tests): only the pixels that
//! blocks cover are converted to grey, one row at a time, and summed in integers (exact) into
//! one cell per half block over the top and the bottom half rows of the current block row; a
//! block's four quadrant sums are then four cells. The per-block float code (means, strengths,
//! comparisons) is the XM's, operation for operation, on those exact sums, written branch-free;
//! a division by a power-of-two sub-block area is the (identical) multiplication by its
//! reciprocal. The truncated f32 mean equals the integer `(R + G + B) / 3`
//! for all 2^24 colours (tested). Upsampling computes only the pixels that blocks cover, with
//! per-column and per-row source indices and weights computed once per region size.

use super::RgbView;

/// 16 sub-images x 5 edge types.
pub const NUM_BINS: usize = 80;

/// Length of the matching vector: global (5), local (80), semi-global (65).
pub const NUM_MATCH_VALUES: usize = 150;

const NUM_TYPES: usize = 5;
const NUM_SUB_IMAGES: usize = 16;

/// `Te_Define`: a block whose strongest filter response is below this has no edge.
const EDGE_THRESHOLD: f64 = 11.0;

/// `Desired_Num_of_Blocks`.
const DESIRED_NUM_BLOCKS: usize = 1100;

/// Regions whose shorter side is below this are upsampled to it.
const MIN_SIDE_PX: usize = 70;

/// XM `QuantTable[5][8]`: reconstructed local value of each three-bit index, per edge type
/// (vertical, horizontal, 45 degrees, 135 degrees, non-directional).
pub const QUANT_TABLE: [[f64; 8]; NUM_TYPES] = [
    [
        0.010867, 0.057915, 0.099526, 0.144849, 0.195573, 0.260504, 0.358031, 0.530128,
    ],
    [
        0.012266, 0.069934, 0.125879, 0.182307, 0.243396, 0.314563, 0.411728, 0.564319,
    ],
    [
        0.004193, 0.025852, 0.046860, 0.068519, 0.093286, 0.123490, 0.161505, 0.228960,
    ],
    [
        0.004174, 0.025924, 0.046232, 0.067163, 0.089655, 0.115391, 0.151904, 0.217745,
    ],
    [
        0.006778, 0.051667, 0.108650, 0.166257, 0.224226, 0.285691, 0.356375, 0.450972,
    ],
];

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdgeHistogram {
    /// 80 three-bit indices, sub-image major, types vertical, horizontal, 45, 135, non-dir.
    pub bins: [u8; NUM_BINS],
}

impl EdgeHistogram {
    /// The reconstructed local histogram `Q[t][bins[5 s + t]]` (what the XM matches on).
    pub fn local_values(&self) -> [f64; NUM_BINS] {
        std::array::from_fn(|i| QUANT_TABLE[i % NUM_TYPES][(self.bins[i] & 7) as usize])
    }

    /// Amount of edges: the sum of the 80 reconstructed local bin values `Q[t][bins[5 s + t]]`
    /// (the thesis' "amount of edges in the centre region" feature, computed on whatever region
    /// this descriptor describes). It is a dequantised quantity, so an edgeless region does not
    /// give 0 but the floor `16 * sum_t Q[t][0] = 0.612448`; the maximum is
    /// `16 * sum_t Q[t][7] = 31.873984`.
    pub fn amount(&self) -> f64 {
        self.local_values().iter().sum()
    }

    /// The 150 XM matching values (`EHD_Make_Global_SemiGlobal`): [0..5] the global histogram
    /// (sum over the 16 sub-images, times 5/16), [5..85] the local values, [85..150] the
    /// semi-global means over 4 sub-images: 4 columns, 4 rows, 4 quadrants, the centre.
    pub fn match_values(&self) -> [f64; NUM_MATCH_VALUES] {
        let mut t = [0.0f64; NUM_MATCH_VALUES];
        t[5..85].copy_from_slice(&self.local_values());
        for j in (0..NUM_BINS).step_by(NUM_TYPES) {
            for i in 0..NUM_TYPES {
                t[i] += t[5 + i + j];
            }
        }
        for v in t.iter_mut().take(NUM_TYPES) {
            *v = *v * 5.0 / 16.0;
        }
        let mean4 = |t: &[f64; NUM_MATCH_VALUES], a: usize, b: usize, c: usize, d: usize| {
            (t[5 + a] + t[5 + b] + t[5 + c] + t[5 + d]) / 4.0
        };
        // Sub-image columns.
        for j in 0..20 {
            t[85 + j] = mean4(&t, j, 20 + j, 40 + j, 60 + j);
        }
        // Sub-image rows.
        for j in 0..20 {
            let k = 20 * (j / 5) + j % 5;
            t[105 + j] = mean4(&t, k, k + 5, k + 10, k + 15);
        }
        // Upper quadrants, lower quadrants.
        for j in 0..10 {
            let k = 10 * (j / 5) + j % 5;
            t[125 + j] = mean4(&t, k, k + 5, k + 20, k + 25);
            t[135 + j] = mean4(&t, k + 40, k + 45, k + 60, k + 65);
        }
        // Centre four sub-images.
        for j in 0..5 {
            t[145 + j] = mean4(&t, 25 + j, 30 + j, 45 + j, 50 + j);
        }
        t
    }
}

/// XM `GetBlockSize` plus the minimum of 2: `floor(sqrt(floor(w h / 1100)) / 2) * 2`.
fn block_size(width: usize, height: usize) -> usize {
    let temp = ((width * height / DESIRED_NUM_BLOCKS) as f64).sqrt();
    (((temp / 2.0) as usize) * 2).max(2)
}

/// The divisor `block * block / 4.0` of the XM sub-block means, with its exact reciprocal when
/// it is a power of two (then `sum * (1 / area)` and `sum / area` are the same double; this is
/// the case for the robot's 4 and 8 px blocks and saves the divisions).
#[derive(Clone, Copy, Debug)]
struct SubBlockArea {
    area: f64,
    inverse: Option<f64>,
}

impl SubBlockArea {
    fn new(block: usize) -> Self {
        let quarter = block * block;
        let area = quarter as f64 / 4.0;
        let exact_inverse = quarter.is_multiple_of(4) && (quarter / 4).is_power_of_two();
        Self {
            area,
            inverse: exact_inverse.then(|| 1.0 / area),
        }
    }

    #[inline(always)]
    fn mean(&self, sum: u32) -> f64 {
        match self.inverse {
            Some(inv) => sum as f64 * inv,
            None => sum as f64 / self.area,
        }
    }
}

/// XM `GetEdgeFeature` on the four quadrant sums of one block: the winning edge type
/// (0 vertical, 1 horizontal, 2 45 degrees, 3 135 degrees, 4 non-directional) and whether it
/// reaches the threshold (otherwise the block has no edge). The expressions are the
/// reference's, in its order, so rounding and ties agree; written without branches because
/// on textured images the outcome is unpredictable.
#[inline(always)]
fn edge_type(sums: [u32; 4], area: &SubBlockArea) -> (usize, bool) {
    let d1 = area.mean(sums[0]);
    let d2 = area.mean(sums[1]);
    let d3 = area.mean(sums[2]);
    let d4 = area.mean(sums[3]);
    let e_h = (d1 + d2 - (d3 + d4)).abs();
    let e_v = (d1 + d3 - (d2 + d4)).abs();
    let e_45 = std::f64::consts::SQRT_2 * (d1 - d4).abs();
    let e_135 = std::f64::consts::SQRT_2 * (d2 - d3).abs();
    let e_m = 2.0 * (d1 - d2 - d3 + d4).abs();
    // Strict `>` in the XM order: an earlier type wins a tie.
    let mut e_max = e_v;
    let mut index = 0;
    for (t, e) in [(1, e_h), (2, e_45), (3, e_135), (4, e_m)] {
        let better = e > e_max;
        e_max = if better { e } else { e_max };
        index = if better { t } else { index };
    }
    (index, e_max >= EDGE_THRESHOLD)
}

/// The three-bit index of one local value: the smallest j with x <= (Q[j] + Q[j+1]) / 2,
/// the last threshold being 1.0 (XM `SetEdgeHistogram`).
fn quantise(x: f64, edge_type: usize) -> u8 {
    let q = &QUANT_TABLE[edge_type];
    (0..7).find(|&j| x <= (q[j] + q[j + 1]) / 2.0).unwrap_or(7) as u8
}

/// Grey of one packed RGB pixel: the integer `(R + G + B) / 3`. `color::ehd_gray` (the f32
/// mean, truncated) is the definition; the two are equal for every colour (tested).
#[inline(always)]
fn gray3(p: &[u8]) -> u32 {
    (p[0] as u32 + p[1] as u32 + p[2] as u32) / 3
}

/// Block layout of a (possibly upsampled) grey image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Grid {
    width: usize,
    height: usize,
    block: usize,
    cols: usize,
    rows: usize,
}

impl Grid {
    fn new(width: usize, height: usize) -> Self {
        let block = block_size(width, height);
        // Blocks start at 0, block, ... while start <= side - block.
        Self {
            width,
            height,
            block,
            cols: width / block,
            rows: height / block,
        }
    }

    /// Pixels per row that blocks cover.
    fn used_width(&self) -> usize {
        self.cols * self.block
    }
}

/// Source indices and weight of one upsampled coordinate.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    lo: usize,
    hi: usize,
    weight: f64,
}

/// The XM's `floor(i / scale)`, its `+ 1` neighbour and the fraction, for a row: the
/// neighbour row past the last one (outside the XM's buffer) is clamped to the last row.
fn row_tap(i: usize, scale: f64, src_len: usize) -> Tap {
    let t = col_tap(i, scale, src_len);
    Tap {
        hi: t.hi.min(src_len - 1),
        ..t
    }
}

/// The same for a column, where the `+ 1` neighbour is *not* clamped: the XM indexes the
/// grey image linearly (`x + 1 + y * width`), so at the last column it reads the first pixel
/// of the next row. `hi == src_len` means exactly that (see [`EhdExtractor::extract_upsampled`]).
fn col_tap(i: usize, scale: f64, src_len: usize) -> Tap {
    let f = i as f64 / scale;
    let fl = f.floor();
    let lo = (fl as usize).min(src_len - 1);
    Tap {
        lo,
        hi: lo + 1,
        weight: f - fl,
    }
}

/// Upsampled size of a region whose shorter side is `min_side` (< 70): `(int)(side s + 0.5)`.
fn upsampled_size(width: usize, height: usize) -> (f64, usize, usize) {
    let scale = MIN_SIDE_PX as f64 / width.min(height) as f64;
    let w = (width as f64 * scale + 0.5) as usize;
    let h = (height as f64 * scale + 0.5) as usize;
    (scale, w, h)
}

/// Reusable EHD extractor: scratch buffers and the upsampling taps of the last region size.
#[derive(Default)]
pub struct EhdExtractor {
    /// Per half-block column of the current block row: grey sum over the top half rows
    /// (two cells per block: its top-left and top-right quadrant sums).
    top: Vec<u32>,
    /// The same over the bottom half rows.
    bottom: Vec<u32>,
    /// The full grey image of the view (upsampling source only).
    gray: Vec<u8>,
    /// One grey row (direct path) or one upsampled grey row, covered columns only.
    row: Vec<u8>,
    /// Region size the taps were computed for.
    taps_for: (usize, usize),
    col_taps: Vec<Tap>,
    row_taps: Vec<Tap>,
}

/// Per-call tallies: edge blocks per bin, blocks per sub-image.
struct Tally {
    edges: [u32; NUM_BINS],
    blocks: [u32; NUM_SUB_IMAGES],
}

impl Tally {
    fn new() -> Self {
        Self {
            edges: [0; NUM_BINS],
            blocks: [0; NUM_SUB_IMAGES],
        }
    }

    fn into_histogram(self) -> EdgeHistogram {
        EdgeHistogram {
            bins: std::array::from_fn(|i| {
                let blocks = self.blocks[i / NUM_TYPES];
                let x = if blocks == 0 {
                    0.0
                } else {
                    self.edges[i] as f64 / blocks as f64
                };
                quantise(x, i % NUM_TYPES)
            }),
        }
    }
}

impl EhdExtractor {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn extract(&mut self, view: &RgbView) -> EdgeHistogram {
        let (w, h) = (view.width(), view.height());
        if w == 0 || h == 0 {
            return Tally::new().into_histogram();
        }
        if w.min(h) < MIN_SIDE_PX {
            self.extract_upsampled(view)
        } else {
            self.extract_direct(view)
        }
    }

    fn prepare(&mut self, grid: &Grid) {
        let cells = 2 * grid.cols;
        self.top.clear();
        self.top.resize(cells, 0);
        self.bottom.clear();
        self.bottom.resize(cells, 0);
        self.row.clear();
        self.row.resize(grid.used_width(), 0);
    }

    /// Adds grey row `dy` of the current block row (already in `self.row`) to the cells.
    fn add_row(&mut self, grid: &Grid, dy: usize) {
        let half = grid.block / 2;
        let (cells, first) = if dy < half {
            (&mut self.top, dy == 0)
        } else {
            (&mut self.bottom, dy == half)
        };
        accumulate_cells(&self.row, half, cells, first);
    }

    /// Regions of at least 70 x 70: grey conversion of the covered pixels fused into the cells.
    fn extract_direct(&mut self, view: &RgbView) -> EdgeHistogram {
        let grid = Grid::new(view.width(), view.height());
        self.prepare(&grid);
        let used = grid.used_width();
        let half = grid.block / 2;
        let mut tally = Tally::new();
        for by in 0..grid.rows {
            let y0 = by * grid.block;
            for dy in 0..grid.block {
                let rgb = &view.row(y0 + dy)[..3 * used];
                let (cells, first) = if dy < half {
                    (&mut self.top, dy == 0)
                } else {
                    (&mut self.bottom, dy == half)
                };
                accumulate_rgb_cells(rgb, half, cells, first);
            }
            classify_block_row(&grid, y0, &self.top, &self.bottom, &mut tally);
        }
        tally.into_histogram()
    }

    /// Regions with a side under 70: grey image, bilinear upsampling of the covered pixels.
    fn extract_upsampled(&mut self, view: &RgbView) -> EdgeHistogram {
        let (w, h) = (view.width(), view.height());
        let (scale, up_w, up_h) = upsampled_size(w, h);
        let grid = Grid::new(up_w, up_h);
        self.prepare(&grid);
        let used = grid.used_width();
        if self.taps_for != (w, h) {
            self.col_taps = (0..used).map(|i| col_tap(i, scale, w)).collect();
            self.row_taps = (0..grid.rows * grid.block)
                .map(|j| row_tap(j, scale, h))
                .collect();
            self.taps_for = (w, h);
        }
        self.gray.clear();
        for y in 0..h {
            self.gray
                .extend(view.row(y).chunks_exact(3).map(|p| gray3(p) as u8));
        }
        // The XM's last-column neighbour of the last row lies one past its buffer
        // (undefined); this pad repeats the last pixel there, the edge replication of quirk 18.
        let last = self.gray[w * h - 1];
        self.gray.push(last);
        let mut tally = Tally::new();
        for by in 0..grid.rows {
            let y0 = by * grid.block;
            for dy in 0..grid.block {
                let rt = self.row_taps[y0 + dy];
                // One pixel more than the row: a column tap's `hi == w` is the next row's
                // first pixel, as in the XM's linear indexing.
                let north = &self.gray[rt.lo * w..(rt.lo + 1) * w + 1];
                let south = &self.gray[rt.hi * w..(rt.hi + 1) * w + 1];
                for (out, ct) in self.row.iter_mut().zip(&self.col_taps) {
                    *out = bilinear(north, south, ct, rt.weight);
                }
                self.add_row(&grid, dy);
            }
            classify_block_row(&grid, y0, &self.top, &self.bottom, &mut tally);
        }
        tally.into_histogram()
    }
}

/// The XM bilinear blend, in its operation order: top and bottom blends along x with the
/// integer differences, then along y, `+ 0.5` and truncation.
#[inline]
fn bilinear(north: &[u8], south: &[u8], ct: &Tap, ns_weight: f64) -> u8 {
    let (nw, ne) = (north[ct.lo] as i32, north[ct.hi] as i32);
    let (sw, se) = (south[ct.lo] as i32, south[ct.hi] as i32);
    let ew_top = nw as f64 + ct.weight * (ne - nw) as f64;
    let ew_bottom = sw as f64 + ct.weight * (se - sw) as f64;
    (ew_top + ns_weight * (ew_bottom - ew_top) + 0.5) as u8
}

/// Classifies the blocks of one block row from its half-block cell sums: `top[2 bx]` and
/// `top[2 bx + 1]` are the top-left and top-right quadrant sums of block `bx`.
fn classify_block_row(grid: &Grid, y0: usize, top: &[u32], bottom: &[u32], tally: &mut Tally) {
    let area = SubBlockArea::new(grid.block);
    let sub_row = (y0 * 4 / grid.height) * 4;
    for (bx, (t, b)) in top.chunks_exact(2).zip(bottom.chunks_exact(2)).enumerate() {
        let x0 = bx * grid.block;
        let sub = x0 * 4 / grid.width + sub_row;
        let (edge, is_edge) = edge_type([t[0], t[1], b[0], b[1]], &area);
        tally.blocks[sub] += 1;
        tally.edges[NUM_TYPES * sub + edge] += is_edge as u32;
    }
}

/// Adds one grey row into the half-block cell sums of the current block row (`first`: the
/// first row of this half, which overwrites instead of adding).
#[inline]
fn accumulate_cells(gray: &[u8], half: usize, cells: &mut [u32], first: bool) {
    // Fixed run lengths for the usual block sizes (4 px centre, 8 px whole frame, up to 16 px
    // blocks), so the compiler unrolls and vectorises them; any other length is a loop.
    match half {
        1 => accumulate_fixed::<1>(gray, cells, first),
        2 => accumulate_fixed::<2>(gray, cells, first),
        3 => accumulate_fixed::<3>(gray, cells, first),
        4 => accumulate_fixed::<4>(gray, cells, first),
        5 => accumulate_fixed::<5>(gray, cells, first),
        6 => accumulate_fixed::<6>(gray, cells, first),
        7 => accumulate_fixed::<7>(gray, cells, first),
        8 => accumulate_fixed::<8>(gray, cells, first),
        _ => {
            for (c, run) in cells.iter_mut().zip(gray.chunks_exact(half)) {
                let v: u32 = run.iter().map(|&g| g as u32).sum();
                *c = if first { v } else { *c + v };
            }
        }
    }
}

#[inline(always)]
fn accumulate_fixed<const H: usize>(gray: &[u8], cells: &mut [u32], first: bool) {
    for (c, run) in cells.iter_mut().zip(gray.chunks_exact(H)) {
        let v: u32 = run.iter().map(|&g| g as u32).sum();
        *c = if first { v } else { *c + v };
    }
}

/// [`accumulate_cells`] straight from packed RGB: each cell gains the grey values of its
/// `half` pixels, without storing a grey row.
#[inline]
fn accumulate_rgb_cells(rgb: &[u8], half: usize, cells: &mut [u32], first: bool) {
    match half {
        1 => accumulate_rgb_fixed::<1>(rgb, cells, first),
        2 => accumulate_rgb_fixed::<2>(rgb, cells, first),
        3 => accumulate_rgb_fixed::<3>(rgb, cells, first),
        4 => accumulate_rgb_fixed::<4>(rgb, cells, first),
        5 => accumulate_rgb_fixed::<5>(rgb, cells, first),
        6 => accumulate_rgb_fixed::<6>(rgb, cells, first),
        7 => accumulate_rgb_fixed::<7>(rgb, cells, first),
        8 => accumulate_rgb_fixed::<8>(rgb, cells, first),
        _ => {
            for (c, run) in cells.iter_mut().zip(rgb.chunks_exact(3 * half)) {
                let v: u32 = run.chunks_exact(3).map(gray3).sum();
                *c = if first { v } else { *c + v };
            }
        }
    }
}

#[inline(always)]
fn accumulate_rgb_fixed<const H: usize>(rgb: &[u8], cells: &mut [u32], first: bool) {
    for (c, run) in cells.iter_mut().zip(rgb.chunks_exact(3 * H)) {
        let v: u32 = run.chunks_exact(3).map(gray3).sum();
        *c = if first { v } else { *c + v };
    }
}

/// EHD of a view with a fresh extractor.
pub fn extract(view: &RgbView) -> EdgeHistogram {
    EhdExtractor::new().extract(view)
}

/// XM `EdgeHistogramSearch`: L1 over the 150 reconstructed matching values
/// ([`EdgeHistogram::match_values`]).
pub fn distance(a: &EdgeHistogram, b: &EdgeHistogram) -> f64 {
    let (ta, tb) = (a.match_values(), b.match_values());
    ta.iter().zip(&tb).map(|(x, y)| (x - y).abs()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{color, Rect, Region, RgbImage};
    use proptest::prelude::*;

    use crate::vision::golden::{self, IMAGES, SIZES};

    // ---- naive reference: the XM C code transcribed pixel by pixel ----

    fn naive_local(view: &RgbView) -> [f64; 80] {
        let gray = view.to_gray(color::ehd_gray);
        let (xsize, ysize) = (gray.width, gray.height);
        let mut local = [0.0; 80];
        if xsize == 0 || ysize == 0 {
            return local;
        }
        let min_size = xsize.min(ysize);
        let (img, w, h) = if min_size < 70 {
            let scale = 70.0 / min_size as f64;
            let re_x = (xsize as f64 * scale + 0.5) as usize;
            let re_y = (ysize as f64 * scale + 0.5) as usize;
            // The XM's linear indexing `x + y * xsize`: x == xsize is the next row's first
            // pixel. Decisions where it reads outside the buffer: a row past the last is the
            // last row, and the one pixel past the end is the last pixel.
            let at = |x: usize, y: usize| {
                let i = x + y.min(ysize - 1) * xsize;
                gray.data[i.min(xsize * ysize - 1)] as i32
            };
            let mut out = vec![0u8; re_x * re_y];
            for j in 0..re_y {
                for i in 0..re_x {
                    let ew = i as f64 / scale - (i as f64 / scale).floor();
                    let ns = j as f64 / scale - (j as f64 / scale).floor();
                    let x = (i as f64 / scale).floor() as usize;
                    let y = (j as f64 / scale).floor() as usize;
                    let (nw, ne, sw, se) = (at(x, y), at(x + 1, y), at(x, y + 1), at(x + 1, y + 1));
                    let top = nw as f64 + ew * (ne - nw) as f64;
                    let bottom = sw as f64 + ew * (se - sw) as f64;
                    out[i + j * re_x] = (top + ns * (bottom - top) + 0.5) as u8;
                }
            }
            (out, re_x, re_y)
        } else {
            (gray.data.clone(), xsize, ysize)
        };
        let temp = ((w * h / 1100) as f64).sqrt();
        let bs = (((temp / 2.0) as usize) * 2).max(2);
        let mut count = [0u32; 16];
        let mut edges = [0u32; 80];
        let mut j = 0;
        while j + bs <= h {
            let mut i = 0;
            while i + bs <= w {
                let sub = i * 4 / w + (j * 4 / h) * 4;
                count[sub] += 1;
                let (mut d1, mut d2, mut d3, mut d4) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                for y in 0..bs {
                    for x in 0..bs {
                        let v = img[(j + y) * w + i + x] as f64;
                        match (y < bs / 2, x < bs / 2) {
                            (true, true) => d1 += v,
                            (true, false) => d2 += v,
                            (false, true) => d3 += v,
                            (false, false) => d4 += v,
                        }
                    }
                }
                let a = (bs * bs) as f64 / 4.0;
                let (d1, d2, d3, d4) = (d1 / a, d2 / a, d3 / a, d4 / a);
                let e = [
                    (d1 + d3 - (d2 + d4)).abs(),
                    (d1 + d2 - (d3 + d4)).abs(),
                    2f64.sqrt() * (d1 - d4).abs(),
                    2f64.sqrt() * (d2 - d3).abs(),
                    2.0 * (d1 - d2 - d3 + d4).abs(),
                ];
                let mut best = 0;
                for t in 1..5 {
                    if e[t] > e[best] {
                        best = t;
                    }
                }
                if e[best] >= 11.0 {
                    edges[sub * 5 + best] += 1;
                }
                i += bs;
            }
            j += bs;
        }
        for i in 0..80 {
            if count[i / 5] > 0 {
                local[i] = edges[i] as f64 / count[i / 5] as f64;
            }
        }
        local
    }

    fn naive_extract(view: &RgbView) -> EdgeHistogram {
        let local = naive_local(view);
        let mut bins = [0u8; 80];
        for i in 0..80 {
            let q = &QUANT_TABLE[i % 5];
            let mut j = 0;
            loop {
                let th = if j < 7 { (q[j] + q[j + 1]) / 2.0 } else { 1.0 };
                if local[i] <= th || j == 7 {
                    break;
                }
                j += 1;
            }
            bins[i] = j as u8;
        }
        EdgeHistogram { bins }
    }

    // ---- helpers ----

    fn region_named(name: &str) -> Region {
        Region::from_name(name).expect("golden region name")
    }

    // ---- unit checks ----

    #[test]
    fn integer_gray_equals_ehd_gray_for_every_colour() {
        for r in 0..=255u8 {
            for g in 0..=255u8 {
                for b in 0..=255u8 {
                    assert_eq!(gray3(&[r, g, b]) as u8, color::ehd_gray([r, g, b]));
                }
            }
        }
    }

    #[test]
    fn block_sizes_of_the_reference_table() {
        assert_eq!(block_size(320, 240), 8);
        assert_eq!(block_size(160, 120), 4);
        assert_eq!(block_size(80, 240), 4);
        assert_eq!(upsampled_size(320, 60).1, 373);
        assert_eq!(upsampled_size(320, 60).2, 70);
        assert_eq!(Grid::new(373, 70).block, 4);
        assert_eq!((Grid::new(373, 70).cols, Grid::new(373, 70).rows), (93, 17));
        assert_eq!(block_size(10, 10), 2);
    }

    #[test]
    fn amount_bounds() {
        let none = EdgeHistogram { bins: [0; 80] };
        let full = EdgeHistogram { bins: [7; 80] };
        assert!((none.amount() - 0.612448).abs() < 1e-12);
        assert!((full.amount() - 31.873984).abs() < 1e-12);
        assert_eq!(distance(&none, &none), 0.0);
    }

    #[test]
    fn left_red_right_blue_edge_on_a_block_boundary_is_invisible() {
        let img = RgbImage::from_fn(
            320,
            240,
            |x, _| if x < 160 { [255, 0, 0] } else { [0, 0, 255] },
        );
        assert_eq!(extract(&img.view()).bins, [0; 80]);
    }

    // ---- conformance ----

    #[test]
    fn golden_descriptors_match_exactly() {
        let mut ex = EhdExtractor::new();
        let mut failures = Vec::new();
        for image in IMAGES.into_iter().chain(SIZES) {
            let (img, json) = golden::load(image);
            let regions = json["regions"].as_array().unwrap();
            assert_eq!(regions.len(), 6);
            for (reg, rj) in Region::ALL.into_iter().zip(regions) {
                assert_eq!(rj["region"].as_str().unwrap(), reg.name());
                let want: Vec<u8> = rj["ehd"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap() as u8)
                    .collect();
                let view = img.crop(reg.rect(img.width(), img.height()));
                let got = ex.extract(&view);
                assert_eq!(got, naive_extract(&view), "{image} {reg}: fast vs naive");
                if got.bins[..] != want[..] {
                    failures.push(format!("{image} {reg}: {:?} vs {want:?}", got.bins));
                }
            }
        }
        assert!(
            failures.is_empty(),
            "EHD differs from golden: {failures:#?}"
        );
    }

    #[test]
    fn golden_distances_match() {
        let text = golden::read("distances.csv");
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = header.iter().position(|h| *h == "ehd").unwrap();
        let mut ex = EhdExtractor::new();
        let mut describe = |image: &str, region: &str| {
            let (img, _) = golden::load(image);
            ex.extract(&img.crop(region_named(region).rect(img.width(), img.height())))
        };
        let mut rows = 0;
        for line in lines.filter(|l| !l.trim().is_empty()) {
            let f: Vec<&str> = line.split(',').collect();
            let want: f64 = f[col].parse().unwrap();
            let a = describe(f[0], f[1]);
            let b = describe(f[2], f[3]);
            let got = distance(&a, &b);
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

    // ---- robustness ----

    #[test]
    fn every_small_size_works_and_matches_naive() {
        let img = RgbImage::from_fn(200, 200, |x, y| {
            let v = ((x * 37) ^ (y * 91)) as u8;
            [v, v.wrapping_mul(3), (x + y) as u8]
        });
        let mut ex = EhdExtractor::new();
        let sizes = (1..=12).flat_map(|w| (1..=12).map(move |h| (w, h))).chain([
            (1, 200),
            (200, 1),
            (69, 70),
            (70, 69),
            (70, 70),
            (3, 150),
            (199, 68),
        ]);
        for (w, h) in sizes {
            let v = img.crop(Rect::new(1, 2, w, h));
            let d = ex.extract(&v);
            assert_eq!(d, naive_extract(&v), "{w}x{h}");
            assert!(d.bins.iter().all(|&b| b <= 7));
        }
        // Empty views.
        assert_eq!(ex.extract(&img.crop(Rect::new(0, 0, 0, 0))).bins, [0; 80]);
        assert_eq!(ex.extract(&img.crop(Rect::new(300, 0, 5, 5))).bins, [0; 80]);
    }

    #[test]
    fn extremely_elongated_regions_leave_sub_images_empty_without_nan() {
        // 1 x 640 is upsampled to 70 x 44800 with 52 px blocks: one block column only.
        let img = RgbImage::from_fn(32, 640, |x, y| [(x * 7) as u8, (y * 13) as u8, 9]);
        let v = img.crop(Rect::new(5, 0, 1, 640));
        let d = extract(&v);
        assert_eq!(d, naive_extract(&v));
        assert!(d.amount().is_finite());
    }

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
            let period = 1 + (seed >> 40) as usize % 23;
            RgbImage::from_fn(w, h, |x, y| {
                let v = next();
                match kind {
                    0 => palette[0],
                    1 => palette[((x / period) + (y / period)) % 4],
                    2 => [v as u8, (v >> 8) as u8, (v >> 16) as u8],
                    3 => [v as u8; 3],
                    _ => palette[(v % 2) as usize],
                }
            })
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        #[test]
        fn fast_equals_naive_and_outputs_are_sane(img in arb_image(640, 480)) {
            let mut ex = EhdExtractor::new();
            let mut all = Vec::new();
            for reg in Region::ALL {
                let view = img.crop(reg.rect(img.width(), img.height()));
                let d = ex.extract(&view);
                prop_assert_eq!(&d, &naive_extract(&view), "{}", reg);
                prop_assert!(d.bins.iter().all(|&b| b <= 7));
                let amount = d.amount();
                prop_assert!(amount.is_finite() && (0.6..=32.0).contains(&amount));
                prop_assert_eq!(distance(&d, &d), 0.0);
                all.push(d);
            }
            for a in &all {
                for b in &all {
                    let dist = distance(a, b);
                    prop_assert!(dist.is_finite() && dist >= 0.0);
                    prop_assert!((dist - distance(b, a)).abs() <= 1e-12);
                }
            }
        }
    }
}
