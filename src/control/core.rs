//! The control core: everything the control loop does between receiving inputs and handing
//! a command to the motor task, without threads, channels or a clock. `odbot run` drives it
//! from its tokio control loop, `odbot replay` from a fixture on a virtual clock, so both
//! make the same decisions from the same inputs.
//!
//! Inputs: perception results (newest frame wins; an older result arriving late is
//! dropped), NMEA lines (through [`FixTracker`]), operator commands, link up/down and the
//! motor link's state and the motor controller's faults. Each [`Core::tick`] steps the pure
//! [`Controller`] and returns its command, events and the decision-trace record.
//!
//! One dispatch: the live loop and replay hand every timestamped input to [`Core::on_input`],
//! whose [`Wake`] says whether the loop ticks at once (operator inputs and perception results,
//! so a frame or a command never waits for the next period) or waits for the periodic tick
//! (NMEA lines). A loop is then a merge of inputs plus the tick schedule; what only the shell
//! does (the e-stop latch, logs, taps, latency) stays in the shell.
//!
//! Arming: entering `auto` passes the pre-arm checks of [`arming`] first. A
//! `cmd/mode auto` (also the one after an e-stop release) that fails them changes nothing and
//! is answered with `command_rejected` naming the failed checks. `control.start_mode =
//! "auto"` starts the robot in `hold`, waiting to arm: it enters `auto` at the first tick
//! the checks pass; while they fail it reports `arming_refused` (once the start-up wait is
//! longer than the longer of the frame and fix timeouts, so a normal start says nothing, and
//! again whenever the set of failed checks changes). An operator's `hold`, `manual` or
//! e-stop ends the wait: the operator has taken over.

use super::arming::{self, ArmingPolicy, MotorLink};
use super::mode::{transition, ModeRequest};
use super::position::{FixPolicy, FixTracker, LineOutcome};
use super::trace::{round, TraceRecord};
use super::{
    Command, ControlParams, Controller, Enu, Event, EventKind, LocalFrame, Mode, Perceived,
    TickInput, TickOutput,
};
use serde::{Deserialize, Serialize};

/// What the link hands to the daemon.
#[derive(Clone, Debug, PartialEq)]
pub enum RemoteInput {
    /// A decoded, range-checked operator command.
    Command(Command),
    /// Connected (after each successful connect). The link starts down: no `LinkDown` is sent
    /// before the first `LinkUp`.
    LinkUp,
    /// The connection was lost (the daemon applies the link-loss policy).
    LinkDown,
}

/// What the robot does in auto mode when the MQTT link is lost.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LinkLoss {
    /// Carry on with the autonomous mission.
    Continue,
    /// Switch to hold (zero speed) until an operator changes the mode.
    Hold,
}

/// A fault of the motor controller that holds the robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotorFault {
    /// The controller reports fault bits in `$ODSTA` (its meaning is the controller's; any
    /// bit set is a fault).
    Reported { fault_bits: u32 },
    /// ACKs are required and none came for this long after a written sentence.
    NoAck { limit_ms: u64 },
}

impl std::fmt::Display for MotorFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Reported { fault_bits } => write!(
                f,
                "the motor controller reports fault bits {fault_bits:#x} ($ODSTA)"
            ),
            Self::NoAck { limit_ms } => write!(
                f,
                "no $ODACK from the motor controller within {limit_ms} ms (motor.ack_timeout_ms)"
            ),
        }
    }
}

/// What the core is built from.
#[derive(Clone, Debug)]
pub struct CoreSettings {
    pub control: ControlParams,
    pub start_mode: Mode,
    pub frame: LocalFrame,
    pub waypoints: Vec<Enu>,
    pub fix: FixPolicy,
    pub link_loss: LinkLoss,
    pub arming: ArmingPolicy,
}

/// Counts for the summary log and telemetry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub results: u64,
    /// Results older than the one already held (they arrived out of order).
    pub stale_results: u64,
    pub nmea_lines: u64,
    pub nmea_rejected: u64,
    pub fixes_refused: u64,
    pub commands: u64,
    pub ticks: u64,
}

/// One tick's outcome.
#[derive(Clone, Debug)]
pub struct TickReport {
    pub output: TickOutput,
    pub trace: TraceRecord,
    /// The mission completed during this tick.
    pub mission_complete: bool,
}

/// One input to the core, as the control loop or replay takes it.
#[derive(Clone, Debug)]
pub enum Input<'a> {
    /// An operator input: a decoded command, or the remote link going up or down.
    Remote(RemoteInput),
    /// A perception result.
    Perceived(Perceived),
    /// One NMEA line (the `t_ms` it comes with is its arrival stamp).
    Nmea(&'a str),
}

