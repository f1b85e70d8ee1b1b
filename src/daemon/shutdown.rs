//! Shutdown: the stop first, then the teardown (`Teardown::finish`): every thread and tokio
//! task the daemon started (tracked by name in `tasks::Tracked`) is awaited against one
//! deadline once the daemon has been cancelled, so nothing (the MQTT link's `offline`
//! status, the decision log's last lines) is cut off by the runtime's drop.

use super::control_loop::ControlLoop;
use super::stats::Stats;
use super::tasks::Supervisor;
use super::{DaemonError, Outcome, Report};
use crate::control::MotorCommand;
use crate::io::clock::Clock;
use crate::io::sim::SimWorld;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

/// How long shutdown waits for the motor task to write the stop before it cancels it.
const MOTOR_STOP_WAIT: Duration = Duration::from_millis(100);
/// One deadline for every task and thread to end after the cancel (the MQTT link's clean
/// close takes at most `mqtt::CLOSE_TIMEOUT` of it).
const SHUTDOWN_TIMEOUT: Duration = Duration::from_secs(2);

/// What shutdown needs besides the control loop's outputs (the wiring builds it).
pub(super) struct Teardown {
    pub clock: Clock,
    pub stats: Arc<Stats>,
    /// Cancels every task and thread the daemon started.
    pub cancel: CancellationToken,
    pub supervisor: Supervisor,
    pub sim: Option<Arc<SimWorld>>,
}

impl Teardown {
    /// Commands a stop and waits (`MOTOR_STOP_WAIT` at most) until the motor task has
    /// written it, then cancels every task and awaits every thread and task
    /// (`SHUTDOWN_TIMEOUT` for all), and reports the run.
    pub async fn finish(
        self,
        outcome: Result<Outcome, DaemonError>,
        control: &mut ControlLoop<'_>,
    ) -> Result<Report, DaemonError> {
        let stats = &self.stats;
        control.motor.send_replace(MotorCommand::STOP);
        if let Err(e) = control.notifier.stopping() {
            tracing::warn!(error = %e, "systemd notify (STOPPING) failed");
        }
        match &outcome {
            Ok(o) => tracing::info!(reason = ?o, "shutting down: motors stopped"),
            Err(e) => tracing::error!(error = %e, "shutting down after a failure: motors stopped"),
        }
        // Cancel once the motor task has written the stop while it still runs its loop (it
        // wakes on the changed command), or after a short wait when the link is down; it
        // sends a stop again as its last sentence either way.
        let stop_deadline = Instant::now() + MOTOR_STOP_WAIT;
        while !stats.motor.stopped() && Instant::now() < stop_deadline {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        if !stats.motor.stopped() {
            tracing::warn!(
                wait_ms = MOTOR_STOP_WAIT.as_millis() as u64,
                "the motor task has not written the stop yet; cancelling (it sends a final stop)"
            );
        }
        self.cancel.cancel();
        // The decision-log writer ends, flushed, when its queue's last sender goes.
        drop(control.trace_log.take());
        // Every task and thread, the MQTT link's `offline` and DISCONNECT included, before
        // the runtime that `odbot run` built is dropped.
        self.supervisor.into_tracked().join(SHUTDOWN_TIMEOUT).await;
        let sim = self.sim.as_ref().map(|s| s.outcome(self.clock.now_ms()));
        if let Some(o) = sim {
            tracing::info!(
                x_m = o.position.x_m,
                y_m = o.position.y_m,
                collided = o.collided,
                min_clearance_m = o.min_clearance_m,
                path_length_m = o.path_length_m,
                "simulated run"
            );
            if o.collided && matches!(outcome, Ok(Outcome::MissionComplete)) {
                tracing::warn!(
                    "the mission completed, but the robot touched an obstacle on the way"
                );
            }
        }
        let latency = stats.latency();
        if let Some(l) = latency {
            tracing::info!(
                frames = l.count,
                p50_ms = l.p50_ms,
                p99_ms = l.p99_ms,
                max_ms = l.max_ms,
                "capture-to-command latency (last 1024 frames)"
            );
        }
        outcome.map(|outcome| Report {
            outcome,
            sim,
            latency,
        })
    }
}
