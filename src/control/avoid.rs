//! The thesis' obstacle avoidance (chapter 9.2): while the obstacle presence is above the
//! threshold (0.55, an obstacle of 0.60 m nearer than 2.73 m), steer to one side; when it
//! drops, navigation resumes. The side is fixed (the thesis turns right "without any
//! particular reason") or, as an option from the thesis' future work, chosen away from the
//! more obstructed side using the left and right regions' presence.
//!
//! [`AvoidPolicy::FreerSide`] is this project's policy built on the side presences (the
//! thesis' future work): it turns away from the more obstructed half of the view, commits to
//! that side until the centre is clear (hysteresis), and afterwards keeps navigation from
//! steering back into an obstacle that is still in the half of the view it was left in. The
//! controller ([`super::controller`]) steps the [`Avoider`] once per tick and passes its
//! navigation steering through [`Avoider::shape_nav`].
//!
//! Two options work with any policy: hysteresis (`release_threshold` below `threshold`: an
//! episode runs until the presence falls to the lower value) and speed scaled by presence
//! ([`AvoidParams::speed_fraction`]: slower as the presence rises towards the threshold, so an
//! obstacle is seen in more frames per metre while it is near). Both are off in the thesis'
//! rule ([`AvoidParams::default`]); docs/avoidance.md has what each buys in the simulator.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// Sign of a steering angle towards this side (steer positive = right).
    pub fn sign(self) -> f64 {
        match self {
            Side::Left => -1.0,
            Side::Right => 1.0,
        }
    }
}

/// How the avoidance side is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AvoidPolicy {
    /// Always `AvoidParams::side` (the thesis).
    Fixed,
    /// At the start of each episode, turn away from the side with the higher presence (left
    /// vs right region); ties and missing side readings fall back to `AvoidParams::side`.
    AwayFromObstructed,
    /// Turn away from the more obstructed side (ties: towards the side navigation wants, else
    /// `side`), keep turning until the centre presence is at or below `release_threshold`,
    /// then navigate, but never steer towards a side whose presence is above
    /// `side_guard_threshold`; above `side_escape_threshold` steer away from it. Needs side
    /// readings; without them it behaves as `Fixed` with hysteresis.
    FreerSide,
}

