//! The randomised training-data engine (`odbot synth random`): labelled sequences of the
//! simulator's camera driving over randomised grounds past randomised obstacles, under the
//! nuisances a robot meets (lighting, shadows, sensor noise, compression, blur, shake,
//! grey-scale cameras), with the thesis' desired presence and a collision label per frame.
//!
//! [`spec`] draws sequence `index` of `seed` (independent of every other index: the same
//! sequence whatever the count), [`SequenceRenderer`] renders its frames one at a time (any
//! frame alone, bit for bit the same as in a full pass), [`render`] renders all of it.
//!
//! Geometry: the robot starts at the origin heading north and moves [`STEP_M`] per frame for
//! [`FRAMES`] frames; obstacles stand at `forward_m` = [`START_DISTANCE_M`] north of the
//! start, so the approach runs from 10 m to 1 m. Truth per frame:
//! - `presence`: the visible obstacle width inside the centre region / 160 px, capped at 1
//!   (thesis Eq. 4, [`IdealRule::VisibleWidth`]);
//! - `distance_m`: the forward distance to the centre of the nearest obstacle in the robot's
//!   path (|lateral offset| < obstacle radius + [`ROBOT_HALF_WIDTH_M`]), none when the path is
//!   clear;
//! - `collision`: that distance is below [`COLLISION_DISTANCE_M`] (where a 0.6 m obstacle
//!   reaches the thesis' 0.55);
//! - `left_presence`, `right_presence`: the visible obstacle width in the left and right halves
//!   of the view / 160 px (the side regions of [`crate::perception::sides`]).
//!
//! The truth comes from the geometry with the camera level: the shake's pitch and roll (at
//! most a few degrees) move the image but not the truth.

use super::effects::{self, FrameEffects, MotionBlurSpec, NoiseSpec};
use crate::rng::{lattice_hash, Rng};
use crate::sim::ideal::{self, Disc, IdealRule};
use crate::sim::render::{
    obstacle_texture, Backdrop, Camera, GroundShadow, ObstacleLook, Pose, Renderer, SensorEffects,
    ShadowShape,
};
use crate::sim::texture::{self, FacePattern, FaceShape, GroundColors, GroundKind, MipTexture};
use crate::vision::RgbImage;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Frames of every sequence: 10 m to 1 m at 0.1 m per frame.
pub const FRAMES: usize = 91;
pub const STEP_M: f64 = 0.10;
/// Where the obstacles stand, metres north of the robot's start.
pub const START_DISTANCE_M: f64 = 10.0;
/// Half the robot's width: an obstacle is in the path when its edge is nearer to the line of
/// travel than this.
pub const ROBOT_HALF_WIDTH_M: f64 = 0.25;
/// An obstacle in the path nearer than this is a collision (thesis: presence 0.55 of a
/// 0.6 m obstacle, 1.5 / 0.55 m).
pub const COLLISION_DISTANCE_M: f64 = 2.75;

/// What happens in a sequence; sequence `index` is of kind `ALL[index % 5]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SequenceKind {
    /// Straight at an obstacle from 10 m to 1 m.
    Approach,
    /// Past an obstacle whose near edge is 0.6-2.5 m beside the line of travel.
    PassBy,
    /// Nothing but ground.
    NoObstacle,
    /// An obstacle in the path and a second one behind it, offset to a side.
    TwoObstacles,
    /// An obstacle that moves sideways into the path during the approach.
    EnteringFromSide,
}

impl SequenceKind {
    pub const ALL: [SequenceKind; 5] = [
        SequenceKind::Approach,
        SequenceKind::PassBy,
        SequenceKind::NoObstacle,
        SequenceKind::TwoObstacles,
        SequenceKind::EnteringFromSide,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SequenceKind::Approach => "approach",
            SequenceKind::PassBy => "pass_by",
            SequenceKind::NoObstacle => "no_obstacle",
            SequenceKind::TwoObstacles => "two_obstacles",
            SequenceKind::EnteringFromSide => "entering_from_side",
        }
    }
}

/// The nuisance a sequence is made for: sequence `index` has the strong form of
/// `ALL[(index / 5) % 12]` (so 60 sequences cross every kind with every nuisance) and mild
/// random forms of some others.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Nuisance {
    /// Only the mild random nuisances.
    None,
    IlluminationRamp,
    IlluminationStep,
    MovingShadow,
    GaussianNoise,
    RowColumnNoise,
    FixedPatternNoise,
    Jpeg,
    MotionBlur,
    Shake,
    Greyscale,
    /// Obstacles coloured close to the ground.
    Camouflage,
}

impl Nuisance {
    pub const ALL: [Nuisance; 12] = [
        Nuisance::None,
        Nuisance::IlluminationRamp,
        Nuisance::IlluminationStep,
        Nuisance::MovingShadow,
        Nuisance::GaussianNoise,
        Nuisance::RowColumnNoise,
        Nuisance::FixedPatternNoise,
        Nuisance::Jpeg,
        Nuisance::MotionBlur,
        Nuisance::Shake,
        Nuisance::Greyscale,
        Nuisance::Camouflage,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Nuisance::None => "none",
            Nuisance::IlluminationRamp => "illumination_ramp",
            Nuisance::IlluminationStep => "illumination_step",
            Nuisance::MovingShadow => "moving_shadow",
            Nuisance::GaussianNoise => "gaussian_noise",
            Nuisance::RowColumnNoise => "row_column_noise",
            Nuisance::FixedPatternNoise => "fixed_pattern_noise",
            Nuisance::Jpeg => "jpeg",
            Nuisance::MotionBlur => "motion_blur",
            Nuisance::Shake => "shake",
            Nuisance::Greyscale => "greyscale",
            Nuisance::Camouflage => "camouflage",
        }
    }
}