/// What the core made of an input, for the shell's logs, counts and latency bookkeeping.
#[derive(Clone, Debug, PartialEq)]
pub enum Taken {
    /// An operator input, queued for the next tick (a repeated link state changes nothing).
    Remote,
    /// A perception result; `fresh` is `false` when it was older than the one held and was
    /// dropped.
    Perceived { fresh: bool },
    /// An NMEA line and what the fix tracker did with it.
    Nmea(LineOutcome),
}

/// The answer of [`Core::on_input`]: whether the loop ticks now, and what was taken.
#[must_use]
#[derive(Clone, Debug, PartialEq)]
pub struct Wake {
    /// Tick at once (operator inputs and perception results, even a stale result: the live
    /// loop always has, and replay never sees one), or wait for the next periodic tick (NMEA
    /// lines: a fix is used at the next tick, so a burst of sentences costs no ticks).
    pub tick_now: bool,
    pub taken: Taken,
}

/// The control core.
#[derive(Clone, Debug)]
pub struct Core {
    controller: Controller,
    tracker: FixTracker,
    perceived: Option<Perceived>,
    pending: Vec<Command>,
    link_loss: LinkLoss,
    link_up: Option<bool>,
    extra_events: Vec<Event>,
    arming: ArmingPolicy,
    motor: MotorLink,
    /// `start_mode = "auto"`: holding until the pre-arm checks pass.
    arm_at_start: bool,
    /// The first tick (the start-up wait's reports count from it).
    started_ms: Option<u64>,
    /// The checks the last `arming_refused` named (reported again only when they change).
    reported_refusal: Vec<arming::Check>,
    /// The motor controller's standing fault: auto and manual are refused while it lasts.
    motor_fault: Option<MotorFault>,
    pub counters: Counters,
}

impl Core {
    pub fn new(s: CoreSettings) -> Self {
        // Auto is armed, never started in: the robot holds until the checks pass.
        let arm_at_start = s.start_mode == Mode::Auto;
        let mode = if arm_at_start {
            Mode::Hold
        } else {
            s.start_mode
        };
        Self {
            controller: Controller::new(s.control, mode, s.waypoints),
            tracker: FixTracker::new(s.frame, s.fix),
            perceived: None,
            pending: Vec::new(),
            link_loss: s.link_loss,
            link_up: None,
            extra_events: Vec::new(),
            arming: s.arming,
            motor: MotorLink::default(),
            arm_at_start,
            started_ms: None,
            reported_refusal: Vec::new(),
            motor_fault: None,
            counters: Counters::default(),
        }
    }

    pub fn mode(&self) -> Mode {
        self.controller.mode()
    }

    pub fn tracker(&self) -> &FixTracker {
        &self.tracker
    }

    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    pub fn perceived(&self) -> Option<&Perceived> {
        self.perceived.as_ref()
    }

    /// Takes one input at `t_ms` (its arrival time): the one dispatch of the live loop and of
    /// replay, so both tick on the same inputs.
    pub fn on_input(&mut self, t_ms: u64, input: Input<'_>) -> Wake {
        match input {
            Input::Remote(r) => {
                match r {
                    RemoteInput::Command(c) => self.on_command(c),
                    RemoteInput::LinkUp => self.on_link(t_ms, true),
                    RemoteInput::LinkDown => self.on_link(t_ms, false),
                }
                Wake {
                    tick_now: true,
                    taken: Taken::Remote,
                }
            }
            Input::Perceived(p) => Wake {
                tick_now: true,
                taken: Taken::Perceived {
                    fresh: self.on_perceived(p),
                },
            },
            Input::Nmea(line) => Wake {
                tick_now: false,
                taken: Taken::Nmea(self.on_nmea(t_ms, line)),
            },
        }
    }

    /// A perception result; `false` when it was older than the one held.
    pub fn on_perceived(&mut self, p: Perceived) -> bool {
        if self.perceived.is_some_and(|old| old.frame >= p.frame) {
            self.counters.stale_results += 1;
            return false;
        }
        self.counters.results += 1;
        self.perceived = Some(p);
        true
    }

    /// One NMEA line received at `t_ms`.
    pub fn on_nmea(&mut self, t_ms: u64, line: &str) -> LineOutcome {
        self.counters.nmea_lines += 1;
        let outcome = self.tracker.on_line(t_ms, line);
        match &outcome {
            LineOutcome::Rejected(_) => self.counters.nmea_rejected += 1,
            LineOutcome::Refused(_) => self.counters.fixes_refused += 1,
            _ => {}
        }
        outcome
    }

