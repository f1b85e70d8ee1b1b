//! The photo-realistic scene renderer of the OdBot 2 simulator (thesis chapter 4.2 and
//! chapter 7, figures 18-19): what the robot's camera sees from a pose, by casting one ray per
//! pixel against a flat textured ground, a sky panorama and upright obstacle images.
//!
//! Camera model (interfaces.md): 320x240, focal length 400 px (43.6 deg horizontal field of
//! view), 0.20 m above flat ground, optical axis level so the horizon is at row 120. A 0.60 m
//! obstacle at distance d is then 240/d px wide and its foot is 80/d px below the horizon.
//! Obstacles are billboards: an upright rectangle of the obstacle's width and height through
//! its centre, facing the camera, which is the silhouette of a cylinder seen from any side.
//! Nearest hit wins, so obstacles occlude each other and the ground; an obstacle partly out of
//! the field of view is cut at the image edge like any other surface.
//!
//! Camera roll, pitch and yaw offsets and zoom exist for shake and for the robustness tests of
//! the descriptors (rotation, translation and scaling of the view).

use super::texture::{self, GroundColors, MipTexture};
use crate::rng::{NormalTable, Rng};
use crate::vision::RgbImage;
use std::sync::Arc;

/// The pinhole camera on the robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub width_px: usize,
    pub height_px: usize,
    pub focal_px: f64,
    pub height_m: f64,
    /// Tilt up (positive) from level.
    pub pitch_deg: f64,
    /// Rotation about the optical axis, positive = image turns clockwise.
    pub roll_deg: f64,
    /// Pan from the robot's heading, positive = right.
    pub yaw_deg: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            width_px: 320,
            height_px: 240,
            focal_px: 400.0,
            height_m: 0.20,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            yaw_deg: 0.0,
        }
    }
}

impl Camera {
    /// Horizontal field of view.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (self.width_px as f64 / 2.0 / self.focal_px)
            .atan()
            .to_degrees()
    }
}

/// Where the robot stands: local ENU metres and compass heading (clockwise from north).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_deg: f64,
}

/// An obstacle as the camera sees it: an upright image `diameter_m` wide and `height_m` high
/// standing on the ground at its centre (x_m, y_m).
#[derive(Clone, Debug)]
pub struct ObstacleLook {
    pub x_m: f64,
    pub y_m: f64,
    pub diameter_m: f64,
    pub height_m: f64,
    pub image: Arc<MipTexture>,
}

/// Ground and sky: a tiling ground texture laid on the plane at `texel_m` per texel, and a
/// sky panorama (columns = azimuth 0..360 deg, rows = elevation 90 deg down to the horizon).
#[derive(Clone, Debug)]
pub struct Backdrop {
    pub ground: Arc<MipTexture>,
    pub ground_texel_m: f64,
    pub sky: Arc<MipTexture>,
}

impl Backdrop {
    /// The project's own default images with the given seed.
    pub fn default_with_seed(seed: u64, ground: GroundColors) -> Self {
        Self {
            ground: Arc::new(MipTexture::from_image(
                &texture::default_ground(seed, ground),
                true,
            )),
            ground_texel_m: 0.02,
            sky: Arc::new(MipTexture::from_image(
                &texture::default_sky(seed ^ 0x51),
                false,
            )),
        }
    }
}

/// Image-level effects applied after rendering.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorEffects {
    /// Multiplies every channel (auto-iris brightness changes): 1.0 = none.
    pub gain: f64,
    /// Standard deviation of additive Gaussian sensor noise, in 8-bit levels.
    pub noise_sigma: f64,
}

impl Default for SensorEffects {
    fn default() -> Self {
        Self {
            gain: 1.0,
            noise_sigma: 0.0,
        }
    }
}

/// A shadow on the ground (of something out of view: a tree, a pole, a cloud), darkening the
/// ground's light by `darkness` (0 = none, 1 = black) where it falls. Obstacles stay lit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundShadow {
    /// Centre of the shadow on the ground (local ENU metres).
    pub x_m: f64,
    pub y_m: f64,
    pub shape: ShadowShape,
    pub darkness: f64,
    /// Width of the soft edge (penumbra), metres.
    pub soft_m: f64,
}

/// The outline of a [`GroundShadow`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "shape")]
pub enum ShadowShape {
    /// A straight band `width_m` wide through the centre along compass `bearing_deg` (the
    /// shadow of a pole or a tree trunk): endless for the camera.
    Band { width_m: f64, bearing_deg: f64 },
    /// A round blob (the shadow of a bush or a cloud).
    Blob { radius_m: f64 },
}

