//! The controller: one pure state machine, stepped at a fixed rate by its caller with the time,
//! the latest perception result, the latest position and the remote commands that arrived,
//! returning the motor command and the events of the tick. Modes (auto, manual, hold, estop),
//! avoidance, waypoint navigation, manual-command expiry and every failsafe are branches here,
//! so all of them are tested without threads, clocks or I/O.

use super::avoid::{AvoidParams, AvoidStep, Avoider, PresenceReading};
use super::geo::Enu;
use super::mode::{transition, Mode, ModeRequest};
use super::navigate::{NavParams, NavStep, Navigator};
use serde::{Deserialize, Serialize};

/// What the motors are told: speed (negative = reverse) and front-wheel angle (positive =
/// right).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct MotorCommand {
    pub speed_mps: f64,
    pub steer_deg: f64,
}

impl MotorCommand {
    pub const STOP: MotorCommand = MotorCommand {
        speed_mps: 0.0,
        steer_deg: 0.0,
    };
}

/// Hard limits every command is clamped to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub max_speed_mps: f64,
    pub max_reverse_mps: f64,
    pub max_steer_deg: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_speed_mps: 2.0,
            max_reverse_mps: 0.5,
            max_steer_deg: 30.0,
        }
    }
}

impl Limits {
    pub fn clamp(&self, c: MotorCommand) -> MotorCommand {
        let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
        MotorCommand {
            speed_mps: finite(c.speed_mps).clamp(-self.max_reverse_mps, self.max_speed_mps),
            steer_deg: finite(c.steer_deg).clamp(-self.max_steer_deg, self.max_steer_deg),
        }
    }
}

/// When the controller stops the robot because an input went stale or late.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailsafeParams {
    /// No camera frame for this long: stop (auto mode).
    pub frame_timeout_ms: u64,
    /// A perception result that took longer than this from capture: stop and report.
    pub perception_deadline_ms: f64,
    /// Position fix older than this (or lost): hold position, zero speed (auto mode).
    pub fix_timeout_ms: u64,
}

impl Default for FailsafeParams {
    fn default() -> Self {
        Self {
            frame_timeout_ms: 250,
            perception_deadline_ms: 100.0,
            fix_timeout_ms: 2000,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlParams {
    pub nav: NavParams,
    pub avoid: AvoidParams,
    pub limits: Limits,
    pub failsafe: FailsafeParams,
    /// Lifetime of a manual drive command that does not say its own.
    pub manual_ttl_ms: u64,
    /// Manual mode without an operator heartbeat (`cmd/heartbeat`) for this long: hold.
    #[serde(default = "default_heartbeat_timeout_ms")]
    pub heartbeat_timeout_ms: u64,
}

/// The longest a manual drive command lives, whatever it or the configuration asks: a
/// command that outlives its operator's attention by more is not a remote control.
pub const MAX_MANUAL_TTL_MS: u64 = 1_000;

/// interfaces.md: 1.5 s without a heartbeat in manual mode holds the robot.
pub const DEFAULT_HEARTBEAT_TIMEOUT_MS: u64 = 1_500;

fn default_heartbeat_timeout_ms() -> u64 {
    DEFAULT_HEARTBEAT_TIMEOUT_MS
}

impl Default for ControlParams {
    fn default() -> Self {
        Self {
            nav: NavParams::default(),
            avoid: AvoidParams::default(),
            limits: Limits::default(),
            failsafe: FailsafeParams::default(),
            manual_ttl_ms: 500,
            heartbeat_timeout_ms: DEFAULT_HEARTBEAT_TIMEOUT_MS,
        }
    }
}

/// The latest perception result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Perceived {
    pub presence: PresenceReading,
    pub frame: u64,
    /// When the frame was captured.
    pub captured_ms: u64,
    /// Capture to presence.
    pub latency_ms: f64,
}

/// The latest position estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Located {
    pub position: Enu,
    pub heading_deg: f64,
    /// When the fix behind this estimate was taken.
    pub fix_ms: u64,
    /// False when the receiver reports no fix (quality 0, status V) or the fix was refused.
    pub fix_ok: bool,
}

/// A command from the operator (MQTT) or the mission.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    SetMode(Mode),
    EstopEngage,
    EstopRelease,
    Drive {
        speed_mps: f64,
        steer_deg: f64,
        ttl_ms: Option<u64>,
        /// The operator's sequence number: a drive older than the last accepted one (in this
        /// manual session) is refused, so a late or replayed message cannot override a newer
        /// one.
        seq: Option<u64>,
    },
    Waypoints(Vec<Enu>),
    /// The operator's station is alive (`cmd/heartbeat`); required in manual mode.
    Heartbeat,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    AvoidanceStart,
    AvoidanceEnd,
    WaypointReached,
    MissionComplete,
    Failsafe,
    Fault,
    CommandRejected,
    ModeChanged,
    /// `start_mode = "auto"` waits in hold: the pre-arm checks still fail.
    ArmingRefused,
}