    /// An operator command, applied at the next tick.
    pub fn on_command(&mut self, c: Command) {
        self.counters.commands += 1;
        self.pending.push(c);
    }

    /// The remote link went up or down. Down: manual mode stops (hold); auto mode holds only
    /// when `on_link_loss = "hold"`.
    pub fn on_link(&mut self, t_ms: u64, up: bool) {
        if self.link_up == Some(up) {
            return;
        }
        let was_known = self.link_up.is_some();
        self.link_up = Some(up);
        if up {
            return;
        }
        let hold = match self.controller.mode() {
            Mode::Manual => true,
            Mode::Auto => self.link_loss == LinkLoss::Hold,
            Mode::Hold | Mode::Estop => false,
        };
        if hold {
            self.extra_events.push(Event {
                t_ms,
                kind: EventKind::Failsafe,
                detail: format!(
                    "remote link lost in mode {}: holding position",
                    self.controller.mode()
                ),
            });
            self.pending.push(Command::SetMode(Mode::Hold));
        } else if was_known {
            self.extra_events.push(Event {
                t_ms,
                kind: EventKind::Failsafe,
                detail: format!(
                    "remote link lost in mode {}: carrying on",
                    self.controller.mode()
                ),
            });
        }
    }

    /// The motor link's state (the daemon passes the motor task's report before each tick;
    /// replay, without a motor, passes [`MotorLink::UP`]). Down until told otherwise.
    pub fn on_motor_link(&mut self, link: MotorLink) {
        self.motor = link;
    }

    /// Whether the robot is still waiting to arm for `start_mode = "auto"`.
    pub fn waiting_to_arm(&self) -> bool {
        self.arm_at_start
    }

    /// The pre-arm checks that fail at `t_ms` (empty: auto may be entered).
    pub fn pre_arm(&self, t_ms: u64) -> Vec<arming::Failed> {
        let located = self.tracker.located();
        let f = &self.controller.params().failsafe;
        arming::failed_checks(
            &self.arming,
            &arming::Inputs {
                t_ms,
                located: located.as_ref(),
                fix_quality: self.tracker.fix_quality,
                hdop: self.tracker.hdop,
                perceived: self.perceived.as_ref(),
                fix_timeout_ms: f.fix_timeout_ms,
                frame_timeout_ms: f.frame_timeout_ms,
                motor: self.motor,
                remote_up: self.link_up,
            },
        )
    }

    /// Applies the pre-arm checks to this tick's commands: a request that would enter auto
    /// while a check fails is dropped with a `command_rejected`; other mode requests end
    /// the start-up wait. Then, still waiting in hold, arms when the checks pass. The mode
    /// each command would lead to is followed with the mode machine itself, so a release
    /// and an auto in the same tick are checked as the controller will apply them.
    fn gate_auto(&mut self, t_ms: u64, commands: &mut Vec<Command>) {
        let started = *self.started_ms.get_or_insert(t_ms);
        let mut mode = self.controller.mode();
        let mut failed: Option<Vec<arming::Failed>> = None;
        let mut kept = Vec::with_capacity(commands.len());
        for c in commands.drain(..) {
            let request = match &c {
                Command::SetMode(m) => Some(ModeRequest::Set(*m)),
                Command::EstopEngage => Some(ModeRequest::EstopEngage),
                Command::EstopRelease => Some(ModeRequest::EstopRelease),
                _ => None,
            };
            if let Some(Ok(next)) = request.map(|r| transition(mode, r)) {
                if next == Mode::Auto && mode != Mode::Auto {
                    let failed = failed.get_or_insert_with(|| self.pre_arm(t_ms));
                    if !failed.is_empty() {
                        self.extra_events.push(Event {
                            t_ms,
                            kind: EventKind::CommandRejected,
                            detail: format!(
                                "mode auto refused: pre-arm checks failed: {}",
                                arming::describe(failed)
                            ),
                        });
                        continue;
                    }
                } else if next != Mode::Auto {
                    self.arm_at_start = false;
                }
                mode = next;
            }
            kept.push(c);
        }
        *commands = kept;
        if !self.arm_at_start {
            return;
        }
        if mode != Mode::Hold {
            // Auto already (an operator's auto passed the checks), or no longer waiting.
            self.arm_at_start = false;
            return;
        }
        let failed = failed.unwrap_or_else(|| self.pre_arm(t_ms));
        if failed.is_empty() {
            self.arm_at_start = false;
            commands.push(Command::SetMode(Mode::Auto));
            return;
        }
        let f = &self.controller.params().failsafe;
        let grace_ms = f.frame_timeout_ms.max(f.fix_timeout_ms);
        let checks: Vec<arming::Check> = failed.iter().map(|f| f.check).collect();
        if t_ms.saturating_sub(started) >= grace_ms && checks != self.reported_refusal {
            self.extra_events.push(Event {
                t_ms,
                kind: EventKind::ArmingRefused,
                detail: format!(
                    "start_mode auto: holding until the pre-arm checks pass: {}",
                    arming::describe(&failed)
                ),
            });
            self.reported_refusal = checks;
        }
    }

