//! The broker link's state, sans IO: what to publish, deliver, log and when to reconnect.
//!
//! `LinkMachine` holds everything the link decides (connected or not, the reconnect backoff,
//! the rejection throttle, the urgent inputs waiting for the daemon, the events kept while
//! offline, the route, the telemetry counter) and none of the means: no tokio, no rumqttc, no
//! clock reads. Each input (`on_connected`, `on_message`, `tick`, ...) gets the time (`Now`)
//! and pushes `Action`s into a caller-owned buffer, in the order they must be performed; the
//! shell in `super::mqtt` performs them with rumqttc and the daemon's channels and reports
//! back what failed (`on_daemon_full`, `on_publish_dropped`, `on_subscribe_failed`). The
//! behaviour is the one `super::mqtt`'s module doc and interfaces.md ("MQTT") describe.
//!
//! The daemon's input channel is bounded and shared (the daemon's own hook forwards into
//! it), so the machine cannot see it: the shell says how many slots are free
//! (`set_daemon_room`) before each input, the machine never emits more `Deliver`s than that,
//! and a delivery another sender beat to the slot comes back through `on_daemon_full`.

use super::command::{decode, DecodeContext};
use super::telemetry::{
    event_json, LinkState, RouteMessage, RouteRecorder, Status, Telemetry, TelemetryMessage,
};
use crate::control::core::RemoteInput;
use crate::control::{Command, Event, EventKind};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

mod pacing;
mod urgent;

use pacing::{Backoff, Throttle};
use urgent::{hold_urgent, URGENT_MAX};

/// The `command_rejected` reason for a retained command.
pub const RETAINED_REFUSED: &str = "retained publish refused: commands must be live operator \
actions (clear it on the broker with an empty retained publish on the topic)";

/// Events kept while offline; older ones are dropped (and counted in the log).
pub const OFFLINE_EVENTS: usize = 64;
/// Points in the published route.
const ROUTE_POINTS: usize = 1000;
/// Route samples closer than this to the previous one are not recorded.
const ROUTE_MIN_STEP_M: f64 = 0.05;
/// Rejections reported one by one per second during a flood (events and log lines); the
/// rest are summed up once a second.
const REJECTIONS_PER_S: f64 = 20.0;

/// The time of a call, on both clocks the link uses.
#[derive(Clone, Copy, Debug)]
pub struct Now {
    /// Monotonic time: rate limits.
    pub instant: Instant,
    /// The daemon's clock (ms since the Unix epoch, or virtual in sim and replay): stamps the
    /// link's own `command_rejected` events and the `route` messages.
    pub clock_ms: u64,
}

/// MQTT quality of service of a publish or subscription.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Qos {
    AtMostOnce,
    AtLeastOnce,
}

/// What the shell must do, in the order given.
#[derive(Clone, Debug, PartialEq)]
pub enum Action {
    /// Queue a publish on `odbot/<robot_id>/<topic_suffix>` without waiting; if the client's
    /// queue is full, drop it and call `on_publish_dropped`.
    Publish {
        topic_suffix: &'static str,
        qos: Qos,
        retain: bool,
        payload: Vec<u8>,
    },
    /// Subscribe to `odbot/<robot_id>/<topic_suffix>`; if it cannot be queued, call
    /// `on_subscribe_failed` (the next `tick` asks again).
    Subscribe {
        topic_suffix: &'static str,
        qos: Qos,
    },
    /// Engage the motors' e-stop latch at once (the daemon's direct path), before the e-stop
    /// is delivered or held for the control loop.
    EngageEstop,
    /// Hand to the daemon without waiting (there was room, as `set_daemon_room` said). If the
    /// channel is full after all, give this one and every later `Deliver` of the same batch
    /// back, in order, with `on_daemon_full`.
    Deliver(RemoteInput),
    /// Let the event loop try to connect again after this delay.
    Reconnect { after: Duration },
    /// Disconnect cleanly (after the publishes before it).
    Disconnect,
    /// Write a log line.
    Log(Log),
}

/// The link's log lines; the shell chooses the level and the fields' names.
#[derive(Clone, Debug, PartialEq)]
pub enum Log {
    /// Info: connected (the shell adds where to).
    Connected,
    /// Warning: a live connection was lost.
    Lost { reason: String },
    /// Debug: a connect attempt failed while already down.
    ConnectFailed { reason: String },
    /// Debug: a message outside `cmd/` (only `cmd/#` is subscribed: the broker's doing).
    IgnoredTopic { topic: String },
    /// Warning: one rejected command (rate-limited).
    Rejected { topic: String, reason: String },
    /// Warning: the rejections the throttle held back, summed up.
    RejectedSummary { summary: String },
    /// Warning: the link fell behind the controller's events and lost `lost` of them.
    EventsLagged { lost: u64 },
    /// Warning: the client's publish queue is full (logged at powers of two).
    PublishQueueFull {
        dropped: u64,
        topic_suffix: &'static str,
    },
}