impl AvoidPolicy {
    /// Whether the policy reads the left and right presences (the perception stage computes
    /// them only then: they cost extra descriptor work).
    pub fn needs_sides(self) -> bool {
        matches!(self, Self::AwayFromObstructed | Self::FreerSide)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AvoidParams {
    /// Presence above which the robot turns.
    pub threshold: f64,
    /// Once turning, the robot keeps turning until the presence drops to or below this
    /// (hysteresis). Equal to `threshold` in the thesis' policy.
    pub release_threshold: f64,
    /// After an episode ends, drive straight this far before navigation may steer again, so
    /// the robot does not turn straight back into the obstacle it just avoided (0 = thesis).
    pub hold_after_m: f64,
    pub side: Side,
    /// Steering angle while avoiding (the turn rate follows from speed and wheelbase).
    pub steer_deg: f64,
    /// Speed while avoiding.
    pub speed_mps: f64,
    pub policy: AvoidPolicy,
    /// `FreerSide`: while navigating, no steering towards a side whose presence is above this.
    #[serde(default = "default_side_guard")]
    pub side_guard_threshold: f64,
    /// `FreerSide`: while navigating, steer away (full lock) from a side whose presence is
    /// above this: an obstacle at the edge of the view, too close to pass straight.
    #[serde(default = "default_side_escape")]
    pub side_escape_threshold: f64,
    /// `FreerSide`: the escape needs the side's presence this much above the other side's (an
    /// obstacle straddling both halves is the centre's business).
    #[serde(default = "default_side_escape_margin")]
    pub side_escape_margin: f64,
    /// Side presences closer than this count as a tie when choosing the side.
    #[serde(default = "default_side_tie")]
    pub side_tie_margin: f64,
    /// `FreerSide`: after an obstacle was last seen on a side, navigation may not steer
    /// towards that side for this distance: it has left the view but may still be beside
    /// the robot (the camera sees +-22 deg).
    #[serde(default = "default_side_memory")]
    pub side_memory_m: f64,
    /// `FreerSide`: a side counts as obstructed (arming the guard) only when its presence is
    /// above `side_guard_threshold` in this many consecutive frames: one noisy frame does not
    /// stop navigation from turning.
    #[serde(default = "default_side_persist")]
    pub side_persist_frames: u32,
    /// `FreerSide`: the longest distance one side's guard may hold navigation off its course
    /// (navigation wants that side, the guard keeps it straight) without a break; then the
    /// guard is dropped until that side reads clear again (0 = no limit). An obstacle beside
    /// the robot is passed within a few metres of driving straight; a guard that holds on far
    /// beyond that is the network's baseline on that half of the view, and it would keep the
    /// robot from ever turning towards its target. Turning then brings whatever is there into
    /// the centre region, which avoidance watches.
    #[serde(default = "default_side_guard_max")]
    pub side_guard_max_m: f64,
    /// Speed scaled by presence: at a centre presence at or below this the robot drives at
    /// full speed; above it the speed falls linearly to `min_speed_fraction` of the commanded
    /// speed at `threshold` (and stays there while the presence is above). Presence, [0,
    /// threshold].
    #[serde(default = "default_slow_from")]
    pub slow_from_presence: f64,
    /// Speed scaled by presence: the fraction of the commanded speed (navigation's or
    /// `speed_mps` while avoiding) left at and above `threshold`, (0, 1]; 1 = off (the thesis).
    #[serde(default = "default_min_speed_fraction")]
    pub min_speed_fraction: f64,
}

fn default_slow_from() -> f64 {
    0.3
}

// Off: the thesis drove at one speed.
fn default_min_speed_fraction() -> f64 {
    1.0
}

fn default_side_persist() -> u32 {
    2
}

fn default_side_guard_max() -> f64 {
    3.0
}

fn default_side_memory() -> f64 {
    1.5
}

// Above the vision presence's baseline of the obstacle-free half (0.1-0.3 on rendered scenes).
fn default_side_guard() -> f64 {
    0.35
}

fn default_side_escape() -> f64 {
    0.5
}

fn default_side_escape_margin() -> f64 {
    0.15
}

fn default_side_tie() -> f64 {
    0.05
}

impl AvoidParams {
    /// The parameters of [`AvoidPolicy::FreerSide`] as `odbot simulate --policy freer_side`
    /// and the daemon's default use them: hysteresis down to 0.35, side guard 0.35, escape 0.5.
    pub fn freer_side() -> Self {
        Self {
            release_threshold: 0.35,
            policy: AvoidPolicy::FreerSide,
            ..Self::default()
        }
    }
}

impl Default for AvoidParams {
    fn default() -> Self {
        Self {
            threshold: 0.55,
            release_threshold: 0.55,
            hold_after_m: 0.0,
            side: Side::Right,
            steer_deg: 30.0,
            speed_mps: 1.0,
            policy: AvoidPolicy::Fixed,
            side_guard_threshold: default_side_guard(),
            side_escape_threshold: default_side_escape(),
            side_escape_margin: default_side_escape_margin(),
            side_tie_margin: default_side_tie(),
            side_memory_m: default_side_memory(),
            side_persist_frames: default_side_persist(),
            side_guard_max_m: default_side_guard_max(),
            slow_from_presence: default_slow_from(),
            min_speed_fraction: default_min_speed_fraction(),
        }
    }
}

impl AvoidParams {
    /// Whether speed scaling by presence is on (`min_speed_fraction` below 1).
    pub fn scales_speed(&self) -> bool {
        self.min_speed_fraction < 1.0
    }

    /// The fraction of the commanded speed to drive at, for the centre presence `presence`:
    /// 1 at or below `slow_from_presence`, falling linearly to `min_speed_fraction` at
    /// `threshold` and above. 1 whenever scaling is off; a non-finite presence (never from
    /// the perception stage) counts as the slowest.
    pub fn speed_fraction(&self, presence: f64) -> f64 {
        if !self.scales_speed() {
            return 1.0;
        }
        let slowest = self.min_speed_fraction.clamp(0.0, 1.0);
        if !presence.is_finite() {
            return slowest;
        }
        let span = self.threshold - self.slow_from_presence;
        if presence <= self.slow_from_presence {
            1.0
        } else if presence >= self.threshold || span <= 0.0 {
            slowest
        } else {
            1.0 - (1.0 - slowest) * (presence - self.slow_from_presence) / span
        }
    }
}

/// Presence of the centre region and, when a side model exists, of the left and right ones.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PresenceReading {
    pub centre: f64,
    pub left: Option<f64>,
    pub right: Option<f64>,
}

/// What avoidance decides this tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AvoidStep {
    /// Nothing to avoid: navigate.
    Clear,
    /// Steer away; `started` is true on the first tick of an episode (a turning point).
    Avoid {
        steer_deg: f64,
        speed_mps: f64,
        side: Side,
        started: bool,
    },
    /// The episode that was running has just ended: navigate again.
    Ended,
}

