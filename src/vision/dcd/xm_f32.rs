//! Strict DCD: the XM's own floating-point arithmetic, pixel by pixel in raster order, for the
//! conformance surface (`odbot descriptors`).
//!
//! The exact extractor of the parent module computes centroids as exact means on a 2^-32
//! grid. The XM (MPEG7FEX `DominantColorExtraction.cpp`) instead accumulates each centroid as
//! an **f32 running sum over the pixels in raster order** (`m_Centroids[j][k] += luv`), then
//! divides by the f32 pixel count in double and stores the quotient as f32. That sum depends
//! on the pixel order and rounds at every step; on the noisy golden frame
//! (`cmos_noise_green_notebook_162`, bottom region) the difference moves a few pixels across a
//! cluster border and the first colour's count from 1801+ (reference, percentage 3) to 1799
//! (exact means, percentage 2; see `docs/mpeg7.md`). Reproducing the reference there needs
//! the XM's sums themselves, so this module transcribes the arithmetic of every step:
//!
//! - distances: `d = (float)(p - c)` (f32 subtraction), `d1² + d2² + d3²` in f64, strict `<`
//!   from cluster 0 and `FLT_MAX` as the start (Cluster); the total distortion is the f64 sum
//!   in raster order divided by the pixel count;
//! - centroids: f32 sums and f32 counts, `(float)((double)sum / count)` (Centroids);
//! - split: f64 error sums per component in raster order, divided by the f32 weight of the
//!   previous centroid pass; `c ± (double)(float)0.1 · sqrt(var)` stored as f32 (Split);
//! - merge: f32 differences, f64 squares, weight-weighted f64 mean stored as f32, f32 weight
//!   sums (Agglom);
//! - variances: f32 running sums of f64 squares of f32 differences, divided by the f32 weight
//!   (Vars); weights `(float)count / (float)npx`, percentage `(int)(31.99999 · w)`;
//! - spatial coherency: f32 squared distance, compared after a double square root with the
//!   f32 `sqrt(255)`.
//!
//! The loop, the stopping rules and the decisions of the parent module are the same
//! (XM-2015: stop at zero distortion, remove empty clusters and stop, drop 0 % colours), so
//! the only difference from [`super::DcdExtractor`] is the rounding. The cost is that of the
//! XM, O(pixels x clusters) per pass with no grouping of colours: a few tens of milliseconds
//! per 320 x 240 region, fine for a command that describes one image and never used per
//! frame.

use super::{
    coherency_from_counts, neighbour_counts, quantise, DcdParams, DcdRaw, DominantColor, DCNMAX,
    DSTMIN, EPSGLOB, EPSSPLT,
};
use crate::vision::color::{luv_to_rgb, rgb_to_luv};
use crate::vision::RgbView;

/// `float splfct = (float) SPLFCT`, used as a double.
const SPLIT_FACTOR: f64 = 0.1f32 as f64;

/// The XM state: per-pixel L*u*v* and nearest cluster, and the f32 codebook.
struct XmState {
    luv: Vec<[f32; 3]>,
    closest: Vec<u8>,
    k: usize,
    centroids: [[f32; 3]; DCNMAX],
    weights: [f32; DCNMAX],
}

/// `(double)(a - b)` with the subtraction in f32, as C evaluates `float - float`.
#[inline]
fn diff(a: f32, b: f32) -> f64 {
    (a - b) as f64
}

impl XmState {
    fn new(view: &RgbView) -> Self {
        let mut luv = Vec::with_capacity(view.len());
        for y in 0..view.height() {
            luv.extend(
                view.row(y)
                    .chunks_exact(3)
                    .map(|p| rgb_to_luv([p[0], p[1], p[2]])),
            );
        }
        let n = luv.len();
        Self {
            luv,
            closest: vec![0; n],
            k: 1,
            centroids: [[0.0; 3]; DCNMAX],
            weights: [0.0; DCNMAX],
        }
    }

    /// XM `Cluster`: nearest centroid of every pixel; returns the mean distortion.
    fn assign(&mut self) -> f64 {
        let k = self.k;
        let cs = &self.centroids;
        let mut total = 0.0f64;
        for (p, slot) in self.luv.iter().zip(self.closest.iter_mut()) {
            let mut jmin = 0;
            let mut distmin = f32::MAX as f64;
            for (j, c) in cs[..k].iter().enumerate() {
                let d1 = diff(p[0], c[0]);
                let d2 = diff(p[1], c[1]);
                let d3 = diff(p[2], c[2]);
                let dist = d1 * d1 + d2 * d2 + d3 * d3;
                if dist < distmin {
                    jmin = j;
                    distmin = dist;
                }
            }
            *slot = jmin as u8;
            total += distmin;
        }
        total / self.luv.len() as f64
    }