impl GroundShadow {
    /// How much of the shadow covers the ground point (x, y): 1 inside, 0 outside, linear
    /// across the soft edge.
    pub fn cover(&self, x_m: f64, y_m: f64) -> f64 {
        let (dx, dy) = (x_m - self.x_m, y_m - self.y_m);
        // Signed distance outside the shadow's outline.
        let outside_m = match self.shape {
            ShadowShape::Band {
                width_m,
                bearing_deg,
            } => {
                let (s, c) = bearing_deg.to_radians().sin_cos();
                // Distance across the band: the component along its normal (c, -s).
                (dx * c - dy * s).abs() - width_m / 2.0
            }
            ShadowShape::Blob { radius_m } => dx.hypot(dy) - radius_m,
        };
        let soft = self.soft_m.max(1e-6);
        (0.5 - outside_m / soft).clamp(0.0, 1.0)
    }
}

/// Renders frames of a scene. Holds nothing per frame; cheap to share.
#[derive(Clone, Debug)]
pub struct Renderer {
    pub camera: Camera,
    pub backdrop: Backdrop,
}

#[derive(Clone, Copy)]
struct Basis {
    fwd: [f64; 2],
    right: [f64; 2],
}

impl Renderer {
    pub fn new(camera: Camera, backdrop: Backdrop) -> Self {
        Self { camera, backdrop }
    }

    /// World direction (east, north, up) of the camera-frame vector (xc, yc, zc): x right,
    /// y down, z along the optical axis. Linear in its argument, so a frame computes it for
    /// the three axes once and every pixel's ray is a weighted sum of them.
    fn camera_to_world(&self, basis: Basis, xc: f64, yc: f64, zc: f64) -> [f64; 3] {
        let c = &self.camera;
        let (sr, cr) = c.roll_deg.to_radians().sin_cos();
        // Roll turns the image clockwise: the ray for an image point comes from the point
        // rotated back.
        let (xr, yr) = (cr * xc + sr * yc, -sr * xc + cr * yc);
        let (fwd0, up0) = (zc, -yr);
        let (sp, cp) = c.pitch_deg.to_radians().sin_cos();
        let (fwd1, up) = (fwd0 * cp - up0 * sp, fwd0 * sp + up0 * cp);
        let (sy, cy) = c.yaw_deg.to_radians().sin_cos();
        let (fwd, right) = (fwd1 * cy - xr * sy, fwd1 * sy + xr * cy);
        [
            fwd * basis.fwd[0] + right * basis.right[0],
            fwd * basis.fwd[1] + right * basis.right[1],
            up,
        ]
    }

    /// Renders the view from `pose` into `out` (resized if needed). Deterministic: same inputs,
    /// same pixels; `noise_rng` is drawn only when `effects.noise_sigma > 0`.
    pub fn render_into(
        &self,
        pose: Pose,
        obstacles: &[ObstacleLook],
        effects: SensorEffects,
        noise_rng: &mut Rng,
        out: &mut Vec<u8>,
    ) {
        self.render_with_shadows_into(pose, obstacles, &[], effects, noise_rng, out);
    }

    /// [`Renderer::render_into`] with shadows cast on the ground (the randomised training
    /// data's moving shadows). Without shadows the pixels are exactly `render_into`'s.
    pub fn render_with_shadows_into(
        &self,
        pose: Pose,
        obstacles: &[ObstacleLook],
        shadows: &[GroundShadow],
        effects: SensorEffects,
        noise_rng: &mut Rng,
        out: &mut Vec<u8>,
    ) {
        let c = self.camera;
        out.clear();
        out.reserve(c.width_px * c.height_px * 3);
        let (sh, ch) = pose.heading_deg.to_radians().sin_cos();
        let basis = Basis {
            fwd: [sh, ch],
            right: [ch, -sh],
        };
        let pixel_rad = 1.0 / c.focal_px;
        let normal = NormalTable::get();
        let boards = billboards(pose, obstacles);
        let ax = self.camera_to_world(basis, 1.0, 0.0, 0.0);
        let ay = self.camera_to_world(basis, 0.0, 1.0, 0.0);
        let az = self.camera_to_world(basis, 0.0, 0.0, 1.0);
        let (cx, cy) = (c.width_px as f64 / 2.0, c.height_px as f64 / 2.0);
        for v in 0..c.height_px {
            let yc = (v as f64 + 0.5 - cy) / c.focal_px;
            for u in 0..c.width_px {
                let xc = (u as f64 + 0.5 - cx) / c.focal_px;
                let d: [f64; 3] = std::array::from_fn(|k| ax[k] * xc + ay[k] * yc + az[k]);
                let rgb = self.shade(pose, &boards, shadows, d, pixel_rad);
                let noise = if effects.noise_sigma > 0.0 {
                    normal.four(noise_rng)
                } else {
                    [0.0; 4]
                };
                for (value, n) in rgb.iter().zip(noise) {
                    let x = *value as f64 * effects.gain + effects.noise_sigma * n as f64;
                    // Round half up; `round()` is a libm call on baseline x86-64.
                    out.push((x + 0.5).clamp(0.0, 255.0) as u8);
                }
            }
        }
    }

