//! Mip-mapped, tiling textures for the scene renderer, and the procedural default images the
//! project makes itself (ground, sky panorama, barrel obstacle).
//!
//! The renderer looks a texture up with the footprint of the pixel on the textured surface
//! (trilinear filtering between mip levels), so distant ground blurs into its mean colour
//! instead of aliasing into noise that the descriptors would read as texture. User images
//! (PNG) can replace every default.

use crate::rng::lattice_hash;
use crate::vision::RgbImage;

/// A texel as a level stores it: level 0 holds the image's own 8-bit colours (a quarter of
/// the memory of floats: the default ground and sky take 0.8 MiB each instead of 3.1), the
/// levels above hold the float means of four texels below. Both read as the same floats.
trait Texel: Copy {
    fn rgb(self) -> [f32; 3];
}

impl Texel for [u8; 3] {
    #[inline]
    fn rgb(self) -> [f32; 3] {
        self.map(f32::from)
    }
}

impl Texel for [f32; 3] {
    #[inline]
    fn rgb(self) -> [f32; 3] {
        self
    }
}

/// One mip level: RGB (0..255), row-major. Sides are powers of two (see
/// [`MipTexture::from_image`]) so wrapping is a mask, not a division: the renderer samples
/// several texels per pixel and this is its inner loop.
#[derive(Clone, Debug)]
struct Level<T> {
    width: usize,
    height: usize,
    texels: Vec<T>,
}

