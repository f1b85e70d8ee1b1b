//! Shutdown: the stop first, then the teardown (`Teardown::finish`), and its bookkeeping:
//! every thread and tokio task the daemon starts, by name, awaited against one deadline once
//! the daemon has been cancelled (`Tracked`), so nothing (the MQTT link's `offline` status,
//! the decision log's last lines) is cut off by the runtime's drop.

use super::clock::Clock;
use super::control_loop::ControlLoop;
use super::sim::SimWorld;
use super::stats::Stats;
use super::tasks::Supervisor;
use super::{DaemonError, Outcome, Report};
use crate::control::MotorCommand;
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
        while !stats.motor_stopped() && Instant::now() < stop_deadline {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        if !stats.motor_stopped() {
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

/// How often a worker thread is checked for its end: a std thread cannot be awaited, and a
/// blocking join on the reactor would stall the tasks being awaited alongside it.
const THREAD_POLL: Duration = Duration::from_millis(5);

/// The daemon's threads and tasks, in start order.
#[derive(Default)]
pub(crate) struct Tracked {
    threads: Vec<(&'static str, std::thread::JoinHandle<()>)>,
    tasks: Vec<Task>,
}

struct Task {
    name: &'static str,
    /// What shutdown awaits (for a supervised task, its supervisor).
    handle: tokio::task::JoinHandle<()>,
    /// The task doing the work, aborted when it misses the deadline.
    work: tokio::task::AbortHandle,
}

impl Tracked {
    pub(crate) fn thread(&mut self, name: &'static str, handle: std::thread::JoinHandle<()>) {
        self.threads.push((name, handle));
    }

    /// A task awaited through `handle`; `work` is aborted if it misses the deadline.
    pub(crate) fn task(
        &mut self,
        name: &'static str,
        handle: tokio::task::JoinHandle<()>,
        work: tokio::task::AbortHandle,
    ) {
        self.tasks.push(Task { name, handle, work });
    }

    /// Waits until every task and thread has ended or `within` has passed (one deadline for
    /// all, counted from now). Logs each that missed it and returns their names; a late task
    /// is aborted, a late thread is left to the process exit.
    pub(crate) async fn join(self, within: Duration) -> Vec<&'static str> {
        let start = Instant::now();
        let deadline = start + within;
        let mut late = Vec::new();
        for mut t in self.tasks {
            let left = deadline.saturating_duration_since(Instant::now());
            match tokio::time::timeout(left, &mut t.handle).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::warn!(task = t.name, error = %e, "task ended abnormally"),
                Err(_) => {
                    tracing::warn!(
                        task = t.name,
                        within_ms = within.as_millis() as u64,
                        "task did not stop in time: aborted"
                    );
                    t.work.abort();
                    t.handle.abort();
                    late.push(t.name);
                }
            }
        }
        for (name, t) in self.threads {
            while !t.is_finished() && Instant::now() < deadline {
                tokio::time::sleep(THREAD_POLL).await;
            }
            if t.is_finished() {
                // Its panic, if any, already reached the supervisor through `WorkerExit`.
                let _ = t.join();
            } else {
                tracing::warn!(
                    thread = name,
                    within_ms = within.as_millis() as u64,
                    "thread did not stop in time"
                );
                late.push(name);
            }
        }
        tracing::debug!(
            took_ms = start.elapsed().as_millis() as u64,
            late = late.len(),
            "tasks and threads joined"
        );
        late
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn waits_for_finished_work_and_names_what_misses_the_deadline() {
        let mut t = Tracked::default();
        let quick = tokio::spawn(async { tokio::time::sleep(Duration::from_millis(20)).await });
        let quick_abort = quick.abort_handle();
        t.task("quick", quick, quick_abort);
        let stuck = tokio::spawn(std::future::pending::<()>());
        let stuck_abort = stuck.abort_handle();
        t.task("stuck", stuck, stuck_abort.clone());
        let worker = std::thread::spawn(|| std::thread::sleep(Duration::from_millis(30)));
        t.thread("worker", worker);
        let started = Instant::now();
        let late = t.join(Duration::from_millis(300)).await;
        let took = started.elapsed();
        assert_eq!(late, vec!["stuck"]);
        assert!(
            took >= Duration::from_millis(300),
            "waited the deadline: {took:?}"
        );
        assert!(
            took < Duration::from_secs(2),
            "one deadline for all: {took:?}"
        );
        let aborted_by = Instant::now() + Duration::from_secs(1);
        while !stuck_abort.is_finished() && Instant::now() < aborted_by {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(stuck_abort.is_finished(), "the late task was aborted");
    }
}