/// The ground and what is seen above the horizon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundSpec {
    pub kind: GroundKind,
    pub seed: u64,
    pub dark: [u8; 3],
    pub light: [u8; 3],
    pub texel_m: f64,
    /// Wall colour of an indoor floor (walls instead of the sky), `None` outdoors.
    pub walls: Option<[u8; 3]>,
}

/// One obstacle: an upright face `diameter_m` wide and `height_m` high.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObstacleSpec {
    /// Metres north of the robot's start.
    pub forward_m: f64,
    /// Offset from the line of travel at the first frame, positive = right (east).
    pub lateral_m: f64,
    /// Offset once it has moved ([`SequenceKind::EnteringFromSide`]); equal to `lateral_m`
    /// for a standing obstacle.
    pub lateral_end_m: f64,
    /// Frame at which it reaches `lateral_end_m`, moving at constant speed from frame 0.
    pub move_frames: usize,
    pub diameter_m: f64,
    pub height_m: f64,
    pub shape: FaceShape,
    pub color: [u8; 3],
    /// The colour was drawn close to the ground's mean colour.
    pub near_ground_color: bool,
    pub pattern: FacePattern,
    pub texture_seed: u64,
}

impl ObstacleSpec {
    /// Offset from the line of travel at `frame`.
    pub fn lateral_at(&self, frame: usize) -> f64 {
        if self.move_frames == 0 {
            return self.lateral_m;
        }
        let t = (frame as f64 / self.move_frames as f64).min(1.0);
        self.lateral_m + (self.lateral_end_m - self.lateral_m) * t
    }
}

/// Exposure over the sequence (the camera's auto-exposure reacting to the light).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum Illumination {
    Constant,
    /// Gain goes linearly from 1 at the first frame to 1 + `to_fraction` at the last.
    Ramp {
        to_fraction: f64,
    },
    /// Gain 1 before `frame`, 1 + `fraction` from `frame` on.
    Step {
        frame: usize,
        fraction: f64,
    },
}

impl Illumination {
    pub fn gain(&self, frame: usize, frames: usize) -> f64 {
        match *self {
            Illumination::Constant => 1.0,
            Illumination::Ramp { to_fraction } => {
                let t = frame as f64 / (frames.max(2) - 1) as f64;
                1.0 + to_fraction * t.min(1.0)
            }
            Illumination::Step {
                frame: at,
                fraction,
            } => {
                if frame >= at {
                    1.0 + fraction
                } else {
                    1.0
                }
            }
        }
    }
}

/// A shadow moving over the ground at constant velocity.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShadowSpec {
    pub outline: ShadowShape,
    /// Centre at the first frame.
    pub x_m: f64,
    pub y_m: f64,
    pub vx_m_per_frame: f64,
    pub vy_m_per_frame: f64,
    pub darkness: f64,
    pub soft_m: f64,
}

impl ShadowSpec {
    fn at(&self, frame: usize) -> GroundShadow {
        GroundShadow {
            x_m: self.x_m + self.vx_m_per_frame * frame as f64,
            y_m: self.y_m + self.vy_m_per_frame * frame as f64,
            shape: self.outline,
            darkness: self.darkness,
            soft_m: self.soft_m,
        }
    }
}

/// Camera pitch and roll from uneven ground: a sway of `period_frames` plus a bump per frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShakeSpec {
    pub pitch_amplitude_deg: f64,
    pub roll_amplitude_deg: f64,
    pub pitch_period_frames: f64,
    pub roll_period_frames: f64,
    pub phase_rad: f64,
    /// Share of the amplitude that is a random bump per frame rather than sway.
    pub bumpiness: f64,
    pub seed: u64,
}

impl ShakeSpec {
    /// (pitch, roll) in degrees at `frame`.
    pub fn at(&self, frame: usize) -> (f64, f64) {
        let f = frame as f64;
        let sway = |period: f64, phase: f64| (std::f64::consts::TAU * f / period + phase).sin();
        let bump = |k: i64| 2.0 * lattice_hash(self.seed, frame as i64, k) - 1.0;
        let b = self.bumpiness.clamp(0.0, 1.0);
        let pitch = self.pitch_amplitude_deg
            * ((1.0 - b) * sway(self.pitch_period_frames.max(1.0), self.phase_rad) + b * bump(0));
        let roll = self.roll_amplitude_deg
            * ((1.0 - b) * sway(self.roll_period_frames.max(1.0), self.phase_rad * 1.7)
                + b * bump(1));
        (pitch, roll)
    }
}

/// Everything a sequence is made of: rendering it needs nothing else.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceSpec {
    pub seed: u64,
    pub index: usize,
    pub kind: SequenceKind,
    pub primary: Nuisance,
    pub frames: usize,
    pub step_m: f64,
    pub ground: GroundSpec,
    pub obstacles: Vec<ObstacleSpec>,
    pub illumination: Illumination,
    pub shadows: Vec<ShadowSpec>,
    pub noise: NoiseSpec,
    /// Seed of the per-frame noise and of the fixed pattern.
    pub noise_seed: u64,
    pub jpeg_quality: Option<u8>,
    pub motion_blur: Option<MotionBlurSpec>,
    pub shake: ShakeSpec,
    pub greyscale: bool,
}