    /// XM `Centroids` with XM-2015's removal of empty clusters: returns false if one was
    /// removed (the caller then re-assigns and stops, as the exact extractor does).
    fn centroids(&mut self) -> bool {
        let k = self.k;
        let mut sums = [[0.0f32; 3]; DCNMAX];
        let mut counts = [0.0f32; DCNMAX];
        for (p, &j) in self.luv.iter().zip(&self.closest) {
            let j = j as usize;
            counts[j] += 1.0;
            sums[j][0] += p[0];
            sums[j][1] += p[1];
            sums[j][2] += p[2];
        }
        let mut kept = 0;
        for j in 0..k {
            if counts[j] == 0.0 {
                continue;
            }
            let w = counts[j] as f64;
            self.centroids[kept] = sums[j].map(|s| (s as f64 / w) as f32);
            self.weights[kept] = counts[j];
            kept += 1;
        }
        let all_kept = kept == k;
        self.k = kept;
        all_kept
    }

    /// XM `Split`: the cluster with the largest total error is split along
    /// 0.1·sqrt(error / previous weight) per component.
    fn split(&mut self) {
        let k = self.k;
        let mut sq = [[0.0f64; 3]; DCNMAX];
        for (p, &j) in self.luv.iter().zip(&self.closest) {
            let j = j as usize;
            let c = self.centroids[j];
            for q in 0..3 {
                let d = diff(p[q], c[q]);
                sq[j][q] += d * d;
            }
        }
        let mut jmax = 0;
        let mut distmax = 0.0f64;
        for j in 0..k {
            let total = sq[j][0] + sq[j][1] + sq[j][2];
            if total > distmax {
                jmax = j;
                distmax = total;
            }
        }
        let w = self.weights[jmax] as f64;
        let c = self.centroids[jmax];
        for q in 0..3 {
            let delta = SPLIT_FACTOR * (sq[jmax][q] / w).sqrt();
            self.centroids[k][q] = (c[q] as f64 + delta) as f32;
            self.centroids[jmax][q] = (c[q] as f64 - delta) as f32;
        }
        self.k += 1;
    }

