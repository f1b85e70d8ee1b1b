//! The thesis' "ideal" obstacle presence (chapter 9.4): presence computed from the simulated
//! world's known geometry instead of from the image, the reference the vision pipeline is
//! compared against. Two definitions, both reported by `odbot simulate`:
//!
//! - [`IdealRule::Thesis`] (section 9.4.2): whenever an obstacle's centre is inside the centre
//!   region's columns, p = w/160 for its full projected width w (1.5/d for the 0.60 m
//!   obstacle), however much of it the centre region actually shows; the largest over
//!   obstacles. This is the rule that made the thesis' ideal run turn exactly twice.
//! - [`IdealRule::VisibleWidth`]: the width of the union of all obstacles' projections that
//!   falls inside the centre region's columns, divided by the centre region's width, which is
//!   what the network is trained to estimate (presence = visible obstacle width / 160 px).
//!
//! Both are capped at 1. Obstacles behind the camera or nearer than 1 cm count as full
//! presence (a collision is imminent).

use super::render::{Camera, Pose};
use crate::control::geo::angle_diff_deg;

/// An obstacle disc in the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disc {
    pub x_m: f64,
    pub y_m: f64,
    pub diameter_m: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IdealRule {
    Thesis,
    VisibleWidth,
}

/// Column interval (pixels, may extend beyond the image) that an obstacle's billboard covers
/// and its distance along the optical axis; `None` when it is behind the camera.
fn projection(camera: &Camera, pose: Pose, d: &Disc) -> Option<(f64, f64, f64, f64)> {
    let (dx, dy) = (d.x_m - pose.x_m, d.y_m - pose.y_m);
    let dist = dx.hypot(dy);
    let bearing = dx.atan2(dy).to_degrees();
    let off = angle_diff_deg(pose.heading_deg + camera.yaw_deg, bearing).to_radians();
    let forward = dist * off.cos();
    if forward <= 0.01 {
        return None;
    }
    let cx = camera.width_px as f64 / 2.0;
    let centre_col = cx + camera.focal_px * off.tan();
    // The billboard faces the camera: its half-width projects at the obstacle's distance.
    let half_px = camera.focal_px * (d.diameter_m / 2.0) / dist;
    Some((centre_col - half_px, centre_col + half_px, centre_col, dist))
}

/// Ideal presence of the centre region from the pose.
pub fn presence(camera: &Camera, pose: Pose, obstacles: &[Disc], rule: IdealRule) -> f64 {
    let w = camera.width_px as f64;
    let (c0, c1) = (w / 4.0, w / 4.0 + w / 2.0);
    let centre_w = c1 - c0;
    for d in obstacles {
        let dist = (d.x_m - pose.x_m).hypot(d.y_m - pose.y_m);
        if dist < d.diameter_m / 2.0 + 0.01 {
            return 1.0;
        }
    }
    match rule {
        IdealRule::Thesis => obstacles
            .iter()
            .filter_map(|d| projection(camera, pose, d))
            .filter(|&(_, _, centre, _)| (c0..c1).contains(&centre))
            .map(|(l, r, _, _)| ((r - l) / centre_w).min(1.0))
            .fold(0.0, f64::max),
        IdealRule::VisibleWidth => visible_fraction(camera, pose, obstacles, c0, c1),
    }
}

/// Share of the image columns `c0..c1` that the union of the obstacles' projections covers.
fn visible_fraction(camera: &Camera, pose: Pose, obstacles: &[Disc], c0: f64, c1: f64) -> f64 {
    let mut spans: Vec<(f64, f64)> = obstacles
        .iter()
        .filter_map(|d| projection(camera, pose, d))
        .map(|(l, r, _, _)| (l.max(c0), r.min(c1)))
        .filter(|(l, r)| r > l)
        .collect();
    spans.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut covered = 0.0;
    let mut end = f64::NEG_INFINITY;
    for (l, r) in spans {
        let start = l.max(end);
        if r > start {
            covered += r - start;
        }
        end = end.max(r);
    }
    (covered / (c1 - c0)).min(1.0)
}