/// The truth of one frame (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TruthRow {
    pub frame: usize,
    pub presence: f64,
    pub distance_m: Option<f64>,
    pub collision: bool,
    pub left_presence: f64,
    pub right_presence: f64,
}

/// A rendered sequence: its frames (320x240) and their truth.
#[derive(Clone, Debug)]
pub struct RenderedSequence {
    pub frames: Vec<RgbImage>,
    pub truth: Vec<TruthRow>,
}

/// Why a sequence cannot be rendered.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("sequence spec: {0}")]
    InvalidSpec(String),
    #[error("frame {frame}: {source}")]
    Effects {
        frame: usize,
        source: effects::EffectsError,
    },
    #[error("frame {frame}: the renderer returned a buffer of the wrong size")]
    Render { frame: usize },
}

/// A colour uniform per channel in [lo, hi].
fn rgb(rng: &mut Rng, lo: [f64; 3], hi: [f64; 3]) -> [u8; 3] {
    std::array::from_fn(|k| rng.uniform(lo[k], hi[k]).round().clamp(0.0, 255.0) as u8)
}

/// -1 (left) or +1 (right), evenly.
fn either_side(rng: &mut Rng) -> f64 {
    if rng.next_f64() < 0.5 {
        -1.0
    } else {
        1.0
    }
}

/// Ground colours per kind, all at most 185 per channel so a +40 % exposure barely clips.
fn ground_spec(kind: GroundKind, rng: &mut Rng) -> GroundSpec {
    let (dark, light) = match kind {
        GroundKind::Grass => {
            let d = rgb(rng, [35.0, 60.0, 20.0], [70.0, 100.0, 45.0]);
            let add = rgb(rng, [30.0, 40.0, 15.0], [60.0, 70.0, 35.0]);
            (d, std::array::from_fn(|k| d[k].saturating_add(add[k])))
        }
        GroundKind::Gravel => {
            let g = rng.uniform(90.0, 140.0);
            let tint = rgb(rng, [0.0; 3], [20.0; 3]).map(|t| t as f64 - 10.0);
            let base: [f64; 3] = std::array::from_fn(|k| g + tint[k]);
            (
                base.map(|c| (c * 0.7) as u8),
                base.map(|c| (c * 1.25).min(185.0) as u8),
            )
        }
        GroundKind::Asphalt => {
            let g = rng.uniform(45.0, 80.0);
            let add = rng.uniform(50.0, 80.0);
            ([g as u8; 3], [(g + add) as u8; 3])
        }
        GroundKind::Soil => {
            let d = rgb(rng, [70.0, 50.0, 30.0], [110.0, 75.0, 50.0]);
            let add = rgb(rng, [40.0, 30.0, 20.0], [60.0, 45.0, 30.0]);
            (d, std::array::from_fn(|k| d[k].saturating_add(add[k])))
        }
        GroundKind::Tiles => (
            rgb(rng, [80.0; 3], [130.0; 3]),
            rgb(rng, [130.0; 3], [170.0; 3]),
        ),
        GroundKind::Wood => {
            let d = rgb(rng, [90.0, 55.0, 30.0], [130.0, 80.0, 45.0]);
            let k = rng.uniform(1.3, 1.45);
            (d, d.map(|c| (c as f64 * k).min(185.0) as u8))
        }
    };
    let walls = kind.is_indoor().then(|| rgb(rng, [140.0; 3], [200.0; 3]));
    GroundSpec {
        kind,
        seed: rng.next_u64() % 1_000_000,
        dark,
        light,
        texel_m: kind.texel_m(),
        walls,
    }
}

/// An obstacle's size, colour and face, standing at the start distance on the line of travel
/// (the kind places it).
fn obstacle_look(
    rng: &mut Rng,
    ground: &GroundSpec,
    shape: FaceShape,
    pattern_kind: usize,
    camouflage: bool,
) -> ObstacleSpec {
    let diameter_m = rng.uniform(0.40, 0.80);
    let height_m = rng.uniform(0.35, 1.20);
    let mean: [f64; 3] =
        std::array::from_fn(|k| (ground.dark[k] as f64 + ground.light[k] as f64) / 2.0);
    let color = if camouflage {
        rgb(rng, mean.map(|c| c - 15.0), mean.map(|c| c + 15.0))
    } else {
        rgb(rng, [20.0; 3], [220.0; 3])
    };
    let pattern = match pattern_kind % 3 {
        0 => FacePattern::Plain,
        1 => FacePattern::Striped {
            vertical: rng.next_f64() < 0.5,
            period_texels: rng.int_inclusive(8, 32) as u32,
            color: rgb(rng, [10.0; 3], [240.0; 3]),
        },
        _ => FacePattern::Printed {
            colors: [
                rgb(rng, [10.0; 3], [240.0; 3]),
                rgb(rng, [10.0; 3], [240.0; 3]),
            ],
        },
    };
    ObstacleSpec {
        forward_m: START_DISTANCE_M,
        lateral_m: 0.0,
        lateral_end_m: 0.0,
        move_frames: 0,
        diameter_m,
        height_m,
        shape,
        color,
        near_ground_color: camouflage,
        pattern,
        texture_seed: rng.next_u64() % 1_000_000,
    }
}

