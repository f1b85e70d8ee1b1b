//! Starting the daemon's threads and tasks under supervision: a panic in any of them reaches
//! the control loop as a [`WorkerExit`] (the daemon stops the motors and exits non-zero, so
//! systemd restarts it), and every one is tracked by name so that shutdown awaits it
//! ([`Tracked`]).

use super::DaemonError;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// A worker thread's or task's end, for the supervisor (the control loop).
pub(super) struct WorkerExit {
    pub name: &'static str,
    pub panicked: Option<String>,
}

/// Starts threads and tasks whose ends reach the supervisor, and tracks them for shutdown.
pub(super) struct Supervisor {
    exits: mpsc::UnboundedSender<WorkerExit>,
    tracked: Tracked,
}

impl Supervisor {
    /// The supervisor and the receiver of the ends it reports. The sender lives as long as
    /// the supervisor, so the receiver never closes while the daemon runs.
    pub fn new() -> (Self, mpsc::UnboundedReceiver<WorkerExit>) {
        let (exits, rx) = mpsc::unbounded_channel();
        (
            Self {
                exits,
                tracked: Tracked::default(),
            },
            rx,
        )
    }

    /// Starts the thread `name` running `f`; its panic is caught and reported.
    pub fn worker(
        &mut self,
        name: &'static str,
        f: impl FnOnce() + Send + 'static,
    ) -> Result<(), DaemonError> {
        let exits = self.exits.clone();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
                let panicked = r.err().map(|p| {
                    p.downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| p.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "unknown panic".into())
                });
                let _ = exits.send(WorkerExit { name, panicked });
            })
            .map_err(|e| DaemonError::Failed(format!("cannot start the {name} thread: {e}")))?;
        self.tracked.thread(name, thread);
        Ok(())
    }

    /// Spawns an async task whose panic reaches the supervisor like a thread's.
    pub fn task(
        &mut self,
        name: &'static str,
        f: impl std::future::Future<Output = ()> + Send + 'static,
    ) {
        let exits = self.exits.clone();
        let task = tokio::spawn(f);
        let work = task.abort_handle();
        let supervisor = tokio::spawn(async move {
            let panicked = match task.await {
                Err(e) if e.is_panic() => Some(format!("{e}")),
                _ => None,
            };
            let _ = exits.send(WorkerExit { name, panicked });
        });
        self.tracked.task(name, supervisor, work);
    }

    /// What shutdown awaits, for a task started without supervision (a plain forwarder whose
    /// end is no failure).
    pub fn tracked(&mut self) -> &mut Tracked {
        &mut self.tracked
    }

    /// Everything started, for shutdown to await.
    pub fn into_tracked(self) -> Tracked {
        self.tracked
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