    /// The motor controller's health at `t_ms` (the daemon passes it before every tick). A
    /// new fault is a `fault` event and holds a moving robot, and auto and manual are refused
    /// while it stands. Its end is a `fault` event too, but the robot stays in hold: the
    /// operator who knows why it stopped decides when it drives again.
    pub fn on_motor_fault(&mut self, t_ms: u64, fault: Option<MotorFault>) {
        if fault == self.motor_fault {
            return;
        }
        let detail = match (self.motor_fault, fault) {
            (_, Some(f)) => {
                if matches!(self.controller.mode(), Mode::Auto | Mode::Manual) {
                    self.pending.push(Command::SetMode(Mode::Hold));
                }
                format!("motor fault: {f}: holding")
            }
            (Some(old), None) => {
                format!("motor fault cleared ({old}): holding until an operator sends a mode")
            }
            (None, None) => return,
        };
        self.motor_fault = fault;
        self.extra_events.push(Event {
            t_ms,
            kind: EventKind::Fault,
            detail,
        });
    }

    pub fn motor_fault(&self) -> Option<MotorFault> {
        self.motor_fault
    }

    /// Drops the mode requests a standing motor fault refuses, each with a `command_rejected`.
    fn refuse_while_faulted(&mut self, t_ms: u64, commands: &mut Vec<Command>) {
        let Some(fault) = self.motor_fault else {
            return;
        };
        let before = commands.len();
        commands.retain(|c| !matches!(c, Command::SetMode(Mode::Auto | Mode::Manual)));
        for _ in commands.len()..before {
            self.extra_events.push(Event {
                t_ms,
                kind: EventKind::CommandRejected,
                detail: format!("mode change refused while a motor fault stands: {fault}"),
            });
        }
    }

    /// An event the daemon shell has to report through the core (published with the next
    /// tick's events, in order), e.g. the e-stop latch found on disk at start-up.
    pub fn push_event(&mut self, e: Event) {
        self.extra_events.push(e);
    }