/// Sequence `index` of `seed`: its kind, primary nuisance and every random value.
pub fn spec(seed: u64, index: usize) -> SequenceSpec {
    let kind = SequenceKind::ALL[index % 5];
    let slot = index / 5;
    let primary = Nuisance::ALL[slot % Nuisance::ALL.len()];
    let k = index % 5;
    let mut rng = Rng::new(
        seed.wrapping_mul(0xD1B5_4A32_D192_ED03)
            ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ 0x5EED_DA7A,
    );
    // Appearance cycles with the slot and kind, so every ground and face appears with every
    // kind within 60 sequences; within it everything is drawn.
    let ground = ground_spec(
        GroundKind::ALL[(slot + k) % GroundKind::ALL.len()],
        &mut rng,
    );
    let shape = [FaceShape::Barrel, FaceShape::Box][(slot / 2 + k) % 2];
    let pattern_kind = slot + 2 * k;
    let camouflage = primary == Nuisance::Camouflage || rng.next_f64() < 0.15;
    let mut first = obstacle_look(&mut rng, &ground, shape, pattern_kind, camouflage);
    let r = first.diameter_m / 2.0;
    // In the path: centred well enough that the obstacle fills the centre region at 1 m.
    let in_path = |rng: &mut Rng| rng.uniform(-1.0, 1.0) * (r - 0.2).clamp(0.0, 0.15);
    let obstacles = match kind {
        SequenceKind::Approach => {
            first.lateral_m = in_path(&mut rng);
            vec![first]
        }
        SequenceKind::PassBy => {
            first.lateral_m = either_side(&mut rng) * (r + rng.uniform(0.6, 2.5));
            vec![first]
        }
        SequenceKind::NoObstacle => Vec::new(),
        SequenceKind::TwoObstacles => {
            first.lateral_m = in_path(&mut rng);
            let mut second = obstacle_look(
                &mut rng,
                &ground,
                [FaceShape::Box, FaceShape::Barrel][(slot / 2 + k) % 2],
                pattern_kind + 1,
                camouflage,
            );
            second.forward_m = START_DISTANCE_M + rng.uniform(1.5, 5.0);
            second.lateral_m = first.lateral_m + either_side(&mut rng) * rng.uniform(0.3, 1.0);
            vec![first, second]
        }
        SequenceKind::EnteringFromSide => {
            first.lateral_m = either_side(&mut rng) * rng.uniform(1.5, 3.0);
            first.move_frames = rng.int_inclusive(25, 60) as usize;
            vec![first]
        }
    };
    let obstacles = obstacles
        .into_iter()
        .map(|mut o| {
            if o.move_frames == 0 {
                o.lateral_end_m = o.lateral_m;
            } else {
                o.lateral_end_m = rng.uniform(-0.15, 0.15);
            }
            o
        })
        .collect();
    let strong = |n: Nuisance| primary == n;
    let mild = |rng: &mut Rng, p: f64| rng.next_f64() < p;
    let illumination = if strong(Nuisance::IlluminationRamp) {
        Illumination::Ramp {
            to_fraction: either_side(&mut rng) * rng.uniform(0.2, 0.4),
        }
    } else if strong(Nuisance::IlluminationStep) {
        Illumination::Step {
            frame: rng.int_inclusive(20, 70) as usize,
            fraction: either_side(&mut rng) * rng.uniform(0.15, 0.4),
        }
    } else if mild(&mut rng, 0.3) {
        Illumination::Ramp {
            to_fraction: rng.uniform(-0.1, 0.1),
        }
    } else {
        Illumination::Constant
    };
    let shadows = if strong(Nuisance::MovingShadow) {
        let n = rng.int_inclusive(1, 2) as usize;
        (0..n).map(|_| shadow(&mut rng, 0.35, 0.65)).collect()
    } else if mild(&mut rng, 0.2) {
        vec![shadow(&mut rng, 0.1, 0.25)]
    } else {
        Vec::new()
    };
    let mut noise = NoiseSpec {
        gaussian_sigma: rng.uniform(0.5, 3.0),
        ..NoiseSpec::default()
    };
    if strong(Nuisance::GaussianNoise) {
        noise.gaussian_sigma = rng.uniform(5.0, 10.0);
    }
    if strong(Nuisance::RowColumnNoise) {
        noise.row_sigma = rng.uniform(3.0, 10.0);
        noise.column_sigma = rng.uniform(3.0, 10.0);
    } else if mild(&mut rng, 0.2) {
        noise.row_sigma = rng.uniform(0.0, 2.0);
        noise.column_sigma = rng.uniform(0.0, 2.0);
    }
    if strong(Nuisance::FixedPatternNoise) {
        noise.fixed_pattern_sigma = rng.uniform(4.0, 10.0);
    } else if mild(&mut rng, 0.2) {
        noise.fixed_pattern_sigma = rng.uniform(0.0, 2.0);
    }
    let jpeg_quality = if strong(Nuisance::Jpeg) {
        Some(rng.int_inclusive(10, 40) as u8)
    } else if mild(&mut rng, 0.3) {
        Some(rng.int_inclusive(70, 95) as u8)
    } else {
        None
    };
    let motion_blur = if strong(Nuisance::MotionBlur) {
        Some(MotionBlurSpec {
            length_px: rng.int_inclusive(4, 9) as u32,
            angle_deg: rng.uniform(0.0, 180.0),
        })
    } else if mild(&mut rng, 0.2) {
        Some(MotionBlurSpec {
            length_px: rng.int_inclusive(2, 3) as u32,
            angle_deg: rng.uniform(0.0, 180.0),
        })
    } else {
        None
    };
    let (pitch, roll) = if strong(Nuisance::Shake) {
        (rng.uniform(1.0, 2.5), rng.uniform(1.5, 4.0))
    } else {
        (rng.uniform(0.0, 0.5), rng.uniform(0.0, 0.5))
    };
    let shake = ShakeSpec {
        pitch_amplitude_deg: pitch,
        roll_amplitude_deg: roll,
        pitch_period_frames: rng.uniform(6.0, 20.0),
        roll_period_frames: rng.uniform(8.0, 30.0),
        phase_rad: rng.uniform(0.0, std::f64::consts::TAU),
        bumpiness: rng.uniform(0.2, 0.6),
        seed: rng.next_u64() % 1_000_000,
    };
    let greyscale = strong(Nuisance::Greyscale) || mild(&mut rng, 0.05);
    SequenceSpec {
        seed,
        index,
        kind,
        primary,
        frames: FRAMES,
        step_m: STEP_M,
        ground,
        obstacles,
        illumination,
        shadows,
        noise,
        noise_seed: rng.next_u64(),
        jpeg_quality,
        motion_blur,
        shake,
        greyscale,
    }
}