/// Avoidance state: whether an episode is running and to which side, and (`FreerSide`) the
/// guard of each side.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Avoider {
    active: Option<Side>,
    left: SideGuard,
    right: SideGuard,
    /// The frame of the last reading, to count consecutive frames rather than ticks.
    last_frame: Option<u64>,
}

/// `FreerSide`'s memory of an obstacle seen on one side.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct SideGuard {
    /// Distance still to drive before navigation may steer to this side again: an obstacle
    /// seen there has left the view but may still be beside the robot.
    remaining_m: f64,
    /// Consecutive frames with this side's presence above the guard threshold.
    streak: u32,
    /// Distance driven with the guard holding navigation off this side, without a break.
    held_m: f64,
    /// The guard ran its longest (`side_guard_max_m`); it re-arms after a clear reading.
    spent: bool,
}

impl SideGuard {
    fn armed(&self) -> bool {
        self.remaining_m > 0.0
    }

    /// One tick: `reading` is this side's presence when the frame is new; `holding` whether
    /// navigation wants to steer to this side (so an armed guard is holding it off).
    fn observe(
        &mut self,
        params: &AvoidParams,
        reading: Option<f64>,
        holding: bool,
        driven_m: f64,
    ) {
        self.remaining_m = (self.remaining_m - driven_m).max(0.0);
        if let Some(p) = reading {
            if finite_or_zero(p) > params.side_guard_threshold {
                self.streak = self.streak.saturating_add(1);
            } else {
                self.streak = 0;
                self.spent = false;
            }
            if self.streak >= params.side_persist_frames.max(1) && !self.spent {
                self.remaining_m = params.side_memory_m.max(f64::MIN_POSITIVE);
            }
        }
        if self.armed() && holding {
            self.held_m += driven_m;
            if params.side_guard_max_m > 0.0 && self.held_m > params.side_guard_max_m {
                self.remaining_m = 0.0;
                self.spent = true;
            }
        }
        if !self.armed() || !holding {
            self.held_m = 0.0;
        }
    }
}

impl Avoider {
    pub fn is_active(&self) -> bool {
        self.active.is_some()
    }

    /// Ends any running episode without an event (mode change, e-stop).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// One tick, each call a new frame, without navigation or motion.
    pub fn step(&mut self, params: &AvoidParams, presence: PresenceReading) -> AvoidStep {
        let frame = self.last_frame.map_or(0, |f| f.wrapping_add(1));
        self.step_nav(params, presence, frame, 0.0, 0.0)
    }

