//! Pre-arm checks: what entering `auto` needs, whether an operator asks for it
//! (`cmd/mode auto`, also after an e-stop release) or the config does (`control.start_mode =
//! "auto"`). Pure: the control core passes in what it holds and gets the failed checks back,
//! each with the reason in words, so the refusal event can name them.
//!
//! The checks: a valid GPS fix (fresh within `failsafe.fix_timeout_ms`, and passing the
//! quality and HDOP checks of the daemon's fix policy, applied before a fix is held); camera frames
//! arriving (the newest perceived frame captured within `failsafe.frame_timeout_ms`); the
//! motor link open (and, with `motor.arm_requires_ack`, an `$ODACK` seen since it opened);
//! the MQTT link connected when the policy requires it (MQTT enabled and
//! `mqtt.on_link_loss` not `continue`: a robot that would hold on losing the link must not
//! drive off without one).

use super::{Located, Perceived};

/// What arming needs besides a fix and frames (those are always required).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ArmingPolicy {
    /// The remote (MQTT) link must be connected.
    pub require_remote_link: bool,
    /// The motor controller must have acknowledged a command since its link opened.
    pub require_motor_ack: bool,
}

/// The motor link as the motor task last reported it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MotorLink {
    /// The port is open (the last open or write succeeded).
    pub open: bool,
    /// An `$ODACK` arrived since the port opened (always true for backends without ACKs).
    pub acked: bool,
}

impl MotorLink {
    /// A link that is up: the mock and simulator backends, and replay (no motor in the loop).
    pub const UP: Self = Self {
        open: true,
        acked: true,
    };
}

/// One pre-arm check.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Check {
    GpsFix,
    CameraFrames,
    MotorLink,
    RemoteLink,
}

impl Check {
    /// The name the refusal event uses.
    pub fn name(self) -> &'static str {
        match self {
            Self::GpsFix => "gps_fix",
            Self::CameraFrames => "camera_frames",
            Self::MotorLink => "motor_link",
            Self::RemoteLink => "remote_link",
        }
    }
}

/// A failed check and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failed {
    pub check: Check,
    pub why: String,
}

/// Everything the checks look at, as of one tick.
#[derive(Clone, Copy, Debug)]
pub struct Inputs<'a> {
    pub t_ms: u64,
    pub located: Option<&'a Located>,
    /// The receiver's last reported quality and HDOP, for the reason text.
    pub fix_quality: Option<u8>,
    pub hdop: Option<f64>,
    pub perceived: Option<&'a Perceived>,
    pub fix_timeout_ms: u64,
    pub frame_timeout_ms: u64,
    pub motor: MotorLink,
    /// `None` before the link has reported either way.
    pub remote_up: Option<bool>,
}

/// The checks that fail, in a fixed order (gps, camera, motor, remote); empty = armed.
pub fn failed_checks(policy: &ArmingPolicy, i: &Inputs) -> Vec<Failed> {
    let mut failed = Vec::new();
    let mut fail = |check, why: String| failed.push(Failed { check, why });
    match i.located {
        None => fail(Check::GpsFix, "no position fix yet".into()),
        Some(l) if !l.fix_ok => fail(
            Check::GpsFix,
            format!(
                "no valid fix (quality {}, HDOP {})",
                i.fix_quality.map_or("-".into(), |q| q.to_string()),
                i.hdop.map_or("-".into(), |h| format!("{h}"))
            ),
        ),
        Some(l) if i.t_ms.saturating_sub(l.fix_ms) > i.fix_timeout_ms => fail(
            Check::GpsFix,
            format!(
                "last fix {} ms old (limit {} ms)",
                i.t_ms.saturating_sub(l.fix_ms),
                i.fix_timeout_ms
            ),
        ),
        Some(_) => {}
    }
    match i.perceived {
        None => fail(Check::CameraFrames, "no camera frame yet".into()),
        Some(p) if i.t_ms.saturating_sub(p.captured_ms) > i.frame_timeout_ms => fail(
            Check::CameraFrames,
            format!(
                "last frame {} ms old (limit {} ms)",
                i.t_ms.saturating_sub(p.captured_ms),
                i.frame_timeout_ms
            ),
        ),
        Some(_) => {}
    }
    if !i.motor.open {
        fail(Check::MotorLink, "motor link not open".into());
    } else if policy.require_motor_ack && !i.motor.acked {
        fail(
            Check::MotorLink,
            "no $ODACK from the motor controller since the link opened".into(),
        );
    }
    if policy.require_remote_link && i.remote_up != Some(true) {
        fail(Check::RemoteLink, "MQTT link not connected".into());
    }
    failed
}