/// A shadow somewhere ahead on the ground, drifting across the view.
fn shadow(rng: &mut Rng, darkness_lo: f64, darkness_hi: f64) -> ShadowSpec {
    let outline = if rng.next_f64() < 0.5 {
        ShadowShape::Band {
            width_m: rng.uniform(0.3, 1.2),
            bearing_deg: rng.uniform(0.0, 180.0),
        }
    } else {
        ShadowShape::Blob {
            radius_m: rng.uniform(0.5, 1.5),
        }
    };
    let heading = rng.uniform(0.0, std::f64::consts::TAU);
    let speed = rng.uniform(0.03, 0.15);
    ShadowSpec {
        outline,
        x_m: rng.uniform(-2.0, 2.0),
        y_m: rng.uniform(2.0, 9.0),
        vx_m_per_frame: speed * heading.sin(),
        vy_m_per_frame: speed * heading.cos(),
        darkness: rng.uniform(darkness_lo, darkness_hi),
        soft_m: rng.uniform(0.05, 0.3),
    }
}

impl SequenceSpec {
    /// What makes the spec unrenderable (a hand-edited spec.json), empty when fine.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.frames == 0 || self.frames > 100_000 {
            p.push(format!("frames {} (1 to 100000)", self.frames));
        }
        if !(self.step_m.is_finite() && self.step_m >= 0.0) {
            p.push(format!("step_m {}", self.step_m));
        }
        if !(self.ground.texel_m.is_finite() && self.ground.texel_m > 0.0) {
            p.push(format!("ground texel_m {}", self.ground.texel_m));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let ok = |v: f64| v.is_finite() && v > 0.0 && v < 100.0;
            if !ok(o.diameter_m) || !ok(o.height_m) {
                p.push(format!(
                    "obstacle {i}: diameter/height {} {}",
                    o.diameter_m, o.height_m
                ));
            }
            if ![o.forward_m, o.lateral_m, o.lateral_end_m]
                .iter()
                .all(|v| v.is_finite())
            {
                p.push(format!("obstacle {i}: position not finite"));
            }
        }
        let n = self.noise;
        for (name, v) in [
            ("gaussian_sigma", n.gaussian_sigma),
            ("row_sigma", n.row_sigma),
            ("column_sigma", n.column_sigma),
            ("fixed_pattern_sigma", n.fixed_pattern_sigma),
        ] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                p.push(format!("noise {name} {v} (0 to 100)"));
            }
        }
        if self.jpeg_quality.is_some_and(|q| !(1..=100).contains(&q)) {
            p.push("jpeg_quality (1 to 100)".into());
        }
        if self
            .motion_blur
            .is_some_and(|b| b.length_px > 64 || !b.angle_deg.is_finite())
        {
            p.push("motion_blur length_px (at most 64)".into());
        }
        p
    }
}

/// A sequence ready to render: its textures are built once, its frames on demand.
pub struct SequenceRenderer {
    spec: SequenceSpec,
    renderer: Renderer,
    faces: Vec<Arc<MipTexture>>,
    fixed_pattern: Option<Vec<f32>>,
}

impl SequenceRenderer {
    pub fn new(spec: &SequenceSpec) -> Result<Self, SynthError> {
        let problems = spec.problems();
        if !problems.is_empty() {
            return Err(SynthError::InvalidSpec(problems.join("; ")));
        }
        let camera = Camera::default();
        let g = &spec.ground;
        let colors = GroundColors {
            dark: g.dark.map(f64::from),
            light: g.light.map(f64::from),
        };
        let sky = match g.walls {
            Some(c) => texture::indoor_walls(g.seed ^ 0x3A11, c.map(f64::from)),
            None => texture::default_sky(g.seed ^ 0x51),
        };
        let backdrop = Backdrop {
            ground: Arc::new(MipTexture::from_image(
                &texture::ground(g.kind, g.seed, colors),
                true,
            )),
            ground_texel_m: g.texel_m,
            sky: Arc::new(MipTexture::from_image(&sky, false)),
        };
        let faces = spec
            .obstacles
            .iter()
            .map(|o| {
                obstacle_texture(&texture::obstacle_face(
                    o.texture_seed,
                    o.shape,
                    o.color,
                    o.pattern,
                ))
            })
            .collect();
        let fixed_pattern = (spec.noise.fixed_pattern_sigma > 0.0).then(|| {
            effects::fixed_pattern(
                spec.noise_seed ^ 0xF1ED,
                camera.width_px,
                camera.height_px,
                spec.noise.fixed_pattern_sigma,
            )
        });
        Ok(Self {
            spec: spec.clone(),
            renderer: Renderer::new(camera, backdrop),
            faces,
            fixed_pattern,
        })
    }

