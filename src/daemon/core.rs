//! The control core: everything the control loop does between receiving inputs and handing
//! a command to the motor task, without threads, channels or a clock. `odbot run` drives it
//! from its tokio control loop, `odbot replay` from a fixture on a virtual clock, so both
//! make the same decisions from the same inputs.
//!
//! Inputs: perception results (newest frame wins; an older result arriving late is
//! dropped), NMEA lines (through [`FixTracker`]), operator commands, link up/down and the
//! motor controller's faults. Each
//! [`Core::tick`] steps the pure [`Controller`] and returns its command, events and the
//! decision-trace record.

use super::health::MotorFault;
use super::position::{FixPolicy, FixTracker, LineOutcome};
use super::trace::{round, TraceRecord};
use crate::config::LinkLoss;
use crate::control::{
    Command, ControlParams, Controller, Enu, Event, EventKind, LocalFrame, Mode, Perceived,
    TickInput, TickOutput,
};

/// What the core is built from.
#[derive(Clone, Debug)]
pub struct CoreSettings {
    pub control: ControlParams,
    pub start_mode: Mode,
    pub frame: LocalFrame,
    pub waypoints: Vec<Enu>,
    pub fix: FixPolicy,
    pub link_loss: LinkLoss,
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
    /// The motor controller's standing fault: auto and manual are refused while it lasts.
    motor_fault: Option<MotorFault>,
    pub counters: Counters,
}

impl Core {
    pub fn new(s: CoreSettings) -> Self {
        Self {
            controller: Controller::new(s.control, s.start_mode, s.waypoints),
            tracker: FixTracker::new(s.frame, s.fix),
            perceived: None,
            pending: Vec::new(),
            link_loss: s.link_loss,
            link_up: None,
            extra_events: Vec::new(),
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
        let located = self.tracker.located();
        let mut commands = std::mem::take(&mut self.pending);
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
                refuse_qualities: super::super::position::NOT_MEASURED_QUALITIES.to_vec(),
                course_min_speed_mps: 0.3,
            },
            link_loss,
        }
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
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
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
    fn a_late_result_for_an_older_frame_is_dropped() {
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
        assert!(core.on_perceived(perceived(5, 1000, 0.1)));
        assert!(!core.on_perceived(perceived(4, 990, 0.9)));
        assert_eq!(core.perceived().map(|p| p.frame), Some(5));
        assert_eq!(core.counters.stale_results, 1);
    }

    #[test]
    fn stale_frames_stop_the_robot() {
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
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
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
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
        // A camera that never delivers is reported once the frame timeout (250 ms) is over.
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
        assert_eq!(failsafes(&core.tick(1000)), 0);
        assert_eq!(failsafes(&core.tick(1250)), 1);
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
            let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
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
        let mut core = Core::new(settings(Mode::Manual, LinkLoss::Continue));
        core.on_link(0, true);
        core.on_link(10, false);
        let r = core.tick(20);
        assert_eq!(r.output.snapshot.mode, Mode::Hold);
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
        core.on_link(0, true);
        core.on_link(10, false);
        assert_eq!(core.tick(20).output.snapshot.mode, Mode::Auto);
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Hold));
        core.on_link(0, true);
        core.on_link(10, false);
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
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
        feed_fix(&mut core, 1000);
        core.on_perceived(perceived(1, 1000, 0.1));
        assert!(core.tick(1010).output.command.speed_mps > 0.0);
        core.on_command(Command::EstopEngage);
        let r = core.tick(1020);
        assert_eq!(r.output.command, MotorCommand::STOP);
        assert_eq!(r.trace.mode, "estop");
    }

    #[test]
    fn a_motor_fault_holds_refuses_auto_until_it_clears_and_then_still_holds() {
        let fault = MotorFault::Reported { fault_bits: 4 };
        let mut core = Core::new(settings(Mode::Auto, LinkLoss::Continue));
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
