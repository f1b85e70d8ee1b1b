//! Shutdown bookkeeping: every thread and tokio task the daemon starts, by name, awaited
//! against one deadline once the daemon has been cancelled, so nothing (the MQTT link's
//! `offline` status, the decision log's last lines) is cut off by the runtime's drop.

use std::time::{Duration, Instant};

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