    /// One control tick at `t_ms`.
    pub fn tick(&mut self, t_ms: u64) -> TickReport {
        self.counters.ticks += 1;
        let mut commands = std::mem::take(&mut self.pending);
        self.gate_auto(t_ms, &mut commands);
        let located = self.tracker.located();
        self.refuse_while_faulted(t_ms, &mut commands);
        let mut output = self.controller.step(TickInput {
            t_ms,
            perceived: self.perceived.as_ref(),
            located: located.as_ref(),
            commands: &commands,
        });
        if !self.extra_events.is_empty() {
            let mut events = std::mem::take(&mut self.extra_events);
            events.append(&mut output.events);
            output.events = events;
        }
        let mission_complete = output
            .events
            .iter()
            .any(|e| e.kind == EventKind::MissionComplete);
        let latest = self.tracker.latest;
        let trace = TraceRecord {
            t_ms,
            frame: self.perceived.map(|p| p.frame),
            presence: self.perceived.map(|p| round(p.presence.centre, 4)),
            mode: output.snapshot.mode.name().to_string(),
            avoiding: output.snapshot.avoiding,
            speed_mps: round(output.command.speed_mps, 3),
            steer_deg: round(output.command.steer_deg, 2),
            lat: latest.map(|l| round(l.lat_deg, 8)),
            lon: latest.map(|l| round(l.lon_deg, 8)),
            heading_deg: self.tracker.heading_deg().map(|h| round(h, 2)),
            waypoint_index: output.snapshot.waypoint_index,
            stop_reason: output.snapshot.stop_reason.map(|r| {
                serde_json::to_value(r)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default()
            }),
        };
        TickReport {
            output,
            trace,
            mission_complete,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::avoid::PresenceReading;
    use crate::control::{LatLon, MotorCommand};
    use crate::sim::gps::SimGps;

    fn settings(mode: Mode, link_loss: LinkLoss) -> CoreSettings {
        CoreSettings {
            control: ControlParams::default(),
            start_mode: mode,
            frame: LocalFrame::new(LatLon::new(39.891, 32.781)),
            waypoints: vec![Enu::new(0.0, 20.0)],
            fix: FixPolicy {
                max_hdop: 5.0,
                min_fix_quality: 1,
                refuse_qualities: crate::control::position::NOT_MEASURED_QUALITIES.to_vec(),
                course_min_speed_mps: 0.3,
            },
            link_loss,
            arming: ArmingPolicy::default(),
        }
    }

    /// A core whose motor link is up (the mock's), so only the test's inputs decide arming.
    fn armed_motor(s: CoreSettings) -> Core {
        let mut core = Core::new(s);
        core.on_motor_link(MotorLink::UP);
        core
    }

    fn perceived(frame: u64, t_ms: u64, presence: f64) -> Perceived {
        Perceived {
            presence: PresenceReading {
                centre: presence,
                left: None,
                right: None,
            },
            frame,
            captured_ms: t_ms,
            latency_ms: 4.0,
        }
    }

    /// Feeds a simulated receiver's sentences for a robot at (0, 0) facing north.
    fn feed_fix(core: &mut Core, t_ms: u64) {
        let mut gps = SimGps::new(*core.tracker().frame(), 10.0, 0.0, 1);
        for line in gps.poll(t_ms, Enu::new(0.0, 0.0), 0.0, 0.0) {
            let _ = core.on_nmea(t_ms, line.trim_end());
        }
    }

    #[test]
    fn with_fresh_inputs_auto_drives_and_high_presence_turns_right() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        let r = core.tick(1010);
        assert!(r.output.command.speed_mps > 0.5, "{:?}", r.output.command);
        assert!(r.output.command.steer_deg.abs() < 1.0);
        assert_eq!(r.trace.mode, "auto");
        assert_eq!(r.trace.frame, Some(1));
        core.on_perceived(perceived(2, 1050, 0.8));
        let r = core.tick(1060);
        assert!(
            r.trace.avoiding && r.output.command.steer_deg > 0.0,
            "{:?}",
            r.trace
        );
        assert!(r
            .output
            .events
            .iter()
            .any(|e| e.kind == EventKind::AvoidanceStart));
    }

    #[test]
    fn on_input_ticks_now_for_remote_inputs_and_frames_but_not_for_nmea_lines() {
        let mut core = armed_motor(settings(Mode::Hold, LinkLoss::Continue));
        let wake = core.on_input(1000, Input::Remote(RemoteInput::LinkUp));
        assert_eq!((wake.tick_now, wake.taken), (true, Taken::Remote));
        let wake = core.on_input(
            1000,
            Input::Remote(RemoteInput::Command(Command::Heartbeat)),
        );
        assert!(wake.tick_now);
        assert_eq!(core.counters.commands, 1);
        let wake = core.on_input(1000, Input::Perceived(perceived(2, 1000, 0.1)));
        assert_eq!(
            (wake.tick_now, wake.taken),
            (true, Taken::Perceived { fresh: true })
        );
        // A stale result is dropped, and still ticks (as the live loop always has).
        let wake = core.on_input(1000, Input::Perceived(perceived(1, 990, 0.9)));
        assert_eq!(
            (wake.tick_now, wake.taken),
            (true, Taken::Perceived { fresh: false })
        );
        let wake = core.on_input(1000, Input::Nmea("$GPGGA,garbage"));
        assert!(!wake.tick_now);
        assert!(
            matches!(wake.taken, Taken::Nmea(LineOutcome::Rejected(_))),
            "{wake:?}"
        );
        assert_eq!(core.counters.nmea_rejected, 1);
    }

    #[test]
    fn a_late_result_for_an_older_frame_is_dropped() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        assert!(core.on_perceived(perceived(5, 1000, 0.1)));
        assert!(!core.on_perceived(perceived(4, 990, 0.9)));
        assert_eq!(core.perceived().map(|p| p.frame), Some(5));
        assert_eq!(core.counters.stale_results, 1);
    }

