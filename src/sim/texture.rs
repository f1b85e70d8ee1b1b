//! Mip-mapped, tiling textures for the scene renderer, and the procedural default images the
//! project makes itself (ground, sky panorama, barrel obstacle).
//!
//! The renderer looks a texture up with the footprint of the pixel on the textured surface
//! (trilinear filtering between mip levels), so distant ground blurs into its mean colour
//! instead of aliasing into noise that the descriptors would read as texture. User images
//! (PNG) can replace every default.

use crate::rng::lattice_hash;
use crate::vision::RgbImage;

/// One mip level: float RGB (0..255), row-major. Sides are powers of two (see
/// [`MipTexture::from_image`]) so wrapping is a mask, not a division: the renderer samples
/// several texels per pixel and this is its inner loop.
#[derive(Clone, Debug)]
struct Level {
    width: usize,
    height: usize,
    texels: Vec<[f32; 3]>,
}

impl Level {
    #[inline]
    fn texel(&self, x: i64, y: i64, wrap_y: bool) -> [f32; 3] {
        let xi = (x as usize) & (self.width - 1);
        let yi = if wrap_y {
            (y as usize) & (self.height - 1)
        } else {
            y.clamp(0, self.height as i64 - 1) as usize
        };
        self.texels[yi * self.width + xi]
    }

    /// Bilinear sample at texel coordinates of level 0 scaled to this level.
    #[inline]
    fn bilinear(&self, u: f64, v: f64, wrap_y: bool) -> [f32; 3] {
        let (x, y) = (u - 0.5, v - 0.5);
        let (x0, y0) = (floor_i64(x), floor_i64(y));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let a = self.texel(x0, y0, wrap_y);
        let b = self.texel(x0 + 1, y0, wrap_y);
        let c = self.texel(x0, y0 + 1, wrap_y);
        let d = self.texel(x0 + 1, y0 + 1, wrap_y);
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bot = c[k] + (d[k] - c[k]) * fx;
            top + (bot - top) * fy
        })
    }

    fn halve(&self) -> Level {
        let width = (self.width / 2).max(1);
        let height = (self.height / 2).max(1);
        let mut texels = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let mut acc = [0f32; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let sx = (2 * x + dx).min(self.width - 1);
                    let sy = (2 * y + dy).min(self.height - 1);
                    let t = self.texels[sy * self.width + sx];
                    for k in 0..3 {
                        acc[k] += t[k] * 0.25;
                    }
                }
                texels.push(acc);
            }
        }
        Level {
            width,
            height,
            texels,
        }
    }
}

/// `x.floor() as i64` without the libm call that `floor` is on baseline x86-64 (no SSE4.1):
/// the renderer floors two coordinates per texel lookup.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// A texture with its mip pyramid; wraps horizontally always, vertically if `wrap_y`.
#[derive(Clone, Debug)]
pub struct MipTexture {
    levels: Vec<Level>,
    wrap_y: bool,
}

impl MipTexture {
    /// Builds the pyramid of an RGB image. An image whose sides are not powers of two (a
    /// user's photo) is first resampled to the next powers of two.
    pub fn from_image(img: &RgbImage, wrap_y: bool) -> Self {
        let (w, h) = (img.width().max(1), img.height().max(1));
        let (pw, ph) = (w.next_power_of_two(), h.next_power_of_two());
        let resized;
        let data: &[u8] = if (pw, ph) == (w, h) && img.data().len() == w * h * 3 {
            img.data()
        } else {
            let src = image::RgbImage::from_raw(
                img.width() as u32,
                img.height() as u32,
                img.data().to_vec(),
            )
            .unwrap_or_else(|| image::RgbImage::new(1, 1));
            resized = image::imageops::resize(
                &src,
                pw as u32,
                ph as u32,
                image::imageops::FilterType::Triangle,
            );
            resized.as_raw()
        };
        let texels = data
            .chunks_exact(3)
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect();
        let mut levels = vec![Level {
            width: pw,
            height: ph,
            texels,
        }];
        while levels.last().is_some_and(|l| l.width > 1 || l.height > 1) {
            let next = levels[levels.len() - 1].halve();
            levels.push(next);
        }
        Self { levels, wrap_y }
    }

