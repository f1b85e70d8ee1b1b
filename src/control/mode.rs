//! The operating modes of the robot and the transitions between them: `auto` (drive the
//! mission, avoiding obstacles), `manual` (remote drive commands), `hold` (stand still, ready)
//! and `estop` (latched emergency stop). Pure: the controller feeds requests in and gets the
//! new mode or a typed refusal out, so every transition is unit-tested here.

use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Auto,
    Manual,
    Hold,
    Estop,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Auto => "auto",
            Mode::Manual => "manual",
            Mode::Hold => "hold",
            Mode::Estop => "estop",
        }
    }

    /// Parses a mode an operator may request (`estop` is not requested this way: it has its
    /// own engage/release command).
    pub fn parse_request(s: &str) -> Option<Mode> {
        match s {
            "auto" => Some(Mode::Auto),
            "manual" => Some(Mode::Manual),
            "hold" => Some(Mode::Hold),
            _ => None,
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Something that asks for a mode change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModeRequest {
    /// Operator asks for auto, manual or hold.
    Set(Mode),
    /// Emergency stop: immediate, latched.
    EstopEngage,
    /// Releases the latch; the robot then stays in hold until told otherwise.
    EstopRelease,
    /// The last waypoint was reached.
    MissionComplete,
}

/// Why a request was refused (reported as `command_rejected`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum ModeError {
    #[error("e-stop is engaged: release it before changing mode")]
    EstopLatched,
    #[error("e-stop is not engaged")]
    NotEngaged,
    #[error("mode {0} cannot be requested; use the e-stop command")]
    NotRequestable(Mode),
    #[error("no mission to complete in mode {0}")]
    NoMission(Mode),
}

/// The mode state machine: applies a request to the current mode.
pub fn transition(current: Mode, request: ModeRequest) -> Result<Mode, ModeError> {
    use Mode::*;
    match (current, request) {
        (_, ModeRequest::EstopEngage) => Ok(Estop),
        (Estop, ModeRequest::EstopRelease) => Ok(Hold),
        (_, ModeRequest::EstopRelease) => Err(ModeError::NotEngaged),
        (Estop, ModeRequest::Set(_)) => Err(ModeError::EstopLatched),
        (_, ModeRequest::Set(Estop)) => Err(ModeError::NotRequestable(Estop)),
        (_, ModeRequest::Set(m)) => Ok(m),
        (Auto, ModeRequest::MissionComplete) => Ok(Hold),
        (m, ModeRequest::MissionComplete) => Err(ModeError::NoMission(m)),
    }
}

#[cfg(test)]
mod tests {
    use super::Mode::*;
    use super::*;

    const ALL: [Mode; 4] = [Auto, Manual, Hold, Estop];

    #[test]
    fn estop_engages_from_every_mode_and_is_idempotent() {
        for m in ALL {
            assert_eq!(transition(m, ModeRequest::EstopEngage), Ok(Estop));
        }
    }

    #[test]
    fn estop_is_latched_against_every_mode_request() {
        for m in [Auto, Manual, Hold] {
            assert_eq!(
                transition(Estop, ModeRequest::Set(m)),
                Err(ModeError::EstopLatched)
            );
        }
    }

    #[test]
    fn release_leads_to_hold_and_only_from_estop() {
        assert_eq!(transition(Estop, ModeRequest::EstopRelease), Ok(Hold));
        for m in [Auto, Manual, Hold] {
            assert_eq!(
                transition(m, ModeRequest::EstopRelease),
                Err(ModeError::NotEngaged)
            );
        }
    }

    #[test]
    fn operator_moves_freely_between_auto_manual_and_hold() {
        for from in [Auto, Manual, Hold] {
            for to in [Auto, Manual, Hold] {
                assert_eq!(transition(from, ModeRequest::Set(to)), Ok(to));
            }
            assert_eq!(
                transition(from, ModeRequest::Set(Estop)),
                Err(ModeError::NotRequestable(Estop))
            );
        }
    }

    #[test]
    fn mission_completion_holds_auto_and_is_refused_elsewhere() {
        assert_eq!(transition(Auto, ModeRequest::MissionComplete), Ok(Hold));
        for m in [Manual, Hold, Estop] {
            assert_eq!(
                transition(m, ModeRequest::MissionComplete),
                Err(ModeError::NoMission(m))
            );
        }
    }

    #[test]
    fn requests_parse_as_operators_send_them() {
        assert_eq!(Mode::parse_request("auto"), Some(Auto));
        assert_eq!(Mode::parse_request("estop"), None);
        assert_eq!(Mode::parse_request("AUTO"), None);
    }
}