impl<T: Texel> Level<T> {
    #[inline]
    fn texel(&self, x: i64, y: i64, wrap_y: bool) -> [f32; 3] {
        let xi = (x as usize) & (self.width - 1);
        let yi = if wrap_y {
            (y as usize) & (self.height - 1)
        } else {
            y.clamp(0, self.height as i64 - 1) as usize
        };
        self.texels[yi * self.width + xi].rgb()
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

    fn halve(&self) -> Level<[f32; 3]> {
        let width = (self.width / 2).max(1);
        let height = (self.height / 2).max(1);
        let mut texels = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let mut acc = [0f32; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let sx = (2 * x + dx).min(self.width - 1);
                    let sy = (2 * y + dy).min(self.height - 1);
                    let t = self.texels[sy * self.width + sx].rgb();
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
    /// Level 0: the image's colours.
    base: Level<[u8; 3]>,
    /// Levels 1.. (half the size each, down to 1x1).
    levels: Vec<Level<[f32; 3]>>,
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
        let base = Level {
            width: pw,
            height: ph,
            texels: data.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
        };
        let mut levels: Vec<Level<[f32; 3]>> = Vec::new();
        loop {
            let next = match levels.last() {
                None if base.width > 1 || base.height > 1 => base.halve(),
                Some(l) if l.width > 1 || l.height > 1 => l.halve(),
                _ => break,
            };
            levels.push(next);
        }
        Self {
            base,
            levels,
            wrap_y,
        }
    }

    /// Width of level 0 in texels (a power of two).
    pub fn width(&self) -> usize {
        self.base.width
    }

    pub fn height(&self) -> usize {
        self.base.height
    }

    /// The mean colour (the top of the pyramid).
    pub fn mean(&self) -> [f32; 3] {
        match self.levels.last() {
            Some(top) => top.texels[0],
            None => self.base.texels[0].rgb(),
        }
    }

    /// Trilinear sample at level-0 texel coordinates (u across, v down) for a pixel whose
    /// footprint covers `footprint_texels` level-0 texels.
    pub fn sample(&self, u: f64, v: f64, footprint_texels: f64) -> [f32; 3] {
        let lod = footprint_texels.max(1.0).log2();
        let count = self.levels.len() + 1;
        let max_lod = (count - 1) as f64;
        let lod = lod.min(max_lod);
        let l0 = lod as usize;
        let frac = (lod - l0 as f64) as f32;
        let at = |l: usize| {
            let s = (1u64 << l) as f64;
            match l {
                0 => self.base.bilinear(u, v, self.wrap_y),
                _ => self.levels[l - 1].bilinear(u / s, v / s, self.wrap_y),
            }
        };
        let a = at(l0);
        if frac <= 0.0 || l0 + 1 >= count {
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

/// The grounds of the randomised training data ([`crate::synth::random`]), each a tiling
/// 512x512 texture laid at its own scale ([`GroundKind::texel_m`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundKind {
    /// The project's default meadow ([`default_ground`]) in green: grass with tufts.
    Grass,
    /// Small stones with dark gaps between them.
    Gravel,
    /// Dark fine-grained tarmac with light specks.
    Asphalt,
    /// Brown earth with clods.
    Soil,
    /// Indoor floor: square tiles with grout lines.
    Tiles,
    /// Indoor floor: wooden planks with grain and staggered joints.
    Wood,
}

impl GroundKind {
    pub const ALL: [GroundKind; 6] = [
        GroundKind::Grass,
        GroundKind::Gravel,
        GroundKind::Asphalt,
        GroundKind::Soil,
        GroundKind::Tiles,
        GroundKind::Wood,
    ];

    /// Ground metres per texel: sets the size of the stones, tiles and planks.
    pub fn texel_m(self) -> f64 {
        match self {
            GroundKind::Grass | GroundKind::Soil => 0.02,
            GroundKind::Gravel | GroundKind::Asphalt => 0.005,
            GroundKind::Tiles => 0.01,
            GroundKind::Wood => 0.006,
        }
    }

    /// Indoor floors get walls instead of a sky.
    pub fn is_indoor(self) -> bool {
        matches!(self, GroundKind::Tiles | GroundKind::Wood)
    }

    pub fn name(self) -> &'static str {
        match self {
            GroundKind::Grass => "grass",
            GroundKind::Gravel => "gravel",
            GroundKind::Asphalt => "asphalt",
            GroundKind::Soil => "soil",
            GroundKind::Tiles => "tiles",
            GroundKind::Wood => "wood",
        }
    }
}

const GROUND_SIZE: usize = 512;

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Cellular (Worley) noise on a tiling lattice of `cells` x `cells` jittered points over a
/// `size`-texel square: the nearest point's cell and the distances to the nearest and the
/// second nearest point, in texels.
fn cellular(seed: u64, x: f64, y: f64, cells: i64, size: usize) -> ((i64, i64), f64, f64) {
    let cell_px = size as f64 / cells as f64;
    let (cx, cy) = ((x / cell_px).floor() as i64, (y / cell_px).floor() as i64);
    let (mut f1, mut f2, mut best) = (f64::INFINITY, f64::INFINITY, (0, 0));
    for j in -1..=1 {
        for i in -1..=1 {
            let (gi, gj) = (cx + i, cy + j);
            let key = (gi.rem_euclid(cells), gj.rem_euclid(cells));
            let px = (gi as f64 + 0.1 + 0.8 * lattice_hash(seed, key.0, key.1)) * cell_px;
            let py = (gj as f64 + 0.1 + 0.8 * lattice_hash(seed ^ 0x77, key.0, key.1)) * cell_px;
            let d = (px - x).hypot(py - y);
            if d < f1 {
                (f2, f1, best) = (f1, d, key);
            } else if d < f2 {
                f2 = d;
            }
        }
    }
    (best, f1, f2)
}

/// A procedural ground of one kind between two colours (tiles 512x512, seamless).
pub fn ground(kind: GroundKind, seed: u64, colors: GroundColors) -> RgbImage {
    let size = GROUND_SIZE;
    let (dark, light) = (colors.dark, colors.light);
    match kind {
        GroundKind::Grass => default_ground(seed, colors),
        GroundKind::Gravel => RgbImage::from_fn(size, size, |x, y| {
            let (u, v) = (x as f64 + 0.5, y as f64 + 0.5);
            let (cell, f1, f2) = cellular(seed, u, v, 80, size);
            let tone = lattice_hash(seed ^ 0x6A, cell.0, cell.1);
            // Dark gaps where two stones meet, a little shading towards each stone's rim.
            let gap = 0.45 + 0.55 * smoothstep(0.0, 1.2, f2 - f1);
            let rim = 1.0 - 0.12 * smoothstep(1.0, 4.0, f1);
            let grain = 0.94 + 0.12 * lattice_hash(seed ^ 0x5EED, x as i64, y as i64);
            to_u8(mix(dark, light, tone).map(|c| c * gap * rim * grain))
        }),
        GroundKind::Asphalt => RgbImage::from_fn(size, size, |x, y| {
            let (u, v) = (x as f64, y as f64);
            let broad = fbm(seed, u, v, 4, 3, size);
            let speck = lattice_hash(seed ^ 0x5EED, x as i64, y as i64);
            let stone = lattice_hash(seed ^ 0xB0B, x as i64 / 2, y as i64 / 2);
            let t = 0.35 + 0.3 * (broad - 0.5) + 0.3 * (speck - 0.5);
            let t = if stone > 0.97 { 0.9 } else { t.clamp(0.0, 1.0) };
            to_u8(mix(dark, light, t))
        }),
        GroundKind::Soil => RgbImage::from_fn(size, size, |x, y| {
            let (u, v) = (x as f64 + 0.5, y as f64 + 0.5);
            let broad = fbm(seed, u, v, 4, 4, size);
            let (_, f1, f2) = cellular(seed ^ 0xC10D, u, v, 48, size);
            let clod = smoothstep(0.0, 3.0, f2 - f1);
            let speck = lattice_hash(seed ^ 0x5EED, x as i64, y as i64);
            let t = (0.6 * broad + 0.25 * clod + 0.15 * speck).clamp(0.0, 1.0);
            to_u8(mix(dark, light, ((t - 0.5) * 1.6 + 0.5).clamp(0.0, 1.0)))
        }),
        GroundKind::Tiles => {
            let tile = 32;
            // Every other seed lays a checkerboard of the two colours, the others one colour.
            let checker = seed.is_multiple_of(2);
            let grout = dark.map(|c| c * 0.55);
            RgbImage::from_fn(size, size, |x, y| {
                let (tx, ty) = ((x / tile) as i64, (y / tile) as i64);
                let (ox, oy) = (x % tile, y % tile);
                if ox < 2 || oy < 2 {
                    return to_u8(grout);
                }
                let base = if checker && (tx + ty) % 2 == 0 {
                    dark
                } else {
                    light
                };
                let tone = 0.95 + 0.1 * lattice_hash(seed, tx, ty);
                let fine = 0.97 + 0.06 * fbm(seed ^ 0x7113, x as f64, y as f64, 32, 2, size);
                to_u8(base.map(|c| c * tone * fine))
            })
        }
        GroundKind::Wood => {
            let plank_w = 32;
            let plank_l = 256;
            RgbImage::from_fn(size, size, |x, y| {
                let row = (y / plank_w) as i64;
                // Joints staggered by row; rows are planks running along x.
                let shift = (lattice_hash(seed ^ 0x10, row, 0) * plank_l as f64) as usize;
                let along = (x + shift) % size;
                let plank = (row, (along / plank_l) as i64);
                if y.is_multiple_of(plank_w) || along.is_multiple_of(plank_l) {
                    return to_u8(dark.map(|c| c * 0.6));
                }
                let tone = lattice_hash(seed, plank.0, plank.1);
                // Grain: noise stretched along the plank.
                let grain = value_noise(
                    seed ^ 0x6A1,
                    x as f64 / 64.0,
                    y as f64 / 2.0,
                    (size / 64) as i64,
                    (size / 2) as i64,
                );
                let t = (0.5 * tone + 0.5 * grain).clamp(0.0, 1.0);
                to_u8(mix(dark, light, t))
            })
        }
    }
}

/// The walls of an indoor scene as a panorama (in place of the sky): a plain wall colour with
/// soft shading, doors and a dark skirting board just above the floor.
pub fn indoor_walls(seed: u64, color: [f64; 3]) -> RgbImage {
    let (w, h) = (1024usize, 256usize);
    let skirting = color.map(|c| c * 0.45);
    let door = color.map(|c| c * 0.7);
    RgbImage::from_fn(w, h, |x, y| {
        // The last rows are the few degrees above the horizon.
        if y >= h - 6 {
            return to_u8(skirting);
        }
        let in_door = {
            let slot = x / 256;
            let start = (lattice_hash(seed, slot as i64, 0) * 180.0) as usize;
            let ox = x % 256;
            ox >= start && ox < start + 60 && y >= h - 60
        };
        let shade = 0.85 + 0.15 * fbm(seed ^ 0xA11, x as f64, y as f64, 4, 2, w);
        to_u8(if in_door { door } else { color }.map(|c| c * shade))
    })
}

/// The body of an obstacle face.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaceShape {
    /// A barrel: cylinder shading with two ribs ([`default_barrel`]).
    Barrel,
    /// A box or a board: a flat face, lit evenly, with darker edges.
    Box,
}

/// What is printed on an obstacle face.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "pattern")]
pub enum FacePattern {
    Plain,
    /// Stripes of a second colour, `period` texels apart (half of each period striped).
    Striped {
        vertical: bool,
        period_texels: u32,
        color: [u8; 3],
    },
    /// A printed label: blotches of two further colours and lines of dark "text".
    Printed {
        colors: [[u8; 3]; 2],
    },
}

/// An obstacle face, 128x128 texels, stretched by the renderer over the obstacle's width and
/// height.
pub fn obstacle_face(
    seed: u64,
    shape: FaceShape,
    color: [u8; 3],
    pattern: FacePattern,
) -> RgbImage {
    let size = 128;
    let c = color.map(f64::from);
    let body = match shape {
        FaceShape::Barrel => default_barrel(seed, c),
        FaceShape::Box => RgbImage::from_fn(size, size, |x, y| {
            let edge = x < 3 || y < 3 || x >= size - 3 || y >= size - 3;
            let light = 1.0 - 0.1 * (y as f64 / size as f64);
            let grain = 0.95 + 0.1 * lattice_hash(seed, x as i64 / 2, y as i64 / 2);
            let k = if edge { 0.65 } else { light * grain };
            to_u8(c.map(|v| v * k))
        }),
    };
    let (sx, sy) = (size as f64, size as f64);
    let shade_of = |p: [u8; 3]| -> f64 {
        // How much the body's shading darkens the base colour at this texel, so a pattern
        // follows the barrel's shading.
        let base = c.iter().sum::<f64>().max(1.0);
        (p.iter().map(|&v| v as f64).sum::<f64>() / base).clamp(0.2, 1.5)
    };
    match pattern {
        FacePattern::Plain => body,
        FacePattern::Striped {
            vertical,
            period_texels,
            color,
        } => {
            let period = period_texels.max(2) as usize;
            RgbImage::from_fn(size, size, |x, y| {
                let p = body.pixel(x, y);
                let along = if vertical { x } else { y };
                if along % period < period / 2 {
                    to_u8(color.map(|v| v as f64 * shade_of(p)))
                } else {
                    p
                }
            })
        }
        FacePattern::Printed { colors } => RgbImage::from_fn(size, size, |x, y| {
            let p = body.pixel(x, y);
            let (u, v) = (x as f64, y as f64);
            let n = fbm(seed ^ 0x9417, u, v, 4, 3, size);
            let text_row = (y / 6) % 3 == 0 && (0.15..0.85).contains(&(v / sy));
            let text = text_row && lattice_hash(seed ^ 0x7E, x as i64 / 5, y as i64 / 6) > 0.35;
            let k = shade_of(p);
            if text && (0.1..0.9).contains(&(u / sx)) {
                to_u8([25.0 * k, 25.0 * k, 30.0 * k])
            } else if n > 0.6 {
                to_u8(colors[0].map(|c| c as f64 * k))
            } else if n < 0.38 {
                to_u8(colors[1].map(|c| c as f64 * k))
            } else {
                p
            }
        }),
    }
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