/// What the machine needs to know besides the decoding context.
#[derive(Clone, Debug)]
pub struct LinkConfig {
    pub robot_id: String,
    /// First delay before a reconnect attempt; doubles per failure up to the max.
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// Capacity of the daemon's input channel (named in "controller busy").
    pub inbox_capacity: usize,
}

/// Link counters, logged at exit.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    pub commands: u64,
    pub rejected: u64,
    pub busy: u64,
    pub publishes_dropped: u64,
    pub events_dropped_offline: u64,
    pub events_lagged: u64,
    pub connects: u64,
}

/// The link's state. See the module doc for how a shell drives it.
#[derive(Debug)]
pub struct LinkMachine {
    /// `odbot/<robot_id>/`: stripped from topics in `command_rejected` details.
    topic_prefix: String,
    /// `odbot/<robot_id>/cmd/`.
    cmd_prefix: String,
    ctx: DecodeContext,
    inbox_capacity: usize,
    /// Free slots in the daemon's channel, as the shell last said, minus the `Deliver`s since.
    daemon_room: usize,
    connected: bool,
    need_subscribe: bool,
    /// Inputs that must not be dropped, waiting for room in the daemon's channel.
    urgent: VecDeque<RemoteInput>,
    offline_events: VecDeque<Event>,
    route: RouteRecorder,
    /// Telemetry messages published (the last `seq`).
    seq: u64,
    throttle: Throttle,
    backoff: Backoff,
    /// The topic of the last command delivered: what a `busy` rejection of it names when the
    /// shell gives it back (`on_daemon_full`).
    last_command_topic: String,
    counters: Counters,
}

impl LinkMachine {
    /// A link that is down, with the daemon's channel assumed full until `set_daemon_room`.
    pub fn new(config: LinkConfig, ctx: DecodeContext, now: Instant) -> Self {
        let topic_prefix = format!("odbot/{}/", config.robot_id);
        Self {
            cmd_prefix: format!("{topic_prefix}cmd/"),
            topic_prefix,
            ctx,
            inbox_capacity: config.inbox_capacity,
            daemon_room: 0,
            connected: false,
            need_subscribe: false,
            urgent: VecDeque::with_capacity(URGENT_MAX),
            offline_events: VecDeque::with_capacity(OFFLINE_EVENTS),
            route: RouteRecorder::new(ROUTE_POINTS, ROUTE_MIN_STEP_M),
            seq: 0,
            throttle: Throttle::new(REJECTIONS_PER_S, now),
            backoff: Backoff::new(config.reconnect_min_ms, config.reconnect_max_ms),
            last_command_topic: String::new(),
            counters: Counters::default(),
        }
    }

    pub fn is_connected(&self) -> bool {
        self.connected
    }