    /// [`Avoider::step`] for the reading of `frame`, knowing where navigation wants to steer
    /// (`nav_steer_deg`, positive = right) and how far the robot drove since the last tick:
    /// `FreerSide` breaks side ties towards the navigation side, so the detour is the shorter
    /// one, and remembers for `side_memory_m` on which side it last saw an obstacle.
    pub fn step_nav(
        &mut self,
        params: &AvoidParams,
        presence: PresenceReading,
        frame: u64,
        nav_steer_deg: f64,
        driven_m: f64,
    ) -> AvoidStep {
        if params.policy == AvoidPolicy::FreerSide {
            let new_frame = self.last_frame != Some(frame);
            self.observe_sides(params, presence, new_frame, nav_steer_deg, driven_m);
        }
        self.last_frame = Some(frame);
        // A non-finite presence never starts an episode (and ends one): the perception stage
        // guarantees finite values, this is belt and braces.
        let limit = if self.active.is_some() {
            params.release_threshold.min(params.threshold)
        } else {
            params.threshold
        };
        let above = presence.centre.is_finite() && presence.centre > limit;
        match (self.active, above) {
            (None, false) => AvoidStep::Clear,
            (Some(_), false) => {
                self.active = None;
                AvoidStep::Ended
            }
            (active, true) => {
                let started = active.is_none();
                let side = active.unwrap_or_else(|| choose_side(params, presence, nav_steer_deg));
                self.active = Some(side);
                AvoidStep::Avoid {
                    steer_deg: side.sign() * params.steer_deg.abs(),
                    speed_mps: params.speed_mps,
                    side,
                    started,
                }
            }
        }
    }
}

impl Avoider {
    fn observe_sides(
        &mut self,
        params: &AvoidParams,
        presence: PresenceReading,
        new_frame: bool,
        nav_steer_deg: f64,
        driven_m: f64,
    ) {
        let driven_m = finite_or_zero(driven_m).max(0.0);
        let (l, r) = match (presence.left, presence.right) {
            (Some(l), Some(r)) if new_frame => (Some(l), Some(r)),
            _ => (None, None),
        };
        // During an episode avoidance steers, not navigation: no guard is holding it.
        let navigating = self.active.is_none();
        self.left
            .observe(params, l, navigating && nav_steer_deg < 0.0, driven_m);
        self.right
            .observe(params, r, navigating && nav_steer_deg > 0.0, driven_m);
    }

    /// Navigation's steering after avoidance had its say. `FreerSide` only: away (full
    /// lock) from a side whose presence is above the escape threshold; otherwise never
    /// towards a side where an obstacle was seen (presence above the guard threshold) within
    /// the last `side_memory_m` (straight instead). Other policies return `nav_steer_deg`.
    pub fn shape_nav(
        &self,
        params: &AvoidParams,
        presence: PresenceReading,
        nav_steer_deg: f64,
    ) -> f64 {
        if params.policy != AvoidPolicy::FreerSide {
            return nav_steer_deg;
        }
        if let (Some(l), Some(r)) = (presence.left, presence.right) {
            let (l, r) = (finite_or_zero(l), finite_or_zero(r));
            // Escape first: the more obstructed side wins when both are high.
            if l.max(r) > params.side_escape_threshold && (l - r).abs() > params.side_escape_margin
            {
                let lock = params.steer_deg.abs();
                return if l >= r { lock } else { -lock };
            }
        }
        let mut steer = nav_steer_deg;
        if self.right.armed() && steer > 0.0 {
            steer = 0.0;
        }
        if self.left.armed() && steer < 0.0 {
            steer = 0.0;
        }
        steer
    }
}