    /// Convenience: renders a new image.
    pub fn render(
        &self,
        pose: Pose,
        obstacles: &[ObstacleLook],
        effects: SensorEffects,
    ) -> RgbImage {
        let mut buf = Vec::new();
        let mut rng = Rng::new(0);
        self.render_into(pose, obstacles, effects, &mut rng, &mut buf);
        RgbImage::new(self.camera.width_px, self.camera.height_px, buf)
            .unwrap_or_else(|_| RgbImage::from_fn(1, 1, |_, _| [0, 0, 0]))
    }

    fn shade(
        &self,
        pose: Pose,
        boards: &[Billboard],
        shadows: &[GroundShadow],
        d: [f64; 3],
        pixel_rad: f64,
    ) -> [f32; 3] {
        let cam_z = self.camera.height_m;
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let ground_t = if d[2] < 0.0 {
            cam_z / -d[2]
        } else {
            f64::INFINITY
        };
        // Nearest obstacle hit along the ray.
        let mut best: Option<(f64, &Billboard, f64, f64)> = None;
        for b in boards {
            let along = d[0] * b.normal[0] + d[1] * b.normal[1];
            if along <= 1e-9 {
                continue;
            }
            let t = b.dist_m / along;
            if best.is_some_and(|h| h.0 <= t) || t >= ground_t {
                continue;
            }
            let (px, py) = (pose.x_m + t * d[0] - b.x_m, pose.y_m + t * d[1] - b.y_m);
            let lateral = px * b.normal[1] - py * b.normal[0];
            let z = cam_z + t * d[2];
            if lateral.abs() <= b.radius_m && z >= 0.0 && z <= b.height_m {
                best = Some((
                    t,
                    b,
                    (lateral + b.radius_m) / (2.0 * b.radius_m),
                    1.0 - z / b.height_m,
                ));
            }
        }
        if let Some((t, b, s, h)) = best {
            let tex = b.image;
            let footprint_m = t * len * pixel_rad;
            return tex.sample(
                s * tex.width() as f64,
                h * tex.height() as f64,
                footprint_m * b.texels_per_m,
            );
        }
        let bd = &self.backdrop;
        if ground_t.is_finite() {
            let gx = pose.x_m + ground_t * d[0];
            let gy = pose.y_m + ground_t * d[1];
            let dist = ground_t * len;
            let grazing = (-d[2] / len).max(0.01);
            let footprint_m = dist * pixel_rad / grazing;
            let inv = 1.0 / bd.ground_texel_m;
            let rgb = bd.ground.sample(gx * inv, -gy * inv, footprint_m * inv);
            if shadows.is_empty() {
                return rgb;
            }
            let light = shadows
                .iter()
                .fold(1.0f64, |l, s| l * (1.0 - s.darkness * s.cover(gx, gy)));
            return rgb.map(|c| (c as f64 * light) as f32);
        }
        // Sky panorama: azimuth clockwise from north across, elevation down the rows.
        let sky = &bd.sky;
        let mut azimuth = d[0].atan2(d[1]);
        if azimuth < 0.0 {
            azimuth += std::f64::consts::TAU;
        }
        let elev = (d[2] / len).clamp(0.0, 1.0).asin();
        let u = azimuth * (sky.width() as f64 / std::f64::consts::TAU);
        let v = (1.0 - elev * std::f64::consts::FRAC_2_PI) * sky.height() as f64;
        let texel_rad = std::f64::consts::TAU / sky.width() as f64;
        sky.sample(u, v, pixel_rad / texel_rad)
    }
}

/// An obstacle prepared for one frame: the plane of its billboard as seen from the pose.
struct Billboard<'a> {
    x_m: f64,
    y_m: f64,
    /// Horizontal unit vector from the camera to the obstacle's centre.
    normal: [f64; 2],
    dist_m: f64,
    radius_m: f64,
    height_m: f64,
    texels_per_m: f64,
    image: &'a MipTexture,
}