    pub fn spec(&self) -> &SequenceSpec {
        &self.spec
    }

    pub fn frame_count(&self) -> usize {
        self.spec.frames
    }

    /// The truth of `frame` (see [`truth`]).
    pub fn truth(&self, frame: usize) -> TruthRow {
        truth(&self.spec, frame)
    }

    /// Renders `frame` (the same pixels whether or not the other frames are rendered).
    pub fn frame(&self, frame: usize) -> Result<RgbImage, SynthError> {
        let s = &self.spec;
        let mut renderer = self.renderer.clone();
        let (pitch, roll) = s.shake.at(frame);
        renderer.camera.pitch_deg = pitch;
        renderer.camera.roll_deg = roll;
        let looks: Vec<ObstacleLook> = s
            .obstacles
            .iter()
            .zip(&self.faces)
            .map(|(o, face)| ObstacleLook {
                x_m: o.lateral_at(frame),
                y_m: o.forward_m,
                diameter_m: o.diameter_m,
                height_m: o.height_m,
                image: face.clone(),
            })
            .collect();
        let shadows: Vec<GroundShadow> = s.shadows.iter().map(|sh| sh.at(frame)).collect();
        let mut rng =
            Rng::new(s.noise_seed ^ (frame as u64 + 1).wrapping_mul(0xA24B_AED4_963E_E407));
        let mut buf = Vec::new();
        // Noise comes after the exposure and blur, in `effects`: render clean.
        renderer.render_with_shadows_into(
            pose(s, frame),
            &looks,
            &shadows,
            SensorEffects::default(),
            &mut rng,
            &mut buf,
        );
        let camera = renderer.camera;
        let clean = RgbImage::new(camera.width_px, camera.height_px, buf)
            .map_err(|_| SynthError::Render { frame })?;
        let fx = FrameEffects {
            gain: s.illumination.gain(frame, s.frames),
            motion_blur: s.motion_blur,
            greyscale: s.greyscale,
            noise: s.noise,
            fixed_pattern: self.fixed_pattern.as_deref(),
            jpeg_quality: s.jpeg_quality,
        };
        effects::apply(&clean, &fx, &mut rng)
            .map_err(|source| SynthError::Effects { frame, source })
    }
}

/// Where the robot is at `frame`.
fn pose(spec: &SequenceSpec, frame: usize) -> Pose {
    Pose {
        x_m: 0.0,
        y_m: frame as f64 * spec.step_m,
        heading_deg: 0.0,
    }
}

/// The obstacles at `frame` as the truth sees them.
fn discs(spec: &SequenceSpec, frame: usize) -> Vec<Disc> {
    spec.obstacles
        .iter()
        .map(|o| Disc {
            x_m: o.lateral_at(frame),
            y_m: o.forward_m,
            diameter_m: o.diameter_m,
        })
        .collect()
}

/// The truth of `frame`, from the geometry alone (no rendering needed).
pub fn truth(spec: &SequenceSpec, frame: usize) -> TruthRow {
    let camera = Camera::default();
    let pose = pose(spec, frame);
    let discs = discs(spec, frame);
    let presence = ideal::presence(&camera, pose, &discs, IdealRule::VisibleWidth);
    let (left_presence, right_presence) = ideal::side_presence(&camera, pose, &discs);
    let distance_m = discs
        .iter()
        .filter(|d| (d.x_m - pose.x_m).abs() < d.diameter_m / 2.0 + ROBOT_HALF_WIDTH_M)
        .map(|d| d.y_m - pose.y_m)
        .filter(|&ahead| ahead > 0.0)
        .min_by(f64::total_cmp);
    TruthRow {
        frame,
        presence,
        distance_m,
        collision: distance_m.is_some_and(|d| d < COLLISION_DISTANCE_M),
        left_presence,
        right_presence,
    }
}

/// The truth of every frame of a sequence.
pub fn truth_rows(spec: &SequenceSpec) -> Vec<TruthRow> {
    (0..spec.frames).map(|i| truth(spec, i)).collect()
}

