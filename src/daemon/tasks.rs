//! Starting the daemon's threads and tasks under supervision: a panic in any of them reaches
//! the control loop as a [`WorkerExit`] (the daemon stops the motors and exits non-zero, so
//! systemd restarts it), and every one is tracked by name so that shutdown awaits it
//! ([`Tracked`]).

use super::shutdown::Tracked;
use super::DaemonError;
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
