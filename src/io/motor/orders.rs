//! The hand-over to the motor thread: the control loop's latest command, and the e-stop latch
//! that the e-stop sources engage directly.
//!
//! Both sit behind one lock and one condition variable, and the motor thread waits on nothing
//! else (no tokio channel or timer), so neither a stalled control loop nor a starved runtime
//! can delay its period, its freshness failsafe or an e-stop. An e-stop source (the MQTT link,
//! the operator hook) engages the latch and wakes the motor thread, which writes a stop at once
//! and then sends nothing but stops while the latch holds, whatever the control loop commands.
//!
//! The control loop still receives the e-stop as a command and does its bookkeeping (mode,
//! latch file, events). It alone releases the latch, once the core has left `estop`, and only
//! when no engagement has happened since the last e-stop it took (the engagement count): a
//! release can never clear an e-stop that the core has not seen yet.

use crate::control::MotorCommand;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

#[derive(Debug)]
struct State {
    command: MotorCommand,
    /// Bumped by every hand-over, changed or not: the motor thread's freshness.
    handovers: u64,
    estop: bool,
    /// Bumped by every engagement.
    engagements: u64,
    closed: bool,
}

#[derive(Debug)]
struct Shared {
    state: Mutex<State>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The state is plain values, valid after any panic of a holder.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn update(&self, f: impl FnOnce(&mut State)) {
        f(&mut self.lock());
        self.wake.notify_all();
    }
}

/// The control loop's end: a command at every tick.
#[derive(Clone, Debug)]
pub struct Orders(Arc<Shared>);

impl Orders {
    /// Hands over `command` (the latest wins) and wakes the motor thread.
    pub fn send_replace(&self, command: MotorCommand) {
        self.0.update(|s| {
            s.command = command;
            s.handovers = s.handovers.wrapping_add(1);
        });
    }

    /// Ends the motor thread's wait for good (shutdown).
    pub fn close(&self) {
        self.0.update(|s| s.closed = true);
    }
}

/// The e-stop latch, shared by every e-stop source, the control loop and the motor thread.
#[derive(Clone, Debug)]
pub struct EstopLatch(Arc<Shared>);

impl EstopLatch {
    /// Engages the latch and wakes the motor thread.
    pub fn engage(&self) {
        self.0.update(|s| {
            s.estop = true;
            s.engagements = s.engagements.wrapping_add(1);
        });
    }

    pub fn is_engaged(&self) -> bool {
        self.0.lock().estop
    }

    /// How many engagements there have been.
    pub fn engagements(&self) -> u64 {
        self.0.lock().engagements
    }

    /// Releases the latch unless it was engaged again after the `seen`th engagement; true
    /// when the latch is now released.
    fn release(&self, seen: u64) -> bool {
        let mut s = self.0.lock();
        if s.engagements == seen {
            s.estop = false;
        }
        !s.estop
    }
}

/// The control loop's side of the latch: engages it when the core is in `estop` (the e-stop
/// restored from the latch file, an e-stop that came another way) and releases it when the
/// core has left `estop` and has taken every engagement.
#[derive(Debug)]
pub struct LatchFollower {
    latch: EstopLatch,
    /// The engagement count when the loop last took an e-stop command.
    seen: u64,
}

impl LatchFollower {
    pub fn new(latch: EstopLatch) -> Self {
        let seen = latch.engagements();
        Self { latch, seen }
    }

    /// The loop took an e-stop command: every engagement until now is in the core.
    pub fn taken(&mut self) {
        self.seen = self.latch.engagements();
    }

    /// After a tick: the latch follows the core's mode. Returns `Some(engaged)` when the
    /// latch changed.
    pub fn follow(&mut self, estop_mode: bool) -> Option<bool> {
        let engaged = self.latch.is_engaged();
        if estop_mode && !engaged {
            self.latch.engage();
            self.seen = self.latch.engagements();
            return Some(true);
        }
        if !estop_mode && engaged && self.latch.release(self.seen) {
            return Some(false);
        }
        None
    }
}