    /// Width of level 0 in texels (a power of two).
    pub fn width(&self) -> usize {
        self.levels[0].width
    }

    pub fn height(&self) -> usize {
        self.levels[0].height
    }

    /// The mean colour (the top of the pyramid).
    pub fn mean(&self) -> [f32; 3] {
        self.levels[self.levels.len() - 1].texels[0]
    }

    /// Trilinear sample at level-0 texel coordinates (u across, v down) for a pixel whose
    /// footprint covers `footprint_texels` level-0 texels.
    pub fn sample(&self, u: f64, v: f64, footprint_texels: f64) -> [f32; 3] {
        let lod = footprint_texels.max(1.0).log2();
        let max_lod = (self.levels.len() - 1) as f64;
        let lod = lod.min(max_lod);
        let l0 = lod as usize;
        let frac = (lod - l0 as f64) as f32;
        let at = |l: usize| {
            let s = (1u64 << l) as f64;
            self.levels[l].bilinear(u / s, v / s, self.wrap_y)
        };
        let a = at(l0);
        if frac <= 0.0 || l0 + 1 >= self.levels.len() {
            return a;
        }
        let b = at(l0 + 1);
        std::array::from_fn(|k| a[k] + (b[k] - a[k]) * frac)
    }
}

/// Periodic value noise: smooth random values on a lattice of `period` cells that tiles.
fn value_noise(seed: u64, x: f64, y: f64, period_x: i64, period_y: i64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (xi, yi) = (x0 as i64, y0 as i64);
    let h = |i: i64, j: i64| lattice_hash(seed, i.rem_euclid(period_x), j.rem_euclid(period_y));
    let top = h(xi, yi) + (h(xi + 1, yi) - h(xi, yi)) * sx;
    let bot = h(xi, yi + 1) + (h(xi + 1, yi + 1) - h(xi, yi + 1)) * sx;
    top + (bot - top) * sy
}

/// Fractal sum of periodic value noise over `octaves`, normalised to about [0, 1].
fn fbm(seed: u64, u: f64, v: f64, base_cells: i64, octaves: u32, size: usize) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    for o in 0..octaves {
        let cells = base_cells << o;
        let scale = cells as f64 / size as f64;
        sum += amp
            * value_noise(
                seed.wrapping_add(o as u64 * 7919),
                u * scale,
                v * scale,
                cells,
                cells,
            );
        norm += amp;
        amp *= 0.6;
    }
    sum / norm
}

fn mix(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    std::array::from_fn(|k| a[k] + (b[k] - a[k]) * t)
}

fn to_u8(c: [f64; 3]) -> [u8; 3] {
    c.map(|v| (v + 0.5).clamp(0.0, 255.0) as u8)
}

/// Colours of a default ground texture.
#[derive(Clone, Copy, Debug)]
pub struct GroundColors {
    pub dark: [f64; 3],
    pub light: [f64; 3],
}

impl Default for GroundColors {
    fn default() -> Self {
        // Dry meadow: olive soil to straw.
        Self {
            dark: [92.0, 86.0, 52.0],
            light: [150.0, 140.0, 92.0],
        }
    }
}

/// The default ground: a tiling 512x512 texture of soil and grass tufts at multiple scales.
pub fn default_ground(seed: u64, colors: GroundColors) -> RgbImage {
    let size = 512;
    RgbImage::from_fn(size, size, |x, y| {
        let (u, v) = (x as f64, y as f64);
        let broad = fbm(seed, u, v, 4, 3, size);
        let fine = fbm(seed ^ 0xA5A5, u, v, 64, 3, size);
        let speck = lattice_hash(seed ^ 0x5EED, x as i64, y as i64);
        let t = (0.55 * broad + 0.35 * fine + 0.10 * speck).clamp(0.0, 1.0);
        let t = ((t - 0.5) * 1.8 + 0.5).clamp(0.0, 1.0);
        to_u8(mix(colors.dark, colors.light, t))
    })
}