/// Ideal presence of the left and right halves of the view (the side regions of
/// [`crate::perception::sides`]): the visible obstacle width in each half over its width.
pub fn side_presence(camera: &Camera, pose: Pose, obstacles: &[Disc]) -> (f64, f64) {
    let w = camera.width_px as f64;
    let half = (w / 2.0).floor();
    (
        visible_fraction(camera, pose, obstacles, 0.0, half),
        visible_fraction(camera, pose, obstacles, half, w),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(x: f64, y: f64) -> Disc {
        Disc {
            x_m: x,
            y_m: y,
            diameter_m: 0.60,
        }
    }

    #[test]
    fn straight_ahead_both_rules_give_one_point_five_over_d() {
        let cam = Camera::default();
        for d in [2.0, 3.0, 6.0] {
            for rule in [IdealRule::Thesis, IdealRule::VisibleWidth] {
                let p = presence(&cam, Pose::default(), &[disc(0.0, d)], rule);
                assert!((p - 1.5 / d).abs() < 1e-3, "{rule:?} d={d}: {p}");
            }
        }
        let p = presence(&cam, Pose::default(), &[disc(0.0, 1.0)], IdealRule::Thesis);
        assert_eq!(p, 1.0, "capped");
    }

    #[test]
    fn thesis_rule_counts_the_whole_obstacle_while_its_centre_is_in_the_centre_region() {
        let cam = Camera::default();
        // Centre 70 px right of the image centre, 80 px wide at 3 m: centre inside (< 80 px),
        // but its right 30 px lie outside the centre region.
        let x = 3.0 * 70.0 / 400.0;
        let thesis = presence(&cam, Pose::default(), &[disc(x, 3.0)], IdealRule::Thesis);
        let visible = presence(
            &cam,
            Pose::default(),
            &[disc(x, 3.0)],
            IdealRule::VisibleWidth,
        );
        assert!((thesis - 0.5).abs() < 0.01, "{thesis}");
        assert!(
            visible < thesis && (visible - 50.0 / 160.0).abs() < 0.02,
            "{visible}"
        );
        // Centre outside: the thesis rule sees nothing, the visible width still some.
        let x = 3.0 * 100.0 / 400.0;
        assert_eq!(
            presence(&cam, Pose::default(), &[disc(x, 3.0)], IdealRule::Thesis),
            0.0
        );
        assert!(
            presence(
                &cam,
                Pose::default(),
                &[disc(x, 3.0)],
                IdealRule::VisibleWidth
            ) > 0.05
        );
    }

    #[test]
    fn behind_the_robot_is_absent_and_overlap_is_not_counted_twice() {
        let cam = Camera::default();
        assert_eq!(
            presence(
                &cam,
                Pose::default(),
                &[disc(0.0, -3.0)],
                IdealRule::VisibleWidth
            ),
            0.0
        );
        let one = presence(
            &cam,
            Pose::default(),
            &[disc(0.0, 3.0)],
            IdealRule::VisibleWidth,
        );
        let two = presence(
            &cam,
            Pose::default(),
            &[disc(0.0, 3.0), disc(0.0, 4.0)],
            IdealRule::VisibleWidth,
        );
        assert!(
            (one - two).abs() < 1e-12,
            "the far one hides behind the near one"
        );
        let pose = Pose {
            heading_deg: 90.0,
            ..Pose::default()
        };
        let p = presence(&cam, pose, &[disc(3.0, 0.0)], IdealRule::Thesis);
        assert!((p - 0.5).abs() < 1e-3, "heading east");
    }

    #[test]
    fn side_presence_splits_the_view_at_its_middle() {
        let cam = Camera::default();
        // Straight ahead at 3 m: 80 px centred, 40 px in each 160 px half.
        let (l, r) = side_presence(&cam, Pose::default(), &[disc(0.0, 3.0)]);
        assert!(
            (l - 0.25).abs() < 1e-3 && (r - 0.25).abs() < 1e-3,
            "{l} {r}"
        );
        // Left, at the image edge (centre column 0): half of it in view (its half-width
        // projects at its distance), all in the left half.
        let x: f64 = -3.0 * 160.0 / 400.0;
        let half_px = 400.0 * 0.3 / x.hypot(3.0);
        let (l, r) = side_presence(&cam, Pose::default(), &[disc(x, 3.0)]);
        assert!((l - half_px / 160.0).abs() < 1e-3 && r == 0.0, "{l} {r}");
        assert_eq!(
            presence(
                &cam,
                Pose::default(),
                &[disc(x, 3.0)],
                IdealRule::VisibleWidth
            ),
            0.0,
            "the centre region does not see it"
        );
    }
}
