//! The synthetic videos of thesis chapter 7: C (training), D (test: other background, fresh
//! noise) and E (D's background, solid unhatched obstacle), each with its desired obstacle
//! presence p = w/160 (capped at 1), plus the validation stand-in V (C's construction with
//! another obstacle colour, background and noise seed) used until rendered approach sequences
//! exist, and the simulator's rendered approach sequences r1, r2, r3
//! ([`crate::sim::approach`]). `odbot synth` and the training command call [`generate`].
//! [`random`] is the randomised training-data engine (`odbot synth random`).
//!
//! Where the thesis is vague, this module decides (documented for users in docs/training.md):
//! - Frames are 320x240, horizon at row 120 (sky above, ground below), obstacle a square of
//!   side w centred on the image centre (160, 120), w = 8, 9, ..., 160: 153 frames.
//! - "Inflated edges for region changeovers": every boundary between two colour regions is
//!   drawn as a dark band 3 px wide (the horizon band covers rows 119..=121; the obstacle gets a
//!   1 px dark outline just outside its square), so the changeovers are strong edges even
//!   after noise, as in the thesis' figure 20.
//! - Hatching (C and D): black lines every 4 px across and down the obstacle (pixels whose
//!   offset from the obstacle's top-left corner is a multiple of 4 in x or y), drawn before
//!   the noise, as the thesis orders it.
//! - Noise: per pixel and channel, additive integer noise uniform in [-10, 10], then a
//!   multiplicative factor uniform in [0.95, 1.05]; results rounded and clamped to 0..255.
//!   The noise is drawn from the crate's own PRNG with a per-video seed, so every video is
//!   reproducible bit for bit.

pub mod effects;
pub mod random;

use crate::rng::Rng;
use crate::vision::RgbImage;

/// Which synthetic video.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SynthKind {
    /// Training video: hatched green square on sky/ground.
    C,
    /// Test video: other background colours, fresh noise, hatched obstacle.
    D,
    /// Test video: D's background, solid (unhatched) obstacle.
    E,
    /// Validation stand-in: like C with another obstacle colour, background and seed.
    V,
    /// A rendered approach sequence of the simulator (1, 2 or 3), see
    /// [`crate::sim::approach`].
    Rendered(usize),
}

impl SynthKind {
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "c" => Some(Self::C),
            "d" => Some(Self::D),
            "e" => Some(Self::E),
            "v" => Some(Self::V),
            "r1" => Some(Self::Rendered(1)),
            "r2" => Some(Self::Rendered(2)),
            "r3" => Some(Self::Rendered(3)),
            _ => None,
        }
    }

    pub fn name(self) -> String {
        match self {
            Self::C => "c".into(),
            Self::D => "d".into(),
            Self::E => "e".into(),
            Self::V => "v".into(),
            Self::Rendered(i) => format!("r{i}"),
        }
    }
}

/// The look of one synthetic video.
#[derive(Clone, Copy, Debug)]
pub struct SynthStyle {
    pub sky: [u8; 3],
    pub ground: [u8; 3],
    pub obstacle: [u8; 3],
    pub edge: [u8; 3],
    pub hatched: bool,
    pub noise_seed: u64,
}

impl SynthKind {
    /// The drawing style of the thesis-like kinds (rendered sequences have none).
    pub fn style(self) -> SynthStyle {
        let edge = [20, 20, 20];
        match self {
            Self::C => SynthStyle {
                sky: [150, 190, 235],
                ground: [130, 95, 60],
                obstacle: [40, 170, 60],
                edge,
                hatched: true,
                noise_seed: 0xC0,
            },
            Self::D => SynthStyle {
                sky: [205, 205, 220],
                ground: [165, 150, 105],
                obstacle: [40, 170, 60],
                edge,
                hatched: true,
                noise_seed: 0xD0,
            },
            Self::E => SynthStyle {
                hatched: false,
                noise_seed: 0xE0,
                ..Self::D.style()
            },
            Self::V | Self::Rendered(_) => SynthStyle {
                sky: [120, 160, 200],
                ground: [95, 110, 75],
                obstacle: [200, 70, 50],
                edge,
                hatched: true,
                noise_seed: 0x5A,
            },
        }
    }
}

pub const WIDTH_PX: usize = 320;
pub const HEIGHT_PX: usize = 240;
pub const HORIZON_ROW: usize = 120;
/// Obstacle side of the first frame.
pub const FIRST_SIDE_PX: usize = 8;
/// Obstacle side of the last frame: half the image width, presence 1.
pub const LAST_SIDE_PX: usize = 160;

/// One frame of a synthetic video with its desired presence.
#[derive(Clone, Debug)]
pub struct SynthFrame {
    pub image: RgbImage,
    pub side_px: usize,
    pub presence: f64,
}

/// Desired presence of an obstacle `w` px wide (thesis equation 4), capped at 1.
pub fn presence_of_width(w_px: f64) -> f64 {
    (w_px / 160.0).clamp(0.0, 1.0)
}

/// Number of frames of every synthetic video.
pub fn frame_count() -> usize {
    LAST_SIDE_PX - FIRST_SIDE_PX + 1
}