/// The default sky panorama: 1024 columns of azimuth (0..360 deg) by 256 rows of elevation
/// (90 deg at row 0 down to the horizon at the last row), a blue gradient with soft clouds.
pub fn default_sky(seed: u64) -> RgbImage {
    let (w, h) = (1024usize, 256usize);
    let zenith = [88.0, 136.0, 204.0];
    let horizon = [196.0, 212.0, 228.0];
    let cloud = [236.0, 238.0, 242.0];
    RgbImage::from_fn(w, h, |x, y| {
        let elev = 1.0 - y as f64 / (h - 1) as f64;
        let base = mix(horizon, zenith, elev.powf(0.6));
        let n = fbm(seed, x as f64, y as f64 * 4.0, 8, 4, w);
        let c = ((n - 0.52) / 0.18).clamp(0.0, 1.0);
        to_u8(mix(base, cloud, c * 0.85))
    })
}

/// The default obstacle: a blue plastic barrel seen from the side (cylinder shading, two
/// darker ribs, fine surface grain), 128x128 texels for a 0.60 m x 0.60 m face.
pub fn default_barrel(seed: u64, color: [f64; 3]) -> RgbImage {
    let size = 128;
    RgbImage::from_fn(size, size, |x, y| {
        let s = (x as f64 + 0.5) / size as f64 * 2.0 - 1.0;
        let shade = 0.45 + 0.55 * (1.0 - s * s).max(0.0).sqrt();
        let v = (y as f64 + 0.5) / size as f64;
        let on_rib = [0.3, 0.7].iter().any(|c| (v - c).abs() < 0.035);
        let rib = if on_rib { 0.72 } else { 1.0 };
        let rim = if !(0.04..=0.96).contains(&v) {
            0.8
        } else {
            1.0
        };
        let grain = 0.92 + 0.16 * lattice_hash(seed, x as i64 / 2, y as i64 / 2);
        to_u8(color.map(|c| c * shade * rib * rim * grain))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyramid_top_is_the_mean_colour() {
        let img = RgbImage::from_fn(
            64,
            64,
            |x, _| if x < 32 { [0, 0, 0] } else { [200, 100, 50] },
        );
        let t = MipTexture::from_image(&img, true);
        let m = t.mean();
        assert!(
            (m[0] - 100.0).abs() < 0.5 && (m[1] - 50.0).abs() < 0.5,
            "{m:?}"
        );
        // A huge footprint reads the mean, a small one the texel.
        let far = t.sample(10.0, 10.0, 1e6);
        assert!((far[0] - 100.0).abs() < 0.5);
        let near = t.sample(10.5, 10.5, 1.0);
        assert_eq!(near, [0.0, 0.0, 0.0]);
    }

    #[test]
    fn odd_sized_user_images_are_resampled_to_powers_of_two() {
        let img = RgbImage::from_fn(100, 37, |_, _| [10, 20, 30]);
        let t = MipTexture::from_image(&img, false);
        assert_eq!((t.width(), t.height()), (128, 64));
        let c = t.sample(5.0, 5.0, 1.0);
        assert!((c[0] - 10.0).abs() < 0.5 && (c[2] - 30.0).abs() < 0.5);
    }

    #[test]
    fn default_textures_tile_without_seams() {
        let g = default_ground(3, GroundColors::default());
        // The first and last columns are neighbours when tiled: their difference must be no
        // larger than a typical neighbour difference inside the image.
        let seam: f64 = (0..g.height())
            .map(|y| {
                let (a, b) = (g.pixel(0, y), g.pixel(g.width() - 1, y));
                (a[1] as f64 - b[1] as f64).abs()
            })
            .sum::<f64>()
            / g.height() as f64;
        let inner: f64 = (0..g.height())
            .map(|y| {
                let (a, b) = (g.pixel(100, y), g.pixel(101, y));
                (a[1] as f64 - b[1] as f64).abs()
            })
            .sum::<f64>()
            / g.height() as f64;
        assert!(seam < inner * 2.0 + 2.0, "seam {seam} inner {inner}");
    }
}
