//! The thesis' obstacle avoidance (chapter 9.2): while the obstacle presence is above the
//! threshold (0.55, an obstacle of 0.60 m nearer than 2.73 m), steer to one side; when it
//! drops, navigation resumes. The side is fixed (the thesis turns right "without any
//! particular reason") or, as an option from the thesis' future work, chosen away from the
//! more obstructed side using the left and right regions' presence.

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

/// Avoidance state: whether an episode is running and to which side.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Avoider {
    active: Option<Side>,
}

impl Avoider {
    pub fn is_active(&self) -> bool {
        self.active.is_some()
    }

    /// Ends any running episode without an event (mode change, e-stop).
    pub fn reset(&mut self) {
        self.active = None;
    }

    pub fn step(&mut self, params: &AvoidParams, presence: PresenceReading) -> AvoidStep {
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
                let side = active.unwrap_or_else(|| choose_side(params, presence));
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

fn choose_side(params: &AvoidParams, p: PresenceReading) -> Side {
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
    fn nan_presence_never_starts_an_episode() {
        let mut a = Avoider::default();
        assert_eq!(
            a.step(&AvoidParams::default(), reading(f64::NAN)),
            AvoidStep::Clear
        );
    }
}