fn billboards(pose: Pose, obstacles: &[ObstacleLook]) -> Vec<Billboard<'_>> {
    obstacles
        .iter()
        .filter_map(|o| {
            let (wx, wy) = (o.x_m - pose.x_m, o.y_m - pose.y_m);
            let dist_m = wx.hypot(wy);
            // The camera inside an obstacle sees nothing sensible of it: skip it (the
            // simulator has declared a collision long before).
            (dist_m >= 1e-3).then(|| Billboard {
                x_m: o.x_m,
                y_m: o.y_m,
                normal: [wx / dist_m, wy / dist_m],
                dist_m,
                radius_m: o.diameter_m / 2.0,
                height_m: o.height_m,
                texels_per_m: o.image.width() as f64 / o.diameter_m,
                image: &o.image,
            })
        })
        .collect()
}

/// The reference camera frame of the benchmarks and speed tests: the default meadow (seed 11)
/// with the default blue barrel 3.5 m ahead and 0.3 m to the right, sensor noise sigma 3,
/// rendered from the origin facing north. One definition, so every measurement of "what the
/// robot sees" uses the same frame.
pub fn reference_camera_frame() -> RgbImage {
    let barrel = ObstacleLook {
        x_m: 0.3,
        y_m: 3.5,
        diameter_m: 0.60,
        height_m: 0.60,
        image: obstacle_texture(&texture::default_barrel(5, [40.0, 80.0, 170.0])),
    };
    let camera = Camera::default();
    let mut rng = Rng::new(1);
    let mut buf = Vec::new();
    Renderer::new(
        camera,
        Backdrop::default_with_seed(11, GroundColors::default()),
    )
    .render_into(
        Pose::default(),
        &[barrel],
        SensorEffects {
            gain: 1.0,
            noise_sigma: 3.0,
        },
        &mut rng,
        &mut buf,
    );
    RgbImage::new(camera.width_px, camera.height_px, buf)
        .unwrap_or_else(|_| RgbImage::from_fn(camera.width_px, camera.height_px, |_, _| [0, 0, 0]))
}