/// Draws the noise-free frame with an obstacle of side `side_px`.
fn draw(style: &SynthStyle, side_px: usize) -> RgbImage {
    let x0 = WIDTH_PX / 2 - side_px / 2;
    let y0 = HEIGHT_PX / 2 - side_px / 2;
    let inside = |x: usize, y: usize| x >= x0 && x < x0 + side_px && y >= y0 && y < y0 + side_px;
    let outline = |x: usize, y: usize| {
        x + 1 >= x0 && x <= x0 + side_px && y + 1 >= y0 && y <= y0 + side_px && !inside(x, y)
    };
    RgbImage::from_fn(WIDTH_PX, HEIGHT_PX, |x, y| {
        if inside(x, y) {
            let (dx, dy) = (x - x0, y - y0);
            if style.hatched && (dx % 4 == 0 || dy % 4 == 0) {
                [0, 0, 0]
            } else {
                style.obstacle
            }
        } else if outline(x, y) || (HORIZON_ROW - 1..=HORIZON_ROW + 1).contains(&y) {
            style.edge
        } else if y < HORIZON_ROW {
            style.sky
        } else {
            style.ground
        }
    })
}

/// Adds the thesis' noise: additive +-10, then multiplicative +-5 %.
fn add_noise(img: &mut RgbImage, rng: &mut Rng) {
    for v in img.data_mut() {
        let additive = rng.int_inclusive(-10, 10) as f64;
        let factor = rng.uniform(0.95, 1.05);
        *v = ((*v as f64 + additive) * factor).round().clamp(0.0, 255.0) as u8;
    }
}

/// The training or validation dataset of one synthetic video: the Table 5 features of its
/// frames (the first frame is the reference) with their desired presence.
pub fn dataset(
    kind: SynthKind,
    settings: crate::perception::features::FeatureSettings,
    refresh: Option<crate::perception::model::RefreshPolicy>,
) -> Result<crate::perception::train::Dataset, crate::perception::features::FeatureError> {
    crate::perception::dataset::from_frames_refreshed(
        generate(kind).map(|f| (f.image, f.presence)),
        settings,
        refresh,
    )
}

/// Generates every frame of a synthetic video, in order.
pub fn generate(kind: SynthKind) -> Box<dyn Iterator<Item = SynthFrame>> {
    if let SynthKind::Rendered(i) = kind {
        let frames = crate::sim::approach::style(i)
            .map(crate::sim::approach::frames)
            .unwrap_or_default();
        return Box::new(frames.into_iter().map(|(image, presence)| SynthFrame {
            image,
            side_px: (presence * 160.0).round() as usize,
            presence,
        }));
    }
    let style = kind.style();
    let mut rng = Rng::new(style.noise_seed);
    Box::new((FIRST_SIDE_PX..=LAST_SIDE_PX).map(move |side_px| {
        let mut image = draw(&style, side_px);
        add_noise(&mut image, &mut rng);
        SynthFrame {
            image,
            side_px,
            presence: presence_of_width(side_px as f64),
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn videos_grow_from_8_to_160_px_with_desired_presence() {
        let frames: Vec<_> = generate(SynthKind::C).collect();
        assert_eq!(frames.len(), 153);
        assert_eq!(frames[0].side_px, 8);
        assert_eq!(frames[152].side_px, 160);
        assert!((frames[0].presence - 0.05).abs() < 1e-12);
        assert_eq!(frames[152].presence, 1.0);
        assert!(frames.windows(2).all(|w| w[1].presence > w[0].presence));
    }

    #[test]
    fn hatching_is_drawn_in_c_and_d_but_not_in_e() {
        let mean_dark = |kind: SynthKind| {
            let f = generate(kind).last().unwrap();
            // Count near-black pixels inside the obstacle, away from its outline.
            let mut dark = 0;
            for y in 50..190 {
                for x in 90..230 {
                    if f.image.pixel(x, y).iter().all(|&c| c < 40) {
                        dark += 1;
                    }
                }
            }
            dark
        };
        assert!(mean_dark(SynthKind::C) > 5000);
        assert!(mean_dark(SynthKind::D) > 5000);
        assert_eq!(mean_dark(SynthKind::E), 0);
    }

    #[test]
    fn noise_is_bounded_and_fresh_per_video() {
        let c: Vec<_> = generate(SynthKind::C).take(2).collect();
        let style = SynthKind::C.style();
        // A sky pixel far from any edge: within +-10 then +-5 % of the sky colour.
        for f in &c {
            let p = f.image.pixel(10, 10);
            for k in 0..3 {
                let base = style.sky[k] as f64;
                let lo = ((base - 10.0) * 0.95).floor();
                let hi = ((base + 10.0) * 1.05).ceil().min(255.0);
                assert!((lo..=hi).contains(&(p[k] as f64)), "{p:?}");
            }
        }
        assert_ne!(c[0].image.pixel(10, 10), c[1].image.pixel(10, 10));
        // Same kind twice: identical (reproducible); D and E share the background but not noise.
        let again: Vec<_> = generate(SynthKind::C).take(2).collect();
        assert_eq!(c[1].image, again[1].image);
        let d = generate(SynthKind::D).next().unwrap();
        let e = generate(SynthKind::E).next().unwrap();
        assert_ne!(d.image.pixel(10, 10), e.image.pixel(10, 10));
    }
}
