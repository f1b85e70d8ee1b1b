//! Rendered approach sequences: the simulator's camera driving straight at an obstacle, the
//! counterpart of the thesis' real validation video K (a camera closing in on a blue bucket).
//! They are the validation set of `odbot train` (the network is still trained on the
//! synthetic video C only, as in the thesis) and `odbot synth r1|r2|r3` writes them.
//!
//! Each sequence starts 8 m from the obstacle and moves 0.05 m per frame until 1.5 m (131
//! frames); the obstacle stands 0.25 m off the line of travel so it drifts across the centre
//! region as it grows. The desired presence is the obstacle's visible width inside the centre
//! region over the region's width ([`IdealRule::VisibleWidth`]), the way the thesis measured
//! it on its real videos by thresholding the obstacle's pixels.

use super::ideal::{self, Disc, IdealRule};
use super::render::{
    obstacle_texture, Backdrop, Camera, ObstacleLook, Pose, Renderer, SensorEffects,
};
use super::texture::{default_barrel, GroundColors};
use crate::rng::Rng;
use crate::vision::RgbImage;

/// The look of one approach sequence.
#[derive(Clone, Copy, Debug)]
pub struct ApproachStyle {
    pub seed: u64,
    pub ground: GroundColors,
    pub obstacle_color: [f64; 3],
    pub obstacle_diameter_m: f64,
    pub obstacle_height_m: f64,
    pub lateral_m: f64,
    pub noise_sigma: f64,
}

/// The shipped sequences r1, r2, r3.
pub fn style(index: usize) -> Option<ApproachStyle> {
    let base = ApproachStyle {
        seed: 0,
        ground: GroundColors::default(),
        obstacle_color: [40.0, 80.0, 170.0],
        obstacle_diameter_m: 0.60,
        obstacle_height_m: 0.60,
        lateral_m: 0.25,
        noise_sigma: 2.0,
    };
    match index {
        1 => Some(ApproachStyle { seed: 101, ..base }),
        2 => Some(ApproachStyle {
            seed: 202,
            ground: GroundColors {
                dark: [70.0, 90.0, 45.0],
                light: [120.0, 150.0, 80.0],
            },
            obstacle_color: [170.0, 60.0, 40.0],
            obstacle_height_m: 0.9,
            lateral_m: -0.2,
            noise_sigma: 3.0,
            ..base
        }),
        3 => Some(ApproachStyle {
            seed: 303,
            ground: GroundColors {
                dark: [110.0, 100.0, 90.0],
                light: [170.0, 160.0, 150.0],
            },
            obstacle_color: [30.0, 30.0, 35.0],
            obstacle_diameter_m: 0.5,
            obstacle_height_m: 0.75,
            lateral_m: 0.1,
            noise_sigma: 1.5,
        }),
        _ => None,
    }
}

/// Frames and desired presence of one approach sequence.
pub fn frames(style: ApproachStyle) -> Vec<(RgbImage, f64)> {
    let camera = Camera::default();
    let renderer = Renderer::new(
        camera,
        Backdrop::default_with_seed(style.seed, style.ground),
    );
    let obstacle = ObstacleLook {
        x_m: style.lateral_m,
        y_m: 0.0,
        diameter_m: style.obstacle_diameter_m,
        height_m: style.obstacle_height_m,
        image: obstacle_texture(&default_barrel(style.seed, style.obstacle_color)),
    };
    let disc = Disc {
        x_m: obstacle.x_m,
        y_m: obstacle.y_m,
        diameter_m: obstacle.diameter_m,
    };
    let effects = SensorEffects {
        gain: 1.0,
        noise_sigma: style.noise_sigma,
    };
    let mut rng = Rng::new(style.seed ^ 0xA5);
    let mut out = Vec::new();
    let n = ((8.0 - 1.5) / 0.05f64).round() as usize + 1;
    for i in 0..n {
        let pose = Pose {
            x_m: 0.0,
            y_m: -8.0 + i as f64 * 0.05,
            heading_deg: 0.0,
        };
        let mut buf = Vec::new();
        renderer.render_into(
            pose,
            std::slice::from_ref(&obstacle),
            effects,
            &mut rng,
            &mut buf,
        );
        if let Ok(img) = RgbImage::new(camera.width_px, camera.height_px, buf) {
            let p = ideal::presence(&camera, pose, &[disc], IdealRule::VisibleWidth);
            out.push((img, p));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn approach_grows_from_far_to_near() {
        let s = style(1).unwrap();
        let f = frames(s);
        assert_eq!(f.len(), 131);
        assert!(f[0].1 > 0.1 && f[0].1 < 0.25, "{}", f[0].1);
        // At 1.5 m the 0.60 m barrel, 0.25 m off the line, covers 94 of the centre's 160 px.
        let expected_last = (80.0 + 20.0 / 1.5) / 160.0;
        assert!((f[130].1 - expected_last).abs() < 0.01, "{}", f[130].1);
        assert!(
            f.windows(2).all(|w| w[1].1 >= w[0].1 - 1e-12),
            "grows as it approaches"
        );
        assert!(style(4).is_none());
    }
}