/// An obstacle image ready for the renderer from an RGB picture (the default barrel or a
/// user's photo).
pub fn obstacle_texture(img: &RgbImage) -> Arc<MipTexture> {
    Arc::new(MipTexture::from_image(img, false))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn renderer() -> Renderer {
        Renderer::new(
            Camera::default(),
            Backdrop::default_with_seed(1, GroundColors::default()),
        )
    }

    fn barrel(x_m: f64, y_m: f64) -> ObstacleLook {
        // A flat magenta board makes the obstacle's pixels unmistakable.
        let img = RgbImage::from_fn(16, 16, |_, _| [255, 0, 255]);
        ObstacleLook {
            x_m,
            y_m,
            diameter_m: 0.60,
            height_m: 0.60,
            image: obstacle_texture(&img),
        }
    }

    fn is_magenta(p: [u8; 3]) -> bool {
        p[0] > 240 && p[1] < 15 && p[2] > 240
    }

    #[test]
    fn horizon_is_at_row_120_and_sky_is_above_it() {
        let img = renderer().render(Pose::default(), &[], SensorEffects::default());
        // Sky is bluish (b > r), ground is not.
        let sky = img.pixel(160, 110);
        let ground = img.pixel(160, 200);
        assert!(sky[2] > sky[0], "{sky:?}");
        assert!(ground[2] < ground[0], "{ground:?}");
    }

    #[test]
    fn obstacle_width_and_foot_follow_the_camera_model() {
        let r = renderer();
        for d in [2.0, 3.0, 6.0] {
            // Heading north, obstacle d metres ahead.
            let img = r.render(Pose::default(), &[barrel(0.0, d)], SensorEffects::default());
            let row = 120 + (20.0 / d) as usize; // below the horizon, above the foot
            let width = (0..320).filter(|&x| is_magenta(img.pixel(x, row))).count() as f64;
            let expected = 240.0 / d;
            assert!(
                (width - expected).abs() <= 2.0,
                "d={d}: width {width} vs {expected}"
            );
            let foot = (120..240)
                .rev()
                .find(|&y| is_magenta(img.pixel(160, y)))
                .unwrap();
            let expected_foot = 120.0 + 80.0 / d;
            assert!(
                (foot as f64 - expected_foot).abs() <= 1.5,
                "d={d}: foot {foot}"
            );
        }
    }

    #[test]
    fn nearer_obstacle_occludes_farther_and_edges_cut_off() {
        let r = renderer();
        let near = barrel(0.0, 2.0);
        let mut far = barrel(0.0, 4.0);
        far.image = obstacle_texture(&RgbImage::from_fn(16, 16, |_, _| [0, 255, 0]));
        let img = r.render(
            Pose::default(),
            &[far.clone(), near.clone()],
            SensorEffects::default(),
        );
        assert!(is_magenta(img.pixel(160, 125)));
        let img = r.render(Pose::default(), &[near, far], SensorEffects::default());
        assert!(
            is_magenta(img.pixel(160, 125)),
            "order of the list must not matter"
        );
        // An obstacle whose centre projects onto the left image edge: half of it is in view.
        let edge = barrel(-3.0 * 160.0 / 400.0, 3.0);
        let img = r.render(Pose::default(), &[edge], SensorEffects::default());
        let width = (0..320).filter(|&x| is_magenta(img.pixel(x, 125))).count();
        assert!(
            (width as i64 - 40).abs() <= 2,
            "half visible: {width} of 80 px"
        );
        assert!(is_magenta(img.pixel(0, 125)));
    }

    #[test]
    fn turning_right_moves_an_obstacle_to_the_left_of_the_image() {
        let r = renderer();
        let pose = Pose {
            heading_deg: 10.0,
            ..Pose::default()
        };
        let img = r.render(pose, &[barrel(0.0, 3.0)], SensorEffects::default());
        let cols: Vec<usize> = (0..320)
            .filter(|&x| is_magenta(img.pixel(x, 125)))
            .collect();
        let mid = (cols[0] + cols[cols.len() - 1]) as f64 / 2.0;
        // 10 deg right turn: the obstacle is 400*tan(10 deg) = 70 px left of centre.
        assert!((mid - (160.0 - 70.5)).abs() < 3.0, "centre column {mid}");
    }

    #[test]
    fn a_ground_shadow_darkens_the_ground_where_it_falls_only() {
        let r = renderer();
        let mut rng = Rng::new(0);
        let blob = GroundShadow {
            x_m: 0.0,
            y_m: 3.0,
            shape: ShadowShape::Blob { radius_m: 0.5 },
            darkness: 0.5,
            soft_m: 0.1,
        };
        let render = |shadows: &[GroundShadow], rng: &mut Rng| {
            let mut buf = Vec::new();
            r.render_with_shadows_into(
                Pose::default(),
                &[],
                shadows,
                SensorEffects::default(),
                rng,
                &mut buf,
            );
            RgbImage::new(320, 240, buf).unwrap()
        };
        let lit = render(&[], &mut rng);
        assert_eq!(
            lit,
            r.render(Pose::default(), &[], SensorEffects::default())
        );
        let dark = render(&[blob], &mut rng);
        // The ground 3 m ahead is at row 120 + 80 / 3; the blob halves its light.
        let (a, b) = (lit.pixel(160, 146), dark.pixel(160, 146));
        for k in 0..3 {
            assert!(
                (b[k] as f64 - a[k] as f64 * 0.5).abs() <= 1.0,
                "{a:?} {b:?}"
            );
        }
        // Beside it (1.5 m to the right at 3 m: column 360, out of view; use 0.9 m: 280)
        // and in the sky nothing changes.
        assert_eq!(lit.pixel(280, 146), dark.pixel(280, 146));
        assert_eq!(lit.pixel(160, 60), dark.pixel(160, 60));
        let band = GroundShadow {
            shape: ShadowShape::Band {
                width_m: 0.4,
                bearing_deg: 90.0,
            },
            ..blob
        };
        // An east-west band through (0, 3): covers the ground 3 m ahead across the view.
        assert_eq!(band.cover(-5.0, 3.0), 1.0);
        assert_eq!(band.cover(5.0, 3.5), 0.0);
        assert!(
            (band.cover(0.0, 3.2) - 0.5).abs() < 1e-9,
            "half way across the soft edge"
        );
    }

    #[test]
    fn gain_and_noise_are_applied() {
        let r = renderer();
        let plain = r.render(Pose::default(), &[], SensorEffects::default());
        let bright = r.render(
            Pose::default(),
            &[],
            SensorEffects {
                gain: 1.2,
                noise_sigma: 0.0,
            },
        );
        let (a, b) = (plain.pixel(160, 200), bright.pixel(160, 200));
        assert!((b[0] as f64 - a[0] as f64 * 1.2).abs() <= 1.0);
        let noisy = r.render(
            Pose::default(),
            &[],
            SensorEffects {
                gain: 1.0,
                noise_sigma: 5.0,
            },
        );
        assert_ne!(noisy, plain);
    }
}