    #[test]
    fn stale_frames_stop_the_robot() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        assert!(core.tick(1100).output.command.speed_mps > 0.0);
        feed_fix(&mut core, 1300);
        let r = core.tick(1300);
        assert_eq!(r.output.command, MotorCommand::STOP);
        assert_eq!(r.trace.stop_reason.as_deref(), Some("frame_stale"));
    }

    #[test]
    fn no_failsafe_event_before_the_first_frame_is_due() {
        // `odbot run` ticks at once at start: no frame can have arrived yet.
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        let failsafes = |r: &TickReport| {
            r.output
                .events
                .iter()
                .filter(|e| e.kind == EventKind::Failsafe)
                .count()
        };
        for t_ms in [1000, 1050, 1100, 1200] {
            let r = core.tick(t_ms);
            assert_eq!(r.output.command, MotorCommand::STOP);
            assert_eq!(failsafes(&r), 0, "tick at {t_ms}: {:?}", r.output.events);
        }
        feed_fix(&mut core, 1210);
        core.on_perceived(perceived(1, 1220, 0.1));
        let r = core.tick(1230);
        assert!(r.output.command.speed_mps > 0.0, "{:?}", r.output.command);
        assert_eq!(failsafes(&r), 0, "{:?}", r.output.events);
    }

    /// The simulated receiver's sentences at `t_ms` with the GGA edited by `edit`.
    fn feed_edited_fix(core: &mut Core, t_ms: u64, edit: impl Fn(&str) -> String) {
        let mut gps = SimGps::new(*core.tracker().frame(), 10.0, 0.0, 1);
        for line in gps.poll(t_ms, Enu::new(0.0, 0.0), 0.0, 0.0) {
            let body = line.trim_end().trim_start_matches('$');
            let body = body.split('*').next().unwrap_or_default();
            let body = if body.starts_with("GPGGA") {
                edit(body)
            } else {
                body.to_string()
            };
            let _ = core.on_nmea(t_ms, crate::sim::gps::with_checksum(&body).trim_end());
        }
    }

    #[test]
    fn a_nan_hdop_or_a_simulator_quality_fix_holds_the_robot() {
        type Edit = fn(&str) -> String;
        let edits: [(&str, Edit); 2] = [
            ("NaN HDOP", |b| b.replace(",1,09,0.8,", ",1,09,nan,")),
            ("quality 8", |b| b.replace(",1,09,", ",8,09,")),
        ];
        for (what, edit) in edits {
            let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
            feed_fix(&mut core, 1000);
            core.on_perceived(perceived(1, 1000, 0.1));
            assert!(core.tick(1010).output.command.speed_mps > 0.0, "{what}");
            feed_edited_fix(&mut core, 1100, edit);
            assert_eq!(
                core.counters.fixes_refused, 2,
                "{what}: the GGA and the RMC after it"
            );
            core.on_perceived(perceived(2, 1100, 0.1));
            let r = core.tick(1110);
            assert_eq!(r.output.command, MotorCommand::STOP, "{what}");
            assert_eq!(r.trace.stop_reason.as_deref(), Some("fix_stale"), "{what}");
            assert!(
                r.output
                    .events
                    .iter()
                    .any(|e| e.kind == EventKind::Failsafe),
                "{what}: {:?}",
                r.output.events
            );
        }
    }

    #[test]
    fn link_loss_holds_in_manual_and_follows_the_policy_in_auto() {
        let mut core = armed_motor(settings(Mode::Manual, LinkLoss::Continue));
        core.on_link(0, true);
        core.on_link(10, false);
        let r = core.tick(20);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        // Auto: armed first (fresh inputs), then the link goes.
        let armed = |link_loss| {
            let mut core = armed_motor(settings(Mode::Auto, link_loss));
            core.on_link(0, true);
            feed_fix(&mut core, 0);
            core.on_perceived(perceived(1, 0, 0.1));
            assert_eq!(core.tick(5).output.snapshot.mode, Mode::Auto);
            core.on_link(10, false);
            core
        };
        let mut core = armed(LinkLoss::Continue);
        assert_eq!(core.tick(20).output.snapshot.mode, Mode::Auto);
        let mut core = armed(LinkLoss::Hold);
        let r = core.tick(20);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        assert!(r
            .output
            .events
            .iter()
            .any(|e| e.kind == EventKind::Failsafe));
    }

    #[test]
    fn estop_command_stops_at_the_next_tick() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        assert!(core.tick(1010).output.command.speed_mps > 0.0);
        core.on_command(Command::EstopEngage);
        let r = core.tick(1020);
        assert_eq!(r.output.command, MotorCommand::STOP);
        assert_eq!(r.trace.mode, "estop");
    }

    fn kinds_of(r: &TickReport, kind: EventKind) -> Vec<String> {
        r.output
            .events
            .iter()
            .filter(|e| e.kind == kind)
            .map(|e| e.detail.clone())
            .collect()
    }

    #[test]
    fn start_mode_auto_waits_in_hold_until_every_check_passes_then_arms() {
        // Motor link down: fix and frames alone do not arm.
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
        assert!(core.waiting_to_arm());
        let r = core.tick(1000);
        assert_eq!(r.trace.mode, "hold");
        assert_eq!(r.output.command, MotorCommand::STOP);
        let mut refusals = Vec::new();
        for t_ms in (1050..=3200).step_by(50) {
            feed_fix(&mut core, t_ms);
            core.on_perceived(perceived(t_ms, t_ms, 0.1));
            let r = core.tick(t_ms + 5);
            assert_eq!(r.trace.mode, "hold", "t {t_ms}");
            assert_eq!(r.output.command, MotorCommand::STOP, "t {t_ms}");
            refusals.extend(
                kinds_of(&r, EventKind::ArmingRefused)
                    .into_iter()
                    .map(|d| (t_ms, d)),
            );
        }
        // Reported once, after the start-up grace (the 2000 ms fix timeout), naming the
        // motor link only.
        assert_eq!(refusals.len(), 1, "{refusals:?}");
        let (t_ms, detail) = &refusals[0];
        assert!(*t_ms >= 3000 - 5, "reported at {t_ms}");
        assert!(
            detail.contains("motor_link (motor link not open)")
                && !detail.contains("gps_fix")
                && !detail.contains("camera_frames"),
            "{detail}"
        );
        core.on_motor_link(MotorLink::UP);
        feed_fix(&mut core, 3250);
        core.on_perceived(perceived(9999, 3250, 0.1));
        let r = core.tick(3255);
        assert_eq!(r.trace.mode, "auto");
        assert!(r.output.command.speed_mps > 0.0, "{:?}", r.output.command);
        assert!(!core.waiting_to_arm());
    }

    #[test]
    fn a_normal_start_arms_quietly_and_a_camera_that_never_delivers_is_named() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        let r = core.tick(1000);
        assert_eq!(r.trace.mode, "hold");
        core.on_perceived(perceived(1, 1040, 0.1));
        let r = core.tick(1050);
        assert_eq!(r.trace.mode, "auto");
        assert!(
            r.output
                .events
                .iter()
                .all(|e| e.kind != EventKind::ArmingRefused && e.kind != EventKind::Failsafe),
            "{:?}",
            r.output.events
        );
        // No camera at all: held, no failsafe (nothing was driving), one arming_refused.
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        let mut events = Vec::new();
        for t_ms in (1000..=4000).step_by(50) {
            feed_fix(&mut core, t_ms);
            let r = core.tick(t_ms);
            assert_eq!(r.trace.mode, "hold");
            events.extend(r.output.events);
        }
        assert!(
            events.iter().all(|e| e.kind != EventKind::Failsafe),
            "{events:?}"
        );
        let refused: Vec<&Event> = events
            .iter()
            .filter(|e| e.kind == EventKind::ArmingRefused)
            .collect();
        assert_eq!(refused.len(), 1, "{events:?}");
        assert!(
            refused[0]
                .detail
                .contains("camera_frames (no camera frame yet)"),
            "{:?}",
            refused[0]
        );
    }

    #[test]
    fn mode_auto_is_refused_naming_the_failed_checks_and_the_robot_stays_in_hold() {
        let mut core = Core::new(settings(Mode::Hold, LinkLoss::Continue));
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1000);
        assert_eq!(r.trace.mode, "hold");
        let rejected = kinds_of(&r, EventKind::CommandRejected);
        assert_eq!(rejected.len(), 1, "{:?}", r.output.events);
        for check in ["gps_fix", "camera_frames", "motor_link"] {
            assert!(rejected[0].contains(check), "{check}: {}", rejected[0]);
        }
        // A NaN-HDOP fix is no valid fix, whatever else is fine.
        core.on_motor_link(MotorLink::UP);
        feed_fix(&mut core, 1050);
        feed_edited_fix(&mut core, 1100, |b| b.replace(",1,09,0.8,", ",1,09,nan,"));
        core.on_perceived(perceived(1, 1100, 0.1));
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1110);
        assert_eq!(r.trace.mode, "hold");
        let rejected = kinds_of(&r, EventKind::CommandRejected);
        assert!(
            rejected.len() == 1
                && rejected[0].contains("gps_fix (no valid fix (quality 1, HDOP NaN))")
                && !rejected[0].contains("camera_frames"),
            "{rejected:?}"
        );
        // Everything fresh: auto.
        feed_fix(&mut core, 1200);
        core.on_perceived(perceived(2, 1200, 0.1));
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1210);
        assert_eq!(r.trace.mode, "auto");
        assert!(kinds_of(&r, EventKind::CommandRejected).is_empty());
        assert!(r.output.command.speed_mps > 0.0);
    }

    #[test]
    fn release_then_auto_is_checked_as_applied_in_the_same_tick() {
        let mut core = armed_motor(settings(Mode::Estop, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        // The frame is 500 ms old: the release holds, the auto after it is refused.
        core.on_command(Command::EstopRelease);
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1500);
        assert_eq!(r.trace.mode, "hold");
        let rejected = kinds_of(&r, EventKind::CommandRejected);
        assert!(
            rejected.len() == 1 && rejected[0].contains("camera_frames (last frame 500 ms old"),
            "{rejected:?}"
        );
        core.on_perceived(perceived(2, 1600, 0.1));
        feed_fix(&mut core, 1600);
        core.on_command(Command::SetMode(Mode::Auto));
        assert_eq!(core.tick(1610).trace.mode, "auto");
        // Still latched: the controller's own refusal, not the arming one.
        let mut core = armed_motor(settings(Mode::Estop, LinkLoss::Continue));
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1000);
        let rejected = kinds_of(&r, EventKind::CommandRejected);
        assert!(
            rejected.len() == 1 && rejected[0].contains("e-stop is engaged"),
            "{rejected:?}"
        );
    }

    #[test]
    fn a_required_remote_link_must_be_up_to_arm() {
        let mut s = settings(Mode::Auto, LinkLoss::Hold);
        s.arming.require_remote_link = true;
        let mut core = armed_motor(s);
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        assert_eq!(core.tick(1010).trace.mode, "hold", "no link yet");
        core.on_link(1020, true);
        feed_fix(&mut core, 1030);
        core.on_perceived(perceived(2, 1030, 0.1));
        assert_eq!(core.tick(1040).trace.mode, "auto");
    }

    #[test]
    fn an_operator_mode_command_ends_the_start_up_wait() {
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        core.tick(1000);
        core.on_command(Command::SetMode(Mode::Hold));
        core.tick(1050);
        assert!(!core.waiting_to_arm());
        feed_fix(&mut core, 1100);
        core.on_perceived(perceived(1, 1100, 0.1));
        assert_eq!(core.tick(1110).trace.mode, "hold", "the operator said hold");
    }

    #[test]
    fn a_motor_fault_holds_refuses_auto_until_it_clears_and_then_still_holds() {
        let fault = MotorFault::Reported { fault_bits: 4 };
        let mut core = armed_motor(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        assert!(core.tick(1010).output.command.speed_mps > 0.0);
        core.on_motor_fault(1020, Some(fault));
        let r = core.tick(1020);
        assert_eq!(r.output.command, MotorCommand::STOP);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        let faults: Vec<&Event> = r
            .output
            .events
            .iter()
            .filter(|e| e.kind == EventKind::Fault)
            .collect();
        assert_eq!(faults.len(), 1, "{:?}", r.output.events);
        assert!(faults[0].detail.contains("0x4"), "{}", faults[0].detail);
        // The same fault again is no new event.
        core.on_motor_fault(1030, Some(fault));
        assert!(core.tick(1030).output.events.is_empty());
        // Auto and manual are refused while it stands; hold is not.
        core.on_motor_fault(1040, Some(fault));
        core.on_command(Command::SetMode(Mode::Auto));
        core.on_command(Command::SetMode(Mode::Manual));
        let r = core.tick(1040);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        let rejected = r
            .output
            .events
            .iter()
            .filter(|e| e.kind == EventKind::CommandRejected && e.detail.contains("motor fault"))
            .count();
        assert_eq!(rejected, 2, "{:?}", r.output.events);
        // Cleared: reported, still holding, until the operator sends auto.
        core.on_motor_fault(1050, None);
        let r = core.tick(1050);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        assert!(r
            .output
            .events
            .iter()
            .any(|e| e.kind == EventKind::Fault && e.detail.contains("cleared")));
        core.on_perceived(perceived(2, 1060, 0.1));
        feed_fix(&mut core, 1060);
        core.on_command(Command::SetMode(Mode::Auto));
        let r = core.tick(1060);
        assert_eq!(r.output.snapshot.mode, Mode::Auto);
        assert!(r.output.command.speed_mps > 0.0, "{:?}", r.output.command);
    }
}