fn finite_or_zero(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

fn choose_side(params: &AvoidParams, p: PresenceReading, nav_steer_deg: f64) -> Side {
    if params.policy == AvoidPolicy::FreerSide {
        if let (Some(l), Some(r)) = (p.left, p.right) {
            let (l, r) = (finite_or_zero(l), finite_or_zero(r));
            if (l - r).abs() > params.side_tie_margin {
                return if l > r { Side::Right } else { Side::Left };
            }
        }
        return if nav_steer_deg > 0.0 {
            Side::Right
        } else if nav_steer_deg < 0.0 {
            Side::Left
        } else {
            params.side
        };
    }
    match (params.policy, p.left, p.right) {
        (AvoidPolicy::AwayFromObstructed, Some(l), Some(r)) if l.is_finite() && r.is_finite() => {
            if l > r {
                Side::Right
            } else if r > l {
                Side::Left
            } else {
                params.side
            }
        }
        _ => params.side,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading(c: f64) -> PresenceReading {
        PresenceReading {
            centre: c,
            ..Default::default()
        }
    }

    #[test]
    fn above_threshold_steers_right_until_it_drops() {
        let p = AvoidParams::default();
        let mut a = Avoider::default();
        assert_eq!(
            a.step(&p, reading(0.55)),
            AvoidStep::Clear,
            "not above: equal"
        );
        let s = a.step(&p, reading(0.6));
        assert_eq!(
            s,
            AvoidStep::Avoid {
                steer_deg: 30.0,
                speed_mps: 1.0,
                side: Side::Right,
                started: true
            }
        );
        assert!(matches!(
            a.step(&p, reading(0.7)),
            AvoidStep::Avoid { started: false, .. }
        ));
        assert_eq!(a.step(&p, reading(0.3)), AvoidStep::Ended);
        assert_eq!(a.step(&p, reading(0.3)), AvoidStep::Clear);
    }

    #[test]
    fn threshold_and_side_are_configurable() {
        let p = AvoidParams {
            threshold: 0.8,
            side: Side::Left,
            ..Default::default()
        };
        let mut a = Avoider::default();
        assert_eq!(a.step(&p, reading(0.7)), AvoidStep::Clear);
        assert!(matches!(
            a.step(&p, reading(0.9)),
            AvoidStep::Avoid { steer_deg, side: Side::Left, .. } if steer_deg == -30.0
        ));
    }

    #[test]
    fn away_policy_turns_from_the_obstructed_side_and_keeps_it_for_the_episode() {
        let p = AvoidParams {
            policy: AvoidPolicy::AwayFromObstructed,
            ..Default::default()
        };
        let mut a = Avoider::default();
        let r = PresenceReading {
            centre: 0.9,
            left: Some(0.1),
            right: Some(0.6),
        };
        assert!(matches!(
            a.step(&p, r),
            AvoidStep::Avoid {
                side: Side::Left,
                ..
            }
        ));
        // The obstacle moves into the left region as the robot turns: the side stays.
        let r2 = PresenceReading {
            left: Some(0.8),
            right: Some(0.0),
            ..r
        };
        assert!(matches!(
            a.step(&p, r2),
            AvoidStep::Avoid {
                side: Side::Left,
                ..
            }
        ));
        // Without side readings the configured side is used.
        let mut b = Avoider::default();
        assert!(matches!(
            b.step(&p, reading(0.9)),
            AvoidStep::Avoid {
                side: Side::Right,
                ..
            }
        ));
    }

    #[test]
    fn hysteresis_keeps_turning_until_the_release_threshold() {
        let p = AvoidParams {
            release_threshold: 0.3,
            ..Default::default()
        };
        let mut a = Avoider::default();
        assert_eq!(
            a.step(&p, reading(0.5)),
            AvoidStep::Clear,
            "0.5 does not start"
        );
        assert!(matches!(
            a.step(&p, reading(0.6)),
            AvoidStep::Avoid { started: true, .. }
        ));
        assert!(matches!(
            a.step(&p, reading(0.4)),
            AvoidStep::Avoid { started: false, .. }
        ));
        assert_eq!(a.step(&p, reading(0.3)), AvoidStep::Ended);
    }

    #[test]
    fn speed_fraction_falls_from_slow_from_to_the_threshold_and_is_one_when_off() {
        let off = AvoidParams::default();
        for p in [0.0, 0.3, 0.5, 0.9, f64::NAN] {
            assert_eq!(off.speed_fraction(p), 1.0, "off at {p}");
        }
        let on = AvoidParams {
            slow_from_presence: 0.25,
            min_speed_fraction: 0.4,
            ..AvoidParams::default()
        };
        assert_eq!(on.speed_fraction(0.1), 1.0);
        assert_eq!(on.speed_fraction(0.25), 1.0);
        assert!(
            (on.speed_fraction(0.4) - 0.7).abs() < 1e-12,
            "half way: 1 - 0.6 / 2"
        );
        assert_eq!(on.speed_fraction(0.55), 0.4);
        assert_eq!(on.speed_fraction(0.95), 0.4);
        assert_eq!(on.speed_fraction(f64::INFINITY), 0.4);
        assert_eq!(on.speed_fraction(f64::NAN), 0.4, "unknown = slowest");
        let mut prev = 1.0;
        for i in 0..=100 {
            let f = on.speed_fraction(f64::from(i) / 100.0);
            assert!(f <= prev && (0.4..=1.0).contains(&f), "monotone, bounded");
            prev = f;
        }
        // slow_from at the threshold: a step to the slowest speed above it.
        let step = AvoidParams {
            slow_from_presence: 0.55,
            ..on
        };
        assert_eq!(step.speed_fraction(0.55), 1.0);
        assert_eq!(step.speed_fraction(0.56), 0.4);
    }

    #[test]
    fn nan_presence_never_starts_an_episode() {
        let mut a = Avoider::default();
        assert_eq!(
            a.step(&AvoidParams::default(), reading(f64::NAN)),
            AvoidStep::Clear
        );
    }

    /// One tick on a new frame (the test's frames count from 0 for each avoider).
    fn nav(
        a: &mut Avoider,
        p: &AvoidParams,
        r: PresenceReading,
        nav_steer_deg: f64,
        driven_m: f64,
    ) -> AvoidStep {
        let frame = a.last_frame.map_or(0, |f| f + 1);
        a.step_nav(p, r, frame, nav_steer_deg, driven_m)
    }

    fn sides(c: f64, l: f64, r: f64) -> PresenceReading {
        PresenceReading {
            centre: c,
            left: Some(l),
            right: Some(r),
        }
    }

    #[test]
    fn freer_side_turns_away_from_the_obstructed_half_and_commits_until_the_centre_clears() {
        let p = AvoidParams::freer_side();
        let mut a = Avoider::default();
        // Obstacle right of centre: the right half sees more of it, turn left.
        assert!(matches!(
            nav(&mut a, &p, sides(0.7, 0.2, 0.6), 10.0, 0.1),
            AvoidStep::Avoid { side: Side::Left, steer_deg, started: true, .. } if steer_deg == -30.0
        ));
        // Turning left moves it into the right half: the side stays, and the episode runs
        // on below the start threshold (hysteresis down to 0.35).
        assert!(matches!(
            nav(&mut a, &p, sides(0.4, 0.0, 0.9), 10.0, 0.1),
            AvoidStep::Avoid {
                side: Side::Left,
                started: false,
                ..
            }
        ));
        assert_eq!(
            nav(&mut a, &p, sides(0.3, 0.0, 0.3), 10.0, 0.1),
            AvoidStep::Ended
        );
    }

    #[test]
    fn freer_side_breaks_ties_towards_the_navigation_side() {
        let p = AvoidParams::freer_side();
        for (nav_deg, side) in [(-5.0, Side::Left), (5.0, Side::Right), (0.0, p.side)] {
            let mut a = Avoider::default();
            assert!(
                matches!(
                    nav(&mut a, &p, sides(0.8, 0.30, 0.32), nav_deg, 0.1),
                    AvoidStep::Avoid { side: s, .. } if s == side
                ),
                "nav {nav_deg}"
            );
        }
    }

    #[test]
    fn freer_side_never_steers_back_towards_an_obstacle_it_saw_until_it_drove_past() {
        let p = AvoidParams::freer_side();
        let mut a = Avoider::default();
        // Obstacle in the right half, centre clear: after two frames in a row (one could be
        // noise) navigation wants right and goes straight.
        assert_eq!(
            nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1),
            AvoidStep::Clear
        );
        assert_eq!(
            a.shape_nav(&p, sides(0.1, 0.0, 0.4), 20.0),
            20.0,
            "one frame"
        );
        nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1);
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.4), 20.0), 0.0);
        assert_eq!(
            a.shape_nav(&p, sides(0.1, 0.0, 0.4), -20.0),
            -20.0,
            "away is fine"
        );
        // It leaves the view; the guard holds for side_memory_m (1.5 m) of driving.
        for _ in 0..14 {
            nav(&mut a, &p, sides(0.1, 0.0, 0.0), 20.0, 0.1);
            assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 0.0);
        }
        nav(&mut a, &p, sides(0.1, 0.0, 0.0), 20.0, 0.1);
        nav(&mut a, &p, sides(0.1, 0.0, 0.0), 20.0, 0.1);
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 20.0);
        // Very close at the edge of the view: steer away at full lock.
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.7, 0.0), -20.0), 30.0);
        // The thesis' policy is left alone.
        let fixed = AvoidParams::default();
        assert_eq!(a.shape_nav(&fixed, sides(0.1, 0.9, 0.9), -20.0), -20.0);
    }

    #[test]
    fn freer_side_guard_needs_consecutive_frames_not_ticks() {
        let p = AvoidParams::freer_side();
        let mut a = Avoider::default();
        // One high frame between clear ones, ticked many times: never guarded.
        for (frame, right) in [(0, 0.1), (1, 0.5), (2, 0.1), (3, 0.5), (4, 0.1)] {
            for _ in 0..5 {
                a.step_nav(&p, sides(0.1, 0.0, right), frame, 20.0, 0.02);
                assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 20.0);
            }
        }
        // Two high frames in a row: guarded.
        a.step_nav(&p, sides(0.1, 0.0, 0.5), 5, 20.0, 0.02);
        a.step_nav(&p, sides(0.1, 0.0, 0.5), 6, 20.0, 0.02);
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 0.0);
    }

    #[test]
    fn freer_side_guard_that_never_ends_is_dropped_after_its_longest_run() {
        let p = AvoidParams::freer_side();
        let mut a = Avoider::default();
        // A right half that reads 0.4 all the way (the network's baseline on this view):
        // guarded for side_guard_max_m (3 m), then navigation may turn right.
        let mut driven = 0.0;
        while a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0) == 0.0 || driven < 0.2 {
            nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1);
            driven += 0.1;
            assert!(driven < 5.0, "the guard never ended");
        }
        assert!((3.0..3.4).contains(&driven), "{driven} m");
        // It stays dropped while the side reads the same...
        nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1);
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 20.0);
        // ...and re-arms after a clear reading.
        nav(&mut a, &p, sides(0.1, 0.0, 0.1), 20.0, 0.1);
        nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1);
        nav(&mut a, &p, sides(0.1, 0.0, 0.4), 20.0, 0.1);
        assert_eq!(a.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0), 0.0);
        // Only holding counts: an obstacle passed on the right while navigation wants to go
        // straight or left stays guarded however long it is in view.
        let mut b = Avoider::default();
        for _ in 0..60 {
            nav(&mut b, &p, sides(0.1, 0.0, 0.4), -5.0, 0.1);
        }
        assert_eq!(
            b.shape_nav(&p, sides(0.1, 0.0, 0.0), 20.0),
            0.0,
            "after 6 m"
        );
    }

    #[test]
    fn policies_parse_by_snake_case_name() {
        let p: AvoidPolicy = serde_json::from_str("\"freer_side\"").unwrap();
        assert_eq!(p, AvoidPolicy::FreerSide);
        assert!(p.needs_sides() && !AvoidPolicy::Fixed.needs_sides());
    }
}