    /// True while urgent inputs wait for room in the daemon's channel: the shell should call
    /// `on_daemon_ready` as soon as there is some.
    pub fn holds_urgent(&self) -> bool {
        !self.urgent.is_empty()
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// How many inputs the daemon's channel takes right now. Call before every input below.
    pub fn set_daemon_room(&mut self, free_slots: usize) {
        self.daemon_room = free_slots;
    }

    /// The broker accepted the connection: subscribe, `online`, `LinkUp`, the events kept
    /// while offline; the backoff starts over.
    pub fn on_connected(&mut self, out: &mut Vec<Action>) {
        self.backoff.reset();
        self.counters.connects += 1;
        self.connected = true;
        out.push(Action::Log(Log::Connected));
        // Clean session: the subscription is gone with the old connection.
        self.need_subscribe = true;
        self.subscribe(out);
        out.push(Action::Publish {
            topic_suffix: "status",
            qos: Qos::AtLeastOnce,
            retain: true,
            payload: Status::new(LinkState::Online).to_json(),
        });
        self.urgent_input(RemoteInput::LinkUp, out);
        while let Some(e) = self.offline_events.pop_front() {
            self.publish_event(&e, out);
        }
    }

    /// The connection was lost or a connect attempt failed: `LinkDown` if it was up, and the
    /// next reconnect delay either way.
    pub fn on_disconnected(&mut self, reason: &str, out: &mut Vec<Action>) {
        if self.connected {
            self.connected = false;
            out.push(Action::Log(Log::Lost {
                reason: reason.to_string(),
            }));
            self.urgent_input(RemoteInput::LinkDown, out);
        } else {
            out.push(Action::Log(Log::ConnectFailed {
                reason: reason.to_string(),
            }));
        }
        out.push(Action::Reconnect {
            after: self.backoff.next_delay(),
        });
    }

    /// A message from the broker; `retained`: the broker delivered it with the retain flag
    /// (stored by an earlier session, sent on subscribing).
    pub fn on_message(
        &mut self,
        now: Now,
        topic: &str,
        payload: &[u8],
        retained: bool,
        out: &mut Vec<Action>,
    ) {
        let Some(suffix) = topic.strip_prefix(&self.cmd_prefix) else {
            out.push(Action::Log(Log::IgnoredTopic {
                topic: topic.to_string(),
            }));
            return;
        };
        self.counters.commands += 1;
        if retained {
            // A retained command was left on the broker by an earlier session: obeying it
            // on connect would replay an old operator's action (a `mode auto` that drives off,
            // a `estop release`). Commands are live actions only (interfaces.md, "MQTT").
            self.reject(now, topic, RETAINED_REFUSED, out);
            return;
        }
        match decode(suffix, payload, &self.ctx) {
            Ok(cmd) => self.deliver(now, topic, cmd, out),
            Err(r) => self.reject(now, topic, &r.to_string(), out),
        }
    }

    /// The daemon's channel has room again (`set_daemon_room` says how much): the held urgent
    /// inputs go, oldest first.
    pub fn on_daemon_ready(&mut self, out: &mut Vec<Action>) {
        self.flush_urgent(out);
    }

    /// The daemon's channel was full after all for these `Deliver`s (another sender took the
    /// room): the urgent ones wait again, ahead of the ones still held; a command is rejected
    /// as busy, as if there had been no room.
    pub fn on_daemon_full(
        &mut self,
        now: Now,
        refused: impl IntoIterator<Item = RemoteInput>,
        out: &mut Vec<Action>,
    ) {
        self.daemon_room = 0;
        let mut held = VecDeque::with_capacity(URGENT_MAX);
        for input in refused {
            if input.is_urgent() {
                hold_urgent(&mut held, input);
            } else {
                self.counters.busy += 1;
                let topic = std::mem::take(&mut self.last_command_topic);
                self.reject(now, &topic, &self.busy_full_reason(), out);
                self.last_command_topic = topic;
            }
        }
        for input in self.urgent.drain(..) {
            hold_urgent(&mut held, input);
        }
        self.urgent = held;
    }

    /// One of the controller's events: published while connected, else kept (the latest
    /// `OFFLINE_EVENTS`) until the next connect.
    pub fn on_event(&mut self, event: Event, out: &mut Vec<Action>) {
        if self.connected {
            self.publish_event(&event, out);
            return;
        }
        if self.offline_events.len() == OFFLINE_EVENTS {
            self.offline_events.pop_front();
            self.counters.events_dropped_offline += 1;
        }
        self.offline_events.push_back(event);
    }

    /// The link fell behind the controller's events and lost `lost` of them.
    pub fn on_events_lagged(&mut self, lost: u64, out: &mut Vec<Action>) {
        self.counters.events_lagged += lost;
        out.push(Action::Log(Log::EventsLagged { lost }));
    }

    /// The daemon has a new snapshot: its position feeds the route, online or not.
    pub fn on_telemetry_changed(&mut self, snapshot: Option<&Telemetry>) {
        if let Some(p) = snapshot.and_then(Telemetry::position) {
            self.route.record(p);
        }
    }

    /// Time for a `telemetry` message: the latest snapshot, only while connected (dropped,
    /// never queued, while offline).
    pub fn on_telemetry_tick(&mut self, snapshot: Option<&Telemetry>, out: &mut Vec<Action>) {
        let Some(telemetry) = snapshot else { return };
        if !self.connected {
            return;
        }
        self.seq += 1;
        out.push(Action::Publish {
            topic_suffix: "telemetry",
            qos: Qos::AtMostOnce,
            retain: false,
            payload: TelemetryMessage {
                seq: self.seq,
                telemetry,
            }
            .to_json(),
        });
    }

    /// Time for a `route` message: only while connected, and only once there is a route.
    pub fn on_route_tick(&mut self, now: Now, out: &mut Vec<Action>) {
        if !self.connected {
            return;
        }
        let points = self.route.points();
        if points.is_empty() {
            return;
        }
        out.push(Action::Publish {
            topic_suffix: "route",
            qos: Qos::AtLeastOnce,
            retain: false,
            payload: RouteMessage::new(now.clock_ms, &points).to_json(),
        });
    }

    /// The shell could not queue the subscription: `tick` asks again.
    pub fn on_subscribe_failed(&mut self) {
        self.need_subscribe = true;
    }

    /// The shell dropped a publish (the client's queue was full).
    pub fn on_publish_dropped(&mut self, topic_suffix: &'static str, out: &mut Vec<Action>) {
        self.counters.publishes_dropped += 1;
        // Logged at 1, 2, 4, 8, ...: a slow broker must not flood the log too.
        if self.counters.publishes_dropped.is_power_of_two() {
            out.push(Action::Log(Log::PublishQueueFull {
                dropped: self.counters.publishes_dropped,
                topic_suffix,
            }));
        }
    }

    /// Housekeeping, a few times a second: a subscription not queued yet, urgent inputs
    /// still waiting, the summary of throttled rejections.
    pub fn tick(&mut self, now: Now, out: &mut Vec<Action>) {
        self.subscribe(out);
        self.flush_urgent(out);
        if let Some(summary) = self.throttle.summary(now.instant) {
            out.push(Action::Log(Log::RejectedSummary {
                summary: summary.clone(),
            }));
            if self.connected {
                self.publish_rejection(now, summary, out);
            }
        }
    }

    /// Clean exit: `offline` (retained) then disconnect, if connected. The link is down after.
    pub fn close(&mut self, out: &mut Vec<Action>) {
        if !self.connected {
            // Nobody to tell: the broker has published the will already, or never had us.
            return;
        }
        self.connected = false;
        out.push(Action::Publish {
            topic_suffix: "status",
            qos: Qos::AtLeastOnce,
            retain: true,
            payload: Status::new(LinkState::Offline).to_json(),
        });
        out.push(Action::Disconnect);
    }

    fn subscribe(&mut self, out: &mut Vec<Action>) {
        if !self.need_subscribe || !self.connected {
            return;
        }
        self.need_subscribe = false;
        out.push(Action::Subscribe {
            topic_suffix: "cmd/#",
            qos: Qos::AtLeastOnce,
        });
    }

    fn deliver(&mut self, now: Now, topic: &str, cmd: Command, out: &mut Vec<Action>) {
        self.flush_urgent(out);
        if cmd == Command::EstopEngage {
            // The motors first, then the control loop's bookkeeping.
            out.push(Action::EngageEstop);
            self.urgent_input(RemoteInput::Command(cmd), out);
            return;
        }
        if !self.urgent.is_empty() {
            // Nothing overtakes a waiting e-stop or link change.
            self.counters.busy += 1;
            self.reject(
                now,
                topic,
                "controller busy: e-stop or link change still waiting for the control loop",
                out,
            );
            return;
        }
        if self.daemon_room == 0 {
            self.counters.busy += 1;
            self.reject(now, topic, &self.busy_full_reason(), out);
            return;
        }
        self.last_command_topic.clear();
        self.last_command_topic.push_str(topic);
        self.push_deliver(RemoteInput::Command(cmd), out);
    }

    fn busy_full_reason(&self) -> String {
        format!(
            "controller busy: {} commands already waiting",
            self.inbox_capacity
        )
    }

    /// Delivers an input that must not be lost, or holds it until there is room.
    fn urgent_input(&mut self, input: RemoteInput, out: &mut Vec<Action>) {
        self.flush_urgent(out);
        if self.urgent.is_empty() && self.daemon_room > 0 {
            self.push_deliver(input, out);
        } else {
            hold_urgent(&mut self.urgent, input);
        }
    }

    fn flush_urgent(&mut self, out: &mut Vec<Action>) {
        while self.daemon_room > 0 {
            let Some(input) = self.urgent.pop_front() else {
                return;
            };
            self.push_deliver(input, out);
        }
    }

    fn push_deliver(&mut self, input: RemoteInput, out: &mut Vec<Action>) {
        self.daemon_room = self.daemon_room.saturating_sub(1);
        out.push(Action::Deliver(input));
    }

    fn reject(&mut self, now: Now, topic: &str, reason: &str, out: &mut Vec<Action>) {
        self.counters.rejected += 1;
        let detail = format!(
            "{}: {reason}",
            topic.strip_prefix(&self.topic_prefix).unwrap_or(topic)
        );
        if self.throttle.allow(now.instant, &detail) {
            out.push(Action::Log(Log::Rejected {
                topic: topic.to_string(),
                reason: reason.to_string(),
            }));
            self.publish_rejection(now, detail, out);
        }
    }

    fn publish_rejection(&mut self, now: Now, detail: String, out: &mut Vec<Action>) {
        let e = Event {
            t_ms: now.clock_ms,
            kind: EventKind::CommandRejected,
            detail,
        };
        self.publish_event(&e, out);
    }

    fn publish_event(&mut self, event: &Event, out: &mut Vec<Action>) {
        out.push(Action::Publish {
            topic_suffix: "events",
            qos: Qos::AtLeastOnce,
            retain: false,
            payload: event_json(event),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::controller::Limits;
    use crate::control::{LatLon, LocalFrame, Mode};
    use serde_json::Value;
    use RemoteInput::{LinkDown, LinkUp};

    const ESTOP: RemoteInput = RemoteInput::Command(Command::EstopEngage);
    const HOLD: RemoteInput = RemoteInput::Command(Command::SetMode(Mode::Hold));
    const BUSY_URGENT: &str =
        "controller busy: e-stop or link change still waiting for the control loop";

    /// The machine as the shell drives it, with a bounded daemon inbox the test empties.
    struct Rig {
        machine: LinkMachine,
        t0: Instant,
        elapsed_ms: u64,
        inbox: VecDeque<RemoteInput>,
        inbox_capacity: usize,
    }

    impl Rig {
        fn new(inbox_capacity: usize) -> Self {
            let t0 = Instant::now();
            let config = LinkConfig {
                robot_id: "r1".into(),
                reconnect_min_ms: 100,
                reconnect_max_ms: 1000,
                inbox_capacity,
            };
            let ctx = DecodeContext::new(LocalFrame::new(LatLon::new(0.0, 0.0)), Limits::default());
            Self {
                machine: LinkMachine::new(config, ctx, t0),
                t0,
                elapsed_ms: 0,
                inbox: VecDeque::new(),
                inbox_capacity,
            }
        }

        fn now(&self) -> Now {
            Now {
                instant: self.t0 + Duration::from_millis(self.elapsed_ms),
                clock_ms: 1_700_000_000_000 + self.elapsed_ms,
            }
        }

        fn advance_ms(&mut self, ms: u64) {
            self.elapsed_ms += ms;
        }

        /// One input, as the shell feeds it: the room first, then the deliveries land in the
        /// inbox (never more than it holds: the machine must not over-deliver).
        fn feed(
            &mut self,
            input: impl FnOnce(&mut LinkMachine, Now, &mut Vec<Action>),
        ) -> Vec<Action> {
            let now = self.now();
            let mut out = Vec::new();
            self.machine
                .set_daemon_room(self.inbox_capacity - self.inbox.len());
            input(&mut self.machine, now, &mut out);
            for input in delivered(&out) {
                assert!(
                    self.inbox.len() < self.inbox_capacity,
                    "delivered into a full inbox"
                );
                self.inbox.push_back(input);
            }
            out
        }

        fn connect(&mut self) -> Vec<Action> {
            self.feed(|m, _, out| m.on_connected(out))
        }

        fn lose(&mut self) -> Vec<Action> {
            self.feed(|m, _, out| m.on_disconnected("connection reset", out))
        }

        fn command(&mut self, suffix: &str, payload: &str) -> Vec<Action> {
            self.message(suffix, payload, false)
        }

        fn message(&mut self, suffix: &str, payload: &str, retained: bool) -> Vec<Action> {
            let topic = format!("odbot/r1/cmd/{suffix}");
            self.feed(|m, now, out| m.on_message(now, &topic, payload.as_bytes(), retained, out))
        }

        fn tick(&mut self) -> Vec<Action> {
            self.feed(|m, now, out| m.tick(now, out))
        }

        /// The control loop reads `n` inputs, then the shell's `reserve` wakes the machine.
        fn daemon_takes(&mut self, n: usize) -> Vec<RemoteInput> {
            let taken = (0..n).filter_map(|_| self.inbox.pop_front()).collect();
            self.feed(|m, _, out| m.on_daemon_ready(out));
            taken
        }

        fn drain_inbox(&mut self) -> Vec<RemoteInput> {
            self.inbox.drain(..).collect()
        }
    }

    fn delivered(actions: &[Action]) -> Vec<RemoteInput> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Deliver(i) => Some(i.clone()),
                _ => None,
            })
            .collect()
    }

    /// The JSON payloads published on `suffix`, with their QoS and retain flag.
    fn published(actions: &[Action], suffix: &str) -> Vec<(Value, Qos, bool)> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Publish {
                    topic_suffix,
                    qos,
                    retain,
                    payload,
                } if *topic_suffix == suffix => {
                    let v = serde_json::from_slice(payload).unwrap_or(Value::Null);
                    Some((v, *qos, *retain))
                }
                _ => None,
            })
            .collect()
    }

    /// The `detail` of every `command_rejected` published.
    fn rejections(actions: &[Action]) -> Vec<String> {
        published(actions, "events")
            .into_iter()
            .filter(|(v, _, _)| v["kind"] == "command_rejected")
            .map(|(v, _, _)| v["detail"].as_str().unwrap_or_default().to_string())
            .collect()
    }

    fn reconnect_delays_ms(actions: &[Action]) -> Vec<u64> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Reconnect { after } => Some(after.as_millis() as u64),
                _ => None,
            })
            .collect()
    }

    fn status_states(actions: &[Action]) -> Vec<String> {
        published(actions, "status")
            .into_iter()
            .map(|(v, qos, retain)| {
                assert_eq!(
                    (qos, retain),
                    (Qos::AtLeastOnce, true),
                    "status is retained, QoS 1"
                );
                v["state"].as_str().unwrap_or_default().to_string()
            })
            .collect()
    }

    fn fix_at(lat: f64, lon: f64) -> Telemetry {
        let mut t = Telemetry::unknown(0, Mode::Auto);
        t.lat = Some(lat);
        t.lon = Some(lon);
        t
    }

    #[test]
    fn reconnect_delay_doubles_to_the_maximum_and_starts_over_after_a_connect() {
        let mut rig = Rig::new(8);
        let delays: Vec<u64> = (0..6)
            .flat_map(|_| reconnect_delays_ms(&rig.lose()))
            .collect();
        assert_eq!(delays, [100, 200, 400, 800, 1000, 1000]);
        rig.connect();
        let delays: Vec<u64> = (0..2)
            .flat_map(|_| reconnect_delays_ms(&rig.lose()))
            .collect();
        assert_eq!(
            delays,
            [100, 200],
            "a broker that was reachable is retried quickly"
        );
    }

    #[test]
    fn a_flood_of_bad_commands_reports_a_burst_then_one_summary() {
        let mut rig = Rig::new(8);
        rig.connect();
        let mut flood = Vec::new();
        for i in 0..1000 {
            flood.extend(rig.command("drive", &format!("{{\"speed_mps\": {i}")));
        }
        let warnings = flood
            .iter()
            .filter(|a| matches!(a, Action::Log(Log::Rejected { .. })))
            .count();
        assert_eq!(warnings, 20, "the log is not flooded");
        assert_eq!(
            rejections(&flood).len(),
            20,
            "the operator's broker is not flooded"
        );
        assert!(delivered(&flood).is_empty());
        assert_eq!(
            rig.machine.counters().rejected,
            1000,
            "every one is counted"
        );
        assert!(
            rejections(&rig.tick()).is_empty(),
            "no token for the summary yet"
        );
        rig.advance_ms(100);
        let after = rig.tick();
        let summary = rejections(&after);
        assert_eq!(summary.len(), 1, "{after:?}");
        assert!(
            summary[0].starts_with("980 more commands rejected"),
            "{}",
            summary[0]
        );
        assert!(
            summary[0].contains("cmd/drive: malformed JSON"),
            "{}",
            summary[0]
        );
        assert!(after
            .iter()
            .any(|a| matches!(a, Action::Log(Log::RejectedSummary { .. }))));
        rig.advance_ms(1000);
        assert!(rejections(&rig.tick()).is_empty(), "summed up once");
    }

    #[test]
    fn an_estop_reaches_the_motors_at_once_and_waits_in_order_while_the_daemon_is_full() {
        let mut rig = Rig::new(2);
        rig.connect();
        rig.command("mode", "hold");
        assert_eq!(
            rig.inbox,
            [LinkUp, HOLD],
            "the control loop is stalled: inbox full"
        );

        let estop = rig.command("estop", "engage");
        assert_eq!(
            estop.first(),
            Some(&Action::EngageEstop),
            "motors first: {estop:?}"
        );
        assert!(delivered(&estop).is_empty());
        assert!(rig.machine.holds_urgent());
        assert!(delivered(&rig.lose()).is_empty(), "the link loss waits too");
        let drive = rig.command("drive", r#"{"speed_mps":0.5,"steer_deg":0}"#);
        assert!(
            delivered(&drive).is_empty(),
            "a drive must not overtake them"
        );
        assert_eq!(rejections(&drive), [format!("cmd/drive: {BUSY_URGENT}")]);

        let mut received = rig.daemon_takes(1);
        assert_eq!(rig.inbox, [HOLD, ESTOP], "one slot: the e-stop takes it");
        // Nothing overtakes the link loss still waiting.
        let mode = rig.command("mode", "auto");
        assert_eq!(rejections(&mode), [format!("cmd/mode: {BUSY_URGENT}")]);
        received.extend(rig.daemon_takes(2));
        received.extend(rig.drain_inbox());
        assert_eq!(
            received,
            [LinkUp, HOLD, ESTOP, LinkDown],
            "in the order they happened"
        );
        assert!(!rig.machine.holds_urgent());
        assert_eq!(
            delivered(&rig.command("mode", "hold")),
            [HOLD],
            "commands flow again"
        );
    }

    #[test]
    fn a_command_for_a_full_daemon_is_rejected_as_busy_not_queued() {
        let mut rig = Rig::new(1);
        rig.connect();
        let mode = rig.command("mode", "hold");
        assert!(delivered(&mode).is_empty());
        assert_eq!(
            rejections(&mode),
            ["cmd/mode: controller busy: 1 commands already waiting"]
        );
        assert_eq!(rig.machine.counters().busy, 1);
        assert!(
            !rig.machine.holds_urgent(),
            "an ordinary command is dropped, not held"
        );
    }

    #[test]
    fn a_delivery_another_sender_took_the_room_of_is_held_again_not_lost() {
        let mut rig = Rig::new(4);
        rig.connect();
        rig.drain_inbox();
        // The shell found the channel full after all (the daemon's hook forwarder won).
        let estop = rig.command("estop", "engage");
        let mut out = Vec::new();
        rig.machine
            .on_daemon_full(rig.now(), delivered(&estop), &mut out);
        rig.inbox.clear();
        assert!(rig.machine.holds_urgent(), "the e-stop waits for room");
        let auto = rig.command("mode", "auto");
        let auto_cmd = RemoteInput::Command(Command::SetMode(Mode::Auto));
        assert_eq!(delivered(&auto), [ESTOP, auto_cmd], "the e-stop goes first");
        // Both refused: the e-stop is held again, the command rejected as busy, by its topic.
        let mut out = Vec::new();
        rig.machine
            .on_daemon_full(rig.now(), delivered(&auto), &mut out);
        rig.inbox.clear();
        assert!(rig.machine.holds_urgent(), "refused again: still held");
        assert_eq!(
            rejections(&out),
            ["cmd/mode: controller busy: 4 commands already waiting"]
        );
        assert!(delivered(&out).is_empty());
        let drive = rig.command("drive", r#"{"speed_mps":0.5,"steer_deg":0}"#);
        assert_eq!(delivered(&drive).first(), Some(&ESTOP));
    }

    #[test]
    fn a_retained_command_is_refused_with_command_rejected_and_never_delivered() {
        let mut rig = Rig::new(8);
        rig.connect();
        rig.drain_inbox();
        // What an earlier operator session left on the broker, delivered on subscribing.
        let mut actions = Vec::new();
        for (suffix, payload) in [
            ("mode", "auto"),
            ("estop", "release"),
            ("estop", "engage"),
            ("drive", r#"{"speed_mps":1.0,"steer_deg":0.0}"#),
        ] {
            actions.extend(rig.message(suffix, payload, true));
        }
        assert!(
            delivered(&actions).is_empty(),
            "no retained command reaches the daemon"
        );
        assert!(!actions.contains(&Action::EngageEstop), "nor the motors");
        let details = rejections(&actions);
        assert_eq!(details.len(), 4);
        assert_eq!(details[0], format!("cmd/mode: {RETAINED_REFUSED}"));
        // The same command sent live is obeyed.
        assert_eq!(
            delivered(&rig.message("estop", "release", false)),
            [RemoteInput::Command(Command::EstopRelease)]
        );
    }

    #[test]
    fn link_up_and_down_reach_the_daemon_once_per_transition() {
        let mut rig = Rig::new(8);
        let mut actions = Vec::new();
        for _ in 0..3 {
            actions.extend(rig.lose());
        }
        assert!(
            delivered(&actions).is_empty(),
            "no LinkDown before the first LinkUp"
        );
        assert!(delivered(&rig.connect()) == [LinkUp]);
        let lost = rig.lose();
        assert_eq!(delivered(&lost), [LinkDown]);
        assert!(lost
            .iter()
            .any(|a| matches!(a, Action::Log(Log::Lost { .. }))));
        let mut retries = Vec::new();
        for _ in 0..5 {
            retries.extend(rig.lose());
        }
        assert!(
            delivered(&retries).is_empty(),
            "failed reconnects are not new losses"
        );
        assert!(!retries
            .iter()
            .any(|a| matches!(a, Action::Log(Log::Lost { .. }))));
        assert_eq!(delivered(&rig.connect()), [LinkUp]);
        assert_eq!(rig.drain_inbox(), [LinkUp, LinkDown, LinkUp]);
    }

    #[test]
    fn telemetry_and_route_are_dropped_while_offline_not_queued() {
        let mut rig = Rig::new(8);
        let snapshot = fix_at(52.0, 4.0);
        // Positions still feed the route while offline.
        rig.machine.on_telemetry_changed(Some(&snapshot));
        let mut offline = Vec::new();
        for _ in 0..5 {
            rig.machine.on_telemetry_tick(Some(&snapshot), &mut offline);
            rig.machine.on_route_tick(rig.now(), &mut offline);
        }
        assert!(offline.is_empty(), "{offline:?}");
        let connected = rig.connect();
        assert!(
            published(&connected, "telemetry").is_empty(),
            "no backlog on connect"
        );
        assert!(published(&connected, "route").is_empty());

        let mut online = Vec::new();
        rig.machine.on_telemetry_tick(Some(&snapshot), &mut online);
        let telemetry = published(&online, "telemetry");
        assert_eq!(telemetry.len(), 1);
        let (msg, qos, retain) = &telemetry[0];
        assert_eq!((*qos, *retain), (Qos::AtMostOnce, false));
        assert_eq!(
            msg["seq"], 1,
            "offline ticks do not count: no gap is reported"
        );
        rig.machine.on_route_tick(rig.now(), &mut online);
        let route = published(&online, "route");
        assert_eq!(route.len(), 1);
        assert_eq!(
            route[0].0["points"][0][0], 52.0,
            "the position seen while offline"
        );

        rig.lose();
        let mut again = Vec::new();
        rig.machine.on_telemetry_tick(Some(&snapshot), &mut again);
        rig.machine.on_route_tick(rig.now(), &mut again);
        assert!(again.is_empty(), "dropped after a loss too: {again:?}");
    }

    #[test]
    fn telemetry_waits_for_the_first_snapshot_and_route_for_the_first_position() {
        let mut rig = Rig::new(8);
        rig.connect();
        let mut out = Vec::new();
        rig.machine.on_telemetry_tick(None, &mut out);
        rig.machine.on_route_tick(rig.now(), &mut out);
        assert!(out.is_empty(), "{out:?}");
    }

    #[test]
    fn every_connect_subscribes_to_commands_and_says_online() {
        let mut rig = Rig::new(8);
        for _ in 0..2 {
            let connected = rig.connect();
            assert!(connected.contains(&Action::Subscribe {
                topic_suffix: "cmd/#",
                qos: Qos::AtLeastOnce,
            }));
            assert_eq!(status_states(&connected), ["online"]);
            rig.lose();
        }
    }

    #[test]
    fn a_subscription_not_queued_is_retried_by_tick_until_it_is() {
        let mut rig = Rig::new(8);
        rig.connect();
        rig.machine.on_subscribe_failed();
        let subscribes = |a: &[Action]| {
            a.iter()
                .filter(|a| matches!(a, Action::Subscribe { .. }))
                .count()
        };
        assert_eq!(subscribes(&rig.tick()), 1);
        assert_eq!(subscribes(&rig.tick()), 0, "once it is queued");
        rig.machine.on_subscribe_failed();
        rig.lose();
        assert_eq!(subscribes(&rig.tick()), 0, "not while offline");
        assert_eq!(subscribes(&rig.connect()), 1);
    }

    #[test]
    fn close_says_offline_then_disconnects_and_publishes_nothing_after() {
        let mut rig = Rig::new(8);
        rig.connect();
        let mut out = Vec::new();
        rig.machine.close(&mut out);
        assert_eq!(status_states(&out), ["offline"]);
        assert_eq!(out.len(), 2, "{out:?}");
        assert_eq!(
            out.last(),
            Some(&Action::Disconnect),
            "offline is sent first"
        );
        let mut after = Vec::new();
        rig.machine
            .on_telemetry_tick(Some(&fix_at(52.0, 4.0)), &mut after);
        assert!(after.is_empty());

        // Never connected: nothing to say, the will (or nothing) covers it.
        let mut never = Rig::new(8);
        let mut out = Vec::new();
        never.machine.close(&mut out);
        assert!(out.is_empty(), "{out:?}");
    }

    #[test]
    fn events_while_offline_keep_the_latest_and_go_out_in_order_after_reconnect() {
        let mut rig = Rig::new(8);
        let mut out = Vec::new();
        for i in 0..OFFLINE_EVENTS + 36 {
            let event = Event {
                t_ms: i as u64,
                kind: EventKind::WaypointReached,
                detail: format!("e{i}"),
            };
            rig.machine.on_event(event, &mut out);
        }
        assert!(out.is_empty(), "nothing is published offline");
        assert_eq!(rig.machine.counters().events_dropped_offline, 36);
        let events = published(&rig.connect(), "events");
        assert_eq!(events.len(), OFFLINE_EVENTS);
        assert_eq!(events[0].0["detail"], "e36", "the oldest are dropped");
        assert_eq!(events[OFFLINE_EVENTS - 1].0["detail"], "e99");
        let mut live = Vec::new();
        let event = Event {
            t_ms: 1,
            kind: EventKind::Fault,
            detail: "motor".into(),
        };
        rig.machine.on_event(event, &mut live);
        assert_eq!(
            published(&live, "events").len(),
            1,
            "published at once online"
        );
    }

    #[test]
    fn a_full_publish_queue_is_logged_at_powers_of_two() {
        let mut rig = Rig::new(8);
        let mut out = Vec::new();
        for _ in 0..9 {
            rig.machine.on_publish_dropped("telemetry", &mut out);
        }
        let logged: Vec<u64> = out
            .iter()
            .filter_map(|a| match a {
                Action::Log(Log::PublishQueueFull { dropped, .. }) => Some(*dropped),
                _ => None,
            })
            .collect();
        assert_eq!(logged, [1, 2, 4, 8]);
        assert_eq!(rig.machine.counters().publishes_dropped, 9);
    }
}
