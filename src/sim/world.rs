//! A scenario made ready to simulate: textures loaded (the project's defaults or the user's
//! PNGs), the renderer, obstacle discs and images, the control parameters and the vehicle.
//! Built once per run; the closed loop only reads it.

use super::ideal::Disc;
use super::render::{obstacle_texture, Backdrop, Camera, ObstacleLook, Renderer};
use super::scenario::{Scenario, ScenarioError};
use super::texture::{self, GroundColors, MipTexture};
use crate::control::avoid::AvoidParams;
use crate::control::navigate::NavParams;
use crate::control::{ControlParams, Enu, LatLon, LocalFrame};
use crate::vision::RgbImage;
use std::path::Path;
use std::sync::Arc;

/// Everything the closed loop needs, resolved from a scenario.
#[derive(Clone, Debug)]
pub struct World {
    pub scenario: Scenario,
    pub renderer: Renderer,
    pub obstacles: Vec<ObstacleLook>,
    pub discs: Vec<Disc>,
    pub route: Vec<Enu>,
    pub control: ControlParams,
    pub frame: LocalFrame,
}

fn load_png(
    base: &Path,
    rel: &str,
    key: &str,
    scenario_path: &str,
) -> Result<RgbImage, ScenarioError> {
    RgbImage::open_any(&base.join(rel)).map_err(|e| ScenarioError::Invalid {
        path: scenario_path.to_string(),
        problems: vec![(key.to_string(), e.to_string())],
    })
}

impl World {
    /// Resolves a validated scenario; `name` is used in error messages.
    pub fn new(scenario: Scenario, name: &str) -> Result<Self, ScenarioError> {
        let w = &scenario.world;
        let base = scenario.base_dir.clone();
        let colors = GroundColors {
            dark: w.ground_dark.map(f64::from),
            light: w.ground_light.map(f64::from),
        };
        let ground = if w.ground == "meadow" {
            texture::default_ground(w.seed, colors)
        } else {
            load_png(&base, &w.ground, "world.ground", name)?
        };
        let sky = if w.sky == "default" {
            texture::default_sky(w.seed ^ 0x51)
        } else {
            load_png(&base, &w.sky, "world.sky", name)?
        };
        let backdrop = Backdrop {
            ground: Arc::new(MipTexture::from_image(&ground, true)),
            ground_texel_m: w.ground_texel_m,
            sky: Arc::new(MipTexture::from_image(&sky, false)),
        };
        let mut obstacles = Vec::new();
        for (i, o) in scenario.obstacles.iter().enumerate() {
            let img = if o.image == "barrel" {
                texture::default_barrel(w.seed.wrapping_add(i as u64), o.color.map(f64::from))
            } else {
                load_png(&base, &o.image, &format!("obstacles[{i}].image"), name)?
            };
            obstacles.push(ObstacleLook {
                x_m: o.x_m,
                y_m: o.y_m,
                diameter_m: o.diameter_m,
                height_m: o.height_m.unwrap_or(o.diameter_m),
                image: obstacle_texture(&img),
            });
        }
        let discs = scenario
            .obstacles
            .iter()
            .map(|o| Disc {
                x_m: o.x_m,
                y_m: o.y_m,
                diameter_m: o.diameter_m,
            })
            .collect();
        let route = scenario
            .route()
            .iter()
            .map(|p| Enu::new(p.x_m, p.y_m))
            .collect();
        let c = &scenario.control;
        let control = ControlParams {
            nav: NavParams {
                arrival_radius_m: c.arrival_radius_m,
                cruise_speed_mps: c.cruise_speed_mps,
                max_steer_deg: scenario.vehicle.max_steer_deg,
                heading_deadband_deg: c.heading_deadband_deg,
                steering: crate::control::navigate::Steering::PurePursuit {
                    wheelbase_m: scenario.vehicle.wheelbase_m,
                    min_lookahead_m: 1.0,
                },
                slowdown_radius_m: 0.0,
            },
            avoid: AvoidParams {
                threshold: c.avoid_threshold,
                release_threshold: c.avoid_release_threshold.unwrap_or(c.avoid_threshold),
                hold_after_m: c.avoid_hold_m,
                side: c.avoid_side,
                steer_deg: c.avoid_steer_deg.min(scenario.vehicle.max_steer_deg),
                speed_mps: c.cruise_speed_mps,
                policy: c.avoid_policy,
                ..AvoidParams::default()
            },
            limits: crate::control::controller::Limits {
                max_speed_mps: scenario.vehicle.max_speed_mps,
                max_reverse_mps: 0.5,
                max_steer_deg: scenario.vehicle.max_steer_deg,
            },
            ..ControlParams::default()
        };
        let frame = LocalFrame::new(LatLon::new(w.origin_lat_deg, w.origin_lon_deg));
        Ok(Self {
            renderer: Renderer::new(Camera::default(), backdrop),
            obstacles,
            discs,
            route,
            control,
            frame,
            scenario,
        })
    }

    /// Loads and resolves a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let s = Scenario::load(path)?;
        Self::new(s, &path.display().to_string())
    }

    /// Smallest gap between the robot disc at (x, y) and any obstacle disc (negative =
    /// overlap); infinite without obstacles.
    pub fn clearance_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.discs
            .iter()
            .map(|d| {
                (d.x_m - x_m).hypot(d.y_m - y_m) - d.diameter_m / 2.0 - self.scenario.robot_radius_m
            })
            .fold(f64::INFINITY, f64::min)
    }
}