impl EventKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::AvoidanceStart => "avoidance_start",
            Self::AvoidanceEnd => "avoidance_end",
            Self::WaypointReached => "waypoint_reached",
            Self::MissionComplete => "mission_complete",
            Self::Failsafe => "failsafe",
            Self::Fault => "fault",
            Self::CommandRejected => "command_rejected",
            Self::ModeChanged => "mode_changed",
            Self::ArmingRefused => "arming_refused",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Event {
    pub t_ms: u64,
    pub kind: EventKind,
    pub detail: String,
}

/// Why the controller is holding the robot still although the mode would drive it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    FrameStale,
    PerceptionLate,
    FixStale,
    ManualExpired,
}

impl StopReason {
    fn describe(self) -> &'static str {
        match self {
            Self::FrameStale => "no camera frame within the frame timeout",
            Self::PerceptionLate => "perception result later than its deadline",
            Self::FixStale => "position fix lost or too old: holding position",
            Self::ManualExpired => "manual drive command expired",
        }
    }
}

/// Inputs of one tick.
#[derive(Clone, Copy, Debug)]
pub struct TickInput<'a> {
    pub t_ms: u64,
    pub perceived: Option<&'a Perceived>,
    pub located: Option<&'a Located>,
    pub commands: &'a [Command],
}

/// The state after a tick, for telemetry and the decision trace.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Snapshot {
    pub mode: Mode,
    pub avoiding: bool,
    pub waypoint_index: Option<usize>,
    pub waypoint_distance_m: Option<f64>,
    pub stop_reason: Option<StopReason>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TickOutput {
    pub command: MotorCommand,
    pub events: Vec<Event>,
    pub snapshot: Snapshot,
}

/// The controller state.
#[derive(Clone, Debug)]
pub struct Controller {
    params: ControlParams,
    mode: Mode,
    navigator: Navigator,
    avoider: Avoider,
    manual: Option<(MotorCommand, u64)>,
    /// The newest `seq` of an accepted drive command in this manual session.
    last_drive_seq: Option<u64>,
    /// When manual mode was entered, and the last operator heartbeat: manual mode holds
    /// `heartbeat_timeout_ms` after the later of the two.
    manual_since_ms: Option<u64>,
    heartbeat_ms: Option<u64>,
    stop_reason: Option<StopReason>,
    /// Distance still to drive straight after an avoidance episode (`hold_after_m`).
    hold_remaining_m: f64,
    /// Time and speed of the previous auto tick, to integrate the distance driven.
    last_auto: Option<(u64, f64)>,
    /// Time of the first tick: an input that has never arrived is not overdue (and not
    /// reported as a failsafe) before this plus its timeout.
    started_ms: Option<u64>,
    /// Whether the current stop reason was reported with a `failsafe` event (a start-up
    /// wait is not, and so its end is not reported as a recovery either).
    stop_reported: bool,
}