/// Renders every frame of a sequence with its truth.
pub fn render(spec: &SequenceSpec) -> Result<RenderedSequence, SynthError> {
    let r = SequenceRenderer::new(spec)?;
    let mut frames = Vec::with_capacity(r.frame_count());
    let mut truth = Vec::with_capacity(r.frame_count());
    for i in 0..r.frame_count() {
        frames.push(r.frame(i)?);
        truth.push(r.truth(i));
    }
    Ok(RenderedSequence { frames, truth })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean_of_rows(img: &RgbImage, rows: std::ops::Range<usize>) -> f64 {
        let mut sum = 0.0;
        let mut n = 0.0;
        for y in rows {
            for x in 0..img.width() {
                sum += img.pixel(x, y).iter().map(|&v| v as f64).sum::<f64>();
                n += 3.0;
            }
        }
        sum / n
    }

    #[test]
    fn same_seed_and_index_render_identically_and_other_indices_differ() {
        let a = SequenceRenderer::new(&spec(7, 3)).unwrap();
        let b = SequenceRenderer::new(&spec(7, 3)).unwrap();
        for f in [0, 45, 90] {
            assert_eq!(a.frame(f).unwrap(), b.frame(f).unwrap(), "frame {f}");
        }
        assert_eq!(spec(7, 3), spec(7, 3));
        // Another index (and the same index of another seed) is another sequence.
        for other in [spec(7, 8), spec(8, 3)] {
            assert_ne!(other, spec(7, 3));
            let c = SequenceRenderer::new(&other).unwrap();
            assert_ne!(a.frame(0).unwrap(), c.frame(0).unwrap());
        }
        // A spec read back from its JSON renders the same pixels.
        let json = serde_json::to_string(&spec(7, 3)).unwrap();
        let back: SequenceSpec = serde_json::from_str(&json).unwrap();
        assert_eq!(back, spec(7, 3));
    }

    #[test]
    fn sixty_sequences_cover_every_kind_nuisance_ground_and_face() {
        let specs: Vec<SequenceSpec> = (0..60).map(|i| spec(1, i)).collect();
        for kind in SequenceKind::ALL {
            for n in Nuisance::ALL {
                assert!(
                    specs.iter().any(|s| s.kind == kind && s.primary == n),
                    "{kind:?} with {n:?}"
                );
            }
        }
        for g in GroundKind::ALL {
            assert!(specs.iter().any(|s| s.ground.kind == g), "{g:?}");
        }
        let faces: Vec<&ObstacleSpec> = specs.iter().flat_map(|s| &s.obstacles).collect();
        assert!(faces.iter().any(|o| o.shape == FaceShape::Barrel));
        assert!(faces.iter().any(|o| o.shape == FaceShape::Box));
        assert!(faces.iter().any(|o| o.pattern == FacePattern::Plain));
        assert!(faces
            .iter()
            .any(|o| matches!(o.pattern, FacePattern::Striped { .. })));
        assert!(faces
            .iter()
            .any(|o| matches!(o.pattern, FacePattern::Printed { .. })));
        assert!(faces.iter().any(|o| o.near_ground_color));
        for s in &specs {
            let mean = |k: usize| (s.ground.dark[k] as f64 + s.ground.light[k] as f64) / 2.0;
            for o in s.obstacles.iter().filter(|o| o.near_ground_color) {
                assert!((0..3).all(|k| (o.color[k] as f64 - mean(k)).abs() <= 16.0));
            }
        }
        assert!(faces.iter().all(|o| (0.4..=0.8).contains(&o.diameter_m)));
        // The strong nuisances are present where they are primary.
        for s in &specs {
            match s.primary {
                Nuisance::GaussianNoise => assert!(s.noise.gaussian_sigma >= 5.0),
                Nuisance::RowColumnNoise => assert!(s.noise.row_sigma >= 3.0),
                Nuisance::FixedPatternNoise => assert!(s.noise.fixed_pattern_sigma >= 4.0),
                Nuisance::Jpeg => assert!(s.jpeg_quality.is_some_and(|q| q <= 40)),
                Nuisance::MotionBlur => assert!(s.motion_blur.is_some_and(|b| b.length_px >= 4)),
                Nuisance::MovingShadow => assert!(!s.shadows.is_empty()),
                Nuisance::Greyscale => assert!(s.greyscale),
                Nuisance::Shake => assert!(s.shake.roll_amplitude_deg >= 1.5),
                Nuisance::IlluminationStep => {
                    assert!(matches!(s.illumination, Illumination::Step { .. }))
                }
                Nuisance::IlluminationRamp => {
                    assert!(matches!(s.illumination, Illumination::Ramp { .. }))
                }
                Nuisance::Camouflage => assert!(s.obstacles.iter().all(|o| o.near_ground_color)),
                Nuisance::None => {}
            }
        }
    }

    #[test]
    fn approach_truth_rises_to_one_and_collides_below_2_75_m() {
        for index in [0, 5, 10, 15, 20, 25] {
            let s = spec(2, index);
            assert_eq!(s.kind, SequenceKind::Approach);
            let t = truth_rows(&s);
            assert_eq!(t.len(), 91);
            assert!(
                t[0].presence > 0.09 && t[0].presence < 0.21,
                "{}",
                t[0].presence
            );
            assert!(
                t[90].presence > 0.999,
                "index {index}: last {}",
                t[90].presence
            );
            assert!(t.windows(2).all(|w| w[1].presence >= w[0].presence - 1e-9));
            for row in &t {
                let d = row.distance_m.expect("in the path all along");
                let expected = START_DISTANCE_M - row.frame as f64 * STEP_M;
                assert!((d - expected).abs() < 1e-9);
                assert_eq!(row.collision, d < 2.75, "frame {} at {d} m", row.frame);
            }
            assert!(t[0].left_presence > 0.0 && t[0].right_presence > 0.0);
        }
    }

    #[test]
    fn pass_by_and_no_obstacle_never_collide_and_pass_by_stays_low() {
        let mut highest_pass_by = 0.0f64;
        for index in (0..200).filter(|i| i % 5 == 1 || i % 5 == 2) {
            let s = spec(3, index);
            let t = truth_rows(&s);
            assert!(
                t.iter().all(|r| !r.collision && r.distance_m.is_none()),
                "{index}"
            );
            let max = t.iter().map(|r| r.presence).fold(0.0, f64::max);
            match s.kind {
                SequenceKind::PassBy => {
                    assert!(max < 0.3, "{index}: {max}");
                    highest_pass_by = highest_pass_by.max(max);
                }
                _ => assert_eq!(max, 0.0),
            }
        }
        // The near ones do show in the centre region while far away.
        assert!(highest_pass_by > 0.15, "{highest_pass_by}");
    }

    #[test]
    fn two_obstacles_report_the_nearer_and_entering_obstacles_collide_late() {
        let mut both_in_path = 0;
        for index in (0..200).filter(|i| i % 5 == 3) {
            let s = spec(4, index);
            let (near, far) = (&s.obstacles[0], &s.obstacles[1]);
            assert!(far.forward_m > near.forward_m);
            for row in truth_rows(&s) {
                let y = row.frame as f64 * STEP_M;
                // The nearer one is in the path all along: its distance is reported even when
                // the farther one is in the path too.
                assert!((row.distance_m.unwrap() - (near.forward_m - y)).abs() < 1e-9);
            }
            if far.lateral_m.abs() < far.diameter_m / 2.0 + ROBOT_HALF_WIDTH_M {
                both_in_path += 1;
            }
        }
        assert!(both_in_path > 0, "some sequences have both in the path");
        let s = spec(4, 4);
        assert_eq!(s.kind, SequenceKind::EnteringFromSide);
        let t = truth_rows(&s);
        assert!(t[0].distance_m.is_none() && !t[0].collision);
        assert!(t[90].collision);
    }

    #[test]
    fn illumination_step_changes_the_brightness_by_its_fraction() {
        // A no-obstacle sequence with only the step: no noise, no shake, no JPEG.
        let mut s = spec(5, 12);
        assert_eq!(s.primary, Nuisance::IlluminationStep);
        let Illumination::Step { frame, fraction } = s.illumination else {
            panic!("{:?}", s.illumination)
        };
        s.noise = NoiseSpec::default();
        s.shadows.clear();
        s.jpeg_quality = None;
        s.motion_blur = None;
        s.shake.pitch_amplitude_deg = 0.0;
        s.shake.roll_amplitude_deg = 0.0;
        let r = SequenceRenderer::new(&s).unwrap();
        let mut constant = s.clone();
        constant.illumination = Illumination::Constant;
        let unlit = SequenceRenderer::new(&constant).unwrap();
        // The frame before the step is untouched; from the step on, the ground (the sky may
        // clip at +40 %) is brighter or darker by the recorded fraction.
        assert_eq!(r.frame(frame - 1).unwrap(), unlit.frame(frame - 1).unwrap());
        for f in [frame, frame + 10] {
            let ratio = mean_of_rows(&r.frame(f).unwrap(), 130..240)
                / mean_of_rows(&unlit.frame(f).unwrap(), 130..240);
            assert!(
                (ratio - (1.0 + fraction)).abs() < 0.01,
                "frame {f}, step {fraction}: brightness ratio {ratio}"
            );
        }
    }

    #[test]
    fn greyscale_cameras_give_grey_frames_and_colour_cameras_do_not() {
        let grey = spec(6, 50);
        assert_eq!(grey.primary, Nuisance::Greyscale);
        let img = SequenceRenderer::new(&grey).unwrap().frame(30).unwrap();
        assert!(img
            .data()
            .chunks_exact(3)
            .all(|p| p[0] == p[1] && p[1] == p[2]));
        let colour = (0..).map(|i| spec(6, i)).find(|s| !s.greyscale).unwrap();
        let img = SequenceRenderer::new(&colour).unwrap().frame(30).unwrap();
        assert!(img.data().chunks_exact(3).any(|p| p[0] != p[2]));
    }

    #[test]
    fn the_obstacle_is_where_the_truth_says() {
        // A clean approach frame: the columns that differ from the same view without the
        // obstacle are the ones the truth counts.
        let mut s = spec(2, 0);
        s.noise = NoiseSpec::default();
        s.jpeg_quality = None;
        s.motion_blur = None;
        s.shadows.clear();
        s.shake.pitch_amplitude_deg = 0.0;
        s.shake.roll_amplitude_deg = 0.0;
        s.illumination = Illumination::Constant;
        let frame = 60;
        let with = SequenceRenderer::new(&s).unwrap();
        let mut empty = s.clone();
        empty.obstacles.clear();
        let without = SequenceRenderer::new(&empty).unwrap();
        let (a, b) = (with.frame(frame).unwrap(), without.frame(frame).unwrap());
        let row = 121; // just below the horizon: the obstacle's foot is lower at 4 m
        let cols = (80..240)
            .filter(|&x| a.pixel(x, row) != b.pixel(x, row))
            .count();
        let truth = with.truth(frame).presence * 160.0;
        assert!((cols as f64 - truth).abs() <= 3.0, "{cols} px vs {truth}");
    }

    #[test]
    fn a_sequence_renderer_can_be_shared_by_threads() {
        // The trainer renders frames of one sequence on several threads.
        fn shareable<T: Send + Sync>(_: &T) {}
        shareable(&SequenceRenderer::new(&spec(1, 2)).unwrap());
    }

    #[test]
    fn a_bad_spec_is_refused_not_rendered() {
        let mut s = spec(1, 0);
        s.frames = 0;
        s.obstacles[0].diameter_m = -1.0;
        let Err(SynthError::InvalidSpec(msg)) = SequenceRenderer::new(&s) else {
            panic!("accepted")
        };
        assert!(msg.contains("frames") && msg.contains("diameter"), "{msg}");
    }
}