/// `gps_fix (no position fix yet), camera_frames (...)`.
pub fn describe(failed: &[Failed]) -> String {
    failed
        .iter()
        .map(|f| format!("{} ({})", f.check.name(), f.why))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::avoid::PresenceReading;
    use crate::control::Enu;

    fn located(fix_ms: u64, fix_ok: bool) -> Located {
        Located {
            position: Enu::new(0.0, 0.0),
            heading_deg: 0.0,
            fix_ms,
            fix_ok,
        }
    }

    fn perceived(captured_ms: u64) -> Perceived {
        Perceived {
            presence: PresenceReading {
                centre: 0.1,
                left: None,
                right: None,
            },
            frame: 1,
            captured_ms,
            latency_ms: 4.0,
        }
    }

    fn names(policy: ArmingPolicy, i: Inputs) -> Vec<&'static str> {
        failed_checks(&policy, &i)
            .iter()
            .map(|f| f.check.name())
            .collect()
    }

    #[test]
    fn each_input_fails_its_own_check() {
        let (loc, per) = (located(3000, true), perceived(3000));
        let ok = Inputs {
            t_ms: 3100,
            located: Some(&loc),
            fix_quality: Some(1),
            hdop: Some(0.8),
            perceived: Some(&per),
            fix_timeout_ms: 2000,
            frame_timeout_ms: 250,
            motor: MotorLink::UP,
            remote_up: Some(true),
        };
        let strict = ArmingPolicy {
            require_remote_link: true,
            require_motor_ack: true,
        };
        assert!(names(strict, ok).is_empty());
        let refused = located(3000, false);
        let old = located(1000, true);
        let cases: [(Inputs, &str); 7] = [
            (
                Inputs {
                    located: None,
                    ..ok
                },
                "gps_fix",
            ),
            (
                Inputs {
                    located: Some(&refused),
                    ..ok
                },
                "gps_fix",
            ),
            (
                Inputs {
                    located: Some(&old),
                    ..ok
                },
                "gps_fix",
            ),
            (
                Inputs {
                    perceived: None,
                    ..ok
                },
                "camera_frames",
            ),
            (
                Inputs {
                    motor: MotorLink::default(),
                    ..ok
                },
                "motor_link",
            ),
            (
                Inputs {
                    motor: MotorLink {
                        open: true,
                        acked: false,
                    },
                    ..ok
                },
                "motor_link",
            ),
            (
                Inputs {
                    remote_up: None,
                    ..ok
                },
                "remote_link",
            ),
        ];
        for (i, want) in cases {
            assert_eq!(names(strict, i), vec![want], "{i:?}");
        }
        // t = 5500: the fix (3000) is 2500 ms old and the frame too: both are named.
        let late = Inputs { t_ms: 5500, ..ok };
        assert_eq!(names(strict, late), vec!["gps_fix", "camera_frames"]);
        let text = describe(&failed_checks(&strict, &late));
        assert!(
            text.contains("last fix 2500 ms old (limit 2000 ms)")
                && text.contains("last frame 2500 ms old (limit 250 ms)"),
            "{text}"
        );
        // The relaxed policy: no ACK and no link needed.
        let relaxed = ArmingPolicy::default();
        let no_ack_no_link = Inputs {
            motor: MotorLink {
                open: true,
                acked: false,
            },
            remote_up: Some(false),
            ..ok
        };
        assert!(names(relaxed, no_ack_no_link).is_empty());
    }
}