    /// XM `Agglom`: merge the closest pair while its squared distance is at most 255.
    fn agglom(&mut self) {
        loop {
            let mut distmin = f32::MAX as f64;
            let (mut ja_min, mut jb_min) = (0, 0);
            for ja in 0..self.k {
                for jb in 0..ja {
                    let (a, b) = (self.centroids[ja], self.centroids[jb]);
                    let d1 = diff(a[0], b[0]);
                    let d2 = diff(a[1], b[1]);
                    let d3 = diff(a[2], b[2]);
                    let d = d1 * d1 + d2 * d2 + d3 * d3;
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
            let w1 = self.weights[ja_min] as f64;
            let w2 = self.weights[jb_min] as f64;
            let (a, b) = (self.centroids[ja_min], self.centroids[jb_min]);
            for q in 0..3 {
                self.centroids[jb_min][q] =
                    ((w1 * a[q] as f64 + w2 * b[q] as f64) / (w1 + w2)) as f32;
            }
            self.weights[jb_min] = (self.weights[jb_min] as f64 + w1) as f32;
            for t in ja_min..self.k - 1 {
                self.centroids[t] = self.centroids[t + 1];
                self.weights[t] = self.weights[t + 1];
            }
            self.k -= 1;
            if !(self.k > 1 && distmin < DSTMIN) {
                break;
            }
        }
    }

    /// XM `Vars`: f32 running sums, divided by the weights of the last centroid pass.
    fn variances(&self) -> Vec<[f64; 3]> {
        let mut v = [[0.0f32; 3]; DCNMAX];
        for (p, &j) in self.luv.iter().zip(&self.closest) {
            let j = j as usize;
            let c = self.centroids[j];
            for q in 0..3 {
                let d = diff(p[q], c[q]);
                v[j][q] = (v[j][q] as f64 + d * d) as f32;
            }
        }
        (0..self.k)
            .map(|j| v[j].map(|s| (s / self.weights[j]) as f64))
            .collect()
    }

    /// XM `GetSpatialCoherency`: per pixel, which centroids lie within the f32 `sqrt(255)`;
    /// the visited-mask scans and the row-wrapping neighbourhood are the parent's.
    fn spatial_coherency(&self, width: usize) -> u8 {
        let allow = (DSTMIN.sqrt() as f32) as f64;
        let k = self.k;
        let mask: Vec<u8> = self
            .luv
            .iter()
            .map(|p| {
                let mut m = 0u8;
                for (j, c) in self.centroids[..k].iter().enumerate() {
                    let (a, b, d) = (c[0] - p[0], c[1] - p[1], c[2] - p[2]);
                    let d2: f32 = a * a + b * b + d * d;
                    if (d2 as f64).sqrt() < allow {
                        m |= 1 << j;
                    }
                }
                m
            })
            .collect();
        let (pix, nbr) = neighbour_counts(&mask, width);
        coherency_from_counts(&pix[..k], &nbr[..k], self.luv.len())
    }
}

/// The unquantised strict result of one view (see the module docs).
pub fn extract_raw(view: &RgbView, params: &DcdParams) -> DcdRaw {
    let npx = view.len();
    if npx == 0 {
        return DcdRaw::empty();
    }
    let mut s = XmState::new(view);
    let max_k = params.max_colors.clamp(1, DCNMAX);
    s.assign();
    let mut distold = f32::MAX as f64;
    let mut eps = 1.0f64;
    let mut i = 0usize;
    while eps > EPSGLOB {
        if !s.centroids() {
            s.assign();
            break;
        }
        let distnew = s.assign();
        eps = if distold > 0.0 {
            (distold - distnew) / distold
        } else {
            0.0
        };
        distold = distnew;
        if distnew == 0.0 {
            break;
        }
        if (i == 0 || (eps < EPSSPLT && s.k < max_k)) && s.k < DCNMAX {
            s.split();
            s.assign();
            eps = 1.0;
        }
        i += 1;
    }
    s.agglom();
    s.assign();
    s.centroids();
    s.assign();
    let spatial_coherency = if params.spatial_coherency {
        s.spatial_coherency(view.width())
    } else {
        0
    };
    let luv: Vec<[f32; 3]> = s.centroids[..s.k].to_vec();
    DcdRaw {
        rgb: luv.iter().map(|&c| luv_to_rgb(c)).collect(),
        luv,
        counts: s.weights[..s.k].iter().map(|&w| w as u64).collect(),
        weights: s.weights[..s.k].iter().map(|&w| w / npx as f32).collect(),
        variances: s.variances(),
        spatial_coherency,
    }
}

/// The strict DCD of one view, quantised as the MPEG-7 binary form.
pub fn extract(view: &RgbView, params: &DcdParams) -> DominantColor {
    quantise(&extract_raw(view, params))
}

#[cfg(test)]
mod tests {
    use super::super::tests::from_json;
    use super::*;
    use crate::vision::golden::{self, IMAGES, SIZES};
    use crate::vision::{Rect, Region, RgbImage};

    #[test]
    fn every_golden_region_of_both_sets_matches_exactly() {
        let params = DcdParams::default();
        let mut bad = vec![];
        for name in IMAGES.into_iter().chain(SIZES) {
            let (img, json) = golden::load(name);
            for (ri, reg) in Region::ALL.iter().enumerate() {
                let v = img.crop(reg.rect(img.width(), img.height()));
                let got = extract(&v, &params);
                let want = from_json(&json["regions"][ri]["dcd"]);
                if got != want {
                    bad.push(format!("{name} {reg}:\n got  {got:?}\n want {want:?}"));
                }
            }
        }
        assert!(bad.is_empty(), "{}", bad.join("\n"));
    }

    #[test]
    fn the_noisy_bottom_region_needs_the_f32_sums() {
        // The reference's first colour has percentage 3, i.e. at least 1801 of 19200 pixels;
        // exact means put 1799 there (percentage 2), the XM's f32 centroid sums 1802.
        let (img, _) = golden::load(SIZES[1]);
        let v = img.crop(Region::Bottom.rect(img.width(), img.height()));
        let strict = extract_raw(&v, &DcdParams::default());
        let exact = super::super::DcdExtractor::default().extract_raw(&v);
        assert!(strict.counts[0] >= 1801, "{:?}", strict.counts);
        assert!(exact.counts[0] <= 1800, "{:?}", exact.counts);
        assert_eq!(extract(&v, &DcdParams::default()).colors[0].percentage, 3);
        // Both assign every pixel.
        assert_eq!(strict.counts.iter().sum::<u64>(), 19200);
    }

    #[test]
    fn tiny_empty_and_small_colour_count_views_give_valid_descriptors() {
        let img = RgbImage::from_fn(64, 64, |x, y| {
            let v = (x * 37 + y * 91) as u8;
            [v, v.wrapping_mul(7), (x ^ y) as u8]
        });
        for max_colors in [1, 3, 8] {
            let params = DcdParams {
                max_colors,
                spatial_coherency: true,
            };
            for (w, h) in [(1, 1), (1, 9), (9, 1), (2, 2), (5, 7), (32, 32), (33, 61)] {
                let d = extract(&img.crop(Rect::new(3, 2, w, h)), &params);
                assert!(!d.colors.is_empty() && d.colors.len() <= max_colors.max(2));
                assert!(d.colors.iter().all(|c| c.percentage <= 31));
                let total: u32 = d.colors.iter().map(|c| c.percentage as u32).sum();
                assert!(total <= 32, "{w}x{h}: {d:?}");
                assert!((1..=31).contains(&d.spatial_coherency));
            }
        }
        let empty = img.crop(Rect::new(100, 100, 4, 4));
        assert_eq!(
            extract(&empty, &DcdParams::default()),
            DominantColor::default()
        );
        // A flat view: one colour, all pixels, no NaN from the pure-colour failure.
        let flat = RgbImage::from_fn(40, 30, |_, _| [30, 140, 60]);
        let d = extract(&flat.view(), &DcdParams::default());
        assert_eq!(d.colors.len(), 1);
        assert_eq!(d.colors[0].percentage, 31);
    }
}