impl Controller {
    /// A controller in `mode` with a mission.
    pub fn new(params: ControlParams, mode: Mode, waypoints: Vec<Enu>) -> Self {
        Self {
            params,
            mode,
            navigator: Navigator::new(waypoints),
            avoider: Avoider::default(),
            manual: None,
            last_drive_seq: None,
            manual_since_ms: None,
            heartbeat_ms: None,
            stop_reason: None,
            hold_remaining_m: 0.0,
            last_auto: None,
            started_ms: None,
            stop_reported: false,
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn params(&self) -> &ControlParams {
        &self.params
    }

    pub fn navigator(&self) -> &Navigator {
        &self.navigator
    }

    fn request(&mut self, t_ms: u64, req: ModeRequest, events: &mut Vec<Event>) {
        match transition(self.mode, req) {
            Ok(m) => {
                if m != self.mode {
                    events.push(Event {
                        t_ms,
                        kind: EventKind::ModeChanged,
                        detail: format!("{} -> {}", self.mode, m),
                    });
                    self.mode = m;
                    self.avoider.reset();
                    self.manual = None;
                    // A new manual session: its sequence numbers and heartbeat wait start
                    // afresh.
                    self.last_drive_seq = None;
                    self.manual_since_ms = (m == Mode::Manual).then_some(t_ms);
                }
            }
            Err(e) => events.push(Event {
                t_ms,
                kind: EventKind::CommandRejected,
                detail: e.to_string(),
            }),
        }
    }

    fn apply(&mut self, t_ms: u64, cmd: &Command, events: &mut Vec<Event>) {
        match cmd {
            Command::SetMode(m) => self.request(t_ms, ModeRequest::Set(*m), events),
            Command::EstopEngage => self.request(t_ms, ModeRequest::EstopEngage, events),
            Command::EstopRelease => self.request(t_ms, ModeRequest::EstopRelease, events),
            Command::Drive {
                speed_mps,
                steer_deg,
                ttl_ms,
                seq,
            } => {
                if self.mode != Mode::Manual {
                    events.push(Event {
                        t_ms,
                        kind: EventKind::CommandRejected,
                        detail: format!(
                            "drive command in mode {}: only accepted in manual",
                            self.mode
                        ),
                    });
                    return;
                }
                if let (Some(s), Some(last)) = (seq, self.last_drive_seq) {
                    if *s < last {
                        events.push(Event {
                            t_ms,
                            kind: EventKind::CommandRejected,
                            detail: format!(
                                "drive seq {s} is older than the last accepted seq {last}"
                            ),
                        });
                        return;
                    }
                }
                if seq.is_some() {
                    self.last_drive_seq = *seq;
                }
                let ttl = ttl_ms
                    .unwrap_or(self.params.manual_ttl_ms)
                    .min(MAX_MANUAL_TTL_MS);
                let c = self.params.limits.clamp(MotorCommand {
                    speed_mps: *speed_mps,
                    steer_deg: *steer_deg,
                });
                self.manual = Some((c, t_ms.saturating_add(ttl)));
            }
            Command::Waypoints(w) => {
                self.navigator.replace(w.clone());
                self.avoider.reset();
            }
            Command::Heartbeat => self.heartbeat_ms = Some(t_ms),
        }
    }

    /// Manual mode needs an operator who is still there: without a heartbeat for
    /// `heartbeat_timeout_ms` (counted from entering manual mode at the earliest), hold.
    fn check_heartbeat(&mut self, t_ms: u64, events: &mut Vec<Event>) {
        if self.mode != Mode::Manual {
            return;
        }
        let since = *self.manual_since_ms.get_or_insert(t_ms);
        let last = self.heartbeat_ms.map_or(since, |h| h.max(since));
        let silent_ms = t_ms.saturating_sub(last);
        if silent_ms >= self.params.heartbeat_timeout_ms {
            events.push(Event {
                t_ms,
                kind: EventKind::Failsafe,
                detail: format!(
                    "no operator heartbeat (cmd/heartbeat) for {silent_ms} ms in manual mode: holding"
                ),
            });
            self.request(t_ms, ModeRequest::Set(Mode::Hold), events);
        }
    }

    /// Which failsafe, if any, stops an autonomous robot this tick.
    fn auto_stop_reason(&self, input: &TickInput) -> Option<StopReason> {
        let f = &self.params.failsafe;
        match input.perceived {
            None => return Some(StopReason::FrameStale),
            Some(p) if input.t_ms.saturating_sub(p.captured_ms) > f.frame_timeout_ms => {
                return Some(StopReason::FrameStale)
            }
            Some(p) if p.latency_ms > f.perception_deadline_ms => {
                return Some(StopReason::PerceptionLate)
            }
            _ => {}
        }
        match input.located {
            Some(l) if l.fix_ok && input.t_ms.saturating_sub(l.fix_ms) <= f.fix_timeout_ms => None,
            _ => Some(StopReason::FixStale),
        }
    }

    /// Whether `reason` only means an input has not arrived yet although it is not due:
    /// the first frame before start + `frame_timeout_ms`, the first fix before start +
    /// `fix_timeout_ms`. The robot still stands, but that is no failsafe to report.
    fn not_yet_due(&self, input: &TickInput, reason: Option<StopReason>) -> bool {
        let Some(start) = self.started_ms else {
            return false;
        };
        let f = &self.params.failsafe;
        let waited_ms = input.t_ms.saturating_sub(start);
        match reason {
            Some(StopReason::FrameStale) => {
                input.perceived.is_none() && waited_ms < f.frame_timeout_ms
            }
            Some(StopReason::FixStale) => input.located.is_none() && waited_ms < f.fix_timeout_ms,
            _ => false,
        }
    }

    fn set_stop_reason(
        &mut self,
        t_ms: u64,
        reason: Option<StopReason>,
        quiet: bool,
        events: &mut Vec<Event>,
    ) {
        // A manual command simply running out is not a fault the operator must be told about
        // as a failsafe (nor is an input that is not due yet); both are still visible in the
        // snapshot.
        let report = !quiet && reason != Some(StopReason::ManualExpired);
        let changed = reason != self.stop_reason;
        let detail = match (self.stop_reason, reason) {
            // A new reason, or a start-up wait for an input that has now become overdue.
            (_, Some(r)) if report && (changed || !self.stop_reported) => {
                Some(format!("{}: stopping", r.describe()))
            }
            // Only a stop that was reported has a recovery to report.
            (Some(r), None) if self.stop_reported => {
                Some(format!("recovered from: {}", r.describe()))
            }
            _ => None,
        };
        if let Some(detail) = detail {
            events.push(Event {
                t_ms,
                kind: EventKind::Failsafe,
                detail,
            });
        }
        self.stop_reported = (report && reason.is_some()) || (!changed && self.stop_reported);
        self.stop_reason = reason;
    }

    /// One control tick.
    pub fn step(&mut self, input: TickInput) -> TickOutput {
        let t_ms = input.t_ms;
        self.started_ms.get_or_insert(t_ms);
        let mut events = Vec::new();
        for c in input.commands {
            self.apply(t_ms, c, &mut events);
        }
        self.check_heartbeat(t_ms, &mut events);
        let mut waypoint_distance_m = None;
        let command = match self.mode {
            Mode::Estop | Mode::Hold => {
                self.set_stop_reason(t_ms, None, false, &mut events);
                MotorCommand::STOP
            }
            Mode::Manual => match self.manual {
                Some((c, expires)) if t_ms < expires => {
                    self.set_stop_reason(t_ms, None, false, &mut events);
                    c
                }
                _ => {
                    self.manual = None;
                    self.set_stop_reason(t_ms, Some(StopReason::ManualExpired), false, &mut events);
                    MotorCommand::STOP
                }
            },
            Mode::Auto => {
                let reason = self.auto_stop_reason(&input);
                let quiet = self.not_yet_due(&input, reason);
                self.set_stop_reason(t_ms, reason, quiet, &mut events);
                match (reason, input.located, input.perceived) {
                    (None, Some(loc), Some(per)) => {
                        self.drive_auto(t_ms, loc, per, &mut events, &mut waypoint_distance_m)
                    }
                    _ => MotorCommand::STOP,
                }
            }
        };
        let snapshot = Snapshot {
            mode: self.mode,
            avoiding: self.avoider.is_active(),
            waypoint_index: (!self.navigator.waypoints().is_empty())
                .then(|| self.navigator.index()),
            waypoint_distance_m,
            stop_reason: self.stop_reason,
        };
        TickOutput {
            command: self.params.limits.clamp(command),
            events,
            snapshot,
        }
    }

    fn drive_auto(
        &mut self,
        t_ms: u64,
        loc: &Located,
        per: &Perceived,
        events: &mut Vec<Event>,
        waypoint_distance_m: &mut Option<f64>,
    ) -> MotorCommand {
        let nav = self
            .navigator
            .step(&self.params.nav, loc.position, loc.heading_deg);
        let mut driven_m = 0.0;
        if let Some((t0, v)) = self.last_auto {
            driven_m = v.abs() * t_ms.saturating_sub(t0) as f64 / 1000.0;
            self.hold_remaining_m = (self.hold_remaining_m - driven_m).max(0.0);
        }
        let arrived = match nav {
            NavStep::Drive { arrived, .. } | NavStep::Complete { arrived } => arrived,
            NavStep::Idle => None,
        };
        if let Some(i) = arrived {
            events.push(Event {
                t_ms,
                kind: EventKind::WaypointReached,
                detail: format!("waypoint {i} reached"),
            });
        }
        let nav_command = match nav {
            NavStep::Drive { command, .. } => {
                *waypoint_distance_m = Some(command.distance_m);
                command
            }
            NavStep::Complete { .. } => {
                events.push(Event {
                    t_ms,
                    kind: EventKind::MissionComplete,
                    detail: format!("all {} waypoints reached", self.navigator.waypoints().len()),
                });
                self.request(t_ms, ModeRequest::MissionComplete, events);
                return MotorCommand::STOP;
            }
            NavStep::Idle => return MotorCommand::STOP,
        };
        let mut command = match self.avoider.step_nav(
            &self.params.avoid,
            per.presence,
            per.frame,
            nav_command.steer_deg,
            driven_m,
        ) {
            AvoidStep::Avoid {
                steer_deg,
                speed_mps,
                side,
                started,
            } => {
                if started {
                    events.push(Event {
                        t_ms,
                        kind: EventKind::AvoidanceStart,
                        detail: format!(
                            "presence {:.2} above {:.2} (frame {}): steering {side:?}",
                            per.presence.centre, self.params.avoid.threshold, per.frame
                        ),
                    });
                }
                MotorCommand {
                    speed_mps,
                    steer_deg,
                }
            }
            step => {
                if step == AvoidStep::Ended {
                    events.push(Event {
                        t_ms,
                        kind: EventKind::AvoidanceEnd,
                        detail: format!("presence {:.2}: resuming navigation", per.presence.centre),
                    });
                    self.hold_remaining_m = self.params.avoid.hold_after_m;
                }
                let steer_deg = if self.hold_remaining_m > 0.0 {
                    0.0
                } else {
                    nav_command.steer_deg
                };
                MotorCommand {
                    speed_mps: nav_command.speed_mps,
                    // The side-aware policy keeps navigation from steering into an obstacle
                    // still in view at a side (a no-op for the thesis' policies).
                    steer_deg: self
                        .avoider
                        .shape_nav(&self.params.avoid, per.presence, steer_deg),
                }
            }
        };
        // Speed scaled by presence (off = 1): slower the nearer the centre presence is to the
        // threshold, while navigating and while avoiding alike.
        command.speed_mps *= self.params.avoid.speed_fraction(per.presence.centre);
        self.last_auto = Some((t_ms, command.speed_mps));
        command
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn perceived(t_ms: u64, presence: f64) -> Perceived {
        Perceived {
            presence: PresenceReading {
                centre: presence,
                ..Default::default()
            },
            frame: t_ms / 100,
            captured_ms: t_ms,
            latency_ms: 5.0,
        }
    }

    fn located(t_ms: u64, x: f64, y: f64) -> Located {
        Located {
            position: Enu::new(x, y),
            heading_deg: 0.0,
            fix_ms: t_ms,
            fix_ok: true,
        }
    }

    fn auto() -> Controller {
        Controller::new(
            ControlParams::default(),
            Mode::Auto,
            vec![Enu::new(0.0, 10.0)],
        )
    }

    fn tick(c: &mut Controller, t: u64, presence: f64, cmds: &[Command]) -> TickOutput {
        let p = perceived(t, presence);
        let l = located(t, 0.0, 0.0);
        c.step(TickInput {
            t_ms: t,
            perceived: Some(&p),
            located: Some(&l),
            commands: cmds,
        })
    }

    fn kinds(o: &TickOutput) -> Vec<EventKind> {
        o.events.iter().map(|e| e.kind).collect()
    }

    #[test]
    fn auto_drives_to_the_waypoint_and_avoids_above_threshold() {
        let mut c = auto();
        let o = tick(&mut c, 0, 0.1, &[]);
        assert_eq!(o.command.speed_mps, 1.0);
        assert_eq!(o.command.steer_deg, 0.0);
        assert_eq!(o.snapshot.waypoint_distance_m, Some(10.0));
        let o = tick(&mut c, 100, 0.6, &[]);
        assert_eq!(o.command.steer_deg, 30.0);
        assert!(o.snapshot.avoiding);
        assert_eq!(kinds(&o), vec![EventKind::AvoidanceStart]);
        let o = tick(&mut c, 200, 0.2, &[]);
        assert_eq!(o.command.steer_deg, 0.0);
        assert_eq!(kinds(&o), vec![EventKind::AvoidanceEnd]);
    }

    /// Auto controller with speed scaling from presence 0.3 down to half speed at 0.55.
    fn slowing() -> Controller {
        let mut params = ControlParams::default();
        params.avoid.slow_from_presence = 0.3;
        params.avoid.min_speed_fraction = 0.5;
        Controller::new(params, Mode::Auto, vec![Enu::new(0.0, 10.0)])
    }

    #[test]
    fn with_speed_scaling_the_robot_drives_slower_as_presence_rises() {
        let mut c = slowing();
        let far = tick(&mut c, 0, 0.2, &[]).command.speed_mps;
        let near = tick(&mut c, 100, 0.5, &[]).command.speed_mps;
        assert_eq!(far, 1.0, "full speed below slow_from_presence");
        assert!(near < far, "{near} at 0.5 vs {far} at 0.2");
        // Linear: 0.5 is 80 % of the way from 0.3 to 0.55, so 1 - 0.8 * 0.5 = 0.6 of 1 m/s.
        assert!((near - 0.6).abs() < 1e-9, "{near}");
        // Avoiding (presence above the threshold): the slowest fraction of the avoid speed.
        let o = tick(&mut c, 200, 0.8, &[]);
        assert!(o.snapshot.avoiding);
        assert_eq!(o.command.speed_mps, 0.5);
        assert_eq!(o.command.steer_deg, 30.0, "steering is not scaled");
        // Clear again: back to full speed.
        assert_eq!(tick(&mut c, 300, 0.1, &[]).command.speed_mps, 1.0);
    }

    #[test]
    fn with_the_options_off_speed_and_avoidance_are_the_thesis_rule() {
        // The defaults (the thesis): one speed whatever the presence, and an episode ends as
        // soon as the presence is back at the threshold.
        let mut c = auto();
        for (t, p) in [(0, 0.2), (100, 0.5), (200, 0.54)] {
            let o = tick(&mut c, t, p, &[]);
            assert_eq!(
                o.command,
                MotorCommand {
                    speed_mps: 1.0,
                    steer_deg: 0.0
                },
                "{p}"
            );
        }
        let o = tick(&mut c, 300, 0.6, &[]);
        assert_eq!(
            o.command,
            MotorCommand {
                speed_mps: 1.0,
                steer_deg: 30.0
            }
        );
        let o = tick(&mut c, 400, 0.5, &[]);
        assert!(!o.snapshot.avoiding, "no hysteresis: 0.5 ends the episode");
        assert_eq!(kinds(&o), vec![EventKind::AvoidanceEnd]);
        assert_eq!(o.command.speed_mps, 1.0);
        // A scaling start point with min_speed_fraction 1 is still off.
        let mut params = ControlParams::default();
        params.avoid.slow_from_presence = 0.0;
        let mut c = Controller::new(params, Mode::Auto, vec![Enu::new(0.0, 10.0)]);
        assert_eq!(tick(&mut c, 0, 0.5, &[]).command.speed_mps, 1.0);
    }

    #[test]
    fn with_hysteresis_a_presence_dipping_below_the_threshold_keeps_avoiding() {
        let mut params = ControlParams::default();
        params.avoid.release_threshold = 0.35;
        let mut c = Controller::new(params, Mode::Auto, vec![Enu::new(0.0, 10.0)]);
        assert!(
            !tick(&mut c, 0, 0.5, &[]).snapshot.avoiding,
            "0.5 does not start"
        );
        let o = tick(&mut c, 100, 0.6, &[]);
        assert_eq!(kinds(&o), vec![EventKind::AvoidanceStart]);
        for (t, p) in [(200, 0.5), (300, 0.4), (400, 0.36)] {
            let o = tick(&mut c, t, p, &[]);
            assert!(
                o.snapshot.avoiding && o.command.steer_deg == 30.0,
                "{p}: {o:?}"
            );
            assert_eq!(kinds(&o), vec![], "one episode");
        }
        let o = tick(&mut c, 500, 0.35, &[]);
        assert_eq!(kinds(&o), vec![EventKind::AvoidanceEnd]);
        assert_eq!(o.command.steer_deg, 0.0);
    }

    #[test]
    fn after_avoiding_the_robot_holds_its_heading_for_the_configured_distance() {
        let mut params = ControlParams::default();
        params.avoid.hold_after_m = 0.25;
        let mut c = Controller::new(params, Mode::Auto, vec![Enu::new(-10.0, 10.0)]);
        assert!(
            tick(&mut c, 0, 0.1, &[]).command.steer_deg < 0.0,
            "navigates left"
        );
        assert_eq!(tick(&mut c, 100, 0.9, &[]).command.steer_deg, 30.0);
        // Ended: straight for 0.25 m at 1 m/s, i.e. this tick and the next two.
        assert_eq!(tick(&mut c, 200, 0.1, &[]).command.steer_deg, 0.0);
        assert_eq!(tick(&mut c, 300, 0.1, &[]).command.steer_deg, 0.0);
        assert_eq!(tick(&mut c, 400, 0.1, &[]).command.steer_deg, 0.0);
        let o = tick(&mut c, 500, 0.1, &[]);
        assert!(o.command.steer_deg < 0.0, "navigation again: {o:?}");
    }

    #[test]
    fn mission_complete_switches_to_hold() {
        let mut c = Controller::new(
            ControlParams::default(),
            Mode::Auto,
            vec![Enu::new(0.0, 0.1)],
        );
        let o = tick(&mut c, 0, 0.0, &[]);
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(
            kinds(&o),
            vec![
                EventKind::WaypointReached,
                EventKind::MissionComplete,
                EventKind::ModeChanged
            ]
        );
        assert_eq!(c.mode(), Mode::Hold);
    }

    #[test]
    fn stale_frame_stops_and_recovery_resumes() {
        let mut c = auto();
        let p = perceived(0, 0.0);
        let l = located(300, 0.0, 0.0);
        let o = c.step(TickInput {
            t_ms: 300,
            perceived: Some(&p),
            located: Some(&l),
            commands: &[],
        });
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::FrameStale));
        assert_eq!(kinds(&o), vec![EventKind::Failsafe]);
        let o = tick(&mut c, 400, 0.0, &[]);
        assert_eq!(o.command.speed_mps, 1.0);
        assert_eq!(kinds(&o), vec![EventKind::Failsafe], "recovery is reported");
        assert_eq!(o.snapshot.stop_reason, None);
    }

    #[test]
    fn inputs_not_yet_due_at_start_stop_without_a_failsafe_event() {
        let mut c = auto();
        let none = |c: &mut Controller, t_ms: u64, p: Option<&Perceived>, l: Option<&Located>| {
            c.step(TickInput {
                t_ms,
                perceived: p,
                located: l,
                commands: &[],
            })
        };
        // Start at 1000 ms: no frame until 1250 is not overdue, nor a fix until 3000.
        let o = none(&mut c, 1000, None, None);
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::FrameStale));
        assert_eq!(
            kinds(&o),
            vec![],
            "no failsafe before the first frame is due"
        );
        assert_eq!(kinds(&none(&mut c, 1249, None, None)), vec![]);
        let p = perceived(1200, 0.0);
        let o = none(&mut c, 1210, Some(&p), None);
        assert_eq!(o.command, MotorCommand::STOP, "no fix yet");
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::FixStale));
        assert_eq!(kinds(&o), vec![], "neither before the first fix is due");
        let l = located(1300, 0.0, 0.0);
        let p = perceived(1300, 0.0);
        let o = none(&mut c, 1300, Some(&p), Some(&l));
        assert_eq!(o.command.speed_mps, 1.0);
        assert_eq!(kinds(&o), vec![], "no recovery from an unreported wait");
    }

    #[test]
    fn a_first_frame_that_is_overdue_is_a_failsafe() {
        let mut c = auto();
        let step = |c: &mut Controller, t_ms: u64| {
            c.step(TickInput {
                t_ms,
                perceived: None,
                located: None,
                commands: &[],
            })
        };
        assert_eq!(kinds(&step(&mut c, 1000)), vec![]);
        let o = step(&mut c, 1250);
        assert_eq!(kinds(&o), vec![EventKind::Failsafe]);
        assert!(o.events[0].detail.contains("camera frame"), "{o:?}");
        assert_eq!(kinds(&step(&mut c, 1300)), vec![], "reported once");
        let p = perceived(1350, 0.0);
        let l = located(1350, 0.0, 0.0);
        let o = c.step(TickInput {
            t_ms: 1350,
            perceived: Some(&p),
            located: Some(&l),
            commands: &[],
        });
        assert_eq!(kinds(&o), vec![EventKind::Failsafe], "recovery is reported");
        assert!(o.events[0].detail.starts_with("recovered"), "{o:?}");
    }

    #[test]
    fn late_perception_stops() {
        let mut c = auto();
        let mut p = perceived(0, 0.0);
        p.latency_ms = 150.0;
        let l = located(0, 0.0, 0.0);
        let o = c.step(TickInput {
            t_ms: 0,
            perceived: Some(&p),
            located: Some(&l),
            commands: &[],
        });
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::PerceptionLate));
    }

    #[test]
    fn lost_or_old_fix_holds_position() {
        let mut c = auto();
        let p = perceived(5000, 0.0);
        for l in [
            Located {
                fix_ok: false,
                ..located(5000, 0.0, 0.0)
            },
            located(2000, 0.0, 0.0),
        ] {
            let o = c.step(TickInput {
                t_ms: 5000,
                perceived: Some(&p),
                located: Some(&l),
                commands: &[],
            });
            assert_eq!(o.command, MotorCommand::STOP);
            assert_eq!(o.snapshot.stop_reason, Some(StopReason::FixStale));
        }
        let o = c.step(TickInput {
            t_ms: 5000,
            perceived: Some(&p),
            located: None,
            commands: &[],
        });
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::FixStale));
    }

    #[test]
    fn manual_commands_are_clamped_and_expire() {
        let mut c = auto();
        let o = tick(
            &mut c,
            0,
            0.0,
            &[Command::Drive {
                speed_mps: 1.0,
                steer_deg: 0.0,
                ttl_ms: None,
                seq: None,
            }],
        );
        assert_eq!(
            kinds(&o),
            vec![EventKind::CommandRejected],
            "drive only in manual"
        );
        assert_eq!(o.command.speed_mps, 1.0, "auto mission unaffected");
        let o = tick(
            &mut c,
            100,
            0.0,
            &[
                Command::SetMode(Mode::Manual),
                Command::Drive {
                    speed_mps: 9.0,
                    steer_deg: -90.0,
                    ttl_ms: None,
                    seq: None,
                },
            ],
        );
        assert_eq!(
            o.command,
            MotorCommand {
                speed_mps: 2.0,
                steer_deg: -30.0
            }
        );
        let o = tick(&mut c, 599, 0.0, &[]);
        assert_eq!(o.command.speed_mps, 2.0, "still inside the 500 ms ttl");
        let o = tick(&mut c, 600, 0.0, &[]);
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(o.snapshot.stop_reason, Some(StopReason::ManualExpired));
        let o = tick(
            &mut c,
            700,
            0.0,
            &[Command::Drive {
                speed_mps: -5.0,
                steer_deg: 5.0,
                ttl_ms: Some(50),
                seq: None,
            }],
        );
        assert_eq!(
            o.command,
            MotorCommand {
                speed_mps: -0.5,
                steer_deg: 5.0
            }
        );
        assert_eq!(tick(&mut c, 750, 0.0, &[]).command, MotorCommand::STOP);
    }

    fn drive_cmd(speed_mps: f64, ttl_ms: Option<u64>, seq: Option<u64>) -> Command {
        Command::Drive {
            speed_mps,
            steer_deg: 0.0,
            ttl_ms,
            seq,
        }
    }

    #[test]
    fn a_manual_command_lives_at_most_one_second() {
        let mut c = Controller::new(ControlParams::default(), Mode::Manual, vec![]);
        let o = tick(
            &mut c,
            0,
            0.0,
            &[Command::Heartbeat, drive_cmd(0.5, Some(5_000), None)],
        );
        assert_eq!(o.command.speed_mps, 0.5);
        assert_eq!(tick(&mut c, 999, 0.0, &[]).command.speed_mps, 0.5);
        assert_eq!(tick(&mut c, 1000, 0.0, &[]).command, MotorCommand::STOP);
        // Also when the configured default asks for more.
        let params = ControlParams {
            manual_ttl_ms: 60_000,
            ..ControlParams::default()
        };
        let mut c = Controller::new(params, Mode::Manual, vec![]);
        tick(&mut c, 0, 0.0, &[drive_cmd(0.5, None, None)]);
        assert_eq!(tick(&mut c, 1000, 0.0, &[]).command, MotorCommand::STOP);
    }

    #[test]
    fn manual_mode_holds_after_1500_ms_without_an_operator_heartbeat() {
        let mut c = auto();
        let o = tick(&mut c, 0, 0.0, &[Command::SetMode(Mode::Manual)]);
        assert_eq!(c.mode(), Mode::Manual, "{o:?}");
        // Heartbeats at 2 Hz and fresh drive commands: it drives.
        for t in (500..=2000).step_by(500) {
            let o = tick(
                &mut c,
                t,
                0.0,
                &[Command::Heartbeat, drive_cmd(0.5, None, None)],
            );
            assert_eq!(
                (c.mode(), o.command.speed_mps),
                (Mode::Manual, 0.5),
                "t {t}"
            );
        }
        // The station goes silent, its drive commands still come (a stuck joystick).
        let o = tick(&mut c, 3400, 0.0, &[drive_cmd(0.5, None, None)]);
        assert_eq!((c.mode(), o.command.speed_mps), (Mode::Manual, 0.5));
        let o = tick(&mut c, 3500, 0.0, &[drive_cmd(0.5, None, None)]);
        assert_eq!(c.mode(), Mode::Hold);
        assert_eq!(o.command, MotorCommand::STOP);
        let failsafe = o.events.iter().find(|e| e.kind == EventKind::Failsafe);
        assert!(
            failsafe.is_some_and(|e| e.detail.contains("heartbeat")),
            "{:?}",
            o.events
        );
        assert!(kinds(&o).contains(&EventKind::ModeChanged));
        // Entering manual mode again starts a new wait: no instant hold from the old silence.
        tick(&mut c, 5000, 0.0, &[Command::SetMode(Mode::Manual)]);
        assert_eq!(tick(&mut c, 6499, 0.0, &[]).snapshot.mode, Mode::Manual);
        assert_eq!(tick(&mut c, 6500, 0.0, &[]).snapshot.mode, Mode::Hold);
        // A robot started in manual mode waits from its first tick.
        let mut c = Controller::new(ControlParams::default(), Mode::Manual, vec![]);
        assert_eq!(tick(&mut c, 10_000, 0.0, &[]).snapshot.mode, Mode::Manual);
        assert_eq!(tick(&mut c, 11_500, 0.0, &[]).snapshot.mode, Mode::Hold);
    }

    #[test]
    fn a_drive_older_than_the_last_accepted_one_is_refused() {
        let mut c = Controller::new(ControlParams::default(), Mode::Manual, vec![]);
        let o = tick(
            &mut c,
            0,
            0.0,
            &[Command::Heartbeat, drive_cmd(0.5, None, Some(5))],
        );
        assert_eq!(o.command.speed_mps, 0.5);
        let o = tick(&mut c, 50, 0.0, &[drive_cmd(1.5, None, Some(3))]);
        assert_eq!(kinds(&o), vec![EventKind::CommandRejected]);
        assert!(o.events[0].detail.contains("seq 3"), "{:?}", o.events);
        assert_eq!(o.command.speed_mps, 0.5, "the newer command stands");
        // The same seq again (a QoS 1 redelivery) and newer ones are taken; so is one
        // without a seq.
        assert_eq!(
            tick(&mut c, 100, 0.0, &[drive_cmd(0.6, None, Some(5))])
                .command
                .speed_mps,
            0.6
        );
        assert_eq!(
            tick(&mut c, 150, 0.0, &[drive_cmd(0.7, None, Some(9))])
                .command
                .speed_mps,
            0.7
        );
        assert_eq!(
            tick(&mut c, 200, 0.0, &[drive_cmd(0.8, None, None)])
                .command
                .speed_mps,
            0.8
        );
        let o = tick(&mut c, 250, 0.0, &[drive_cmd(0.9, None, Some(8))]);
        assert_eq!(
            (kinds(&o), o.command.speed_mps),
            (vec![EventKind::CommandRejected], 0.8)
        );
        // A new manual session (a restarted station counts from 0 again) starts afresh.
        tick(&mut c, 300, 0.0, &[Command::SetMode(Mode::Hold)]);
        let o = tick(
            &mut c,
            350,
            0.0,
            &[
                Command::SetMode(Mode::Manual),
                Command::Heartbeat,
                drive_cmd(0.4, None, Some(0)),
            ],
        );
        assert_eq!(o.command.speed_mps, 0.4, "{o:?}");
    }

    #[test]
    fn estop_stops_at_once_is_latched_and_release_holds() {
        let mut c = auto();
        let o = tick(&mut c, 0, 0.0, &[Command::EstopEngage]);
        assert_eq!(o.command, MotorCommand::STOP);
        assert_eq!(c.mode(), Mode::Estop);
        let o = tick(&mut c, 100, 0.0, &[Command::SetMode(Mode::Auto)]);
        assert_eq!(kinds(&o), vec![EventKind::CommandRejected]);
        assert_eq!(o.command, MotorCommand::STOP);
        tick(&mut c, 200, 0.0, &[Command::EstopRelease]);
        assert_eq!(c.mode(), Mode::Hold);
        let o = tick(&mut c, 300, 0.0, &[Command::SetMode(Mode::Auto)]);
        assert_eq!(o.command.speed_mps, 1.0);
    }

    #[test]
    fn new_waypoints_replace_the_mission() {
        let mut c = auto();
        let o = tick(
            &mut c,
            0,
            0.0,
            &[Command::Waypoints(vec![Enu::new(10.0, 0.0)])],
        );
        assert_eq!(o.snapshot.waypoint_index, Some(0));
        assert!(
            o.command.steer_deg > 0.0,
            "east of a north-facing robot: turn right"
        );
    }

    #[test]
    fn non_finite_commands_never_reach_the_motors() {
        let mut c = Controller::new(ControlParams::default(), Mode::Manual, vec![]);
        let o = tick(
            &mut c,
            0,
            0.0,
            &[Command::Drive {
                speed_mps: f64::NAN,
                steer_deg: f64::INFINITY,
                ttl_ms: None,
                seq: None,
            }],
        );
        assert_eq!(
            o.command,
            MotorCommand {
                speed_mps: 0.0,
                steer_deg: 0.0
            }
        );
    }
}