/// What the motor thread found when it woke.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wake {
    /// The latest command.
    pub command: MotorCommand,
    /// The control loop handed over a command since the last wake.
    pub fresh: bool,
    /// The e-stop latch is engaged.
    pub estop: bool,
    /// Shutdown: no more commands.
    pub closed: bool,
}

/// The motor thread's end.
#[derive(Debug)]
pub struct OrderInbox {
    shared: Arc<Shared>,
    handovers: u64,
    engagements: u64,
}

impl OrderInbox {
    /// Waits until `deadline`, a hand-over, an engagement or the close, whichever comes first.
    pub fn wait_until(&mut self, deadline: Instant) -> Wake {
        let mut s = self.shared.lock();
        loop {
            let news =
                s.closed || s.handovers != self.handovers || s.engagements != self.engagements;
            let now = Instant::now();
            if news || now >= deadline {
                break;
            }
            s = match self.shared.wake.wait_timeout(s, deadline - now) {
                Ok((g, _)) => g,
                Err(p) => p.into_inner().0,
            };
        }
        let wake = Wake {
            command: s.command,
            fresh: s.handovers != self.handovers,
            estop: s.estop,
            closed: s.closed,
        };
        self.handovers = s.handovers;
        self.engagements = s.engagements;
        wake
    }

    /// A handle that can close this inbox (the motor thread's cancel watcher).
    pub fn closer(&self) -> Orders {
        Orders(self.shared.clone())
    }
}

/// A new hand-over: a stop as the first command, the latch released.
pub fn channel() -> (Orders, EstopLatch, OrderInbox) {
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            command: MotorCommand::STOP,
            handovers: 0,
            estop: false,
            engagements: 0,
            closed: false,
        }),
        wake: Condvar::new(),
    });
    (
        Orders(shared.clone()),
        EstopLatch(shared.clone()),
        OrderInbox {
            shared,
            handovers: 0,
            engagements: 0,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    const DRIVE: MotorCommand = MotorCommand {
        speed_mps: 0.5,
        steer_deg: 0.0,
    };

    #[test]
    fn an_engagement_wakes_the_motor_thread_at_once_from_another_thread() {
        let (_orders, latch, mut inbox) = channel();
        let t0 = Instant::now();
        let engager = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            latch.engage();
        });
        let w = inbox.wait_until(t0 + Duration::from_secs(5));
        let waited = t0.elapsed();
        engager.join().expect("engager");
        assert!(w.estop && !w.fresh && !w.closed, "{w:?}");
        assert!(waited < Duration::from_secs(1), "woke after {waited:?}");
    }

    #[test]
    fn a_handover_is_fresh_once_and_a_timeout_is_not() {
        let (orders, _latch, mut inbox) = channel();
        orders.send_replace(DRIVE);
        let w = inbox.wait_until(Instant::now());
        assert!(w.fresh && w.command == DRIVE, "{w:?}");
        let w = inbox.wait_until(Instant::now() + Duration::from_millis(20));
        assert!(!w.fresh && w.command == DRIVE, "{w:?}");
        orders.close();
        assert!(
            inbox
                .wait_until(Instant::now() + Duration::from_secs(5))
                .closed
        );
    }

    #[test]
    fn a_release_never_clears_an_engagement_the_loop_has_not_taken() {
        let (_orders, latch, _inbox) = channel();
        let mut loop_side = LatchFollower::new(latch.clone());
        // An e-stop, taken by the loop: the core goes to estop, the latch stays.
        latch.engage();
        loop_side.taken();
        assert_eq!(loop_side.follow(true), None);
        // The operator releases, but a second e-stop arrives before the loop takes it.
        latch.engage();
        assert_eq!(loop_side.follow(false), None, "not released");
        assert!(latch.is_engaged());
        // The loop takes it (estop again), then a release that nothing overtook.
        loop_side.taken();
        assert_eq!(loop_side.follow(true), None);
        assert_eq!(loop_side.follow(false), Some(false));
        assert!(!latch.is_engaged());
        // A core in estop that the latch has not heard of (restored at start) engages it.
        assert_eq!(loop_side.follow(true), Some(true));
        assert!(latch.is_engaged());
    }
}
